# OGBench scene-v0 from a camera: the front view at 96 px plus the UR5e's own 19 dims (joints, effector,
# gripper; state layout "proprio", "ur5e_ogbench_scene_proprio"). The cube, buttons, drawer and window reach
# the policy only through the image. Otherwise configs/ogbench_scene.yaml: the same Markov-oracle play data,
# trunk, objective and evaluation (per subtask, OGBench's chains, CALVIN-protocol chains).
#   dit-data embed data/scene_pix --config configs/ogbench_scene_pixels.yaml     # once, after generation
#   accelerate launch train.py --config configs/ogbench_scene_pixels.yaml data.features=data/scene_pix/features
# Generates 300 play episodes with frames if data/scene_pix is empty (rendering sets the pace: ~40 steps/s
# on 2 workers, about 20 min). Default encoder: a frozen MobileNetV3-Small through cached features, the fast
# path. No pretrained weights are reachable offline here, so it starts from random init unless
# policy.vision.pretrained names a local .safetensors file of its weights; policy.vision.freeze=none trains it
# end to end.
name: ogbench_scene_pixels
logger: wandb
data:
  root: data/scene_pix
  num_workers: 1
  shuffle_buffer: 10000
  generate:
    enabled: true
    source: ogbench
    episodes: 300
    workers: 2
    cameras: [front]
    image_size: 96
    codec: h264
    options:  # data_tools.ogbench_gen.Options
      state_layout: proprio
      subtasks_per_episode: 4
      oracle: markov
      action_noise: 0.2
  augment:
    default: {enabled: false}
policy:
  type: dit
  obs_horizon: 1
  action_horizon: 16
  action_exec: 8
  dit: {size: s}
  num_inference_steps: 10
  vision:
    model: mobilenetv3_small_100
    pretrained: "false"     # or a local .safetensors file of its weights, or "true" for the hub
    freeze: all
    norm: auto
    shared: true
    image_size: 96
    cameras: [front]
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
  suite: ogbench-scene
  episodes_per_task: 10
  seed: 0
  workers: 2
  swap: false
  calvin_chains: 50
