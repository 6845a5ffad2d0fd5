# Demo weights, last stage (issue 11): the tiny preset's voxel head trained on procedural rooms with
# the VFM frozen, fed as the posed demo run feeds it (vfm_input: unposed = the VFM without cameras,
# its depth scale fitted to the clip's cameras, lifted with them); see scripts/train_demo_weights.sh.
mode: head
model:
  kind: voxeltto
  preset: tiny
  overrides: []
  init: null
  vfm_weights: null  # scripts/train_demo_weights.sh sets the trained VFM's weights
  vfm_input: unposed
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
  lr: 0.003
  min_lr: 1.0e-05
  warmup_steps: 20
  steps: 500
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
  batch_size: 1
  min_frames: 4
  max_frames: 5
  height: 56
  width: 84
  val_clips: 2
  val_frames: 4
  seed: 0
  workers: 0
  target_views: 1  # one view per clip held out of the input, rendered for the loss
run:
  out_dir: runs/tiny-demo-head
  seed: 0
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
