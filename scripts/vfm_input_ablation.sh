#!/usr/bin/env bash
# Issue 18's training toggle, measured: the head trained on the unconstrained VFM (the paper's
# route, `model.vfm_input=unposed`, the default of configs/tiny-demo-head.yaml and configs/paper.yaml)
# against the camera-conditioned VFM (`model.vfm_input=cameras`: the clip's cameras through the
# camera encoder, lifted with them). Same config, data, seeds and steps as the renderer ablation's
# V run (configs/tiny-demo-head.yaml at 56x84, 200 steps, scripts/renderer_ablation.sh), evaluated on
# the same unseen procedural scenes, posed default route and the paper route, depth refinement off.
#   usage: scripts/vfm_input_ablation.sh [RUNS_DIR] [VFM_FILE]
# The unposed run is the renderer ablation's train_V when RUNS_DIR holds it (same command).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/ablation_env.sh "$@"  # RUNS, PY, VOX, SCENES, ablation_head
# the renderer ablation's V head is this unposed run (same command): reused when it is there
[ -f "$RUNS/head_V.safetensors" ] && [ ! -f "$RUNS/head_vfm_unposed.safetensors" ] && \
  cp "$RUNS/head_V.safetensors" "$RUNS/head_vfm_unposed.safetensors"
for INPUT in unposed cameras; do
  OUT="$RUNS/train_V"; [ "$INPUT" = cameras ] && OUT="$RUNS/train_V_cameras"
  [ -f "$RUNS/head_vfm_$INPUT.safetensors" ] || \
    ablation_head "$OUT" "$RUNS/head_vfm_$INPUT.safetensors" loss.render_mode=V model.vfm_input=$INPUT
done
"$PY" scripts/eval_scenes.py --procedural "$SCENES" --size 112 --no-refine --rows posed,paper \
  --weights "vfm-unposed=$RUNS/head_vfm_unposed.safetensors" --weights "vfm-cameras=$RUNS/head_vfm_cameras.safetensors" \
  --out "$RUNS/eval_vfm_input"
