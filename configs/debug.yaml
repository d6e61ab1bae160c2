# Tiny model on tiny data: trains in seconds. Used by the tests (2 steps, resume to 4).
name: debug
logger: none
data:
  root: data/debug
  num_workers: 0
  shuffle_buffer: 500
  generate:
    enabled: true
    episodes_per_task: 2
    workers: 1
    tasks: [reach-v3, drawer-close-v3]
policy:
  type: dit
  obs_horizon: 2
  action_horizon: 8
  action_exec: 4
  dit: {size: tiny}
  num_inference_steps: 5
train:
  steps: 4
  batch_size: 16
  lr: 1.0e-3
  warmup_steps: 2
  log_every: 1
  ckpt_every: 2
  keep_checkpoints: 0
eval:
  after_train: false
  episodes_per_task: 1
  workers: 1
