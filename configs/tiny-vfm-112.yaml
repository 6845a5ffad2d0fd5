# Demo weights, stage 1d (issue 17): the 56x84 VFM (stages 1-1c) fine-tuned at the resolution the
# `tiny` preset runs at (112 px, square like the path-traced evaluation set) on shaded and flat
# procedural clips of all three kinds (shadows, highlights, exposure changes), mostly unposed
# (TTO and the head's training run the VFM unposed); see scripts/train_demo_weights.sh.
mode: vfm
model:
  kind: vfm
  preset: tiny
  overrides: []
  init: null
  vfm_weights: null
vfm_loss:
  depth: 1.0
  depth_grad: 0.5
  camera: 1.0
  ray: 0.5
  cond_prob: 0.2
optim:
  lr: 0.0008
  min_lr: 1.0e-05
  warmup_steps: 20
  steps: 2000
  betas: [0.9, 0.999]
  eps: 1.0e-08
  weight_decay: 0.0
  grad_clip: 1.0
  accum_steps: 1
data:
  datasets:  # two thirds shaded, one third flat, rooms / objects / outdoor
  - kind: procedural
    scenes: [room, object, outdoor]
    style: shaded
    weight: 2.0
  - kind: procedural
    scenes: [room, object, outdoor]
    style: flat
    weight: 1.0
  batch_size: 2
  min_frames: 4
  max_frames: 8
  height: 112
  width: 112
  val_clips: 4
  val_frames: 6
  seed: 3
  workers: 0
run:
  out_dir: runs/tiny-vfm-112
  seed: 3
  device: auto
  bf16: true
  grad_checkpointing: false
  log_every: 10
  val_every: 250
  ckpt_every: 50
  keep_last: 2
  resume: auto
  tensorboard: false
  progress: true
