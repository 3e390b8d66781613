"""The readings of WDPD's weights the paper leaves open (step 9), 5 seeds each, paired with fig8's runs.

Fixed before the run (variants, and the measure: evaluation return on fig8's 100 starts minus fig8's
equal-weight run of the same seed; mean, sd and wins over seeds):
- ``wdpd_per_source``: eq. 20 as printed, each source's weights summing to 1 over the dimensions
  (fig8 uses per dimension, summing to 1 over the sources), from the same Algorithm 1 runs (reweighted,
  no new rollouts);
- ``wdpd_actor_only`` / ``equal_actor_only``: eq. 22 without the critic term (omega_c = 0): whether
  distilling the teachers' critics is what makes the methods alike;
- ``best_teacher``: all weight on the teacher whose own return in the target domain is the best
  (docs/results/wdpd_weights_use.json): what weighting by quality, not by similarity, gives.

    nice .venv/bin/python scripts/wdpd_alternatives.py [--groups A B] [--workers 2]

Needs fig8's JSON and scripts/wdpd_weights_use.py's; writes docs/results/wdpd_alternatives.json.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from app.learning.ddpg import DDPGConfig
from app.learning.experiments import RESULTS_DIR, ExperimentConfig, _job, _labels, _pool_map, _sources, _transfer_job
from app.learning.similarity import SimilarityResult

OUT = RESULTS_DIR / "wdpd_alternatives.json"
VARIANTS = ("wdpd_per_source", "wdpd_actor_only", "equal_actor_only", "best_teacher")


def best_teacher(group: str, quality: dict) -> int:
    """Index (among the group's sources) of the teacher with the best return alone in the target domain."""
    return int(np.argmax([quality[f"{group}{lab}"]["mean_return"] for lab in _labels(group)[2]]))


def jobs_for(cfg: ExperimentConfig, fig8: dict, best: int) -> list[dict]:
    """The variants' transfers; `best` indexes the best teacher among the group's sources."""
    sources = _sources(cfg, _labels(cfg.group)[2])
    out = []
    for s in range(cfg.seeds):
        sim = fig8["similarity"][s]
        out.append(_job(cfg, "alt_wdpd_per_source", "wdpd", s, sources,
                        similarity=SimilarityResult.from_dict(sim).reweighted("per_source").as_dict()))
        out.append({**_job(cfg, "alt_wdpd_actor_only", "wdpd", s, sources, similarity=sim), "transfer": {"omega_c": 0.0}})
        out.append({**_job(cfg, "alt_equal_actor_only", "equal", s, sources), "transfer": {"omega_c": 0.0}})
        out.append(_job(cfg, "alt_best_teacher", "equal", s, [sources[best]]))  # one source: all weight on it
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--groups", nargs="+", default=["A", "B"])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    out = {"about": __doc__.strip().splitlines()[0],
           "command": f"python scripts/wdpd_alternatives.py --groups {' '.join(args.groups)} --workers {args.workers}",
           "groups": json.loads(OUT.read_text()).get("groups", {}) if OUT.is_file() else {}}
    use = json.loads((RESULTS_DIR / "wdpd_weights_use.json").read_text())["groups"]
    for g in args.groups:
        t0 = time.perf_counter()
        fig8 = json.loads((RESULTS_DIR / f"fig8_step8_{g}.json").read_text())
        settings = fig8["settings"]
        cfg = ExperimentConfig(group=g, seeds=settings["seeds"], ddpg=DDPGConfig.from_dict(settings["ddpg"]),
                               eval_starts=100, workers=args.workers)
        best = best_teacher(g, use[g]["teachers_in_target_domain"])
        runs = _pool_map(_transfer_job, jobs_for(cfg, fig8, best), cfg.workers, f"alternatives {g}")
        equal = fig8["summary"]["equal"]["eval_return"]  # by seed
        rows = {}
        for v in VARIANTS:
            rs = sorted((r for r in runs if r["tag"] == f"alt_{v}"), key=lambda r: r["seed"])
            ev = [r["evaluation"]["mean_return"] for r in rs]
            diff = np.subtract(ev, [equal[r["seed"]] for r in rs])
            rows[v] = {"eval_return": ev, "success_rate": [r["evaluation"]["success_rate"] for r in rs],
                       "minus_equal": diff.tolist(), "minus_equal_mean": float(diff.mean()),
                       "minus_equal_sd": float(diff.std(ddof=1)) if len(diff) > 1 else None,
                       "wins_over_equal": int((diff > 0).sum()), "of": len(diff),
                       "wall_s": [round(r["wall_s"], 1) for r in rs]}
            print(g, v, [round(x, 2) for x in ev], f"minus equal {diff.mean():+.2f}", flush=True)
        out["groups"][g] = {"variants": rows, "best_teacher": f"{g}{_labels(g)[2][best]}",
            "equal_eval_return": fig8["summary"]["equal"]["eval_return"], "wall_s": round(time.perf_counter() - t0, 1)}
        OUT.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
