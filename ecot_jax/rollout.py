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
import glob
import json
import logging
import math
import os
import time
from typing import Any, Callable, Optional

import numpy as np

from ecot_jax.errors import UserError

from ecot_jax.cli import main_wrapper, make_parser, resolve_config
from ecot_jax.config import Config, ConfigError, parse_splits
from ecot_jax.fsutil import atomic_write_text

log = logging.getLogger("ecot_jax.rollout")

NOOP_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], np.float32)
EXPERT_FRAME_EVERY = 10  # control steps between video frames of the expert (a policy's: its chunk)


# ----------------------------------------------------------------------------------------
# Policies: (images u8[B,H,W,3], instructions list[str], rng) -> (actions f32[B,K,7], info)
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class PolicyOutput:
    actions: np.ndarray  # f32[B, K, 7] in [-1, 1]
    info: dict  # e.g. {"texts": [...], "tokens": int[B]}


class NoopPolicy:
    """Sends the no-op action: the suite's floor."""

    name = "noop"
    chunk = 10
    uses_state = False

    def __call__(self, images, instructions, rng) -> PolicyOutput:
        b = images.shape[0]
        return PolicyOutput(np.broadcast_to(NOOP_ACTION, (b, self.chunk, 7)).copy(), {"tokens": np.zeros(b, np.int32)})


def round_batch(n: int) -> int:
    """The smallest 2^k or 3 * 2^(k-1) that holds n rows (1, 2, 3, 4, 6, 8, 12, 16, 24, ...)."""
    p = 2 ** math.ceil(math.log2(max(n, 1)))
    return p * 3 // 4 if p >= 4 and p * 3 // 4 >= n else p


class ExpertPolicy:
    """The scripted expert on the simulator's privileged state, closed loop (one action per
    decision, no noise): the suite's ceiling. A state policy: `start(runner, state)` gives the
    wave's planner state, `act_state(runner, carry, state, rng) -> (carry, PolicyOutput)`."""

    name = "expert"
    chunk = 1
    uses_state = True

    def start(self, runner: "SceneRunner", state):
        return runner.get_expert().init(state)

    def act_state(self, runner: "SceneRunner", carry, state, rng):
        carry, action, _ = runner.get_expert().act(carry, state, rng)
        return carry, PolicyOutput(action[:, None, :], {})


class ExpertChunkPolicy(ExpertPolicy):
    """The ceiling of a policy that predicts the expert's action tokens perfectly: the expert
    plans `codec.chunk` actions closed loop on a copy of the state, the plan is encoded and
    decoded by the action tokenizer (`codec`), and the decoded chunk is executed open loop. The
    expert's own state (its op and timer) follows its plan."""

    name = "expert-chunk"

    def __init__(self, codec, source: Optional[str] = None):
        import jax

        self.codec = codec
        self.chunk = int(codec.chunk)
        self.source = source  # the run or dataset the tokenizer came from (None: raw actions)
        self._roundtrip = jax.jit(codec.roundtrip)

    def act_state(self, runner: "SceneRunner", carry, state, rng):
        carry, planned = runner.plan(carry, state, rng, self.chunk)
        return carry, PolicyOutput(self._roundtrip(planned), {})


def expert_chunk_policy(cfg: Config, checkpoint: Optional[str] = None,
                        data_dir: Optional[str] = None) -> ExpertChunkPolicy:
    """The expert-chunk policy with the action tokenizer of a training run (`checkpoint`), of a
    dataset under `cfg.tokenizer` (`data_dir`: fitted there if missing, as training would),
    or none (raw chunks of `cfg.data.chunk` actions)."""
    from ecot_jax.tokenize.codec import ActionCodec

    if checkpoint is not None:
        run_dir, _ = _split_checkpoint(checkpoint)
        codec = load_run_tokenizers(run_dir, checkpoint)[3]
        return ExpertChunkPolicy(codec, source=run_dir)
    if data_dir is None:
        log.info("expert-chunk with neither --checkpoint nor --data: raw chunks of %d actions (no tokenizer)",
                 cfg.data.chunk)
        return ExpertChunkPolicy(ActionCodec.raw(cfg.data.chunk))
    from ecot_jax.data.store import open_dataset
    from ecot_jax.tokenize.cache import prepare_tokenizers

    if not os.path.isfile(os.path.join(data_dir, "info.json")):
        raise UserError(f"--data {data_dir}: no dataset there (no info.json)")
    ds = open_dataset(data_dir)
    toks = prepare_tokenizers(cfg, ds, data_dir, cfg.out or data_dir)
    if cfg.tokenizer.action == "vq":
        codec = ActionCodec.from_vq(toks.action, ds.stats)
    else:
        codec = ActionCodec.from_bins(toks.action)
    return ExpertChunkPolicy(codec, source=os.path.abspath(data_dir))


def load_run_tokenizers(run_dir: str, what: str):
    """A training run's (config, stats, text tokenizer, ActionCodec) from its assets/."""
    from ecot_jax.config import Config as _Config
    from ecot_jax.tokenize.bins import BinTokenizer
    from ecot_jax.tokenize.codec import ActionCodec
    from ecot_jax.tokenize.text import TextTokenizer

    assets = os.path.join(run_dir, "assets")
    if not os.path.isdir(assets):
        raise UserError(f"--checkpoint {what}: no assets/ directory (not a checkpoint written by ecot_jax.train)")
    with open(os.path.join(assets, "config.yaml")) as f:
        cfg = _Config.from_yaml(f.read())
    with open(os.path.join(assets, "stats.json")) as f:
        stats = json.load(f)
    text = TextTokenizer.load(os.path.join(assets, "text"))
    if cfg.tokenizer.action == "vq":
        from ecot_jax.tokenize.vq import VQTokenizer

        codec = ActionCodec.from_vq(VQTokenizer.load(os.path.join(assets, "vq")), stats)
    else:
        codec = ActionCodec.from_bins(BinTokenizer(stats, n_bins=cfg.tokenizer.bins))
    return cfg, stats, text, codec


class CheckpointPolicy:
    """A trained VLA restored from a self-describing checkpoint directory."""

    name = "checkpoint"
    uses_state = False

    def __init__(self, ckpt_dir: str, mode: Optional[str] = None, max_new_tokens: int = 400,
                 temperature: float = 0.0, step: Optional[int] = None):
        import jax

        from ecot_jax import recipes
        from ecot_jax.model.decode import Decoder
        from ecot_jax.train import Trainer, checkpoint_manager
        from ecot_jax.parallel import make_mesh
        from ecot_jax.config import MeshConfig

        run_dir, path_step = _split_checkpoint(ckpt_dir)
        step = path_step if step is None else step
        self.cfg, self.stats, self.text, self.codec = load_run_tokenizers(run_dir, ckpt_dir)
        self.chunk = self.codec.chunk
        self.recipe = self.cfg.recipe.name
        self.mode = mode or recipes.default_mode(self.recipe)
        recipes.parse_mode(self.mode)
        self.max_new = max_new_tokens
        self.temperature = temperature
        # Restore parameters on this machine's devices (any count), replicated for inference.
        cfg = self.cfg.replace(train=dataclasses.replace(self.cfg.train, mesh=MeshConfig(data=-1, fsdp=1)))
        mesh = make_mesh(cfg.train.mesh)
        trainer = Trainer(cfg, self.text.vocab_size, max(cfg.train.steps, 1), mesh)
        self.trainer = trainer  # its model and mesh (teacher-forced metrics of the same parameters)
        self._mngr = checkpoint_manager(run_dir, cfg)
        self._abstract = trainer.abstract_state()
        self.run_dir = run_dir
        self._ckpt_arg = ckpt_dir
        self.decoder = Decoder(cfg.model, trainer.vocab, cfg.sim.image_size, action_base=int(self.text.action_ids[0]),
                               num_codes=len(self.text.action_ids), marker_id=self.text.action_marker_id,
                               eos_id=self.text.eos_id,
                               # never generated: filler, padding, bos, and the vocabulary's padding rows
                               banned_ids=[self.text.think_id, self.text.pad_id, self.text.bos_id]
                               + list(range(self.text.vocab_size, trainer.vocab)))
        self.image_size = cfg.sim.image_size
        self._prefix_cache: dict[str, np.ndarray] = {}
        self._decode_actions = jax.jit(self.codec.decode)
        self.load_step(step)

    def steps(self) -> list[int]:
        """The run's checkpoint steps, oldest first."""
        return sorted(int(s) for s in self._mngr.all_steps())

    def load_step(self, step: Optional[int] = None) -> None:
        """Restore the parameters of checkpoint `step` (None: the latest); the decoder's
        compiled programs are kept (the learning-curve tool evaluates step after step)."""
        import orbax.checkpoint as ocp

        steps = self.steps()
        if step is not None and step not in steps:
            raise UserError(f"--checkpoint {self._ckpt_arg}: no step {step} in {self.run_dir}/checkpoints; steps "
                            f"there: {', '.join(map(str, steps)) or 'none'}")
        step = step if step is not None else (steps[-1] if steps else None)
        if step is None:
            raise UserError(f"--checkpoint {self._ckpt_arg}: no checkpoint steps in {self.run_dir}/checkpoints")
        restored = self._mngr.restore(step, args=ocp.args.StandardRestore(self._abstract))
        self.train_params = restored["params"]  # as the trainer holds them
        self.params = self.decoder.prepare_params({"params": restored["params"]})  # flax variables, for decoding
        self.step = int(step)

    def prefix(self, instruction: str) -> np.ndarray:
        from ecot_jax import recipes

        if instruction not in self._prefix_cache:
            self._prefix_cache[instruction] = np.asarray(recipes.inference_prefix(self.mode, instruction, self.text),
                                                         np.int32)
        return self._prefix_cache[instruction]

    def call_shape(self, instructions) -> tuple[int, int]:
        """(batch, prefix length) of the decoder program that a call on these instructions
        runs: the batch is rounded up to the next power of two or 1.5 times one (so at most a
        third of a call is padding: 300 environments run as 384, not 512), the prefix length to
        a power of two, so that scenes of different sizes (and a last, smaller wave) share the
        decoder's compilations."""
        bp = round_batch(len(instructions))
        longest = max(len(self.prefix(s)) for s in instructions)
        return bp, int(2 ** math.ceil(math.log2(max(longest, 8))))

    def __call__(self, images, instructions, rng) -> PolicyOutput:
        import jax.numpy as jnp

        b = len(instructions)
        # the padding rows repeat the first one and are dropped from the outputs
        bp, plen = self.call_shape(instructions)
        prefixes = [self.prefix(s) for s in instructions]
        prefixes += [prefixes[0]] * (bp - b)
        lengths = np.array([len(p) for p in prefixes], np.int32)
        toks = np.full((bp, plen), self.text.pad_id, np.int32)
        for i, p in enumerate(prefixes):
            toks[i, :len(p)] = p
        if bp > b:
            images = jnp.asarray(images)
            images = jnp.concatenate([images, jnp.repeat(images[:1], bp - b, axis=0)])
        max_new = self.max_new if self.mode == "reason" else 8
        out = self.decoder(self.params, images, toks, lengths, rng, max_new_tokens=max_new,
                           temperature=self.temperature)
        actions = np.asarray(self._decode_actions(out.codes))[:b]
        info = {"tokens": np.asarray(out.num_tokens)[:b], "generated": out.tokens[:b]}
        return PolicyOutput(actions, info)

    def texts(self, generated, counts) -> list[str]:
        gen = np.asarray(generated)
        counts = np.asarray(counts)
        return [self.text.decode(gen[i, :counts[i]].tolist()) for i in range(gen.shape[0])]


def _split_checkpoint(path: str) -> tuple[str, Optional[int]]:
    """--checkpoint RUN | RUN/checkpoints | RUN/checkpoints/STEP -> (RUN, STEP or None: the latest)."""
    path = os.path.abspath(path)
    if os.path.basename(path) == "checkpoints":
        return os.path.dirname(path), None
    if os.path.basename(os.path.dirname(path)) == "checkpoints":
        step = os.path.basename(path)
        if not step.isdigit():
            raise UserError(f"--checkpoint {path}: {step!r} is not a checkpoint step; give the run directory, "
                            f"its checkpoints/ or checkpoints/STEP")
        return os.path.dirname(os.path.dirname(path)), int(step)
    return path, None


def latest_run(root: str = "runs") -> Optional[str]:
    """The most recently written training output under `root` (default `runs/`)."""
    cands = []
    for d in glob.glob(os.path.join(root, "*")):
        ck = os.path.join(d, "checkpoints")
        if os.path.isdir(os.path.join(d, "assets")) and os.path.isdir(ck):
            steps = [s for s in os.listdir(ck) if s.isdigit()]
            if steps:
                cands.append((max(os.path.getmtime(os.path.join(ck, s)) for s in steps), d))
    return max(cands)[1] if cands else None


# ----------------------------------------------------------------------------------------
# The harness
# ----------------------------------------------------------------------------------------


class SceneRunner:
    """Env + renderer + jitted chunk executor for one scene of a suite.

    One physics program per scene and chunk length: the initial states are built on the host
    (`env.reset_host`) and the settling no-ops run through the same chunk program as the
    policy's actions, so a scene compiles its physics once, not three times (jitted reset,
    single step for settling, chunk)."""

    def __init__(self, suite: str, scene: str, sim_cfg):
        import jax
        import jax.numpy as jnp

        from ecot_jax.sim.env import make_env
        from ecot_jax.sim.render import Renderer

        self.env = make_env(suite, scene, sim_cfg)
        self.sim_cfg = sim_cfg
        self.expert = None  # the scripted expert, built on first use
        self.renderer = Renderer(self.env.mj_model, height=sim_cfg.image_size, width=sim_cfg.image_size,
                                 camera="agentview")
        env = self.env

        def run_chunk(state, actions, succeeded, n_valid):
            # actions [B, K, 7]: the first n_valid steps run (the rest leave the state as it
            # is, so a short last chunk or a settle of any length needs no other program);
            # returns the state after them and sticky success per env.
            def body(carry, xs):
                st, ok = carry
                a, live = xs
                st = jax.lax.cond(live, lambda s_: env.step(s_, a), lambda s_: s_, st)
                ok = ok | (live & env.success(st))
                return (st, ok), None

            live = jnp.arange(actions.shape[1]) < n_valid
            (state, succeeded), _ = jax.lax.scan(body, (state, succeeded), (jnp.swapaxes(actions, 0, 1), live))
            return state, succeeded

        self._run_chunk = jax.jit(run_chunk)
        self.render = jax.jit(lambda st: self.renderer.render_data(st.data)["rgb"])
        self._plans: dict[int, Callable] = {}

    def get_expert(self):
        """The scene's scripted expert, noiseless (built on first use)."""
        if self.expert is None:
            from ecot_jax.sim.expert import make_expert

            self.expert = make_expert(self.env, noise=0.0)
        return self.expert

    def plan(self, expert_state, state, rng, steps: int):
        """The expert's next `steps` actions, planned closed loop on a copy of `state` (which
        is a value and stays as it is): (expert state after the plan, actions f32[B, steps, 7])."""
        import jax
        import jax.numpy as jnp

        if steps not in self._plans:
            expert, env = self.get_expert(), self.env
            act, step = jax.vmap(expert.act_single), jax.vmap(env.step_single)

            def plan(es, st, key):
                def body(carry, k):
                    es_, st_ = carry
                    es_, a, _ = act(es_, st_, jax.random.split(k, st_.step.shape[0]))
                    return (es_, step(st_, a)), a

                (es, _), actions = jax.lax.scan(body, (es, st), jax.random.split(key, steps))
                return es, jnp.swapaxes(actions, 0, 1)

            self._plans[steps] = jax.jit(plan)
        return self._plans[steps](expert_state, state, rng)

    def run_chunk(self, state, actions, succeeded, n_valid: int):
        return self._run_chunk(state, actions, succeeded, np.int32(n_valid))

    def reset(self, task_idx: np.ndarray, seeds: np.ndarray, split: str, chunk: int = 10):
        """Initial states, settled by `sim.settle_steps` no-op steps run `chunk` at a time."""
        import jax.numpy as jnp

        from ecot_jax.sim.env import NOOP, end_settle

        state = self.env.reset_host(task_idx, seeds, split)
        n = int(self.sim_cfg.settle_steps)
        if n <= 0:
            return state
        b = len(task_idx)
        k = max(1, int(chunk))
        noop = jnp.broadcast_to(jnp.asarray(NOOP, jnp.float32), (b, k, 7))
        ok = jnp.zeros((b,), bool)
        for t in range(0, n, k):
            state, _ = self.run_chunk(state, noop, ok, min(k, n - t))
        return end_settle(state)


_RUNNERS: dict[tuple, dict[str, SceneRunner]] = {}  # (suite, sim config) -> scene -> runner, per process


def run_episodes(runner: SceneRunner, policy, task_idx: np.ndarray, seeds: np.ndarray, split: str,
                 rng_seed: int = 0, video: int = 0,
                 on_chunk: Optional[Callable[[int, int], None]] = None,
                 on_ready: Optional[Callable[[], None]] = None) -> dict:
    """Run one wave of episodes to success or `max_steps`; returns per-episode results.
    `policy` sees images (`policy(images, instructions, rng)`) or, with `uses_state`, the
    simulator's state (the experts: `start` / `act_state`). `on_chunk(steps so far, episodes
    solved so far)` is called after every executed chunk, `on_ready()` once the first
    decision's inputs are ready (the scene's programs compiled)."""
    import jax
    import jax.numpy as jnp

    env, sim_cfg = runner.env, runner.sim_cfg
    instructions = [env.tasks[int(t)].instruction for t in task_idx]
    chunk = int(getattr(policy, "chunk", 1))
    uses_state = bool(getattr(policy, "uses_state", False))
    t_enter = time.perf_counter()
    ready_s = None  # reset, settle and the first render (with their compilation): until the first decision
    state = runner.reset(task_idx, seeds, split, chunk=chunk)
    b = len(task_idx)
    succeeded = jnp.zeros((b,), bool)
    success_step = np.full(b, -1, np.int64)
    t = 0
    decisions = 0
    policy_time = 0.0  # over the timed calls: every call but a wave's first (it may compile)
    timed = 0
    first_call_s = 0.0
    tokens = []
    frames: list[np.ndarray] = []  # with `video`: the first `video` envs' images, at frame_steps
    overlays: list[list[str]] = []
    frame_steps: list[int] = []
    rng = jax.random.PRNGKey(rng_seed)
    sample = None  # (the first image [1, H, W, 3], its instruction): what batch-1 timing decides on
    carry = policy.start(runner, state) if uses_state else None
    while t < sim_cfg.max_steps:
        if uses_state:
            # a frame at each decision; the closed-loop expert's every EXPERT_FRAME_EVERY steps
            if video and t % max(chunk, EXPERT_FRAME_EVERY) == 0:
                frames.append(np.asarray(runner.render(state)[:video]))
                overlays.append([""] * min(video, b))
                frame_steps.append(t)
            rng, k = jax.random.split(rng)
            if ready_s is None:
                jax.block_until_ready(state)
                ready_s = time.perf_counter() - t_enter
                if on_ready is not None:
                    on_ready()
            t0 = time.perf_counter()
            carry, out = policy.act_state(runner, carry, state, k)
            jax.block_until_ready(out.actions)
            dt = time.perf_counter() - t0
            acts = jnp.asarray(out.actions)
            info = out.info
        else:
            images = runner.render(state)
            rng, k = jax.random.split(rng)
            if ready_s is None:
                jax.block_until_ready(images)
                ready_s = time.perf_counter() - t_enter
                if on_ready is not None:
                    on_ready()
            t0 = time.perf_counter()
            out = policy(images, instructions, k)
            jax.block_until_ready(out.actions)
            dt = time.perf_counter() - t0
            if sample is None:
                sample = (np.asarray(images[:1]), instructions[0])
            acts = jnp.asarray(out.actions)
            info = out.info
        if decisions == 0:
            first_call_s = dt
        else:
            policy_time += dt
            timed += 1
        decisions += 1
        if not uses_state:
            tokens.append(np.asarray(info.get("tokens", np.zeros(b))))
            if video:
                frames.append(np.asarray(images[:video]))
                frame_steps.append(t)
                if "generated" in info and hasattr(policy, "texts"):
                    overlays.append(policy.texts(np.asarray(info["generated"])[:video], np.asarray(info["tokens"])[:video]))
                else:
                    overlays.append([""] * min(video, b))
        k_steps = min(acts.shape[1], sim_cfg.max_steps - t)
        before = np.asarray(succeeded)
        state, succeeded = runner.run_chunk(state, acts, succeeded, k_steps)
        now = np.asarray(succeeded)
        newly = now & ~before
        success_step[newly] = t + k_steps
        t += k_steps
        if on_chunk is not None:
            on_chunk(t, int(now.sum()))
        if now.all():
            break
    if video and frames:  # the final state, so that the last chunk's outcome is on screen
        frames.append(np.asarray(runner.render(state)[:video]))
        overlays.append([""] * min(video, b))
        frame_steps.append(t)
    if timed == 0:  # one decision only: its time is all there is
        policy_time, timed = first_call_s, decisions
    return {"success": np.asarray(succeeded), "success_step": success_step, "decisions": decisions,
            "policy_time": policy_time, "timed_decisions": timed, "first_call_s": first_call_s, "tokens": np.concatenate(tokens) if tokens else np.zeros(0),
            "frames": frames, "overlays": overlays, "frame_steps": frame_steps, "steps": t, "sample": sample,
            "ready_s": ready_s if ready_s is not None else time.perf_counter() - t_enter}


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
    from tqdm import tqdm

    from ecot_jax.parallel import device_name
    from ecot_jax.sim.tasks import get_suite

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
    if ev.mode != "auto":
        from ecot_jax import recipes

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
        from ecot_jax.workers import task_groups

        groups = task_groups([t for t in suite.tasks if t.name in wanted], ev.workers)
        if len(groups) > 1:
            if policy_kind == "expert-chunk":  # fit the dataset's tokenizer here once, not in each worker
                expert_chunk_policy(cfg, ckpt, cfg.data.path)
            return _evaluate_parallel(cfg, groups, policy_kind, ckpt, out, batch1_timing, resume)
    ckpt_info: dict = {"checkpoint": None, "step": None, "recipe": None, "mode": None}
    if policy_kind == "checkpoint":
        if policy is None:
            policy = CheckpointPolicy(ckpt, mode=None if ev.mode == "auto" else ev.mode,
                                      max_new_tokens=ev.max_new_tokens, temperature=ev.temperature)
        # Evaluate in the image size and physics the policy was trained with.
        cfg = cfg.replace(sim=dataclasses.replace(cfg.sim, image_size=policy.image_size))
        ckpt_info = {"checkpoint": policy.run_dir, "step": policy.step, "recipe": policy.recipe, "mode": policy.mode}
    elif policy_kind == "noop":
        policy = NoopPolicy()
    elif policy_kind == "expert":
        policy = ExpertPolicy()
    else:
        policy = expert_chunk_policy(cfg, ckpt, cfg.data.path)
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
    journal = WaveJournal(out, _journal_key(cfg, results, wanted), resume)
    if journal.finished == list(splits) and os.path.exists(os.path.join(out, "results.json")):
        log.info("--resume: %s finished already (%s): nothing to evaluate", out, ", ".join(splits))
        journal.close()
        with open(os.path.join(out, "results.json")) as f:
            return json.load(f)
    total_decisions, total_policy_time, all_tokens, n_episodes, first_calls = 0, 0.0, [], 0, 0.0
    videos_left = ev.video
    video_records = []
    sample = None
    runners = _RUNNERS.setdefault((suite.name, cfg.sim), {})  # one env + renderer (and its compilations)
    # per scene, for every split (and every later evaluation in this process: the curve tool's)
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
                    _count(per_task, [names[int(i)] for i in w[1]], done)
            waves = todo
            if not waves:
                continue
            if scene not in runners:  # a new scene compiles: within a slot, until its first decision
                compile_wait_s[scene] = slots.acquire()
            try:  # the slot goes back at the first decision (on_ready), or on any failure before it
                t_build = time.perf_counter()
                if scene not in runners:
                    runners[scene] = SceneRunner(suite.name, scene, cfg.sim)
                runner = runners[scene]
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
                    _count(per_task, [runner.env.tasks[int(ti)].name for ti in tix], res["success"])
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
        succ = sum(r["successes"] for r in per_task.values())
        trials = sum(r["trials"] for r in per_task.values())
        p = succ / max(trials, 1)
        results["splits"][split] = {"mean": p, "stderr": math.sqrt(p * (1 - p) / max(trials, 1)),
                                    "episodes": trials, "tasks": dict(sorted(per_task.items()))}
        log.info("%s: success %.1f%% +/- %.1f (%d episodes)", split, 100 * p,
                 100 * results["splits"][split]["stderr"], trials)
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
        _save_sample(out, sample)
    else:  # a resumed evaluation whose waves all ran before: their saved sample
        sample = _load_sample(out)
    if batch1_timing and not policy.uses_state:
        timing.update(policy_timing(policy, cfg, sample))
    elif batch1_timing:  # the experts read the simulator's state, not an image
        timing.update(EXPERT_BATCH1)
    timing["decisions_per_s_batched"] = total_decisions / max(total_policy_time, 1e-9)
    timing["control_hz_batched"] = timing["decisions_per_s_batched"] * chunk
    timing["generated_tokens_per_decision"] = float(tokens.mean()) if tokens.size else 0.0
    timing["first_calls_s"] = first_calls
    results["timing"] = timing
    _write_results(out, results)
    for rec in video_records:
        _write_videos(out, *rec, policy=policy)
    journal.finish(list(splits))
    log.info("results in %s", out)
    return results


def default_out(policy_kind: str, run_dir: Optional[str]) -> str:
    """Where an evaluation writes without --out: RUN/eval (a checkpoint), RUN/eval_expert_chunk
    (the ceiling of that run's tokenizer), else runs/eval_POLICY."""
    if run_dir:
        return os.path.join(run_dir, "eval" if policy_kind == "checkpoint" else f"eval_{policy_kind.replace('-', '_')}")
    return os.path.join("runs", f"eval_{policy_kind}")


def _count(per_task: dict, task_names: list[str], success) -> None:
    for name, ok in zip(task_names, success):
        rec = per_task.setdefault(name, {"successes": 0, "trials": 0})
        rec["successes"] += int(ok)
        rec["trials"] += 1


JOURNAL_FILE = "progress.jsonl"


def _journal_key(cfg: Config, results: dict, wanted) -> dict:
    """What an evaluation's per-wave results depend on: a journal written under another key
    cannot be resumed. The splits are not part of it (each wave's line names its split), so an
    evaluation of other splits resumes the waves of the splits the two share."""
    ev = cfg.eval
    return {"suite": results["suite"], "policy": results["policy"], "checkpoint": results["checkpoint"],
            "step": results["step"], "mode": results["mode"], "seeds": int(ev.seeds), "seed_start": int(ev.seed_start),
            "tasks": sorted(wanted), "batch": int(ev.batch),
            "max_new_tokens": int(ev.max_new_tokens), "temperature": float(ev.temperature),
            "rng_seed": int(cfg.train.seed), "sim": json.loads(json.dumps(dataclasses.asdict(cfg.sim))),
            **{k: results[k] for k in ("action_tokenizer", "tokenizer_source") if k in results}}


class WaveJournal:
    """OUT/progress.jsonl: a header line (the evaluation's key) and one line per finished wave
    (split, scene, wave offset, per-episode success), each flushed and fsynced as it is
    written, so that an evaluation stopped at any moment loses at most the waves in progress.
    A wave's results depend only on its tasks, seeds, split and offset (each wave is seeded by
    its own offset), so skipping the recorded waves gives an uninterrupted run's results. A
    torn last line (a crash mid-write) is ignored. Once results.json is written, a last line
    `{"finished": [splits]}` says so (`finished`), and resuming that evaluation reruns nothing.

    `resume`: False replaces an old journal; True resumes it and refuses (UserError) one
    written with other settings; "auto" (the sweep's) resumes it if its settings match and
    otherwise starts over."""

    def __init__(self, out: str, key: dict, resume: bool | str):
        self.path = os.path.join(out, JOURNAL_FILE)
        self.done: dict[tuple[str, str, int], list[bool]] = {}
        self.resumed = 0
        self.finished: Optional[list[str]] = None  # the splits of a finished evaluation: its last line
        if not (resume and os.path.exists(self.path) and self._load(key, strict=resume != "auto")):
            if resume is True:
                log.info("--resume: no %s in %s; evaluating from the start", JOURNAL_FILE, out)
            self.done, self.finished = {}, None  # (a journal read in part, then found unusable)
            atomic_write_text(self.path, json.dumps({"key": key}) + "\n")
        self._f = open(self.path, "a")

    @staticmethod
    def _line(wave: tuple[str, str, int], success: list[bool]) -> str:
        return json.dumps({"split": wave[0], "scene": wave[1], "w0": wave[2], "success": success}) + "\n"

    def _load(self, key: dict, strict: bool) -> bool:
        """Read the journal's waves; False (start over) if it is another evaluation's and not
        `strict`, which raises UserError instead."""
        with open(self.path) as f:
            lines = f.read().split("\n")
        try:
            old = dict(json.loads(lines[0])["key"])
        except (ValueError, KeyError, TypeError):
            if not strict:
                return False
            raise UserError(f"--resume: {self.path} is not an evaluation journal; remove it or run without --resume") from None
        old.pop("splits", None)  # journals before the splits left the key: their lines name the split
        if old != key:
            diff = sorted(k for k in set(old) | set(key) if old.get(k) != key.get(k))
            what = ", ".join(f"{k}: {old.get(k)!r} there, {key.get(k)!r} now" for k in diff)
            if not strict:
                log.info("%s was written by an evaluation with other settings (%s): evaluating from the start",
                         self.path, ", ".join(diff))
                return False
            raise UserError(f"--resume: {self.path} was written by an evaluation with other settings "
                            f"({what}); resume with the same arguments, or run without --resume to start again")
        body = [ln for ln in lines[1:] if ln.strip()]
        finished = None
        for i, ln in enumerate(body):
            try:
                r = json.loads(ln)
                if "finished" in r:
                    finished = [str(x) for x in r["finished"]]
                    continue
                wave, success = (str(r["split"]), str(r["scene"]), int(r["w0"])), [bool(x) for x in r["success"]]
            except (ValueError, KeyError, TypeError):
                if i == len(body) - 1:  # torn by an interruption mid-write: that wave runs again
                    break
                if not strict:
                    return False
                raise UserError(f"--resume: {self.path} line {i + 2} is corrupt; run without --resume to start again") from None
            self.done[wave] = success
            finished = None  # waves after a finished line: another evaluation of more splits began
        self.finished = finished
        self.resumed = sum(len(s) for s in self.done.values())
        if self.done:
            log.info("--resume: %d waves (%d episodes) already evaluated in %s", len(self.done), self.resumed, self.path)
        if lines[-1].strip():  # a torn last line: cut it off before appending after it
            atomic_write_text(self.path, lines[0] + "\n" + "".join(self._line(k, v) for k, v in self.done.items()))
        return True

    def _write(self, line: str) -> None:
        self._f.write(line)
        self._f.flush()
        os.fsync(self._f.fileno())

    def add(self, split: str, scene: str, w0: int, success) -> None:
        wave, s = (split, scene, int(w0)), [bool(x) for x in np.asarray(success)]
        self._write(self._line(wave, s))
        self.done[wave] = s

    def finish(self, splits: list[str]) -> None:
        """Record that the evaluation of `splits` wrote its results, and close the journal."""
        self._write(json.dumps({"finished": list(splits)}) + "\n")
        self.finished = list(splits)
        self.close()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def scene_waves(suite, scene: str, wanted, seeds: np.ndarray, batch: int = 0):
    """The waves `evaluate` runs in one scene (each split the same): its wanted tasks x seeds,
    in waves of `batch` environments (0 = the whole scene), as (offset, task indices within the
    scene, seeds) per wave; [] when no task of the scene is wanted."""
    idx = [i for i, t in enumerate(suite.tasks_in_scene(scene)) if t.name in wanted]
    if not idx:
        return []
    tix = np.repeat(idx, len(seeds)).astype(np.int32)
    sds = np.tile(seeds, len(idx)).astype(np.int32)
    step = batch or len(tix)
    return [(w0, tix[w0:w0 + step], sds[w0:w0 + step]) for w0 in range(0, len(tix), step)]


def wave_instructions(suite, task_names, n_seeds: int, batch: int = 0) -> list[list[str]]:
    """The instructions of every wave `evaluate` runs for these tasks of `suite` with seeds
    0..n_seeds-1 (what its policy calls are given)."""
    wanted, seeds = set(task_names), np.arange(n_seeds)
    return [[suite.tasks_in_scene(scene)[i].instruction for i in tix]
            for scene in suite.scenes for _, tix, _ in scene_waves(suite, scene, wanted, seeds, batch)]


def warm_policy(policy, waves: list[list[str]], stop=None, threads: int = 4) -> list[tuple[int, int]]:
    """Compile the decoder programs that calls on these waves run: one call per distinct
    (batch, prefix length) shape on blank images, up to `threads` shapes at a time (XLA
    compiles without holding Python's lock), the shapes that most waves need first; returns
    the shapes warmed. With the persistent compilation cache on, a worker process whose first
    call comes later loads the program instead of compiling it again. `stop` (a
    threading.Event) ends it early."""
    from concurrent.futures import ThreadPoolExecutor

    import jax

    by_shape: dict[tuple[int, int], list[list[str]]] = {}
    for w in waves:
        if w:
            by_shape.setdefault(policy.call_shape(w), []).append(w)
    s = policy.image_size

    def one(item):
        shape, ws = item
        if stop is not None and stop.is_set():
            return None
        out = policy(np.zeros((len(ws[0]), s, s, 3), np.uint8), ws[0], jax.random.PRNGKey(0))
        jax.block_until_ready(out.actions)
        return shape

    items = sorted(by_shape.items(), key=lambda kv: -len(kv[1]))
    with ThreadPoolExecutor(max_workers=max(1, min(threads, len(items)))) as pool:
        return [shape for shape in pool.map(one, items) if shape is not None]


class _Prewarm:
    """A parallel evaluation's parent, while its workers build their scenes: restores the
    checkpoint and compiles the workers' decoder programs once, into the persistent cache, so
    that each worker loads them rather than compiling them again (N workers compiled the same
    programs N times, on the CPU cores their scenes' physics needed). The policy is kept for
    the batch-1 timing afterwards. A failure here is logged and changes no result."""

    def __init__(self, cfg: Config, ckpt: str, suite, groups: list[list[str]]):
        import threading

        self.cfg, self.ckpt, self.suite, self.groups = cfg, ckpt, suite, groups
        self.policy = None
        self.shapes: list[tuple[int, int]] = []
        self.seconds = 0.0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="prewarm", daemon=True)

    @staticmethod
    def wanted() -> bool:
        """Only with the persistent compilation cache on: without it nothing is shared."""
        import jax

        return bool(jax.config.jax_compilation_cache_dir)

    def _run(self) -> None:
        t0 = time.perf_counter()
        try:
            ev = self.cfg.eval
            self.policy = CheckpointPolicy(self.ckpt, mode=None if ev.mode == "auto" else ev.mode,
                                           max_new_tokens=ev.max_new_tokens, temperature=ev.temperature)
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
    import shutil
    import subprocess
    import sys

    import yaml

    from ecot_jax.workers import run_all

    out = out or cfg.out or default_out(policy_kind, _split_checkpoint(ckpt)[0] if ckpt else None)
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
        from ecot_jax.sim.tasks import get_suite
        from ecot_jax.workers import shared_device_env

        # this process now uses the device beside its workers: it must not take 75% of it
        # (JAX reads the setting when the device is first used, which is in the prewarm)
        os.environ.update(shared_device_env())
        prewarm = _Prewarm(cfg, ckpt, get_suite(cfg.sim.suite), groups)
    from ecot_jax.workers import SLOTS_ENV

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
    _write_results(out, results)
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
    import jax

    from ecot_jax.workers import CompileSlots

    if n <= 0:
        n = 0 if jax.default_backend() == "cpu" else max(2, (os.cpu_count() or 8) // 4)
    return CompileSlots.from_env(n)


def merge_results(parts: list[dict], wall: float) -> dict:
    """Merge the results.json of workers that evaluated disjoint task sets."""
    first = parts[0]
    results = {k: v for k, v in first.items() if k not in ("splits", "timing")}
    results["splits"] = {}
    for split in first["splits"]:
        tasks: dict = {}
        for p in parts:
            tasks.update(p["splits"][split]["tasks"])
        succ = sum(r["successes"] for r in tasks.values())
        trials = sum(r["trials"] for r in tasks.values())
        m = succ / max(trials, 1)
        results["splits"][split] = {"mean": m, "stderr": math.sqrt(m * (1 - m) / max(trials, 1)),
                                    "episodes": trials, "tasks": dict(sorted(tasks.items()))}
    n = sum(p["timing"]["episodes"] for p in parts)
    timing = {"wall_time_s": wall, "episodes": n, "episodes_per_min": 60 * n / max(wall, 1e-9), "workers": len(parts)}
    ts = [p["timing"] for p in parts]
    # where each worker's time went: restoring the policy, then per scene (compilation + episodes),
    # of which the time until the scene's first decision (its programs' compilation, reset, settle)
    timing["worker_s"] = [{"setup_s": t.get("setup_s"), "scene_s": t.get("scene_s", {}),
                           "scene_ready_s": t.get("scene_ready_s", {}),
                           **({"compile_wait_s": t["compile_wait_s"]} if "compile_wait_s" in t else {})} for t in ts]
    if any("compile_slots" in t for t in ts):
        timing["compile_slots"] = max(t.get("compile_slots", 0) for t in ts)
    for k in ("decision_latency_batch1_s", "decision_hz_batch1", "control_hz_batch1", "actions_per_decision"):
        vals = [t[k] for t in ts if t.get(k) is not None]  # batch-1 latency: measured by the first worker only
        if vals:
            timing[k] = float(np.median(vals))
        elif any(k in t for t in ts):  # the expert: no image latency to report
            timing[k] = None
    if "decisions_per_s_batched" in ts[0]:  # the workers shared the device: their rates add up
        timing["decisions_per_s_batched"] = float(sum(t["decisions_per_s_batched"] for t in ts))
        timing["control_hz_batched"] = timing["decisions_per_s_batched"] * timing.get("actions_per_decision", 1)
        timing["first_calls_s"] = float(sum(t.get("first_calls_s", 0.0) for t in ts))
        w = [t["episodes"] for t in ts]
        timing["generated_tokens_per_decision"] = float(np.average([t["generated_tokens_per_decision"] for t in ts],
                                                                   weights=w))
    results["timing"] = timing
    return results


POLICIES = ("checkpoint", "expert", "expert-chunk", "noop")
STATE_POLICIES = ("expert", "expert-chunk")  # they read the simulator's state, not images
EXPERT_BATCH1 = {"decision_latency_batch1_s": None, "decision_hz_batch1": None, "control_hz_batch1": None}
SAMPLE_FILE = "timing_sample.npz"  # the first decision's image and instruction, for batch-1 timing


def _save_sample(out: str, sample) -> None:
    image, instruction = sample
    tmp = os.path.join(out, f".{SAMPLE_FILE}.tmp{os.getpid()}.npz")
    np.savez(tmp, image=np.asarray(image, np.uint8), instruction=np.array(instruction))
    os.replace(tmp, os.path.join(out, SAMPLE_FILE))


def _load_sample(out: str):
    path = os.path.join(out, SAMPLE_FILE)
    if not os.path.exists(path):
        return None
    with np.load(path) as z:
        return z["image"], str(z["instruction"])


def policy_timing(policy, cfg: Config, sample=None, repeats: int = 5) -> dict:
    """Latency of one decision for a single environment (after warm-up), on `sample` (an image
    [1, H, W, 3] the evaluation rendered and its instruction) so that a reasoning policy
    generates what it generates in the suite, else on a blank image."""
    import jax

    if sample is None:
        s = cfg.sim.image_size
        sample = (np.zeros((1, s, s, 3), np.uint8), "pick up the black bowl and place it on the plate")
    img, instr = np.asarray(sample[0]), [sample[1]]
    policy(img, instr, jax.random.PRNGKey(0))  # compile
    times, tokens = [], []
    for i in range(repeats):
        t0 = time.perf_counter()
        o = policy(img, instr, jax.random.PRNGKey(i))
        jax.block_until_ready(o.actions)
        times.append(time.perf_counter() - t0)
        tokens.append(int(np.asarray(o.info.get("tokens", [0]))[0]) if o.info else 0)
    lat = float(np.median(times))
    return {"decision_latency_batch1_s": lat, "decision_hz_batch1": 1.0 / lat,
            "control_hz_batch1": policy.chunk / lat, "actions_per_decision": policy.chunk,
            "generated_tokens_batch1": float(np.mean(tokens))}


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
                                      max_new_tokens=cfg.eval.max_new_tokens, temperature=cfg.eval.temperature)
        results["timing"].update(policy_timing(policy, cfg, _load_sample(out)))
        results["timing"]["batch1_timing_s"] = time.perf_counter() - t0
    _write_results(out, results)
    return results


def _write_results(out: str, results: dict) -> None:
    atomic_write_text(os.path.join(out, "results.json"), json.dumps(results, indent=1, default=float))
    lines = [f"# Rollout results: {results.get('policy')} on {results['suite']}", ""]
    seeds = f"seeds {results['seed_start']}..{results['seed_start'] + results['seeds'] - 1}"
    if results.get("checkpoint"):
        lines += [f"checkpoint `{results['checkpoint']}` (step {results['step']}, recipe {results['recipe']}, "
                  f"mode {results['mode']}); {seeds}", ""]
    else:
        lines += [f"policy {results.get('policy')}; {seeds}", ""]
    lines += ["| split | success % | s.e. | episodes |", "|---|---|---|---|"]
    for split, r in results["splits"].items():
        lines.append(f"| {split} | {100 * r['mean']:.1f} | {100 * r['stderr']:.1f} | {r['episodes']} |")
    lines += ["", "| task | " + " | ".join(results["splits"]) + " |", "|---|" + "---|" * len(results["splits"])]
    tasks = sorted({t for r in results["splits"].values() for t in r["tasks"]})
    for t in tasks:
        cells = []
        for r in results["splits"].values():
            rec = r["tasks"].get(t)
            cells.append(f"{rec['successes']}/{rec['trials']}" if rec else "-")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    dev = results.get("device")
    flags = f" (XLA_FLAGS `{results['xla_flags']}`)" if results.get("xla_flags") else ""
    lines += ["", "## Timing", ""] + ([f"- device: {dev}{flags}"] if dev else [])
    lines += [_timing_line(k, v) for k, v in results["timing"].items()]
    atomic_write_text(os.path.join(out, "results.md"), "\n".join(lines) + "\n")


def _timing_line(key: str, v) -> str:
    def seconds(d, ready=None, wait=None):  # {name: seconds}, with a scene's time to its first decision
        ready, wait = ready or {}, wait or {}
        return [f"{name} {t:.1f}" + (f" (first decision at {ready[name]:.1f})" if name in ready else "")
                + (f" after {wait[name]:.1f} waiting to compile" if wait.get(name, 0) >= 0.05 else "")
                for name, t in d.items()]

    def scenes(w):
        return seconds(w.get("scene_s", {}), w.get("scene_ready_s"), w.get("compile_wait_s"))

    if isinstance(v, float):
        return f"- {key}: {v:.4g}"
    if key in ("scene_s", "scene_ready_s", "compile_wait_s"):
        return f"- {key}: " + ", ".join(seconds(v))
    if key == "worker_s":  # per worker: its setup, then its scenes
        return f"- {key}: " + "; ".join(", ".join(seconds({"setup": w["setup_s"]} if w.get("setup_s") is not None else {})
                                                  + scenes(w)) for w in v)
    return f"- {key}: {v}"


def _write_videos(out, split, scene, tix, seeds, res, n, runner, policy=None):
    """One GIF per episode (2 frames per second): a frame at each decision (the expert: every 10
    steps) and the final state, the reasoning (subtask, move) overlaid, boxes and the gripper
    point drawn; SUCCESS from the step the goal held."""
    import imageio.v2 as imageio
    from PIL import Image, ImageDraw

    from ecot_jax.data import schema

    vdir = os.path.join(out, "videos")
    os.makedirs(vdir, exist_ok=True)
    for e in range(n):
        frames = []
        for f_idx, (frame, texts) in enumerate(zip(res["frames"], res["overlays"])):
            img = Image.fromarray(frame[e]).resize((256, 256), Image.NEAREST)
            scale = 256 / frame.shape[1]
            canvas = Image.new("RGB", (256, 256 + 40), (0, 0, 0))
            canvas.paste(img, (0, 0))
            draw = ImageDraw.Draw(canvas)
            text = texts[e] if e < len(texts) else ""
            lines = []
            try:
                rec = schema.parse(text.split(" ACTION:")[0].strip()) if text else None
            except ValueError:
                rec = None
            if rec is not None:
                for name, (x1, y1, x2, y2) in rec.bboxes:
                    draw.rectangle([x1 * scale, y1 * scale, x2 * scale, y2 * scale], outline=(255, 255, 0))
                    draw.text((x1 * scale, max(0, y1 * scale - 10)), name, fill=(255, 255, 0))
                if rec.gripper:
                    gx, gy = rec.gripper
                    draw.ellipse([gx * scale - 3, gy * scale - 3, gx * scale + 3, gy * scale + 3], outline=(255, 0, 0))
                lines = [f"SUBTASK: {rec.subtask}", f"MOVE: {rec.move}"]
            elif text:
                lines = [text[:60]]
            step = res["frame_steps"][f_idx]
            won = 0 <= int(res["success_step"][e]) <= step
            lines.append(f"step {step} {'SUCCESS' if won else ''}")
            for li, line in enumerate(lines[:3]):
                draw.text((4, 258 + 12 * li), line[:64], fill=(255, 255, 255))
            frames.append(np.asarray(canvas))
        task = runner.env.tasks[int(tix[e])].name
        path = os.path.join(vdir, f"{split}_{task.replace('/', '__')}_seed{int(seeds[e])}.gif")
        imageio.mimsave(path, frames, duration=500, loop=0)  # ms per frame (imageio >= 2.28, Pillow)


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
                   help="standard | perturb | distractors | all, or a comma-separated list (standard,perturb)")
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
            cfg_file = os.path.join(_split_checkpoint(args.checkpoint)[0], "assets", "config.yaml")
            if args.config is None and os.path.exists(cfg_file):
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
