# MT10 from 128 px images + state: two cameras (corner2, gripperPOV) through one shared timm MobileNetV3-Small
# (GroupNorm, trained from scratch, nothing frozen), with train-only crop/colour augmentation. Generates its
# own demos with cameras (h264) if data/mt10_img is empty (100 per task: about 25 min on 2 cores).
# Sized for a 2-core CPU: 1500 steps of 128 samples, about 55 min of training. On a GPU, try
# policy.vision.model=resnet18 train.batch_size=256 train.steps=20000 (launch/gpu_1.yaml).
name: mt10_image
logger: wandb
data:
  root: data/mt10_img
  num_workers: 2
  shuffle_buffer: 5000
  generate:
    enabled: true
    suite: mt10
    episodes_per_task: 100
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
    model: mobilenetv3_small_100
    pretrained: "false"     # or a local .safetensors file of its weights, or "true" for the hub
    freeze: none
    norm: auto
    shared: true
    image_size: 128
    cameras: [corner2, gripperPOV]
train:
  steps: 1500
  batch_size: 128
  lr: 1.0e-3
  warmup_steps: 100
  ema_decay: 0.995
  log_every: 50
  ckpt_every: 500
eval:
  after_train: true
  suite: metaworld-mt10
  episodes_per_task: 10
