"""Pure geometry shared by every stage: transforms, grasp frames, antipodal scores, cameras.

numpy only (no simulator, no torch, no h5py). Every function takes batch dimensions.

Conventions
-----------
* ``T_a_b`` is a 4x4 homogeneous transform mapping points in frame b to frame a.
* Quaternions are ``(w, x, y, z)`` as in MuJoCo.
* Grasp frame (the paper's): origin at the midpoint of the two contacts, ``y`` the grasp
  vector (p1 -> p2, sign-canonicalised so that (p1, p2) and (p2, p1) give the same frame),
  ``z`` the approach vector, ``x = y x z``. The hand frame sits ``fingertip_depth_m`` back
  along ``-z`` (see :mod:`datagen.gripper`).
* Cameras: ``T_world_camera`` in the OpenCV convention (x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np

EPS = 1e-12


# --------------------------------------------------------------------------- transforms
def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(...,3,3) rotation and (...,3) translation -> (...,4,4) transform."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (...,4,4)."""
    T = np.asarray(T, dtype=np.float64)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    t = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    return make_transform(R, t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply (...,4,4) transforms to (...,N,3) points -> (...,N,3)."""
    T = np.asarray(T)
    points = np.asarray(points)
    return np.einsum("...ij,...nj->...ni", T[..., :3, :3], points) + T[..., None, :3, 3]


def transform_vectors(T: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate (...,N,3) direction vectors by (...,4,4) transforms."""
    return np.einsum("...ij,...nj->...ni", np.asarray(T)[..., :3, :3], np.asarray(vectors))


def translation(t) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    return make_transform(np.broadcast_to(np.eye(3), t.shape[:-1] + (3, 3)), t)


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(...,4) unit quaternions (w,x,y,z) -> (...,3,3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """(...,3,3) rotation matrices -> (...,4) unit quaternions (w,x,y,z), w >= 0.

    Uses the numerically stable branch per element (largest diagonal term)."""
    R = np.asarray(R, dtype=np.float64)
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty((R.shape[0], 4))
    # branch 0: trace
    s = np.sqrt(np.maximum(1.0 + tr, EPS)) * 2
    q0 = np.stack([0.25 * s, (R[:, 2, 1] - R[:, 1, 2]) / s, (R[:, 0, 2] - R[:, 2, 0]) / s, (R[:, 1, 0] - R[:, 0, 1]) / s], -1)
    s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, EPS)) * 2
    q1 = np.stack([(R[:, 2, 1] - R[:, 1, 2]) / s1, 0.25 * s1, (R[:, 0, 1] + R[:, 1, 0]) / s1, (R[:, 0, 2] + R[:, 2, 0]) / s1], -1)
    s2 = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, EPS)) * 2
    q2 = np.stack([(R[:, 0, 2] - R[:, 2, 0]) / s2, (R[:, 0, 1] + R[:, 1, 0]) / s2, 0.25 * s2, (R[:, 1, 2] + R[:, 2, 1]) / s2], -1)
    s3 = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, EPS)) * 2
    q3 = np.stack([(R[:, 1, 0] - R[:, 0, 1]) / s3, (R[:, 0, 2] + R[:, 2, 0]) / s3, (R[:, 1, 2] + R[:, 2, 1]) / s3, 0.25 * s3], -1)
    allq = np.stack([q0, q1, q2, q3], axis=1)
    q = allq[np.arange(R.shape[0]), k]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.reshape(batch + (4,))


def axis_angle_to_mat(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: (...,3) axes and (...) angles in radians -> (...,3,3)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), EPS)
    angle = np.asarray(angle, dtype=np.float64)
    x, y, z = np.moveaxis(axis, -1, 0)
    zero = np.zeros_like(x)
    K = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(axis.shape[:-1] + (3, 3))
    s = np.sin(angle)[..., None, None]
    c = np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """n uniformly distributed rotation matrices (n,3,3)."""
    q = rng.normal(size=(n, 4))
    return quat_to_mat(q / np.linalg.norm(q, axis=-1, keepdims=True))


def normalize(v: np.ndarray, axis: int = -1) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.maximum(np.linalg.norm(v, axis=axis, keepdims=True), EPS)


# --------------------------------------------------------------------------- grasps
def antipodal_score(p1, p2, n1, n2) -> np.ndarray:
    """s = |cos a1| * |cos a2|, a_i the angle between the grasp vector and normal n_i.

    p1, p2, n1, n2: (...,3). Returns (...). Symmetric in the two contacts."""
    g = normalize(np.asarray(p2, dtype=np.float64) - np.asarray(p1, dtype=np.float64))
    c1 = np.abs(np.sum(g * normalize(n1), axis=-1))
    c2 = np.abs(np.sum(g * normalize(n2), axis=-1))
    return c1 * c2


def canonical_grasp_axis(p1, p2) -> np.ndarray:
    """Unit grasp vectors (...,3) with a sign that does not depend on the contact order.

    The parallel-jaw hand is symmetric under a half turn about its approach axis, so y and -y
    describe the same grasp; we keep the sign whose first non-negligible component is > 0."""
    y = normalize(np.asarray(p2, dtype=np.float64) - np.asarray(p1, dtype=np.float64))
    key = np.where(np.abs(y[..., 0]) > 1e-9, y[..., 0], np.where(np.abs(y[..., 1]) > 1e-9, y[..., 1], y[..., 2]))
    return np.where((key < 0)[..., None], -y, y)


def approach_reference(y: np.ndarray) -> np.ndarray:
    """Unit vector u orthogonal to y, the approach direction at angle 0 (...,3).

    u is the projection of -Z (approach from above, gravity frame) when y is not vertical,
    otherwise of +X. Stable and order independent because y is canonical."""
    y = np.asarray(y, dtype=np.float64)
    ref = np.broadcast_to(np.array([0.0, 0.0, -1.0]), y.shape).copy()
    vertical = np.abs(y[..., 2]) > 0.95
    ref[vertical] = np.array([1.0, 0.0, 0.0])
    u = ref - np.sum(ref * y, axis=-1, keepdims=True) * y
    return normalize(u)


def grasp_frames(p1, p2, angles) -> np.ndarray:
    """Grasp frames T_ref_grasp for contact pairs and approach angles.

    p1, p2: (N,3) contacts in some frame ``ref`` (object or world). angles: (A,) radians of
    rotation of the approach vector about the grasp axis, measured from
    :func:`approach_reference`. Returns (N,A,4,4). Swapping p1 and p2 gives identical frames."""
    p1 = np.asarray(p1, dtype=np.float64)
    p2 = np.asarray(p2, dtype=np.float64)
    angles = np.asarray(angles, dtype=np.float64)
    y = canonical_grasp_axis(p1, p2)  # (N,3)
    u = approach_reference(y)  # (N,3)
    v = np.cross(y, u)  # (N,3), completes u, v about y
    c = np.cos(angles)[None, :, None]
    s = np.sin(angles)[None, :, None]
    z = c * u[:, None, :] + s * v[:, None, :]  # (N,A,3)
    yb = np.broadcast_to(y[:, None, :], z.shape)
    x = np.cross(yb, z)
    R = np.stack([x, yb, z], axis=-1)  # columns x, y, z
    centre = 0.5 * (p1 + p2)
    return make_transform(R, np.broadcast_to(centre[:, None, :], z.shape))


def farthest_point_indices(points: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """Indices (min(count, n),) of a farthest-point sample of ``points`` (n,3), in pick order,
    starting at index ``start``. One vectorised distance update per pick (the loop is over
    picks, not over points)."""
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    count = min(int(count), n)
    if count <= 0:
        return np.zeros(0, dtype=np.int64)
    idx = np.empty(count, dtype=np.int64)
    idx[0] = int(start)
    dist = np.linalg.norm(points - points[idx[0]], axis=1)
    for i in range(1, count):
        idx[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[idx[i]], axis=1))
    return idx


def approach_angles(count: int, span: float = 2 * np.pi) -> np.ndarray:
    """count evenly spaced angles in [0, span), float64 radians."""
    return np.arange(count, dtype=np.float64) * (span / count)


# --------------------------------------------------------------------------- cameras
def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_camera (OpenCV: z forward, y down) for cameras at ``eye`` looking at ``target``.

    eye, target: (...,3). When the view direction is parallel to ``up`` the world +y is used
    to fix the roll (so a camera straight down has image-up along +y of the world)."""
    eye = np.asarray(eye, dtype=np.float64)
    target = np.broadcast_to(np.asarray(target, dtype=np.float64), eye.shape)
    z = normalize(target - eye)
    upv = np.broadcast_to(np.asarray(up, dtype=np.float64), eye.shape).copy()
    parallel = np.abs(np.sum(z * normalize(upv), axis=-1)) > 0.999
    upv[parallel] = np.array([0.0, 1.0, 0.0])
    x = normalize(np.cross(z, upv))
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=-1), eye)


def sample_viewpoints(
    rng: np.random.Generator,
    count: int,
    target,
    radius_range=(0.5, 0.7),
    polar_range_deg=(0.0, 45.0),
    first_height_m: float | None = 0.67,
) -> np.ndarray:
    """Camera poses T_world_camera (count,4,4) looking at ``target``.

    The first view (when ``first_height_m`` is set) looks straight down from that height above
    the target; the others lie on a sphere shell around it with radius and polar angle drawn
    uniformly in the given ranges and a uniform azimuth."""
    target = np.asarray(target, dtype=np.float64)
    r = rng.uniform(radius_range[0], radius_range[1], size=count)
    polar = np.deg2rad(rng.uniform(polar_range_deg[0], polar_range_deg[1], size=count))
    az = rng.uniform(0, 2 * np.pi, size=count)
    eye = target + np.stack([r * np.sin(polar) * np.cos(az), r * np.sin(polar) * np.sin(az), r * np.cos(polar)], -1)
    if first_height_m is not None and count > 0:
        eye[0] = target + np.array([0.0, 0.0, first_height_m])
    return look_at(eye, target)


def intrinsics(width: int, height: int, fov_y_deg: float) -> np.ndarray:
    """Pinhole K (3,3) for a vertical field of view, principal point at the image centre."""
    fy = 0.5 * height / np.tan(0.5 * np.deg2rad(fov_y_deg))
    return np.array([[fy, 0.0, width / 2.0], [0.0, fy, height / 2.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- quaternion algebra (w, x, y, z)
def quat_mul(a, b):
    """Quaternion products (w,x,y,z), broadcasting (...,4)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def quat_about_axis(axis: int, angle):
    """Rotations by ``angle`` (...,) rad about the frame axis ``axis`` (0 x, 1 y, 2 z) as unit
    quaternions (...,4) (w,x,y,z)."""
    angle = np.asarray(angle, dtype=np.float64)
    q = np.zeros(angle.shape + (4,))
    q[..., 0] = np.cos(0.5 * angle)
    q[..., 1 + axis] = np.sin(0.5 * angle)
    return q


def quat_exp(rotvec):
    """Rotation vectors (...,3) -> unit quaternions (...,4)."""
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    scale = np.where(angle > 1e-12, np.sin(half) / np.maximum(angle, 1e-12), 0.5)
    return np.concatenate([np.cos(half), rotvec * scale], axis=-1)


def quat_log_relative(qa, qb):
    """Rotation vectors of qa^-1 qb (...,3) in qa's frame (small or large angles)."""
    d = quat_mul(qa * np.array([1.0, -1, -1, -1]), qb)
    d = d * np.where(d[..., :1] < 0, -1.0, 1.0)
    v = d[..., 1:]
    sin_half = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, d[..., :1])
    return np.where(sin_half > 1e-12, v * angle / np.maximum(sin_half, 1e-12), 2.0 * v)


def quat_or_identity(q):
    """Quaternions with all-zero rows (a zeroed invalid state) replaced by identity."""
    return np.where((np.abs(q).sum(-1, keepdims=True) == 0), np.array([1.0, 0, 0, 0]), q)


def quat_slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Quaternions (w,x,y,z) between q0 and q1 at fractions u (S,) -> (S,4)."""
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0[None] + u[:, None] * (q1 - q0)[None]
        return q / np.linalg.norm(q, axis=1, keepdims=True)
    th = np.arccos(np.clip(d, -1, 1))
    s = np.sin(th)
    return (np.sin((1 - u) * th)[:, None] * q0 + np.sin(u * th)[:, None] * q1) / s


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, u: float) -> np.ndarray:
    """Rigid pose a fraction u of the way from T0 to T1 (lerp of position, slerp of rotation)."""
    q = quat_slerp(mat_to_quat(T0[:3, :3]), mat_to_quat(T1[:3, :3]), np.array([u]))[0]
    return make_transform(quat_to_mat(q), (1 - u) * T0[:3, 3] + u * T1[:3, 3])
