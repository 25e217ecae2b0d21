"""Clutter scenes: a tray world, the drop/settle simulation, and the scene's labelled pairs.

World frame: the tray is centred at the origin with its floor at z = 0 (``datagen.mjcf.tray``).
Object frames are the catalog's (centre of mass, metres), so a MuJoCo body's pose is the
object's ``T_world_object``.

Simulation (:func:`drop_objects`): every object gets a uniform random orientation and a random
position above the tray interior at ``scenes.drop_height_m``; an object whose bounding sphere
would overlap one placed before is lifted above it (so nothing starts interpenetrating and the
drop is one simulation, not one per object). The world is stepped until every object is at rest
or ``scenes.settle_s`` has passed. Objects whose centre of mass is outside the tray interior
(or below the floor) are removed from the scene.

Pairs (:mod:`datagen.pairs`: their kinds, :func:`~datagen.pairs.transfer_pairs`,
:func:`~datagen.pairs.repair_contacts`, :func:`~datagen.pairs.assign_kinds`): labelled contacts in
the object frame are carried to the world by the settled pose; re-paired negatives match a
positive pair's first contact with another contact of the same object; a whole scene's pairs,
checked and with their kinds, are :func:`datagen.pairs.scene_pairs`.

One scene (:func:`build_scene`): drop, render (:func:`camera_poses`, :func:`render_frames`),
fuse, pairs and their observed flags, as the shard dict ``stage=scenes`` writes. The eval world
(:class:`datagen.world.ClutterWorld`) is :func:`scene_xml` with the hand added.

mujoco and trimesh are imported inside the functions.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from datagen import geometry as geo
from datagen import mjcf
from datagen.catalog import bounding_radius
from datagen.mjcf import Named
from datagen.pairs import KIND_POSITIVE, scene_pairs
from datagen.render import DepthCamera, add_depth_noise, camera_xml, check_intrinsics
from datagen.tsdf import TSDFVolume, fuse_frames

FAR_AWAY = np.array([0.0, 0.0, -50.0])  # where removed objects are parked (beyond any far plane)


# --------------------------------------------------------------------------- world
def sample_drop_poses(records, rng: np.random.Generator, tray_size_m, drop_height_m, offset_m=(0.0, 0.0)) -> np.ndarray:
    """Initial poses T_world_object (K,4,4) above the tray, bounding spheres not overlapping.

    x, y uniform over the tray interior (shrunk by half the object's radius so it falls in)
    moved by ``offset_m``, z uniform in ``drop_height_m``; an object is lifted above every
    earlier one it overlaps."""
    K = len(records)
    R = geo.random_rotations(rng, K)
    r = np.array([bounding_radius(rec) for rec in records])
    half = 0.5 * np.asarray(tray_size_m, dtype=np.float64)
    span = np.maximum(half[None, :] - 0.5 * r[:, None], 0.0)
    xy = rng.uniform(-1.0, 1.0, size=(K, 2)) * span + np.asarray(offset_m, dtype=np.float64)
    z = rng.uniform(drop_height_m[0], drop_height_m[1], size=K)
    pos = np.concatenate([xy, z[:, None]], axis=1)
    for k in range(1, K):  # loop over objects: each needs the earlier ones' final heights
        d_xy = np.linalg.norm(pos[:k, :2] - pos[k, :2], axis=1)
        reach = r[:k] + r[k]
        overlap = d_xy < reach
        if overlap.any():
            # the lowest height at which the two spheres just touch, over every overlapping one
            lift = pos[:k, 2] + np.sqrt(np.maximum(reach**2 - d_xy**2, 0.0)) + 1e-3
            pos[k, 2] = max(pos[k, 2], float(lift[overlap].max()))
    return geo.make_transform(R, pos)


def scene_xml(
    records,
    T_world_object,
    tray_size_m,
    camera_fov_y_deg: float,
    offscreen=(640, 480),
    timestep: float = 0.002,
    *,
    assets_xml: str = "",
    body_xml: str = "",
    options: str = "",
    extra: str = "",
    walls: bool = True,
) -> str:
    """MJCF of the tray with free bodies ``obj0..objK-1`` at the given poses and the depth camera.

    The eval world adds its hand: ``assets_xml`` before the objects' assets, ``body_xml`` after
    the camera, ``options`` and ``extra`` as :func:`datagen.mjcf.world`'s. ``walls=False``: the
    floor alone, the table of VGN's pile and packed scenes (:mod:`datagen.sceneprotocols`)."""

    assets, bodies = [], []
    for k, rec in enumerate(records):
        name = f"obj{k}"
        assets.append(mjcf.object_assets(rec, name))
        q = geo.mat_to_quat(T_world_object[k, :3, :3])
        bodies.append(mjcf.object_body(rec, name, pos=T_world_object[k, :3, 3], quat=q, free=True))
    ground = mjcf.tray(tuple(tray_size_m)) if walls else mjcf.floor(max(tray_size_m) * 2)
    body = ground + "".join(bodies) + camera_xml(camera_fov_y_deg) + body_xml
    return mjcf.world(
        body, assets_xml + "".join(assets), timestep=timestep, offscreen=tuple(offscreen), options=options, extra=extra
    )


@dataclass
class DropResult:
    """Outcome of one drop. Arrays are per dropped object (K)."""

    model: object  # mujoco.MjModel (free bodies obj0..)
    data: object  # mujoco.MjData after settling; removed objects parked away
    T_world_object: np.ndarray  # (K,4,4) float64 settled poses
    kept: np.ndarray  # (K,) bool, inside the tray
    reasons: list = field(default_factory=list)  # (K,) '' or why the object was removed
    sim_time_s: float = 0.0
    settled: bool = True  # every object came to rest before settle_s
    warnings: list = field(default_factory=list)  # MuJoCo warnings (empty for a good drop)


def drop_objects(
    records, rng: np.random.Generator, scenes_cfg, camera_cfg=None, timestep: float = 0.002, T_start: np.ndarray | None = None
) -> DropResult:
    """Drop ``records`` into the tray, settle, record poses, remove objects that left the tray.

    ``T_start`` (K,4,4) overrides the sampled initial poses (tests). The returned model carries
    the depth camera of ``camera_cfg`` and an offscreen buffer of its size."""
    import mujoco

    fov = camera_cfg.fov_y_deg if camera_cfg is not None else 42.0
    size = (camera_cfg.width, camera_cfg.height) if camera_cfg is not None else (640, 480)
    T0 = (
        sample_drop_poses(records, rng, scenes_cfg.tray_size_m, scenes_cfg.drop_height_m, scenes_cfg.drop_offset_m)
        if T_start is None
        else np.asarray(T_start, dtype=np.float64)
    )
    model = mujoco.MjModel.from_xml_string(scene_xml(records, T0, scenes_cfg.tray_size_m, fov, size, timestep))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    K = len(records)
    named = mjcf.Named(model)
    bodies = np.array([named.id("body", f"obj{k}") for k in range(K)])
    # Check rest every few steps: all bodies slower than the thresholds after a first fall.
    check_every = max(1, int(round(0.05 / timestep)))
    max_steps = int(np.ceil(scenes_cfg.settle_s / timestep))
    min_steps = int(np.ceil(min(scenes_cfg.settle_s, scenes_cfg.settle_min_s) / timestep))
    steps, settled = 0, False
    while steps < max_steps:
        mujoco.mj_step(model, data, nstep=check_every)
        steps += check_every
        if not mjcf.state_finite(data):
            break
        if steps >= min_steps:
            v = data.cvel[bodies]  # (K,6) angular, linear
            if np.abs(v[:, 3:]).max() < scenes_cfg.rest_speed_m_s and np.abs(v[:, :3]).max() < scenes_cfg.rest_speed_rad_s:
                settled = True
                break
    warns = mjcf.warnings(model, data)
    finite = mjcf.state_finite(data)
    pos = data.xpos[bodies].copy()
    R = data.xmat[bodies].reshape(K, 3, 3).copy()
    T = geo.make_transform(R, pos)
    half = 0.5 * np.asarray(scenes_cfg.tray_size_m)
    reasons = []
    for k in range(K):
        if not finite or not np.isfinite(T[k]).all():
            reasons.append("non-finite state")
        elif abs(pos[k, 0]) > half[0] or abs(pos[k, 1]) > half[1]:
            reasons.append("left the tray")
        elif pos[k, 2] < -0.005:
            reasons.append("fell through the floor")
        else:
            reasons.append("")
    kept = np.array([r == "" for r in reasons], dtype=bool)
    if finite:
        park_removed(model, data, kept)
    return DropResult(
        model=model,
        data=data,
        T_world_object=T,
        kept=kept,
        reasons=reasons,
        sim_time_s=steps * timestep,
        settled=settled,
        warnings=warns,
    )


def park_removed(model, data, kept: np.ndarray) -> None:
    """Move removed objects far below the scene (out of every view) and update kinematics."""
    import mujoco

    named = Named(model)
    for k in np.flatnonzero(~kept):
        adr = named.qpos(f"obj{int(k)}_joint")
        data.qpos[adr : adr + 3] = FAR_AWAY + np.array([0.0, 0.0, -float(k)])
        data.qpos[adr + 3 : adr + 7] = (1.0, 0.0, 0.0, 0.0)
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)


# --------------------------------------------------------------------------- one scene
def camera_poses(cfg, rng: np.random.Generator) -> np.ndarray:
    """(F,4,4) OpenCV T_world_camera looking at the tray centre (plus camera.target_z_m)."""
    c = cfg.camera
    return geo.sample_viewpoints(rng, c.frames, [0.0, 0.0, c.target_z_m], tuple(c.radius_m), tuple(c.polar_deg), c.first_height_m)


def render_frames(drop, cfg, T_world_camera, rng) -> tuple[np.ndarray, np.ndarray]:
    """Depth images (F,H,W) float32 metres (noisy when camera.noise) and K (3,3)."""

    c = cfg.camera
    K = geo.intrinsics(c.width, c.height, c.fov_y_deg)
    depths = np.empty((len(T_world_camera), c.height, c.width), dtype=np.float32)
    clean = np.empty((c.height, c.width), dtype=np.float32) if c.noise else None
    with DepthCamera(drop.model, c.width, c.height, c.near_m, c.far_m) as cam:
        check_intrinsics(K, c.width, c.height, cam.fov_y_deg)
        for f, T in enumerate(T_world_camera):  # each frame written in place: no fresh image per frame
            if c.noise:
                add_depth_noise(
                    cam.render(drop.data, T, out=clean), rng, c.noise_axial_m, c.noise_lateral_px, c.dropout, out=depths[f]
                )
            else:
                cam.render(drop.data, T, out=depths[f])
    return depths, K


def build_scene(
    scene_id: str, seed: int, pool: list, labels: dict, cfg, volume, gripper, timers: dict, T_start=None
) -> tuple[dict | None, str]:
    """One scene as a shard dict (:mod:`datagen.shards`), or (None, reason) when skipped."""

    rng = np.random.default_rng(seed)
    count = int(rng.choice(np.asarray(cfg.scenes.object_counts)))
    records = [pool[i] for i in rng.integers(0, len(pool), size=count)]
    t = time.perf_counter()
    drop = drop_objects(records, rng, cfg.scenes, cfg.camera, timestep=cfg.scenes.timestep_s, T_start=T_start)
    timers["drop_s"] += time.perf_counter() - t
    if drop.warnings:
        return None, "mujoco warnings: " + "; ".join(drop.warnings)
    if not drop.kept.any():
        why = sorted(set(r for r in drop.reasons if r))
        return None, f"all {count} objects left the scene ({', '.join(why)})"
    t = time.perf_counter()
    T_wc = camera_poses(cfg, rng)
    depths, K = render_frames(drop, cfg, T_wc, rng)
    timers["render_s"] += time.perf_counter() - t
    t = time.perf_counter()
    tsdf, weight, frames = fuse_frames(volume, depths, K, T_wc, cfg.volume.keep_after)
    timers["fuse_s"] += time.perf_counter() - t
    t = time.perf_counter()
    pairs = scene_pairs(cfg, records, labels, drop, rng, gripper)
    observed = (
        np.stack(
            [
                TSDFVolume.from_arrays(
                    tsdf[v], volume.origin, volume.voxel_size_m, volume.truncation_m, weight=weight[v]
                ).pairs_observed(pairs["p1"], pairs["p2"], cfg.scenes.observed_tsdf_max)
                for v in range(len(frames))
            ]
        )
        if len(pairs["p1"])
        else np.zeros((len(frames), 0), bool)
    )
    timers["pairs_s"] += time.perf_counter() - t
    kept = np.flatnonzero(drop.kept)
    arrays = {
        "objects/id": np.asarray([records[k].id for k in kept], dtype=object),
        "objects/T_world_object": drop.T_world_object[kept].astype(np.float64),
        "objects/scale": np.asarray([records[k].scale for k in kept], dtype=np.float32),
        "camera/K": K.astype(np.float64),
        "camera/T_world_camera": T_wc.astype(np.float64),
        "volume/tsdf": tsdf,
        "volume/weight": weight,
        "volume/frames": frames,
        "pairs/p1": pairs["p1"].astype(np.float32),
        "pairs/p2": pairs["p2"].astype(np.float32),
        "pairs/n1": pairs["n1"].astype(np.float32),
        "pairs/n2": pairs["n2"].astype(np.float32),
        "pairs/object": pairs["object"],
        "pairs/label": (pairs["kind"] == KIND_POSITIVE).astype(np.uint8),
        "pairs/kind": pairs["kind"],
        "pairs/quality": pairs["quality"],
        "pairs/observed": observed,
        "pairs/approach_free": pairs["approach_free"],
        "pairs/approach_angles": pairs["angles"],
        "pairs/angle_trials": pairs["angle_trials"],
        "pairs/angle_success": pairs["angle_success"],
    }
    if cfg.scenes.store_depth:
        arrays["camera/depth"] = depths.astype(np.float16)
    attrs = {
        "seed": int(seed),
        "object_set": cfg.objects.name,
        "num_objects": int(len(kept)),
        "dropped": int(count),
        "removed": int(count - len(kept)),
        "settled": bool(drop.settled),
        "sim_time_s": float(drop.sim_time_s),
    }
    group_attrs = {
        "volume": {
            "origin": np.asarray(volume.origin, dtype=np.float64),
            "voxel_size_m": float(volume.voxel_size_m),
            "truncation_m": float(volume.truncation_m),
        }
    }
    return {"id": scene_id, "attrs": attrs, "arrays": arrays, "group_attrs": group_attrs}, ""
