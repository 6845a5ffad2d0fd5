# Demo weights, head stage (issue 17): the tiny preset's voxel head trained with the VFM frozen and
# fed as the paper feeds it (vfm_input: unposed = the VFM without cameras, its depth scale fitted
# to the clip's cameras, lifted with them), at the 112 px the preset runs at, with novel-view
# supervision (data.target_views held out of the input, rendered from their true cameras for the
# loss); the paper's loss weights. See scripts/train_demo_weights.sh and docs/demo_weights.md.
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
  depth_norm: mean  # outdoor clips (tens of metres) must not swamp rooms in the depth terms
optim:
  lr: 0.001
  min_lr: 1.0e-05
  warmup_steps: 40
  steps: 800
  grad_clip: 1.0
data:
  datasets:  # two thirds shaded (shadows, highlights, exposure), one third flat
  - kind: procedural
    scenes: [room, object, outdoor]
    style: shaded
    weight: 2.0
  - kind: procedural
    scenes: [room, object, outdoor]
    style: flat
    weight: 1.0
  batch_size: 1
  min_frames: 6
  max_frames: 8
  height: 112
  width: 112
  val_clips: 6
  val_frames: 8
  seed: 0
  workers: 0
  target_views: 2  # two views per clip held out of the input, rendered for the loss
run:
  out_dir: runs/tiny-demo-head
  seed: 0
  device: auto
  bf16: true
  log_every: 10
  val_every: 100
  ckpt_every: 100
  keep_last: 2
  resume: auto
  progress: true
