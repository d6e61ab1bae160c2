# MT10 from two 128 px cameras (corner, gripperPOV) + proprioception only: the hand and gripper, now and one
# step earlier (8-D, "sawyer_metaworld_proprio"). No object pose and no goal reaches the policy except through
# the images; the goal marker is drawn 3.5 cm wide (metaworld_env.GOAL_MARKER_RADIUS) so it shows at 128 px.
# Generates its demos if data/mt10_pix is empty (50 per task, about 9 min on 2 cores).
# Default: a frozen backbone through cached features (`dit-data embed data/mt10_pix --config <this>` first,
# then data.features=data/mt10_pix/features), the fast path; policy.vision.freeze=none trains it end to end.
name: mt10_pixels
logger: wandb
data:
  root: data/mt10_pix
  num_workers: 2
  shuffle_buffer: 5000
  generate:
    enabled: true
    suite: mt10
    episodes_per_task: 50
    workers: 2
    cameras: [corner, gripperPOV]
    image_size: 128
    codec: h264
    options:
      state_layout: proprio
  augment:
    default: {enabled: false}
policy:
  type: dit
  obs_horizon: 1
  action_horizon: 16
  action_exec: 8
  dit: {size: s}
  vision:
    model: mobilenetv3_small_100
    pretrained: "false"     # or a local .safetensors file of its weights, or "true" for the hub
    freeze: all
    norm: auto
    shared: true
    image_size: 128
    cameras: [corner, gripperPOV]
train:
  steps: 3000
  batch_size: 128
  lr: 1.0e-3
  warmup_steps: 100
  ema_decay: 0.995
  log_every: 100
  ckpt_every: 1000
eval:
  after_train: true
  suite: metaworld-mt10
  episodes_per_task: 20
