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
RUNS=${1:-runs/renderer-ablation}
VFM=${2:-src/voxeltto/assets/weights/tiny.safetensors}
source scripts/train_env.sh  # PY, VOX, OMP_NUM_THREADS, latest
mkdir -p "$RUNS"
[ -f "$RUNS/vfm.safetensors" ] || "$PY" scripts/compose_weights.py --extract-vfm "$VFM" "$RUNS/vfm.safetensors"
# the renderer ablation's V head is this unposed run (same command): reused when it is there
[ -f "$RUNS/head_V.safetensors" ] && [ ! -f "$RUNS/head_vfm_unposed.safetensors" ] && \
  cp "$RUNS/head_V.safetensors" "$RUNS/head_vfm_unposed.safetensors"
for INPUT in unposed cameras; do
  OUT="$RUNS/train_V"; [ "$INPUT" = cameras ] && OUT="$RUNS/train_V_cameras"
  if [ ! -f "$RUNS/head_vfm_$INPUT.safetensors" ]; then
    "$VOX" train configs/tiny-demo-head.yaml run.out_dir="$OUT" loss.render_mode=V model.vfm_input=$INPUT \
      model.vfm_weights="$RUNS/vfm.safetensors" data.height=56 data.width=84 optim.steps=200 \
      optim.warmup_steps=20 run.val_every=100 run.ckpt_every=100 run.progress=false
    "$PY" scripts/compose_weights.py "$RUNS/vfm.safetensors" "$(latest "$OUT")" "$RUNS/head_vfm_$INPUT.safetensors"
  fi
done
"$PY" scripts/eval_scenes.py --procedural room:4,object:2,outdoor:2 --size 112 --no-refine --rows posed,paper \
  --weights "vfm-unposed=$RUNS/head_vfm_unposed.safetensors" --weights "vfm-cameras=$RUNS/head_vfm_cameras.safetensors" \
  --out "$RUNS/eval_vfm_input"
