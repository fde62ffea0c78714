#!/usr/bin/env bash
# Run tools/gpu_session.sh stages detached from the device tool's call, so that one pipeline can
# outlive the 10-minute limit of a command: the first call copies the tree to /tmp/ecot_work and
# starts the stages in a new process session (setsid); that call and every later one on the same
# warm machine wait up to $WAIT seconds, then copy a snapshot of what the pipeline has written so
# far (results.tgz, summary.txt, daemon.log) to $OUT. Keep WAIT short enough (a few minutes) that
# a machine taken back mid-call loses little: each call's snapshot is all that survives it.
#
#   OUT=$OUT bash tools/gpu_daemon.sh env simstove gen sweep rolld rollr   # start, wait
#   OUT=$OUT bash tools/gpu_daemon.sh                                        # wait, snapshot
#
# Everything the stages write lives under $PERSIST (default /tmp/ecot_persist): out/ (what
# gpu_session.sh packs), the sweep's runs (out/sweep_runs), XLA's compilation cache (cache/).
set -u
OUT=${OUT:?set OUT}
P=${PERSIST:-/tmp/ecot_persist}
WAIT=${WAIT:-180}  # session 12: an H100 taken back 5 min into a 540-s call returned nothing
if [ ! -f "$P/started" ]; then
  [ $# -gt 0 ] || { echo "no pipeline running and no stages given"; exit 2; }
  mkdir -p "$P/out"
  rm -rf /tmp/ecot_work && cp -r . /tmp/ecot_work
  date +%s > "$P/started"
  # detached, a stage is not bound by one remote command's 10 minutes: roomier stage limits
  # (the quick sweep needs 15-20 minutes or more, a reasoning-mode 4,500-episode rollout up to 15)
  export T_GEN=${T_GEN:-600} T_SWEEP=${T_SWEEP:-1800} T_ROLLOUT=${T_ROLLOUT:-1080} T_TRAIN=${T_TRAIN:-600}
  (cd /tmp/ecot_work && OUT="$P/out" ECOT_CACHE="$P/cache" SWEEP_OUT="$P/out/sweep_runs" \
     setsid nohup bash -c 'bash tools/gpu_session.sh "$@"; touch "'"$P"'/done"' _ "$@" \
     > "$P/daemon.log" 2>&1 < /dev/null &)
  echo "started: $*"
fi
t0=$(date +%s)
while [ ! -f "$P/done" ] && [ $(( $(date +%s) - t0 )) -lt "$WAIT" ]; do sleep 5; done
# a fresh snapshot of everything written so far (not only the finished stages): a machine can be
# taken back mid-pipeline, and then only what earlier calls brought back survives
. "$(dirname "$0")/gpu_pack.sh"
pack_results "$P/out" "$OUT/results.tgz"
cp "$P/out/summary.txt" "$P/daemon.log" "$OUT"/ 2>/dev/null
echo "----- $(( $(date +%s) - $(cat "$P/started") )) s since the start"
grep -v -E "cpu_aot_loader|pjrt_executable|warp" "$P/daemon.log" | tail -n 40
if [ -f "$P/done" ]; then echo "PIPELINE DONE"; else echo "PIPELINE RUNNING"; fi
