# Fine-tune the MetaWorld MT10 policy on OGBench scene (UR5e) as configs/finetune_new_robot.yaml does (mode full,
# the same ~10 demos per subtask), while replaying the Sawyer's MT10 demos in a quarter of every batch, so the
# one checkpoint keeps serving MT10 (benchmarks/finetune_new_robot.py with this data.sources measures both).
# Needs the default job first (its checkpoint and data/mt10); generates data/scene_small if absent.
name: finetune_scene_cotrain
logger: wandb
init_from: runs/mt10_default/checkpoints/last
finetune:
  mode: full   # full | adapters | adapters_and_head | lora
  lora_rank: 8
  lora_alpha: 16
data:
  root: data/scene_small   # generated if absent (it is one of the sources)
  sources:
    - {path: data/scene_small, weight: 0.75}
    - {path: data/mt10, weight: 0.25}
  num_workers: 1
  shuffle_buffer: 10000
  generate:
    enabled: true
    source: ogbench
    episodes: 30
    options:
      subtasks_per_episode: 4
    workers: 2
    seed: 0
policy:
  type: dit
  obs_horizon: 1
  action_horizon: 16
  action_exec: 8
  dit: {size: s}
train:
  steps: 1000
  batch_size: 256
  lr: 1.0e-3
  warmup_steps: 50
  ema_decay: 0.995
  log_every: 50
  ckpt_every: 500
eval:
  after_train: true
  suite: ogbench-scene
  episodes_per_task: 10
  seed: 0
  workers: 2
