"""The file-format modules (datagen.formats): each format round-trips, the reader refuses a file
whose shapes or dtypes are off the schema with one line naming the file and dataset, and the
writer refuses data that does not follow the schema (writing nothing)."""

import h5py
import numpy as np
import pytest

from datagen.formats import DatasetError, analysis, check_arrays, labels, parse_shape, table
from datagen.schema import DATASETS, SchemaError, write_root_attrs

N, A = 70, 8  # N >= 64: the per-pair arrays are compressed, as in real files


def analysis_data(rng, n=N, a=A) -> dict:
    return {
        "p1": rng.random((n, 3)).astype(np.float32),
        "p2": rng.random((n, 3)).astype(np.float32),
        "n1": rng.random((n, 3)).astype(np.float32),
        "n2": rng.random((n, 3)).astype(np.float32),
        "width_m": rng.random(n).astype(np.float32),
        "antipodal": rng.random(n).astype(np.float32),
        "analytic_ok": rng.random(n) > 0.5,
        "approach_angles": np.linspace(0, np.pi, a, dtype=np.float32),
        "collision_free": rng.random((n, a)) > 0.3,
        "source": rng.integers(0, 2, n).astype(np.uint8),
    }


def label_data(rng, n=N, a=A) -> dict:
    trials = rng.integers(0, 5, (n, a)).astype(np.uint8)
    success = (trials * rng.random((n, a))).astype(np.uint8)
    q = np.where(trials.sum(1) > 0, success.sum(1) / np.maximum(trials.sum(1), 1), np.nan).astype(np.float32)
    return {
        **analysis_data(rng, n, a),
        "physics/trials": trials,
        "physics/success": success,
        "physics/invalid": np.zeros((n, a), np.uint8),
        "quality": q,
        "quality_best": q.copy(),
        "label": np.nan_to_num(q) >= 0.5,
        "tried": np.isfinite(q),
        "stratum": rng.integers(0, 4, n).astype(np.uint8),
    }


def test_shapes_of_the_schema_table_parse():
    assert parse_shape("(N,3)") == ("N", 3) and parse_shape("()") == () and parse_shape("(V,X,Y,Z)") == ("V", "X", "Y", "Z")
    for kind in DATASETS:
        for shape, _, _ in DATASETS[kind].values():
            assert all(isinstance(t, (int, str)) and t != "" for t in parse_shape(shape))
    assert set(table("labels")) == set(DATASETS["analysis"]) | set(DATASETS["labels"])


@pytest.mark.parametrize("fmt,make", [(analysis, analysis_data), (labels, label_data)])
def test_each_format_round_trips(tmp_path, fmt, make):
    data = make(np.random.default_rng(0))
    path = fmt.write(tmp_path / "obj.h5", data, {"config_hash": "abc", "object_id": "obj", "seed": 7})
    rec = fmt.read(path)
    assert set(rec.arrays) == set(data)
    for k, v in data.items():
        assert rec[k].dtype == v.dtype and rec[k].shape == v.shape, k
        np.testing.assert_array_equal(rec[k], v, err_msg=k)
    assert rec.attrs["kind"] == fmt.KIND and rec.attrs["config_hash"] == "abc" and rec.attrs["object_id"] == "obj"
    assert int(rec.attrs["seed"]) == 7 and int(rec.attrs["schema_version"]) >= 1
    with h5py.File(path) as f:  # compressed beyond a few elements, as schema.write_array does
        assert f["p1"].compression == "gzip" and f["p1"].shuffle
        assert f["approach_angles"].compression is None
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left
    sub = fmt.read(path, ("p1", "approach_angles"))
    assert set(sub.arrays) == {"p1", "approach_angles"}


def _raw_file(path, kind, data):
    with h5py.File(path, "w") as f:
        write_root_attrs(f, kind, "abc")
        for k, v in data.items():
            f[k] = v
    return path


@pytest.mark.parametrize("fmt,make", [(analysis, analysis_data), (labels, label_data)])
@pytest.mark.parametrize(
    "key,bad,says",
    [
        ("width_m", lambda v: v.astype(np.float64), "dtype float64"),
        ("p1", lambda v: v[:, :2], "shape (70, 2)"),
        ("collision_free", lambda v: v[:, :-1], "A = 7"),
        ("analytic_ok", lambda v: v.astype(np.uint8), "dtype uint8"),
    ],
)
def test_the_reader_refuses_a_wrong_shape_or_dtype_naming_file_and_dataset(tmp_path, fmt, make, key, bad, says):
    data = make(np.random.default_rng(1))
    data[key] = bad(data[key])
    path = _raw_file(tmp_path / "bad.h5", fmt.KIND, data)
    with pytest.raises(DatasetError) as e:
        fmt.read(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg and f"dataset {key}" in msg and says in msg, msg


def test_the_reader_names_a_missing_dataset_and_a_wrong_kind(tmp_path):
    data = label_data(np.random.default_rng(2))
    del data["physics/success"]
    path = _raw_file(tmp_path / "lab.h5", "labels", data)
    with pytest.raises(DatasetError, match=r"lab\.h5: missing dataset\(s\) \['physics/success'\]"):
        labels.read(path)
    with pytest.raises(SchemaError, match="file kind 'labels', expected 'analysis'"):
        analysis.read(path)


@pytest.mark.parametrize(
    "key,bad,says",
    [
        ("width_m", lambda v: v.astype(np.float64), "dtype float64"),
        ("n2", lambda v: v[:-1], "N = 69"),
        ("quality", lambda v: v[:, None], "shape (70, 1)"),
        ("physics/bogus", lambda v: np.zeros(3), "not part of the labels schema"),
    ],
)
def test_the_writer_refuses_data_off_the_schema_and_keeps_the_old_file(tmp_path, key, bad, says):
    rng = np.random.default_rng(3)
    path = labels.write(tmp_path / "obj.h5", label_data(rng), {"config_hash": "old"})
    data = label_data(rng)
    data[key] = bad(data.get(key, np.zeros(1)))
    with pytest.raises(DatasetError) as e:
        labels.write(path, data, {"config_hash": "new"})
    assert "\n" not in str(e.value) and str(path) in str(e.value) and says in str(e.value), str(e.value)
    assert labels.read(path).attrs["config_hash"] == "old"  # the file written before is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["obj.h5"]


def test_check_arrays_binds_each_symbol_once():
    sizes = check_arrays(
        "analysis",
        {
            "p1": np.zeros((5, 3), np.float32),
            "collision_free": np.zeros((5, 2), bool),
            "approach_angles": np.zeros(2, np.float32),
        },
        "x",
    )
    assert sizes == {"N": 5, "A": 2}
    with pytest.raises(DatasetError, match="x: dataset approach_angles has shape \\(3,\\): A = 3, but collision_free has A = 2"):
        check_arrays("analysis", {"collision_free": np.zeros((5, 2), bool), "approach_angles": np.zeros(3, np.float32)}, "x")


def test_verify_reports_a_dataset_off_the_schema(tmp_path):
    from datagen.stages.verify import _walk, schema_problems

    data = analysis_data(np.random.default_rng(4))
    data["source"] = data["source"].astype(np.int64)
    path = _raw_file(tmp_path / "a.h5", "analysis", data)
    with h5py.File(path) as f:
        problems = schema_problems(f, "analysis", _walk(f))
    assert problems == ["schema: dataset source has dtype int64, the schema says uint8"]


def test_a_shard_scene_off_the_schema_is_refused_on_writing_and_reading(tmp_path):
    from datagen.shards import ShardReader, write_shard

    scene = {
        "id": "scene-000000",
        "attrs": {"seed": 1},
        "arrays": {
            "objects/id": np.asarray(["a", "b"], dtype=object),
            "objects/scale": np.ones(2, np.float32),
            "pairs/p1": np.zeros((4, 3), np.float32),
            "pairs/object": np.zeros(4, np.int16),
        },
    }
    path = write_shard(tmp_path / "shard-00000.h5", [scene], "abc")
    with ShardReader(path) as r:
        back = r.read_scene("scene-000000")
    assert list(back["arrays"]["objects/id"]) == ["a", "b"] and back["arrays"]["pairs/p1"].dtype == np.float32
    bad = {**scene, "arrays": {**scene["arrays"], "pairs/object": np.zeros(5, np.int16)}}
    with pytest.raises(DatasetError, match="shard-00001.h5: scene scene-000000: dataset pairs/object has shape \\(5,\\): M = 5"):
        write_shard(tmp_path / "shard-00001.h5", [bad], "abc")
    assert not (tmp_path / "shard-00001.h5").exists()
    with h5py.File(path, "r+") as f:  # a reader of a file changed behind its back
        del f["scene-000000/objects/scale"]
        f["scene-000000/objects/scale"] = np.ones(2, np.float64)
    with (
        ShardReader(path) as r,
        pytest.raises(DatasetError, match=f"{path}: scene scene-000000: dataset objects/scale has dtype float64"),
    ):
        r.read_scene("scene-000000")
