"""stage=preview: PNG previews of scene shards (matplotlib, Agg backend).

Per scene (the first ``scenes.preview_scenes`` of the shards in ``data=`` or the set's scenes
folder), three images in ``<out>/preview/<set>/``:

* ``<scene>_depth.png``: the first depth frame (stored ``camera/depth`` when the shard has it,
  otherwise rendered again, noise-free, from the recorded object poses and camera);
* ``<scene>_tsdf.png``: the last kept volume, a horizontal slice just above the tray floor and
  a vertical slice through the tray centre (unobserved voxels grey);
* ``<scene>_surface.png``: the fused surface of the last volume (marching cubes on observed
  voxels) with the pairs observed in it, positives green and negatives red.

Per imported object that ``stage=meshes`` changed (converted, bodies joined, holes filled, or
decimated), ``<object>_watertight.png``: the object's mesh (grey) with the input file's surface
over it (red), in 3-D and in a section through the centre, titled with what was done and the
distances. These need only the object set, not scenes.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from datagen.catalog import load_catalog
from datagen.fileio import save_figure
from datagen.paths import meshes_dir, scenes_dir, stage_dir
from datagen.render import DepthCamera
from datagen.runner import Summary, save_resolved_config
from datagen.scene import scene_xml
from datagen.shards import ShardReader
from datagen.tsdf import surface_mesh
from datagen.workunit import unit_rng

STAGE = "preview"  # feeds the preview's random choice (datagen.workunit.unit_rng): never renamed

MAX_PAIRS_DRAWN = 150  # per class, so the segments stay readable
MAX_FACES_DRAWN = 60000  # marching cubes step grows until the surface has fewer faces


def _shard_paths(cfg) -> list[Path]:
    src = Path(cfg.data) if cfg.data else scenes_dir(cfg)
    if src.is_file():
        return [src]
    paths = sorted(src.glob("shard-*.h5"))
    if not paths:
        raise FileNotFoundError(
            f"no scene shards in {src}: run `python -m datagen stage=scenes` first or pass data=FOLDER_OR_SHARD"
        )
    return paths


def rerender_depth(cfg, scene: dict, frame: int = 0) -> np.ndarray | None:
    """Noise-free depth (H,W) of a recorded scene from its camera ``frame``; None without meshes."""
    import mujoco

    a = scene["arrays"]
    try:
        by_id = {r.id: r for r in load_catalog(meshes_dir(cfg))}
    except FileNotFoundError:
        return None
    ids = [str(i) for i in a["objects/id"]]
    if any(i not in by_id for i in ids):
        return None
    K = a["camera/K"]
    W, H = int(round(2 * K[0, 2])), int(round(2 * K[1, 2]))
    fov = float(np.rad2deg(2 * np.arctan(0.5 * H / K[1, 1])))
    records = [by_id[i] for i in ids]
    model = mujoco.MjModel.from_xml_string(scene_xml(records, a["objects/T_world_object"], cfg.scenes.tray_size_m, fov, (W, H)))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with DepthCamera(model, W, H, cfg.camera.near_m, cfg.camera.far_m) as cam:
        return cam.render(data, a["camera/T_world_camera"][frame])


def draw_depth(path: Path, depth: np.ndarray, title: str) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 5.0), dpi=100)
    shown = np.ma.masked_where(~(depth > 0), depth)
    im = ax.imshow(shown, cmap="viridis")
    ax.set_title(title, fontsize=9)
    ax.set_axis_off()
    fig.colorbar(im, ax=ax, fraction=0.035, label="depth (m); blank = no return")
    fig.tight_layout()
    save_figure(fig, path)


def draw_tsdf(path: Path, tsdf: np.ndarray, weight: np.ndarray, origin, voxel_size_m: float, title: str) -> None:
    import matplotlib.pyplot as plt

    X, Y, Z = tsdf.shape
    k = int(np.clip(np.floor((0.01 - origin[2]) / voxel_size_m), 0, Z - 1))  # 1 cm above the floor
    j = Y // 2
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), dpi=100, gridspec_kw={"width_ratios": [1.0, X / max(Y, 1) * 1.0]})
    cmap = plt.get_cmap("RdBu").with_extremes(bad="0.75")
    ext_xy = [origin[0], origin[0] + X * voxel_size_m, origin[1], origin[1] + Y * voxel_size_m]
    ext_xz = [origin[0], origin[0] + X * voxel_size_m, origin[2], origin[2] + Z * voxel_size_m]
    sl = np.ma.masked_where(weight[:, :, k] == 0, tsdf[:, :, k].astype(np.float32)).T
    im = axes[0].imshow(sl, origin="lower", extent=ext_xy, cmap=cmap, vmin=-1, vmax=1)
    axes[0].set_title(f"z = {origin[2] + (k + 0.5) * voxel_size_m:.3f} m", fontsize=9)
    axes[0].set_xlabel("x (m)"), axes[0].set_ylabel("y (m)")
    sl = np.ma.masked_where(weight[:, j, :] == 0, tsdf[:, j, :].astype(np.float32)).T
    axes[1].imshow(sl, origin="lower", extent=ext_xz, cmap=cmap, vmin=-1, vmax=1, aspect="equal")
    axes[1].set_title(f"y = {origin[1] + (j + 0.5) * voxel_size_m:.3f} m", fontsize=9)
    axes[1].set_xlabel("x (m)"), axes[1].set_ylabel("z (m)")
    fig.colorbar(im, ax=axes, fraction=0.025, label="tsdf (truncation units; >0 free, <0 inside; grey unobserved)")
    fig.suptitle(title, fontsize=10)
    save_figure(fig, path)


def plot_surface(
    ax, tsdf, weight, origin, voxel_size_m, p1, p2, positive, rng: np.random.Generator, pair_alpha: float = 1.0
) -> None:
    """The fused surface of one volume (marching cubes on observed voxels, translucent) on a 3-D
    axis, with pairs as segments: positives green over negatives red, at most
    :data:`MAX_PAIRS_DRAWN` of each; the tray's extent as the axis limits."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    step = 1
    while True:
        verts, faces, normals = surface_mesh(tsdf, weight, origin, voxel_size_m, step=step)
        if len(faces) <= MAX_FACES_DRAWN or step >= 4:
            break
        step += 1
    if len(faces):
        tri = verts[faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        light = np.array([0.3, -0.4, 0.87])
        shade = 0.35 + 0.6 * np.abs(n @ light)
        # translucent, so the pairs (whose segments run through the objects) stay visible
        rgba = np.stack([shade * 0.9] * 3 + [np.full_like(shade, 0.5)], 1)
        ax.add_collection3d(Poly3DCollection(tri, facecolors=rgba, edgecolor="none"))
    # negatives first, positives drawn over them; at most MAX_PAIRS_DRAWN of each
    for mask, colour, lw in ((~positive, "red", 1.0), (positive, "limegreen", 2.0)):
        idx = np.flatnonzero(mask)
        if len(idx) > MAX_PAIRS_DRAWN:
            idx = np.sort(rng.choice(idx, MAX_PAIRS_DRAWN, replace=False))
        if len(idx):
            seg = np.stack([p1[idx], p2[idx]], 1)
            ax.add_collection3d(Line3DCollection(seg, colors=colour, linewidths=lw, alpha=pair_alpha))
            ax.scatter(*np.concatenate([p1[idx], p2[idx]]).T, color=colour, s=6, depthshade=False, alpha=pair_alpha)
    X, Y, Z = tsdf.shape
    lo = np.asarray(origin)
    hi = lo + np.array([X, Y, Z]) * voxel_size_m
    ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], lo[2] + max(hi[0] - lo[0], hi[1] - lo[1]) * 0.5)
    ax.set_box_aspect((hi[0] - lo[0], hi[1] - lo[1], max(hi[0] - lo[0], hi[1] - lo[1]) * 0.5))
    ax.view_init(elev=50, azim=-60)
    ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_zlabel("z (m)")


def draw_surface(path: Path, tsdf, weight, origin, voxel_size_m, p1, p2, positive, title: str, rng: np.random.Generator) -> None:
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(8, 7), dpi=100)
    ax = fig.add_subplot(projection="3d")
    plot_surface(ax, tsdf, weight, origin, voxel_size_m, p1, p2, positive, rng)
    ax.set_title(
        title + f"\n{int(positive.sum())} positive (green), {int((~positive).sum())} negative (red) "
        f"observed pairs (at most {MAX_PAIRS_DRAWN} of each drawn)",
        fontsize=9,
    )
    fig.tight_layout()
    save_figure(fig, path)


def draw_watertight(path: Path, rec) -> bool:
    """The object's mesh with the input file's surface over it (object frame); False when the
    source file cannot be read any more."""
    import matplotlib.pyplot as plt
    import trimesh
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from meshes import folder

    try:
        pieces = folder.load(rec.source)
    except (folder.BadFile, OSError):
        return False
    src = trimesh.util.concatenate(pieces) if len(pieces) > 1 else pieces[0]
    src.apply_scale(rec.scale)
    src.apply_translation(rec.offset_m)
    out = rec.load_mesh()
    fig = plt.figure(figsize=(11, 5.2), dpi=100)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    for m, face, edge in ((out, (0.6, 0.6, 0.6, 0.35), "none"), (src, (1, 0, 0, 0.0), (0.85, 0.1, 0.1, 0.5))):
        tri = m.triangles[:: max(1, len(m.faces) // 6000)]  # a subset keeps the drawing fast
        ax.add_collection3d(Poly3DCollection(tri, facecolors=face, edgecolors=edge, linewidths=0.3))
    lo, hi = out.bounds.min(), out.bounds.max()
    ax.set_xlim(lo, hi), ax.set_ylim(lo, hi), ax.set_zlim(lo, hi)
    ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_zlabel("z (m)")
    ax2 = fig.add_subplot(1, 2, 2)
    y = 1e-4 * float(np.max(out.extents))  # just off the centre: a plane through vertices cuts badly
    for m, colour, style in ((out, "0.45", "-"), (src, "red", "--")):
        sec = m.section(plane_origin=[0, y, 0], plane_normal=[0, 1, 0])
        for line in [] if sec is None else sec.discrete:
            ax2.plot(line[:, 0], line[:, 2], color=colour, lw=1.2, ls=style)
    ax2.set_aspect("equal")
    ax2.set_xlabel("x (m)"), ax2.set_ylabel("z (m)")
    ax2.set_title("section y = 0: object (grey), input file (red, dashed)", fontsize=9)
    w = rec.watertight
    what = w.get("method", "none")
    if what == "convert":
        what += (
            f" at resolution {w['resolution']}: Hausdorff {w['hausdorff_m'] * 1000:.2f} mm "
            f"({100 * w['hausdorff_share']:.1f} % of the size), mean {w['mean_distance_m'] * 1000:.2f} mm"
        )
    if "decimated_to" in w:
        what += f"; decimated {w['input_faces']} -> {w['decimated_to']} faces"
    fig.suptitle(f"{rec.id}: {what}", fontsize=9)
    save_figure(fig, path)
    return True


def preview_objects(cfg, out_dir: Path) -> list[Path]:
    """``<object>_watertight.png`` for every object of the set whose mesh import changed it."""

    try:
        records = load_catalog(meshes_dir(cfg))
    except FileNotFoundError:
        return []
    written = []
    for rec in records:
        w = rec.watertight
        if w and (w.get("method", "none") != "none" or "decimated_to" in w):
            p = out_dir / f"{rec.id}_watertight.png"
            if draw_watertight(p, rec):
                written.append(p)
    return written


def preview_scene(cfg, scene: dict, out_dir: Path, rng: np.random.Generator) -> list[Path]:
    a = scene["arrays"]
    vol = scene["group_attrs"]["volume"]
    origin, vs = np.asarray(vol["origin"]), float(vol["voxel_size_m"])
    sid = scene["id"]
    written = []
    depth = a["camera/depth"][0].astype(np.float32) if "camera/depth" in a else rerender_depth(cfg, scene)
    if depth is not None:
        p = out_dir / f"{sid}_depth.png"
        note = "" if "camera/depth" in a else " (re-rendered, noise-free)"
        draw_depth(p, depth, f"{sid}: frame 0 of {len(a['camera/T_world_camera'])}{note}")
        written.append(p)
    v = len(a["volume/frames"]) - 1
    tsdf, weight = a["volume/tsdf"][v], a["volume/weight"][v]
    frames = int(a["volume/frames"][v])
    p = out_dir / f"{sid}_tsdf.png"
    draw_tsdf(p, tsdf, weight, origin, vs, f"{sid}: TSDF after {frames} frames, {tsdf.shape} voxels of {vs * 1000:.0f} mm")
    written.append(p)
    obs = a["pairs/observed"][v].astype(bool) if a["pairs/p1"].size else np.zeros(0, bool)
    p = out_dir / f"{sid}_surface.png"
    draw_surface(
        p,
        tsdf,
        weight,
        origin,
        vs,
        a["pairs/p1"][obs],
        a["pairs/p2"][obs],
        a["pairs/label"][obs].astype(bool),
        f"{sid}: fused surface after {frames} frames",
        rng,
    )
    written.append(p)
    return written


def run(cfg) -> Summary:
    import matplotlib

    matplotlib.use("Agg")

    t0 = time.perf_counter()
    out_dir = stage_dir(cfg, "preview")
    out_dir.mkdir(parents=True, exist_ok=True)
    save_resolved_config(cfg, out_dir, STAGE)  # config.json (and run.json) like every stage
    summary = Summary(stage="preview", out_dir=str(out_dir))

    rng = unit_rng(cfg.seed, STAGE, cfg.objects.name)
    written = preview_objects(cfg, out_dir)
    summary.counts["objects"] = len(written)
    try:
        shards = _shard_paths(cfg)
    except FileNotFoundError:
        if not written:
            raise
        shards = []  # an object set without scenes yet: its mesh previews only
    left = cfg.scenes.preview_scenes
    for path in shards:
        with ShardReader(path) as r:
            for sid in r.scene_ids:
                if left <= 0:
                    break
                written += preview_scene(cfg, r.read_scene(sid), out_dir, rng)
                left -= 1
                summary.total += 1
                summary.ok += 1
        if left <= 0:
            break
    summary.counts["png"] = len(written)
    summary.seconds = time.perf_counter() - t0
    summary.extra["files"] = [str(p) for p in written]
    return summary
