"""The seven ECoT-Lite training recipes as token layouts, and the matching test-time prompts.

A recipe turns one sample (instruction, reasoning record, 7 action codes) and a numpy RNG
into a `Layout`: the token ids after the image, which of them carry loss, and each token's
kind (PAPER.md, "The seven policies"):

    prompt      = bos + "What action should the robot take to {instruction}?"  (lower-cased)
    vla         prompt ACTION: a1..a7 eos                    loss: actions, eos
    ecot        prompt R1..RK ACTION: a1..a7 eos             loss: reasoning, marker, actions, eos
    pretrain    stage "reasoning": prompt R1..RK eos         loss: reasoning, eos
                stage "action":    vla
    cotrain     per sample, with prob. recipe.cotrain_prob the "reasoning" form, else vla
                (the trainer doubles the batch: `batch_multiplier("cotrain") == 2`)
    dropout     prompt (K-k of R1..RK, in order) ACTION: ... k ~ U{0..K}
                                                             loss: kept reasoning, marker (if any
                                                             step kept), actions, eos
    scaffold    like dropout                                 loss: actions, eos
    thinking    prompt <think> x N ACTION: a1..a7 eos        N ~ U[think_min, think_max]
                                                             loss: actions, eos

R1..RK are the reasoning steps of `schema.segments(record)`, each tokenized on its own as
" " + "TAG value", so a step's tokens never depend on which other steps are kept and the
concatenation decodes to the rendered reasoning string. A sample without reasoning is a
plain vla sample under every recipe but thinking (in pretrain's reasoning stage and
cotrain's reasoning draw too: such samples then train actions; set
`data.drop_no_reasoning=true` to keep stage 1 reasoning-only).

Truncation: a layout longer than `recipe.max_len` loses tokens from the end of its
reasoning, then (thinking recipe) from the end of its thinking tokens; the prompt, marker,
actions and eos are never cut (a prompt too long for max_len is an error).

Test time: `inference_prefix(mode, instruction, tokenizer)` builds the prompt for the
decoding modes `direct` (prompt ACTION: -> 7 actions), `reason` (prompt -> reasoning,
ACTION:, 7 actions) and `thinking:N` (prompt <think> x N ACTION: -> 7 actions), from the
same functions as the training layouts, so they agree token for token.

CLI: `python -m ecot_jax.recipes --recipe R --data DIR [--n N] [--seed S] [--json FILE]`
prints what the model sees for N sampled steps.
"""

from __future__ import annotations

import difflib
import functools
import logging
import os
import sys
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Optional, Sequence

import numpy as np

from ecot_jax.cli import main_wrapper, make_parser, resolve_config
from ecot_jax.config import RecipeConfig, check_recipe_knobs
from ecot_jax.data import schema
from ecot_jax.errors import ConfigError, LayoutError, UserError
from ecot_jax.fsutil import atomic_write_json
from ecot_jax.tokenize.cache import action_codes_path, tokenizer_cache_paths
from ecot_jax.tokenize.text import TextTokenizer, num_action_codes

log = logging.getLogger("ecot_jax.recipes")

KIND: dict[str, int] = {"pad": 0, "prompt": 1, "thinking": 2, "reasoning": 3, "action_marker": 4,
                        "action": 5, "eos": 6}
KIND_NAMES: tuple[str, ...] = tuple(sorted(KIND, key=KIND.get))
PRETRAIN_STAGES: tuple[str, ...] = ("reasoning", "action")
MODES: tuple[str, ...] = ("direct", "reason", "thinking:N")
PROMPT_TEMPLATE = "What action should the robot take to {instruction}?"
NUM_ACTION_TOKENS = 7


class Layout(NamedTuple):
    """One sample's token layout (after the image tokens)."""

    tokens: np.ndarray  # int32[L]
    loss_mask: np.ndarray  # bool[L]: token t is predicted (carries loss)
    kind: np.ndarray  # int8[L]: KIND values


class Mode(NamedTuple):
    """A parsed test-time decoding mode."""

    name: str  # direct | reason | thinking
    thinking_tokens: int = 0

    def __str__(self) -> str:
        return f"thinking:{self.thinking_tokens}" if self.name == "thinking" else self.name


# --------------------------------------------------------------------------------------
# Config checks, stages, batch size
# --------------------------------------------------------------------------------------


def check_recipe_name(name: str) -> str:
    if name not in RECIPES:
        near = difflib.get_close_matches(str(name), RECIPES, n=1, cutoff=0.0)
        raise ConfigError(f"unknown recipe {name!r}; valid recipes: {', '.join(RECIPES)}"
                          + (f" (nearest: {near[0]})" if near else ""))
    return name


def validate_recipe_config(cfg: RecipeConfig) -> RecipeConfig:
    """Check the recipe section's values; raise ConfigError naming the bad one."""
    check_recipe_name(cfg.name)
    check_recipe_knobs(cfg)
    return cfg


def stages(recipe_name: str, train_cfg, recipe_cfg: RecipeConfig) -> list[tuple[str, int]]:
    """The trainer's stages: (stage name, steps). pretrain: reasoning then action."""
    return get_recipe(recipe_name).stage_steps(train_cfg, recipe_cfg)


def drops_unannotated(drop_no_reasoning: bool, recipe_name: str, stage: str) -> bool:
    """Whether `data.drop_no_reasoning` leaves out the steps without reasoning in this stage: it
    applies where reasoning is trained, not to pretrain's action stage (a standard VLA on all of
    the data)."""
    return bool(drop_no_reasoning) and stage not in get_recipe(recipe_name).all_data_stages


def packing(recipe_name: str, value: str, cudnn: bool = False, stage: Optional[str] = None) -> bool:
    """Whether `data.packing=value` packs this recipe's batches (of `stage`; None: its only
    one): on, off, or auto: the recipe's default (`Recipe.packing`: the stages it packs, from the
    measurements in tools/BENCHMARKS.md) unless the unpacked
    attention would be cuDNN's fused kernel (`cudnn`: model.layers.uses_cudnn_attention), which
    packed rows give up for XLA's (about 1.8x slower train steps at minivla on an H100 without
    it, more than packing saves at ~50% padding; not yet measured packed on a GPU)."""
    if value not in ("auto", "on", "off"):
        raise ConfigError(f"data.packing={value!r} is not valid; valid: auto, on, off")
    if value == "auto":
        recipe = get_recipe(recipe_name)
        return (stage or recipe.layouts[0][0]) in recipe.packing and not cudnn
    return value == "on"


def batch_multiplier(recipe_name: str) -> int:
    """How many layouts per base batch element: 2 for cotrain (PAPER.md: 256 vs 128), else 1."""
    return get_recipe(recipe_name).batch_multiplier


# --------------------------------------------------------------------------------------
# Token pieces (one source for each: prompt, reasoning steps, actions)
# --------------------------------------------------------------------------------------


def prompt_text(instruction: str) -> str:
    """MiniVLA's prompt for an instruction (lower-cased, surrounding spaces stripped)."""
    if not isinstance(instruction, str):
        raise ValueError(f"instruction must be a string, got {type(instruction).__name__}")
    return PROMPT_TEMPLATE.format(instruction=instruction.strip().lower())


class _Pieces:
    """Tokenized pieces for one tokenizer, with caches (instructions and steps repeat a lot)."""

    def __init__(self, tokenizer):
        for attr in ("bos_id", "eos_id", "pad_id", "action_marker_id", "think_id"):
            if not hasattr(tokenizer, attr):
                raise TypeError(f"tokenizer lacks {attr!r}; expected ecot_jax.tokenize.text.TextTokenizer")
        self.tok = tokenizer
        self._encode = functools.lru_cache(maxsize=1 << 16)(lambda s: np.asarray(tokenizer.encode(s), np.int32))
        self._steps = functools.lru_cache(maxsize=1 << 14)(
            lambda record: tuple(self._encode(" " + text) for _, text in schema.segments(record)))

    def prompt(self, instruction: str) -> np.ndarray:
        ids = self._encode(prompt_text(instruction))
        return np.concatenate([np.asarray([self.tok.bos_id], np.int32), ids])

    def steps(self, record: Optional[schema.ReasoningRecord]) -> list[np.ndarray]:
        if record is None:
            return []
        return list(self._steps(record))

    def actions(self, codes) -> np.ndarray:
        codes = np.asarray(codes)
        if codes.shape != (NUM_ACTION_TOKENS,) or not np.issubdtype(codes.dtype, np.integer):
            raise ValueError(f"sample['action_codes'] must be {NUM_ACTION_TOKENS} integer codes, got "
                             f"{codes.dtype}{list(codes.shape)}")
        n = getattr(self.tok, "num_action_codes", None)
        if n is not None and (codes.min() < 0 or codes.max() >= n):
            raise ValueError(f"sample['action_codes'] must lie in [0, {n}), got {codes.tolist()}")
        return np.asarray(self.tok.code_to_id(codes.astype(np.int64)), np.int32)


def _assemble(parts: Sequence[tuple[np.ndarray, str, bool]], max_len: int) -> tuple[Layout, int]:
    """Concatenate (ids, kind, loss) parts; cut reasoning then thinking from their ends past max_len.

    Returns the layout and how many tokens were cut.
    """
    parts = [(np.asarray(ids, np.int32), k, loss) for ids, k, loss in parts]
    total = sum(len(ids) for ids, _, _ in parts)
    over = total - max_len
    cut = 0
    if over > 0:
        for victim in ("reasoning", "thinking"):
            for i in reversed(range(len(parts))):
                if over <= 0:
                    break
                ids, k, loss = parts[i]
                if k != victim or len(ids) == 0:
                    continue
                n = min(over, len(ids))
                parts[i] = (ids[: len(ids) - n], k, loss)
                over -= n
                cut += n
        if over > 0:
            fixed = {k: sum(len(ids) for ids, kk, _ in parts if kk == k) for k in ("prompt", "action")}
            raise LayoutError(f"layout needs {total - cut} tokens without reasoning/thinking (prompt "
                             f"{fixed['prompt']}, actions {fixed['action']}, marker, eos) but recipe.max_len="
                             f"{max_len}; raise recipe.max_len or shorten the instruction")
    tokens = np.concatenate([ids for ids, _, _ in parts]) if parts else np.zeros(0, np.int32)
    kind = np.concatenate([np.full(len(ids), KIND[k], np.int8) for ids, k, _ in parts])
    loss = np.concatenate([np.full(len(ids), bool(l), bool) for ids, _, l in parts])
    return Layout(tokens.astype(np.int32), loss, kind), cut


def _one(i: int) -> np.ndarray:
    return np.asarray([i], np.int32)


# --------------------------------------------------------------------------------------
# The recipes. Each returns (Layout, info) with info = reasoning_steps, kept_steps,
# thinking_tokens, truncated, form.
# --------------------------------------------------------------------------------------


def _info(K: int, kept: int, think: int, cut: int, form: str) -> dict:
    return {"reasoning_steps": K, "kept_steps": kept, "thinking_tokens": think, "truncated": cut, "form": form}


def _vla(p: _Pieces, sample: dict, cfg: RecipeConfig, K: int) -> tuple[Layout, dict]:
    lay, cut = _assemble([(p.prompt(sample["instruction"]), "prompt", False),
                          (_one(p.tok.action_marker_id), "action_marker", False),
                          (p.actions(sample["action_codes"]), "action", True),
                          (_one(p.tok.eos_id), "eos", True)], cfg.max_len)
    return lay, _info(K, 0, 0, cut, "vla")


def _with_steps(p: _Pieces, sample: dict, cfg: RecipeConfig, steps: list[np.ndarray], K: int,
                reasoning_loss: bool, marker_loss: bool, form: str) -> tuple[Layout, dict]:
    reasoning = np.concatenate(steps) if steps else np.zeros(0, np.int32)
    lay, cut = _assemble([(p.prompt(sample["instruction"]), "prompt", False),
                          (reasoning, "reasoning", reasoning_loss),
                          (_one(p.tok.action_marker_id), "action_marker", marker_loss),
                          (p.actions(sample["action_codes"]), "action", True),
                          (_one(p.tok.eos_id), "eos", True)], cfg.max_len)
    return lay, _info(K, len(steps), 0, cut, form)


def layout_vla(p: _Pieces, sample: dict, rng: np.random.Generator, cfg: RecipeConfig):
    """Standard VLA: prompt, ACTION:, actions, eos; loss on actions and eos."""
    return _vla(p, sample, cfg, len(p.steps(sample.get("reasoning"))))


def layout_ecot(p: _Pieces, sample: dict, rng: np.random.Generator, cfg: RecipeConfig):
    """Full ECoT: prompt, all reasoning steps, ACTION:, actions, eos; loss on all but the prompt."""
    steps = p.steps(sample.get("reasoning"))
    if not steps:
        return _vla(p, sample, cfg, 0)
    return _with_steps(p, sample, cfg, steps, len(steps), True, True, "ecot")


def layout_reasoning(p: _Pieces, sample: dict, rng: np.random.Generator, cfg: RecipeConfig):
    """Reasoning only (pretrain stage 1, cotrain's reasoning draw): prompt, reasoning, eos."""
    steps = p.steps(sample.get("reasoning"))
    if not steps:
        return _vla(p, sample, cfg, 0)
    lay, cut = _assemble([(p.prompt(sample["instruction"]), "prompt", False),
                          (np.concatenate(steps), "reasoning", True),
                          (_one(p.tok.eos_id), "eos", True)], cfg.max_len)
    return lay, _info(len(steps), len(steps), 0, cut, "reasoning")


def layout_cotrain(p: _Pieces, sample: dict, rng: np.random.Generator, cfg: RecipeConfig):
    """Co-training: reasoning-only with probability cotrain_prob, else action-only (vla)."""
    if rng.random() < cfg.cotrain_prob:
        return layout_reasoning(p, sample, rng, cfg)
    return layout_vla(p, sample, rng, cfg)


def _drop_steps(steps: list[np.ndarray], rng: np.random.Generator) -> list[np.ndarray]:
    """Drop k ~ U{0..K} steps chosen at random; keep the rest in order."""
    K = len(steps)
    k = int(rng.integers(0, K + 1))
    dropped = set(rng.choice(K, size=k, replace=False).tolist()) if k else set()
    return [s for i, s in enumerate(steps) if i not in dropped]


def _dropped(p: _Pieces, sample: dict, rng: np.random.Generator, cfg: RecipeConfig, reasoning_loss: bool,
             form: str):
    """Dropout's sampling (shared by dropout and scaffold): k ~ U{0..K} steps dropped; a sample
    with no annotation, or with every step dropped, is a plain vla sample."""
    steps = p.steps(sample.get("reasoning"))
    if not steps:
        return _vla(p, sample, cfg, 0)
    kept = _drop_steps(steps, rng)
    if not kept:
        return _vla(p, sample, cfg, len(steps))
    return _with_steps(p, sample, cfg, kept, len(steps), reasoning_loss, reasoning_loss, form)


def layout_dropout(p: _Pieces, sample: dict, rng: np.random.Generator, cfg: RecipeConfig):
    """Reasoning dropout: ECoT with k ~ U{0..K} steps dropped; loss on what is kept."""
    return _dropped(p, sample, rng, cfg, True, "dropout")


def layout_scaffold(p: _Pieces, sample: dict, rng: np.random.Generator, cfg: RecipeConfig):
    """Reasoning scaffolding: dropout's sampling; loss on actions and eos only."""
    return _dropped(p, sample, rng, cfg, False, "scaffold")


def layout_thinking(p: _Pieces, sample: dict, rng: np.random.Generator, cfg: RecipeConfig):
    """Thinking tokens: prompt, N ~ U[think_min, think_max] thinking tokens, ACTION:, actions, eos."""
    n = int(rng.integers(cfg.think_min, cfg.think_max + 1))
    lay, cut = _assemble([(p.prompt(sample["instruction"]), "prompt", False),
                          (np.full(n, p.tok.think_id, np.int32), "thinking", False),
                          (_one(p.tok.action_marker_id), "action_marker", False),
                          (p.actions(sample["action_codes"]), "action", True),
                          (_one(p.tok.eos_id), "eos", True)], cfg.max_len)
    return lay, _info(len(p.steps(sample.get("reasoning"))), 0, n - cut, cut, "thinking")


@dataclass(frozen=True)
class Recipe:
    """One recipe as data: its stages (name, layout function), how it batches, how it is
    tested, and what the paper calls it. Every switch on a recipe reads these fields."""

    name: str
    layouts: tuple[tuple[str, Callable], ...]  # (stage, layout function), in training order
    default_mode: str = "direct"  # the paper's test-time mode
    batch_multiplier: int = 1  # layouts per base batch element (cotrain: 2)
    trains_reasoning: bool = False  # its training signal includes the reasoning annotations
    mixes_layouts: bool = False  # samples of very different lengths in one batch (reasoning or not)
    all_data_stages: tuple[str, ...] = ()  # stages that keep steps without reasoning (drop_no_reasoning)
    thinking: bool = False  # filler tokens between the prompt and the actions (recipe.think_min/max)
    packing: tuple[str, ...] = ()  # the stages data.packing=auto packs (tools/BENCHMARKS.md says why)
    column: str = ""  # the paper's name for it (the sweep's report)

    def stage_steps(self, train_cfg, recipe_cfg: RecipeConfig) -> list[tuple[str, int]]:
        """(stage, steps) per stage: one stage of train.steps; two-stage pretrain: reasoning for
        recipe.reasoning_steps (default train.steps // 2), then action for train.steps."""
        if len(self.layouts) == 1:
            return [(self.layouts[0][0], int(train_cfg.steps))]
        n1 = recipe_cfg.reasoning_steps if recipe_cfg.reasoning_steps is not None else train_cfg.steps // 2
        return [(self.layouts[0][0], int(n1)), (self.layouts[1][0], int(train_cfg.steps))]

    def layout(self, stage: Optional[str] = None) -> Callable:
        """The layout function of `stage` (None: the only stage of a one-stage recipe)."""
        names = [n for n, _ in self.layouts]
        if len(names) == 1 and stage in (None, names[0]):
            return self.layouts[0][1]
        for n, fn in self.layouts:
            if n == stage:
                return fn
        if len(names) == 1:
            raise ConfigError(f"recipe {self.name} has one stage ('{names[0]}'), got stage {stage!r}")
        raise ConfigError(f"recipe {self.name} needs stage {' or '.join(repr(n) for n in names)}, got {stage!r}")


RECIPE_TABLE: dict[str, Recipe] = {r.name: r for r in (
    # packing: the stages where it measured faster (tools/BENCHMARKS.md, "Sequence packing"):
    # the layouts that vary in length; not vla's (equal and short: rows of the unpacked length
    # hold one each, and packed rows cost a little more)
    Recipe("vla", (("main", layout_vla),), column="standard VLA"),
    Recipe("ecot", (("main", layout_ecot),), default_mode="reason", trains_reasoning=True, packing=("main",),
           column="full ECoT"),
    Recipe("pretrain", (("reasoning", layout_reasoning), ("action", layout_vla)), trains_reasoning=True,
           all_data_stages=("action",), packing=("reasoning",), column="pre-train"),
    Recipe("cotrain", (("main", layout_cotrain),), batch_multiplier=2, trains_reasoning=True, mixes_layouts=True,
           packing=("main",), column="co-train"),
    Recipe("dropout", (("main", layout_dropout),), trains_reasoning=True, mixes_layouts=True, packing=("main",),
           column="dropout"),
    Recipe("scaffold", (("main", layout_scaffold),), trains_reasoning=True, mixes_layouts=True, packing=("main",),
           column="scaffold"),
    # thinking:200: the middle of the paper's 100/200/300 settings
    Recipe("thinking", (("main", layout_thinking),), default_mode="thinking:200", thinking=True,
           packing=("main",), column="thinking"),
)}
RECIPES: tuple[str, ...] = tuple(RECIPE_TABLE)  # the names, defined once: by the records
# Recipes whose training signal is the reasoning annotations (vla and thinking use none).
REASONING_RECIPES: tuple[str, ...] = tuple(n for n, r in RECIPE_TABLE.items() if r.trains_reasoning)


def get_recipe(name: str) -> Recipe:
    """The record of a recipe name (ConfigError naming the valid ones otherwise)."""
    return RECIPE_TABLE[check_recipe_name(name)]


def make_layout_fn(recipe_name: str, tokenizer, recipe_cfg: RecipeConfig, stage: Optional[str] = None,
                   with_info: bool = False) -> Callable[[dict, np.random.Generator], Any]:
    """fn(sample, rng) -> Layout for a recipe (and, for pretrain, a stage: reasoning | action).

    With `with_info=True` the fn returns (Layout, info) where info holds reasoning_steps (K),
    kept_steps, thinking_tokens, truncated (tokens cut to fit max_len) and form (which layout
    was built: vla, ecot, reasoning, dropout, scaffold, thinking).
    """
    recipe = get_recipe(recipe_name)
    validate_recipe_config(recipe_cfg)
    inner = recipe.layout(stage)
    if recipe.thinking and recipe_cfg.think_max + NUM_ACTION_TOKENS + 2 + 16 > recipe_cfg.max_len:
        log.warning("recipe.think_max=%d with recipe.max_len=%d: long thinking draws will be truncated "
                    "(raise max_len to about think_max + 64)", recipe_cfg.think_max, recipe_cfg.max_len)
    pieces = _Pieces(tokenizer)

    def layout_fn(sample: dict, rng: np.random.Generator):
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy Generator (np.random.default_rng(seed)), got {type(rng).__name__}")
        lay, info = inner(pieces, sample, rng, recipe_cfg)
        return (lay, info) if with_info else lay

    layout_fn.recipe = recipe_name  # type: ignore[attr-defined]
    layout_fn.stage = stage  # type: ignore[attr-defined]
    return layout_fn


# --------------------------------------------------------------------------------------
# Padding and batching (used by the loader)
# --------------------------------------------------------------------------------------


def effective_buckets(cfg: RecipeConfig) -> tuple[int, ...]:
    """The padded lengths in use: the buckets below max_len, then max_len itself (as the loader)."""
    return tuple(sorted({int(b) for b in cfg.buckets if 0 < int(b) < cfg.max_len}) + [int(cfg.max_len)])


def bucket_length(length: int, buckets: Sequence[int]) -> int:
    """The smallest bucket >= length."""
    for b in buckets:
        if b >= length:
            return int(b)
    raise ValueError(f"layout of {length} tokens is longer than the largest bucket {max(buckets)}; "
                     f"add a bucket or lower recipe.max_len")


def pad_layout(layout: Layout, length: int, pad_id: int) -> Layout:
    """Right-pad a layout to `length` with pad tokens (kind pad, no loss)."""
    n = len(layout.tokens)
    if n > length:
        raise ValueError(f"layout has {n} tokens, more than the padded length {length}")
    extra = length - n
    return Layout(np.concatenate([layout.tokens, np.full(extra, pad_id, np.int32)]),
                  np.concatenate([layout.loss_mask, np.zeros(extra, bool)]),
                  np.concatenate([layout.kind, np.full(extra, KIND["pad"], np.int8)]))


def collate(layouts: Sequence[Layout], pad_id: int, buckets: Sequence[int]) -> dict[str, np.ndarray]:
    """Stack layouts padded to the smallest bucket holding the longest: tokens/loss_mask/kind [B, L]."""
    if not layouts:
        raise ValueError("collate needs at least one layout")
    L = bucket_length(max(len(l.tokens) for l in layouts), buckets)
    padded = [pad_layout(l, L, pad_id) for l in layouts]
    return {"tokens": np.stack([l.tokens for l in padded]),
            "loss_mask": np.stack([l.loss_mask for l in padded]),
            "kind": np.stack([l.kind for l in padded])}


# --------------------------------------------------------------------------------------
# Test time
# --------------------------------------------------------------------------------------


def parse_mode(mode: str | Mode) -> Mode:
    """'direct' | 'reason' | 'thinking:N' (N >= 1) -> Mode; ConfigError otherwise."""
    if isinstance(mode, Mode):
        return mode
    if not isinstance(mode, str):
        raise ConfigError(f"decoding mode must be a string, got {mode!r}; valid: {', '.join(MODES)}")
    m = mode.strip()
    if m in ("direct", "reason"):
        return Mode(m, 0)
    if m.startswith("thinking:"):
        n = m[len("thinking:"):]
        if n.isascii() and n.isdigit() and int(n) >= 1:
            return Mode("thinking", int(n))
        raise ConfigError(f"decoding mode {mode!r}: N in thinking:N must be a positive integer, e.g. thinking:200")
    raise ConfigError(f"unknown decoding mode {mode!r}; valid: direct, reason, thinking:N (e.g. thinking:200)")


def default_mode(recipe_name: str) -> str:
    """The paper's test-time mode: ecot reasons, thinking uses 200 thinking tokens (the middle of
    its 100/200/300 settings), every other recipe decodes actions directly."""
    return get_recipe(recipe_name).default_mode


def inference_prefix(mode: str | Mode, instruction: str, tokenizer) -> np.ndarray:
    """int32[P]: the tokens given to the model before it generates (see module doc)."""
    m = parse_mode(mode)
    p = _Pieces(tokenizer)
    parts = [p.prompt(instruction)]
    if m.name == "thinking":
        parts.append(np.full(m.thinking_tokens, tokenizer.think_id, np.int32))
    if m.name in ("direct", "thinking"):
        parts.append(_one(tokenizer.action_marker_id))
    return np.concatenate(parts).astype(np.int32)


def generates_reasoning(mode: str | Mode) -> bool:
    """Whether the model generates reasoning (then ACTION:) before the 7 action tokens."""
    return parse_mode(mode).name == "reason"


# --------------------------------------------------------------------------------------
# Inspection (CLI)
# --------------------------------------------------------------------------------------


def layout_summary(layout: Layout, info: dict) -> dict:
    """Counts of one (possibly padded) layout, the CLI's JSON object."""
    by_kind = {k: int(np.sum(layout.kind == v)) for k, v in KIND.items()}
    loss_by_kind = {k: int(np.sum((layout.kind == v) & layout.loss_mask)) for k, v in KIND.items()}
    return {"reasoning_steps": int(info["reasoning_steps"]), "kept_steps": int(info["kept_steps"]),
            "thinking_tokens": int(info["thinking_tokens"]), "tokens_by_kind": by_kind,
            "loss_tokens_by_kind": loss_by_kind}


_COLOURS = {"prompt": "36", "thinking": "90", "reasoning": "33", "action_marker": "35", "action": "32",
            "eos": "31", "pad": "90"}


def format_layout(layout: Layout, tokenizer, colour: bool = False) -> str:
    """Runs of same (kind, loss) with their decoded text; '*' marks tokens that carry loss."""
    lines = []
    n = len(layout.tokens)
    i = 0
    while i < n:
        j = i
        while j < n and layout.kind[j] == layout.kind[i] and layout.loss_mask[j] == layout.loss_mask[i]:
            j += 1
        kind = KIND_NAMES[int(layout.kind[i])]
        mark = "*" if layout.loss_mask[i] else " "
        ids = layout.tokens[i:j]
        if kind == "thinking":
            text = f"' .' x {j - i}"
        elif kind == "pad":
            text = f"<pad> x {j - i}"
        elif kind == "eos":
            text = "<eos>"
        elif kind == "prompt" and ids[0] == tokenizer.bos_id:
            text = "<bos>" + tokenizer.decode(ids[1:], skip_special=False)
        else:
            text = tokenizer.decode(ids, skip_special=False)
        head = f"{mark}{kind:<13} {j - i:4d} | "
        if colour:
            head = f"\x1b[{_COLOURS[kind]}m{head}"
            text = f"{text}\x1b[0m"
        lines.append(head + text)
        i = j
    return "\n".join(lines)


def _load_tokenizer(args, ds, cfg):
    trained, _ = tokenizer_cache_paths(cfg, os.path.join(args.data, "tokenizers"), ds)
    path = args.tokenizer or trained
    if args.tokenizer or os.path.isfile(os.path.join(path, "tokenizer.json")) or cfg.tokenizer.text_path:
        what = "--tokenizer" if args.tokenizer else "tokenizer.text_path" if cfg.tokenizer.text_path else "tokenizer"
        try:  # a user's tokenizer.json gets the action codes the config needs, as in training
            return TextTokenizer.load(path, num_action_codes=num_action_codes(cfg.tokenizer))
        except (FileNotFoundError, ValueError) as e:
            raise UserError(f"{what} {path}: {e}") from None
    log.warning("no text tokenizer for these settings in %s (training fits and caches it there): fitting a BPE "
                "of %d on the dataset's texts, as training would", path, cfg.tokenizer.text_vocab)
    n_codes = cfg.tokenizer.vq_codes if cfg.tokenizer.action == "vq" else cfg.tokenizer.bins
    return TextTokenizer.train(ds.texts(), cfg.tokenizer.text_vocab, num_action_codes=n_codes)


def _action_codes_fn(args, ds, tokenizer, cfg):
    """step index -> 7 codes: the codes training uses (the VQ's, cached in DATA/tokenizers by the
    trainer; or the bin tokenizer's), else, before any VQ was fitted, 7 bins of the step's action."""


    cache = os.path.join(args.data, "tokenizers")
    _, vq_dir = tokenizer_cache_paths(cfg, cache, ds)
    path = action_codes_path(cfg, cache, vq_dir, ds) if vq_dir else ""
    if vq_dir and not os.path.isfile(path):
        log.warning("no VQ action tokenizer for these settings in %s yet (training fits it): showing each "
                    "step's action as 7 bin codes instead of the VQ's codes", vq_dir)
    if path and os.path.isfile(path):
        codes = np.load(path, mmap_mode="r")
        if codes.ndim != 2 or codes.shape[1] != NUM_ACTION_TOKENS or len(codes) != len(ds):
            raise UserError(f"{path} has shape {codes.shape}; expected ({len(ds)}, {NUM_ACTION_TOKENS})")
        return lambda i: np.asarray(codes[i], np.int32)
    from ecot_jax.tokenize import bins

    n_codes = getattr(tokenizer, "num_action_codes", 256)
    bin_tok = bins.BinTokenizer(ds.stats, int(n_codes))  # positional: n_bins
    return lambda i: np.asarray(bin_tok.encode(ds.step(i)["action"]), np.int32)


def main(argv: Optional[list[str]] = None) -> int:
    parser = make_parser("python -m ecot_jax.recipes",
                         "Show the token layouts a recipe builds from a dataset: each run of tokens with its "
                         "kind and whether it carries loss ('*').")
    parser.add_argument("--recipe", default=None, help=f"recipe ({', '.join(RECIPES)}); default: recipe.name")
    parser.add_argument("--stage", default=None, help="pretrain stage: reasoning (default) | action")
    parser.add_argument("--data", required=True, metavar="DIR", help="dataset directory (ecot_jax.data.store)")
    parser.add_argument("--n", type=int, default=4, help="number of sampled steps (cotrain shows 2N layouts)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", metavar="FILE", default=None, help="write per-layout counts as a JSON list")
    parser.add_argument("--tokenizer", metavar="DIR", default=None,
                        help="saved text tokenizer (default: DATA/tokenizers/text, else train a BPE)")
    parser.add_argument("--no-colour", action="store_true", help="plain text even on a terminal")
    args = parser.parse_args(argv)
    overrides = [f"recipe.name={args.recipe}"] if args.recipe else []
    cfg = resolve_config(args, overrides, echo=False)
    recipe = check_recipe_name(cfg.recipe.name)
    if args.n < 1:
        raise UserError(f"--n must be >= 1, got {args.n}")
    if args.seed < 0:
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    if args.out:
        raise UserError("--out: this tool writes nothing but --json FILE; pass --json instead")
    if args.json:  # checked before any layout is printed
        parent = os.path.dirname(os.path.abspath(args.json))
        if os.path.isdir(args.json) or not os.path.isdir(parent) or not os.access(parent, os.W_OK):
            raise UserError(f"--json {args.json}: cannot write a file there (give a file path in an existing, "
                            f"writable directory)")
    stage = args.stage
    if recipe == "pretrain" and stage is None:
        stage = "reasoning"
    if stage is not None and recipe != "pretrain":
        raise UserError(f"--stage applies only to --recipe pretrain (got recipe {recipe})")
    if recipe == "pretrain" and stage not in PRETRAIN_STAGES:
        raise UserError(f"--stage {stage!r}: valid stages for pretrain are {', '.join(PRETRAIN_STAGES)}")
    if not os.path.isdir(args.data):
        raise UserError(f"--data {args.data}: no such directory")
    try:
        from ecot_jax.data.store import open_dataset
    except ImportError as e:
        raise UserError(f"the dataset store is not available: {e}") from None
    try:
        ds = open_dataset(args.data)
    except (FileNotFoundError, ValueError) as e:
        raise UserError(f"--data {args.data}: {e}") from None
    if len(ds) == 0:
        raise UserError(f"--data {args.data}: the dataset has no steps")
    tokenizer = _load_tokenizer(args, ds, cfg)
    codes_of = _action_codes_fn(args, ds, tokenizer, cfg)
    layout_fn = make_layout_fn(recipe, tokenizer, cfg.recipe, stage=stage, with_info=True)
    buckets = effective_buckets(cfg.recipe)
    rng = np.random.default_rng(args.seed)
    n_layouts = args.n * batch_multiplier(recipe)
    pool = np.arange(len(ds))
    if drops_unannotated(cfg.data.drop_no_reasoning, recipe, stage or "main"):  # as training draws its samples
        pool = np.flatnonzero(ds.has_reasoning)
        if pool.size == 0:
            raise UserError(f"data.drop_no_reasoning is set but no step of {args.data} has reasoning")
    idx = pool[rng.integers(0, len(pool), size=n_layouts)]
    colour = sys.stdout.isatty() and not args.no_colour
    summaries = []
    print(f"recipe {recipe}" + (f" (stage {stage})" if stage else "") + f", {n_layouts} layouts, "
          f"'*' = carries loss, tokenizer vocab {tokenizer.vocab_size}")
    for j, i in enumerate(idx.tolist()):
        step = ds.step(i)
        sample = {"instruction": step["instruction"], "reasoning": step.get("reasoning"),
                  "action_codes": codes_of(i), "episode": step.get("episode"), "step": step.get("step")}
        try:
            lay, info = layout_fn(sample, rng)
        except ValueError as e:  # e.g. recipe.max_len too short for the prompt and actions
            raise UserError(f"dataset step {i}: {e}") from None
        padded = pad_layout(lay, bucket_length(len(lay.tokens), buckets), tokenizer.pad_id)
        summaries.append(layout_summary(padded, info))
        print(f"\n--- layout {j}: dataset step {i} (episode {step.get('episode')}, step {step.get('step')}), "
              f"form {info['form']}, K={info['reasoning_steps']} kept={info['kept_steps']} "
              f"thinking={info['thinking_tokens']} truncated={info['truncated']}, "
              f"{len(lay.tokens)} tokens -> bucket {len(padded.tokens)}, "
              f"{int(lay.loss_mask.sum())} with loss")
        print(format_layout(lay, tokenizer, colour=colour))
    if args.json:
        atomic_write_json(args.json, summaries, indent=1, newline=True)
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main_wrapper(main)())
