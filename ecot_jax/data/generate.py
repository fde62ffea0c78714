"""Demonstration generation: the scripted expert in the batched MJX env, recorded and annotated.

    python -m ecot_jax.data.generate --suite core --demos-per-task 4 --out DIR [--split standard]
        [--seed 0] [--tasks A,B] [--workers N] [--extend] [--config FILE] [--set sim.image_size=64 ...]

    info = generate_dataset("core", 4, "DIR", cfg)          # the Python API (the trainer's cache)

For each scene of the suite, all its tasks x demos run as one vmapped batch, in waves of
`data.gen_batch` environments. One control step (expert act + env step + camera render +
object boxes + gripper pixel) is a single jitted function, and the episode loop is a
`lax.scan` over chunks of `SCAN_CHUNK` steps, so the whole rollout stays on the device (the
accelerator when there is one, else the CPU); only each finished chunk comes to the host.
The settling steps run inside the same scanned program and the initial states are built on
the host (`env.reset_host`), so one scene costs one XLA compilation (about 1.5 min on a
small shared CPU; the rollout itself is a few ms per environment step).

The episode: `sim.settle_steps` no-op steps (gripper open, not recorded), then the expert
until the task's goal holds or `sim.max_steps` steps have passed. A successful episode is
recorded up to and including its success step plus `POST_SUCCESS_STEPS` (8 = 0.4 s at 20 Hz)
more steps of the expert, so the release and the start of the retreat are visible (the
goal usually holds while the object is still in the fingers). Only successful episodes are
kept, as in the paper; `DIR/info.json["generation"]` counts the episodes and steps kept and
dropped per task.

Each recorded step holds: the camera image (sim.image_size), proprioception (the env's 8
numbers: end-effector pose and gripper opening), the 7-D action (by default, `sim.expert_labels=clean`,
that step's noiseless expert action, DART-style: the expert's correction from the state its
noise led to; `executed` records the action with the noise instead: the same trajectory,
labels a policy cannot predict), the instruction, and one
`ReasoningRecord` made on the host by `ecot_jax.data.annotate` from privileged facts
(gripper pixel, visible-object boxes, object positions, the expert's phase).

Seeds: demo `d` of a run with `--seed S` resets its environment with
`DEMO_SEED_OFFSET + S * MAX_DEMOS_PER_TASK + d`. Evaluation uses seeds
`eval.seed_start + 0..eval.seeds-1` (0..49 by default), so demonstrations never start
from an evaluation initial state as long as evaluation seeds stay below `DEMO_SEED_OFFSET`.

Resume: each wave is flushed as one atomic shard, so after an interruption the same command
(same DIR) skips every (task, demo) already on disk (`DatasetWriter.done_keys`) and every
demo already recorded as dropped, and continues; the dataset is complete once `info.json`
exists. The same command on a finished dataset has nothing to do and changes nothing. A run
that asks for other demos (other --tasks or --demos-per-task) than the dataset in DIR holds,
finished or interrupted, is refused, so that info.json's counts always describe what is on
disk; `--extend` (`extend=True`) adds what is missing instead: the dataset then holds the
demos of both requests (the union of the tasks, the larger number of demos per task).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import sys
import time
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from tqdm import tqdm

from ecot_jax.cli import main_wrapper, make_parser, resolve_config
from ecot_jax.config import SPLITS, Config
from ecot_jax.data import annotate
from ecot_jax.data.store import DatasetWriter, iter_episodes, open_dataset
from ecot_jax.errors import ConfigError, UserError
from ecot_jax.fsutil import atomic_write_text
from ecot_jax.sim.env import NOOP
from ecot_jax.sim.episode import closed_loop_program
from ecot_jax.sim.geometry import camera_axes, euler_to_mat_np
from ecot_jax.sim.render import Renderer
from ecot_jax.sim.scenes import FINGER_OPEN
from ecot_jax.sim.tasks import get_suite, uses_pool
from ecot_jax.workers import run_all, task_groups

log = logging.getLogger(__name__)

DEMO_SEED_OFFSET = 1_000_000  # demo seeds live at and above this; evaluation seeds below it
MAX_DEMOS_PER_TASK = 100_000  # seed stride between runs with different --seed
POST_SUCCESS_STEPS = 8  # steps recorded after the success step (release visible)
SCAN_CHUNK = 40  # control steps per on-device lax.scan chunk


def demo_seed(seed: int, demo: int) -> int:
    """The environment seed of demo `demo` of a run with `--seed seed` (see the docstring)."""
    if not 0 <= demo < MAX_DEMOS_PER_TASK:
        raise UserError(f"demo index {demo} out of range 0..{MAX_DEMOS_PER_TASK - 1}")
    s = DEMO_SEED_OFFSET + int(seed) * MAX_DEMOS_PER_TASK + int(demo)
    if not 0 <= seed or s >= 2**31:
        raise UserError(f"--seed {seed} is out of range: use 0..{(2**31 - DEMO_SEED_OFFSET) // MAX_DEMOS_PER_TASK - 1}")
    return s


# --------------------------------------------------------------------------------------
# What the annotator needs to know about a scene: entities and the phases of each task
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SceneTables:
    """Host tables of one scene: entities with a position source, boxable bodies, phases."""

    names: tuple[str, ...]  # entity display names (objects, fixtures, parts)
    body_ids: np.ndarray  # int32[n]: body whose xpos is the entity's position, or -1
    site_ids: np.ndarray  # int32[n]: site whose xpos is the position (when body_ids is -1)
    boxed: tuple[int, ...]  # entity indices that get boxes (objects and fixtures)
    box_geoms: tuple[tuple[int, ...], ...]  # their geom ids (renderer segmentation)
    phase_kinds: tuple[tuple[str, ...], ...]  # per task: Subtask kind of each phase
    phase_objects: tuple[tuple[int, ...], ...]  # per task: entity index of each phase's object
    phase_targets: tuple[tuple[int, ...], ...]  # per task: entity index of each phase's destination


def scene_tables(env, renderer) -> SceneTables:
    """Entities (objects, fixtures, their parts) and per-task phase metadata for annotation."""

    m = env.mj_model
    cs = env.cs
    names: list[str] = []
    bodies: list[int] = []
    sites: list[int] = []
    index: dict[str, int] = {}

    def add(key: str, display: str, body: int = -1, site: int = -1) -> int:
        index[key] = len(names)
        names.append(display)
        bodies.append(body)
        sites.append(site)
        return index[key]

    for body_name, display in zip(env.object_bodies, env.object_names):
        add(body_name, display, body=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body_name))
    for it in cs.spec.fixtures:
        add(it.name, cs.assets[it.name].display, body=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, it.name))
    boxed = tuple(range(len(names)))
    box_geoms = tuple(tuple(g) for g in renderer.object_geom_ids(list(env.object_bodies) +
                                                                  [it.name for it in cs.spec.fixtures]))
    grip_of: dict[str, int] = {}
    for pname, part in cs.parts.items():
        site_name = (part.region_site or part.site) if part.kind == "region" else part.site
        site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site_name)
        add(pname, part.display, site=site)
        if part.kind != "region":  # what the fingers hold: "handle of the top drawer", "knob of the stove"
            word = "knob" if part.kind == "knob" else "handle"
            grip_of[pname] = add(pname + "/grip", f"{word} of the {part.display}", site=site)

    kinds, objs, tgts = [], [], []
    for task in env.tasks:
        k_, o_, t_ = [], [], []
        for prim in task.program:
            if prim.kind == "pick_place":
                o, t = index[prim.obj], index[prim.target]
                k_ += ["reach", "grasp", "carry", "release"]
                o_ += [o, o, o, o]
                t_ += [-1, t, t, t]
            else:
                part = index[prim.target]
                grip = grip_of.get(prim.target, part)
                k_ += ["reach_handle", "grasp_handle", prim.kind, "release_handle"]
                o_ += [grip, grip, part, grip]
                t_ += [part, part, -1, part]
        if len(k_) != len(task.plan):
            raise ValueError(f"task {task.name}: {len(task.plan)} plan phrases but {len(k_)} expert phases")
        kinds.append(tuple(k_))
        objs.append(tuple(o_))
        tgts.append(tuple(t_))
    return SceneTables(tuple(names), np.asarray(bodies, np.int32), np.asarray(sites, np.int32), boxed, box_geoms,
                       tuple(kinds), tuple(objs), tuple(tgts))


# --------------------------------------------------------------------------------------
# The on-device rollout: one jitted control step, scanned in chunks
# --------------------------------------------------------------------------------------


def make_rollout_chunk(env, expert, renderer, tables: SceneTables, chunk: int = SCAN_CHUNK,
                       settle_steps: int = 0):
    """A jitted fn(state, expert_state, keys, t0) -> ((state, expert_state), record) running
    `chunk` control steps from step t0; record arrays have a leading [chunk, B] (observation
    before the action; `success` is the latched goal flag after the step).

    Steps t < settle_steps are the settling no-ops (`env.settle`'s semantics: action
    [0,0,0,0,0,0,-1], the expert does not advance, and after the last one the step counter
    and success flags are reset); their records are discarded by the caller. Doing the
    settle inside the same program avoids compiling a second physics program. `keys` [B] are
    per-episode keys: expert step k's noise is `fold_in(keys[b], k)`, so an episode does not
    depend on which others share its batch (resume gives the same demonstrations)."""
    use_body = jnp.asarray(tables.body_ids >= 0)
    body_ids = jnp.asarray(np.maximum(tables.body_ids, 0))
    site_ids = jnp.asarray(np.maximum(tables.site_ids, 0))
    box_geoms = [list(g) for g in tables.box_geoms]
    proprio = jax.vmap(env.proprio_single)
    if env.cfg.expert_labels not in ("executed", "clean"):
        raise ConfigError(f"sim.expert_labels={env.cfg.expert_labels!r}; valid: executed, clean")
    clean_labels = env.cfg.expert_labels == "clean"
    labelled = jax.vmap(expert.act_single_labelled)
    noop = jnp.asarray(NOOP, jnp.float32)
    S = int(settle_steps)

    def observe(state):  # the camera and the privileged facts, before the step's action
        d = state.data
        obs = renderer.render_data(d)
        boxes, visible = renderer.boxes(obs["seg"], box_geoms)
        uv, gvis = renderer.gripper_pixel(obs["seg"])
        pos = jnp.where(use_body[None, :, None], d.xpos[:, body_ids], d.site_xpos[:, site_ids])
        return {"image": obs["rgb"], "proprio": proprio(state), "boxes": boxes, "visible": visible,
                "gripper": jnp.where(gvis[:, None], jnp.round(uv), -1.0).astype(jnp.int32), "pos": pos}

    def act(es, state, keys, _x, t):  # expert step k's noise: fold_in(keys[b], k)
        k = jnp.maximum(t - S, 0)
        es2, action, clean, phase = labelled(es, state, jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, k))
        return es2, action, (clean, phase)

    def record(rec, after, action, aux, settling):
        clean, phase = aux
        label = jnp.where(settling, noop[None], clean) if clean_labels else action
        return {**rec, "action": label, "phase": phase, "success": after.success}

    return closed_loop_program(env, act, chunk, settle=S, observe=observe, record=record,
                               step=jax.vmap(env.step_single))


def episode_keys(env, task_idx: np.ndarray, seeds: np.ndarray):
    """Per-episode expert-noise keys [B], from (task, seed) only."""

    ids = np.array([env.tasks[int(t)].stable_id & 0x7FFFFFFF for t in task_idx], np.int64)
    base = jax.vmap(jax.random.PRNGKey)(jnp.asarray(np.asarray(seeds, np.int64) & 0x7FFFFFFF, jnp.uint32))
    return jax.vmap(jax.random.fold_in)(base, jnp.asarray(ids, jnp.uint32))


def rollout_wave(env, expert, run_chunk, task_idx: np.ndarray, seeds: np.ndarray, split: str,
                 max_steps: int, settle_steps: int) -> tuple[dict, np.ndarray]:
    """Run one batch of episodes; returns (host records [T, B, ...] without the settling
    steps, success step int[B] with -1 = failed).

    Stops as soon as every episode has succeeded and run `POST_SUCCESS_STEPS` more steps, or
    has failed (`max_steps` steps without success). `run_chunk` must have been made with the
    same `settle_steps`."""
    state = env.reset_host(task_idx, seeds, split)
    es = expert.init(state)
    keys = episode_keys(env, task_idx, seeds)
    parts: list[dict] = []
    B = len(task_idx)
    succ_step = np.full(B, -1, np.int64)
    t_abs = 0  # absolute scan step (settling included)
    while True:
        (state, es), rec = run_chunk(state, es, keys, np.int32(t_abs))
        rec = {k: np.asarray(v) for k, v in rec.items()}
        n = rec["success"].shape[0]
        drop = max(0, settle_steps - t_abs)  # settling records of this chunk
        t_abs += n
        if drop >= n:
            continue
        rec = {k: v[drop:] for k, v in rec.items()}
        t0 = sum(p["success"].shape[0] for p in parts)  # episode step of this chunk's first record
        parts.append(rec)
        s = rec["success"]  # [n, B]
        first = np.where(s.any(0), s.argmax(0) + t0, -1)
        new = (succ_step < 0) & (first >= 0) & (first < max_steps)
        succ_step[new] = first[new]
        t_total = t0 + s.shape[0]
        finished = np.where(succ_step >= 0, t_total >= succ_step + 1 + POST_SUCCESS_STEPS, t_total >= max_steps)
        if finished.all() or t_total >= max_steps + POST_SUCCESS_STEPS:
            break
    out = {k: np.concatenate([p[k] for p in parts], 0) for k in parts[0]}
    return out, succ_step


# --------------------------------------------------------------------------------------
# Host side: records -> annotated episodes
# --------------------------------------------------------------------------------------


def episode_facts(task, tables: SceneTables, task_idx: int, rec: dict, b: int, length: int,
                  axes: np.ndarray, success_step: Optional[int], finger_open: float) -> annotate.EpisodeFacts:
    """The annotator's view of episode `b` of a wave (its first `length` steps)."""
    L = length
    prop = rec["proprio"][:L, b].astype(np.float64)  # xyz, roll, pitch, yaw, opening, grip cmd
    n = len(tables.names)
    k = len(tables.boxed)
    boxes = np.full((L, n, 4), -1, np.int64)
    visible = np.zeros((L, n), bool)
    boxes[:, :k] = rec["boxes"][:L, b]
    visible[:, :k] = rec["visible"][:L, b]
    return annotate.EpisodeFacts(
        instruction=task.instruction, task=task.name, subtasks=tuple(task.plan),
        phase=rec["phase"][:L, b].astype(np.int64), ee_pos=prop[:, :3],
        gripper_open=np.clip(prop[:, 6] / (2.0 * finger_open), 0.0, 1.0),
        object_names=tables.names, object_pos=rec["pos"][:L, b].astype(np.float64), boxes=boxes,
        visible=visible, gripper_px=rec["gripper"][:L, b].astype(np.int64),
        ee_rot=euler_to_mat_np(prop[:, 5], prop[:, 4], prop[:, 3]), axes=axes,
        phase_objects=tables.phase_objects[task_idx], phase_targets=tables.phase_targets[task_idx],
        phase_kinds=tables.phase_kinds[task_idx], success_step=success_step)


# --------------------------------------------------------------------------------------
# The dataset
# --------------------------------------------------------------------------------------


def _read_previous_generation(out_dir: str) -> Optional[dict]:
    """The "generation" record of an interrupted run (store's shards/info_extra.json), if any."""

    p = os.path.join(out_dir, "shards", "info_extra.json")
    if not os.path.exists(p):
        return None
    try:
        with open(p, "rb") as f:
            extra = json.loads(f.read())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{p}: not valid JSON ({e}); the interrupted run in {out_dir} cannot be resumed: "
                        f"delete {out_dir} (or use another --out)") from None
    gen = extra.get("generation") if isinstance(extra, dict) else None
    if gen is not None and not (isinstance(gen, dict) and isinstance(gen.get("per_task", {}), dict)):
        raise UserError(f"{p}: its 'generation' record is not an object with per_task counts; the interrupted "
                        f"run in {out_dir} cannot be resumed: delete {out_dir} (or use another --out)")
    return gen


def _summarise(tasks: Sequence[str], kept: dict, dropped: dict) -> dict:
    per_task = {}
    for t in tasks:
        k, d = kept.get(t, {}), dropped.get(t, {})
        per_task[t] = {"kept": len(k), "dropped": len(d), "kept_steps": int(sum(k.values())),
                       "dropped_steps": int(sum(d.values()))}
    tot = {f: int(sum(v[f] for v in per_task.values())) for f in ("kept", "dropped", "kept_steps", "dropped_steps")}
    return {"per_task": per_task, **tot}


_PROGRAMS: dict = {}  # the last scene's (env, expert, renderer, tables, run_chunk): reused, not recompiled


def _scene_programs(suite: str, scene: str, sim, distractors: bool = False):
    """Env, expert, renderer, tables and the jitted rollout chunk of one scene (cached: a
    second run in the same process, e.g. a resume, does not compile again); `distractors`:
    with the scene's distractor pool (the perturb_distractors split)."""
    from ecot_jax.sim.env import make_env
    from ecot_jax.sim.expert import make_expert

    key = (suite, scene, sim, distractors)
    if key not in _PROGRAMS:
        _PROGRAMS.clear()  # one scene at a time: its compiled programs are large
        env = make_env(suite, scene, sim, distractors=distractors)
        expert = make_expert(env, sim.expert_noise)
        renderer = Renderer(env.mj_model, sim.image_size, sim.image_size, camera="agentview")
        tables = scene_tables(env, renderer)
        run_chunk = make_rollout_chunk(env, expert, renderer, tables, settle_steps=sim.settle_steps)
        _PROGRAMS[key] = (env, expert, renderer, tables, run_chunk)
    return _PROGRAMS[key]


def _check_out_dir(out_dir: str) -> None:
    """OUT must be new, empty, or a dataset (finished or interrupted) this generator wrote."""
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise UserError(f"--out {out_dir} is a file; give a directory for the dataset")
    if os.path.isdir(out_dir):
        names = sorted(os.listdir(out_dir))
        if names and not any(n in names for n in ("info.json", "shards", ".parts")):
            shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
            raise UserError(f"--out {out_dir} is not empty and holds no dataset ({shown}); give a new or empty "
                            f"directory, or a dataset's directory to resume or extend it")


def _gen_params(suite: str, split: str, seed: int, sim) -> dict:
    """The settings a resumed generation must share with the run it continues."""
    return {"suite": suite, "split": split, "seed": int(seed), "image_size": int(sim.image_size),
            "settle_steps": int(sim.settle_steps), "max_steps": int(sim.max_steps),
            "expert_noise": float(sim.expert_noise), "expert_labels": sim.expert_labels,
            "control_hz": int(sim.control_hz), "physics_dt": float(sim.physics_dt)}


def _param_diff(prev_generation: dict, params: dict) -> dict:
    pp = {"expert_labels": "executed", **prev_generation.get("params", {})}  # older runs recorded executed actions
    return {k: (pp.get(k), v) for k, v in params.items() if pp.get(k) != v}


def _request_of(generation: dict) -> tuple[list[str], int]:
    """(task names, demos per task) that the run which wrote `generation` asked for."""
    return list(generation.get("per_task", {})), int(generation.get("demos_per_task", 0))


def _describe(tasks: Sequence[str], demos_per_task: int) -> str:
    shown = ", ".join(list(tasks)[:4]) + (", ..." if len(tasks) > 4 else "")
    return f"{demos_per_task} demos per task of {len(tasks)} task(s) ({shown})"


def _check_request(out_dir: str, prev: dict, selected: Sequence[str], demos_per_task: int, finished: bool,
                   extend: bool) -> None:
    """Refuse a run that asks for other demos than the dataset in OUT was made with (unless
    `extend`): its info.json would then count demos it does not hold, or miss some it holds."""
    tasks, n = _request_of(prev)
    if extend or (set(tasks) == set(selected) and n == demos_per_task):
        return
    what = "a finished dataset" if finished else "an interrupted run"
    raise UserError(f"--out {out_dir} holds {what} of {_describe(tasks, n)}; this run asks for "
                    f"{_describe(selected, demos_per_task)}: choose another --out, "
                    + ("" if finished else "resume it with the same --tasks and --demos-per-task, ")
                    + "or pass --extend to add the missing demos to it (it then holds both)")


def _generate_parallel(suite: str, demos_per_task: int, out_dir: str, cfg: Config, split: str, seed: int,
                       progress: bool, st, selected, workers: int) -> dict:
    """Generate scene groups in `workers` processes into OUT/.parts/kK, then merge them into OUT.

    XLA compiles each scene's rollout program on one CPU core; on a many-core host the scenes
    compile side by side. Each part is an ordinary resumable dataset, and the merge skips
    episodes already in OUT, so an interrupted parallel run resumes with the same command."""


    parts_dir = os.path.join(out_dir, ".parts")
    os.makedirs(parts_dir, exist_ok=True)
    cfg_path = os.path.join(parts_dir, "config.yaml")
    atomic_write_text(cfg_path, cfg.to_yaml())
    groups = task_groups(selected, workers)
    parts = [os.path.join(parts_dir, f"k{k:02d}_of_{len(groups):02d}") for k in range(len(groups))]
    cmds = []
    t0 = time.time()
    params = _gen_params(suite, split, seed, cfg.sim)
    for k, (names, part) in enumerate(zip(groups, parts)):
        if os.path.exists(os.path.join(part, "info.json")):  # finished by an earlier, interrupted run
            part_gen = open_dataset(part).info.get("generation", {})
            diff = _param_diff(part_gen, params)
            if diff:  # (an unfinished part is checked by its worker, as a single-process run is)
                key, (old, new) = next(iter(diff.items()))
                raise UserError(f"{out_dir} holds an interrupted run with {key}={old!r}, this run has {key}={new!r}; "
                                f"resume it with the same settings, or delete {out_dir} (or use another --out)")
            part_tasks, part_n = _request_of(part_gen)
            if set(part_tasks) != set(names) or part_n != demos_per_task:
                raise UserError(f"{out_dir} holds an interrupted run whose part {part} has "
                                f"{_describe(*_request_of(part_gen))}, this run asks for "
                                f"{_describe(names, demos_per_task)} there; resume it with the same --tasks, "
                                f"--demos-per-task and --workers, or delete {out_dir} (or use another --out)")
            continue
        log.info("worker %d: %d tasks -> %s", k, len(names), part)
        cmds.append([sys.executable, "-m", "ecot_jax.data.generate", "--config", cfg_path, "--suite", suite,
                     "--demos-per-task", str(demos_per_task), "--split", split, "--seed", str(seed),
                     "--tasks", ",".join(names), "--out", part, "--no-progress", "--workers", "1"])
    failed = run_all(cmds)
    if failed:
        raise UserError("generation worker(s) failed: " + "; ".join(failed) + "; run the same command again to resume")
    log.info("%d workers finished in %.1f s; merging", len(cmds), time.time() - t0)
    writer = DatasetWriter(out_dir, image_size=cfg.sim.image_size, resume=True)
    done = writer.done_keys
    kept: dict = {}
    dropped: dict = {}
    gen0 = None
    for part in parts:
        ds = open_dataset(part)
        g = ds.info["generation"]
        gen0 = gen0 or g
        for t, dd in g["demos"]["kept"].items():
            kept.setdefault(t, {}).update(dd)
        for t, dd in g["demos"]["dropped"].items():
            dropped.setdefault(t, {}).update(dd)
        for ep in iter_episodes(ds):
            if (ep["task"], ep["demo_id"]) in done:
                continue
            writer.add_episode(ep["images"], ep["actions"], ep["proprio"], ep["instruction"], ep["task"],
                               ep["reasoning"], file_path=ep["file_path"], demo_id=ep["demo_id"],
                               extra=ep["extra"])
        writer.flush()
    gen = {k: v for k, v in gen0.items() if k not in ("per_task", "kept", "dropped", "kept_steps", "dropped_steps",
                                                        "demos")}
    gen.update(_summarise([t.name for t in selected], kept, dropped), demos={"kept": kept, "dropped": dropped},
               workers=len(parts))
    writer.set_info("generation", gen)
    if gen["kept"] == 0:
        raise UserError(f"no successful demonstration was generated ({gen['dropped']} dropped)")
    writer.close()
    shutil.rmtree(parts_dir, ignore_errors=True)
    log.info("generated %d demos (%d steps), dropped %d, with %d workers in %.1f s", gen["kept"], gen["kept_steps"],
             gen["dropped"], len(parts), time.time() - t0)
    return gen


def generate_dataset(suite: str, demos_per_task: int, out_dir: str, cfg: Config, split: str = "standard",
                     seed: int = 0, progress: bool = True, tasks: Optional[Sequence[str]] = None,
                     workers: int = 1, extend: bool = False) -> dict:
    """Generate (or resume) an annotated demonstration dataset; returns info["generation"].

    `tasks` optionally restricts generation to these task names (default: every task of the
    suite; an empty list is refused). Uses cfg.sim (image size, settle/max steps, expert
    noise, rates) and cfg.data (gen_batch, reasoning_generator). `workers` > 1 generates groups
    of scenes in that many processes and merges them (the dataset is the same set of episodes).
    A dataset already in `out_dir` (finished or interrupted) must have been asked for with the
    same tasks and demos per task (a finished one then has nothing to do and is left as it is),
    unless `extend`: the missing demos of the union of both requests are added."""


    try:
        st = get_suite(suite)
    except KeyError as e:
        raise UserError(str(e).strip("'\"")) from None
    if split not in SPLITS:
        raise UserError(f"--split {split!r} is not valid; valid splits: {', '.join(SPLITS)}")
    if not isinstance(demos_per_task, int) or not 1 <= demos_per_task <= MAX_DEMOS_PER_TASK:
        raise UserError(f"--demos-per-task {demos_per_task!r} must be an integer in 1..{MAX_DEMOS_PER_TASK}")
    demo_seed(seed, 0)  # validates the seed
    if cfg.data.gen_batch < 1:
        raise UserError(f"data.gen_batch={cfg.data.gen_batch} must be >= 1")
    try:
        generator = annotate.load_generator(cfg.data.reasoning_generator)
    except ValueError as e:
        raise UserError(str(e)) from None
    if tasks is not None:
        tasks = list(tasks)
        if not tasks:
            raise UserError(f"the task list names no task; valid: {', '.join(t.name for t in st.tasks)}")
        try:
            st.check_task_names(tasks)
        except ConfigError as e:
            raise UserError(str(e)) from None
    selected = [t for t in st.tasks if tasks is None or t.name in tasks]
    _check_out_dir(out_dir)
    if not isinstance(workers, int) or workers < 1:
        raise UserError(f"--workers {workers!r} must be an integer >= 1")
    finished = os.path.exists(os.path.join(out_dir, "info.json"))
    sim = cfg.sim
    params = _gen_params(suite, split, seed, sim)
    if finished:
        ds = open_dataset(out_dir)  # a damaged dataset is refused here, before anything is written
        prev = ds.info.get("generation")
        if not isinstance(prev, dict):
            raise UserError(f"--out {out_dir} holds a dataset that this generator did not write ({ds.num_episodes} "
                            f"episodes); choose another --out")
    else:
        prev = _read_previous_generation(out_dir)
    if prev is not None:
        diff = _param_diff(prev, params)
        if diff:
            k, (old, new) = next(iter(diff.items()))
            what = "a finished dataset" if finished else "an interrupted run"
            raise UserError(f"{out_dir} holds {what} with {k}={old!r}, this run has {k}={new!r}; "
                            f"use the same settings to resume or extend it, or another --out")
        _check_request(out_dir, prev, [t.name for t in selected], demos_per_task, finished, extend)
        if extend:  # both requests: the union of the tasks, the larger number of demos
            prev_tasks, prev_n = _request_of(prev)
            names = {t.name for t in selected} | set(prev_tasks)
            selected = [t for t in st.tasks if t.name in names]
            demos_per_task = max(demos_per_task, prev_n)
        elif finished:
            log.info("%s already holds the %s asked for: nothing to generate", out_dir,
                     _describe([t.name for t in selected], demos_per_task))
            return prev
    if workers > 1 and len({t.scene for t in selected}) > 1 and not finished:
        if os.path.isdir(os.path.join(out_dir, "shards")) and not os.path.isdir(os.path.join(out_dir, ".parts")):
            raise UserError(f"{out_dir} holds an interrupted single-process run; resume it without --workers")
        return _generate_parallel(suite, demos_per_task, out_dir, cfg, split, seed, progress, st, selected, workers)
    try:
        writer = DatasetWriter(out_dir, image_size=sim.image_size, resume=True)
    except (ValueError, FileExistsError) as e:
        raise UserError(f"cannot write the dataset to {out_dir}: {e}") from None
    done = writer.done_keys
    kept: dict[str, dict[str, int]] = {}
    dropped: dict[str, dict[str, int]] = {}
    if prev is not None:  # keep only what is really on disk (a kept entry may precede its shard)
        for t, dd in prev.get("demos", {}).get("kept", {}).items():
            kept[t] = {d: n for d, n in dd.items() if (t, int(d)) in done}
        dropped = {t: dict(dd) for t, dd in prev.get("demos", {}).get("dropped", {}).items()}

    def record_info():
        gen = {"params": params, "demos_per_task": int(demos_per_task),
               "demo_seed_offset": DEMO_SEED_OFFSET, "max_demos_per_task": MAX_DEMOS_PER_TASK,
               "post_success_steps": POST_SUCCESS_STEPS,
               "seed_rule": "env seed = demo_seed_offset + seed * max_demos_per_task + demo",
               "reasoning_generator": cfg.data.reasoning_generator or "builtin-templates",
               "move_rule": dataclasses.asdict(annotate.MOVE_RULE),
               **_summarise([t.name for t in selected], kept, dropped),
               "demos": {"kept": kept, "dropped": dropped}}
        writer.set_info("generation", gen)
        return gen

    jobs_by_scene: dict[str, list[tuple[int, int]]] = {}
    for scene in st.scenes:
        scene_tasks = st.tasks_in_scene(scene)
        for ti, t in enumerate(scene_tasks):
            if t not in selected:
                continue
            for d in range(demos_per_task):
                if (t.name, d) in done or str(d) in dropped.get(t.name, {}):
                    continue
                jobs_by_scene.setdefault(scene, []).append((ti, d))
    total = sum(len(j) for j in jobs_by_scene.values())
    if finished and total == 0:  # --extend asking for nothing new: the dataset is left as it is
        log.info("%s already holds every demo asked for: nothing to generate", out_dir)
        return prev
    bar = tqdm(total=total, desc=f"generate {suite}", unit="demo", disable=not progress)
    t_start = time.time()
    steps_run = 0
    new_kept = 0
    for scene, jobs in jobs_by_scene.items():
        env, expert, renderer, tables, run_chunk = _scene_programs(suite, scene, sim, distractors=uses_pool(split))
        axes = camera_axes(renderer.cam_xmat)
        B = min(cfg.data.gen_batch, len(jobs))
        for w0 in range(0, len(jobs), B):
            wave = jobs[w0:w0 + B]
            padded = wave + [wave[-1]] * (B - len(wave))  # same batch size: no recompilation
            tix = np.array([j[0] for j in padded], np.int32)
            seeds = np.array([demo_seed(seed, j[1]) for j in padded], np.int64)
            rec, succ = rollout_wave(env, expert, run_chunk, tix, seeds, split, sim.max_steps, sim.settle_steps)
            steps_run += rec["success"].shape[0] * len(wave)
            episodes = []
            for b, (ti, d) in enumerate(wave):
                task = env.tasks[ti]
                if succ[b] < 0:
                    dropped.setdefault(task.name, {})[str(d)] = int(sim.max_steps)
                    continue
                L = int(succ[b]) + 1 + POST_SUCCESS_STEPS
                facts = episode_facts(task, tables, ti, rec, b, L, axes, int(succ[b]), FINGER_OPEN)
                rng = np.random.default_rng([int(seed), task.stable_id, int(d)])
                records = annotate.annotate_episode(facts, rng, generator=generator)
                episodes.append((task, d, L, records, b))
                kept.setdefault(task.name, {})[str(d)] = L
            new_kept += len(episodes)
            record_info()  # before the shard: a crash in between re-runs these demos on resume
            for task, d, L, records, b in episodes:
                writer.add_episode(rec["image"][:L, b], rec["action"][:L, b], rec["proprio"][:L, b],
                                   task.instruction, task.name, records, file_path=f"{suite}/{task.name}",
                                   demo_id=int(d), extra={"scene": scene, "split": split,
                                                          "env_seed": int(seeds[b]), "success_step": int(succ[b])})
            writer.flush()
            bar.update(len(wave))
            s = _summarise([t.name for t in selected], kept, dropped)
            bar.set_postfix(kept=s["kept"], dropped=s["dropped"])
    bar.close()
    gen = record_info()
    if gen["kept"] == 0:
        raise UserError(f"no successful demonstration was generated ({gen['dropped']} dropped); "
                        f"check sim.max_steps={sim.max_steps} and sim.expert_noise={sim.expert_noise}")
    writer.close()
    elapsed = time.time() - t_start
    log.info("generated %d new demos of %d simulated in %.1f s (%.0f env steps/s); %s holds %d demos (%d steps), "
             "%d dropped", new_kept, total, elapsed, steps_run / max(elapsed, 1e-9), out_dir, gen["kept"],
             gen["kept_steps"], gen["dropped"])
    return gen


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------


@main_wrapper
def main(argv: Optional[list[str]] = None) -> int:
    p = make_parser("python -m ecot_jax.data.generate",
                    "Generate annotated scripted-expert demonstrations (ECoT reasoning per step).")
    p.add_argument("--suite", default=None, help="task suite (default: data.suite)")
    p.add_argument("--demos-per-task", type=int, default=None, help="demos per task (default: data.demos_per_task)")
    p.add_argument("--split", default="standard", help=f"initial-state split: {', '.join(SPLITS)}")
    p.add_argument("--seed", type=int, default=None, help="demo seed (default: data.seed)")
    p.add_argument("--tasks", default=None, help="comma-separated task names (default: all tasks of the suite)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--workers", type=int, default=1,
                   help="processes to spread the scenes over (each scene compiles on one core)")
    p.add_argument("--extend", action="store_true",
                   help="--out holds a dataset made with other --tasks or --demos-per-task: add the missing demos "
                        "(it then holds both: the union of the tasks, the larger number of demos per task)")
    args = p.parse_args(argv)
    if not args.out:
        raise UserError("--out DIR is required (the dataset directory)")
    cfg = resolve_config(args)
    suite = args.suite or cfg.data.suite
    n = args.demos_per_task if args.demos_per_task is not None else cfg.data.demos_per_task
    seed = args.seed if args.seed is not None else cfg.data.seed
    tasks = None
    if args.tasks is not None:
        tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
        if not tasks:
            try:
                valid = ", ".join(t.name for t in get_suite(suite).tasks)
            except KeyError as e:
                raise UserError(str(e).strip("'\"")) from None
            raise UserError(f"--tasks {args.tasks!r} names no task; valid: {valid}")
    gen = generate_dataset(suite, n, args.out, cfg, split=args.split, seed=seed, progress=not args.no_progress,
                           tasks=tasks, workers=args.workers, extend=args.extend)
    print(f"{args.out}: {gen['kept']} demos ({gen['kept_steps']} steps) kept, {gen['dropped']} dropped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
