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
object floats (an upward force equal to its weight at its COM) until the pads reach it
(``support="touch"``, :func:`support_steps`; ``"lift"``: until the lift starts). The world
varies per trial (:func:`sample_variation`: pose jitter of the hand relative to the object, friction,
density, COM offset); friction, mass, inertia and COM are per-trial model parameters (one
model copy per trial in a batch, reused across batches, MuJoCo's mass-derived constants
recomputed). The pads touch as patches or as points (:class:`ContactModel`).

Budget (:func:`plan_trials`): pairs drawn in strata (:func:`strata`: analytic passes, near
misses, pairs far below the threshold, friction-cone sampler pairs) by shares
(:func:`allocate`), angles spread over each pair's collision-free ones; per-angle counts and
the pair-level rule in :func:`aggregate` / :func:`pair_labels`.

Success: at the end, the finger gap is above ``min_finger_gap_m``, the corners of the
object's box (``extents_m`` about the COM) have moved less than ``max_slip_m`` in the hand frame
since the end of closing (so an object turning in the fingers counts, not only one sliding
out), and the grasp axis turned less than ``max_turn_deg`` in the hand while the fingers
closed (an object squeezed round into another pair was not held at this one). A trial that
raised any MuJoCo warning (rollout stops it there: its clock stalls) or reached a non-finite
state is *invalid*: neither success nor failure.

Simulator settings (the ``label`` config section itself): 2 ms step (trials at a criterion's
edge agree with the 1 ms reference far better than at 5 ms, see docs), ``implicitfast``,
elliptic cones, ``impratio`` 10, Newton with up to 20 iterations and 50 line-search iterations
(Newton converges in 1.5 iterations on average here, so the caps cost nothing; with a cap of 4
iterations or 20 line-search steps the solve diverges on a few per cent of the first contacts
and launches the object, silently). :func:`reference_settings` is the fine setting (1 ms,
100/50 iterations) the labels are checked against (tests, ``benchmarks/label.py``).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import numpy as np

from datagen import franka, mjcf
from datagen import geometry as geo
from datagen.gripper import Gripper
from labeling.config import LabelConfig

GRAVITY = 9.81
# Nominal world grasp frame: approach axis (z) pointing down, grasp axis along -y.
R_WORLD_GRASP = np.diag([1.0, -1.0, -1.0])
MAX_BATCH_STEPS = 48_000          # trials x steps per rollout call (memory of the state output)


# --------------------------------------------------------------------------- settings
# MuJoCo solver settings of the label model (timestep_s, solver, solver_iterations,
# ls_iterations, impratio) are read directly from the ``label`` config section: no copy here.
def reference_settings(label: LabelConfig, timestep_s: float = 0.001) -> LabelConfig:
    """The fine setting labels are validated against: small step, converged solver."""
    return replace(label, timestep_s=timestep_s, solver_iterations=100, ls_iterations=50)


def solver_options(label: LabelConfig) -> str:
    """The MJCF ``<option>`` attributes of the label section's solver settings."""
    return (f'solver="{label.solver}" iterations="{label.solver_iterations}" '
            f'ls_iterations="{label.ls_iterations}" impratio="{label.impratio:.9g}"')


@dataclass(frozen=True)
class ContactModel:
    """How the finger pads touch the object (sources in docs/dataset-format.md, labels).

    ``patch``: MuJoCo's multi-point convex collision (multiccd) puts several contact points
    on the overlap of the pad's flat face and the object, so the pad resists turning and
    tilting over its area; each point carries the torsional friction of a Hertzian rubber
    patch (``torsion_patch_m`` x mu). ``point``: one contact per pad (multiccd off) carrying
    the torsional friction of the whole pad as a uniform-pressure disc (``torsion_pad_m`` x
    mu). Both: condim 6 with rolling friction ``rolling_m``."""
    name: str = "patch"
    torsion_patch_m: float = 0.00365    # 3 pi/16 a, a = 6.2 mm (Hertz: 35 N, R 3 cm, E 2.5 MPa rubber)
    torsion_pad_m: float = 0.00713      # 2/3 a, a = 10.7 mm: a 2 x 1.8 cm pad as a disc
    rolling_m: float = 0.0001           # rolling resistance length of rubber (c_rr 0.01 x a)

    @property
    def multiccd(self) -> bool:
        if self.name not in ("patch", "point"):
            raise ValueError(f"label.contact_model must be patch or point, got {self.name!r}")
        return self.name == "patch"

    @property
    def torsion_per_mu(self) -> float:
        return self.torsion_patch_m if self.multiccd else self.torsion_pad_m


# The motion of one trial (approach_m, approach_s, close_s, lift_m, lift_s, shake_s,
# shake_amplitude_m, shake_amplitude_deg, shake_hz, support: seconds, metres, degrees, Hz) is read
# directly from the ``label`` config section (:class:`labeling.config.LabelConfig`): no copy here.
def phase_steps(motion: LabelConfig, dt: float) -> tuple[int, int, int, int]:
    """Steps of (approach, close, lift, shake) at time step ``dt``."""
    n = [int(round(s / dt)) for s in (motion.approach_s, motion.close_s, motion.lift_s, motion.shake_s)]
    return n[0], max(n[1], 1), n[2], n[3]


def trial_steps(motion: LabelConfig, dt: float) -> int:
    """Time steps of one trial at time step ``dt``."""
    return sum(phase_steps(motion, dt))


# The success criterion (min_finger_gap_m, max_slip_m, max_turn_deg: the grasp axis, p2 - p1 in
# the object frame, may turn at most this much in the hand while the fingers close, since an
# object squeezed round into another pair was not held at this one) is read directly from the
# ``label`` config section too: no copy here.


@dataclass
class Trials:
    """A batch of B trials on one object (object frame = centre of mass, metres).

    T_obj_grasp (B,4,4) float64  nominal grasp frame (z approach, y grasp axis, origin at the
                                 contact midpoint)
    opening_m   (B,)  float64    finger gap at the start
    T_jitter    (B,4,4) float64  perturbation of the grasp frame, in the grasp frame
    friction    (B,)  float64    sliding friction of every contact
    mass_scale  (B,)  float64    factor on the object's mass and inertia
    com_offset  (B,3) float64    centre-of-mass offset from the geometric one, object frame, m
    width_m     (B,)  float64    contact width |p2 - p1| (when the fingers touch; NaN: unknown,
                                 the object is then supported until the fingers are closed
                                 as far as the opening allows, see :func:`support_steps`)
    """
    T_obj_grasp: np.ndarray
    opening_m: np.ndarray
    T_jitter: np.ndarray
    friction: np.ndarray
    mass_scale: np.ndarray
    com_offset: np.ndarray | None = None
    width_m: np.ndarray | None = None

    def __post_init__(self):
        b = len(self.opening_m)
        if self.com_offset is None:
            self.com_offset = np.zeros((b, 3))
        if self.width_m is None:
            self.width_m = np.full(b, np.nan)

    def __len__(self) -> int:
        return len(self.opening_m)

    def take(self, idx) -> "Trials":
        return Trials(self.T_obj_grasp[idx], self.opening_m[idx], self.T_jitter[idx], self.friction[idx],
                      self.mass_scale[idx], self.com_offset[idx], self.width_m[idx])

    @classmethod
    def nominal(cls, T_obj_grasp, opening_m, friction: float = 0.8, width_m=None) -> "Trials":
        T = np.asarray(T_obj_grasp, dtype=np.float64).reshape(-1, 4, 4)
        b = len(T)
        w = None if width_m is None else np.broadcast_to(np.asarray(width_m, float), (b,)).copy()
        return cls(T, np.broadcast_to(np.asarray(opening_m, float), (b,)).copy(),
                   np.broadcast_to(np.eye(4), (b, 4, 4)).copy(), np.full(b, float(friction)), np.ones(b),
                   None, w)


@dataclass
class Results:
    """Per trial (B,): valid bool, success bool (False where invalid), final finger gap (m),
    slip (m): the largest displacement of the object's box corners in the hand frame since the
    end of closing; turn (deg): how far the grasp axis turned in the hand while the fingers
    closed. gap, slip and turn are NaN where invalid."""
    valid: np.ndarray
    success: np.ndarray
    gap_m: np.ndarray
    slip_m: np.ndarray
    turn_deg: np.ndarray | None = None

    def __post_init__(self):
        if self.turn_deg is None:
            self.turn_deg = np.zeros(len(self.valid))

    @classmethod
    def concat(cls, parts: list["Results"]) -> "Results":
        return cls(*(np.concatenate([getattr(p, k) for p in parts])
                     for k in ("valid", "success", "gap_m", "slip_m", "turn_deg")))


# --------------------------------------------------------------------------- sampling
# How the world varies between trials is read directly from the ``label`` config section
# (ranges and their sources in docs/dataset-format.md, section labels): jitter_m, jitter_deg:
# hand pose relative to the object (ball radius, rotation angle); friction_range: sliding
# friction of the pad-object contact, uniform; density_range: the object's density in kg/m^3,
# log-uniform (mass and inertia scale with it); com_offset_fraction: centre-of-mass offset per
# axis, uniform in +- this fraction of the object's half extent. No copy of them here.
def nominal_friction(label: LabelConfig) -> float:
    """The friction of the nominal trial: the middle of ``label.friction_range``."""
    return 0.5 * (label.friction_range[0] + label.friction_range[1])


def nominal_density(label: LabelConfig) -> float:
    """The density of the nominal trial: the geometric mean of ``label.density_range``."""
    return float(np.sqrt(label.density_range[0] * label.density_range[1]))


def sample_variation(label: LabelConfig, rng: np.random.Generator, count: int, trials: int, density0: float,
                     extents_m) -> dict:
    """Perturbations of ``count`` candidates x ``trials`` trials -> (count*trials,) rows,
    candidate-major: T_jitter (n,4,4), friction (n,), mass_scale (n,) (drawn density /
    ``density0``, the density the object's record was built with), com_offset (n,3).

    Trial 0 of each candidate is the nominal one (no jitter, mid-range friction, the
    geometric mean of the density range, no COM offset), so ``trials=1`` is the single
    unperturbed trial of the paper; the others draw a translation uniform in a ball of
    radius ``jitter_m``, a rotation about a uniform axis by an angle uniform in
    [0, jitter_deg] (both about the grasp centre), and the world's parameters above."""
    n = count * trials
    direction = geo.normalize(rng.normal(size=(n, 3)))
    radius = label.jitter_m * np.cbrt(rng.random(n))
    axis = geo.normalize(rng.normal(size=(n, 3)))
    angle = np.deg2rad(label.jitter_deg) * rng.random(n)
    friction = rng.uniform(label.friction_range[0], label.friction_range[1], size=n)
    lo, hi = np.log(label.density_range[0]), np.log(label.density_range[1])
    density = np.exp(rng.uniform(lo, hi, size=n))
    half = 0.5 * np.asarray(extents_m, dtype=np.float64).reshape(3)
    com = rng.uniform(-1.0, 1.0, size=(n, 3)) * label.com_offset_fraction * half
    T = geo.make_transform(geo.axis_angle_to_mat(axis, angle), direction * radius[:, None])
    nominal = (np.arange(n) % trials) == 0
    T[nominal] = np.eye(4)
    friction[nominal] = nominal_friction(label)
    density[nominal] = nominal_density(label)
    com[nominal] = 0.0
    return {"T_jitter": T, "friction": friction, "mass_scale": density / float(density0), "com_offset": com}


def variation_trials(label: LabelConfig, rng, T_obj_grasp, opening_m, width_m, K: int, density0: float,
                     extents_m) -> Trials:
    """K perturbed trials (candidate-major, :func:`sample_variation`) of each candidate (C,4,4),
    (C,), (C,)."""
    v = sample_variation(label, rng, len(T_obj_grasp), K, density0, extents_m)
    return Trials(np.repeat(T_obj_grasp, K, axis=0), np.repeat(opening_m, K), v["T_jitter"], v["friction"],
                  v["mass_scale"], v["com_offset"], np.repeat(width_m, K))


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


STRATA = ("analytic", "near_miss", "below", "cone")
STRATUM_NONE = 255               # a pair the budget did not draw


def strata(analysis: dict, near_miss_min_antipodal: float) -> np.ndarray:
    """Stratum (N,) uint8 of every analysis pair (index into :data:`STRATA`).

    0 analytic: matched along -n1 (``source`` 0) and ``analytic_ok``; 1 near_miss: not
    analytic_ok, antipodal >= ``near_miss_min_antipodal``; 2 below: a lower score (far from
    antipodal); 3 cone: matched by the friction-cone sampler (``source`` 1) and analytic_ok.
    Near misses and pairs below come from either sampler (on primitives the rays along -n are
    nearly all exactly antipodal, so the cone sampler is where they come from); ``source``
    tells which."""
    ok = np.asarray(analysis["analytic_ok"], dtype=bool)
    N = len(ok)
    source = np.asarray(analysis.get("source", np.zeros(N, np.uint8)))
    s = np.asarray(analysis["antipodal"], np.float64) if "antipodal" in analysis else np.where(ok, 1.0, 0.0)
    st = np.where(ok, np.where(source == 1, 3, 0), np.where(s >= near_miss_min_antipodal, 1, 2))
    return st.astype(np.uint8)


def allocate(total: int, fractions, available) -> np.ndarray:
    """Pairs drawn per stratum: ``round(total * fraction)`` each, capped by what the stratum
    has; what a stratum cannot use goes to the others in proportion to their fractions (then
    to any stratum with pairs left), so the budget is spent whenever there are pairs."""
    f = np.asarray(fractions, dtype=np.float64)
    avail = np.asarray(available, dtype=np.int64)
    want = np.floor(total * f / max(f.sum(), 1e-12) + 0.5).astype(np.int64)
    want[np.argmax(f)] += total - want.sum()                    # rounding: the sum is the total
    n = np.minimum(np.maximum(want, 0), avail)
    for _ in range(len(f) + 1):                                 # at most one round per stratum
        left = total - n.sum()
        spare = avail - n
        if left <= 0 or spare.sum() == 0:
            break
        w = np.where(spare > 0, np.maximum(f, 1e-9), 0.0)
        add = np.minimum(np.floor(left * w / w.sum()).astype(np.int64), spare)
        if add.sum() == 0:
            add[np.argmax(spare)] = min(left, spare.max())
        n += add
    return n


@dataclass
class Plan:
    """The trials of one object: candidates (pair, angle) and their K trials (candidate-major).

    pair (C,) int64 index into the analysis pairs; angle (C,) int64 index into approach_angles;
    stratum (N,) uint8 the stratum each analysis pair was drawn in (:data:`STRATUM_NONE` where
    not drawn); eligible: number of analytic passes with at least one collision-free angle;
    candidates_all: collision-free (pair, angle) candidates among them (the exhaustive budget);
    available (4,) pairs with a free angle per stratum."""
    pair: np.ndarray
    angle: np.ndarray
    trials: Trials
    per_candidate: int
    eligible: int
    candidates_all: int
    stratum: np.ndarray | None = None
    available: np.ndarray | None = None


def plan_trials(analysis: dict, label, gripper: Gripper, clearance_m: float, rng: np.random.Generator,
                rec=None) -> Plan:
    """Choose pairs, angles and perturbations for one object from its analysis arrays.

    analysis: p1, p2 (N,3), width_m (N,), analytic_ok (N,), approach_angles (A,),
    collision_free (N,A), antipodal (N,) and source (N,) (optional). Pairs: the
    ``label.pairs_per_object`` budget split over the strata (:func:`strata`) by
    ``label.stratum_fractions`` (:func:`allocate`), each stratum's pairs farthest-point sampled
    on the contact midpoints among its pairs with at least one collision-free angle; angles:
    ``label.angles_per_pair`` of each pair's collision-free angles (:func:`spread_angles`);
    ``label.trials`` trials each (:func:`variation_trials`; ``rec`` the object's record: its
    density and extents; without it the record's mass is taken as nominal and the extents
    from the contacts). Every draw comes from ``rng``."""
    free = np.asarray(analysis["collision_free"], dtype=bool)
    N = len(free)
    has_free = free.any(axis=1) if free.size else np.zeros(N, bool)
    ok = np.asarray(analysis["analytic_ok"], dtype=bool) & has_free
    eligible = np.flatnonzero(ok)
    p1, p2 = np.asarray(analysis["p1"], np.float64), np.asarray(analysis["p2"], np.float64)
    mid = 0.5 * (p1 + p2)
    st = strata(analysis, label.near_miss_min_antipodal)
    pools = [np.flatnonzero((st == k) & has_free) for k in range(len(STRATA))]
    counts = allocate(int(label.pairs_per_object), label.stratum_fractions, [len(p) for p in pools])
    drawn = [pool[farthest_points(mid[pool], c, rng)] for pool, c in zip(pools, counts)]
    pairs = np.concatenate(drawn).astype(np.int64) if drawn else np.zeros(0, np.int64)
    stratum = np.full(N, STRATUM_NONE, np.uint8)
    stratum[pairs] = st[pairs]
    ang_idx, mask = spread_angles(free[pairs], label.angles_per_pair, rng)
    pair = np.repeat(pairs, mask.sum(axis=1))
    angle = ang_idx[mask]
    K = int(label.trials)
    T_obj_grasp = geo.grasp_frames(p1[pair], p2[pair], np.asarray(analysis["approach_angles"], np.float64))
    T_obj_grasp = T_obj_grasp[np.arange(len(pair)), angle]
    width = np.asarray(analysis["width_m"], np.float64)[pair]
    opening = np.minimum(width + 2.0 * clearance_m, gripper.max_opening_m)
    if rec is not None:
        density0, extents = float(rec.density_kg_m3), rec.extents_m
    else:
        density0 = nominal_density(label)
        pts = np.vstack([p1, p2]) if N else np.zeros((1, 3))
        extents = pts.max(0) - pts.min(0)
    trials = variation_trials(label, rng, T_obj_grasp, opening, width, K, density0, extents)
    return Plan(pair.astype(np.int64), angle.astype(np.int64), trials, K, int(len(eligible)),
                int(free[eligible].sum()), stratum, np.array([len(p) for p in pools], np.int64))


def _per_angle(plan: Plan, results: "Results", shape: tuple[int, int]):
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
    return trials, success, invalid


def pair_labels(trials: np.ndarray, success: np.ndarray, threshold: float) -> dict:
    """Pair-level labels from per-angle counts (N,A).

    quality (N,) float32 = every success over every valid trial of the pair's tried angles
    (NaN where none): the chance that a collision-free approach of this pair holds, which is
    what a detector that picks the approach by collision alone gets; label = quality >=
    threshold. quality_best = the best angle's success fraction (the rule before: it labels a
    pair positive when one of its angles passed, and a max over noisy per-angle estimates is
    biased upward); angle_quality (N,A) float32 the per-angle fraction (NaN untried); the
    per-angle counts themselves are kept in the label file."""
    N, A = trials.shape
    frac = np.where(trials > 0, success / np.maximum(trials, 1), -1.0)
    best = frac.max(axis=1) if A else np.full(N, -1.0)
    tot = trials.sum(axis=1)
    quality = np.where(tot > 0, success.sum(axis=1) / np.maximum(tot, 1), np.nan).astype(np.float32)
    return {"quality": quality, "label": np.nan_to_num(quality, nan=-1.0) >= threshold,
            "quality_best": np.where(best >= 0, best, np.nan).astype(np.float32),
            "angle_quality": np.where(frac >= 0, frac, np.nan).astype(np.float32), "tried": tot > 0}


def aggregate(plan: Plan, results: "Results", shape: tuple[int, int], threshold: float,
              alt: "Results | None" = None) -> dict:
    """Per-candidate counts scattered into the analysis grid and the per-pair labels.

    Returns trials, success, invalid (N,A) uint8; quality (N,) float32 = success fraction over
    all valid trials of the pair's tried angles (NaN where none); label (N,) bool = quality
    >= threshold (False where NaN); tried (N,) bool = the pair has at least one valid trial
    (exactly where quality is finite; a pair whose trials were all invalid shows only in
    ``invalid``); quality_best (N,), angle_quality (N,A) (:func:`pair_labels`); stratum (N,).
    With ``alt`` (the same trials under the other contact model): alt_trials, alt_success
    (N,A) uint8, alt_label (N,) bool and model_flip (N,) bool: tried under both and the
    labels differ; angle_flip (N,A) bool the same per candidate (pair, angle)."""
    trials, success, invalid = _per_angle(plan, results, shape)
    out = {"trials": trials, "success": success, "invalid": invalid, **pair_labels(trials, success, threshold)}
    out["stratum"] = (plan.stratum if plan.stratum is not None
                      else np.full(shape[0], STRATUM_NONE, np.uint8))
    if alt is not None:
        at, asu, _ = _per_angle(plan, alt, shape)
        lab2 = pair_labels(at, asu, threshold)
        both = (trials > 0) & (at > 0)
        good = success >= threshold * np.maximum(trials, 1)
        good2 = asu >= threshold * np.maximum(at, 1)
        out.update(alt_trials=at, alt_success=asu, alt_label=lab2["label"],
                   model_flip=out["tried"] & lab2["tried"] & (out["label"] != lab2["label"]),
                   angle_flip=both & (good != good2))
    return out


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


def motion_profile(motion: LabelConfig, dt: float) -> dict:
    """Desired motion sampled at t_k = k dt, k = 0..S (S+1 samples; sample 0 is the start).

    back: distance the grasp centre is backed off along -z_grasp; up: world +z offset (lift +
    shake); side: world x offset (shake); tilt_x, tilt_y: shake rotations about the grasp x and
    y axes (rad). Per step k = 0..S-1 (the step from t_k to t_k+1): closing (fingers commanded
    closed) and weightless (object weight compensated)."""
    na, nc, nl, ns = phase_steps(motion, dt)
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
        "weightless": step < na + nc,         # the "lift" protocol; "touch": see support_steps
    }


def support_steps(motion: LabelConfig, trials: Trials, dt: float, grip_force_n: float) -> np.ndarray:
    """Steps (B,) from the start during which the object's weight is carried by a support.

    ``lift``: approach + close (the weight comes on when the lift starts, as from a table).
    ``touch``: approach + the time the pads need to travel from the opening to the contacts
    at the free closing speed (``grip_force_n / 2 / FINGER_DAMPING`` per finger) plus the
    jitter radius, so the weight acts from the moment both fingers touch and the grip builds
    under load; a trial without a known width keeps the support until the lift."""
    na, nc, _, _ = phase_steps(motion, dt)
    if motion.support == "lift":
        return np.full(len(trials), na + nc, np.int64)
    if motion.support != "touch":
        raise ValueError(f"label.support must be touch or lift, got {motion.support!r}")
    v = 0.5 * grip_force_n / franka.FINGER_DAMPING
    travel = 0.5 * np.maximum(trials.opening_m - trials.width_m, 0.0) + 0.003
    n = na + np.ceil(travel / v / dt)
    return np.where(np.isfinite(n), np.minimum(n, na + nc), na + nc).astype(np.int64)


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

    rec: :class:`datagen.catalog.ObjectRecord`; ``threads`` > 1 runs a rollout thread pool."""

    def __init__(self, rec, gripper: Gripper = Gripper(), grip_force_n: float = 70.0,
                 settings: LabelConfig = LabelConfig(), threads: int = 1, contact: ContactModel = ContactModel()):
        import mujoco


        self.rec, self.gripper, self.settings, self.threads = rec, gripper, settings, int(threads)
        self.grip_force_n = float(grip_force_n)
        self.contact = contact
        # simple="false": the object's COM moves per trial (body_ipos), which MuJoCo allows only
        # for a body not compiled as "simple" (inertial frame fixed at the body frame)
        obj = mjcf.object_body(rec, "obj", free=True).replace('<body name="obj"', '<body name="obj" simple="false"', 1)
        body = franka.hand_body(gripper) + obj
        assets = franka.hand_assets(gripper) + mjcf.object_assets(rec, "obj")
        xml = mjcf.world(body, assets, timestep=settings.timestep_s, options=solver_options(settings),
                         extra=franka.hand_extra(gripper, grip_force_n=grip_force_n))
        m = mujoco.MjModel.from_xml_string(xml)
        # One contact model for every geom (hand and object): the pair's friction is then the
        # trial's friction, and the solref is the same at every time step (see datagen.franka).
        m.geom_friction[:] = (franka.FINGER_FRICTION[0], contact.torsion_per_mu * franka.FINGER_FRICTION[0],
                              contact.rolling_m)
        m.geom_solref[:] = franka.CONTACT_SOLREF
        m.geom_solimp[:] = franka.CONTACT_SOLIMP
        m.geom_condim[:] = 6
        if contact.multiccd:
            m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
        else:
            m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
        self.model = m
        self.obj_body = m.body("obj").id
        self.obj_qpos = int(m.jnt_qposadr[m.joint("obj_joint").id])
        self.obj_dof = int(m.jnt_dofadr[m.joint("obj_joint").id])
        self.hand_qpos = int(m.jnt_qposadr[m.joint("hand_free").id])
        self.finger_qpos = np.array([m.jnt_qposadr[m.joint(f"hand_{s}_joint").id] for s in ("left", "right")])
        self.mass0 = float(m.body_mass[self.obj_body])
        self.inertia0 = m.body_inertia[self.obj_body].copy()
        self.ipos0 = m.body_ipos[self.obj_body].copy()
        # corners of the object's box (extents about the COM, object frame): slip is measured
        # on them, so an object turning in the hand counts as well as one sliding out
        half = 0.5 * np.asarray(rec.extents_m, dtype=np.float64)
        self.corners = half * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        self.spec_full = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
        parts = [("ctrl", mujoco.mjtState.mjSTATE_CTRL), ("xfrc", mujoco.mjtState.mjSTATE_XFRC_APPLIED),
                 ("mocap_pos", mujoco.mjtState.mjSTATE_MOCAP_POS), ("mocap_quat", mujoco.mjtState.mjSTATE_MOCAP_QUAT)]
        self.spec_ctrl = int(sum(int(b) for _, b in parts))
        # offsets of each component in the control vector (MuJoCo orders them by bit)
        self.ctrl_at, at = {}, 0
        for name, bit in sorted(parts, key=lambda x: int(x[1])):
            self.ctrl_at[name] = at
            at += mujoco.mj_stateSize(m, int(bit))
        self.nstate = mujoco.mj_stateSize(m, self.spec_full)
        self.ncontrol = mujoco.mj_stateSize(m, self.spec_ctrl)
        data = mujoco.MjData(m)
        self.state0 = np.empty(self.nstate)
        mujoco.mj_getState(m, data, self.state0, self.spec_full)
        self._datas = [mujoco.MjData(m) for _ in range(max(1, self.threads))]
        self._const_data = mujoco.MjData(m)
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

    def inputs(self, trials: Trials, motion: LabelConfig):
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
        u = np.zeros((B, S, self.ncontrol))
        c = self.ctrl_at
        u[:, :, c["ctrl"]] = np.where(prof["closing"][None, :], franka.CLOSE_CTRL_M, 0.5 * opening[:, None])
        # the support: an upward force equal to the weight at the COM (xfrc_applied acts there)
        weight = self.mass0 * trials.mass_scale * GRAVITY
        held = np.arange(S)[None, :] < support_steps(motion, trials, dt, self.grip_force_n)[:, None]
        u[:, :, c["xfrc"] + 6 * self.obj_body + 2] = weight[:, None] * held
        u[:, :, c["mocap_pos"]:c["mocap_pos"] + 3] = pos
        u[:, :, c["mocap_quat"]:c["mocap_quat"] + 4] = quat
        prof = dict(prof, support_steps=held.sum(axis=1), axis_obj=trials.T_obj_grasp[:, :3, 1].copy())
        return x0, u, prof

    # ---------------------------------------------------------------- running
    def run(self, trials: Trials, motion: LabelConfig = LabelConfig(), criterion: LabelConfig | None = None) -> Results:
        """Simulate every trial; batches bounded by :data:`MAX_BATCH_STEPS`. Success is judged by
        ``criterion``'s min_finger_gap_m, max_slip_m and max_turn_deg (default: ``motion``'s)."""
        criterion = motion if criterion is None else criterion
        S = trial_steps(motion, self.settings.timestep_s)
        batch = max(1, MAX_BATCH_STEPS // S)
        parts = [self._run_batch(trials.take(slice(i, i + batch)), motion, criterion)
                 for i in range(0, len(trials), batch)]
        if not parts:
            e = np.zeros(0)
            return Results(e.astype(bool), e.astype(bool), e, e, e)
        return Results.concat(parts)

    def _models_for(self, trials: Trials) -> list:
        """One model per trial with its friction, object mass and COM (copies reused across
        batches; a loop over the batch's models, not over steps)."""
        while len(self._models) < len(trials):
            self._models.append(copy.deepcopy(self.model))
        models = self._models[:len(trials)]
        import mujoco

        tors = self.contact.torsion_per_mu
        for mdl, mu, s, com in zip(models, trials.friction, trials.mass_scale, trials.com_offset):
            mdl.geom_friction[:, 0] = mu
            mdl.geom_friction[:, 1] = tors * mu
            if (mdl.body_mass[self.obj_body] != self.mass0 * s
                    or np.any(mdl.body_ipos[self.obj_body] != self.ipos0 + com)):
                mdl.body_mass[self.obj_body] = self.mass0 * s
                mdl.body_inertia[self.obj_body] = self.inertia0 * s
                mdl.body_ipos[self.obj_body] = self.ipos0 + com
                # the constraint regularisation uses the bodies' inverse weights, computed at
                # compile time: without this, a heavier object gets the light one's contact
                # softness and a held object can spin out of the fingers and blow up
                mujoco.mj_setConst(mdl, self._const_data)
        return models

    def _run_batch(self, trials: Trials, motion: LabelConfig, criterion: LabelConfig) -> Results:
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

    def evaluate(self, state: np.ndarray, prof: dict, criterion: LabelConfig) -> Results:
        """Success/validity from the rollout states (B,S,nstate) by the label section ``criterion``."""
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
        turn = np.zeros(len(state))
        if "axis_obj" in prof:
            def axis_in_hand(q):
                R_h = geo.quat_to_mat(_safe_quat(q[:, self.hand_qpos + 3:self.hand_qpos + 7]))
                R_o = geo.quat_to_mat(_safe_quat(q[:, self.obj_qpos + 3:self.obj_qpos + 7]))
                return np.einsum("bji,bjk,bk->bi", R_h, R_o, prof["axis_obj"])
            # before the fingers move (end of the approach) against the end of closing; the
            # axis has no sign (a half turn about z maps the hand onto itself)
            c = np.abs(np.sum(axis_in_hand(qpos[:, max(na - 1, 0)]) * axis_in_hand(close_end), -1))
            turn = np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))
        success = (valid & (gap > criterion.min_finger_gap_m) & (slip < criterion.max_slip_m)
                   & (turn < criterion.max_turn_deg))
        return Results(valid, success, np.where(valid, gap, np.nan), np.where(valid, slip, np.nan),
                       np.where(valid, turn, np.nan))

    # ---------------------------------------------------------------- measurement
    def rollout_limit(self, trials: Trials, motion: LabelConfig = LabelConfig(), repeats: int = 1) -> tuple[float, int]:
        """The physical limit: trials per CPU second of ``mujoco.rollout`` alone on this model
        with the same controls and per-trial models (inputs prepared beforehand, outside the
        timed region; only the C loop over trials and steps is timed; with ``threads`` > 1 the
        pool's threads are not counted). Returns (trials/s, trials)."""
        import time

        S = trial_steps(motion, self.settings.timestep_s)
        batch = max(1, MAX_BATCH_STEPS // S)
        spent, n = 0.0, 0
        for _ in range(repeats):
            for i in range(0, len(trials), batch):
                sub = trials.take(slice(i, i + batch))
                x0, u, _ = self.inputs(sub, motion)
                models = self._models_for(sub)
                t0 = time.process_time()          # CPU time: the rollout runs in this thread
                self.simulate(x0, u, models)
                spent += time.process_time() - t0
                n += len(sub)
        return n / spent, n
