"""Spreading scenes over worker processes: sim.check, data.generate and rollout give the same
results as one process (the pieces are checked directly; one real parallel run each for
generate and rollout, on two core scenes)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ecot_jax.sim import check as C


def test_balance_keeps_whole_scenes_and_evens_the_load():
    from ecot_jax.workers import balance

    w = {"a": 7, "b": 6, "c": 5, "d": 2, "e": 2, "f": 1}
    groups = balance(w, 3)
    assert sorted(s for g in groups for s in g) == sorted(w)
    loads = sorted(sum(w[s] for s in g) for g in groups)
    assert loads == [7, 8, 8]
    assert balance({"a": 7, "b": 6}, 8) == [["a"], ["b"]]  # never more groups than scenes


def test_parse_splits():
    assert C.parse_splits(["all"]) == ["standard", "perturb", "perturb_distractors"]
    assert C.parse_splits(["perturb", "standard", "perturb"]) == ["perturb", "standard"]
    assert C.parse_splits(["perturb_distractors,perturb"]) == ["perturb_distractors", "perturb"]
    assert C.parse_splits(["perturb", "all"]) == ["perturb", "standard", "perturb_distractors"]
    with pytest.raises(Exception, match="'sideways'.*standard, perturb, perturb_distractors"):
        C.parse_splits(["sideways"])


def test_strip_drops_options_and_their_values():
    argv = ["--suite", "core", "--split", "standard", "perturb", "--seeds", "5", "--json=x.json",
            "--scenes", "a", "b", "--set", "sim.max_steps=20", "--workers", "3"]
    assert C._strip(argv, {"--json", "--scenes", "--workers"}) == ["--seeds", "5", "--set", "sim.max_steps=20"]


def _row(scene, name, s):
    return {"name": name, "scene": scene, "instruction": name, "expert_success": s, "episodes": 2,
            "failed_seeds": [] if s == 1 else [0]}


def test_merge_orders_rows_by_scene_and_sums_rates():
    p1 = {"suite": "x", "seeds": 2, "seed_start": 0, "control_steps": 100, "timed_seconds": 1.0, "platform": "cpu",
          "splits": {"standard": {"tasks": [_row("b", "b1", 1.0)]}}}
    p2 = {"suite": "x", "seeds": 2, "seed_start": 0, "control_steps": 300, "timed_seconds": 1.0, "platform": "cpu",
          "splits": {"standard": {"tasks": [_row("a", "a1", 0.5), _row("a", "a2", 1.0)]}}}
    m = C.merge([p1, p2], ["a", "b"])
    assert [r["name"] for r in m["splits"]["standard"]["tasks"]] == ["a1", "a2", "b1"]
    assert m["splits"]["standard"]["mean"] == pytest.approx(2.5 / 3)
    assert m["control_steps_per_s"] == pytest.approx(200.0)


def test_check_cli_several_splits_one_compile(tmp_path):
    out = tmp_path / "c.json"
    env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    r = subprocess.run([sys.executable, "-m", "ecot_jax.sim.check", "--suite", "core", "--scenes", "kitchen_microwave",
                        "--seeds", "2", "--split", "standard", "perturb", "--set", "sim.max_steps=40",
                        "--json", str(out)], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert list(res["splits"]) == ["standard", "perturb"]
    for s in res["splits"].values():
        assert [t["scene"] for t in s["tasks"]] == ["kitchen_microwave"] * 2
        assert all(t["episodes"] == 2 and len(t["failed_seeds"]) == round(2 * (1 - t["expert_success"]))
                   for t in s["tasks"])
    assert "## split perturb" in r.stdout
    bad = subprocess.run([sys.executable, "-m", "ecot_jax.sim.check", "--split", "sideways"], capture_output=True,
                         text=True, env=env, timeout=300)
    assert bad.returncode == 2 and "'sideways'" in bad.stderr


def test_rollout_merge_results():
    from ecot_jax.eval.report import merge_results

    def part(tasks, eps, rate, batch1=True):
        t = {"episodes": eps, "actions_per_decision": 10, "decisions_per_s_batched": rate,
             "generated_tokens_per_decision": 7.0}
        if batch1:  # the parallel evaluation's first worker alone times batch 1
            t.update(decision_hz_batch1=10.0, control_hz_batch1=100.0, decision_latency_batch1_s=0.1)
        return {"suite": "s", "policy": "checkpoint", "seeds": 2, "seed_start": 0,
                "splits": {"standard": {"tasks": tasks}}, "timing": t}

    m = merge_results([part({"a": {"successes": 2, "trials": 2}}, 2, 50.0),
                       part({"b": {"successes": 0, "trials": 2}, "c": {"successes": 1, "trials": 2}}, 4, 30.0,
                            batch1=False)],
                      wall=60.0)
    assert m["timing"]["decision_hz_batch1"] == pytest.approx(10.0)
    st = m["splits"]["standard"]
    assert st["episodes"] == 6 and st["mean"] == pytest.approx(0.5)
    assert st["stderr"] == pytest.approx(np.sqrt(0.25 / 6))
    assert list(st["tasks"]) == ["a", "b", "c"]
    assert m["timing"]["episodes_per_min"] == pytest.approx(6.0)
    assert m["timing"]["decisions_per_s_batched"] == pytest.approx(80.0)
    assert m["timing"]["control_hz_batched"] == pytest.approx(800.0)


def test_rollout_with_two_workers_covers_every_task(tmp_path):
    from ecot_jax.config import load_config
    from ecot_jax.rollout import evaluate
    from ecot_jax.sim.tasks import get_suite

    # the stove group is test_rollout's noop evaluation (same shapes: its programs come from
    # the compilation cache); the microwave group compiles in its own worker
    suite = get_suite("core")
    tasks = ["kitchen_stove/turn_on_the_stove", "kitchen_stove/put_the_moka_pot_on_the_stove"] + \
        [t.name for t in suite.tasks_in_scene("kitchen_microwave")]
    cfg = load_config(overrides=["sim.suite=core", "sim.image_size=32", "sim.max_steps=30", "eval.seeds=2",
                                 "eval.workers=2", "eval.compile_slots=1", "eval.tasks=[" + ", ".join(tasks) + "]"])
    res = evaluate(cfg, policy_kind="noop", out=str(tmp_path / "ev"), progress=False)
    # one compile slot: the scenes built one at a time, and each worker says how long it waited
    assert res["timing"]["compile_slots"] == 1
    assert sorted(sc for w in res["timing"]["worker_s"] for sc in w["compile_wait_s"]) == \
        ["kitchen_microwave", "kitchen_stove"]
    st = res["splits"]["standard"]
    assert sorted(st["tasks"]) == sorted(tasks)
    assert all(v == {"successes": 0, "trials": 2} for v in st["tasks"].values())
    assert res["timing"]["workers"] == 2 and res["timing"]["episodes"] == 2 * len(tasks)
    assert json.loads((tmp_path / "ev" / "results.json").read_text())["splits"]["standard"]["episodes"] == 8
    # the workers' parts stay (journals, results), their compile slots do not
    assert (tmp_path / "ev" / ".parts" / "k01" / "progress.jsonl").exists()
    assert not (tmp_path / "ev" / ".parts" / "slots").exists()
    # resuming the finished evaluation: each worker finds its part finished; nothing changes
    before = (tmp_path / "ev" / "results.json").read_text()
    again = evaluate(cfg, policy_kind="noop", out=str(tmp_path / "ev"), progress=False, resume=True)
    assert (tmp_path / "ev" / "results.json").read_text() == before and again == json.loads(before)


def test_check_resume_skips_finished_scenes_and_refuses_other_settings(tmp_path):
    """A results file that already holds the scene: --resume compiles and runs nothing."""
    env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    f = tmp_path / "c.json"
    row = _row("kitchen_microwave", "kitchen_microwave/open_the_microwave", 1.0)
    f.write_text(json.dumps({"suite": "core", "seeds": 2, "seed_start": 0, "scenes_done": ["kitchen_microwave"],
                             "splits": {"standard": {"mean": 1.0, "tasks": [row]}},
                             "control_steps": 10, "timed_seconds": 1.0}))
    base = [sys.executable, "-m", "ecot_jax.sim.check", "--suite", "core", "--seeds", "2", "--json", str(f)]
    r = subprocess.run(base + ["--scenes", "kitchen_microwave", "--resume"], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "open_the_microwave" in r.stdout or "kitchen_microwave" in r.stdout
    assert json.loads(f.read_text())["complete"] is True
    bad = subprocess.run(base + ["--seeds", "3", "--resume"], capture_output=True, text=True, env=env, timeout=300)
    assert bad.returncode == 2 and "seeds=2" in bad.stderr and "seeds=3" in bad.stderr


def test_merge_of_partial_results_lists_missing_scenes():
    p1 = {"suite": "x", "seeds": 2, "seed_start": 0, "scenes_done": ["b"], "control_steps": 1, "timed_seconds": 1.0,
          "splits": {"standard": {"tasks": [_row("b", "b1", 1.0)]}}}
    m = C.merge([p1], ["a", "b"])
    assert m["complete"] is False and m["scenes_done"] == ["b"]


def test_parallel_runs_share_one_tokenizer_fit(tmp_path):
    """Two runs that start together on one dataset: one fits the tokenizers, the other waits
    for it and loads them (the sweep's shared-GPU runs used to collide on the cache)."""
    from conftest import write_synthetic_dataset

    data = write_synthetic_dataset(str(tmp_path / "ds"))
    code = f"""
import logging, sys
logging.basicConfig(level=logging.INFO)
from ecot_jax.config import load_config
from ecot_jax.data.store import open_dataset
from ecot_jax.tokenize.cache import prepare_tokenizers
cfg = load_config(overrides=["tokenizer.vq_steps=30", "tokenizer.text_vocab=300"])
t = prepare_tokenizers(cfg, open_dataset({data!r}), {data!r}, sys.argv[1])
print("DIR", t.action_dir, t.action_codes.shape)
"""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=root)
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path / f"out{i}")], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, e[-3000:]
    dirs = {[ln for ln in o.splitlines() if ln.startswith("DIR")][0] for o, _ in outs}
    assert len(dirs) == 1  # the same tokenizer dir and codes shape for both
    assert sum(e.count("fitting the residual VQ") for _, e in outs) == 1
    assert sum(e.count("fitting the text BPE") for _, e in outs) == 1
    cache = os.path.join(data, "tokenizers")
    assert not [d for d in os.listdir(cache) if ".tmp" in d]


def test_resume_also_reads_parts_of_stopped_workers(tmp_path):
    """Workers stopped before the merge leave their per-scene parts: --resume counts them."""
    env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    f = tmp_path / "c.json"
    (tmp_path / "c.json.parts").mkdir()
    row = _row("kitchen_microwave", "kitchen_microwave/open_the_microwave", 1.0)
    (tmp_path / "c.json.parts" / "part0.json").write_text(json.dumps(
        {"suite": "core", "seeds": 2, "seed_start": 0, "scenes_done": ["kitchen_microwave"],
         "splits": {"standard": {"mean": 1.0, "tasks": [row]}}, "control_steps": 10, "timed_seconds": 1.0}))
    r = subprocess.run([sys.executable, "-m", "ecot_jax.sim.check", "--suite", "core", "--seeds", "2", "--json",
                        str(f), "--scenes", "kitchen_microwave", "--resume"], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(f.read_text())
    assert res["complete"] is True and len(res["splits"]["standard"]["tasks"]) == 1


def test_children_end_with_their_parent():
    """A worker or run started by workers.popen gets SIGTERM when its parent is killed (even by
    SIGKILL), so no orphan goes on writing into outputs that a re-run writes too (Linux)."""
    import subprocess
    import sys
    import time

    if not sys.platform.startswith("linux"):
        pytest.skip("parent-death signal is Linux-only")
    child_code = "from ecot_jax.workers import die_with_parent_if_asked as d; d(); import time; time.sleep(120)"
    code = ("import sys, time; from ecot_jax.workers import popen; "
            f"p = popen([sys.executable, '-c', {child_code!r}]); print(p.pid, flush=True); "
            "time.sleep(120)")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    parent.kill()
    parent.wait()

    def alive(pid):
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().split(")")[-1].split()[0] != "Z"  # a zombie has ended
        except FileNotFoundError:
            return False

    deadline = time.time() + 10
    while alive(child) and time.time() < deadline:
        time.sleep(0.1)
    assert not alive(child)


def test_compile_slots_admit_n_holders_and_free_a_slot_on_release(tmp_path):
    """At most n holders at a time (flock on n files); a waiter gets the slot a holder releases,
    and closing the descriptor (as a dying process does) is the release."""
    import threading
    import time

    from ecot_jax.workers import CompileSlots

    assert not CompileSlots(None, 2).active and CompileSlots(None, 2).acquire() == 0.0
    assert not CompileSlots(str(tmp_path), 0).active
    a, b, c = (CompileSlots(str(tmp_path), 2) for _ in range(3))
    a.acquire()
    b.acquire()
    waited = []
    th = threading.Thread(target=lambda: waited.append(c.acquire(poll_s=0.02)))
    th.start()
    time.sleep(0.4)
    assert th.is_alive() and not waited  # both slots are held
    b.release()
    th.join(5)
    assert waited and waited[0] >= 0.3
    b.release()  # releasing twice is harmless
    assert not CompileSlots(str(tmp_path), 2)._try_all()  # a and c hold both
    a.release()
    c.release()
    d = CompileSlots(str(tmp_path), 2)
    assert d.acquire() < 0.1
    d.release()
