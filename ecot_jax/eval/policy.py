"""The policies an evaluation runs, behind one interface, so that the harness has one code
path (`eval.harness.run_episodes`):

- image policies, `policy(images u8[B,H,W,3], instructions, rng) -> PolicyOutput` (actions
  f32[B, chunk, 7]): `CheckpointPolicy` (a trained VLA) and `NoopPolicy` (the floor);
- state policies (`uses_state`), which read the simulator's privileged state instead:
  `start(runner, state) -> carry`, `act_state(runner, carry, state, rng) -> (carry,
  PolicyOutput)`: `ExpertPolicy` (the scripted expert, closed loop) and `ExpertChunkPolicy`
  (the expert's plan through an action tokenizer, open loop: the ceiling).

Every policy has `name`, `chunk` (actions executed per decision) and `uses_state`.
`make_policy(kind, cfg, checkpoint)` builds one by its `--policy` name.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ecot_jax import recipes
from ecot_jax.config import Config, MeshConfig
from ecot_jax.data.store import open_dataset
from ecot_jax.errors import UserError
from ecot_jax.model.decode import Decoder
from ecot_jax.model.speculative import SpeculativeDecoder
from ecot_jax.model.vla import VLA
from ecot_jax.parallel import make_mesh
from ecot_jax.runs import checkpoint_steps, load_run, restore_newest_params, restore_params, split_checkpoint
from ecot_jax.tokenize.cache import prepare_tokenizers
from ecot_jax.tokenize.codec import ActionCodec

if TYPE_CHECKING:  # the harness calls the policies; they name its runner's type only
    from ecot_jax.eval.harness import SceneRunner

log = logging.getLogger("ecot_jax.eval")

NOOP_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], np.float32)
POLICIES = ("checkpoint", "expert", "expert-chunk", "noop")
STATE_POLICIES = ("expert", "expert-chunk")  # they read the simulator's state, not images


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
    if checkpoint is not None:
        run = load_run(split_checkpoint(checkpoint)[0], f"--checkpoint {checkpoint}")
        return ExpertChunkPolicy(run.codec, source=run.run_dir)
    if data_dir is None:
        log.info("expert-chunk with neither --checkpoint nor --data: raw chunks of %d actions (no tokenizer)",
                 cfg.data.chunk)
        return ExpertChunkPolicy(ActionCodec.raw(cfg.data.chunk))
    if not os.path.isfile(os.path.join(data_dir, "info.json")):
        raise UserError(f"--data {data_dir}: no dataset there (no info.json)")
    ds = open_dataset(data_dir)
    toks = prepare_tokenizers(cfg, ds, data_dir, cfg.out or data_dir)
    if cfg.tokenizer.action == "vq":
        codec = ActionCodec.from_vq(toks.action, ds.stats)
    else:
        codec = ActionCodec.from_bins(toks.action)
    return ExpertChunkPolicy(codec, source=os.path.abspath(data_dir))


class CheckpointPolicy:
    """A trained VLA restored from a self-describing checkpoint directory."""

    name = "checkpoint"
    uses_state = False

    def __init__(self, ckpt_dir: str, mode: Optional[str] = None, max_new_tokens: int = 400,
                 temperature: float = 0.0, step: Optional[int] = None, speculate: int = 0):
        run_dir, path_step = split_checkpoint(ckpt_dir)
        step = path_step if step is None else step
        self.run = load_run(run_dir, f"--checkpoint {ckpt_dir}")
        self.cfg, self.stats, self.text, self.codec = self.run.cfg, self.run.stats, self.run.text, self.run.codec
        self.chunk = self.codec.chunk
        self.recipe = self.cfg.recipe.name
        self.mode = mode or recipes.default_mode(self.recipe)
        recipes.parse_mode(self.mode)
        self.max_new = max_new_tokens
        self.temperature = temperature
        spec = self.run.spec  # the run's model: image size, vocabulary, sizes
        vocab = spec.vocab_size
        # the parameters alone, replicated on this machine's devices (any count): see load_step
        self.mesh = make_mesh(MeshConfig(data=-1, fsdp=1))
        self.model = VLA(spec.model, vocab_size=vocab, image_size=spec.image_size)
        self.run_dir = self.run.run_dir
        self._ckpt_arg = ckpt_dir
        if speculate < 0:
            raise UserError(f"eval.speculate={speculate} must be >= 0 (0 = off)")
        # speculative decoding (model/speculative.py) drafts each row's reasoning from its
        # previous decision's: greedy reasoning only, where its output equals plain decoding's
        self.speculate = int(speculate) if (self.mode == "reason" and temperature == 0) else 0
        if speculate and not self.speculate:
            log.info("eval.speculate=%d is ignored: it drafts greedy reasoning only (mode %s, temperature %g)",
                     speculate, self.mode, temperature)
        dec_cls, extra = (SpeculativeDecoder, dict(speculate=self.speculate)) if self.speculate else (Decoder, {})
        self.decoder = dec_cls(spec.model, vocab, spec.image_size, action_base=int(self.text.action_ids[0]),
                               num_codes=len(self.text.action_ids), marker_id=self.text.action_marker_id,
                               eos_id=self.text.eos_id,
                               # never generated: filler, padding, bos, and the vocabulary's padding rows
                               banned_ids=[self.text.think_id, self.text.pad_id, self.text.bos_id]
                               + list(range(self.text.vocab_size, vocab)), **extra)
        # with speculation: row -> (instruction, the row's last generated tokens, their count)
        self._history: dict[int, tuple[str, np.ndarray, int]] = {}
        self.image_size = spec.image_size
        self._prefix_cache: dict[str, np.ndarray] = {}
        self._decode_actions = jax.jit(self.codec.decode)
        self.load_step(step)

    def steps(self) -> list[int]:
        """The run's checkpoint steps, oldest first."""
        return checkpoint_steps(self.run_dir)

    def load_step(self, step: Optional[int] = None) -> None:
        """Restore the parameters of checkpoint `step` (None: the newest that restores: a damaged
        newer step is skipped with a warning naming it), not the optimiser's state; a `step` asked
        for that cannot be restored is an error naming it (`errors.RunError`). The decoder's
        compiled programs are kept (the learning-curve tool evaluates step after step)."""
        steps = self.steps()
        what = f"--checkpoint {self._ckpt_arg}"
        if step is not None and step not in steps:
            raise UserError(f"{what}: no step {step} in {self.run_dir}/checkpoints; steps "
                            f"there: {', '.join(map(str, steps)) or 'none'}")
        if not steps:
            raise UserError(f"{what}: no checkpoint steps in {self.run_dir}/checkpoints")
        if step is None:
            step, params = restore_newest_params(self.run, self.mesh, what)
        else:
            params = restore_params(self.run, step, self.mesh, what)
        self.train_params = params  # as the trainer holds them (teacher-forced metrics)
        self.params = self.decoder.prepare_params({"params": params})  # flax variables, for decoding
        self.step = int(step)

    def prefix(self, instruction: str) -> np.ndarray:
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

    def reset_history(self) -> None:
        """Forget the rows' previous decisions (the drafts of speculative decoding): the
        harness calls it when a wave of new episodes starts."""
        self._history = {}

    def _drafts(self, instructions, bp: int, draft=None):
        """(tokens [bp, max_new], counts [bp]) to draft from, or None when no row has any:
        `draft` (generated tokens and counts, e.g. a previous output's info) if given, else
        each row's previous decision if it had the same instruction."""
        ref = np.full((bp, self.max_new), self.text.eos_id, np.int32)
        counts = np.zeros((bp,), np.int32)
        for i, instr in enumerate(instructions):
            if draft is not None:
                toks, n = np.asarray(draft[0])[i], int(np.asarray(draft[1])[i])
            elif i in self._history and self._history[i][0] == instr:
                toks, n = self._history[i][1], self._history[i][2]
            else:
                continue
            n = min(n, self.max_new, toks.shape[0])
            ref[i, :n], counts[i] = toks[:n], n
        return (ref, counts) if counts.any() else None

    def __call__(self, images, instructions, rng, draft=None) -> PolicyOutput:
        """Actions for a batch of images and instructions. With `speculate`, reasoning is
        drafted from each row's previous decision (or from `draft`: (tokens [B, R], counts
        [B]), as in a previous output's info["generated"] and info["tokens"])."""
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
        extra = {}
        if self.speculate:
            refs = self._drafts(instructions, bp, draft)
            if refs is not None:  # else the plain loop: nothing to draft from (a first decision)
                extra = dict(draft=refs[0], draft_lengths=refs[1])
        out = self.decoder(self.params, images, toks, lengths, rng, max_new_tokens=max_new,
                           temperature=self.temperature, **extra)
        actions = np.asarray(self._decode_actions(out.codes))[:b]
        info = {"tokens": np.asarray(out.num_tokens)[:b], "generated": out.tokens[:b]}
        if self.speculate:
            gen = np.asarray(out.tokens)
            self._history = {i: (instructions[i], gen[i], int(info["tokens"][i])) for i in range(b)}
            info["verify_steps"] = int(out.steps) if extra else 0  # 0: the plain loop ran
        return PolicyOutput(actions, info)

    def texts(self, generated, counts) -> list[str]:
        gen = np.asarray(generated)
        counts = np.asarray(counts)
        return [self.text.decode(gen[i, :counts[i]].tolist()) for i in range(gen.shape[0])]


def warm_policy(policy, waves: list[list[str]], stop=None, threads: int = 4) -> list[tuple[int, int]]:
    """Compile the decoder programs that calls on these waves run: one call per distinct
    (batch, prefix length) shape on blank images, up to `threads` shapes at a time (XLA
    compiles without holding Python's lock), the shapes that most waves need first; returns
    the shapes warmed. With the persistent compilation cache on, a worker process whose first
    call comes later loads the program instead of compiling it again. `stop` (a
    threading.Event) ends it early."""
    by_shape: dict[tuple[int, int], list[list[str]]] = {}
    for w in waves:
        if w:
            by_shape.setdefault(policy.call_shape(w), []).append(w)
    s = policy.image_size

    def one(item):
        shape, ws = item
        if stop is not None and stop.is_set():
            return None
        blank = np.zeros((len(ws[0]), s, s, 3), np.uint8)
        out = policy(blank, ws[0], jax.random.PRNGKey(0))
        jax.block_until_ready(out.actions)
        if getattr(policy, "speculate", 0):  # later decisions run the speculative program
            out = policy(blank, ws[0], jax.random.PRNGKey(0), draft=(out.info["generated"], out.info["tokens"]))
            jax.block_until_ready(out.actions)
        return shape

    items = sorted(by_shape.items(), key=lambda kv: -len(kv[1]))
    with ThreadPoolExecutor(max_workers=max(1, min(threads, len(items)))) as pool:
        return [shape for shape in pool.map(one, items) if shape is not None]


def policy_timing(policy, cfg: Config, sample=None, repeats: int = 5) -> dict:
    """Latency of one decision for a single environment (after warm-up), on `sample` (an image
    [1, H, W, 3] the evaluation rendered and its instruction) so that a reasoning policy
    generates what it generates in the suite, else on a blank image."""
    if sample is None:
        s = cfg.sim.image_size
        sample = (np.zeros((1, s, s, 3), np.uint8), "pick up the black bowl and place it on the plate")
    img, instr = np.asarray(sample[0]), [sample[1]]
    reset = getattr(policy, "reset_history", lambda: None)  # speculation: time a first decision
    reset()
    first = policy(img, instr, jax.random.PRNGKey(0))  # compile
    times, tokens = [], []
    for i in range(repeats):
        reset()
        t0 = time.perf_counter()
        o = policy(img, instr, jax.random.PRNGKey(i))
        jax.block_until_ready(o.actions)
        times.append(time.perf_counter() - t0)
        tokens.append(int(np.asarray(o.info.get("tokens", [0]))[0]) if o.info else 0)
    lat = float(np.median(times))
    out = {"decision_latency_batch1_s": lat, "decision_hz_batch1": 1.0 / lat,
           "control_hz_batch1": policy.chunk / lat, "actions_per_decision": policy.chunk,
           "generated_tokens_batch1": float(np.mean(tokens))}
    if getattr(policy, "speculate", 0):
        # the same input again, drafted from its own previous output: a perfect draft, so the
        # speculative program's best case (a rollout's decisions repeat less than this)
        draft = (first.info["generated"], first.info["tokens"])
        jax.block_until_ready(policy(img, instr, jax.random.PRNGKey(0), draft=draft).actions)  # compile
        spec = []
        for i in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(policy(img, instr, jax.random.PRNGKey(i), draft=draft).actions)
            spec.append(time.perf_counter() - t0)
        out["decision_latency_batch1_perfect_draft_s"] = float(np.median(spec))
        out["speculate"] = policy.speculate
        reset()
    return out


def make_policy(kind: str, cfg: Config, checkpoint: Optional[str] = None):
    """The policy of a `--policy` name: checkpoint (a run: `checkpoint`, in `cfg.eval`'s mode),
    noop, expert, or expert-chunk (through the tokenizer of `checkpoint`, of `cfg.data.path`, or
    none)."""
    ev = cfg.eval
    if kind == "checkpoint":
        return CheckpointPolicy(checkpoint, mode=None if ev.mode == "auto" else ev.mode,
                                max_new_tokens=ev.max_new_tokens, temperature=ev.temperature,
                                speculate=ev.speculate)
    if kind == "noop":
        return NoopPolicy()
    if kind == "expert":
        return ExpertPolicy()
    if kind == "expert-chunk":
        return expert_chunk_policy(cfg, checkpoint, cfg.data.path)
    raise UserError(f"--policy {kind!r}: valid policies are {', '.join(POLICIES)}")
