"""How an object's planned trials are run, at the least cost that gives the same labels: the
sequential rule over a pair's trials (:func:`settled`, :func:`run_plan`), each trial stopped once
its outcome is decided (:meth:`labeling.physics.GraspSim.run_early`), and the comparison contact
model run on an audit sample of pairs only (:func:`audit_size`, :func:`audit_pairs`).

**Sequential rule** (``label.sequential=curtail``). The trials of a plan run in K rounds: round r
runs trial r of every candidate (pair, angle) of every pair not yet settled, so a pair's angles
keep equal trial counts. A pair is settled when no outcome of its remaining trials can change
its label (``quality = successes / valid trials >= label.quality_threshold``, pooled over its
angles): with s successes among v valid trials and m trials left, positive whatever happens
when s / (v + m) passes (every remaining trial a valid failure; and s / v passes too), negative
whatever happens when neither (s + m) / (v + m) (every remaining trial a success) nor s / v
does (the fraction is monotone in the number of remaining valid trials). The rule is
curtailment of the fixed budget: on the same world draws the pair's label is exactly the
label the full K trials give (error rate 0 against the full budget by construction; measured
by ``benchmarks/label.py``, where the only differences come from the chunked rollout's
numerical noise). What changes are the counts: a settled pair keeps the trials it ran, so
``quality`` and the per-angle fractions are estimated from fewer trials (a settled positive
from at least ``ceil(threshold x full budget)`` successes).

**Audit** (``label.compare_sample=audit``). The comparison contact model re-runs the pairs of
a random sample, sized so that the set's flip rate is measured to +- ``label.audit_margin``
at ``label.audit_confidence`` (normal approximation, the flip rate assumed
``label.audit_flip_rate``, 0.5 the worst case, with the finite-population correction over the
set's pairs), spread evenly over the objects.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

from labeling.config import LabelConfig
from labeling.labels import label_of
from labeling.planning import Plan
from labeling.trials import Results


def audit_size(population: int, margin: float, confidence: float, flip_rate: float = 0.5) -> int:
    """Pairs to sample out of ``population`` so that a rate near ``flip_rate`` is measured to
    +- ``margin`` at ``confidence``: n0 = z^2 p (1 - p) / margin^2 (z the two-sided normal
    quantile), n = n0 / (1 + (n0 - 1) / population), rounded up, at most the population."""
    if population <= 0:
        return 0
    if not (0 < margin <= 0.5 and 0 < confidence < 1 and 0 < flip_rate <= 0.5):
        raise ValueError(
            f"audit size needs margin in (0, 0.5], confidence in (0, 1), flip rate in (0, 0.5]; got {margin}, {confidence}, {flip_rate}"
        )
    z = NormalDist().inv_cdf(0.5 + 0.5 * confidence)
    n0 = z * z * flip_rate * (1.0 - flip_rate) / (margin * margin)
    n = n0 / (1.0 + (n0 - 1.0) / population)
    return int(min(population, math.ceil(n - 1e-9)))


def audit_pairs(label: LabelConfig, objects: int) -> int:
    """Pairs per object the comparison model runs on (:func:`audit_size` over a set of
    ``objects`` objects x ``label.pairs_per_object`` pairs, spread evenly; every pair when
    ``label.compare_sample`` is ``all``)."""
    if label.compare_sample == "all":
        return int(label.pairs_per_object)
    n = audit_size(
        max(int(objects), 1) * int(label.pairs_per_object), label.audit_margin, label.audit_confidence, label.audit_flip_rate
    )
    return int(math.ceil(n / max(int(objects), 1)))


def audit_candidates(plan: Plan, count: int, rng: np.random.Generator) -> np.ndarray:
    """Candidates (C,) bool of ``count`` pairs of the plan drawn at random (all when fewer)."""
    pairs = np.unique(plan.pair)
    if count >= len(pairs):
        return np.ones(len(plan.pair), bool)
    chosen = rng.choice(pairs, size=int(count), replace=False)
    return np.isin(plan.pair, chosen)


def settled(success: np.ndarray, valid: np.ndarray, remaining: np.ndarray, threshold: float) -> np.ndarray:
    """Pairs (P,) whose label no outcome of their ``remaining`` trials can change, from their
    ``success`` and ``valid`` counts so far (the label rule :func:`labeling.labels.label_of`):
    positive for sure when it passes at s / v and at s / (v + m); negative for sure when it
    fails at s / v and at (s + m) / (v + m); and every pair with nothing left."""
    s, v, m = (np.asarray(x, np.int64) for x in (success, valid, remaining))
    pos = label_of(s, v, threshold) & label_of(s, v + m, threshold)
    neg = ~label_of(s, v, threshold) & ~label_of(s + m, v + m, threshold)
    return (m <= 0) | pos | neg


def run_plan(
    sim, plan: Plan, label: LabelConfig, motion: LabelConfig | None = None, criterion: LabelConfig | None = None, candidates=None
) -> Results:
    """Run the plan's trials (of the ``candidates`` (C,) bool, default all) on ``sim`` (a
    :class:`labeling.physics.GraspSim`) under ``label.sequential`` and ``label.early_stop``.
    Returns one row per planned trial (C*K, candidate-major); trials not run have
    ``ran`` False (neither valid nor a success)."""
    motion = label if motion is None else motion
    criterion = motion if criterion is None else criterion
    K, C = int(plan.per_candidate), len(plan.pair)
    n = C * K
    cand = np.ones(C, bool) if candidates is None else np.asarray(candidates, bool)
    if label.sequential == "off":
        rows = (np.flatnonzero(cand)[:, None] * K + np.arange(K)[None, :]).ravel()
        return sim.run(plan.trials.take(rows), motion, criterion, early_stop=label.early_stop).scatter(n, rows)
    if label.sequential != "curtail":
        raise ValueError(f"label.sequential must be curtail or off, got {label.sequential!r}")
    _, pair_of = np.unique(plan.pair, return_inverse=True)  # compact pair index per candidate
    P = int(pair_of.max()) + 1 if C else 0
    per_pair = np.bincount(pair_of[cand], minlength=P)
    s = np.zeros(P, np.int64)
    v = np.zeros(P, np.int64)
    out = Results.skipped(n)
    active = np.zeros(P, bool)
    active[np.unique(pair_of[cand])] = True
    for r in range(K):
        run = np.flatnonzero(cand & active[pair_of])
        if not len(run):
            break
        rows = run * K + r
        res = sim.run(plan.trials.take(rows), motion, criterion, early_stop=label.early_stop)
        out = res.scatter(n, rows, into=out)
        s += np.bincount(pair_of[run], weights=res.success, minlength=P).astype(np.int64)
        v += np.bincount(pair_of[run], weights=res.valid, minlength=P).astype(np.int64)
        active &= ~settled(s, v, per_pair * (K - r - 1), label.quality_threshold)
    return out
