"""Embodied-reasoning annotation: ECoT reasoning records from per-step simulator facts.

Given what the simulator knows about one demonstration (end-effector poses, gripper
opening, the expert's phase per step, object positions, the gripper's pixel, visible
object boxes), `annotate_episode` builds one `ReasoningRecord` per step with the ECoT
fields: PLAN, SUBTASK REASONING, SUBTASK, MOVE REASONING, MOVE, GRIPPER POSITION, VISIBLE
OBJECTS. Everything here is host numpy and pure (an explicit `np.random.Generator`), so it
is tested without the simulator.

Where each field comes from
- PLAN / SUBTASK: the scripted expert's named phases, in words ("move to the black bowl",
  "grasp the black bowl", ...); the subtask of a step is the expert's phase at that step.
  (The paper got the plan from an LLM and the per-step breakdown from a second LLM prompt;
  our expert knows both exactly.)
- MOVE: ECoT's movement-primitive rule (`move_label`) on the pose 3 steps ahead.
- GRIPPER POSITION / VISIBLE OBJECTS: from the segmentation (as in ECoT-Lite's LIBERO).
- SUBTASK REASONING / MOVE REASONING: the built-in generator is template based: several
  phrasings per situation picked by the seeded rng (once per subtask segment and once per
  run of equal moves, so a reason does not flicker step to step), filled with spatial
  relations computed from positions in the camera's view. A user may plug an LLM/VLM in
  instead: `DataConfig.reasoning_generator = "module:function"` names a callable
  `fn(facts, moves, prompts, rng) -> dict` that receives `EpisodeFacts`, the per-step MOVE
  labels, our four prompt templates (`PROMPTS`, the same four questions as the paper: plan,
  breakdown into time steps, subtask reason, move reason) and the rng, and returns any of
  the keys "plan" (list of str), "subtask" (T str), "subtask_reason" (T str),
  "move_reason" (T str); keys it leaves out are filled by the templates.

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
import importlib
import re
from dataclasses import dataclass
from typing import Callable, Mapping, Optional, Sequence

import numpy as np

from ecot_jax.data.schema import ReasoningRecord

# --------------------------------------------------------------------------------------
# Movement primitives (ECoT's rule)
# --------------------------------------------------------------------------------------

# Words per dimension, in ECoT's order and spelling: (negative, positive).
_XYZ_WORDS = (("backward", "forward"), ("right", "left"), ("down", "up"))
_TILT_WORDS = ("tilt down", "tilt up")
_ROTATE_WORDS = ("rotate clockwise", "rotate counterclockwise")
_GRIPPER_WORDS = ("close gripper", "open gripper")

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
    xyz = [_XYZ_WORDS[i][(v[i] + 1) // 2] for i in range(3) if v[i] != 0]
    if xyz:
        parts.append("move " + " ".join(xyz))
    tilt = v[3] if v[3] != 0 else v[4]  # ECoT folds pitch into roll
    if tilt != 0:
        parts.append(_TILT_WORDS[(tilt + 1) // 2])
    if v[5] != 0:
        parts.append(_ROTATE_WORDS[(v[5] + 1) // 2])
    if v[6] != 0:
        parts.append(_GRIPPER_WORDS[(v[6] + 1) // 2])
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
            axes = [next((i for i, ws in enumerate(_XYZ_WORDS) if w in ws), None) for w in words]
            if not words or None in axes or axes != sorted(set(axes)):
                return False
            k = 0
        elif p in _TILT_WORDS:
            k = 1
        elif p in _ROTATE_WORDS:
            k = 2
        elif p in _GRIPPER_WORDS:
            k = 3
        else:
            return False
        if k <= seen:
            return False
        seen = k
    return True


# --------------------------------------------------------------------------------------
# Frames: world -> ECoT's (forward, left, up) in the camera's view
# --------------------------------------------------------------------------------------


def camera_axes(cam_xmat: np.ndarray) -> np.ndarray:
    """World vectors [3, 3] (rows: forward, left, up) of ECoT's words for a camera.

    `cam_xmat` is MuJoCo's camera rotation (columns: the camera's x = image right, y = image
    up, -z = viewing direction). "forward" is the viewing direction flattened onto the table,
    "left" the image's left edge direction flattened, "up" world +z.
    """
    R = np.asarray(cam_xmat, np.float64).reshape(3, 3)
    right, view = R[:, 0], -R[:, 2]
    up = np.array([0.0, 0.0, 1.0])
    fwd = view - up * view[2]
    if np.linalg.norm(fwd) < 1e-6:  # looking straight down: forward = image up
        fwd = R[:, 1] - up * R[2, 1]
    fwd /= np.linalg.norm(fwd)
    left = np.cross(up, fwd)  # right-handed (forward, left, up)
    if np.dot(left, right) > 0:  # keep "left" on the image's left
        left = -left
    return np.stack([fwd, left, up]).astype(np.float64)


# LIBERO's agentview (at +x looking back at the robot): forward = -x, left = -y, up = +z.
DEFAULT_AXES = np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])


def rotation_to_rpy(R: np.ndarray, axes: np.ndarray = DEFAULT_AXES) -> np.ndarray:
    """Roll, pitch, yaw [..., 3] of rotations R [..., 3, 3] expressed in the axes frame (ZYX)."""
    A = np.asarray(axes, np.float64)
    M = np.einsum("ij,...jk,lk->...il", A, np.asarray(R, np.float64), A)  # A R A^T
    yaw = np.arctan2(M[..., 1, 0], M[..., 0, 0])
    pitch = np.arcsin(np.clip(-M[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(M[..., 2, 1], M[..., 2, 2])
    return np.stack([roll, pitch, yaw], -1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of unit quaternions [..., 4] (w, x, y, z)."""
    q = np.asarray(q, np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def axis_angle_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of rotation vectors [..., 3] (Rodrigues)."""
    v = np.asarray(v, np.float64)
    th = np.linalg.norm(v, axis=-1, keepdims=True)
    k = v / np.maximum(th, 1e-12)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    th = th[..., None]
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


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
_REL_WORDS = (("in front of", "behind"), ("to the right of", "to the left of"), ("below", "above"))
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
    words = [_REL_WORDS[i][(s + 1) // 2] for i, s in sorted(rel.items(), key=lambda kv: (kv[0] != 1, kv[0]))]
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


def _match_name(name: Optional[str], names: Sequence[str]) -> Optional[int]:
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


# --------------------------------------------------------------------------------------
# Prompts (for a user's LLM/VLM generator; the built-in generator uses templates)
# --------------------------------------------------------------------------------------

PROMPTS: dict[str, str] = {
    "plan": (
        "You are helping a robot arm plan a tabletop task.\n"
        "Task instruction: \"{instruction}\"\n"
        "Objects in the scene: {objects}.\n"
        "Break the task into the high-level physical steps the robot must perform, in order "
        "(physical actions such as moving to, grasping, moving and releasing objects; no perception "
        "steps like 'look for' or 'identify'). For example, for \"place the mushroom in the pot\": "
        "['move to the mushroom', 'grasp the mushroom', 'move the mushroom to the pot', "
        "'release the mushroom'].\n"
        "Answer with a Python list of strings only."
    ),
    "breakdown": (
        "A robot performed the task \"{instruction}\" following these subtasks, in order:\n"
        "{subtasks}\n"
        "Its motion over time (time step: motion; consecutive repeats removed):\n"
        "{motions}\n"
        "For each subtask, give the time step at which it begins. The subtasks happen in the given "
        "order and the first one begins at step 0.\n"
        "Answer with a Python dict from subtask to start step only."
    ),
    "subtask_reason": (
        "The image shows a robot arm doing the task \"{instruction}\".\n"
        "Plan: {plan}\n"
        "Current subtask: \"{subtask}\".\n"
        "Scene facts: {scene}\n"
        "In one sentence, using where the objects are, the robot's pose and the layout of the "
        "scene, explain why \"{subtask}\" is the right subtask now."
    ),
    "move_reason": (
        "The image shows a robot arm doing the task \"{instruction}\".\n"
        "Plan: {plan}\n"
        "Current subtask: \"{subtask}\". Its last motions: {recent_moves}.\n"
        "Scene facts: {scene}\n"
        "In one sentence, explain why the robot should now \"{move}\". Answer in the form "
        "\"<reason>, thus the robot should {move}\"."
    ),
}

# A user generator: (facts, moves [T], prompts, rng) -> dict of optional per-episode fields.
ReasoningGenerator = Callable[[EpisodeFacts, Sequence[str], Mapping[str, str], np.random.Generator], dict]


def load_generator(spec: Optional[str]) -> Optional[ReasoningGenerator]:
    """The callable named by "module:function" (None -> None, i.e. the built-in templates)."""
    if spec is None or spec == "":
        return None
    if ":" not in spec:
        raise ValueError(f"data.reasoning_generator must look like 'module:function', got {spec!r}")
    mod_name, fn_name = spec.split(":", 1)
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as e:
        raise ValueError(f"data.reasoning_generator: cannot import module {mod_name!r} ({e})") from None
    fn = getattr(mod, fn_name, None)
    if not callable(fn):
        raise ValueError(f"data.reasoning_generator: module {mod_name!r} has no callable {fn_name!r}")
    return fn


# --------------------------------------------------------------------------------------
# Templates
# --------------------------------------------------------------------------------------

_SUBTASK_TEMPLATES: dict[str, tuple[str, ...]] = {
    "reach": (
        "the {obj} is not yet in the gripper and it sits {obj_rel}, so the robot should first move to it",
        "the robot has to get hold of the {obj} before anything else, and the {obj} is {obj_rel}, so it should move there",
        "nothing is in the gripper yet and the {obj} is {obj_rel}, so the gripper should go to the {obj} first",
    ),
    "grasp": (
        "the gripper is at the {obj} but has not closed on it yet, so it should grasp the {obj} now",
        "the {obj} sits between the open fingers, so the robot should close the gripper on it",
        "the gripper has reached the {obj}, so the next step is to grasp it",
    ),
    "reach_handle": (
        "the {obj} is {obj_rel}, and the robot must hold it to move the {target}, so it should go to it first",
        "to work the {target} the robot needs its {obj}, which is {obj_rel}, so the gripper should move there",
    ),
    "grasp_handle": (
        "the gripper has reached the {obj}, so it should close on it before moving the {target}",
        "the open fingers are around the {obj}, so the robot should grasp it now",
    ),
    "release_handle": (
        "the {target} is where the task wants it, so the robot should let go of the {obj}",
        "the {target} has been moved enough, so the gripper should release the {obj}",
    ),
    "pick": (
        "the gripper is at the {obj}, so the robot should pick it up",
        "the {obj} is within reach of the gripper, so the robot should pick it up now",
    ),
    "lift": (
        "the robot now holds the {obj}, which must come off the table before it can be moved",
        "the {obj} is in the gripper but still low, so the robot should lift it clear of the other objects",
    ),
    "carry": (
        "the robot holds the {obj} and the {target} is {target_rel}, so it should carry the {obj} there",
        "the {obj} is grasped, and the {target} it must go to is {target_rel}, so the robot should bring it over",
        "with the {obj} in the gripper, the robot should move it toward the {target}, which is {target_rel}",
    ),
    "lower": (
        "the {obj} is above the {target}, so the robot should lower it",
        "the {obj} hangs over the {target}, so it should come down onto it",
    ),
    "place": (
        "the {obj} is over the {target}, so the robot should put it down there",
        "the robot has brought the {obj} to the {target}, so it should place it",
    ),
    "release": (
        "the {obj} is resting at the {target}, so the robot should let go of it",
        "the {obj} has reached the {target}, so the gripper should open and release it",
        "the {obj} is in place, so the robot should release it",
    ),
    "open": (
        "the robot holds the handle and the {obj} is still closed, so it should pull it open",
        "the {obj} is still closed and the task asks to open it, so the robot should open it",
        "the gripper has hold of the {obj}, which must be opened for the task",
    ),
    "close": (
        "the robot holds the handle and the {obj} is still open, so it should push it closed",
        "the {obj} is still open and the task asks to close it, so the robot should close it",
        "the gripper is at the {obj}, which must be shut for the task",
    ),
    "push": (
        "the gripper is at the {obj}, which must be pushed to finish the task",
        "the {obj} is in reach, so the robot should push it",
    ),
    "pull": (
        "the gripper is at the {obj}, which must be pulled to finish the task",
        "the {obj} is in reach, so the robot should pull it",
    ),
    "turn_on": (
        "the {obj} is off and the task asks to turn it on, so the robot should turn it",
        "the gripper is at the {obj}, which must be switched on",
    ),
    "turn_off": (
        "the {obj} is on and the task asks to turn it off, so the robot should turn it",
        "the gripper is at the {obj}, which must be switched off",
    ),
    "retreat": (
        "the {obj} is where the task wants it, so the robot should move the gripper away",
        "the manipulation is finished, so the gripper should back away from the {obj}",
    ),
    "done": (
        "the task \"{instruction}\" is complete, so the robot should stay still",
        "everything the instruction asked for is done, so nothing is left to do",
    ),
    "other": (
        "the previous steps of the plan are done, so the robot should now {subtask}",
        "to {instruction_lc}, the robot should {subtask} next",
    ),
}

_MOVE_REASON_FORMS = (
    "{reason}, thus the robot should {move}",
)
_STOP_REASONS = {
    "done": ("the task is complete", "the goal already holds", "everything is in place"),
    "grasp": ("the gripper is already around the {obj}", "the fingers are in position on the {obj}"),
    "release": ("the {obj} is already free of the gripper", "the {obj} has been let go"),
    "default": ("the gripper is already in place at the {goal}", "the gripper is holding still at the {goal}",
                "the gripper has reached the {goal}"),
}
_GRIPPER_REASONS = {
    "close": ("the {obj} is between the fingers", "the gripper has reached the {obj}", "the {obj} must be held firmly"),
    "open": ("the {obj} is at the {target}", "the {obj} must be let go", "the gripper must be open to take the {obj}"),
}
_UP_REASONS = ("the {obj} must be lifted clear of the table", "the gripper needs room above the other objects",
               "the path is clear higher up")
_DOWN_REASONS = ("the gripper is above the {goal}", "the {goal} is lower than the gripper",
                 "the gripper has to come down to the {goal}")
_ROT_REASONS = ("the gripper must line up with the {goal}", "the fingers are not yet aligned with the {goal}")
_KIND_REASONS = {
    "open": ("pulling the handle opens the {obj}", "the {obj} opens along this direction"),
    "close": ("pushing the handle closes the {obj}", "the {obj} closes along this direction"),
    "pull": ("pulling the handle opens the {obj}",),
    "push": ("pushing the {obj} moves it the right way",),
    "turn_on": ("turning the knob this way switches the {obj} on",),
    "turn_off": ("turning the knob this way switches the {obj} off",),
}
_GENERIC_REASONS = ("this is the clear path to the {goal}", "this keeps the gripper on course for the {goal}",
                    "the gripper has to line up with the {goal}")


def _pick(rng: np.random.Generator, options: Sequence[str]) -> str:
    return options[int(rng.integers(len(options)))]


def _segments(labels: Sequence) -> list[tuple[int, int]]:
    """[start, end) runs of equal consecutive labels."""
    out, s = [], 0
    for t in range(1, len(labels) + 1):
        if t == len(labels) or labels[t] != labels[s]:
            out.append((s, t))
            s = t
    return out


class _Fmt(dict):
    def __missing__(self, key):  # unknown placeholder -> a neutral word, never a KeyError
        return "object"


def _view(facts: EpisodeFacts, p: np.ndarray) -> np.ndarray:
    return np.asarray(p, np.float64) @ np.asarray(facts.axes, np.float64).T


def _resolve_phase_objects(facts: EpisodeFacts, parsed: Sequence[Subtask]) -> tuple[list[int], list[int]]:
    names = facts.object_names
    objs, tgts = [], []
    last_obj = -1
    for k, st in enumerate(parsed):
        o = facts.phase_objects[k] if facts.phase_objects is not None else _match_name(st.obj, names)
        g = facts.phase_targets[k] if facts.phase_targets is not None else _match_name(st.target, names)
        o = -1 if o is None else int(o)
        g = -1 if g is None else int(g)
        if o < 0 and st.kind in ("lift", "carry", "lower", "place", "release", "retreat", "grasp",
                                 "grasp_handle", "release_handle"):
            o = last_obj
        if o >= 0:
            last_obj = o
        objs.append(o)
        tgts.append(g)
    # a phase without a destination borrows the next phase's (e.g. "lift" before "carry to X")
    for k in range(len(parsed) - 2, -1, -1):
        if tgts[k] < 0 and objs[k] == objs[k + 1]:
            tgts[k] = tgts[k + 1]
    for k in range(1, len(parsed)):
        if tgts[k] < 0 and objs[k] == objs[k - 1] and parsed[k].kind in ("release", "retreat", "place", "lower",
                                                                           "release_handle"):
            tgts[k] = tgts[k - 1]
    return objs, tgts


def scene_description(facts: EpisodeFacts, t: int) -> str:
    """Plain scene facts at step t (for the VLM prompts): where each object is w.r.t. the gripper."""
    g = _view(facts, facts.ee_pos[t])
    parts = []
    for i, name in enumerate(facts.object_names):
        rel = relation_phrase(_view(facts, facts.object_pos[t, i]) - g)
        parts.append(f"the {name} is {rel or 'at'} the gripper")
    state = "open" if facts.gripper_open[t] > 0.5 else "closed"
    return "; ".join(parts) + f"; the gripper is {state}."


def template_generator(facts: EpisodeFacts, moves: Sequence[str], prompts: Mapping[str, str],
                       rng: np.random.Generator) -> dict:
    """The built-in generator: plan, subtasks and grounded reasons from templates."""
    del prompts  # templates answer the same four questions without a language model
    T = facts.num_steps
    parsed = [parse_subtask(s) for s in facts.subtasks]
    if facts.phase_kinds is not None:
        parsed = [dataclasses.replace(p, kind=k) for p, k in zip(parsed, facts.phase_kinds)]
    objs, tgts = _resolve_phase_objects(facts, parsed)
    names = facts.object_names
    phase = np.asarray(facts.phase)
    gpos = _view(facts, facts.ee_pos)  # [T, 3]
    opos = _view(facts, facts.object_pos) if len(names) else np.zeros((T, 0, 3))  # [T, n, 3]

    def name_of(i: int, fallback: Optional[str]) -> str:
        return names[i] if i >= 0 else (fallback or "object")

    subtask_reason = [""] * T
    for s, e in _segments(phase.tolist()):
        k = int(phase[s])
        st = parsed[k]
        o, g = objs[k], tgts[k]
        fmt = _Fmt(obj=name_of(o, st.obj), target=name_of(g, st.target), subtask=st.text,
                   instruction=facts.instruction, instruction_lc=facts.instruction.lower().rstrip("."))
        if o >= 0:
            # where the object is: relative to the destination if there is one, else the gripper
            rel = None
            if g >= 0 and g != o:
                rel, ref_name = relation_phrase(opos[s, o] - opos[s, g], dims=(0, 1)), f"the {names[g]}"
            if rel is None:  # no destination, or at the same place (a handle and its drawer)
                rel, ref_name = relation_phrase(opos[s, o] - gpos[s], dims=(0, 1)), "the gripper"
            fmt["obj_rel"] = f"{rel} {ref_name}" if rel else f"right next to {ref_name}"
        else:
            fmt["obj_rel"] = "on the table"
        if g >= 0:
            src = opos[s, o] if o >= 0 else gpos[s]
            rel = relation_phrase(opos[s, g] - src, dims=(0, 1))
            fmt["target_rel"] = f"{rel} it" if rel else "right below it"
        else:
            fmt["target_rel"] = "close by"
        kind = st.kind
        if kind in ("carry", "lower", "place", "release") and g < 0 and st.target is None:
            kind = "other" if kind == "carry" else kind
        tmpl = _SUBTASK_TEMPLATES.get(kind, _SUBTASK_TEMPLATES["other"])
        if kind in ("reach",) and o < 0:
            tmpl = _SUBTASK_TEMPLATES["other"]
        text = _pick(rng, tmpl).format_map(fmt)
        for t in range(s, e):
            subtask_reason[t] = text

    move_reason = [""] * T
    seg_keys = [(int(phase[t]), moves[t]) for t in range(T)]
    for s, e in _segments(seg_keys):
        k, move = seg_keys[s]
        st = parsed[k]
        o, g = objs[k], tgts[k]
        fmt = _Fmt(obj=name_of(o, st.obj), target=name_of(g, st.target), subtask=st.text,
                   subtask_lc=st.text.lower())
        # the point this phase moves the gripper towards
        holding = st.kind in ("lift", "carry", "lower", "place", "release", "release_handle")
        goal = g if (holding and g >= 0) else o
        fmt["goal"] = name_of(goal, st.obj)
        if facts.success_step is not None and s >= facts.success_step and move == "stop":
            reason = _pick(rng, _STOP_REASONS["done"])
        elif move == "stop":
            reason = _pick(rng, _STOP_REASONS.get(st.kind, _STOP_REASONS["default"]))
        else:
            reason = _move_reason(move, goal, gpos[s], opos[s] if len(names) else None, st, rng, fmt)
        text = _pick(rng, _MOVE_REASON_FORMS).format(reason=reason.format_map(fmt), move=move)
        for t in range(s, e):
            move_reason[t] = text
    return {"plan": [p.text for p in parsed], "subtask": [parsed[int(k)].text for k in phase],
            "subtask_reason": subtask_reason, "move_reason": move_reason}


def _move_reason(move: str, goal: int, g: np.ndarray, opos: Optional[np.ndarray], st: Subtask,
                 rng: np.random.Generator, fmt: _Fmt) -> str:
    """Why this move: the goal's relation on the moved axes, else a phase-specific reason."""
    parts = move.split(", ")
    reasons = []
    if st.kind in _KIND_REASONS:  # moving a fixture: the motion follows the mechanism
        reasons.append(_pick(rng, _KIND_REASONS[st.kind]))
        parts = [p for p in parts if not p.startswith("move ")]
    if parts and parts[0].startswith("move "):
        words = parts[0].split(" ")[1:]
        moved = {}
        for w in words:
            for i, ws in enumerate(_XYZ_WORDS):
                if w in ws:
                    moved[i] = 1 if w == ws[1] else -1
        agree: dict[int, int] = {}
        if goal >= 0 and opos is not None:
            d = opos[goal] - g  # an axis agrees when the goal lies that way by at least REL_MIN
            agree = {i: sgn for i, sgn in moved.items() if sgn * d[i] >= REL_MIN}
        if agree:
            delta = np.zeros(3)
            for i, sgn in agree.items():
                delta[i] = sgn
            words_rel = " and ".join(_REL_WORDS[i][(sgn + 1) // 2]
                                     for i, sgn in sorted(agree.items(), key=lambda kv: (kv[0] != 1, kv[0])))
            reasons.append(f"the {{goal}} is {words_rel} the gripper")
        rest = {i: sgn for i, sgn in moved.items() if i not in agree}
        if rest:
            if rest.get(2) == 1:
                reasons.append(_pick(rng, _UP_REASONS) if st.kind in ("lift", "carry", "pick") else
                               "the gripper should rise away from the {obj}" if st.kind in ("retreat", "release", "done")
                               else _pick(rng, _UP_REASONS[1:]))
            elif rest.get(2) == -1:
                reasons.append(_pick(rng, _DOWN_REASONS))
            elif not agree:
                reasons.append(_pick(rng, _GENERIC_REASONS))
    for p in parts:
        if p in _TILT_WORDS or p in _ROTATE_WORDS:
            reasons.append(_pick(rng, _ROT_REASONS))
            break
    for p in parts:
        if p == "close gripper":
            reasons.append(_pick(rng, _GRIPPER_REASONS["close"]))
        elif p == "open gripper":
            opts = (_GRIPPER_REASONS["open"][:2] if st.kind in ("carry", "release", "place", "lower") else
                    ("the {obj} is where the task wants it",) if st.kind in ("release_handle", "open", "close",
                                                                            "turn_on", "turn_off") else
                    _GRIPPER_REASONS["open"][2:])
            reasons.append(_pick(rng, opts))
    if not reasons:
        reasons.append(_pick(rng, _GENERIC_REASONS))
    return " and ".join(dict.fromkeys(reasons))


# --------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------


def _bboxes(facts: EpisodeFacts, t: int) -> tuple[tuple[str, tuple[int, int, int, int]], ...]:
    out = []
    for i, name in enumerate(facts.object_names):
        if bool(facts.visible[t, i]):
            b = facts.boxes[t, i]
            out.append((name, (int(b[0]), int(b[1]), int(b[2]), int(b[3]))))
    return tuple(out)


def _gripper(facts: EpisodeFacts, t: int) -> Optional[tuple[int, int]]:
    x, y = (int(v) for v in facts.gripper_px[t])
    return None if x < 0 or y < 0 else (x, y)


def annotate_episode(facts: EpisodeFacts, rng: np.random.Generator,
                     generator: Optional[ReasoningGenerator] = None, rule: MoveRule = MOVE_RULE,
                     prompts: Mapping[str, str] = PROMPTS) -> list[ReasoningRecord]:
    """One ReasoningRecord per step of the episode (see the module docstring)."""
    T = facts.num_steps
    moves = move_label(move_states(facts.ee_pos, facts.ee_rot, facts.gripper_open, facts.axes), rule)
    base = template_generator(facts, moves, prompts, rng)
    if generator is not None:
        user = generator(facts, moves, prompts, rng) or {}
        if not isinstance(user, Mapping):
            raise TypeError(f"reasoning generator must return a dict, got {type(user).__name__}")
        for k, v in user.items():
            if k not in base:
                raise ValueError(f"reasoning generator returned unknown key {k!r}; valid: {', '.join(base)}")
            if k != "plan" and len(v) != T:
                raise ValueError(f"reasoning generator's {k!r} has {len(v)} entries, the episode has {T} steps")
            base[k] = [str(x) for x in v]
    plan = tuple(base["plan"])
    return [ReasoningRecord(plan=plan, subtask_reason=base["subtask_reason"][t], subtask=base["subtask"][t],
                            move_reason=base["move_reason"][t], move=moves[t], gripper=_gripper(facts, t),
                            bboxes=_bboxes(facts, t))
            for t in range(T)]
