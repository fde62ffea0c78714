"""Rotations and frames (sim.geometry): ECoT's camera frame, conversions, and the jittable
mount rotations against their numpy counterparts."""

import numpy as np

from ecot_jax.sim import geometry as G


def test_camera_axes_libero_agentview():
    # LIBERO's agentview at +x looking back at the robot, tilted down
    q = np.array([0.6380, 0.3048, 0.3048, 0.6380])
    R = G.quat_to_matrix(q)
    ax = G.camera_axes(R)
    np.testing.assert_allclose(ax, G.DEFAULT_AXES, atol=1e-3)
    # the world vector pointing to the image's left projects onto the left axis
    np.testing.assert_allclose(ax[1] @ -R[:, 0], 1.0, atol=1e-3)


def test_rotation_conversions():
    v = np.array([0.0, 0.0, 0.3])
    R = G.axis_angle_to_matrix(v)
    np.testing.assert_allclose(R, G.quat_to_matrix([np.cos(0.15), 0, 0, np.sin(0.15)]), atol=1e-9)
    rpy = G.rotation_to_rpy(R, np.eye(3))
    np.testing.assert_allclose(rpy, [0, 0, 0.3], atol=1e-9)


def test_jittable_and_numpy_euler_agree():
    rng = np.random.default_rng(0)
    y, p, r = rng.uniform(-1, 1, (3, 5))
    np.testing.assert_allclose(np.stack([np.asarray(G.euler_to_mat(a, b, c)) for a, b, c in zip(y, p, r)]),
                               G.euler_to_mat_np(y, p, r), atol=1e-6)
    R = G.euler_to_mat(0.3, -0.2, 0.1)
    np.testing.assert_allclose(np.asarray(G.mat_to_euler(R)), [0.3, -0.2, 0.1], atol=1e-6)
    v = np.array([0.1, -0.2, 0.3], np.float32)
    np.testing.assert_allclose(np.asarray(G.mat_to_rotvec(G.rotvec_to_mat(v))), v, atol=1e-5)
    np.testing.assert_allclose(np.asarray(G.rotvec_to_mat(v)), G.axis_angle_to_matrix(v), atol=1e-6)
