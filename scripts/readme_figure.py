"""The README's picture: one scene of a dataset, its labelled pairs, and grasps detected on it.

    python scripts/readme_figure.py SCENES_DIR [--out docs/images/overview.png] [--method cpn]
                                   [--checkpoint PATH] [--grasps 3]

Three panels of the first scene of the first shard in ``SCENES_DIR`` (a ``stage=scenes`` set
folder): the first depth view as the camera saw it (stored noisy depth, or rendered again from
the recorded poses); the fused TSDF surface of its last kept volume with the observed contact
pairs (positive green, negative red); and the best ``--grasps`` grasps that ``--method`` detects
on that volume, drawn with the Franka hand's own meshes at the opening they command. ``cpn``
(the shipped checkpoint unless ``--checkpoint``) needs the checkpoint's voxel size; on another
volume the analytic ``antipodal`` method is used instead, and the title says which ran.
Prints one JSON line (the scene, the method, the grasps drawn, the output).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def hand_triangles(gripper, T_world_grasp: np.ndarray, width_m: float) -> np.ndarray:
    """(F, 3, 3) world triangles of the hand and both fingers at one grasp pose and opening."""
    import trimesh

    paths = gripper.mesh_paths("visual")
    hand = trimesh.load(paths["hand"], force="mesh")
    finger = trimesh.load(paths["finger"], force="mesh")
    T_world_hand = gripper.hand_poses(T_world_grasp)
    left, right = gripper.finger_transforms(width_m)
    tris = []
    for mesh, T in ((hand, T_world_hand), (finger, T_world_hand @ left), (finger, T_world_hand @ right)):
        v = mesh.vertices @ T[:3, :3].T + T[:3, 3]
        tris.append(v[mesh.faces])
    return np.concatenate(tris)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", type=Path, help="a stage=scenes set folder (its shards and index.json)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images" / "overview.png")
    ap.add_argument("--method", default="cpn", choices=["cpn", "cpn_antipodal", "antipodal"])
    ap.add_argument("--checkpoint", default=None, help="a CPN checkpoint (default: the shipped one)")
    ap.add_argument("--grasps", type=int, default=3, help="how many of the best grasps to draw")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from datagen.cli import compose
    from datagen.fileio import save_figure
    from datagen.shards import ShardReader, checked_shards
    from datagen.stages.preview import plot_surface, rerender_depth
    from datagen.tsdf import TSDFVolume
    from training.checkpoint import load_checkpoint
    from training.methods import default_checkpoint, make_detector

    shards, _ = checked_shards(a.scenes)
    if not shards:
        raise FileNotFoundError(f"{a.scenes}: no scene shards")
    with ShardReader(shards[0]) as r:
        sid = r.scene_ids[0]
        scene = r.read_scene(sid)
    arr, vol = scene["arrays"], scene["group_attrs"]["volume"]
    origin, vs, trunc = np.asarray(vol["origin"]), float(vol["voxel_size_m"]), float(vol["truncation_m"])
    v = len(arr["volume/frames"]) - 1
    tsdf, weight = arr["volume/tsdf"][v], arr["volume/weight"][v]

    method, checkpoint = a.method, None
    if method != "antipodal":
        checkpoint = a.checkpoint or default_checkpoint("cpn")
        trained = (load_checkpoint(checkpoint).get("volume") or {}).get("voxel_size_m") if checkpoint else None
        if not trained or abs(float(trained) - vs) > 1e-3 * vs:
            method, checkpoint = "antipodal", None  # the network reads only the voxel size it was trained at
    # the set's own output root and object set, so that a depth view can be rendered from its meshes
    out_root, set_name = a.scenes.resolve().parent.parent, a.scenes.resolve().name
    cfg = compose(
        [
            f"out={out_root}",
            f"objects.name={set_name}",
            f"volume.voxel_size_m={vs}",
            f"volume.truncation_m={trunc}",
            "progress=false",
        ]
    )
    volume = TSDFVolume.from_arrays(tsdf, origin, vs, trunc, weight=weight, floor_z=0.0)  # the tray floor
    grasps = make_detector(method, cfg, str(checkpoint) if checkpoint else None).detect(volume)
    shown = min(a.grasps, len(grasps))

    depth = arr["camera/depth"][0].astype(np.float32) if "camera/depth" in arr else rerender_depth(cfg, scene)
    obs = arr["pairs/observed"][v].astype(bool) if arr["pairs/p1"].size else np.zeros(0, bool)
    p1, p2, positive = arr["pairs/p1"][obs], arr["pairs/p2"][obs], arr["pairs/label"][obs].astype(bool)
    frames = int(arr["volume/frames"][v])

    fig = plt.figure(figsize=(16.5, 5.4), dpi=110)
    ax0 = fig.add_subplot(1, 3, 1)
    if depth is not None:
        ax0.imshow(np.ma.masked_where(~(depth > 0), depth), cmap="viridis")
    else:
        ax0.text(0.5, 0.5, "no depth stored and no meshes to render it from", ha="center", transform=ax0.transAxes)
    ax0.set_axis_off()
    ax0.set_title(f"a depth view of scene {sid} ({len(arr['camera/T_world_camera'])} views fused)", fontsize=10)
    ax1 = fig.add_subplot(1, 3, 2, projection="3d")
    plot_surface(ax1, tsdf, weight, origin, vs, p1, p2, positive, np.random.default_rng(a.seed))
    ax1.set_title(
        f"TSDF after {frames} views ({vs * 1000:.0f} mm voxels) and its labelled contact pairs:\n"
        f"{int(positive.sum())} held in MuJoCo (green), {int((~positive).sum())} not (red)",
        fontsize=10,
    )
    ax2 = fig.add_subplot(1, 3, 3, projection="3d")
    plot_surface(ax2, tsdf, weight, origin, vs, p1[:0], p2[:0], positive[:0], np.random.default_rng(a.seed))
    gripper = cfg.gripper.model()
    for i in range(shown):
        tri = hand_triangles(gripper, grasps.T_world_grasp[i], float(grasps.width_m[i]))
        colour = (0.15, 0.35, 0.9, 0.25) if i == 0 else (0.95, 0.6, 0.1, 0.18)
        ax2.add_collection3d(Poly3DCollection(tri, facecolors=colour, edgecolor="none"))
        ends = np.stack([grasps.p1[i], grasps.p2[i]])
        ax2.plot(*ends.T, color="limegreen", lw=2.5, zorder=10)
        ax2.scatter(*ends.T, color="limegreen", s=30, depthshade=False, zorder=10)
    label = {"cpn": "CPN (shipped checkpoint)", "cpn_antipodal": "CPN x antipodal", "antipodal": "TSDF antipodal score"}[method]
    ax2.set_title(
        f"the best {shown} grasps of {len(grasps)} detected by {label}\n(best in blue, with its two contacts)", fontsize=10
    )
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, a.out)
    print(
        json.dumps(
            {
                "scene": sid,
                "shard": shards[0].name,
                "method": method,
                "grasps_detected": len(grasps),
                "grasps_drawn": shown,
                "pairs_drawn": {"positive": int(positive.sum()), "negative": int((~positive).sum())},
                "out": str(a.out),
            }
        )
    )
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (FileNotFoundError, ValueError) as e:  # missing or bad data: one line
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
