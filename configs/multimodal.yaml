# The DiT on the multimodal MetaWorld suite wall3 (reach-wall, push-wall, pick-place-wall): every demo passes
# the wall by its left or its right end, picked at random per episode (dit_policy/envs/metaworld_wall.py),
# so the mean of the two routes' actions runs into the wall. Generates the demos into data/wall3 if absent,
# trains on states, evaluates the EMA weights on unseen scenes (20 episodes per task) and reports, besides
# success, which route the successful rollouts took (their normalized mode entropy; the demos' is in the
# manifest). Sized like default.yaml for a 2-core CPU: ~14 min of training (2000 steps x 256).
#
#   accelerate launch train.py --config configs/multimodal.yaml                        # DiT, DDPM
#   accelerate launch train.py --config configs/multimodal.yaml \
#       policy.objective=flow name=wall3_flow                                          # DiT, flow matching
#   accelerate launch train.py --config configs/multimodal.yaml \
#       policy.type=mlp_bc name=wall3_mlp_bc                                           # MLP-BC (MSE)
#   python benchmarks/multimodal.py                # all three on the same data, steps and eval seeds (JSON)
#   python benchmarks/multimodal.py --check-demos  # is the multimodality real? (entropy, mode average)
name: wall3_dit
logger: wandb
data:
  root: data/wall3
  num_workers: 1
  shuffle_buffer: 20000
  generate:
    enabled: true
    suite: wall3
    episodes_per_task: 200  # ~100 per route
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
  suite: metaworld-wall3
  episodes_per_task: 20
  seed: 0
  workers: 2
