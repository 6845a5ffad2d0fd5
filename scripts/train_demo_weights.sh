#!/usr/bin/env bash
# Reproduces the bundled demo weights of the `tiny` preset (issue 11):
#   src/voxeltto/assets/weights/tiny.safetensors  (whole model: vfm.* + head.*)
# Stage 1 trains the tiny DA3-architecture VFM from scratch on procedural clips
# (configs/tiny-vfm.yaml, two cosine cycles, then configs/tiny-vfm-rooms.yaml on rooms only);
# stage 2 (optional, TRAIN_HEAD=1) trains the voxel head with that VFM frozen
# (configs/tiny-demo-head.yaml); stage 3 writes the whole model into one safetensors file.
# Then it scores the result with `voxeltto demo` on five unseen seeds (the model card's table).
#
# usage: scripts/train_demo_weights.sh [RUNS_DIR] [OUT_FILE]
# CPU threads: TORCH_THREADS (default 1, as the bundled run). Extra overrides for both stages: VFM_ARGS / HEAD_ARGS.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/demo-weights}
OUT=${2:-src/voxeltto/assets/weights/tiny.safetensors}
PY=${PY:-.venv/bin/python}
VOX=${VOX:-.venv/bin/voxeltto}
export OMP_NUM_THREADS=${TORCH_THREADS:-1}

latest() {  # the weights file of a run's newest checkpoint
  "$PY" -c "import sys; from voxeltto.train.checkpoint import latest_checkpoint as l; \
print(l(sys.argv[1] + '/checkpoints') / 'weights.safetensors')" "$1"
}

# 1. VFM from scratch (depth + gradient + camera + ray losses; half the clips posed)
"$VOX" train configs/tiny-vfm.yaml run.out_dir="$RUNS/vfm" run.progress=false ${VFM_ARGS:-}
# 1b. a second cosine cycle from those weights: new clips (data.seed=1), more posed clips (0.7)
"$VOX" train configs/tiny-vfm.yaml run.out_dir="$RUNS/vfm2" run.progress=false \
  model.init="$(latest "$RUNS/vfm")" vfm_loss.cond_prob=0.7 optim.lr=0.001 optim.warmup_steps=20 \
  optim.steps=1400 data.seed=1 run.seed=1 ${VFM_ARGS:-}
# 1c. fine-tune on procedural ROOMS only (the demo's scene family), 4-8 frames per clip like the
#     demo's 8 inputs, mostly unposed (TTO runs the VFM unposed): configs/tiny-vfm-rooms.yaml
"$VOX" train configs/tiny-vfm-rooms.yaml run.out_dir="$RUNS/vfm3" run.progress=false \
  model.init="$(latest "$RUNS/vfm2")" ${VFM_ARGS:-}
VFM_W=$(latest "$RUNS/vfm3")

# 2. voxel head with the VFM frozen (0.25 depth + 0.25 align + 0.9 RGB + 1.0 SSIM). Off by default:
#    ~12 s per step on 2 shared CPU cores; 50-75 steps made the demo worse (docs/demo_weights.md),
#    so the bundled weights skip it (TRAIN_HEAD=1 runs it).
#    Without it the head is the preset's seeded initialisation (torch.manual_seed(0), as
#    voxeltto.pipeline.load_backend builds it), whose prior already renders true depth well.
HEAD_W=none
if [ "${TRAIN_HEAD:-0}" = 1 ]; then
  "$VOX" train configs/tiny-demo-head.yaml run.out_dir="$RUNS/head" model.vfm_weights="$VFM_W" \
    run.progress=false ${HEAD_ARGS:-}
  HEAD_W=$(latest "$RUNS/head")
fi

# 3. one whole-model file (keys vfm.* / head.*), written atomically
"$PY" - "$VFM_W" "$HEAD_W" "$OUT" <<'PYEOF'
import sys
import torch
from safetensors.torch import load_file, save_file
from voxeltto.io.atomic import atomic_path
from voxeltto.model import VoxelTTO
vfm, head, out = sys.argv[1:]
torch.manual_seed(0)  # the same initialisation as load_backend's
model = VoxelTTO.from_preset("tiny")
model.vfm.load_state_dict(load_file(vfm))
if head != "none":
    model.head.load_state_dict(load_file(head))
sd = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
with atomic_path(out) as tmp:
    save_file(sd, str(tmp), metadata={"preset": "tiny", "licence": "Apache-2.0", "head_trained": str(head != "none"),
                                      "recipe": "scripts/train_demo_weights.sh"})
print(f"wrote {out}: {len(sd)} tensors")
PYEOF

# 4. the model card's figures (docs/demo_weights.md): the demo on the five unseen seeds, trained and
#    untrained, the table, and TTO's rotation factor over 30 random rooms
for SEED in 1234 4321 777 2468 97531; do
  "$VOX" demo --weights "$OUT" --seed "$SEED" --out "$RUNS/card/trained_$SEED" --quiet
  "$VOX" demo --weights random --seed "$SEED" --out "$RUNS/card/untrained_$SEED" --quiet
done
"$PY" scripts/demo_table.py "$RUNS"/card/trained_1234 "$RUNS"/card/untrained_1234 \
  "$RUNS"/card/trained_4321 "$RUNS"/card/untrained_4321 "$RUNS"/card/trained_777 "$RUNS"/card/untrained_777 \
  "$RUNS"/card/trained_2468 "$RUNS"/card/untrained_2468 "$RUNS"/card/trained_97531 "$RUNS"/card/untrained_97531
"$PY" scripts/tto_rooms.py --rooms 30 --draw 2026 --weights "$OUT"
