"""Objects and fixtures of the LIBERO-like suite, built from MuJoCo primitives.

Each asset function returns an `Asset`: an MJCF `<body>` string (names prefixed by the
instance name, e.g. `black_bowl_1_wall_px`) plus the metadata the scene builder, the
predicates and the scripted expert need (which geoms rest on supports, which the fingers
touch, which others rest on/in, grasp height, named parts such as drawers and knobs).

Collision rules (MJX): colliding geoms are boxes, spheres or capsules only; cylinders are
visual (`contype=conaffinity=0`, group 1). Every geom has contype=conaffinity=0: contacts
exist only through the explicit `<pair>`s the scene builder writes (MJX has no broadphase,
so each candidate pair costs every step). Geom groups: 0 = rendered and may collide,
1 = visual only, 3 = collision only (not rendered; e.g. the box inside a round plate).

Conventions: an object's body origin is the centre of its bottom face; a fixture's local
-x axis is its front (drawers pull out along local -x; LIBERO's sign: q < 0 is open).

    a = bowl("black_bowl_1", "black bowl", BLACK)
    a.body_xml, a.base_geoms, a.grip_geoms, a.support_geoms, a.height, a.grasp_z
    ASSETS["bowl"](name, display, rgba)       # registry used by scene specs
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

# Colours (rgba). Distinct: the policy sees only the image.
BLACK = (0.08, 0.08, 0.09, 1.0)
WHITE = (0.92, 0.92, 0.90, 1.0)
RED = (0.80, 0.10, 0.10, 1.0)
GREEN = (0.15, 0.60, 0.20, 1.0)
BLUE = (0.15, 0.30, 0.80, 1.0)
YELLOW = (0.95, 0.80, 0.15, 1.0)
ORANGE = (0.95, 0.50, 0.10, 1.0)
PURPLE = (0.50, 0.20, 0.60, 1.0)
BROWN = (0.45, 0.28, 0.12, 1.0)
WOOD = (0.62, 0.45, 0.28, 1.0)
GREY = (0.50, 0.50, 0.52, 1.0)
DARK_GREY = (0.22, 0.22, 0.24, 1.0)
SILVER = (0.75, 0.76, 0.78, 1.0)
CREAM = (0.96, 0.93, 0.80, 1.0)
PINK = (0.95, 0.55, 0.65, 1.0)
CYAN = (0.20, 0.70, 0.80, 1.0)

PAD_FRICTION = 1.5  # finger pads against objects (pair friction)
OBJ_FRICTION = 1.0  # objects against supports


def _f(v) -> str:
    return " ".join(f"{x:.5g}" for x in v)


def box(name: str, pos, size, rgba, mass: float | None = None, group: int = 0, euler=None) -> str:
    """A box geom; `size` is half-extents. With `mass`, the geom carries it (else massless)."""
    m = f' mass="{mass:.5g}"' if mass is not None else ' mass="0"'
    e = f' euler="{_f(euler)}"' if euler is not None else ""
    return (f'<geom name="{name}" type="box" pos="{_f(pos)}" size="{_f(size)}" rgba="{_f(rgba)}"'
            f' group="{group}"{m}{e}/>')


def cyl(name: str, pos, radius: float, half_h: float, rgba, euler=None) -> str:
    """A visual-only cylinder (never collides: MJX cannot collide box-cylinder)."""
    e = f' euler="{_f(euler)}"' if euler is not None else ""
    return (f'<geom name="{name}" type="cylinder" pos="{_f(pos)}" size="{radius:.5g} {half_h:.5g}"'
            f' rgba="{_f(rgba)}" group="1" mass="0"{e}/>')


def capsule(name: str, fromto, radius: float, rgba, mass: float | None = None, group: int = 1) -> str:
    m = f' mass="{mass:.5g}"' if mass is not None else ' mass="0"'
    return (f'<geom name="{name}" type="capsule" fromto="{_f(fromto)}" size="{radius:.5g}"'
            f' rgba="{_f(rgba)}" group="{group}"{m}/>')


def site(name: str, pos, size, rgba=(0, 1, 0, 0.0)) -> str:
    return f'<site name="{name}" type="box" pos="{_f(pos)}" size="{_f(size)}" rgba="{_f(rgba)}" group="4"/>'


@dataclass(frozen=True)
class Part:
    """A named piece of an asset that goals and the expert refer to.

    kind: 'region' (a box site objects go on/in), 'drawer' (slide joint + handle + inside
    region), 'knob' (hinge joint turned by grasping its bar), 'door' (hinge joint + handle).
    """

    name: str  # global entity name, e.g. "cabinet_1_top_drawer"
    kind: str
    display: str  # words, e.g. "top drawer of the cabinet"
    body: str  # body whose contact with an object counts (region owner / drawer body)
    site: str  # region: the region box site; drawer/door: handle site; knob: knob axis site
    joint: str = ""  # drawer / knob / door joint name
    region_site: str = ""  # drawer: the inside region site
    drop_site: str = ""  # where the expert releases an object put on/in this part
    support_geoms: tuple[str, ...] = ()  # geoms an object put on/in this part rests on
    grip_geoms: tuple[str, ...] = ()  # handle / knob geoms the fingers touch
    support_z: float = 0.0  # height of the resting surface above drop_site (for placing)
    pull_dir: tuple[float, float] = (-1.0, 0.0)  # local direction that opens (drawer)
    travel: float = 0.0  # drawer travel (m) / door range (rad)
    grasp_yaw: float = 0.0  # gripper yaw (local) for grasping the handle / knob bar
    pivot_site: str = ""  # door: a site on the hinge axis (the expert pulls the handle on an arc)


@dataclass(frozen=True)
class Asset:
    """One object (free body) or fixture (static body with joints) as MJCF + metadata."""

    name: str  # body name, e.g. black_bowl_1
    display: str  # e.g. "black bowl"
    category: str  # 'object' | 'fixture'
    body_xml: str  # a <body> element; objects carry a freejoint; pos/euler filled by the scene
    base_geoms: tuple[str, ...] = ()  # geoms that rest on supports (table, plate, drawer ...)
    grip_geoms: tuple[str, ...] = ()  # geoms the finger pads touch when grasping
    support_geoms: tuple[str, ...] = ()  # geoms other objects rest on / inside
    height: float = 0.05  # total height above the origin (bottom centre)
    grasp_z: float = 0.03  # grasp height above the origin
    grasp_yaw: float = 0.0  # gripper yaw (relative to the object's yaw) that closes across it
    support_z: float = 0.0  # where an object placed on/in this one rests, above its origin
    footprint: float = 0.05  # radius used to keep placements apart
    parts: tuple[Part, ...] = ()
    region_site: str = ""  # object with a contain/on region (basket, tray): its site


def _body(name: str, inner: list[str], free: bool, extra: str = "") -> str:
    joint = f'<freejoint name="{name}_joint"/>' if free else ""
    return f'<body name="{name}" pos="{{pos}}" euler="{{euler}}"{extra}>{joint}' + "".join(inner) + "</body>"


# --------------------------------------------------------------------------------------
# Objects
# --------------------------------------------------------------------------------------


def bowl(name: str, display: str = "bowl", rgba=BLACK, half: float = 0.055, wall_h: float = 0.04,
         mass: float = 0.15) -> Asset:
    """Square bowl: a base and four walls standing on it, set in so that a second bowl's base
    rests on the walls' tops (stacking)."""
    t = 0.005  # wall half thickness
    bt = 0.006  # base half thickness
    w = half - t  # wall centre offset
    zw = 2 * bt + wall_h / 2
    g = [
        box(f"{name}_base", (0, 0, bt), (half, half, bt), rgba, mass * 0.4),
        box(f"{name}_wall_px", (w, 0, zw), (t, half - 2 * t, wall_h / 2), rgba, mass * 0.15),
        box(f"{name}_wall_nx", (-w, 0, zw), (t, half - 2 * t, wall_h / 2), rgba, mass * 0.15),
        box(f"{name}_wall_py", (0, w, zw), (half, t, wall_h / 2), rgba, mass * 0.15),
        box(f"{name}_wall_ny", (0, -w, zw), (half, t, wall_h / 2), rgba, mass * 0.15),
    ]
    walls = tuple(f"{name}_wall_{s}" for s in ("px", "nx", "py", "ny"))
    return Asset(name, display, "object", _body(name, g, True), base_geoms=(f"{name}_base",),
                 grip_geoms=walls[:2], support_geoms=(f"{name}_base",) + walls,
                 height=2 * bt + wall_h, grasp_z=2 * bt + wall_h * 0.6, support_z=2 * bt + wall_h,
                 footprint=half * 1.45)


def plate(name: str, display: str = "plate", rgba=WHITE, radius: float = 0.09, mass: float = 0.3) -> Asset:
    """Round plate: a visual cylinder over a collision-only box."""
    h = 0.007
    g = [box(f"{name}_col", (0, 0, h), (radius * 0.8, radius * 0.8, h), rgba, mass, group=3),
         cyl(f"{name}_vis", (0, 0, h), radius, h, rgba),
         cyl(f"{name}_rim", (0, 0, 2 * h + 0.001), radius * 0.7, 0.001, tuple(c * 0.9 for c in rgba[:3]) + (1,))]
    return Asset(name, display, "object", _body(name, g, True), base_geoms=(f"{name}_col",),
                 grip_geoms=(), support_geoms=(f"{name}_col",), height=2 * h, grasp_z=h,
                 support_z=2 * h, footprint=radius)


def mug(name: str, display: str = "mug", rgba=RED, mass: float = 0.15) -> Asset:
    """Mug: a collision box with a visual cylinder body and handle."""
    r, h = 0.035, 0.085
    g = [box(f"{name}_col", (0, 0, h / 2), (r * 0.9, r * 0.9, h / 2), rgba, mass, group=3),
         cyl(f"{name}_vis", (0, 0, h / 2), r, h / 2, rgba),
         capsule(f"{name}_handle", (0, r, h * 0.75, 0, r + 0.025, h * 0.5), 0.007, rgba),
         capsule(f"{name}_handle2", (0, r + 0.025, h * 0.5, 0, r, h * 0.25), 0.007, rgba)]
    return Asset(name, display, "object", _body(name, g, True), base_geoms=(f"{name}_col",),
                 grip_geoms=(f"{name}_col",), support_geoms=(f"{name}_col",), height=h,
                 grasp_z=h * 0.6, support_z=h, footprint=0.055)


def _container(name: str, display: str, rgba, hx: float, hy: float, wall_h: float, mass: float,
               kind: str) -> Asset:
    t, bt = 0.005, 0.006
    zw = 2 * bt + wall_h / 2
    g = [
        box(f"{name}_base", (0, 0, bt), (hx, hy, bt), rgba, mass * 0.4),
        box(f"{name}_wall_px", (hx - t, 0, zw), (t, hy - 2 * t, wall_h / 2), rgba, mass * 0.15),
        box(f"{name}_wall_nx", (-hx + t, 0, zw), (t, hy - 2 * t, wall_h / 2), rgba, mass * 0.15),
        box(f"{name}_wall_py", (0, hy - t, zw), (hx, t, wall_h / 2), rgba, mass * 0.15),
        box(f"{name}_wall_ny", (0, -hy + t, zw), (hx, t, wall_h / 2), rgba, mass * 0.15),
        site(f"{name}_{kind}", (0, 0, 2 * bt + (wall_h + 0.05) / 2), (hx - 2 * t, hy - 2 * t, (wall_h + 0.05) / 2)),
    ]
    walls = tuple(f"{name}_wall_{s}" for s in ("px", "nx", "py", "ny"))
    region = f"{name}_{kind}"
    part = Part(region, "region", display, name, region, drop_site=region,
                support_geoms=(f"{name}_base",) + walls, support_z=-(wall_h + 0.05) / 2)
    return Asset(name, display, "object", _body(name, g, True), base_geoms=(f"{name}_base",),
                 grip_geoms=walls[:2], support_geoms=(f"{name}_base",) + walls, height=2 * bt + wall_h,
                 grasp_z=2 * bt + wall_h * 0.6, support_z=2 * bt, footprint=math.hypot(hx, hy) * 0.9,
                 parts=(part,), region_site=region)


def basket(name: str, display: str = "basket", rgba=BROWN) -> Asset:
    """Basket: base and four walls with a `contain` region site (In(obj, basket_contain))."""
    return _container(name, display, rgba, 0.09, 0.11, 0.07, 0.4, "contain")


def tray(name: str, display: str = "tray", rgba=DARK_GREY) -> Asset:
    """Tray: a wide base with low walls and a `contain` region site."""
    return _container(name, display, rgba, 0.11, 0.14, 0.025, 0.4, "contain")


def grocery_box(name: str, display: str, size=(0.03, 0.045, 0.05), rgba=YELLOW, mass: float = 0.15,
                label_rgba=None) -> Asset:
    """Box-shaped grocery (cream cheese, butter, pudding, cereal): one colliding box + a label."""
    hx, hy, hz = size
    g = [box(f"{name}_col", (0, 0, hz), (hx, hy, hz), rgba, mass)]
    if label_rgba is not None:
        g.append(box(f"{name}_label", (0, 0, 2 * hz + 0.0005), (hx * 0.7, hy * 0.7, 0.0008), label_rgba, group=1))
    grasp_yaw = 0.0 if hx <= hy else math.pi / 2  # close across the thin side
    return Asset(name, display, "object", _body(name, g, True), base_geoms=(f"{name}_col",),
                 grip_geoms=(f"{name}_col",), support_geoms=(f"{name}_col",), height=2 * hz,
                 grasp_z=min(hz * 1.2, 2 * hz - 0.02), grasp_yaw=grasp_yaw, support_z=2 * hz,
                 footprint=math.hypot(hx, hy) + 0.015)


def can(name: str, display: str, radius: float = 0.033, height: float = 0.1, rgba=RED, label_rgba=WHITE,
        mass: float = 0.2) -> Asset:
    """Cylindrical can (alphabet soup, tomato sauce): visual cylinders over a collision box."""
    g = [box(f"{name}_col", (0, 0, height / 2), (radius * 0.85, radius * 0.85, height / 2), rgba, mass, group=3),
         cyl(f"{name}_vis", (0, 0, height / 2), radius, height / 2, rgba),
         cyl(f"{name}_label", (0, 0, height / 2), radius + 0.001, height * 0.22, label_rgba)]
    return Asset(name, display, "object", _body(name, g, True), base_geoms=(f"{name}_col",),
                 grip_geoms=(f"{name}_col",), support_geoms=(f"{name}_col",), height=height,
                 grasp_z=height * 0.55, support_z=height, footprint=radius + 0.02)


def bottle(name: str, display: str, radius: float = 0.025, height: float = 0.15, rgba=RED, cap_rgba=WHITE,
           mass: float = 0.2) -> Asset:
    """Bottle (ketchup, milk, wine, salad dressing): collision box body, visual neck and cap."""
    body_h = height * 0.72
    neck_h = height - body_h
    g = [box(f"{name}_col", (0, 0, body_h / 2), (radius * 0.9, radius * 0.9, body_h / 2), rgba, mass, group=3),
         cyl(f"{name}_vis", (0, 0, body_h / 2), radius, body_h / 2, rgba),
         cyl(f"{name}_neck", (0, 0, body_h + neck_h / 2), radius * 0.45, neck_h / 2, rgba),
         cyl(f"{name}_cap", (0, 0, height - 0.008), radius * 0.5, 0.008, cap_rgba)]
    return Asset(name, display, "object", _body(name, g, True), base_geoms=(f"{name}_col",),
                 grip_geoms=(f"{name}_col",), support_geoms=(f"{name}_col",), height=height,
                 grasp_z=body_h * 0.6, support_z=height, footprint=radius + 0.025)


def moka_pot(name: str, display: str = "moka pot", rgba=SILVER) -> Asset:
    """Moka pot: collision box, visual stacked cylinders, handle and knob."""
    h = 0.12
    g = [box(f"{name}_col", (0, 0, h / 2), (0.035, 0.035, h / 2), rgba, 0.3, group=3),
         cyl(f"{name}_low", (0, 0, 0.03), 0.04, 0.03, rgba),
         cyl(f"{name}_up", (0, 0, 0.09), 0.036, 0.03, rgba),
         cyl(f"{name}_lid", (0, 0, 0.122), 0.015, 0.006, DARK_GREY),
         capsule(f"{name}_handle", (0, -0.04, 0.11, 0, -0.065, 0.06), 0.007, DARK_GREY)]
    return Asset(name, display, "object", _body(name, g, True), base_geoms=(f"{name}_col",),
                 grip_geoms=(f"{name}_col",), support_geoms=(f"{name}_col",), height=h,
                 grasp_z=0.07, support_z=h, footprint=0.06)


def frying_pan(name: str, display: str = "frying pan", rgba=DARK_GREY) -> Asset:
    """Frying pan: a flat box pan (collision) with a capsule handle the gripper grasps."""
    g = [box(f"{name}_base", (0, 0, 0.006), (0.07, 0.07, 0.006), rgba, 0.25, group=3),
         cyl(f"{name}_vis", (0, 0, 0.012), 0.085, 0.012, rgba),
         box(f"{name}_handle", (0.0, -0.14, 0.02), (0.012, 0.06, 0.008), BLACK, 0.05)]
    return Asset(name, display, "object", _body(name, g, True), base_geoms=(f"{name}_base",),
                 grip_geoms=(f"{name}_handle",), support_geoms=(f"{name}_base",), height=0.025,
                 grasp_z=0.02, support_z=0.024, footprint=0.1)


def book(name: str, display: str = "book", rgba=BLUE) -> Asset:
    """Book lying flat: one colliding box with a page-coloured edge."""
    hx, hy, hz = 0.06, 0.08, 0.018
    g = [box(f"{name}_col", (0, 0, hz), (hx, hy, hz), rgba, 0.25),
         box(f"{name}_pages", (0.004, 0, hz), (hx - 0.002, hy - 0.006, hz * 0.8), CREAM, group=1)]
    return Asset(name, display, "object", _body(name, g, True), base_geoms=(f"{name}_col",),
                 grip_geoms=(f"{name}_col",), support_geoms=(f"{name}_col",), height=2 * hz,
                 grasp_z=hz * 1.2, support_z=2 * hz, footprint=0.1)


def caddy(name: str, display: str = "desk caddy", rgba=WOOD) -> Asset:
    """Desk caddy with two compartments (regions `{name}_front_compartment`, `_back_compartment`)."""
    hx, hy, wall_h, t, bt = 0.06, 0.12, 0.06, 0.005, 0.006
    zw = 2 * bt + wall_h / 2
    g = [box(f"{name}_base", (0, 0, bt), (hx, hy, bt), rgba, 0.3),
         box(f"{name}_wall_px", (hx - t, 0, zw), (t, hy - 2 * t, wall_h / 2), rgba, 0.05),
         box(f"{name}_wall_nx", (-hx + t, 0, zw), (t, hy - 2 * t, wall_h / 2), rgba, 0.05),
         box(f"{name}_wall_py", (0, hy - t, zw), (hx, t, wall_h / 2), rgba, 0.05),
         box(f"{name}_wall_ny", (0, -hy + t, zw), (hx, t, wall_h / 2), rgba, 0.05),
         box(f"{name}_divider", (0, 0, zw), (hx - 2 * t, t, wall_h / 2), rgba, 0.03)]
    parts = []
    for nm, sy in (("back", 1), ("front", -1)):
        sn = f"{name}_{nm}_compartment"
        g.append(site(sn, (0, sy * hy / 2, 2 * bt + 0.04), (hx - 2 * t, hy / 2 - 2 * t, 0.04)))
        parts.append(Part(sn, "region", f"{nm} compartment of the {display}", name, sn, drop_site=sn,
                          support_geoms=(f"{name}_base", f"{name}_divider", f"{name}_wall_py", f"{name}_wall_ny"),
                          support_z=-0.04))
    walls = (f"{name}_wall_px", f"{name}_wall_nx")
    return Asset(name, display, "object", _body(name, g, True), base_geoms=(f"{name}_base",), grip_geoms=walls,
                 support_geoms=(f"{name}_base",), height=2 * bt + wall_h, grasp_z=2 * bt + wall_h * 0.6,
                 support_z=2 * bt, footprint=0.14, parts=tuple(parts))


# --------------------------------------------------------------------------------------
# Fixtures (static bodies, placed by the scene; front = local -x)
# --------------------------------------------------------------------------------------

DRAWER_TRAVEL = 0.16  # m; LIBERO's open threshold (q < -0.14) is kept (87% of the travel)


def _drawer(cab: str, which: str, z0: float, d_half: float, w_half: float, h: float, rgba) -> tuple[str, Part]:
    """A drawer body (slide joint along local x; q in [-travel, 0], q < 0 pulled out)."""
    n = f"{cab}_{which}_drawer"
    t = 0.005
    fz = h / 2
    wall_h = h * 0.7
    inner = [
        f'<joint name="{n}_joint" type="slide" axis="1 0 0" range="{-DRAWER_TRAVEL:.4f} 0" damping="8" armature="0.5"/>',
        box(f"{n}_bottom", (0, 0, t), (d_half, w_half, t), rgba, 0.4),
        box(f"{n}_front", (-d_half - t, 0, fz), (t, w_half + 0.02, fz), rgba, 0.2),
        box(f"{n}_back", (d_half - t, 0, 2 * t + wall_h / 2), (t, w_half, wall_h / 2), rgba, 0.1),
        box(f"{n}_side_l", (0, w_half - t, 2 * t + wall_h / 2), (d_half, t, wall_h / 2), rgba, 0.1),
        box(f"{n}_side_r", (0, -w_half + t, 2 * t + wall_h / 2), (d_half, t, wall_h / 2), rgba, 0.1),
        # handle bar along local y, 4 cm in front of the front panel, on two posts (visual)
        box(f"{n}_handle", (-d_half - 0.045, 0, fz), (0.008, 0.05, 0.008), SILVER, 0.05),
        box(f"{n}_post_l", (-d_half - 0.027, 0.04, fz), (0.018, 0.004, 0.004), SILVER, group=1),
        box(f"{n}_post_r", (-d_half - 0.027, -0.04, fz), (0.018, 0.004, 0.004), SILVER, group=1),
        site(f"{n}_handle_site", (-d_half - 0.045, 0, fz), (0.008, 0.05, 0.008)),
        site(f"{n}_inside", (0, 0, 2 * t + wall_h / 2 + 0.01), (d_half - 2 * t, w_half - 2 * t, wall_h / 2 + 0.01)),
        # objects are dropped in the front half (the part that is out when open)
        site(f"{n}_drop", (-d_half + 0.07, 0, 2 * t), (0.01, 0.01, 0.01)),
    ]
    xml = f'<body name="{n}" pos="0 0 {z0:.4f}">' + "".join(inner) + "</body>"
    part = Part(n, "drawer", f"{which} drawer of the cabinet", n, f"{n}_handle_site", joint=f"{n}_joint",
                region_site=f"{n}_inside", drop_site=f"{n}_drop",
                support_geoms=(f"{n}_bottom", f"{n}_side_l", f"{n}_side_r", f"{n}_back", f"{n}_front"),
                grip_geoms=(f"{n}_handle",), support_z=0.0, pull_dir=(-1.0, 0.0), travel=DRAWER_TRAVEL,
                grasp_yaw=0.0)
    return xml, part


def cabinet(name: str, display: str = "cabinet", rgba=WOOD) -> Asset:
    """Wooden cabinet with a top and a bottom sliding drawer (handles on the front, local -x)
    and a `{name}_top_region` on its top panel."""
    dx, wy, H = 0.13, 0.16, 0.30  # half depth, half width, height
    t = 0.008
    dh = 0.125  # drawer height
    dark = tuple(c * 0.8 for c in rgba[:3]) + (1.0,)
    g = [
        box(f"{name}_top", (0, 0, H - t), (dx, wy, t), rgba),
        box(f"{name}_side_l", (0, wy - t, H / 2), (dx, t, H / 2 - t), rgba, group=1),
        box(f"{name}_side_r", (0, -wy + t, H / 2), (dx, t, H / 2 - t), rgba, group=1),
        box(f"{name}_back", (dx - t, 0, H / 2), (t, wy - 2 * t, H / 2 - t), dark, group=1),
        box(f"{name}_floor", (0, 0, t), (dx, wy - 2 * t, t), dark, group=1),
        box(f"{name}_shelf", (0, 0, 0.02 + dh + 0.01), (dx - t, wy - 2 * t, 0.004), dark, group=1),
        site(f"{name}_top_region", (0, 0, H + 0.025), (dx - 0.02, wy - 0.03, 0.025)),
    ]
    xb, pb = _drawer(name, "bottom", 0.02, dx - 0.015, wy - 2 * t - 0.004, dh, rgba)
    xt, pt = _drawer(name, "top", 0.02 + dh + 0.02, dx - 0.015, wy - 2 * t - 0.004, dh, rgba)
    top = Part(f"{name}_top_region", "region", f"top of the {display}", name, f"{name}_top_region",
               drop_site=f"{name}_top_region", support_geoms=(f"{name}_top",), support_z=-0.025)
    xml = f'<body name="{name}" pos="{{pos}}" euler="{{euler}}">' + "".join(g) + xb + xt + "</body>"
    return Asset(name, display, "fixture", xml, support_geoms=(f"{name}_top",), height=H,
                 parts=(pt, pb, top), footprint=0.22)


def stove(name: str, display: str = "stove", rgba=DARK_GREY) -> Asset:
    """Flat stove: a slab with a burner (`{name}_cook_region`) and a knob (hinge about z,
    q in [-0.6, 2.1] rad; LIBERO: on if q >= 0.5, off if q < 0) turned by grasping its bar."""
    hx, hy, hz = 0.13, 0.16, 0.02
    top = 2 * hz
    g = [
        box(f"{name}_slab", (0, 0, hz), (hx, hy, hz), rgba),
        cyl(f"{name}_burner", (0.02, 0.03, top + 0.001), 0.075, 0.0015, (0.35, 0.08, 0.05, 1.0)),
        cyl(f"{name}_burner_ring", (0.02, 0.03, top + 0.002), 0.05, 0.0015, BLACK),
        site(f"{name}_cook_region", (0.02, 0.03, top + 0.02), (0.06, 0.06, 0.02)),
        cyl(f"{name}_knob_base", (-0.08, -0.10, top + 0.002), 0.028, 0.002, SILVER),
        f'<body name="{name}_knob" pos="-0.08 -0.10 {top:.4f}">'
        f'<joint name="{name}_knob_joint" type="hinge" axis="0 0 1" range="-0.6 2.1" damping="0.3" armature="0.01"/>'
        + cyl(f"{name}_knob_stem", (0, 0, 0.012), 0.018, 0.012, BLACK)
        + box(f"{name}_knob_bar", (0, 0, 0.035), (0.009, 0.028, 0.013), RED, 0.03)
        + site(f"{name}_knob_site", (0, 0, 0.035), (0.005, 0.005, 0.005))
        + '<geom type="sphere" size="0.01" pos="0 0 0.01" mass="0.02" group="3" rgba="0 0 0 0"/>'
        + "</body>",
    ]
    knob = Part(f"{name}_knob", "knob", display, f"{name}_knob", f"{name}_knob_site", joint=f"{name}_knob_joint",
                grip_geoms=(f"{name}_knob_bar",), grasp_yaw=0.0)
    cook = Part(f"{name}_cook_region", "region", display, name, f"{name}_cook_region",
                drop_site=f"{name}_cook_region", support_geoms=(f"{name}_slab",), support_z=-0.02)
    xml = f'<body name="{name}" pos="{{pos}}" euler="{{euler}}">' + "".join(g) + "</body>"
    return Asset(name, display, "fixture", xml, support_geoms=(f"{name}_slab",), height=top,
                 parts=(knob, cook), footprint=0.2)


def microwave(name: str, display: str = "microwave", rgba=SILVER) -> Asset:
    """Microwave with a hinged door (hinge about z at the front-left edge; q in [-2.0, 0],
    LIBERO: open if q < -1.3, closed if q > -0.005), a handle bar and a `{name}_inside` region."""
    hx, hy, hz = 0.13, 0.18, 0.10
    t = 0.008
    g = [
        box(f"{name}_floor", (0, 0, t), (hx, hy, t), rgba),
        box(f"{name}_top", (0, 0, 2 * hz - t), (hx, hy, t), rgba, group=1),
        box(f"{name}_side_l", (0, hy - t, hz), (hx, t, hz), rgba, group=1),
        box(f"{name}_side_r", (0, -hy + t, hz), (hx, t, hz), rgba, group=1),
        box(f"{name}_back", (hx - t, 0, hz), (t, hy, hz), DARK_GREY, group=1),
        site(f"{name}_inside", (0, 0, 2 * t + 0.04), (hx - 0.02, hy - 0.03, 0.04)),
        site(f"{name}_hinge", (-hx - t, hy, hz), (0.004, 0.004, 0.004)),
        f'<body name="{name}_door" pos="{-hx - t:.4f} {hy:.4f} 0">'
        f'<joint name="{name}_door_joint" type="hinge" axis="0 0 1" range="-2.0 0" damping="1.0" armature="0.05"/>'
        + box(f"{name}_door_panel", (0, -hy, hz), (t, hy, hz), DARK_GREY, 0.3)
        + box(f"{name}_door_handle", (-0.045, -2 * hy + 0.04, hz), (0.008, 0.008, 0.05), SILVER, 0.03)
        + box(f"{name}_door_post", (-0.025, -2 * hy + 0.04, hz), (0.018, 0.004, 0.004), SILVER, group=1)
        + site(f"{name}_door_handle_site", (-0.045, -2 * hy + 0.04, hz), (0.008, 0.008, 0.05))
        + "</body>",
    ]
    door = Part(f"{name}_door", "door", display, f"{name}_door", f"{name}_door_handle_site",
                joint=f"{name}_door_joint", grip_geoms=(f"{name}_door_handle",), travel=2.0, grasp_yaw=0.0,
                pivot_site=f"{name}_hinge")
    inside = Part(f"{name}_inside", "region", display, name, f"{name}_inside", drop_site=f"{name}_inside",
                  support_geoms=(f"{name}_floor",), support_z=-0.04)
    xml = f'<body name="{name}" pos="{{pos}}" euler="{{euler}}">' + "".join(g) + "</body>"
    return Asset(name, display, "fixture", xml, support_geoms=(f"{name}_floor",), height=2 * hz,
                 parts=(door, inside), footprint=0.24)


def wine_rack(name: str, display: str = "wine rack", rgba=WOOD) -> Asset:
    """Wine rack: a low frame with a slot region (`{name}_slot`) a bottle stands in."""
    hx, hy = 0.06, 0.12
    g = [box(f"{name}_base", (0, 0, 0.006), (hx, hy, 0.006), rgba),
         box(f"{name}_rail_px", (hx - 0.005, 0, 0.05), (0.005, hy, 0.04), rgba, group=1),
         box(f"{name}_rail_nx", (-hx + 0.005, 0, 0.05), (0.005, hy, 0.04), rgba, group=1),
         box(f"{name}_bar", (0, 0, 0.085), (hx, 0.004, 0.004), rgba, group=1),
         site(f"{name}_slot", (0, 0.06, 0.05), (0.035, 0.04, 0.04))]
    slot = Part(f"{name}_slot", "region", display, name, f"{name}_slot", drop_site=f"{name}_slot",
                support_geoms=(f"{name}_base",), support_z=-0.038)
    xml = f'<body name="{name}" pos="{{pos}}" euler="{{euler}}">' + "".join(g) + "</body>"
    return Asset(name, display, "fixture", xml, support_geoms=(f"{name}_base",), height=0.09, parts=(slot,),
                 footprint=0.14)


def shelf(name: str, display: str = "shelf", rgba=WOOD) -> Asset:
    """Open shelf: a board on two sides (`{name}_top_region` on the board)."""
    hx, hy, H = 0.1, 0.2, 0.18
    g = [box(f"{name}_board", (0, 0, H - 0.008), (hx, hy, 0.008), rgba),
         box(f"{name}_side_l", (0, hy - 0.008, H / 2), (hx, 0.008, H / 2), rgba, group=1),
         box(f"{name}_side_r", (0, -hy + 0.008, H / 2), (hx, 0.008, H / 2), rgba, group=1),
         site(f"{name}_top_region", (0, 0, H + 0.02), (hx - 0.02, hy - 0.03, 0.02))]
    top = Part(f"{name}_top_region", "region", f"top of the {display}", name, f"{name}_top_region",
               drop_site=f"{name}_top_region", support_geoms=(f"{name}_board",), support_z=-0.02)
    xml = f'<body name="{name}" pos="{{pos}}" euler="{{euler}}">' + "".join(g) + "</body>"
    return Asset(name, display, "fixture", xml, support_geoms=(f"{name}_board",), height=H, parts=(top,),
                 footprint=0.22)


# Registry: asset kind -> factory(name, display, **kw). Scene specs refer to these keys.
ASSETS: dict[str, Callable[..., Asset]] = {
    "bowl": bowl, "plate": plate, "mug": mug, "basket": basket, "tray": tray,
    "grocery_box": grocery_box, "can": can, "bottle": bottle, "moka_pot": moka_pot,
    "frying_pan": frying_pan, "book": book, "caddy": caddy,
    "cabinet": cabinet, "stove": stove, "microwave": microwave, "wine_rack": wine_rack, "shelf": shelf,
}


@dataclass(frozen=True)
class Item:
    """One asset instance in a scene: `ASSETS[kind](name, display, **kw)` at pose (x, y, yaw).

    Objects get their pose from the task's init regions (or are parked); fixtures use `pos`.
    """

    kind: str
    name: str
    display: str
    kw: tuple = ()  # extra factory kwargs as (key, value) pairs
    pos: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0

    def build(self) -> Asset:
        if self.kind not in ASSETS:
            raise ValueError(f"unknown asset kind {self.kind!r} for {self.name}; valid: {', '.join(ASSETS)}")
        return ASSETS[self.kind](self.name, self.display, **dict(self.kw))
