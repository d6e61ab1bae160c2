# LIBERO libero-spatial on states (needs the extra: pip install -e ".[libero]"):
#   accelerate launch train.py --config configs/libero_spatial.yaml
# Generates 30 successful scripted-expert demos per task into data/libero_spatial if absent (fresh layouts of
# LIBERO's placement sampler, never one of the 50 init states), with every object of the scene in the state in
# a task-independent order (264-D "panda_libero_scene"): the scene holds two black bowls and only the
# instruction's spatial phrase says which to put on the plate. Trains a language-conditioned state-only DiT,
# then evaluates the EMA weights on LIBERO's init states 0..19 of each task (220-step limit, LIBERO's success
# check) with LIBERO's instructions and held-out paraphrases.
name: libero_spatial
logger: wandb
data:
  root: data/libero_spatial
  num_workers: 1
  shuffle_buffer: 20000
  generate:
    enabled: true
    source: libero
    suite: libero-spatial
    episodes_per_task: 30
    options:
      state_layout: scene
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
  suite: libero-spatial
  episodes_per_task: 20
  seed: 0
  workers: 2
  swap: false
