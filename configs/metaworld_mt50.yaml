# MetaWorld MT50 on states: `accelerate launch train.py --config configs/metaworld_mt50.yaml`.
# Generates 100 scripted-expert demos per MT50 task into data/mt50 if they are absent (MetaWorld's own experts,
# the wall tasks' single fixed route included), trains a language-conditioned state-only DiT, then evaluates
# the EMA weights on unseen goals with train and held-out paraphrases and the instruction swap.
# Sized for a 2-core CPU: the trunk and batch of configs/default.yaml (MT10, 2000 steps in ~9 min) run 6x as
# many steps, ~55 min of training; 5000 demos (~80 steps each) are 5x MT10's data, so the epochs stay alike.
# Its evaluation runs 100 episodes at a time (the suite's default: each has its own ~23 MB env).
name: mt50
logger: wandb
data:
  root: data/mt50
  num_workers: 1
  shuffle_buffer: 50000
  generate:
    enabled: true
    suite: mt50
    episodes_per_task: 100
    workers: 2
policy:
  type: dit
  obs_horizon: 1
  action_horizon: 16
  action_exec: 8
  dit: {size: s}
  num_inference_steps: 10
train:
  steps: 12000
  batch_size: 256
  lr: 1.0e-3
  warmup_steps: 300
  ema_decay: 0.999
  log_every: 100
  ckpt_every: 2000
eval:
  after_train: true
  suite: metaworld-mt50
  episodes_per_task: 10
  seed: 0
  workers: 2
