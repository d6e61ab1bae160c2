# One policy for two robots: MetaWorld MT10 (Sawyer, 39-D state, 4-D action) and OGBench scene (UR5e, 40-D
# state, 5-D action). Per-robot adapters around one shared DiT trunk; batches mix both robots (padded, masked).
# Make the data first:
#   dit-data generate metaworld --suite mt10 --episodes-per-task 100 --out data/mt10
#   dit-data generate ogbench --env scene --episodes 500 --out data/scene
# Then evaluate the one checkpoint on both suites:
#   dit-eval --checkpoint runs/mix_mt10_scene/checkpoints/last --suite metaworld-mt10 --out runs/mix_mt10_scene/eval_mt10
#   dit-eval --checkpoint runs/mix_mt10_scene/checkpoints/last --suite ogbench-scene --out runs/mix_mt10_scene/eval_scene
name: mix_mt10_scene
logger: wandb
data:
  sources:
    - {path: data/mt10, weight: 1.0}
    - {path: data/scene, weight: 1.0}
  balance: weights
  num_workers: 1
  shuffle_buffer: 20000
policy:
  type: dit
  obs_horizon: 1
  action_horizon: 16
  action_exec: 8
  dit: {size: s}
train:
  steps: 4000          # twice the MT10-only default: the same MT10 sample budget at weight 0.5
  batch_size: 256
  lr: 1.0e-3
  warmup_steps: 100
  ema_decay: 0.995
  ckpt_every: 1000
eval:
  after_train: true
  suite: metaworld-mt10
  episodes_per_task: 10
