"""Closed-loop clutter removal in MuJoCo with an eye-in-hand depth camera, and its metrics.

One *round*: N objects are dropped into the tray (:func:`datagen.scene.drop_objects`); every
method then clears the same settled scene with the same random streams (depth noise, fallback
views), so methods differ only by what they detect. An *attempt* (:meth:`Evaluator.attempt`):

1. the TSDF is reset and the free-floating Franka hand (``datagen.franka``: mocap target + weld,
   force-limited fingers) starts with its camera straight above the tray;
2. **closed loop** (variant ``loop``): at each of ``eval.frames`` views the camera renders a depth
   frame (noise model of ``datagen.render``), it is fused (``datagen.tsdf``), the detector runs
   on the volume so far, and the hand moves part of the way toward the best grasp's pre-grasp
   pose (``eval.approach_m`` back along the approach axis), arriving there at the last view;
   **single shot** (variant ``single``): the camera visits ``eval.frames`` viewpoints around the
   tray first (as ``stage=scenes`` samples them), then the detector runs once;
   when no grasp is known yet, the next view is the next of those viewpoints;
3. the hand moves to the pre-grasp pose, opens to the grasp width, approaches along its z,
   closes with the full grip force, lifts ``eval.lift_m`` and holds;
4. success: the *targeted* object (the one the closing line meets on the true meshes, else the
   object nearest the grasp centre) rose with the hand and is still held after the hold, and
   the fingers have not closed completely. Another object coming up is recorded
   (``other_lifted``; ``wrong_object`` when the target stayed) and is not a success.

Two protocols (the paper's two tables), both on the same settled scene for every method:

* **single grasp** (:meth:`Evaluator.single`, Table 1): one attempt on the fresh scene;
* **clutter removal** (:meth:`Evaluator.run`, Table 2): attempts until the tray is empty. Lifted
  objects are removed; an object whose grasp failed ``eval.max_failures`` times in a row is
  removed by hand; objects pushed out of the tray are removed too. The round ends when the tray
  is empty, the detector finds no grasp (its counters of that detection are kept: where the
  candidates died, :func:`diagnose_no_grasp`), or after ``eval.max_attempts`` attempts.

Metrics (per attempt, aggregated per method and clutter level as in the paper):

* **AS**: antipodal score of the executed grasp on the true meshes: rays along the closing line
  from each finger pad's inner face towards the other (the grasp axis through the grasp centre)
  hit the true posed meshes at c1, c2 with face normals m1, m2; AS = |cos a1| |cos a2| of those
  (0 when a ray hits nothing between the pads);
* **CFR**: collision-free rate: the hand at the chosen grasp pose and opening against the true
  scene: tray walls and object meshes with :class:`datagen.collision.HandCollisionChecker`
  (exact FCL), the floor plane with :func:`datagen.pairs.below_floor`;
* **GSR**: grasp success rate = successes / attempts;
* **GCR**: grasp completion rate = targeted objects removed by successful grasps / objects in
  the round.

Every rate is reported with its count and a 95 % Wilson interval (:func:`wilson_interval`); the
mean AS with a normal-approximation interval.

Heavy imports (mujoco, torch, trimesh) are inside the functions.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from datagen import franka, mjcf
from datagen import geometry as geo
from datagen.collision import HandCollisionChecker
from datagen.franka import CLOSE_CTRL_M, weld_lead
from datagen.mjcf import tray_walls
from datagen.pairs import below_floor
from datagen.render import DepthCamera, add_depth_noise
from datagen.scene import scene_xml
from datagen.stats import Z95, rate
from datagen.tsdf import TSDFVolume

HAND = "hand"
WALL_HEIGHT_M = 0.06            # datagen.mjcf.tray's default wall height
PARK_XY_M = 5.0                 # removed objects wait at (5 + k/2, 5, 0.5) m, far outside every view
HAND_GEOM_GROUP = 4             # hand collision geoms: not drawn by the depth camera or the strip
VARIANTS = ("loop", "single")


# The hand's speeds and times are the ``eval`` config section itself (``cfg.eval``: approach_m,
# lift_m, move_speed_m_s, turn_speed_rad_s, approach_speed_m_s, lift_speed_m_s, close_s, hold_s,
# timestep_s, min_finger_gap_m), read directly: no copy of it here.
SETTLE_S = 0.2                  # the hand rests this long after each move before it looks again


def _slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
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
    q = _slerp(geo.mat_to_quat(T0[:3, :3]), geo.mat_to_quat(T1[:3, :3]), np.array([u]))[0]
    return geo.make_transform(geo.quat_to_mat(q), (1 - u) * T0[:3, 3] + u * T1[:3, 3])


# --------------------------------------------------------------------------- the world
class ClutterWorld:
    """Tray, objects ``obj0..`` at their settled poses, the free-floating hand, the depth camera.

    records: (K,) object records; T_world_object (K,4,4) settled poses; kept (K,) bool (objects
    that stayed in the tray). ``reset()`` restores that state."""

    def __init__(self, records, T_world_object, kept, cfg, strip_size=(320, 240)):
        import mujoco


        self.cfg = cfg
        self.records = list(records)
        self.gripper = cfg.gripper.model()
        self.motion = cfg.eval         # speeds and times of the hand (the eval section)
        cam = cfg.camera
        size = (max(cam.width, strip_size[0]), max(cam.height, strip_size[1]))
        # The scene stage's tray world with the hand added. Newton with a full line search:
        # capping it (20 steps) lets rare first contacts diverge without a MuJoCo warning
        # (measured for the label model, docs/dataset-format.md).
        xml = scene_xml(self.records, T_world_object, cfg.scenes.tray_size_m, cam.fov_y_deg, size,
                        self.motion.timestep_s,
                        assets_xml=franka.hand_assets(self.gripper, HAND, visual=True),
                        body_xml=franka.hand_body(self.gripper, HAND, pos=(0.0, 0.0, 1.0), visual=True),
                        options='solver="Newton" iterations="50" ls_iterations="50" impratio="10"',
                        extra=franka.hand_extra(self.gripper, HAND, cfg.gripper.grip_force_n))
        self.model = m = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(m)
        self.mj = mujoco
        named = mjcf.Named(m)
        self.hand_body = named.id("body", HAND)
        self.mocap = int(m.body_mocapid[named.id("body", f"{HAND}_target")])
        self.hand_qadr = named.qpos(f"{HAND}_free")
        self.hand_vadr = named.dof(f"{HAND}_free")
        self.finger_qadr = [named.qpos(f"{HAND}_{s}_joint") for s in ("left", "right")]
        self.grip = named.id("actuator", f"{HAND}_grip")
        # The simulated body's frame is the grasp (TCP) frame; the hand (flange) frame sits
        # behind it (datagen.franka: T_body_hand = Gripper.T_grasp_hand).
        self.T_body_hand = self.gripper.T_grasp_hand
        self.T_hand_body = geo.invert(self.T_body_hand)
        self.obj_body = np.array([named.id("body", f"obj{k}") for k in range(len(self.records))])
        self.obj_qadr = np.array([named.qpos(f"obj{k}_joint") for k in range(len(self.records))])
        self.obj_vadr = np.array([named.dof(f"obj{k}_joint") for k in range(len(self.records))])
        hand_bodies = {self.hand_body, named.id("body", f"{HAND}_left"), named.id("body", f"{HAND}_right")}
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
            d.qpos[a:a + 3] = self.T0[k, :3, 3]
            d.qpos[a + 3:a + 7] = geo.mat_to_quat(self.T0[k, :3, :3])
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
            self.data.qpos[a:a + 3] = (PARK_XY_M + 0.5 * float(k), PARK_XY_M, 0.5)
            self.data.qpos[a + 3:a + 7] = (1.0, 0.0, 0.0, 0.0)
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
        d.qpos[a:a + 3] = T_body[:3, 3]
        d.qpos[a + 3:a + 7] = q
        d.qvel[self.hand_vadr:self.hand_vadr + 6] = 0.0
        half = 0.5 * min(opening_m, self.gripper.max_opening_m)
        for adr in self.finger_qadr:
            d.qpos[adr] = half
        d.ctrl[self.grip] = half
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
        return float(sum(self.data.qpos[a] for a in self.finger_qadr))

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
        T0 = self.target_pose() @ self.T_hand_body                         # body frames
        T1 = T_target_hand @ self.T_hand_body
        dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        R = T0[:3, :3].T @ T1[:3, :3]
        angle = float(np.arccos(np.clip(0.5 * (np.trace(R) - 1), -1, 1)))
        dur = max(dist / speed_m_s, angle / M.turn_speed_rad_s, 2 * M.timestep_s)
        steps = int(np.ceil(dur / M.timestep_s))
        s = np.arange(1, steps + 1) / steps
        u = s * s * (3 - 2 * s)                                              # smoothstep
        du = 6 * s * (1 - s) / dur                                           # d u / dt
        ddu = (6 - 12 * s) / dur ** 2
        t1, t2 = weld_lead()
        q = _slerp(geo.mat_to_quat(T0[:3, :3]), geo.mat_to_quat(T1[:3, :3]), u)
        delta = (T1[:3, 3] - T0[:3, 3])[None]
        pos = T0[:3, 3][None] + (u + t1 * du + t2 * ddu)[:, None] * delta
        for i in range(steps):                                               # time steps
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

    def environment(self):
        """Collision environment of the current true scene for ``HandCollisionChecker``: the tray
        walls (convex solids) and every object's mesh at its pose (world). The floor is the plane
        z = 0, checked by :func:`datagen.pairs.below_floor`."""

        meshes, transforms = tray_walls(self.model)
        T = self.object_poses()
        for k in np.flatnonzero(self.in_tray()):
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

        key = (id(checker), tuple(np.flatnonzero(self.in_tray()).tolist()),
               np.round(self.object_poses(), 9).tobytes())
        if self._env_key != key:
            meshes, transforms = self.environment()
            checker.set_environment(meshes, transforms)
            self._env_key = key
        hand = self.gripper.hand_poses(T_world_grasp)[None]
        hit = bool(checker.in_collision(hand, np.array([width_m]))[0])
        return hit or bool(below_floor(self.gripper, T_world_grasp[None], np.zeros(1), np.array([width_m]))[0, 0])

    # ----------------------------------------------------------------- grasp execution
    def execute(self, T_world_grasp: np.ndarray, width_m: float, frames: list | None = None,
                target: int = -1) -> dict:
        """Pre-grasp, approach, close, lift, hold. Returns the outcome: ``success`` (the targeted
        object ``target`` rose with the hand and is still held after the hold, fingers not
        closed on nothing), ``lifted`` (every object that rose), ``other_lifted`` (lifted objects
        that are not the target: recorded, never a success), finger gap. ``frames``: a list that
        receives RGB snapshots (after closing, after lifting)."""

        M = self.motion
        opening = float(min(width_m, self.gripper.max_opening_m))
        T_grasp_hand = self.gripper.hand_poses(T_world_grasp)
        T_pre = T_grasp_hand @ geo.translation([0.0, 0.0, -M.approach_m])
        z0 = self.data.xpos[self.obj_body, 2].copy()
        present0 = self.in_tray()
        self.move(T_pre, M.move_speed_m_s, ctrl=0.5 * opening)
        self.move(T_grasp_hand, M.approach_speed_m_s)
        self.data.ctrl[self.grip] = CLOSE_CTRL_M
        self.step(int(np.ceil(M.close_s / M.timestep_s)))
        if frames is not None:
            frames.append(self.snapshot())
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
        return {"success": success, "lifted": np.flatnonzero(lifted).tolist(), "other_lifted": other,
                "finger_gap_m": gap, "finite": mjcf.state_finite(self.data)}


def mjcf_warning_name(i: int) -> str:
    import mujoco

    return mujoco.mjtWarning(int(i)).name


# --------------------------------------------------------------------------- metrics on the truth
def closing_line_contacts(meshes, T_world_grasp: np.ndarray, width_m: float):
    """Where the closing fingers meet the true meshes.

    meshes: posed trimesh meshes (world). Rays start at the two pad faces (grasp centre +- w/2
    along the grasp axis y) and run towards each other. Returns (c1, c2, m1, m2, hit1, hit2, obj1,
    obj2): contact points (3,), face normals (3,), bool hits within the gap, mesh indices (-1
    without a hit)."""
    c = T_world_grasp[:3, 3]
    y = T_world_grasp[:3, 1]
    half = 0.5 * float(width_m)
    origins = np.stack([c + half * y, c - half * y])
    dirs = np.stack([-y, y])
    out_p = np.full((2, 3), np.nan)
    out_n = np.full((2, 3), np.nan)
    obj = np.array([-1, -1])
    best = np.full(2, np.inf)
    for k, mesh in enumerate(meshes):                     # loop over objects
        loc, ray, tri = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
        if len(loc) == 0:
            continue
        d = np.einsum("ij,ij->i", loc - origins[ray], dirs[ray])
        for r, dist, p, t in zip(ray, d, loc, tri):        # at most two hits (one per ray)
            if -1e-9 <= dist <= 2 * half and dist < best[r]:
                best[r], out_p[r], out_n[r], obj[r] = dist, p, mesh.face_normals[t], k
    hit = np.isfinite(best)
    return out_p[0], out_p[1], out_n[0], out_n[1], bool(hit[0]), bool(hit[1]), int(obj[0]), int(obj[1])


def true_antipodal_score(meshes, T_world_grasp: np.ndarray, width_m: float) -> tuple[float, int]:
    """AS of a grasp on the true meshes and the index of the mesh it closes on (-1: none)."""
    c1, c2, m1, m2, h1, h2, o1, o2 = closing_line_contacts(meshes, T_world_grasp, width_m)
    if not (h1 and h2):
        return 0.0, (o1 if h1 else o2)
    if np.linalg.norm(c2 - c1) < 1e-6:
        return 0.0, o1
    return float(geo.antipodal_score(c1, c2, m1, m2)), o1


# --------------------------------------------------------------------------- the evaluator
@dataclass
class AttemptResult:
    grasp_found: bool
    views: int
    detect_s: float
    T_world_grasp: np.ndarray | None = None
    width_m: float = 0.0
    score: float = 0.0
    cluster_size: int = 0
    stats: dict = field(default_factory=dict)


class Evaluator:
    """Runs the attempts of one method on a :class:`ClutterWorld`."""

    def __init__(self, world: ClutterWorld, detector, variant: str, cfg):

        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; choose one of {VARIANTS}")
        self.world = world
        self.detector = detector
        self.variant = variant
        self.cfg = cfg
        self.frames = int(cfg.eval.frames)
        self.volume = TSDFVolume.from_config(cfg.volume, device="cpu")
        self.checker = world.hand_checker()
        self.wall_top = WALL_HEIGHT_M + 0.005

    def _grid(self):
        return self.volume.copy(floor_z=0.0, outside_free_above_z=self.wall_top)

    def _views(self, rng: np.random.Generator) -> np.ndarray:
        """Hand poses (F,4,4) of the single-shot views (camera poses as stage=scenes samples them)."""
        cam = self.cfg.camera
        target = np.array([0.0, 0.0, cam.target_z_m])
        T_wc = geo.sample_viewpoints(rng, self.frames, target, cam.radius_m, cam.polar_deg, cam.first_height_m)
        return T_wc @ geo.invert(self.world.T_hand_camera)

    def acquire(self, rng: np.random.Generator) -> AttemptResult:
        """Views, fusion and detection up to the chosen grasp (the hand ends at its last view)."""
        w = self.world
        self.volume.reset()
        w.set_hand(w.start_pose(), w.gripper.max_opening_m)
        w.step(1)
        views = self._views(rng)
        best, detect_s, stats = None, 0.0, {}
        M = w.motion
        for f in range(self.frames):                                    # views
            depth, T_wc = w.render_depth(rng)
            self.volume.integrate(depth, w.K, T_wc)
            if self.variant == "loop" or f == self.frames - 1:
                t0 = time.perf_counter()
                g = self.detector.detect(self._grid())
                detect_s += time.perf_counter() - t0
                stats = g.stats
                if len(g):
                    best = (g.T_world_grasp[0], float(g.width_m[0]), float(g.score[0]), int(g.cluster_size[0]))
            if f == self.frames - 1:
                break
            if self.variant == "loop" and best is not None:
                T_pre = w.gripper.hand_poses(best[0]) @ geo.translation([0.0, 0.0, -M.approach_m])
                nxt = interpolate_pose(w.target_pose(), T_pre, 1.0 / (self.frames - 1 - f))
            else:
                nxt = views[f + 1]
            w.move(nxt, M.move_speed_m_s, ctrl=0.5 * w.gripper.max_opening_m)
        if best is None:
            return AttemptResult(False, self.frames, detect_s, stats=stats)
        return AttemptResult(True, self.frames, detect_s, best[0], best[1], best[2], best[3], stats)

    def attempt(self, rng: np.random.Generator, index: int, frames: list | None = None):
        """One attempt on the current scene: acquire, judge the chosen grasp on the truth, execute.

        Returns (record, acquisition): record is None when the detector found no grasp (the
        acquisition's ``stats`` then say where the candidates died). The targeted object is the
        one the closing line meets on the true meshes (else the object nearest the grasp
        centre); success means that object was lifted and held (:meth:`ClutterWorld.execute`)."""
        w = self.world
        t0 = time.perf_counter()
        acq = self.acquire(rng)
        if not acq.grasp_found:
            return None, acq
        T = acq.T_world_grasp
        meshes, idx = w.true_meshes()
        as_score, hit = true_antipodal_score(meshes, T, acq.width_m)
        target = int(idx[hit]) if hit >= 0 else self._nearest_object(T[:3, 3])
        collides = w.pose_collides(self.checker, T, acq.width_m)
        out = w.execute(T, acq.width_m, frames, target=target)
        rec = {
            "attempt": index, "views": acq.views, "detect_s": round(acq.detect_s, 4),
            "seconds": round(time.perf_counter() - t0, 3),
            "T_world_grasp": np.round(T, 6).tolist(), "width_m": round(acq.width_m, 5),
            "score": round(acq.score, 5), "cluster_size": acq.cluster_size,
            "target_object": target, "target_id": w.records[target].id if target >= 0 else None,
            "AS": round(as_score, 5), "collision_free": not collides, "success": out["success"],
            "lifted": out["lifted"], "other_lifted": out["other_lifted"],
            "wrong_object": bool(out["other_lifted"]) and not out["success"],
            "finger_gap_m": round(out["finger_gap_m"], 5),
            "detector": {k: int(v) for k, v in acq.stats.items()},
        }
        rec["_finite"] = out["finite"]
        return rec, acq

    def single(self, rng: np.random.Generator, frames: list | None = None) -> dict:
        """The single-grasp protocol (the paper's Table 1): one grasp on the freshly reset scene.
        Returns {"objects", "attempt" (None when no grasp was found), "no_grasp" (detector stats
        when none was), "sim_warnings"}."""
        w = self.world
        w.reset()
        warn0 = np.array([wn.number for wn in w.data.warning])
        rec, acq = self.attempt(rng, 0, frames)
        out = {"objects": int(w.present.sum()), "attempt": None, "no_grasp": None}
        if rec is None:
            out["no_grasp"] = {k: int(v) for k, v in acq.stats.items()}
            return out
        finite = rec.pop("_finite")
        new = np.array([wn.number for wn in w.data.warning]) - warn0
        if new.any() or not finite:
            rec["sim_warnings"] = [mjcf_warning_name(i) for i in np.flatnonzero(new)]
        out["attempt"] = rec
        return out

    def run(self, rng: np.random.Generator, max_attempts: int, max_failures: int, strip: list | None = None,
            failures: list | None = None) -> dict:
        """Clear the tray with this method (the clutter-removal protocol, the paper's Table 2).

        A successful grasp removes the targeted object (and any other object that came up with
        it, counted in ``other_removed``, not as cleared); an object whose grasps failed
        ``max_failures`` times in a row is removed by hand; objects pushed out of the tray are
        removed. The round ends when the tray is empty (``cleared``), the detector finds no grasp
        (``no_grasp``, with the detector's stats of that last acquisition), after
        ``max_attempts`` attempts, or on a MuJoCo warning. ``failures``: receives
        (attempt index, [RGB frames]) of failed attempts."""
        w = self.world
        w.reset()
        n_objects = int(w.present.sum())
        attempts, end = [], "max_attempts"
        streak_obj, streak = -1, 0
        cleared = by_hand = fell = other_removed = 0
        no_grasp = None
        if strip is not None:
            strip.append(w.snapshot())
        for i in range(max_attempts):                                   # attempts
            if not w.in_tray().any():
                end = "cleared"
                break
            warn0 = np.array([wn.number for wn in w.data.warning])
            frames = strip if strip is not None and len(strip) < 9 else ([] if failures is not None else None)
            n_before = len(frames) if frames is not None else 0
            rec, acq = self.attempt(rng, i, frames)
            if rec is None:
                end = "no_grasp"
                no_grasp = {k: int(v) for k, v in acq.stats.items()}
                break
            finite = rec.pop("_finite")
            target = rec["target_object"]
            lifted = np.zeros(len(w.records), bool)
            lifted[rec["lifted"]] = True
            removed_by_hand = False
            if rec["success"]:
                cleared += 1
                other_removed += int(lifted.sum()) - 1
                streak_obj, streak = -1, 0
            else:
                other_removed += int(lifted.sum())
                streak = streak + 1 if target == streak_obj else 1
                streak_obj = target
                if streak >= max_failures and target >= 0 and w.present[target] and not lifted[target]:
                    lifted[target] = True                 # removed by hand with what came up
                    by_hand += 1
                    removed_by_hand = True
                    streak_obj, streak = -1, 0
                if failures is not None and frames is not None:
                    failures.append((i, frames[n_before:]))
            w.remove(lifted)
            out_of_tray = w.present & ~w.in_tray()
            fell += int(out_of_tray.sum())
            w.remove(out_of_tray)
            rec.update(removed_by_hand=removed_by_hand, fell_out=np.flatnonzero(out_of_tray).tolist())
            attempts.append(rec)
            new = np.array([wn.number for wn in w.data.warning]) - warn0
            if new.any() or not finite:
                # MuJoCo resets an unstable simulation: the rest of this round would be meaningless.
                attempts[-1]["sim_warnings"] = [mjcf_warning_name(i) for i in np.flatnonzero(new)]
                end = "sim_warning"
                break
            w.set_hand(w.start_pose(), w.gripper.max_opening_m)
        else:
            if not w.in_tray().any():
                end = "cleared"
        left = np.flatnonzero(w.in_tray())
        opening = w.gripper.max_opening_m
        return {"objects": n_objects, "attempts": attempts, "end": end, "cleared": cleared,
                "removed_by_hand": by_hand, "fell_out": fell, "other_removed": other_removed,
                "left": int(len(left)), "no_grasp": no_grasp,
                # objects left whose every bounding-box side is wider than the hand opens: no
                # method can close on them (a property of the object set, not of a detector)
                "left_wider_than_opening": [w.records[k].id for k in left
                                            if min(w.records[k].extents_m) > opening]}

    def _nearest_object(self, point: np.ndarray) -> int:
        present = np.flatnonzero(self.world.in_tray())
        if len(present) == 0:
            return -1
        p = self.world.object_poses()[present, :3, 3]
        return int(present[np.argmin(np.linalg.norm(p - point, axis=1))])


# --------------------------------------------------------------------------- aggregation
def mean_interval(values, lo_hi: tuple | None = (0.0, 1.0)) -> dict:
    """{"mean", "n", "ci95"}: the mean with a normal-approximation 95 % interval (mean +- 1.96 s / sqrt n),
    clipped to the values' range ``lo_hi`` (AS is in [0, 1])."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        return {"mean": float("nan"), "n": 0, "ci95": [float("nan"), float("nan")]}
    half = Z95 * v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else float("nan")
    lo, hi = v.mean() - half, v.mean() + half
    if np.isfinite(half) and lo_hi is not None:        # a score in [lo_hi]: the interval stays inside
        lo, hi = max(lo, lo_hi[0]), min(hi, lo_hi[1])
    return {"mean": float(v.mean()), "n": int(len(v)), "ci95": [float(lo), float(hi)]}


def summarise(attempts: list[dict], objects: int, cleared: int) -> dict:
    """AS, CFR, GSR (means over attempts) and GCR (cleared / objects) of a set of attempts, and
    each with its count and 95 % interval under ``intervals`` (Wilson for the rates, a normal
    approximation for the mean AS); ``wrong_object``: attempts that lifted another object only."""
    n = len(attempts)
    mean = lambda key: float(np.mean([float(a[key]) for a in attempts])) if n else float("nan")  # noqa: E731
    k = lambda key: int(sum(bool(a.get(key)) for a in attempts))  # noqa: E731
    return {"attempts": n, "successes": k("success"),
            "AS": mean("AS"), "CFR": mean("collision_free"), "GSR": mean("success"),
            "GCR": cleared / objects if objects else float("nan"), "objects": objects, "cleared": cleared,
            "wrong_object": k("wrong_object"),
            "intervals": {"AS": mean_interval([a["AS"] for a in attempts]),
                          "CFR": rate(k("collision_free"), n), "GSR": rate(k("success"), n),
                          "GCR": rate(cleared, objects), "wrong_object": rate(k("wrong_object"), n)}}


def aggregate(rounds: list[dict]) -> dict:
    """Clutter removal: {variant: {level: metrics}} over rounds (attempts pooled, objects and
    clears summed). Rounds without clutter-removal results (single-grasp only scenes) are skipped."""
    out: dict = {}
    for r in rounds:
        for name, res in (r.get("variants") or {}).items():
            slot = out.setdefault(name, {}).setdefault(str(r["objects_dropped"]), {"attempts": [], "objects": 0,
                                                                                   "cleared": 0, "rounds": 0,
                                                                                   "ends": {}})
            slot["attempts"] += res["attempts"]
            slot["objects"] += res["objects"]
            slot["cleared"] += res["cleared"]
            slot["rounds"] += 1
            slot["ends"][res.get("end", "?")] = slot["ends"].get(res.get("end", "?"), 0) + 1
    return {name: {lvl: {**summarise(s["attempts"], s["objects"], s["cleared"]), "rounds": s["rounds"],
                         "ends": s["ends"]}
                   for lvl, s in sorted(levels.items(), key=lambda kv: int(kv[0]))}
            for name, levels in out.items()}


def aggregate_single(rounds: list[dict]) -> dict:
    """Single grasp: {variant: {level: metrics}} over scenes: AS, CFR, GSR over the executed
    grasps, ``no_grasp`` scenes (no grasp found) and ``GSR_scenes`` (successes / scenes) beside."""
    out: dict = {}
    for r in rounds:
        for name, res in (r.get("single_grasp") or {}).items():
            slot = out.setdefault(name, {}).setdefault(str(r["objects_dropped"]), {"attempts": [], "scenes": 0,
                                                                                   "no_grasp": 0})
            slot["scenes"] += 1
            if res["attempt"] is None:
                slot["no_grasp"] += 1
            else:
                slot["attempts"].append(res["attempt"])
    agg = {}
    for name, levels in out.items():
        agg[name] = {}
        for lvl, s in sorted(levels.items(), key=lambda kv: int(kv[0])):
            m = summarise(s["attempts"], 0, 0)
            for key in ("GCR", "objects", "cleared"):
                m.pop(key)
            m["intervals"].pop("GCR")
            m.update(scenes=s["scenes"], no_grasp=s["no_grasp"])
            m["intervals"]["GSR_scenes"] = rate(m["successes"], s["scenes"])
            m["GSR_scenes"] = m["intervals"]["GSR_scenes"]["rate"]
            agg[name][lvl] = m
    return agg


DIAGNOSIS_CHAIN = ("contacts", "paired_within_opening", "wider_than_min", "pairs", "above_min_score",
                   "candidates", "screened_pairs", "feasible_pairs")


def diagnose_no_grasp(stats: dict) -> str:
    """Where a detection with no grasp lost its candidates: the first counter of
    :data:`DIAGNOSIS_CHAIN` (or ``feasible_points`` for the normal baseline) that is zero, e.g.
    ``above_min_score`` = every pair scored below the method's threshold; ``feasible_pairs`` =
    candidates existed but every approach was blocked (see the ``blocked_*`` counters)."""
    chain = [k for k in DIAGNOSIS_CHAIN if k in stats] + (["feasible_points"] if "feasible_points" in stats else [])
    for k in chain:
        if int(stats.get(k, 0)) == 0:
            return k
    return "clustering"


def no_grasp_totals(rounds: list[dict]) -> dict:
    """Per variant: the detections that found no grasp while objects were left (clutter-removal
    rounds that ended on it, single-grasp scenes without a grasp), by where the candidates died,
    and the summed ``blocked_*`` causes of the rejected candidates."""
    out: dict = {}
    for r in rounds:
        for n, v in (r.get("variants") or {}).items():
            if v.get("end") == "no_grasp" and v.get("left", 0) > 0:
                slot = out.setdefault(n, {"detections": 0, "died_at": {}, "blocked": {}})
                slot["objects_left"] = slot.get("objects_left", 0) + int(v["left"])
                slot["left_wider_than_opening"] = (slot.get("left_wider_than_opening", 0)
                                                   + len(v.get("left_wider_than_opening", [])))
        sources = [(n, v["no_grasp"]) for n, v in (r.get("variants") or {}).items()
                   if v.get("end") == "no_grasp" and v.get("left", 0) > 0]
        sources += [(n, v["no_grasp"]) for n, v in (r.get("single_grasp") or {}).items() if v.get("no_grasp")]
        for name, stats in sources:
            if not stats:
                continue
            slot = out.setdefault(name, {"detections": 0, "died_at": {}, "blocked": {}})
            slot["detections"] += 1
            at = diagnose_no_grasp(stats)
            slot["died_at"][at] = slot["died_at"].get(at, 0) + 1
            for k, v in stats.items():
                if k.startswith("blocked_"):
                    slot["blocked"][k[8:]] = slot["blocked"].get(k[8:], 0) + int(v)
    return out
