"""Closed-loop clutter removal in MuJoCo with an eye-in-hand depth camera, and its metrics.

One *round*: N objects are dropped into the tray (:func:`datagen.scene.drop_objects`), or laid
out by VGN's pile or packed protocol on a table without walls (``eval.scene``,
:mod:`datagen.sceneprotocols`); every method then clears the same settled scene with the same random streams (depth noise, fallback
views), so methods differ only by what they detect. An *attempt* (:meth:`Evaluator.attempt`):

1. the TSDF is reset and the free-floating Franka hand (``datagen.franka``: mocap target + weld,
   force-limited fingers) starts with its camera straight above the tray;
2. **closed loop** (variant ``loop``): at each of ``eval.frames`` views the camera renders a depth
   frame (noise model of ``datagen.render``), it is fused (``datagen.tsdf``), the detector runs
   on the volume so far (a detector that ``reads_views``, the pretrained Contact-GraspNet, also
   gets the depth frames so far), and the hand moves part of the way toward the best grasp's pre-grasp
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

At a "no grasp" stop with objects left, ``eval.on_no_grasp`` (:mod:`training.nograsp`) may go on
as a real system would (``neighbour``: grasp the object that blocks the best candidates;
``view``: one more depth view where unobserved space alone blocks them, then detect again;
``push``: push an object stuck at the wall away from it), recorded apart (``after_stop`` of a
round, ``on_no_grasp`` of a single-grasp scene): the plain protocol's record is the round up to
its first stop, the same as without the option.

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

The world (tray, objects, hand, camera) is :class:`datagen.world.ClutterWorld`; the metrics on the
true meshes and their aggregation are :mod:`training.evalmetrics`; this module is the protocol.

Heavy imports (mujoco, torch, trimesh) are inside the functions.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from datagen import geometry as geo
from datagen.tsdf import TSDFVolume
from datagen.world import ClutterWorld, mjcf_warning_name
from training.evalmetrics import true_antipodal_score

VARIANTS = ("loop", "single")


def variant_names(methods, single_shot: bool) -> list[tuple[str, str, str]]:
    """[(name, method, variant)]: the closed loop of every method, then the single shots."""
    out = [(m, m, "loop") for m in methods]
    if single_shot:
        out += [(f"{m}-single", m, "single") for m in methods]
    return out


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
    blocked: tuple | None = None  # the best blocked candidates of a "no grasp" detection (Grasps.blocked)


@dataclass
class _Tally:
    """A round's attempts and removals as they are booked (:meth:`Evaluator._book`)."""

    attempts: list = field(default_factory=list)
    cleared: int = 0
    by_hand: int = 0
    fell: int = 0
    other_removed: int = 0
    streak_obj: int = -1
    streak: int = 0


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
        self._left_in_place: set[int] = set()  # objects a push of the round left in place (eval.push_skip_unmoved)
        self.checker = world.hand_checker()
        self.wall_top = world.wall_height_m + 0.005

    def _ceiling(self, seed: int) -> dict | None:
        """The exhaustive ceiling of a "no grasp" stop (:mod:`training.ceiling`), or None when
        ``eval.ceiling`` is off."""
        if not self.cfg.eval.ceiling:
            return None
        from training.ceiling import stop_ceiling

        P = self.cfg.eval
        return stop_ceiling(self.world, P.width_margin_m, P.min_width_m, seed=seed)

    def _grid(self):
        P = self.cfg.eval
        beyond = P.unobserved_margin_m if P.unobserved == "far_free" else None
        return self.volume.copy(floor_z=0.0, outside_free_above_z=self.wall_top, unseen_free_beyond_m=beyond)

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
        own = getattr(self.detector, "integrate", None)  # a detector fusing its own grid (VGN's)
        if own is not None:
            self.detector.reset()
        w.set_hand(w.start_pose(), w.gripper.max_opening_m)
        w.step(1)
        views = self._views(rng)
        best, detect_s, stats, blocked = None, 0.0, {}, None
        M = w.motion
        # a detector that reads depth views (reads_views: the pretrained Contact-GraspNet) gets this
        # acquisition's frames so far beside the volume fused from them
        seen: list | None = [] if getattr(self.detector, "reads_views", False) else None
        for f in range(self.frames):  # views
            depth, T_wc = w.render_depth(rng)
            self.volume.integrate(depth, w.K, T_wc)
            if own is not None:
                own(depth, w.K, T_wc)
            if seen is not None:
                seen.append((depth.copy(), w.K, T_wc))
            if self.variant == "loop" or f == self.frames - 1:
                t0 = time.perf_counter()
                g = self.detector.detect(self._grid()) if seen is None else self.detector.detect(self._grid(), views=seen)
                detect_s += time.perf_counter() - t0
                stats, blocked = g.stats, getattr(g, "blocked", None)
                if len(g):
                    best = (g.T_world_grasp[0], float(g.width_m[0]), float(g.score[0]), int(g.cluster_size[0]))
            if f == self.frames - 1:
                break
            if self.variant == "loop" and best is not None:
                T_pre = w.gripper.hand_poses(best[0]) @ geo.translation([0.0, 0.0, -M.approach_m])
                nxt = geo.interpolate_pose(w.target_pose(), T_pre, 1.0 / (self.frames - 1 - f))
            else:
                nxt = views[f + 1]
            w.move(nxt, M.move_speed_m_s, ctrl=w.open_ctrl(w.gripper.max_opening_m))
        if best is None:
            return AttemptResult(False, self.frames, detect_s, stats=stats, blocked=blocked)
        return AttemptResult(True, self.frames, detect_s, best[0], best[1], best[2], best[3], stats)

    def attempt(self, rng: np.random.Generator, index: int, frames: list | None = None):
        """One attempt on the current scene: acquire, judge the chosen grasp on the truth, execute.

        Returns (record, acquisition): record is None when the detector found no grasp (the
        acquisition's ``stats`` then say where the candidates died). The targeted object is the
        one the closing line meets on the true meshes (else the object nearest the grasp
        centre); success means that object was lifted and held (:meth:`ClutterWorld.execute`)."""
        t0 = time.perf_counter()
        acq = self.acquire(rng)
        if not acq.grasp_found:
            return None, acq
        return self._execute(acq, index, frames, t0), acq

    def _execute(self, acq: AttemptResult, index: int, frames: list | None, t0: float) -> dict:
        """An acquisition's grasp judged on the truth and executed: the attempt's record."""
        w = self.world
        T = acq.T_world_grasp
        meshes, idx = w.true_meshes()
        as_score, hit = true_antipodal_score(meshes, T, acq.width_m)
        target = int(idx[hit]) if hit >= 0 else self._nearest_object(T[:3, 3])
        collides = w.pose_collides(self.checker, T, acq.width_m)
        out = w.execute(T, acq.width_m, frames, target=target)
        rec = {
            "attempt": index,
            "views": acq.views,
            "detect_s": round(acq.detect_s, 4),
            "seconds": round(time.perf_counter() - t0, 3),
            "T_world_grasp": np.round(T, 6).tolist(),
            "width_m": round(acq.width_m, 5),
            "score": round(acq.score, 5),
            "cluster_size": acq.cluster_size,
            "target_object": target,
            "target_id": w.records[target].id if target >= 0 else None,
            "AS": round(as_score, 5),
            "collision_free": not collides,
            "success": out["success"],
            "lifted": out["lifted"],
            "other_lifted": out["other_lifted"],
            "wrong_object": bool(out["other_lifted"]) and not out["success"],
            "finger_gap_m": round(out["finger_gap_m"], 5),
            "detector": {k: int(v) for k, v in acq.stats.items()},
        }
        rec["_finite"] = out["finite"]
        return rec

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
            out["ceiling"] = self._ceiling(0)
            if self.cfg.eval.on_no_grasp != "stop" and w.in_tray().any():
                out["on_no_grasp"] = self._single_go_on(rng, acq)
            return out
        finite = rec.pop("_finite")
        new = np.array([wn.number for wn in w.data.warning]) - warn0
        if new.any() or not finite:
            rec["sim_warnings"] = [mjcf_warning_name(i) for i in np.flatnonzero(new)]
        out["attempt"] = rec
        return out

    def run(
        self,
        rng: np.random.Generator,
        max_attempts: int,
        max_failures: int,
        strip: list | None = None,
        failures: list | None = None,
    ) -> dict:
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
        end = "max_attempts"
        t = _Tally()
        no_grasp = ceiling = stop = None
        if strip is not None:
            strip.append(w.snapshot())
        for i in range(max_attempts):  # attempts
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
                ceiling = self._ceiling(i)
                stop = acq
                break
            unstable = self._book(rec, t, warn0, max_failures)
            if not rec["success"] and failures is not None and frames is not None:
                failures.append((i, frames[n_before:]))
            if unstable:
                end = "sim_warning"
                break
            w.set_hand(w.start_pose(), w.gripper.max_opening_m)
        else:
            if not w.in_tray().any():
                end = "cleared"
        left = np.flatnonzero(w.in_tray())
        opening = w.gripper.max_opening_m
        out = {
            "objects": n_objects,
            "attempts": t.attempts,
            "end": end,
            "cleared": t.cleared,
            "removed_by_hand": t.by_hand,
            "fell_out": t.fell,
            "other_removed": t.other_removed,
            "left": int(len(left)),
            "no_grasp": no_grasp,
            "ceiling": ceiling,
            # objects left whose every bounding-box side is wider than the hand opens: no
            # method can close on them (a property of the object set, not of a detector)
            "left_wider_than_opening": [w.records[k].id for k in left if min(w.records[k].extents_m) > opening],
        }
        if stop is not None and len(left) and self.cfg.eval.on_no_grasp != "stop":
            out["after_stop"] = self._go_on(rng, stop, len(t.attempts), max_attempts - len(t.attempts), max_failures)
        return out

    def _book(self, rec: dict, t: _Tally, warn0: np.ndarray, max_failures: int) -> bool:
        """Book an executed attempt into the round: a success removes its target (and what came
        up with it, counted apart), a target failed ``max_failures`` times in a row is removed by
        hand, objects out of the tray are removed. Returns True on a MuJoCo warning (the rest of
        the round would be meaningless: MuJoCo resets an unstable simulation)."""
        w = self.world
        finite = rec.pop("_finite")
        target = rec["target_object"]
        lifted = np.zeros(len(w.records), bool)
        lifted[rec["lifted"]] = True
        removed_by_hand = False
        if rec["success"]:
            t.cleared += 1
            t.other_removed += int(lifted.sum()) - 1
            t.streak_obj, t.streak = -1, 0
        else:
            t.other_removed += int(lifted.sum())
            t.streak = t.streak + 1 if target == t.streak_obj else 1
            t.streak_obj = target
            if t.streak >= max_failures and target >= 0 and w.present[target] and not lifted[target]:
                lifted[target] = True  # removed by hand with what came up
                t.by_hand += 1
                removed_by_hand = True
                t.streak_obj, t.streak = -1, 0
        w.remove(lifted)
        out_of_tray = w.present & ~w.in_tray()
        t.fell += int(out_of_tray.sum())
        w.remove(out_of_tray)
        rec.update(removed_by_hand=removed_by_hand, fell_out=np.flatnonzero(out_of_tray).tolist())
        t.attempts.append(rec)
        new = np.array([wn.number for wn in w.data.warning]) - warn0
        if new.any() or not finite:
            rec["sim_warnings"] = [mjcf_warning_name(i) for i in np.flatnonzero(new)]
            return True
        return False

    # ----------------------------------------------------------------- eval.on_no_grasp
    def _neighbour(self, acq: AttemptResult) -> tuple[dict, AttemptResult | None]:
        """At a stop: the object blocking the best candidates, and the detector's grasp on it
        (:mod:`training.nograsp`). Returns (what was done, the acquisition to execute or None)."""
        from training.approach import GripperPoints
        from training.nograsp import NEIGHBOURS_TRIED, blocking_object, focus_box

        w = self.world
        info: dict = {"action": "neighbour", "object": None, "done": False}
        if not hasattr(self.detector, "focus"):
            info["reason"] = "the detector has no candidate stage to restrict"
            return info, None
        if acq.blocked is None:
            info["reason"] = "no candidate reached the approach screen"
            return info, None
        gp = getattr(self.detector, "points", None) or GripperPoints(w.gripper, self.cfg.eval.point_spacing_m)
        b = blocking_object(w, self._grid(), gp, acq.blocked)
        if b["object"] < 0:
            info["reason"] = "no other object blocks the best candidates"
            return info, None
        info.update(blocked_candidate=b["candidate"], tried=[])
        for k in b["order"][:NEIGHBOURS_TRIED]:  # the blocking objects, best candidate blocked first
            info["tried"].append(w.records[k].id)
            self.detector.focus = focus_box(w, k)
            try:
                t0 = time.perf_counter()
                g = self.detector.detect(self._grid())
                detect_s = time.perf_counter() - t0
            finally:
                self.detector.focus = None
            info["detector"] = {key: int(v) for key, v in g.stats.items()}
            if len(g):
                info["object"] = w.records[k].id
                break
        else:
            info["reason"] = "no grasp on the blocking objects"
            return info, None
        info["done"] = True
        return info, _best_grasp(g, 0, detect_s)

    def _view(self, acq: AttemptResult, rng: np.random.Generator) -> tuple[dict, AttemptResult | None]:
        """At a stop: one more depth view where unobserved space alone blocks the best candidates
        (:func:`training.nograsp.unobserved_view`), fused into the volume, and the detector again.
        Returns (what was done, the acquisition to execute or None)."""
        from training.approach import GripperPoints
        from training.nograsp import unobserved_view

        w = self.world
        info: dict = {"action": "view", "done": False}
        if getattr(self.detector, "reads_views", False):
            info["reason"] = "the detector reads its own depth views, not the fused volume"
            return info, None
        gp = getattr(self.detector, "points", None) or GripperPoints(w.gripper, self.cfg.eval.point_spacing_m)
        v = unobserved_view(self._grid(), gp, acq.blocked, self.cfg.camera)
        if v["candidate"] < 0:
            info["reason"] = v["reason"]
            return info, None
        info.update(
            blocked_candidate=v["candidate"],
            unobserved_points=v["unobserved_points"],
            target=[round(float(x), 4) for x in v["target"]],
            camera=[round(float(x), 4) for x in v["T_world_camera"][:3, 3]],
        )
        M = w.motion
        w.move(v["T_world_camera"] @ geo.invert(w.T_hand_camera), M.move_speed_m_s, ctrl=w.open_ctrl(w.gripper.max_opening_m))
        depth, T_wc = w.render_depth(rng)
        self.volume.integrate(depth, w.K, T_wc)
        own = getattr(self.detector, "integrate", None)  # a detector fusing its own grid (VGN's)
        if own is not None:
            own(depth, w.K, T_wc)
        t0 = time.perf_counter()
        g = self.detector.detect(self._grid())
        detect_s = time.perf_counter() - t0
        info["detector"] = {key: int(val) for key, val in g.stats.items()}
        if not len(g):
            info["reason"] = "no grasp after the extra view"
            return info, None
        info["done"] = True
        return info, _best_grasp(g, 1, detect_s)

    def _push(self, acq: AttemptResult) -> dict:
        """At a stop: push an object stuck at a wall away from it (:mod:`training.nograsp`: those
        whose best candidates the wall blocked first), the objects it pushed out of the tray
        removed. Returns what was done."""
        from training.approach import GripperPoints
        from training.nograsp import LEFT_IN_PLACE_M, push_start, wall_blocked_objects

        w = self.world
        gp = getattr(self.detector, "points", None) or GripperPoints(w.gripper, self.cfg.eval.point_spacing_m)
        walled = wall_blocked_objects(w, self._grid(), gp, acq.blocked)
        skip = self._left_in_place if self.cfg.eval.push_skip_unmoved else ()
        st = push_start(w, walled, top=self.cfg.eval.push_from == "side_top", skip=skip)
        info: dict = {"action": "push", "object": None, "done": False, "at_wall": st["at_wall"], "wall_blocked": len(walled)}
        if st["skipped"]:
            info["skipped_left_in_place"] = st["skipped"]
        if st["object"] < 0:
            if st["at_wall"]:
                info["reason"] = "no free push start"
            else:
                info["reason"] = (
                    "every object at a wall left in place by a push before" if st["skipped"] else "no object at a wall"
                )
            return info
        k = st["object"]
        warn0 = np.array([wn.number for wn in w.data.warning])
        res = w.push(st["T_world_grasp"], self.cfg.eval.push_m, st["normal"])
        moved = res["moved_m"][k]
        off_wall = float(moved[:2] @ st["normal"][:2])
        out_of_tray = w.present & ~w.in_tray()
        w.remove(out_of_tray)
        new = np.array([wn.number for wn in w.data.warning]) - warn0
        info.update(
            object=w.records[k].id,
            done=True,
            start=st["start"],
            wall_gap_m=round(float(st["gap_m"]), 5),
            moved_m=round(float(np.linalg.norm(moved[:2])), 5),
            moved_off_wall_m=round(off_wall, 5),
            fell_out=np.flatnonzero(out_of_tray).tolist(),
        )
        if off_wall < LEFT_IN_PLACE_M and w.present[k]:
            self._left_in_place.add(int(k))
            info["left_in_place"] = True
        if new.any() or not res["finite"]:
            info["sim_warnings"] = [mjcf_warning_name(i) for i in np.flatnonzero(new)]
        w.set_hand(w.start_pose(), w.gripper.max_opening_m)
        return info

    def _act(self, acq: AttemptResult, index: int, t: _Tally, max_failures: int, rng: np.random.Generator) -> dict:
        """The option's action at a stop, its grasp (neighbour, view) executed and booked into ``t``."""
        option = self.cfg.eval.on_no_grasp
        if option == "push":
            return self._push(acq)
        info, best = self._view(acq, rng) if option == "view" else self._neighbour(acq)
        if best is not None:
            warn0 = np.array([wn.number for wn in self.world.data.warning])
            rec = self._execute(best, index, None, time.perf_counter())
            _drop_timings(rec)
            rec["on_no_grasp"] = option
            info["success"] = rec["success"]
            info["sim_warning"] = self._book(rec, t, warn0, max_failures)
            self.world.set_hand(self.world.start_pose(), self.world.gripper.max_opening_m)
        return info

    def _go_on(self, rng: np.random.Generator, acq: AttemptResult, first: int, budget: int, max_failures: int) -> dict:
        """The round after its first stop under ``eval.on_no_grasp`` (recorded apart from the
        plain round): at each stop the option acts (:meth:`_act`; an action counts as an attempt),
        then attempts go on as in the plain protocol until the next stop. An action is
        *resolved* when a grasp succeeds before the next stop. Ends when the tray is empty, the
        option can do nothing at a stop (``no_grasp``), ``max_failures`` actions in a row were
        unresolved (``unresolved``), the plain round's attempts budget is spent, or on a
        MuJoCo warning."""
        w = self.world
        t = _Tally()
        actions: list[dict] = []
        self._left_in_place = set()  # objects a push of this round left in place (eval.push_skip_unmoved)
        end, used, unresolved = "max_attempts", 0, 0
        while used < budget:  # stops
            info = self._act(acq, first + used, t, max_failures, rng)
            actions.append(info)
            if not info["done"]:
                end = "no_grasp"
                break
            used += 1
            info["resolved"] = bool(info.get("success"))
            if info.get("sim_warning") or info.get("sim_warnings"):
                end = "sim_warning"
                break
            nxt = None
            while used < budget:  # attempts until the next stop
                if not w.in_tray().any():
                    break
                warn0 = np.array([wn.number for wn in w.data.warning])
                rec, a = self.attempt(rng, first + used, None)
                if rec is None:
                    nxt = a
                    break
                used += 1
                _drop_timings(rec)
                unstable = self._book(rec, t, warn0, max_failures)
                info["resolved"] |= bool(rec["success"])
                if unstable:
                    end = "sim_warning"
                    break
                w.set_hand(w.start_pose(), w.gripper.max_opening_m)
            if end == "sim_warning":
                break
            if not w.in_tray().any():
                end = "cleared"
                break
            if nxt is None:
                break  # the attempts budget is spent
            unresolved = 0 if info["resolved"] else unresolved + 1
            if unresolved >= max_failures:
                end = "unresolved"
                break
            acq = nxt
        if end == "max_attempts" and not w.in_tray().any():
            end = "cleared"
        return {
            "option": self.cfg.eval.on_no_grasp,
            "stops": len(actions),
            "actions": actions,
            "attempts": t.attempts,
            "end": end,
            "cleared": t.cleared,
            "removed_by_hand": t.by_hand,
            "fell_out": t.fell + sum(len(a.get("fell_out", [])) for a in actions if a["action"] == "push"),
            "other_removed": t.other_removed,
            "left": int(w.in_tray().sum()),
        }

    def _single_go_on(self, rng: np.random.Generator, acq: AttemptResult) -> dict:
        """A single-grasp scene without a grasp under ``eval.on_no_grasp``: the option's action,
        then (push) one fresh attempt; ``resolved`` when the grasp that follows succeeded."""
        t = _Tally()
        info = self._act(acq, 1, t, 1 << 30, rng)
        rec = t.attempts[0] if t.attempts else None
        if info["done"] and info["action"] == "push" and self.world.in_tray().any():
            warn0 = np.array([wn.number for wn in self.world.data.warning])
            rec, after = self.attempt(rng, 1)
            if rec is None:
                info["no_grasp"] = {k: int(v) for k, v in after.stats.items()}
            else:
                _drop_timings(rec)
                self._book(rec, t, warn0, 1 << 30)
        info["attempt"] = rec
        info["resolved"] = bool(rec and rec["success"])
        return info

    def _nearest_object(self, point: np.ndarray) -> int:
        present = np.flatnonzero(self.world.in_tray())
        if len(present) == 0:
            return -1
        p = self.world.object_poses()[present, :3, 3]
        return int(present[np.argmin(np.linalg.norm(p - point, axis=1))])


def _best_grasp(g, views: int, detect_s: float) -> AttemptResult:
    """The acquisition of a detection's best grasp (a "no grasp" option's), ``views`` the depth
    views it took."""
    return AttemptResult(
        True, views, detect_s, g.T_world_grasp[0], float(g.width_m[0]), float(g.score[0]), int(g.cluster_size[0]), g.stats
    )


def _drop_timings(rec: dict) -> None:
    """The wall-clock fields of an attempt recorded after a stop (the unit file is deterministic;
    the plain attempts' timings go to the unit's timings file)."""
    rec.pop("detect_s", None)
    rec.pop("seconds", None)
