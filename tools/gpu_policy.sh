#!/usr/bin/env bash
# Issue "Policies that learn", its GPU part, in resumable parts (gpu_session.sh stages pgen,
# pceil, ptrain, peval, pcurve run them with time limits):
#   bash tools/gpu_policy.sh OUTDIR gen     # libero90, 50 demonstrations per task (standard split,
#                                           # 128x128) + 2 held-out per task with another seed
#   bash tools/gpu_policy.sh OUTDIR ceil    # the expert-chunk ceiling on libero90 standard through
#                                           # that data's VQ (`small`'s tokenizer settings), 10 seeds
#   bash tools/gpu_policy.sh OUTDIR train   # `small` vla, P_STEPS steps (default 20000), held-out
#                                           # teacher-forced accuracy every 2000 steps
#   bash tools/gpu_policy.sh OUTDIR eval    # its success on libero90 standard, seeds 0-9
#   bash tools/gpu_policy.sh OUTDIR curve   # tools/learning_curve.py over its kept checkpoints (5 seeds)
# The target (issue 31): >= 85% held-out first-action-token accuracy and >= 60% success.
set -u
D=${1:?usage: gpu_policy.sh OUTDIR PART...}; shift
mkdir -p "$D"
DATA=${P_DATA:-data/libero90_d50} HELD=${P_HELD:-data/libero90_h2} RUN=${P_RUN:-runs/p_vla}
WORKERS=${WORKERS:-8}
for part in "$@"; do
  t0=$(date +%s)
  case "$part" in
    gen)
      python3 -m ecot_jax.data.generate --suite libero90 --demos-per-task "${P_DEMOS:-50}" --set sim.image_size=128 \
        --workers "$WORKERS" --no-progress --out "$DATA" && cp "$DATA/info.json" "$D/data_info.json"
      python3 -m ecot_jax.data.generate --suite libero90 --demos-per-task 2 --seed 1 --set sim.image_size=128 \
        --workers "$WORKERS" --no-progress --out "$HELD" ;;
    ceil)
      python3 -m ecot_jax.rollout --policy expert-chunk --preset small --data "$DATA" --suite libero90 --seeds 10 \
        --split standard --workers "$WORKERS" --set sim.image_size=128 --out "$D/ceiling"
      cp "$DATA"/tokenizers/vq-*/metrics.json "$D/vq_metrics.json" 2>/dev/null ;;
    train)
      python3 -m ecot_jax.train --recipe vla --preset small --data "$DATA" --out "$RUN" --resume \
        --set data.heldout_path="$HELD" --set train.steps="${P_STEPS:-20000}" --set train.eval_every=2000 \
        --set train.ckpt_every=2000 --set train.keep_checkpoints=10 --set sim.suite=libero90
      cp "$RUN/metrics.jsonl" "$RUN/train_summary.json" "$D/" 2>/dev/null ;;
    eval)
      python3 -m ecot_jax.rollout --checkpoint "$RUN" --suite libero90 --seeds 10 --split standard \
        --workers "$WORKERS" --out "$D/eval_vla" && rm -rf "$D/eval_vla/videos" ;;
    curve)
      python3 tools/learning_curve.py "$RUN" --seeds 5 --out "$D/curve" ;;
    *) echo "unknown part $part" ;;
  esac
  echo "=== gpu_policy $part $(( $(date +%s) - t0 ))s"
done
