#!/usr/bin/env bash
# GPU measurements in bounded stages; each stage writes logs and JSON under $OUT/<stage>/, and
# everything is also packed into $OUT/results.tgz (the device tool returns at most 8 files).
#
#   OUT=/tmp/out bash tools/gpu_session.sh env check bench       # stages run in the order given
#
# Stages:
#   env     versions and the card
#   check   libero90 expert check: 50 seeds x 3 splits, scenes over $WORKERS processes
#   sim     tools/bench_sim.py, core scene, batch 1024 and 8192
#   render  tools/bench_render.py, 1024 envs at 64x64 and 128x128
#   decode  tools/bench_decode.py --presets minivla
#   decodecb  full reasoning at batch 1 (minivla), default flags against XLA command buffers
#   pack    tools/bench_packing.py: packed against unpacked rows (small at batch 64, minivla at 32)
#   train   tools/bench_train.py --presets minivla (MFU)
#   simx    the sim benchmark at 5 substeps (physics_dt 0.01)
#   simstove the sim benchmark on the smallest core scene (kitchen_stove) at batch 8192
#   simprof a profile of the sim step (top kernels)
#   simcomp tools/bench_compile.py: a libero90 scene's build, trace, compile and first run, cold (batch 256)
#   simcb   XLA's command buffers (CUDA graphs) against the launch-bound MJX step of one libero90
#           scene at a rollout's batch (256); SIMCB_VARIANTS picks (default "default cb"; also
#           cbunroll: the same with unrolled loops, noautotune: compile time without autotuning).
#           Later rollout stages (rolld, rollr, rolldw) run under the fastest command-buffer
#           flags if they beat the default by >= 15% ($SIM_FLAGS)
#   trainx  minivla MFU at batch 64: the preset (save_dots_attn, cuDNN attention) with a profile
#           (top kernels); `dots`: remat save_dots (attention recomputed in the backward);
#           Triton for every GEMM (XLA may then fuse the elementwise work around a GEMM into it);
#           the layers unrolled (no scan: no stacked-activation copies); TRAINX picks them
#           (default "base triton unrolled")
#   embed   tools/bench_embed.py: the embedding gradient under repeated ids, plain scatter-add
#           against embed_lookup's (thinking tokens and padding repeat one id)
#   gen     demonstrations for experiments/libero90_gpu_quick.yaml (tools/gpu_sweep.sh gen)
#   trainrec  small-model step time on real batches of that data (after gen): vla, ecot, thinking,
#           and a profile of thinking's step
#   checkgen  check and gen side by side
#   sweep   experiments/libero90_gpu_quick.yaml (tools/gpu_sweep.sh sweep)
#   rollout 4,500-episode rollouts of the sweep's vla (direct) and ecot (reason) checkpoints
#   rolld / rollr  the same, direct (vla) only / reason (ecot) only, each with its own time limit
#   rolldw  rolld again, its programs now in the compilation cache (a second evaluation's cost;
#           prints whether its results equal rolld's)
#   rolln   the 4,500 episodes of rolld with the no-op policy (no gen or training first): the
#           scenes' compilation, stepping and rendering, the policy's decoding left out
#   rolld20 rolld with all 20 scenes compiling at once (eval.compile_slots=20, as before session
#           13), in a compilation cache of its own (cold, like rolld's first run): the same-card
#           baseline for the compile slots; after rolld, it prints whether its results equal rolld's
#   study   experiments/libero90_study.yaml (STUDY_FILE), all nine columns: the finished work that
#           earlier machines brought back ($STUDY_STATE, default
#           experiments/results/libero90_study/carried.tgz, merged by tools/gpu_carry.py) is put
#           back first and skipped; a column whose evaluation was cut off resumes from its
#           journal, its run trained again (deterministic XLA ops: the same weights on the same
#           card type). The report goes to $OUT/study. Time limit T_STUDY (default 3600 s)
#   pgen / pceil / ptrain / peval / pcurve  issue 31's GPU part (tools/gpu_policy.sh): libero90
#           with 50 demonstrations per task, the expert-chunk ceiling, a `small` vla with held-out
#           teacher-forced accuracy, its success (P_STEPS training steps, default 20000)
# Per-stage time limits (seconds) come from T_<STAGE> (defaults below). XLA's compilation cache
# lives in $ECOT_CACHE (default ./.gpucache), so a later call on the same machine reuses it.
set -u
OUT=${OUT:-/tmp/ecot_gpu}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export ECOT_CACHE=${ECOT_CACHE:-$PWD/.gpucache}
WORKERS=${WORKERS:-8}
T_CHECK=${T_CHECK:-330} T_SIM=${T_SIM:-110} T_RENDER=${T_RENDER:-90}
T_DECODE=${T_DECODE:-150} T_TRAIN=${T_TRAIN:-150} T_GEN=${T_GEN:-330} T_SWEEP=${T_SWEEP:-540}
T_ROLLOUT=${T_ROLLOUT:-540}
SUMMARY="$OUT/summary.txt"

. "$(dirname "$0")/gpu_pack.sh"
pack() { pack_results "$OUT" "$OUT/results.tgz"; }
trap pack EXIT

run() {  # dir seconds cmd...
  local d=$1 secs=$2; shift 2
  mkdir -p "$OUT/$d"
  echo "=== $d: $*" | tee -a "$SUMMARY"
  local t0=$(date +%s)
  timeout --signal=INT --kill-after=15 "$secs" "$@" > "$OUT/$d/log.txt" 2>&1
  local rc=$?
  echo "=== $d rc=$rc $(( $(date +%s) - t0 ))s" | tee -a "$SUMMARY"
  grep -v -E "cpu_aot_loader|pjrt_executable|warp" "$OUT/$d/log.txt" | tail -n 25
  pack
  return $rc
}

stage_env() {
  mkdir -p "$OUT/env"
  { nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
    python3 -c "import jax, flax, optax, orbax.checkpoint as oc, mujoco, mujoco.mjx as mjx, numpy;
print('jax', jax.__version__, 'flax', flax.__version__, 'optax', optax.__version__, 'mujoco', mujoco.__version__,
      'numpy', numpy.__version__, jax.devices())"
    git log -1 --format='commit %H %s' 2>/dev/null; } | tee "$OUT/env/versions.txt" | tee -a "$SUMMARY"
}

stage_check() {
  # to continue a check across calls, carry the last call's JSON and name it in CHECK_JSON
  mkdir -p "$OUT/check"
  if [ -n "${CHECK_JSON:-}" ] && [ -f "$CHECK_JSON" ]; then cp "$CHECK_JSON" "$OUT/check/libero90_50seeds.json"; fi
  run check "$T_CHECK" python3 -m ecot_jax.sim.check --suite libero90 --seeds 50 --split all \
    --workers "$WORKERS" --json "$OUT/check/libero90_50seeds.json" --resume
}

stage_sim() {
  run sim "$T_SIM" python3 tools/bench_sim.py --suite core --scene kitchen_table --batch 1024 8192 \
    --steps 20 --json "$OUT/sim/sim.json"
}

stage_render() {
  run render "$T_RENDER" python3 tools/bench_render.py --scene kitchen_table --batch 1024 --size 64 128 \
    --json "$OUT/render/render.json"
}

stage_decode() {
  run decode "$T_DECODE" python3 tools/bench_decode.py --presets minivla --thinking 100 --batches 256 \
    --out "$OUT/decode/decode.json"
}

# full reasoning at batch 1 (`minivla`, issue 34's >= 6 decisions/s): the default flags against the
# whole decode loop as CUDA graphs (XLA command buffers, WHILE and CONDITIONAL included)
stage_decodecb() {
  local b="python3 tools/bench_decode.py --presets minivla --thinking '' --batches 1 --reasoning-tokens 300 --repeats 3"
  run decodecb "${T_DECODECB:-300}" bash -c "echo '## default'; $b --out $OUT/decodecb/default.json; \
    echo '## cb'; XLA_FLAGS='$CB' $b --out $OUT/decodecb/cb.json; \
    echo '## speculative, k=4 (drafts 100%, 80%, 0% right)'; $b --speculate 4 --draft-match 1,0.8,0 \
    --out $OUT/decodecb/spec4.json"
}
# sequence packing (issue 34) on the card: packed against unpacked rows, `small` at batch 64 (the
# study's shape) and `minivla` at batch 32, padding, samples/s and tokens/s per recipe
stage_pack() {
  run pack "${T_PACK:-420}" bash -c "python3 tools/bench_packing.py --preset small --batch 64 --steps 10 --rounds 2 \
      --json $OUT/pack/small.json; python3 tools/bench_packing.py --preset minivla --batch 32 --recipes dropout ecot \
      --steps 6 --rounds 2 --json $OUT/pack/minivla.json"
}
# reasoning-mode decoding of the `small` policy at rollout batches, whole cache vs growing segments
stage_decseg() {
  run decseg "$T_DECODE" python3 tools/bench_decode.py --presets small --thinking "" --batches 256,512 \
    --batched-reasoning --reasoning-tokens 300 --kv-segment 128,0,64 --out "$OUT/decseg/decseg.json"
}

stage_train() {
  run train "$T_TRAIN" python3 tools/bench_train.py --presets minivla --batch 32 64 --seq 256 --image-size 224 \
    --steps 6 --json "$OUT/train/train.json"
}

# variants to try against the sim and MFU goals (issues 3 and 9)
stage_simx() {
  run simx "$T_SIM" python3 tools/bench_sim.py --suite core --scene kitchen_table --batch 8192 32768 \
    --steps 20 --physics-dt 0.01 --json "$OUT/simx/sim_dt01.json"
}
# one scene's time to its first decision in a rollout, in parts (build, trace and lower,
# XLA compile, one run; the chunk program and the renderer), cold, at a rollout's batch
stage_simcomp() {
  run simcomp "${T_SIMCOMP:-240}" python3 tools/bench_compile.py --suite libero90 --scene kitchen_scene1 living_room_scene2 \
    --batch 256 --json "$OUT/simcomp/compile.json"
}
stage_simstove() {
  run simstove "$T_SIM" python3 tools/bench_sim.py --suite core --scene kitchen_stove --batch 8192 --steps 20 \
    --json "$OUT/simstove/sim_stove.json"
}
stage_simprof() {
  run simprof "$T_SIM" python3 tools/bench_sim.py --suite core --scene kitchen_table --batch 8192 --steps 4 \
    --profile "$OUT/simprof/prof"
}
CB="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1"
declare -A SIMCB=([default]="" [cb]="$CB" [cbunroll]="$CB --xla_gpu_command_buffer_unroll_loops=true"
                  [noautotune]="--xla_gpu_autotune_level=0")
stage_simcb() {
  local b="python3 tools/bench_sim.py --suite libero90 --scene kitchen_scene1 --batch 256 --steps 20"
  local cmds="" v
  for v in ${SIMCB_VARIANTS:-default cb}; do
    cmds+="echo '## $v: ${SIMCB[$v]}'; XLA_FLAGS='${SIMCB[$v]}' $b --json $OUT/simcb/$v.json; "
  done
  run simcb "$T_SIM" bash -c "$cmds"
  # the fastest command-buffer variant's flags (as its JSON recorded them) for the rollout
  # stages, if >= 15% faster than the default
  SIM_FLAGS=$(python3 - "$OUT/simcb" <<'PY'
import json, os, sys
r = {}
for v in ("default", "cb", "cbunroll"):
    try:
        j = json.load(open(os.path.join(sys.argv[1], v + ".json")))
        r[v] = (j["rows"][0]["control_steps_per_s"], j["xla_flags"])
    except (OSError, KeyError, IndexError, ValueError):
        pass
best = max((v for v in r if v != "default"), key=lambda v: r[v][0], default=None)
if "default" in r and best and r[best][0] >= 1.15 * r["default"][0]:
    print(r[best][1])
PY
)
  export SIM_FLAGS
  echo "=== simcb: rollouts run with XLA_FLAGS='${SIM_FLAGS}'" | tee -a "$SUMMARY"
}

stage_trainx() {  # the variants named in TRAINX, in order (base: the preset, save_dots_attn)
  local b="python3 tools/bench_train.py --presets minivla --seq 256 --image-size 224 --steps 6 --batch 64"
  local cmds="" v
  for v in ${TRAINX:-base triton unrolled}; do
    case "$v" in
      base) cmds+="$b --profile $OUT/trainx/prof --json $OUT/trainx/b64.json; " ;;
      dots) cmds+="$b --remat save_dots --json $OUT/trainx/b64_save_dots.json; " ;;
      triton) cmds+="$b --xla-flags=--xla_gpu_triton_gemm_any=true --json $OUT/trainx/b64_triton_any.json; " ;;
      unrolled) cmds+="$b --set model.scan_layers=false --json $OUT/trainx/b64_unrolled.json; " ;;
      *) echo "unknown trainx variant $v" ;;
    esac
  done
  run trainx "$T_TRAIN" bash -c "$cmds"
}

# real batches of the quick sweep's data (after gen), alone on the card: vla, ecot and thinking at
# the sweep's shapes (thinking trained ~5x slower per step than ecot in session 7, before
# embed_lookup: this checks the fix; the profile shows what remains)
stage_trainrec() {
  local b="python3 tools/bench_train.py --presets small --batch 64 --seq 512 --image-size 128 --steps 20 \
    --data data/libero90_quick --set recipe.max_len=512 --set recipe.buckets=[128,256,512]"
  run trainrec "$T_TRAIN" bash -c "for r in vla ecot thinking; do $b --recipe \$r --json $OUT/trainrec/\$r.json; done; \
    $b --recipe thinking --profile $OUT/trainrec/prof_thinking --steps 4"
}

stage_embed() {
  run embed "$T_TRAIN" python3 tools/bench_embed.py --batch 64 --length 512 --width 384 --repeat 200 \
    --json "$OUT/embed/embed.json"
}

stage_gen() { run gen "$T_GEN" bash tools/gpu_sweep.sh "$OUT/gen" gen; }
stage_sweep() { run sweep "$T_SWEEP" bash tools/gpu_sweep.sh "$OUT/sweep" sweep; }
stage_rollout() { run rollout "$T_ROLLOUT" bash tools/gpu_sweep.sh "$OUT/rollout" rollout; }
# one gpu_sweep.sh rollout part, under simcb's pick ($SIM_FLAGS) when it ran and found one
roll_stage() { XLA_FLAGS="${SIM_FLAGS:-${XLA_FLAGS:-}}" run "$1" "$T_ROLLOUT" bash tools/gpu_sweep.sh "$OUT/rollout" "$1"; }
stage_rolld() { roll_stage rolld; }
stage_rolldw() { roll_stage rolldw; }
stage_rolld20() { roll_stage rolld20; }
stage_rollr() { roll_stage rollr; }
stage_rolln() { roll_stage rolln; }
stage_pgen() { run pgen "${T_PGEN:-600}" bash tools/gpu_policy.sh "$OUT/policy" gen; }
stage_pceil() { run pceil "${T_PCEIL:-420}" bash tools/gpu_policy.sh "$OUT/policy" ceil; }
stage_ptrain() { run ptrain "${T_PTRAIN:-720}" bash tools/gpu_policy.sh "$OUT/policy" train; }
stage_peval() { run peval "${T_PEVAL:-420}" bash tools/gpu_policy.sh "$OUT/policy" eval; }
stage_pcurve() { run pcurve "${T_PCURVE:-900}" bash tools/gpu_policy.sh "$OUT/policy" curve; }
stage_study() {
  local Y=${STUDY_FILE:-experiments/libero90_study.yaml} ST=${STUDY_STATE:-experiments/results/libero90_study/carried.tgz}
  local S=${SWEEP_OUT:-runs/sweeps}/libero90_study det="--xla_gpu_exclude_nondeterministic_ops=true"
  mkdir -p "$S" "$OUT/study"
  if [ -f "$ST" ]; then  # the earlier machines' work, where this machine has not gone further
    local tmp; tmp=$(mktemp -d) && tar xzf "$ST" -C "$tmp" && cp -rn "$tmp/sweep_runs/." "$S/" && rm -rf "$tmp"
    echo "=== study: carried over: $(ls "$S/runs" 2>/dev/null | tr '\n' ' ')" | tee -a "$SUMMARY"
  fi
  # deterministic ops where this XLA knows the flag (an unknown flag aborts every program)
  XLA_FLAGS="${XLA_FLAGS:-} $det" python3 -c "import jax; jax.numpy.ones(2).block_until_ready()" 2>/dev/null || det=""
  XLA_FLAGS="${SIM_FLAGS:-${XLA_FLAGS:-}} $det" run study "${T_STUDY:-3600}" python3 -m ecot_jax.sweep "$Y" --out "$S" \
    --results-md "$OUT/study/RESULTS_section.md"
  cp "$S"/report.md "$S"/report.csv "$S"/report.png "$OUT/study/" 2>/dev/null
}
# check and gen side by side (both mostly compile on the CPU cores; neither is a timing)
stage_checkgen() {
  stage_check & local a=$!
  stage_gen & local b=$!
  wait $a $b
}

for s in "$@"; do
  case "$s" in
    env|embed|check|sim|simcb|simcomp|simx|simstove|simprof|render|decode|decseg|train|trainx|trainrec|gen|sweep|rollout|rolld|rolldw|rolld20|rollr|rolln|checkgen|pgen|pceil|ptrain|peval|pcurve|study|decodecb|pack) "stage_$s" ;;
    *) echo "unknown stage $s" ;;
  esac
done
echo "----- summary"; cat "$SUMMARY"
