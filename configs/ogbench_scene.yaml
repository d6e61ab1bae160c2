# OGBench scene-v0 on states, evaluated under the CALVIN protocol:
#   accelerate launch train.py --config configs/ogbench_scene.yaml
# Generates 500 play episodes (chains of 4 oracle subtasks, one language segment each) into data/scene if it
# is empty, trains a language-conditioned state-only DiT on the UR5e, then evaluates the EMA weights: per
# subtask (train and held-out paraphrases), OGBench's 5 evaluation tasks as instruction chains, and 50
# CALVIN-protocol chains of 5 subtasks drawn from each reset's symbolic state (avg len, success at 1..5).
# Sized for a 2-core CPU: the trunk and batch of configs/default.yaml, 3000 steps (~13 min of training).
name: ogbench_scene
logger: wandb
data:
  root: data/scene
  num_workers: 1
  shuffle_buffer: 20000
  generate:
    enabled: true
    source: ogbench
    episodes: 500
    subtasks_per_episode: 4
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
