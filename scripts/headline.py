"""The report on objects made elsewhere: every method of one or more evals at every clutter level,
both protocols, with counts and intervals, beside the clearing ceiling and the targets.

    .venv/bin/python scripts/headline.py OUT/eval/NAME [OUT/eval/NAME2 ...] [--learned cpn,cpn_antipodal]
        [--analytic antipodal] [--markdown]

Reads each folder's ``results.json`` (``stage=eval``, e.g. the household and random sets with
``eval.protocols=[single_grasp,clutter_removal] eval.object_counts=[5,10,15]``) and gives, per
set, method and level:

* single grasp: AS (mean, n, 95 % interval), CFR and GSR over the executed grasps and the share
  of scenes whose target was lifted (count, Wilson interval), the scenes that ended "no grasp";
* clutter removal: GCR (count, interval) and the clearing ceiling at its "no grasp" stops
  (``GCR_ceiling``: cleared + what a kinematic oracle could still have cleared, from the eval's
  ``ceiling``), and the share of stops at which some grasp of this hand existed;
* the targets a held-out set is judged by (AS >= 0.90, CFR >= 85 %, GSR >= 95 % in single grasp;
  GCR >= 90 % or within 5 points of the ceiling) met or not, and whether each learned method's AS
  is behind the analytic score's (``--analytic``) at that level: a learned scorer must not be.

Prints one JSON line (``--markdown``: the tables on stderr as well).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

TARGETS = {"AS": 0.90, "CFR": 0.85, "GSR": 0.95, "GCR": 0.90, "GCR_below_ceiling": 0.05}


def _iv(v: dict | None, keys=("rate", "k", "n", "ci95")) -> dict | None:
    return None if v is None else {k: v[k] for k in keys if k in v}


def set_rows(results: dict, learned: list[str], analytic: str) -> list[dict]:
    """One row per (method, level) of an eval's results."""
    single = results.get("single_grasp") or {}
    clutter = results.get("aggregates") or {}
    ceiling = results.get("ceiling") or {}
    methods = results.get("methods") or sorted(set(single) | set(clutter))
    levels = [str(n) for n in results.get("object_counts") or []]
    rows = []
    for m in methods:
        for lv in levels:
            sg = (single.get(m) or {}).get(lv)
            cr = (clutter.get(m) or {}).get(lv)
            ce = ((ceiling.get(m) or {}).get("clutter_removal") or {}).get(lv)
            if sg is None and cr is None:
                continue
            row = {"method": m, "objects": int(lv)}
            if sg is not None:
                iv = sg["intervals"]
                row["single_grasp"] = {
                    "scenes": sg["scenes"],
                    "no_grasp": sg["no_grasp"],
                    "AS": _iv(iv.get("AS"), ("mean", "n", "ci95")),
                    "CFR": _iv(iv.get("CFR")),
                    "GSR": _iv(iv.get("GSR")),
                    "GSR_scenes": _iv(iv.get("GSR_scenes")),
                }
            if cr is not None:
                row["clutter_removal"] = {
                    "rounds": cr.get("rounds"),
                    "GCR": _iv(cr["intervals"].get("GCR")),
                    "GCR_ceiling": _iv(ce.get("GCR_ceiling")) if ce else None,
                    "ends": cr.get("ends"),
                }
            rows.append(row)
    # the targets, and the learned scorers against the analytic one at the same level
    by = {(r["method"], r["objects"]): r for r in rows}
    for r in rows:
        t = {}
        sg, cr = r.get("single_grasp"), r.get("clutter_removal")
        if sg:
            AS = (sg["AS"] or {}).get("mean")
            t["AS"] = AS is not None and AS >= TARGETS["AS"]
            t["CFR"] = sg["CFR"] is not None and sg["CFR"]["rate"] >= TARGETS["CFR"]
            t["GSR"] = sg["GSR"] is not None and sg["GSR"]["rate"] >= TARGETS["GSR"]
            ref = by.get((analytic, r["objects"]), {}).get("single_grasp")
            ref_as = ((ref or {}).get("AS") or {}).get("mean")
            if r["method"] in learned and ref_as is not None and AS is not None:
                t["AS_not_behind_analytic"] = AS >= ref_as
        if cr and cr["GCR"] is not None:
            gcr = cr["GCR"]["rate"]
            ceil = (cr.get("GCR_ceiling") or {}).get("rate")
            t["GCR"] = gcr >= TARGETS["GCR"] or (ceil is not None and ceil - gcr <= TARGETS["GCR_below_ceiling"])
        r["targets_met"] = t
    return rows


def share(results: dict, method: str) -> dict | None:
    """The share of a method's "no grasp" stops at which some grasp of the hand existed."""
    c = (results.get("ceiling") or {}).get(method) or {}
    return _iv(c.get("share_with_feasible_grasp"))


def _rate(v: dict | None) -> str:
    if not v or v.get("n", 0) == 0:
        return "-"
    lo, hi = v["ci95"]
    return f"{100 * v['rate']:.1f} ({v['k']}/{v['n']}, {100 * lo:.1f}-{100 * hi:.1f})"


def _mean(v: dict | None) -> str:
    if not v or v.get("mean") is None:
        return "-"
    lo, hi = v["ci95"]
    return f"{v['mean']:.3f} ({lo:.3f}-{hi:.3f}, n={v['n']})"


def markdown(report: dict) -> str:
    lines = []
    for s in report["sets"]:
        lines.append(f"**{s['object_set']}** (`{s['eval']}`)")
        lines.append("")
        lines.append(
            "| method | objects | single grasp: AS | CFR | GSR | lifted per scene | no grasp | clutter removal: GCR | GCR ceiling |"
        )
        lines.append("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for r in s["rows"]:
            sg, cr = r.get("single_grasp") or {}, r.get("clutter_removal") or {}
            ng = f"{sg['no_grasp']}/{sg['scenes']}" if sg else "-"
            lines.append(
                f"| {r['method']} | {r['objects']} | {_mean(sg.get('AS'))} | {_rate(sg.get('CFR'))} | {_rate(sg.get('GSR'))} | "
                f"{_rate(sg.get('GSR_scenes'))} | {ng} | {_rate(cr.get('GCR'))} | {_rate(cr.get('GCR_ceiling'))} |"
            )
        lines.append("")
        feas = ", ".join(f"{m} {_rate(v)}" for m, v in s["stops_with_feasible_grasp"].items() if v)
        if feas:
            lines.append(f"Stops with a feasible grasp: {feas}.")
            lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("evals", nargs="+", type=Path, help="eval folders (OUT/eval/NAME)")
    ap.add_argument("--learned", default="cpn,cpn_antipodal", help="the learned methods judged against the analytic score")
    ap.add_argument("--analytic", default="antipodal")
    ap.add_argument("--markdown", action="store_true", help="also print the tables on stderr")
    a = ap.parse_args(argv)
    learned = [m for m in a.learned.split(",") if m]
    sets = []
    for d in a.evals:
        path = d / "results.json"
        if not path.is_file():
            print(f"error: {path} does not exist: expected a finished eval folder (OUT/eval/NAME)", file=sys.stderr)
            return 1
        try:
            results = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            print(f"error: {path}: not JSON ({e})", file=sys.stderr)
            return 1
        rows = set_rows(results, learned, a.analytic)
        methods = sorted({r["method"] for r in rows})
        sets.append(
            {
                "eval": str(d),
                "object_set": results.get("object_set"),
                "held_out": results.get("held_out"),
                "rows": rows,
                "stops_with_feasible_grasp": {m: share(results, m) for m in methods},
            }
        )
    report = {"targets": TARGETS, "learned": learned, "analytic": a.analytic, "sets": sets}
    if a.markdown:
        print(markdown(report), file=sys.stderr)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
