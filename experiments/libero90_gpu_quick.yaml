# libero90_gpu.yaml cut down to fit, we expect, about 15-20 minutes on one H100 (estimated from
# one run alone; not yet measured end to end). The run behind experiments/RESULTS.md:
#   python -m ecot_jax.data.generate --suite libero90 --demos-per-task 10 --set sim.image_size=128 \
#       --tasks $(python -c "import yaml;print(','.join(yaml.safe_load(open('experiments/libero90_gpu_quick.yaml'))['eval']['tasks']))") \
#       --workers 4 --out data/libero90_quick
#   python -m ecot_jax.sweep experiments/libero90_gpu_quick.yaml
# (tools/gpu_sweep.sh does both.) How it is cut from libero90_gpu.yaml:
# - tasks: the 20 tasks of 4 of the 20 scenes (kitchen_scene1, kitchen_scene9,
#   living_room_scene4, study_scene1: drawers, the stove, the shelf, the tray, the caddy),
#   10 demonstrations each (200 episodes), 128x128 images;
# - model: `small` (~30M parameters), as in libero90_gpu.yaml;
# - training: 3,000 steps at batch 64 (co-training 128); reasoning pre-training 1,500 + 3,000
#   (1,000 steps reached 3.8% action-token accuracy on 2026-12-12: too little to compare recipes);
#   the VQ tokenizer 2,000 steps;
# - evaluation: those 20 tasks x 10 seeds, standard split (200 episodes per test mode);
# - the runs share the GPU (sweep.parallel_runs: 4, gpus_per_run: 0): one trains at a time with
#   the card to itself while up to three finished runs are evaluated beside it. On 2026-12-15
#   four runs trained side by side (the earlier schedule) got ~400-500 samples/s each on an
#   H200, ~1,800 together, against ~4,200 for one alone; after 14 minutes three of the seven
#   had trained and none had finished its evaluation.
name: libero90_gpu_quick
preset: small
data: data/libero90_quick
set:
  sim.suite: libero90
  sim.image_size: 128
  train.steps: 3000
  train.batch_size: 64
  train.learning_rate: 5.0e-4
  train.warmup_steps: 100
  train.log_every: 50
  train.ckpt_every: 1000
  train.async_checkpoint: false
  recipe.reasoning_steps: 1500
  recipe.max_len: 512
  recipe.buckets: [128, 256, 512]
  tokenizer.vq_steps: 2000
  sweep.parallel_runs: 4
  sweep.gpus_per_run: 0
eval:
  suite: libero90
  seeds: 10
  splits: [standard]
  max_new_tokens: 400
  workers: 4  # the 4 scenes evaluated side by side (each compiles on its own core)
  tasks:
    - kitchen_scene1/open_the_bottom_drawer_of_the_cabinet
    - kitchen_scene1/open_the_top_drawer_of_the_cabinet
    - kitchen_scene1/open_the_top_drawer_of_the_cabinet_and_put_the_bowl_in_it
    - kitchen_scene1/put_the_black_bowl_on_the_plate
    - kitchen_scene1/put_the_black_bowl_on_top_of_the_cabinet
    - kitchen_scene9/put_the_frying_pan_on_the_cabinet_shelf
    - kitchen_scene9/put_the_frying_pan_on_top_of_the_cabinet
    - kitchen_scene9/put_the_frying_pan_under_the_cabinet_shelf
    - kitchen_scene9/put_the_white_bowl_on_top_of_the_cabinet
    - kitchen_scene9/turn_on_the_stove
    - kitchen_scene9/turn_on_the_stove_and_put_the_frying_pan_on_it
    - living_room_scene4/pick_up_the_black_bowl_on_the_left_and_put_it_in_the_tray
    - living_room_scene4/pick_up_the_chocolate_pudding_and_put_it_in_the_tray
    - living_room_scene4/pick_up_the_salad_dressing_and_put_it_in_the_tray
    - living_room_scene4/stack_the_left_bowl_on_the_right_bowl_and_place_them_in_the_tray
    - living_room_scene4/stack_the_right_bowl_on_the_left_bowl_and_place_them_in_the_tray
    - study_scene1/pick_up_the_book_and_place_it_in_the_front_compartment_of_the_caddy
    - study_scene1/pick_up_the_book_and_place_it_in_the_left_compartment_of_the_caddy
    - study_scene1/pick_up_the_book_and_place_it_in_the_right_compartment_of_the_caddy
    - study_scene1/pick_up_the_yellow_and_white_mug_and_place_it_to_the_right_of_the_caddy
runs:
  - {name: ecot, recipe: ecot, modes: [reason]}
  - {name: vla, recipe: vla, modes: [direct]}
  - {name: pretrain, recipe: pretrain, modes: [direct]}
  - {name: cotrain, recipe: cotrain, modes: [direct]}
  - {name: dropout, recipe: dropout, modes: [direct, reason]}
  - {name: scaffold, recipe: scaffold, modes: [direct]}
  - {name: thinking, recipe: thinking, modes: ["thinking:100", "thinking:300"]}
