"""The `libero90` suite: LIBERO-90's 90 instructions as tasks in 20 MJX scenes, each solved by
the scripted expert.

Scenes follow LIBERO-90's own grouping (KITCHEN_SCENE1..10, LIVING_ROOM_SCENE1..6,
STUDY_SCENE1..4; the instruction file lists them in that order, KITCHEN_SCENE10 first).
Objects carry the instructions' names ("black bowl", "butter", "yellow and white mug", ...);
two objects sharing a name are shown numbered ("black bowl 1") by the sim core's
`display_names`, and the instruction picks one by its place:

- front / back: larger / smaller world x (x points at the agentview camera, so "front" is the
  object nearer the camera, lower in the image); middle: between the two.
- left / right: smaller / larger world y (image left / right from the camera).
- "on top of the cabinet": the cabinet's top region; "on the cabinet shelf": the shelf board;
  "under the cabinet shelf": the table region below the board; "to the right of the plate",
  "to the front of the white mug", "to the right of the caddy": right_of / front_of atoms,
  with a target region next to the reference (a site on its body) for the expert.

Every same-name group is laid out so that the reference is unambiguous in every split: the
regions of e.g. the front and the back butter stay disjoint and ordered along x even when
widened `tasks.PERTURB_SCALE` times (checked by `layout_problems` and the tests).

    from ecot_jax.sim.tasks import get_suite
    suite = get_suite("libero90")           # 90 TaskSpecs, in the instruction file's order
    SCENE_OF_LINE                           # 1-based line -> scene name
    layout_problems(task) -> list[str]      # overlapping or misordered init regions (empty = ok)

Extra assets defined here on top of `assets.py`'s building blocks (registered into
`assets.ASSETS` under `l90_*` keys): a 4-compartment desk caddy (front/back/left/right) with
a "right side" target region, a two-level cabinet shelf (shelf board, top, space under),
a frying pan gripped by its rim, a small book, a microwave whose door is pulled diagonally
(so one pull direction both opens and closes the hinge), and plates/mugs carrying side
regions ("left side of the plate", "front of the white mug"). Every support is reduced to
its floor geom (`base_only`: caddy, tray, basket, drawer, bowl) so that a carried object's
contact pairs never crowd the finger pads out of MJX's `max_geom_pairs` budget.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import sys
from typing import Iterable, Sequence

import imageio.v2 as imageio
import mujoco
import numpy as np

from ecot_jax.cli import main_wrapper, make_parser
from ecot_jax.config import SimConfig
from ecot_jax.errors import UserError
from ecot_jax.fsutil import atomic_file
from ecot_jax.sim import assets as A
from ecot_jax.sim.assets import (BLACK, BLUE, BROWN, CREAM, DARK_GREY, GREEN, ORANGE, RED, SILVER, WHITE, WOOD, YELLOW,
                                 Asset, Item, Part, box, cyl, site)
from ecot_jax.sim.render import Renderer
from ecot_jax.sim.scenes import SceneSpec, get_scene, register_scene
from ecot_jax.sim.tasks import (FIXTURE_HALF, OBJECT_HALF, Atom, Place, Primitive, TaskSpec, make_task, register_suite,
                                uses_pool)

INSTRUCTIONS_FILE = os.path.join(os.path.dirname(__file__), "libero90_instructions.txt")
PI2 = math.pi / 2
PLATE_BLUE = (0.70, 0.80, 0.95, 1.0)
YELLOW_WHITE = (0.95, 0.88, 0.45, 1.0)


def read_instructions(path: str = INSTRUCTIONS_FILE) -> list[str]:
    """The 90 instruction lines (stripped, blank lines dropped)."""
    with open(path) as f:
        return [ln.strip() for ln in f if ln.strip()]


# --------------------------------------------------------------------------------------
# Extra assets
# --------------------------------------------------------------------------------------


def with_regions(a: Asset, regions: Sequence[tuple[str, str, tuple, tuple, str, tuple]]) -> Asset:
    """`a` plus region sites in its body: (suffix, display, pos, half size, owner body, support geoms).
    The site's bottom face is the surface an object is set on (support_z = -half_z)."""
    sites, parts = [], []
    for suffix, display, pos, size, owner, sup in regions:
        sn = f"{a.name}_{suffix}"
        sites.append(site(sn, pos, size))
        parts.append(Part(sn, "region", display, owner, sn, drop_site=sn, support_geoms=tuple(sup),
                          support_z=-size[2]))
    i = a.body_xml.rindex("</body>")
    return dataclasses.replace(a, body_xml=a.body_xml[:i] + "".join(sites) + a.body_xml[i:],
                               parts=a.parts + tuple(parts))


def plate_sides(name: str, display: str = "plate", rgba=WHITE, radius: float = 0.08) -> Asset:
    """A plate with `{name}_left_side` / `{name}_right_side` target regions 17 cm to either side."""
    p = A.plate(name, display, rgba, radius=radius)
    r = ((0.04, 0.04, 0.02))
    return with_regions(p, [("left_side", f"left side of the {display}", (0, -0.17, 0.02), r, name, ()),
                            ("right_side", f"right side of the {display}", (0, 0.17, 0.02), r, name, ())])


def mug_front(name: str, display: str = "mug", rgba=WHITE) -> Asset:
    """A mug with a `{name}_front` target region 13 cm in front of it (toward the camera)."""
    return with_regions(A.mug(name, display, rgba),
                        [("front", f"front of the {display}", (0.13, 0, 0.02), (0.035, 0.035, 0.02), name, ())])


def caddy4(name: str, display: str = "caddy", rgba=WOOD) -> Asset:
    """Static desk caddy, long along x: front (+x) and back (-x) compartments at the ends, left
    (-y) and right (+y) compartments in the middle; `{name}_right_side` is the table region to
    its right. Regions `{name}_{front,back,left,right}_compartment`."""
    hx, hy, wall_h, t, bt = 0.24, 0.135, 0.06, 0.005, 0.006
    zw = 2 * bt + wall_h / 2
    dark = tuple(c * 0.85 for c in rgba[:3]) + (1.0,)
    g = [box(f"{name}_base", (0, 0, bt), (hx, hy, bt), rgba),
         box(f"{name}_wall_px", (hx - t, 0, zw), (t, hy, wall_h / 2), rgba),
         box(f"{name}_wall_nx", (-hx + t, 0, zw), (t, hy, wall_h / 2), rgba),
         box(f"{name}_wall_py", (0, hy - t, zw), (hx, t, wall_h / 2), rgba),
         box(f"{name}_wall_ny", (0, -hy + t, zw), (hx, t, wall_h / 2), rgba),
         box(f"{name}_div_front", (0.08, 0, zw), (t, hy - 2 * t, wall_h / 2), dark),
         box(f"{name}_div_back", (-0.08, 0, zw), (t, hy - 2 * t, wall_h / 2), dark),
         box(f"{name}_div_mid", (0, 0, zw), (0.08 - t, t, wall_h / 2), dark)]
    geoms = tuple(re.findall(r'name="([^"]+)"', "".join(g)))
    h = 0.04
    comp = {"front": ((0.16, 0.0), (0.07, 0.12)), "back": ((-0.16, 0.0), (0.07, 0.12)),
            "left": ((0.0, -0.065), (0.07, 0.055)), "right": ((0.0, 0.065), (0.07, 0.055))}
    parts = []
    for nm, ((cx, cy), (sx, sy)) in comp.items():
        sn = f"{name}_{nm}_compartment"
        g.append(site(sn, (cx, cy, 2 * bt + h), (sx, sy, h)))
        parts.append(Part(sn, "region", f"{nm} compartment of the {display}", name, sn, drop_site=sn,
                          support_geoms=(f"{name}_base",), support_z=-h))
    side = f"{name}_right_side"
    g.append(site(side, (0.0, hy + 0.10, 0.02), (0.04, 0.04, 0.02)))
    parts.append(Part(side, "region", f"right side of the {display}", name, side, drop_site=side,
                      support_geoms=(), support_z=-0.02))
    xml = f'<body name="{name}" pos="{{pos}}" euler="{{euler}}">' + "".join(g) + "</body>"
    del geoms  # walls and dividers are rendered but pair with nothing (see base_only)
    return Asset(name, display, "fixture", xml, support_geoms=(f"{name}_base",), height=2 * bt + wall_h,
                 parts=tuple(parts), footprint=0.28)


SHELF_LOW, SHELF_TOP = 0.19, 0.36  # board bottoms above the table (m)


def cabinet_shelf(name: str, display: str = "cabinet shelf", top_display: str = "top of the cabinet",
                  rgba=WOOD, hx: float = 0.10, hy: float = 0.14) -> Asset:
    """Open two-level shelf: a shelf board (bottom 19 cm above the table) and a top board (36 cm).
    Regions: `{name}_shelf_region` (on the shelf board), `{name}_top_region` (on top) and
    `{name}_under_region` (the table under the shelf board; its owner is the table). The
    heights let the expert's carry paths (12 cm above the table at least, 5 cm above a
    region) pass under the shelf board and between the boards."""
    t = 0.008
    dark = tuple(c * 0.8 for c in rgba[:3]) + (1.0,)
    zl, zt = SHELF_LOW + t, SHELF_TOP + t
    g = [box(f"{name}_board", (0, 0, zl), (hx, hy, t), rgba),
         box(f"{name}_top", (0, 0, zt), (hx, hy, t), rgba),
         box(f"{name}_side_l", (0, -hy + t, (zt + t) / 2), (hx, t, (zt + t) / 2), rgba, group=1),
         box(f"{name}_side_r", (0, hy - t, (zt + t) / 2), (hx, t, (zt + t) / 2), rgba, group=1),
         box(f"{name}_back", (-hx + t, 0, (zt + t) / 2), (t, hy - 2 * t, (zt + t) / 2), dark, group=1)]
    xml = f'<body name="{name}" pos="{{pos}}" euler="{{euler}}">' + "".join(g) + "</body>"
    a = Asset(name, display, "fixture", xml, support_geoms=(f"{name}_board", f"{name}_top"), height=zt + t,
              footprint=math.hypot(hx, hy))
    r = (hx - 0.025, hy - 0.035)
    return with_regions(a, [
        ("shelf_region", display, (0, 0, zl + t + 0.02), r + (0.02,), name, (f"{name}_board",)),
        ("top_region", top_display, (0, 0, zt + t + 0.02), r + (0.02,), name, (f"{name}_top",)),
        ("under_region", f"space under the {display}", (0, 0, 0.03), r + (0.03,), "table", ()),
    ])


def frying_pan_rim(name: str, display: str = "frying pan", rgba=DARK_GREY) -> Asset:
    """Frying pan gripped across its rim: a collision-only base box the pads close on, a visual
    round pan and a visual handle."""
    g = [box(f"{name}_base", (0, 0, 0.01), (0.06, 0.06, 0.01), rgba, 0.3, group=3),
         cyl(f"{name}_vis", (0, 0, 0.01), 0.075, 0.01, rgba),
         cyl(f"{name}_inner", (0, 0, 0.0205), 0.062, 0.0005, tuple(c * 0.7 for c in rgba[:3]) + (1,)),
         box(f"{name}_handle", (0.0, -0.13, 0.016), (0.011, 0.055, 0.006), BLACK, group=1)]
    return Asset(name, display, "object", A._body(name, g, True), base_geoms=(f"{name}_base",),
                 grip_geoms=(f"{name}_base",), support_geoms=(f"{name}_base",), height=0.02, grasp_z=0.01,
                 support_z=0.02, footprint=0.09)


def small_book(name: str, display: str = "book", rgba=BLUE) -> Asset:
    """Book lying flat, 5.6 x 10 x 4 cm (narrow side along its local x, which the gripper closes across)."""
    hx, hy, hz = 0.028, 0.05, 0.02
    g = [box(f"{name}_col", (0, 0, hz), (hx, hy, hz), rgba, 0.2),
         box(f"{name}_pages", (0.003, 0, hz), (hx - 0.002, hy - 0.005, hz * 0.8), CREAM, group=1)]
    return Asset(name, display, "object", A._body(name, g, True), base_geoms=(f"{name}_col",),
                 grip_geoms=(f"{name}_col",), support_geoms=(f"{name}_col",), height=2 * hz, grasp_z=hz * 1.2,
                 grasp_yaw=0.0, support_z=2 * hz, footprint=math.hypot(hx, hy) + 0.015)


def microwave_diag(name: str, display: str = "microwave", rgba=SILVER) -> Asset:
    """The sim core's microwave with its door pulled diagonally (local (-1, 1)/sqrt 2, the arc's
    tangent at 45 degrees), so the expert's straight pull opens past LIBERO's -1.3 rad and the
    reverse push closes it; travel 1.6 rad."""
    a = A.microwave(name, display, rgba)
    s = 1 / math.sqrt(2)
    parts = tuple(dataclasses.replace(p, pull_dir=(-s, s), travel=1.6) if p.kind == "door" else p for p in a.parts)
    return dataclasses.replace(a, parts=parts)


def base_only(a: Asset) -> Asset:
    """`a` with every support (its own and its parts') reduced to its floor geom: one contact pair
    per on/in relation instead of five. MJX keeps only the `max_geom_pairs` nearest box-box
    pairs per step; a container's walls near a carried object would crowd out the finger-pad
    pairs and drop the grasp. Objects dropped inside rest on the floor; walls stay visual."""
    def floor(geoms):
        g = [x for x in geoms if x.endswith(("_base", "_bottom"))]
        return tuple(g[:1]) if g else tuple(geoms)

    parts = tuple(dataclasses.replace(p, support_geoms=floor(p.support_geoms)) if p.support_geoms else p
                  for p in a.parts)
    return dataclasses.replace(a, support_geoms=floor(a.support_geoms), parts=parts)


def bowl_nest(name: str, display: str = "bowl", rgba=BLACK, half: float = 0.045) -> Asset:
    """A bowl others stack on by nesting onto its base (one contact pair; see base_only): the
    upper bowl is released just above the lower one's base and rests on it, 12 mm up."""
    a = base_only(A.bowl(name, display, rgba, half=half))
    return dataclasses.replace(a, support_z=0.012)


def cabinet_l90(name: str, display: str = "cabinet", rgba=WOOD) -> Asset:
    """The sim core's cabinet; objects put in a drawer rest on the drawer's bottom only."""
    a = A.cabinet(name, display, rgba)
    parts = tuple(dataclasses.replace(p, support_geoms=(f"{p.name}_bottom",)) if p.kind == "drawer" else p
                  for p in a.parts)
    return dataclasses.replace(a, parts=parts)


for _k, _f in {"l90_bowl": bowl_nest, "l90_cabinet": cabinet_l90,
               "l90_tray": lambda n, d="tray", rgba=DARK_GREY: base_only(A.tray(n, d, rgba)),
               "l90_basket": lambda n, d="basket", rgba=BROWN: base_only(A.basket(n, d, rgba)),
               "l90_plate_sides": plate_sides, "l90_mug_front": mug_front, "l90_caddy": caddy4,
               "l90_cabinet_shelf": cabinet_shelf, "l90_frying_pan": frying_pan_rim, "l90_book": small_book,
               "l90_microwave": microwave_diag}.items():
    A.ASSETS.setdefault(_k, _f)


# --------------------------------------------------------------------------------------
# Objects by name (kind, display, kwargs)
# --------------------------------------------------------------------------------------


def _obj(kind: str, name: str, display: str, **kw) -> Item:
    return Item(kind, name, display, tuple(kw.items()))


def black_bowl(n: int, half: float = 0.045) -> Item:
    return _obj("l90_bowl", f"black_bowl_{n}", "black bowl", rgba=BLACK, half=half)


WHITE_BOWL = _obj("l90_bowl", "white_bowl_1", "white bowl", rgba=WHITE, half=0.045)
PLATE = _obj("plate", "plate_1", "plate", rgba=PLATE_BLUE, radius=0.08)
BUTTER = lambda n: _obj("grocery_box", f"butter_{n}", "butter", size=(0.02, 0.035, 0.018), rgba=YELLOW,
                        label_rgba=CREAM)
PUDDING = _obj("grocery_box", "chocolate_pudding_1", "chocolate pudding", size=(0.022, 0.035, 0.02), rgba=BROWN,
               label_rgba=CREAM)
CREAM_CHEESE = _obj("grocery_box", "cream_cheese_1", "cream cheese", size=(0.025, 0.04, 0.022), rgba=SILVER,
                    label_rgba=BLUE)
KETCHUP = _obj("bottle", "ketchup_1", "ketchup", radius=0.024, height=0.14, rgba=RED, cap_rgba=WHITE)
WINE = _obj("bottle", "wine_bottle_1", "wine bottle", radius=0.027, height=0.2, rgba=(0.25, 0.05, 0.10, 1.0),
            cap_rgba=DARK_GREY)
MILK = _obj("grocery_box", "milk_1", "milk", size=(0.025, 0.025, 0.06), rgba=WHITE, label_rgba=BLUE)
ORANGE_JUICE = _obj("grocery_box", "orange_juice_1", "orange juice", size=(0.025, 0.025, 0.06), rgba=ORANGE,
                    label_rgba=GREEN)
SALAD_DRESSING = _obj("bottle", "salad_dressing_1", "salad dressing", radius=0.024, height=0.14, rgba=GREEN,
                      cap_rgba=WHITE)
SOUP = _obj("can", "alphabet_soup_1", "alphabet soup", radius=0.03, height=0.09, rgba=ORANGE, label_rgba=WHITE)
TOMATO = _obj("can", "tomato_sauce_1", "tomato sauce", radius=0.03, height=0.09, rgba=RED, label_rgba=GREEN)
MOKA = lambda n: _obj("moka_pot", f"moka_pot_{n}", "moka pot", rgba=SILVER)
PAN = _obj("l90_frying_pan", "frying_pan_1", "frying pan", rgba=DARK_GREY)
RED_MUG = _obj("mug", "red_mug_1", "red mug", rgba=RED)
WHITE_MUG = _obj("mug", "white_mug_1", "white mug", rgba=WHITE)
YW_MUG = _obj("mug", "yellow_white_mug_1", "yellow and white mug", rgba=YELLOW_WHITE)
BOOK = _obj("l90_book", "book_1", "book", rgba=BLUE)
BASKET = _obj("l90_basket", "basket_1", "basket", rgba=BROWN)
TRAY = _obj("l90_tray", "tray_1", "tray", rgba=DARK_GREY)

CAB = Item("l90_cabinet", "cabinet_1", "cabinet", (("rgba", WOOD),), pos=(-0.16, 0.34), yaw=PI2)
TOP, BOT = "cabinet_1_top_drawer", "cabinet_1_bottom_drawer"
CAB_TOP = "cabinet_1_top_region"
CLOSED = ((f"{TOP}_joint", -0.004, 0.0), (f"{BOT}_joint", -0.004, 0.0))
TOP_OPEN = ((f"{TOP}_joint", -0.16, -0.15), (f"{BOT}_joint", -0.004, 0.0))
BOT_OPEN = ((f"{TOP}_joint", -0.004, 0.0), (f"{BOT}_joint", -0.16, -0.15))
KNOB_OFF = (("stove_1_knob_joint", -0.25, -0.15),)
KNOB_ON = (("stove_1_knob_joint", 0.8, 0.9),)
DOOR_CLOSED = (("microwave_1_door_joint", -0.004, 0.0),)
DOOR_OPEN = (("microwave_1_door_joint", -1.55, -1.5),)
CABINET_AREA = (-0.28, 0.15, -0.34, -0.06)  # distractors stay clear of the cabinet and its drawers


def P(obj: str, x: float, y: float, yaw: float = 0.0, on: str = "table") -> Place:
    """A standard-split init region: LIBERO's +-2.5 cm (1.2x that in perturb, if task-relevant)."""
    return Place(obj, x, y, OBJECT_HALF, OBJECT_HALF, yaw, 0.0, on)


# --------------------------------------------------------------------------------------
# Scenes and tasks: one builder per LIBERO-90 scene, in the instruction file's order
# --------------------------------------------------------------------------------------

_TASKS: list[TaskSpec] = []
SCENE_OF_LINE: dict[int, str] = {}
_LINES = read_instructions()


def _scene(name: str, fixtures: Iterable[Item], objects: Iterable[Item], area=None) -> str:
    kw = {} if area is None else {"distractor_area": area}
    register_scene(SceneSpec(name=name, fixtures=tuple(fixtures), objects=tuple(objects), fixture_half=FIXTURE_HALF,
                             **kw))
    return name


def _task(line: int, instruction: str, scene: str, place, goal, joints=(), program=None) -> None:
    """Add the task of 1-based `line`; the instruction must be that line's text."""
    if _LINES[line - 1] != instruction:
        raise ValueError(f"libero90 line {line}: expected {_LINES[line - 1]!r}, the task says {instruction!r}")
    prog = None if program is None else [Primitive(*p) for p in program]
    _TASKS.append(make_task(instruction, scene, place, goal, joints=joints, program=prog))
    SCENE_OF_LINE[line] = scene


def on(a, b):
    return Atom("on", (a, b))


def in_(a, b):
    return Atom("in", (a, b))


def _kitchen_scene10():
    s = _scene("kitchen_scene10", [CAB], [black_bowl(1), BUTTER(1), BUTTER(2), PUDDING, PLATE], CABINET_AREA)
    # butter_1 at the front (x 0.04), butter_2 at the back (x -0.22)
    base = [P("butter_1", 0.04, -0.12), P("butter_2", -0.22, -0.12), P("chocolate_pudding_1", -0.09, -0.30),
            P("black_bowl_1", 0.14, 0.12)]
    _task(1, "close the top drawer of the cabinet", s, base, [Atom("close", (TOP,))], TOP_OPEN)
    _task(2, "close the top drawer of the cabinet and put the black bowl on top of it", s, base,
          [Atom("close", (TOP,)), on("black_bowl_1", CAB_TOP)], TOP_OPEN)
    _task(3, "put the black bowl in the top drawer of the cabinet", s, base, [in_("black_bowl_1", TOP)], TOP_OPEN)
    _task(4, "put the butter at the back in the top drawer of the cabinet and close it", s, base,
          [in_("butter_2", TOP), Atom("close", (TOP,))], TOP_OPEN)
    _task(5, "put the butter at the front in the top drawer of the cabinet and close it", s, base,
          [in_("butter_1", TOP), Atom("close", (TOP,))], TOP_OPEN)
    _task(6, "put the chocolate pudding in the top drawer of the cabinet and close it", s, base,
          [in_("chocolate_pudding_1", TOP), Atom("close", (TOP,))], TOP_OPEN)


def _kitchen_scene1():
    s = _scene("kitchen_scene1", [CAB], [black_bowl(1), PLATE, KETCHUP], CABINET_AREA)
    base = [P("black_bowl_1", 0.02, -0.22), P("plate_1", -0.22, -0.14)]
    _task(7, "open the bottom drawer of the cabinet", s, base, [Atom("open", (BOT,))], CLOSED)
    _task(8, "open the top drawer of the cabinet", s, base, [Atom("open", (TOP,))], CLOSED)
    _task(9, "open the top drawer of the cabinet and put the bowl in it", s, base,
          [Atom("open", (TOP,)), in_("black_bowl_1", TOP)], CLOSED)
    _task(10, "put the black bowl on the plate", s, base, [on("black_bowl_1", "plate_1")], CLOSED)
    _task(11, "put the black bowl on top of the cabinet", s, base, [on("black_bowl_1", CAB_TOP)], CLOSED)


def _kitchen_scene2():
    s = _scene("kitchen_scene2", [CAB], [black_bowl(1), black_bowl(2), black_bowl(3), PLATE], CABINET_AREA)
    # black_bowl_1 at the back, black_bowl_2 in the middle, black_bowl_3 at the front
    base = [P("black_bowl_1", -0.26, -0.08), P("black_bowl_2", -0.08, -0.30), P("black_bowl_3", 0.12, -0.08),
            P("plate_1", 0.15, 0.16)]
    _task(12, "open the top drawer of the cabinet", s, base, [Atom("open", (TOP,))], CLOSED)
    _task(13, "put the black bowl at the back on the plate", s, base, [on("black_bowl_1", "plate_1")], CLOSED)
    _task(14, "put the black bowl at the front on the plate", s, base, [on("black_bowl_3", "plate_1")], CLOSED)
    _task(15, "put the middle black bowl on the plate", s, base, [on("black_bowl_2", "plate_1")], CLOSED)
    _task(16, "put the middle black bowl on top of the cabinet", s, base, [on("black_bowl_2", CAB_TOP)], CLOSED)
    _task(17, "stack the black bowl at the front on the black bowl in the middle", s, base,
          [on("black_bowl_3", "black_bowl_2")], CLOSED)
    _task(18, "stack the middle black bowl on the back black bowl", s, base, [on("black_bowl_2", "black_bowl_1")],
          CLOSED)


STOVE = Item("stove", "stove_1", "stove", (("rgba", DARK_GREY),), pos=(-0.05, 0.22))
COOK = "stove_1_cook_region"
KNOB = "stove_1_knob"


def _kitchen_scene3():
    s = _scene("kitchen_scene3", [STOVE], [PAN, MOKA(1), BUTTER(1)], (-0.30, 0.15, -0.35, 0.0))
    base = [P("frying_pan_1", -0.14, -0.16), P("moka_pot_1", 0.10, -0.12)]
    _task(19, "put the frying pan on the stove", s, base, [on("frying_pan_1", COOK)], KNOB_OFF)
    _task(20, "put the moka pot on the stove", s, base, [on("moka_pot_1", COOK)], KNOB_OFF)
    _task(21, "turn on the stove", s, base, [Atom("turnon", (KNOB,))], KNOB_OFF)
    _task(22, "turn on the stove and put the frying pan on it", s, base,
          [Atom("turnon", (KNOB,)), on("frying_pan_1", COOK)], KNOB_OFF)


def _kitchen_scene4():
    rack = Item("wine_rack", "wine_rack_1", "wine rack", (("rgba", WOOD),), pos=(0.14, 0.08))
    s = _scene("kitchen_scene4", [CAB, rack], [black_bowl(1), WINE, PLATE], CABINET_AREA)
    base = [P("black_bowl_1", -0.20, -0.12), P("wine_bottle_1", 0.06, -0.20)]
    _task(23, "close the bottom drawer of the cabinet", s, base, [Atom("close", (BOT,))], BOT_OPEN)
    _task(24, "close the bottom drawer of the cabinet and open the top drawer", s, base,
          [Atom("close", (BOT,)), Atom("open", (TOP,))], BOT_OPEN)
    _task(25, "put the black bowl in the bottom drawer of the cabinet", s, base, [in_("black_bowl_1", BOT)], BOT_OPEN)
    _task(26, "put the black bowl on top of the cabinet", s, base, [on("black_bowl_1", CAB_TOP)], CLOSED)
    _task(27, "put the wine bottle in the bottom drawer of the cabinet", s, base, [in_("wine_bottle_1", BOT)],
          BOT_OPEN)
    _task(28, "put the wine bottle on the wine rack", s, base, [on("wine_bottle_1", "wine_rack_1_slot")], CLOSED)


def _kitchen_scene5():
    s = _scene("kitchen_scene5", [CAB], [black_bowl(1), PLATE, KETCHUP, BUTTER(1)], CABINET_AREA)
    base = [P("black_bowl_1", -0.24, -0.10), P("plate_1", 0.02, -0.24), P("ketchup_1", 0.14, 0.10)]
    _task(29, "close the top drawer of the cabinet", s, base, [Atom("close", (TOP,))], TOP_OPEN)
    _task(30, "put the black bowl in the top drawer of the cabinet", s, base, [in_("black_bowl_1", TOP)], TOP_OPEN)
    _task(31, "put the black bowl on the plate", s, base, [on("black_bowl_1", "plate_1")], CLOSED)
    _task(32, "put the black bowl on top of the cabinet", s, base, [on("black_bowl_1", CAB_TOP)], CLOSED)
    _task(33, "put the ketchup in the top drawer of the cabinet", s, base, [in_("ketchup_1", TOP)], TOP_OPEN)


MICRO = Item("l90_microwave", "microwave_1", "microwave", (("rgba", SILVER),), pos=(-0.08, 0.30), yaw=PI2)
MICRO_AREA = (-0.16, 0.15, -0.34, 0.05)  # clear of the microwave and its open door


def _kitchen_scene6():
    wm = _obj("l90_mug_front", "white_mug_1", "white mug", rgba=WHITE)
    s = _scene("kitchen_scene6", [MICRO], [wm, YW_MUG, RED_MUG], MICRO_AREA)
    base = [P("white_mug_1", 0.0, -0.08), P("yellow_white_mug_1", -0.12, -0.30)]
    _task(34, "close the microwave", s, base, [Atom("close", ("microwave_1_door",))], DOOR_OPEN)
    _task(35, "put the yellow and white mug to the front of the white mug", s, base,
          [Atom("front_of", ("yellow_white_mug_1", "white_mug_1"))], DOOR_CLOSED,
          program=[("pick_place", "white_mug_1_front", "yellow_white_mug_1")])


def _kitchen_scene7():
    plate = _obj("l90_plate_sides", "plate_1", "plate", rgba=PLATE_BLUE)
    s = _scene("kitchen_scene7", [MICRO], [WHITE_BOWL, plate, KETCHUP], MICRO_AREA)
    base = [P("white_bowl_1", -0.13, -0.34), P("plate_1", 0.10, -0.10)]
    _task(36, "open the microwave", s, base, [Atom("open", ("microwave_1_door",))], DOOR_CLOSED)
    _task(37, "put the white bowl on the plate", s, base, [on("white_bowl_1", "plate_1")], DOOR_CLOSED)
    _task(38, "put the white bowl to the right of the plate", s, base, [Atom("right_of", ("white_bowl_1", "plate_1"))],
          DOOR_CLOSED, program=[("pick_place", "plate_1_right_side", "white_bowl_1")])


def _kitchen_scene8():
    s = _scene("kitchen_scene8", [STOVE], [MOKA(1), MOKA(2), RED_MUG], (-0.30, 0.15, -0.35, 0.0))
    # moka_pot_1 on the left (y -0.28), moka_pot_2 on the right (y -0.06)
    base = [P("moka_pot_1", -0.04, -0.28), P("moka_pot_2", -0.04, -0.06)]
    _task(39, "put the right moka pot on the stove", s, base, [on("moka_pot_2", COOK)], KNOB_OFF)
    _task(40, "turn off the stove", s, base, [Atom("turnoff", (KNOB,))], KNOB_ON)


def _kitchen_scene9():
    stove = Item("stove", "stove_1", "stove", (("rgba", DARK_GREY),), pos=(-0.15, 0.27))
    shelf = Item("l90_cabinet_shelf", "cabinet_shelf_1", "cabinet shelf", (("top_display", "top of the cabinet"),),
                 pos=(-0.16, -0.26))
    s = _scene("kitchen_scene9", [stove, shelf], [PAN, WHITE_BOWL], (-0.02, 0.20, -0.12, 0.30))
    base = [P("frying_pan_1", 0.13, 0.0, yaw=PI2), P("white_bowl_1", 0.09, -0.25)]
    sh = "cabinet_shelf_1"
    _task(41, "put the frying pan on the cabinet shelf", s, base, [on("frying_pan_1", f"{sh}_shelf_region")], KNOB_OFF)
    _task(42, "put the frying pan on top of the cabinet", s, base, [on("frying_pan_1", f"{sh}_top_region")], KNOB_OFF)
    _task(43, "put the frying pan under the cabinet shelf", s, base, [in_("frying_pan_1", f"{sh}_under_region")],
          KNOB_OFF)
    _task(44, "put the white bowl on top of the cabinet", s, base, [on("white_bowl_1", f"{sh}_top_region")], KNOB_OFF)
    _task(45, "turn on the stove", s, base, [Atom("turnon", (KNOB,))], KNOB_OFF)
    _task(46, "turn on the stove and put the frying pan on it", s, base,
          [Atom("turnon", (KNOB,)), on("frying_pan_1", COOK)], KNOB_OFF)


BASKET_IN = "basket_1_contain"
TRAY_IN = "tray_1_contain"


def _pick_up(line: int, scene: str, base, obj: str, region: str) -> None:
    _task(line, _LINES[line - 1], scene, base, [in_(obj, region)])


def _living_room_scene1():
    s = _scene("living_room_scene1", [], [BASKET, SOUP, CREAM_CHEESE, KETCHUP, TOMATO, MILK, BUTTER(1)])
    base = [P("basket_1", -0.16, 0.22), P("alphabet_soup_1", 0.12, 0.10), P("cream_cheese_1", 0.12, -0.14),
            P("ketchup_1", -0.10, -0.06), P("tomato_sauce_1", -0.10, -0.30)]
    for line, o in [(47, "alphabet_soup_1"), (48, "cream_cheese_1"), (49, "ketchup_1"), (50, "tomato_sauce_1")]:
        _pick_up(line, s, base, o, BASKET_IN)


def _living_room_scene2():
    s = _scene("living_room_scene2", [], [BASKET, SOUP, BUTTER(1), MILK, ORANGE_JUICE, TOMATO, KETCHUP])
    base = [P("basket_1", -0.18, 0.22), P("alphabet_soup_1", 0.12, 0.10), P("butter_1", 0.12, -0.14),
            P("milk_1", -0.08, -0.06), P("orange_juice_1", -0.08, -0.30), P("tomato_sauce_1", -0.32, -0.16)]
    for line, o in [(51, "alphabet_soup_1"), (52, "butter_1"), (53, "milk_1"), (54, "orange_juice_1"),
                    (55, "tomato_sauce_1")]:
        _pick_up(line, s, base, o, BASKET_IN)


def _living_room_scene3():
    s = _scene("living_room_scene3", [], [TRAY, SOUP, BUTTER(1), CREAM_CHEESE, KETCHUP, TOMATO, MILK])
    base = [P("tray_1", -0.22, 0.22), P("alphabet_soup_1", 0.14, 0.10), P("butter_1", 0.12, -0.14),
            P("cream_cheese_1", -0.05, -0.10), P("ketchup_1", -0.08, -0.31), P("tomato_sauce_1", -0.32, -0.16)]
    for line, o in [(56, "alphabet_soup_1"), (57, "butter_1"), (58, "cream_cheese_1"), (59, "ketchup_1"),
                    (60, "tomato_sauce_1")]:
        _pick_up(line, s, base, o, TRAY_IN)


def _living_room_scene4():
    s = _scene("living_room_scene4", [], [TRAY, black_bowl(1), black_bowl(2), PUDDING, SALAD_DRESSING, KETCHUP])
    # black_bowl_1 on the left (y -0.26), black_bowl_2 on the right (y -0.02)
    base = [P("tray_1", -0.22, 0.22), P("black_bowl_1", 0.06, -0.26), P("black_bowl_2", 0.08, -0.02),
            P("chocolate_pudding_1", -0.18, -0.10), P("salad_dressing_1", -0.22, -0.32)]
    _pick_up(61, s, base, "black_bowl_1", TRAY_IN)
    _pick_up(62, s, base, "chocolate_pudding_1", TRAY_IN)
    _pick_up(63, s, base, "salad_dressing_1", TRAY_IN)
    # the bottom bowl goes into the tray first, then the other is stacked on it (same final state)
    _task(64, "stack the left bowl on the right bowl and place them in the tray", s, base,
          [on("black_bowl_1", "black_bowl_2"), in_("black_bowl_2", TRAY_IN)],
          program=[("pick_place", TRAY_IN, "black_bowl_2"), ("pick_place", "black_bowl_2", "black_bowl_1")])
    _task(65, "stack the right bowl on the left bowl and place them in the tray", s, base,
          [on("black_bowl_2", "black_bowl_1"), in_("black_bowl_1", TRAY_IN)],
          program=[("pick_place", TRAY_IN, "black_bowl_1"), ("pick_place", "black_bowl_1", "black_bowl_2")])


def _living_room_scene5():
    plate2 = _obj("plate", "plate_2", "plate", rgba=PLATE_BLUE, radius=0.08)
    s = _scene("living_room_scene5", [], [PLATE, plate2, RED_MUG, WHITE_MUG, YW_MUG, PUDDING])
    # plate_1 on the left (y -0.20), plate_2 on the right (y 0.10)
    base = [P("plate_1", 0.06, -0.20), P("plate_2", 0.06, 0.10), P("red_mug_1", -0.18, -0.30),
            P("white_mug_1", -0.18, -0.06), P("yellow_white_mug_1", -0.18, 0.18)]
    _task(66, "put the red mug on the left plate", s, base, [on("red_mug_1", "plate_1")])
    _task(67, "put the red mug on the right plate", s, base, [on("red_mug_1", "plate_2")])
    _task(68, "put the white mug on the left plate", s, base, [on("white_mug_1", "plate_1")])
    _task(69, "put the yellow and white mug on the right plate", s, base, [on("yellow_white_mug_1", "plate_2")])


def _living_room_scene6():
    plate = _obj("l90_plate_sides", "plate_1", "plate", rgba=PLATE_BLUE)
    s = _scene("living_room_scene6", [], [plate, PUDDING, RED_MUG, WHITE_MUG, KETCHUP])
    mugs = [P("plate_1", 0.02, -0.04), P("red_mug_1", -0.22, 0.14), P("white_mug_1", -0.22, -0.18)]
    right_start = mugs + [P("chocolate_pudding_1", 0.02, 0.19)]  # starts right of the plate
    left_start = mugs + [P("chocolate_pudding_1", 0.02, -0.27)]  # starts left of the plate
    _task(70, "put the chocolate pudding to the left of the plate", s, right_start,
          [Atom("left_of", ("chocolate_pudding_1", "plate_1"))],
          program=[("pick_place", "plate_1_left_side", "chocolate_pudding_1")])
    _task(71, "put the chocolate pudding to the right of the plate", s, left_start,
          [Atom("right_of", ("chocolate_pudding_1", "plate_1"))],
          program=[("pick_place", "plate_1_right_side", "chocolate_pudding_1")])
    _task(72, "put the red mug on the plate", s, right_start, [on("red_mug_1", "plate_1")])
    _task(73, "put the white mug on the plate", s, right_start, [on("white_mug_1", "plate_1")])


CADDY = Item("l90_caddy", "caddy_1", "caddy", (("rgba", WOOD),), pos=(-0.10, 0.06))
STUDY_AREA = (-0.30, 0.15, -0.34, -0.10)


def _comp(side: str) -> str:
    return f"caddy_1_{side}_compartment"


def _right_of_caddy(line: int, scene: str, base, mug: str) -> None:
    _task(line, _LINES[line - 1], scene, base, [Atom("right_of", (mug, "caddy_1"))],
          program=[("pick_place", "caddy_1_right_side", mug)])


def _study_scene1():
    s = _scene("study_scene1", [CADDY], [BOOK, YW_MUG, RED_MUG], STUDY_AREA)
    base = [P("book_1", 0.08, -0.24), P("yellow_white_mug_1", -0.20, -0.24)]
    for line, side in [(74, "front"), (75, "left"), (76, "right")]:
        _task(line, _LINES[line - 1], s, base, [in_("book_1", _comp(side))])
    _right_of_caddy(77, s, base, "yellow_white_mug_1")


def _study_scene2():
    s = _scene("study_scene2", [CADDY], [BOOK, WHITE_MUG, PUDDING], STUDY_AREA)
    base = [P("book_1", -0.02, -0.24)]
    for line, side in [(78, "back"), (79, "front"), (80, "left"), (81, "right")]:
        _task(line, _LINES[line - 1], s, base, [in_("book_1", _comp(side))])


def _study_scene3():
    s = _scene("study_scene3", [CADDY], [BOOK, RED_MUG, WHITE_MUG, BUTTER(1)], STUDY_AREA)
    base = [P("book_1", 0.10, -0.24), P("red_mug_1", -0.12, -0.24), P("white_mug_1", -0.32, -0.20)]
    for line, side in [(82, "front"), (83, "left"), (84, "right")]:
        _task(line, _LINES[line - 1], s, base, [in_("book_1", _comp(side))])
    _right_of_caddy(85, s, base, "red_mug_1")
    _right_of_caddy(86, s, base, "white_mug_1")


def _study_scene4():
    shelf = Item("l90_cabinet_shelf", "cabinet_shelf_1", "cabinet shelf", (("top_display", "top of the shelf"),),
                 pos=(-0.22, 0.21))
    books = [_obj("l90_book", f"book_{i}", "book", rgba=c) for i, c in ((1, BLUE), (2, RED), (3, GREEN))]
    s = _scene("study_scene4", [shelf], books + [WHITE_MUG], (-0.30, 0.15, -0.34, -0.05))
    # book_1 on the left (y -0.26), book_2 in the middle (y -0.06), book_3 on the right (y 0.14);
    # lying with their long side along x
    base = [P("book_1", 0.04, -0.26, yaw=PI2), P("book_2", 0.04, -0.06, yaw=PI2), P("book_3", 0.04, 0.14, yaw=PI2)]
    sh = "cabinet_shelf_1"
    _task(87, "pick up the book in the middle and place it on the cabinet shelf", s, base,
          [on("book_2", f"{sh}_shelf_region")])
    _task(88, "pick up the book on the left and place it on top of the shelf", s, base,
          [on("book_1", f"{sh}_top_region")])
    _task(89, "pick up the book on the right and place it on the cabinet shelf", s, base,
          [on("book_3", f"{sh}_shelf_region")])
    _task(90, "pick up the book on the right and place it under the cabinet shelf", s, base,
          [in_("book_3", f"{sh}_under_region")])


for _build in (_kitchen_scene10, _kitchen_scene1, _kitchen_scene2, _kitchen_scene3, _kitchen_scene4, _kitchen_scene5,
               _kitchen_scene6, _kitchen_scene7, _kitchen_scene8, _kitchen_scene9, _living_room_scene1,
               _living_room_scene2, _living_room_scene3, _living_room_scene4, _living_room_scene5,
               _living_room_scene6, _study_scene1, _study_scene2, _study_scene3, _study_scene4):
    _build()

if sorted(SCENE_OF_LINE) != list(range(1, len(_LINES) + 1)):
    missing = sorted(set(range(1, len(_LINES) + 1)) - set(SCENE_OF_LINE))
    raise RuntimeError(f"libero90: no task for instruction lines {missing}")

SUITE = register_suite("libero90", _TASKS)


# --------------------------------------------------------------------------------------
# Layout checks (used by the tests)
# --------------------------------------------------------------------------------------


def _half_extents(a: Asset, yaw_lo: float, yaw_hi: float) -> tuple[float, float]:
    """World-axis half extents of an asset's colliding boxes over a yaw range (conservative)."""
    ex = ey = 0.0
    names = set(a.base_geoms) | set(a.grip_geoms)
    for m in re.finditer(r'<geom name="([^"]+)" type="box" pos="([^"]+)" size="([^"]+)"', a.body_xml):
        if m.group(1) not in names:
            continue
        px, py, _ = map(float, m.group(2).split())
        sx, sy, _ = map(float, m.group(3).split())
        for yaw in (yaw_lo, yaw_hi, 0.5 * (yaw_lo + yaw_hi)):
            c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
            ex = max(ex, abs(px) + c * sx + s * sy)
            ey = max(ey, abs(py) + s * sx + c * sy)
    return ex, ey


def layout_problems(task: TaskSpec, splits: Sequence[str] = ("standard", "perturb")) -> list[str]:
    """Pairs of objects whose init regions may overlap (axis-aligned extents plus the regions'
    half sizes), per split. Empty when every pair is separated along x or y in the worst case."""

    spec = get_scene(task.scene)
    assets = {it.name: it.build() for it in spec.objects}
    out = []
    for split in splits:
        regs = [r for r in task.regions(split) if r.on == "table"]
        ext = {r.obj: _half_extents(assets[r.obj], r.yaw - r.hyaw, r.yaw + r.hyaw) for r in regs}
        for i, a in enumerate(regs):
            for b in regs[i + 1:]:
                gx = abs(a.x - b.x) - a.hx - b.hx - ext[a.obj][0] - ext[b.obj][0]
                gy = abs(a.y - b.y) - a.hy - b.hy - ext[a.obj][1] - ext[b.obj][1]
                if max(gx, gy) < 0.005:
                    out.append(f"{task.name} [{split}]: {a.obj} and {b.obj} may overlap (gaps x {gx:.3f}, y {gy:.3f})")
    return out


# --------------------------------------------------------------------------------------
# Scene images: `python -m ecot_jax.sim.libero90 --images experiments/suite_images`
# --------------------------------------------------------------------------------------


def render_scene_image(scene: str, size: int = 256, task: int = 0, seed: int = 0, split: str = "standard"):
    """uint8[size, size, 3]: the agentview frame of `scene` at the initial state of its task
    `task` (host forward kinematics with C MuJoCo, then the project's JAX renderer)."""

    from ecot_jax.sim.env import Env

    env = Env("libero90", scene, SimConfig(), distractors=uses_pool(split))
    m = env.mj_model
    d = mujoco.MjData(m)
    env.set_init(d, task, seed, split)
    mujoco.mj_forward(m, d)
    r = Renderer(m, size, size, camera="agentview")
    out = r.render(np.asarray(d.geom_xpos, np.float32)[None], np.asarray(d.geom_xmat, np.float32).reshape(1, -1, 3, 3))
    return np.asarray(out["rgb"][0])


def write_scene_images(out_dir: str, size: int = 256, scenes: Sequence[str] = ()) -> list[str]:
    """One PNG per scene (`{out_dir}/{scene}.png`, written atomically); returns the paths."""

    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for scene in scenes or SUITE.scenes:
        img = render_scene_image(scene, size)
        path = os.path.join(out_dir, f"{scene}.png")
        with atomic_file(path) as tmp:
            imageio.imwrite(tmp, img)
        paths.append(path)
    return paths


def main(argv=None) -> int:
    p = make_parser("python -m ecot_jax.sim.libero90", "List the libero90 suite or render one image per scene.")
    p.add_argument("--images", default=None, metavar="DIR", help="write {DIR}/{scene}.png for every scene")
    p.add_argument("--size", type=int, default=256, help="image side in pixels (16..512)")
    p.add_argument("--scenes", nargs="+", default=None, metavar="SCENE", help="only these scenes")
    args = p.parse_args(argv)
    if not 16 <= args.size <= 512:
        raise UserError(f"--size {args.size} is out of range; use 16..512")
    for s in args.scenes or ():
        if s not in SUITE.scenes:
            raise UserError(f"--scenes {s!r} is not a libero90 scene; valid: {', '.join(SUITE.scenes)}")
    if args.images:
        for path in write_scene_images(args.images, args.size, args.scenes or ()):
            print(path)
        return 0
    for line, t in enumerate(SUITE.tasks, 1):
        print(f"{line:3d} {t.scene:20s} {t.instruction}")
    return 0


if __name__ == "__main__":
    sys.exit(main_wrapper(main)())
