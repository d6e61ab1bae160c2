# PRIVILEGED comparison of configs/libero_object.yaml (needs the extra: pip install -e ".[libero]"):
#   accelerate launch train.py --config configs/libero_object_privileged.yaml
# The same job, but the state carries the poses of the task's objects of interest (LIBERO's obj_of_interest,
# read from the task's goal: the named object, then the basket; 22-D "panda_libero_privileged"). That tells the
# policy which object to pick, which no real robot is told, so the instruction is redundant: use it only to
# measure what the task-independent "scene" state costs.
name: libero_object_privileged
logger: wandb
data:
  root: data/libero_object_privileged
  num_workers: 1
  shuffle_buffer: 20000
  generate:
    enabled: true
    source: libero
    suite: libero-object
    episodes_per_task: 30
    options:
      state_layout: privileged
    workers: 2
policy:
  type: dit
  obs_horizon: 1
  action_horizon: 16
  action_exec: 8
  dit: {size: s}
  num_inference_steps: 10
train:
  steps: 3000
  batch_size: 256
  lr: 1.0e-3
  warmup_steps: 100
  ema_decay: 0.995
  log_every: 50
  ckpt_every: 1000
eval:
  after_train: true
  suite: libero-object
  episodes_per_task: 20
  seed: 0
  workers: 2
  swap: false
