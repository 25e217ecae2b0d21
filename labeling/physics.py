"""Physical grasp trials in MuJoCo, the simulator: the free-floating Franka hand grasps, lifts and
shakes an object. The trial's types and settings are :mod:`labeling.trials`, which trials to run
:mod:`labeling.planning`, the motion :mod:`labeling.motion`, what the trials decide
:mod:`labeling.labels`.

One :class:`GraspSim` per object: one compiled model (hand from :mod:`datagen.franka`, the
object's convex hulls and mass from ``stage=meshes``), many trials run at once through
``mujoco.rollout`` (a C loop over trials and steps, GIL released, optional thread pool). The
controls of every trial (finger command, object weight support, mocap pose) are precomputed as
arrays (:mod:`labeling.motion`); Python does no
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
(``support="touch"``, :func:`labeling.motion.support_steps`; ``"lift"``: until the lift starts). The world
varies per trial (:func:`labeling.planning.sample_variation`: pose jitter of the hand relative to the object, friction,
density, COM offset); friction, mass, inertia and COM are per-trial model parameters (one
model copy per trial in a batch, reused across batches, MuJoCo's mass-derived constants
recomputed). The pads touch as patches or as points (:class:`labeling.trials.ContactModel`).

Budget (:func:`labeling.planning.plan_trials`): pairs drawn in strata (analytic passes, near
misses, pairs far below the threshold, friction-cone sampler pairs) by shares, angles spread over
each pair's collision-free ones; per-angle counts and the pair-level rule in
:func:`labeling.labels.aggregate` / :func:`labeling.labels.pair_labels`.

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
and launches the object, silently). :func:`labeling.trials.reference_settings` is the fine setting (1 ms,
100/50 iterations) the labels are checked against (tests, ``benchmarks/label.py``).
"""

from __future__ import annotations

import copy

import numpy as np

from datagen import franka, mjcf
from datagen import geometry as geo
from datagen.gripper import Gripper
from labeling.config import LabelConfig
from labeling.motion import grasp_trajectory, motion_profile, support_steps, weld_targets
from labeling.trials import GRAVITY, MAX_BATCH_STEPS, R_WORLD_GRASP, ContactModel, Results, Trials, solver_options, trial_steps


# --------------------------------------------------------------------------- the simulator
class GraspSim:
    """The label model of one object and a rollout engine for batches of trials.

    rec: :class:`datagen.catalog.ObjectRecord`; ``threads`` > 1 runs a rollout thread pool."""

    def __init__(
        self,
        rec,
        gripper: Gripper = Gripper(),
        grip_force_n: float = 70.0,
        settings: LabelConfig | None = None,
        threads: int = 1,
        contact: ContactModel = ContactModel(),
    ):
        import mujoco

        settings = LabelConfig() if settings is None else settings
        self.rec, self.gripper, self.settings, self.threads = rec, gripper, settings, int(threads)
        self.grip_force_n = float(grip_force_n)
        self.contact = contact
        # simple="false": the object's COM moves per trial (body_ipos), which MuJoCo allows only
        # for a body not compiled as "simple" (inertial frame fixed at the body frame)
        obj = mjcf.object_body(rec, "obj", free=True).replace('<body name="obj"', '<body name="obj" simple="false"', 1)
        body = franka.hand_body(gripper) + obj
        assets = franka.hand_assets(gripper) + mjcf.object_assets(rec, "obj")
        xml = mjcf.world(
            body,
            assets,
            timestep=settings.timestep_s,
            options=solver_options(settings),
            extra=franka.hand_extra(gripper, grip_force_n=grip_force_n),
        )
        m = mujoco.MjModel.from_xml_string(xml)
        # One contact model for every geom (hand and object): the pair's friction is then the
        # trial's friction, and the solref is the same at every time step (see datagen.franka).
        m.geom_friction[:] = (franka.FINGER_FRICTION[0], contact.torsion_per_mu * franka.FINGER_FRICTION[0], contact.rolling_m)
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
        parts = [
            ("ctrl", mujoco.mjtState.mjSTATE_CTRL),
            ("xfrc", mujoco.mjtState.mjSTATE_XFRC_APPLIED),
            ("mocap_pos", mujoco.mjtState.mjSTATE_MOCAP_POS),
            ("mocap_quat", mujoco.mjtState.mjSTATE_MOCAP_QUAT),
        ]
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
        qpos = x0[:, 1 : 1 + self.model.nq]  # view: state = [time, qpos, qvel, ...]
        qpos[:, self.hand_qpos : self.hand_qpos + 3] = pos_d[:, 0]
        qpos[:, self.hand_qpos + 3 : self.hand_qpos + 7] = quat_d[:, 0]
        qpos[:, self.finger_qpos] = franka.hand_qpos(opening)
        qpos[:, self.obj_qpos : self.obj_qpos + 3] = T_world_obj[:, :3, 3]
        qpos[:, self.obj_qpos + 3 : self.obj_qpos + 7] = geo.mat_to_quat(T_world_obj[:, :3, :3])
        u = np.zeros((B, S, self.ncontrol))
        c = self.ctrl_at
        u[:, :, c["ctrl"]] = np.where(prof["closing"][None, :], franka.CLOSE_CTRL_M, 0.5 * opening[:, None])
        # the support: an upward force equal to the weight at the COM (xfrc_applied acts there)
        weight = self.mass0 * trials.mass_scale * GRAVITY
        held = np.arange(S)[None, :] < support_steps(motion, trials, dt, self.grip_force_n)[:, None]
        u[:, :, c["xfrc"] + 6 * self.obj_body + 2] = weight[:, None] * held
        u[:, :, c["mocap_pos"] : c["mocap_pos"] + 3] = pos
        u[:, :, c["mocap_quat"] : c["mocap_quat"] + 4] = quat
        prof = dict(prof, support_steps=held.sum(axis=1), axis_obj=trials.T_obj_grasp[:, :3, 1].copy())
        return x0, u, prof

    # ---------------------------------------------------------------- running
    def run(self, trials: Trials, motion: LabelConfig | None = None, criterion: LabelConfig | None = None) -> Results:
        """Simulate every trial; batches bounded by :data:`MAX_BATCH_STEPS`. Success is judged by
        ``criterion``'s min_finger_gap_m, max_slip_m and max_turn_deg (default: ``motion``'s)."""
        motion = LabelConfig() if motion is None else motion
        criterion = motion if criterion is None else criterion
        S = trial_steps(motion, self.settings.timestep_s)
        batch = max(1, MAX_BATCH_STEPS // S)
        parts = [self._run_batch(trials.take(slice(i, i + batch)), motion, criterion) for i in range(0, len(trials), batch)]
        if not parts:
            e = np.zeros(0)
            return Results(e.astype(bool), e.astype(bool), e, e, e)
        return Results.concat(parts)

    def _models_for(self, trials: Trials) -> list:
        """One model per trial with its friction, object mass and COM (copies reused across
        batches; a loop over the batch's models, not over steps)."""
        while len(self._models) < len(trials):
            self._models.append(copy.deepcopy(self.model))
        models = self._models[: len(trials)]
        import mujoco

        tors = self.contact.torsion_per_mu
        for mdl, mu, s, com in zip(models, trials.friction, trials.mass_scale, trials.com_offset, strict=False):
            mdl.geom_friction[:, 0] = mu
            mdl.geom_friction[:, 1] = tors * mu
            if mdl.body_mass[self.obj_body] != self.mass0 * s or np.any(mdl.body_ipos[self.obj_body] != self.ipos0 + com):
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
        qpos = np.nan_to_num(state[:, :, 1 : 1 + self.model.nq])
        close_end, end = qpos[:, na + nc - 1], qpos[:, -1]

        def corners_in_hand(q):
            p_h, q_h = q[:, self.hand_qpos : self.hand_qpos + 3], q[:, self.hand_qpos + 3 : self.hand_qpos + 7]
            p_o, q_o = q[:, self.obj_qpos : self.obj_qpos + 3], q[:, self.obj_qpos + 3 : self.obj_qpos + 7]
            R_h, R_o = geo.quat_to_mat(geo.quat_or_identity(q_h)), geo.quat_to_mat(geo.quat_or_identity(q_o))
            world = p_o[:, None, :] + np.einsum("bij,kj->bki", R_o, self.corners)
            return np.einsum("bji,bkj->bki", R_h, world - p_h[:, None, :])

        slip = np.linalg.norm(corners_in_hand(end) - corners_in_hand(close_end), axis=-1).max(-1)
        gap = end[:, self.finger_qpos].sum(-1)
        turn = np.zeros(len(state))
        if "axis_obj" in prof:

            def axis_in_hand(q):
                R_h = geo.quat_to_mat(geo.quat_or_identity(q[:, self.hand_qpos + 3 : self.hand_qpos + 7]))
                R_o = geo.quat_to_mat(geo.quat_or_identity(q[:, self.obj_qpos + 3 : self.obj_qpos + 7]))
                return np.einsum("bji,bjk,bk->bi", R_h, R_o, prof["axis_obj"])

            # before the fingers move (end of the approach) against the end of closing; the
            # axis has no sign (a half turn about z maps the hand onto itself)
            c = np.abs(np.sum(axis_in_hand(qpos[:, max(na - 1, 0)]) * axis_in_hand(close_end), -1))
            turn = np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))
        success = valid & (gap > criterion.min_finger_gap_m) & (slip < criterion.max_slip_m) & (turn < criterion.max_turn_deg)
        return Results(valid, success, np.where(valid, gap, np.nan), np.where(valid, slip, np.nan), np.where(valid, turn, np.nan))

    # ---------------------------------------------------------------- measurement
    def rollout_limit(self, trials: Trials, motion: LabelConfig | None = None, repeats: int = 1) -> tuple[float, int]:
        """The physical limit: trials per CPU second of ``mujoco.rollout`` alone on this model
        with the same controls and per-trial models (inputs prepared beforehand, outside the
        timed region; only the C loop over trials and steps is timed; with ``threads`` > 1 the
        pool's threads are not counted). Returns (trials/s, trials)."""
        import time

        motion = LabelConfig() if motion is None else motion
        S = trial_steps(motion, self.settings.timestep_s)
        batch = max(1, MAX_BATCH_STEPS // S)
        spent, n = 0.0, 0
        for _ in range(repeats):
            for i in range(0, len(trials), batch):
                sub = trials.take(slice(i, i + batch))
                x0, u, _ = self.inputs(sub, motion)
                models = self._models_for(sub)
                t0 = time.process_time()  # CPU time: the rollout runs in this thread
                self.simulate(x0, u, models)
                spent += time.process_time() - t0
                n += len(sub)
        return n / spent, n
