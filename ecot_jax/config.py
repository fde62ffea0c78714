"""Typed, frozen configuration for every part of ecot_jax, with named presets.

A run is described by one `Config` value: it can be printed, saved beside the outputs as
YAML, loaded back exactly, and changed from the command line with `--set a.b.c=value`.

    cfg = load_config(preset="tiny", yaml_file=None, overrides=["train.steps=10"])
    text = cfg.to_yaml(); assert Config.from_yaml(text) == cfg

Every value is checked against its field's type; an unknown key or a badly typed value
raises `ConfigError` naming the key, the expected type and the nearest valid key.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any, Optional

import yaml

from ecot_jax.errors import ConfigError
from ecot_jax.typed import coerce, deep_merge, field_type, from_plain, hints, nearest_hint, set_path, to_plain

SPLITS = ("standard", "perturb", "perturb_distractors")  # the suites' initial-state splits (sim.tasks)
SPLIT_LABELS = {"perturb_distractors": "perturb + distractors"}  # the paper's names, where they differ
RENAMED_SPLITS = {"distractors": "perturb_distractors"}  # earlier names, for the error message


def renamed_split_hint(name: str) -> str:
    """' (`old` is now `new` ...)' for a split's earlier name, else ''."""
    new = RENAMED_SPLITS.get(name)
    return f" (`{name}` is now `{new}`: the paper's {SPLIT_LABELS.get(new, new)})" if new else ""
# the names some keys take (model.layers maps them to dtypes and jax.checkpoint policies)
DTYPE_NAMES = ("float32", "bfloat16", "float16")
REMAT_POLICIES = ("none", "full", "save_dots", "save_dots_attn", "save_attn_out")
ATTENTION_IMPLS = ("auto", "xla", "cudnn")
STEMS = ("patch", "conv")
# model.vision: the ViT trained from scratch, or pretrained towers (model/towers.py): SigLIP, DINOv2
# (with registers), or both with their features concatenated (Prismatic's "dinosiglip", MiniVLA's)
VISION_BACKBONES = ("vit", "siglip", "dinov2", "dinosiglip")


# --------------------------------------------------------------------------------------
# Field metadata: bounds, choices and the resume policy of each key
# --------------------------------------------------------------------------------------

RESUME_POLICIES = ("refuse", "warn", "free")


def opt(default: Any, *, ge=None, gt=None, le=None, within: Optional[tuple] = None, choices: Optional[tuple] = None,
        why: Optional[str] = None, resume: Optional[str] = None):
    """A config field with its checks as metadata (`check_values` walks them): `ge`/`gt`/`le`
    bounds, `within=(lo, hi, closed)` (hi included when closed), `choices`, `why` (said with an
    upper bound), and `resume`: whether a `--resume` may change it (`free`), may change it with a
    warning (`warn`: optimisation settings), or refuses it (`refuse`, the default: it would
    continue the checkpoints as another run). Unset: the enclosing section's policy."""
    md = {k: v for k, v in dict(ge=ge, gt=gt, le=le, within=within, choices=choices, why=why, resume=resume).items()
          if v is not None}
    if resume is not None and resume not in RESUME_POLICIES:
        raise ValueError(f"resume={resume!r}: valid: {', '.join(RESUME_POLICIES)}")
    return field(default=default, metadata=md)


def section(cls, resume: Optional[str] = None):
    """A config section field (its keys inherit `resume` unless they set their own)."""
    return field(default_factory=cls, metadata={"resume": resume} if resume else {})


# --------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimConfig:
    """Simulation: suite, split, control and physics rates, camera."""

    suite: str = "core"  # task suite name (sim.tasks.SUITES): core, libero10, libero90
    split: str = opt("standard", choices=SPLITS)  # standard | perturb | perturb_distractors
    control_hz: int = opt(20, ge=1)  # policy/expert control rate
    physics_dt: float = opt(0.005, gt=0)  # physics timestep in seconds (substeps = 1/(hz*dt))
    image_size: int = opt(128, ge=16, le=512, why="the camera's square resolution")  # when data is generated; evaluation renders the model's
    settle_steps: int = opt(10, ge=0)  # no-op steps before the episode starts
    max_steps: int = opt(400, ge=1)  # control steps after settling before failure
    expert_noise: float = opt(0.05, ge=0)  # std of the expert's action noise (normalised units; position and yaw)
    # which action a demonstration records: "clean" (the step's noiseless expert action: DART-style
    # labels, the correction from the perturbed state the noise led to) or "executed" (noise
    # included, which the policy cannot predict); the trajectory is the same either way
    expert_labels: str = opt("clean", choices=('executed', 'clean'))
    action_pos_scale: float = opt(0.05, gt=0)  # m of end-effector target motion per unit action per step
    action_rot_scale: float = opt(0.5, gt=0)  # rad of target rotation per unit action per step


@dataclass(frozen=True)
class DataConfig:
    """Demonstration dataset: where it lives, how it is generated and loaded."""

    path: Optional[str] = None  # dataset dir; None -> the cached built-in default
    # held-out demonstrations (a dataset of other seeds, e.g. `generate --seed 1`): teacher-forced
    # metrics on them are logged as heldout_* (see train.eval_every); None -> none
    heldout_path: Optional[str] = opt(None, resume="free")
    suite: str = opt("core", resume="free")  # suite used when generating the default dataset
    demos_per_task: int = opt(20, ge=1, resume="free")  # demos per task for the built-in default dataset
    gen_batch: int = opt(64, ge=1, resume="free")  # environments per generation batch
    seed: int = opt(0, resume="free")
    chunk: int = opt(10, ge=1)  # action chunk length (steps)
    prefetch: int = opt(2, ge=0, resume="free")  # batches prepared ahead on a background thread
    drop_no_reasoning: bool = opt(False, resume="warn")  # drop steps without a reasoning annotation (not in pretrain's action stage)
    # pool this many steps' batches, sort the pool by layout length and batch neighbours
    # together (1: off). Less padding for mixed-length recipes; see ecot_jax/data/loader.py
    group_by_length: int = opt(1, ge=1, resume="warn")
    # sequence packing (ecot_jax/data/packing.py): several samples per row, each its own segment
    # (its own image tokens, attention and positions); the same samples, draws and loss as
    # unpacked. auto: the recipe's default (recipes.Recipe.packing) | on | off
    packing: str = opt("auto", choices=("auto", "on", "off"), resume="free")
    # packed rows' length in positions (image and text tokens); 0: the batch's unpacked length
    # (image tokens + its bucket), the most attention per token a packed row costs unpacked.
    # Longer rows pack long layouts (ecot) tighter at more attention per token
    pack_length: int = opt(0, ge=0, resume="free")
    # "module:function" of a user reasoning generator (LLM/VLM); None -> built-in templates
    reasoning_generator: Optional[str] = opt(None, resume="free")


@dataclass(frozen=True)
class TokenizerConfig:
    """Text BPE and action tokenizers."""

    text_vocab: int = opt(2048, ge=1)  # BPE vocabulary (before special/action tokens)
    text_path: Optional[str] = None  # a user's tokenizer.json to load instead of training
    action: str = opt("vq", choices=('vq', 'bins'))  # vq (7 tokens per 10-step chunk) | bins (7 tokens per step)
    bins: int = opt(256, ge=1, le=4096, why='each bin is a token of the vocabulary; OpenVLA uses 256')
    vq_path: Optional[str] = None  # trained VQ dir; None -> fit on the dataset
    vq_latent: int = opt(512, ge=1)
    vq_hidden: int = opt(128, ge=1)
    vq_levels: int = opt(7, ge=1)
    vq_codes: int = opt(256, ge=1, le=4096, why='each code is a token of the vocabulary; MiniVLA uses 256')
    vq_ema_decay: float = opt(0.8, within=(0.0, 1.0, False))
    vq_commitment: float = opt(5.0, ge=0)
    vq_commit_to: str = opt("each_level", choices=('each_level', 'final'))  # each_level (MiniVLA: every level's input) | final (the summed codes)
    # restart codes that fell out of use (MiniVLA has none): on little data they push every code
    # of level 0 into use, one code per few chunks, and the first action token becomes a hash
    # of the chunk that a policy cannot predict (experiments/RESULTS.md)
    vq_dead_code_restart: bool = False
    vq_dead_threshold: float = opt(1.0, ge=0)  # restart a code whose EMA count per batch falls below this
    vq_lr: float = opt(1e-3, gt=0)
    vq_batch: int = opt(1024, ge=1)
    vq_steps: int = opt(2000, ge=1)
    vq_holdout: float = opt(0.1, within=(0.0, 1.0, False))
    vq_seed: int = 0


@dataclass(frozen=True)
class Dinov2Config:
    """The DINOv2 tower's sizes (defaults: DINOv2-L/14 with 4 registers, MiniVLA's). With
    `model.init_dinov2` (or a Prismatic `model.init_from`) the checkpoint's config.json gives
    them, except `image_size`: the resolution this model runs the tower at."""

    width: int = opt(1024, ge=1)
    depth: int = opt(24, ge=2, why="the VLA takes the second-to-last block's output")
    heads: int = opt(16, ge=1)
    mlp: int = opt(4096, ge=1)
    patch: int = opt(14, ge=1)
    image_size: int = opt(224, ge=1)  # images are resized to this; position embeddings interpolated to it at import
    registers: int = opt(4, ge=0)  # register tokens after the CLS token (0: plain DINOv2)
    eps: float = opt(1e-6, gt=0)  # LayerNorm epsilon


@dataclass(frozen=True)
class SiglipConfig:
    """The SigLIP tower's sizes (defaults: SigLIP so400m/14 at 224, MiniVLA's); see Dinov2Config."""

    width: int = opt(1152, ge=1)
    depth: int = opt(27, ge=2, why="the VLA takes the second-to-last block's output")
    heads: int = opt(16, ge=1)
    mlp: int = opt(4304, ge=1)
    patch: int = opt(14, ge=1)
    image_size: int = opt(224, ge=1)  # images are resized to this (the checkpoint's own size, for now)
    eps: float = opt(1e-6, gt=0)  # LayerNorm epsilon


@dataclass(frozen=True)
class ModelConfig:
    """VLA = vision (a ViT, or pretrained DINOv2 / SigLIP towers) + projector + Qwen2-style decoder LM."""

    preset: str = "tiny"  # tiny | small | base | minivla (sets the sizes below)
    # vit: the ViT below, from scratch (patch, stem, vit_*); siglip | dinov2 | dinosiglip: pretrained
    # towers (model.siglip / model.dinov2 sizes, model.init_siglip / model.init_dinov2 weights) and
    # Prismatic's 3-layer projector
    vision: str = opt("vit", choices=VISION_BACKBONES)
    dinov2: Dinov2Config = section(Dinov2Config)
    siglip: SiglipConfig = section(SiglipConfig)
    patch: int = opt(16, ge=1)
    stem: str = opt("patch", choices=STEMS)  # patch (linear patch embedding) | conv (3x3 stride-2 convolutions; patch a power of 2)
    # random-crop augmentation: the crop's share of the image area in training (resized back;
    # inference takes the centred crop of the same size); 1 = off, OpenVLA / MiniVLA use 0.9
    crop_scale: float = opt(1.0, within=(0.05, 1.0, True))
    vit_width: int = opt(64, ge=1)
    vit_depth: int = opt(2, ge=1)
    vit_heads: int = opt(2, ge=1)
    vit_mlp: int = opt(128, ge=1)
    width: int = opt(64, ge=1)
    depth: int = opt(2, ge=1)
    heads: int = opt(4, ge=1)
    kv_heads: int = opt(2, ge=1)
    mlp: int = opt(128, ge=1)
    rope_theta: float = 10000.0
    tied_embeddings: bool = True
    dtype: str = opt("auto", choices=("auto",) + DTYPE_NAMES)  # compute dtype (auto: float32 on a CPU, bfloat16 on accelerators); parameters stay float32
    param_dtype: str = opt("float32", choices=DTYPE_NAMES)
    remat: str = opt("none", choices=REMAT_POLICIES, resume="free")  # none | full | save_dots | save_dots_attn | save_attn_out
    scan_layers: bool = True
    attention: str = opt("auto", choices=ATTENTION_IMPLS, resume="free")  # auto (cudnn on GPU in bf16, else xla) | xla | cudnn: jax.nn.dot_product_attention's implementation
    # local HF checkpoint dir to start from: a Qwen2 / Llama LM (the LM), or an OpenVLA / MiniVLA
    # (Prismatic) checkpoint (towers, projector and LM)
    init_from: Optional[str] = opt(None, resume="free")
    init_dinov2: Optional[str] = opt(None, resume="free")  # local HF Dinov2WithRegistersModel (or Dinov2Model) dir
    init_siglip: Optional[str] = opt(None, resume="free")  # local HF SiglipVisionModel (or SiglipModel) dir
    norm_eps: float = 1e-6  # RMSNorm epsilon (Qwen2's rms_norm_eps)
    decode_unroll: bool = opt(True, resume="free")  # unroll the layer scan inside the KV-cache decode step (speed)


@dataclass(frozen=True)
class RecipeConfig:
    """Which training recipe, and its knobs (PAPER.md)."""

    name: str = "vla"  # vla | ecot | pretrain | cotrain | dropout | scaffold | thinking
    reasoning_steps: Optional[int] = None  # pretrain stage-1 steps; None -> train.steps // 2
    cotrain_prob: float = opt(0.5, within=(0.0, 1.0, True))  # probability that a cotrain sample is reasoning-only
    think_min: int = opt(50, ge=0)
    think_max: int = 350
    max_len: int = opt(512, ge=11, why="room for a prompt and the 7 action tokens")  # longest token sequence (after the image); longer is truncated
    buckets: tuple[int, ...] = opt((32, 64, 128, 256, 512), resume="free")  # padded sequence lengths


@dataclass(frozen=True)
class MeshConfig:
    """Device mesh sizes; -1 means 'all remaining devices'."""

    data: int = -1
    fsdp: int = 1
    tensor: int = 1
    shard_threshold: int = opt(2**14, ge=0)  # parameters with fewer elements are replicated


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation, logging and checkpointing."""

    steps: int = opt(300, ge=1)
    batch_size: int = opt(16, ge=1)
    learning_rate: float = opt(1e-3, gt=0)
    schedule: str = opt("cosine", choices=('cosine', 'constant'))  # cosine | constant
    warmup_steps: int = opt(30, ge=0)
    end_lr_fraction: float = opt(0.1, within=(0.0, 1.0, True))
    weight_decay: float = opt(0.01, ge=0)
    grad_clip: float = opt(1.0, ge=0)
    grad_accum: int = opt(1, ge=1)
    seed: int = 0
    log_every: int = opt(10, ge=1, resume="free")
    ckpt_every: int = opt(100, ge=1, resume="free")
    # with data.heldout_path: teacher-forced metrics on train.eval_samples held-out samples every
    # this many steps (0: at every checkpoint) and at the end of each stage
    eval_every: int = opt(0, ge=0, resume="free")
    eval_samples: int = opt(256, ge=1, resume="free")
    keep_checkpoints: int = opt(3, ge=1, resume="free")
    async_checkpoint: bool = opt(True, resume="free")
    tensorboard: bool = opt(True, resume="free")
    mesh: MeshConfig = section(MeshConfig, resume="free")  # device layout


@dataclass(frozen=True)
class EvalConfig:
    """Rollout evaluation (PAPER.md protocol)."""

    seeds: int = opt(50, ge=1)
    seed_start: int = opt(0, ge=0)
    split: str = "standard"  # standard | perturb | perturb_distractors | all | a comma-separated list of splits
    mode: str = "auto"  # auto (the recipe's own: reason for ecot, else direct) | direct | reason | thinking:N
    batch: int = opt(0, ge=0)  # environments per wave; 0 -> all at once
    workers: int = opt(1, ge=1)  # processes the scenes are spread over (they compile side by side)
    prewarm: bool = True  # workers > 1: the parent compiles the policy's programs once, for all (compilation cache)
    # workers > 1: scenes that build and compile their programs at once; the others wait, so that
    # the first scenes step on the device while the rest compile on the host. 0 = auto: a quarter
    # of the CPU cores (at least 2) on an accelerator, no limit on the CPU (stepping there needs
    # the same cores as compiling)
    compile_slots: int = opt(0, ge=0)
    tasks: tuple[str, ...] = ()  # empty -> every task of the suite
    max_new_tokens: int = opt(400, ge=1)
    temperature: float = opt(0.0, ge=0)
    # greedy reasoning: tokens drafted per verify pass from each env's previous decision
    # (model/speculative.py; the output equals plain decoding's); 0 = off
    speculate: int = opt(0, ge=0, le=64, why="one verify pass feeds speculate + 1 tokens")
    video: int = opt(0, ge=0)


@dataclass(frozen=True)
class SweepConfig:
    """Sweep placement."""

    gpus_per_run: int = opt(0, ge=0)  # 0 -> every run sees all visible devices (parallel runs share them)
    parallel_runs: int = opt(1, ge=1)


class _Serialised:
    """YAML in and out, checked against the fields' types (Config and RunSpec)."""

    def to_dict(self) -> dict:
        return to_plain(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=False)

    @classmethod
    def from_dict(cls, d: dict):
        return from_plain(cls, d, prefix="")

    @classmethod
    def from_yaml(cls, text: str):
        d = yaml.safe_load(text) or {}
        if not isinstance(d, dict):
            raise ConfigError(f"{cls.__name__} YAML must be a mapping at the top level, got {type(d).__name__}")
        return cls.from_dict(d)


@dataclass(frozen=True)
class Config(_Serialised):
    """The whole configuration of one run."""

    preset: str = opt("tiny", resume="free")
    out: Optional[str] = opt(None, resume="free")  # output dir; None -> runs/<recipe> for train, <checkpoint>/eval for rollout
    sim: SimConfig = section(SimConfig, resume="free")  # the camera and physics of data and evaluation
    data: DataConfig = section(DataConfig)
    tokenizer: TokenizerConfig = section(TokenizerConfig)
    model: ModelConfig = section(ModelConfig)
    recipe: RecipeConfig = section(RecipeConfig)
    train: TrainConfig = section(TrainConfig, resume="warn")  # optimisation: may change on a resume (warned)
    eval: EvalConfig = section(EvalConfig, resume="free")
    sweep: SweepConfig = section(SweepConfig, resume="free")

    def replace(self, **kw) -> "Config":
        return replace(self, **kw)


@dataclass(frozen=True)
class RunSpec(_Serialised):
    """What a training run's model is, resolved once when the run starts and saved with it
    (RUN/assets/run_spec.yaml), so that no resolved value is written back into the user's
    config: the image size (the dataset's images; `sim.image_size` is the camera's resolution
    when data is generated), the vocabulary (the text tokenizer's ids, and the model's rows:
    padded to a multiple of 128), and the model's sizes (`model.init_from`'s config.json gives
    the LM's)."""

    image_size: int
    text_vocab: int  # the text tokenizer's ids
    vocab_size: int  # the model's embedding rows (text_vocab padded)
    model: ModelConfig

    @classmethod
    def of_config(cls, cfg: "Config", text_vocab: int, vocab_size: int) -> "RunSpec":
        """The spec of a run from before run specs, whose config held the resolved values."""
        return cls(int(cfg.sim.image_size), int(text_vocab), int(vocab_size), cfg.model)


# --------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------

# Model sizes by name; `model.preset` selects one (and the whole-config presets below).
MODEL_PRESETS: dict[str, dict[str, Any]] = {
    # tiny sees its 64 x 64 images in 8 x 8 patches: 16-pixel patches at 64 x 64 left the gripper's
    # position inside a patch to a linear map of 768 pixels, and one task was replayed 4 times in
    # 10 instead of 9 (experiments/RESULTS.md)
    "tiny": dict(vision="vit", patch=8, vit_width=64, vit_depth=2, vit_heads=2, vit_mlp=128, width=64, depth=2,
                 heads=4, kv_heads=2, mlp=128, rope_theta=10000.0, tied_embeddings=True),
    "small": dict(vision="vit", patch=16, vit_width=384, vit_depth=6, vit_heads=6, vit_mlp=1536, width=384, depth=8,
                  heads=6, kv_heads=2, mlp=1536, rope_theta=10000.0, tied_embeddings=True),
    "base": dict(vision="vit", patch=16, vit_width=768, vit_depth=6, vit_heads=12, vit_mlp=3072, width=768, depth=12,
                 heads=12, kv_heads=4, mlp=3072, rope_theta=1e6, tied_embeddings=True),
    # MiniVLA: DINOv2-L/14 (4 registers) + SigLIP so400m/14 at 224 (the model.dinov2 / model.siglip
    # defaults), Prismatic's projector, Qwen2.5-0.5B's LM shape; the vit_* sizes (ViT-B/16) apply
    # with model.vision=vit, the preset's shape before the pretrained towers
    "minivla": dict(vision="dinosiglip", patch=16, vit_width=768, vit_depth=12, vit_heads=12, vit_mlp=3072,
                    width=896, depth=24, heads=14, kv_heads=2, mlp=4864, rope_theta=1e6, tied_embeddings=True),
}

# Whole-config presets: section -> field overrides applied to the defaults.
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "tiny": {
        "model": dict(preset="tiny", **MODEL_PRESETS["tiny"]),
        "sim": dict(image_size=64),
        # 9,000 action steps: where the core suite's curve flattens (experiments/RESULTS.md); the
        # built-in pretrain run takes about 25 minutes on 2 CPU cores, 1,500 of them reasoning steps
        "train": dict(steps=9000, batch_size=16, learning_rate=1e-3, warmup_steps=30, log_every=50,
                      ckpt_every=1000),
        "tokenizer": dict(text_vocab=1024, vq_steps=1500, vq_batch=512),
        "recipe": dict(max_len=448, buckets=(32, 64, 128, 256, 448), think_min=50, think_max=350,
                       reasoning_steps=1500),
    },
    "small": {
        "model": dict(preset="small", **MODEL_PRESETS["small"]),
        "sim": dict(image_size=128),
        "train": dict(steps=5000, batch_size=64, learning_rate=5e-4, warmup_steps=200, log_every=50,
                      ckpt_every=1000),
        "tokenizer": dict(text_vocab=4096, vq_steps=4000),
        "data": dict(demos_per_task=20),
    },
    "base": {
        "model": dict(preset="base", **MODEL_PRESETS["base"]),
        "sim": dict(image_size=128),
        "train": dict(steps=20000, batch_size=128, learning_rate=3e-4, warmup_steps=1000, log_every=100,
                      ckpt_every=2000),
        "tokenizer": dict(text_vocab=8192, vq_steps=10000),
        "data": dict(demos_per_task=50, suite="libero90"),
    },
    "minivla": {
        "model": dict(preset="minivla", **MODEL_PRESETS["minivla"], remat="save_dots_attn"),
        "sim": dict(image_size=224),
        "train": dict(steps=200000, batch_size=128, learning_rate=2e-4, warmup_steps=2000, log_every=100,
                      ckpt_every=5000, mesh=dict(data=1, fsdp=-1)),
        "tokenizer": dict(text_vocab=16384, vq_steps=20000),
        "data": dict(demos_per_task=50, suite="libero90"),
    },
}


def short_hash(obj: Any) -> str:
    """10 hex digits of a JSON-able value's SHA-1 (keys sorted): a cache name that changes with
    the settings it was made with."""
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


def preset_config(name: str) -> Config:
    """The `Config` of a named preset."""
    if not isinstance(name, str) or name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}"
                          + nearest_hint(str(name), PRESETS))
    d: dict[str, Any] = {"preset": name}
    for section, vals in PRESETS[name].items():
        d[section] = dict(vals)
    return Config.from_dict(d)


# --------------------------------------------------------------------------------------
# Loading and overrides
# --------------------------------------------------------------------------------------


def read_yaml_file(path: str, what: str) -> Any:
    """The YAML document in `path`; ConfigError naming `what` (e.g. "config file") and the
    problem when the file is missing, a directory, not UTF-8 text or not valid YAML."""
    try:
        with open(path) as f:
            return yaml.safe_load(f)
    except FileNotFoundError:
        raise ConfigError(f"{what} not found: {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"{what} {path} is a directory; give a YAML file") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{what} {path} is not UTF-8 text ({e.reason} at byte {e.start}); give a YAML file") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{what} {path} is not valid YAML: {e}") from None


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """A nested config dict (`Config.to_dict()`) as {dotted.key: value}; tuples as lists."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
    return out


def load_config(preset: Optional[str] = None, yaml_file: Optional[str] = None,
                overrides: Optional[list[str]] = None) -> Config:
    """Preset (default: the YAML's `preset` key, else `tiny`), then the YAML file, then overrides.

    A YAML file may be partial: it is applied on top of its preset. Each override is
    `dotted.key=value`; `model.preset=NAME` also applies that model's sizes.
    """
    file_dict: dict = {}
    if yaml_file is not None:
        file_dict = read_yaml_file(yaml_file, "config file") or {}
        if not isinstance(file_dict, dict):
            raise ConfigError(f"config file {yaml_file} must hold a mapping, got {type(file_dict).__name__}")
    name = preset or file_dict.get("preset") or "tiny"
    cfg = preset_config(name)
    if file_dict:
        base = cfg.to_dict()
        model_preset = (file_dict.get("model") or {}).get("preset") if isinstance(file_dict.get("model"), dict) else None
        if model_preset is not None:
            if not isinstance(model_preset, str) or model_preset not in MODEL_PRESETS:
                raise ConfigError(f"model.preset: unknown model preset {model_preset!r}; valid: "
                                  f"{', '.join(MODEL_PRESETS)}" + nearest_hint(str(model_preset), MODEL_PRESETS))
            base["model"].update(MODEL_PRESETS[model_preset])
        merged = deep_merge(base, file_dict)
        merged["preset"] = name
        cfg = Config.from_dict(merged)
    for ov in overrides or []:
        cfg = apply_override(cfg, ov)
    check_values(cfg)
    return cfg


def key_specs(cls=None, prefix: str = "", inherited: str = "refuse") -> dict[str, dict]:
    """Every config key (dotted) with its field metadata (`opt`) and its resume policy, the
    nearest one set on it or on a section above it (default `refuse`)."""
    cls = Config if cls is None else cls
    out: dict[str, dict] = {}
    for f in fields(cls):
        tp = hints(cls)[f.name]
        md = dict(f.metadata)
        policy = md.get("resume", inherited)
        if is_dataclass(tp):
            out.update(key_specs(tp, prefix + f.name + ".", policy))
        else:
            out[prefix + f.name] = {**md, "resume": policy}
    return out


def resume_policy(key: str) -> str:
    """`refuse`, `warn` or `free`: what a `--resume` with another value of `key` does."""
    return _KEY_SPECS.get(key, {}).get("resume", "refuse")


def parse_splits(value: str, key: str = "eval.split") -> tuple[str, ...]:
    """The splits that `value` names: one split, `all` (the three), or a comma-separated list
    (e.g. `standard,perturb`), in the order given, each once. ConfigError names a bad one."""
    names = [p.strip() for p in str(value).split(",")]
    out: list[str] = []
    for n in [s for p in names for s in (SPLITS if p == "all" else (p,))]:
        if n not in SPLITS:
            hint = renamed_split_hint(n) or nearest_hint(n, SPLITS + ("all",))
            raise ConfigError(f"{key}={value!r}: {n!r} is not a split; valid: {', '.join(SPLITS)}, all, or a "
                              "comma-separated list such as standard,perturb" + hint)
        if n not in out:
            out.append(n)
    return tuple(out)


def check_values(cfg: Config) -> None:
    """Raise `ConfigError` naming the first key whose value is out of range or not a valid choice
    (each field's `opt` metadata: bounds, choices), then the keys that depend on each other.

    Run on every loaded config (and by `sweep --dry-run` on every run's), so a bad `--set`
    fails before any data is generated, anything written or any program compiled. What needs
    more than the config is checked as early as it can be: the recipe's name against the
    recipes (`recipes.check_recipe_name`), the mesh against the devices there are
    (`parallel.resolve_mesh_shape`, at the start of training), the image size against the
    dataset's images, and a `model.init_from` checkpoint's sizes once its config.json is read.
    """
    check_fields(cfg)
    parse_splits(cfg.eval.split)
    if cfg.model.vision == "vit" and cfg.model.patch >= 1 and cfg.sim.image_size % cfg.model.patch:
        raise ConfigError(f"sim.image_size={cfg.sim.image_size} must be a multiple of model.patch="
                          f"{cfg.model.patch} (the ViT's patches tile the image); e.g. 64, 128 or 224")
    control_substeps(cfg.sim)
    check_model_sizes(cfg.model)
    check_recipe_knobs(cfg.recipe)
    check_mesh_sizes(cfg.train.mesh)


def check_fields(obj: Any, prefix: str = "") -> None:
    """Check the values of `obj` (a Config or one of its sections) against their fields' `opt`
    metadata; raise `ConfigError` naming the first bad key (`prefix`: the section's dotted name,
    e.g. "model.")."""
    values = flatten(to_plain(obj), prefix)
    for key, v in values.items():  # every bound check below would pass NaN
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{key}={v!r} must be a finite number")
    for key, md in key_specs(type(obj), prefix).items():
        v = values[key]
        if v is None:  # an Optional key left unset (bounds apply to set values)
            continue
        why = f" ({md['why']})" if "why" in md else ""
        if "le" in md and v > md["le"]:
            raise ConfigError(f"{key}={v!r} must be <= {md['le']}{why}")
        if "ge" in md and v < md["ge"]:
            raise ConfigError(f"{key}={v!r} must be >= {md['ge']}{why}")
        if "gt" in md and not v > md["gt"]:
            raise ConfigError(f"{key}={v!r} must be > {md['gt']}")
        if "within" in md:
            lo, hi, closed = md["within"]
            if not (lo <= v <= hi if closed else lo <= v < hi):
                raise ConfigError(f"{key}={v!r} must lie in [{lo:g}, {hi:g}{']' if closed else ')'}")
        if "choices" in md and v not in md["choices"]:
            valid = md["choices"]
            raise ConfigError(f"{key}={v!r} is not valid; valid: {', '.join(valid)}" + nearest_hint(str(v), valid))


def check_recipe_knobs(r: "RecipeConfig") -> None:
    """The recipe section's values and the keys in it that depend on each other."""
    check_fields(r, "recipe.")
    if r.think_max < r.think_min:
        raise ConfigError(f"recipe.think_max={r.think_max} must be >= recipe.think_min={r.think_min}")
    if r.reasoning_steps is not None and r.reasoning_steps < 0:
        raise ConfigError(f"recipe.reasoning_steps={r.reasoning_steps} must be >= 0 (or null: train.steps // 2)")
    if not r.buckets or any(int(b) < 1 for b in r.buckets):
        raise ConfigError(f"recipe.buckets={list(r.buckets)} must be one or more positive lengths")


def check_model_sizes(m: "ModelConfig") -> None:
    """The model keys that depend on each other: heads divide widths, rotary needs an even head
    size, the conv stem halves the image per layer (and each key's own bounds and choices).
    Raise `ConfigError` naming the keys."""
    check_fields(m, "model.")
    for name in ("patch", "vit_width", "vit_depth", "vit_heads", "vit_mlp", "width", "depth", "heads",
                 "kv_heads", "mlp"):
        if getattr(m, name) <= 0:
            raise ConfigError(f"model.{name}={getattr(m, name)} must be positive")
    if m.width % m.heads:
        raise ConfigError(f"model.width={m.width} is not divisible by model.heads={m.heads}")
    if (m.width // m.heads) % 2:
        raise ConfigError(f"the head size model.width/model.heads = {m.width}/{m.heads} = {m.width // m.heads} "
                          f"must be even (rotary positions rotate pairs of channels)")
    if m.heads % m.kv_heads:
        raise ConfigError(f"model.heads={m.heads} is not divisible by model.kv_heads={m.kv_heads}")
    if m.vit_width % m.vit_heads:
        raise ConfigError(f"model.vit_width={m.vit_width} is not divisible by model.vit_heads={m.vit_heads}")
    if m.stem == "conv" and (m.patch < 2 or m.patch & (m.patch - 1)):
        raise ConfigError(f"model.stem=conv halves the image once per layer: model.patch={m.patch} must be a "
                          f"power of 2 (2, 4, 8, 16, ...)")
    if m.attention == "cudnn" and m.dtype not in ("auto", "bfloat16", "float16"):
        raise ConfigError(f"model.attention=cudnn needs model.dtype=bfloat16 (or float16), got {m.dtype}")
    check_towers(m)


def vision_towers(m: "ModelConfig") -> tuple[str, ...]:
    """The pretrained towers `model.vision` uses, in the order their features are concatenated
    (Prismatic's: DINOv2 first); () for the ViT."""
    return {"vit": (), "siglip": ("siglip",), "dinov2": ("dinov2",), "dinosiglip": ("dinov2", "siglip")}[m.vision]


def check_towers(m: "ModelConfig") -> None:
    """The pretrained towers' sizes (heads divide the width, patches tile the image, both towers of
    `dinosiglip` give the same grid of tokens) and the `model.init_*` keys against `model.vision`."""
    towers = vision_towers(m)
    for name in towers:
        t = getattr(m, name)
        if t.width % t.heads:
            raise ConfigError(f"model.{name}.width={t.width} is not divisible by model.{name}.heads={t.heads}")
        if t.image_size % t.patch:
            raise ConfigError(f"model.{name}.image_size={t.image_size} is not a multiple of model.{name}.patch="
                              f"{t.patch} (the tower's patches tile its image); e.g. 224 for patch 14")
    if len(towers) == 2:
        d, s = m.dinov2, m.siglip
        if d.image_size // d.patch != s.image_size // s.patch:
            raise ConfigError(f"model.vision=dinosiglip concatenates the towers' patch features: their grids must "
                              f"match, but model.dinov2 gives {d.image_size}/{d.patch} = {d.image_size // d.patch} and "
                              f"model.siglip {s.image_size}/{s.patch} = {s.image_size // s.patch} patches a side")
    for name in ("dinov2", "siglip"):
        if getattr(m, f"init_{name}") and name not in towers:
            uses = {"dinov2": "dinov2 or dinosiglip", "siglip": "siglip or dinosiglip"}[name]
            raise ConfigError(f"model.init_{name} is set, but model.vision={m.vision} has no {name} tower; set "
                              f"model.vision to {uses}, or unset model.init_{name}")


MESH_AXES = ("data", "fsdp", "tensor")


def check_mesh_sizes(mesh: "MeshConfig") -> None:
    """The mesh sizes' own rules (the device count is checked where the mesh is made)."""
    sizes = [mesh.data, mesh.fsdp, mesh.tensor]
    for name, v in zip(MESH_AXES, sizes):
        if v == 0 or v < -1:
            raise ConfigError(f"train.mesh.{name}={v}: mesh sizes must be positive or -1 (all remaining devices)")
    if sizes.count(-1) > 1:
        raise ConfigError(f"train.mesh: at most one of data/fsdp/tensor may be -1, got "
                          f"{dict(zip(MESH_AXES, sizes))}")


def control_substeps(sim: SimConfig) -> int:
    """Physics steps per control step; ConfigError unless sim.physics_dt divides the control period."""
    sub = 1.0 / (max(sim.control_hz, 1e-9) * sim.physics_dt) if sim.physics_dt > 0 else 0.0
    if sim.control_hz <= 0 or abs(sub - round(sub)) > 1e-6 or round(sub) < 1:
        raise ConfigError(f"sim.physics_dt={sim.physics_dt:g} must divide the control period "
                          f"1/sim.control_hz={1.0 / max(sim.control_hz, 1):.4g} s into whole substeps")
    return int(round(sub))


def apply_override(cfg: Config, override: str) -> Config:
    """Apply one `a.b.c=value` override, checked against the field's type."""
    if "=" not in override:
        raise ConfigError(f"override {override!r} must look like key=value, e.g. train.steps=100")
    key, raw = override.split("=", 1)
    key = key.strip()
    path = key.split(".")
    tp = field_type(Config, path, key)
    value = parse_value(raw, tp, key)
    if key == "model.preset":
        if value not in MODEL_PRESETS:
            raise ConfigError(f"model.preset: unknown model preset {value!r}; valid: {', '.join(MODEL_PRESETS)}"
                              + nearest_hint(value, MODEL_PRESETS))
        cfg = replace(cfg, model=replace(cfg.model, preset=value, **MODEL_PRESETS[value]))
        return cfg
    if key == "preset":
        raise ConfigError("preset cannot be changed with --set; use --preset NAME")
    return set_path(cfg, path, value)


def parse_value(raw: str, tp: Any, key: str) -> Any:
    """Parse a command-line string into a value of type `tp` (YAML syntax for lists)."""
    raw = raw.strip()
    try:
        obj = yaml.safe_load(raw) if raw != "" else ""
    except yaml.YAMLError:
        obj = raw
    return coerce(obj, tp, key, raw=raw, root=Config)


_KEY_SPECS: dict[str, dict] = key_specs()  # every key's checks and resume policy, from the fields' metadata
