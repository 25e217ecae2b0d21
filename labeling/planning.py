"""Which trials to run: the world's variation per trial (:func:`sample_variation`), the budget
drawn in strata that span the verdicts (:func:`strata`, :func:`allocate`) and the trial plan of an
object's analysis (:func:`plan_trials` -> :class:`Plan`). See :mod:`labeling.physics` for the
trial itself.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from datagen import geometry as geo
from datagen.gripper import Gripper
from labeling.config import LabelConfig
from labeling.trials import Trials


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


def sample_variation(label: LabelConfig, rng: np.random.Generator, count: int, trials: int, density0: float, extents_m) -> dict:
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


def variation_trials(label: LabelConfig, rng, T_obj_grasp, opening_m, width_m, K: int, density0: float, extents_m) -> Trials:
    """K perturbed trials (candidate-major, :func:`sample_variation`) of each candidate (C,4,4),
    (C,), (C,)."""
    v = sample_variation(label, rng, len(T_obj_grasp), K, density0, extents_m)
    return Trials(
        np.repeat(T_obj_grasp, K, axis=0),
        np.repeat(opening_m, K),
        v["T_jitter"],
        v["friction"],
        v["mass_scale"],
        v["com_offset"],
        np.repeat(width_m, K),
    )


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
    order = np.argsort(~free, axis=1, kind="stable")  # free indices first, ascending
    c = free.sum(axis=1)
    j = np.arange(count)
    pos = np.floor((j[None, :] + rng.random(P)[:, None]) * c[:, None] / count).astype(np.int64)
    pos = np.where(c[:, None] >= count, pos, j[None, :])
    mask = j[None, :] < np.minimum(c, count)[:, None]
    pos = np.clip(pos, 0, np.maximum(c - 1, 0)[:, None])
    return np.take_along_axis(order, pos, axis=1), mask


STRATA = ("analytic", "near_miss", "below", "cone")
STRATUM_NONE = 255  # a pair the budget did not draw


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
    want[np.argmax(f)] += total - want.sum()  # rounding: the sum is the total
    n = np.minimum(np.maximum(want, 0), avail)
    for _ in range(len(f) + 1):  # at most one round per stratum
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


def plan_trials(analysis: dict, label, gripper: Gripper, clearance_m: float, rng: np.random.Generator, rec=None) -> Plan:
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
    drawn = [pool[farthest_points(mid[pool], c, rng)] for pool, c in zip(pools, counts, strict=False)]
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
    return Plan(
        pair.astype(np.int64),
        angle.astype(np.int64),
        trials,
        K,
        int(len(eligible)),
        int(free[eligible].sum()),
        stratum,
        np.array([len(p) for p in pools], np.int64),
    )


def redraw_world(plan: Plan, label: LabelConfig, rng: np.random.Generator, rec=None) -> Plan:
    """The same candidates (pairs, angles, grasp frames, openings) with the world drawn afresh
    from ``rng`` (:func:`variation_trials`): the label's reproducibility under independent world
    draws. ``rec`` as in :func:`plan_trials` (without it: the nominal density, extents from the
    grasp centres)."""
    K = int(plan.per_candidate)
    tr = plan.trials
    T, opening, width = tr.T_obj_grasp[::K], tr.opening_m[::K], np.asarray(tr.width_m)[::K]
    if rec is not None:
        density0, extents = float(rec.density_kg_m3), rec.extents_m
    else:
        density0 = nominal_density(label)
        c = T[:, :3, 3] if len(T) else np.zeros((1, 3))
        extents = c.max(0) - c.min(0)
    return replace(plan, trials=variation_trials(label, rng, T, opening, width, K, density0, extents))
