#!/usr/bin/env bash
# The equipment classifier shipped as stages/classes.json (`make classes`): views of procedural
# equipment only (no CAD mesh, so the shipped scores on ../shared/data's meshes are held out), about
# 6 minutes on 2 cores. Same commands, same bytes of views; the model follows from them and the seed.
set -euo pipefail
BIN=${BIN:-.venv/bin}
WORK=${WORK:-$(mktemp -d)}
export OPENBLAS_NUM_THREADS=1
[ -f "$WORK/views/index.json" ] || "$BIN/dtpipe" synth objects "$WORK/views" --objects 420 --views 4 --seed 0
[ -f "$WORK/more/index.json" ] || "$BIN/dtpipe" synth objects "$WORK/more" --objects 180 --views 4 --seed 10 \
    --kinds conveyor,cart,bin
"$BIN/dtpipe" train-classifier "$WORK/views" "$WORK/more" --members 5 --seed 0 --out stages/classes.json
