"""The data-scaling curve: the CPN trained on nested subsets of one scene set, each judged the same way.

    .venv/bin/python scripts/data_scaling.py DATA OUT [--sizes 500,1000,2000,4000,8000] [--name scale]
        [--train KEY=VALUE ...] [--eval KEY=VALUE ...] [--markdown]

``DATA`` is a finished scene set (``OUT/scenes/<set>``, e.g. the paper's recipe). For every size
``n`` (scenes of the recipe, its validation and test scenes included) one training run
``OUT/train/<name>-<n>`` on the first ``n x (1 - val - test)`` of the set's training scenes in
one seeded order (``train.max_scenes``: every smaller subset inside every larger one), with the
same validation and test scenes (the split of the whole set) and the same recipe for every size
(default: the shipped CPN's, 48^3 crops, 5 % validation and 10 % test scenes, 5 epochs, so every
size gets the same training per volume; ``--train`` adds or replaces ``train.*`` overrides).
Each run is then judged on what none of them trained on:

* the set's test scenes: AP and accuracy at the data's natural prevalence, with counts
  (``test_metrics.json``, the trainer's);
* the held-out eval: the same seeded scenes for every size (default: the README's 40 procedural
  scenes at 20 objects, single grasp; ``--eval`` adds or replaces overrides), AS, CFR and GSR with
  counts and 95 % intervals (``OUT/eval/<name>-<n>/results.json``).

A size of every scene the set was made with (its ``index.json``) is the whole set, also where a
scene without an observed pair leaves the trainer one scene fewer to index.

Every step is a ``python -m datagen`` process, as a user runs it, and resumes: rerun the same
command after an interruption and the finished runs are reused. The runs must have trained on
the same shards (the set must not grow between them; checked). Writes
``OUT/scaling/<name>.json`` (every size's figures) and ``OUT/scaling/<name>.png`` (test AP and
the eval's rates against the scenes, with their intervals) and prints the JSON on one line.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# the shipped CPN's recipe (checkpoints/cpn-default.json), less its 45-minute cap: the same
# epochs for every size
TRAIN = {
    "train.crop_voxels": "[48,48,48]",
    "train.val_fraction": "0.05",
    "train.test_fraction": "0.1",
    "train.epochs": "5",
    "train.max_minutes": "0",
}
# the README's held-out table: 40 seeded procedural scenes at 20 objects, single grasp
EVAL = {
    "objects": "procedural",
    "eval.methods": "[cpn]",
    "eval.protocols": "[single_grasp]",
    "eval.scenes": "40",
    "eval.object_counts": "[20]",
}


def overrides(pairs: list[str], defaults: dict, flag: str) -> dict:
    out = dict(defaults)
    for p in pairs:
        key, sep, value = p.partition("=")
        if not sep or not key:
            raise SystemExit(f"data_scaling: {flag} {p!r}: expected KEY=VALUE")
        out[key] = value
    return out


def run(cmd: list[str], what: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "datagen", *cmd], cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"data_scaling: {what} failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")


def set_split(data: Path, val: float, test: float, seed: int) -> tuple[int, int]:
    """(scenes in the set, of them training scenes under the trainer's split of the whole set)."""
    from training.dataset import find_shards, index_shards, split_train_val_test

    keys = index_shards(find_shards(data), log=lambda *a: None).scene_keys
    return len(keys), len(split_train_val_test(keys, val, test, seed)[0])


def scenes_made(data: Path, trainable: int) -> int:
    """The scenes the set was made with (its ``index.json``), at least the ``trainable`` ones the
    trainer indexes (a scene none of whose volumes has an observed pair is not one of those)."""
    try:
        index = json.loads((data / "index.json").read_text())
        return max(trainable, sum(int(s.get("scenes", 0)) for s in index.get("shards", [])))
    except (OSError, ValueError, TypeError, AttributeError):
        return trainable


def training_scenes(size: int, total: int, train_total: int) -> int:
    """``train.max_scenes`` for a recipe of ``size`` scenes of a set of ``total`` (``train_total`` of
    them training scenes): its share of the training scenes (0 for the whole set: all of them)."""
    if size >= total:
        return 0
    return max(1, round(size * train_total / total))


def single_grasp(results: dict, method: str, level: str) -> dict:
    agg = (results.get("single_grasp") or {}).get(method, {}).get(level)
    if agg is None:
        return {}
    iv = agg["intervals"]
    return {
        "scenes": agg["scenes"],
        "no_grasp": agg["no_grasp"],
        "AS": {k: iv["AS"][k] for k in ("mean", "n", "ci95")},
        **{m: {k: iv[m][k] for k in ("rate", "k", "n", "ci95")} for m in ("CFR", "GSR", "GSR_scenes")},
    }


def plot(rows: list[dict], path: Path) -> None:
    """Test AP and accuracy (left), the eval's AS, CFR and GSR with their 95 % intervals (right),
    against the scenes of the recipe."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))

    def line(ax, get, label):
        pts = [(r["scenes"], get(r)) for r in rows]
        pts = [(x, v) for x, v in pts if v and v.get("mean", v.get("rate")) is not None]  # a rate of 0 grasps: no point
        if not pts:
            return
        xs = [x for x, _ in pts]
        mid = [v["mean"] if "mean" in v else v["rate"] for _, v in pts]
        if all(v.get("ci95") and None not in v["ci95"] for _, v in pts):
            err = [
                [m - v["ci95"][0] for m, (_, v) in zip(mid, pts, strict=True)],
                [v["ci95"][1] - m for m, (_, v) in zip(mid, pts, strict=True)],
            ]
            ax.errorbar(xs, mid, yerr=err, marker="o", capsize=3, label=label)
        else:
            ax.plot(xs, mid, marker="o", label=label)

    line(a, lambda r: r["test"] and {"rate": r["test"]["ap"]}, "test AP (natural prevalence)")
    line(a, lambda r: r["test"] and r["test"].get("accuracy"), "test accuracy")
    a.set_title("pair classification, the set's test scenes")
    for m, label in (("AS", "AS"), ("CFR", "CFR"), ("GSR", "GSR"), ("GSR_scenes", "targets lifted per scene")):
        line(b, lambda r, m=m: r["eval"].get(m), label)
    b.set_title("held-out eval (95 % intervals)")
    for ax in (a, b):
        ax.set_xscale("log")
        ax.set_xlabel("scenes in the recipe")
        ax.set_ylim(0, 1.05)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, help="a finished scene set (OUT/scenes/<set>)")
    ap.add_argument("out", type=Path, help="output root (its train/, eval/ and scaling/)")
    ap.add_argument("--sizes", default="500,1000,2000,4000,8000", help="scenes of the recipe, comma separated")
    ap.add_argument("--name", default="scale")
    ap.add_argument("--train", action="append", default=[], metavar="KEY=VALUE", help="a training override (repeatable)")
    ap.add_argument("--eval", action="append", default=[], metavar="KEY=VALUE", help="an eval override (repeatable)")
    ap.add_argument("--method", default="cpn", help="the eval method whose figures are read")
    ap.add_argument("--markdown", action="store_true", help="also print the table on stderr")
    a = ap.parse_args(argv)
    try:
        sizes = sorted({int(s) for s in a.sizes.split(",") if s.strip()})
    except ValueError:
        print(f"error: --sizes {a.sizes!r}: expected whole numbers, comma separated", file=sys.stderr)
        return 2
    if not sizes or sizes[0] < 1:
        print(f"error: --sizes {a.sizes!r}: expected positive scene counts", file=sys.stderr)
        return 2
    if not a.data.is_dir():
        print(f"error: {a.data} does not exist: expected a scene set (OUT/scenes/<set>)", file=sys.stderr)
        return 2
    train = overrides(a.train, TRAIN, "--train")
    ev = overrides(a.eval, EVAL, "--eval")
    val, test = float(train["train.val_fraction"]), float(train["train.test_fraction"])
    if test <= 0:
        print("error: train.test_fraction must be > 0: the curve's AP is read on the test scenes", file=sys.stderr)
        return 2
    total, train_total = set_split(a.data, val, test, int(train.get("seed", 0)))
    made = scenes_made(a.data, total)
    if sizes[-1] > made:
        print(f"error: --sizes asks for {sizes[-1]} scenes; {a.data} holds {made}", file=sys.stderr)
        return 2
    # a size of every scene made is the whole set, the few without an observed pair included
    level = ev["eval.object_counts"].strip("[]").split(",")[0].strip()
    rows, shards = [], None
    for size in sizes:
        name = f"{a.name}-{size}"
        max_scenes = training_scenes(size, total, train_total)
        tr = [f"{k}={v}" for k, v in train.items()]
        run(
            [
                "stage=train",
                f"data={a.data}",
                f"out={a.out}",
                f"train.name={name}",
                f"train.max_scenes={max_scenes}",
                *tr,
                "progress=false",
            ],
            f"training {name}",
        )
        rdir = a.out / "train" / name
        data = json.loads((rdir / "data.json").read_text())
        mine = sorted((s["name"], s["sha256"]) for s in data["shards"])
        if shards is None:
            shards = mine
        elif mine != shards:
            raise SystemExit(
                f"data_scaling: {rdir} trained on other shards than {a.out / 'train' / rows[0]['run']}: not one curve"
            )
        test_m = json.loads((rdir / "test_metrics.json").read_text()) if (rdir / "test_metrics.json").is_file() else None
        ckpt = rdir / "checkpoints" / "best.pt"
        evs = [f"{k}={v}" for k, v in ev.items()]
        run(
            ["stage=eval", f"out={a.out}", f"eval.checkpoint={ckpt}", f"eval.name={name}", *evs, "progress=false"],
            f"the eval of {name}",
        )
        results = json.loads((a.out / "eval" / name / "results.json").read_text())
        row = {
            "scenes": size,
            "run": name,
            "train_scenes": len(data.get("train_scenes") or []),
            "val_scenes": len(data.get("val_scenes") or []),
            "test_scenes": len(data.get("test_scenes") or []),
            "test": test_m and {k: test_m[k] for k in ("pairs", "positives", "prevalence", "ap", "accuracy") if k in test_m},
            "eval": single_grasp(results, a.method, level),
        }
        rows.append(row)
    out_dir = a.out / "scaling"
    out_dir.mkdir(parents=True, exist_ok=True)
    plot(rows, out_dir / f"{a.name}.png")
    report = {
        "data": str(a.data),
        "scenes_in_set": made,
        "scenes_trainable": total,
        "train": train,
        "eval": ev,
        "method": a.method,
        "level": level,
        "sizes": rows,
        "plot": str(out_dir / f"{a.name}.png"),
    }
    from datagen.fileio import write_json_atomic

    write_json_atomic(out_dir / f"{a.name}.json", report)
    if a.markdown:
        print("| scenes | training scenes | test AP (pairs, prevalence) | AS | CFR | GSR | lifted per scene |", file=sys.stderr)
        print("| --- | --- | --- | --- | --- | --- | --- |", file=sys.stderr)
        for r in report["sizes"]:
            t, e = r["test"] or {}, r["eval"] or {}

            def cell(v):
                if not v or v.get("mean", v.get("rate")) is None:
                    return "-"
                if "mean" in v:
                    return f"{v['mean']:.3f} ({v['ci95'][0]:.3f}-{v['ci95'][1]:.3f}, n={v['n']})"
                return f"{100 * v['rate']:.1f} % ({v['k']}/{v['n']}, {100 * v['ci95'][0]:.1f}-{100 * v['ci95'][1]:.1f})"

            tcell = f"{t['ap']:.3f} ({t['pairs']}, {t['prevalence']:.3f})" if t else "-"
            print(
                f"| {r['scenes']} | {r['train_scenes']} | {tcell} | {cell(e.get('AS'))} | {cell(e.get('CFR'))} | {cell(e.get('GSR'))} | {cell(e.get('GSR_scenes'))} |",
                file=sys.stderr,
            )
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
