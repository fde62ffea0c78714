# The paper's grid scaled down to finish within about 25 minutes on one H100:
#   python -m ecot_jax.data.generate --suite libero90 --demos-per-task 10 --out data/libero90_d10
#   python -m ecot_jax.sweep experiments/libero90_gpu.yaml
# How it is scaled from experiments/libero90_paper.yaml:
# - data: 10 demonstrations per task instead of 50 (900 episodes), 128x128 images;
# - model: the `small` preset (~30M parameters: ViT 6x384 + LM 8x384) instead of MiniVLA (~1B);
# - training: 1,500 steps at batch 64 (co-training 128) instead of 200k at 128; reasoning
#   pre-training 750 + 1,500 steps; the VQ tokenizer 4,000 steps;
# - evaluation: all 90 tasks x 10 seeds on the standard split only (900 episodes per mode)
#   instead of 50 seeds on all three variants.
name: libero90_gpu
preset: small
data: data/libero90_d10
set:
  sim.suite: libero90
  sim.image_size: 128
  train.steps: 1500
  train.batch_size: 64
  train.learning_rate: 5.0e-4
  train.warmup_steps: 100
  train.log_every: 50
  train.ckpt_every: 1500
  recipe.reasoning_steps: 750
  recipe.max_len: 512
  recipe.buckets: [64, 128, 256, 384, 512]
  tokenizer.vq_steps: 4000
eval:
  suite: libero90
  seeds: 10
  splits: [standard]
  max_new_tokens: 400
runs:
  - {name: ecot, recipe: ecot, modes: [reason]}
  - {name: vla, recipe: vla, modes: [direct]}
  - {name: pretrain, recipe: pretrain, modes: [direct]}
  - {name: cotrain, recipe: cotrain, modes: [direct]}
  - {name: dropout, recipe: dropout, modes: [direct, reason]}
  - {name: scaffold, recipe: scaffold, modes: [direct]}
  - {name: thinking, recipe: thinking, modes: ["thinking:100", "thinking:200", "thinking:300"]}
