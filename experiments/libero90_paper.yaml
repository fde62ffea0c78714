# The paper's full LIBERO-90 grid (ECoT-Lite, PAPER.md): MiniVLA's shapes (the `minivla` preset:
# DINOv2-L/14 with registers + SigLIP so400m at 224, a fused projector, Qwen2.5-0.5B), 50
# demonstrations per task, 200k steps at batch 128 (co-training 256), reasoning pre-training
# 100k + 200k steps, 50 trials per task on all three variants. The paper starts from a
# pretrained VLM: point the model at local checkpoints (README, "Starting from a pretrained
# VLM"), e.g. add `model.init_from: /path/to/minivla-hf` under `set:`; without, the towers and
# the LM start from random weights. For users with the compute (about 8 H100s for several days):
#   python -m ecot_jax.data.generate --suite libero90 --demos-per-task 50 --out data/libero90
#   python -m ecot_jax.sweep experiments/libero90_paper.yaml
name: libero90_paper
preset: minivla
data: data/libero90
set:
  sim.suite: libero90
  sim.image_size: 224
  train.steps: 200000
  train.batch_size: 128
  train.learning_rate: 2.0e-4
  train.warmup_steps: 2000
  train.ckpt_every: 10000
  recipe.reasoning_steps: 100000
  recipe.think_min: 50
  recipe.think_max: 350
  recipe.max_len: 768
  recipe.buckets: [64, 128, 256, 512, 768]
  tokenizer.vq_steps: 20000
eval:
  suite: libero90
  seeds: 50
  splits: [standard, perturb, perturb_distractors]
  max_new_tokens: 400
runs:
  - {name: ecot, recipe: ecot, modes: [reason]}
  - {name: vla, recipe: vla, modes: [direct]}
  - {name: pretrain, recipe: pretrain, modes: [direct]}
  - {name: cotrain, recipe: cotrain, modes: [direct]}
  - {name: dropout, recipe: dropout, modes: [direct, reason]}
  - {name: scaffold, recipe: scaffold, modes: [direct]}
  - {name: thinking, recipe: thinking, modes: ["thinking:100", "thinking:200", "thinking:300"]}
