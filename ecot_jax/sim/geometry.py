"""Rotations and frames, one home for both sides of the simulator: jittable (jnp) helpers of
the env's mount and the expert, and numpy ones for the host (the annotator's frames, the
generator's records).

    R = euler_to_mat(yaw, pitch, roll); yaw, pitch, roll = mat_to_euler(R)   # jnp, the mount's order
    rotvec_to_mat(v), mat_to_rotvec(R), wrap(angle)                          # jnp
    euler_to_mat_np(yaw, pitch, roll)                                         # numpy [..., 3, 3]
    camera_axes(cam_xmat), rotation_to_rpy(R, axes), quat_to_matrix(q), axis_angle_to_matrix(v)
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

# ---- jittable (the env, the expert) ----------------------------------------------------


def euler_to_mat(yaw, pitch, roll):
    """R = Rz(yaw) Ry(pitch) Rx(roll) (the mount's hinge order)."""
    cy, sy, cp, sp, cr, sr = jnp.cos(yaw), jnp.sin(yaw), jnp.cos(pitch), jnp.sin(pitch), jnp.cos(roll), jnp.sin(roll)
    return jnp.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def mat_to_euler(R):
    """Inverse of euler_to_mat: (yaw, pitch, roll)."""
    pitch = -jnp.arcsin(jnp.clip(R[2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(R[1, 0], R[0, 0])
    roll = jnp.arctan2(R[2, 1], R[2, 2])
    return yaw, pitch, roll


def rotvec_to_mat(v):
    th = jnp.linalg.norm(v)
    k = v / jnp.maximum(th, 1e-9)
    K = jnp.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = jnp.eye(3) + jnp.sin(th) * K + (1 - jnp.cos(th)) * K @ K
    return jnp.where(th < 1e-9, jnp.eye(3), R)


def mat_to_rotvec(R):
    c = jnp.clip((jnp.trace(R) - 1) / 2, -1.0, 1.0)
    th = jnp.arccos(c)
    w = jnp.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = jnp.sin(th)
    v = w * th / jnp.maximum(2 * s, 1e-9)
    return jnp.where(th < 1e-6, w / 2, v)


def wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi



# ---- numpy (the host: the annotator's frames, the generator's records) ---------------------


def euler_to_mat_np(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) [..., 3, 3] (the env's mount order), numpy."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


def camera_axes(cam_xmat: np.ndarray) -> np.ndarray:
    """World vectors [3, 3] (rows: forward, left, up) of ECoT's words for a camera.

    `cam_xmat` is MuJoCo's camera rotation (columns: the camera's x = image right, y = image
    up, -z = viewing direction). "forward" is the viewing direction flattened onto the table,
    "left" the image's left edge direction flattened, "up" world +z.
    """
    R = np.asarray(cam_xmat, np.float64).reshape(3, 3)
    right, view = R[:, 0], -R[:, 2]
    up = np.array([0.0, 0.0, 1.0])
    fwd = view - up * view[2]
    if np.linalg.norm(fwd) < 1e-6:  # looking straight down: forward = image up
        fwd = R[:, 1] - up * R[2, 1]
    fwd /= np.linalg.norm(fwd)
    left = np.cross(up, fwd)  # right-handed (forward, left, up)
    if np.dot(left, right) > 0:  # keep "left" on the image's left
        left = -left
    return np.stack([fwd, left, up]).astype(np.float64)


# LIBERO's agentview (at +x looking back at the robot): forward = -x, left = -y, up = +z.
DEFAULT_AXES = np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])


def rotation_to_rpy(R: np.ndarray, axes: np.ndarray = DEFAULT_AXES) -> np.ndarray:
    """Roll, pitch, yaw [..., 3] of rotations R [..., 3, 3] expressed in the axes frame (ZYX)."""
    A = np.asarray(axes, np.float64)
    M = np.einsum("ij,...jk,lk->...il", A, np.asarray(R, np.float64), A)  # A R A^T
    yaw = np.arctan2(M[..., 1, 0], M[..., 0, 0])
    pitch = np.arcsin(np.clip(-M[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(M[..., 2, 1], M[..., 2, 2])
    return np.stack([roll, pitch, yaw], -1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of unit quaternions [..., 4] (w, x, y, z)."""
    q = np.asarray(q, np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def axis_angle_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of rotation vectors [..., 3] (Rodrigues)."""
    v = np.asarray(v, np.float64)
    th = np.linalg.norm(v, axis=-1, keepdims=True)
    k = v / np.maximum(th, 1e-12)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    th = th[..., None]
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)
