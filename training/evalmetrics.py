"""The eval's metrics: the antipodal score of an executed grasp on the true meshes
(:func:`true_antipodal_score`), a round's summary (:func:`summarise`), the aggregates per method
and clutter level with their intervals (:func:`aggregate`, :func:`aggregate_single`), and where
the candidates of a detection that found no grasp died (:func:`diagnose_no_grasp`,
:func:`no_grasp_totals`), and what ``eval.on_no_grasp`` did at those stops (:func:`on_no_grasp_totals`).
The protocol that produces the attempts is :mod:`training.evaluate`.
"""

from __future__ import annotations

import numpy as np

from datagen import geometry as geo
from datagen.stats import Z95, rate


# --------------------------------------------------------------------------- metrics on the truth
def closing_line_contacts(meshes, T_world_grasp: np.ndarray, width_m: float):
    """Where the closing fingers meet the true meshes.

    meshes: posed trimesh meshes (world). Rays start at the two pad faces (grasp centre +- w/2
    along the grasp axis y) and run towards each other. Returns (c1, c2, m1, m2, hit1, hit2, obj1,
    obj2): contact points (3,), face normals (3,), bool hits within the gap, mesh indices (-1
    without a hit)."""
    c = T_world_grasp[:3, 3]
    y = T_world_grasp[:3, 1]
    half = 0.5 * float(width_m)
    origins = np.stack([c + half * y, c - half * y])
    dirs = np.stack([-y, y])
    out_p = np.full((2, 3), np.nan)
    out_n = np.full((2, 3), np.nan)
    obj = np.array([-1, -1])
    best = np.full(2, np.inf)
    for k, mesh in enumerate(meshes):  # loop over objects
        loc, ray, tri = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
        if len(loc) == 0:
            continue
        d = np.einsum("ij,ij->i", loc - origins[ray], dirs[ray])
        for r, dist, p, t in zip(ray, d, loc, tri, strict=False):  # at most two hits (one per ray)
            if -1e-9 <= dist <= 2 * half and dist < best[r]:
                best[r], out_p[r], out_n[r], obj[r] = dist, p, mesh.face_normals[t], k
    hit = np.isfinite(best)
    return out_p[0], out_p[1], out_n[0], out_n[1], bool(hit[0]), bool(hit[1]), int(obj[0]), int(obj[1])


def true_antipodal_score(meshes, T_world_grasp: np.ndarray, width_m: float) -> tuple[float, int]:
    """AS of a grasp on the true meshes and the index of the mesh it closes on (-1: none)."""
    c1, c2, m1, m2, h1, h2, o1, o2 = closing_line_contacts(meshes, T_world_grasp, width_m)
    if not (h1 and h2):
        return 0.0, (o1 if h1 else o2)
    if np.linalg.norm(c2 - c1) < 1e-6:
        return 0.0, o1
    return float(geo.antipodal_score(c1, c2, m1, m2)), o1


# --------------------------------------------------------------------------- aggregation
def mean_interval(values, lo_hi: tuple | None = (0.0, 1.0)) -> dict:
    """{"mean", "n", "ci95"}: the mean with a normal-approximation 95 % interval (mean +- 1.96 s / sqrt n),
    clipped to the values' range ``lo_hi`` (AS is in [0, 1])."""
    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        return {"mean": float("nan"), "n": 0, "ci95": [float("nan"), float("nan")]}
    half = Z95 * v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else float("nan")
    lo, hi = v.mean() - half, v.mean() + half
    if np.isfinite(half) and lo_hi is not None:  # a score in [lo_hi]: the interval stays inside
        lo, hi = max(lo, lo_hi[0]), min(hi, lo_hi[1])
    return {"mean": float(v.mean()), "n": int(len(v)), "ci95": [float(lo), float(hi)]}


def summarise(attempts: list[dict], objects: int, cleared: int) -> dict:
    """AS, CFR, GSR (means over attempts) and GCR (cleared / objects) of a set of attempts, and
    each with its count and 95 % interval under ``intervals`` (Wilson for the rates, a normal
    approximation for the mean AS); ``wrong_object``: attempts that lifted another object only."""
    n = len(attempts)
    mean = lambda key: float(np.mean([float(a[key]) for a in attempts])) if n else float("nan")  # noqa: E731
    k = lambda key: int(sum(bool(a.get(key)) for a in attempts))  # noqa: E731
    return {
        "attempts": n,
        "successes": k("success"),
        "AS": mean("AS"),
        "CFR": mean("collision_free"),
        "GSR": mean("success"),
        "GCR": cleared / objects if objects else float("nan"),
        "objects": objects,
        "cleared": cleared,
        "wrong_object": k("wrong_object"),
        "intervals": {
            "AS": mean_interval([a["AS"] for a in attempts]),
            "CFR": rate(k("collision_free"), n),
            "GSR": rate(k("success"), n),
            "GCR": rate(cleared, objects),
            "wrong_object": rate(k("wrong_object"), n),
        },
    }


def aggregate(rounds: list[dict]) -> dict:
    """Clutter removal: {variant: {level: metrics}} over rounds (attempts pooled, objects and
    clears summed). Rounds without clutter-removal results (single-grasp only scenes) are skipped."""
    out: dict = {}
    for r in rounds:
        for name, res in (r.get("variants") or {}).items():
            slot = out.setdefault(name, {}).setdefault(
                str(r["objects_dropped"]), {"attempts": [], "objects": 0, "cleared": 0, "rounds": 0, "ends": {}}
            )
            slot["attempts"] += res["attempts"]
            slot["objects"] += res["objects"]
            slot["cleared"] += res["cleared"]
            slot["rounds"] += 1
            slot["ends"][res.get("end", "?")] = slot["ends"].get(res.get("end", "?"), 0) + 1
    return {
        name: {
            lvl: {**summarise(s["attempts"], s["objects"], s["cleared"]), "rounds": s["rounds"], "ends": s["ends"]}
            for lvl, s in sorted(levels.items(), key=lambda kv: int(kv[0]))
        }
        for name, levels in out.items()
    }


def aggregate_single(rounds: list[dict]) -> dict:
    """Single grasp: {variant: {level: metrics}} over scenes: AS, CFR, GSR over the executed
    grasps, ``no_grasp`` scenes (no grasp found) and ``GSR_scenes`` (successes / scenes) beside."""
    out: dict = {}
    for r in rounds:
        for name, res in (r.get("single_grasp") or {}).items():
            slot = out.setdefault(name, {}).setdefault(str(r["objects_dropped"]), {"attempts": [], "scenes": 0, "no_grasp": 0})
            slot["scenes"] += 1
            if res["attempt"] is None:
                slot["no_grasp"] += 1
            else:
                slot["attempts"].append(res["attempt"])
    agg = {}
    for name, levels in out.items():
        agg[name] = {}
        for lvl, s in sorted(levels.items(), key=lambda kv: int(kv[0])):
            m = summarise(s["attempts"], 0, 0)
            for key in ("GCR", "objects", "cleared"):
                m.pop(key)
            m["intervals"].pop("GCR")
            m.update(scenes=s["scenes"], no_grasp=s["no_grasp"])
            m["intervals"]["GSR_scenes"] = rate(m["successes"], s["scenes"])
            m["GSR_scenes"] = m["intervals"]["GSR_scenes"]["rate"]
            agg[name][lvl] = m
    return agg


DIAGNOSIS_CHAIN = (
    "contacts",
    "paired_within_opening",
    "wider_than_min",
    "pairs",
    "above_min_score",
    "candidates",
    "screened_pairs",
    "feasible_pairs",
)


def diagnose_no_grasp(stats: dict) -> str:
    """Where a detection with no grasp lost its candidates: the first counter of
    :data:`DIAGNOSIS_CHAIN` (or ``feasible_points`` for the normal baseline) that is zero, e.g.
    ``above_min_score`` = every pair scored below the method's threshold; ``feasible_pairs`` =
    candidates existed but every approach was blocked (see the ``blocked_*`` counters)."""
    chain = [k for k in DIAGNOSIS_CHAIN if k in stats] + (["feasible_points"] if "feasible_points" in stats else [])
    for k in chain:
        if int(stats.get(k, 0)) == 0:
            return k
    return "clustering"


def no_grasp_totals(rounds: list[dict]) -> dict:
    """Per variant: the detections that found no grasp while objects were left (clutter-removal
    rounds that ended on it, single-grasp scenes without a grasp), by where the candidates died,
    and the summed ``blocked_*`` causes of the rejected candidates."""
    out: dict = {}
    for r in rounds:
        for n, v in (r.get("variants") or {}).items():
            if v.get("end") == "no_grasp" and v.get("left", 0) > 0:
                slot = out.setdefault(n, {"detections": 0, "died_at": {}, "blocked": {}})
                slot["objects_left"] = slot.get("objects_left", 0) + int(v["left"])
                slot["left_wider_than_opening"] = slot.get("left_wider_than_opening", 0) + len(
                    v.get("left_wider_than_opening", [])
                )
        sources = [
            (n, v["no_grasp"])
            for n, v in (r.get("variants") or {}).items()
            if v.get("end") == "no_grasp" and v.get("left", 0) > 0
        ]
        sources += [(n, v["no_grasp"]) for n, v in (r.get("single_grasp") or {}).items() if v.get("no_grasp")]
        for name, stats in sources:
            if not stats:
                continue
            slot = out.setdefault(name, {"detections": 0, "died_at": {}, "blocked": {}})
            slot["detections"] += 1
            at = diagnose_no_grasp(stats)
            slot["died_at"][at] = slot["died_at"].get(at, 0) + 1
            for k, v in stats.items():
                if k.startswith("blocked_"):
                    slot["blocked"][k[8:]] = slot["blocked"].get(k[8:], 0) + int(v)
    return out


def ceiling_totals(rounds: list[dict]) -> dict:
    """Per variant: the "no grasp" stops checked by the exhaustive ceiling (:mod:`training.ceiling`;
    clutter-removal rounds that ended on it and single-grasp scenes without a grasp), how many
    had a feasible grasp (some object left graspable by the hand in the true scene) with its 95 %
    Wilson interval, and the objects left and graspable summed over the stops.

    ``clutter_removal``, per clutter level, over every clutter-removal round of the variant:
    ``objects``, ``cleared``, ``clearable_at_stops`` (what a kinematic oracle could have cleared
    from its "no grasp" stops, :mod:`training.ceiling`), ``GCR`` and ``GCR_ceiling`` = (cleared +
    clearable) / objects with their intervals: the GCR had each stop gone on as far as any grasp
    of the hand could. Rounds that ended otherwise add their cleared objects only; a stop checked
    before the passes (no ``clearable``) adds its first pass's graspable objects
    (``stops_first_pass_only``), so the ceiling is not above what was checked."""
    out: dict = {}
    for r in rounds:
        if "clutter_removal" in (r.get("protocols") or []):
            for name, v in (r.get("variants") or {}).items():
                slot = out.setdefault(
                    name, {"stops": 0, "stops_with_feasible_grasp": 0, "objects_left": 0, "objects_graspable": 0}
                )
                lvl = slot.setdefault("clutter_removal", {}).setdefault(
                    str(r["objects_dropped"]),
                    {"rounds": 0, "objects": 0, "cleared": 0, "clearable_at_stops": 0, "stops_first_pass_only": 0},
                )
                lvl["rounds"] += 1
                lvl["objects"] += int(v["objects"])
                lvl["cleared"] += int(v["cleared"])
                c = v.get("ceiling") if v.get("end") == "no_grasp" else None
                if c:
                    lvl["clearable_at_stops"] += int(c.get("clearable", c["graspable"]))
                    lvl["stops_first_pass_only"] += int("clearable" not in c)
        found = [(n, v.get("ceiling")) for n, v in (r.get("variants") or {}).items() if v.get("end") == "no_grasp"]
        found += [(n, v.get("ceiling")) for n, v in (r.get("single_grasp") or {}).items() if v.get("no_grasp")]
        for name, c in found:
            if not c or not c.get("objects_left"):
                continue
            slot = out.setdefault(name, {"stops": 0, "stops_with_feasible_grasp": 0, "objects_left": 0, "objects_graspable": 0})
            slot["stops"] += 1
            slot["stops_with_feasible_grasp"] += int(c["graspable"] > 0)
            slot["objects_left"] += int(c["objects_left"])
            slot["objects_graspable"] += int(c["graspable"])
    for slot in out.values():
        slot["share_with_feasible_grasp"] = rate(slot["stops_with_feasible_grasp"], slot["stops"], empty=None)
        for lvl in (slot.get("clutter_removal") or {}).values():
            lvl["GCR"] = rate(lvl["cleared"], lvl["objects"])
            lvl["GCR_ceiling"] = rate(min(lvl["objects"], lvl["cleared"] + lvl["clearable_at_stops"]), lvl["objects"])
    return out


def on_no_grasp_totals(rounds: list[dict]) -> dict:
    """Per variant, what ``eval.on_no_grasp`` (:mod:`training.nograsp`) did at the "no grasp"
    stops, apart from the plain protocol's figures: ``option``; ``clutter_removal``: the rounds
    that stopped with objects left (``rounds``), the stops met from there (``stops``: the first
    and those after the option's actions), ``actions`` (done; an action that could do nothing
    ends the round), ``resolved`` (actions a successful grasp followed before the next stop, a
    rate over the actions done), ``attempts`` (the grasps after the first stop, the
    neighbour's included), ``objects`` (of those rounds), ``cleared_plain`` and
    ``cleared_with_option`` with ``GCR_plain`` and ``GCR_with_option`` (rates over the objects of
    those rounds), ``ends`` (how the rounds ended under the option); ``single_grasp``: the scenes
    without a grasp (``scenes``), ``actions``, and ``resolved`` (the grasp that followed succeeded,
    a rate over the scenes)."""
    out: dict = {}

    def slot(name: str, option: str) -> dict:
        return out.setdefault(
            name,
            {
                "option": option,
                "clutter_removal": {
                    "rounds": 0,
                    "stops": 0,
                    "actions": 0,
                    "resolved_actions": 0,
                    "attempts": 0,
                    "objects": 0,
                    "cleared_plain": 0,
                    "cleared_with_option": 0,
                    "ends": {},
                },
                "single_grasp": {"scenes": 0, "actions": 0, "resolved_scenes": 0},
            },
        )

    for r in rounds:
        for name, v in (r.get("variants") or {}).items():
            a = v.get("after_stop")
            if not a:
                continue
            c = slot(name, a["option"])["clutter_removal"]
            done = [x for x in a["actions"] if x.get("done")]
            c["rounds"] += 1
            c["stops"] += int(a["stops"])
            c["actions"] += len(done)
            c["resolved_actions"] += sum(bool(x.get("resolved")) for x in done)
            c["attempts"] += len(a["attempts"])
            c["objects"] += int(v["objects"])
            c["cleared_plain"] += int(v["cleared"])
            c["cleared_with_option"] += int(v["cleared"]) + int(a["cleared"])
            c["ends"][a["end"]] = c["ends"].get(a["end"], 0) + 1
        for name, v in (r.get("single_grasp") or {}).items():
            a = v.get("on_no_grasp")
            if not a:
                continue
            sg = slot(name, a["action"])["single_grasp"]
            sg["scenes"] += 1
            sg["actions"] += int(bool(a.get("done")))
            sg["resolved_scenes"] += int(bool(a.get("resolved")))
    for d in out.values():
        c, sg = d["clutter_removal"], d["single_grasp"]
        c["resolved"] = rate(c["resolved_actions"], c["actions"])
        c["GCR_plain"] = rate(c["cleared_plain"], c["objects"])
        c["GCR_with_option"] = rate(c["cleared_with_option"], c["objects"])
        sg["resolved"] = rate(sg["resolved_scenes"], sg["scenes"])
    return out
