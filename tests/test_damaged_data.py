"""Damaged inputs get a clear one-line error, never a traceback or silent training on garbage:
every file of a dataset damaged in each way is refused by `open_dataset` naming the file; the
tokenizer caches are keyed by the data's content; generation never leaves counts that disagree
with the contents; an export's name cannot leave --out. No simulator, no JAX compilation."""

import dataclasses
import json
import os
import shutil

import numpy as np
import pytest

from ecot_jax.data import schema
from ecot_jax.data.store import DatasetWriter, open_dataset, reasoning_from_json
from ecot_jax.errors import DatasetError, UserError

H = W = 16
LENGTHS = (5, 4, 6)


def _record(t: int) -> schema.ReasoningRecord:
    return schema.ReasoningRecord(
        plan=("move to the bowl", "grasp the bowl"), subtask_reason=f"the bowl is far, step {t}",
        subtask="move to the bowl", move_reason="the bowl is to the left", move="move left",
        gripper=(t, 2), bboxes=(("bowl", (1, 2, 9, 10)), ("plate", (0, 0, W, H))))


def write_tiny(path: str, seed: int = 0, instruction: str = "put the bowl on the plate", shard_mb: float = 0.001,
               lengths=LENGTHS) -> str:
    """A dataset of len(lengths) episodes, one shard each (shard_mb tiny), every step annotated."""
    rng = np.random.default_rng(seed)
    with DatasetWriter(path, image_size=H, shard_mb=shard_mb, overwrite=True) as w:
        for e, t in enumerate(lengths):
            w.add_episode(rng.integers(0, 256, (t, H, W, 3), dtype=np.uint8),
                          rng.uniform(-1, 1, (t, 7)).astype(np.float32), rng.standard_normal((t, 8)).astype(np.float32),
                          f"{instruction} {e}", f"task{e % 2}", [_record(i) for i in range(t)],
                          file_path=f"libero/task{e % 2}.hdf5", demo_id=e)
    return path


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    return write_tiny(str(tmp_path_factory.mktemp("pristine") / "ds"))


@pytest.fixture
def ds_dir(pristine, tmp_path):
    """A fresh copy of the tiny dataset, to damage."""
    d = str(tmp_path / "ds")
    shutil.copytree(pristine, d)
    return d


def _refused(path: str, *needles: str) -> str:
    with pytest.raises(DatasetError) as e:
        open_dataset(path)
    msg = str(e.value)
    assert "\n" not in msg, msg
    assert f"dataset {os.path.abspath(path)} cannot be read" in msg or os.path.abspath(path) in msg, msg
    for n in needles:
        assert n in msg, (n, msg)
    return msg


def _read_json(path):
    with open(path) as f:
        return json.load(f)


def _write_json(path, obj):
    with open(path, "w") as f:
        json.dump(obj, f)  # json writes NaN / Infinity, which Python's json reads back


def _read_bytes(path) -> bytes:
    with open(path, "rb") as f:
        return f.read()


def _write_bytes(path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)


def _save(path, arr):
    with open(path, "wb") as f:
        np.save(f, arr, allow_pickle=True)


def _edit_json(path, fn):
    _write_json(path, fn(_read_json(path)))


def test_pristine_opens(ds_dir):
    ds = open_dataset(ds_dir)
    assert len(ds) == sum(LENGTHS) and ds.num_episodes == 3
    assert _read_json(os.path.join(ds_dir, "info.json"))["num_shards"] == 3
    assert ds.reasoning(0) == _record(0)


# -- the arrays --------------------------------------------------------------------------


def _truncate(path, keep):
    data = _read_bytes(path)
    _write_bytes(path, data[:keep(len(data))])


@pytest.mark.parametrize("name", ["images", "actions", "proprio"])
def test_truncated_npy(ds_dir, name):
    rel = f"shards/00001/{name}.npy"
    _truncate(os.path.join(ds_dir, rel), lambda n: n - 9)
    _refused(ds_dir, rel, "truncated", "header promises")
    _truncate(os.path.join(ds_dir, rel), lambda n: 20)  # inside the header
    _refused(ds_dir, rel, "not a .npy array")
    _write_bytes(os.path.join(ds_dir, rel), b"")  # empty
    _refused(ds_dir, rel, "not a .npy array")


@pytest.mark.parametrize("name,arr,needles", [
    ("actions", np.zeros((4, 6), np.float32), ["has shape [4, 6]; expected [4, 7]", "float32 actions"]),
    ("actions", np.zeros((5, 7), np.float32), ["has shape [5, 7]; expected [4, 7]"]),
    ("actions", np.zeros((4, 7), np.float64), ["holds float64 values; expected float32 actions [steps, 7]"]),
    ("proprio", np.zeros((4, 7), np.float32), ["has shape [4, 7]; expected [4, 8]"]),
    ("images", np.zeros((4, 8, 8, 3), np.uint8), ["has shape [4, 8, 8, 3]; expected [4, 16, 16, 3]",
                                                  "index.json's image_shape"]),
    ("images", np.zeros((4, H, W, 3), np.float32), ["holds float32 values; expected uint8", "float images"]),
    ("images", np.zeros((4, H, W), np.uint8), ["has shape [4, 16, 16]"]),
    ("actions", np.array([None] * 4, object), ["Python objects"]),
])
def test_wrong_dtype_or_shape(ds_dir, name, arr, needles):
    rel = f"shards/00001/{name}.npy"
    _save(os.path.join(ds_dir, rel), arr)
    _refused(ds_dir, rel, *needles)


@pytest.mark.parametrize("name,value", [("actions", np.nan), ("actions", np.inf), ("proprio", -np.inf)])
def test_non_finite_actions_and_proprio(ds_dir, name, value):
    rel = f"shards/00002/{name}.npy"
    a = np.load(os.path.join(ds_dir, rel))
    a[3, 2] = value
    _save(os.path.join(ds_dir, rel), a)
    # shard 2 starts at step 5 + 4 = 9: its row 3 is the dataset's step 12
    _refused(ds_dir, rel, "row 3 (step 12 of the dataset) holds NaN or inf", "expected finite values")


@pytest.mark.parametrize("rel", ["shards/00000/images.npy", "shards/00001/actions.npy", "shards/00002/proprio.npy",
                                 "shards/00000/episodes.json", "index.json", "stats.json", "reasoning.json"])
def test_missing_file(ds_dir, rel):
    os.remove(os.path.join(ds_dir, rel))
    _refused(ds_dir, rel, "missing")


def test_missing_shard_directory(ds_dir):
    shutil.rmtree(os.path.join(ds_dir, "shards", "00001"))
    _refused(ds_dir, "shards/00001/images.npy", "missing")


def test_missing_info_is_not_a_dataset_error(ds_dir, tmp_path):
    os.remove(os.path.join(ds_dir, "info.json"))
    _refused(ds_dir, "incomplete")  # shards/ is there: an interrupted writer
    with pytest.raises(FileNotFoundError, match="no dataset"):
        open_dataset(str(tmp_path / "nothing"))


# -- the JSON files ----------------------------------------------------------------------


@pytest.mark.parametrize("rel", ["info.json", "index.json", "stats.json", "reasoning.json",
                                 "shards/00001/episodes.json"])
@pytest.mark.parametrize("garble", [lambda s: s[: len(s) // 2], lambda s: "{not json", lambda s: "",
                                    lambda s: "\udcff"])
def test_garbled_json(ds_dir, rel, garble):
    p = os.path.join(ds_dir, rel)
    text = garble(_read_bytes(p).decode())
    _write_bytes(p, text.encode("utf-8", "surrogateescape"))
    msg = _refused(ds_dir, rel, "not valid JSON")
    assert "cannot be read" in msg  # what the trainer's CLI test looks for


def test_info_json(ds_dir):
    p = os.path.join(ds_dir, "info.json")
    _edit_json(p, lambda d: [d])
    _refused(ds_dir, "info.json: expected an object, got a list")
    _edit_json(p, lambda d: dict(d[0], format="other"))
    _refused(ds_dir, "is not an ecot_jax.store v1 dataset", "format='other'")
    _edit_json(p, lambda d: dict(d, format="ecot_jax.store", num_steps=99))
    _refused(ds_dir, 'info.json["num_steps"]: is 99 but index.json says 15')


def test_index_json(ds_dir):
    p = os.path.join(ds_dir, "index.json")
    orig = _read_json(p)

    def put(fn):
        d = json.loads(json.dumps(orig))
        fn(d)
        _write_json(p, d)

    put(lambda d: d.update(image_shape=[16, 16]))
    _refused(ds_dir, 'index.json["image_shape"]: expected [H, W, 3]')
    put(lambda d: d.pop("shards"))
    _refused(ds_dir, "index.json: has no 'shards'")
    put(lambda d: d.update(shards=[]))
    _refused(ds_dir, 'index.json["shards"]: expected a non-empty list')
    put(lambda d: d["shards"][0].update(name="../../etc"))  # a name that would leave the dataset
    _refused(ds_dir, 'index.json["shards"][0]["name"]: expected \'00000\'')
    put(lambda d: d["shards"][1].update(steps="4"))
    _refused(ds_dir, 'index.json["shards"][1]["steps"]: expected an integer >= 1, got a string')
    put(lambda d: d["shards"][1].update(steps=5))
    _refused(ds_dir, 'index.json["shards"][2]["step_start"]: is 9; the shards before it hold 10')
    put(lambda d: d.update(num_steps=16))
    _refused(ds_dir, 'index.json["num_steps"]: is 16 but its shards hold 15')
    put(lambda d: (d["shards"][2].update(steps=7, step_start=9), d.update(num_steps=16)))
    _refused(ds_dir, "info.json[\"num_steps\"]: is 15 but index.json says 16")


def test_episodes_json(ds_dir):
    rel = "shards/00001/episodes.json"
    p = os.path.join(ds_dir, rel)
    orig = _read_json(p)

    def put(fn):
        d = json.loads(json.dumps(orig))
        fn(d)
        _write_json(p, d)

    put(lambda d: d["episodes"][0].update(length=5))
    _refused(ds_dir, f"{rel}: its episodes' lengths sum to 5 steps, the shard holds 4")
    put(lambda d: d["episodes"][0].update(length=0))
    _refused(ds_dir, f'{rel}["episodes"][0]["length"]: expected an integer >= 1')
    put(lambda d: d["episodes"][0].update(instruction=None))
    _refused(ds_dir, f'{rel}["episodes"][0]["instruction"]: expected a string, got null')
    put(lambda d: d["episodes"][0].update(demo_id="1"))
    _refused(ds_dir, f'{rel}["episodes"][0]["demo_id"]: expected an integer')
    put(lambda d: d["episodes"].append(d["episodes"][0]))
    _refused(ds_dir, f"{rel}: holds 2 episodes, index.json says 1")
    put(lambda d: d["episodes"][0].update(demo_id=0, file_path="libero/task0.hdf5"))  # shard 0's episode
    _refused(ds_dir, f'{rel}["episodes"][0]: a second episode with file_path=\'libero/task0.hdf5\', demo_id=0')
    put(lambda d: d.update(episodes={"0": 1}))
    _refused(ds_dir, f"{rel}: expected an object with a list 'episodes'")


@pytest.mark.parametrize("edit,needle", [
    (lambda s: s["action"]["q01"].__setitem__(2, float("nan")), 'stats.json["action"]["q01"][2]: is nan; expected a finite number'),
    (lambda s: s["proprio"]["std"].__setitem__(0, float("inf")), 'stats.json["proprio"]["std"][0]: is inf'),
    (lambda s: s["action"].pop("q99"), 'stats.json["action"]["q99"]: missing; expected a list of 7 numbers'),
    (lambda s: s["action"]["mask"].pop(), 'stats.json["action"]["mask"]: expected a list of 7 booleans, got 6 values'),
    (lambda s: s["action"]["mask"].__setitem__(0, 1), 'stats.json["action"]["mask"][0]: is 1; expected a boolean'),
    (lambda s: s["action"]["q01"].__setitem__(0, "0.1"), 'stats.json["action"]["q01"][0]: is \'0.1\''),
    (lambda s: s["action"].update(q01=[5.0] * 7), 'stats.json["action"]["q01"][0]: is 5.0 > q99'),
    (lambda s: s["action"].update(min_range=-1), 'stats.json["action"]["min_range"]: is -1'),
    (lambda s: s.pop("proprio"), 'stats.json["proprio"]: expected an object with q01'),
    (lambda s: s.update(num_transitions=3), 'stats.json["num_transitions"]: is 3 but the dataset has 15'),
])
def test_stats_json(ds_dir, edit, needle):
    p = os.path.join(ds_dir, "stats.json")
    s = _read_json(p)
    edit(s)
    _write_json(p, s)
    _refused(ds_dir, needle)


def test_stats_json_not_an_object(ds_dir):
    _write_json(os.path.join(ds_dir, "stats.json"), [1, 2])
    _refused(ds_dir, "stats.json: expected an object with 'action' and 'proprio' statistics, got a list")


# -- reasoning.json ----------------------------------------------------------------------

FP = '["libero/task0.hdf5"]'


def _good():
    return schema.to_libero_json(_record(1))


@pytest.mark.parametrize("table,needle", [
    ([1, 2, 3], "reasoning.json: expected an object mapping file paths to demos, got a list"),
    ("x", "reasoning.json: expected an object mapping file paths to demos, got a string"),
    ({"libero/task0.hdf5": "x"}, f"reasoning.json{FP}: expected an object mapping demo ids to steps, got a string"),
    ({"libero/task0.hdf5": {"0": "x"}},
     f'reasoning.json{FP}["0"]: expected an object mapping step numbers to reasoning records, got a string'),
    ({"libero/task0.hdf5": {"zero": {}}}, f'reasoning.json{FP}["zero"]: demo id \'zero\' is not an integer'),
    ({"libero/task0.hdf5": {"0": {"twelve": _good()}}},
     f'reasoning.json{FP}["0"]["twelve"]: step \'twelve\' is not a step number'),
    ({"libero/task0.hdf5": {"0": {"-1": _good()}}}, f'reasoning.json{FP}["0"]["-1"]: step \'-1\' is not a step number'),
    ({"libero/task0.hdf5": {"0": {"3": "x"}}},
     f'reasoning.json{FP}["0"]["3"]: expected an object with the reasoning fields (plan, subtask'),
    ({"libero/task0.hdf5": {"0": {"3": [1]}}}, f'reasoning.json{FP}["0"]["3"]: expected an object'),
    ({"libero/task0.hdf5": {"0": {"3": {**_good(), "plan": 5}}}},
     f'reasoning.json{FP}["0"]["3"]["plan"]: expected an object {{"0": step, ...}}, a list or a string, got a number 5'),
    ({"libero/task0.hdf5": {"0": {"3": {**_good(), "plan": {"a": "x"}}}}},
     f'reasoning.json{FP}["0"]["3"]["plan"]: keys must be step numbers'),
    ({"libero/task0.hdf5": {"0": {"3": {**_good(), "subtask": 3}}}},
     f'reasoning.json{FP}["0"]["3"]["subtask"]: expected a string, got a number 3'),
    ({"libero/task0.hdf5": {"0": {"3": {**_good(), "movement": None}}}},
     f'reasoning.json{FP}["0"]["3"]["movement"]: expected a string, got null'),
    ({"libero/task0.hdf5": {"0": {"3": {**_good(), "movement_reasoning": "ok MOVE: left"}}}},
     f'reasoning.json{FP}["0"]["3"]["movement_reasoning"]: text \'ok MOVE: left\' contains the tag header'),
    ({"libero/task0.hdf5": {"0": {"3": {**_good(), "task": ["t"]}}}},
     f'reasoning.json{FP}["0"]["3"]["task"]: expected a string or null, got a list'),
    ({"libero/task0.hdf5": {"0": {"3": {k: v for k, v in _good().items() if k != "movement"}}}},
     f'reasoning.json{FP}["0"]["3"]: missing field(s) movement'),
    ({"libero/task0.hdf5": {"0": {"3": {**_good(), "bboxes": {"cup": "a"}}}}},
     f'reasoning.json{FP}["0"]["3"]["bboxes"]["cup"]: expected a box [[x1, y1], [x2, y2]]'),
    ({"libero/task0.hdf5": {"0": {"3": {**_good(), "bboxes": {"cup": [[1, 2], [3, "4"]]}}}}},
     f'reasoning.json{FP}["0"]["3"]["bboxes"]["cup"]: expected a box'),
    ({"libero/task0.hdf5": {"0": {"3": {**_good(), "bboxes": [[1, 2]]}}}},
     f'reasoning.json{FP}["0"]["3"]["bboxes"]: expected an object mapping object names to boxes'),
    ({"libero/task0.hdf5": {"0": {"3": {**_good(), "gripper_position": [1]}}}},
     f'reasoning.json{FP}["0"]["3"]["gripper_position"]: expected pixel coordinates [x, y] or null, got [1]'),
    ({"libero/task0.hdf5": {"0": {"3": {**_good(), "gripper_position": 5}}}},
     f'reasoning.json{FP}["0"]["3"]["gripper_position"]'),
    ({"libero/task0.hdf5": {"0": {"3": {**_good(), "gripper_position": [True, 2]}}}},
     f'reasoning.json{FP}["0"]["3"]["gripper_position"]'),
    # an entry for episodes this dataset does not have is checked too: the file is damaged
    ({"elsewhere.hdf5": {"7": {"0": {**_good(), "subtask": 1}}}},
     'reasoning.json["elsewhere.hdf5"]["7"]["0"]["subtask"]: expected a string'),
])
def test_reasoning_json_structure(ds_dir, table, needle):
    _write_json(os.path.join(ds_dir, "reasoning.json"), table)
    _refused(ds_dir, needle)


def test_reasoning_json_accepts_other_spellings(ds_dir, caplog):
    """What `from_libero_json` accepts is accepted at open: objects/gripper keys, float pixel
    coordinates, a plan given as a list or a numbered sentence, no boxes; steps past an
    episode's end are ignored with a warning; episodes not in the dataset are ignored."""
    table = {"libero/task0.hdf5": {"0": {
        "0": {**_good(), "bboxes": None, "objects": {"cup": [1.2, 2, 3, 4.0]}, "gripper_position": None,
              "gripper": [3.4, 5]},
        "1": {**_good(), "plan": ["a", "b"], "bboxes": {}},
        "2": {**_good(), "plan": "1. move to the bowl 2. grasp it"},
        "99": _good()}}, "other.hdf5": {"0": {"0": _good()}}}
    _write_json(os.path.join(ds_dir, "reasoning.json"), table)
    with caplog.at_level("WARNING"):
        ds = open_dataset(ds_dir)
    assert "1 reasoning entries lie past the end of their episode" in caplog.text
    assert ds.reasoning(0).bboxes == (("cup", (1, 2, 3, 4)),) and ds.reasoning(0).gripper == (3, 5)
    assert ds.reasoning(1).plan == ("a", "b") and ds.reasoning(2).plan == ("move to the bowl", "grasp it")
    assert int(ds.has_reasoning.sum()) == 3


def test_check_libero_json_agrees_with_the_parser():
    """check_libero_json passes exactly the entries from_libero_json accepts (so a dataset that
    opens never fails to parse a record later)."""
    good = _good()
    variants = [good, {**good, "plan": {"1": "b", "0": "a"}}, {**good, "plan": {" 1": "a"}}, {**good, "plan": "x"},
                {**good, "plan": "{'a': 1}"}, {**good, "plan": None}, {**good, "plan": [1, 2]},
                {**good, "gripper_position": [1.5, 2]}, {**good, "gripper_position": [float("nan"), 2]},
                {**good, "gripper_position": "ab"}, {**good, "gripper_position": {"x": 1, "y": 2}},
                {**good, "gripper_position": None, "gripper": [1, 2]}, {**good, "gripper_position": [1, 2, 3]},
                {**good, "bboxes": {"c": [1, 2, 3, 4]}}, {**good, "bboxes": {"c": [[1, 2], [3]]}},
                {**good, "bboxes": {"c": {"a": 1, "b": 2, "c": 3, "d": 4}}}, {**good, "bboxes": {"c": None}},
                {**good, "bboxes": {"c": [[1, 2], [3, True]]}}, {**good, "bboxes": "", "objects": {"c": [0, 0, 1, 1]}},
                {**good, "bboxes": 0}, {**good, "bboxes": 5}, {**good, "subtask": "SUBTASK: x"},
                {**good, "subtask": "a:b"}, {**good, "task": "TASK: x"}, {**good, "task": None}, {**good, "task": "t"},
                {**good, "movement": "move left, MOVE:"}, {**good, "subtask_reasoning": "@PLAN: x"}, [], None]
    for v in variants:
        try:
            reasoning_from_json(v)
            parses = True
        except (ValueError, TypeError):
            parses = False
        try:
            schema.check_libero_json(v)
            checks = True
        except schema.FieldError:
            checks = False
        assert parses == checks, v


# -- through the command line: exit code 2 and one line ------------------------------------


def test_cli_damaged_dataset_exits_2(ds_dir, tmp_path, capsys):
    from ecot_jax.train import main

    a = np.load(os.path.join(ds_dir, "shards/00000/actions.npy"))
    a[1, 0] = np.nan
    _save(os.path.join(ds_dir, "shards/00000/actions.npy"), a)
    capsys.readouterr()
    assert main(["--data", ds_dir, "--out", str(tmp_path / "run"), "--set", "train.steps=1"]) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in err, err
    assert "shards/00000/actions.npy: row 1 (step 1 of the dataset) holds NaN or inf" in errors[0]


# -- tokenizer caches are keyed by content -------------------------------------------------


def test_tokenizer_cache_keyed_by_content(tmp_path):
    from ecot_jax.config import load_config
    from ecot_jax.tokenize.cache import action_codes_path, tokenizer_cache_paths

    path = str(tmp_path / "ds")
    cache = os.path.join(path, "tokenizers")
    cfg = load_config("tiny")
    write_tiny(path, seed=0)
    a = open_dataset(path)
    text_a, vq_a = tokenizer_cache_paths(cfg, cache, a)
    assert vq_a and os.path.dirname(text_a) == cache and os.path.dirname(vq_a) == cache
    assert tokenizer_cache_paths(cfg, cache, open_dataset(path)) == (text_a, vq_a)  # same content: shared
    # the dataset regenerated at the same path with other actions: a new VQ, the same BPE texts
    write_tiny(path, seed=1)
    b = open_dataset(path)
    text_b, vq_b = tokenizer_cache_paths(cfg, cache, b)
    assert vq_b != vq_a and text_b == text_a
    # other instructions or another reasoning.json: a new BPE
    write_tiny(path, seed=1, instruction="open the drawer")
    text_c, vq_c = tokenizer_cache_paths(cfg, cache, open_dataset(path))
    assert text_c != text_a and vq_c == vq_b
    _edit_json(os.path.join(path, "reasoning.json"), lambda t: {**t, "libero/task0.hdf5": {"0": {}}})
    text_d, vq_d = tokenizer_cache_paths(cfg, cache, open_dataset(path))
    assert text_d != text_c and vq_d == vq_b
    # stats.json is part of what the VQ is fitted on (normalisation)
    _edit_json(os.path.join(path, "stats.json"), lambda s: {**s, "action": {**s["action"], "min_range": 0.5}})
    assert tokenizer_cache_paths(cfg, cache, open_dataset(path))[1] != vq_b
    # a user's VQ: the codes it gives this dataset are cached per content too
    user = cfg.replace(tokenizer=dataclasses.replace(cfg.tokenizer, vq_path=str(tmp_path / "vq")))
    os.makedirs(tmp_path / "vq")
    assert action_codes_path(user, cache, "", a) != action_codes_path(user, cache, "", b)
    assert os.path.dirname(action_codes_path(user, cache, "", a)) == cache


def _replace_contents(src: str, dst: str) -> None:
    """Put dataset `src`'s files in place of `dst`'s, keeping dst/tokenizers (the cache)."""
    for name in os.listdir(dst):
        if name != "tokenizers":
            full = os.path.join(dst, name)
            shutil.rmtree(full) if os.path.isdir(full) else os.remove(full)
    for name in os.listdir(src):
        (shutil.copytree if os.path.isdir(os.path.join(src, name)) else shutil.copy)(
            os.path.join(src, name), os.path.join(dst, name))


def test_prepare_tokenizers_refits_after_the_dataset_changes(tmp_path):
    """The same path, new content, the cache still there: the text BPE is fitted on the new
    texts, not loaded stale."""
    from ecot_jax.config import load_config
    from ecot_jax.tokenize.cache import prepare_tokenizers

    path = str(tmp_path / "ds")
    cfg = load_config("tiny", overrides=["tokenizer.action=bins", "tokenizer.text_vocab=1000"])
    words = "zyxwvq qutsrp onmlkj"
    write_tiny(path, instruction="put the bowl on the plate")
    a = open_dataset(path)
    ta = prepare_tokenizers(cfg, a, path, str(tmp_path / "run"))
    assert os.path.dirname(ta.text_dir) == os.path.join(path, "tokenizers")
    _replace_contents(write_tiny(str(tmp_path / "new"), instruction=words), path)
    b = open_dataset(path)
    tb = prepare_tokenizers(cfg, b, path, str(tmp_path / "run"))
    assert ta.text_dir != tb.text_dir and os.path.isdir(ta.text_dir) and os.path.isdir(tb.text_dir)
    assert len(tb.text.encode(words)) < len(ta.text.encode(words))  # fitted on the new instructions
    assert len(tb.action_codes) == len(b)
    # the same content again: the cached tokenizer is loaded, not fitted again
    mtime = os.path.getmtime(os.path.join(tb.text_dir, "tokenizer.json"))
    tc = prepare_tokenizers(cfg, open_dataset(path), path, str(tmp_path / "run"))
    assert tc.text_dir == tb.text_dir and os.path.getmtime(os.path.join(tc.text_dir, "tokenizer.json")) == mtime


# -- generation into an existing folder ---------------------------------------------------


def _fake_generated(path, cfg, tasks, demos):
    """A dataset as the generator writes it (its "generation" record), without simulating."""
    from ecot_jax.data import generate as G

    rng = np.random.default_rng(0)
    kept = {}
    with DatasetWriter(path, image_size=cfg.sim.image_size) as w:
        for t in tasks:
            for d in range(demos):
                n = 3
                w.add_episode(rng.integers(0, 256, (n, cfg.sim.image_size, cfg.sim.image_size, 3), dtype=np.uint8),
                              rng.uniform(-1, 1, (n, 7)).astype(np.float32), np.zeros((n, 8), np.float32),
                              f"do {t}", t, None, file_path=f"core/{t}", demo_id=d)
                kept.setdefault(t, {})[str(d)] = n
        w.set_info("generation", {"params": G._gen_params("core", "standard", 0, cfg.sim), "demos_per_task": demos,
                                  **G._summarise(tasks, kept, {}), "demos": {"kept": kept, "dropped": {}}})
    return path


def _no_simulation(monkeypatch):
    from ecot_jax.data import generate as G

    def fail(*a, **k):
        raise AssertionError("nothing may be simulated")

    monkeypatch.setattr(G, "rollout_wave", fail)
    monkeypatch.setattr(G, "_scene_programs", fail)


def test_generate_into_an_existing_dataset(tmp_path, monkeypatch, capsys):
    from ecot_jax.config import load_config
    from ecot_jax.data import generate as G
    from ecot_jax.sim.tasks import get_suite

    _no_simulation(monkeypatch)
    cfg = load_config("tiny", overrides=["sim.image_size=16"])
    names = [t.name for t in get_suite("core").tasks][:2]
    out = _fake_generated(str(tmp_path / "ds"), cfg, names, 2)
    before = {f: _read_bytes(os.path.join(out, f)) for f in ("info.json", "index.json", "reasoning.json")}

    # another request: refused, naming the folder, what it holds and how to choose
    with pytest.raises(UserError) as e:
        G.generate_dataset("core", 1, out, cfg, tasks=names[:1], progress=False)
    msg = str(e.value)
    assert f"--out {out} holds a finished dataset of 2 demos per task of 2 task(s)" in msg
    assert "this run asks for 1 demos per task of 1 task(s)" in msg and "another --out" in msg and "--extend" in msg
    with pytest.raises(UserError, match="holds a finished dataset"):
        G.generate_dataset("core", 2, out, cfg, tasks=None, progress=False)  # every task of the suite
    # other settings: refused
    with pytest.raises(UserError, match="with seed=0, this run has seed=3"):
        G.generate_dataset("core", 2, out, cfg, tasks=names, seed=3, progress=False)
    # the same request: nothing to do; --extend with nothing new: nothing to do either
    gen = G.generate_dataset("core", 2, out, cfg, tasks=names, progress=False)
    assert gen["kept"] == 4 == open_dataset(out).num_episodes
    gen = G.generate_dataset("core", 1, out, cfg, tasks=names[:1], progress=False, extend=True)
    assert gen["kept"] == 4 and gen["demos_per_task"] == 2
    after = {f: _read_bytes(os.path.join(out, f)) for f in before}
    assert after == before  # nothing was rewritten

    # the command line: exit 2 and one line
    capsys.readouterr()
    assert G.main(["--suite", "core", "--demos-per-task", "1", "--tasks", names[0], "--out", out,
                   "--set", "sim.image_size=16", "--no-progress"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "holds a finished dataset" in errors[0]
    assert G.main(["--suite", "core", "--demos-per-task", "2", "--tasks", ",".join(names), "--out", out,
                   "--set", "sim.image_size=16", "--no-progress"]) == 0
    assert f"{out}: 4 demos (12 steps) kept, 0 dropped" in capsys.readouterr().out

    # a dataset this generator did not write, a damaged one: refused before anything is written
    other = write_tiny(str(tmp_path / "other"))
    with pytest.raises(UserError, match="did not write"):
        G.generate_dataset("core", 1, other, cfg, tasks=names, progress=False)
    os.remove(os.path.join(out, "stats.json"))
    with pytest.raises(DatasetError, match="stats.json: missing"):
        G.generate_dataset("core", 2, out, cfg, tasks=names, progress=False)


def test_generate_into_an_interrupted_run_with_another_request(tmp_path, monkeypatch):
    from ecot_jax.config import load_config
    from ecot_jax.data import generate as G
    from ecot_jax.sim.tasks import get_suite

    _no_simulation(monkeypatch)
    cfg = load_config("tiny", overrides=["sim.image_size=16"])
    names = [t.name for t in get_suite("core").tasks][:2]
    out = _fake_generated(str(tmp_path / "ds"), cfg, names, 1)
    os.remove(os.path.join(out, "info.json"))  # as if interrupted before close()
    with pytest.raises(UserError, match="holds an interrupted run of 1 demos per task of 2 task.*resume it with the "
                                        "same --tasks and --demos-per-task, or pass --extend"):
        G.generate_dataset("core", 1, out, cfg, tasks=names[:1], progress=False)
    _write_bytes(os.path.join(out, "shards", "info_extra.json"), b'{"generation": ')
    with pytest.raises(UserError, match=r"shards/info_extra.json: not valid JSON .* cannot be resumed"):
        G.generate_dataset("core", 1, out, cfg, tasks=names, progress=False)


@pytest.mark.parametrize("tasks", [",", "", " , ,"])
def test_generate_empty_task_list(tmp_path, capsys, tasks):
    from ecot_jax.data import generate as G

    out = tmp_path / "new"
    assert G.main(["--suite", "core", "--demos-per-task", "1", "--tasks", tasks, "--out", str(out)]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and f"--tasks {tasks!r} names no task; valid: " in errors[0], errors
    from ecot_jax.sim.tasks import get_suite

    assert errors[0].endswith(", ".join(t.name for t in get_suite("core").tasks))
    assert not out.exists()
    with pytest.raises(UserError, match="names no task"):
        from ecot_jax.config import load_config

        G.generate_dataset("core", 1, str(out), load_config("tiny"), tasks=[], progress=False)
    assert not out.exists()


# -- names that become paths stay inside their folder --------------------------------------


@pytest.mark.parametrize("name", ["../bad name", "../escape", "a/b", "/abs/path", "..", ".", "bad name", "", "1abc",
                                  "näme", "x\\y"])
def test_export_name_must_stay_inside_out(pristine, tmp_path, capsys, name):
    from ecot_jax.data import convert

    out = tmp_path / "export" / "X"
    assert convert.main(["--to-rlds", pristine, "--name", name, "--out", str(out)]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and f"--name {name!r} is not a valid dataset name" in errors[0], errors
    assert not (tmp_path / "export").exists()  # nothing written, inside --out or beside it


def test_export_name_valid():
    from ecot_jax.data import convert

    for name in ("ecot_jax_dataset", "libero_90", "A1"):
        assert convert.check_export_name(name) == name
