"""The built-in reasoning generator: SUBTASK REASONING and MOVE REASONING from templates,
several phrasings per situation picked by the seeded rng (once per subtask segment and once
per run of equal moves, so that a reason does not flicker step to step), filled with spatial
relations computed from positions in the camera's view (`data.facts`)."""

from __future__ import annotations

import dataclasses
from typing import Mapping, Optional, Sequence

import numpy as np

from ecot_jax.data.facts import (EpisodeFacts, REL_MIN, Subtask, REL_WORDS, ROTATE_WORDS, TILT_WORDS, XYZ_WORDS,
                                 match_name, parse_subtask, relation_phrase)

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
        o = facts.phase_objects[k] if facts.phase_objects is not None else match_name(st.obj, names)
        g = facts.phase_targets[k] if facts.phase_targets is not None else match_name(st.target, names)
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
            for i, ws in enumerate(XYZ_WORDS):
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
            words_rel = " and ".join(REL_WORDS[i][(sgn + 1) // 2]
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
        if p in TILT_WORDS or p in ROTATE_WORDS:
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
