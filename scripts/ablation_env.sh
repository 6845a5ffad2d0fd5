# Shared set-up of the head ablations (scripts/renderer_ablation.sh, scripts/vfm_input_ablation.sh),
# sourced after `cd` to the repository root with the script's arguments [RUNS_DIR] [VFM_FILE]:
# RUNS (default runs/renderer-ablation) with the VFM of VFM_FILE (default the bundled weights) in
# RUNS/vfm.safetensors, train_env.sh's PY / VOX / latest, the unseen scenes they are evaluated on
# (SCENES), and `ablation_head RUN_DIR OUT_FILE [OVERRIDES...]`: the ablations' head run
# (configs/tiny-demo-head.yaml at 56x84, 200 steps, on that VFM) composed with it into OUT_FILE.
source scripts/train_env.sh  # PY, VOX, OMP_NUM_THREADS, latest
RUNS=${1:-runs/renderer-ablation}
VFM=${2:-src/voxeltto/assets/weights/tiny.safetensors}
SCENES=room:4,object:2,outdoor:2
mkdir -p "$RUNS"
"$PY" scripts/compose_weights.py --extract-vfm "$VFM" "$RUNS/vfm.safetensors"
ablation_head() {
  local dir=$1 out=$2
  shift 2
  "$VOX" train configs/tiny-demo-head.yaml run.out_dir="$dir" model.vfm_weights="$RUNS/vfm.safetensors" \
    data.height=56 data.width=84 optim.steps=200 optim.warmup_steps=20 run.val_every=100 \
    run.ckpt_every=100 run.progress=false "$@"
  "$PY" scripts/compose_weights.py "$RUNS/vfm.safetensors" "$(latest "$dir")" "$out"
}
