"""Goal predicates with LIBERO semantics as jittable functions of one world's `mjx.Data`.

    index = SceneIndex(compiled_scene)
    fn = compile_atom(Atom("on", ("black_bowl_1", "plate_1")), index)   # data -> bool[]
    goals = GoalTable(tasks, index); goals.success(data, task_idx) -> bool[]

Semantics (object positions are body origins = bottom centres):
- on(a, b), b an object: z_b <= z_a, a and b in contact, xy distance of origins < 3 cm.
- on(a, R), R a region site (box whose bottom face is the support surface): a's origin in the
  site frame has |dx| < size_x, |dy| < size_y and -size_z - 0.005 < dz < -size_z + 0.10
  (LIBERO's band, measured from the surface), and a touches the region's owner body.
- in(a, R): a's origin inside R's box per axis (lower z bound lowered by 1 cm) and a touches
  R's owner (basket, drawer, ...). For a drawer R is its inside region.
- open / close (drawers, LIBERO's thresholds on our 0.16 m travel): open if q < -0.14 m,
  closed if q > -0.005 m. Doors: open if q < -1.3 rad, closed if q > -0.005 rad.
- turnon(knob): q >= 0.5 rad; turnoff(knob): q < 0.
- up(a): z_a >= table top + 0.10 m (LIBERO: z >= 1.0 with the table at 0.9 m).
- left_of / right_of (a, b): as seen from the agentview camera (image left = world -y):
  y_a < y_b - 0.02 / y_a > y_b + 0.02; front_of / behind_of: nearer to / farther from the
  camera (x_a > x_b + 0.02 / x_a < x_b - 0.02).
Contact is read from MJX's contact list (`data._impl.contact`): a pair of geoms of the two
bodies with distance < 2 mm. Only pairs the scene declares can touch (see scenes.py).
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ecot_jax.sim.scenes import TABLE_TOP, CompiledScene
from ecot_jax.sim.tasks import Atom, TaskSpec

CONTACT_TOL = 0.002
ON_XY = 0.03
DRAWER_OPEN, DRAWER_CLOSED = -0.14, -0.005
DOOR_OPEN, DOOR_CLOSED = -1.3, -0.005
KNOB_ON, KNOB_OFF = 0.5, 0.0
UP_Z = TABLE_TOP + 0.10
SIDE_MARGIN = 0.02


class SceneIndex:
    """Name -> id tables of a compiled scene (host), used to compile predicates and the expert."""

    def __init__(self, cs: CompiledScene):
        m = cs.mj_model
        self.cs = cs
        self.m = m
        self.geom_body = jnp.asarray(m.geom_bodyid, jnp.int32)

    def body(self, name: str) -> int:
        i = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, name)
        if i < 0:
            raise KeyError(f"scene {self.cs.spec.name}: no body {name!r}")
        return i

    def site(self, name: str) -> int:
        i = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_SITE, name)
        if i < 0:
            raise KeyError(f"scene {self.cs.spec.name}: no site {name!r}")
        return i

    def qadr(self, joint: str) -> int:
        i = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_JOINT, joint)
        if i < 0:
            raise KeyError(f"scene {self.cs.spec.name}: no joint {joint!r}")
        return int(self.m.jnt_qposadr[i])

    def site_size(self, name: str) -> np.ndarray:
        return np.asarray(self.m.site_size[self.site(name)], np.float32)

    def is_object(self, name: str) -> bool:
        return name in self.cs.assets and self.cs.assets[name].category == "object"


def in_contact(data, geom_body: jax.Array, a: int, b: int) -> jax.Array:
    """True if any contact between a geom of body a and one of body b is closer than 2 mm."""
    c = data._impl.contact
    if c.geom.shape[0] == 0:
        return jnp.array(False)
    b1 = geom_body[c.geom[:, 0]]
    b2 = geom_body[c.geom[:, 1]]
    hit = ((b1 == a) & (b2 == b)) | ((b1 == b) & (b2 == a))
    return jnp.any(hit & (c.dist < CONTACT_TOL))


def _site_local(data, sid: int, p: jax.Array) -> jax.Array:
    return data.site_xmat[sid].reshape(3, 3).T @ (p - data.site_xpos[sid])


def compile_atom(atom: Atom, ix: SceneIndex) -> Callable:
    """Atom -> jittable fn(data) -> bool scalar."""
    parts = ix.cs.parts
    gb = ix.geom_body
    p, args = atom.pred, atom.args

    def need(n: int):
        if len(args) != n:
            raise ValueError(f"{p} takes {n} argument(s), got {args}")

    if p in ("on", "in"):
        need(2)
        a = ix.body(args[0])
        tgt = args[1]
        if p == "on" and ix.is_object(tgt):
            b = ix.body(tgt)

            def on_obj(d):
                pa, pb = d.xpos[a], d.xpos[b]
                close = jnp.linalg.norm(pa[:2] - pb[:2]) < ON_XY
                return close & (pb[2] <= pa[2]) & in_contact(d, gb, a, b)

            return on_obj
        if tgt not in parts:
            raise KeyError(f"{p}({args[0]}, {tgt}): {tgt!r} is neither an object nor a region/drawer part")
        part = parts[tgt]
        sname = part.region_site or part.site
        sid = ix.site(sname)
        size = jnp.asarray(ix.site_size(sname))
        owner = ix.body(part.body)
        if p == "on":
            def on_region(d):
                q = _site_local(d, sid, d.xpos[a])
                ok = (jnp.abs(q[0]) < size[0]) & (jnp.abs(q[1]) < size[1])
                ok &= (q[2] > -size[2] - 0.005) & (q[2] < -size[2] + 0.10)
                return ok & in_contact(d, gb, a, owner)

            return on_region

        def in_region(d):
            q = _site_local(d, sid, d.xpos[a])
            ok = (jnp.abs(q[0]) < size[0]) & (jnp.abs(q[1]) < size[1])
            ok &= (q[2] > -size[2] - 0.01) & (q[2] < size[2])
            return ok & in_contact(d, gb, a, owner)

        return in_region

    if p in ("open", "close", "turnon", "turnoff"):
        need(1)
        if args[0] not in parts or not parts[args[0]].joint:
            raise KeyError(f"{p}({args[0]}): not a drawer, door or knob part of scene {ix.cs.spec.name}")
        part = parts[args[0]]
        adr = ix.qadr(part.joint)
        if p in ("open", "close") and part.kind not in ("drawer", "door"):
            raise ValueError(f"{p}({args[0]}): a {part.kind} cannot be opened or closed")
        if p in ("turnon", "turnoff") and part.kind != "knob":
            raise ValueError(f"{p}({args[0]}): only knobs turn on/off, this is a {part.kind}")
        if p == "open":
            thr = DRAWER_OPEN if part.kind == "drawer" else DOOR_OPEN
            return lambda d: d.qpos[adr] < thr
        if p == "close":
            thr = DRAWER_CLOSED if part.kind == "drawer" else DOOR_CLOSED
            return lambda d: d.qpos[adr] > thr
        if p == "turnon":
            return lambda d: d.qpos[adr] >= KNOB_ON
        return lambda d: d.qpos[adr] < KNOB_OFF

    if p == "up":
        need(1)
        a = ix.body(args[0])
        return lambda d: d.xpos[a, 2] >= UP_Z

    if p in ("left_of", "right_of", "front_of", "behind_of"):
        need(2)
        a, b = ix.body(args[0]), ix.body(args[1])
        if p == "left_of":
            return lambda d: d.xpos[a, 1] < d.xpos[b, 1] - SIDE_MARGIN
        if p == "right_of":
            return lambda d: d.xpos[a, 1] > d.xpos[b, 1] + SIDE_MARGIN
        if p == "front_of":
            return lambda d: d.xpos[a, 0] > d.xpos[b, 0] + SIDE_MARGIN
        return lambda d: d.xpos[a, 0] < d.xpos[b, 0] - SIDE_MARGIN
    raise ValueError(f"unknown predicate {p!r}")


class GoalTable:
    """All atoms of a scene's tasks evaluated at once; a task's success is the AND of its
    atoms, selected by task index, so one batch can mix tasks."""

    def __init__(self, tasks: Sequence[TaskSpec], ix: SceneIndex):
        atoms: list[Atom] = []
        for t in tasks:
            for a in t.goal:
                if a not in atoms:
                    atoms.append(a)
        self.atoms = tuple(atoms)
        self.fns = [compile_atom(a, ix) for a in atoms]
        mask = np.zeros((len(tasks), max(len(atoms), 1)), bool)
        for i, t in enumerate(tasks):
            for a in t.goal:
                mask[i, atoms.index(a)] = True
        self.mask = jnp.asarray(mask)

    def atom_values(self, data) -> jax.Array:
        """bool[n_atoms] for one world."""
        if not self.fns:
            return jnp.zeros((1,), bool)
        return jnp.stack([jnp.asarray(f(data), bool) for f in self.fns])

    def success(self, data, task_idx) -> jax.Array:
        """bool scalar for one world: all atoms of task `task_idx` hold."""
        vals = self.atom_values(data)
        return jnp.all(vals | ~self.mask[task_idx])
