"""Scene shards as a torch Dataset: one sample = one TSDF volume and a balanced draw of its pairs.

Reading. :func:`datagen.shards.checked_shards` chooses the files: exactly those ``index.json``
lists, each matching its recorded size and sha256 (every ``*.h5`` when there is no index).
:func:`index_shards` opens every shard once (``datagen.schema.check_file(f, "scenes")``
refuses an unknown ``schema_version``), refuses a scene that two files hold and a file whose
scene, volume or pair counts disagree with its index entry (``data_mismatch=warn``: a warning),
checks that all volumes share one grid shape and voxel size, and lists the volumes ``(shard, scene, v)`` with the number of positive and negative pairs
observed in each. Volumes with no observed pair at all are left out (counted in
``ShardIndex.empty_volumes``).

Sampling. A sample draws ``pairs_per_volume`` pairs among the pairs observed in its volume,
``round(positive_fraction * P)`` of them positive. Every available pair of a class is used once
before any is repeated; draws with replacement fill up a class that has too few. A volume with no
observed positive (or no negative) gives all ``P`` pairs from the class it has: it still teaches
that class, and the batch's other volumes usually supply the other. Each sample's random draws
(pairs and augmentation) come from ``SeedSequence(seed, spawn_key=(stream, epoch, index))``, so
they do not depend on the number of DataLoader workers, and a resumed run draws what the
uninterrupted run would have drawn.

Coordinates. Pair points are returned in grid coordinates ``w = (p - origin) / voxel_size_m``
(voxel (i,j,k) centre at (i+.5, j+.5, k+.5)), the CPN's input convention.

Augmentation (training only): an element of the symmetry group of the grid about z: a flip in x
then ``k`` quarter turns about z (the 8 elements of the dihedral group when X == Y, otherwise
``k`` in {0, 2}, which gives identity, x flip, y flip and their product). It is applied to the
volume and, consistently, to the pair points and normals.

Crops (``crop``, training on large volumes): a sample is an (cx, cy, cz) window of its volume,
centred on the midpoint of one observed pair (a positive when the volume has one) plus a uniform
offset of up to a quarter of the window per axis, moved inside the volume; pairs are drawn among
the observed pairs with both contacts inside the window, and their grid coordinates are shifted
by the window's corner. The network is fully convolutional, so it is applied to whole volumes
at evaluation; crops cut the cost of a training step by the ratio of the voxel counts.

Split. :func:`split_scenes` splits by scene (never by pair or volume): the sorted scene keys
are permuted by ``SeedSequence(seed, spawn_key=(split stream,))`` and the first
``round(val_fraction * n)`` (at least 1 when ``val_fraction > 0`` and there are 2 scenes or
more, at most ``n - 1``) are held out. :func:`split_train_val_test` first takes a test split
from its own stream (``round(test_fraction * n)``, at least 1 when ``test_fraction > 0`` and
there are 3 scenes or more) and splits the rest as above with the same number of validation
scenes as the whole set would give; with ``test_fraction = 0`` it equals :func:`split_scenes`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from datagen import logs
from datagen.schema import check_file
from datagen.shards import count_disagreements, mismatch_problem, scene_counts
from datagen.workunit import unit_rng

LOG = logs.get(__name__)  # the default of the ``log`` arguments below

_STREAM_SPLIT = 1
_STREAM_TRAIN = 2
_STREAM_VAL = 3
_STREAM_LOADER = 4
_STREAM_TEST = 5

_PAIR_DATASETS = ("pairs/p1", "pairs/p2", "pairs/n1", "pairs/n2", "pairs/label", "pairs/observed")


@dataclass(frozen=True)
class VolumeRecord:
    shard: str  # path of the shard file
    scene: str  # scene group name in the shard
    v: int  # volume index in the scene
    positives: int  # observed positive pairs in this volume
    negatives: int  # observed negative pairs in this volume

    @property
    def scene_key(self) -> str:
        return f"{Path(self.shard).name}/{self.scene}"


@dataclass
class ShardIndex:
    shards: list  # shard paths, sorted
    volumes: list  # [VolumeRecord]
    shape: tuple  # (X, Y, Z) of every volume
    voxel_size_m: float
    truncation_m: float
    origins: dict = field(default_factory=dict)  # scene key -> (3,) float64 origin, metres world
    shard_info: list = field(default_factory=list)  # [{name, bytes, config_hash, created, scenes}]
    empty_volumes: int = 0  # volumes without any observed pair (left out)

    @property
    def scene_keys(self) -> list:
        return sorted({r.scene_key for r in self.volumes})

    def select(self, scene_keys) -> list:
        keys = set(scene_keys)
        return [r for r in self.volumes if r.scene_key in keys]


def find_shards(data_dir) -> list:
    """Sorted scene shard paths (``*.h5``) in a scenes folder."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise FileNotFoundError(
            f"data: {data_dir} is not a folder of scene shards; run stage=scenes first "
            f"or pass data=DIR (a folder <out>/scenes/<set>)"
        )
    shards = sorted(p for p in data_dir.glob("*.h5") if not p.name.startswith("."))
    if not shards:
        raise FileNotFoundError(f"data: no scene shards (*.h5) in {data_dir}; run stage=scenes first")
    return shards


def _attr(g, name, path):
    if name not in g.attrs:
        raise ValueError(f"{path}: {g.name} has no attribute {name!r}")
    return g.attrs[name]


def index_shards(paths, expected: dict | None = None, mismatch: str = "refuse", log=LOG.info, gripper=None) -> ShardIndex:
    """Open every shard once: schema check, grid consistency, per-volume pair counts.

    ``expected``: index.json entries by file name; a file whose counts disagree is refused (or
    with ``mismatch="warn"`` logged). A scene held by two files is always refused, and so are
    shards of two grippers, or (with ``gripper``, a :class:`datagen.gripper.Gripper`) of
    another gripper than the run's."""
    import h5py

    from datagen.gripper import recorded_gripper, refuse_other_gripper

    volumes, origins, info = [], {}, []
    owner: dict = {}
    shape = voxel = trunc = None
    first = None
    first_gripper: tuple | None = None
    empty = 0
    for path in sorted(Path(p) for p in paths):
        with h5py.File(path, "r") as f:
            check_file(f, "scenes", path)
            made = recorded_gripper(f.attrs)
            if gripper is not None:
                refuse_other_gripper(path, f.attrs, gripper)
            if first_gripper is None:
                first_gripper = (path, made)
            elif made != first_gripper[1]:
                raise ValueError(
                    f"data: {first_gripper[0]} was made with gripper {first_gripper[1]!r} and {path} with {made!r}; "
                    f"one training run needs one gripper"
                )
            scenes = sorted(k for k in f if isinstance(f[k], h5py.Group))
            for sid in scenes:
                if sid in owner:
                    raise ValueError(
                        f"data: scene {sid} is in both {owner[sid]} and {path} (a copied shard?); "
                        f"one scene in two files would be both trained and validated on"
                    )
                owner[sid] = path
            entry = (expected or {}).get(path.name)
            if entry is not None:
                problems = count_disagreements(entry, scene_counts(f), "index.json")
                if problems:
                    mismatch_problem(f"{path}: " + "; ".join(problems), mismatch, log)
            info.append(
                {
                    "name": path.name,
                    "bytes": path.stat().st_size,
                    "config_hash": _str(f.attrs.get("config_hash", "")),
                    "created": _str(f.attrs.get("created", "")),
                    "scenes": len(scenes),
                }
            )
            for sid in scenes:
                g = f[sid]
                for name in ("volume/tsdf",) + _PAIR_DATASETS:
                    if name not in g:
                        raise ValueError(f"{path}: scene {sid} has no dataset {name!r} (not a scene shard?)")
                tsdf = g["volume/tsdf"]
                if tsdf.ndim != 4:
                    raise ValueError(f"{path}: {sid}/volume/tsdf has shape {tsdf.shape}, expected (V, X, Y, Z)")
                vg = g["volume"]
                s = tuple(int(n) for n in tsdf.shape[1:])
                vs = float(_attr(vg, "voxel_size_m", path))
                tr = float(_attr(vg, "truncation_m", path))
                origin = np.asarray(_attr(vg, "origin", path), dtype=np.float64).reshape(3)
                if shape is None:
                    shape, voxel, trunc, first = s, vs, tr, f"{path.name}/{sid}"
                elif s != shape or not math.isclose(vs, voxel, rel_tol=1e-6):
                    raise ValueError(
                        f"{path}: scene {sid} has a {s} volume of {vs * 1000:.3f} mm voxels but "
                        f"{first} has {shape} of {voxel * 1000:.3f} mm; one training run needs one grid"
                    )
                observed = g["pairs/observed"][()].astype(bool)
                label = g["pairs/label"][()].astype(bool)
                m = label.shape[0]
                if observed.shape != (tsdf.shape[0], m) or g["pairs/p1"].shape != (m, 3):
                    raise ValueError(
                        f"{path}: scene {sid}: pairs/observed {observed.shape}, pairs/label ({m},), "
                        f"pairs/p1 {g['pairs/p1'].shape} and volume/tsdf {tsdf.shape} disagree"
                    )
                key = f"{path.name}/{sid}"
                origins[key] = origin
                pos = (observed & label).sum(1)
                neg = (observed & ~label).sum(1)
                for v in range(tsdf.shape[0]):
                    if pos[v] + neg[v] == 0:
                        empty += 1
                        continue
                    volumes.append(VolumeRecord(str(path), sid, v, int(pos[v]), int(neg[v])))
    if shape is None:
        raise ValueError(f"data: the shards {[str(p) for p in paths]} hold no scenes")
    if not volumes:
        raise ValueError("data: no volume of the shards has an observed pair to train on")
    return ShardIndex([str(p) for p in sorted(Path(p) for p in paths)], volumes, shape, voxel, trunc, origins, info, empty)


def _str(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _split_count(fraction: float, n: int, at_least: int, leave: int) -> int:
    """round(fraction * n), at least 1 when fraction > 0 and n >= at_least, leaving ``leave`` keys."""
    if fraction <= 0 or n < at_least:
        return 0
    return min(max(int(round(fraction * n)), 1), n - leave)


def _take(keys: list, count: int, seed: int, stream: int) -> tuple[list, list]:
    """(taken, rest), both sorted: the first ``count`` keys of the seeded permutation of ``stream``."""
    order = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(stream,))).permutation(len(keys))
    return sorted(keys[i] for i in order[:count]), sorted(keys[i] for i in order[count:])


def split_scenes(scene_keys, val_fraction: float, seed: int):
    """(train keys, validation keys), by scene, deterministic from the seed (see module doc)."""
    keys = sorted(scene_keys)
    val, train = _take(keys, _split_count(val_fraction, len(keys), 2, 1), seed, _STREAM_SPLIT)
    return train, val


def split_train_val_test(scene_keys, val_fraction: float, test_fraction: float, seed: int):
    """(train, validation, test) scene keys (see module doc): the test split is never trained or
    selected on; the validation split selects the model."""
    keys = sorted(scene_keys)
    n = len(keys)
    n_test = _split_count(test_fraction, n, 3, 2)
    if n_test == 0:
        return (*split_scenes(keys, val_fraction, seed), [])
    test, rest = _take(keys, n_test, seed, _STREAM_TEST)
    n_val = int(round(val_fraction * n))
    train, val = split_scenes(rest, n_val / len(rest), seed) if n_val else (rest, [])
    return train, val, test


def first_scenes(train_keys, max_scenes: int, seed: int) -> list:
    """The first ``max_scenes`` of the training scenes in a seeded order (0: all of them), sorted.
    Nested: a smaller count takes a subset of a larger one's scenes (a learning curve's rows
    differ only in the scenes added). More scenes asked than there are is an error."""
    keys = sorted(train_keys)
    if not max_scenes:
        return keys
    if max_scenes > len(keys):
        raise ValueError(f"train.max_scenes={max_scenes}: the data has only {len(keys)} training scenes")
    order = unit_rng(seed, "train", "scene-order").permutation(len(keys))
    return sorted(keys[i] for i in order[:max_scenes])


def crop_window(rng: np.random.Generator, centre: np.ndarray, shape, crop) -> np.ndarray:
    """Integer corner (3,) of a ``crop`` window around grid point ``centre`` with a random offset of
    up to a quarter window per axis, inside a grid of ``shape`` (see module doc)."""
    crop = np.minimum(np.asarray(crop, dtype=np.int64), np.asarray(shape, dtype=np.int64))
    jitter = rng.uniform(-0.25, 0.25, 3) * crop
    lo = np.floor(np.asarray(centre, dtype=np.float64) + jitter - 0.5 * crop).astype(np.int64)
    return np.clip(lo, 0, np.asarray(shape, dtype=np.int64) - crop)


def inside_window(w: np.ndarray, lo: np.ndarray, crop, margin: float = 0.5) -> np.ndarray:
    """(N,) True where grid points ``w`` (N, 3) lie inside the window [lo, lo + crop) by ``margin``."""
    rel = w - lo
    return np.all((rel >= margin) & (rel <= np.asarray(crop) - margin), axis=-1)


# ------------------------------------------------------------------------------- augmentation
def augment_transform(rng: np.random.Generator, shape) -> tuple:
    """A random grid symmetry (quarter_turns, flip_x); odd turns only when X == Y."""
    turns = int(rng.integers(4)) if shape[0] == shape[1] else 2 * int(rng.integers(2))
    return turns, bool(rng.integers(2))


def apply_transform(tsdf: np.ndarray, points: list, vectors: list, turns: int, flip_x: bool):
    """Apply ``flip_x`` then ``turns`` quarter turns about +z (x -> y) to a grid and its geometry.

    tsdf (X, Y, Z); points: list of (N, 3) grid coordinates (voxel units, centre of voxel i at
    i + 0.5); vectors: list of (N, 3) directions (normals). Returns (tsdf', points', vectors')
    with ``tsdf'`` sampled at ``points'`` equal to ``tsdf`` sampled at ``points``."""
    points = [np.array(p, dtype=np.float32, copy=True) for p in points]
    vectors = [np.array(v, dtype=np.float32, copy=True) for v in vectors]
    if flip_x:
        tsdf = tsdf[::-1]
        for p in points:
            p[:, 0] = tsdf.shape[0] - p[:, 0]
        for v in vectors:
            v[:, 0] = -v[:, 0]
    for _ in range(turns % 4):
        # np.rot90 over (x, y): new[i, j] = old[j, Y - 1 - i]; continuous w' = (Y - w_y, w_x).
        ny = tsdf.shape[1]
        tsdf = np.rot90(tsdf, 1, axes=(0, 1))
        for p in points:
            p[:, 0], p[:, 1] = ny - p[:, 1], p[:, 0].copy()
        for v in vectors:
            v[:, 0], v[:, 1] = -v[:, 1], v[:, 0].copy()
    return np.ascontiguousarray(tsdf), points, vectors


# ------------------------------------------------------------------------------- the dataset
def draw_pairs(
    rng: np.random.Generator, positives: np.ndarray, negatives: np.ndarray, count: int, positive_fraction: float
) -> np.ndarray:
    """Indices (count,) of pairs: ``round(fraction * count)`` from ``positives`` and the rest from
    ``negatives``; each class uses all its pairs before repeating any (see module doc)."""
    if len(positives) == 0 and len(negatives) == 0:
        raise ValueError("no pairs to draw from")
    if len(positives) == 0:
        n_pos = 0
    elif len(negatives) == 0:
        n_pos = count
    else:
        n_pos = int(round(positive_fraction * count))
    return np.concatenate([_draw(rng, positives, n_pos), _draw(rng, negatives, count - n_pos)])


def _draw(rng, pool: np.ndarray, n: int) -> np.ndarray:
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if len(pool) >= n:
        return pool[rng.choice(len(pool), n, replace=False)]
    return np.concatenate([pool[rng.permutation(len(pool))], pool[rng.integers(0, len(pool), n - len(pool))]])


class VolumePairDataset(Dataset):
    """Samples of ``records`` (list of :class:`VolumeRecord`); ``dataset[(epoch, i)]`` or ``[i]``.

    Returns a dict: ``tsdf`` (1, X, Y, Z) float32 truncation units; ``w1``, ``w2`` (P, 3) float32
    grid coordinates of the contacts; ``n1``, ``n2`` (P, 3) float32 unit outward normals (in the
    augmented grid's axes); ``label`` (P,) float32 1 = positive; ``kind`` (P,) int64 the pair kind;
    ``index`` () int64 the sample index."""

    def __init__(
        self,
        index: ShardIndex,
        records: list,
        pairs_per_volume: int,
        positive_fraction: float,
        augment: bool,
        seed: int,
        stream: int = _STREAM_TRAIN,
        crop=None,
    ):
        self.index = index
        self.crop = tuple(int(c) for c in crop) if crop else None
        self.records = list(records)
        self.pairs_per_volume = int(pairs_per_volume)
        self.positive_fraction = float(positive_fraction)
        self.augment = bool(augment)
        self.seed = int(seed)
        self.stream = int(stream)
        self._files, self._pid = {}, None

    @classmethod
    def from_folder(
        cls,
        folder,
        split: str = "train",
        *,
        pairs_per_volume: int | None = None,
        positive_fraction: float | None = None,
        augment: bool | None = None,
        seed: int = 0,
        val_fraction: float | None = None,
        test_fraction: float | None = None,
        crop=None,
        mismatch: str = "refuse",
    ) -> VolumePairDataset:
        """The dataset of a scenes folder (``<out>/scenes/<set>``): the shards its ``index.json``
        lists, checked as ``stage=train`` checks them, split by scene as ``stage=train`` splits
        them with the same ``seed`` and fractions (defaults: ``train.*`` of the config).
        ``split``: ``train``, ``val``, ``test`` or ``all``; augmentation defaults to on for
        ``train`` only."""
        from datagen.shards import checked_shards
        from training.config import TrainConfig

        if split not in ("train", "val", "test", "all"):
            raise ValueError(f"split: must be train, val, test or all, got {split!r}")
        t = TrainConfig()
        paths, entries = checked_shards(folder, mismatch, log=lambda _msg: None)
        index = index_shards(paths or find_shards(folder), entries, mismatch, log=lambda _msg: None)
        vf = t.val_fraction if val_fraction is None else float(val_fraction)
        tf = t.test_fraction if test_fraction is None else float(test_fraction)
        train_keys, val_keys, test_keys = split_train_val_test(index.scene_keys, vf, tf, seed)
        keys = {"train": train_keys, "val": val_keys, "test": test_keys, "all": index.scene_keys}[split]
        stream = {"train": _STREAM_TRAIN, "val": _STREAM_VAL, "test": _STREAM_TEST, "all": _STREAM_VAL}[split]
        return cls(
            index,
            index.select(keys),
            t.pairs_per_volume if pairs_per_volume is None else pairs_per_volume,
            t.positive_fraction if positive_fraction is None else positive_fraction,
            (split == "train" and t.augment) if augment is None else augment,
            seed,
            stream,
            crop if crop is not None else (t.crop_voxels or None),
        )

    def volume(self, i: int):
        """Sample ``i``'s whole TSDF volume (not cropped, not augmented) as a read-only
        :class:`datagen.tsdf.TSDFVolume` in the world frame (the tray floor at z = 0)."""
        from datagen.tsdf import TSDFVolume

        rec = self.records[i]
        g = self._file(rec.shard)[rec.scene]
        return TSDFVolume.from_arrays(
            g["volume/tsdf"][rec.v],
            self.index.origins[rec.scene_key],
            self.index.voxel_size_m,
            self.index.truncation_m,
            floor_z=0.0,
        )

    def __len__(self) -> int:
        return len(self.records)

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_files"], state["_pid"] = {}, None  # h5py handles never cross processes
        return state

    def _file(self, path: str):
        import h5py

        if self._pid != os.getpid():
            self._files, self._pid = {}, os.getpid()
        f = self._files.get(path)
        if f is None:
            f = self._files[path] = h5py.File(path, "r")
        return f

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files = {}

    def rng(self, epoch: int, i: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(self.stream, int(epoch), int(i))))

    def __getitem__(self, key):
        epoch, i = key if isinstance(key, tuple) else (0, key)
        rec = self.records[i]
        rng = self.rng(epoch, i)
        g = self._file(rec.shard)[rec.scene]
        tsdf = g["volume/tsdf"][rec.v].astype(np.float32)
        observed = g["pairs/observed"][rec.v].astype(bool)
        label = g["pairs/label"][()].astype(bool)
        origin = self.index.origins[rec.scene_key]
        vs = self.index.voxel_size_m
        a1 = (g["pairs/p1"][()].astype(np.float64) - origin) / vs
        a2 = (g["pairs/p2"][()].astype(np.float64) - origin) / vs
        if self.crop is not None:
            pool = np.flatnonzero(observed & label)
            pool = pool if len(pool) else np.flatnonzero(observed)
            c = int(pool[rng.integers(len(pool))])
            crop = np.minimum(self.crop, tsdf.shape)
            lo = crop_window(rng, 0.5 * (a1[c] + a2[c]), tsdf.shape, crop)
            inside = inside_window(a1, lo, crop) & inside_window(a2, lo, crop)
            inside[c] = True
            observed = observed & inside
            tsdf = tsdf[lo[0] : lo[0] + crop[0], lo[1] : lo[1] + crop[1], lo[2] : lo[2] + crop[2]]
            a1, a2 = a1 - lo, a2 - lo
        idx = draw_pairs(
            rng,
            np.flatnonzero(observed & label),
            np.flatnonzero(observed & ~label),
            self.pairs_per_volume,
            self.positive_fraction,
        )
        w1, w2 = a1[idx], a2[idx]
        n1 = g["pairs/n1"][()][idx]
        n2 = g["pairs/n2"][()][idx]
        kind = g["pairs/kind"][()][idx].astype(np.int64) if "pairs/kind" in g else np.zeros(len(idx), np.int64)
        if self.augment:
            turns, flip = augment_transform(rng, tsdf.shape)
            tsdf, (w1, w2), (n1, n2) = apply_transform(tsdf, [w1, w2], [n1, n2], turns, flip)
        return {
            "tsdf": torch.from_numpy(np.ascontiguousarray(tsdf, dtype=np.float32))[None],
            "w1": torch.from_numpy(np.asarray(w1, dtype=np.float32)),
            "w2": torch.from_numpy(np.asarray(w2, dtype=np.float32)),
            "n1": torch.from_numpy(np.asarray(n1, dtype=np.float32)),
            "n2": torch.from_numpy(np.asarray(n2, dtype=np.float32)),
            "label": torch.from_numpy(label[idx].astype(np.float32)),
            "kind": torch.from_numpy(kind),
            "index": torch.tensor(i, dtype=torch.int64),
        }


class EpochSampler(Sampler):
    """Yields ``(epoch, index)`` keys, shuffled per epoch from the seed when ``shuffle``.

    Carrying the epoch in the key lets persistent DataLoader workers draw each epoch's pairs and
    augmentation without being re-created; call :meth:`set_epoch` before iterating."""

    def __init__(self, n: int, shuffle: bool, seed: int, fixed_epoch: int | None = None):
        self.n, self.shuffle, self.seed = int(n), bool(shuffle), int(seed)
        self.fixed_epoch = fixed_epoch
        self.epoch = 0
        self.skip = 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        """The epoch to draw next; ``skip``: leave out its first ``skip`` keys (an epoch resumed
        part way: the keys after them are the very keys the whole epoch would have given)."""
        if not 0 <= int(skip) <= self.n:
            raise ValueError(f"EpochSampler.set_epoch: skip must be in [0, {self.n}], got {skip}")
        self.epoch, self.skip = int(epoch), int(skip)

    def __len__(self) -> int:
        return self.n - self.skip

    def __iter__(self):
        e = self.epoch if self.fixed_epoch is None else self.fixed_epoch
        order = np.arange(self.n)
        if self.shuffle:
            order = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(_STREAM_LOADER, e))).permutation(self.n)
        return iter([(e, int(i)) for i in order[self.skip :]])


def _worker_init(worker_id: int) -> None:
    # Workers do h5py/numpy work; one intra-op thread each leaves the cores to the training step
    # (the thread policy of datagen.runtime: worker processes run single-threaded).
    torch.set_num_threads(1)


def make_loader(
    dataset: Dataset,
    batch_size: int,
    shuffle: bool,
    num_workers: int,
    seed: int,
    pin_memory: bool = False,
    fixed_epoch: int | None = None,
    collate=None,
) -> DataLoader:
    """A DataLoader over ``dataset`` with an :class:`EpochSampler` (``loader.sampler.set_epoch``);
    ``collate`` None is torch's default collate.

    Worker torch seeds derive from the global seed through the loader's generator."""
    sampler = EpochSampler(len(dataset), shuffle, seed, fixed_epoch)
    gen = torch.Generator()
    gen.manual_seed(int(np.random.SeedSequence(int(seed), spawn_key=(_STREAM_LOADER,)).generate_state(1)[0]))
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=num_workers,
        collate_fn=collate,
        worker_init_fn=_worker_init if num_workers else None,
        generator=gen,
        persistent_workers=num_workers > 0,
        pin_memory=pin_memory,
        prefetch_factor=2 if num_workers else None,
    )
