"""Scripted expert: a jittable, batched controller on privileged state that solves every
task family of the suite (pick-and-place onto / into, stack, open / close a drawer, turn a
knob on / off), with named phases = the task's plan subtasks.

    expert = make_expert(env, noise=sim_cfg.expert_noise)
    es = expert.init(state)                          # ExpertState (op index, timer, grasp offset)
    es, action, phase = expert.act(es, state, key)   # action f32[B,7] in [-1, 1]; phase int32[B]
    expert.phases(task_idx) -> list[str]             # words of each phase of that task

How it works: each task's program (tasks.Primitive list) is compiled on the host into a
table of waypoint ops (target point = a body or site position + offset, optional absolute
z, optional "held" flag that moves the grasped object's origin rather than the grip point,
gripper yaw, gripper command, and an end condition: reach / timer / joint threshold, with a
timeout). Tables of all tasks of the scene are stacked, so `act` gathers each world's op by
(task_idx, op index) and a batch can mix tasks. Actions are a proportional step toward the
target (capped per op), plus Gaussian noise (std `noise`) on the 4 dims the expert controls
(position and yaw). It never tilts the gripper (its roll and pitch targets are 0), so noise
there would only make tilts that the camera cannot see and the labels would have to correct
(`NOISE_DIMS`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ecot_jax.sim.env import Env, EnvState
from ecot_jax.sim.geometry import euler_to_mat, mat_to_rotvec
from ecot_jax.sim.predicates import DOOR_OPEN
from ecot_jax.sim.scenes import PAD_HALF, TABLE_TOP
from ecot_jax.sim.tasks import Primitive, TaskSpec

REACH, TIMER, JOINT_LE, JOINT_GE = 0, 1, 2, 3
NOISE_DIMS = (1.0, 1.0, 1.0, 0.0, 0.0, 1.0)  # x, y, z, roll, pitch, yaw: which motion dims get noise
YAW_ABS, YAW_JOINT, YAW_BODY = 0, 1, 2
NAN = float("nan")


class ExpertState(NamedTuple):
    op: jax.Array  # int32[B]: current op index
    t: jax.Array  # int32[B]: control steps spent in the current op
    held: jax.Array  # f32[B,3]: grip point minus the grasped object's origin, at grasp time


class _Ops:
    """Host-side builder of one task's op table."""

    FIELDS = ("phase", "ref", "off", "zabs", "held", "yaw_mode", "yaw_arg", "yaw_val", "grip", "cond",
              "cond_adr", "thr", "tol", "max_t", "vmax", "grab", "pivot", "arc")

    def __init__(self):
        self.rows: list[dict] = []

    def add(self, phase, ref, off=(0.0, 0.0, 0.0), zabs=NAN, held=False, yaw=(YAW_ABS, 0, 0.0), grip=-1.0,
            cond=REACH, cond_adr=0, thr=0.0, tol=0.01, max_t=40, vmax=1.0, grab=-1, pivot=-1, arc=0.0):
        self.rows.append(dict(phase=phase, ref=ref, off=off, zabs=zabs, held=held, yaw_mode=yaw[0], yaw_arg=yaw[1],
                              yaw_val=yaw[2], grip=grip, cond=cond, cond_adr=cond_adr, thr=thr, tol=tol,
                              max_t=max_t, vmax=vmax, grab=grab, pivot=pivot, arc=arc))


class Expert:
    def __init__(self, env: Env, noise: float = 0.05):
        self.env = env
        self.noise = float(noise)
        cs = env.cs
        # point table: object bodies, then every part site used by a program
        self._bodies: list[int] = []
        self._sites: list[int] = []
        self._pt: dict[tuple[str, str], int] = {}
        # a height clear of every fixture (the tallest: the cabinet's top, 0.30 m)
        self._z_safe = TABLE_TOP + max([a.height for a in cs.assets.values() if a.category == "fixture"] or [0.0]) + 0.06
        tables = [self._compile(t) for t in env.tasks]
        n_ops = max(len(t.rows) for t in tables)
        self.n_ops = np.array([len(t.rows) for t in tables], np.int32)
        arrs = {}
        for f in _Ops.FIELDS:
            rows = []
            for t in tables:
                col = [r[f] for r in t.rows]
                col += [col[-1]] * (n_ops - len(col))
                rows.append(col)
            dtype = np.float32 if f in ("off", "zabs", "yaw_val", "grip", "thr", "tol", "vmax", "arc") else np.int32
            arrs[f] = jnp.asarray(np.array(rows, dtype=dtype))
        self.tab = arrs
        self._n_ops = jnp.asarray(self.n_ops)
        self._body_ids = jnp.asarray(np.array(self._bodies, np.int32).reshape(-1))
        self._site_ids = jnp.asarray(np.array(self._sites, np.int32).reshape(-1))
        self._act = jax.jit(jax.vmap(self._act_single, in_axes=(0, 0, 0)))

    # -- compile ---------------------------------------------------------------------------
    def _point(self, kind: str, name: str) -> int:
        key = (kind, name)
        if key not in self._pt:
            if kind == "body":
                self._bodies.append(self.env.index.body(name))
            else:
                self._sites.append(self.env.index.site(name))
            self._pt[key] = len(self._pt)
        return self._pt[key]

    def _points(self, d):
        # order of insertion: keep a stable mapping by gathering both then indexing
        bx = d.xpos[self._body_ids] if len(self._bodies) else jnp.zeros((0, 3))
        sx = d.site_xpos[self._site_ids] if len(self._sites) else jnp.zeros((0, 3))
        allp = jnp.concatenate([bx, sx], axis=0)
        return allp[self._perm]

    def _finish_points(self):
        # map insertion index -> position in concat(bodies, sites)
        perm = []
        nb = 0
        ns = 0
        nbodies = len(self._bodies)
        for (kind, _), i in sorted(self._pt.items(), key=lambda kv: kv[1]):
            if kind == "body":
                perm.append(nb)
                nb += 1
            else:
                perm.append(nbodies + ns)
                ns += 1
        self._perm = jnp.asarray(np.array(perm, np.int32))

    def _fixture_yaw(self, part_name: str) -> float:
        for it in self.env.cs.spec.fixtures:
            if part_name.startswith(it.name + "_"):
                return float(it.yaw)
        return 0.0

    def _compile(self, task: TaskSpec) -> _Ops:
        ops = _Ops()
        cs = self.env.cs
        ph = 0
        # A drawer that starts pulled out reaches the gripper's home height and sits next to
        # it: rise straight up first, or the first lateral move pushes the drawer shut.
        # Then stay at that height until above the first object: descending on the way, a
        # finger caught the pulled-out drawer's handle (kitchen_scene10, perturb split).
        drawer_joints = {p.joint for p in cs.parts.values() if p.kind == "drawer"}
        high = any(j in drawer_joints and hi < -0.02 for j, lo, hi in task.joints)
        if high:
            ops.add(0, self._point("site", "grip_site"), zabs=self._z_safe, tol=0.02, max_t=15, vmax=0.6)
        for i, prim in enumerate(task.program):
            if prim.kind == "pick_place":
                self._pick_place(ops, ph, prim, approach_z=self._z_safe if high and i == 0 else None)
            elif prim.kind in ("open", "close") and self.env.cs.parts[prim.target].kind == "door":
                self._door(ops, ph, prim)
            elif prim.kind in ("open", "close"):
                self._drawer(ops, ph, prim)
            elif prim.kind in ("turn_on", "turn_off"):
                self._knob(ops, ph, prim)
            else:
                raise ValueError(f"expert has no primitive {prim.kind!r}")
            ph += 4
        self._finish_points()
        return ops

    def _pick_place(self, ops: _Ops, ph: int, prim: Primitive, approach_z: float | None = None):
        cs = self.env.cs
        o = cs.assets[prim.obj]
        po = self._point("body", prim.obj)
        tgt = prim.target
        if tgt in cs.assets and cs.assets[tgt].category == "object":
            ta = cs.assets[tgt]
            pd = self._point("body", tgt)
            surf = ta.support_z
            # release with the pads' bottoms above the target's top: the pads collide with the
            # grip geoms of every object, so lowering a bowl into a nesting bowl with the pads
            # beside its walls sat them on the lower bowl's walls (the bowl tipped when pushed on)
            pad_bottom = o.grasp_z - PAD_HALF[2]  # relative to the held object's origin
            clear = max(0.012, ta.height + 0.006 - surf - pad_bottom)
            dest_top = TABLE_TOP + ta.height
        else:
            part = cs.parts[tgt]
            pd = self._point("site", part.drop_site)
            surf = part.support_z
            clear = 0.02 if part.kind != "drawer" else 0.015
            sn = part.region_site or part.site
            size = float(self.env.mj_model.site_size[self.env.index.site(sn)][2])
            dest_top = self.env._site_xpos0[sn][2] + size
            if part.kind == "region" and tgt in cs.parts and part.body in cs.assets and \
                    cs.assets[part.body].category == "object":
                dest_top = TABLE_TOP + cs.assets[part.body].height + 0.03
        carry = max(TABLE_TOP + 0.12, dest_top + 0.05)
        yaw = (YAW_BODY, self.env.index.body(prim.obj), o.grasp_yaw)
        above = TABLE_TOP + o.grasp_z + 0.10
        if approach_z is not None:  # over the object at this height first, then down
            ops.add(ph, po, zabs=approach_z, yaw=yaw, tol=0.03, max_t=40)
        ops.add(ph, po, zabs=above, yaw=yaw, tol=0.02, max_t=40)
        ops.add(ph, po, off=(0, 0, o.grasp_z), yaw=yaw, tol=0.006, max_t=30, vmax=0.6)
        ops.add(ph + 1, po, off=(0, 0, o.grasp_z), yaw=yaw, grip=1.0, cond=TIMER, thr=6, max_t=7, grab=po)
        ops.add(ph + 2, po, zabs=carry, held=True, grip=1.0, tol=0.03, max_t=30, vmax=0.8)
        ops.add(ph + 2, pd, zabs=carry, held=True, grip=1.0, tol=0.012, max_t=50, vmax=0.8)
        ops.add(ph + 2, pd, off=(0, 0, surf + clear), held=True, grip=1.0, tol=0.006, max_t=30, vmax=0.5)
        ops.add(ph + 3, pd, off=(0, 0, surf + clear), held=True, grip=-1.0, cond=TIMER, thr=5, max_t=6)
        ops.add(ph + 3, pd, zabs=carry + o.grasp_z + 0.03, grip=-1.0, tol=0.03, max_t=20)

    def _drawer(self, ops: _Ops, ph: int, prim: Primitive):
        part = self.env.cs.parts[prim.target]
        ph_ = self._point("site", part.site)
        fy = self._fixture_yaw(part.name)
        c, s = math.cos(fy), math.sin(fy)
        u = np.array([c * part.pull_dir[0] - s * part.pull_dir[1], s * part.pull_dir[0] + c * part.pull_dir[1], 0.0])
        hz = float(self.env._site_xpos0[part.site][2])
        adr = self.env.index.qadr(part.joint)
        yaw = (YAW_ABS, 0, fy + part.grasp_yaw)
        sign = 1.0 if prim.kind == "open" else -1.0
        ops.add(ph, ph_, zabs=hz + 0.10, yaw=yaw, tol=0.02, max_t=40)
        ops.add(ph, ph_, yaw=yaw, tol=0.006, max_t=30, vmax=0.6)
        ops.add(ph + 1, ph_, yaw=yaw, grip=1.0, cond=TIMER, thr=6, max_t=7)
        if prim.kind == "open":
            cond, thr = JOINT_LE, -(part.travel - 0.006)
        else:
            cond, thr = JOINT_GE, -0.002
        ops.add(ph + 2, ph_, off=tuple(sign * 0.05 * u), yaw=yaw, grip=1.0, cond=cond, cond_adr=adr, thr=thr,
                max_t=60, vmax=0.5)
        ops.add(ph + 3, ph_, yaw=yaw, grip=-1.0, cond=TIMER, thr=5, max_t=6)
        # Straight up to above the tallest fixture, then away from the cabinet at that height:
        # any sideways motion with the fingers near the handle or the front panel drags the
        # drawer (a closed drawer came open again on the way to the next object).
        z_safe = max(hz + 0.12, self._z_safe)
        ops.add(ph + 3, ph_, zabs=z_safe, yaw=yaw, grip=-1.0, tol=0.015, max_t=25)
        ops.add(ph + 3, ph_, off=tuple(0.06 * u), zabs=z_safe, yaw=yaw, grip=-1.0, tol=0.03, max_t=15)

    def _door(self, ops: _Ops, ph: int, prim: Primitive):
        """Grasp the (vertical) handle bar, then pull/push it along the arc about the hinge."""
        part = self.env.cs.parts[prim.target]
        ph_ = self._point("site", part.site)
        pv = self._point("site", part.pivot_site)
        fy = self._fixture_yaw(part.name)
        hz = float(self.env._site_xpos0[part.site][2])
        adr = self.env.index.qadr(part.joint)
        yaw = (YAW_JOINT, adr, fy + part.grasp_yaw)
        up = (0.0, 0.0, 0.03)
        ops.add(ph, ph_, off=up, zabs=hz + 0.15, yaw=yaw, tol=0.02, max_t=40)
        ops.add(ph, ph_, off=up, yaw=yaw, tol=0.006, max_t=30, vmax=0.6)
        ops.add(ph + 1, ph_, off=up, yaw=yaw, grip=1.0, cond=TIMER, thr=6, max_t=7)
        opening = prim.kind == "open"
        ops.add(ph + 2, ph_, off=up, yaw=yaw, grip=1.0, pivot=pv, arc=-0.3 if opening else 0.3,
                cond=JOINT_LE if opening else JOINT_GE, cond_adr=adr,
                thr=-max(part.travel * 0.75, -DOOR_OPEN + 0.08) if opening else -0.003, max_t=80, vmax=0.5)
        ops.add(ph + 3, ph_, off=up, yaw=yaw, grip=-1.0, cond=TIMER, thr=5, max_t=6)
        ops.add(ph + 3, ph_, off=up, zabs=hz + 0.18, yaw=yaw, grip=-1.0, tol=0.03, max_t=20)

    def _knob(self, ops: _Ops, ph: int, prim: Primitive):
        part = self.env.cs.parts[prim.target]
        pk = self._point("site", part.site)
        fy = self._fixture_yaw(part.name)
        kz = float(self.env._site_xpos0[part.site][2])
        adr = self.env.index.qadr(part.joint)
        base = fy + part.grasp_yaw
        on = prim.kind == "turn_on"
        ops.add(ph, pk, zabs=kz + 0.10, yaw=(YAW_JOINT, adr, base), tol=0.02, max_t=40)
        ops.add(ph, pk, yaw=(YAW_JOINT, adr, base), tol=0.005, max_t=30, vmax=0.6)
        ops.add(ph + 1, pk, yaw=(YAW_JOINT, adr, base), grip=1.0, cond=TIMER, thr=6, max_t=7)
        ops.add(ph + 2, pk, yaw=(YAW_JOINT, adr, base + (0.35 if on else -0.35)), grip=1.0,
                cond=JOINT_GE if on else JOINT_LE, cond_adr=adr, thr=0.75 if on else -0.25, max_t=40)
        ops.add(ph + 3, pk, yaw=(YAW_JOINT, adr, base), grip=-1.0, cond=TIMER, thr=5, max_t=6)
        ops.add(ph + 3, pk, zabs=kz + 0.12, yaw=(YAW_JOINT, adr, base), grip=-1.0, tol=0.03, max_t=20)

    # -- run -------------------------------------------------------------------------------
    def phases(self, task_idx: int) -> list[str]:
        return list(self.env.tasks[int(task_idx)].plan)

    def init(self, state: EnvState) -> ExpertState:
        B = state.step.shape[0]
        return ExpertState(jnp.zeros(B, jnp.int32), jnp.zeros(B, jnp.int32), jnp.zeros((B, 3), jnp.float32))

    def _act_single(self, es: ExpertState, state: EnvState, key):
        es, action, _, phase = self._act_labelled(es, state, key)
        return es, action, phase

    def _act_labelled(self, es: ExpertState, state: EnvState, key):
        """(ExpertState, executed action, the same action without the noise, phase) of one world."""
        env = self.env
        d = state.data
        ti = state.task_idx
        n = self._n_ops[ti]
        finished = es.op >= n
        k = jnp.minimum(es.op, n - 1)
        row = {f: v[ti, k] for f, v in self.tab.items()}
        P = self._points(d)
        rq = d.qpos[env._robot_q]
        eef = d.site_xpos[env._grip_site]
        T = P[row["ref"]] + row["off"]
        T = T.at[2].set(jnp.where(jnp.isnan(row["zabs"]), T[2], row["zabs"]))
        T = jnp.where(row["held"] > 0, T + es.held, T)
        # arc targets (doors): rotate the target about the pivot point by `arc` around z
        pv = P[jnp.maximum(row["pivot"], 0)]
        rel = T - pv
        ca, sa = jnp.cos(row["arc"]), jnp.sin(row["arc"])
        Tarc = pv + jnp.stack([ca * rel[0] - sa * rel[1], sa * rel[0] + ca * rel[1], rel[2]])
        T = jnp.where(row["pivot"] >= 0, Tarc, T)
        # yaw target (gripper is symmetric: any yaw modulo pi)
        ym = row["yaw_mode"]
        qb = d.xquat[row["yaw_arg"]]
        body_yaw = 2.0 * jnp.arctan2(qb[3], qb[0])
        yt = jnp.where(ym == YAW_ABS, row["yaw_val"],
                       jnp.where(ym == YAW_JOINT, d.qpos[row["yaw_arg"]] + row["yaw_val"], body_yaw + row["yaw_val"]))
        yerr = (yt - rq[3] + jnp.pi / 2) % jnp.pi - jnp.pi / 2
        R = euler_to_mat(rq[3], rq[4], rq[5])
        Rd = euler_to_mat(rq[3] + yerr, 0.0, 0.0)
        rot = mat_to_rotvec(Rd @ R.T)
        err = T - eef
        cfg = env.cfg
        a_pos = err / cfg.action_pos_scale
        nrm = jnp.linalg.norm(a_pos)
        a_pos = a_pos * jnp.minimum(1.0, row["vmax"] / jnp.maximum(nrm, 1e-9))
        a_rot = rot / cfg.action_rot_scale
        a_rot = a_rot * jnp.minimum(1.0, 1.0 / jnp.maximum(jnp.linalg.norm(a_rot), 1e-9))
        noise = self.noise * jax.random.normal(key, (6,)) * jnp.asarray(NOISE_DIMS, jnp.float32)
        motion = jnp.concatenate([a_pos, a_rot]) + noise
        grip = jnp.where(finished, -1.0, row["grip"])
        motion = jnp.where(finished, noise * 0.0 + jnp.concatenate([a_pos, a_rot]) * 0.0, motion)
        action = jnp.clip(jnp.concatenate([motion, grip[None]]), -1.0, 1.0)
        clean = jnp.where(finished, 0.0, jnp.concatenate([a_pos, a_rot]))
        clean = jnp.clip(jnp.concatenate([clean, grip[None]]), -1.0, 1.0)
        # end condition
        c = row["cond"]
        qv = d.qpos[row["cond_adr"]]
        reach = (jnp.linalg.norm(err) < row["tol"]) & (jnp.abs(yerr) < 0.08)
        ok = jnp.where(c == REACH, reach,
                       jnp.where(c == TIMER, es.t + 1 >= row["thr"].astype(jnp.int32),
                                 jnp.where(c == JOINT_LE, qv <= row["thr"], qv >= row["thr"])))
        adv = (ok | (es.t + 1 >= row["max_t"])) & ~finished
        held = jnp.where(adv & (row["grab"] >= 0), eef - P[jnp.maximum(row["grab"], 0)], es.held)
        op = jnp.where(adv, es.op + 1, es.op)
        t = jnp.where(adv, 0, es.t + 1)
        phase = row["phase"]
        return ExpertState(op, t, held), action, clean, phase

    def act(self, es: ExpertState, state: EnvState, key):
        """One control step for the batch: (ExpertState, action f32[B,7], phase int32[B])."""
        B = state.step.shape[0]
        keys = jax.random.split(key, B)
        return self._act(es, state, keys)

    def act_single(self, es: ExpertState, state: EnvState, key):
        return self._act_single(es, state, key)

    def act_single_labelled(self, es: ExpertState, state: EnvState, key):
        """`act_single` plus the noiseless action (a DART-style label for what was executed)."""
        return self._act_labelled(es, state, key)


def make_expert(env: Env, noise: float | None = None) -> Expert:
    """The scripted expert of `env`'s tasks; noise defaults to env.cfg.expert_noise."""
    return Expert(env, env.cfg.expert_noise if noise is None else noise)
