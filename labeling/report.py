"""What physics decided: per-set and per-object label statistics and the ``labels.md`` dataset card.

:func:`collect` reads the label files of a set (only the small per-pair arrays), :func:`tables`
turns them into counts and rates (every rate with its count and a 95 % Wilson interval), and
:func:`write_card` writes ``labels.md`` with matplotlib PNGs beside the label files: trials per
object, positive rate by stratum and by antipodal-score bin, the quality histogram, and the
confusion matrix of the physical label against the analytic verdict.

Units of counting: a *pair* is one analysis row (its label is the pair-level rule of
``labeling.labels.pair_labels``: pooled over its tried angles); a *candidate* is one (pair, approach angle) with valid
trials, failed when its success fraction is below ``label.quality_threshold``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datagen.formats import labels
from datagen.schema import SchemaError
from datagen.stats import rate as stats_rate
from datagen.stats import wilson_interval
from labeling.planning import STRATA

ANTIPODAL_BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 0.93, 1.0 + 1e-6)
QUALITY_BINS = 10


def wilson(k: int, n: int) -> tuple[float, float] | None:
    """95 % Wilson score interval of k successes in n trials (None where n = 0)."""
    return wilson_interval(k, n) if n > 0 else None


def rate(k: int, n: int) -> dict:
    """The card's rate (:func:`datagen.stats.rate`): rate and interval None where n = 0 (the
    summary is JSON), the interval's bounds to 4 digits."""
    return stats_rate(k, n, empty=None, digits=4)


def fmt(r: dict) -> str:
    if not r["n"]:
        return "- (0)"
    return f"{100 * r['rate']:.1f} % ({r['k']}/{r['n']}; {100 * r['ci95'][0]:.1f}-{100 * r['ci95'][1]:.1f})"


def collect(paths, threshold: float) -> dict:
    """Per object id: the arrays the card needs from its label file (missing or unreadable files
    skipped)."""

    out = {}
    for path in paths:
        path = Path(path)
        if not path.exists():
            continue
        try:
            f = labels.read(path)
            tried = f["tried"]
            trials, success = f["physics/trials"], f["physics/success"]
            N = len(tried)
            rec = {
                "tried": tried,
                "label": f["label"],
                "quality": f["quality"],
                "analytic_ok": f["analytic_ok"],
                "antipodal": f["antipodal"] if "antipodal" in f else np.full(N, np.nan),
                "stratum": f["stratum"] if "stratum" in f else np.full(N, 255, np.uint8),
                "model_flip": f["model_flip"] if "model_flip" in f else None,  # noqa: SIM401 (a Record has no get)
                # the flip rate's pairs: the audit sample (every tried pair in files before it)
                "audited": f["audited"] if "audited" in f else tried,  # noqa: SIM401
                "quality_best": f["quality_best"] if "quality_best" in f else None,  # noqa: SIM401
                "cand_n": int((trials > 0).sum()),
                "cand_fail": int(((trials > 0) & (success < threshold * np.maximum(trials, 1))).sum()),
                "trials": int(trials.sum() + (f["physics/invalid"].sum() if "physics/invalid" in f else 0)),
            }
        except (OSError, KeyError, SchemaError):
            continue
        out[path.stem] = rec
    return out


def by_bin(tried, label, score) -> dict:
    """Positive rate of the tried pairs per antipodal-score bin (:data:`ANTIPODAL_BINS`)."""
    out = {}
    for lo, hi in zip(ANTIPODAL_BINS[:-1], ANTIPODAL_BINS[1:], strict=False):
        sel = tried & (score >= lo) & (score < hi)
        out[f"[{lo:.2f}, {min(hi, 1.0):.2f}{']' if hi > 1 else ')'}"] = rate(int((label & sel).sum()), int(sel.sum()))
    return out


def tables(data: dict, threshold: float, min_candidates: int = 20, min_share: float = 0.10) -> dict:
    """Counts and rates of the set and of every object (see the module docstring)."""

    def cat(k):
        return np.concatenate([d[k] for d in data.values()]) if data else np.zeros(0)

    tried, label = cat("tried").astype(bool), cat("label").astype(bool)
    ok, st, s, q = cat("analytic_ok").astype(bool), cat("stratum"), cat("antipodal"), cat("quality")
    by_stratum = {
        name: rate(int((label & tried & (st == k)).sum()), int((tried & (st == k)).sum())) for k, name in enumerate(STRATA)
    }
    bins = by_bin(tried, label, s)
    hist, edges = np.histogram(q[tried], bins=QUALITY_BINS, range=(0.0, 1.0))
    confusion = {
        "analytic_pass": {"physics_pos": int((tried & ok & label).sum()), "physics_neg": int((tried & ok & ~label).sum())},
        "analytic_fail": {"physics_pos": int((tried & ~ok & label).sum()), "physics_neg": int((tried & ~ok & ~label).sum())},
    }
    flips = [d["model_flip"] for d in data.values() if d["model_flip"] is not None]
    flip_n = int(sum(int((d["model_flip"] & d["tried"]).sum()) for d in data.values() if d["model_flip"] is not None))
    flip_of = int(sum(int((d["audited"] & d["tried"]).sum()) for d in data.values() if d["model_flip"] is not None))
    pooled = [d for d in data.values() if d["quality_best"] is not None]
    pooled_changes = int(
        sum(int((d["tried"] & ((np.nan_to_num(d["quality_best"], nan=-1) >= threshold) != d["label"])).sum()) for d in pooled)
    )
    cand_n = int(sum(d["cand_n"] for d in data.values()))
    cand_fail = int(sum(d["cand_fail"] for d in data.values()))
    objects, exceptions = {}, []
    for oid, d in data.items():
        t, lb = d["tried"].astype(bool), d["label"].astype(bool)
        o = {
            "trials": d["trials"],
            "pairs_tried": int(t.sum()),
            "positives": int((t & lb).sum()),
            "negatives": int((t & ~lb).sum()),
            "positive_rate": rate(int((t & lb).sum()), int(t.sum())),
            "candidates": d["cand_n"],
            "candidate_fail_rate": rate(d["cand_fail"], d["cand_n"]),
            "by_stratum": {
                name: rate(int((t & lb & (d["stratum"] == k)).sum()), int((t & (d["stratum"] == k)).sum()))
                for k, name in enumerate(STRATA)
            },
            "by_antipodal": by_bin(t, lb, d["antipodal"]),
            "analytic_overturned": int((t & d["analytic_ok"] & ~lb).sum()),
            "analytic_rescued": int((t & ~d["analytic_ok"] & lb).sum()),
            "model_flips": int((d["model_flip"] & t).sum()) if d["model_flip"] is not None else None,
        }
        if d["cand_n"] >= min_candidates:
            share = d["cand_fail"] / d["cand_n"]
            if min(share, 1 - share) < min_share:
                exceptions.append(oid)
        objects[oid] = o
    return {
        "pairs_tried": int(tried.sum()),
        "positives": int((tried & label).sum()),
        "negatives": int((tried & ~label).sum()),
        "positive_rate": rate(int((tried & label).sum()), int(tried.sum())),
        "candidates": cand_n,
        "candidate_fail_rate": rate(cand_fail, cand_n),
        "by_stratum": by_stratum,
        "by_antipodal": bins,
        "quality_hist": {"edges": [round(e, 3) for e in edges.tolist()], "counts": hist.tolist()},
        "confusion": confusion,
        "model_flips": rate(flip_n, flip_of) if flips else None,
        "best_angle_rule_changes": rate(pooled_changes, int(sum(int(d["tried"].sum()) for d in pooled))),
        "targets": {
            "candidate_fail_share_min": 0.25,
            "min_candidates": min_candidates,
            "min_class_share": min_share,
            "candidate_fail_share": round(cand_fail / cand_n, 4) if cand_n else None,
            "objects_checked": int(sum(d["cand_n"] >= min_candidates for d in data.values())),
            "objects_below_min_class_share": exceptions,
        },
        "objects": objects,
    }


def _bar(ax, names, rates, title):
    k = np.array([r["rate"] if r["n"] else np.nan for r in rates], float)
    lo = np.array([r["ci95"][0] if r["n"] else np.nan for r in rates], float)
    hi = np.array([r["ci95"][1] if r["n"] else np.nan for r in rates], float)
    x = np.arange(len(names))
    ax.bar(x, np.nan_to_num(k), color="tab:blue", alpha=0.8)
    ax.errorbar(x, k, yerr=[k - lo, hi - k], fmt="none", ecolor="k", capsize=3)
    for i, r in enumerate(rates):
        ax.text(i, 1.02, f"n={r['n']}", ha="center", fontsize=7)
    ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("positive rate (95 % CI)")
    ax.set_title(title, fontsize=10)


def plots(tab: dict, folder: Path) -> list[str]:
    """The card's PNGs in ``folder``; returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(folder / name, dpi=100)
        plt.close(fig)
        names.append(name)

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    _bar(axes[0], list(tab["by_stratum"]), list(tab["by_stratum"].values()), "positive rate by stratum")
    _bar(axes[1], list(tab["by_antipodal"]), list(tab["by_antipodal"].values()), "positive rate by antipodal score")
    save(fig, "labels_rates.png")

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    h = tab["quality_hist"]
    e = np.asarray(h["edges"])
    axes[0].bar(0.5 * (e[:-1] + e[1:]), h["counts"], width=np.diff(e) * 0.9, color="tab:green")
    axes[0].set_xlabel("quality (best success fraction over angles)")
    axes[0].set_ylabel("pairs")
    axes[0].set_title("quality histogram", fontsize=10)
    c = tab["confusion"]
    m = np.array(
        [
            [c["analytic_pass"]["physics_pos"], c["analytic_pass"]["physics_neg"]],
            [c["analytic_fail"]["physics_pos"], c["analytic_fail"]["physics_neg"]],
        ]
    )
    axes[1].imshow(m, cmap="Blues")
    for i in range(2):
        for j in range(2):
            axes[1].text(j, i, str(m[i, j]), ha="center", va="center", color="white" if m[i, j] > m.max() / 2 else "black")
    axes[1].set_xticks([0, 1], ["physics positive", "physics negative"])
    axes[1].set_yticks([0, 1], ["analytic pass", "analytic fail"])
    axes[1].set_title("physics vs analytic verdict (pairs)", fontsize=10)
    save(fig, "labels_quality_confusion.png")

    objs = tab["objects"]
    if objs:
        ids = list(objs)
        fig, axes = plt.subplots(2, 1, figsize=(max(6, 0.25 * len(ids) + 2), 6), sharex=True)
        x = np.arange(len(ids))
        axes[0].bar(x, [objs[i]["trials"] for i in ids], color="tab:gray")
        axes[0].set_ylabel("trials")
        axes[0].set_title("per object", fontsize=10)
        _bar(
            axes[1],
            [i.split("-")[-1] + "-" + i.split("-")[1] if i.count("-") >= 2 else i for i in ids],
            [objs[i]["positive_rate"] for i in ids],
            "",
        )
        save(fig, "labels_objects.png")
    return names


def write_card(folder: Path, tab: dict, header: dict) -> Path:
    """``labels.md`` (and its PNGs) in ``folder``; header: set name, config hash, budget, world."""
    folder = Path(folder)
    pngs = plots(tab, folder)
    t = tab["targets"]
    lines = [
        f"# Physical labels: set `{header['set']}`",
        "",
        f"Config hash `{header['config_hash']}`. Budget: {header['budget']}. World per trial: "
        f"{header['world']}. Contact model `{header['contact_model']}`, compared with "
        f"`{header['compare_contact_model']}`; the object's weight acts from `{header['support']}`.",
        "",
        "Rates are `percent (k/n; 95 % Wilson interval)`. A pair's label: its success fraction over "
        "the valid trials of all its tried approach angles >= the quality threshold; a candidate is one "
        "(pair, angle).",
        "",
        "## The set",
        "",
        f"* pairs tried: {tab['pairs_tried']}, positive {fmt(tab['positive_rate'])}",
        f"* candidates tried: {tab['candidates']}, physically failed {fmt(tab['candidate_fail_rate'])} (target >= 25 %)",
        f"* objects with >= {t['min_candidates']} candidates: {t['objects_checked']}; below "
        f"{int(100 * t['min_class_share'])} % of either class: "
        + (", ".join(f"`{o}`" for o in t["objects_below_min_class_share"]) or "none"),
        "* labels that flip between the two contact models (`model_flip`, among the audited pairs): "
        + (fmt(tab["model_flips"]) if tab["model_flips"] else "not measured"),
        f"* pairs whose label the best-angle rule (positive when one angle passes) would change: "
        f"{fmt(tab['best_angle_rule_changes'])} (all of them positive under it, negative here)",
        "",
        "| stratum | positive rate |",
        "| --- | --- |",
    ]
    lines += [f"| {k} | {fmt(v)} |" for k, v in tab["by_stratum"].items()]
    lines += ["", "| antipodal score | positive rate |", "| --- | --- |"]
    lines += [f"| {k} | {fmt(v)} |" for k, v in tab["by_antipodal"].items()]
    c = tab["confusion"]
    lines += [
        "",
        "Physics against the analytic verdict (pairs):",
        "",
        "| | physics positive | physics negative |",
        "| --- | --- | --- |",
        f"| analytic pass | {c['analytic_pass']['physics_pos']} | {c['analytic_pass']['physics_neg']} |",
        f"| analytic fail | {c['analytic_fail']['physics_pos']} | {c['analytic_fail']['physics_neg']} |",
        "",
    ]
    lines += [f"![{p}]({p})" for p in pngs]
    lines += [
        "",
        "## Per object",
        "",
        "| object | trials | pairs | positive rate | candidates failed | analytic pass -> negative | "
        "analytic fail -> positive | model flips |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for oid, o in tab["objects"].items():
        lines.append(
            f"| `{oid}` | {o['trials']} | {o['pairs_tried']} | {fmt(o['positive_rate'])} | "
            f"{fmt(o['candidate_fail_rate'])} | {o['analytic_overturned']} | {o['analytic_rescued']} | "
            f"{o['model_flips'] if o['model_flips'] is not None else '-'} |"
        )
    lines += [
        "",
        "Positive rate by stratum, per object:",
        "",
        "| object | " + " | ".join(STRATA) + " |",
        "| --- |" + " --- |" * len(STRATA),
    ]
    for oid, o in tab["objects"].items():
        lines.append(f"| `{oid}` | " + " | ".join(fmt(o["by_stratum"][k]) for k in STRATA) + " |")
    bins = list(tab["by_antipodal"])
    lines += [
        "",
        "Positive rate by antipodal score, per object:",
        "",
        "| object | " + " | ".join(bins) + " |",
        "| --- |" + " --- |" * len(bins),
    ]
    for oid, o in tab["objects"].items():
        lines.append(f"| `{oid}` | " + " | ".join(fmt(o["by_antipodal"][k]) for k in bins) + " |")
    path = folder / "labels.md"
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path
