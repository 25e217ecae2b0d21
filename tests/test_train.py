"""stage=train: the CPN, its shard dataset, the trainer and checkpoints (synthetic shards)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from datagen.__main__ import main
from datagen.config import TrainConfig
from datagen.schema import SchemaError
from tests.train_fixtures import make_scene, make_shards, tiny_train_args, write_shard
from training.checkpoint import load_checkpoint
from training.cpn import CPN, PRESETS, CPNParams, sample_grid, world_to_grid
from training.dataset import (
    VolumePairDataset,
    apply_transform,
    draw_pairs,
    find_shards,
    index_shards,
    make_loader,
    split_scenes,
    split_train_val_test,
)
from training.kinds import load_model
from training.metrics import average_precision, bce_loss, binary_metrics
from training.trainer import lr_at

SMALL = dict(channels=[8, 16, 32, 64], feature_scales=3)
TINY_CLI = [
    "train.channels=[4,8,16]",
    "train.feature_scales=2",
    "train.pairs_per_volume=32",
    "train.head_hidden=[16]",
    "progress=false",
]


@pytest.fixture(scope="module", autouse=True)
def stage_threads():
    """The stage's CPU thread count for this module (restored after): OpenMP threads spin-wait
    on each other when the cores are shared."""
    from datagen.runtime import cpu_threads, torch_threads

    with torch_threads(cpu_threads()):
        yield


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return make_shards(tmp_path_factory.mktemp("scenes") / "fixture", shards=2, scenes_per_shard=3, seed=1)


@pytest.fixture(scope="module")
def index(shards):
    return index_shards(find_shards(shards))


# ------------------------------------------------------------------ sampling the grid
def test_grid_coordinates_put_voxel_centres_at_index_plus_half():
    shape = (5, 6, 7)
    i, j, k = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    field = (0.3 * i - 0.2 * j + 0.1 * k + 0.05).astype(np.float32)
    vol = torch.from_numpy(field)[None, None]
    origin, vs = np.array([-0.1, 0.2, 0.05]), 0.004
    # world voxel centres -> exactly the voxel values
    centres = origin + (np.stack([i, j, k], -1).reshape(-1, 3) + 0.5) * vs
    w = world_to_grid(torch.tensor(centres), origin, vs).float()[None]
    got = sample_grid(vol, w, shape)[0, :, 0].numpy()
    np.testing.assert_allclose(got, field.reshape(-1), atol=1e-5)
    # inside the centres' hull trilinear interpolation of a linear field is exact
    rng = np.random.default_rng(0)
    w = rng.uniform(0.5, np.array(shape) - 0.5, size=(200, 3))
    expect = 0.3 * (w[:, 0] - 0.5) - 0.2 * (w[:, 1] - 0.5) + 0.1 * (w[:, 2] - 0.5) + 0.05
    got = sample_grid(vol, torch.tensor(w, dtype=torch.float32)[None], shape)[0, :, 0].numpy()
    np.testing.assert_allclose(got, expect, atol=1e-5)
    # a 2x pooled level covers the same extent: the same grid coordinates give the same values
    coarse = torch.nn.functional.avg_pool3d(torch.from_numpy(field[:4, :6, :6])[None, None], 2)
    w = rng.uniform(1.0, np.array([3.0, 5.0, 5.0]), size=(100, 3))
    expect = 0.3 * (w[:, 0] - 0.5) - 0.2 * (w[:, 1] - 0.5) + 0.1 * (w[:, 2] - 0.5) + 0.05
    got = sample_grid(coarse, torch.tensor(w, dtype=torch.float32)[None], (4, 6, 6))[0, :, 0].numpy()
    np.testing.assert_allclose(got, expect, atol=1e-5)


# ------------------------------------------------------------------ the model
def test_forward_has_the_documented_shapes():
    torch.manual_seed(0)
    p = CPNParams(channels=PRESETS["cpu"])
    model = CPN(p)
    x = torch.rand(2, 1, 30, 32, 22) * 2 - 1  # not a multiple of 16: padded inside
    w1, w2 = torch.rand(2, 10, 3) * 20, torch.rand(2, 10, 3) * 20
    assert model(x, w1, w2).shape == (2, 10)
    feats = model.features(x)
    assert feats["size"] == (32, 32, 32)
    assert [f.shape[1] for f in feats["scales"]] == [4, 8, 16, 32]
    assert [tuple(f.shape[2:]) for f in feats["scales"]] == [(32 // 2**l,) * 3 for l in range(4)]
    assert model.contact_features(feats, w1).shape == (2, 10, 60)
    paper = CPNParams(channels=PRESETS["paper"], pair_geometry=False)
    assert paper.contact_channels == 64 + 32 + 16 + 8
    head = CPN(paper).head
    assert [m.in_features for m in head if isinstance(m, torch.nn.Linear)] == [240, 128, 128]
    assert head[-1].out_features == 1
    assert CPNParams(channels=PRESETS["paper"]).head_inputs == 244


def test_pair_score_does_not_depend_on_the_contacts_order():
    torch.manual_seed(1)
    model = CPN(CPNParams(**SMALL, voxel_size_m=0.01)).eval()
    sc = make_scene(np.random.default_rng(3))
    x = torch.from_numpy(sc["volume/tsdf"][1].astype(np.float32))[None, None]
    w1 = torch.from_numpy((sc["pairs/p1"] - sc["origin"]) / sc["voxel_size_m"]).float()[None]
    w2 = torch.from_numpy((sc["pairs/p2"] - sc["origin"]) / sc["voxel_size_m"]).float()[None]
    with torch.no_grad():
        a, b = model(x, w1, w2), model(x, w2, w1)
    assert torch.equal(a, b)
    assert a.std() > 0  # not trivially constant
    score = model.pair_scorer(sc["volume/tsdf"][1], sc["origin"], sc["voxel_size_m"])
    s12, s21 = score(sc["pairs/p1"], sc["pairs/p2"]), score(sc["pairs/p2"], sc["pairs/p1"])
    assert s12.shape == (len(sc["pairs/p1"]),) and s12.dtype == np.float32
    np.testing.assert_array_equal(s12, s21)
    np.testing.assert_allclose(s12, torch.sigmoid(a[0]).numpy(), atol=1e-6)


def _batch(index, n=2, pairs=64):
    ds = VolumePairDataset(index, index.volumes[:n], pairs, 0.5, False, seed=0)
    return {k: torch.stack([ds[i][k] for i in range(n)]) for k in ("tsdf", "w1", "w2", "label")}


def test_one_optimisation_step_lowers_the_loss_on_a_fixed_batch(index):
    torch.manual_seed(0)
    model = CPN(CPNParams(**SMALL))
    b = _batch(index)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss0 = bce_loss(model(b["tsdf"], b["w1"], b["w2"]), b["label"])
    opt.zero_grad()
    loss0.backward()
    opt.step()
    with torch.no_grad():
        loss1 = bce_loss(model(b["tsdf"], b["w1"], b["w2"]), b["label"])
    assert loss1 < loss0


@pytest.mark.parametrize("geometry", [True, False], ids=["with-pair-geometry", "tsdf-features-only"])
def test_overfitting_two_volumes_reaches_near_perfect_accuracy(index, geometry):
    torch.manual_seed(0)
    model = CPN(CPNParams(**SMALL, pair_geometry=geometry))
    rec = [r for r in index.volumes if r.scene == index.volumes[0].scene][:2]
    ds = VolumePairDataset(index, rec, 96, 0.5, False, seed=0)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for step in range(50):
        b = [ds[(step, i)] for i in range(2)]
        b = {k: torch.stack([s[k] for s in b]) for k in ("tsdf", "w1", "w2", "label")}
        loss = bce_loss(model(b["tsdf"], b["w1"], b["w2"]), b["label"])
        opt.zero_grad()
        loss.backward()
        opt.step()
    # every observed pair of the two volumes
    import h5py

    model.eval()
    correct = total = 0
    with h5py.File(rec[0].shard) as f:
        g = f[rec[0].scene]
        for r in rec:
            obs = g["pairs/observed"][r.v]
            x = torch.from_numpy(g["volume/tsdf"][r.v].astype(np.float32))[None, None]
            origin = index.origins[r.scene_key]
            w = [torch.from_numpy((g[f"pairs/{p}"][()][obs] - origin) / index.voxel_size_m).float()[None] for p in ("p1", "p2")]
            with torch.no_grad():
                pred = model(x, *w)[0] > 0
            y = torch.from_numpy(g["pairs/label"][()][obs] > 0)
            correct += int((pred == y).sum())
            total += len(y)
    assert correct / total >= 0.97, f"accuracy {correct / total:.3f} after overfitting"


# ------------------------------------------------------------------ the dataset
@pytest.mark.parametrize("shape", [(6, 6, 4), (6, 8, 4)])
def test_augmentation_keeps_the_tsdf_at_the_contacts(shape):
    rng = np.random.default_rng(2)
    tsdf = rng.uniform(-1, 1, shape).astype(np.float32)
    pts = rng.uniform(0, np.array(shape), size=(50, 3)).astype(np.float32)
    pts2 = rng.uniform(0, np.array(shape), size=(50, 3)).astype(np.float32)
    nrm = rng.normal(size=(50, 3)).astype(np.float32)
    turns = range(4) if shape[0] == shape[1] else (0, 2)
    seen = set()
    for k in turns:
        for flip in (False, True):
            t2, (p, q), (n,) = apply_transform(tsdf, [pts, pts2], [nrm], k, flip)
            a = sample_grid(torch.from_numpy(tsdf)[None, None], torch.from_numpy(pts)[None], shape)
            b = sample_grid(torch.from_numpy(t2)[None, None], torch.from_numpy(p)[None], t2.shape)
            np.testing.assert_allclose(b.numpy(), a.numpy(), atol=1e-6)
            # an orthogonal map of the geometry: lengths and normal-to-chord angles are kept
            np.testing.assert_allclose(np.linalg.norm(q - p, axis=1), np.linalg.norm(pts2 - pts, axis=1), atol=1e-4)
            np.testing.assert_allclose(((q - p) * n).sum(1), ((pts2 - pts) * nrm).sum(1), atol=1e-4)
            seen.add(t2.tobytes())
    assert len(seen) == 2 * len(turns)  # all group elements differ


def test_dataset_augmentation_matches_the_original_sample(index):
    plain = VolumePairDataset(index, index.volumes, 40, 0.5, False, seed=5)
    aug = VolumePairDataset(index, index.volumes, 40, 0.5, True, seed=5)
    changed = 0
    for key in [(0, 0), (1, 1), (2, 2), (3, 3)]:
        a, b = plain[key], aug[key]
        assert torch.equal(a["label"], b["label"])
        for w in ("w1", "w2"):
            va = sample_grid(a["tsdf"][None], a[w][None], a["tsdf"].shape[1:])
            vb = sample_grid(b["tsdf"][None], b[w][None], b["tsdf"].shape[1:])
            torch.testing.assert_close(vb, va, atol=1e-6, rtol=0)
        changed += not torch.equal(a["tsdf"], b["tsdf"])
    assert changed >= 2


def test_balanced_draws_and_volumes_with_one_class():
    rng = np.random.default_rng(0)
    pos, neg = np.arange(0, 5), np.arange(100, 200)
    idx = draw_pairs(rng, pos, neg, 20, 0.5)
    assert (idx < 100).sum() == 10 and set(pos) <= set(idx.tolist())  # too few: all used, then repeated
    assert len(set(idx[idx >= 100].tolist())) == 10  # enough: no repeats
    assert (draw_pairs(rng, pos[:0], neg, 20, 0.5) >= 100).all()
    assert (draw_pairs(rng, pos, neg[:0], 20, 0.5) < 100).all()
    with pytest.raises(ValueError):
        draw_pairs(rng, pos[:0], neg[:0], 4, 0.5)


def test_samples_are_balanced_observed_and_reproducible(index):
    ds = VolumePairDataset(index, index.volumes, 50, 0.4, True, seed=3)
    s = ds[(2, 4)]
    assert s["tsdf"].shape == (1, 32, 32, 24) and s["tsdf"].dtype == torch.float32
    assert s["w1"].shape == (50, 3) and s["label"].shape == (50,)
    assert int(s["label"].sum()) == 20
    again = VolumePairDataset(index, index.volumes, 50, 0.4, True, seed=3)[(2, 4)]
    for k in s:
        assert torch.equal(s[k], again[k])
    assert not torch.equal(ds[(3, 4)]["w1"], s["w1"])  # another epoch, another draw


def test_split_is_by_scene_and_deterministic(index):
    keys = index.scene_keys
    assert len(keys) == 6
    train, val = split_scenes(keys, 0.34, seed=0)
    assert len(val) == 2 and not set(train) & set(val) and sorted(train + val) == keys
    assert split_scenes(keys, 0.34, seed=0) == (train, val)
    assert any(split_scenes(keys, 0.34, seed=s)[1] != val for s in range(1, 6))
    tr, va = index.select(train), index.select(val)
    assert len(tr) + len(va) == len(index.volumes)
    assert not {r.scene_key for r in tr} & {r.scene_key for r in va}
    assert split_scenes(keys, 0.0, 0)[1] == [] and split_scenes(keys[:1], 0.5, 0) == (keys[:1], [])


def test_test_split_is_disjoint_and_leaves_validation_as_before(index):
    keys = index.scene_keys
    assert split_train_val_test(keys, 0.34, 0.0, seed=0) == (*split_scenes(keys, 0.34, seed=0), [])
    train, val, test = split_train_val_test(keys, 0.34, 0.2, seed=0)
    assert len(test) == 1 and len(val) == 2 and len(train) == 3
    assert sorted(train + val + test) == keys and not (set(train) | set(val)) & set(test)
    assert split_train_val_test(keys, 0.34, 0.2, seed=0) == (train, val, test)
    # at most n - 2: one scene left to train on and one to validate
    tr, va, te = split_train_val_test(keys[:3], 0.34, 0.9, seed=0)
    assert len(tr) == 1 and len(va) == 1 and len(te) == 1


def test_max_scenes_takes_nested_subsets_of_the_training_scenes_and_leaves_validation_alone(shards, tmp_path):
    from training.dataset import first_scenes

    keys = [f"s{i:03d}" for i in range(50)]
    subsets = [first_scenes(keys, n, seed=3) for n in (5, 10, 25, 50)]
    assert [len(s) for s in subsets] == [5, 10, 25, 50] and subsets[-1] == keys
    assert all(set(a) <= set(b) for a, b in zip(subsets, subsets[1:], strict=False))  # nested
    assert first_scenes(keys, 10, seed=3) == subsets[1] and first_scenes(keys, 10, seed=4) != subsets[1]
    assert first_scenes(keys, 0, seed=3) == keys
    with pytest.raises(ValueError, match="train.max_scenes=51: the data has only 50 training scenes"):
        first_scenes(keys, 51, seed=3)
    # the trainer: the scenes it trained on recorded, the validation scenes those of the full run
    runs = {}
    for n in (0, 2):
        args = tiny_train_args(shards, tmp_path, f"train.name=n{n}", "train.val_fraction=0.34", f"train.max_scenes={n}")
        assert main(args) == 0
        runs[n] = json.loads((tmp_path / "train" / f"n{n}" / "data.json").read_text())
    assert len(runs[2]["train_scenes"]) == 2 and set(runs[2]["train_scenes"]) < set(runs[0]["train_scenes"])
    assert runs[2]["val_scenes"] == runs[0]["val_scenes"]


def test_crops_hold_their_pairs_and_are_reproducible(index):
    crop = VolumePairDataset(index, index.volumes, 40, 0.5, True, seed=5, crop=(16, 16, 16))
    firsts = set()
    for key in [(0, 0), (1, 1), (2, 2), (3, 3), (4, 4)]:
        s = crop[key]
        assert s["tsdf"].shape == (1, 16, 16, 16) and s["w1"].shape == (40, 3)
        for w in ("w1", "w2"):
            assert bool(((s[w] >= 0.5) & (s[w] <= 15.5)).all())  # every drawn pair inside the window
        assert int(s["label"].sum()) > 0  # centred on a positive: positives in view
        firsts.add(tuple(np.round(s["w1"][0].numpy(), 3)))
    assert len(firsts) > 1
    again = VolumePairDataset(index, index.volumes, 40, 0.5, True, seed=5, crop=(16, 16, 16))[(2, 2)]
    for k in again:
        assert torch.equal(again[k], crop[(2, 2)][k])


def test_crop_without_augmentation_is_a_window_of_the_volume(index):
    import h5py

    ds = VolumePairDataset(index, index.volumes, 40, 0.5, False, seed=7, crop=(16, 20, 16))
    rec = index.volumes[1]
    with h5py.File(rec.shard, "r") as f:
        whole = f[rec.scene]["volume/tsdf"][rec.v].astype(np.float32)
    s = ds[(0, 1)]
    c = s["tsdf"][0].numpy()
    windows = np.lib.stride_tricks.sliding_window_view(whole, c.shape)
    hits = np.argwhere(np.all(windows == c, axis=(3, 4, 5)))
    assert len(hits) >= 1
    lo = hits[0].astype(np.float32)
    vw = sample_grid(torch.from_numpy(whole)[None, None], (s["w1"] + torch.from_numpy(lo))[None], whole.shape)
    vc = sample_grid(s["tsdf"][None], s["w1"][None], c.shape)
    torch.testing.assert_close(vc, vw, atol=1e-6, rtol=0)


def test_loader_workers_give_the_same_batches_as_the_main_process(index):
    ds = VolumePairDataset(index, index.volumes, 16, 0.5, True, seed=0)
    out = []
    for workers in (0, 2):
        loader = make_loader(ds, 2, True, workers, seed=0)
        loader.sampler.set_epoch(1)
        out.append([b for b in loader])
    assert len(out[0]) == len(out[1]) == 6
    for a, b in zip(*out, strict=False):
        for k in a:
            assert torch.equal(a[k], b[k])


def test_dataset_refuses_an_unknown_schema_version(tmp_path, capsys):
    sc = make_scene(np.random.default_rng(0))
    write_shard(tmp_path / "scenes" / "shard-00000.h5", {"scene-00000": sc}, schema_version=99)
    with pytest.raises(SchemaError, match="schema_version 99"):
        index_shards(find_shards(tmp_path / "scenes"))
    assert main(["stage=train", f"data={tmp_path / 'scenes'}", f"out={tmp_path}", *TINY_CLI]) == 1
    assert "schema_version 99" in capsys.readouterr().err


def test_missing_data_is_one_clear_error(tmp_path, capsys):
    assert main(["stage=train", f"out={tmp_path}", *TINY_CLI]) == 1
    assert "run stage=scenes first" in capsys.readouterr().err


# ------------------------------------------------------------------ trainer pieces
def test_average_precision_against_hand_computed_values():
    assert average_precision([0.9, 0.8, 0.7, 0.6], [1, 0, 1, 0]) == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    assert average_precision([0.5, 0.5], [1, 0]) == pytest.approx(0.5)  # a tie is one threshold
    assert average_precision([0.1, 0.9, 0.3], [0, 1, 1]) == pytest.approx(1.0)
    assert average_precision([0.2, 0.4], [0, 0]) is None
    m = binary_metrics(np.array([0.9, 0.6, 0.4, 0.1]), np.array([1, 0, 1, 0]))
    assert m["accuracy"] == 0.5 and m["precision"] == 0.5 and m["recall"] == 0.5
    assert m["positive_rate"] == 0.5 and m["label_positive_rate"] == 0.5


def test_class_weighted_bce_weighs_both_classes_equally():
    logits = torch.tensor([2.0, -1.0, 0.5, 0.3])
    labels = torch.tensor([1.0, 0.0, 0.0, 0.0])
    lw = bce_loss(logits, labels, class_weighted=True)
    per = torch.nn.functional.binary_cross_entropy_with_logits(logits, labels, reduction="none")
    assert lw.item() == pytest.approx(0.5 * per[0].item() + 0.5 * per[1:].mean().item(), rel=1e-6)
    assert bce_loss(logits, labels).item() == pytest.approx(per.mean().item(), rel=1e-6)


def test_learning_rate_schedules():
    t = TrainConfig(epochs=5, lr=1e-3, lr_final_fraction=0.1)
    assert lr_at(0, t) == pytest.approx(1e-3) and lr_at(4, t) == pytest.approx(1e-4)
    assert all(lr_at(e, t) > lr_at(e + 1, t) for e in range(4))
    t = TrainConfig(epochs=6, lr=1e-3, schedule="step")
    assert [lr_at(e, t) for e in range(6)] == pytest.approx([1e-3, 1e-3, 1e-4, 1e-4, 1e-5, 1e-5])
    assert lr_at(3, TrainConfig(schedule="constant", lr=2e-4)) == 2e-4


# ------------------------------------------------------------------ the stage end to end
def test_stage_end_to_end_writes_checkpoints_metrics_and_curve(shards, tmp_path):
    args = [
        "stage=train",
        f"data={shards}",
        f"out={tmp_path}",
        "train.epochs=1",
        "train.num_workers=2",
        "train.batch_volumes=3",
        *TINY_CLI,
    ]
    assert main(args) == 0
    run = tmp_path / "train" / "cpn"
    for name in (
        "checkpoints/last.pt",
        "checkpoints/best.pt",
        "checkpoints/epoch-0001.pt",
        "metrics.jsonl",
        "config.json",
        "data.json",
        "manifest.jsonl",
    ):
        assert (run / name).is_file(), name
    assert (run / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 1
    for k in (
        "train_loss",
        "val_loss",
        "val_accuracy",
        "val_precision",
        "val_recall",
        "val_ap",
        "val_positive_rate",
        "seconds",
        "lr",
        "val_natural_accuracy",
        "val_natural_prevalence",
    ):
        assert k in rows[0] and rows[0][k] is not None and math.isfinite(rows[0][k]), k
    # every observed validation pair once: the natural prevalence, below the balanced 50 %
    assert 0 < rows[0]["val_natural_prevalence"] < 0.5
    data = json.loads((run / "data.json").read_text())
    assert not set(data["train_scenes"]) & set(data["val_scenes"]) and len(data["shards"]) == 2
    assert len(data["shards"][0]["sha256"]) == 64
    model, meta = load_model(run / "checkpoints" / "best.pt", "cpu")
    assert not model.training and meta["epoch"] == 1 and meta["volume"]["shape"] == [32, 32, 24]
    assert meta["volume"]["voxel_size_m"] == pytest.approx(0.01)
    # a second run with the same settings has nothing left to do
    assert main(args) == 0
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 1


def test_stage_reports_natural_figures_on_a_test_split_it_never_trained_on(shards, tmp_path):
    args = [
        "stage=train",
        f"data={shards}",
        f"out={tmp_path}",
        "train.epochs=1",
        "train.num_workers=0",
        "train.val_fraction=0.34",
        "train.test_fraction=0.2",
        "train.crop_voxels=[16,16,16]",
        *TINY_CLI,
    ]
    assert main(args) == 0
    run = tmp_path / "train" / "cpn"
    data = json.loads((run / "data.json").read_text())
    test = set(data["test_scenes"])
    assert len(test) == 1 and not test & (set(data["train_scenes"]) | set(data["val_scenes"]))
    rep = json.loads((run / "test_metrics.json").read_text())
    assert rep["split"] == "test" and rep["scenes"] == 1 and rep["volumes"] == data["test_volumes"] > 0
    assert 0 < rep["prevalence"] < 0.5 and rep["pairs"] > rep["positives"] > 0
    lo, hi = rep["accuracy"]["ci95"]
    assert 0 <= lo <= rep["accuracy"]["rate"] <= hi <= 1 and rep["accuracy"]["n"] == rep["pairs"]
    assert set(rep["by_kind"]) >= {"positive"}


def test_checkpoint_round_trips_and_resume_continues_from_the_saved_epoch(shards, tmp_path):
    base = ["stage=train", f"data={shards}", "train.num_workers=0", "train.keep_checkpoints=0", *TINY_CLI]
    assert main(base + [f"out={tmp_path / 'a'}", "train.epochs=2"]) == 0
    assert main(base + [f"out={tmp_path / 'b'}", "train.epochs=1", "train.schedule=constant"]) == 0
    ckpt_b1 = tmp_path / "b" / "train" / "cpn" / "checkpoints" / "last.pt"
    raw = torch.load(ckpt_b1, weights_only=True)  # plain tensors and dicts only
    assert raw["epoch"] == 1 and raw["schema_version"] == 1 and "optimizer_state" in raw
    assert raw["config"]["train"]["epochs"] == 1 and raw["model_params"]["channels"] == [4, 8, 16]
    # round trip: the loaded model gives the saved model's scores
    model, _ = load_model(ckpt_b1, "cpu")
    state = load_checkpoint(ckpt_b1)["model_state"]
    for k, v in model.state_dict().items():
        assert torch.equal(v, state[k]), k
    # resume b to 2 epochs: the same weights as a's uninterrupted 2 epochs (same lr per epoch:
    # b's first epoch ran at lr, like a's cosine epoch 0)
    assert main(base + [f"out={tmp_path / 'b'}", "train.epochs=2"]) == 0
    a = load_checkpoint(tmp_path / "a" / "train" / "cpn" / "checkpoints" / "last.pt")
    b = load_checkpoint(tmp_path / "b" / "train" / "cpn" / "checkpoints" / "last.pt")
    assert a["epoch"] == b["epoch"] == 2 and [h["epoch"] for h in b["history"]] == [1, 2]
    for k in a["model_state"]:
        torch.testing.assert_close(b["model_state"][k], a["model_state"][k], rtol=1e-5, atol=1e-6)
    assert (tmp_path / "b" / "train" / "cpn" / "checkpoints" / "epoch-0001.pt").is_file()
    lines = (tmp_path / "b" / "train" / "cpn" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(l)["epoch"] for l in lines] == [1, 2]


def test_resume_refuses_a_different_model(shards, tmp_path, capsys):
    base = ["stage=train", f"data={shards}", f"out={tmp_path}", "train.epochs=1", "train.num_workers=0", *TINY_CLI]
    assert main(base) == 0
    assert main(base + ["train.epochs=2", "train.head_hidden=[8]"]) == 1
    assert "train.resume" in capsys.readouterr().err
    assert main(base + ["train.epochs=1", "train.head_hidden=[8]", "train.resume=false"]) == 0


def test_resume_refuses_a_data_folder_that_has_grown_since_the_run_began(shards, tmp_path, capsys):
    """A scenes folder written into after a training began (a data run extending it) would change
    the split under the half-trained model: the resume stops with the shards named, nothing of the
    run is touched, and resumes once the folder holds the run's shards again."""
    import shutil

    data = tmp_path / "scenes"
    data.mkdir()
    for f in sorted(shards.glob("*.h5")):
        shutil.copy(f, data / f.name)
    base = ["stage=train", f"data={data}", f"out={tmp_path / 'out'}", "train.num_workers=0", *TINY_CLI]
    assert main(base + ["train.epochs=1"]) == 0
    run = tmp_path / "out" / "train" / "cpn"
    recorded = (run / "data.json").read_text()
    extra = make_shards(tmp_path / "extra", shards=3, scenes_per_shard=3, seed=7) / "shard-00002.h5"  # scenes 6-8
    shutil.copy(extra, data / "shard-00002.h5")
    capsys.readouterr()
    assert main(base + ["train.epochs=2"]) == 1
    err = capsys.readouterr().err
    assert "the data changed since this run began (2 shards then, 3 now; new or changed: shard-00002.h5" in err
    assert (run / "data.json").read_text() == recorded
    assert [json.loads(line)["epoch"] for line in (run / "metrics.jsonl").read_text().splitlines()] == [1]
    (data / "shard-00002.h5").unlink()
    assert main(base + ["train.epochs=2"]) == 0
    assert [json.loads(line)["epoch"] for line in (run / "metrics.jsonl").read_text().splitlines()] == [1, 2]


def test_stop_when_stalled_ends_the_training_after_patience_epochs_without_a_better_validation_ap(
    shards, tmp_path, monkeypatch, capsys
):
    import training.trainer as trainer

    aps = iter([0.50, 0.60, 0.55, 0.58, 0.70, 0.71])  # the validation AP of successive epochs
    real = trainer.binary_metrics
    calls = {"n": 0}

    def metrics(p, y):
        out = real(p, y)
        calls["n"] += 1
        if calls["n"] % 2 == 0:  # each epoch: the training batches' figures, then the validation's
            out["ap"] = next(aps)
        return out

    monkeypatch.setattr(trainer, "binary_metrics", metrics)
    base = ["stage=train", f"data={shards}", f"out={tmp_path}", "train.epochs=6", "train.num_workers=0", *TINY_CLI]
    assert main(base + ["train.stop_when_stalled=true", "train.patience=2"]) == 0
    rows = [json.loads(line) for line in (tmp_path / "train" / "cpn" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4] and [r["val_ap"] for r in rows] == [0.50, 0.60, 0.55, 0.58]
    assert "no better validation AP for 2 epochs (train.patience; best epoch 2" in capsys.readouterr().out
    assert load_checkpoint(tmp_path / "train" / "cpn" / "checkpoints" / "best.pt")["epoch"] == 2
    # run again: it has stopped, and stays stopped (no further epoch)
    assert main(base + ["train.stop_when_stalled=true", "train.patience=2"]) == 0
    assert len((tmp_path / "train" / "cpn" / "metrics.jsonl").read_text().splitlines()) == 4
    # off (the default): the same run goes on to train.epochs
    aps = iter([0.50, 0.60, 0.55, 0.58, 0.70, 0.71])
    calls["n"] = 0
    assert main(base + [f"out={tmp_path / 'plain'}"]) == 0
    rows = [json.loads(line) for line in (tmp_path / "plain" / "train" / "cpn" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4, 5, 6]


def test_time_budget_stops_at_an_epoch_boundary_and_the_next_run_continues(shards, tmp_path):
    base = [
        "stage=train",
        f"data={shards}",
        f"out={tmp_path}",
        "train.epochs=3",
        "train.num_workers=0",
        "train.val_fraction=0",
        *TINY_CLI,
    ]
    assert main(base + ["train.max_minutes=0.000001"]) == 0
    metrics = tmp_path / "train" / "cpn" / "metrics.jsonl"
    rows = [json.loads(l) for l in metrics.read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1] and "val_loss" not in rows[0]  # no validation scenes
    assert main(base) == 0
    assert [json.loads(l)["epoch"] for l in metrics.read_text().splitlines()] == [1, 2, 3]
    # without validation the best checkpoint follows the training loss
    best = load_checkpoint(tmp_path / "train" / "cpn" / "checkpoints" / "best.pt")
    assert "optimizer_state" not in best and best["best"]["val_ap"] is None


def test_an_epoch_cut_part_way_resumes_after_its_saved_batch_with_the_weights_of_an_uncut_run(shards, tmp_path, monkeypatch):
    """train.save_minutes: the epoch in progress is saved (checkpoints/partial.pt) every so
    often; a run killed after a save continues from that batch (the loader yields the batches
    after it, the model, optimiser and random state as they were) and ends with the weights, the
    losses and the metrics of a run never cut; the partial file goes once its epoch is in last.pt."""
    import training.trainer as trainer

    base = ["stage=train", f"data={shards}", "train.num_workers=0", "train.epochs=2", "train.batch_volumes=1", *TINY_CLI]
    assert main(base + [f"out={tmp_path / 'a'}"]) == 0
    run_b = tmp_path / "b" / "train" / "cpn"
    partial = run_b / "checkpoints" / "partial.pt"

    class Cut(Exception):
        pass

    real_save, saves = trainer.save_checkpoint, []

    def save_then_cut(path, payload):
        out = real_save(path, payload)
        if "partial" in payload:
            saves.append(payload["partial"]["batches"])
            if payload["epoch"] == 1 and payload["partial"]["batches"] == 2:
                raise Cut  # killed right after the save in epoch 2
        return out

    monkeypatch.setattr(trainer, "save_checkpoint", save_then_cut)
    # 1e-9 minutes: a save after every batch
    with pytest.raises(Cut):
        trainer.train(_cfg(base + [f"out={tmp_path / 'b'}", "train.save_minutes=1e-9"]), shards, run_b)
    monkeypatch.setattr(trainer, "save_checkpoint", real_save)
    K = saves.index(1, 1)  # the first epoch's batches, each saved, then two of the second's
    assert K > 2 and saves == [*range(1, K + 1), 1, 2] and partial.is_file()
    cut = load_checkpoint(partial)
    assert cut["epoch"] == 1 and cut["partial"]["batches"] == 2 and len(cut["partial"]["losses"]) == 2
    logs = []
    summary = trainer.train(_cfg(base + [f"out={tmp_path / 'b'}"]), shards, run_b, log=logs.append)
    assert any("resuming epoch 2 after batch 2" in line for line in logs), logs
    assert summary["epochs_done"] == 2 and summary["epochs_run"] == 1 and not partial.exists()
    a = load_checkpoint(tmp_path / "a" / "train" / "cpn" / "checkpoints" / "last.pt")
    b = load_checkpoint(run_b / "checkpoints" / "last.pt")
    for k in a["model_state"]:
        torch.testing.assert_close(b["model_state"][k], a["model_state"][k], rtol=0, atol=0)
    for ra, rb in zip(a["history"], b["history"], strict=True):
        for key in ("train_loss", "train_ap", "train_accuracy", "val_loss", "val_ap"):
            assert ra.get(key) == rb.get(key), key
    # a partial file of another batch size is not resumed from
    real_save(partial, {**cut, "epoch": 2})
    logs.clear()
    trainer.train(
        _cfg(base + [f"out={tmp_path / 'b'}", "train.epochs=3", "train.batch_volumes=2"]), shards, run_b, log=logs.append
    )
    assert any("not resumed from, removed" in line for line in logs), logs
    assert not partial.exists()


def _cfg(args):
    """The resolved config of a command line (as ``python -m datagen`` composes it)."""
    from datagen.__main__ import compose

    return compose(args)
