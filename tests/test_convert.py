"""RLDS import/export through TFDS, joined with Bridge- and LIBERO-layout ECoT annotation files."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ecot_jax.errors import UserError
from ecot_jax.data import convert, schema
from ecot_jax.data.store import DatasetWriter, open_dataset

H = W = 16
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_convert_imports_without_tensorflow(monkeypatch):
    code = ("import sys, ecot_jax.data.convert, ecot_jax.data.store, ecot_jax.data.loader; "
            "assert 'tensorflow' not in sys.modules, 'tensorflow imported at module import'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       env=dict(os.environ, PYTHONPATH=ROOT))
    assert r.returncode == 0, r.stderr
    monkeypatch.setitem(sys.modules, "tensorflow", None)  # `import tensorflow` now fails
    with pytest.raises(UserError, match=r"pip install 'ecot_jax\[rlds\]'"):
        convert._tf()


def test_detect_layout():
    assert convert.detect_layout({"f": {"0": {"reasoning": {}, "features": {}}}}) == "bridge"
    assert convert.detect_layout({"f": {"0": {"3": {"plan": {"0": "a"}, "subtask": "s"}}}}) == "libero"
    with pytest.raises(UserError, match="cannot tell the layout"):
        convert.detect_layout({"f": {"0": {"what": 1}}})
    with pytest.raises(UserError, match="non-empty"):
        convert.detect_layout([])


def _tfds():
    pytest.importorskip("tensorflow", reason="RLDS import/export needs tensorflow (the 'rlds' extra)")
    return pytest.importorskip("tensorflow_datasets")

LIBERO_EPS = [("/old/machine/libero_90/KITCHEN_SCENE1_put_the_bowl_on_the_plate_demo.hdf5", 0, 5),
              ("/old/machine/libero_90/KITCHEN_SCENE1_put_the_bowl_on_the_plate_demo.hdf5", 1, 4),
              ("/old/machine/libero_90/LIVING_ROOM_pick_the_cup_demo.hdf5", 0, 6)]
BRIDGE_EPS = [("/bridge/raw/traj_a", 7, 4), ("/bridge/raw/traj_b", 3, 5)]


def _write_rlds(data_dir, name, eps, bridge: bool, seed: int, reasoning=None, zero_first=False):
    """A tiny RLDS dataset in LIBERO's (or Bridge's) field layout, written with TFDS; returns arrays.
    `reasoning(k, i)` -> a step's `reasoning` text field; `zero_first`: step 0's action is zero."""
    tfds = _tfds()
    f = tfds.features
    img_key, sdim = ("image_0", 7) if bridge else ("image", 8)
    meta_spec = {"file_path": f.Text()}
    meta_spec["episode_id" if bridge else "demo_id"] = f.Scalar(dtype=np.int64)
    step_spec = {"observation": f.FeaturesDict({img_key: f.Image(shape=(H, W, 3), dtype=np.uint8),
                                                "state": f.Tensor(shape=(sdim,), dtype=np.float32)}),
                 "action": f.Tensor(shape=(7,), dtype=np.float32), "language_instruction": f.Text(),
                 "is_first": f.Scalar(dtype=np.bool_), "is_last": f.Scalar(dtype=np.bool_),
                 "reward": f.Scalar(dtype=np.float32)}
    if reasoning is not None:
        step_spec["reasoning"] = f.Text()
    features = f.FeaturesDict({"steps": f.Dataset(step_spec), "episode_metadata": f.FeaturesDict(meta_spec)})
    rng = np.random.default_rng(seed)
    truth, examples = [], []
    for k, (fp, ep_id, t) in enumerate(eps):
        images = rng.integers(0, 256, (t, H, W, 3), dtype=np.uint8)
        actions = rng.uniform(-1, 1, (t, 7)).astype(np.float32)
        if zero_first:
            actions[0] = 0.0
        state = rng.standard_normal((t, sdim)).astype(np.float32)
        instr = f"instruction {k}"
        truth.append(dict(images=images, actions=actions, state=state, instruction=instr, file_path=fp, ep_id=ep_id))
        steps = [{"observation": {img_key: images[i], "state": state[i]}, "action": actions[i],
                  "language_instruction": instr, "is_first": i == 0, "is_last": i == t - 1,
                  "reward": float(i == t - 1), **({"reasoning": reasoning(k, i)} if reasoning else {})}
                 for i in range(t)]
        meta = {"file_path": fp, ("episode_id" if bridge else "demo_id"): ep_id}
        examples.append((str(k), {"steps": steps, "episode_metadata": meta}))
    tfds.dataset_builders.store_as_tfds_dataset(name=name, version="1.0.0", features=features,
                                                split_datasets={"train": examples}, data_dir=data_dir,
                                                disable_shuffling=True)
    return truth


@pytest.fixture(scope="module")
def rlds(tmp_path_factory):
    root = tmp_path_factory.mktemp("rlds")
    libero = _write_rlds(str(root / "libero"), "libero_toy", LIBERO_EPS, bridge=False, seed=0)
    bridge = _write_rlds(str(root / "bridge"), "bridge_toy", BRIDGE_EPS, bridge=True, seed=1)
    return root, libero, bridge


def _libero_entry(t):
    return {"plan": {"0": "move to the bowl", "1": "grasp the bowl"}, "subtask": "grasp the bowl",
            "subtask_reasoning": f"the gripper is above the bowl ({t})", "movement": "move down",
            "movement_reasoning": "the bowl is below", "bboxes": {"akita black bowl 1": [[1, 2], [8, 9]]},
            "gripper_position": [t, 2 * t]}


def _check_arrays(ds, truth, proprio_dim):
    assert ds.num_episodes == len(truth)
    for e, tr in enumerate(truth):
        s, t = ds.episode_bounds[e]
        np.testing.assert_array_equal(np.asarray(ds.images[s:t]), tr["images"])
        np.testing.assert_array_equal(ds.actions[s:t], tr["actions"])
        np.testing.assert_array_equal(ds.proprio[s:t, :proprio_dim], tr["state"])
        np.testing.assert_array_equal(ds.proprio[s:t, proprio_dim:], 0)
        ep = ds.episodes[e]
        assert ep["instruction"] == tr["instruction"] and ep["file_path"] == tr["file_path"]
        assert ep["demo_id"] == tr["ep_id"]


def test_import_libero_with_libero_annotations(rlds, tmp_path):
    root, truth, _ = rlds
    # keyed by another machine's directory: joined on the base name; demo 1 and episode 2 partly annotated
    fp_a = "/home/someone/data/KITCHEN_SCENE1_put_the_bowl_on_the_plate_demo.hdf5"
    ann = {fp_a: {"1": {"0": _libero_entry(0), "3": _libero_entry(3)}},
           LIBERO_EPS[2][0]: {"0": {"5": _libero_entry(5), "9": _libero_entry(9),  # step 9 does not exist
                                    "6": {**_libero_entry(6), "subtask_reasoning": "it sees MOVE: left"},
                                    "7": {**_libero_entry(7), "subtask": None}}},  # both invalid
           "/not/in/dataset.hdf5": {"0": {"0": _libero_entry(0)}}}
    ann_path = tmp_path / "libero_reasonings.json"
    ann_path.write_text(json.dumps(ann))
    summary = convert.import_rlds(str(root / "libero"), str(tmp_path / "ds"), reasoning_file=str(ann_path))
    assert summary["reasoning_layout"] == "libero" and summary["episodes_with_reasoning"] == 2
    assert summary["steps_with_reasoning"] == 3 and summary["invalid_reasoning_entries"] == 3
    ds = open_dataset(str(tmp_path / "ds"))
    _check_arrays(ds, truth, 8)
    assert ds.episodes[0]["task"] == "KITCHEN_SCENE1_put_the_bowl_on_the_plate"
    s0, s1, s2 = (int(b[0]) for b in ds.episode_bounds)
    expect = {s1 + 0: 0, s1 + 3: 3, s2 + 5: 5}
    for i in range(len(ds)):
        if i in expect:
            assert ds.reasoning(i) == schema.from_libero_json(_libero_entry(expect[i]))
        else:
            assert ds.reasoning(i) is None
    assert int(ds.has_reasoning.sum()) == 3
    # our reasoning.json keeps the dataset's own file paths, in the LIBERO layout
    table = json.load(open(tmp_path / "ds" / "reasoning.json"))
    assert set(table[LIBERO_EPS[0][0]]["1"]) == {"0", "3"}


def test_import_bridge_with_bridge_annotations(rlds, tmp_path):
    root, _, truth = rlds
    fp, ep_id, t = BRIDGE_EPS[1]
    reasoning = {str(i): {"task": "put the cup on the towel", "plan": "1. reach the cup 2. grasp the cup",
                          "subtask": "reach the cup", "subtask_reason": f"not holding it yet {i}",
                          "move": "move left", "move_reason": "the cup is to the left"} for i in (1, 2, 4)}
    features = {"gripper_position": [[i + 0.4, 2 * i] for i in range(t)],
                "bboxes": [[[0.9, "cup", [1.2, 2, 6, 7.6]], [0.8, "towel", [3, 3, 40, 12]]] for _ in range(t)],
                "move_primitive": ["move left"] * t}
    ann = {fp: {str(ep_id): {"reasoning": reasoning, "features": features,
                             "metadata": {"episode_id": ep_id, "file_path": fp, "n_steps": t}}},
           BRIDGE_EPS[0][0]: {"99": {"reasoning": {"0": reasoning["1"]}, "features": features}}}  # wrong id
    ann_path = tmp_path / "embodied_features_bridge.json"
    ann_path.write_text(json.dumps(ann))
    summary = convert.import_rlds(str(root / "bridge"), str(tmp_path / "ds"), reasoning_file=str(ann_path))
    assert summary["reasoning_layout"] == "bridge" and summary["proprio_dims"] == [7]
    assert summary["records_with_clipped_boxes"] == 3  # the towel box reaches x=40 in a 16-px image
    ds = open_dataset(str(tmp_path / "ds"))
    _check_arrays(ds, truth, 7)
    s = int(ds.episode_bounds[1, 0])
    assert [i for i in range(len(ds)) if ds.has_reasoning[i]] == [s + 1, s + 2, s + 4]
    r = ds.reasoning(s + 2)
    ref = schema.from_bridge_json(reasoning["2"], features, 2)
    assert r.task == "put the cup on the towel" and r.plan == ("reach the cup", "grasp the cup")
    assert r.subtask_reason == "not holding it yet 2" and r.gripper == ref.gripper == (2, 4)
    assert dict(r.bboxes) == {"cup": (1, 2, 6, 8), "towel": (3, 3, 16, 12)}


BRIDGE_TEXT = ("TASK: Place the watermelon on the towel. PLAN: Move to the watermelon, grasp it. VISIBLE OBJECTS: "
               "a watermelon [1, 2, 5, 6], a blue towel [3, 4, 9, 12] SUBTASK REASONING: It is not grasped. "
               "SUBTASK: Grasp the watermelon. MOVE REASONING: It is below. MOVE: move down, close gripper "
               "GRIPPER POSITION: [7, 8, 7, 9, 6, 10, 6, 11, 5, 12]")


def test_import_bridge_drops_zero_first_step_and_reads_ecot_reasoning_strings(tmp_path):
    """Bridge's loader drops step 0 (an all-zero action); the `reasoning` step field may hold our
    rendering, ECoT's TAG@value storage form or its Bridge rendering; an unreadable one is skipped."""
    rec = schema.ReasoningRecord(plan=("reach", "grasp"), subtask_reason="far", subtask="reach", move_reason="left",
                                 move="move left", gripper=(3, 4), bboxes=(("cup", (1, 1, 5, 5)),))
    texts = {1: BRIDGE_TEXT, 2: schema.to_storage(rec), 3: schema.render(rec), 4: "PLAN: not a reasoning string"}
    eps = [("/bridge/raw/out.npy", 1, 6)]
    truth = _write_rlds(str(tmp_path / "rl"), "bridge_text", eps, bridge=True, seed=2,
                        reasoning=lambda k, i: texts.get(i, ""), zero_first=True)
    summary = convert.import_rlds(str(tmp_path / "rl"), str(tmp_path / "ds"))
    assert summary["bridge_zero_first_steps_dropped"] == 1 and summary["invalid_reasoning_fields"] == 1
    ds = open_dataset(str(tmp_path / "ds"))
    assert len(ds) == 5
    np.testing.assert_array_equal(ds.actions, truth[0]["actions"][1:])
    assert ds.episodes[0]["task"] == "instruction 0"  # Bridge has no task names: the instruction
    w = ds.reasoning(0)  # original step 1
    assert w.task == "Place the watermelon on the towel." and w.gripper == (7, 8)
    assert dict(w.bboxes) == {"a watermelon": (1, 2, 5, 6), "a blue towel": (3, 4, 9, 12)}
    assert ds.reasoning(1) == rec and ds.reasoning(2) == rec
    assert ds.reasoning(3) is None and ds.reasoning(4) is None


def test_export_then_import_preserves_every_field(tmp_path):
    tfds = _tfds()
    rng = np.random.default_rng(5)
    rec = lambda i, task=None: schema.ReasoningRecord(  # noqa: E731
        plan=("go to the 'red' cup", "grasp it, then lift"), subtask_reason=f"why {i}: it's there",
        subtask="go to the cup", move_reason="the cup is left", move="move left, close gripper",
        gripper=(i, 15 - i), bboxes=(("red cup", (0, 1, 5, 6)), ("table", (0, 0, 16, 16))), task=task)
    eps = []
    with DatasetWriter(str(tmp_path / "ds"), image_size=H) as w:
        for e, t in enumerate((4, 6)):
            ep = dict(images=rng.integers(0, 256, (t, H, W, 3), dtype=np.uint8),
                      actions=rng.uniform(-1, 1, (t, 7)).astype(np.float32),
                      proprio=rng.standard_normal((t, 8)).astype(np.float32), instruction=f"pick the cup {e}",
                      task=f"pick_cup_{e}", reasoning=[rec(i, "pick" if e else None) if i != 2 else None
                                                       for i in range(t)],
                      file_path=f"gen/pick_cup_{e}", demo_id=10 + e, extra={"seed": e, "split": "standard"})
            w.add_episode(**ep)
            eps.append(ep)
    final = convert.export_rlds(str(tmp_path / "ds"), str(tmp_path / "rlds"))
    assert os.path.exists(os.path.join(final, "dataset_info.json"))
    # a plain TFDS reader sees the LIBERO fields plus the rendered reasoning string
    builder = tfds.builder_from_directory(final)
    ep0 = next(iter(tfds.as_numpy(builder.as_dataset(split="train"))))
    steps = list(ep0["steps"])
    assert steps[0]["observation"]["image"].shape == (H, W, 3) and steps[0]["action"].shape == (7,)
    assert steps[0]["reasoning"].decode() == schema.render(eps[0]["reasoning"][0])
    assert steps[2]["reasoning"] == b"" and steps[-1]["is_last"] and steps[0]["is_first"]
    convert.import_rlds(str(tmp_path / "rlds"), str(tmp_path / "back"))
    a, b = open_dataset(str(tmp_path / "ds")), open_dataset(str(tmp_path / "back"))
    assert len(a) == len(b) and a.episodes == b.episodes
    for i in range(len(a)):
        x, y = a.step(i), b.step(i)
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], np.ndarray):
                np.testing.assert_array_equal(x[k], y[k])
            else:
                assert x[k] == y[k], (i, k)
    assert a.stats == b.stats


def test_cli(rlds, tmp_path, capsys):
    root, truth, _ = rlds
    out = str(tmp_path / "ds")
    assert convert.main(["--from-rlds", str(root / "libero"), "--out", out, "--max-episodes", "2"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["episodes"] == 2
    assert open_dataset(out).num_episodes == 2
    assert convert.main(["--to-rlds", out, "--out", str(tmp_path / "rlds")]) == 0
    final = capsys.readouterr().out.strip().splitlines()[-1]
    assert os.path.exists(os.path.join(final, "dataset_info.json"))
    assert convert.main(["--to-rlds", out, "--out", str(tmp_path / "rlds")]) == 2  # exists
    assert "not empty" in capsys.readouterr().err
    assert convert.main(["--from-rlds", str(root / "libero"), "--out", out]) == 2  # not empty
    assert "not empty" in capsys.readouterr().err
    # an output that is (or holds, or lies in) the input is refused, even with --overwrite
    for args in (["--to-rlds", out, "--out", out], ["--to-rlds", out, "--out", os.path.join(out, "sub")],
                 ["--from-rlds", str(root / "libero"), "--out", str(root)]):
        assert convert.main(args + ["--overwrite"]) == 2
        assert "overlaps the input" in capsys.readouterr().err
    assert open_dataset(out).num_episodes == 2
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert convert.main(["--to-rlds", out, "--out", str(afile), "--overwrite"]) == 2
    assert "is a file" in capsys.readouterr().err and not list(tmp_path.glob("afile.tmp-*"))
    assert convert.main(["--from-rlds", str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 2
    assert "not found" in capsys.readouterr().err
    assert convert.main(["--to-rlds", str(tmp_path / "missing"), "--out", str(tmp_path / "y")]) == 2
    assert "no dataset" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert convert.main(["--from-rlds", str(root / "libero"), "--reasoning", str(bad), "--out",
                         str(tmp_path / "z")]) == 2
    assert "not valid JSON" in capsys.readouterr().err
