#!/usr/bin/env bash
# The paper's renderer ablation at this project's scale (issue 17, item 5): the tiny head trained
# with V and with R (same config, data, seeds and steps; configs/tiny-demo-head.yaml at 56x84,
# 200 steps), each evaluated with V and with R on unseen procedural scenes: a 2 x 2 table of
# test PSNR / SSIM / AbsRel (posed default route, depth refinement off).
#   usage: scripts/renderer_ablation.sh [RUNS_DIR] [VFM_FILE]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/ablation_env.sh "$@"  # RUNS, PY, VOX, SCENES, ablation_head
for MODE in V R; do
  ablation_head "$RUNS/train_$MODE" "$RUNS/head_$MODE.safetensors" loss.render_mode=$MODE
done
for EVAL in V R; do
  "$PY" scripts/eval_scenes.py --procedural "$SCENES" --size 112 --no-refine --rows posed \
    --renderer $EVAL --weights "train-V=$RUNS/head_V.safetensors" --weights "train-R=$RUNS/head_R.safetensors" \
    --out "$RUNS/eval_$EVAL"
done
