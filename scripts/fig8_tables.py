"""Print docs/results.md's tables of Fig. 8 on this task from docs/results/fig8_{A,B}.json.

    python scripts/fig8_tables.py > /tmp/fig8.md
"""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
ORDER = ("cold", "warm_w", "warm_equal", "zero_shot_w", "zero_shot_w_etcl", "target_wdpd", "target_equal", "wdpd",
         "equal", "direct", "best_constant")


def signed(values: list[float]) -> str:
    return ", ".join(f"{v:+.2f}" for v in values)


def main() -> None:
    for g in ("A", "B"):
        path = RESULTS / f"fig8_{g}.json"
        if not path.is_file():
            continue
        d = json.loads(path.read_text())
        n = d["seeds"]
        print(f"\n{d['target']} (sources {', '.join(d['sources'])}), {d['held_out_starts']} held-out starts; "
              f"best constant x{d['best_constant_scale']:.3g}: {d['best_constant_return']:.2f}\n")
        print("| method | target episodes | " + " | ".join(f"seed {s}" for s in range(n))
              + " | mean | above best constant |")
        print("|---|---|" + "---|" * n + "---|---|")
        for m in (*ORDER, *(k for k in d["summary"] if k not in ORDER)):
            if m not in d["summary"]:
                continue
            s = d["summary"][m]
            eps = sorted(set(s["target_episodes"]))
            eps_txt = str(eps[0]) if len(eps) == 1 else f"{eps[0]}-{eps[-1]}"
            by_seed = dict(zip(s.get("seeds", range(n)), s["final_return"]))
            print(f"| {s['label']} | {eps_txt} | " + " | ".join(f"{by_seed[k]:.2f}" if k in by_seed else "-" for k in range(n))
                  + f" | {s['final_return_mean']:.2f} | {s['above_best_constant']}/{s['of']} |")
        p = d["paired_w_minus_equal"]
        scan = d["scan"]["episodes"]

        def budget(b, points) -> str:  # None: not reached by the last budget evaluated
            return str(b) if b is not None else f">{int(points[-1][0]) - scan}"

        budgets = ", ".join(f"{budget(w, pw)}/{budget(e, pe)}" for w, e, pw, pe in zip(
            p["warm_budget_w"], p["warm_budget_equal"], d["methods"]["warm_w"], d["methods"]["warm_equal"]))
        if not d.get("complete", True):
            print(f"\n(searches of seeds {d['search_seeds']} only: the transfer measure lacks {d['search_seeds_missing']})")
        print(f"\nW - equal, paired by seed (0-{n - 1}; the warm start's of seeds {p.get('search_seeds', list(range(n)))}):\n")
        print("| | per seed | mean | W better |\n|---|---|---|---|")
        print(f"| WDPD (held-out return) | {signed(p['wdpd_minus_equal'])} | {p['wdpd_minus_equal_mean']:+.2f} | "
              f"{p['wdpd_wins']}/{n} |")
        print(f"| distillation target (no DDPG) | {signed(p['target_minus_equal_target'])} | "
              f"{p['target_minus_equal_target_mean']:+.2f} | {sum(x > 0 for x in p['target_minus_equal_target'])}/{n} |")
        print(f"| warm start at 0 search episodes | {signed(p['warm_start_minus_equal_at_0'])} | "
              f"{p['warm_start_minus_equal_at_0_mean']:+.2f} | {p['warm_start_wins_at_0']}/{len(p['warm_budget_w'])} |")
        print(f"| warm budget W / equal (episodes) | {budgets} | | |")
        ivs = [w["interval_90"] for w in p["wdpd_minus_equal_per_seed"]]
        print(f"\nWDPD W - equal, 90 % intervals over the starts: "
              + ", ".join(f"[{a:+.2f}, {b:+.2f}]" for a, b in ivs))
        print(f"largest |W - 1/{len(d['sources'])}| per seed: " + ", ".join(f"{x:.2f}" for x in p["w_largest_distance_from_equal"]))
        print(f"student - its distillation target: WDPD {signed(p['wdpd_minus_its_target'])}; "
              f"equal {signed(p['equal_minus_its_target'])}")
        for m, diffs in d.get("ddpg_vs_best_constant", {}).items():
            print(f"{m} - best constant, mean and 90 % interval over the starts, per seed: " + "; ".join(
                f"{x['mean_difference']:+.2f} [{x['interval_90'][0]:+.2f}, {x['interval_90'][1]:+.2f}]" for x in diffs))
        walls = [r["wall_s"] for rs in d["ddpg"].values() for r in rs]
        print(f"DDPG run wall time {min(walls):.0f}-{max(walls):.0f} s each (train + {d['held_out_starts']}-start "
              f"evaluation); the figure's wall {d['wall_s']:.0f} s, {d['cached_runs']} runs reused")


if __name__ == "__main__":
    main()
