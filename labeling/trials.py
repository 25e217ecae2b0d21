"""The label trials' common types and settings: the solver settings of the label model
(:func:`solver_options`, :func:`reference_settings`), the pads' contact model
(:class:`ContactModel`), the phases' step counts (:func:`phase_steps`), a batch of trials
(:class:`Trials`) and what the simulator found (:class:`Results`). Planning
(:mod:`labeling.planning`), motion (:mod:`labeling.motion`), the labels (:mod:`labeling.labels`)
and the simulator (:mod:`labeling.physics`) build on it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from labeling.config import LabelConfig

GRAVITY = 9.81
# Nominal world grasp frame: approach axis (z) pointing down, grasp axis along -y.
R_WORLD_GRASP = np.diag([1.0, -1.0, -1.0])
MAX_BATCH_STEPS = 48_000  # trials x steps per rollout call (memory of the state output)


# --------------------------------------------------------------------------- settings
# MuJoCo solver settings of the label model (timestep_s, solver, solver_iterations,
# ls_iterations, impratio) are read directly from the ``label`` config section: no copy here.
def reference_settings(label: LabelConfig, timestep_s: float = 0.001) -> LabelConfig:
    """The fine setting labels are validated against: small step, converged solver."""
    return replace(label, timestep_s=timestep_s, solver_iterations=100, ls_iterations=50)


def solver_options(label: LabelConfig) -> str:
    """The MJCF ``<option>`` attributes of the label section's solver settings."""
    return (
        f'solver="{label.solver}" iterations="{label.solver_iterations}" '
        f'ls_iterations="{label.ls_iterations}" impratio="{label.impratio:.9g}"'
    )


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
    torsion_patch_m: float = 0.00365  # 3 pi/16 a, a = 6.2 mm (Hertz: 35 N, R 3 cm, E 2.5 MPa rubber)
    torsion_pad_m: float = 0.00713  # 2/3 a, a = 10.7 mm: a 2 x 1.8 cm pad as a disc
    rolling_m: float = 0.0001  # rolling resistance length of rubber (c_rr 0.01 x a)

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

    def take(self, idx) -> Trials:
        return Trials(
            self.T_obj_grasp[idx],
            self.opening_m[idx],
            self.T_jitter[idx],
            self.friction[idx],
            self.mass_scale[idx],
            self.com_offset[idx],
            self.width_m[idx],
        )

    @classmethod
    def nominal(cls, T_obj_grasp, opening_m, friction: float = 0.8, width_m=None) -> Trials:
        T = np.asarray(T_obj_grasp, dtype=np.float64).reshape(-1, 4, 4)
        b = len(T)
        w = None if width_m is None else np.broadcast_to(np.asarray(width_m, float), (b,)).copy()
        return cls(
            T,
            np.broadcast_to(np.asarray(opening_m, float), (b,)).copy(),
            np.broadcast_to(np.eye(4), (b, 4, 4)).copy(),
            np.full(b, float(friction)),
            np.ones(b),
            None,
            w,
        )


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
    # (B,) int64 time steps simulated (fewer where stopped early); (B,) bool the trial was run
    # (False: skipped by the sequential rule). None at construction: filled in (no steps, all run)
    steps: np.ndarray = None  # type: ignore[assignment]
    ran: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self):
        if self.turn_deg is None:
            self.turn_deg = np.zeros(len(self.valid))
        if self.steps is None:
            self.steps = np.zeros(len(self.valid), np.int64)
        if self.ran is None:
            self.ran = np.ones(len(self.valid), bool)

    FIELDS = ("valid", "success", "gap_m", "slip_m", "turn_deg", "steps", "ran")

    @classmethod
    def concat(cls, parts: list[Results]) -> Results:
        return cls(*(np.concatenate([getattr(p, k) for p in parts]) for k in cls.FIELDS))

    @classmethod
    def skipped(cls, n: int) -> Results:
        """``n`` trials not run: neither valid nor a success, no steps."""
        e = np.full(n, np.nan)
        return cls(np.zeros(n, bool), np.zeros(n, bool), e, e.copy(), e.copy(), np.zeros(n, np.int64), np.zeros(n, bool))

    def scatter(self, n: int, rows: np.ndarray, into: Results | None = None) -> Results:
        """These results placed at ``rows`` of ``n`` trials (the others from ``into``, or skipped)."""
        out = Results.skipped(n) if into is None else Results(*(getattr(into, k).copy() for k in Results.FIELDS))
        for k in Results.FIELDS:
            getattr(out, k)[rows] = getattr(self, k)
        return out
