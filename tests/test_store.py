"""Dataset store: round trip of every field, LIBERO-layout reasoning.json, stats, chunks, resume."""

import json
import os

import numpy as np
import pytest

from ecot_jax.data import schema
from ecot_jax.data.store import (ACTION_MASK, DatasetWriter, ShardedArray, chunk_actions, normalize, open_dataset,
                                 unnormalize)

H = W = 16


def _record(t: int, task=None) -> schema.ReasoningRecord:
    return schema.ReasoningRecord(
        plan=("move to the bowl", "grasp the bowl", f"place it {t}"), subtask_reason=f"the bowl is far, step {t}",
        subtask="move to the bowl", move_reason="the bowl is to the left", move="move left, open gripper",
        gripper=(t % W, (3 * t) % H), bboxes=(("akita black bowl 1", (1, 2, 9, 10)), ("plate", (0, 0, W, H))),
        task=task)


def _episodes(rng, lengths=(5, 7, 4)):
    eps = []
    for e, t in enumerate(lengths):
        reasoning = [(_record(i, task="put the bowl on the plate" if e == 2 else None) if i % 3 != 1 else None)
                     for i in range(t)]
        eps.append(dict(images=rng.integers(0, 256, (t, H, W, 3), dtype=np.uint8),
                        actions=rng.uniform(-1, 1, (t, 7)).astype(np.float32),
                        proprio=rng.standard_normal((t, 8)).astype(np.float32),
                        instruction=f"put the bowl on plate {e}", task=f"task_{e % 2}", reasoning=reasoning,
                        file_path=f"/data/libero/task_{e % 2}_demo.hdf5", demo_id=e, extra={"seed": e}))
    return eps


def _check_same(ds, eps):
    assert len(ds) == sum(len(e["actions"]) for e in eps)
    assert ds.num_episodes == len(eps)
    i = 0
    for e, ep in enumerate(eps):
        s, t = ds.episode_bounds[e]
        assert (s, t) == (i, i + len(ep["actions"]))
        for k in range(len(ep["actions"])):
            st = ds.step(i)
            np.testing.assert_array_equal(st["image"], ep["images"][k])
            np.testing.assert_array_equal(st["action"], ep["actions"][k])
            np.testing.assert_array_equal(st["proprio"], ep["proprio"][k])
            assert st["image"].dtype == np.uint8 and st["action"].dtype == np.float32
            assert (st["instruction"], st["task"], st["episode"], st["step"]) == (ep["instruction"], ep["task"], e, k)
            assert st["reasoning"] == ep["reasoning"][k]
            assert bool(ds.has_reasoning[i]) == (ep["reasoning"][k] is not None)
            i += 1
        assert ds.episodes[e]["extra"] == ep["extra"]
        assert ds.episodes[e]["file_path"] == ep["file_path"] and ds.episodes[e]["demo_id"] == ep["demo_id"]


@pytest.mark.parametrize("shard_mb", [256.0, 0.001])  # one shard / one shard per episode
def test_round_trip_every_field(tmp_path, shard_mb):
    eps = _episodes(np.random.default_rng(0))
    w = DatasetWriter(str(tmp_path / "ds"), image_size=H, shard_mb=shard_mb)
    for ep in eps:
        w.add_episode(**ep)
    w.set_info("per_task", {"task_0": {"kept": 2, "dropped": 1}})
    w.close()
    ds = open_dataset(str(tmp_path / "ds"))
    _check_same(ds, eps)
    assert ds.images.shape == (16, H, W, 3) and ds.actions.shape == (16, 7) and ds.proprio.shape == (16, 8)
    np.testing.assert_array_equal(np.asarray(ds.actions), np.concatenate([e["actions"] for e in eps]))
    info = json.load(open(tmp_path / "ds" / "info.json"))
    assert info["num_steps"] == 16 and info["num_episodes"] == 3
    assert info["num_shards"] == (1 if shard_mb > 1 else 3)
    assert info["per_task"] == {"task_0": {"kept": 2, "dropped": 1}}
    assert info["episodes_per_task"] == {"task_0": 2, "task_1": 1}
    assert info["steps_with_reasoning"] == int(ds.has_reasoning.sum()) == 11
    # texts: instructions, then one rendered string per reasoning step
    texts = ds.texts()
    assert texts[:3] == [e["instruction"] for e in eps] and len(texts) == 3 + 11
    assert texts[3] == schema.render(eps[0]["reasoning"][0])


def test_reasoning_json_is_libero_layout_and_boxes_inside(tmp_path):
    eps = _episodes(np.random.default_rng(1))
    with DatasetWriter(str(tmp_path / "ds"), image_size=(H, W)) as w:
        for ep in eps:
            w.add_episode(**ep)
    table = json.load(open(tmp_path / "ds" / "reasoning.json"))
    # {file_path: {demo_id: {step: {...}}}}, keys strings, only steps with reasoning
    assert set(table) == {"/data/libero/task_0_demo.hdf5", "/data/libero/task_1_demo.hdf5"}
    assert set(table["/data/libero/task_0_demo.hdf5"]) == {"0", "2"}
    steps = table["/data/libero/task_0_demo.hdf5"]["0"]
    assert set(steps) == {"0", "2", "3"}  # step 1 and 4 have none
    entry = steps["3"]
    assert entry["plan"] == {"0": "move to the bowl", "1": "grasp the bowl", "2": "place it 3"}
    assert entry["subtask"] == "move to the bowl" and entry["movement"] == "move left, open gripper"
    assert entry["subtask_reasoning"] == "the bowl is far, step 3"
    assert entry["movement_reasoning"] == "the bowl is to the left"
    assert entry["bboxes"]["akita black bowl 1"] == [[1, 2], [9, 10]]
    assert entry["gripper_position"] == [3, 9]
    for fp in table.values():
        for demo in fp.values():
            for e in demo.values():
                for (x1, y1), (x2, y2) in e["bboxes"].values():
                    assert 0 <= x1 <= x2 <= W and 0 <= y1 <= y2 <= H
    # a box outside the image is refused with a clear message
    w = DatasetWriter(str(tmp_path / "bad"), image_size=H)
    bad = schema.ReasoningRecord(plan=("a",), subtask_reason="r", subtask="s", move_reason="m", move="stop",
                                 gripper=(1, 1), bboxes=(("cup", (2, 2, W + 5, 4)),))
    ep = dict(eps[0], reasoning=[bad] + [None] * 4)
    with pytest.raises(ValueError, match="not inside the 16x16 image"):
        w.add_episode(**ep)


def test_reasoning_json_is_the_source(tmp_path):
    """A user-supplied reasoning.json in the LIBERO layout (other key spellings) is read."""
    eps = _episodes(np.random.default_rng(2), lengths=(3,))
    with DatasetWriter(str(tmp_path / "ds"), image_size=H) as w:
        w.add_episode(**dict(eps[0], reasoning=None))
    table = {eps[0]["file_path"]: {"0": {"1": {
        "plan": {"0": "pick", "1": "place"}, "subtask": "pick", "subtask_reasoning": "why",
        "movement": "move up", "movement_reasoning": "because", "objects": {"cup": [[0, 1], [2, 3]]},
        "gripper": [4, 5]}}}}
    json.dump(table, open(tmp_path / "ds" / "reasoning.json", "w"))
    ds = open_dataset(str(tmp_path / "ds"))
    assert ds.reasoning(0) is None and ds.reasoning(2) is None
    r = ds.reasoning(1)
    assert r.plan == ("pick", "place") and r.bboxes == (("cup", (0, 1, 2, 3)),) and r.gripper == (4, 5)


def test_action_chunks_pad_past_episode_end():
    actions = np.arange(6 * 7, dtype=np.float32).reshape(6, 7) + 1
    bounds = np.array([[0, 2], [2, 6]])
    ch = chunk_actions(actions, bounds, 4)
    assert ch.shape == (6, 4, 7)
    np.testing.assert_array_equal(ch[0, :2], actions[0:2])
    np.testing.assert_array_equal(ch[0, 2:, :6], 0)  # relative dims zero past the end
    np.testing.assert_array_equal(ch[0, 2:, 6], actions[1, 6])  # gripper repeats the last value
    np.testing.assert_array_equal(ch[1, 0], actions[1])
    np.testing.assert_array_equal(ch[1, 1:, 6], actions[1, 6])
    np.testing.assert_array_equal(ch[2], actions[2:6])  # never crosses into the next episode
    np.testing.assert_array_equal(ch[5, 0], actions[5])
    np.testing.assert_array_equal(ch[5, 1:, :6], 0)
    np.testing.assert_array_equal(ch[5, 1:, 6], actions[5, 6])


def test_stats_and_normalisation(tmp_path):
    eps = _episodes(np.random.default_rng(3))
    with DatasetWriter(str(tmp_path / "ds"), image_size=H) as w:
        for ep in eps:
            w.add_episode(**ep)
    ds = open_dataset(str(tmp_path / "ds"))
    acts = np.concatenate([e["actions"] for e in eps]).astype(np.float64)
    st = ds.stats["action"]
    assert set(st) == {"q01", "q99", "mean", "std", "min", "max", "mask", "min_range"}
    assert "min_range" not in ds.stats["proprio"]  # only actions are normalised by it
    np.testing.assert_allclose(st["q01"], np.quantile(acts, 0.01, axis=0), rtol=1e-6)
    np.testing.assert_allclose(st["q99"], np.quantile(acts, 0.99, axis=0), rtol=1e-6)
    np.testing.assert_allclose(st["mean"], acts.mean(0), rtol=1e-6)
    np.testing.assert_allclose(st["max"], acts.max(0), rtol=1e-6)
    assert st["mask"] == list(ACTION_MASK) and len(ds.stats["proprio"]["q01"]) == 8
    y = normalize(acts, st)
    assert y[:, :6].min() >= -1 and y[:, :6].max() <= 1
    np.testing.assert_array_equal(y[:, 6], acts[:, 6].astype(np.float32))  # gripper untouched
    inside = (acts >= st["q01"]) & (acts <= st["q99"])
    np.testing.assert_allclose(unnormalize(y, st)[inside], acts[inside], atol=1e-5)
    assert ds.action_chunks(10).shape == (16, 10, 7)


def test_interrupted_writer_resumes(tmp_path):
    eps = _episodes(np.random.default_rng(4), lengths=(5, 6, 3, 4))
    path = str(tmp_path / "ds")
    w = DatasetWriter(path, image_size=H, shard_mb=0.001)  # every episode is its own shard
    for ep in eps[:2]:
        w.add_episode(**ep)
    w.set_info("generated_by", "test")
    # a crash in the middle of writing the third shard leaves a temporary folder behind
    os.makedirs(os.path.join(path, "shards", ".tmp-00002-999"))
    del w  # never closed
    with pytest.raises(ValueError, match="incomplete"):
        open_dataset(path)
    with pytest.raises(FileExistsError, match="resume=True"):
        DatasetWriter(path, image_size=H)
    w = DatasetWriter(path, resume=True, shard_mb=0.001)
    assert w.done_keys == {("task_0", 0), ("task_1", 1)}
    assert not os.path.exists(os.path.join(path, "shards", ".tmp-00002-999"))
    with pytest.raises(ValueError, match="already added"):
        w.add_episode(**eps[0])
    for ep in eps[2:]:
        if (ep["task"], ep["demo_id"]) not in w.done_keys:
            w.add_episode(**ep)
    w.close()
    ds = open_dataset(path)
    _check_same(ds, eps)
    assert json.load(open(os.path.join(path, "info.json")))["generated_by"] == "test"
    # resuming a finished dataset and adding an episode re-finalises it with everything
    w = DatasetWriter(path, resume=True)
    extra = _episodes(np.random.default_rng(5), lengths=(2,))[0]
    extra.update(file_path="/data/new.hdf5", demo_id=9)
    w.add_episode(**extra)
    w.close()
    _check_same(open_dataset(path), eps + [extra])


def test_writer_rejects_bad_input(tmp_path):
    eps = _episodes(np.random.default_rng(6), lengths=(3,))
    w = DatasetWriter(str(tmp_path / "ds"), image_size=H)
    ep = eps[0]
    with pytest.raises(ValueError, match="images must be uint8"):
        w.add_episode(**dict(ep, images=ep["images"].astype(np.float32)))
    with pytest.raises(ValueError, match="actions must be float32"):
        w.add_episode(**dict(ep, actions=ep["actions"][:, :6]))
    with pytest.raises(ValueError, match="one entry"):
        w.add_episode(**dict(ep, reasoning=[None]))
    with pytest.raises(ValueError, match="NaN"):
        w.add_episode(**dict(ep, actions=np.full_like(ep["actions"], np.nan)))
    with pytest.raises(ValueError, match="reserved"):
        w.set_info("num_steps", 3)
    with pytest.raises(ValueError, match="no episodes"):
        w.close()
    with pytest.raises(FileNotFoundError, match="no dataset"):
        open_dataset(str(tmp_path / "nothing"))


def test_sharded_array_indexing():
    rng = np.random.default_rng(7)
    parts = [rng.integers(0, 255, (n, 2, 3), dtype=np.uint8) for n in (3, 1, 4)]
    full = np.concatenate(parts)
    a = ShardedArray(parts)
    assert a.shape == full.shape and len(a) == 8
    idx = np.array([7, 0, 3, 3, 5, 1])
    np.testing.assert_array_equal(a[idx], full[idx])
    np.testing.assert_array_equal(a[2:6], full[2:6])
    np.testing.assert_array_equal(a[-1], full[-1])
    np.testing.assert_array_equal(a[4], full[4])
    np.testing.assert_array_equal(a[idx, 1], full[idx, 1])
    np.testing.assert_array_equal(np.asarray(a), full)
    with pytest.raises(IndexError):
        a[8]


def test_atomic_json_files_get_ordinary_permissions(tmp_path):
    """Atomic writes go through mkstemp (mode 0600); the files end up as open() would make them."""
    from ecot_jax.fsutil import atomic_write_json

    old = os.umask(0o022)
    try:
        atomic_write_json(str(tmp_path / "a.json"), {"x": 1})
        assert (os.stat(tmp_path / "a.json").st_mode & 0o777) == 0o644
        os.umask(0o077)
        atomic_write_json(str(tmp_path / "b.json"), [1])
        assert (os.stat(tmp_path / "b.json").st_mode & 0o777) == 0o600
    finally:
        os.umask(old)
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1} and not list(tmp_path.glob(".tmp-*"))
