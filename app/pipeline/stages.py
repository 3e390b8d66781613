"""The reconfiguration pipeline's stages as plain functions.

    etcl -> similarity (one part per source, in parallel) -> transfer -> schedule -> evaluate -> package

The schedule stage (step 14) scans constant scales of the ETCL gains (the best constant and the
object's stable limit) and searches a bounded gain schedule with CMA-ES beside the paper's learner;
`method = "schedule"` runs it alone (no similarity, no transfer), `schedule_episodes = 0` skips the
search (the scan still runs: it is the best constant's search).

Each stage reads what earlier stages wrote into `job.result`, writes its own key, and is safe to run
twice: a stage whose key is present is skipped, training resumes from its checkpoint in the job's
folder, and packaging creates the controller only if the job has none (a unique constraint backs
that up). A source-training job (`kind = train`) runs `train -> evaluate -> store_agent`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from app.control.etcl import Gains, Reference, reconfigure
from app.pipeline import jobs
from app.pipeline.context import PipelineContext
from app.pipeline.sources import PipelineInputError, load_agent_from_store, load_controller, load_object
from app.registry.models import Artefact, Controller, Job

RECONFIGURE_STAGES = ("etcl", "similarity", "transfer", "schedule", "evaluate", "package")
TRAIN_STAGES = ("train", "evaluate", "store_agent")
#: Fraction of the whole job at which each stage starts and ends (for the progress bar).
SPANS = {
    "etcl": (0.0, 0.02), "similarity": (0.02, 0.15), "transfer": (0.15, 0.55), "train": (0.0, 0.85),
    "baseline": (0.55, 0.55), "schedule": (0.55, 0.8),
    "evaluate": (0.8, 0.97), "package": (0.97, 1.0), "store_agent": (0.97, 1.0),
}
#: how a controller's name says what shipped
SHIPPED_LABEL = {"policy": "learned policy", "schedule": "gain schedule", "best_constant": "best constant gains",
                 "constant_etcl": "ETCL gains"}
#: the search budget a job gets when it names none (docs/results.md, "Step 14": the budget curve's rule, fixed
#: before the run, picks the smallest budget within 1 point of the largest's median gain: 960)
DEFAULT_SCHEDULE_EPISODES = 960
#: the search's budget when it starts from the sources' schedules (step 15, docs/results.md "Step 15")
DEFAULT_WARM_SCHEDULE_EPISODES = 240
#: which reading of the sources picks the warm start when a job names none (`source_reading`). The rule,
#: fixed before the run of step 15's transfer measure (docs/results.md "Step 15"): the reading whose warm
#: start has the smaller mean warm budget over the 20 target-seeds (one that never reaches the cold
#: search's return counts as 289, one past the largest budget tried); a tie keeps the paper's. Measured:
#: transfer 60.2, similarity (Algorithm 1's W) 69.8; equal weights, which the rule did not compare, 33.7.
DEFAULT_SOURCE_READING = "transfer"
NEEDS_SIMILARITY = ("wdpd", "most", "least")
TEST_TRACE_POINTS = 400


@dataclass
class JobView:
    """What a stage needs of the job row (read once, not held open)."""

    id: int
    kind: str
    params: dict[str, Any]
    result: dict[str, Any]
    target_object_id: int | None


def view(ctx: PipelineContext, job_id: int) -> JobView:
    with ctx.db.session() as s:
        job = s.get(Job, job_id)
        if job is None:
            raise jobs.LeaseLost(f"job {job_id} no longer exists")
        return JobView(job.id, job.kind, dict(job.params or {}), dict(job.result or {}), job.target_object_id)


def progress(stage: str, fraction: float) -> float:
    lo, hi = SPANS[stage]
    return float(lo + (hi - lo) * min(max(fraction, 0.0), 1.0))


def set_result(ctx: PipelineContext, job_id: int, key: str, value: Any) -> None:
    jobs.update_result(ctx.db, job_id, lambda r: r.__setitem__(key, value))


# ------------------------------------------------------------------------------------------ etcl


def run_etcl(ctx: PipelineContext, job: JobView) -> None:
    target = load_object(ctx.db, job.target_object_id)
    sources = [load_controller(ctx.db, cid) for cid in job.params["source_controller_ids"]]
    with np.errstate(over="ignore", under="ignore", divide="ignore", invalid="ignore"):
        res = reconfigure(target, [Reference(s.assembly, s.gains) for s in sources], job.params.get("law", "theorem"))
    out = res.as_dict()
    for entry, src in zip(out["per_reference"], sources):
        entry["controller_id"] = src.id
        # a source stored before the API bounded gains (1e308 overflows K * g_source / g_target) fails the
        # job with its id here, not later as a JSON error of the result's write
        if not all(np.isfinite(v) and v > 0 for v in entry["gains"].values()):
            raise PipelineInputError(f"source_controller_ids: controller {src.id} ({src.name}): its gains give no "
                                     "finite ETCL prediction for this target")
    if not all(np.isfinite(v) and v > 0 for v in out["gains"].values()):
        raise PipelineInputError("source_controller_ids: the sources' ETCL predictions have no finite geometric mean")
    set_result(ctx, job.id, "etcl", out)


def job_gains(job: JobView) -> Gains:
    return Gains.from_dict(job.result["etcl"]["gains"])


# ------------------------------------------------------------------------------------ similarity


def env_factory(assembly_dict: dict, gains: Gains):
    from app.learning.envs import peg_in_hole

    return peg_in_hole(assembly_dict, gains)


def ddpg_config(job: JobView):
    from app.learning.ddpg import DDPGConfig

    episodes = int(job.params.get("episodes", 200))
    default = DDPGConfig()
    return DDPGConfig(episodes=episodes, seed=int(job.params.get("seed", 0)),
                      warmup_episodes=min(default.warmup_episodes, max(1, episodes // 5)) if episodes > 1 else 0)


def target_policy(job: JobView):
    """The target's initial actor: the one DDPG starts from with this seed (the warm-up does not change it)."""
    from app.learning.agent import Agent
    from app.learning.ddpg import init_networks
    from app.learning.networks import Critic

    cfg = ddpg_config(job)
    actor, _ = init_networks(cfg.network(), cfg.seed)
    return Agent(actor=actor, critic=Critic(cfg.network())).act


def run_similarity_part(ctx: PipelineContext, job: JobView, source_id: int) -> dict:
    """Algorithm 1 for one source (N in the target domain, the graphs in the domains its settings name), with its per-start values."""
    from app.learning.similarity import SimilarityConfig, evaluate_similarity

    target = load_object(ctx.db, job.target_object_id)
    src = load_controller(ctx.db, source_id)
    agent = load_agent_from_store(ctx.store, src)
    env_fn = env_factory(target.to_dict(), job_gains(job))
    samples = int(job.params.get("similarity_samples", SimilarityConfig.samples))
    cfg = SimilarityConfig(seed=int(job.params.get("seed", 0)), samples=samples, episodes=min(SimilarityConfig.episodes, samples))

    def on_progress(done: int, total: int) -> None:
        jobs.heartbeat(ctx.db, job.id, None, ctx.lease_s)

    source = (src.name, agent.act, env_factory(src.assembly.to_dict(), src.gains))  # the source's own domain
    res = evaluate_similarity(env_fn, [source], target_policy(job), cfg, on_progress=on_progress)
    return res.as_dict()


def combine_similarity(job: JobView) -> dict:
    """Recompute eq. 17-20 and the intervals over all sources from the parts' per-start values (same
    seed, same target starts, so the bootstrap resamples the same start indices for every source and
    upsilon's rule sees all sources). A part from before per-start values were kept is stacked as is."""
    from app.learning.similarity import result_from_samples, similarity_weights

    ids = job.params["source_controller_ids"]
    parts = [job.result["similarity_parts"][str(i)] for i in ids]
    first = parts[0]
    names = [p["sources"][0] for p in parts]
    env_steps = int(sum(p.get("env_steps", 0) for p in parts))
    wall_s = float(sum(p.get("wall_s", 0.0) for p in parts))
    if all(p.get("per_start") for p in parts):
        per_start = {k: [p["per_start"][k][0] for p in parts] for k in ("n_step", "phi_graph", "phi_ref")}
        res = result_from_samples(names, per_start, first.get("settings", {}), env_steps, wall_s).as_dict()
        del res["per_start"]  # the parts keep them: the served record stays small
        return {**res, "source_controller_ids": ids}
    combined = {
        "sources": names,
        "source_controller_ids": ids,
        "dimensions": first["dimensions"],
        "n_step_reward": [p["n_step_reward"][0] for p in parts],
        "graph_term": [p["graph_term"][0] for p in parts],
        "similarity": [p["similarity"][0] for p in parts],
        "graphs": {k: v for p in parts for k, v in p.get("graphs", {}).items()},
        "settings": first.get("settings", {}),
        "env_steps": env_steps,
        "wall_s": wall_s,
    }
    norm = combined["settings"].get("weight_norm", "per_dimension")
    combined["weights"] = similarity_weights(np.asarray(combined["similarity"]), norm).tolist()
    return combined


# -------------------------------------------------------------------------------------- training


def _episode_callback(ctx: PipelineContext, job_id: int, stage: str) -> Callable:
    t0 = time.monotonic()
    first: list[int] = []
    returns: list[float] = []  # kept in `live`, so that a cancelled or failed job still shows its curve

    def on_episode(episode: int, n_episodes: int, episode_return: float, info: dict) -> bool:
        if not first:
            first.append(episode - 1)
        done_here = episode - first[0]
        returns.append(float(episode_return))
        eta = (time.monotonic() - t0) / max(done_here, 1) * (n_episodes - episode)
        live = {"episode": episode, "episodes": n_episodes, "last_return": float(episode_return), "eta_s": float(eta),
                "stage": stage, "first_episode": first[0] + 1, "returns": returns}
        jobs.update_result(ctx.db, job_id, lambda r: r.__setitem__("live", live))
        jobs.heartbeat(ctx.db, job_id, ctx.owner, ctx.lease_s, stage=stage,
                       progress=progress(stage, episode / n_episodes),
                       message=f"episode {episode}/{n_episodes}, return {episode_return:.1f}, about {eta:.0f} s left")
        return True

    return on_episode


def _training_record(method: str, res, cfg) -> dict:
    """What `job.result["training"]` (and `["baseline"]`) holds of a `ddpg.TrainResult`."""
    return {"method": method, "returns": res.returns, "warmup_episodes": cfg.warmup_episodes,
            "episodes": cfg.episodes, "env_steps": res.env_steps, "updates": res.updates,
            "resumed_from_episode": res.resumed_from, "train_wall_s": res.train_wall_s}


def run_transfer(ctx: PipelineContext, job: JobView) -> None:
    """WDPD (or a baseline) from the source agents, resuming from the job's checkpoint."""
    from app.learning.agent import save_agent
    from app.learning.similarity import SimilarityResult
    from app.learning.wdpd import TransferConfig, transfer

    out = ctx.job_dir(job.id) / "agent"
    target = load_object(ctx.db, job.target_object_id)
    srcs = [load_controller(ctx.db, cid) for cid in job.params["source_controller_ids"]]
    sources = [(s.name, load_agent_from_store(ctx.store, s)) for s in srcs]
    method = job.params.get("method", "wdpd")
    sim = job.result.get("similarity")
    similarity = SimilarityResult.from_dict({k: v for k, v in sim.items() if k != "source_controller_ids"}) if sim else None
    cfg = ddpg_config(job)
    gains = job_gains(job)
    env_fn = env_factory(target.to_dict(), gains)
    res = transfer(env_fn, sources, cfg, TransferConfig(method=method), similarity=similarity,
                   on_episode=_episode_callback(ctx, job.id, "transfer"), checkpoint_dir=ctx.job_dir(job.id) / "checkpoint")
    record = {
        "method": method, "object": target.to_dict(), "gains": gains.as_dict(), "settings": cfg.as_dict(),
        "sources": [n for n, _ in sources], "source_controller_ids": job.params["source_controller_ids"],
        "weights": None if res.weights is None else res.weights.tolist(), "episode_returns": res.train.returns,
        "job_id": job.id,
    }
    save_agent(out, res.train.actor, res.train.critic, record)
    set_result(ctx, job.id, "training", _training_record(method, res.train, cfg))


def run_baseline(ctx: PipelineContext, job: JobView) -> None:
    """Direct training on the target with the same budget and seed (the Fig. 8 comparison), on request."""
    from app.learning.ddpg import train

    target = load_object(ctx.db, job.target_object_id)
    cfg = ddpg_config(job)
    res = train(env_factory(target.to_dict(), job_gains(job)), cfg,
                on_episode=_episode_callback(ctx, job.id, "baseline"),
                checkpoint_dir=ctx.job_dir(job.id) / "baseline-checkpoint")
    set_result(ctx, job.id, "baseline", _training_record("direct", res, cfg))


def run_train(ctx: PipelineContext, job: JobView) -> None:
    """DDPG for a source controller's own object, with its gains (kind = train)."""
    from app.learning.agent import save_agent
    from app.learning.ddpg import train

    src = load_controller(ctx.db, job.params["controller_id"])
    cfg = ddpg_config(job)
    env_fn = env_factory(src.assembly.to_dict(), src.gains)
    res = train(env_fn, cfg, on_episode=_episode_callback(ctx, job.id, "train"),
                checkpoint_dir=ctx.job_dir(job.id) / "checkpoint")
    save_agent(ctx.job_dir(job.id) / "agent", res.actor, res.critic,
               {"method": "ddpg", "object": src.assembly.to_dict(), "gains": src.gains.as_dict(),
                "settings": cfg.as_dict(), "episode_returns": res.returns, "job_id": job.id})
    set_result(ctx, job.id, "training", _training_record("ddpg", res, cfg))


# -------------------------------------------------------------------------------------- schedule


def search_processes(ctx: PipelineContext) -> int:
    """Processes the schedule search's episodes run on (REFIT_SEARCH_PROCESSES; default: the cores, at most 4)."""
    import os

    n = ctx.settings.search_processes or min(4, os.cpu_count() or 1)
    return max(1, int(n))


def schedule_configs(params: dict[str, Any], warm: bool = False):
    """The constant scan's and the search's settings for a job's params (ScanConfig, ScheduleSearchConfig);
    without `schedule_episodes`, the default budget of a cold or a warm-started search."""
    from app.learning.schedule_search import ScanConfig, ScheduleSearchConfig

    episodes = params.get("schedule_episodes")
    if episodes is None:
        episodes = DEFAULT_WARM_SCHEDULE_EPISODES if warm else DEFAULT_SCHEDULE_EPISODES
    return (ScanConfig(starts=int(params.get("scan_starts", ScanConfig.starts))),
            ScheduleSearchConfig(episodes=int(episodes), seed=int(params.get("seed", 0))))


def schedule_sources(ctx: PipelineContext, job: JobView) -> list:
    """The job's sources that carry a schedule of their own that beats their best constant (step 15),
    as `SourceSchedule`s with their controller ids; empty for a cold search (`schedule_start` "cold", or
    no such source). A source whose schedule does not beat its constant is no teacher unless
    `schedule_start` is "sources"."""
    from app.control.schedule import GainSchedule
    from app.learning.schedule_transfer import SourceSchedule

    start = job.params.get("schedule_start", "auto")
    if job.kind == "train" or start == "cold":
        return []
    out = []
    for cid in job.params.get("source_controller_ids") or []:
        src = load_controller(ctx.db, int(cid))
        meta = src.schedule_search or {}
        if src.schedule is None or not meta.get("stable_limit"):
            continue
        if not meta.get("beats_best_constant") and start != "sources":
            continue
        out.append((int(cid), SourceSchedule(src.name, GainSchedule.from_dict(src.schedule), float(meta["stable_limit"]))))
    return out


def warm_start(job: JobView, sources: list, scan, cold_sigma: float, run, scan_cfg) -> tuple[Any, float, dict]:
    """The search's start and step size from the sources' schedules (`app.learning.schedule_transfer`).
    `source_reading` "similarity": their mixture in units of each object's stable limit with Algorithm
    1's W when the job ran it (else equal weights), and the spread of their disagreement; "transfer":
    each source's schedule tried on the scan's starts (`run`, `scan_cfg`), the best one alone as the
    start and the sources' spread around it."""
    from app.learning import schedule_transfer as tr
    from app.learning.schedule_search import ParameterSpace

    ids = [cid for cid, _ in sources]
    schedules = [s for _, s in sources]
    space = ParameterSpace(scan.bounds())
    if (job.params.get("source_reading") or DEFAULT_SOURCE_READING) == "transfer":
        scores = tr.transfer_reading(run, schedules, scan.bounds(), scan.stable_limit, scan_cfg.seeds())
        start, sigma0, best = tr.transfer_start(schedules, scores, space, scan.stable_limit, cold_sigma)
        record = {"from": "sources", "weights": "transfer", "source_controller_ids": ids,
                  "sources": [s.name for s in schedules], "transfer_returns": scores, "picked": schedules[best].name,
                  "sigma0": sigma0, "schedule": start.to_dict(), "cold_budget": DEFAULT_SCHEDULE_EPISODES}
        return start, sigma0, record
    sim = job.result.get("similarity") or {}
    sim_ids = [int(i) for i in sim.get("source_controller_ids", [])]
    if sim.get("weights") and all(i in sim_ids for i in ids):
        W = np.asarray([sim["weights"][sim_ids.index(i)] for i in ids], float)
        kind = "similarity"
    else:
        W, kind = tr.equal_weights(len(ids)), "equal"
    weights = tr.parameter_weights(W)
    start = tr.mixture(schedules, weights, scan.bounds(), scan.stable_limit)
    sigma0 = tr.spread(schedules, weights, space, scan.stable_limit, cold_sigma)
    record = {"from": "sources", "weights": kind, "source_controller_ids": ids, "sources": [s.name for s in schedules],
              "parameter_weights": weights.tolist(), "sigma0": sigma0, "schedule": start.to_dict(),
              "cold_budget": DEFAULT_SCHEDULE_EPISODES}
    return start, sigma0, record


def schedule_runner(ctx: PipelineContext, job: JobView, assembly: dict, gains: dict):
    """Where the search's episodes run: on the cluster (REFIT_BROKER_URL set) over its workers, chunk by
    chunk (app/pipeline/schedule_fanout.py); embedded, on this worker's local process pool."""
    check = jobs.CancelCheck(ctx.db, job.id, ctx.owner)  # after every episode: a cancel stops the scan too
    if ctx.settings.broker_url:
        from app.pipeline.schedule_fanout import ClusterEpisodes

        return ClusterEpisodes(ctx, job.id, assembly, gains, check=check)
    from app.learning.schedule_episodes import ScheduleEpisodes

    return ScheduleEpisodes(assembly, gains, processes=search_processes(ctx), check=check)


def run_schedule(ctx: PipelineContext, job: JobView) -> None:
    """The constant scan and the schedule search (CMA-ES), resuming from the job's checkpoint."""
    from app.learning.schedule_search import CHECKPOINT, ScanResult, constant_scan, search_schedule

    target = load_object(ctx.db, job.target_object_id)
    sources = schedule_sources(ctx, job)
    scan_cfg, cfg = schedule_configs(job.params, warm=bool(sources))
    t0 = time.monotonic()

    def on_generation(done: int, total: int, record: dict) -> bool:
        eta = (time.monotonic() - t0) / max(done, 1) * (total - done)
        live = {"schedule_episode": done, "schedule_episodes": total, "best_fitness": record["best_fitness"], "eta_s": eta}
        jobs.update_result(ctx.db, job.id, lambda r: r.__setitem__("live", live))
        jobs.heartbeat(ctx.db, job.id, ctx.owner, ctx.lease_s, stage="schedule",
                       progress=progress("schedule", 0.2 + 0.8 * done / max(total, 1)),
                       message=f"schedule search: {done}/{total} episodes, best objective {record['best_fitness']:.2f}, "
                               f"about {eta:.0f} s left")
        return True

    checkpoint = ctx.job_dir(job.id) / "schedule-checkpoint"
    with schedule_runner(ctx, job, target.to_dict(), job_gains(job).as_dict()) as run:
        resuming = (checkpoint / CHECKPOINT).is_file()  # the checkpoint holds the scan (search_schedule reads it too)
        scan = ScanResult.from_dict(json.loads((checkpoint / CHECKPOINT).read_text())["scan"]) if resuming \
            else constant_scan(run, scan_cfg)
        jobs.heartbeat(ctx.db, job.id, ctx.owner, ctx.lease_s, stage="schedule", progress=progress("schedule", 0.2),
                       message="resuming the schedule search" if resuming else "constant scan done")
        start, warm = None, None
        if sources:
            start, sigma0, warm = warm_start(job, sources, scan, cfg.sigma0, run, scan_cfg)
            cfg = replace(cfg, sigma0=sigma0)
        res = search_schedule(run, cfg, scan_cfg, checkpoint_dir=checkpoint, on_generation=on_generation, scan=scan,
                              start=start)
        fan_out = run.tally() if hasattr(run, "tally") else None  # only the cluster's runner has chunks
    out = res.to_dict()
    if fan_out is not None:
        out["fan_out"] = fan_out  # which workers ran the episodes (the cluster's chunks)
    out["config"] = cfg.to_dict()
    out["start"] = warm or {"from": "best_constant"}
    if warm is not None:
        out["start"]["episodes_saved"] = max(0, DEFAULT_SCHEDULE_EPISODES - cfg.episodes)
    # a budget below one generation (48 episodes) searches nothing; a warm start is a schedule even so
    out["searched"] = cfg.generations > 0 or warm is not None
    set_result(ctx, job.id, "schedule", out)
    if fan_out is not None:  # the records are in the result now (housekeeping removes what a crash here leaves)
        from app.pipeline.schedule_fanout import forget

        forget(ctx.db, [job.id])


# ------------------------------------------------------------------------------------ evaluation


def _trace(env_fn, policy, seed: int) -> dict:
    """One seeded test episode: force, moment and gains over time, and the TCP path (Fig. 9-10)."""
    env = env_fn()
    dt = float(getattr(getattr(env.unwrapped, "config", None), "control_period_s", 0.01))
    obs, _ = env.reset(seed=seed)
    rows, done, info = [], False, {}
    while not done:
        obs, _, term, trunc, info = env.step(np.asarray(policy(obs), np.float32))
        rows.append((np.asarray(info.get("contact_wrench", np.zeros(6)), float),
                     np.asarray(info.get("gains_effective", np.zeros(6)), float),
                     np.asarray(info.get("tcp", np.zeros(6)), float)))
        done = term or trunc
    env.close()
    keep = np.unique(np.linspace(0, len(rows) - 1, min(len(rows), TEST_TRACE_POINTS)).round().astype(int))
    return {
        "t_s": [float((i + 1) * dt) for i in keep],
        "force_n": [rows[i][0][:3].tolist() for i in keep],
        "moment_nm": [rows[i][0][3:].tolist() for i in keep],
        "gains_effective": [rows[i][1].tolist() for i in keep],
        "tcp_m": [rows[i][2][:3].tolist() for i in keep],
        "steps": len(rows),
        "success": bool(info.get("success", False)),
    }


def run_evaluate(ctx: PipelineContext, job: JobView) -> None:
    """Every candidate controller on the same seeded starts (in parallel over the search's processes),
    the champion, and a test episode of what ships."""
    from app.control.schedule import GainSchedule
    from app.learning.agent import load_agent
    from app.learning.evaluation import constant_baselines, evaluate_concurrently

    agent_dir = ctx.job_dir(job.id) / "agent"
    agent = load_agent(agent_dir) if has_agent(job) else None
    if job.kind == "train":
        src = load_controller(ctx.db, job.params["controller_id"])
        obj, gains = src.assembly.to_dict(), src.gains
    else:
        obj, gains = load_object(ctx.db, job.target_object_id).to_dict(), job_gains(job)
    env_fn = env_factory(obj, gains)
    starts = int(job.params.get("eval_starts", 100))
    sched = job.result.get("schedule") or {}
    schedule = GainSchedule.from_dict(sched["schedule"]) if sched.get("searched") else None

    def task(g, policy=None) -> dict:
        return {"object": obj, "gains": g.as_dict(), "starts": starts, "policy": policy}

    tasks = {"constant_etcl": task(gains)}
    if agent is not None:
        tasks["policy"] = task(gains, {"agent_dir": str(agent_dir)})
    if job.kind != "train" and sched.get("scan") and float(sched["scan"]["best_scale"]) != 1.0:
        tasks["best_constant"] = task(gains.scaled(float(sched["scan"]["best_scale"])))
    if schedule is not None:
        tasks["schedule"] = task(gains, {"schedule": schedule.to_dict()})

    def on_done(k: int, n: int) -> None:
        jobs.heartbeat(ctx.db, job.id, ctx.owner, ctx.lease_s, stage="evaluate", progress=progress("evaluate", k / n),
                       message=f"evaluation: {k} of {n} controllers on {starts} starts")

    evaluated = evaluate_concurrently(tasks, processes=search_processes(ctx), on_done=on_done,
                                      check=jobs.CancelCheck(ctx.db, job.id, ctx.owner))
    evaluation = evaluated.pop("policy", {})
    if job.kind == "train":
        evaluation["baselines"] = {"constant_etcl": evaluated["constant_etcl"]}
    else:
        evaluation.update(constant_baselines(
            lambda g: env_factory(obj, g), gains, starts, evaluation if agent is not None else None,
            scan=sched.get("scan"), schedule=schedule.to_dict() if schedule else None, evaluated=evaluated))
    jobs.heartbeat(ctx.db, job.id, ctx.owner, ctx.lease_s, message="recording a test episode")
    set_result(ctx, job.id, "evaluation", evaluation)
    set_result(ctx, job.id, "test_episode", _trace(env_fn, shipped_policy(job.kind, evaluation, agent), seed=0))


def has_agent(job: JobView) -> bool:
    """Whether the job trains an agent (every method but the schedule search alone)."""
    return job.kind == "train" or job.params.get("method", "wdpd") != "schedule"


def shipped_policy(kind: str, evaluation: dict, agent) -> Callable:
    """The policy of what ships (the champion), for the test episode's plots: what the user sees is what ships."""
    from app.control.schedule import GainSchedule

    champion = evaluation.get("champion", "policy")
    if kind == "train" or champion == "policy":
        return agent.act
    base = evaluation["baselines"][champion]
    if champion == "schedule":
        return GainSchedule.from_dict(base["schedule"]).action
    scale = float(base["gain_scale"])
    return lambda obs: np.full(6, scale - 1.0, np.float32) * np.array([1, 1, 1, 1, 1, 0], np.float32)


# ------------------------------------------------------------------------------------- packaging


def _put_file(ctx: PipelineContext, session, path: Path, media_type: str) -> str:
    with path.open("rb") as f:
        put = ctx.store.put(f)
    if session.get(Artefact, put.digest) is None:
        session.add(Artefact(digest=put.digest, size_bytes=put.size_bytes, media_type=media_type))
    return put.digest


def _put_agent(ctx: PipelineContext, session, agent_dir: Path) -> tuple[str, str, dict]:
    """Store the saved agent's actor and critic; return their digests and its agent.json record."""
    from app.learning.agent import ACTOR_FILE, CRITIC_FILE, RECORD_FILE

    actor = _put_file(ctx, session, agent_dir / ACTOR_FILE, "application/vnd.safetensors")
    critic = _put_file(ctx, session, agent_dir / CRITIC_FILE, "application/vnd.safetensors")
    return actor, critic, json.loads((agent_dir / RECORD_FILE).read_text())


def run_package(ctx: PipelineContext, job: JobView) -> None:
    """Build the deployable bundle, store it, and register the reconfigured controller (once)."""
    from app.artefact.bundle import build_bundle

    agent_dir = ctx.job_dir(job.id) / "agent"
    bundle_path = ctx.job_dir(job.id) / "controller.zip"
    lineage = {
        "job_id": job.id,
        "source_controller_ids": job.params["source_controller_ids"],
        "sources": (job.result.get("similarity") or {}).get("sources") or [],
        "similarity_weights": (job.result.get("similarity") or {}).get("weights"),
        "method": job.params.get("method", "wdpd"),
    }
    # the bundle's ONNX export takes seconds (a cold torch.export): renew the lease on both sides of it
    jobs.heartbeat(ctx.db, job.id, ctx.owner, ctx.lease_s, message="building the controller bundle")
    evaluation = job.result.get("evaluation", {})
    champion = evaluation.get("champion", "policy")
    constant = schedule = None
    if champion in ("constant_etcl", "best_constant"):  # step 8: never ship worse than a constant controller
        base = evaluation["baselines"][champion]
        constant = {"name": champion, "gain_scale": base["gain_scale"], "gains": base["gains"]}
    elif champion == "schedule":  # step 14: the searched gain schedule won
        schedule = evaluation["baselines"]["schedule"]["schedule"]
    lineage["champion"] = champion
    target = load_object(ctx.db, job.target_object_id).to_dict()
    record = None if has_agent(job) else {"object": target, "gains": job.result["etcl"]["gains"], "method": "schedule search"}
    build_bundle(agent_dir if has_agent(job) else None, bundle_path, record=record, lineage=lineage,
                 evaluation=evaluation, constant=constant, schedule=schedule)
    jobs.heartbeat(ctx.db, job.id, ctx.owner, ctx.lease_s, message="storing the controller bundle")
    with ctx.db.session() as s:
        existing = s.query(Controller).filter_by(parent_job_id=job.id).one_or_none()
        if existing is None:
            actor = critic = None
            network = None
            if has_agent(job):
                actor, critic, agent_record = _put_agent(ctx, s, agent_dir)
                network = agent_record["network"]
            bundle = _put_file(ctx, s, bundle_path, "application/zip")
            s.flush()
            existing = Controller(
                object_id=job.target_object_id, kind="reconfigured",
                name=f"{target['name']} ({SHIPPED_LABEL.get(champion, champion)}, job {job.id})",
                gains=constant["gains"] if constant else job.result["etcl"]["gains"], actor_digest=actor, critic_digest=critic,
                bundle_digest=bundle,
                metrics={"evaluation": evaluation, "network": network, "shipped": champion,
                         **({"schedule": schedule} if schedule else {})},
                parent_job_id=job.id, source_controller_ids=list(job.params["source_controller_ids"]),
            )
            s.add(existing)
            s.commit()
        controller_id, bundle_digest = existing.id, existing.bundle_digest
    size = bundle_path.stat().st_size
    jobs.update_result(ctx.db, job.id, lambda r: r.update(
        controller_id=controller_id, artefact={"sha256": bundle_digest, "size_bytes": size}))


def run_store_agent(ctx: PipelineContext, job: JobView) -> None:
    """Attach the trained agent to the source controller (kind = train)."""
    agent_dir = ctx.job_dir(job.id) / "agent"
    with ctx.db.session() as s:
        c = s.get(Controller, job.params["controller_id"])
        if c is None:
            raise PipelineInputError(f"controller_id: controller {job.params['controller_id']} no longer exists")
        c.actor_digest, c.critic_digest, record = _put_agent(ctx, s, agent_dir)
        s.flush()
        c.metrics = {**(c.metrics or {}), "evaluation": job.result.get("evaluation", {}),
                     "network": record["network"], "trained_by_job": job.id}
        s.commit()
    jobs.update_result(ctx.db, job.id, lambda r: r.update(controller_id=job.params["controller_id"]))


STAGE_FUNCTIONS: dict[str, Callable[[PipelineContext, JobView], None]] = {
    "etcl": run_etcl,
    "transfer": run_transfer,
    "baseline": run_baseline,
    "train": run_train,
    "schedule": run_schedule,
    "evaluate": run_evaluate,
    "package": run_package,
    "store_agent": run_store_agent,
}
#: The result key whose presence marks a stage done.
DONE_KEY = {"etcl": "etcl", "similarity": "similarity", "transfer": "training", "baseline": "baseline",
            "schedule": "schedule",
            "train": "training",
            "evaluate": "test_episode", "package": "controller_id", "store_agent": "controller_id"}


def stages_of(job: JobView) -> tuple[str, ...]:
    if job.kind == "train":
        return TRAIN_STAGES
    out = list(RECONFIGURE_STAGES)
    if job.params.get("method", "wdpd") not in NEEDS_SIMILARITY:
        out.remove("similarity")
    if not has_agent(job):
        out.remove("transfer")
    if job.params.get("with_direct_baseline") and job.params.get("method", "wdpd") != "direct":
        out.insert(out.index("schedule"), "baseline")  # after transfer: its span, then the schedule's
    return tuple(out)

