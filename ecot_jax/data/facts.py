"""What the simulator knows of one demonstration, in ECoT's words: movement primitives
(`move_label`), names and spatial relations in the camera's view, the expert's subtasks
(`parse_subtask`), and the per-episode record of it all (`EpisodeFacts`). Host numpy, pure.

Axis convention (ECoT's words mapped to our camera). ECoT's dims are 0 forward/backward,
1 left/right, 2 up/down. We define them in the fixed camera's view, since the camera image
is all the policy sees: "left"/"right" = towards the image's left/right edge, "forward" =
away from the camera along the table (towards the top of the image), "backward" = towards
the camera, "up"/"down" = world +z/-z. `camera_axes(cam_xmat)` derives the three world
vectors from the camera's rotation; spatial words in the sentences ("to the left of",
"behind" = farther from the camera, "in front of" = nearer) use the same frame, so a
MOVE REASONING's relation and its MOVE always agree. Rotations are measured in that frame
too: roll about "forward", pitch about "left", yaw about "up" (counterclockwise seen from
above is positive).

Thresholds (ECoT's rule, rescaled). ECoT's Bridge rule (5 Hz WidowX, metres/radians, gripper
0..1) caps sum(|d_xyz|) at 0.09, divides the rotation by 10 and uses 0.03 per dimension:
about 5 cm/s of motion over its 0.6 s window. Our control is 20 Hz, so the 3-step window is
0.15 s and the expert moves at most a few cm per step; `MOVE_RULE` uses 0.01 m per
dimension (about 7 cm/s, well below the expert's cruising speed and well above its
settling jitter) with the cap at 4x that (0.04 m; ECoT's 3x rescales an equal three-axis
diagonal to exactly the threshold on every axis, which its strict '>' then labels "stop",
so a fast diagonal reach would read as standing still), 0.1 rad of rotation in the
window (ECoT's /10 scaling applied to our threshold) and a change of 0.1 of the normalised
gripper opening (0 closed, 1 open). ECoT's exact constants are `ECOT_BRIDGE_RULE`.
Windows near the end are truncated as in ECoT (`s[min(t+3, T-1)] - s[t]`) and the last
step copies the previous label. Parts are joined by ", " (ECoT's code emits a leading ", "
when there is no translation; we drop it).
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from ecot_jax.sim.geometry import DEFAULT_AXES, rotation_to_rpy

# --------------------------------------------------------------------------------------
# Movement primitives (ECoT's rule)
# --------------------------------------------------------------------------------------

# Words per dimension, in ECoT's order and spelling: (negative, positive).
XYZ_WORDS = (("backward", "forward"), ("right", "left"), ("down", "up"))
TILT_WORDS = ("tilt down", "tilt up")
ROTATE_WORDS = ("rotate clockwise", "rotate counterclockwise")
GRIPPER_WORDS = ("close gripper", "open gripper")

# The vocabulary a MOVE label is built from: "move" + 1..3 direction words (one per
# axis, in ECoT's order forward/backward, left/right, up/down), then optional
# tilt / rotate / gripper parts, joined by ", "; or "stop".
MOVE_PRIMITIVES: tuple[str, ...] = (
    "stop", "move", "forward", "backward", "left", "right", "up", "down",
    "tilt up", "tilt down", "rotate counterclockwise", "rotate clockwise",
    "open gripper", "close gripper",
)


@dataclass(frozen=True)
class MoveRule:
    """Thresholds of ECoT's movement rule (see the module docstring for the units)."""

    xyz_threshold: float = 0.01  # metres over the window, per dimension
    xyz_cap: float = 0.04  # sum(|d_xyz|) above this is rescaled down to it
    rot_threshold: float = 0.1  # radians over the window (roll / pitch / yaw)
    gripper_threshold: float = 0.1  # normalised opening (0 closed, 1 open)
    horizon: int = 3  # d = s[t + horizon] - s[t]


MOVE_RULE = MoveRule()
# ECoT's Bridge constants: threshold 0.03 everywhere, rotation divided by 10 (= 0.3 rad).
ECOT_BRIDGE_RULE = MoveRule(xyz_threshold=0.03, xyz_cap=0.09, rot_threshold=0.3, gripper_threshold=0.03)


def _check_states(states: np.ndarray) -> np.ndarray:
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 7:
        raise ValueError(f"move states must have shape [T, 7] (forward, left, up, roll, pitch, yaw, "
                         f"gripper opening), got {s.shape}")
    if s.shape[0] == 0:
        raise ValueError("move states are empty: an episode needs at least one step")
    return s


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def move_vectors(states: np.ndarray, rule: MoveRule = MOVE_RULE) -> np.ndarray:
    """ECoT's per-step move vector: int8[T, 7] of -1/0/+1 per state dimension."""
    s = _check_states(states)
    T = s.shape[0]
    if T == 1:
        return np.zeros((1, 7), np.int8)
    idx = np.arange(T - 1)
    d = s[np.minimum(idx + rule.horizon, T - 1)] - s[idx]  # [T-1, 7]
    d[:, 3:6] = _wrap(d[:, 3:6])
    l1 = np.abs(d[:, :3]).sum(-1, keepdims=True)
    d[:, :3] *= np.where(l1 > rule.xyz_cap, rule.xyz_cap / np.maximum(l1, 1e-12), 1.0)
    thr = np.array([rule.xyz_threshold] * 3 + [rule.rot_threshold] * 3 + [rule.gripper_threshold])
    vec = (d > thr).astype(np.int8) - (d < -thr).astype(np.int8)
    return np.concatenate([vec, vec[-1:]], 0)  # the last step copies the previous label


def describe_move(vec: Sequence[int]) -> str:
    """ECoT's words for one move vector (7 ints in -1/0/+1)."""
    v = [int(x) for x in vec]
    if len(v) != 7:
        raise ValueError(f"a move vector has 7 entries, got {len(v)}")
    parts = []
    xyz = [XYZ_WORDS[i][(v[i] + 1) // 2] for i in range(3) if v[i] != 0]
    if xyz:
        parts.append("move " + " ".join(xyz))
    tilt = v[3] if v[3] != 0 else v[4]  # ECoT folds pitch into roll
    if tilt != 0:
        parts.append(TILT_WORDS[(tilt + 1) // 2])
    if v[5] != 0:
        parts.append(ROTATE_WORDS[(v[5] + 1) // 2])
    if v[6] != 0:
        parts.append(GRIPPER_WORDS[(v[6] + 1) // 2])
    return ", ".join(parts) if parts else "stop"


def move_label(states: np.ndarray, rule: MoveRule = MOVE_RULE) -> list[str]:
    """ECoT's MOVE label for every step of states [T, 7] (forward, left, up, roll, pitch, yaw,
    gripper opening in 0..1), in this robot's units (`MOVE_RULE`)."""
    return [describe_move(v) for v in move_vectors(states, rule)]


def is_move_label(text: str) -> bool:
    """Whether `text` is a MOVE label of ECoT's vocabulary and grammar."""
    if text == "stop":
        return True
    if not text or text.startswith(", ") or text.endswith(", "):
        return False
    parts = text.split(", ")
    seen = -1  # parts must come in ECoT's order: move, tilt, rotate, gripper
    for p in parts:
        if p.startswith("move "):
            words = p.split(" ")[1:]
            axes = [next((i for i, ws in enumerate(XYZ_WORDS) if w in ws), None) for w in words]
            if not words or None in axes or axes != sorted(set(axes)):
                return False
            k = 0
        elif p in TILT_WORDS:
            k = 1
        elif p in ROTATE_WORDS:
            k = 2
        elif p in GRIPPER_WORDS:
            k = 3
        else:
            return False
        if k <= seen:
            return False
        seen = k
    return True


# --------------------------------------------------------------------------------------
# Frames: world -> ECoT's (forward, left, up) in the camera's view (sim.geometry)
# --------------------------------------------------------------------------------------


def move_states(ee_pos: np.ndarray, ee_rot: Optional[np.ndarray], gripper_open: np.ndarray,
                axes: np.ndarray = DEFAULT_AXES) -> np.ndarray:
    """ECoT states [T, 7] (forward, left, up, roll, pitch, yaw, opening 0..1) from world
    positions [T, 3], rotations [T, 3, 3] (None -> no rotation) and openings [T]."""
    A = np.asarray(axes, np.float64)
    pos = np.asarray(ee_pos, np.float64) @ A.T
    T = pos.shape[0]
    rpy = np.zeros((T, 3)) if ee_rot is None else rotation_to_rpy(ee_rot, A)
    return np.concatenate([pos, rpy, np.asarray(gripper_open, np.float64).reshape(T, 1)], -1)


# --------------------------------------------------------------------------------------
# Names and spatial relations
# --------------------------------------------------------------------------------------


def natural_name(raw: str) -> str:
    """A readable object name from an identifier: "akita_black_bowl_1" -> "akita black bowl"."""
    s = re.sub(r"[_\-]+", " ", str(raw)).strip()
    s = re.sub(r"(?<=[a-z])(?=[A-Z])", " ", s).lower()
    s = re.sub(r"(\s+\d+)+$", "", s).strip()
    return re.sub(r"\s+", " ", s) or str(raw)


def display_names(raw_names: Sequence[str]) -> tuple[str, ...]:
    """Natural, unique names: shared names are numbered ("black bowl 1", "black bowl 2")."""
    base = [natural_name(n) for n in raw_names]
    counts: dict[str, int] = {}
    for b in base:
        counts[b] = counts.get(b, 0) + 1
    seen: dict[str, int] = {}
    out = []
    for b in base:
        if counts[b] > 1:
            seen[b] = seen.get(b, 0) + 1
            out.append(f"{b} {seen[b]}")
        else:
            out.append(b)
    return tuple(out)


# Relation words per ECoT axis (negative, positive) for "A is ... B" where d = A - B.
REL_WORDS = (("in front of", "behind"), ("to the right of", "to the left of"), ("below", "above"))
REL_MIN = 0.015  # metres: closer than this along an axis is "level" on that axis
REL_RATIO = 0.35  # an axis counts when it is at least this fraction of the largest one


def relation_axes(delta: np.ndarray, dims: Sequence[int] = (0, 1, 2)) -> dict[int, int]:
    """Significant directions of delta (A - B in the (forward, left, up) frame): {axis: +-1}."""
    d = np.asarray(delta, np.float64)
    mags = {i: abs(float(d[i])) for i in dims}
    top = max(mags.values()) if mags else 0.0
    return {i: (1 if d[i] > 0 else -1) for i in dims
            if mags[i] >= REL_MIN and mags[i] >= REL_RATIO * top}


def relation_phrase(delta: np.ndarray, dims: Sequence[int] = (0, 1, 2)) -> Optional[str]:
    """"to the left of and behind" for A - B (frame: forward, left, up); None when close."""
    rel = relation_axes(delta, dims)
    words = [REL_WORDS[i][(s + 1) // 2] for i, s in sorted(rel.items(), key=lambda kv: (kv[0] != 1, kv[0]))]
    if not words:
        return None
    return " and ".join(words)


# --------------------------------------------------------------------------------------
# Subtasks (the expert's phases in words)
# --------------------------------------------------------------------------------------

# Phase verbs we understand, longest first; each maps to a kind used by the templates.
_VERBS = (
    ("move to", "reach"), ("reach for", "reach"), ("reach", "reach"), ("approach", "reach"),
    ("go to", "reach"), ("grasp", "grasp"), ("grab", "grasp"), ("pick up", "pick"), ("pick", "pick"),
    ("lift", "lift"), ("carry", "carry"), ("transport", "carry"), ("move", "carry"), ("bring", "carry"),
    ("lower", "lower"), ("place", "place"), ("put", "place"), ("release", "release"), ("drop", "release"),
    ("let go of", "release"), ("open", "open"), ("close", "close"), ("push", "push"), ("pull", "pull"),
    ("turn on", "turn_on"), ("turn off", "turn_off"), ("turn", "turn_on"), ("press", "push"),
    ("retreat", "retreat"), ("back away", "retreat"), ("move away", "retreat"), ("return", "retreat"),
    ("stop", "done"), ("done", "done"), ("wait", "done"),
)
_PREPS = (" onto the ", " into the ", " on top of the ", " on the ", " in the ", " inside the ",
          " to the ", " over the ", " above the ", " next to the ", " toward the ", " towards the ",
          " from the ")


@dataclass(frozen=True)
class Subtask:
    """One plan step: its words, a kind for the templates, the object and the destination."""

    text: str
    kind: str  # reach | grasp | pick | lift | carry | lower | place | release | open | close | push |
    #            pull | turn_on | turn_off | retreat | done | other
    obj: Optional[str] = None
    target: Optional[str] = None


def parse_subtask(text: str) -> Subtask:
    """Read "move the black bowl to the plate" as Subtask(kind=carry, obj=black bowl, target=plate)."""
    t = " ".join(str(text).strip().rstrip(".").split())
    low = t.lower()
    kind, rest = "other", low
    for verb, k in sorted(_VERBS, key=lambda vk: -len(vk[0])):
        if low == verb or low.startswith(verb + " "):
            kind, rest = k, low[len(verb):].strip()
            break
    target = None
    for prep in _PREPS:
        i = (" " + rest).find(prep)
        if i >= 0:
            target = (" " + rest)[i + len(prep):].strip() or None
            rest = (" " + rest)[:i].strip()
            if prep == " to the " and kind == "reach" and not rest:
                rest, target = target or "", None
            break
    obj = re.sub(r"^(the|a|an)\s+", "", rest).strip() or None
    if obj in ("it", "them"):
        obj = None
    if kind == "reach" and obj is None and target is not None:
        obj, target = target, None
    return Subtask(text=t, kind=kind, obj=obj, target=target)


def match_name(name: Optional[str], names: Sequence[str]) -> Optional[int]:
    """Index of the object called `name` (exact, then by containment), or None."""
    if name is None:
        return None
    low = [n.lower() for n in names]
    if name in low:
        return low.index(name)
    for i, n in enumerate(low):
        if n.startswith(name) or name.startswith(n) or name in n or n in name:
            return i
    return None


# --------------------------------------------------------------------------------------
# Episode facts
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeFacts:
    """What the simulator knows about one demonstration (host numpy, T steps, n objects).

    Positions are world metres; `axes` maps them to ECoT's (forward, left, up) view frame.
    `gripper_px` [T, 2] is (x, y) in pixels, negative where the gripper is not visible;
    `boxes` [T, n, 4] are (x1, y1, x2, y2) pixels, valid where `visible` [T, n].
    `subtasks` are the expert's phases in words, `phase` [T] the index of the phase at each
    step; `phase_objects` / `phase_targets` optionally name each phase's object and
    destination (indices into `object_names`, -1 for none) and `phase_kinds` its kind
    (`Subtask.kind`, plus reach_handle / grasp_handle / release_handle for fixture parts);
    without them they are read from the phase words. `object_names` may include entities
    that are never visible (e.g. a drawer's handle or a stove's cook region): their
    positions ground the sentences, `visible` keeps them out of VISIBLE OBJECTS.
    """

    instruction: str
    task: str
    subtasks: tuple[str, ...]
    phase: np.ndarray  # int[T]
    ee_pos: np.ndarray  # f32[T, 3]
    gripper_open: np.ndarray  # f32[T], 0 closed .. 1 open
    object_names: tuple[str, ...]  # display names (unique)
    object_pos: np.ndarray  # f32[T, n, 3]
    boxes: np.ndarray  # int[T, n, 4]
    visible: np.ndarray  # bool[T, n]
    gripper_px: np.ndarray  # int[T, 2]
    ee_rot: Optional[np.ndarray] = None  # f32[T, 3, 3]
    axes: np.ndarray = dataclasses.field(default_factory=lambda: DEFAULT_AXES.copy())
    phase_objects: Optional[tuple[int, ...]] = None
    phase_targets: Optional[tuple[int, ...]] = None
    phase_kinds: Optional[tuple[str, ...]] = None  # Subtask kinds; None -> read from the words
    success_step: Optional[int] = None  # first step at which the goal holds

    def __post_init__(self):
        T = len(self.phase)
        n = len(self.object_names)
        checks = {"ee_pos": (self.ee_pos, (T, 3)), "gripper_open": (self.gripper_open, (T,)),
                  "object_pos": (self.object_pos, (T, n, 3)), "boxes": (self.boxes, (T, n, 4)),
                  "visible": (self.visible, (T, n)), "gripper_px": (self.gripper_px, (T, 2))}
        if self.ee_rot is not None:
            checks["ee_rot"] = (self.ee_rot, (T, 3, 3))
        for k, (a, shape) in checks.items():
            if np.shape(a) != shape:
                raise ValueError(f"EpisodeFacts.{k} must have shape {shape} (T={T} steps, n={n} objects), "
                                 f"got {np.shape(a)}")
        if T == 0:
            raise ValueError("EpisodeFacts: an episode needs at least one step")
        ph = np.asarray(self.phase)
        if ph.min() < 0 or ph.max() >= len(self.subtasks):
            raise ValueError(f"EpisodeFacts.phase must index subtasks (0..{len(self.subtasks) - 1}), "
                             f"got values {ph.min()}..{ph.max()}")
        for k in ("phase_objects", "phase_targets", "phase_kinds"):
            v = getattr(self, k)
            if v is not None and len(v) != len(self.subtasks):
                raise ValueError(f"EpisodeFacts.{k} needs one entry per subtask ({len(self.subtasks)}), got {len(v)}")

    @property
    def num_steps(self) -> int:
        return len(self.phase)
