"""Task specs as data, the suite registry, and the `core` suite.

A task is a frozen `TaskSpec`: scene, instruction, the objects it puts on the table, their
init regions, a goal (AND of predicate atoms), an expert program (primitives derived from the
goal), and the plan (subtask phrases = the expert's phases).

The initial-state splits (LIBERO_AND_MJX.md, "Initial-state regions and the paper's challenge
splits"):
- `standard`: each object uniform in its task's xy box (LIBERO's +/-2.5 cm for libero90's
  objects, `OBJECT_HALF`; core keeps its narrower +/-1 cm), each fixture in a box of its scene's
  `fixture_half` (LIBERO's +/-1 cm for libero90; core's fixtures do not move), fixture joints
  in the task's ranges. Demonstrations come from this split only.
- `perturb`: the boxes of the task-relevant objects and fixtures (`TaskSpec.relevant`: those
  the goal or the expert's program names) widened `PERTURB_SCALE` (1.2x) in width and height,
  and one of them, drawn uniformly, placed in the widened band outside its standard box.
- `perturb_distractors`: perturb, plus 1-2 objects of the suite's object set that the scene
  does not hold (`Suite.distractor_pool`: no large ones), placed in the scene's
  `distractor_area` clear of every object and fixture.

    t = make_task("put the black bowl on the plate", scene="kitchen_table",
                  place=[Place("black_bowl_1", -0.05, -0.15), Place("plate_1", -0.05, 0.15)],
                  goal=[Atom("on", ("black_bowl_1", "plate_1"))])
    suite = get_suite("core"); suite.tasks; suite.scenes; suite.tasks_in_scene("kitchen_table")
    register_suite("my_suite", tasks)          # libero90 registers itself this way

Atoms: on(a, b) (b an object or a region part), in(a, region|drawer), open(drawer|door),
close(drawer|door), turnon(knob), turnoff(knob), up(a), left_of/right_of/front_of/behind_of(a, b).
Primitives: pick_place(obj, target), open(drawer), close(drawer), turn_on(knob), turn_off(knob).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import math
import zlib
from dataclasses import dataclass
from typing import Iterable, Optional, Sequence

import numpy as np

from ecot_jax.config import SPLITS, ConfigError, renamed_split_hint
from ecot_jax.sim.assets import (BLACK, BLUE, BROWN, DARK_GREY, GREEN, ORANGE, RED, SILVER, WHITE, WOOD, YELLOW,
                                 Item)
from ecot_jax.sim.scenes import SceneSpec, display_names, get_scene, register_scene

OBJECT_HALF = 0.025  # m: LIBERO's object init boxes are +/-2.5 cm (region_half_len=0.025)
FIXTURE_HALF = 0.01  # m: LIBERO's fixture init boxes are +/-1 cm (a scene's `fixture_half`)
PERTURB_SCALE = 1.2  # the paper's perturb split: task-relevant boxes 1.2x in width and height
DISTRACTORS = (1, 2)  # objects a perturb_distractors episode adds (drawn uniformly)
DISTRACTOR_POOL = 3  # candidates compiled (parked) into every scene of a suite, see Suite.distractor_pool
LARGE_FOOTPRINT = 0.085  # m: objects wider than this (trays, baskets, pans) are never distractors
SPLIT_SALT = {"standard": 0, "perturb": 1, "perturb_distractors": 3}
PREDICATES = ("on", "in", "open", "close", "turnon", "turnoff", "up", "left_of", "right_of", "front_of",
              "behind_of")
PRIMITIVES = ("pick_place", "open", "close", "turn_on", "turn_off")


@dataclass(frozen=True)
class Atom:
    """One goal predicate, e.g. Atom("on", ("black_bowl_1", "plate_1"))."""

    pred: str
    args: tuple[str, ...]

    def __post_init__(self):
        if self.pred not in PREDICATES:
            raise ValueError(f"unknown predicate {self.pred!r}; valid: {', '.join(PREDICATES)}")


@dataclass(frozen=True)
class Place:
    """Init region of one object: an axis-aligned xy box (centre, half sizes) and a yaw range
    on a support (`table` or a region/object entity; z comes from the support)."""

    obj: str
    x: float
    y: float
    hx: float = 0.01
    hy: float = 0.01
    yaw: float = 0.0
    hyaw: float = 0.0
    on: str = "table"

    def scaled(self, k: float) -> "Place":
        """The box `k` times as wide and as deep (same centre and yaw range)."""
        return Place(self.obj, self.x, self.y, self.hx * k, self.hy * k, self.yaw, self.hyaw, self.on)


@dataclass(frozen=True)
class Primitive:
    """One expert primitive: pick_place(obj, target) or open/close/turn_on/turn_off(target)."""

    kind: str
    target: str
    obj: str = ""


@dataclass(frozen=True)
class TaskSpec:
    name: str  # unique id, e.g. "kitchen_table/put_the_black_bowl_on_the_plate"
    scene: str
    instruction: str
    objects: tuple[str, ...]  # objects on the table in the standard/perturb splits
    init: tuple[Place, ...]  # standard-split regions
    joints: tuple[tuple[str, float, float], ...]  # fixture joint init ranges (standard)
    goal: tuple[Atom, ...]
    program: tuple[Primitive, ...]
    plan: tuple[str, ...]  # subtask phrases, one per expert phase

    @property
    def stable_id(self) -> int:
        """Hash-free stable id (crc32 of the name) used to seed init states."""
        return zlib.crc32(self.name.encode())

    @functools.cached_property
    def _named(self) -> frozenset[str]:
        return frozenset({x for a in self.goal for x in a.args} | {x for p in self.program for x in (p.obj, p.target) if x})

    def is_relevant(self, entity: str) -> bool:
        """Whether the goal or the expert's program names `entity` or one of its parts (the
        paper's "task-relevant objects"; a part is named `{entity}_...`)."""
        return any(n == entity or n.startswith(entity + "_") for n in self._named)

    def regions(self, split: str) -> tuple[Place, ...]:
        """Each placed object's init box in `split`: the task's own (standard), or 1.2x wider
        and deeper for the task-relevant ones (perturb, perturb_distractors)."""
        check_split(split)
        if split == "standard":
            return self.init
        return tuple(p.scaled(PERTURB_SCALE) if self.is_relevant(p.obj) else p for p in self.init)

    def joint_ranges(self, split: str) -> tuple[tuple[str, float, float], ...]:
        """Fixture joints' init ranges: the task's in every split (the paper perturbs positions)."""
        check_split(split)
        return self.joints


def uses_pool(split: str) -> bool:
    """Whether `split` places objects of the suite's distractor pool (its env needs them compiled in)."""
    return split == "perturb_distractors"


def check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid splits: {', '.join(SPLITS)}{renamed_split_hint(split)}")


# --------------------------------------------------------------------------------------
# Names and plans
# --------------------------------------------------------------------------------------


def entity_displays(scene: SceneSpec) -> dict[str, str]:
    """Entity name -> words, for objects (numbered if shared), fixtures and their parts."""
    objs = [it.build() for it in scene.objects]
    fixt = [it.build() for it in scene.fixtures]
    out = dict(zip([a.name for a in objs], display_names(objs)))
    for a in fixt + objs:
        out.setdefault(a.name, a.display)
        for p in a.parts:
            out[p.name] = p.display
    out["table"] = "table"
    return out


def _part_kinds(scene: SceneSpec) -> dict[str, str]:
    kinds = {}
    for it in scene.fixtures + scene.objects:
        for p in it.build().parts:
            kinds[p.name] = p.kind
    return kinds


def program_from_goal(goal: Sequence[Atom]) -> tuple[Primitive, ...]:
    out = []
    for a in goal:
        if a.pred in ("on", "in"):
            out.append(Primitive("pick_place", a.args[1], a.args[0]))
        elif a.pred == "open":
            out.append(Primitive("open", a.args[0]))
        elif a.pred == "close":
            out.append(Primitive("close", a.args[0]))
        elif a.pred == "turnon":
            out.append(Primitive("turn_on", a.args[0]))
        elif a.pred == "turnoff":
            out.append(Primitive("turn_off", a.args[0]))
        else:
            raise ValueError(f"no expert primitive for atom {a}; give `program=` explicitly")
    return tuple(out)


def primitive_phrases(p: Primitive, names: dict[str, str]) -> tuple[str, ...]:
    """The words of each expert phase of one primitive (4 phases each)."""
    t = names.get(p.target, p.target)
    if p.kind == "pick_place":
        o = names.get(p.obj, p.obj)
        return (f"move to the {o}", f"grasp the {o}", f"move the {o} to the {t}", f"release the {o}")
    if p.kind in ("open", "close"):
        verb = "pull the {} open" if p.kind == "open" else "push the {} closed"
        return (f"move to the handle of the {t}", f"grasp the handle of the {t}", verb.format(t), "release the handle")
    if p.kind in ("turn_on", "turn_off"):
        on = "on" if p.kind == "turn_on" else "off"
        return (f"move to the knob of the {t}", f"grasp the knob of the {t}", f"turn {on} the {t}", "release the knob")
    raise ValueError(f"unknown primitive {p.kind!r}; valid: {', '.join(PRIMITIVES)}")


def make_task(instruction: str, scene: str, place: Iterable[Place], goal: Iterable[Atom],
              joints: Iterable[tuple[str, float, float]] = (), program: Optional[Iterable[Primitive]] = None,
              name: Optional[str] = None, objects: Optional[Iterable[str]] = None) -> TaskSpec:
    """Build a checked TaskSpec; the program defaults to one derived from the goal and the plan
    to that program's phrases."""
    spec = get_scene(scene)
    place = tuple(place)
    goal = tuple(goal)
    names = entity_displays(spec)
    obj_names = {it.name for it in spec.objects}
    for p in place:
        if p.obj not in obj_names:
            raise ValueError(f"task {instruction!r}: placed object {p.obj!r} is not in scene {scene}")
    for a in goal:
        for x in a.args:
            if x not in names:
                raise ValueError(f"task {instruction!r}: goal atom {a} names {x!r}, not in scene {scene}")
    prog = tuple(program) if program is not None else program_from_goal(goal)
    plan = tuple(s for p in prog for s in primitive_phrases(p, names))
    objs = tuple(objects) if objects is not None else tuple(p.obj for p in place)
    nm = name or f"{scene}/{instruction.replace(' ', '_')}"
    return TaskSpec(nm, scene, instruction, objs, place, tuple(joints), goal, prog, plan)


# --------------------------------------------------------------------------------------
# Suites
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Suite:
    name: str
    tasks: tuple[TaskSpec, ...]

    @property
    def scenes(self) -> tuple[str, ...]:
        seen: list[str] = []
        for t in self.tasks:
            if t.scene not in seen:
                seen.append(t.scene)
        return tuple(seen)

    def check_task_names(self, names: Iterable[str]) -> None:
        """Raise `ConfigError` naming every name that is not a task of this suite, and its tasks."""
        known = [t.name for t in self.tasks]
        bad = [n for n in names if n not in known]
        if bad:
            raise ConfigError(f"unknown task(s) {bad} in the suite {self.name}; its tasks: {', '.join(known)}")

    def distractor_pool(self, scene: str) -> tuple[Item, ...]:
        """The `DISTRACTOR_POOL` objects compiled into `scene` for the perturb_distractors split:
        drawn (seeded by the scene's name) from the suite's object set, less the kinds the scene
        already holds (by display name) and the large ones (footprint over LARGE_FOOTPRINT).
        Their bodies are renamed `distractor_{name}`; they stay parked outside the camera's view
        in the other splits. Cost: each adds its table and finger contact pairs to every step."""
        spec = get_scene(scene)
        present = {it.display for it in spec.objects + spec.fixtures}
        kinds: dict[str, Item] = {}
        for s in self.scenes:
            for it in get_scene(s).objects:
                kinds.setdefault(it.display, it)
        eligible = [it for d, it in sorted(kinds.items())
                    if d not in present and it.build().footprint <= LARGE_FOOTPRINT]
        rng = np.random.default_rng(zlib.crc32(f"{self.name}/{scene}".encode()))
        pick = [eligible[i] for i in sorted(rng.permutation(len(eligible))[:DISTRACTOR_POOL])]
        return tuple(dataclasses.replace(it, name=f"distractor_{it.name}") for it in pick)

    def tasks_in_scene(self, scene: str) -> tuple[TaskSpec, ...]:
        out = tuple(t for t in self.tasks if t.scene == scene)
        if not out:
            raise KeyError(f"suite {self.name!r} has no tasks in scene {scene!r}; scenes: {', '.join(self.scenes)}")
        return out


_SUITES: dict[str, Suite] = {}
_LAZY_SUITES = {"libero90": "ecot_jax.sim.libero90"}


def register_suite(name: str, tasks: Iterable[TaskSpec]) -> Suite:
    """Register a suite (task names must be unique within it)."""
    tasks = tuple(tasks)
    names = [t.name for t in tasks]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"suite {name!r}: duplicate task names {dup}")
    s = Suite(name, tasks)
    _SUITES[name] = s
    return s


class UnknownSuiteError(ConfigError, KeyError):
    """An unknown suite name: a user error at the command line (and a KeyError for callers)."""

    __str__ = ConfigError.__str__  # the message as is, without KeyError's quotes


def get_suite(name: str) -> Suite:
    if name not in _SUITES and name in _LAZY_SUITES:
        importlib.import_module(_LAZY_SUITES[name])
    if name not in _SUITES:
        valid = sorted(set(_SUITES) | set(_LAZY_SUITES))
        raise UnknownSuiteError(f"unknown suite {name!r}; valid suites: {', '.join(valid)}")
    return _SUITES[name]


def suite_names() -> tuple[str, ...]:
    return tuple(sorted(set(_SUITES) | set(_LAZY_SUITES)))


# --------------------------------------------------------------------------------------
# The core suite: 4 scenes, 16 tasks
# --------------------------------------------------------------------------------------

PLATE_BLUE = (0.70, 0.80, 0.95, 1.0)

register_scene(SceneSpec(
    name="kitchen_table",
    fixtures=(),
    objects=(
        Item("bowl", "black_bowl_1", "black bowl", (("rgba", BLACK),)),
        Item("bowl", "white_bowl_1", "white bowl", (("rgba", WHITE),)),
        Item("plate", "plate_1", "plate", (("rgba", PLATE_BLUE),)),
        Item("basket", "basket_1", "basket", (("rgba", BROWN),)),
        Item("bottle", "ketchup_1", "ketchup", (("rgba", RED), ("cap_rgba", WHITE))),
        Item("can", "alphabet_soup_1", "alphabet soup", (("rgba", ORANGE), ("label_rgba", WHITE))),
        Item("grocery_box", "cream_cheese_1", "cream cheese",
             (("size", (0.025, 0.04, 0.022)), ("rgba", SILVER), ("label_rgba", BLUE))),
    ),
))

register_scene(SceneSpec(
    name="kitchen_cabinet",
    fixtures=(Item("cabinet", "cabinet_1", "cabinet", (("rgba", WOOD),), pos=(-0.05, 0.32), yaw=math.pi / 2),),
    objects=(
        Item("bowl", "black_bowl_1", "black bowl", (("rgba", BLACK),)),
        Item("grocery_box", "butter_1", "butter", (("size", (0.02, 0.035, 0.018)), ("rgba", YELLOW))),
        Item("can", "tomato_sauce_1", "tomato sauce", (("rgba", RED), ("label_rgba", GREEN))),
    ),
    distractor_area=(-0.30, 0.15, -0.35, 0.05),
))

register_scene(SceneSpec(
    name="kitchen_stove",
    fixtures=(Item("stove", "stove_1", "stove", (("rgba", DARK_GREY),), pos=(0.0, 0.20)),),
    objects=(
        Item("moka_pot", "moka_pot_1", "moka pot", (("rgba", SILVER),)),
        Item("mug", "red_mug_1", "red mug", (("rgba", RED),)),
        Item("plate", "plate_1", "plate", (("rgba", PLATE_BLUE),)),
    ),
    distractor_area=(-0.30, 0.15, -0.35, 0.0),
))

register_scene(SceneSpec(
    name="kitchen_microwave",
    fixtures=(Item("microwave", "microwave_1", "microwave", (("rgba", SILVER),), pos=(-0.05, 0.32), yaw=math.pi / 2),),
    objects=(
        Item("mug", "white_mug_1", "white mug", (("rgba", WHITE),)),
        Item("bowl", "black_bowl_1", "black bowl", (("rgba", BLACK),)),
    ),
    distractor_area=(-0.30, 0.15, -0.35, 0.0),
))


def _core_tasks() -> list[TaskSpec]:
    T = []
    kt = "kitchen_table"
    bowls = [Place("black_bowl_1", -0.05, -0.15), Place("plate_1", -0.05, 0.15), Place("white_bowl_1", 0.12, -0.02)]
    T.append(make_task("put the black bowl on the plate", kt, bowls, [Atom("on", ("black_bowl_1", "plate_1"))]))
    T.append(make_task("put the white bowl on the plate", kt, bowls, [Atom("on", ("white_bowl_1", "plate_1"))]))
    T.append(make_task("stack the black bowl on the white bowl", kt, bowls,
                       [Atom("on", ("black_bowl_1", "white_bowl_1"))]))
    basket = [Place("basket_1", -0.02, 0.18), Place("ketchup_1", -0.12, -0.12), Place("alphabet_soup_1", 0.08, -0.18),
              Place("cream_cheese_1", -0.02, -0.02)]
    T.append(make_task("put the ketchup in the basket", kt, basket, [Atom("in", ("ketchup_1", "basket_1_contain"))]))
    T.append(make_task("put the alphabet soup in the basket", kt, basket,
                       [Atom("in", ("alphabet_soup_1", "basket_1_contain"))]))
    T.append(make_task("put the cream cheese in the basket", kt, basket,
                       [Atom("in", ("cream_cheese_1", "basket_1_contain"))]))

    kc = "kitchen_cabinet"
    top, bot = "cabinet_1_top_drawer", "cabinet_1_bottom_drawer"
    cab = [Place("black_bowl_1", -0.15, -0.18), Place("butter_1", 0.05, -0.15)]
    closed = [(f"{top}_joint", -0.004, 0.0), (f"{bot}_joint", -0.004, 0.0)]
    T.append(make_task("open the top drawer of the cabinet", kc, cab, [Atom("open", (top,))], joints=closed))
    T.append(make_task("open the bottom drawer of the cabinet", kc, cab, [Atom("open", (bot,))], joints=closed))
    T.append(make_task("close the top drawer of the cabinet", kc, cab, [Atom("close", (top,))],
                       joints=[(f"{top}_joint", -0.15, -0.13), (f"{bot}_joint", -0.004, 0.0)]))
    T.append(make_task("put the butter in the top drawer of the cabinet", kc, cab, [Atom("in", ("butter_1", top))],
                       joints=[(f"{top}_joint", -0.16, -0.155), (f"{bot}_joint", -0.004, 0.0)]))
    T.append(make_task("put the black bowl on top of the cabinet", kc, cab,
                       [Atom("on", ("black_bowl_1", "cabinet_1_top_region"))], joints=closed))

    ks = "kitchen_stove"
    st = [Place("moka_pot_1", -0.12, -0.15), Place("red_mug_1", 0.10, -0.18)]
    T.append(make_task("turn on the stove", ks, st, [Atom("turnon", ("stove_1_knob",))],
                       joints=[("stove_1_knob_joint", -0.25, -0.15)]))
    T.append(make_task("turn off the stove", ks, st, [Atom("turnoff", ("stove_1_knob",))],
                       joints=[("stove_1_knob_joint", 0.8, 0.9)]))
    T.append(make_task("put the moka pot on the stove", ks, st, [Atom("on", ("moka_pot_1", "stove_1_cook_region"))],
                       joints=[("stove_1_knob_joint", -0.25, -0.15)]))

    km = "kitchen_microwave"
    mw = [Place("white_mug_1", -0.12, -0.18), Place("black_bowl_1", 0.08, -0.2)]
    T.append(make_task("open the microwave", km, mw, [Atom("open", ("microwave_1_door",))],
                       joints=[("microwave_1_door_joint", -0.004, 0.0)]))
    T.append(make_task("close the microwave", km, mw, [Atom("close", ("microwave_1_door",))],
                       joints=[("microwave_1_door_joint", -1.6, -1.5)]))
    return T


register_suite("core", _core_tasks())
