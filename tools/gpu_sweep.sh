#!/usr/bin/env bash
# The GPU study behind experiments/RESULTS.md, in parts (each resumable):
#   bash tools/gpu_sweep.sh OUTDIR gen       # libero90 demonstrations for the quick sweep's 20 tasks
#   bash tools/gpu_sweep.sh OUTDIR sweep     # experiments/libero90_gpu_quick.yaml
#   bash tools/gpu_sweep.sh OUTDIR rollout   # 4,500-episode evaluations (90 tasks x 50 seeds):
#                                            # rolld (vla, direct) then rollr (ecot, reason)
set -u
D=${1:?usage: gpu_sweep.sh OUTDIR PART...}; shift
mkdir -p "$D"
Y=experiments/libero90_gpu_quick.yaml
S=${SWEEP_OUT:-runs/sweeps/libero90_gpu_quick}
WORKERS=${WORKERS:-8}
for part in "$@"; do
  t0=$(date +%s)
  case "$part" in
    gen)
      TASKS=$(python3 -c "import yaml;print(','.join(yaml.safe_load(open('$Y'))['eval']['tasks']))")
      python3 -m ecot_jax.data.generate --suite libero90 --demos-per-task 10 --set sim.image_size=128 \
        --tasks "$TASKS" --workers 4 --no-progress --out data/libero90_quick
      cp data/libero90_quick/info.json "$D/data_info.json" ;;
    sweep)
      python3 -m ecot_jax.sweep "$Y" --out "$S"
      for f in report.md report.csv report.png; do cp "$S/$f" "$D/" 2>/dev/null; done
      mkdir -p "$D/runs"
      for r in "$S"/runs/*/; do n=$(basename "$r"); cp "$r/sweep_record.json" "$D/runs/$n.json" 2>/dev/null; done ;;
    rollout|rolld|rollr)
      case "$part" in rolld) ms="direct:vla" ;; rollr) ms="reason:ecot" ;; *) ms="direct:vla reason:ecot" ;; esac
      for m in $ms; do
        mode=${m%%:*} run=${m##*:}
        python3 -m ecot_jax.rollout --checkpoint "$S/runs/$run" --suite libero90 --seeds 50 --split standard \
          --mode "$mode" --workers "$WORKERS" --out "$D/rollout_$mode" && \
          rm -rf "$D/rollout_$mode/videos"
      done ;;
    *) echo "unknown part $part" ;;
  esac
  echo "=== gpu_sweep $part $(( $(date +%s) - t0 ))s"
done
