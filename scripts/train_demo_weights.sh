#!/usr/bin/env bash
# Reproduces the bundled demo weights of the `tiny` preset (issue 11):
#   src/voxeltto/assets/weights/tiny.safetensors  (whole model: vfm.* + head.*)
# Stage 1 trains the tiny DA3-architecture VFM from scratch on procedural clips
# (configs/tiny-vfm.yaml, two cosine cycles, then configs/tiny-vfm-rooms.yaml on rooms only;
# VFM_FROM=<file> reuses the 56x84 VFM); stage 2 trains the voxel head with the VFM frozen
# (configs/tiny-demo-head.yaml; TRAIN_HEAD=0 skips it); stage 3 writes the whole model into one
# safetensors file (scripts/compose_weights.py). STAGE_112=1 adds issue 17's candidate, NOT the
# bundled file: the VFM fine-tuned at 112 px on all kinds (configs/tiny-vfm-112.yaml;
# VFM112_FROM=<file> reuses one) and a second head stage on it; give it another OUT_FILE.
# Then it scores the result with `voxeltto demo` on five unseen seeds (the model card's table).
#
# usage: scripts/train_demo_weights.sh [RUNS_DIR] [OUT_FILE]
# CPU threads: TORCH_THREADS (default 1, as the bundled run). Extra overrides for both stages: VFM_ARGS / HEAD_ARGS.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/demo-weights}
OUT=${2:-src/voxeltto/assets/weights/tiny.safetensors}
source scripts/train_env.sh  # PY, VOX, OMP_NUM_THREADS, latest

# 1. VFM from scratch (depth + gradient + camera + ray losses; half the clips posed); skipped with
#    VFM_FROM=<whole-model or VFM file> (the 56x84 VFM of issue 11; the bundled file holds stage 1d's)
if [ -n "${VFM_FROM:-}" ]; then
  mkdir -p "$RUNS"
  "$PY" scripts/compose_weights.py --extract-vfm "$VFM_FROM" "$RUNS/vfm.safetensors"
  VFM_W="$RUNS/vfm.safetensors"
else
  "$VOX" train configs/tiny-vfm.yaml run.out_dir="$RUNS/vfm" run.progress=false ${VFM_ARGS:-}
  # 1b. a second cosine cycle from those weights: new clips (data.seed=1), more posed clips (0.7)
  "$VOX" train configs/tiny-vfm.yaml run.out_dir="$RUNS/vfm2" run.progress=false \
    model.init="$(latest "$RUNS/vfm")" vfm_loss.cond_prob=0.7 optim.lr=0.001 optim.warmup_steps=20 \
    optim.steps=1400 data.seed=1 run.seed=1 ${VFM_ARGS:-}
  # 1c. fine-tune on procedural ROOMS only, 4-8 frames per clip like the demo's 8 inputs, mostly
  #     unposed (TTO runs the VFM unposed): configs/tiny-vfm-rooms.yaml
  "$VOX" train configs/tiny-vfm-rooms.yaml run.out_dir="$RUNS/vfm3" run.progress=false \
    model.init="$(latest "$RUNS/vfm2")" ${VFM_ARGS:-}
  VFM_W=$(latest "$RUNS/vfm3")
fi
VFM_56=$VFM_W  # the 56x84 VFM (issue 11): the bundled file's
# 1d. (issue 17, STAGE_112=1 only: the candidate that is NOT bundled) fine-tune at the preset's
#     112 px on shaded + flat clips of all three kinds (configs/tiny-vfm-112.yaml, 2000 steps);
#     VFM112_FROM=<file> reuses one. Not bundled: on the demo's 56x84 rooms its 20-step TTO no
#     longer cuts the rotation error 3x (issue 11's target; docs/demo_weights.md)
if [ "${STAGE_112:-0}" = 1 ]; then
  if [ -n "${VFM112_FROM:-}" ]; then
    "$PY" scripts/compose_weights.py --extract-vfm "$VFM112_FROM" "$RUNS/vfm112.safetensors"
    VFM_W="$RUNS/vfm112.safetensors"
  else
    "$VOX" train configs/tiny-vfm-112.yaml run.out_dir="$RUNS/vfm4" run.progress=false \
      model.init="$VFM_W" ${VFM_ARGS:-}
    VFM_W=$(latest "$RUNS/vfm4")
  fi
fi

# 2. voxel head with the VFM frozen (issue 17): configs/tiny-demo-head.yaml, the paper's loss
#    (0.25 depth + 0.25 align + 0.9 RGB + 1.0 SSIM), the VFM unposed, two novel views per clip,
#    112 px, shaded + flat procedural clips of all three kinds. TRAIN_HEAD=0 keeps the seeded head.
#    2a (bundled): on the 56x84 VFM, 500 steps, lr 1e-3. 2b (STAGE_112=1): on the 112 px VFM of
#    stage 1d, from 2a's weights, 550 steps, lr 5e-4, new clips (data.seed 4).
HEAD_W=none
if [ "${TRAIN_HEAD:-1}" = 1 ]; then
  "$VOX" train configs/tiny-demo-head.yaml run.out_dir="$RUNS/head" model.vfm_weights="$VFM_56" \
    optim.steps=500 run.progress=false ${HEAD_ARGS:-}
  HEAD_W=$(latest "$RUNS/head")
  if [ "${STAGE_112:-0}" = 1 ]; then
    "$VOX" train configs/tiny-demo-head.yaml run.out_dir="$RUNS/head2" model.vfm_weights="$VFM_W" \
      model.init="$HEAD_W" optim.steps=550 optim.lr=0.0005 optim.warmup_steps=10 \
      data.seed=4 run.seed=4 run.progress=false ${HEAD_ARGS:-}
    HEAD_W=$(latest "$RUNS/head2")
  fi
fi

# 3. one whole-model file (keys vfm.* / head.*), written atomically
"$PY" scripts/compose_weights.py "$VFM_W" "$HEAD_W" "$OUT"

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

# 5. issue 17's tables: trained head vs the seeded head (same VFM) on unseen procedural scenes of
#    all three kinds (112 px), and on the path-traced held-out set when it exists
#    (scripts/make_pathtraced.py; 224 px, 8 input + 8 test views); depth refinement off
"$PY" scripts/compose_weights.py "$VFM_W" none "$RUNS/seeded.safetensors"
"$PY" scripts/eval_scenes.py --procedural room:10,object:5,outdoor:5 --size 112 --no-refine \
  --rows posed,paper,unposed,oracle --weights seeded="$RUNS/seeded.safetensors" --weights trained="$OUT" \
  --out "$RUNS/card/procedural"
if [ -d data/pathtraced ]; then
  "$PY" scripts/eval_scenes.py --scenes data/pathtraced --no-refine --rows posed,paper,unposed,oracle \
    --weights seeded="$RUNS/seeded.safetensors" --weights trained="$OUT" --out "$RUNS/card/pathtraced"
fi
