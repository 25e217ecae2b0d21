"""The eval's MuJoCo world (:class:`ClutterWorld`): the tray scene of :mod:`datagen.scene` with the
free-floating hand of the configured gripper (:mod:`datagen.hand`) and its eye-in-hand depth camera
(:mod:`datagen.render`): reset to the settled scene, park removed objects, move the hand, render
depth, check a grasp pose against the true scene (:class:`datagen.collision.HandCollisionChecker`
for the walls and objects, :func:`datagen.pairs.below_floor` for the floor) and execute a grasp
(approach, close, lift, hold). The experiment on it, its protocols and metrics, is
:mod:`training.evaluate`.

mujoco and trimesh are imported inside the functions.
"""

from __future__ import annotations

import numpy as np

from datagen import geometry as geo
from datagen import hand, mjcf
from datagen.collision import HandCollisionChecker
from datagen.hand import weld_lead
from datagen.mjcf import tray_walls
from datagen.pairs import below_floor
from datagen.render import DepthCamera, add_depth_noise
from datagen.scene import scene_xml

HAND = "hand"
WALL_HEIGHT_M = 0.06  # datagen.mjcf.tray's default wall height
PARK_XY_M = 5.0  # removed objects wait at (5 + k/2, 5, 0.5) m, far outside every view
HAND_GEOM_GROUP = 4  # hand collision geoms: not drawn by the depth camera or the strip


# The hand's speeds and times are the ``eval`` config section itself (``cfg.eval``: approach_m,
# lift_m, move_speed_m_s, turn_speed_rad_s, approach_speed_m_s, lift_speed_m_s, close_s, hold_s,
# timestep_s, min_finger_gap_m), read directly: no copy of it here.
SETTLE_S = 0.2  # the hand rests this long after each move before it looks again


# --------------------------------------------------------------------------- the world
class ClutterWorld:
    """Tray, objects ``obj0..`` at their settled poses, the free-floating hand, the depth camera.

    records: (K,) object records; T_world_object (K,4,4) settled poses; kept (K,) bool (objects
    that stayed in the tray). ``reset()`` restores that state. ``walls=False``: the floor
    without the tray's walls (VGN's table); the workspace is still the tray's footprint."""

    def __init__(self, records, T_world_object, kept, cfg, strip_size=(320, 240), walls=True):
        import mujoco

        self.cfg = cfg
        self.records = list(records)
        self.gripper = cfg.gripper.model()
        self.motion = cfg.eval  # speeds and times of the hand (the eval section)
        cam = cfg.camera
        size = (max(cam.width, strip_size[0]), max(cam.height, strip_size[1]))
        # The scene stage's tray world with the hand added. Newton with a full line search:
        # capping it (20 steps) lets rare first contacts diverge without a MuJoCo warning
        # (measured for the label model, docs/dataset-format.md).
        xml = scene_xml(
            self.records,
            T_world_object,
            cfg.scenes.tray_size_m,
            cam.fov_y_deg,
            size,
            self.motion.timestep_s,
            assets_xml=hand.hand_assets(self.gripper, HAND, visual=True),
            body_xml=hand.hand_body(self.gripper, HAND, pos=(0.0, 0.0, 1.0), visual=True),
            options='solver="Newton" iterations="50" ls_iterations="50" impratio="10"',
            extra=hand.hand_extra(self.gripper, HAND, cfg.gripper.grip_force_n),
            walls=walls,
        )
        # the tray's walls, or none: the table of VGN's pile and packed scenes (datagen.sceneprotocols)
        self.wall_height_m = WALL_HEIGHT_M if walls else 0.0
        self.model = m = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(m)
        self.mj = mujoco
        named = mjcf.Named(m)
        self.hand_body = named.id("body", HAND)
        self.mocap = int(m.body_mocapid[named.id("body", f"{HAND}_target")])
        self.hand_qadr = named.qpos(f"{HAND}_free")
        self.hand_vadr = named.dof(f"{HAND}_free")
        self.finger_qadr = [named.qpos(j) for j in hand.finger_joints(self.gripper, HAND)]
        self.grip = named.id("actuator", f"{HAND}_grip")
        # The simulated body's frame is the grasp (TCP) frame; the hand (flange) frame sits
        # behind it (datagen.hand: T_body_hand = Gripper.T_grasp_hand).
        self.T_body_hand = self.gripper.T_grasp_hand
        self.T_hand_body = geo.invert(self.T_body_hand)
        self.obj_body = np.array([named.id("body", f"obj{k}") for k in range(len(self.records))])
        self.obj_qadr = np.array([named.qpos(f"obj{k}_joint") for k in range(len(self.records))])
        self.obj_vadr = np.array([named.dof(f"obj{k}_joint") for k in range(len(self.records))])
        hand_bodies = set(np.flatnonzero(m.body_rootid == self.hand_body).tolist())  # the hand, its fingers and links
        for g in range(m.ngeom):
            # The eye-in-hand camera does not see its own hand (a real system masks those pixels).
            if int(m.geom_bodyid[g]) in hand_bodies and int(m.geom_group[g]) != 3:
                m.geom_group[g] = HAND_GEOM_GROUP
        self.obj_geoms = [np.flatnonzero(m.geom_bodyid == b) for b in self.obj_body]
        self._contype = m.geom_contype.copy()
        self._conaffinity = m.geom_conaffinity.copy()
        self.kept0 = np.asarray(kept, dtype=bool).copy()
        self.T0 = np.asarray(T_world_object, dtype=np.float64).copy()
        self.camera = DepthCamera(m, cam.width, cam.height, cam.near_m, cam.far_m)
        self.K = self.camera.K
        self.T_hand_camera = geo.translation(np.asarray(cfg.eval.camera_offset_m, dtype=np.float64))
        self._strip = None
        self._strip_size = strip_size
        self._mesh_cache = {}
        self._checker, self._env_key = None, None
        self.reset()

    # ----------------------------------------------------------------- state
    def start_pose(self) -> np.ndarray:
        """Hand pose with the camera straight above the tray centre at camera.first_height_m."""
        cam = self.cfg.camera
        target = np.array([0.0, 0.0, cam.target_z_m])
        T_wc = geo.look_at(target + np.array([0.0, 0.0, cam.first_height_m]), target)
        off = geo.translation(np.asarray(self.cfg.eval.camera_offset_m, dtype=np.float64))
        return T_wc @ geo.invert(off)

    def reset(self) -> None:
        """Objects back to their settled poses (removed ones parked), hand at the start pose."""
        mj, m, d = self.mj, self.model, self.data
        mj.mj_resetData(m, d)
        for k in range(len(self.records)):
            a = self.obj_qadr[k]
            d.qpos[a : a + 3] = self.T0[k, :3, 3]
            d.qpos[a + 3 : a + 7] = geo.mat_to_quat(self.T0[k, :3, :3])
        self.present = self.kept0.copy()
        m.body_gravcomp[self.obj_body] = 0.0
        m.geom_contype[:] = self._contype
        m.geom_conaffinity[:] = self._conaffinity
        self._park(~self.present)
        self.set_hand(self.start_pose(), self.gripper.max_opening_m)

    def _park(self, mask: np.ndarray) -> None:
        """Take objects out of the scene: beside it, out of every view, weightless and without
        contacts (not below it: the floor plane is infinite, an object under it would be pushed
        up with the force of a 50 m penetration)."""
        m = self.model
        for k in np.flatnonzero(mask):
            a = self.obj_qadr[k]
            self.data.qpos[a : a + 3] = (PARK_XY_M + 0.5 * float(k), PARK_XY_M, 0.5)
            self.data.qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)
            self.data.qvel[self.obj_vadr[k] + np.arange(6)] = 0.0
            m.body_gravcomp[self.obj_body[k]] = 1.0
            g = self.obj_geoms[k]
            m.geom_contype[g] = 0
            m.geom_conaffinity[g] = 0
        self.mj.mj_forward(m, self.data)

    def remove(self, mask: np.ndarray) -> None:
        mask = np.asarray(mask, dtype=bool) & self.present
        self.present &= ~mask
        self._park(mask)

    def set_hand(self, T_world_hand: np.ndarray, opening_m: float) -> None:
        """Teleport the hand (and its mocap target) with the fingers at ``opening_m``, at rest."""
        d = self.data
        T_body = T_world_hand @ self.T_hand_body
        q = geo.mat_to_quat(T_body[:3, :3])
        d.mocap_pos[self.mocap] = T_body[:3, 3]
        d.mocap_quat[self.mocap] = q
        a = self.hand_qadr
        d.qpos[a : a + 3] = T_body[:3, 3]
        d.qpos[a + 3 : a + 7] = q
        d.qvel[self.hand_vadr : self.hand_vadr + 6] = 0.0
        opening = min(opening_m, self.gripper.max_opening_m)
        d.qpos[self.finger_qadr] = hand.hand_qpos(self.gripper, opening)
        d.ctrl[self.grip] = self.open_ctrl(opening)
        self.mj.mj_forward(self.model, d)

    def hand_pose(self) -> np.ndarray:
        """Current T_world_hand (4,4) (flange frame) of the simulated hand."""
        d = self.data
        return geo.make_transform(d.xmat[self.hand_body].reshape(3, 3), d.xpos[self.hand_body]) @ self.T_body_hand

    def target_pose(self) -> np.ndarray:
        """The commanded T_world_hand (4,4) (the mocap target's flange frame)."""
        d = self.data
        return geo.make_transform(geo.quat_to_mat(d.mocap_quat[self.mocap]), d.mocap_pos[self.mocap]) @ self.T_body_hand

    def finger_gap(self) -> float:
        return float(hand.finger_gap(self.gripper, self.data.qpos[self.finger_qadr]))

    def open_ctrl(self, opening_m: float) -> float:
        """The grip command that holds the fingers at ``opening_m``."""
        return float(hand.ctrl_open(self.gripper, opening_m))

    def object_poses(self) -> np.ndarray:
        d = self.data
        return geo.make_transform(d.xmat[self.obj_body].reshape(-1, 3, 3), d.xpos[self.obj_body])

    def in_tray(self) -> np.ndarray:
        """(K,) bool objects present and still inside the tray."""
        p = self.data.xpos[self.obj_body]
        half = 0.5 * np.asarray(self.cfg.scenes.tray_size_m)
        return self.present & (np.abs(p[:, 0]) <= half[0]) & (np.abs(p[:, 1]) <= half[1]) & (p[:, 2] > -0.02)

    # ----------------------------------------------------------------- motion
    def step(self, n: int) -> None:
        self.mj.mj_step(self.model, self.data, nstep=max(1, int(n)))

    def move(self, T_target_hand: np.ndarray, speed_m_s: float, ctrl: float | None = None) -> None:
        """Drive the hand from the commanded pose to ``T_target_hand`` (flange frame) along a
        smooth (smoothstep) profile, with the weld's feed-forward lead, then settle."""

        M = self.motion
        if ctrl is not None:
            self.data.ctrl[self.grip] = ctrl
        T0 = self.target_pose() @ self.T_hand_body  # body frames
        T1 = T_target_hand @ self.T_hand_body
        dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        R = T0[:3, :3].T @ T1[:3, :3]
        angle = float(np.arccos(np.clip(0.5 * (np.trace(R) - 1), -1, 1)))
        dur = max(dist / speed_m_s, angle / M.turn_speed_rad_s, 2 * M.timestep_s)
        steps = int(np.ceil(dur / M.timestep_s))
        s = np.arange(1, steps + 1) / steps
        u = s * s * (3 - 2 * s)  # smoothstep
        du = 6 * s * (1 - s) / dur  # d u / dt
        ddu = (6 - 12 * s) / dur**2
        t1, t2 = weld_lead()
        q = geo.quat_slerp(geo.mat_to_quat(T0[:3, :3]), geo.mat_to_quat(T1[:3, :3]), u)
        delta = (T1[:3, 3] - T0[:3, 3])[None]
        pos = T0[:3, 3][None] + (u + t1 * du + t2 * ddu)[:, None] * delta
        for i in range(steps):  # time steps
            self.data.mocap_pos[self.mocap] = pos[i]
            self.data.mocap_quat[self.mocap] = q[i]
            self.mj.mj_step(self.model, self.data)
        self.step(int(np.ceil(SETTLE_S / M.timestep_s)))

    # ----------------------------------------------------------------- sensing
    def camera_pose(self) -> np.ndarray:
        return self.hand_pose() @ self.T_hand_camera

    def render_depth(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Depth (H,W) float32 m from the eye-in-hand camera (noise of the camera config) and its
        T_world_camera (4,4)."""

        cam = self.cfg.camera
        T = self.camera_pose()
        depth = self.camera.render(self.data, T)
        if cam.noise:
            depth = add_depth_noise(depth, rng, cam.noise_axial_m, cam.noise_lateral_px, cam.dropout)
        return depth, T

    def snapshot(self) -> np.ndarray:
        """RGB (H,W,3) uint8 overview of the tray with the hand's visual meshes (image strip)."""
        mj = self.mj
        if self._strip is None:
            w, h = self._strip_size
            r = mj.Renderer(self.model, height=h, width=w)
            opt = mj.MjvOption()
            opt.geomgroup[:] = 0
            for g in (1, 2, 3):
                opt.geomgroup[g] = 1
            cam = mj.MjvCamera()
            cam.type = mj.mjtCamera.mjCAMERA_FREE
            cam.lookat[:] = (0.0, 0.0, 0.08)
            cam.distance, cam.azimuth, cam.elevation = 0.72, 135.0, -45.0
            self._strip = (r, opt, cam)
        r, opt, cam = self._strip
        r.update_scene(self.data, camera=cam, scene_option=opt)
        return r.render().copy()

    def close(self) -> None:
        self.camera.close()
        if self._strip is not None:
            self._strip[0].close()
            self._strip = None

    # ----------------------------------------------------------------- truth
    def true_meshes(self, mask: np.ndarray | None = None):
        """Posed object meshes (trimesh, world) of the present objects (or ``mask``) and their indices."""
        mask = self.in_tray() if mask is None else mask
        T = self.object_poses()
        out, idx = [], []
        for k in np.flatnonzero(mask):
            rec = self.records[k]
            if rec.id not in self._mesh_cache:
                self._mesh_cache[rec.id] = rec.load_mesh()
            mesh = self._mesh_cache[rec.id].copy()
            mesh.apply_transform(T[k])
            out.append(mesh)
            idx.append(int(k))
        return out, np.asarray(idx, dtype=np.int64)

    def environment(self, mask: np.ndarray | None = None):
        """Collision environment of the current true scene for ``HandCollisionChecker``: the tray
        walls (convex solids) and every object's mesh at its pose (world): those in the tray, or
        those of ``mask`` (K,) bool. The floor is the plane z = 0, checked by
        :func:`datagen.pairs.below_floor`."""

        meshes, transforms = tray_walls(self.model)
        T = self.object_poses()
        for k in np.flatnonzero(self.in_tray() if mask is None else mask):
            rec = self.records[k]
            if rec.id not in self._mesh_cache:
                self._mesh_cache[rec.id] = rec.load_mesh()
            meshes.append(self._mesh_cache[rec.id])
            transforms.append(T[k])
        return meshes, transforms

    def hand_checker(self):
        """The world's one hand collision checker: its environment (:meth:`pose_collides`) is
        rebuilt only when the scene changed, so every method variant of a single-grasp scene,
        which starts from the same reset state, shares one build."""

        if self._checker is None:
            self._checker = HandCollisionChecker(self.gripper)
        return self._checker

    def pose_collides(self, checker, T_world_grasp: np.ndarray, width_m: float) -> bool:
        """The hand at a grasp pose and opening against the true scene (walls, objects, floor)."""

        key = (id(checker), tuple(np.flatnonzero(self.in_tray()).tolist()), np.round(self.object_poses(), 9).tobytes())
        if self._env_key != key:
            meshes, transforms = self.environment()
            # one pose per attempt: plain FCL against the objects' cached BVHs, no certificates
            checker.set_environment(meshes, transforms, prefilter=False)
            self._env_key = key
        T_hands = self.gripper.hand_poses(T_world_grasp)[None]
        hit = bool(checker.in_collision(T_hands, np.array([width_m]))[0])
        return hit or bool(below_floor(self.gripper, T_world_grasp[None], np.zeros(1), np.array([width_m]))[0, 0])

    # ----------------------------------------------------------------- grasp execution
    def execute(
        self, T_world_grasp: np.ndarray, width_m: float, frames: list | None = None, target: int = -1, stop_if_empty: bool = False
    ) -> dict:
        """Pre-grasp, approach, close, lift, hold. Returns the outcome: ``success`` (the targeted
        object ``target`` rose with the hand and is still held after the hold, fingers not
        closed on nothing), ``lifted`` (every object that rose), ``other_lifted`` (lifted objects
        that are not the target: recorded, never a success), finger gap, ``stopped`` (the trial
        ended after closing). ``frames``: a list that receives RGB snapshots (after closing,
        after lifting). ``stop_if_empty``: end the trial once the fingers have closed on nothing
        (gap at most ``min_finger_gap_m``): the closing fingers never open again, so the grasp
        has failed whatever the lift would do (VGN's recipe labels that way; the eval lifts
        anyway, as an object scooped up outside the fingers is recorded)."""

        M = self.motion
        opening = float(min(width_m, self.gripper.max_opening_m))
        T_grasp_hand = self.gripper.hand_poses(T_world_grasp)
        T_pre = T_grasp_hand @ geo.translation([0.0, 0.0, -M.approach_m])
        z0 = self.data.xpos[self.obj_body, 2].copy()
        present0 = self.in_tray()
        self.move(T_pre, M.move_speed_m_s, ctrl=self.open_ctrl(opening))
        self.move(T_grasp_hand, M.approach_speed_m_s)
        self.data.ctrl[self.grip] = hand.ctrl_close(self.gripper)
        self.step(int(np.ceil(M.close_s / M.timestep_s)))
        if frames is not None:
            frames.append(self.snapshot())
        if stop_if_empty and self.finger_gap() <= M.min_finger_gap_m:
            return {
                "success": False,
                "lifted": [],
                "other_lifted": [],
                "finger_gap_m": self.finger_gap(),
                "finite": mjcf.state_finite(self.data),
                "stopped": True,
            }
        T_lift = self.target_pose()
        T_lift[2, 3] += M.lift_m
        self.move(T_lift, M.lift_speed_m_s)
        self.step(int(np.ceil(M.hold_s / M.timestep_s)))
        if frames is not None:
            frames.append(self.snapshot())
        gap = self.finger_gap()
        rise = self.data.xpos[self.obj_body, 2] - z0
        lifted = present0 & (rise > 0.5 * M.lift_m)
        held = gap > M.min_finger_gap_m
        success = bool(0 <= target < len(lifted) and lifted[target] and held)
        other = [int(k) for k in np.flatnonzero(lifted) if k != target]
        return {
            "success": success,
            "lifted": np.flatnonzero(lifted).tolist(),
            "other_lifted": other,
            "finger_gap_m": gap,
            "finite": mjcf.state_finite(self.data),
            "stopped": False,
        }

    def push(self, T_world_grasp: np.ndarray, distance_m: float, direction: np.ndarray) -> dict:
        """A straight push with the fingers closed: to ``approach_m`` above the start along the
        approach axis, the fingers closing on the way, down to the start ``T_world_grasp`` (the
        fingertip centre's frame) at the approach speed, ``distance_m`` along ``direction``
        (a unit vector, world) at the approach speed, and back up. Returns each object's
        displacement (``moved_m`` (K,3) of the objects' centres) and ``finite``."""

        M = self.motion
        d = np.asarray(direction, dtype=np.float64)
        T_start = self.gripper.hand_poses(T_world_grasp)
        T_end = T_start.copy()
        T_end[:3, 3] += float(distance_m) * d
        up = geo.translation([0.0, 0.0, -M.approach_m])
        p0 = self.object_poses()[:, :3, 3].copy()
        self.move(T_start @ up, M.move_speed_m_s, ctrl=hand.ctrl_close(self.gripper))
        self.move(T_start, M.approach_speed_m_s)
        self.move(T_end, M.approach_speed_m_s)
        self.move(T_end @ up, M.move_speed_m_s)
        return {"moved_m": self.object_poses()[:, :3, 3] - p0, "finite": mjcf.state_finite(self.data)}


def mjcf_warning_name(i: int) -> str:
    import mujoco

    return mujoco.mjtWarning(int(i)).name
