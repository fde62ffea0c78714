#!/usr/bin/env bash
# The GPU study behind experiments/RESULTS.md, in parts (each resumable):
#   bash tools/gpu_sweep.sh OUTDIR gen       # libero90 demonstrations for the quick sweep's 20 tasks
#   bash tools/gpu_sweep.sh OUTDIR sweep     # experiments/libero90_gpu_quick.yaml
#   bash tools/gpu_sweep.sh OUTDIR rollout   # 4,500-episode evaluations (90 tasks x 50 seeds):
#                                            # rolld (vla, direct) then rollr (ecot, reason),
#                                            # one worker per scene (ROLL_WORKERS, default 20);
#                                            # rolldw: rolld again with its programs cached;
#                                            # rolld20: rolld with all 20 scenes compiling at once
#   bash tools/gpu_sweep.sh OUTDIR rolln     # the same 4,500 episodes with the no-op policy: no data
#                                            # or training needed; the scenes' compilation, stepping
#                                            # and rendering without the policy's decoding
# The sweep carries over between machines: runs that finished on an earlier machine (their
# train_summary.json, eval_*/results.json and sweep_record.json, as the snapshots of
# tools/gpu_daemon.sh bring them back) are put back from $SWEEP_SEED (default
# .gpustate/sweep_runs.tgz, carried to the device) and skipped. The rollouts use the sweep's
# checkpoint, training the run first (--train-only) when this machine has not: a later sweep
# then evaluates that run without training it again.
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
      SEED=${SWEEP_SEED:-.gpustate/sweep_runs.tgz}
      if [ -f "$SEED" ]; then
        tmp=$(mktemp -d) && tar xzf "$SEED" -C "$tmp"
        for r in $(find "$tmp" -name sweep_record.json -path '*/runs/*'); do
          r=$(dirname "$r"); mkdir -p "$S/runs"; cp -rn "$r" "$S/runs/"; echo "carried over: $(basename "$r")"
        done
        rm -rf "$tmp"
      fi
      # the groups of runs in SWEEP_FIRST (';' between groups) first, in that order, then the
      # rest (thinking, the slowest to train on the card so far, last), with a report after each
      # group, so that one exists even if the device time ends before the rest
      IFS=';' read -ra groups <<< "${SWEEP_FIRST-vla;ecot dropout;pretrain cotrain scaffold}"
      for only in "${groups[@]}" ""; do
        python3 -m ecot_jax.sweep "$Y" --out "$S" ${only:+--only $only}
        python3 -m ecot_jax.sweep "$Y" --out "$S" --report-only
        for f in report.md report.csv report.png; do cp "$S/$f" "$D/" 2>/dev/null; done
        mkdir -p "$D/runs"
        for r in "$S"/runs/*/; do n=$(basename "$r"); cp "$r/sweep_record.json" "$D/runs/$n.json" 2>/dev/null; done
      done ;;
    rollout|rolld|rollr|rolldw|rolld20)
      case "$part" in rolld|rolldw|rolld20) ms="direct:vla" ;; rollr) ms="reason:ecot" ;; *) ms="direct:vla reason:ecot" ;; esac
      # rolldw: rolld again once its programs are in the compilation cache (the cost of a second
      # evaluation on the same machine); its results must equal rolld's (same seeds).
      # rolld20: rolld with every scene compiling at once (eval.compile_slots=20, the behaviour
      # before session 13), for a same-card baseline: its own, cold, compilation cache
      sfx="" extra="" cache=""
      [ "$part" = rolldw ] && sfx=_warm
      [ "$part" = rolld20 ] && sfx=_slots20 extra="--set eval.compile_slots=20" \
        cache="JAX_COMPILATION_CACHE_DIR=$(mktemp -d /tmp/jit_rolld20.XXXX)"
      for m in $ms; do
        mode=${m%%:*} run=${m##*:} ck=$S
        # a run carried over from another machine has its record but no checkpoint: train it apart
        [ -f "$S/runs/$run/train_summary.json" ] && [ ! -d "$S/runs/$run/checkpoints" ] && ck=${S}_ckpt
        python3 -m ecot_jax.sweep "$Y" --only "$run" --train-only --out "$ck" || continue
        env $cache python3 -m ecot_jax.rollout --checkpoint "$ck/runs/$run" --suite libero90 --seeds 50 --split standard \
          --mode "$mode" --workers "${ROLL_WORKERS:-20}" $extra --out "$D/rollout_$mode$sfx" && \
          rm -rf "$D/rollout_$mode$sfx/videos"
        if [ -n "$sfx" ] && [ -f "$D/rollout_$mode/results.json" ]; then
          python3 -c "import json,sys; a,b=(json.load(open(f))['splits'] for f in sys.argv[1:3]); \
print(sys.argv[3], 'same results as rolld' if a == b else 'RESULTS DIFFER from rolld')" \
            "$D/rollout_$mode/results.json" "$D/rollout_$mode$sfx/results.json" "rerun $part:"
        fi
      done ;;
    rolln)
      python3 -m ecot_jax.rollout --policy noop --suite libero90 --seeds 50 --split standard \
        --workers "${ROLL_WORKERS:-20}" --out "$D/rollout_noop" ;;
    *) echo "unknown part $part" ;;
  esac
  echo "=== gpu_sweep $part $(( $(date +%s) - t0 ))s"
done
