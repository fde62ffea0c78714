# Smoke test of the whole study: all seven recipes and every test-time mode, tiny model,
# the built-in core dataset, two tasks x two seeds, short episodes. Runs on a CPU in minutes:
#   python -m ecot_jax.sweep experiments/smoke.yaml
# Numbers from it mean nothing (60 training steps); it checks that everything runs end to end.
name: smoke
preset: tiny
set:
  train.steps: 60
  train.log_every: 10
  train.ckpt_every: 60
  recipe.reasoning_steps: 30
  recipe.think_min: 10
  recipe.think_max: 40
  recipe.max_len: 256
  recipe.buckets: [32, 64, 128, 256]
  sim.max_steps: 40
eval:
  suite: core
  seeds: 2
  splits: [standard]
  tasks: [kitchen_table/put_the_black_bowl_on_the_plate, kitchen_stove/turn_on_the_stove]
  max_new_tokens: 200
runs:
  - {name: vla, recipe: vla, modes: [direct]}
  - {name: ecot, recipe: ecot, modes: [reason]}
  - {name: pretrain, recipe: pretrain, modes: [direct]}
  - {name: cotrain, recipe: cotrain, modes: [direct]}
  - {name: dropout, recipe: dropout, modes: [direct, reason]}
  - {name: scaffold, recipe: scaffold, modes: [direct]}
  - {name: thinking, recipe: thinking, modes: ["thinking:10", "thinking:20", "thinking:40"]}
