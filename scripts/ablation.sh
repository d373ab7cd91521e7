#!/usr/bin/env bash
# The paper's Table 7 on dtpipe's data: the `small` preset trained self-supervised from scratch,
# whole and without each part in turn, on the same pairs, seed and steps; every variant scored on
# the same held-out pairs. Writes $WORK/<variant>/ and $WORK/ablation.md (CD-l2, CD-l1, UCD-l2 x 1e4).
#   TRAIN=build/weights/proc-train TEST=build/weights/proc-test STEPS=1500 bash scripts/ablation.sh
set -euo pipefail

DTPIPE=${DTPIPE:-.venv/bin/dtpipe}
PY=${PY:-.venv/bin/python}
TRAIN=${TRAIN:-build/weights/proc-train}
TEST=${TEST:-build/weights/proc-test}
WORK=${WORK:-build/ablation}
STEPS=${STEPS:-1500}
LR=${LR:-5e-4}
SEED=${SEED:-0}
VARIANTS=${VARIANTS:-"full geometric-attention pyramid cross-attention normal-term"}

for f in "$TRAIN/index.json" "$TEST/index.json"; do
  [ -f "$f" ] || { echo "no $f: make pairs with \`dtpipe synth objects\` (set TRAIN=, TEST=)" >&2; exit 2; }
done
mkdir -p "$WORK"
for v in $VARIANTS; do
  without=()
  [ "$v" = full ] || without=(--without "$v")
  echo "== $v"
  "$DTPIPE" train "$TRAIN" --preset small --self-supervised --steps "$STEPS" --lr "$LR" --seed "$SEED" \
    --out "$WORK/$v" "${without[@]}"
  "$DTPIPE" eval completion "$TEST" --model "$WORK/$v" --json "$WORK/$v/score.json"
done

"$PY" - "$WORK" $VARIANTS <<'EOF'
import json, sys
from pathlib import Path

work, variants = Path(sys.argv[1]), sys.argv[2:]
rows = ["| variant | CD-l2 | CD-l1 | UCD-l2 |", "|---|---:|---:|---:|"]
doc = None
for v in variants:
    doc = json.loads((work / v / "score.json").read_text())
    m = doc["mean"]["model"]
    name = "FMPNet (full)" if v == "full" else f"without {v.replace('-', ' ')}"
    rows.append(f"| {name} | {m['cd_l2']:.1f} | {m['cd_l1']:.1f} | {m['ucd_l2']:.1f} |")
for who in ("identity", "mirror"):
    m = doc["mean"][who]
    rows.append(f"| {who} baseline | {m['cd_l2']:.1f} | {m['cd_l1']:.1f} | {m['ucd_l2']:.1f} |")
text = f"{doc['pairs']} held-out pairs; {doc['convention']}\n\n" + "\n".join(rows) + "\n"
(work / "ablation.md").write_text(text)
print(text)
EOF
