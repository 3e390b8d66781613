"""Print the Markdown tables of docs/results.md's step 8 and 9 sections from the committed JSON (run from
the repository root: python scripts/results_tables.py > /tmp/tables.md)."""
import json
from pathlib import Path

R = Path("docs/results")


def per_group(name: str):
    """(group, data) for each group whose `name`_<group>.json exists."""
    for g in ("A", "B"):
        p = R / f"{name}_{g}.json"
        if p.is_file():
            yield g, json.loads(p.read_text())


def schedules() -> None:
    for o in json.loads((R / "schedules.json").read_text())["objects"]:
        print(f"\n{o['object']} ({o['episodes']} starts, seeds {o['first_seed']}+):\n")
        print("| controller | mean return | success | hold RMS N |\n|---|---|---|---|")
        for r in o["rows"]:
            print(f"| {r['controller']} | {r['mean_return']:.2f} | {r['success_rate']:.0%} | {r['end_force_rms_n']:.3f} |")


def fig8() -> None:
    print("\n| group | method | eval return per seed (0-4) | mean | minus best constant (mean) | wins | success |")
    print("|---|---|---|---|---|---|---|")
    for g, d in per_group("fig8_step8"):
        avc = d.get("adaptive_vs_constant")
        if not avc:
            continue
        c = d["constant_baselines"]
        print(f"| {g} | constant ETCL (x1) | {c['constant_etcl']['mean_return']:.2f} | | | | {c['constant_etcl']['success_rate']:.0%} |")
        print(f"| {g} | best constant (x{c['best_constant']['gain_scale']:g}) | {c['best_constant']['mean_return']:.2f} | | | | "
              f"{c['best_constant']['success_rate']:.0%} |")
        for m, s in d["summary"].items():
            a = avc["by_method"][m]
            ev = s["eval_return"]
            print(f"| {g} | {m} | {', '.join(f'{x:.1f}' for x in ev)} | {sum(ev) / len(ev):.2f} | {a['mean']:+.2f} | "
                  f"{a['wins']}/{a['of']} | {min(s['success_rate']):.0%}-{max(s['success_rate']):.0%} |")
    print("\n| group | warm-up mean | threshold (80 %) | episodes per run, direct | WDPD | median direct / WDPD | ratio |")
    print("|---|---|---|---|---|---|---|")
    for g in ("A", "B"):
        p = R / f"fig8_step8_{g}.json"
        if not p.is_file() or "step8_threshold_80" not in json.loads(p.read_text())["headline"]:
            continue
        h = json.loads(p.read_text())["headline"]["step8_threshold_80"]
        e = h["episodes_per_run"]
        print(f"| {g} | {h['warmup_mean_return']:.1f} | {h['threshold']:.1f} | {e['direct']} | {e.get('wdpd')} | "
              f"{h['median']['direct']:g} / {h['median'].get('wdpd')} | {h['ratio_direct_over_wdpd']} |")


def seed_agents() -> None:
    d = json.loads((R / "seed_agents_vs_constant.json").read_text())
    print("\n| seed agent | policy (success) | constant ETCL x1 | best constant | champion |\n|---|---|---|---|---|")
    for r in d["rows"]:
        print(f"| {r['object']} | {r['policy']:.1f} ({r['policy_success']:.0%}) | {r['constant_etcl']:.1f} | "
              f"{r['best_constant']:.1f} (x{r['best_scale']:g}) | {r['champion']} |")


def fig6() -> None:
    import numpy as np

    print("\n| group | target gains | trailing mean at episode 10 | final return | evaluation return per seed | mean | success | hold RMS N |")
    print("|---|---|---|---|---|---|---|---|")
    for g, d in per_group("fig6"):
        for k, s in d["summary"].items():
            runs = sorted((r for r in d["runs"] if r["tag"] == f"fig6_{k}"), key=lambda r: r["seed"])
            ev = [r["evaluation"] for r in runs]
            warm = d["curves"][k]["mean"][d["settings"]["ddpg"]["warmup_episodes"] - 1]
            holds = [e["end_force_rms_n"] for e in ev if e.get("end_force_rms_n") is not None]
            per_seed = ", ".join(f"{e['mean_return']:.1f}" for e in ev)
            print(f"| {g} | {k} | {warm:.2f} | {s['final_return_mean']:.2f} +- {s['final_return_std']:.2f} | "
                  f"{per_seed} | {np.mean([e['mean_return'] for e in ev]):.2f} | "
                  f"{min(e['success_rate'] for e in ev):.0%}-{max(e['success_rate'] for e in ev):.0%} | "
                  f"{np.mean(holds) if holds else float('nan'):.3f} |")


def paired() -> None:
    """Step 9: each method against equal weights (and WDPD against the others), paired by seed."""
    import numpy as np

    print("\n| group | pair | difference per seed (0-4) | mean | sd | better on |")
    print("|---|---|---|---|---|---|")
    for g, d in per_group("fig8_step8"):
        ev = {m: s["eval_return"] for m, s in d["summary"].items()}
        for a, b in (("wdpd", "equal"), ("most", "equal"), ("least", "equal"), ("wdpd", "most"), ("most", "least"),
                     ("equal", "direct")):
            if a in ev and b in ev:
                diff = np.subtract(ev[a], ev[b])
                print(f"| {g} | {a} - {b} | {', '.join(f'{x:+.2f}' for x in diff)} | {diff.mean():+.2f} | "
                      f"{diff.std(ddof=1):.2f} | {int((diff > 0).sum())}/{len(diff)} |")


def fig7() -> None:
    """Step 9's Fig. 7: total Sim per source and seed, the spread ratio, seed 0's W with intervals."""
    for g, d in per_group("fig7"):
        sp = d.get("spread")
        if not sp:
            continue
        names = [f"{g}{lab}" for lab in d["sources"]]
        print(f"\n| source -> {g}{d['target']} | total Sim per seed (0-{len(sp['total_similarity']) - 1}) | "
              f"rank per seed | sum of W (mean over seeds) |\n|---|---|---|---|")
        w = [sum(row) for row in d["mean_weights"]]
        for k, name in enumerate(names):
            print(f"| {name} | {', '.join(f'{t[k]:.2f}' for t in sp['total_similarity'])} | "
                  f"{', '.join(str(r[k]) for r in sp['rank_per_seed'])} | {w[k]:.2f} |")
        print(f"\nspread of total Sim between sources {sp['between_sources_std']:.2f}, between seeds "
              f"{sp['between_seeds_std']:.2f} (ratio {sp['ratio']:.2f}), between seeds after removing each seed's "
              f"mean {sp['between_seeds_std_centred']:.2f} (ratio {sp['ratio_centred']:.2f})")
        first = d["per_seed"][0]
        iv = first["intervals"].get("similarity")
        if iv:
            print(f"\nSim_i^j, seed 0, with its 90 % bootstrap interval:\n\n| source | "
                  + " | ".join(first["dimensions"]) + " |\n|---|" + "---|" * len(first["dimensions"]))
            for k, name in enumerate(names):
                print(f"| {name} | " + " | ".join(f"{v:.2f} [{lo:.2f}, {hi:.2f}]" for v, (lo, hi)
                                                 in zip(first["similarity"][k], iv[k])) + " |")


if __name__ == "__main__":
    schedules()
    fig8()
    seed_agents()
    fig6()
    fig7()
    paired()
