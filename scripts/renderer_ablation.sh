#!/usr/bin/env bash
# The paper's renderer ablation at this project's scale (issue 17, item 5): the tiny head trained
# with V and with R (same config, data, seeds and steps; configs/tiny-demo-head.yaml at 56x84,
# 200 steps), each evaluated with V and with R on unseen procedural scenes: a 2 x 2 table of
# test PSNR / SSIM / AbsRel (posed default route, depth refinement off).
#   usage: scripts/renderer_ablation.sh [RUNS_DIR] [VFM_FILE]
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/renderer-ablation}
VFM=${2:-src/voxeltto/assets/weights/tiny.safetensors}
source scripts/train_env.sh  # PY, VOX, OMP_NUM_THREADS, latest
mkdir -p "$RUNS"
"$PY" scripts/compose_weights.py --extract-vfm "$VFM" "$RUNS/vfm.safetensors"
for MODE in V R; do
  "$VOX" train configs/tiny-demo-head.yaml run.out_dir="$RUNS/train_$MODE" loss.render_mode=$MODE \
    model.vfm_weights="$RUNS/vfm.safetensors" data.height=56 data.width=84 optim.steps=200 \
    optim.warmup_steps=20 run.val_every=100 run.ckpt_every=100 run.progress=false
  "$PY" scripts/compose_weights.py "$RUNS/vfm.safetensors" "$(latest "$RUNS/train_$MODE")" "$RUNS/head_$MODE.safetensors"
done
for EVAL in V R; do
  "$PY" scripts/eval_scenes.py --procedural room:4,object:2,outdoor:2 --size 112 --no-refine --rows posed \
    --renderer $EVAL --weights "train-V=$RUNS/head_V.safetensors" --weights "train-R=$RUNS/head_R.safetensors" \
    --out "$RUNS/eval_$EVAL"
done
