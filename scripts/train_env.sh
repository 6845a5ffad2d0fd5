# Shared set-up of the training scripts (sourced after `cd` to the repository root): the Python
# interpreter and the CLI (PY / VOX), one torch thread unless TORCH_THREADS says otherwise, and
# `latest RUN_DIR`: the weights file of that run's newest complete checkpoint.
PY=${PY:-.venv/bin/python}
VOX=${VOX:-.venv/bin/voxeltto}
export OMP_NUM_THREADS=${TORCH_THREADS:-1}
latest() {
  "$PY" -c "import sys; from voxeltto.train.checkpoint import latest_checkpoint as l; \
print(l(sys.argv[1] + '/checkpoints') / 'weights.safetensors')" "$1"
}
