"""Seeded evaluation of a policy: success rate and forces over N starts, and episodes to threshold."""

from __future__ import annotations

import time
from typing import Any, Callable

import gymnasium as gym
import numpy as np

from app.control.etcl import Gains
from app.learning.seeding import evaluation_seed

Policy = Callable[[np.ndarray], np.ndarray]


def evaluate_policy(env_fn: Callable[[], gym.Env], policy: Policy | None, starts: int = 100,
                    on_start: Callable[[int, int], None] | None = None, first: int = 0) -> dict:
    """Run `starts` seeded episodes (start k resets with `evaluation_seed(first + k)`) without exploration noise.

    `policy=None` is the constant-gain controller (a = 0). Returns success_rate, mean_return,
    mean_force_n / mean_moment_nm (mean over all steps of ||F_xyz|| / ||M_xyz|| of the contact
    wrench), peak_force_n (mean over episodes of the episode peak), mean_steps and end_force_rms_n
    (mean over the episodes that reached full depth of the RMS contact force over the hold).
    """
    env = env_fn()
    act_dim = int(np.prod(env.action_space.shape))
    succ, rets, steps, peaks, holds = [], [], [], [], []
    forces, moments = [], []
    for k in range(starts):
        obs, _ = env.reset(seed=evaluation_seed(first + k))
        done, ret, n, peak, info = False, 0.0, 0, 0.0, {}
        while not done:
            action = np.zeros(act_dim, np.float32) if policy is None else np.asarray(policy(obs), np.float32)
            obs, r, term, trunc, info = env.step(action)
            w = np.asarray(info.get("contact_wrench", np.zeros(6)), float)
            f = float(np.linalg.norm(w[:3]))
            forces.append(f)
            moments.append(float(np.linalg.norm(w[3:])))
            peak = max(peak, f)
            ret += float(r)
            n += 1
            done = term or trunc
        succ.append(bool(info.get("success", False)))
        if info.get("end_force_rms_n") is not None:
            holds.append(float(info["end_force_rms_n"]))
        rets.append(ret)
        steps.append(n)
        peaks.append(peak)
        if on_start is not None:
            on_start(k + 1, starts)
    env.close()
    return {
        "starts": starts,
        "success_rate": float(np.mean(succ)),
        "mean_return": float(np.mean(rets)),
        "mean_force_n": float(np.mean(forces)),
        "mean_moment_nm": float(np.mean(moments)),
        "peak_force_n": float(np.mean(peaks)),
        "mean_steps": float(np.mean(steps)),
        "end_force_rms_n": float(np.mean(holds)) if holds else None,
        "per_start": {"return": [float(r) for r in rets], "peak_force_n": [float(p) for p in peaks],
                      "success": [bool(v) for v in succ]},
    }


def _evaluate_task(task: dict, on_start: Callable[[int, int], None] | None = None) -> dict:
    """One evaluation of `evaluate_concurrently`, in whatever process runs it (a policy on one torch
    thread in either, so that its numbers do not depend on where it ran)."""
    from app.learning.envs import peg_in_hole

    # step 17: a task's optional "safety" (the supervisor and tare, `SafetyConfig.to_dict()`) runs in the env
    env_fn = peg_in_hole(task["object"], Gains.from_dict(task["gains"]), safety=task.get("safety"))
    policy = task.get("policy")
    if policy is None:
        return evaluate_policy(env_fn, None, int(task["starts"]), on_start=on_start)
    if "schedule" in policy:
        from app.control.schedule import GainSchedule

        return evaluate_policy(env_fn, GainSchedule.from_dict(policy["schedule"]).action, int(task["starts"]),
                               on_start=on_start)
    import torch

    from app.learning.agent import load_agent

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return evaluate_policy(env_fn, load_agent(policy["agent_dir"]).act, int(task["starts"]), on_start=on_start)
    finally:
        torch.set_num_threads(threads)


def _evaluate_in_pool(task: dict) -> dict:
    """`_evaluate_task` in a pool process: one OpenMP thread each, the pool is the parallelism."""
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return _evaluate_task(task)


def evaluate_concurrently(tasks: dict[str, dict], processes: int = 1,
                          on_done: Callable[[int, int], None] | None = None,
                          check: Callable[[], None] | None = None) -> dict[str, dict]:
    """`evaluate_policy` of several controllers on the same starts, over up to `processes` spawned
    processes (each evaluation is independent and resets from its own seeds, so the numbers are the
    same however they are spread). A task: {"object", "gains" (a dict), "starts", "policy"}, with
    policy None (the constant gains), {"schedule": GainSchedule dict} or {"agent_dir": path}.
    `on_done(done, total)` is called in this process as evaluations finish (and every 5 s), `check()`
    after every start in this process and every second while the pool runs: it raises to stop them all
    (a job's cancel; the pool's processes are ended, not left to finish their starts). Fewer than
    `POOL_MIN_EPISODES` episodes in all run in this process: a spawned process's imports and env
    build (about 1.5 s of CPU each) would cost more than the episodes."""
    from app.learning.schedule_episodes import POOL_MIN_EPISODES

    names = list(tasks)
    episodes = sum(int(t["starts"]) for t in tasks.values())
    if processes <= 1 or len(names) <= 1 or episodes < POOL_MIN_EPISODES:
        out = {}
        for k, name in enumerate(names):
            out[name] = _evaluate_task(tasks[name], on_start=(lambda _k, _n: check()) if check is not None else None)
            if on_done is not None:
                on_done(k + 1, len(names))
        return out
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    pool = ProcessPoolExecutor(min(processes, len(names)), mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = {pool.submit(_evaluate_in_pool, tasks[name]): name for name in names}
        out, pending = {}, set(futures)
        reported = time.monotonic()
        while pending:
            done, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for f in done:
                out[futures[f]] = f.result()
            if check is not None:
                check()
            if on_done is not None and (done or time.monotonic() - reported >= 5.0):
                on_done(len(out), len(names))  # also every 5 s while waiting: the caller renews its lease there
                reported = time.monotonic()
        return {name: out[name] for name in names}
    except BaseException:
        # a cancel (or an error): the running evaluations are of no use now, and one of 1,000 starts takes minutes
        terminate_pool(pool)
        raise
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def terminate_pool(pool: Any) -> None:
    """End a `ProcessPoolExecutor`'s processes now (their running tasks are lost): the executor has no public
    way to do it before Python 3.14's `terminate_workers`."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()


#: the best-constant search when no constant scan is given (step 8's): scales of the ETCL gains tried on
#: `BEST_CONSTANT_SEARCH_STARTS` starts of their own (after the evaluation's, so that the choice is not
#: fitted to the starts it is judged on). Jobs use step 14's constant scan instead (`schedule_search`).
BEST_CONSTANT_SCALES = (0.5, 0.71, 1.41, 2.0)
BEST_CONSTANT_SEARCH_STARTS = 10
#: the rule that picks what ships, stated where the result is shown
CHAMPION_RULE = ("the highest mean return on the evaluation's seeded starts (never the search's), ties broken "
                 "by the lower mean peak contact force")


def champion_of(candidates: dict[str, dict]) -> str:
    """The name of the candidate with the highest mean return, ties broken by the lower peak force."""
    return max(candidates, key=lambda k: (candidates[k]["mean_return"], -candidates[k]["peak_force_n"]))


def paired_difference(a: dict, b: dict, resamples: int = 2000, seed: int = 0) -> dict:
    """a - b on the same starts: mean return difference with a 90 % bootstrap interval, the relative gain
    against |b|'s mean, and the fraction of starts where a is better."""
    ra, rb = np.asarray(a["per_start"]["return"]), np.asarray(b["per_start"]["return"])
    d = ra - rb
    rng = np.random.default_rng(seed)
    boot = d[rng.integers(0, len(d), (resamples, len(d)))].mean(axis=1)
    lo, hi = np.quantile(boot, [0.05, 0.95])
    return {"mean_difference": float(d.mean()), "interval_90": [float(lo), float(hi)],
            "relative": float(d.mean() / abs(rb.mean())) if rb.mean() else None,
            "fraction_better": float(np.mean(d > 0)), "starts": int(len(d))}


def constant_baselines(env_for: Callable[[Gains], Callable[[], gym.Env]], gains: Gains, starts: int, policy_eval: dict | None,
                       on_start: Callable[[int, int], None] | None = None, scan: dict | None = None,
                       schedule: dict | None = None, schedule_eval: Callable[[], dict] | None = None,
                       evaluated: dict[str, dict] | None = None) -> dict:
    """The constant controller at the ETCL gains and at the best constant scale, the searched schedule
    when there is one, and the policy when there is one, all on the same seeded starts; the champion
    of them (the controller that ships, `CHAMPION_RULE`) and its paired difference to the best constant.

    `env_for(gains)` makes an env factory with those gains. `scan` (a `ScanResult` dict) gives the
    best scale; without it step 8's small search picks it. `schedule_eval()` evaluates the schedule
    `schedule` (its dict) on the same starts. `evaluated` holds evaluations already run on the same
    starts (`evaluate_concurrently`), by key: constant_etcl, best_constant (at the scan's best scale),
    schedule; whatever it lacks runs here. Returns {"baselines", "champion", "champion_rule",
    "vs_best_constant"}.
    """
    evaluated = evaluated or {}
    etcl = evaluated.get("constant_etcl") or evaluate_policy(env_for(gains), None, starts, on_start=on_start)
    if scan is not None:
        scale = float(scan["best_scale"])
        search_record = {"starts": scan["starts"], "seed_range": "search_seed(0...)", "stable_limit": scan["stable_limit"],
                         "mean_return": {f"{r['scale']:.4g}": r["mean_return"] for r in scan["rows"]}}
    else:
        search = {s: evaluate_policy(env_for(gains.scaled(s)), None, BEST_CONSTANT_SEARCH_STARTS, first=starts)["mean_return"]
                  for s in (1.0, *BEST_CONSTANT_SCALES)}
        scale = max(search, key=search.get)
        search_record = {"starts": BEST_CONSTANT_SEARCH_STARTS, "first_seed": evaluation_seed(starts),
                         "mean_return": {f"{k:g}": v for k, v in sorted(search.items())}}
    best = etcl if scale == 1.0 else evaluated.get("best_constant") or \
        evaluate_policy(env_for(gains.scaled(scale)), None, starts, on_start=on_start)
    best = {**best, "gain_scale": scale, "gains": gains.scaled(scale).as_dict(), "search": search_record}
    baselines = {"constant_etcl": {**etcl, "gain_scale": 1.0, "gains": gains.as_dict()}, "best_constant": best}
    if schedule is not None and (schedule_eval is not None or "schedule" in evaluated):
        baselines["schedule"] = {**(evaluated.get("schedule") or schedule_eval()), "schedule": schedule,
                                 "gains": gains.as_dict()}
    candidates = dict(baselines)
    if policy_eval is not None:
        candidates["policy"] = policy_eval
    champion = champion_of(candidates)
    out = {"baselines": baselines, "champion": champion, "champion_rule": CHAMPION_RULE}
    if champion != "best_constant" and "per_start" in candidates[champion]:
        out["vs_best_constant"] = paired_difference(candidates[champion], best)
    return out


def moving_average(returns: list[float], window: int = 10) -> np.ndarray:
    """Trailing mean over up to `window` episodes (shorter at the start)."""
    r = np.asarray(returns, float)
    c = np.cumsum(np.insert(r, 0, 0.0))
    idx = np.arange(1, len(r) + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)


def threshold_of(final_return: float, fraction: float = 0.9) -> float:
    """"`fraction` of the final return", read for returns of either sign as final - (1 - fraction) |final|.

    Rewards here are negative (eq. 11), where 0.9 x final would be above the final itself; this
    reading gives 0.9 x final for positive returns and the same 10 % margin below for negative ones.
    """
    return final_return - (1.0 - fraction) * abs(final_return)


def episodes_to_threshold(returns: list[float], threshold: float, window: int = 10, after: int = 0) -> int | None:
    """First episode (1-based) at which the moving average return reaches `threshold`; None if never.

    `after` > 0 counts only moving averages over `window` episodes that all come after the first
    `after` episodes (the warm-up of uniform random actions, which can reach a lax threshold by chance).
    """
    ma = moving_average(returns, window)
    first = after + window - 1 if after > 0 else 0
    hits = np.nonzero(ma[first:] >= threshold)[0]
    return int(hits[0]) + first + 1 if len(hits) else None


def final_return(returns: list[float], window: int = 10) -> float:
    """Mean return of the last `window` episodes."""
    return float(np.mean(returns[-window:]))
