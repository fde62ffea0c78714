"""Batched rollout evaluation of a policy on a suite: `python -m ecot_jax.rollout --seeds 50`.

    python -m ecot_jax.rollout                                   # latest checkpoint under runs/
    python -m ecot_jax.rollout --checkpoint runs/ecot --mode reason --split all --seeds 50
    python -m ecot_jax.rollout --policy expert --suite core      # the suite's ceiling
    python -m ecot_jax.rollout --policy expert-chunk --checkpoint runs/vla   # the ceiling of that
                                                                 # run's tokenizer and chunking
    python -m ecot_jax.rollout --policy noop                     # its floor

Protocol (PAPER.md): the same initial states for every policy, seeded by (task, seed, split);
`sim.settle_steps` no-op steps (gripper open); then repeatedly: render, decode (per mode:
`direct`, `reason`, `thinking:N`), VQ-decode the 7 codes into a 10-step chunk and execute all
of it; success as soon as the goal predicate holds (checked every control step, and sticky);
failure after `sim.max_steps` steps. All tasks x seeds of a scene run as one batch of
environments (in waves of `--batch` when given), with one jitted policy call per query.

Writes OUT/results.json (per split and task: successes and trials; per split: mean and
standard error; timing), OUT/results.md, and with `--video K` K annotated episodes. Each
finished wave goes to OUT/progress.jsonl as it ends; `--resume` continues an interrupted
evaluation from it, to the results an uninterrupted run gives (a finished one: nothing reruns;
more splits than before: only the new splits run). `--split` takes one split, `all`, or a
comma-separated list.

Timing terms: a *decision* is one policy query (for checkpoints, 7 action tokens and, in
reasoning mode, the reasoning before them); `decision_hz_batch1` is decisions per second for
one environment; `control_hz_batch1` multiplies it by the actions executed per decision (10).
`decisions_per_s_batched` counts environment-decisions per second of policy time over the
batched waves, leaving out each wave's first call (it compiles the policy's programs; the
time of those calls is `first_calls_s`); `control_hz_batched` multiplies it by the chunk.
The scripted expert (closed loop, one action per decision) has no batch-1 image latency.

Policies: `checkpoint` (a trained VLA), `noop` (the floor), `expert` (the scripted expert on
the simulator's privileged state, closed loop) and `expert-chunk`: at each decision the expert
plans its next `chunk` actions closed loop on a copy of the environment state (the state is a
value), the plan goes through the action tokenizer's encode and decode (a run's VQ or bins with
`--checkpoint`, a dataset's with `--data`, raw actions with neither), and the decoded chunk runs
open loop in the real environment, as a policy's would. Its success is the ceiling of any
policy under this protocol and tokenizer.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
from typing import Any, Optional

import jax
import numpy as np
import yaml
from tqdm import tqdm

from ecot_jax import recipes
from ecot_jax.cli import main_wrapper, make_parser, resolve_config
from ecot_jax.config import Config, parse_splits
from ecot_jax.errors import ConfigError, UserError
from ecot_jax.eval.harness import SceneRunner, run_episodes, scene_runners, scene_waves, wave_instructions
from ecot_jax.eval.journal import WaveJournal, journal_key
from ecot_jax.eval.policy import (POLICIES, STATE_POLICIES, CheckpointPolicy, NoopPolicy, expert_chunk_policy,
                                  make_policy, policy_timing, warm_policy)
from ecot_jax.eval.report import (EXPERT_BATCH1, SAMPLE_FILE, load_sample, merge_results, save_sample, split_summary,
                                  tally, write_results, write_videos)
from ecot_jax.parallel import device_name
from ecot_jax.runs import intact_checkpoint, latest_run, read_run_config, split_checkpoint
from ecot_jax.sim.tasks import get_suite, uses_pool
from ecot_jax.workers import SLOTS_ENV, CompileSlots, run_all, shared_device_env, task_groups

log = logging.getLogger("ecot_jax.rollout")


def evaluate(cfg: Config, policy_kind: str = "checkpoint", checkpoint: Optional[str] = None,
             out: Optional[str] = None, progress: bool = True, batch1_timing: bool = True,
             resume: bool | str = False, policy=None) -> dict:
    """Evaluate a policy on `cfg.sim.suite` per `cfg.eval`; writes results.json/md into `out`.

    Every finished wave is appended to `out`/progress.jsonl (`WaveJournal`); `resume=True`
    skips the waves that an interrupted evaluation of the same policy and settings finished,
    so its results equal an uninterrupted run's, and one that finished returns its results.json
    untouched; `resume="auto"` does so only if the journal's settings match (else it starts
    over: the sweep's re-runs). `policy`: an already restored `CheckpointPolicy` to evaluate
    (its current step), instead of restoring `checkpoint`. `batch1_timing=False` skips the batch-1
    latency measurement (and its decoder compilation): the parallel evaluation's workers other
    than the first."""
    t_setup = time.perf_counter()
    ev = cfg.eval
    try:
        splits = parse_splits(ev.split, "--split (eval.split)")
    except ConfigError as e:
        raise UserError(str(e)) from None
    if ev.workers < 1:
        raise UserError(f"eval.workers={ev.workers} must be >= 1")
    for name, v, lo in (("--seeds (eval.seeds)", ev.seeds, 1), ("--batch (eval.batch)", ev.batch, 0),
                        ("--video (eval.video)", ev.video, 0), ("eval.max_new_tokens", ev.max_new_tokens, 1)):
        if v < lo:
            raise UserError(f"{name}={v} must be >= {lo}" + (" (0 = a whole scene at once)" if "batch" in name else ""))
    if ev.temperature < 0:
        raise UserError(f"eval.temperature={ev.temperature} must be >= 0 (0 = greedy)")
    if ev.speculate < 0:
        raise UserError(f"eval.speculate={ev.speculate} must be >= 0 (0 = off; else drafted tokens per verify pass)")
    if ev.mode != "auto":
        recipes.parse_mode(ev.mode)  # a bad --mode is an error with every policy
    if policy_kind not in POLICIES:
        raise UserError(f"--policy {policy_kind!r}: valid policies are {', '.join(POLICIES)}")
    ckpt = None
    if policy_kind == "expert-chunk":
        ckpt = checkpoint
    if policy_kind == "checkpoint":
        ckpt = checkpoint or (policy.run_dir if policy is not None else latest_run())
        if ckpt is None:
            raise UserError("no checkpoint found under runs/: train first (python -m ecot_jax.train --recipe pretrain) "
                            "or pass --checkpoint DIR")
    suite = get_suite(cfg.sim.suite)
    try:
        suite.check_task_names(ev.tasks)
    except ConfigError as e:
        raise UserError(f"--tasks: {e}") from None
    wanted = set(ev.tasks) if ev.tasks else {t.name for t in suite.tasks}
    if ev.workers > 1 and policy is None:
        groups = task_groups([t for t in suite.tasks if t.name in wanted], ev.workers)
        if len(groups) > 1:
            if policy_kind == "expert-chunk":  # fit the dataset's tokenizer here once, not in each worker
                expert_chunk_policy(cfg, ckpt, cfg.data.path)
            if policy_kind == "checkpoint":  # a damaged run or step: one error or warning here, not one per worker
                ckpt = intact_checkpoint(ckpt)
            return _evaluate_parallel(cfg, groups, policy_kind, ckpt, out, batch1_timing, resume)
    ckpt_info: dict = {"checkpoint": None, "step": None, "recipe": None, "mode": None}
    policy = policy or make_policy(policy_kind, cfg, ckpt)
    if policy_kind == "checkpoint":
        # Evaluate in the image size and physics the policy was trained with.
        cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, image_size=policy.image_size))
        ckpt_info = {"checkpoint": policy.run_dir, "step": policy.step, "recipe": policy.recipe, "mode": policy.mode}
    elif policy_kind == "expert-chunk":
        ckpt_info = {"checkpoint": policy.source if ckpt else None, "step": None, "recipe": None, "mode": None,
                     "action_tokenizer": policy.codec.describe(), "tokenizer_source": policy.source}
        log.info("expert-chunk: %s%s", policy.codec.describe(), f" from {policy.source}" if policy.source else "")
    out = out or cfg.out or default_out(policy_kind, ckpt_info["checkpoint"])
    os.makedirs(out, exist_ok=True)
    seeds = np.arange(ev.seed_start, ev.seed_start + ev.seeds)
    t_start = time.perf_counter()
    results: dict[str, Any] = {"suite": suite.name, "policy": policy_kind, **ckpt_info,
                               "seeds": int(ev.seeds), "seed_start": int(ev.seed_start),
                               "device": device_name(), "xla_flags": os.environ.get("XLA_FLAGS", ""), "splits": {}}
    journal = WaveJournal(out, journal_key(cfg, results, wanted), resume)
    if journal.finished == list(splits) and os.path.exists(os.path.join(out, "results.json")):
        log.info("--resume: %s finished already (%s): nothing to evaluate", out, ", ".join(splits))
        journal.close()
        with open(os.path.join(out, "results.json")) as f:
            return json.load(f)
    total_decisions, total_policy_time, all_tokens, n_episodes, first_calls = 0, 0.0, [], 0, 0.0
    videos_left = ev.video
    video_records = []
    sample = None
    runners = scene_runners(suite.name, cfg.sim)  # one env + renderer (and its compilations) per scene,
    # for every split (and every later evaluation in this process: the curve tool's)
    scene_s: dict[str, float] = {}
    scene_ready_s: dict[str, float] = {}  # per scene: building it and its first wave's reset, until the first decision
    compile_wait_s: dict[str, float] = {}  # per scene: waiting for a compile slot (parallel workers)
    slots = _compile_slots(ev.compile_slots)
    for split in splits:
        per_task: dict[str, dict] = {}
        for scene in suite.scenes:
            waves = scene_waves(suite, scene, wanted, seeds, ev.batch)
            names = [t.name for t in suite.tasks_in_scene(scene)]
            todo = []
            for w in waves:  # those finished before an interruption count as recorded
                done = journal.done.get((split, scene, int(w[0])))
                if done is None:
                    todo.append(w)
                else:
                    tally(per_task, [names[int(i)] for i in w[1]], done)
            waves = todo
            if not waves:
                continue
            key = (scene, uses_pool(split))  # the perturb_distractors split's env holds the distractor pool
            if key not in runners:  # a new scene compiles: within a slot, until its first decision
                compile_wait_s[scene] = compile_wait_s.get(scene, 0.0) + slots.acquire()
            try:  # the slot goes back at the first decision (on_ready), or on any failure before it
                t_build = time.perf_counter()
                if key not in runners:
                    runners[key] = SceneRunner(suite.name, scene, cfg.sim, distractors=key[1])
                runner = runners[key]
                t_scene = time.perf_counter()
                bar = tqdm(total=sum(len(w[1]) for w in waves), desc=f"{split}:{scene}", disable=not progress,
                           dynamic_ncols=True)
                for w0, tix, sds in waves:
                    res = run_episodes(runner, policy, tix, sds, split, rng_seed=cfg.train.seed + w0,
                                       video=min(videos_left, len(tix)),
                                       on_chunk=lambda t, n: bar.set_postfix(step=f"{t}/{cfg.sim.max_steps}", solved=n),
                                       on_ready=slots.release)
                    if w0 == 0:
                        scene_ready_s[scene] = scene_ready_s.get(scene, 0.0) + t_scene - t_build + res["ready_s"]
                    tally(per_task, [runner.env.tasks[int(ti)].name for ti in tix], res["success"])
                    journal.add(split, scene, int(w0), res["success"])
                    total_decisions += res["timed_decisions"] * len(tix)
                    total_policy_time += res["policy_time"]
                    first_calls += res["first_call_s"]
                    sample = res["sample"] if sample is None else sample
                    all_tokens.append(res["tokens"])
                    n_episodes += len(tix)
                    if res["frames"] and videos_left > 0:
                        n = min(videos_left, res["frames"][0].shape[0])
                        video_records.append((split, scene, tix[:n], sds[:n], res, n, runner))
                        videos_left -= n
                    bar.update(len(tix))
                bar.close()
            finally:
                slots.release()
            # per scene: building it and its programs' compilation (first split), and its episodes
            scene_s[scene] = scene_s.get(scene, 0.0) + time.perf_counter() - t_build
        r = results["splits"][split] = split_summary(per_task)
        log.info("%s: success %.1f%% +/- %.1f (%d episodes)", split, 100 * r["mean"], 100 * r["stderr"], r["episodes"])
    wall = time.perf_counter() - t_start
    timing = {"wall_time_s": wall, "episodes": n_episodes, "episodes_per_min": 60 * n_episodes / max(wall, 1e-9),
              "setup_s": t_start - t_setup, "scene_s": scene_s, "scene_ready_s": scene_ready_s}
    if journal.resumed:
        timing["resumed_episodes"] = journal.resumed  # recorded before the interruption: not timed here
    if slots.active:
        timing["compile_slots"] = slots.n
        timing["compile_wait_s"] = compile_wait_s
    # Decision rates leave out each wave's first call (it may compile); first_calls_s is theirs.
    chunk = policy.chunk
    tokens = np.concatenate(all_tokens) if all_tokens else np.zeros(0)
    timing["actions_per_decision"] = chunk
    if sample is not None:
        save_sample(out, sample)
    else:  # a resumed evaluation whose waves all ran before: their saved sample
        sample = load_sample(out)
    if batch1_timing and not policy.uses_state:
        timing.update(policy_timing(policy, cfg, sample))
    elif batch1_timing:  # the experts read the simulator's state, not an image
        timing.update(EXPERT_BATCH1)
    timing["decisions_per_s_batched"] = total_decisions / max(total_policy_time, 1e-9)
    timing["control_hz_batched"] = timing["decisions_per_s_batched"] * chunk
    timing["generated_tokens_per_decision"] = float(tokens.mean()) if tokens.size else 0.0
    timing["first_calls_s"] = first_calls
    results["timing"] = timing
    write_results(out, results)
    for rec in video_records:
        write_videos(out, *rec, policy=policy)
    journal.finish(list(splits))
    log.info("results in %s", out)
    return results


def default_out(policy_kind: str, run_dir: Optional[str]) -> str:
    """Where an evaluation writes without --out: RUN/eval (a checkpoint), RUN/eval_expert_chunk
    (the ceiling of that run's tokenizer), else runs/eval_POLICY."""
    if run_dir:
        return os.path.join(run_dir, "eval" if policy_kind == "checkpoint" else f"eval_{policy_kind.replace('-', '_')}")
    return os.path.join("runs", f"eval_{policy_kind}")


class _Prewarm:
    """A parallel evaluation's parent, while its workers build their scenes: restores the
    checkpoint and compiles the workers' decoder programs once, into the persistent cache, so
    that each worker loads them rather than compiling them again (N workers compiled the same
    programs N times, on the CPU cores their scenes' physics needed). The policy is kept for
    the batch-1 timing afterwards. A failure here is logged and changes no result."""

    def __init__(self, cfg: Config, ckpt: str, suite, groups: list[list[str]]):
        self.cfg, self.ckpt, self.suite, self.groups = cfg, ckpt, suite, groups
        self.policy = None
        self.shapes: list[tuple[int, int]] = []
        self.seconds = 0.0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="prewarm", daemon=True)

    @staticmethod
    def wanted() -> bool:
        """Only with the persistent compilation cache on: without it nothing is shared."""

        return bool(jax.config.jax_compilation_cache_dir)

    def _run(self) -> None:
        t0 = time.perf_counter()
        try:
            ev = self.cfg.eval
            self.policy = CheckpointPolicy(self.ckpt, mode=None if ev.mode == "auto" else ev.mode,
                                           max_new_tokens=ev.max_new_tokens, temperature=ev.temperature,
                                           speculate=ev.speculate)
            waves = [w for g in self.groups for w in wave_instructions(self.suite, g, ev.seeds, ev.batch)]
            self.shapes = warm_policy(self.policy, waves, self.stop)
        except Exception as e:  # the workers compile for themselves
            log.warning("compiling the policy ahead of the workers failed (%s: %s)", type(e).__name__, e)
        self.seconds = time.perf_counter() - t0
        log.info("policy programs compiled ahead of the workers: %s in %.1f s",
                 ", ".join(f"batch {b} x prefix {p}" for b, p in self.shapes) or "none", self.seconds)

    def start(self) -> "_Prewarm":
        self.thread.start()
        return self

    def finish(self) -> None:
        self.stop.set()
        self.thread.join()


def _evaluate_parallel(cfg: Config, groups: list[list[str]], policy_kind: str, ckpt: Optional[str],
                       out: Optional[str], batch1_timing: bool = True, resume: bool | str = False) -> dict:
    """Evaluate scene groups in separate processes (sharing the device) and merge their results.

    Each worker compiles its scenes' programs on its own CPU core, which is what dominates a
    many-scene evaluation's wall time; the episodes, seeds and per-episode results are the
    same as in one process (each scene's waves are seeded by the scene's own wave offsets).
    The batch-1 latency is measured here once the workers are done, with the device to itself
    (a worker measuring it would share the device with the others' episodes); `wall_time_s`
    is the episodes' time and `batch1_timing_s` that measurement's."""

    out = out or cfg.out or default_out(policy_kind, split_checkpoint(ckpt)[0] if ckpt else None)
    parts_dir = os.path.join(out, ".parts")
    os.makedirs(parts_dir, exist_ok=True)
    t0 = time.perf_counter()
    parts, cmds = [], []
    for k, names in enumerate(groups):
        d = cfg.to_dict()
        d["eval"].update(workers=1, tasks=list(names), video=cfg.eval.video if k == 0 else 0)
        d["out"] = None
        cfg_path = os.path.join(parts_dir, f"k{k:02d}.yaml")
        with open(cfg_path, "w") as f:
            yaml.safe_dump(d, f, sort_keys=False)
        parts.append(os.path.join(parts_dir, f"k{k:02d}"))
        cmds.append([sys.executable, "-m", "ecot_jax.rollout", "--config", cfg_path, "--policy", policy_kind,
                     "--out", parts[-1], "--no-batch1-timing"] + (["--checkpoint", ckpt] if ckpt else [])
                    + ({True: ["--resume"], "auto": ["--resume-if-same"]}.get(resume, [])))
        log.info("worker %d: %d tasks -> %s", k, len(names), parts[-1])
    prewarm = None
    if policy_kind == "checkpoint" and cfg.eval.prewarm and _Prewarm.wanted():
        # this process now uses the device beside its workers: it must not take 75% of it
        # (JAX reads the setting when the device is first used, which is in the prewarm)
        os.environ.update(shared_device_env())
        prewarm = _Prewarm(cfg, ckpt, get_suite(cfg.sim.suite), groups)

    slot_dir = os.path.join(parts_dir, "slots")  # the workers' compile slots (eval.compile_slots)
    os.makedirs(slot_dir, exist_ok=True)
    before = [_read_bytes(os.path.join(part, "results.json")) for part in parts] if resume else None
    failed = run_all(cmds, stdout=subprocess.DEVNULL, on_start=prewarm.start if prewarm else None,
                     env=dict(os.environ, **{SLOTS_ENV: slot_dir}))
    wall = time.perf_counter() - t0
    if prewarm is not None:
        prewarm.finish()
    if failed:
        raise UserError("evaluation worker(s) failed: " + "; ".join(failed))
    final = os.path.join(out, "results.json")
    if before is not None and None not in before and os.path.exists(final) and before == [
            _read_bytes(os.path.join(part, "results.json")) for part in parts]:
        # every worker's part had finished already (each returned its results untouched)
        log.info("--resume: %s finished already: nothing to evaluate", out)
        shutil.rmtree(slot_dir, ignore_errors=True)
        with open(final) as f:
            return json.load(f)
    parts_res = []
    for part in parts:
        with open(os.path.join(part, "results.json")) as f:
            parts_res.append(json.load(f))
    results = merge_results(parts_res, wall=wall)
    if prewarm is not None:
        results["timing"]["prewarm_s"] = prewarm.seconds
        results["timing"]["prewarm_shapes"] = [list(s) for s in prewarm.shapes]
    sample = os.path.join(parts[0], SAMPLE_FILE)
    if os.path.exists(sample):
        os.replace(sample, os.path.join(out, SAMPLE_FILE))
    write_results(out, results)
    if batch1_timing:
        results = add_batch1_timing(out, cfg, policy_kind=policy_kind,
                                    policy=prewarm.policy if prewarm is not None else None)
    vsrc = os.path.join(parts[0], "videos")  # worker 0's videos
    if os.path.isdir(vsrc):
        vdst = os.path.join(out, "videos")
        shutil.rmtree(vdst, ignore_errors=True)
        os.replace(vsrc, vdst)
    # the parts' journals and results stay (small), so that --resume of this finished evaluation
    # reruns nothing; the next evaluation without --resume replaces them
    shutil.rmtree(slot_dir, ignore_errors=True)
    log.info("results of %d workers in %s", len(parts), out)
    return results


def _read_bytes(path: str) -> Optional[bytes]:
    try:
        with open(path, "rb") as f:
            return f.read()
    except FileNotFoundError:
        return None


def _compile_slots(n: int):
    """A parallel evaluation worker's compile slots (workers.CompileSlots; inactive elsewhere).
    n = eval.compile_slots; 0 = auto: a quarter of the CPU cores (at least 2) on an accelerator,
    none on the CPU, where the stepping scenes need the cores that compiling would take."""

    if n <= 0:
        n = 0 if jax.default_backend() == "cpu" else max(2, (os.cpu_count() or 8) // 4)
    return CompileSlots.from_env(n)


def add_batch1_timing(out: str, cfg: Config, policy_kind: str = "checkpoint", policy=None) -> dict:
    """Measure the batch-1 decision latency of the evaluation in `out` (its results.json names
    the checkpoint, step and mode) on its saved sample, and add it to results.json/md.

    For evaluations that ran beside other work on the device (parallel workers, a sweep's
    training): run it when the device is otherwise idle. `policy`: that checkpoint's policy,
    already restored (else it is restored here)."""
    with open(os.path.join(out, "results.json")) as f:
        results = json.load(f)
    t0 = time.perf_counter()
    if policy_kind in STATE_POLICIES:
        results["timing"].update(EXPERT_BATCH1)
    else:
        if policy_kind == "noop":
            policy = NoopPolicy()
        elif policy is None:
            policy = CheckpointPolicy(results["checkpoint"], mode=results.get("mode"), step=results.get("step"),
                                      max_new_tokens=cfg.eval.max_new_tokens, temperature=cfg.eval.temperature,
                                      speculate=cfg.eval.speculate)
        results["timing"].update(policy_timing(policy, cfg, load_sample(out)))
        results["timing"]["batch1_timing_s"] = time.perf_counter() - t0
    write_results(out, results)
    return results


# ----------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------


def build_parser():
    p = make_parser("python -m ecot_jax.rollout", "Evaluate a policy with batched MJX rollouts.")
    p.add_argument("--checkpoint", default=None, metavar="DIR",
                   help="training output or checkpoint dir (default: the latest under runs/)")
    p.add_argument("--suite", default=None, help="task suite (default: the checkpoint's sim.suite, else sim.suite)")
    p.add_argument("--seeds", type=int, default=None, help="trials per task (default eval.seeds = 50)")
    p.add_argument("--seed-start", type=int, default=None, help="first seed (default 0)")
    p.add_argument("--split", default=None,
                   help="standard | perturb | perturb_distractors | all, or a comma-separated list (standard,perturb)")
    p.add_argument("--tasks", nargs="+", default=None, metavar="TASK", help="task names (default: all)")
    p.add_argument("--mode", default=None, help="direct | reason | thinking:N (default: the recipe's own)")
    p.add_argument("--policy", default="checkpoint", choices=POLICIES,
                   help="checkpoint (default), expert (closed loop), expert-chunk (the expert's plan through the "
                        "action tokenizer of --checkpoint or --data, open loop: the ceiling), noop")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="expert-chunk: the dataset whose action tokenizer (tokenizer.*) to use")
    p.add_argument("--batch", type=int, default=None, help="environments per wave (default: a whole scene)")
    p.add_argument("--video", type=int, default=None, metavar="K", help="write K annotated episodes as GIFs")
    p.add_argument("--workers", type=int, default=None,
                   help="processes to spread the scenes over (default eval.workers = 1)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted evaluation in --out: skip the waves its progress.jsonl records")
    p.add_argument("--no-batch1-timing", action="store_true", help=argparse.SUPPRESS)  # parallel workers 1..N-1
    # a sweep's parallel workers: resume a journal of the same settings, else start over
    p.add_argument("--resume-if-same", action="store_true", help=argparse.SUPPRESS)
    return p


@main_wrapper
def main(argv=None):
    args = build_parser().parse_args(argv)
    extra = []
    for flag, key in ((args.suite, "sim.suite"), (args.seeds, "eval.seeds"), (args.seed_start, "eval.seed_start"),
                      (args.split, "eval.split"), (args.mode, "eval.mode"), (args.batch, "eval.batch"),
                      (args.video, "eval.video"), (args.workers, "eval.workers")):
        if flag is not None:
            extra.append(f"{key}={flag}")
    if args.tasks:
        extra.append("eval.tasks=[" + ", ".join(json.dumps(t) for t in args.tasks) + "]")
    if args.data is not None:
        if args.policy != "expert-chunk":
            raise UserError(f"--data is for --policy expert-chunk (its action tokenizer), not --policy {args.policy}")
        if args.checkpoint is not None:
            raise UserError("--policy expert-chunk takes the tokenizer of --checkpoint RUN or of --data DIR, not both")
        extra.append(f"data.path={json.dumps(os.path.abspath(args.data))}")
    if args.policy in ("checkpoint", "expert-chunk"):
        if args.policy == "checkpoint":
            args.checkpoint = args.checkpoint or latest_run()
        if args.checkpoint is not None:
            run_dir = split_checkpoint(args.checkpoint)[0]
            cfg_file = os.path.join(run_dir, "assets", "config.yaml")
            if args.config is None and os.path.exists(cfg_file):
                read_run_config(run_dir, f"--checkpoint {args.checkpoint}")  # a damaged one: RunError naming it
                args.config = cfg_file
    # with no checkpoint to evaluate, `evaluate` names a bad argument, then the missing run
    cfg = resolve_config(args, extra, echo=args.policy != "checkpoint" or args.checkpoint is not None)
    out = args.out
    if out is None:
        cfg = cfg.replace(out=None)
    results = evaluate(cfg, policy_kind=args.policy, checkpoint=args.checkpoint, out=out,
                       batch1_timing=not args.no_batch1_timing,
                       resume="auto" if args.resume_if_same and not args.resume else args.resume)
    for split, r in results["splits"].items():
        print(f"{split:12s} success {100 * r['mean']:5.1f}% +/- {100 * r['stderr']:.1f}  ({r['episodes']} episodes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
