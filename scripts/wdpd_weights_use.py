"""What eq. 20's weights change in WDPD's training (step 9): why WDPD and equal weights can end alike.

Eq. 22's actor term, sum_j sum_i W_i^j MSE(pi^j(s), pi_i^j(s)) with sum_i W_i^j = 1, is smallest
where pi^j(s) is the weighted mean of the teachers, t_W^j(s) = sum_i W_i^j pi_i^j(s). Weights can only
matter as far as they move that target, and only if the student follows its target. Measured, for each
group and seed of a fig8 run (docs/results/fig8_step8_<g>.json, agents under data/experiments/<g>/fig8_<m>/):

- eq. 20's weights against uniform: mean |W - 1/n|, the largest W, the normalised entropy per dimension,
  and the critic term's per-source weight sum_j W_i^j (equal weights give 6/n each);
- on the states the wdpd and equal students visit (deterministic rollouts, --starts starts each): the
  teachers' spread (std over sources of pi_i^j(s)), how far the weights move the target
  (|t_W - t_equal|, and |t_most - t_least| for the one-hot methods), and how far each student is from
  its own target (|pi_wdpd - t_W|, |pi_equal - t_equal|) and from the other student;
- the teachers' quality: each teacher acting alone in the target domain, and the distillation's fixed
  points acted out without training (the equal-weight mean of the teachers' actions, and the
  W-weighted mean of each seed), on fig8's evaluation starts, against the target's best constant; and
  Spearman's rho between each seed's total Sim and the teachers' own returns in the target domain (does
  Algorithm 1 rank the teachers by how well they do on the target?).

The measure was fixed before the run: if |t_W - t_equal| is well below the students' distance to their
own targets, the weights cannot separate WDPD from equal weights through the actor term.

    nice .venv/bin/python scripts/wdpd_weights_use.py [--groups A B] [--starts 5] [--teacher-starts 100]

Writes docs/results/wdpd_weights_use.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from app.learning.agent import load_agent
from app.learning.envs import peg_in_hole
from app.learning.evaluation import evaluate_policy
from app.learning.experiments import RESULTS_DIR, RUNS_DIR, ExperimentConfig, _labels, _sources
from app.learning.seeding import evaluation_seed
from app.learning.wdpd import method_weights
from app.learning.similarity import SimilarityResult
from app.presets import preset

OUT = RESULTS_DIR / "wdpd_weights_use.json"
FIRST_START = 10_000  # rollouts for the states start past fig8's evaluation starts (0-99)


def visited_states(env_fn, policy, starts: int) -> np.ndarray:
    env = env_fn()
    states = []
    for k in range(starts):
        obs, _ = env.reset(seed=evaluation_seed(FIRST_START + k))
        done = False
        while not done:
            states.append(np.asarray(obs, np.float32))
            obs, _, term, trunc, _ = env.step(np.asarray(policy(obs), np.float32))
            done = term or trunc
    return np.stack(states)


def actions(actor, states: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return actor(torch.as_tensor(states)).numpy()


def mixture_policy(teachers: list, weights: np.ndarray):
    """The actor term's minimiser acted out: a^j = sum_i W_i^j pi_i^j(s)."""
    w = torch.as_tensor(np.asarray(weights), dtype=torch.float32)

    def act(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs, np.float32))[None]
        with torch.no_grad():
            return (w * torch.cat([t.actor(x) for t in teachers])).sum(0).numpy()

    return act


def weights_against_uniform(w: np.ndarray) -> dict:
    n = w.shape[0]
    p = np.clip(w, 1e-12, None)
    entropy = -(p * np.log(p)).sum(axis=0) / np.log(n)  # 1 = uniform over sources, per dimension
    return {"mean_abs_minus_uniform": float(np.abs(w - 1.0 / n).mean()), "max": float(w.max()),
            "zeros": int((w < 1e-9).sum()), "entropy_per_dimension": entropy.round(4).tolist(),
            "critic_weight_per_source": w.sum(axis=1).round(4).tolist(), "critic_weight_equal": 6.0 / n}


def seed_row(group: str, seed: int, fig8: dict, teachers: list, env_fn, starts: int) -> dict:
    sim = SimilarityResult.from_dict(fig8["similarity"][seed])
    n = len(teachers)
    w = {m: method_weights(m, n, sim) for m in ("wdpd", "equal", "most", "least")}
    students = {m: load_agent(Path(RUNS_DIR) / group / f"fig8_{m}" / f"seed{seed}") for m in ("wdpd", "equal")}
    states = np.concatenate([visited_states(env_fn, students[m].act, starts) for m in ("wdpd", "equal")])
    teach = np.stack([actions(t.actor, states) for t in teachers])  # sources x states x 6
    target = {m: np.einsum("ij,isj->sj", w[m], teach) for m in w}
    pi = {m: actions(students[m].actor, states) for m in students}
    mean_abs = lambda a: np.abs(a).mean(axis=0).round(4).tolist()  # noqa: E731 - per dimension
    evals = {r["method"]: r["evaluation"]["mean_return"] for r in fig8["runs"] if r["seed"] == seed}
    return {
        "seed": seed, "states": int(len(states)), "weights": weights_against_uniform(w["wdpd"]),
        "teacher_spread": teach.std(axis=0).mean(axis=0).round(4).tolist(),
        "target_shift_wdpd_vs_equal": mean_abs(target["wdpd"] - target["equal"]),
        "target_shift_most_vs_least": mean_abs(target["most"] - target["least"]),
        "student_to_own_target": {m: mean_abs(pi[m] - target[m]) for m in pi},
        "student_wdpd_vs_equal": mean_abs(pi["wdpd"] - pi["equal"]),
        "eval_return": evals, "wdpd_minus_equal": evals["wdpd"] - evals["equal"],
    }


def main() -> None:
    torch.set_num_threads(1)
    ap = argparse.ArgumentParser()
    ap.add_argument("--groups", nargs="+", default=["A", "B"])
    ap.add_argument("--starts", type=int, default=5, help="rollouts per student for the visited states")
    ap.add_argument("--teacher-starts", type=int, default=100, help="evaluation starts of each teacher")
    args = ap.parse_args()
    out = {"about": __doc__.strip().splitlines()[0], "command": "python scripts/wdpd_weights_use.py " + " ".join(
        f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}" for k, v in vars(args).items()),
        "groups": json.loads(OUT.read_text()).get("groups", {}) if OUT.is_file() else {}}
    for g in args.groups:
        t0 = time.perf_counter()
        fig8 = json.loads((RESULTS_DIR / f"fig8_step8_{g}.json").read_text())
        target, _, labels = _labels(g)
        teachers = [load_agent(d) for d in _sources(ExperimentConfig(group=g), labels)]
        env_fn = peg_in_hole(preset(g, target).assembly.to_dict(), None)
        rows = [seed_row(g, s, fig8, teachers, env_fn, args.starts) for s in range(fig8["settings"]["seeds"])]
        best = fig8["constant_baselines"]["best_constant"]["mean_return"]
        policies = {f"{g}{lab}": t.act for lab, t in zip(labels, teachers)}
        policies["mixture_equal"] = mixture_policy(teachers, method_weights("equal", len(teachers), None))
        for r in rows:
            sim = SimilarityResult.from_dict(fig8["similarity"][r["seed"]])
            policies[f"mixture_wdpd_seed{r['seed']}"] = mixture_policy(teachers, method_weights("wdpd", len(teachers), sim))
        quality = {}
        for name, policy in policies.items():
            ev = evaluate_policy(env_fn, policy, args.teacher_starts)
            quality[name] = {"mean_return": ev["mean_return"], "success_rate": ev["success_rate"],
                             "minus_best_constant": ev["mean_return"] - best}
        alone = np.array([quality[f"{g}{lab}"]["mean_return"] for lab in labels])
        rho = [float(spearmanr(np.asarray(fig8["similarity"][r["seed"]]["similarity"]).sum(axis=1), alone)[0])
               for r in rows]
        keys = ("teacher_spread", "target_shift_wdpd_vs_equal", "target_shift_most_vs_least", "student_wdpd_vs_equal")
        out["groups"][g] = {
            "target": target, "sources": labels, "seeds": rows,
            "mean_over_seeds": {k: np.mean([r[k] for r in rows], axis=0).round(4).tolist() for k in keys}
            | {f"student_to_own_target_{m}": np.mean([r["student_to_own_target"][m] for r in rows], axis=0)
               .round(4).tolist() for m in ("wdpd", "equal")},
            "best_constant_return": best, "teachers_in_target_domain": quality,
            "spearman_total_sim_vs_teacher_return": rho,
            "wall_s": round(time.perf_counter() - t0, 1),
        }
        print(g, json.dumps(out["groups"][g]["mean_over_seeds"]), json.dumps(quality), flush=True)
        OUT.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
