#!/usr/bin/env bash
# Train the completion model shipped in dtpipe/completion/weights/ (`make weights`):
#   1. source domain: procedural equipment pairs (training) and other procedural objects (test);
#   2. target domain: virtual scans of the CAD meshes in $MESHES, split by object into a
#      fine-tuning set and a test set that neither training step sees;
#   3. self-supervised pretraining of the `small` preset, then fine-tuning with the paper's
#      Table 4 freezing; 4. per-class tables against the identity baseline on both test sets.
# Everything lands in $WORK (default build/weights); the model is copied into the package last.
# Sized to finish within 2 hours on a 2-core CPU; smaller STEPS/OBJECTS values make a quick check.
set -euo pipefail

DTPIPE=${DTPIPE:-.venv/bin/dtpipe}
MESHES=${MESHES:-../shared/data/meshes}
WORK=${WORK:-build/weights}
SEED=${SEED:-0}
OBJECTS=${OBJECTS:-140}            # procedural training objects (x 8 views)
TEST_OBJECTS=${TEST_OBJECTS:-28}   # procedural test objects (x 4 views)
CAD_VIEWS=${CAD_VIEWS:-24}         # views per CAD mesh
PRETRAIN_STEPS=${PRETRAIN_STEPS:-1000}  # of 250..1500, the best CD-l1 on validation pairs (docs/model-card.md)
FINETUNE_STEPS=${FINETUNE_STEPS:-800}
LR=${LR:-5e-4}                     # pretraining, above the paper's 1e-4 for a CPU's 1,000 steps (not compared at equal steps)
SIDED=${SIDED:-0}                  # share of samples whose hidden patches are one side or the top (docs/model-card.md)
# CAD meshes held out for testing: one object of each class that has two or more.
TEST_MESHES=${TEST_MESHES:-"kuka_kr6r900sixx ur10e ifra_conveyor aws_desk_c gz_cabinet"}
INSTALL=${INSTALL:-dtpipe/completion/weights/fmpnet-small}

[ -d "$MESHES" ] || { echo "no CAD meshes at $MESHES (set MESHES=...)" >&2; exit 2; }
mkdir -p "$WORK"
start=$(date +%s)
step() { echo "== $1 ($(( $(date +%s) - start )) s)"; }

step "pairs"
[ -f "$WORK/proc-train/index.json" ] || "$DTPIPE" synth objects "$WORK/proc-train" --objects "$OBJECTS" --views 8 --seed "$SEED"
[ -f "$WORK/proc-test/index.json" ] || "$DTPIPE" synth objects "$WORK/proc-test" --objects "$TEST_OBJECTS" --views 4 --seed "$((SEED + 1))"
[ -f "$WORK/cad/index.json" ] || "$DTPIPE" synth objects "$WORK/cad" --meshes "$MESHES" --views "$CAD_VIEWS" --seed "$((SEED + 2))"
exclude=() only=()
for m in $TEST_MESHES; do exclude+=(--exclude "$m"); only+=(--only "$m"); done

step "pretraining on procedural equipment"
"$DTPIPE" train "$WORK/proc-train" --preset small --self-supervised --steps "$PRETRAIN_STEPS" --lr "$LR" --seed "$SEED" --sided "$SIDED" --out "$WORK/pretrained"
step "fine-tuning on the CAD meshes' scans (test meshes excluded)"
"$DTPIPE" finetune "$WORK/cad" --from "$WORK/pretrained" --steps "$FINETUNE_STEPS" --seed "$SEED" --sided "$SIDED" --out "$WORK/finetuned" "${exclude[@]}"

step "scores on objects no training step saw"
"$DTPIPE" eval completion "$WORK/proc-test" --model "$WORK/finetuned" --json "$WORK/score-procedural.json"
"$DTPIPE" eval completion "$WORK/cad" --model "$WORK/finetuned" --json "$WORK/score-cad.json" "${only[@]}"
"$DTPIPE" eval completion "$WORK/cad" --model "$WORK/pretrained" --json "$WORK/score-cad-pretrained.json" "${only[@]}"

mkdir -p "$(dirname "$INSTALL")"
cp "$WORK/finetuned/model.safetensors" "$INSTALL.safetensors"
cp "$WORK/finetuned/model.json" "$INSTALL.json"
step "installed $INSTALL.{safetensors,json}"
