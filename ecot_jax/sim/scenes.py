"""Scenes: table, robot, fixtures and objects compiled into one MuJoCo / MJX model per scene.

A scene is data (`SceneSpec`: fixtures with poses, objects); `build_scene(spec, tasks)`
writes the MJCF and compiles it. Choice (documented cost): **one model per scene holding the
objects of every task of that scene**; a task's unused objects are parked at table height
1 m or more to the side (out of the camera's view and the gripper's reach) and the
suite's distractor pool (`Suite.distractor_pool`, `extra_objects`) is parked the same way until
the perturb_distractors split puts 1-2 of it on the table. Cost: every parked object keeps its
degrees of freedom and its table contacts (4 rows each), so keep scenes to <= ~10 objects.
Fixtures are static bodies, or mocap bodies where the scene's `fixture_half` > 0 (LIBERO
jitters fixtures by +/-1 cm): the env then sets each world's fixture positions in `mocap_pos`.

Contacts come only from explicit `<pair>`s (all geoms have contype=conaffinity=0):
objects' base geoms vs `table_plane`, an invisible plane at the table top (friction 1);
objects' grip geoms and fixture handles/knobs vs the two finger pads (friction 1.5); and
for every on/in relation a task's goal or init names, the moved object's base vs the
support's geoms. Objects not related by a task pass through each other (placements keep
them apart). The table is a plane for contacts, not its box, because MJX culls box-box
pairs to the `max_geom_pairs` nearest by bounding sphere: the table box's 0.8 m sphere made
every object-table pair "nearest" and crowded out the pairs that matter (a bowl being
stacked lost some of its wall contacts and sank into the lower bowl); plane pairs are never
culled and cost less than box-box ones.

Robot: a parallel-jaw gripper on a Cartesian mount, Playground style: slide x, y, z and
hinges yaw (z), pitch (y), roll (x) at the grip point, all with position actuators and
gravity compensation; two finger slide joints with position actuators (force-limited,
30 N each, damped so that a closing pad moves at most ~4 mm per physics step: a faster pad
passed through a bowl's 1 cm wall and pinched the wall instead of the bowl). At zero angles
the gripper points down and closes along world x.

    spec = SCENES["kitchen_table"]; cs = build_scene(spec, tasks)
    cs.mj_model, cs.xml, cs.object_names, cs.object_displays, cs.parts, cs.assets
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import mujoco
import numpy as np

from ecot_jax.sim.assets import Asset, Item, Part, PAD_FRICTION, OBJ_FRICTION, box, _f

TABLE_TOP = 0.90  # m, like LIBERO
TABLE_HALF = (0.5, 0.6)  # 1.0 x 1.2 m
HOME = (-0.25, 0.0, 1.15)  # grip point at rest (world)
# Slide / hinge ranges of the mount relative to HOME (targets are clipped to these).
ROBOT_RANGE = np.array([[-0.30, 0.75], [-0.55, 0.55], [-0.27, 0.30],
                        [-math.pi, math.pi], [-1.0, 1.0], [-1.0, 1.0]], dtype=np.float64)
FINGER_OPEN = 0.085  # finger joint target when open (each pad's inner face 8.5 cm from centre)
ROBOT_JOINTS = ("robot_x", "robot_y", "robot_z", "robot_yaw", "robot_pitch", "robot_roll")
FINGER_JOINTS = ("finger_left_joint", "finger_right_joint")
PADS = ("pad_left", "pad_right")
CAMERA_POS = (0.5886, 0.0, 1.4904)  # LIBERO agentview (world frame, table centred at origin)
CAMERA_QUAT = (0.6380, 0.3048, 0.3048, 0.6380)  # wxyz; looks along -x and down 39 degrees
PARK_Y0 = 1.0  # parked objects stand at table height at |y| >= 1 m (outside the camera's view)


@dataclass(frozen=True)
class SceneSpec:
    """A scene as data: fixtures (with poses) and objects (posed by tasks or parked)."""

    name: str
    fixtures: tuple[Item, ...]
    objects: tuple[Item, ...]
    # xy box on the table (xmin, xmax, ymin, ymax) where distractors are sampled
    distractor_area: tuple[float, float, float, float] = (-0.30, 0.15, -0.35, 0.35)
    extra_supports: tuple[tuple[str, str], ...] = ()  # (object, support entity) pairs to add
    fixture_half: float = 0.0  # m: half side of each fixture's xy init box (LIBERO: 0.01); 0 = fixed


SCENES: dict[str, SceneSpec] = {}


def register_scene(spec: SceneSpec) -> SceneSpec:
    """Add a scene to the registry (names must be unique)."""
    if spec.name in SCENES and SCENES[spec.name] != spec:
        raise ValueError(f"scene {spec.name!r} is already registered with a different spec")
    SCENES[spec.name] = spec
    return spec


def get_scene(name: str) -> SceneSpec:
    if name not in SCENES:
        raise KeyError(f"unknown scene {name!r}; registered scenes: {', '.join(sorted(SCENES))}")
    return SCENES[name]


@dataclass
class CompiledScene:
    """A compiled scene: MJCF text, host model and the name tables the env needs."""

    spec: SceneSpec
    xml: str
    mj_model: mujoco.MjModel
    assets: dict[str, Asset]  # object and fixture assets by body name
    object_names: tuple[str, ...]  # body names of objects (scene order)
    object_displays: tuple[str, ...]  # display names, numbered when two share one
    parts: dict[str, Part]  # entity name -> Part (regions, drawers, knobs, doors)
    park: dict[str, tuple[float, float, float]]  # parking pose of each object
    n_pairs: int = 0
    n_collision_geoms: int = 0


PAD_HALF = (0.008, 0.012, 0.025)  # finger pad box half sizes; pads are centred on the grip point in z


def _robot_xml() -> str:
    pad = PAD_HALF
    link = "0.55 0.56 0.6 1"
    pads = []
    for side, sgn in (("left", 1), ("right", -1)):
        pads.append(
            f'<body name="finger_{side}" gravcomp="1">'
            f'<joint name="finger_{side}_joint" type="slide" axis="{sgn} 0 0" armature="0.05"/>'
            + box(f"pad_{side}", (sgn * pad[0], 0, 0), pad, (0.25, 0.25, 0.28, 1), 0.08)
            + box(f"finger_{side}_link", (sgn * 0.006, 0, -0.05), (0.006, 0.011, 0.025), (0.55, 0.56, 0.6, 1),
                  group=1)
            + "</body>")
    return (
        f'<body name="robot_mount" pos="{_f(HOME)}" gravcomp="1">'
        '<inertial pos="0 0 0" mass="1.0" diaginertia="0.01 0.01 0.01"/>'
        '<joint name="robot_x" type="slide" axis="1 0 0"/>'
        '<joint name="robot_y" type="slide" axis="0 1 0"/>'
        '<joint name="robot_z" type="slide" axis="0 0 1"/>'
        '<joint name="robot_yaw" type="hinge" axis="0 0 1" armature="0.02"/>'
        '<joint name="robot_pitch" type="hinge" axis="0 1 0" armature="0.02"/>'
        '<joint name="robot_roll" type="hinge" axis="1 0 0" armature="0.02"/>'
        '<site name="grip_site" pos="0 0 0" size="0.006" rgba="1 0 0 0" group="4"/>'
        # hand frame: z points down, x = world x at zero angles
        '<body name="hand" quat="0 1 0 0" gravcomp="1">'
        '<inertial pos="0 0 -0.08" mass="0.4" diaginertia="0.002 0.002 0.001"/>'
        + box("palm", (0, 0, -0.085), (0.05, 0.018, 0.01), (0.3, 0.3, 0.32, 1), group=1)
        + f'<geom name="wrist" type="capsule" fromto="0 0 -0.095 0 0 -0.3" size="0.02" rgba="{link}" group="1" mass="0"/>'
        + "".join(pads)
        + "</body></body>"
    )


def _actuators_xml() -> str:
    kp = {"robot_x": (2000, 120), "robot_y": (2000, 120), "robot_z": (2000, 120),
          "robot_yaw": (40, 3), "robot_pitch": (40, 3), "robot_roll": (40, 3)}
    out = []
    for j, (p, v) in kp.items():
        fr = 200 if j in ("robot_x", "robot_y", "robot_z") else 20
        out.append(f'<position name="act_{j[6:]}" joint="{j}" kp="{p}" kv="{v}" forcerange="-{fr} {fr}"/>')
    for side in ("left", "right"):
        out.append(f'<position name="act_finger_{side}" joint="finger_{side}_joint" kp="600" kv="40"'
                   ' forcerange="-30 30"/>')
    return "<actuator>" + "".join(out) + "</actuator>"


def _pair(g1: str, g2: str, friction: float, condim: int = 3) -> str:
    return (f'<pair geom1="{g1}" geom2="{g2}" condim="{condim}" '
            f'friction="{friction:.3g} {friction:.3g} 0.005 0.0001 0.0001" solref="0.01 1"/>')


def display_names(assets: Iterable[Asset]) -> tuple[str, ...]:
    """Display names, numbered ("black bowl 1", "black bowl 2") when two share one."""
    assets = list(assets)
    counts: dict[str, int] = {}
    for a in assets:
        counts[a.display] = counts.get(a.display, 0) + 1
    seen: dict[str, int] = {}
    out = []
    for a in assets:
        if counts[a.display] > 1:
            seen[a.display] = seen.get(a.display, 0) + 1
            out.append(f"{a.display} {seen[a.display]}")
        else:
            out.append(a.display)
    return tuple(out)


def support_geoms_of(name: str, assets: dict[str, Asset], parts: dict[str, Part]) -> tuple[str, ...]:
    """Geoms an object put on/in entity `name` (object, region or drawer) rests on."""
    if name == "table":
        return ("table_plane",)
    if name in parts:
        return parts[name].support_geoms
    if name in assets:
        return assets[name].support_geoms
    raise KeyError(f"unknown support entity {name!r}")


def build_scene(spec: SceneSpec, relations: Iterable[tuple[str, str]] = (), physics_dt: float = 0.005,
                extra_objects: Iterable[Item] = ()) -> CompiledScene:
    """Compile `spec`; `relations` are (object, support entity) pairs needing contacts
    (from the tasks' goals and init placements); `extra_objects` (the distractor pool) are
    added after the scene's objects, parked."""
    fixtures = [it.build() for it in spec.fixtures]
    objects = [it.build() for it in tuple(spec.objects) + tuple(extra_objects)]
    assets = {a.name: a for a in fixtures + objects}
    if len(assets) != len(fixtures) + len(objects):
        raise ValueError(f"scene {spec.name}: duplicate asset names")
    parts: dict[str, Part] = {}
    for a in fixtures + objects:
        for p in a.parts:
            parts[p.name] = p

    body = []
    for it, a in zip(spec.fixtures, fixtures):
        xml = a.body_xml.replace("{pos}", _f((it.pos[0], it.pos[1], TABLE_TOP))).replace("{euler}", _f((0, 0, it.yaw)))
        if spec.fixture_half > 0:  # its pose comes from each world's mocap_pos (set at reset)
            head = f'<body name="{a.name}"'
            if not xml.startswith(head):
                raise ValueError(f"scene {spec.name}: fixture {a.name}'s MJCF does not start with {head!r}")
            xml = head + ' mocap="true"' + xml[len(head):]
        body.append(xml)
    park: dict[str, tuple[float, float, float]] = {}
    for i, a in enumerate(objects):
        side = 1 if i % 2 == 0 else -1
        park[a.name] = (-0.2 + 0.25 * ((i // 2) % 3), side * (PARK_Y0 + 0.25 * (i // 6)), TABLE_TOP)
        body.append(a.body_xml.replace("{pos}", _f(park[a.name])).replace("{euler}", "0 0 0"))

    pairs = []
    for a in objects:
        for g in a.base_geoms:
            pairs.append(_pair(g, "table_plane", OBJ_FRICTION))
        for g in a.grip_geoms:
            for pad in PADS:
                pairs.append(_pair(g, pad, PAD_FRICTION))
    for p in parts.values():
        for g in p.grip_geoms:
            for pad in PADS:
                pairs.append(_pair(g, pad, PAD_FRICTION))
    done = set()
    for obj, sup in list(relations) + list(spec.extra_supports):
        if (obj, sup) in done or sup == "table":
            continue
        done.add((obj, sup))
        if obj not in assets or assets[obj].category != "object":
            raise KeyError(f"scene {spec.name}: relation names unknown object {obj!r}")
        for g in assets[obj].base_geoms:
            for s in support_geoms_of(sup, assets, parts):
                if s.startswith(obj + "_"):
                    continue
                pairs.append(_pair(g, s, OBJ_FRICTION))
    n_obj = len(objects)
    n_pairs = len(pairs)

    hx, hy = TABLE_HALF
    xml = f"""<mujoco model="{spec.name}">
<compiler angle="radian" autolimits="true"/>
<option timestep="{physics_dt:.6g}" integrator="implicitfast" iterations="5" ls_iterations="8" cone="pyramidal">
  <flag eulerdamp="disable"/>
</option>
<custom>
  <numeric name="max_contact_points" data="{4 * (n_obj + 6)}"/>
  <numeric name="max_geom_pairs" data="{n_obj + 12}"/>
</custom>
<visual><global offwidth="256" offheight="256"/><quality shadowsize="0"/></visual>
<default><geom contype="0" conaffinity="0" solref="0.01 1"/></default>
<asset>
  <material name="table_mat" rgba="0.78 0.72 0.62 1"/>
  <material name="floor_mat" rgba="0.35 0.36 0.38 1"/>
  <material name="leg_mat" rgba="0.4 0.3 0.2 1"/>
</asset>
<worldbody>
  <light name="top_light" pos="0 0 2.6" dir="0 0 -1" diffuse="0.8 0.8 0.8" specular="0.2 0.2 0.2" directional="true"/>
  <light name="front_light" pos="1.2 0 2.0" dir="-0.6 0 -0.8" diffuse="0.3 0.3 0.3" directional="true"/>
  <camera name="agentview" pos="{_f(CAMERA_POS)}" quat="{_f(CAMERA_QUAT)}" fovy="45"/>
  <geom name="floor" type="plane" size="3 3 0.1" material="floor_mat" group="0"/>
  <body name="table" pos="0 0 {TABLE_TOP - 0.025:.4f}">
    <geom name="table_top" type="box" size="{hx} {hy} 0.025" material="table_mat" group="0"/>
    <geom name="table_plane" type="plane" pos="0 0 0.025" size="0 0 1" group="3" rgba="0 0 0 0"/>
    {"".join(f'<geom name="table_leg{i}" type="box" pos="{sx * (hx - 0.05):.3f} {sy * (hy - 0.05):.3f} {-(TABLE_TOP - 0.025) / 2:.4f}" size="0.025 0.025 {(TABLE_TOP - 0.05) / 2:.4f}" material="leg_mat" group="1"/>' for i, (sx, sy) in enumerate([(1, 1), (1, -1), (-1, 1), (-1, -1)]))}
  </body>
  {_robot_xml()}
  {"".join(body)}
</worldbody>
<contact>{"".join(pairs)}</contact>
{_actuators_xml()}
</mujoco>"""
    try:
        m = mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise ValueError(f"scene {spec.name}: MJCF failed to compile: {e}") from None
    ncol = len({g for p in pairs for g in p.split('"')[1:4:2]})
    return CompiledScene(spec, xml, m, assets, tuple(a.name for a in objects), display_names(objects), parts,
                         park, n_pairs=n_pairs, n_collision_geoms=ncol)
