"""Physical grasp trials in MuJoCo: the free-floating Franka hand grasps, lifts and shakes an object.

One :class:`GraspSim` per object: one compiled model (hand from :mod:`datagen.franka`, the
object's convex hulls and mass from ``stage=meshes``), many trials run at once through
``mujoco.rollout`` (a C loop over trials and steps, GIL released, optional thread pool). The
controls of every trial (finger command, object weight support, mocap pose) are precomputed as
arrays (:func:`motion_profile`, :func:`grasp_trajectory`, :func:`weld_targets`); Python does no
per-step and no per-trial work while simulating.

Trial (times and distances from ``label.*``)::

    approach  approach_s   the open hand moves approach_m along its +z onto the grasp pose
    close     close_s      the fingers close with the full grip force and keep squeezing
    lift      lift_s       the hand rises lift_m (minimum-jerk profile)
    shake     shake_s      the grasp centre circles in the vertical x-z plane (radius
                           shake_amplitude_m at shake_hz: peak acceleration A (2 pi f)^2,
                           3 g at the defaults) while the hand wobbles
                           +-shake_amplitude_deg about its x and y axes; smooth onset

World frame: the nominal grasp frame sits at the origin with its approach axis pointing down
(world -z), so gravity pulls the object out of the hand along the fingers (the picking case,
independent of how the mesh happens to be oriented). Gravity is on for the whole trial; the
object is held weightless (an applied force equal to its weight) until the lift starts, as if it
rested on a support that vanishes when the hand lifts. Pose jitter moves the hand relative to
the object; friction and mass are per-trial model parameters (one model copy per trial in a
batch, reused across batches).

Success: at the end, the finger gap is above ``min_finger_gap_m`` and the corners of the
object's box (``extents_m`` about the COM) have moved less than ``max_slip_m`` in the hand frame
since the end of closing (so an object turning in the fingers counts, not only one sliding
out). A trial that raised any MuJoCo warning (rollout stops it there: its clock stalls) or
reached a non-finite state is *invalid*: neither success nor failure.

Simulator settings (:class:`Settings`, from ``label.*``): 5 ms step, ``implicitfast``,
elliptic cones, ``impratio`` 10, Newton with up to 20 iterations and 50 line-search iterations
(Newton converges in 1.5 iterations on average here, so the caps cost nothing; with a cap of 4
iterations or 20 line-search steps the solve diverges on a few per cent of the first contacts
and launches the object, silently). :meth:`Settings.reference` is the fine setting (1 ms,
100/50 iterations) the labels are checked against (tests, ``benchmarks/label.py``).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import numpy as np

from datagen import franka
from datagen import geometry as geo
from datagen.gripper import Gripper

GRAVITY = 9.81
# Nominal world grasp frame: approach axis (z) pointing down, grasp axis along -y.
R_WORLD_GRASP = np.diag([1.0, -1.0, -1.0])
MAX_BATCH_STEPS = 48_000          # trials x steps per rollout call (memory of the state output)


# --------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class Settings:
    """MuJoCo solver settings of the label model."""
    timestep_s: float = 0.005
    solver: str = "Newton"
    iterations: int = 20
    ls_iterations: int = 50
    impratio: float = 10.0

    @classmethod
    def from_config(cls, label) -> "Settings":
        return cls(timestep_s=label.timestep_s, solver=label.solver, iterations=label.solver_iterations,
                   ls_iterations=label.ls_iterations, impratio=label.impratio)

    def reference(self, timestep_s: float = 0.001) -> "Settings":
        """The fine setting labels are validated against: small step, converged solver."""
        return replace(self, timestep_s=timestep_s, iterations=100, ls_iterations=50)

    def options(self) -> str:
        return (f'solver="{self.solver}" iterations="{self.iterations}" '
                f'ls_iterations="{self.ls_iterations}" impratio="{self.impratio:.9g}"')


@dataclass(frozen=True)
class Motion:
    """Timing and amplitudes of one trial (seconds, metres, degrees, Hz)."""
    approach_m: float = 0.05
    approach_s: float = 0.25
    close_s: float = 0.5
    lift_m: float = 0.10
    lift_s: float = 0.4
    shake_s: float = 0.5
    shake_amplitude_m: float = 0.03
    shake_amplitude_deg: float = 10.0
    shake_hz: float = 5.0

    @classmethod
    def from_config(cls, label) -> "Motion":
        return cls(**{k: getattr(label, k) for k in cls.__dataclass_fields__})

    @property
    def seconds(self) -> float:
        return self.approach_s + self.close_s + self.lift_s + self.shake_s

    def phase_steps(self, dt: float) -> tuple[int, int, int, int]:
        """Steps of (approach, close, lift, shake) at time step ``dt``."""
        n = [int(round(s / dt)) for s in (self.approach_s, self.close_s, self.lift_s, self.shake_s)]
        return n[0], max(n[1], 1), n[2], n[3]

    def steps(self, dt: float) -> int:
        return sum(self.phase_steps(dt))


@dataclass(frozen=True)
class Criterion:
    min_finger_gap_m: float = 0.002
    max_slip_m: float = 0.02


@dataclass
class Trials:
    """A batch of B trials on one object (object frame = centre of mass, metres).

    T_obj_grasp (B,4,4) float64  nominal grasp frame (z approach, y grasp axis, origin at the
                                 contact midpoint)
    opening_m   (B,)  float64    finger gap at the start
    T_jitter    (B,4,4) float64  perturbation of the grasp frame, in the grasp frame
    friction    (B,)  float64    sliding friction of every contact
    mass_scale  (B,)  float64    factor on the object's mass and inertia
    """
    T_obj_grasp: np.ndarray
    opening_m: np.ndarray
    T_jitter: np.ndarray
    friction: np.ndarray
    mass_scale: np.ndarray

    def __len__(self) -> int:
        return len(self.opening_m)

    def take(self, idx) -> "Trials":
        return Trials(self.T_obj_grasp[idx], self.opening_m[idx], self.T_jitter[idx], self.friction[idx],
                      self.mass_scale[idx])

    @classmethod
    def nominal(cls, T_obj_grasp, opening_m, friction: float = 0.8) -> "Trials":
        T = np.asarray(T_obj_grasp, dtype=np.float64).reshape(-1, 4, 4)
        b = len(T)
        return cls(T, np.broadcast_to(np.asarray(opening_m, float), (b,)).copy(),
                   np.broadcast_to(np.eye(4), (b, 4, 4)).copy(), np.full(b, float(friction)), np.ones(b))


@dataclass
class Results:
    """Per trial (B,): valid bool, success bool (False where invalid), final finger gap (m),
    slip (m): the largest displacement of the object's box corners in the hand frame since the
    end of closing. gap and slip are NaN where invalid."""
    valid: np.ndarray
    success: np.ndarray
    gap_m: np.ndarray
    slip_m: np.ndarray

    @classmethod
    def concat(cls, parts: list["Results"]) -> "Results":
        return cls(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("valid", "success", "gap_m", "slip_m")))


# --------------------------------------------------------------------------- sampling
def perturbations(rng: np.random.Generator, count: int, trials: int, jitter_m: float, jitter_deg: float,
                  friction_range, mass_scale_range) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Perturbations for ``count`` candidates x ``trials`` trials -> (count*trials,) rows.

    Trial 0 of each candidate is the nominal one (no jitter, mid-range friction, nominal mass),
    so ``trials=1`` is the single unperturbed trial of the paper; the others draw a translation
    uniform in a ball of radius ``jitter_m``, a rotation about a uniform axis by an angle uniform
    in [0, jitter_deg] (both about the grasp centre), friction uniform in ``friction_range`` and
    a mass scale uniform in ``mass_scale_range``. Returns T_jitter (C*K,4,4), friction (C*K,),
    mass_scale (C*K,), candidate-major."""
    n = count * trials
    direction = geo.normalize(rng.normal(size=(n, 3)))
    radius = jitter_m * np.cbrt(rng.random(n))
    axis = geo.normalize(rng.normal(size=(n, 3)))
    angle = np.deg2rad(jitter_deg) * rng.random(n)
    friction = rng.uniform(friction_range[0], friction_range[1], size=n)
    mass = rng.uniform(mass_scale_range[0], mass_scale_range[1], size=n)
    T = geo.make_transform(geo.axis_angle_to_mat(axis, angle), direction * radius[:, None])
    nominal = (np.arange(n) % trials) == 0
    T[nominal] = np.eye(4)
    friction[nominal] = 0.5 * (friction_range[0] + friction_range[1])
    mass[nominal] = 1.0
    return T, friction, mass


def farthest_points(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices (min(count, n),) of a farthest-point sample of ``points`` (n,3), seeded start."""
    n = len(points)
    if min(int(count), n) <= 0:
        return np.zeros(0, dtype=np.int64)
    return geo.farthest_point_indices(points, count, start=int(rng.integers(n)))


def spread_angles(free: np.ndarray, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``free`` (P,A) bool, up to ``count`` collision-free angle indices spread evenly
    over that row's free angles (in angle order, random offset). Returns idx (P,count) int64 and
    mask (P,count) bool (False where a row has fewer free angles than ``count``)."""
    free = np.asarray(free, dtype=bool)
    P = len(free)
    order = np.argsort(~free, axis=1, kind="stable")       # free indices first, ascending
    c = free.sum(axis=1)
    j = np.arange(count)
    pos = np.floor((j[None, :] + rng.random(P)[:, None]) * c[:, None] / count).astype(np.int64)
    pos = np.where(c[:, None] >= count, pos, j[None, :])
    mask = j[None, :] < np.minimum(c, count)[:, None]
    pos = np.clip(pos, 0, np.maximum(c - 1, 0)[:, None])
    return np.take_along_axis(order, pos, axis=1), mask


@dataclass
class Plan:
    """The trials of one object: candidates (pair, angle) and their K trials (candidate-major).

    pair (C,) int64 index into the analysis pairs; angle (C,) int64 index into approach_angles;
    eligible: number of analytic passes with at least one collision-free angle; candidates_all:
    collision-free (pair, angle) candidates among them (the exhaustive budget)."""
    pair: np.ndarray
    angle: np.ndarray
    trials: Trials
    per_candidate: int
    eligible: int
    candidates_all: int


def plan_trials(analysis: dict, label, gripper: Gripper, clearance_m: float, rng: np.random.Generator) -> Plan:
    """Choose pairs, angles and perturbations for one object from its analysis arrays.

    analysis: p1, p2 (N,3), width_m (N,), analytic_ok (N,), approach_angles (A,),
    collision_free (N,A), antipodal (N,) (optional). Pairs: ``label.pairs_per_object`` pairs with
    at least one collision-free angle, farthest-point sampled on the contact midpoints: analytic
    passes, and a ``label.near_miss_fraction`` share of near misses (antipodal score in
    [``label.near_miss_min_antipodal``, threshold)) when the object has them; angles:
    ``label.angles_per_pair`` of each pair's collision-free angles (:func:`spread_angles`);
    ``label.trials`` trials each (:func:`perturbations`). Every draw comes from ``rng``."""
    free = np.asarray(analysis["collision_free"], dtype=bool)
    ok = np.asarray(analysis["analytic_ok"], dtype=bool) & free.any(axis=1)
    eligible = np.flatnonzero(ok)
    mid = 0.5 * (np.asarray(analysis["p1"], np.float64) + np.asarray(analysis["p2"], np.float64))
    # Near misses: a share of the budget goes to pairs just below the analytic threshold, where
    # the antipodal score alone cannot tell; physics decides them (positives the analytic rule
    # would miss, and the physically failed negatives the dataset needs).
    n_near = int(round(label.pairs_per_object * label.near_miss_fraction))
    near = np.zeros(0, dtype=np.int64)
    if n_near and "antipodal" in analysis:
        s = np.asarray(analysis["antipodal"], np.float64)
        near = np.flatnonzero(~np.asarray(analysis["analytic_ok"], bool) & free.any(axis=1)
                              & (s >= label.near_miss_min_antipodal))
        near = near[farthest_points(mid[near], n_near, rng)]
    pairs = eligible[farthest_points(mid[eligible], label.pairs_per_object - len(near), rng)]
    pairs = np.concatenate([pairs, near])
    ang_idx, mask = spread_angles(free[pairs], label.angles_per_pair, rng)
    pair = np.repeat(pairs, mask.sum(axis=1))
    angle = ang_idx[mask]
    K = int(label.trials)
    T_obj_grasp = geo.grasp_frames(np.asarray(analysis["p1"])[pair], np.asarray(analysis["p2"])[pair],
                                   np.asarray(analysis["approach_angles"], np.float64))
    T_obj_grasp = T_obj_grasp[np.arange(len(pair)), angle]
    width = np.asarray(analysis["width_m"], np.float64)[pair]
    opening = np.minimum(width + 2.0 * clearance_m, gripper.max_opening_m)
    T_jit, friction, mass = perturbations(rng, len(pair), K, label.jitter_m, label.jitter_deg,
                                          label.friction_range, label.mass_scale_range)
    trials = Trials(np.repeat(T_obj_grasp, K, axis=0), np.repeat(opening, K), T_jit, friction, mass)
    return Plan(pair.astype(np.int64), angle.astype(np.int64), trials, K, int(len(eligible)),
                int(free[eligible].sum()))


def aggregate(plan: Plan, results: "Results", shape: tuple[int, int], threshold: float) -> dict:
    """Per-candidate counts scattered into the analysis grid and the per-pair labels.

    Returns trials, success, invalid (N,A) uint8; quality (N,) float32 = best success fraction
    over the pair's tried angles with valid trials (NaN where none); label (N,) bool = quality
    >= threshold (False where NaN); tried (N,) bool = the pair has at least one valid trial
    (exactly where quality is finite; a pair whose trials were all invalid shows only in
    ``invalid``)."""
    N, A = shape
    K = plan.per_candidate
    valid = results.valid.reshape(-1, K).sum(axis=1)
    succ = results.success.reshape(-1, K).sum(axis=1)
    trials = np.zeros((N, A), np.uint8)
    success = np.zeros((N, A), np.uint8)
    invalid = np.zeros((N, A), np.uint8)
    trials[plan.pair, plan.angle] = valid
    success[plan.pair, plan.angle] = succ
    invalid[plan.pair, plan.angle] = K - valid
    frac = np.where(trials > 0, success / np.maximum(trials, 1), -1.0)
    best = frac.max(axis=1) if A else np.full(N, -1.0)
    quality = np.where(best >= 0, best, np.nan).astype(np.float32)
    tried = trials.sum(axis=1) > 0
    label = np.nan_to_num(quality, nan=-1.0) >= threshold
    return {"trials": trials, "success": success, "invalid": invalid, "quality": quality,
            "label": label, "tried": tried}


# --------------------------------------------------------------------------- trajectories
def _smooth(u):
    """Minimum-jerk ramp 0 -> 1 on u in [0, 1] (zero velocity and acceleration at both ends)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def _qmul(a, b):
    """Quaternion products (w,x,y,z), broadcasting (...,4)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def _qaxis(axis: int, angle):
    angle = np.asarray(angle, dtype=np.float64)
    q = np.zeros(angle.shape + (4,))
    q[..., 0] = np.cos(0.5 * angle)
    q[..., 1 + axis] = np.sin(0.5 * angle)
    return q


def motion_profile(motion: Motion, dt: float) -> dict:
    """Desired motion sampled at t_k = k dt, k = 0..S (S+1 samples; sample 0 is the start).

    back: distance the grasp centre is backed off along -z_grasp; up: world +z offset (lift +
    shake); side: world x offset (shake); tilt_x, tilt_y: shake rotations about the grasp x and
    y axes (rad). Per step k = 0..S-1 (the step from t_k to t_k+1): closing (fingers commanded
    closed) and weightless (object weight compensated)."""
    na, nc, nl, ns = motion.phase_steps(dt)
    S = na + nc + nl + ns
    k = np.arange(S + 1)
    back = motion.approach_m * (1.0 - _smooth(k / max(na, 1)))
    lift = motion.lift_m * _smooth((k - na - nc) / max(nl, 1))
    tau = np.maximum(k - na - nc - nl, 0) * dt
    # envelope over the first period: the shake starts with zero velocity and acceleration, and
    # the onset stays within ~1.2x of the steady peak acceleration A (2 pi f)^2
    env = _smooth(tau * motion.shake_hz)
    phase = 2.0 * np.pi * motion.shake_hz * tau
    amp = motion.shake_amplitude_m * env
    ang = np.deg2rad(motion.shake_amplitude_deg) * env
    step = np.arange(S)
    return {
        "steps": (na, nc, nl, ns),
        "back": back,
        "up": lift + amp * np.sin(phase),
        "side": amp * np.cos(phase),
        "tilt_x": ang * np.sin(phase),
        "tilt_y": ang * np.cos(phase),
        "closing": step >= na,
        "weightless": step < na + nc,
    }


def _qexp(rotvec):
    """Rotation vectors (...,3) -> unit quaternions (...,4)."""
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    scale = np.where(angle > 1e-12, np.sin(half) / np.maximum(angle, 1e-12), 0.5)
    return np.concatenate([np.cos(half), rotvec * scale], axis=-1)


def _qlog_rel(qa, qb):
    """Rotation vectors of qa^-1 qb (...,3) in qa's frame (small or large angles)."""
    d = _qmul(qa * np.array([1.0, -1, -1, -1]), qb)
    d = d * np.where(d[..., :1] < 0, -1.0, 1.0)
    v = d[..., 1:]
    sin_half = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, d[..., :1])
    return np.where(sin_half > 1e-12, v * angle / np.maximum(sin_half, 1e-12), 2.0 * v)


def grasp_trajectory(T_world_grasp: np.ndarray, profile: dict) -> tuple[np.ndarray, np.ndarray]:
    """Desired grasp-frame (TCP) poses of B trials at the S+1 sample times of ``profile``.

    T_world_grasp (B,4,4): each trial's grasp frame at the end of the approach. The shake
    rotates about the grasp centre. Returns pos (B,S+1,3) in the world and quat (B,S+1,4)
    (w,x,y,z); the hand body of :mod:`datagen.franka` has its origin at this frame."""
    T = np.asarray(T_world_grasp, dtype=np.float64)
    R0 = T[:, :3, :3]
    q0 = geo.mat_to_quat(R0)                                             # (B,4)
    qs = _qmul(_qaxis(0, profile["tilt_x"]), _qaxis(1, profile["tilt_y"]))   # (S+1,4) grasp frame
    pos = T[:, None, :3, 3] - R0[:, None, :, 2] * profile["back"][None, :, None]
    pos = pos + np.stack([profile["side"], np.zeros_like(profile["up"]), profile["up"]], -1)[None]
    return pos, _qmul(q0[:, None, :], qs[None, :, :])


def weld_targets(pos: np.ndarray, quat: np.ndarray, dt: float, lead: tuple[float, float]):
    """Mocap targets (B,S,3), (B,S,4) for steps k = 0..S-1 that make the welded hand reach the
    desired pose of sample k+1 at the end of step k.

    The weld's reference acceleration at step k sees the state at t_k (the desired pose, the
    backward-difference velocity ``v_k``); the target leads the pose by ``t1 v_k + t2 a_k``,
    ``a_k`` the second difference that the semi-implicit step needs to land on sample k+1
    (``lead`` from :func:`datagen.franka.weld_lead`). Rotations: the same, with body rates,
    composed on the right."""
    t1, t2 = lead
    prev = np.concatenate([pos[:, :1], pos[:, :-2]], axis=1)            # x_{k-1} (at rest before 0)
    x, nxt = pos[:, :-1], pos[:, 1:]
    v = (x - prev) / dt
    a = (nxt - 2.0 * x + prev) / (dt * dt)
    target_pos = x + t1 * v + t2 * a
    qprev = np.concatenate([quat[:, :1], quat[:, :-2]], axis=1)
    q, qnxt = quat[:, :-1], quat[:, 1:]
    w = _qlog_rel(qprev, q) / dt                                         # body rate over [k-1, k]
    w_next = _qlog_rel(q, qnxt) / dt                                     # body rate over [k, k+1]
    target_quat = _qmul(q, _qexp(t1 * w + t2 * (w_next - w) / dt))
    return target_pos, target_quat


def _safe_quat(q):
    """Quaternions with all-zero rows (a zeroed invalid state) replaced by identity."""
    return np.where((np.abs(q).sum(-1, keepdims=True) == 0), np.array([1.0, 0, 0, 0]), q)


# --------------------------------------------------------------------------- the simulator
class GraspSim:
    """The label model of one object and a rollout engine for batches of trials.

    rec: :class:`meshes.catalog.ObjectRecord`; ``threads`` > 1 runs a rollout thread pool."""

    def __init__(self, rec, gripper: Gripper = Gripper(), grip_force_n: float = 70.0,
                 settings: Settings = Settings(), threads: int = 1):
        import mujoco

        from datagen import mjcf

        self.rec, self.gripper, self.settings, self.threads = rec, gripper, settings, int(threads)
        self.grip_force_n = float(grip_force_n)
        body = franka.hand_body(gripper) + mjcf.object_body(rec, "obj", free=True)
        assets = franka.hand_assets(gripper) + mjcf.object_assets(rec, "obj")
        xml = mjcf.world(body, assets, timestep=settings.timestep_s, options=settings.options(),
                         extra=franka.hand_extra(gripper, grip_force_n=grip_force_n))
        m = mujoco.MjModel.from_xml_string(xml)
        # One contact model for every geom (hand and object): the pair's friction is then the
        # trial's friction, and the solref is the same at every time step (see datagen.franka).
        m.geom_friction[:] = franka.FINGER_FRICTION
        m.geom_solref[:] = franka.CONTACT_SOLREF
        m.geom_solimp[:] = franka.CONTACT_SOLIMP
        m.geom_condim[:] = 4
        self.model = m
        self.obj_body = m.body("obj").id
        self.obj_qpos = int(m.jnt_qposadr[m.joint("obj_joint").id])
        self.obj_dof = int(m.jnt_dofadr[m.joint("obj_joint").id])
        self.hand_qpos = int(m.jnt_qposadr[m.joint("hand_free").id])
        self.finger_qpos = np.array([m.jnt_qposadr[m.joint(f"hand_{s}_joint").id] for s in ("left", "right")])
        self.mass0 = float(m.body_mass[self.obj_body])
        self.inertia0 = m.body_inertia[self.obj_body].copy()
        # corners of the object's box (extents about the COM, object frame): slip is measured
        # on them, so an object turning in the hand counts as well as one sliding out
        half = 0.5 * np.asarray(rec.extents_m, dtype=np.float64)
        self.corners = half * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        self.spec_full = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self.spec_ctrl = int(mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_QFRC_APPLIED
                             | mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT)
        self.nstate = mujoco.mj_stateSize(m, self.spec_full)
        self.ncontrol = mujoco.mj_stateSize(m, self.spec_ctrl)
        data = mujoco.MjData(m)
        self.state0 = np.empty(self.nstate)
        mujoco.mj_getState(m, data, self.state0, self.spec_full)
        self._datas = [mujoco.MjData(m) for _ in range(max(1, self.threads))]
        self._models: list = []
        self._rollout = None

    def close(self) -> None:
        if self._rollout is not None:
            self._rollout.close()
            self._rollout = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---------------------------------------------------------------- building blocks
    def world_poses(self, trials: Trials) -> tuple[np.ndarray, np.ndarray]:
        """T_world_grasp (B,4,4) of the (jittered) grasp and T_world_obj (B,4,4)."""
        G0 = geo.make_transform(R_WORLD_GRASP, np.zeros(3))
        T_world_obj = G0 @ geo.invert(trials.T_obj_grasp)
        T_world_grasp = G0 @ trials.T_jitter
        return T_world_grasp, T_world_obj

    def inputs(self, trials: Trials, motion: Motion):
        """Initial states (B,nstate), controls (B,S,ncontrol) and the motion profile."""
        dt = self.settings.timestep_s
        prof = motion_profile(motion, dt)
        T_world_grasp, T_world_obj = self.world_poses(trials)
        pos_d, quat_d = grasp_trajectory(T_world_grasp, prof)
        pos, quat = weld_targets(pos_d, quat_d, dt, franka.weld_lead())
        B, S = len(trials), pos.shape[1]
        opening = np.minimum(trials.opening_m, self.gripper.max_opening_m)
        x0 = np.tile(self.state0, (B, 1))
        qpos = x0[:, 1:1 + self.model.nq]                 # view: state = [time, qpos, qvel, ...]
        qpos[:, self.hand_qpos:self.hand_qpos + 3] = pos_d[:, 0]
        qpos[:, self.hand_qpos + 3:self.hand_qpos + 7] = quat_d[:, 0]
        qpos[:, self.finger_qpos] = franka.hand_qpos(opening)
        qpos[:, self.obj_qpos:self.obj_qpos + 3] = T_world_obj[:, :3, 3]
        qpos[:, self.obj_qpos + 3:self.obj_qpos + 7] = geo.mat_to_quat(T_world_obj[:, :3, :3])
        nv = self.model.nv
        u = np.zeros((B, S, self.ncontrol))
        u[:, :, 0] = np.where(prof["closing"][None, :], franka.CLOSE_CTRL_M, 0.5 * opening[:, None])
        weight = self.mass0 * trials.mass_scale * GRAVITY
        u[:, :, 1 + self.obj_dof + 2] = weight[:, None] * prof["weightless"][None, :]
        u[:, :, 1 + nv:1 + nv + 3] = pos
        u[:, :, 1 + nv + 3:1 + nv + 7] = quat
        return x0, u, prof

    # ---------------------------------------------------------------- running
    def run(self, trials: Trials, motion: Motion = Motion(), criterion: Criterion = Criterion()) -> Results:
        """Simulate every trial; batches bounded by :data:`MAX_BATCH_STEPS`."""
        S = motion.steps(self.settings.timestep_s)
        batch = max(1, MAX_BATCH_STEPS // S)
        parts = [self._run_batch(trials.take(slice(i, i + batch)), motion, criterion)
                 for i in range(0, len(trials), batch)]
        if not parts:
            e = np.zeros(0)
            return Results(e.astype(bool), e.astype(bool), e, e)
        return Results.concat(parts)

    def _models_for(self, trials: Trials) -> list:
        """One model per trial with its friction and object mass (copies reused across batches)."""
        while len(self._models) < len(trials):
            self._models.append(copy.deepcopy(self.model))
        models = self._models[:len(trials)]
        for mdl, mu, s in zip(models, trials.friction, trials.mass_scale):
            mdl.geom_friction[:, 0] = mu
            mdl.body_mass[self.obj_body] = self.mass0 * s
            mdl.body_inertia[self.obj_body] = self.inertia0 * s
        return models

    def _run_batch(self, trials: Trials, motion: Motion, criterion: Criterion) -> Results:
        x0, u, prof = self.inputs(trials, motion)
        return self.evaluate(self.simulate(x0, u, self._models_for(trials)), prof, criterion)

    def simulate(self, x0: np.ndarray, u: np.ndarray, models: list) -> np.ndarray:
        """Roll out initial states x0 (B,nstate) under controls u (B,S,ncontrol) with one model
        per trial -> states (B,S,nstate) after every step (``mujoco.rollout``: a trajectory that
        raises a warning is stopped there and its last state repeated)."""
        from mujoco import rollout

        if self._rollout is None:
            self._rollout = rollout.Rollout(nthread=self.threads if self.threads > 1 else 0)
        state, _ = self._rollout.rollout(models, self._datas, x0, u, control_spec=self.spec_ctrl)
        return state

    def evaluate(self, state: np.ndarray, prof: dict, criterion: Criterion) -> Results:
        """Success/validity from the rollout states (B,S,nstate)."""
        dt = self.settings.timestep_s
        na, nc, nl, ns = prof["steps"]
        S = state.shape[1]
        finite = np.isfinite(state).all(axis=(1, 2))
        # rollout stops a trajectory at its first warning and repeats that state: time stalls
        valid = finite & (np.abs(state[:, -1, 0] - self.state0[0] - S * dt) < 0.5 * dt)
        qpos = np.nan_to_num(state[:, :, 1:1 + self.model.nq])
        close_end, end = qpos[:, na + nc - 1], qpos[:, -1]

        def corners_in_hand(q):
            p_h, q_h = q[:, self.hand_qpos:self.hand_qpos + 3], q[:, self.hand_qpos + 3:self.hand_qpos + 7]
            p_o, q_o = q[:, self.obj_qpos:self.obj_qpos + 3], q[:, self.obj_qpos + 3:self.obj_qpos + 7]
            R_h, R_o = geo.quat_to_mat(_safe_quat(q_h)), geo.quat_to_mat(_safe_quat(q_o))
            world = p_o[:, None, :] + np.einsum("bij,kj->bki", R_o, self.corners)
            return np.einsum("bji,bkj->bki", R_h, world - p_h[:, None, :])

        slip = np.linalg.norm(corners_in_hand(end) - corners_in_hand(close_end), axis=-1).max(-1)
        gap = end[:, self.finger_qpos].sum(-1)
        success = valid & (gap > criterion.min_finger_gap_m) & (slip < criterion.max_slip_m)
        return Results(valid, success, np.where(valid, gap, np.nan), np.where(valid, slip, np.nan))

    # ---------------------------------------------------------------- measurement
    def raw_step_rate(self, trials: Trials, motion: Motion = Motion()) -> tuple[float, int]:
        """mj_step calls per second on this model, timing only mj_step, over the same trials
        (one MjData, controls written between the timed calls). Returns (rate, steps)."""
        import time

        import mujoco

        x0, u, _ = self.inputs(trials, motion)
        models = self._models_for(trials)
        d = mujoco.MjData(self.model)
        spent, steps = 0.0, 0
        for b, mdl in enumerate(models):
            mujoco.mj_resetData(mdl, d)
            mujoco.mj_setState(mdl, d, x0[b], self.spec_full)
            for k in range(u.shape[1]):
                mujoco.mj_setState(mdl, d, u[b, k], self.spec_ctrl)
                t0 = time.perf_counter()
                mujoco.mj_step(mdl, d)
                spent += time.perf_counter() - t0
            steps += u.shape[1]
        return steps / spent, steps
