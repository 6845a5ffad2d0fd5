mode: head
model:
  kind: voxeltto
  preset: da3-giant
  overrides: []
  init: null
  vfm_weights: checkpoints/da3-giant-1.1/model.safetensors
  vfm_input: unposed
loss:
  depth: 0.25
  align: 0.25
  rgb: 0.9
  ssim: 1.0
  align_mode: scale
  render_mode: V
  median_bisect: 12
vfm_loss:
  depth: 1.0
  depth_grad: 0.5
  camera: 1.0
  ray: 0.5
optim:
  lr: 3.0e-06
  min_lr: 1.0e-08
  warmup_steps: 2000
  steps: 30000
  betas:
  - 0.9
  - 0.999
  eps: 1.0e-08
  weight_decay: 0.0
  grad_clip: 1.0
  accum_steps: 1
data:
  datasets:
  - kind: dl3dv
    path: data/dl3dv
    weight: 1.0
  - kind: scannetpp
    path: data/scannetpp
    weight: 1.0
  - kind: arkitscenes
    path: data/arkitscenes
    weight: 1.0
  - kind: infinigen
    path: data/infinigen
    weight: 1.0
  batch_size: 8
  min_frames: 3
  max_frames: 16
  height: 224
  width: 448
  val_clips: 2
  val_frames: 4
  seed: 0
  workers: 4
run:
  out_dir: runs/paper
  seed: 0
  device: auto
  bf16: true
  grad_checkpointing: false
  log_every: 20
  val_every: 1000
  ckpt_every: 1000
  keep_last: 3
  resume: auto
  tensorboard: false
  progress: true
