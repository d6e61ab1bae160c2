# OGBench scene-v0 on states, evaluated under the CALVIN protocol:
#   accelerate launch train.py --config configs/ogbench_scene.yaml
# Generates 500 play episodes (chains of 4 oracle subtasks, one language segment each; Markov oracles with
# executed action noise, below) into data/scene_markov if it is empty (~4.5 min), trains a language-conditioned
# state-only DiT on the UR5e, then evaluates the EMA weights: per subtask (train and held-out paraphrases),
# OGBench's 5 evaluation tasks as instruction chains, and 50 CALVIN-protocol chains of 5 subtasks drawn from
# each reset's symbolic state (avg len, success at 1..5).
# Sized for a 2-core CPU: the trunk and batch of configs/default.yaml, 3000 steps (23-28 min of training).
name: ogbench_scene
logger: wandb
data:
  root: data/scene_markov
  num_workers: 1
  shuffle_buffer: 20000
  generate:
    enabled: true
    source: ogbench
    episodes: 500
    workers: 2
    options:  # data_tools.ogbench_gen.Options
      subtasks_per_episode: 4
      # OGBench's closed-loop (Markov) oracles with DART-style noise: the env executes each oracle action plus
      # N(0, 0.2), the demos record the oracle's own action, so they show its corrections. Against the default
      # keyframe-plan oracle (same 3000 steps, eval seed 0, 20 per subtask): in isolation 0.688 vs 0.567-0.592,
      # held-out paraphrases 0.40 vs 0.28, OGBench's chains 1.91 vs 1.33; CALVIN chains no better (1.51 vs 1.49).
      oracle: markov
      action_noise: 0.2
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
