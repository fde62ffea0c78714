"""Tests for the JAX ray caster (ecot_jax.sim.render) against mujoco.Renderer (EGL).

The reference images are rendered in a subprocess because MUJOCO_GL must be set before
mujoco is first imported. Scenes are LIBERO-like tabletops built here from primitives.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ecot_jax.sim.render import Renderer

SIZE = 64
N_SCENES = 5

SCENE_XML = """
<mujoco model="render_test">
  <visual><global offwidth="256" offheight="256"/></visual>
  <asset>
    <material name="wood" rgba="0.55 0.35 0.2 1" specular="0.2" shininess="0.3"/>
    <material name="steel" rgba="0.7 0.7 0.75 1" specular="0.8" shininess="0.8"/>
    <material name="glow" rgba="0.9 0.9 0.2 1" emission="0.3"/>
  </asset>
  <worldbody>
    <light name="top" pos="0 0 3" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>
    <light name="sun" directional="true" pos="0 0 4" dir="0.3 0.2 -1" diffuse="0.3 0.3 0.3"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.3 0.3 0.35 1"/>
    <body name="table" pos="0 0 0.875">
      <geom name="table_top" type="box" size="0.5 0.6 0.025" material="wood"/>
      <geom name="leg1" type="cylinder" size="0.025 0.43" pos="0.45 0.55 -0.45" material="steel"/>
      <geom name="leg2" type="cylinder" size="0.025 0.43" pos="-0.45 0.55 -0.45" material="steel"/>
      <geom name="leg3" type="cylinder" size="0.025 0.43" pos="0.45 -0.55 -0.45" material="steel"/>
      <geom name="leg4" type="cylinder" size="0.025 0.43" pos="-0.45 -0.55 -0.45" material="steel"/>
      <geom name="table_col" type="box" size="0.5 0.6 0.03" group="3"/>
    </body>
    <body name="red_box" pos="0 0 1"><freejoint/>
      <geom type="box" size="0.03 0.04 0.025" rgba="0.9 0.1 0.1 1"/></body>
    <body name="blue_sphere" pos="0 0 1"><freejoint/>
      <geom type="sphere" size="0.035" rgba="0.1 0.2 0.9 1"/></body>
    <body name="green_capsule" pos="0 0 1"><freejoint/>
      <geom type="capsule" size="0.02 0.04" rgba="0.1 0.8 0.2 1"/></body>
    <body name="yellow_cylinder" pos="0 0 1"><freejoint/>
      <geom type="cylinder" size="0.035 0.03" material="glow"/></body>
    <body name="purple_ellipsoid" pos="0 0 1"><freejoint/>
      <geom type="ellipsoid" size="0.05 0.03 0.02" rgba="0.6 0.2 0.7 1"/></body>
    <body name="bowl" pos="0 0 1"><freejoint/>
      <geom type="cylinder" size="0.05 0.005" pos="0 0 -0.025" rgba="0.9 0.9 0.9 1"/>
      <geom type="box" size="0.05 0.005 0.025" pos="0 0.045 0" rgba="0.9 0.9 0.9 1"/>
      <geom type="box" size="0.05 0.005 0.025" pos="0 -0.045 0" rgba="0.9 0.9 0.9 1"/>
      <geom type="box" size="0.005 0.05 0.025" pos="0.045 0 0" rgba="0.9 0.9 0.9 1"/>
      <geom type="box" size="0.005 0.05 0.025" pos="-0.045 0 0" rgba="0.9 0.9 0.9 1"/>
      <geom type="sphere" size="0.01" rgba="1 0 0 0"/></body>
    <body name="gripper" pos="0 0 1.1"><freejoint/>
      <geom name="hand" type="box" size="0.02 0.06 0.02" rgba="0.2 0.2 0.2 1"/>
      <camera name="wrist_cam" pos="0.12 0 0.1" xyaxes="0 -1 0 0.6 0 0.8" fovy="60"/>
      <body name="wrist_link" pos="0 0 0.07">
        <geom name="wrist" type="capsule" size="0.02 0.05" rgba="0.95 0.95 0.95 1"/></body>
      <body name="left_finger" pos="0 0.04 -0.045">
        <geom type="box" size="0.01 0.008 0.025" rgba="0.4 0.4 0.4 1"/></body>
      <body name="right_finger" pos="0 -0.04 -0.045">
        <geom type="box" size="0.01 0.008 0.025" rgba="0.4 0.4 0.4 1"/></body>
    </body>
    <camera name="agentview" pos="0.5886 0 1.4904" quat="0.6380 0.3048 0.3048 0.6380" fovy="45"/>
    <camera name="overhead" pos="0 0 2.2" xyaxes="0 -1 0 1 0 0" fovy="50"/>
  </worldbody>
</mujoco>
"""

OBJECTS = ["red_box", "blue_sphere", "green_capsule", "yellow_cylinder", "purple_ellipsoid",
           "bowl"]

REFERENCE_SCRIPT = textwrap.dedent("""
    import os, sys
    os.environ["MUJOCO_GL"] = "egl"
    import numpy as np, mujoco
    xml_path, qpos_path, out_path, size, camera = sys.argv[1:6]
    size = int(size)
    m = mujoco.MjModel.from_xml_path(xml_path)
    d = mujoco.MjData(m)
    qpos = np.load(qpos_path)
    opt = mujoco.MjvOption()
    opt.sitegroup[:] = 0
    r = mujoco.Renderer(m, size, size)
    rgb, depth, seg = [], [], []
    for q in qpos:
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        r.disable_depth_rendering(); r.disable_segmentation_rendering()
        r.update_scene(d, camera, opt); rgb.append(r.render().copy())
        r.enable_depth_rendering(); r.update_scene(d, camera, opt); depth.append(r.render().copy())
        r.disable_depth_rendering(); r.enable_segmentation_rendering()
        r.update_scene(d, camera, opt); s = r.render().copy()
        seg.append(np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1))
    np.savez(out_path, rgb=np.stack(rgb), depth=np.stack(depth), seg=np.stack(seg))
""")


def random_qpos(m: mujoco.MjModel, n: int, seed: int) -> np.ndarray:
    """n random states: free bodies placed on/above the table with random orientations."""
    rng = np.random.default_rng(seed)
    out = np.tile(m.qpos0, (n, 1))
    for k in range(n):
        for j in range(m.njnt):
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
                continue
            a = m.jnt_qposadr[j]
            body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.jnt_bodyid[j])
            z = rng.uniform(1.0, 1.15) if body == "gripper" else rng.uniform(0.93, 1.0)
            out[k, a:a + 3] = [rng.uniform(-0.25, 0.25), rng.uniform(-0.3, 0.3), z]
            q = rng.normal(size=4)
            if body == "gripper":  # mostly pointing down, like a tabletop grasp
                q = np.array([0.0, 1.0, 0.0, 0.0]) + 0.15 * q
            out[k, a + 3:a + 7] = q / np.linalg.norm(q)
    return out


def poses(m: mujoco.MjModel, qpos: np.ndarray):
    d = mujoco.MjData(m)
    xpos, xmat = [], []
    for q in qpos:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        xpos.append(d.geom_xpos.copy())
        xmat.append(d.geom_xmat.copy().reshape(-1, 3, 3))
    return np.stack(xpos).astype(np.float32), np.stack(xmat).astype(np.float32)


def mujoco_reference(tmp_path, xml: str, qpos: np.ndarray, size: int, camera: str):
    """Render with mujoco.Renderer (EGL) in a subprocess; skip cleanly if EGL is unavailable."""
    xml_path, qpos_path, out_path = (str(tmp_path / n) for n in ("s.xml", "q.npy", "ref.npz"))
    with open(xml_path, "w") as f:
        f.write(xml)
    np.save(qpos_path, qpos)
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    proc = subprocess.run([sys.executable, "-c", REFERENCE_SCRIPT, xml_path, qpos_path, out_path,
                           str(size), camera], env=env, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        pytest.skip("mujoco.Renderer with EGL is unavailable here: "
                    + (proc.stderr.strip().splitlines() or ["?"])[-1])
    ref = np.load(out_path)
    return ref["rgb"], ref["depth"], ref["seg"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    m = mujoco.MjModel.from_xml_string(SCENE_XML)
    qpos = random_qpos(m, N_SCENES, seed=0)
    xpos, xmat = poses(m, qpos)
    tmp = tmp_path_factory.mktemp("ref")
    ref = mujoco_reference(tmp, SCENE_XML, qpos, SIZE, "agentview")
    r = Renderer(m, SIZE, SIZE, camera="agentview")
    out = jax.device_get(r.render(xpos, xmat))
    return dict(m=m, qpos=qpos, xpos=xpos, xmat=xmat, ref=ref, r=r, out=out)


def test_shapes_and_dtypes(scene):
    out = scene["out"]
    assert out["rgb"].shape == (N_SCENES, SIZE, SIZE, 3) and out["rgb"].dtype == np.uint8
    assert out["depth"].shape == (N_SCENES, SIZE, SIZE) and out["depth"].dtype == np.float32
    assert out["seg"].shape == (N_SCENES, SIZE, SIZE) and out["seg"].dtype == np.int32


def test_segmentation_iou_and_depth_match_mujoco(scene):
    r, out = scene["r"], scene["out"]
    _, ref_depth, ref_seg = scene["ref"]
    # objects (top-level bodies and world geoms), plus each single-geom body on its own
    groups = [list(g) for g in {tuple(i for i in range(r.ngeom) if r.visible[i]
                                      and r.geom_objects[i] == o): 0
                                for o in set(r.geom_objects)}]
    groups = [g for g in groups if g]
    groups += [[i] for i in range(r.ngeom)
               if r.visible[i] and r.geom_names.count(r.geom_names[i]) == 1]
    checked = 0
    for k in range(N_SCENES):
        for ids in groups:
            ref_mask = np.isin(ref_seg[k], ids)
            if ref_mask.sum() <= 20:
                continue
            ours = np.isin(out["seg"][k], ids)
            iou = (ref_mask & ours).sum() / (ref_mask | ours).sum()
            assert iou >= 0.9, (k, [r.geom_names[i] for i in ids], iou)
            checked += 1
        fg = ref_seg[k] >= 0
        err = np.abs(out["depth"][k][fg] - ref_depth[k][fg])
        assert np.median(err) < 0.01, np.median(err)
        # background depth equals MuJoCo's far plane
        bg = (ref_seg[k] < 0) & (out["seg"][k] < 0)
        np.testing.assert_allclose(out["depth"][k][bg], ref_depth[k][bg], rtol=1e-3)
    assert checked >= 5 * N_SCENES
    # overall pixel agreement of the geom ids
    assert (out["seg"] == ref_seg).mean() > 0.97


def test_rgb_close_to_mujoco(scene):
    ref_rgb, _, ref_seg = scene["ref"]
    out = scene["out"]
    same = out["seg"] == ref_seg
    err = np.abs(out["rgb"].astype(np.int32) - ref_rgb.astype(np.int32))[same]
    # lighting follows MuJoCo's model; allow for its per-vertex/tesselation differences
    assert np.median(err) <= 12, np.median(err)
    assert err.mean() < 25, err.mean()


def test_objects_distinguishable_by_colour(scene):
    r, out = scene["r"], scene["out"]
    ids = r.object_geom_ids(OBJECTS[:5])
    means = []
    for k in range(N_SCENES):
        for g in ids:
            mask = np.isin(out["seg"][k], g)
            if mask.sum() > 5:
                means.append((g[0], out["rgb"][k][mask].mean(0)))
    colours = {}
    for g, c in means:
        colours.setdefault(g, []).append(c)
    avg = {g: np.mean(c, 0) for g, c in colours.items()}
    keys = list(avg)
    for i in range(len(keys)):
        for j in range(i + 1, len(keys)):
            assert np.abs(avg[keys[i]] - avg[keys[j]]).max() > 30


def _ref_boxes(seg, groups):
    boxes, vis = [], []
    for ids in groups:
        mask = np.isin(seg, ids)
        if not mask.any():
            boxes.append([-1] * 4)
            vis.append(False)
            continue
        ys, xs = np.nonzero(mask)
        boxes.append([xs.min(), ys.min(), xs.max(), ys.max()])
        vis.append(True)
    return np.array(boxes), np.array(vis)


def test_boxes_and_gripper_match_mujoco(scene):
    r, out = scene["r"], scene["out"]
    _, _, ref_seg = scene["ref"]
    groups = r.object_geom_ids(OBJECTS)
    boxes, vis = jax.device_get(jax.jit(lambda s: r.boxes(s, groups))(out["seg"]))
    assert boxes.shape == (N_SCENES, len(OBJECTS), 4) and vis.shape == (N_SCENES, len(OBJECTS))
    grip = r.object_geom_ids(["gripper"])[0]
    assert sorted(r.gripper_geom_ids) == sorted(
        [i for i in grip if "finger" in r.geom_names[i]]
        + [mujoco.mj_name2id(scene["m"], mujoco.mjtObj.mjOBJ_GEOM, "hand")])
    uv, gvis = jax.device_get(r.gripper_pixel(out["seg"]))
    compared = 0
    for k in range(N_SCENES):
        rb, rv = _ref_boxes(ref_seg[k], groups)
        for j, ids in enumerate(groups):
            if np.isin(ref_seg[k], ids).sum() > 20:
                assert vis[k, j]
                assert np.abs(boxes[k, j] - rb[j]).max() <= 2, (k, OBJECTS[j], boxes[k, j], rb[j])
                compared += 1
            if not np.isin(out["seg"][k], ids).any():
                assert not vis[k, j] and (boxes[k, j] == -1).all()
        gb, gv = _ref_boxes(ref_seg[k], [list(r.gripper_geom_ids)])
        if np.isin(ref_seg[k], r.gripper_geom_ids).sum() > 20:
            assert gvis[k]
            centre = np.array([(gb[0, 0] + gb[0, 2]) / 2, (gb[0, 1] + gb[0, 3]) / 2])
            assert np.abs(uv[k] - centre).max() <= 2, (uv[k], centre)
            compared += 1
    assert compared >= N_SCENES * 3


def test_boxes_exact_on_synthetic_seg():
    m = mujoco.MjModel.from_xml_string(SCENE_XML)
    r = Renderer(m, 16, 16, camera="agentview")
    seg = -np.ones((2, 16, 16), np.int32)
    seg[0, 3:6, 4:10] = 7
    seg[0, 12, 1] = 8
    seg[1, 0:16, 15] = 8
    boxes, vis = jax.device_get(r.boxes(seg, [[7], [8], [7, 8], [9]]))
    np.testing.assert_array_equal(boxes[0], [[4, 3, 9, 5], [1, 12, 1, 12], [1, 3, 9, 12], [-1] * 4])
    np.testing.assert_array_equal(vis[0], [True, True, True, False])
    np.testing.assert_array_equal(boxes[1, 1], [15, 0, 15, 15])
    np.testing.assert_array_equal(vis[1], [False, True, True, False])
    _, vis2 = jax.device_get(r.boxes(seg, [[7], [8]], min_pixels=2))
    np.testing.assert_array_equal(vis2[0], [True, False])


def test_project_matches_rendered_depth_and_pixels(scene):
    r, out, m = scene["r"], scene["out"], scene["m"]
    # the centres of visible spheres: projected pixel is inside the segment, depth consistent
    gid = m.body("blue_sphere").geomadr[0]
    checked = 0
    for k in range(N_SCENES):
        u, v, dep = jax.device_get(r.project(scene["xpos"][k, gid]))
        mask = out["seg"][k] == gid
        ys, xs = np.nonzero(mask)
        if mask.sum() < 20 or min(xs.min(), ys.min()) == 0 or max(xs.max(), ys.max()) == SIZE - 1:
            continue  # too small or cut by the image border
        checked += 1
        assert abs(u - xs.mean()) < 1.5 and abs(v - ys.mean()) < 1.5
        surf = out["depth"][k][int(round(float(v))), int(round(float(u)))]
        assert dep - 0.035 - 0.005 < surf < dep
    assert checked >= 2
    # projection of every hit pixel's 3-D point lands on that pixel
    k = 0
    h = w = SIZE
    rows, cols = np.mgrid[0:h, 0:w]
    x_c = (cols + 0.5 - w / 2) / r.focal * out["depth"][k]
    y_c = (h / 2 - rows - 0.5) / r.focal * out["depth"][k]
    pc = np.stack([x_c, y_c, -out["depth"][k]], -1)
    pw = pc @ r.cam_xmat.T + r.cam_xpos
    u, v, dep = jax.device_get(r.project(pw))
    np.testing.assert_allclose(u, cols, atol=1e-2)
    np.testing.assert_allclose(v, rows, atol=1e-2)
    np.testing.assert_allclose(dep, out["depth"][k], rtol=1e-4)


def test_second_camera_and_resolution(tmp_path):
    """Another fixed camera, a non-square image, and chunked batches agree with MuJoCo."""
    m = mujoco.MjModel.from_xml_string(SCENE_XML)
    qpos = random_qpos(m, 3, seed=1)
    xpos, xmat = poses(m, qpos)
    _, ref_depth, ref_seg = mujoco_reference(tmp_path, SCENE_XML, qpos, 48, "overhead")
    r = Renderer(m, 48, camera="overhead", batch_chunk=2)
    out = jax.device_get(r.render(xpos, xmat))
    assert out["seg"].shape == (3, 48, 48)
    assert (out["seg"] == ref_seg).mean() > 0.97
    fg = ref_seg >= 0
    assert np.median(np.abs(out["depth"][fg] - ref_depth[fg])) < 0.01
    # chunked (lax.map) and unchunked paths agree exactly
    r2 = Renderer(m, 48, camera="overhead", batch_chunk=8)
    out2 = jax.device_get(r2.render(xpos, xmat))
    for key in ("rgb", "depth", "seg"):
        np.testing.assert_array_equal(out[key], out2[key])


def test_moving_camera(tmp_path):
    """A camera on a moving body reads its pose per environment (cam_xpos / cam_xmat)."""
    m = mujoco.MjModel.from_xml_string(SCENE_XML)
    qpos = random_qpos(m, 2, seed=2)
    xpos, xmat = poses(m, qpos)
    d = mujoco.MjData(m)
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "wrist_cam")
    cam_pos, cam_mat = [], []
    for q in qpos:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        cam_pos.append(d.cam_xpos[cid].copy())
        cam_mat.append(d.cam_xmat[cid].reshape(3, 3).copy())
    _, ref_depth, ref_seg = mujoco_reference(tmp_path, SCENE_XML, qpos, 32, "wrist_cam")
    r = Renderer(m, 32, camera="wrist_cam")
    assert not r.static_camera
    with pytest.raises(ValueError, match="moves"):
        r.render(xpos, xmat)
    out = jax.device_get(r.render(xpos, xmat, np.stack(cam_pos), np.stack(cam_mat)))
    assert (out["seg"] == ref_seg).mean() > 0.97
    fg = ref_seg >= 0
    assert np.median(np.abs(out["depth"][fg] - ref_depth[fg])) < 0.01


def test_render_data_from_mjx(scene):
    """render_data reads a batched mjx.Data (field names, [B,G,3,3] geom_xmat)."""
    from mujoco import mjx

    m = mujoco.MjModel.from_xml_string(SCENE_XML)
    m.geom_contype[:] = 0  # visual-only copy: MJX has no box-cylinder collision
    m.geom_conaffinity[:] = 0
    mx = mjx.put_model(m, impl="jax")
    data = jax.vmap(lambda _: mjx.make_data(mx))(jnp.arange(2))
    data = data.replace(geom_xpos=jnp.asarray(scene["xpos"][:2]),
                        geom_xmat=jnp.asarray(scene["xmat"][:2]))
    out = jax.device_get(scene["r"].render_data(data))
    np.testing.assert_array_equal(out["seg"], scene["out"]["seg"][:2])
    np.testing.assert_array_equal(out["rgb"], scene["out"]["rgb"][:2])


def test_errors():
    bad_mesh = """<mujoco><asset><mesh name="t" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset>
      <worldbody><geom type="mesh" mesh="t"/><camera name="c" pos="0 0 1"/></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(bad_mesh)
    with pytest.raises(ValueError, match="mesh"):
        Renderer(m, 32, camera="c")
    hidden = bad_mesh.replace('mesh="t"/>', 'mesh="t" group="3"/>')
    Renderer(mujoco.MjModel.from_xml_string(hidden), 32, camera="c")  # hidden meshes are fine
    m2 = mujoco.MjModel.from_xml_string(SCENE_XML)
    with pytest.raises(ValueError, match="agentview"):
        Renderer(m2, 32, camera="nope")
    with pytest.raises(ValueError, match="height"):
        Renderer(m2, 8, camera="agentview")
    r = Renderer(m2, 16, camera="agentview")
    with pytest.raises(ValueError, match="geom_xpos"):
        r.render(np.zeros((2, 3, 3)), np.zeros((2, 3, 3, 3)))
    with pytest.raises(ValueError, match="no visible geom"):
        r.object_geom_ids(["ghost"])
