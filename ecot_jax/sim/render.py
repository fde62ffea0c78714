"""Batched camera rendering in JAX: RGB, z-depth and geom segmentation from MJX states.

A ray caster for scenes built from MuJoCo primitives (plane, sphere, capsule, ellipsoid,
cylinder, box). Everything that does not change during a rollout (camera intrinsics,
per-geom type, size, colour and material, lights, visibility) is precomputed on the host;
the per-step work is one jitted, vmapped function of the geom poses.

    r = Renderer(mj_model, height=128, width=128, camera="agentview")
    r = make_renderer(mj_model, sim_cfg)      # square, at SimConfig.image_size (16..512)
    r = attach(env)                           # env.set_observer: env.observe(state) -> out
    out = r.render(geom_xpos, geom_xmat)      # [B,G,3], [B,G,3,3] -> dict of arrays
    out = r.render_data(mjx_data_batch)       # same, reading the poses from a batched mjx.Data
    out["rgb"]    # uint8   [B,H,W,3]
    out["depth"]  # float32 [B,H,W]  metres along the camera's -z axis (z-depth), as
                  #                  mujoco.Renderer's depth mode; background = zfar
    out["seg"]    # int32   [B,H,W]  MuJoCo geom id of the visible surface, -1 background
    r.geom_names            # geom id -> body name (geom name for world-body geoms)
    r.geom_objects          # geom id -> object name (the body's top-level body below world)
    r.object_geom_ids(["bowl", ...])         # object/body name -> geom ids
    boxes, visible = r.boxes(seg, object_geom_ids)   # int32 [B,N,4] (x1,y1,x2,y2), bool [B,N]
    uv, visible = r.gripper_pixel(seg)       # float32 [B,2] (x=column, y=row), bool [B]
                  # centre of the union box of r.gripper_geom_ids: visible geoms whose own
                  # name (else body name) matches finger|gripper|hand|pad|palm
    u, v, depth = r.project(points_world)    # [...,3] -> [...] each (pixel-centre units)

Conventions match mujoco.Renderer: image row 0 is the top, the camera looks along its -z
axis with +y up, `fovy` is the vertical field of view, pixel (row i, column j) is the ray
through its centre, surfaces nearer than znear*extent or farther than zfar*extent are
clipped, and visibility follows MuJoCo's default: geom groups 0-2 with non-zero alpha
(`visible_groups` changes it). Colour follows MuJoCo's fixed-function model (geom rgba, or
the material's rgba when the geom keeps the default rgba; emission; ambient, diffuse and
Blinn-Phong specular from the headlight and the model's lights, with spot cones and
attenuation; no shadows, textures or reflections).

Performance design: geoms are grouped by type on the host, so each group's ray-primitive
test is one branch-free elementwise expression over (pixels x geoms) in the geom's local
frame, reduced with a fused (min, argmin) reduction; shading then runs once per pixel on
the winning geom only. The batch is processed in chunks (`batch_chunk`) with `lax.map` to
bound memory, so 1,024 environments fit in one call. Lights are taken at the model's
reference pose (lights on moving bodies do not follow them).
"""

from __future__ import annotations

import re
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

_PLANE, _HFIELD, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH = (
    int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_HFIELD),
    int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID), int(mujoco.mjtGeom.mjGEOM_CYLINDER),
    int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_MESH))
_SUPPORTED = (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX)
_TYPE_NAMES = {int(v): k.replace("mjGEOM_", "").lower() for k, v in mujoco.mjtGeom.__members__.items()}

_MISS = 1e10  # "no hit" distance; finite so that 0 * miss never produces NaN
_GRIPPER_PATTERN = r"finger|gripper|hand|pad|palm"


def _name(m: mujoco.MjModel, obj: mujoco.mjtObj, i: int) -> str:
    return mujoco.mj_id2name(m, obj, i) or ""


# --------------------------------------------------------------------------------------
# Ray-primitive intersection, elementwise over broadcast (pixel, geom) arrays.
# Rays are o + t d with d NOT normalised: the camera-frame direction has z = -1, so the
# ray parameter t is the z-depth directly. Every function returns t (or _MISS).
# --------------------------------------------------------------------------------------


def _valid(t, near, far):
    return (t > near) & (t < far)


def _quadric_first(a, b, c, near, far):
    """Entry root of a t^2 + 2 b t + c = 0 (a > 0), if in (near, far).

    Only entry points count: like MuJoCo's renderer (back faces culled), a solid seen from
    inside, or entered before the near plane, is invisible.
    """
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t = (-b - sq) / jnp.maximum(a, 1e-30)
    return jnp.where((disc >= 0.0) & _valid(t, near, far), t, _MISS)


def _hit_sphere(o, d, size, near, far):
    (ox, oy, oz), (dx, dy, dz), r = o, d, size[0]
    a = dx * dx + dy * dy + dz * dz
    b = ox * dx + oy * dy + oz * dz
    c = ox * ox + oy * oy + oz * oz - r * r
    return _quadric_first(a, b, c, near, far)


def _hit_ellipsoid(o, d, size, near, far):
    inv = [1.0 / s for s in size]
    o2 = tuple(oi * s for oi, s in zip(o, inv))
    d2 = tuple(di * s for di, s in zip(d, inv))
    return _hit_sphere(o2, d2, (1.0,), near, far)


def _hit_side(o, d, r, h, near, far):
    """Side of the z-aligned cylinder of radius r, |z| <= h."""
    (ox, oy, oz), (dx, dy, dz) = o, d
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r * r
    t = _quadric_first(a, b, c, near, far)
    z = oz + t * dz
    return jnp.where(jnp.abs(z) <= h, t, _MISS)


def _hit_capsule(o, d, size, near, far):
    r, h = size[0], size[1]
    (ox, oy, oz) = o
    t = _hit_side(o, d, r, h, near, far)
    t = jnp.minimum(t, _hit_sphere((ox, oy, oz - h), d, (r,), near, far))
    return jnp.minimum(t, _hit_sphere((ox, oy, oz + h), d, (r,), near, far))


def _hit_cylinder(o, d, size, near, far):
    r, h = size[0], size[1]
    (ox, oy, oz), (dx, dy, dz) = o, d
    t = _hit_side(o, d, r, h, near, far)
    inv_dz = 1.0 / jnp.where(jnp.abs(dz) > 1e-12, dz, 1e-12)
    for zc, entering in ((h, dz < 0), (-h, dz > 0)):  # caps count only when entered
        tc = (zc - oz) * inv_dz
        x = ox + tc * dx
        y = oy + tc * dy
        ok = (x * x + y * y <= r * r) & entering & _valid(tc, near, far)
        t = jnp.minimum(t, jnp.where(ok, tc, _MISS))
    return t


def _hit_box(o, d, size, near, far):
    tnear, tfar = -jnp.inf, jnp.inf
    for oi, di, si in zip(o, d, size):
        inv = 1.0 / jnp.where(jnp.abs(di) > 1e-12, di, 1e-12)
        t1 = (-si - oi) * inv
        t2 = (si - oi) * inv
        tnear = jnp.maximum(tnear, jnp.minimum(t1, t2))
        tfar = jnp.minimum(tfar, jnp.maximum(t1, t2))
    return jnp.where((tnear <= tfar) & _valid(tnear, near, far), tnear, _MISS)  # entry only


def _hit_plane(o, d, size, near, far):
    """Finite (or, for size 0, infinite) plane z = 0; two-sided, as MuJoCo draws planes."""
    (ox, oy, oz), (dx, dy, dz) = o, d
    inv_dz = 1.0 / jnp.where(jnp.abs(dz) > 1e-12, dz, 1e-12)
    t = -oz * inv_dz
    x = ox + t * dx
    y = oy + t * dy
    sx, sy = size[0], size[1]
    inside = ((sx <= 0) | (jnp.abs(x) <= sx)) & ((sy <= 0) | (jnp.abs(y) <= sy))
    return jnp.where(inside & _valid(t, near, far), t, _MISS)


_HIT = {_PLANE: _hit_plane, _SPHERE: _hit_sphere, _CAPSULE: _hit_capsule,
        _ELLIPSOID: _hit_ellipsoid, _CYLINDER: _hit_cylinder, _BOX: _hit_box}


def _min_argmin(t, ids):
    """Fused (min, argmin) over the last axis: t [P,G] float, ids [G] int -> ([P], [P])."""
    ids_b = jnp.broadcast_to(ids, t.shape)

    def pick(a, b):
        (ta, ia), (tb, ib) = a, b
        take_b = (tb < ta) | ((tb == ta) & (ib < ia))
        return jnp.where(take_b, tb, ta), jnp.where(take_b, ib, ia)

    return jax.lax.reduce((t, ids_b), (np.float32(_MISS), np.int32(-1)), pick, (t.ndim - 1,))


# --------------------------------------------------------------------------------------
# The renderer
# --------------------------------------------------------------------------------------


def make_renderer(mj_model: mujoco.MjModel, sim_cfg=None, camera: str = "agentview",
                  **kwargs) -> "Renderer":
    """A Renderer at the configured square resolution (SimConfig.image_size, default 128; its
    bounds are the config's)."""
    size = 128 if sim_cfg is None else int(sim_cfg.image_size)
    return Renderer(mj_model, size, size, camera=camera, **kwargs)


def attach(env, sim_cfg=None, camera: str = "agentview", renderer: Optional["Renderer"] = None,
           **kwargs) -> "Renderer":
    """Install a Renderer for env.mj_model as the env's observer (made here unless given).

    After this, `env.observe(state)` returns {"rgb", "depth", "seg"} for the batched state
    (read from state.data). sim_cfg defaults to env.cfg (for SimConfig.image_size).
    """
    r = renderer
    if r is None:
        r = make_renderer(env.mj_model, sim_cfg if sim_cfg is not None else getattr(env, "cfg", None),
                          camera, **kwargs)
    elif r.ngeom != env.mj_model.ngeom:
        raise ValueError(f"renderer was made for a model with {r.ngeom} geoms; the env has "
                         f"{env.mj_model.ngeom}")
    env.set_observer(lambda _env, state: r.render_data(state.data))
    return r


class Renderer:
    """Batched JAX ray caster for one fixed camera of a primitive-only MuJoCo model."""

    def __init__(self, mj_model: mujoco.MjModel, height: int = 128, width: Optional[int] = None,
                 camera: str | int = "agentview", *, batch_chunk: int = 256,
                 visible_groups: Sequence[int] = (0, 1, 2),
                 gripper_geom_ids: Optional[Sequence[int]] = None,
                 background: Sequence[float] = (0.0, 0.0, 0.0)):
        width = height if width is None else width
        for name, v in (("height", height), ("width", width)):
            if not isinstance(v, (int, np.integer)) or not 16 <= int(v) <= 1024:
                raise ValueError(f"render {name}={v!r} is not valid: use an integer in 16..1024 "
                                 "(sim.image_size takes 16..512, default 128)")
        if batch_chunk < 1:
            raise ValueError(f"batch_chunk={batch_chunk} must be >= 1")
        m = mj_model
        self.mj_model = m
        self.height, self.width = int(height), int(width)
        self.batch_chunk = int(batch_chunk)
        self.ngeom = int(m.ngeom)

        # ---- camera ------------------------------------------------------------------
        if isinstance(camera, str):
            cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
            if cam < 0:
                names = [_name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)]
                raise ValueError(f"camera {camera!r} is not in the model; cameras: {names}")
        else:
            cam = int(camera)
            if not 0 <= cam < m.ncam:
                raise ValueError(f"camera id {cam} out of range: the model has {m.ncam} cameras")
        self.camera_id = cam
        self.camera_name = _name(m, mujoco.mjtObj.mjOBJ_CAMERA, cam)
        if hasattr(m, "cam_projection") and int(m.cam_projection[cam]) != 0:
            raise ValueError(f"camera {self.camera_name!r} is orthographic; only perspective "
                             "cameras are supported")
        if np.any(np.asarray(m.cam_sensorsize[cam]) > 0):
            raise ValueError(f"camera {self.camera_name!r} uses sensorsize/intrinsics; set "
                             "fovy instead")
        fovy = float(m.cam_fovy[cam])
        self.fovy = fovy
        self.focal = 0.5 * self.height / np.tan(np.deg2rad(fovy) / 2.0)  # pixels
        extent = float(m.stat.extent)
        self.znear = float(m.vis.map.znear) * extent
        self.zfar = float(m.vis.map.zfar) * extent
        ref = mujoco.MjData(m)
        mujoco.mj_forward(m, ref)
        self.static_camera = (int(m.cam_bodyid[cam]) == 0
                              and int(m.cam_mode[cam]) == int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED))
        self.cam_xpos = np.array(ref.cam_xpos[cam], np.float32)
        self.cam_xmat = np.array(ref.cam_xmat[cam], np.float32).reshape(3, 3)

        # ---- geoms: visibility, groups by type, appearance ---------------------------
        groups = set(int(g) for g in visible_groups)
        rgba = np.array(m.geom_rgba, np.float32).copy()
        matid = np.asarray(m.geom_matid)
        default_rgba = np.array([0.5, 0.5, 0.5, 1.0], np.float32)
        specular = np.full(m.ngeom, 0.5, np.float32)
        shininess = np.full(m.ngeom, 0.5, np.float32)
        emission = np.zeros(m.ngeom, np.float32)
        for i in range(m.ngeom):
            if matid[i] >= 0:
                k = matid[i]
                if np.allclose(rgba[i], default_rgba):
                    rgba[i] = m.mat_rgba[k]
                specular[i] = m.mat_specular[k]
                shininess[i] = m.mat_shininess[k]
                emission[i] = m.mat_emission[k]
        visible = np.array([int(m.geom_group[i]) in groups and rgba[i, 3] > 0
                            for i in range(m.ngeom)], bool)
        gtype = np.asarray(m.geom_type).astype(np.int32)
        for i in np.nonzero(visible)[0]:
            if gtype[i] not in _SUPPORTED:
                gname = _name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or f"#{i}"
                raise ValueError(
                    f"geom {gname!r} has type {_TYPE_NAMES.get(int(gtype[i]), gtype[i])}, which the "
                    "JAX renderer does not support (use plane, sphere, capsule, ellipsoid, "
                    "cylinder or box, or hide it with group >= 3 or rgba alpha 0)")
        self.visible = visible
        self.geom_type = gtype
        self.geom_size = np.array(m.geom_size, np.float32)
        self._groups = {t: np.nonzero(visible & (gtype == t))[0].astype(np.int32)
                        for t in _SUPPORTED if np.any(visible & (gtype == t))}
        self.geom_rgb = rgba[:, :3]
        self._specular, self._shininess, self._emission = specular, shininess, emission
        self.background = np.asarray(background, np.float32)

        # ---- lights (headlight + model lights, at the reference pose) -----------------
        lights = []  # (directional, pos, dir, ambient, diffuse, specular, atten, cos_cut, exponent)
        hl = m.vis.headlight
        if int(hl.active):
            fwd = -self.cam_xmat[:, 2]
            lights.append((True, self.cam_xpos, fwd, np.array(hl.ambient), np.array(hl.diffuse),
                           np.array(hl.specular), np.array([1.0, 0, 0]), -2.0, 0.0))
        for li in range(m.nlight):
            if not int(m.light_active[li]):
                continue
            ltype = int(m.light_type[li])
            directional = ltype == int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
            is_spot = ltype == int(mujoco.mjtLightType.mjLIGHT_SPOT)
            lights.append((directional, np.array(ref.light_xpos[li]), np.array(ref.light_xdir[li]),
                           np.array(m.light_ambient[li]), np.array(m.light_diffuse[li]),
                           np.array(m.light_specular[li]), np.array(m.light_attenuation[li]),
                           float(np.cos(np.deg2rad(m.light_cutoff[li]))) if is_spot else -2.0,
                           float(m.light_exponent[li]) if is_spot else 0.0))
        self._lights = lights

        # ---- names: geom id -> body name / object name -------------------------------
        body_names = [_name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}" for b in range(m.nbody)]
        geom_names, geom_objects = [], []
        for i in range(m.ngeom):
            b = int(m.geom_bodyid[i])
            if b == 0:
                nm = _name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "world"
                geom_names.append(nm)
                geom_objects.append(nm)
            else:
                geom_names.append(body_names[b])
                root = b
                while int(m.body_parentid[root]) != 0:
                    root = int(m.body_parentid[root])
                geom_objects.append(body_names[root])
        self.geom_names = tuple(geom_names)
        self.geom_objects = tuple(geom_objects)
        if gripper_geom_ids is None:  # a named geom is judged by its name, else by its body's
            pat = re.compile(_GRIPPER_PATTERN, re.IGNORECASE)
            gripper_geom_ids = [i for i in range(m.ngeom) if visible[i] and pat.search(
                _name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or geom_names[i])]
        self.gripper_geom_ids = tuple(int(i) for i in gripper_geom_ids)

        self._render_jit = jax.jit(self._render_batch)

    # ---------------------------------------------------------------------------------
    # Rendering
    # ---------------------------------------------------------------------------------

    def _ray_dirs(self):
        """Camera-frame ray directions [P,3] (z = -1), row-major from the top-left pixel."""
        h, w, f = self.height, self.width, self.focal
        rows = jnp.arange(h, dtype=jnp.float32)
        cols = jnp.arange(w, dtype=jnp.float32)
        x = (cols[None, :] + 0.5 - 0.5 * w) / f
        y = (0.5 * h - rows[:, None] - 0.5) / f
        x, y = jnp.broadcast_arrays(x, y)
        return jnp.stack([x.ravel(), y.ravel(), -jnp.ones(h * w, jnp.float32)], -1)

    def _render_one(self, geom_xpos, geom_xmat, cam_xpos, cam_xmat):
        """One environment: geom_xpos [G,3], geom_xmat [G,3,3] -> rgb, depth, seg (flat)."""
        near, far = self.znear, self.zfar
        h, w, f = self.height, self.width, self.focal
        # camera-frame ray (x, y, -1): x depends on the column only, y on the row only, so a
        # geom's local direction M @ (x, y, -1) costs two FMAs per component and pair.
        xs = ((jnp.arange(w, dtype=jnp.float32) + 0.5 - 0.5 * w) / f)[None, :, None]  # [1,W,1]
        ys = ((0.5 * h - jnp.arange(h, dtype=jnp.float32) - 0.5) / f)[:, None, None]  # [H,1,1]
        t_best = jnp.full((h, w), _MISS, jnp.float32)
        id_best = jnp.full((h, w), -1, jnp.int32)
        for gt, idx in self._groups.items():
            pos = geom_xpos[idx]  # [g,3]
            mat = geom_xmat[idx]  # [g,3,3]
            rel = cam_xpos[None, :] - pos
            size = tuple(jnp.asarray(self.geom_size[idx, k])[None, None, :] for k in range(3))
            if gt == _SPHERE:  # rotation-invariant: intersect in the camera frame
                o_loc = rel @ cam_xmat  # R_cam^T (o - p)
                d = (xs, ys, -jnp.ones((1, 1, 1), jnp.float32))
            else:
                o_loc = jnp.einsum("gji,gj->gi", mat, rel)  # R^T (o - p), [g,3]
                m_loc = jnp.einsum("gji,jk->gik", mat, cam_xmat)  # R^T R_cam, [g,3,3]
                d = tuple(xs * m_loc[None, None, :, i, 0] + (ys * m_loc[None, None, :, i, 1]
                                                               - m_loc[None, None, :, i, 2])
                          for i in range(3))
            o = tuple(o_loc[None, None, :, i] for i in range(3))  # each [1,1,g]
            t = _HIT[gt](o, d, size, near, far)  # [H,W,g]
            tg, ig = _min_argmin(t, jnp.asarray(idx))
            better = tg < t_best
            t_best = jnp.where(better, tg, t_best)
            id_best = jnp.where(better, ig, id_best)
        t_best, id_best = t_best.reshape(-1), id_best.reshape(-1)
        d_world = self._ray_dirs() @ cam_xmat.T  # [P,3], for shading
        hit = id_best >= 0
        seg = jnp.where(hit, id_best, -1)
        depth = jnp.where(hit, t_best, far)
        rgb = self._shade(geom_xpos, geom_xmat, cam_xpos, d_world, t_best, id_best, hit)
        return rgb, depth, seg

    def _shade(self, geom_xpos, geom_xmat, cam_xpos, d_world, t, gid, hit):
        g = jnp.maximum(gid, 0)
        pos, mat = geom_xpos[g], geom_xmat[g]  # [P,3], [P,3,3]
        size = jnp.asarray(self.geom_size)[g]
        gtype = jnp.asarray(self.geom_type)[g]
        tt = jnp.where(hit, t, 0.0)
        x_world = cam_xpos[None, :] + tt[:, None] * d_world
        p = jnp.einsum("pji,pj->pi", mat, x_world - pos)  # local hit point
        px, py, pz = p[:, 0], p[:, 1], p[:, 2]
        s0, s1, s2 = size[:, 0], size[:, 1], size[:, 2]
        ez = jnp.stack([jnp.zeros_like(px), jnp.zeros_like(px), jnp.ones_like(px)], -1)
        n_sphere = p
        n_ell = p / jnp.maximum(size, 1e-9) ** 2
        n_caps = jnp.stack([px, py, pz - jnp.clip(pz, -s1, s1)], -1)
        rho = jnp.sqrt(px * px + py * py)
        on_cap = (jnp.abs(pz) - s1) > (rho - s0)
        n_cyl = jnp.where(on_cap[:, None], ez * jnp.sign(pz)[:, None],
                          jnp.stack([px, py, jnp.zeros_like(px)], -1))
        rel = jnp.abs(p) / jnp.maximum(size, 1e-9)
        axis = jnp.argmax(rel, axis=-1)
        n_box = jax.nn.one_hot(axis, 3, dtype=p.dtype) * jnp.sign(p)
        n_loc = jnp.select(
            [(gtype == _PLANE)[:, None], (gtype == _SPHERE)[:, None],
             (gtype == _ELLIPSOID)[:, None], (gtype == _CAPSULE)[:, None],
             (gtype == _CYLINDER)[:, None]],
            [ez, n_sphere, n_ell, n_caps, n_cyl], n_box)
        n = jnp.einsum("pij,pj->pi", mat, n_loc)
        n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
        view = -d_world / jnp.linalg.norm(d_world, axis=-1, keepdims=True)  # towards camera
        n = jnp.where(jnp.sum(n * view, -1, keepdims=True) < 0, -n, n)  # two-sided

        base = jnp.asarray(self.geom_rgb)[g]
        spec_m = jnp.asarray(self._specular)[g][:, None]
        shin = 128.0 * jnp.asarray(self._shininess)[g][:, None]
        color = base * jnp.asarray(self._emission)[g][:, None]
        for (directional, lpos, ldir, amb, dif, spe, att, cos_cut, expo) in self._lights:
            ldir = jnp.asarray(ldir, jnp.float32)
            if directional:
                L = jnp.broadcast_to(-ldir / jnp.linalg.norm(ldir), x_world.shape)
                factor = jnp.ones_like(t)
            else:
                to_l = jnp.asarray(lpos, jnp.float32)[None, :] - x_world
                dist = jnp.linalg.norm(to_l, axis=-1)
                L = to_l / jnp.maximum(dist, 1e-9)[:, None]
                factor = 1.0 / jnp.maximum(att[0] + att[1] * dist + att[2] * dist * dist, 1e-9)
                if cos_cut > -1.5:
                    cosang = -jnp.sum(L * ldir[None, :], -1) / jnp.linalg.norm(ldir)
                    spot = jnp.where(cosang >= cos_cut, jnp.maximum(cosang, 0.0) ** expo, 0.0)
                    factor = factor * spot
            ndl = jnp.sum(n * L, -1)
            half = L + view
            half = half / jnp.maximum(jnp.linalg.norm(half, axis=-1, keepdims=True), 1e-9)
            ndh = jnp.maximum(jnp.sum(n * half, -1), 0.0)[:, None]
            spec = jnp.where(ndl[:, None] > 0, spec_m * jnp.asarray(spe, jnp.float32) * ndh ** shin, 0.0)
            lit = (base * jnp.asarray(amb, jnp.float32) + base * jnp.asarray(dif, jnp.float32)
                   * jnp.maximum(ndl, 0.0)[:, None] + spec)
            color = color + factor[:, None] * lit
        color = jnp.where(hit[:, None], color, jnp.asarray(self.background)[None, :])
        return jnp.round(jnp.clip(color, 0.0, 1.0) * 255.0).astype(jnp.uint8)

    def _render_batch(self, geom_xpos, geom_xmat, cam_xpos, cam_xmat):
        b = geom_xpos.shape[0]
        h, w = self.height, self.width
        fn = jax.vmap(self._render_one)
        chunk = self.batch_chunk
        if b <= chunk:
            rgb, depth, seg = fn(geom_xpos, geom_xmat, cam_xpos, cam_xmat)
        else:
            n = -(-b // chunk)
            pad = n * chunk - b

            def split(x):
                x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)], 0) if pad else x
                return x.reshape((n, chunk) + x.shape[1:])

            outs = jax.lax.map(lambda a: fn(*a), tuple(split(x) for x in
                                                        (geom_xpos, geom_xmat, cam_xpos, cam_xmat)))
            rgb, depth, seg = (o.reshape((n * chunk,) + o.shape[2:])[:b] for o in outs)
        return {"rgb": rgb.reshape(b, h, w, 3), "depth": depth.reshape(b, h, w),
                "seg": seg.reshape(b, h, w)}

    def _camera(self, b, cam_xpos, cam_xmat):
        if cam_xpos is None or cam_xmat is None:
            if not self.static_camera:
                raise ValueError(f"camera {self.camera_name!r} moves with a body: pass cam_xpos "
                                 "[B,3] and cam_xmat [B,3,3] (or use render_data)")
            cam_xpos = jnp.broadcast_to(jnp.asarray(self.cam_xpos), (b, 3))
            cam_xmat = jnp.broadcast_to(jnp.asarray(self.cam_xmat), (b, 3, 3))
        cam_xpos = jnp.asarray(cam_xpos, jnp.float32)
        cam_xmat = jnp.asarray(cam_xmat, jnp.float32).reshape(b, 3, 3)
        return cam_xpos, cam_xmat

    def render(self, geom_xpos, geom_xmat, cam_xpos=None, cam_xmat=None) -> dict:
        """Render a batch: geom_xpos [B,G,3], geom_xmat [B,G,3,3] (or [B,G,9]).

        cam_xpos [B,3] / cam_xmat [B,3,3] are needed only for a camera on a moving body.
        Returns {"rgb": u8[B,H,W,3], "depth": f32[B,H,W], "seg": i32[B,H,W]}. Jittable.
        """
        geom_xpos = jnp.asarray(geom_xpos, jnp.float32)
        if geom_xpos.ndim != 3 or geom_xpos.shape[1:] != (self.ngeom, 3):
            raise ValueError(f"geom_xpos has shape {tuple(geom_xpos.shape)}; expected "
                             f"[B, {self.ngeom}, 3] for this model")
        b = geom_xpos.shape[0]
        geom_xmat = jnp.asarray(geom_xmat, jnp.float32)
        if geom_xmat.size != b * self.ngeom * 9:
            raise ValueError(f"geom_xmat has shape {tuple(geom_xmat.shape)}; expected "
                             f"[{b}, {self.ngeom}, 3, 3]")
        geom_xmat = geom_xmat.reshape(b, self.ngeom, 3, 3)
        cam_xpos, cam_xmat = self._camera(b, cam_xpos, cam_xmat)
        return self._render_jit(geom_xpos, geom_xmat, cam_xpos, cam_xmat)

    def render_data(self, data) -> dict:
        """Render a batched mjx.Data (or anything with geom_xpos/geom_xmat/cam_xpos/cam_xmat)."""
        cam_xpos = cam_xmat = None
        if not self.static_camera:
            cam_xpos = data.cam_xpos[:, self.camera_id]
            cam_xmat = data.cam_xmat[:, self.camera_id]
        return self.render(data.geom_xpos, data.geom_xmat, cam_xpos, cam_xmat)

    # ---------------------------------------------------------------------------------
    # Segmentation-derived quantities
    # ---------------------------------------------------------------------------------

    def object_geom_ids(self, names: Sequence[str]) -> list[list[int]]:
        """For each name, the visible geoms whose body, object or geom name equals it."""
        out = []
        for nm in names:
            ids = [i for i in range(self.ngeom) if self.visible[i] and (
                self.geom_names[i] == nm or self.geom_objects[i] == nm
                or _name(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, i) == nm)]
            if not ids:
                raise ValueError(f"no visible geom belongs to {nm!r}; objects: "
                                 f"{sorted(set(self.geom_objects))}")
            out.append(ids)
        return out

    def _membership(self, object_geom_ids: Sequence[Sequence[int]]) -> np.ndarray:
        """[G+1, N] bool table: row 0 is background, row g+1 is geom g."""
        table = np.zeros((self.ngeom + 1, len(object_geom_ids)), bool)
        for k, ids in enumerate(object_geom_ids):
            for g in ids:
                if not 0 <= int(g) < self.ngeom:
                    raise ValueError(f"geom id {g} (object {k}) out of range 0..{self.ngeom - 1}")
                table[int(g) + 1, k] = True
        return table

    def boxes(self, seg, object_geom_ids: Sequence[Sequence[int]], min_pixels: int = 1):
        """Pixel boxes of objects in seg [B,H,W] (or [H,W]).

        object_geom_ids: for each object, the geom ids that form it (host-side, static).
        Returns (boxes int32 [B,N,4] as (x1, y1, x2, y2) inclusive, x = column, y = row,
        -1 where not visible; visible bool [B,N]: at least `min_pixels` pixels). Jittable in seg.
        """
        table = jnp.asarray(self._membership(object_geom_ids))
        return _boxes(seg, table, min_pixels)

    def gripper_pixel(self, seg, gripper_geom_ids: Optional[Sequence[int]] = None):
        """Centre of the union box of the gripper geoms: (uv float32 [B,2] as (x, y), visible [B])."""
        ids = self.gripper_geom_ids if gripper_geom_ids is None else tuple(gripper_geom_ids)
        if not ids:
            raise ValueError("no gripper geoms: the model has no visible geom whose body or geom "
                             f"name matches {_GRIPPER_PATTERN!r}; pass gripper_geom_ids")
        box, vis = self.boxes(seg, [ids])
        box = box[..., 0, :].astype(jnp.float32)
        uv = jnp.stack([(box[..., 0] + box[..., 2]) / 2, (box[..., 1] + box[..., 3]) / 2], -1)
        return jnp.where(vis[..., :1], uv, -1.0), vis[..., 0]

    def project(self, points_world, cam_xpos=None, cam_xmat=None):
        """World points [...,3] -> (u, v, depth), each [...]; consistent with render().

        u is the column and v the row in pixel units where integer values are pixel centres
        (pixel (row i, col j) covers [j-0.5, j+0.5) x [i-0.5, i+0.5)); depth is the z-depth
        in metres (negative behind the camera). For a moving camera pass cam_xpos [...,3]
        and cam_xmat [...,3,3] broadcastable against the points.
        """
        p = jnp.asarray(points_world, jnp.float32)
        if cam_xpos is None or cam_xmat is None:
            if not self.static_camera:
                raise ValueError(f"camera {self.camera_name!r} moves: pass cam_xpos and cam_xmat")
            cam_xpos, cam_xmat = jnp.asarray(self.cam_xpos), jnp.asarray(self.cam_xmat)
        cam_xmat = jnp.asarray(cam_xmat, jnp.float32)
        rel = p - jnp.asarray(cam_xpos, jnp.float32)
        pc = jnp.einsum("...ji,...j->...i", cam_xmat, rel)
        depth = -pc[..., 2]
        safe = jnp.where(jnp.abs(depth) > 1e-9, depth, 1e-9)
        u = self.focal * pc[..., 0] / safe + 0.5 * self.width - 0.5
        v = 0.5 * self.height - 0.5 - self.focal * pc[..., 1] / safe
        return u, v, depth


@jax.jit
def _boxes_impl(seg, table, min_pixels):
    mask = table[seg + 1]  # [..., H, W, N]
    h, w = seg.shape[-2], seg.shape[-1]
    cols = jnp.any(mask, axis=-3)  # [..., W, N]
    rows = jnp.any(mask, axis=-2)  # [..., H, N]
    count = jnp.sum(mask, axis=(-3, -2))  # [..., N]
    x1 = jnp.argmax(cols, axis=-2)
    x2 = w - 1 - jnp.argmax(cols[..., ::-1, :], axis=-2)
    y1 = jnp.argmax(rows, axis=-2)
    y2 = h - 1 - jnp.argmax(rows[..., ::-1, :], axis=-2)
    visible = count >= jnp.maximum(min_pixels, 1)
    box = jnp.stack([x1, y1, x2, y2], -1).astype(jnp.int32)
    return jnp.where(visible[..., None], box, -1), visible


def _boxes(seg, table, min_pixels):
    seg = jnp.asarray(seg, jnp.int32)
    if seg.ndim < 2:
        raise ValueError(f"seg has shape {tuple(seg.shape)}; expected [..., H, W]")
    return _boxes_impl(seg, table, jnp.int32(min_pixels))
