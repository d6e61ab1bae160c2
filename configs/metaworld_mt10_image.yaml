# MT10 from 128 px images + state: two cameras through one shared ResNet-18 (GroupNorm, from scratch), with
# train-only crop/colour augmentation. Generates its own demos with cameras (h264) if data/mt10_img is empty.
# On the 2-core CPU a step costs far more than the state-only job: use a GPU (launch/gpu_1.yaml) for real runs.
name: mt10_image
logger: wandb
data:
  root: data/mt10_img
  num_workers: 2
  shuffle_buffer: 5000
  generate:
    enabled: true
    suite: mt10
    episodes_per_task: 50
    workers: 2
    cameras: [corner2, gripperPOV]
    image_size: 128
    codec: h264
  augment:
    default: {crop_scale: 0.85, brightness: 0.2, contrast: 0.2, saturation: 0.2, hue: 0.02}
policy:
  type: dit
  obs_horizon: 1
  action_horizon: 16
  action_exec: 8
  dit: {size: s}
  vision:
    model: resnet18
    pretrained: "false"     # or a local .safetensors file of resnet18 weights, or "true" for the hub
    freeze: none
    norm: auto
    shared: true
    image_size: 128
    cameras: [corner2, gripperPOV]
train:
  steps: 20000
  batch_size: 64
  lr: 3.0e-4
  warmup_steps: 500
  ema_decay: 0.999
  log_every: 50
  ckpt_every: 2000
eval:
  after_train: true
  suite: metaworld-mt10
  episodes_per_task: 10
