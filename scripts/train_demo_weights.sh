#!/usr/bin/env bash
# Reproduces the bundled demo weights of the `tiny` preset (issue 11):
#   src/voxeltto/assets/weights/tiny.safetensors  (whole model: vfm.* + head.*)
# Stage 1 trains the tiny DA3-architecture VFM from scratch on procedural clips
# (configs/tiny-vfm.yaml); stage 2 trains the voxel head with that VFM frozen
# (configs/tiny-demo-head.yaml); stage 3 merges both into one safetensors file.
# Then it scores the result with `voxeltto demo` on the default seed and two more unseen ones.
#
# usage: scripts/train_demo_weights.sh [RUNS_DIR] [OUT_FILE]
# CPU threads: TORCH_THREADS (default 2). Extra overrides for both stages: VFM_ARGS / HEAD_ARGS.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/demo-weights}
OUT=${2:-src/voxeltto/assets/weights/tiny.safetensors}
PY=${PY:-.venv/bin/python}
VOX=${VOX:-.venv/bin/voxeltto}
export OMP_NUM_THREADS=${TORCH_THREADS:-2}

latest() {  # the weights file of a run's newest checkpoint
  "$PY" -c "import sys; from voxeltto.train.checkpoint import latest_checkpoint as l; \
print(l(sys.argv[1] + '/checkpoints') / 'weights.safetensors')" "$1"
}

# 1. VFM from scratch (depth + gradient + camera + ray losses; half the clips posed)
"$VOX" train configs/tiny-vfm.yaml run.out_dir="$RUNS/vfm" run.progress=false ${VFM_ARGS:-}
VFM_W=$(latest "$RUNS/vfm")

# 2. voxel head with the VFM frozen (0.25 depth + 0.25 align + 0.9 RGB + 1.0 SSIM)
"$VOX" train configs/tiny-demo-head.yaml run.out_dir="$RUNS/head" model.vfm_weights="$VFM_W" \
  run.progress=false ${HEAD_ARGS:-}
HEAD_W=$(latest "$RUNS/head")

# 3. one whole-model file (keys vfm.* / head.*), written atomically
"$PY" - "$VFM_W" "$HEAD_W" "$OUT" <<'PYEOF'
import sys
from safetensors.torch import load_file, save_file
from voxeltto.io.atomic import atomic_path
vfm, head, out = sys.argv[1:]
sd = {f"vfm.{k}": v for k, v in load_file(vfm).items()}
sd.update({f"head.{k}": v for k, v in load_file(head).items()})
with atomic_path(out) as tmp:
    save_file({k: v.contiguous() for k, v in sd.items()}, str(tmp),
              metadata={"preset": "tiny", "licence": "Apache-2.0", "recipe": "scripts/train_demo_weights.sh"})
print(f"wrote {out}: {len(sd)} tensors")
PYEOF

# 4. the model card's figures: the demo on the default seed and two more unseen seeds
for SEED in 1234 4321 777; do
  "$VOX" demo --weights "$OUT" --seed "$SEED" --out "$RUNS/demo_$SEED" --quiet
done
