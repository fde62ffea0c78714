"""The JAX renderer on the sim core's real scenes, its env wiring, and the snapshot CLI.

Initial states come from the env's host-side `init_qpos` and host kinematics, so no MJX
step is compiled here; references come from mujoco.Renderer (EGL) in a subprocess.
"""

from __future__ import annotations

import json
import os
from types import SimpleNamespace

import jax
import mujoco
import numpy as np
import pytest

pytest.importorskip("ecot_jax.sim.env")

from ecot_jax.config import SimConfig  # noqa: E402
from ecot_jax.sim.env import make_env  # noqa: E402
from ecot_jax.sim.render import Renderer, attach  # noqa: E402
from ecot_jax.sim.tasks import get_suite  # noqa: E402
from tests.test_render import _ref_boxes, mujoco_reference, poses  # noqa: E402

SIZE = 64


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Per core scene (first 3): env, renderer, 2 distractor-split states, ours, the reference."""
    suite = get_suite("core")
    out = []
    for k, name in enumerate(suite.scenes[:3]):  # bounded test time as the suite grows
        env = make_env("core", name, SimConfig(image_size=SIZE), distractors=True)
        qpos = np.stack([env.init_qpos(i % len(env.tasks), 7 + i, "perturb_distractors") for i in range(2)])
        xpos, xmat = poses(env.mj_model, qpos)
        r = Renderer(env.mj_model, SIZE, camera="agentview")
        ours = jax.device_get(r.render(xpos, xmat))
        ref = mujoco_reference(tmp_path_factory.mktemp(f"s{k}"), env.cs.xml, qpos, SIZE, "agentview")
        out.append(dict(env=env, r=r, qpos=qpos, xpos=xpos, xmat=xmat, ours=ours, ref=ref))
    return out


def test_real_scenes_match_mujoco(scenes):
    n_objects = 0
    for s in scenes:
        r, ours = s["r"], s["ours"]
        _, ref_depth, ref_seg = s["ref"]
        objects = sorted(set(r.geom_objects[i] for i in range(r.ngeom) if r.visible[i]))
        groups = r.object_geom_ids(objects)
        for k in range(len(s["qpos"])):
            for ids in groups:
                ref_mask = np.isin(ref_seg[k], ids)
                if ref_mask.sum() <= 20:
                    continue
                mask = np.isin(ours["seg"][k], ids)
                assert (ref_mask & mask).sum() / (ref_mask | mask).sum() >= 0.9
                n_objects += 1
            fg = ref_seg[k] >= 0
            assert np.median(np.abs(ours["depth"][k][fg] - ref_depth[k][fg])) < 0.01
    assert n_objects >= 20


def test_real_scene_boxes_and_gripper(scenes):
    compared = 0
    for s in scenes:
        r, env = s["r"], s["env"]
        _, _, ref_seg = s["ref"]
        names = [mujoco.mj_id2name(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, i) for i in r.gripper_geom_ids]
        assert "pad_left" in names and "pad_right" in names and "wrist" not in names
        groups = r.object_geom_ids(list(env.object_bodies))
        boxes, vis = jax.device_get(r.boxes(s["ours"]["seg"], groups))
        uv, gvis = jax.device_get(r.gripper_pixel(s["ours"]["seg"]))
        for k in range(len(s["qpos"])):
            rb, _ = _ref_boxes(ref_seg[k], groups)
            for j, ids in enumerate(groups):
                if np.isin(ref_seg[k], ids).sum() > 20:
                    assert vis[k, j] and np.abs(boxes[k, j] - rb[j]).max() <= 2
                    compared += 1
            if np.isin(ref_seg[k], r.gripper_geom_ids).sum() > 20:
                gb, _ = _ref_boxes(ref_seg[k], [list(r.gripper_geom_ids)])
                centre = [(gb[0, 0] + gb[0, 2]) / 2, (gb[0, 1] + gb[0, 3]) / 2]
                assert gvis[k] and np.abs(uv[k] - centre).max() <= 2
                compared += 1
    assert compared >= 10


def test_attach_sets_env_observer(scenes):
    s = scenes[0]
    env = s["env"]
    assert attach(env).height == SIZE  # a new renderer at env.cfg.image_size
    r = attach(env, renderer=s["r"])  # reuse the compiled one for the check below
    assert r is s["r"]
    state = SimpleNamespace(data=SimpleNamespace(geom_xpos=s["xpos"], geom_xmat=s["xmat"]))
    obs = jax.device_get(env.observe(state))
    np.testing.assert_array_equal(obs["seg"], s["ours"]["seg"])
    np.testing.assert_array_equal(obs["rgb"], s["ours"]["rgb"])


def test_snapshot_cli_host_path(tmp_path, scenes):
    from ecot_jax.sim.snapshot import main

    out = tmp_path / "snap"
    rc = main(["--suite", "core", "--task", "0", "--seed", "3", "--split", "perturb_distractors",
               "--set", "sim.settle_steps=0", "--set", f"sim.image_size={SIZE}", "--out", str(out)])
    assert rc == 0
    for f in ("scene.xml", "qpos.npy", "camera.txt", "rgb.png", "depth.npy", "segmentation.npy",
              "geoms.json"):
        assert (out / f).is_file(), f
    assert (out / "camera.txt").read_text().strip() == "agentview"
    m = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    qpos = np.load(out / "qpos.npy")
    assert qpos.shape == (m.nq,)
    seg = np.load(out / "segmentation.npy")
    depth = np.load(out / "depth.npy")
    assert seg.shape == depth.shape == (SIZE, SIZE) and seg.dtype == np.int32
    import imageio.v3 as iio

    assert iio.imread(out / "rgb.png").shape == (SIZE, SIZE, 3)
    # re-rendering the saved model at the saved qpos reproduces the saved segmentation
    xpos, xmat = poses(m, qpos[None])
    assert scenes[0]["env"].scene == "kitchen_table" and m.ngeom == scenes[0]["r"].ngeom
    again = jax.device_get(scenes[0]["r"].render(xpos, xmat))
    assert (again["seg"][0] == seg).mean() > 0.999
    geoms = json.loads((out / "geoms.json").read_text())
    assert len(geoms) == m.ngeom
    assert not os.listdir(out) or all(".tmp" not in f for f in os.listdir(out))


@pytest.mark.parametrize("argv, msg", [
    (["--suite", "core", "--task", "99"], "tasks 0.."),
    (["--suite", "nope", "--task", "0"], "unknown suite"),
    (["--suite", "core", "--task", "0", "--split", "bad"], "standard"),
    (["--suite", "core", "--task", "0", "--steps", "-1"], "--steps"),
])
def test_snapshot_cli_errors(tmp_path, capsys, argv, msg):
    from ecot_jax.sim.snapshot import main

    assert main(argv + ["--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and msg in err and "Traceback" not in err
