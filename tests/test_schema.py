"""Reasoning records: string, storage and JSON round trips on tricky values; clear errors."""

import json
import random

import numpy as np
import pytest

from ecot_jax.data import schema
from ecot_jax.data.schema import ReasoningRecord

TRICKY = [
    "move to the black bowl",
    "grasp the 'black' bowl, then: [lift] it",
    'say "hi", {ok}',
    "a } VISIBLE OBJECTS: { b",
    "plan with SUBTASK: inside a literal",
    "comma, colon: quote' dquote\" bracket] brace}",
    "",
    "unicode café – ✓",
    "back\\slash and @ at",
]
TEXTS = [
    "The bowl is left of the plate, so: grasp it [now].",
    'It says "open", {not} closed',
    "thus the robot should move: left, then down",
    "",
    " leading and trailing ",
    "x@y@z",
    "ends with a colon:",
    "lower-case move: and subtask: are fine",
]


def _random_record(rng: random.Random, with_task=None, with_gripper=None) -> ReasoningRecord:
    n_plan = rng.randint(0, 4)
    n_obj = rng.randint(0, 4)
    names = rng.sample(TRICKY + ["akita black bowl 1", "plate 2", "wine bottle"], n_obj)
    task = rng.choice(TEXTS) if (with_task if with_task is not None else rng.random() < 0.3) else None
    has_g = with_gripper if with_gripper is not None else rng.random() < 0.8
    return ReasoningRecord(
        plan=tuple(rng.choice(TRICKY) for _ in range(n_plan)),
        subtask_reason=rng.choice(TEXTS), subtask=rng.choice(TEXTS),
        move_reason=rng.choice(TEXTS), move=rng.choice(["move left", "stop", "move up, close gripper", ""]),
        gripper=(rng.randint(-5, 300), rng.randint(0, 300)) if has_g else None,
        bboxes=tuple((n, tuple(rng.randint(0, 255) for _ in range(4))) for n in names),
        task=task)


def test_render_matches_libero_example():
    r = ReasoningRecord(plan=("move to the black bowl", "grasp the black bowl"),
                        subtask_reason="The bowl is not grasped yet.", subtask="grasp the black bowl",
                        move_reason="The gripper is above the bowl, thus the robot should move down.",
                        move="move down", gripper=(131, 104),
                        bboxes=(("akita black bowl 1", (147, 70, 176, 104)),))
    s = schema.render(r)
    assert s == ("PLAN: {'0': 'move to the black bowl', '1': 'grasp the black bowl'} "
                 "VISIBLE OBJECTS: {'akita black bowl 1': [[147, 70], [176, 104]]} "
                 "SUBTASK REASONING: The bowl is not grasped yet. SUBTASK: grasp the black bowl "
                 "MOVE REASONING: The gripper is above the bowl, thus the robot should move down. "
                 "MOVE: move down GRIPPER POSITION: [131, 104]")
    assert [t for t, _ in schema.segments(r)] == list(schema.TAGS)
    assert schema.to_storage(r).startswith("PLAN:@{'0': 'move to the black bowl'")
    task_r = ReasoningRecord(**{**r.__dict__, "task": "put the bowl away"})
    assert schema.render(task_r).startswith("TASK: put the bowl away PLAN: {")


def test_round_trips_random_tricky_records():
    rng = random.Random(0)
    for _ in range(400):
        r = _random_record(rng)
        s = schema.render(r)
        assert schema.parse(s) == r
        assert schema.render(schema.parse(s)) == s
        st = schema.to_storage(r)
        assert schema.from_storage(st) == r
        assert schema.to_storage(schema.from_storage(st)) == st
        j = json.loads(json.dumps(schema.to_libero_json(r)))
        assert schema.from_libero_json(j) == r
        segs = schema.segments(r)
        assert " ".join(t for _, t in segs) == s
        # Every in-order subset of the segments is a valid string whose pairs are those segments.
        keep = sorted(rng.sample(range(len(segs)), rng.randint(1, len(segs))))
        sub = " ".join(segs[i][1] for i in keep)
        pairs = schema.parse_pairs(sub)
        assert [f"{t} {v}" for t, v in pairs] == [segs[i][1] for i in keep]


def test_normalises_numpy_and_json_forms():
    r1 = ReasoningRecord(plan=["a", "b"], subtask_reason="r", subtask="s", move_reason="mr", move="m",
                         gripper=np.array([3, 4]), bboxes={"cup": [[np.int64(1), 2], [3, 4.0]]})
    r2 = ReasoningRecord(plan=("a", "b"), subtask_reason="r", subtask="s", move_reason="mr", move="m",
                         gripper=(3, 4), bboxes=(("cup", (1, 2, 3, 4)),))
    assert r1 == r2 and type(r1.gripper[0]) is int
    assert "np." not in schema.render(r1)


def test_from_libero_json_aliases_and_plan_order():
    d = {"plan": {"1": "second", "0": "first"}, "subtask": "s", "subtask_reasoning": "sr",
         "movement": "move left", "movement_reasoning": "mr",
         "objects": {"bowl": [[1, 2], [3, 4]]}, "gripper": [5, 6]}
    r = schema.from_libero_json(d)
    assert r.plan == ("first", "second") and r.bboxes == (("bowl", (1, 2, 3, 4)),) and r.gripper == (5, 6)
    with pytest.raises(ValueError, match="movement_reasoning"):
        schema.from_libero_json({k: v for k, v in d.items() if k != "movement_reasoning"})


def test_from_bridge_json():
    step = {"task": "Place the watermelon on the towel.", "plan": "1. Move to the watermelon 2. Grasp it",
            "subtask": "Grasp the watermelon.", "subtask_reason": "It is not grasped.",
            "move_reason": "The gripper is above it, thus it should move down.", "move": "move down"}
    feats = {"gripper_position": [[10, 20], [131.4, 104.6]],
             "bboxes": [[], [[0.9, "a cup", [1, 2, 3, 4]], [0.8, "a cup", [5.2, 6, 7, 8]]]],
             "move_primitive": ["stop", "move down"]}
    r = schema.from_bridge_json(step, feats, 1)
    assert r.task == "Place the watermelon on the towel."
    assert r.plan == ("Move to the watermelon", "Grasp it")
    assert r.gripper == (131, 105)
    assert r.bboxes == (("a cup", (1, 2, 3, 4)), ("a cup 2", (5, 6, 7, 8)))
    assert schema._unique_names(["cup", "cup", "cup 2"]) == ["cup", "cup 3", "cup 2"]  # given names stay
    assert schema.parse(schema.render(r)) == r
    no_move = {k: v for k, v in step.items() if k != "move"}
    assert schema.from_bridge_json(no_move, feats, 0).move == "stop"
    assert schema.from_bridge_json(step, {}, 3).gripper is None


@pytest.mark.parametrize("text,match", [
    ("", "expected a tag header"),
    ("hello PLAN: {}", "expected a tag header"),
    ("PLAN: [1, 2] VISIBLE OBJECTS: {}", "not a Python dict"),
    ("PLAN: {'0': 'a'} VISIBLE OBJECTS: {} SUBTASK REASONING: r SUBTASK: s MOVE REASONING: m MOVE: x "
     "GRIPPER POSITION: [1, 2, 3]", r"not \[x, y\]"),
    ("PLAN: {'0': 'a'} VISIBLE OBJECTS: {} SUBTASK REASONING: r MOVE REASONING: m MOVE: x", "missing tag"),
    ("SUBTASK: s PLAN: {}", "out of order"),
    ("PLAN: {'1': 'a'} VISIBLE OBJECTS: {} SUBTASK REASONING: r SUBTASK: s MOVE REASONING: m MOVE: x",
     "PLAN keys"),
    ("PLAN: {} VISIBLE OBJECTS: {'a': [1, 2, 3, 4]} SUBTASK REASONING: r SUBTASK: s MOVE REASONING: m MOVE: x",
     "VISIBLE OBJECTS entries"),
])
def test_malformed_strings_raise(text, match):
    with pytest.raises(ValueError, match=match):
        schema.parse(text)


def test_bad_records_raise():
    base = dict(plan=("a",), subtask_reason="r", subtask="s", move_reason="m", move="x", gripper=None)
    with pytest.raises(ValueError, match="duplicate object name"):
        ReasoningRecord(**base, bboxes=(("cup", (1, 2, 3, 4)), ("cup", (1, 2, 3, 4))))
    with pytest.raises(ValueError, match="integer pixel"):
        ReasoningRecord(**{**base, "gripper": (1.5, 2)})
    with pytest.raises(ValueError, match="plan"):
        ReasoningRecord(**{**base, "plan": "a single string"})
    # a header inside a value is refused when the record is made (not later, when it is rendered)
    for field_, value in (("subtask_reason", "then MOVE: left"), ("move", "left PLAN: x")):
        with pytest.raises(ValueError, match="tag header"):
            ReasoningRecord(**{**base, field_: value})
    # the JSON layouts take strings only: null or a list is not stored as 'None' or "['a']"
    d = {"plan": "", "subtask": "s", "subtask_reasoning": "r", "movement": "move left", "movement_reasoning": "m"}
    for key, bad in (("subtask", None), ("movement", ["move", "left"]), ("movement_reasoning", 3)):
        with pytest.raises(ValueError, match=f"{key} must be a string"):
            schema.from_libero_json({**d, key: bad})


def test_libero_json_rounds_coordinates_and_takes_either_key():
    d = {"plan": "", "subtask": "s", "subtask_reasoning": "r", "movement": "move left", "movement_reasoning": "m",
         "bboxes": None, "objects": {"bowl": [[1.4, 2.6], [8, 9.5]]}, "gripper_position": None, "gripper": [20.5, 25.4]}
    r = schema.from_libero_json(d)
    assert r.plan == () and dict(r.bboxes) == {"bowl": (1, 3, 8, 10)} and r.gripper == (20, 25)


def test_parse_any_reads_ecot_bridge_and_storage_strings():
    bridge = ("TASK: Place the watermelon on the towel. PLAN: Move to the watermelon, grasp it. VISIBLE OBJECTS: "
              "a watermelon [112, 96, 150, 131], a blue towel [38, 140, 120, 200] SUBTASK REASONING: Not grasped. "
              "SUBTASK: Grasp the watermelon. MOVE REASONING: It is below. MOVE: move down, close gripper "
              "GRIPPER POSITION: [131, 104, 131, 107, 130, 110, 130, 112, 129, 113]")
    r = schema.parse_any(bridge)
    assert r.task == "Place the watermelon on the towel." and r.plan == ("Move to the watermelon, grasp it.",)
    assert dict(r.bboxes) == {"a watermelon": (112, 96, 150, 131), "a blue towel": (38, 140, 120, 200)}
    assert r.gripper == (131, 104) and r.move == "move down, close gripper"
    rec = schema.ReasoningRecord(plan=("a", "b"), subtask_reason="x, y", subtask="s", move_reason="m",
                                 move="move left", gripper=(3, 4), bboxes=(("bowl", (1, 2, 3, 4)),))
    assert schema.parse_any(schema.render(rec)) == rec and schema.parse_any(schema.to_storage(rec)) == rec
    with pytest.raises(ValueError, match="none of the known forms"):
        schema.parse_any("PLAN: half a string")
