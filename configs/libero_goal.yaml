# LIBERO libero-goal on states (needs the extra: pip install -e ".[libero]"):
#   accelerate launch train.py --config configs/libero_goal.yaml
# Generates 30 successful scripted-expert demos per task into data/libero_goal if absent (fresh layouts of
# LIBERO's placement sampler, never one of the 50 init states; the expert is a plan of skills read from each
# task's bddl goal), with every object and fixture joint of the scene in the state in a task-independent order
# (264-D "panda_libero_scene"): all ten tasks share one kitchen layout, so only the instruction says which to
# do. Trains a language-conditioned state-only DiT, then evaluates the EMA weights on LIBERO's init states
# 0..19 of each task (300-step limit, LIBERO's success check) with LIBERO's instructions, held-out paraphrases
# and the instruction swap (task A's scene, task B's instruction).
name: libero_goal
logger: wandb
data:
  root: data/libero_goal
  num_workers: 1
  shuffle_buffer: 20000
  generate:
    enabled: true
    source: libero
    suite: libero-goal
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
  suite: libero-goal
  episodes_per_task: 20
  seed: 0
  workers: 2
