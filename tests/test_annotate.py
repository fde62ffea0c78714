"""Unit tests of the reasoning annotator on synthetic state sequences (no simulator)."""

import numpy as np
import pytest

from ecot_jax.data import annotate as A
from ecot_jax.data import facts as F
from ecot_jax.data import schema


def _line(T, step):
    """States [T, 7] moving by `step` (7,) per control step."""
    return np.cumsum(np.tile(np.asarray(step, np.float64), (T, 1)), 0)


@pytest.mark.parametrize("step,label", [
    ((0.01, 0, 0, 0, 0, 0, 0), "move forward"),
    ((-0.01, 0, 0, 0, 0, 0, 0), "move backward"),
    ((0, 0.01, 0, 0, 0, 0, 0), "move left"),
    ((0, -0.01, 0, 0, 0, 0, 0), "move right"),
    ((0, 0, 0.01, 0, 0, 0, 0), "move up"),
    ((0, 0, -0.01, 0, 0, 0, 0), "move down"),
    ((0.008, 0.008, 0, 0, 0, 0, 0), "move forward left"),
    ((0.01, 0.01, -0.01, 0, 0, 0, 0), "move forward left down"),
    ((0, -0.006, -0.008, 0, 0, 0, 0), "move right down"),
    ((0, 0, 0, 0.05, 0, 0, 0), "tilt up"),
    ((0, 0, 0, 0, -0.05, 0, 0), "tilt down"),  # pitch is used when roll is 0
    ((0, 0, 0, 0, 0, 0.05, 0), "rotate counterclockwise"),
    ((0, 0, 0, 0, 0, -0.05, 0), "rotate clockwise"),
    ((0, 0, 0, 0, 0, 0, 0.1), "open gripper"),
    ((0, 0, 0, 0, 0, 0, -0.1), "close gripper"),
    ((0, 0, 0.01, -0.05, 0, -0.05, 0.1), "move up, tilt down, rotate clockwise, open gripper"),
    ((0.001, -0.001, 0.001, 0.01, 0.0, 0.01, 0.01), "stop"),
])
def test_move_label_known_motions(step, label):
    labels = F.move_label(_line(12, step))
    assert labels[:8] == [label] * 8
    assert all(F.is_move_label(x) for x in labels)


def test_move_label_rule_details():
    # the cap rescales a large xyz move so a small component falls below the threshold
    s = _line(10, (0.05, 0.0, 0.005, 0, 0, 0, 0))  # 3 steps: d = (0.15, 0, 0.015); capped -> (0.0273.., 0, 0.0027)
    assert F.move_label(s)[0] == "move forward"
    # without the cap the z component (0.015 > 0.01) would count
    assert F.move_label(s, F.MoveRule(xyz_cap=10.0))[0] == "move forward up"
    # a fast equal diagonal: ECoT's cap (3 x threshold) rescales every axis to exactly the
    # threshold, so strict '>' labels it "stop"; our cap (4 x threshold) keeps all three axes
    s = _line(10, (0.02, 0.02, -0.02, 0, 0, 0, 0))
    assert F.move_label(s)[0] == "move forward left down"
    assert F.move_label(s * 3, F.ECOT_BRIDGE_RULE)[0] == "stop"
    # last step copies the previous label; windows near the end are truncated
    s = np.zeros((6, 7))
    s[5, 1] = 0.05  # a jump at the last step only
    labels = F.move_label(s)
    assert labels[2] == "move left" and labels[4] == "move left" and labels[5] == labels[4]
    # angle wrapping: yaw going from +pi-0.05 to -pi+0.05 is +0.1 per step (counterclockwise)
    s = np.zeros((5, 7))
    s[:, 5] = np.array([np.pi - 0.05, -np.pi + 0.05, -np.pi + 0.15, -np.pi + 0.25, -np.pi + 0.35])
    assert F.move_label(s)[0] == "rotate counterclockwise"
    # ECoT's Bridge constants are available and stricter for our small motions
    assert F.move_label(_line(10, (0.005, 0, 0, 0, 0, 0, 0)), F.ECOT_BRIDGE_RULE)[0] == "stop"
    assert F.move_label(np.zeros((1, 7))) == ["stop"]
    with pytest.raises(ValueError, match=r"\[T, 7\]"):
        F.move_label(np.zeros((4, 6)))


def test_move_vocabulary():
    assert F.is_move_label("move forward left down")
    assert F.is_move_label("tilt up, close gripper")
    assert not F.is_move_label("move left forward")  # ECoT's axis order
    assert not F.is_move_label("close gripper, move up")
    assert not F.is_move_label("move sideways")
    assert not F.is_move_label(", tilt up")
    # every label the rule can produce is in the vocabulary
    rng = np.random.default_rng(0)
    for _ in range(200):
        v = rng.integers(-1, 2, size=7)
        lab = F.describe_move(v)
        assert F.is_move_label(lab), lab
        words = lab.replace(", ", " ").split(" ")
        assert all(w in " ".join(A.MOVE_PRIMITIVES).split(" ") for w in words)


def test_names_and_relations():
    assert F.natural_name("akita_black_bowl_1") == "akita black bowl"
    assert F.natural_name("plate") == "plate"
    assert F.display_names(["black_bowl_1", "black_bowl_2", "plate"]) == ("black bowl 1", "black bowl 2", "plate")
    assert F.relation_phrase(np.array([0.0, 0.1, 0.0])) == "to the left of"
    assert F.relation_phrase(np.array([0.0, -0.1, 0.0])) == "to the right of"
    assert F.relation_phrase(np.array([0.1, 0.0, 0.0])) == "behind"
    assert F.relation_phrase(np.array([-0.1, 0.0, 0.0])) == "in front of"
    assert F.relation_phrase(np.array([0.0, 0.1, -0.08])) == "to the left of and below"
    assert F.relation_phrase(np.array([0.005, 0.0, 0.0])) is None


def test_parse_subtask():
    st = F.parse_subtask("move to the black bowl")
    assert (st.kind, st.obj, st.target) == ("reach", "black bowl", None)
    st = F.parse_subtask("move the black bowl to the plate")
    assert (st.kind, st.obj, st.target) == ("carry", "black bowl", "plate")
    st = F.parse_subtask("place the black bowl on the plate")
    assert (st.kind, st.obj, st.target) == ("place", "black bowl", "plate")
    assert F.parse_subtask("grasp the black bowl").kind == "grasp"
    assert F.parse_subtask("release the black bowl").kind == "release"
    assert F.parse_subtask("open the top drawer").obj == "top drawer"


def _synthetic_episode(T=40):
    """Gripper goes left to a bowl, descends, closes, lifts, carries right to a plate, opens."""
    names = ("black bowl", "plate")
    bowl0 = np.array([0.0, 0.2, 0.0])
    plate = np.array([0.0, -0.2, 0.0])
    ee = np.zeros((T, 3))
    grip = np.ones(T)
    phase = np.zeros(T, np.int64)
    ee[0] = (0.0, 0.0, 0.2)
    pos = np.zeros((T, 2, 3))
    bowl = bowl0.copy()
    for t in range(1, T):
        p = ee[t - 1].copy()
        if t < 10:  # move to the bowl: left
            p[1] += 0.02
            phase[t] = 0
        elif t < 15:  # down
            p[2] -= 0.04
            phase[t] = 0
        elif t < 19:  # grasp
            grip[t] = max(0.0, grip[t - 1] - 0.3)
            phase[t] = 1
        elif t < 30:  # carry: right
            p[1] -= 0.04
            grip[t] = 0.0
            phase[t] = 2
        else:  # release
            grip[t] = min(1.0, grip[t - 1] + 0.3)
            phase[t] = 3
        ee[t] = p
    for t in range(T):
        if 19 <= t < 30:
            bowl = ee[t].copy()
        pos[t, 0] = bowl
        pos[t, 1] = plate
    grip[:19] = np.where(np.arange(19) < 15, 1.0, grip[:19])
    boxes = np.tile(np.array([[10, 10, 20, 20], [30, 30, 50, 40]]), (T, 1, 1))
    visible = np.ones((T, 2), bool)
    visible[:, 1] = np.arange(T) % 2 == 0
    gpx = np.tile(np.array([32, 32]), (T, 1))
    gpx[3] = (-1, -1)
    return F.EpisodeFacts(
        instruction="put the black bowl on the plate", task="put_bowl_on_plate",
        subtasks=("move to the black bowl", "grasp the black bowl", "move the black bowl to the plate",
                  "release the black bowl"),
        phase=phase, ee_pos=ee, gripper_open=grip, object_names=names, object_pos=pos, boxes=boxes,
        visible=visible, gripper_px=gpx, axes=np.eye(3))


def test_annotate_episode_grounded():
    facts = _synthetic_episode()
    recs = A.annotate_episode(facts, np.random.default_rng(0))
    assert len(recs) == facts.num_steps
    for t, r in enumerate(recs):
        assert isinstance(r, schema.ReasoningRecord)
        assert r.plan == facts.subtasks
        assert r.subtask == facts.subtasks[facts.phase[t]]
        assert F.is_move_label(r.move)
        assert r.move_reason.endswith(f", thus the robot should {r.move}")
        assert r.subtask_reason
        assert schema.parse(schema.render(r)) == r
    # moving left towards the bowl: the reason names the bowl's relation to the gripper
    assert recs[2].move == "move left"
    assert "the black bowl is to the left of the gripper" in recs[2].move_reason
    assert recs[11].move == "move down"
    assert "below" in recs[11].move_reason or "above the black bowl" in recs[11].move_reason
    assert "close gripper" in recs[15].move
    assert recs[22].move == "move right"
    assert "the plate is to the right of the gripper" in recs[22].move_reason
    assert "open gripper" in recs[30].move
    # subtask reasoning is grounded: bowl left of the plate while reaching; plate right of the bowl while carrying
    assert "to the left of the plate" in recs[0].subtask_reason
    assert "to the right of" in recs[22].subtask_reason and "plate" in recs[22].subtask_reason
    # boxes only for visible objects; gripper None where not visible
    assert [n for n, _ in recs[0].bboxes] == ["black bowl", "plate"]
    assert [n for n, _ in recs[1].bboxes] == ["black bowl"]
    assert recs[3].gripper is None and recs[4].gripper == (32, 32)


def test_annotate_seeded_variation_and_determinism():
    facts = _synthetic_episode()
    a = A.annotate_episode(facts, np.random.default_rng(1))
    b = A.annotate_episode(facts, np.random.default_rng(1))
    assert a == b
    texts = {tuple(r.subtask_reason for r in A.annotate_episode(facts, np.random.default_rng(s))) for s in range(8)}
    assert len(texts) > 1  # several phrasings
    # a reason is stable within a subtask segment
    assert len({r.subtask_reason for r in a[19:30]}) == 1


def _my_generator(facts, moves, prompts, rng):
    assert set(prompts) == {"plan", "breakdown", "subtask_reason", "move_reason"}
    prompt = prompts["plan"].format(instruction=facts.instruction, objects=", ".join(facts.object_names))
    assert facts.instruction in prompt
    return {"move_reason": [f"custom, thus the robot should {m}" for m in moves]}


def test_generator_hook():
    facts = _synthetic_episode()
    gen = A.load_generator("tests.test_annotate:_my_generator")
    recs = A.annotate_episode(facts, np.random.default_rng(0), generator=gen)
    assert all(r.move_reason == f"custom, thus the robot should {r.move}" for r in recs)
    assert recs[0].subtask_reason  # the rest is still from the templates
    assert A.load_generator(None) is None
    with pytest.raises(ValueError, match="module:function"):
        A.load_generator("nocolon")
    with pytest.raises(ValueError, match="cannot import"):
        A.load_generator("no_such_module_xyz:f")
    with pytest.raises(ValueError, match="has 1 entries"):
        A.annotate_episode(facts, np.random.default_rng(0), generator=lambda *a: {"subtask": ["x"]})


def test_facts_validation():
    facts = _synthetic_episode()
    import dataclasses
    with pytest.raises(ValueError, match="boxes"):
        dataclasses.replace(facts, boxes=facts.boxes[:, :1])
    with pytest.raises(ValueError, match="phase"):
        dataclasses.replace(facts, phase=facts.phase + 10)


def test_fixture_phases_with_kinds():
    """A drawer task: reach the handle, grasp it, pull (move backward), release; kinds given."""
    T = 30
    ee = np.zeros((T, 3))
    ee[:, 2] = 0.1
    grip = np.ones(T)
    phase = np.zeros(T, np.int64)
    for t in range(1, T):
        ee[t] = ee[t - 1]
        if t < 8:
            ee[t, 1] += 0.02
        elif t < 12:
            phase[t] = 1
            grip[t] = max(0.0, grip[t - 1] - 0.3)
        elif t < 24:
            phase[t] = 2
            grip[t] = 0.0
            ee[t, 0] -= 0.02  # pulled towards the camera
        else:
            phase[t] = 3
            grip[t] = min(1.0, grip[t - 1] + 0.3)
    handle = np.tile(np.array([0.0, 0.16, 0.1]), (T, 1))
    handle[12:, 0] = ee[12:, 0]
    pos = np.stack([handle, handle, np.tile(np.array([0.1, 0.3, 0.0]), (T, 1))], 1)
    facts = F.EpisodeFacts(
        instruction="open the top drawer of the cabinet", task="open_drawer",
        subtasks=("move to the handle of the top drawer of the cabinet", "grasp the handle of the top drawer of the cabinet",
                  "pull the top drawer of the cabinet open", "release the handle"),
        phase=phase, ee_pos=ee, gripper_open=grip,
        object_names=("top drawer of the cabinet", "handle of the top drawer of the cabinet", "cabinet"),
        object_pos=pos, boxes=np.tile(np.array([[0, 0, 0, 0], [0, 0, 0, 0], [5, 5, 30, 30]]), (T, 1, 1)),
        visible=np.tile(np.array([False, False, True]), (T, 1)), gripper_px=np.full((T, 2), 10), axes=np.eye(3),
        phase_objects=(1, 1, 0, 1), phase_targets=(0, 0, -1, 0),
        phase_kinds=("reach_handle", "grasp_handle", "open", "release_handle"))
    recs = A.annotate_episode(facts, np.random.default_rng(0))
    assert recs[2].move == "move left" and "handle of the top drawer of the cabinet is to the left" in recs[2].move_reason
    assert recs[15].move == "move backward"
    assert "top drawer of the cabinet" in recs[15].move_reason  # the mechanism explains the pull
    assert [n for n, _ in recs[0].bboxes] == ["cabinet"]  # parts are never boxed
    for r in recs:
        assert r.move_reason.endswith(f", thus the robot should {r.move}")
        assert "{" not in r.move_reason and "{" not in r.subtask_reason
        assert schema.parse(schema.render(r)) == r
