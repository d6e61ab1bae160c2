# The default job: `accelerate launch train.py` with no arguments.
# Generates MT10 scripted demos if data/mt10 is empty, trains a language-conditioned DiT policy on
# states, evaluates the EMA weights on unseen goals (plus held-out paraphrases and instruction swap),
# and prints the per-task table. Sized for a 2-core CPU: about 20 minutes end to end.
name: mt10_default
logger: wandb
data:
  root: data/mt10
  num_workers: 1
  shuffle_buffer: 20000
  rephrase: 8   # each instruction drawn from itself and 8 rewrites (never an eval phrasing): held-out
                #   paraphrases 0.822 -> 0.906 on eval seed 1 (README); 0 = the demos' phrasings only
  generate:
    enabled: true
    suite: mt10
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
  steps: 2000
  batch_size: 256
  lr: 1.0e-3
  warmup_steps: 100
  ema_decay: 0.995
  log_every: 50
  ckpt_every: 1000
eval:
  after_train: true
  suite: metaworld-mt10
  episodes_per_task: 10
  seed: 0
  workers: 2
