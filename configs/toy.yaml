mode: head
model:
  kind: toy
  preset: toy
  overrides: []
  init: null
  vfm_weights: null
loss:
  depth: 0.25
  align: 0.25
  rgb: 0.9
  ssim: 1.0
  align_mode: scale
  render_mode: V
vfm_loss:
  depth: 1.0
  depth_grad: 0.5
  camera: 1.0
  ray: 0.5
optim:
  lr: 0.01
  min_lr: 0.0001
  warmup_steps: 2
  steps: 10
  betas:
  - 0.9
  - 0.999
  eps: 1.0e-08
  weight_decay: 0.0
  grad_clip: 1.0
  accum_steps: 1
data:
  datasets:
  - kind: toy
    path: null
    weight: 1.0
  batch_size: 4
  min_frames: 1
  max_frames: 3
  height: 16
  width: 16
  val_clips: 1
  val_frames: 2
  seed: 0
  workers: 0
run:
  out_dir: runs/toy
  seed: 0
  device: auto
  bf16: true
  grad_checkpointing: false
  log_every: 1
  val_every: 5
  ckpt_every: 5
  keep_last: 2
  resume: auto
  tensorboard: false
  progress: false
