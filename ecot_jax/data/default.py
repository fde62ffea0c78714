"""The built-in default dataset: what `python -m ecot_jax.train` trains on without `--data`.

    path = ensure_default_dataset(cfg)                 # generated once into the cache, then reused
    held = ensure_default_dataset(cfg, heldout=True)   # its held-out demonstrations

The cache ($ECOT_CACHE/datasets, default ~/.cache/ecot_jax) names each dataset by the settings
that shape its demonstrations (suite, demonstrations per task, image size, seed, split, the
expert's noise and labels, the physics) and by the generator's version.
"""

from __future__ import annotations

import dataclasses
import logging
import os

import jax

from ecot_jax.config import Config, short_hash
from ecot_jax.data.generate import generate_dataset
from ecot_jax.fsutil import cache_root
from ecot_jax.parallel import barrier

log = logging.getLogger("ecot_jax.data.default")

# Bumped when the generator's output for the same settings changes, so that a cache written by
# an older version is not taken for the new one. 2: noise on position and yaw only, clean labels
# by default, action stats with min_range.
DEFAULT_DATA_VERSION = 2


def default_dataset_dir(cfg: Config) -> str:
    """Where the built-in dataset of these settings lives: $ECOT_CACHE/datasets/<name>, the name
    made of the settings that shape its demonstrations."""
    d = cfg.data
    name = f"{d.suite}_d{d.demos_per_task}_img{cfg.sim.image_size}_seed{d.seed}_{cfg.sim.split}_g{DEFAULT_DATA_VERSION}"
    # settings that change the demonstrations themselves name their own cache (defaults keep
    # the names that existing caches have)
    base = type(cfg.sim)()
    if cfg.sim.expert_noise != base.expert_noise:
        name += f"_noise{cfg.sim.expert_noise:g}"
    if cfg.sim.expert_labels != base.expert_labels:
        name += f"_{cfg.sim.expert_labels}"
    # the other settings that shape a demonstration (rates, settling, action scales, and an
    # episode limit above the default: see _generation_cfg)
    sim = _generation_cfg(cfg).sim
    changed = {k: getattr(sim, k) for k in ("control_hz", "physics_dt", "settle_steps", "max_steps",
                                            "action_pos_scale", "action_rot_scale")
               if getattr(sim, k) != getattr(base, k)}
    if changed:
        name += f"_sim{short_hash(changed)}"
    return os.path.join(cache_root(), "datasets", name)


def _generation_cfg(cfg: Config) -> Config:
    """The config the default dataset is generated with: the episode limit is at least the
    default's, so that short evaluation episodes (`sim.max_steps=40` in experiments/smoke.yaml)
    do not cut the demonstrations short; a longer limit gives longer demonstrations."""
    base = type(cfg.sim)().max_steps
    if cfg.sim.max_steps >= base:
        return cfg
    return cfg.replace(sim=dataclasses.replace(cfg.sim, max_steps=base))


DEFAULT_HELDOUT_DEMOS = 2  # held-out demonstrations per task beside the built-in default dataset


def ensure_default_dataset(cfg: Config, heldout: bool = False) -> str:
    """Generate the built-in default dataset once (its scenes over up to 4 processes); later runs
    reuse it. `heldout`: its held-out companion instead, DEFAULT_HELDOUT_DEMOS demonstrations per
    task with the next demo seed (never the training demonstrations' initial states), for the
    teacher-forced metrics that the default run logs (`heldout_*`)."""
    path = default_dataset_dir(cfg)
    seed, demos = cfg.data.seed, cfg.data.demos_per_task
    if heldout:
        path, seed, demos = path + "_heldout", seed + 1, DEFAULT_HELDOUT_DEMOS
    cfg = _generation_cfg(cfg)
    if os.path.exists(os.path.join(path, "info.json")):  # info.json is written last
        return path
    if jax.process_index() == 0:
        log.info("no --data given: generating the default %sdataset (%s, %d demos per task) into %s",
                 "held-out " if heldout else "", cfg.data.suite, demos, path)
        generate_dataset(cfg.data.suite, demos, path, cfg, split=cfg.sim.split, seed=seed, progress=True,
                         workers=max(1, min(4, os.cpu_count() or 1)))
    barrier("default-dataset")
    return path
