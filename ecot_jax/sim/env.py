"""Batched MJX environment of one scene: reset, step, success, proprio (jit + vmap, CPU/GPU).

    env = make_env("core", "kitchen_table", sim_cfg)      # one compiled model per scene
    env.mj_model, env.mjx_model, env.tasks, env.task_global_ids, env.object_names
    state = env.reset(task_idx: int32[B], seeds: int32[B], split)   # EnvState, batched
    state = env.reset_host(task_idx, seeds, split)  # the same, built on the host (no compile;
                                            # contacts filled in by the first step)
    state = env.settle(state, n)            # n no-op steps [0,0,0,0,0,0,-1], then counters reset
    state = env.step(state, action f32[B,7]) # one 20 Hz control step = `substeps` physics steps
    env.success(state) -> bool[B]           # goal holds now (state.success latches it)
    env.proprio(state) -> f32[B,8]          # grip-point xyz, roll, pitch, yaw, opening (m), gripper cmd (+1 closed / -1 open)
    env.object_positions(state) -> f32[B, n_objects, 3]
    env.set_observer(fn); env.observe(state) -> dict   # fn(env, state) set by the renderer

Action (LIBERO contract, clipped to [-1, 1]): a[0:3] moves the position target to the current
grip point + a * sim.action_pos_scale (0.05 m), a[3:6] rotates the orientation target by the
axis-angle a * sim.action_rot_scale (0.5 rad, world frame), a[6] is the gripper (-1 open,
+1 closed; values between give a partial opening). Position servos track the targets; at
20 Hz a full action moves ~3-4 cm per step. Orientation in proprio is the mount's Euler
angles (roll about x, pitch about y, yaw about z; zero = pointing down, closing along x).

Initial states are computed on the host with numpy (float64, then float32) from
(task.stable_id, seed, split salt), so the same (task, seed, split) gives the same state bit
for bit on any device. `step_single` / `success_single` are the unbatched functions (for
lax.scan / vmap in callers); the batched methods are jitted vmaps of them.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# mujoco-mjx 4.2 prints "Failed to import warp: ..." to stdout at import when its optional Warp
# backend is not installed; ecot_jax uses MJX's JAX backend, and the CLIs' stdout stays theirs
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from ecot_jax.config import SimConfig, control_substeps
from ecot_jax.sim import predicates
from ecot_jax.sim.geometry import euler_to_mat, mat_to_euler, rotvec_to_mat, wrap
from ecot_jax.sim.scenes import (FINGER_JOINTS, FINGER_OPEN, HOME, ROBOT_JOINTS, ROBOT_RANGE, TABLE_TOP, CompiledScene,
                                 build_scene, get_scene)
from ecot_jax.sim.tasks import DISTRACTORS, PERTURB_SCALE, SPLIT_SALT, TaskSpec, check_split, get_suite, uses_pool

log = logging.getLogger(__name__)

NOOP = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)


class EnvState(NamedTuple):
    data: Any  # mjx.Data (batched: leading axis B)
    step: jax.Array  # int32: control steps since reset/settle
    task_idx: jax.Array  # int32: index into env.tasks
    success: jax.Array  # bool: goal held at some step since settle (latched)
    done: jax.Array  # bool: success or step >= max_steps
    grip: jax.Array  # float32: last gripper command (+1 closed, -1 open)


# ---- settling (shared by env.settle and the episode programs, sim.episode) ----------------


def end_settle(state: EnvState, where=True) -> EnvState:
    """After the last settling step (where `where` holds): step counter 0, success/done cleared."""
    w = jnp.asarray(where, bool)
    return state._replace(step=jnp.where(w, 0, state.step).astype(state.step.dtype),
                          success=state.success & ~w, done=state.done & ~w)


# ---- environment -------------------------------------------------------------------------


class Env:
    """One scene of one suite; see the module docstring."""

    def __init__(self, suite: str, scene: str, sim_cfg: SimConfig, distractors: bool = False):
        st = get_suite(suite)
        self.suite = suite
        self.scene = scene
        self.cfg = sim_cfg
        if scene not in st.scenes:
            raise KeyError(f"suite {suite!r} has no scene {scene!r}; its scenes: {', '.join(st.scenes)}")
        self.tasks: tuple[TaskSpec, ...] = st.tasks_in_scene(scene)
        self.task_global_ids = tuple(st.tasks.index(t) for t in self.tasks)
        self.substeps = control_substeps(sim_cfg)
        rel = []
        for t in self.tasks:
            for a in t.goal:
                if a.pred in ("on", "in"):
                    rel.append((a.args[0], a.args[1]))
            for p in t.init:
                rel.append((p.obj, p.on))
        # the perturb_distractors split's pool (`Suite.distractor_pool`), compiled in only where
        # asked for: its parked bodies' contact rows would slow every step of the other splits
        pool = st.distractor_pool(scene) if distractors else ()
        self.distractors = tuple(it.name for it in pool)
        self.cs: CompiledScene = build_scene(get_scene(scene), rel, physics_dt=sim_cfg.physics_dt, extra_objects=pool)
        self.mj_model = self.cs.mj_model
        self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
        self.index = predicates.SceneIndex(self.cs)
        self.goals = predicates.GoalTable(self.tasks, self.index)
        m = self.mj_model
        self.object_names = self.cs.object_displays
        self.object_bodies = tuple(self.cs.object_names)
        self._obj_bid = jnp.asarray([self.index.body(n) for n in self.object_bodies], jnp.int32)
        self._robot_q = np.array([self.index.qadr(j) for j in ROBOT_JOINTS])
        self._finger_q = np.array([self.index.qadr(j) for j in FINGER_JOINTS])
        self._grip_site = self.index.site("grip_site")
        self._home = np.asarray(HOME)
        self._observer: Optional[Callable] = None
        self._ranges = ROBOT_RANGE.astype(np.float32)
        # static support heights for init placement (fixtures do not move before reset)
        d0 = mujoco.MjData(m)
        mujoco.mj_forward(m, d0)
        self._site_z0 = {n: float(d0.site_xpos[self.index.site(n)][2]) for n in
                         [p.region_site or p.site for p in self.cs.parts.values()]}
        self._site_xpos0 = {n: np.array(d0.site_xpos[self.index.site(n)]) for n in
                            [s for p in self.cs.parts.values() for s in (p.site, p.drop_site, p.region_site) if s]}
        self._fixture_xy = [(np.array(it.pos), it.build().footprint) for it in self.cs.spec.fixtures]
        # fixtures that move between worlds are mocap bodies (scene.fixture_half > 0), in mocap order
        mocap_ids = [(int(m.body_mocapid[b]), b) for b in range(m.nbody) if m.body_mocapid[b] >= 0]
        self._mocap_bodies = np.array([b for _, b in sorted(mocap_ids)], np.int64)
        self._mocap_fixtures = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(b)) for b in self._mocap_bodies)
        self._make_jit = jax.jit(jax.vmap(self._make_single))
        self.step = jax.jit(jax.vmap(self.step_single))
        self._success = jax.jit(jax.vmap(self.success_single))
        self._proprio = jax.jit(jax.vmap(self.proprio_single))

    # -- reset -----------------------------------------------------------------------------
    def init_qpos(self, task_idx: int, seed: int, split: str) -> np.ndarray:
        """Host-side initial qpos (float32) of one world; deterministic in (task, seed, split)."""
        return self.init_state(task_idx, seed, split)[0]

    def init_state(self, task_idx: int, seed: int, split: str) -> tuple[np.ndarray, np.ndarray]:
        """Host-side initial (qpos f32[nq], mocap_pos f32[nmocap, 3]) of one world, deterministic
        in (task, seed, split); the split's regions are described in `sim.tasks`. `set_init`
        writes both into a MuJoCo MjData."""
        check_split(split)
        if not 0 <= task_idx < len(self.tasks):
            raise ValueError(f"task_idx {task_idx} out of range: scene {self.scene} has {len(self.tasks)} tasks")
        if uses_pool(split) and not self.distractors:
            raise ValueError(f"scene {self.scene}: the {split} split needs the distractor pool; build the env with "
                             "make_env(..., distractors=True)")
        t = self.tasks[task_idx]
        m = self.mj_model
        rng = np.random.default_rng([t.stable_id, int(seed) & 0xFFFFFFFF, SPLIT_SALT[split]])
        q = np.array(m.qpos0, np.float64)
        q[self._finger_q] = FINGER_OPEN
        regions = t.regions(split)
        fixtures = self.cs.spec.fixtures
        half_f = self.cs.spec.fixture_half
        perturbed = split != "standard"
        # the perturb splits put one task-relevant box's draw in the band its widening added
        boxed = [("obj", p.obj) for p in regions if p.hx > 0 or p.hy > 0]
        boxed += [("fix", it.name) for it in fixtures if half_f > 0]
        band = None
        if perturbed:
            cand = [b for b in boxed if t.is_relevant(b[1])]
            band = cand[int(rng.integers(len(cand)))] if cand else None

        def draw(key, hx, hy, k):
            """A uniform offset in the box (hx, hy) scaled by k; in its band when key is `band`."""
            if key != band:
                return rng.uniform(-hx * k, hx * k), rng.uniform(-hy * k, hy * k)
            for _ in range(100):  # the band is 1 - 1/1.44 = 31% of the widened box
                dx, dy = rng.uniform(-hx * k, hx * k), rng.uniform(-hy * k, hy * k)
                if abs(dx) > hx or abs(dy) > hy:
                    return dx, dy
            return hx * k, 0.0

        # fixtures: offsets first (objects standing on their parts move with them)
        fix_off: dict[str, np.ndarray] = {}
        for it in fixtures:
            k = PERTURB_SCALE if perturbed and t.is_relevant(it.name) else 1.0
            fix_off[it.name] = np.array(draw(("fix", it.name), half_f, half_f, k) if half_f > 0 else (0.0, 0.0))
        placed: list[tuple[np.ndarray, float]] = []
        poses: dict[str, tuple[float, float, float, float]] = {}
        std = {p.obj: p for p in t.init}
        for p in regions:
            a = self.cs.assets[p.obj]
            k = p.hx / std[p.obj].hx if std[p.obj].hx > 0 else 1.0
            dx, dy = draw(("obj", p.obj), std[p.obj].hx, std[p.obj].hy, k)
            x, y = p.x + dx, p.y + dy
            yaw = p.yaw + rng.uniform(-p.hyaw, p.hyaw)
            if p.on == "table":
                z = TABLE_TOP
            elif p.on in self.cs.parts:
                part = self.cs.parts[p.on]
                sn = part.region_site or part.site
                z = self._site_z0[sn] - float(m.site_size[self.index.site(sn)][2])
                if part.body in fix_off:
                    x, y = x + fix_off[part.body][0], y + fix_off[part.body][1]
            elif p.on in poses:
                z = poses[p.on][2] + self.cs.assets[p.on].support_z
            else:
                raise ValueError(f"task {t.name}: {p.obj} is placed on {p.on!r}, which is not placed before it")
            poses[p.obj] = (x, y, z, yaw)
            placed.append((np.array([x, y]), a.footprint))
        if split == "perturb_distractors":
            self._place_distractors(rng, poses, placed, fix_off)
        for n in self.object_bodies:
            x, y, z, yaw = poses.get(n, self.cs.park[n] + (0.0,))
            adr = self.index.qadr(f"{n}_joint")
            q[adr:adr + 7] = [x, y, z + 0.0005, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
        for j, lo, hi in t.joint_ranges(split):
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)
            if jid < 0:
                raise KeyError(f"task {t.name}: no joint {j!r} in scene {self.scene}")
            r0, r1 = m.jnt_range[jid]
            q[m.jnt_qposadr[jid]] = np.clip(rng.uniform(lo, hi), r0, r1)
        mocap = np.array(m.body_pos[self._mocap_bodies], np.float64).reshape(-1, 3)
        for i, it in enumerate(self._mocap_fixtures):
            mocap[i, :2] += fix_off[it]
        return q.astype(np.float32), mocap.astype(np.float32)

    def _place_distractors(self, rng, poses: dict, placed: list, fix_off: dict) -> None:
        """Put 1-2 of the scene's distractor pool on the table (in `distractor_area`), each clear
        of every object placed so far and of every fixture (footprints plus 1 cm). The pool's
        objects are tried in a random order until that many are placed; one with no free spot in
        200 draws stays parked (a crowded scene may then get fewer: `sim.check` counts them)."""
        x0, x1, y0, y1 = self.cs.spec.distractor_area
        n = int(rng.choice(DISTRACTORS))
        pool = list(self.distractors)
        order = [pool[i] for i in rng.permutation(len(pool))]
        fixtures = [(c + fix_off[it.name], r) for it, (c, r) in zip(self.cs.spec.fixtures, self._fixture_xy)]
        done = 0
        for name in order:
            if done == n:
                break
            fp = self.cs.assets[name].footprint
            for _ in range(200):
                xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
                ok = all(np.linalg.norm(xy - c) > fp + r + 0.01 for c, r in placed)
                ok &= all(np.linalg.norm(xy - c) > fp + r for c, r in fixtures)
                if ok:
                    yaw = rng.uniform(-math.pi, math.pi) if fp < 0.06 else rng.uniform(-0.3, 0.3)
                    poses[name] = (xy[0], xy[1], TABLE_TOP, yaw)
                    placed.append((xy, fp))
                    done += 1
                    break

    def set_init(self, d: "mujoco.MjData", task_idx: int, seed: int, split: str) -> None:
        """Write the initial state of (task, seed, split) into a MuJoCo MjData (qpos and the
        fixtures' mocap positions); then `mujoco.mj_forward` gives its kinematics."""
        d.qpos[:], mocap = self.init_state(task_idx, seed, split)
        if len(mocap):
            d.mocap_pos[:] = mocap

    def _make_single(self, qpos, mocap, task_idx):
        m = self.mjx_model
        ctrl = jnp.zeros(self.mj_model.nu, jnp.float32).at[6:8].set(FINGER_OPEN)
        d = mjx.make_data(m).replace(qpos=qpos, ctrl=ctrl)
        if mocap.shape[0]:
            d = d.replace(mocap_pos=mocap.astype(d.mocap_pos.dtype))
        d = mjx.forward(m, d)
        z = jnp.zeros((), jnp.int32)
        return EnvState(d, z, jnp.asarray(task_idx, jnp.int32), jnp.array(False), jnp.array(False),
                        jnp.array(-1.0, jnp.float32))

    def reset(self, task_idx, seeds, split: str) -> EnvState:
        """Batched reset: task_idx int[B] (into env.tasks), seeds int[B]."""
        task_idx, qpos, mocap = self._initial_qpos(task_idx, seeds, split)
        return self._make_jit(jnp.asarray(qpos), jnp.asarray(mocap), jnp.asarray(task_idx))

    def reset_host(self, task_idx, seeds, split: str) -> EnvState:
        """`reset` for callers that step before they read contacts: no XLA compilation.

        Built on the host: `init_qpos` -> MuJoCo C `mj_forward` -> `mjx.put_data`, stacked in
        numpy and put on the device once. Positions, velocities, controls, kinematics and the
        solver's warm start equal `reset`'s (up to float rounding), so the first `step` gives
        the same state; only the contact list and constraint rows are left in MuJoCo C's form
        (the next step recomputes them), so predicates that need contact read False until
        then. Settling (`settle`, or the rollout's own no-op steps) does exactly that. The
        jitted `reset` is a whole extra physics program per scene, as long to compile as the
        step itself; falls back to it if the host-built pytree ever differs in layout."""
        task_idx, qpos, mocap = self._initial_qpos(task_idx, seeds, split)
        if self._host_reset_ok():
            return self._host_reset(qpos, mocap, task_idx)
        return self._make_jit(jnp.asarray(qpos), jnp.asarray(mocap), jnp.asarray(task_idx))

    def _initial_qpos(self, task_idx, seeds, split: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(task_idx int32[B], initial qpos f32[B, nq], mocap_pos f32[B, nmocap, 3]) of a batched reset."""
        check_split(split)
        task_idx = np.asarray(task_idx, np.int32).reshape(-1)
        seeds = np.asarray(seeds, np.int64).reshape(-1)
        if task_idx.shape != seeds.shape:
            raise ValueError(f"task_idx {task_idx.shape} and seeds {seeds.shape} must have the same length")
        states = [self.init_state(int(t), int(s), split) for t, s in zip(task_idx, seeds)]
        return task_idx, np.stack([q for q, _ in states]), np.stack([mp for _, mp in states])

    def _host_reset(self, qpos: np.ndarray, mocap: np.ndarray, task_idx: np.ndarray) -> EnvState:
        m = self.mj_model
        try:  # build the per-world pytrees on the host's CPU device, then transfer once
            on_host = jax.default_device(jax.devices("cpu")[0])
        except RuntimeError:  # JAX_PLATFORMS without cpu: the default device, one world at a time
            on_host = contextlib.nullcontext()
        datas = []
        d = mujoco.MjData(m)
        with on_host:
            for q, mp in zip(qpos, mocap):
                mujoco.mj_resetData(m, d)
                d.qpos[:] = q
                if len(mp):
                    d.mocap_pos[:] = mp
                d.ctrl[:] = 0.0
                d.ctrl[6:8] = FINGER_OPEN  # fingers open, as _make_single
                mujoco.mj_forward(m, d)
                datas.append(jax.tree.map(np.asarray, mjx.put_data(m, d, impl="jax")))
        data = jax.device_put(jax.tree.map(lambda *xs: np.stack(xs), *datas))
        B = len(task_idx)
        return EnvState(data, jnp.zeros(B, jnp.int32), jnp.asarray(task_idx, jnp.int32), jnp.zeros(B, bool),
                        jnp.zeros(B, bool), jnp.full(B, -1.0, jnp.float32))

    def _host_reset_ok(self) -> bool:
        """Whether the host-built data has exactly the pytree of MJX's own (checked once, by
        abstract evaluation only); the step programs' scan carries need the same types."""
        if getattr(self, "_host_layout", None) is None:
            try:
                # make_data's layout is forward's (and step's): it only replaces leaves
                ref = jax.eval_shape(lambda: mjx.make_data(self.mjx_model))
                q = np.asarray(self.mj_model.qpos0, np.float32)[None]
                mp = np.asarray(self.mj_model.body_pos[self._mocap_bodies], np.float32).reshape(1, -1, 3)
                got = jax.tree.map(lambda x: x[0], self._host_reset(q, mp, np.zeros(1, np.int32)).data)
                self._host_layout = jax.tree.structure(ref) == jax.tree.structure(got) and all(
                    a.shape == b.shape and a.dtype == b.dtype and getattr(a, "weak_type", False) == getattr(b, "weak_type", False)
                    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(got)))
            except Exception as e:  # noqa: BLE001 - any doubt: use the jitted reset
                log.debug("host reset layout check failed: %s", e)
                self._host_layout = False
            if not self._host_layout:
                log.warning(
                    "scene %s: the host-built reset state does not match the jitted reset's layout; "
                    "using the jitted reset (one more physics program to compile)", self.scene)
        return bool(self._host_layout)

    # -- step ------------------------------------------------------------------------------
    def step_single(self, state: EnvState, action) -> EnvState:
        """One control step of one world (unbatched)."""
        m = self.mjx_model
        cfg = self.cfg
        d = state.data
        a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        q = d.qpos
        rq = q[self._robot_q]
        rng_ = jnp.asarray(self._ranges)
        tpos = jnp.clip(rq[:3] + a[:3] * cfg.action_pos_scale, rng_[:3, 0], rng_[:3, 1])
        R = euler_to_mat(rq[3], rq[4], rq[5])
        Rn = rotvec_to_mat(a[3:6] * cfg.action_rot_scale) @ R
        yaw, pitch, roll = mat_to_euler(Rn)
        yaw = rq[3] + wrap(yaw - rq[3])
        ang = jnp.clip(jnp.stack([yaw, pitch, roll]), rng_[3:, 0], rng_[3:, 1])
        finger = FINGER_OPEN * (1.0 - a[6]) / 2.0
        ctrl = jnp.concatenate([tpos, ang, jnp.stack([finger, finger])]).astype(d.ctrl.dtype)
        d = d.replace(ctrl=ctrl)

        def body(dd, _):
            return mjx.step(m, dd), None

        d, _ = jax.lax.scan(body, d, None, length=self.substeps)
        succ = self.goals.success(d, state.task_idx)
        step = state.step + 1
        success = state.success | succ
        done = success | (step >= cfg.max_steps)
        return EnvState(d, step, state.task_idx, success, done, jnp.where(a[6] > 0, 1.0, -1.0).astype(jnp.float32))

    def settle(self, state: EnvState, n: Optional[int] = None) -> EnvState:
        """Run n (default sim.settle_steps) no-op steps, then reset step/success/done."""
        n = self.cfg.settle_steps if n is None else int(n)
        if n <= 0:
            return state
        # a host loop over the jitted batched step: no second compilation of the physics
        act = jnp.broadcast_to(jnp.asarray(NOOP, jnp.float32), (state.step.shape[0], 7))
        for _ in range(n):
            state = self.step(state, act)
        return end_settle(state)

    # -- queries ---------------------------------------------------------------------------
    def success_single(self, state: EnvState):
        return self.goals.success(state.data, state.task_idx)

    def success(self, state: EnvState) -> jax.Array:
        return self._success(state)

    def proprio_single(self, state: EnvState):
        d = state.data
        rq = d.qpos[self._robot_q]
        eef = d.site_xpos[self._grip_site]
        opening = jnp.sum(d.qpos[self._finger_q])[None]
        return jnp.concatenate([eef, rq[5:6], rq[4:5], rq[3:4], opening, state.grip[None]]).astype(jnp.float32)

    def proprio(self, state: EnvState) -> jax.Array:
        return self._proprio(state)

    def object_positions(self, state: EnvState) -> jax.Array:
        return state.data.xpos[..., self._obj_bid, :]

    def set_observer(self, fn: Callable) -> None:
        """Install the observation function fn(env, state) -> dict (the renderer does this)."""
        self._observer = fn

    def observe(self, state: EnvState) -> dict:
        if self._observer is None:
            raise RuntimeError("no observer set: call env.set_observer(fn) first (e.g. from ecot_jax.sim.render)")
        return self._observer(self, state)


def make_env(suite: str, scene: str, sim_cfg: Optional[SimConfig] = None, distractors: bool = False) -> Env:
    """Build the batched env of one scene of a suite (compiles the scene's model); with
    `distractors`, the scene's distractor pool too (the perturb_distractors split needs it:
    `uses_pool(split)`)."""
    return Env(suite, scene, sim_cfg or SimConfig(), distractors=distractors)
