# Fine-tune the MetaWorld MT10 policy (Sawyer, 39-D state, 4-D action) on a new robot: OGBench scene (UR5e,
# 40-D state, 5-D action) from a small dataset, ~10 demos per subtask (30 play episodes x 4 subtasks over the
# 12 subtasks). The UR5e gets new adapters and everything trains (mode full: the best UR5e success of the four
# modes in benchmarks/finetune_new_robot.py). The Sawyer adapter and stats are kept, so the checkpoint still
# serves MT10, but a full fine-tune on UR5e data alone forgets much of it: to keep MT10, co-train with
# configs/finetune_new_robot_cotrain.yaml, or freeze the trunk (mode adapters / adapters_and_head / lora).
# The best UR5e success measured also started the UR5e adapter from the Sawyer's (matched eef, gripper, cube):
#   finetune.adapter_init=sawyer_metaworld 'finetune.action_map={delta_gripper: gripper}' 'finetune.state_map={
#   eef_x_x10: hand_x, eef_y_x10: hand_y, eef_z_x10: hand_z, gripper_opening_x3: -gripper_dist, cube_x_x10:
#   obj1_pos_x, cube_y_x10: obj1_pos_y, cube_z_x10: obj1_pos_z, cube_quat_w: obj1_quat_w, cube_quat_x:
#   obj1_quat_x, cube_quat_y: obj1_quat_y, cube_quat_z: obj1_quat_z}'
# Needs the default job's checkpoint first (`accelerate launch train.py`); generates data/scene_small if absent.
# The policy settings below must match the checkpoint's (they are the default job's).
name: finetune_scene
logger: wandb
init_from: runs/mt10_default/checkpoints/last
finetune:
  mode: full   # full | adapters | adapters_and_head | lora
  lora_rank: 8
  lora_alpha: 16
data:
  root: data/scene_small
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
