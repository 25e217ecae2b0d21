"""Tiny synthetic scene shards for the training tests and benchmark (the scenes stage's format).

Each scene holds two spheres and one box (rotated about z) with an exact analytic TSDF; its pairs
are antipodal pairs through the spheres and across opposite box faces (positive, kind 0),
non-antipodal pairs on one object (negative, kind 1) and contacts re-paired across two objects
(negative, kind 3). Volume 0 of a scene is noisier and observes a random three quarters of the
pairs; volume 1 observes all of them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from datagen.geometry import axis_angle_to_mat, make_transform


def _unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _perpendicular(rng, u):
    r = rng.normal(size=u.shape)
    r -= (r * u).sum(1, keepdims=True) * u
    return r / np.linalg.norm(r, axis=1, keepdims=True)


def sphere_pairs(rng, centre, radius, n):
    """(p1, p2, n1, n2, kind) world frame: n antipodal pairs and n pairs 45-120 degrees apart."""
    u = _unit(rng, n)
    pos = (centre + radius * u, centre - radius * u, u, -u)
    a = rng.uniform(np.radians(45), np.radians(120), size=(n, 1))
    u2 = np.cos(a) * u + np.sin(a) * _perpendicular(rng, u)
    neg = (centre + radius * u, centre + radius * u2, u, u2)
    return [np.concatenate(x) for x in zip(pos, neg, strict=False)] + [np.r_[np.zeros(n), np.ones(n)].astype(np.uint8)]


def box_pairs(rng, R, centre, half, n):
    """Pairs across opposite x or y faces (positive) and across adjacent x/y faces (negative)."""
    axis = rng.integers(0, 2, n)
    side = rng.choice([-1.0, 1.0], n)
    off = rng.uniform(-0.6, 0.6, size=(n, 3)) * half
    e = np.eye(3)[axis]
    q1 = off * (1 - e) + (side * half[axis])[:, None] * e
    q2 = off * (1 - e) - (side * half[axis])[:, None] * e
    m1, m2 = side[:, None] * e, -side[:, None] * e
    other = np.eye(3)[1 - axis]
    q3 = off * (1 - other) + (side * half[1 - axis])[:, None] * other
    m3 = side[:, None] * other
    w = lambda q: centre + q @ R.T  # noqa: E731
    return [np.concatenate(x) for x in ((w(q1), w(q1)), (w(q2), w(q3)), (m1 @ R.T, m1 @ R.T), (m2 @ R.T, m3 @ R.T))] + [
        np.r_[np.zeros(n), np.ones(n)].astype(np.uint8)
    ]


def make_scene(
    rng: np.random.Generator, shape=(32, 32, 24), voxel_size_m=0.01, truncation_m=0.03, pairs_per_object=24, volumes=2
) -> dict:
    """One synthetic scene as a dict of the shard's datasets (and 'origin', 'voxel_size_m', 'truncation_m')."""
    shape = tuple(int(s) for s in shape)
    ext = np.array(shape) * voxel_size_m
    origin = np.array([-ext[0] / 2, -ext[1] / 2, 0.0])
    slots = np.array([[-0.25, -0.2], [0.25, -0.15], [0.0, 0.25]]) * ext[:2]
    z = 0.45 * ext[2]
    centres = [np.r_[s + rng.uniform(-0.02, 0.02, 2) * ext[:2], z + rng.uniform(-0.05, 0.05) * ext[2]] for s in slots]
    radii = rng.uniform(0.025, 0.035, 2)
    half = np.r_[rng.uniform(0.02, 0.032, 2), 0.025]
    R = axis_angle_to_mat(np.array([0.0, 0.0, 1.0]), rng.uniform(0, np.pi / 2))

    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    x = origin + (idx + 0.5) * voxel_size_m
    sdf = np.minimum(np.linalg.norm(x - centres[0], axis=-1) - radii[0], np.linalg.norm(x - centres[1], axis=-1) - radii[1])
    q = np.abs((x - centres[2]) @ R) - half
    box = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
    sdf = np.minimum(sdf, box)
    clean = np.clip(sdf / truncation_m, -1, 1)
    noise = [0.05, 0.01]
    tsdf = np.stack([np.clip(clean + rng.normal(0, noise[v % 2], clean.shape), -1, 1) for v in range(volumes)])

    parts = [
        sphere_pairs(rng, centres[0], radii[0], pairs_per_object),
        sphere_pairs(rng, centres[1], radii[1], pairs_per_object),
        box_pairs(rng, R, centres[2], half, pairs_per_object),
    ]
    p1, p2, n1, n2, kind = (np.concatenate(x) for x in zip(*parts, strict=False))
    obj = np.repeat(np.arange(3), 2 * pairs_per_object).astype(np.int16)
    # re-paired negatives: the first contact of a positive pair on one object with the second
    # contact of a positive pair on the next object
    n_re = pairs_per_object // 2
    o = rng.integers(0, 3, n_re)
    i1 = o * 2 * pairs_per_object + rng.integers(0, pairs_per_object, n_re)
    i2 = (o + 1) % 3 * 2 * pairs_per_object + rng.integers(0, pairs_per_object, n_re)
    p1 = np.concatenate([p1, p1[i1]])
    n1 = np.concatenate([n1, n1[i1]])  # noqa: E702
    p2 = np.concatenate([p2, p2[i2]])
    n2 = np.concatenate([n2, n2[i2]])  # noqa: E702
    kind = np.concatenate([kind, np.full(n_re, 3, np.uint8)])
    obj = np.concatenate([obj, obj[i1]])
    m = len(kind)
    observed = np.ones((volumes, m), bool)
    observed[0] = rng.random(m) < 0.75
    T = np.stack([make_transform(np.eye(3), centres[0]), make_transform(np.eye(3), centres[1]), make_transform(R, centres[2])])
    return {
        "objects/id": np.array(["sphere_a", "sphere_b", "box"]),
        "objects/T_world_object": T,
        "volume/tsdf": tsdf.astype(np.float16),
        "volume/frames": np.linspace(6, 20, volumes).astype(np.int16),
        "pairs/p1": p1.astype(np.float32),
        "pairs/p2": p2.astype(np.float32),
        "pairs/n1": n1.astype(np.float32),
        "pairs/n2": n2.astype(np.float32),
        "pairs/object": obj,
        "pairs/label": (kind == 0).astype(np.uint8),
        "pairs/kind": kind,
        "pairs/quality": (kind == 0).astype(np.float32),
        "pairs/observed": observed,
        "origin": origin,
        "voxel_size_m": voxel_size_m,
        "truncation_m": truncation_m,
    }


def write_shard(path, scenes: dict, schema_version: int | None = None, config_hash: str = "fixture") -> Path:
    """Write ``{scene_id: make_scene(...)}`` as a scenes shard."""
    import h5py

    from datagen.schema import write_array, write_root_attrs

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        write_root_attrs(f, "scenes", config_hash)
        if schema_version is not None:
            f.attrs["schema_version"] = schema_version
        for sid, sc in scenes.items():
            g = f.create_group(sid)
            g.attrs.update(seed=0, object_set="fixture", num_objects=len(sc["objects/id"]))
            for k, v in sc.items():
                if "/" not in k:
                    continue
                if k == "objects/id":
                    g.create_dataset(k, data=v.astype(object), dtype=h5py.string_dtype())
                else:
                    write_array(g.require_group(k.split("/")[0]), k.split("/")[1], v)
            g["volume"].attrs.update(origin=sc["origin"], voxel_size_m=sc["voxel_size_m"], truncation_m=sc["truncation_m"])
    return path


def make_shards(folder, shards: int = 2, scenes_per_shard: int = 2, seed: int = 0, **scene_kw) -> Path:
    """A scenes folder ``folder`` with ``shards`` shard files; returns the folder."""
    folder = Path(folder)
    rng = np.random.default_rng(seed)
    k = 0
    for s in range(shards):
        scenes = {}
        for _ in range(scenes_per_shard):
            scenes[f"scene-{k:05d}"] = make_scene(rng, **scene_kw)
            k += 1
        write_shard(folder / f"shard-{s:05d}.h5", scenes)
    return folder


def tiny_train_args(data: Path, out: Path, *extra) -> list[str]:
    """The command line of the smallest `stage=train` run on ``data`` (one epoch of a tiny CPN)."""
    return [
        "stage=train",
        f"data={data}",
        f"out={out}",
        "train.epochs=1",
        "train.num_workers=0",
        "train.batch_volumes=2",
        "train.pairs_per_volume=16",
        "train.channels=[4,8]",
        "train.feature_scales=1",
        "train.head_hidden=[8]",
        "train.val_fraction=0",
        "executor=serial",
        "progress=false",
        *extra,
    ]


def indexed_shards(folder: Path, shards=2) -> Path:
    """Synthetic shards with their own count attributes and an index.json, as stage=scenes makes."""
    import h5py

    from datagen import shards as sh

    make_shards(folder, shards=shards, scenes_per_shard=2, volumes=2, shape=(16, 16, 12), pairs_per_object=8)
    names = sorted(p.name for p in folder.glob("*.h5"))
    for n in names:
        with h5py.File(folder / n, "r+") as f:
            c = sh.scene_counts(f)
            f.attrs.update(num_scenes=c["scenes"], num_volumes=c["volumes"], pairs_by_kind=json.dumps(c["pairs_by_kind"]))
    sh.write_index(folder, "fixture", "0" * 16, names)
    return folder
