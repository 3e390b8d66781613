"""Print step 14's tables (docs/results.md) from the JSON that `scripts/schedule_experiments.py` writes.

    python scripts/schedule_tables.py
"""

from __future__ import annotations

import json
from pathlib import Path
from statistics import median

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def budget_row(budget: int, seed: int = 0) -> dict | None:
    """The budget run's seed-0 point as an objects row (the same scan, seed and held-out starts)."""
    path = RESULTS / "schedule_budget.json"
    if not path.is_file():
        return None
    d = json.loads(path.read_text())
    point = next(p for p in d["runs"][seed]["points"] if p["episodes"] == budget)
    return {"object": d["target"] + " (budget run)", "scan": d["scan"], "best_constant": d["best_constant"],
            "schedule": point, "schedule_vs_best_constant": point["vs_best_constant"], "search_wall_s": float("nan")}


def objects_table(names: tuple[str, ...], extra: list[dict] = ()) -> None:
    rows = list(extra)
    for name in names:
        path = RESULTS / name
        if path.is_file():
            rows += json.loads(path.read_text())["objects"]
    seen, unique = set(), []
    for r in rows:
        if r["object"] not in seen:
            seen.add(r["object"])
            unique.append(r)
    print("| object | best constant (limit) | best constant return | schedule return | gain | better on | success | peak N (constant -> schedule) | search s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in unique:
        c, s, d = r["best_constant"], r["schedule"], r["schedule_vs_best_constant"]
        print(f"| {r['object']} | x{r['scan']['best_scale']:.3g} (x{r['scan']['stable_limit']:.3g}) | {c['mean_return']:.2f} | "
              f"{s['mean_return']:.2f} | {100 * d['relative']:+.1f} % [{d['interval_90'][0]:+.2f}, {d['interval_90'][1]:+.2f}] | "
              f"{d['fraction_better']:.0%} | {c['success_rate']:.0%} -> {s['success_rate']:.0%} | "
              f"{c['peak_force_n']:.2f} -> {s['peak_force_n']:.2f} | "
              + (f"{r['search_wall_s']:.0f} |" if r["search_wall_s"] == r["search_wall_s"] else "- |"))


def budget_table() -> None:
    path = RESULTS / "schedule_budget.json"
    if not path.is_file():
        return
    d = json.loads(path.read_text())
    print(f"\n{d['target']}: best constant {d['best_constant']['mean_return']:.2f} on {d['eval_starts']} held-out starts\n")
    print("| search episodes | " + " | ".join(f"seed {r['seed']}" for r in d["runs"]) + " | median gain |")
    print("|---|" + "---|" * (len(d["runs"]) + 1))
    for i, b in enumerate(d["budgets"]):
        gains = [100 * r["points"][i]["vs_best_constant"]["relative"] for r in d["runs"]]
        print(f"| {b} | " + " | ".join(f"{g:+.1f} %" for g in gains) + f" | {median(gains):+.1f} % |")


if __name__ == "__main__":
    print("480 search episodes (seed 0):\n")
    objects_table(("schedule_objects.json", "schedule_objects_2.json"))
    print("\n960 search episodes, the default (seed 0):\n")
    objects_table(tuple(f"schedule_objects_960{s}.json" for s in ("", "b", "c", "d")), [budget_row(960)])
    budget_table()
