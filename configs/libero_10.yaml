# LIBERO libero-10 on states (needs the extra: pip install -e ".[libero]"):
#   accelerate launch train.py --config configs/libero_10.yaml
# Generates 30 successful scripted-expert demos per task into data/libero_10 if absent (fresh layouts of
# LIBERO's placement sampler, never one of the 50 init states; the expert is a plan of skills read from each
# task's bddl goal: two subtasks per task), with every object and fixture joint of the scene in the state in a
# task-independent order (264-D "panda_libero_scene"). Trains a language-conditioned state-only DiT, then
# evaluates the EMA weights on LIBERO's init states 0..19 of each task (520-step limit, LIBERO's success check)
# with LIBERO's instructions and held-out paraphrases. The scripted expert has no skill for the microwave door
# yet, so the last task (the mug in the microwave) gets no demos: `data.generate.tasks` lists the other nine
# (the evaluation still runs all ten).
name: libero_10
logger: wandb
data:
  root: data/libero_10
  num_workers: 1
  shuffle_buffer: 20000
  generate:
    enabled: true
    source: libero
    suite: libero-10
    episodes_per_task: 30
    tasks:
      - LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket
      - LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket
      - KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it
      - KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it
      - LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate
      - STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy
      - LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate
      - LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket
      - KITCHEN_SCENE8_put_both_moka_pots_on_the_stove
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
  suite: libero-10
  episodes_per_task: 20
  seed: 0
  workers: 2
  swap: false
