# Diffusion Policy's PushT on states (needs `pip install -e ".[pusht]"`):
#   accelerate launch train.py --config configs/pusht.yaml
#   accelerate launch train.py --config configs/pusht.yaml policy.type=mlp_bc name=pusht_mlp_bc   # MLP-BC
# Generates 200 push-planner demos (about Diffusion Policy's 206 human ones; either side of the T, the
# route in each episode's meta) into data/pusht if it is empty, trains the state DiT (the agent and the T's
# 8 corners, observation history 2 as in Diffusion Policy), then evaluates the EMA weights on 100 unseen
# reset seeds: success (coverage >= 0.95 within 300 steps), average max coverage, routes.
# Human demos instead: `dit-data convert zarr pusht_cchi_v7_replay.zarr --out data/pusht_human --instruction
# "push the T into place"`, then `data.root=data/pusht_human data.generate.enabled=false` (5-D pose state).
name: pusht
logger: wandb
data:
  root: data/pusht
  num_workers: 1
  shuffle_buffer: 20000
  generate:
    enabled: true
    source: pusht
    episodes: 200
    workers: 2
policy:
  type: dit
  obs_horizon: 2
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
  suite: pusht
  episodes_per_task: 100
  seed: 0
  workers: 2
