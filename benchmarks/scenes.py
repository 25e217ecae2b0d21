"""Scene generation and shard reading throughput; prints one JSON line.

The paper's setting on one core: scenes of 10 objects, 20 depth frames of 640 x 480 with sensor
noise, the paper's volume (128 x 128 x 96 at 3 mm, volumes kept after 6, 11, 15, 20 frames),
written as shards. Objects: the demo primitive set built by stage=meshes; their label files
are made here (contacts sampled on each mesh, matched by a ray along -n, 64 tried pairs with
the antipodal score standing in for the physical label, 64 approach angles) so the benchmark
needs no physics labelling run.

Reported (after a one-scene warm-up that builds what a worker keeps between shards: the
collision checkers of the objects and the tray walls, the GL context, the objects' label files
read; its time is reported apart): seconds per scene and its split (drop, render, fuse, transfer + collision, write),
the CPU seconds per scene against the target (0.6 s at 4 mm, 1 s at 3 mm; ``cpu_vs_target``), and each step against its own limit measured in the
same run (``limits``: the step's seconds per scene, the limit's, their ratio):

* render: bare MuJoCo depth renders of the same scene (no noise, one renderer kept), per frame;
* fuse: one float32 add over the whole volume per frame (a single pass over the voxels); beside
  it the compiled CPU loop against the torch array code it replaces, on one scene's frames
  (``fuse_array_code_vs_compiled``);
* transfer_collision: plain FCL (``in_collision_fcl``: one ``fcl.collide`` per part and item)
  on a sample of the very poses the scenes' checkers were asked, at its rate, for every pose
  asked (``collision_checkers_s_per_scene``: the checkers' own share of the step, and
  ``checker_poses_per_s`` beside ``fcl_poses_per_s``);
* drop: MuJoCo steps per second of the drop (reported, no ratio).

Reading: raw read seconds per volume (``datagen.shards.ShardReader``) and the torch Dataset's
volumes/s (``training.dataset``, when it exists).

    .venv/bin/python benchmarks/scenes.py [--scenes 3] [--objects 10] [--frames 20] [--volume paper]
    .venv/bin/python benchmarks/scenes.py --smoke     # 1 scene, 3 objects, 2 small frames, 6 mm: not a measurement
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401  (first: one-thread pools, as the stage's workers run, and the repository on the path)

ROOT = Path(__file__).resolve().parents[1]

# the targets per scene on one core (10 objects, 20 views): 0.6 s at 4 mm (and coarser), 1 s at 3 mm
TARGET_S_PER_SCENE_4MM, TARGET_S_PER_SCENE_3MM = 0.6, 1.0


def make_labels(records, labels_dir: Path, rng, cfg, contacts=2000, tried=64, angles=64, own_answer=True):
    """Label files for the records: ray-matched antipodal pairs (see the module docstring),
    each with the hand's collision against its object at every angle (``collision_free``, as
    the analysis stage computes it) and, with ``own_answer``, the run's label stage hash, so
    the scenes take that answer as a real run's do; without it the hash is another run's and
    the scenes ask their own-object checks again (the rule before)."""
    import numpy as np

    from datagen import geometry as geo
    from datagen.pairs import object_checker
    from labeling.antipodal import finger_opening
    from tests.scene_fixtures import write_label_file

    gripper = cfg.gripper.model()
    max_width = gripper.max_opening_m
    a = geo.approach_angles(angles)

    for rec in records:
        mesh = rec.load_mesh()
        p, fid = mesh.sample(contacts, return_index=True, seed=int(rng.integers(1 << 31)))
        n = mesh.face_normals[fid]
        hits, ray, tri = mesh.ray.intersects_location(p - 1e-5 * n, -n, multiple_hits=False)
        p1, n1 = p[ray], n[ray]
        p2, n2 = hits, mesh.face_normals[tri]
        w = np.linalg.norm(p2 - p1, axis=1)
        s = geo.antipodal_score(p1, p2, n1, n2)
        ok = (w > 0.002) & (w < max_width) & (s >= 0.93)
        p1, p2, n1, n2, s, w = p1[ok], p2[ok], n1[ok], n2[ok], s[ok], w[ok]
        checker = object_checker(gripper, rec, cfg.analyze.collision_geometry, cfg.analyze.cover_spacing_m)
        T0 = geo.grasp_frames(p1, p2, np.zeros(1))[:, 0]
        free = ~checker.grasp_collisions(T0, a, finger_opening(w, cfg.gripper.clearance_m, max_width))
        # the label stage tries pairs with a free approach only
        is_tried = np.zeros(len(p1), bool)
        is_tried[rng.permutation(np.flatnonzero(free.any(1)))[:tried]] = True
        write_label_file(
            labels_dir / f"{rec.id}.h5",
            rec.id,
            p1,
            p2,
            n1,
            n2,
            label=is_tried & (s >= 0.97),
            tried=is_tried,
            angles=angles,
            collision_free=free,
            config_hash=cfg.hash("label") if own_answer else "another-run",
        )


def add_rate(shape, seconds=0.5) -> float:
    """Whole-volume float32 adds per second on one thread (the fusion's unit of work)."""
    import torch

    a, b, c = torch.rand(shape), torch.rand(shape), torch.empty(shape)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        torch.add(a, b, out=c)
        n += 1
    return n / (time.perf_counter() - t0)


def bare_render_rate(cfg, records, rng, frames=20) -> tuple[float, float]:
    """(depth renders/s without noise, mj_step/s while settling) of one dropped scene: MuJoCo's
    own ``mujoco.Renderer`` in depth mode, made once, the camera moved between frames."""
    import mujoco

    from datagen.render import CAMERA_NAME, opencv_to_mujoco
    from datagen.scene import camera_poses, drop_objects

    pool = [records[i] for i in rng.integers(0, len(records), size=cfg.scenes.object_counts[0])]
    t0 = time.perf_counter()
    drop = drop_objects(pool, rng, cfg.scenes, cfg.camera, timestep=cfg.scenes.timestep_s)
    steps = drop.sim_time_s / cfg.scenes.timestep_s
    step_rate = steps / (time.perf_counter() - t0)
    T = camera_poses(cfg, rng)
    model, data = drop.model, drop.data
    model.stat.extent = 1.0
    model.vis.map.znear, model.vis.map.zfar = cfg.camera.near_m, cfg.camera.far_m
    cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)
    cam = mujoco.MjvCamera()
    cam.type, cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, cam_id
    renderer = mujoco.Renderer(model, height=cfg.camera.height, width=cfg.camera.width)
    renderer.enable_depth_rendering()
    try:
        for f in range(frames + 1):  # the first frame is not timed
            if f == 1:
                t0 = time.perf_counter()
            pos, xmat = opencv_to_mujoco(T[f % len(T)])
            data.cam_xpos[cam_id], data.cam_xmat[cam_id] = pos, xmat.ravel()
            renderer.update_scene(data, camera=cam)
            renderer.render()
        render_rate = frames / (time.perf_counter() - t0)
    finally:
        renderer.close()
    return render_rate, step_rate


def fuse_rates(cfg, records, rng, repeats: int = 3) -> tuple[float, float]:
    """(compiled, torch) fusion seconds per frame on one scene's rendered, noisy frames: the CPU
    fusion loop (``datagen.kernels``) and the torch array code it replaces (``DATAGEN_KERNELS=0``),
    alternated ``repeats`` times, the best of each."""
    import os

    from datagen.scene import camera_poses, drop_objects, render_frames
    from datagen.tsdf import TSDFVolume

    pool = [records[i] for i in rng.integers(0, len(records), size=cfg.scenes.object_counts[0])]
    drop = drop_objects(pool, rng, cfg.scenes, cfg.camera, timestep=cfg.scenes.timestep_s)
    Ts = camera_poses(cfg, rng)
    depths, K = render_frames(drop, cfg, Ts, rng)
    best = {"1": float("inf"), "0": float("inf")}
    before = os.environ.get("DATAGEN_KERNELS")
    try:
        for _ in range(repeats):
            for flag in best:
                os.environ["DATAGEN_KERNELS"] = flag
                vol = TSDFVolume.from_config(cfg.volume, "cpu")
                vol.integrate(depths[0], K, Ts[0])  # the first frame (a compile or cache load) untimed
                t0 = time.process_time()
                for d, T in zip(depths, Ts, strict=True):
                    vol.integrate(d, K, T)
                best[flag] = min(best[flag], (time.process_time() - t0) / len(depths))
    finally:
        if before is None:
            os.environ.pop("DATAGEN_KERNELS", None)
        else:
            os.environ["DATAGEN_KERNELS"] = before
    return best["1"], best["0"]


class PoseRecorder:
    """Records the poses every scene checker is asked (checker, T0, angles, width, the asked
    (pair, angle) mask), to time plain FCL on the same poses afterwards."""

    def __init__(self):
        from datagen.collision import HandCollisionChecker
        from datagen.collision.boxes import BoxChecker

        self.calls: list = []
        self.seconds = 0.0  # spent inside the checkers
        self.classes = (HandCollisionChecker, BoxChecker)
        self.saved = [c.grasp_collisions for c in self.classes]

    def __enter__(self):
        import numpy as np

        for cls, orig in zip(self.classes, self.saved, strict=True):

            def wrapped(checker, T0, angles, width, poses=None, orig=orig):
                ask = np.ones((len(T0), len(angles)), bool) if poses is None else np.asarray(poses, bool)
                self.calls.append((checker, np.asarray(T0), np.asarray(angles), np.asarray(width), ask.copy()))
                t0 = time.perf_counter()
                try:
                    return orig(checker, T0, angles, width, poses=poses)
                finally:
                    self.seconds += time.perf_counter() - t0

            cls.grasp_collisions = wrapped
        return self

    def __exit__(self, *exc):
        for cls, orig in zip(self.classes, self.saved, strict=True):
            cls.grasp_collisions = orig

    @property
    def poses(self) -> int:
        return int(sum(ask.sum() for *_, ask in self.calls))

    def fcl_rate(self, rng, sample: int = 3000) -> float:
        """Poses per second of plain per-pose FCL (``in_collision_fcl``) on a uniform sample of
        the asked poses."""
        import numpy as np

        from datagen.collision.items import rot_y

        if self.poses == 0:
            return float("nan")
        per_call = [np.flatnonzero(ask.ravel()) for *_, ask in self.calls]
        sizes = np.array([len(p) for p in per_call])
        pick = np.sort(rng.choice(sizes.sum(), size=min(sample, int(sizes.sum())), replace=False))
        call = np.searchsorted(np.cumsum(sizes), pick, side="right")
        start = np.concatenate([[0], np.cumsum(sizes)])[call]
        seconds = 0.0
        for c in np.unique(call):
            checker, T0, angles, width, _ = self.calls[c]
            flat = per_call[c][pick[call == c] - start[call == c]]
            n, a = flat // len(angles), flat % len(angles)
            T_hand = T0[n] @ rot_y(angles)[a] @ checker.gripper.T_grasp_hand
            fcl = checker.fcl if hasattr(checker, "fcl") else checker  # the walls' checker's FCL objects
            t0 = time.perf_counter()
            fcl.in_collision_fcl(T_hand, width[n])
            seconds += time.perf_counter() - t0
        return len(pick) / seconds


def read_rates(shard: Path) -> dict:
    import numpy as np

    from datagen.shards import ShardReader

    out = {}
    with ShardReader(shard) as r:
        keys = [(sid, v) for sid in r.scene_ids for v in range(len(r.file[sid]["volume/frames"]))]
        t0 = time.perf_counter()
        for sid, v in keys:
            t, w = r.read_volume(sid, v)
            np.asarray(t, dtype=np.float32)
        out["raw_read_s_per_volume"] = round((time.perf_counter() - t0) / len(keys), 4)
    try:
        from training.dataset import VolumePairDataset, index_shards
    except ImportError:
        return out
    index = index_shards([str(shard)])
    ds = VolumePairDataset(index, index.volumes, pairs_per_volume=512, positive_fraction=0.5, augment=True, seed=0)
    if len(ds):
        ds[0]
        t0 = time.perf_counter()
        reps = max(8, 2 * len(ds))
        for i in range(reps):
            ds[(1, i % len(ds))]
        out["dataset_volumes_per_s"] = round(reps / (time.perf_counter() - t0), 1)
        ds.close()
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--objects", type=int, default=10)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--volume", default="paper")
    ap.add_argument("--camera", default="default")
    ap.add_argument("--smoke", action="store_true", help="a tiny run through every code path (not a measurement)")
    ap.add_argument(
        "--own-check",
        action="store_true",
        help="label files made under other settings: each pair's own object checked again in the scene (the rule before)",
    )
    args = ap.parse_args(argv)
    extra = []
    if args.smoke:
        args.scenes, args.objects, args.frames, args.volume, args.camera = 1, 3, 2, "default", "small"
        extra = ["volume.keep_after=[1,2]"]

    import numpy as np
    import torch

    import datagen  # noqa: F401
    from datagen.__main__ import compose
    from datagen.stages import get_stage
    from datagen.stages.scenes import TIMERS, list_units, process
    from datagen.units import Unit, unit_rng
    from datagen.catalog import load_catalog
    from datagen.pairs import object_checker

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        base = ["objects=demo", f"out={tmp}", "executor=serial", "progress=false", *(["objects.count=3"] if args.smoke else [])]
        get_stage("meshes").run(compose(["stage=meshes", *base]))
        cfg = compose(
            [
                "stage=scenes",
                *base,
                f"volume={args.volume}",
                f"camera={args.camera}",
                f"camera.frames={args.frames}",
                f"scenes.object_counts=[{args.objects}]",
                f"scenes.num_scenes={args.scenes}",
                f"scenes.scenes_per_shard={args.scenes}",
                *extra,
            ]
        )
        records = load_catalog(Path(tmp) / "meshes" / "demo")
        rng = np.random.default_rng(0)
        make_labels(records, Path(tmp) / "labels" / "demo", rng, cfg, own_answer=not args.own_check)
        units = list_units(cfg, [r.id for r in records])
        # warm-up: one scene of another unit and every object's checker build what a worker
        # keeps between shards (the per-object and wall collision checkers, the GL context, the
        # label files read); reported apart
        warm = Unit(
            id="warmup", output=str(Path(tmp) / "warmup.h5"), payload={**units[0].payload, "count": 1, "first_scene": 10_000}
        )
        t0 = time.perf_counter()
        process(warm, cfg, unit_rng(cfg.seed, "scenes", warm.id))
        for rec in records:
            object_checker(cfg.gripper.model(), rec, cfg.analyze.collision_geometry, cfg.analyze.cover_spacing_m)
        warmup_s = time.perf_counter() - t0
        unit = units[0]
        with PoseRecorder() as poses:
            t0, c0 = time.perf_counter(), time.process_time()
            counts = process(unit, cfg, unit_rng(cfg.seed, "scenes", unit.id))
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        n = counts["scenes"]
        render_rate, step_rate = bare_render_rate(cfg, records, rng, args.frames)
        fuse_compiled, fuse_array = fuse_rates(cfg, records, rng)
        passes = add_rate(cfg.volume.shape)
        fcl_rate = poses.fcl_rate(rng, sample=300 if args.smoke else 3000)
        reads = read_rates(Path(unit.output))
    names = {"drop_s": "drop", "render_s": "render", "fuse_s": "fuse", "pairs_s": "transfer_collision", "write_s": "write"}
    split = {names[k]: round(counts[k] / n, 3) for k in TIMERS}
    per_scene = wall / n
    target = TARGET_S_PER_SCENE_3MM if cfg.volume.voxel_size_m < 0.0035 else TARGET_S_PER_SCENE_4MM
    frames_fused = args.frames * n
    poses_per_scene = poses.poses / n

    def limit(step: str, limit_s: float) -> dict:
        return {"s": split[step], "limit_s": round(limit_s, 4), "ratio": round(split[step] / limit_s, 2) if limit_s > 0 else None}

    out = {
        "benchmark": "scenes",
        "smoke": args.smoke,
        "setting": {
            "objects": args.objects,
            "frames": args.frames,
            "camera": f"{cfg.camera.width}x{cfg.camera.height}",
            "volume": list(cfg.volume.shape),
            "voxel_size_m": cfg.volume.voxel_size_m,
            "scenes": n,
            "threads": 1,
            "device": "cpu",
            # whose answer a pair's own object gets: the label file's (the analysis') or the scene's checker
            "own_object": "scene checker" if args.own_check else "label file",
        },
        "warmup_first_scene_s": round(warmup_s, 3),
        "s_per_scene": round(per_scene, 3),
        "cpu_s_per_scene": round(cpu / n, 3),  # this process's CPU time: less sensitive to a busy machine
        "split_s_per_scene": split,
        "other_s_per_scene": round(per_scene - sum(split.values()), 3),
        "target_s_per_scene": target,
        "cpu_vs_target": round(cpu / n / target, 3),
        "render_fps": round(frames_fused / counts["render_s"], 1),
        "bare_render_fps": round(render_rate, 1),
        "render_vs_bare": round((frames_fused / counts["render_s"]) / render_rate, 3),
        "fuse_ms_per_frame": round(1000 * counts["fuse_s"] / frames_fused, 2),
        "fuse_in_volume_add_passes": round((counts["fuse_s"] / frames_fused) * passes, 1),
        # the CPU fusion loop against the torch array code on the same frames (CPU seconds, best of 3)
        "fuse_compiled_ms_per_frame": round(1000 * fuse_compiled, 2),
        "fuse_array_code_ms_per_frame": round(1000 * fuse_array, 2),
        "fuse_array_code_vs_compiled": round(fuse_array / fuse_compiled, 2) if fuse_compiled > 0 else None,
        "drop_mj_steps_per_s": round(step_rate, 0),
        "limits": {
            "render": limit("render", args.frames / render_rate),
            "fuse": limit("fuse", args.frames / passes),
            "transfer_collision": limit("transfer_collision", poses_per_scene / fcl_rate),
        },
        "collision_checkers_s_per_scene": round(poses.seconds / n, 3),  # of transfer_collision: the checkers alone
        "poses_checked_per_scene": round(poses_per_scene, 1),
        "fcl_poses_per_s": round(fcl_rate, 1),
        "checker_poses_per_s": round(poses.poses / poses.seconds, 1) if poses.seconds else None,
        "pairs_per_scene": round(counts["pairs"] / n, 1),
        "pairs_positive_per_scene": round(counts["pairs_positive"] / n, 1),
        **reads,
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
