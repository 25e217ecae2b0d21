"""The ``analyze`` and ``label`` config sections: the per-mesh antipodal analysis
(``labeling.antipodal``) and the physical trials (``labeling.physics``, which reads the label
section directly: solver, motion, world variation, success criterion). Nested in the root schema
(:class:`datagen.config.Config`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

from datagen.configbase import bounded, check_range


@dataclass
class AnalyzeConfig:
    contacts: int = bounded(2000, ge=1)  # surface contacts sampled per object
    sampling: str = "area"  # area | vertices
    min_width_m: float = bounded(0.002, ge=0)
    antipodal_threshold: float = 0.93  # s >= threshold passes analytically
    approach_angles: int = bounded(64, ge=1)  # over 2 pi about the grasp axis
    batch_poses: int = bounded(4096, ge=1)  # poses per FCL query round
    collision_geometry: str = "mesh"  # mesh (visual mesh, FCL triangle soup) | hulls (convex hulls, solids)
    cover_spacing_m: float = bounded(0.004, gt=0)  # collision pre-filter point spacing: speed only, never the result
    # friction-cone sampler: contacts matched along a direction inside a cone around -n
    # (half-angle 45 deg: the friction cone of mu = 1, the top of label.friction_range, so the
    # pairs span held and slipping grasps at every friction the trials draw)
    cone_contacts: int = 1000
    cone_half_angle_deg: float = 45.0

    def check(self):
        out = []
        if self.cone_contacts < 0:
            out.append(("analyze.cone_contacts", f"must be >= 0, got {self.cone_contacts}"))
        if not (0 <= self.cone_half_angle_deg < 90):
            out.append(("analyze.cone_half_angle_deg", f"must be in [0, 90), got {self.cone_half_angle_deg}"))
        if self.collision_geometry not in ("mesh", "hulls"):
            out.append(("analyze.collision_geometry", f"must be mesh or hulls, got {self.collision_geometry!r}"))
        if self.sampling not in ("area", "vertices"):
            out.append(("analyze.sampling", f"must be area or vertices, got {self.sampling!r}"))
        if not (0 < self.antipodal_threshold <= 1):
            out.append(("analyze.antipodal_threshold", f"must be in (0, 1], got {self.antipodal_threshold}"))
        return out


@dataclass
class LabelConfig:
    # Trial budget (the embedded demo, 6 objects, labels in well under a minute on 2 cores;
    # a full set is a cluster job: the stage prints the trials and core-hours it implies).
    pairs_per_object: int = bounded(48, ge=1)  # pairs drawn per object (farthest-point spread in each stratum)
    angles_per_pair: int = bounded(4, ge=1)  # collision-free approach angles tried per pair
    # budget shares of the strata: analytic passes, near misses, pairs well below the threshold,
    # friction-cone sampler pairs (labeling.planning.strata); unused shares go to the others
    stratum_fractions: List[float] = field(default_factory=lambda: [0.25, 0.25, 0.2, 0.3])
    near_miss_min_antipodal: float = bounded(0.6, ge=0, le=1)  # lowest antipodal score of a near miss
    trials: int = bounded(4, ge=1)  # K trials per (pair, angle): 1 nominal + K-1 perturbed
    quality_threshold: float = bounded(0.5, ge=0, le=1)  # label = success fraction >= threshold
    # Simulator (labeling/physics.py; checked against a 1 ms reference by tests and benchmark)
    timestep_s: float = bounded(0.002, gt=0)
    solver: str = "Newton"  # Newton | CG | PGS
    solver_iterations: int = bounded(20, ge=1)  # cap; Newton converges in ~1.5 iterations here
    ls_iterations: int = bounded(50, ge=1)  # line-search cap; fewer lets the solve diverge at contact
    impratio: float = bounded(10.0, gt=0)  # friction-to-normal impedance ratio (elliptic cones)
    # Motion of one trial (VGN's approach/close/lift plus a shake)
    approach_m: float = bounded(0.05, ge=0)
    approach_s: float = bounded(0.25, gt=0)
    close_s: float = bounded(0.5, gt=0)
    lift_m: float = bounded(0.10, ge=0)
    lift_s: float = bounded(0.4, gt=0)
    shake_s: float = bounded(0.5, ge=0)
    shake_amplitude_m: float = bounded(0.03, ge=0)  # circle radius in the vertical plane: peak 3 g at 5 Hz
    shake_amplitude_deg: float = bounded(10.0, ge=0)  # wobble about the hand's x and y axes
    shake_hz: float = bounded(5.0, ge=0)
    support: str = "touch"  # the object's weight acts from: touch (fingers reach it) | lift
    # Contact model of the pads (patch: several points over the pad, point: one per pad) and
    # the model every candidate is also run under, to flag model-sensitive labels (none: skip)
    contact_model: str = "patch"
    compare_contact_model: str = "point"
    # which pairs the comparison model runs on: audit (a random sample sized to measure the flip
    # rate of the set to +- audit_margin at audit_confidence, :func:`labeling.schedule.audit_size`)
    # | all (every pair, the rule before)
    compare_sample: str = "audit"
    audit_margin: float = bounded(0.02, gt=0, le=0.5)  # half-width of the flip rate's interval
    audit_confidence: float = bounded(0.95, gt=0, le=0.999)
    audit_flip_rate: float = bounded(0.5, gt=0, le=0.5)  # flip rate assumed when sizing (0.5: the worst case)
    # Cost (labeling/schedule.py): stop a trial once its outcome is decided (the object fell out
    # of the hand's reach, or the grasp axis turned at closing), checked every early_stop_check_s
    # after the fingers closed; sequential: curtail (a pair's remaining trials are skipped once no
    # outcome of them can change its label) | off (every trial runs)
    early_stop: bool = True
    early_stop_check_s: float = bounded(0.05, gt=0)
    sequential: str = "curtail"
    # The world varies between trials 1..K-1 (trial 0 is nominal); ranges and their sources
    # in docs/dataset-format.md (labels)
    jitter_m: float = bounded(0.003, ge=0)  # translation, uniform in a ball of this radius
    jitter_deg: float = bounded(3.0, ge=0)  # rotation about a uniform axis, angle uniform in [0, this]
    friction_range: List[float] = field(default_factory=lambda: [0.2, 1.0])  # sliding friction, uniform
    density_range: List[float] = field(default_factory=lambda: [150.0, 1100.0])  # kg/m^3, log-uniform
    com_offset_fraction: float = bounded(0.2, ge=0, le=1)  # COM offset per axis, uniform in +- this x half extent
    # Success criterion at the end of the shake
    min_finger_gap_m: float = bounded(0.002, ge=0)  # fingers closed further than this: object lost
    max_slip_m: float = bounded(0.02, ge=0)  # object box corners moved less than this in the hand frame
    max_turn_deg: float = bounded(15.0, ge=0)  # the grasp axis turned less than this in the hand while closing
    threads: int = bounded(1, ge=1)  # rollout threads per unit (units already run one per core)

    def check(self):
        out = []  # bounds of single values: bounded() fields
        if self.trials > 255:
            out.append(("label.trials", f"must be <= 255 (stored as uint8 counts), got {self.trials}"))
        if self.solver not in ("Newton", "CG", "PGS"):
            out.append(("label.solver", f"must be Newton, CG or PGS, got {self.solver!r}"))
        fr = list(self.stratum_fractions)
        if len(fr) != 4 or any(not (0 <= x <= 1) for x in fr) or sum(fr) <= 0:
            out.append(
                (
                    "label.stratum_fractions",
                    f"must be 4 shares in [0, 1] (analytic, near_miss, below, cone) with a positive sum, got {fr}",
                )
            )
        if self.support not in ("touch", "lift"):
            out.append(("label.support", f"must be touch or lift, got {self.support!r}"))
        if self.contact_model not in ("patch", "point"):
            out.append(("label.contact_model", f"must be patch or point, got {self.contact_model!r}"))
        if self.compare_sample not in ("audit", "all"):
            out.append(("label.compare_sample", f"must be audit or all, got {self.compare_sample!r}"))
        if self.sequential not in ("curtail", "off"):
            out.append(("label.sequential", f"must be curtail or off, got {self.sequential!r}"))
        if self.compare_contact_model not in ("patch", "point", "none"):
            out.append(("label.compare_contact_model", f"must be patch, point or none, got {self.compare_contact_model!r}"))
        if self.timestep_s > 0.005:
            out.append(
                (
                    "label.timestep_s",
                    f"must be <= 0.005 (the contact and weld time constants, 0.01 s, need 2 steps), got {self.timestep_s}",
                )
            )
        check_range(self.friction_range, "label.friction_range", out, lo=0.0)
        check_range(self.density_range, "label.density_range", out, lo=1.0)
        return out
