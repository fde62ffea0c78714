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

The facts and ECoT's words (moves, names, relations, subtasks) are `data.facts`; the
built-in templates are `data.templates`.
"""

from __future__ import annotations

import importlib
from typing import Callable, Mapping, Optional, Sequence

import numpy as np

from ecot_jax.data.facts import (ECOT_BRIDGE_RULE, MOVE_PRIMITIVES, MOVE_RULE, EpisodeFacts, MoveRule,  # noqa: F401
                                 Subtask, describe_move, display_names, is_move_label, move_label, move_states,
                                 move_vectors, natural_name, parse_subtask, relation_axes, relation_phrase)
from ecot_jax.data.schema import ReasoningRecord
from ecot_jax.data.templates import scene_description, template_generator  # noqa: F401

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
