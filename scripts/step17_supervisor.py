"""Step 17: the safety supervisor and the in-loop stiffness estimate on A5, against the schedule alone and the
best constant, in the nominal cell, stiffer contact and a noisier sensor (docs/method.md, "Step 17: the
safety supervisor"; the measure is fixed there before the run).

    .venv/bin/python scripts/step17_supervisor.py --starts 24 --out docs/results/step17_supervisor

1. Calibration, on the nominal cell only, `--calibration-starts` starts of the search's seed range (never the
   evaluation's), the schedule alone with a supervisor that watches and never acts: the chatter threshold is
   1.25x the largest peak chatter RMS (so that it fires on none of them), the nominal stiffness the median of
   the first-contact estimates, the stiffness margin their 90th percentile over the median, minus 1.
2. Evaluation on `--starts` held-out starts (`evaluation_seed`) in each cell of `apply_scenario`: the schedule
   alone, with the chatter supervisor, with the stiffness rescaling, with both, with a hair trigger (fires at
   the second period: the stability check), and the best constant; paired differences against the best
   constant with 90 % bootstrap intervals, success with Wilson 95 % intervals, peak forces, how often and when
   the supervisor acted.
3. Sensitivity: the chatter supervisor's gain over the best constant against its threshold, per cell.
4. The tare in the loop: a 0.4 N axial bias present at the start, and the nominal cell (no bias: what the tare's
   own error costs), the schedule and the best constant without and with three tares.

Writes OUT.json and OUT.png. Episodes run over a spawned pool of `--processes` (default 2).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

A5_RESULTS = "docs/results/schedule_objects.json"  # step 14's searched A5 schedule (the demo's shape)
CELLS = {
    "nominal": {},
    "contact_stiffness_x2": {"contact_stiffness": 2.0},
    "contact_stiffness_x3": {"contact_stiffness": 3.0},
    "force_noise_0.25N": {"force_noise_n": 0.25},
    "force_noise_0.3N": {"force_noise_n": 0.3},
}
BIAS_CELL = {"force_bias_z+0.4N": {"force_bias_n": (0.0, 0.0, 0.4)}}
SWEEP_THRESHOLDS = [0.8, 1.0, 1.2, 1.4, 1.7, 2.0, 2.5, 3.0, 4.0]
SWEEP_CELLS = ["nominal", "contact_stiffness_x2", "contact_stiffness_x3", "force_noise_0.3N"]


def a5_schedule():
    from app.control.schedule import GainSchedule

    rec = next(o for o in json.loads(Path(A5_RESULTS).read_text())["objects"] if o["object"].startswith("A5"))
    sched = GainSchedule.from_dict({"parameters": rec["schedule_parameters"],
                                    "bounds": {"scale_max": rec["scan"]["stable_limit"]}})
    return sched, float(rec["scan"]["best_scale"]), rec


_ENVS: dict = {}


def _env(cell: str, safety: dict | None):
    """This process's env of (cell, safety), built once."""
    key = json.dumps([cell, safety], sort_keys=True)
    if key not in _ENVS:
        from app.presets import preset
        from app.sim.cell import CellScenario, apply_scenario
        from app.sim.env import PegInHoleEnv

        spec = {**CELLS, **BIAS_CELL}[cell]
        sim = apply_scenario(preset("A", 5).assembly.to_dict(), None, CellScenario(cell, **spec))
        _ENVS[key] = PegInHoleEnv(sim.assembly, sim.gains, sim.env_config, safety=safety)
    return _ENVS[key]


def _episodes(task: tuple) -> list[dict]:
    """(cell, controller name, policy (schedule dict or a constant scale), safety dict, seeds) -> records."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from app.learning.schedule_episodes import decode_schedule, run_one

    cell, name, policy, safety, seeds = task
    env = _env(cell, safety)
    out = []
    for seed in seeds:
        rec = run_one(env, decode_schedule(policy), seed)
        out.append({"cell": cell, "controller": name, **{k: v for k, v in rec.items() if k != "safety"},
                    **({"safety": _brief(rec["safety"])} if "safety" in rec else {}),
                    "warnings": env.plant.warnings()})
    return out


def _brief(report: dict) -> dict:
    sup = report.get("supervisor") or {}
    events = sup.get("events") or []
    return {"fired": bool(events), "first_event": None if not events else
            {k: events[0][k] for k in ("step", "time_s", "reason", "value")},
            "peak_chatter_rms_n": sup.get("peak_chatter_rms_n"), "stiffness_n_per_m": sup.get("stiffness_n_per_m"),
            "tare_offset": report.get("tare_offset")}


def run_tasks(tasks: list[tuple], processes: int, label: str) -> list[dict]:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    total = sum(len(t[4]) for t in tasks)
    out: list[dict] = []
    with Progress(TextColumn(label), BarColumn(), TextColumn("{task.completed}/{task.total} ep"), TimeElapsedColumn(),
                  TimeRemainingColumn()) as bar:
        tid = bar.add_task(label, total=total)
        if processes <= 1:
            for t in tasks:
                out += _episodes(t)
                bar.update(tid, advance=len(t[4]))
        else:
            with ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn")) as pool:
                for recs in pool.map(_episodes, tasks):
                    out += recs
                    bar.update(tid, advance=len(recs))
    return out


def split(seeds: list[int], parts: int) -> list[list[int]]:
    return [seeds[i::parts] for i in range(parts) if seeds[i::parts]]


def wilson(k: int, n: int, z: float = 1.959964) -> list[float]:
    if n == 0:
        return [0.0, 1.0]
    p = k / n
    c = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    m = (p + z * z / (2 * n)) / (1 + z * z / n)
    return [max(0.0, m - c), min(1.0, m + c)]


def paired(a: np.ndarray, b: np.ndarray, resamples: int = 4000, seed: int = 0) -> dict:
    d = a - b
    rng = np.random.default_rng(seed)
    boots = d[rng.integers(0, len(d), (resamples, len(d)))].mean(axis=1)
    lo, hi = np.quantile(boots, [0.05, 0.95])
    base = abs(float(np.mean(b)))
    return {"mean_difference": float(d.mean()), "interval_90": [float(lo), float(hi)],
            "relative": float(d.mean() / base), "relative_interval_90": [float(lo / base), float(hi / base)],
            "fraction_better": float(np.mean(d > 0))}


def summarise(records: list[dict], reference: str = "best constant") -> dict:
    by: dict = {}
    for r in records:
        by.setdefault(r["cell"], {}).setdefault(r["controller"], []).append(r)
    out: dict = {}
    for cell, ctrls in by.items():
        ref = sorted(ctrls.get(reference, []), key=lambda r: r["seed"])
        out[cell] = {}
        for name, recs in ctrls.items():
            recs = sorted(recs, key=lambda r: r["seed"])
            ret = np.array([r["return"] for r in recs])
            succ = sum(r["success"] for r in recs)
            peaks = np.array([r["peak_force_n"] for r in recs])
            row = {"starts": len(recs), "mean_return": float(ret.mean()), "success": succ / len(recs),
                   "success_wilson_95": wilson(succ, len(recs)), "mean_peak_force_n": float(peaks.mean()),
                   "max_peak_force_n": float(peaks.max()), "above_10n": int(np.sum(peaks > 10.0)),
                   "failures": sorted({r["failure"] for r in recs if r["failure"]}),
                   "mujoco_warnings": sum(sum(r["warnings"].values()) for r in recs)}
            if ref and name != reference and [r["seed"] for r in ref] == [r["seed"] for r in recs]:
                row["vs_best_constant"] = paired(ret, np.array([r["return"] for r in ref]))
            fired = [r["safety"] for r in recs if "safety" in r and r["safety"]["fired"]]
            if any("safety" in r for r in recs):
                row["fired"] = len(fired) / len(recs)
                times = [f["first_event"]["time_s"] for f in fired]
                row["first_event_time_s_median"] = float(np.median(times)) if times else None
                row["first_event_reasons"] = sorted({f["first_event"]["reason"] for f in fired})
            out[cell][name] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--starts", type=int, default=24)
    ap.add_argument("--calibration-starts", type=int, default=32)
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--out", default="docs/results/step17_supervisor")
    ap.add_argument("--floor-factor", type=float, default=1.0,
                    help="The supervisor's floor as this times the best constant (1: the measure fixed before the "
                         "run; 0.7071: one scan step lower, the variant chosen after it)")
    args = ap.parse_args()
    from app.control.supervisor import SafetyConfig, SupervisorConfig, TareConfig, calibrate_stiffness, calibrate_threshold
    from app.learning.schedule_episodes import encode_schedule
    from app.learning.seeding import evaluation_seed, search_seed

    t0 = time.time()
    sched, best, rec = a5_schedule()
    policy = encode_schedule(sched)
    p = args.processes
    # 1. calibration on the nominal cell (the search's seed range, offset past any search's blocks)
    watch = SafetyConfig(supervisor=SupervisorConfig.for_best_constant(
        best, mode="both", chatter_threshold_n=1e9, force_ceiling_n=0.0, nominal_stiffness_n_per_m=1.0,
        stiffness_margin=1e12)).to_dict()
    cal_seeds = [search_seed(100_000 + k) for k in range(args.calibration_starts)]
    cal = run_tasks([("nominal", "watch", policy, watch, s) for s in split(cal_seeds, p)], p, "calibration")
    peaks = [r["safety"]["peak_chatter_rms_n"] for r in cal]
    stiff = [r["safety"]["stiffness_n_per_m"] for r in cal]
    threshold = calibrate_threshold(peaks)
    k_nominal = calibrate_stiffness(stiff)
    finite = sorted(v for v in stiff if v is not None and math.isfinite(v))
    margin = float(np.quantile(finite, 0.9) / k_nominal - 1.0)
    calibration = {"starts": len(cal), "seeds": "search_seed(100000 + k)", "peak_chatter_rms_n": peaks,
                   "stiffness_n_per_m": stiff, "chatter_threshold_n": threshold,
                   "nominal_stiffness_n_per_m": k_nominal, "stiffness_margin": margin}
    floor = dict(floor_scales=[best * args.floor_factor] * 5 + [1.0])
    configs = {
        "schedule": None,
        "schedule + supervisor": {"supervisor": SupervisorConfig(**floor, chatter_threshold_n=threshold).to_dict()},
        "schedule + stiffness estimate": {"supervisor": SupervisorConfig(
            **floor, mode="stiffness", nominal_stiffness_n_per_m=k_nominal, stiffness_margin=margin).to_dict()},
        "schedule + both": {"supervisor": SupervisorConfig(
            **floor, mode="both", chatter_threshold_n=threshold, nominal_stiffness_n_per_m=k_nominal,
            stiffness_margin=margin).to_dict()},
        "schedule + hair trigger": {"supervisor": SupervisorConfig(**floor, chatter_threshold_n=1e-6).to_dict()},
    }
    seeds = [evaluation_seed(k) for k in range(args.starts)]
    # 2. the evaluation
    tasks = []
    for cell in CELLS:
        for name, safety in configs.items():
            tasks += [(cell, name, policy, safety, s) for s in split(seeds, p)]
        tasks += [(cell, "best constant", best, None, s) for s in split(seeds, p)]
    # 4. the tare: a bias present at the start
    tares = {"tare": {"tare": TareConfig().to_dict()},  # the default: 50 readings, forces only
             "tare (300, moments too)": {"tare": TareConfig(samples=300, moments=True).to_dict()},
             "tare (10, moments too)": {"tare": TareConfig(samples=10, moments=True).to_dict()}}
    for cell in [*BIAS_CELL, "nominal"]:
        if cell != "nominal":
            tasks += [(cell, "schedule", policy, None, s) for s in split(seeds, p)]
            tasks += [(cell, "best constant", best, None, s) for s in split(seeds, p)]
        for label, tare in tares.items():
            tasks += [(cell, f"schedule + {label}", policy, tare, s) for s in split(seeds, p)]
            tasks += [(cell, f"best constant + {label}", best, tare, s) for s in split(seeds, p)]
    records = run_tasks(tasks, p, "evaluation")
    # 3. the threshold sweep (sensitivity, not the rule)
    sweep_tasks = [(cell, f"threshold {t:g}", policy,
                    {"supervisor": SupervisorConfig(**floor, chatter_threshold_n=t).to_dict()}, s)
                   for cell in SWEEP_CELLS for t in SWEEP_THRESHOLDS for s in split(seeds, p)]
    sweep_records = run_tasks(sweep_tasks, p, "sweep") + [r for r in records if r["cell"] in SWEEP_CELLS
                                                            and r["controller"] == "best constant"]
    result = {
        "about": "scripts/step17_supervisor.py --starts %d --calibration-starts %d --floor-factor %g --out %s"
                 % (args.starts, args.calibration_starts, args.floor_factor, args.out),
        "floor_scale": best * args.floor_factor,
        "object": "A5-pentagon",
        "schedule": {"source": A5_RESULTS + " (step 14's search, 624 episodes)", **sched.to_dict()},
        "best_constant_scale": best, "stable_limit": rec["scan"]["stable_limit"],
        "cells": {**CELLS, **{k: {kk: list(vv) for kk, vv in v.items()} for k, v in BIAS_CELL.items()}},
        "calibration": calibration,
        "controllers": configs, "tares": tares,
        "evaluation_seeds": "evaluation_seed(0..%d)" % (args.starts - 1),
        "summary": summarise(records),
        "sweep": {"thresholds": SWEEP_THRESHOLDS, "summary": summarise(sweep_records)},
        "episodes": len(cal) + len(records) + len(sweep_records),
        "wall_s": time.time() - t0,
        "records": records,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1))
    plot(result, out.with_suffix(".png"))
    for cell, rows in result["summary"].items():
        print(cell)
        for name, row in rows.items():
            vs = row.get("vs_best_constant")
            print(f"  {name:32s} return {row['mean_return']:9.2f}  success {row['success']:.2f}  peak "
                  f"{row['mean_peak_force_n']:6.2f}/{row['max_peak_force_n']:6.2f} N"
                  + (f"  vs const {100 * vs['relative']:+7.1f} % [{100 * vs['relative_interval_90'][0]:+.1f}, "
                     f"{100 * vs['relative_interval_90'][1]:+.1f}]" if vs else "")
                  + (f"  fired {row['fired']:.2f}" if "fired" in row else ""))
    print(f"{result['episodes']} episodes in {result['wall_s']:.0f} s -> {out.with_suffix('.json')}")


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(14, 5.2), gridspec_kw={"width_ratios": [1.6, 1]})
    cells = list(CELLS)
    names = ["schedule", "schedule + supervisor", "schedule + stiffness estimate", "schedule + both",
             "schedule + hair trigger"]
    width = 0.8 / len(names)
    for i, name in enumerate(names):
        vals, lo, hi = [], [], []
        for cell in cells:
            vs = result["summary"][cell][name]["vs_best_constant"]
            v = 100 * vs["relative"]
            vals.append(v)
            clipped = v < -100  # no interval drawn on a clipped bar: it would cover the others
            lo.append(0.0 if clipped else v - 100 * vs["relative_interval_90"][0])
            hi.append(0.0 if clipped else 100 * vs["relative_interval_90"][1] - v)
        x = np.arange(len(cells)) + (i - (len(names) - 1) / 2) * width
        ax.bar(x, np.clip(vals, -100, None), width, yerr=[lo, hi], capsize=2, label=name)
        for xi, v in zip(x, vals):
            if v < -100:
                ax.text(xi, -60, f"{v:.0f} %", rotation=90, ha="center", va="center", fontsize=7,
                        bbox={"facecolor": "white", "edgecolor": "none", "pad": 1})
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(np.arange(len(cells)), cells, rotation=15, fontsize=8)
    ax.set_ylim(-100, 45)
    ax.set_ylabel("gain over the best constant [% of its return] (90 % paired interval)")
    ax.set_title(f"A5, {result['summary']['nominal']['schedule']['starts']} held-out starts per cell, supervisor floor "
                 f"x{result['floor_scale']:.3g} (bars clipped at -100 %)", fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    sweep = result["sweep"]["summary"]
    for cell in SWEEP_CELLS:
        ts = result["sweep"]["thresholds"]
        ys = [100 * sweep[cell][f"threshold {t:g}"]["vs_best_constant"]["relative"] for t in ts]
        bx.plot(ts, np.clip(ys, -100, None), "o-", label=cell)
    bx.axvline(result["calibration"]["chatter_threshold_n"], color="gray", ls="--", label="calibrated threshold")
    bx.axhline(0, color="k", lw=0.8)
    bx.set_ylim(-100, 45)
    bx.set_xlabel("chatter threshold [N] (RMS of the force's second difference, 4 periods)")
    bx.set_ylabel("gain over the best constant [%] (clipped at -100 %)")
    bx.set_title("sensitivity of the chatter supervisor", fontsize=10)
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    import sys

    if sys.argv[1:2] == ["--plot"]:  # redraw OUT.png from OUT.json: --plot OUT
        plot(json.loads(Path(sys.argv[2]).with_suffix(".json").read_text()), Path(sys.argv[2]).with_suffix(".png"))
    else:
        main()
