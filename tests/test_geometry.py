"""datagen/geometry.py: transforms, grasp frames, antipodal scores and cameras against analytic answers."""

import numpy as np
import pytest

from datagen import geometry as geo


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


# --------------------------------------------------------------------------- transforms
def test_make_transform_invert_and_points(rng):
    R = geo.random_rotations(rng, 50)
    t = rng.normal(size=(50, 3))
    T = geo.make_transform(R, t)
    assert T.shape == (50, 4, 4)
    np.testing.assert_allclose(T @ geo.invert(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    p = rng.normal(size=(50, 7, 3))
    q = geo.transform_points(T, p)
    np.testing.assert_allclose(q, np.einsum("nij,nkj->nki", R, p) + t[:, None], atol=1e-12)
    np.testing.assert_allclose(geo.transform_points(geo.invert(T), q), p, atol=1e-12)
    v = geo.transform_vectors(T, p)
    np.testing.assert_allclose(v, np.einsum("nij,nkj->nki", R, p), atol=1e-12)
    np.testing.assert_allclose(geo.translation([1.0, 2.0, 3.0])[:3, 3], [1, 2, 3])


def test_random_rotations_are_proper(rng):
    R = geo.random_rotations(rng, 200)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # uniform: the mean rotation matrix of many samples is near zero
    assert np.abs(geo.random_rotations(rng, 20000).mean(0)).max() < 0.03


def test_quaternion_round_trip_at_awkward_angles(rng):
    angles = np.array([0.0, 1e-9, np.pi / 2, np.pi - 1e-9, np.pi, 2.5])
    axes = geo.normalize(rng.normal(size=(len(angles), 3)))
    axes = np.vstack([axes, np.eye(3)])
    angles = np.concatenate([angles, [np.pi, np.pi, np.pi]])
    R = geo.axis_angle_to_mat(axes, angles)
    q = geo.mat_to_quat(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(geo.quat_to_mat(q), R, atol=1e-9)
    # half-angle formula: q = (cos a/2, sin a/2 * axis) up to sign
    ref = np.column_stack([np.cos(angles / 2), np.sin(angles / 2)[:, None] * axes])
    ref *= np.where(ref[:, :1] < 0, -1, 1)
    # at exactly pi the sign of the vector part is arbitrary
    close = np.minimum(np.abs(q - ref).max(1), np.abs(q + ref).max(1))
    assert close.max() < 1e-9


def test_axis_angle_rotates_as_expected():
    R = geo.axis_angle_to_mat(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    np.testing.assert_allclose(R @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)


# --------------------------------------------------------------------------- grasps
def test_antipodal_score_analytic():
    p1, p2 = np.array([0.0, 0, 0]), np.array([0.0, 0.05, 0])
    assert geo.antipodal_score(p1, p2, [0, -1, 0], [0, 1, 0]) == pytest.approx(1.0)
    a = np.deg2rad(15)
    n1 = [np.sin(a), -np.cos(a), 0]
    assert geo.antipodal_score(p1, p2, n1, [0, 1, 0]) == pytest.approx(np.cos(a))
    assert geo.antipodal_score(p1, p2, n1, n1) == pytest.approx(np.cos(a) ** 2)
    assert geo.antipodal_score(p1, p2, [1, 0, 0], [0, 1, 0]) == pytest.approx(0.0, abs=1e-12)
    # symmetric in the two contacts, unnormalised normals are fine
    assert geo.antipodal_score(p2, p1, [0, 2, 0], n1) == pytest.approx(geo.antipodal_score(p1, p2, n1, [0, 3, 0]))


def test_grasp_frames_geometry(rng):
    p1 = rng.normal(size=(40, 3))
    p2 = p1 + rng.normal(size=(40, 3)) * 0.05
    p2[0] = p1[0] + [0.0, 0.0, 0.04]  # vertical grasp axis
    p2[1] = p1[1] + [0.0, 0.03, 0.0]
    ang = geo.approach_angles(16)
    T = geo.grasp_frames(p1, p2, ang)
    assert T.shape == (40, 16, 4, 4)
    R = T[..., :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(T[..., :3, 3], np.broadcast_to(0.5 * (p1 + p2)[:, None], (40, 16, 3)), atol=1e-12)
    y = geo.normalize(p2 - p1)
    # y is the grasp axis (either sign), z the approach is orthogonal to it, x = y cross z
    np.testing.assert_allclose(np.abs(np.sum(R[..., 1] * y[:, None], -1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.sum(R[..., 2] * y[:, None], -1), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(R[..., 1], R[..., 2]), R[..., 0], atol=1e-12)
    # approach vectors spaced by the angle step about the grasp axis
    cos_step = np.sum(R[:, 1:, :, 2] * R[:, :-1, :, 2], -1)
    np.testing.assert_allclose(cos_step, np.cos(2 * np.pi / 16), atol=1e-12)
    # angle 0 approaches from above when the axis is not vertical
    horizontal = np.abs(y[:, 2]) < 0.95
    assert np.all(R[horizontal, 0, 2, 2] <= 1e-12)


def test_grasp_frames_are_order_invariant(rng):
    """The pose built from (p, p') and from (p', p) is the same grasp."""
    p1 = rng.normal(size=(100, 3))
    p2 = p1 + rng.normal(size=(100, 3)) * 0.05
    p2[:3] = p1[:3] + np.array([[0.04, 0, 0], [0, 0.04, 0], [0, 0, 0.04]])  # axis-aligned edge cases
    ang = geo.approach_angles(8)
    np.testing.assert_allclose(geo.grasp_frames(p1, p2, ang), geo.grasp_frames(p2, p1, ang), atol=1e-12)
    np.testing.assert_allclose(geo.canonical_grasp_axis(p1, p2), geo.canonical_grasp_axis(p2, p1), atol=0)


def test_grasp_frames_rotate_about_the_grasp_axis(rng):
    """Frame at angle a = frame at angle 0 turned by a about its own y (the checker relies on it)."""
    from datagen.collision import rot_y

    p1 = rng.normal(size=(20, 3))
    p2 = p1 + rng.normal(size=(20, 3)) * 0.05
    ang = rng.uniform(-4, 4, size=9)
    T = geo.grasp_frames(p1, p2, ang)
    T0 = geo.grasp_frames(p1, p2, [0.0])[:, 0]
    np.testing.assert_allclose(T, T0[:, None] @ rot_y(ang)[None], atol=1e-12)


def test_approach_angles():
    a = geo.approach_angles(64)
    assert a.shape == (64,) and a[0] == 0.0
    np.testing.assert_allclose(np.diff(a), 2 * np.pi / 64)
    assert a[-1] < 2 * np.pi
    np.testing.assert_allclose(geo.approach_angles(32, np.pi)[-1], np.pi * 31 / 32)


# --------------------------------------------------------------------------- cameras
def test_look_at_opencv_convention():
    T = geo.look_at(np.array([0.0, -1.0, 1.0]), np.zeros(3))
    R = T[:3, :3]
    np.testing.assert_allclose(R[:, 2], geo.normalize(np.array([0.0, 1.0, -1.0])), atol=1e-12)  # z forward
    np.testing.assert_allclose(R[:, 0], [1.0, 0, 0], atol=1e-12)  # x right
    assert R[2, 1] < 0  # y down
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # straight down: image up is world +y
    Rd = geo.look_at(np.array([0.0, 0.0, 0.67]), np.zeros(3))[:3, :3]
    np.testing.assert_allclose(Rd[:, 2], [0, 0, -1.0], atol=1e-12)
    np.testing.assert_allclose(-Rd[:, 1], [0, 1.0, 0], atol=1e-12)


def test_sample_viewpoints_ranges(rng):
    target = np.array([0.1, -0.2, 0.05])
    T = geo.sample_viewpoints(rng, 200, target, (0.5, 0.7), (0.0, 45.0), first_height_m=0.67)
    eye = T[:, :3, 3]
    np.testing.assert_allclose(eye[0], target + [0, 0, 0.67])
    d = eye[1:] - target
    r = np.linalg.norm(d, axis=1)
    assert np.all((r >= 0.5 - 1e-12) & (r <= 0.7 + 1e-12))
    polar = np.degrees(np.arccos(d[:, 2] / r))
    assert np.all(polar <= 45 + 1e-9)
    # every camera looks at the target
    np.testing.assert_allclose(geo.normalize(target - eye), T[:, :3, 2], atol=1e-12)


def test_intrinsics():
    K = geo.intrinsics(640, 480, 42.0)
    assert K[0, 2] == 320 and K[1, 2] == 240
    # the top image row is at half the vertical field of view
    assert np.degrees(np.arctan(240 / K[1, 1])) == pytest.approx(21.0)
