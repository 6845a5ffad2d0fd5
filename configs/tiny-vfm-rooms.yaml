# Demo weights, stage 3 (issue 11): the stage-2 VFM fine-tuned on procedural ROOMS only (the demo's
# scene family), 4-8 frames per clip like the demo's 8 inputs, mostly unposed (TTO runs the VFM
# unposed); see scripts/train_demo_weights.sh.
mode: vfm
model:
  kind: vfm
  preset: tiny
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
  cond_prob: 0.15
optim:
  lr: 0.001
  min_lr: 1.0e-05
  warmup_steps: 20
  steps: 5000
  betas:
  - 0.9
  - 0.999
  eps: 1.0e-08
  weight_decay: 0.0
  grad_clip: 1.0
  accum_steps: 1
data:
  datasets:
  - kind: procedural
    path: null
    weight: 1.0
    scenes:
    - room
  batch_size: 2
  min_frames: 4
  max_frames: 8
  height: 56
  width: 84
  val_clips: 2
  val_frames: 3
  seed: 2
  workers: 0
run:
  out_dir: runs/tiny-vfm-rooms
  seed: 2
  device: auto
  bf16: true
  grad_checkpointing: false
  log_every: 10
  val_every: 1000
  ckpt_every: 250
  keep_last: 2
  resume: auto
  tensorboard: false
  progress: true
