"""A registry for the rendering tests: the paper's group A over the API, plus two finished jobs (one
with step 8's evaluation: the baselines of constant gains and the champion; one from before step 8)
and a reconfigured controller with a bundle, written straight into the database and the store (only
a worker can make those).

The ETCL part of the job's result is computed with `app.control.etcl` from the stored objects; the
similarity, learning-curve and test-episode arrays are seeded random numbers, because the browser
tests check that the pages show what is stored, not what a training run would give.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import zipfile
from dataclasses import dataclass

import numpy as np

from app.control.etcl import Gains, Reference, reconfigure
from app.control.fpm import DIMENSIONS
from app.control.geometry import parse_assembly_object
from app.presets import load_group, tuned_reference
from app.registry.db import Database
from app.registry.models import Artefact, Controller, Job
from app.registry.store import LocalArtefactStore
from api.helpers import weights
from servers import ApiServer


@dataclass
class SeededRegistry:
    object_ids: dict[str, int]
    source_ids: list[int]
    source_names: list[str]
    job_id: int
    reconfigured_id: int
    result: dict
    agent_digests: dict[str, str]
    #: a job finished before step 8: no baselines but `constant_gain`, no champion, no intervals
    old_job_id: int = 0
    old_result: dict | None = None
    agent_sizes: dict[str, int] | None = None
    #: step 14's jobs: a schedule search alone whose schedule ships, one whose learned policy ships, a
    #: cancelled one; job id -> its result, and the controller each registered
    schedule_job_id: int = 0
    policy_job_id: int = 0
    cancelled_job_id: int = 0
    results: dict[int, dict] | None = None
    controllers: dict[int, int] | None = None


def _evaluation(rng: np.random.Generator, starts: int, **extra) -> dict:
    """Step 8's evaluation dict of one controller (values of the right size, not of a real run)."""
    return {"starts": starts, "success_rate": float(rng.choice([0.9, 0.95, 1.0])), "mean_return": float(rng.uniform(-60, -30)),
            "mean_force_n": float(rng.uniform(0.05, 0.3)), "peak_force_n": float(rng.uniform(1, 5)),
            "mean_moment_nm": float(rng.uniform(1e-4, 1e-3)), "end_force_rms_n": float(rng.uniform(0.01, 0.2)),
            "mean_steps": float(rng.uniform(200, 400)), **extra}


CHAMPION_RULE = ("the highest mean return on the evaluation's seeded starts (never the search's), ties broken "
                 "by the lower mean peak contact force")
#: the constant scan's scales (x1/8 ... x2 by sqrt 2, app/learning/schedule_search.py ScanConfig)
SCAN_SCALES = [2.0 ** (k / 2) for k in range(-6, 3)]
SCHEDULE = {"parameters": {"contact_lateral": 0.9, "free_lateral": 0.2, "contact_axial": 0.7, "free_axial": 0.3,
                           "contact_tilt": 0.8, "free_tilt": 0.25, "threshold_n": 0.4, "width_n": 0.1},
            "bounds": {"scale_min": 0.05, "scale_max": 1.0, "threshold_min_n": 0.05, "threshold_max_n": 3.0,
                       "width_min_n": 0.02, "width_max_n": 1.0}, "force_unit_n": 10.0}


def _per_start(rng: np.random.Generator, starts: int, mean: float) -> dict:
    return {"return": (mean + rng.normal(0, 2, starts)).tolist(), "peak_force_n": rng.uniform(1, 5, starts).tolist(),
            "success": [True] * starts}


def step14_evaluation(rng: np.random.Generator, starts: int = 100, champion: str = "policy", best_scale: float = 0.5,
                      policy: bool = True, schedule: bool = False) -> dict:
    """The result's `evaluation` as step 14 writes it: the policy's own metrics at the top level (when a
    policy was trained), `baselines` of the constant ETCL gains, the best constant (its scan in `search`)
    and the schedule, the champion and its rule, and the champion's paired difference to the best constant."""
    def ev(mean: float, **extra) -> dict:
        e = _evaluation(rng, starts, **extra)
        e["mean_return"] = mean
        return {**e, "per_start": _per_start(rng, starts, mean)}

    means = {"policy": -31.0, "constant_etcl": -35.0, "best_constant": -25.0, "schedule": -28.0}
    means[champion] = -20.0
    scan = {f"{s:.4g}": -30.0 - 8 * abs(np.log2(s / best_scale)) for s in SCAN_SCALES}
    baselines = {"constant_etcl": ev(means["constant_etcl"], gain_scale=1.0),
                 "best_constant": ev(means["best_constant"], gain_scale=best_scale,
                                     search={"starts": 16, "seed_range": "search_seed(0...)", "stable_limit": 1.0, "mean_return": scan})}
    if schedule:
        baselines["schedule"] = {**ev(means["schedule"]), "schedule": SCHEDULE}
    out = {**({k: v for k, v in ev(means["policy"]).items() if k != "per_start"} if policy else {}),
           "champion": champion, "champion_rule": CHAMPION_RULE, "baselines": baselines}
    if champion != "best_constant":
        out["vs_best_constant"] = {"mean_difference": means[champion] - means["best_constant"], "interval_90": [3.1, 6.8],
                                   "relative": (means[champion] - means["best_constant"]) / abs(means["best_constant"]),
                                   "fraction_better": 0.83, "starts": starts}
    return out


def schedule_search_record(generations: int = 10) -> dict:
    """`result.schedule` as the schedule stage writes it (what the dashboard reads of it)."""
    return {"schedule": SCHEDULE, "searched": True, "episodes": 48 * generations,
            "generations": [{"generation": g, "best_fitness": -30.0 + 8 * (1 - 0.7 ** g), "episodes_done": 48 * (g + 1),
                             "mean_parameters": SCHEDULE["parameters"]} for g in range(generations)]}


def step8_evaluation(rng: np.random.Generator, starts: int = 100, champion: str = "policy") -> dict:
    """The result's `evaluation` as step 8 writes it: the policy's own metrics, `baselines` of the
    constant ETCL gains and of the best constant gains (with their `gain_scale`), and the champion."""
    return {**_evaluation(rng, starts), "champion": champion,
            "baselines": {"constant_etcl": _evaluation(rng, starts), "best_constant": _evaluation(rng, starts, gain_scale=1.5)}}


def _stand_in_bundle(server: ApiServer) -> tuple[str, int]:
    """A small zip put into the server's store (what the package stage stores, minus a real policy)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("manifest.json", json.dumps({"format": "refit-controller-bundle", "note": "browser-test stand-in"}))
    put = LocalArtefactStore(server.store_dir).put(io.BytesIO(buf.getvalue()))
    return put.digest, put.size_bytes


def seed_registry(server: ApiServer, rng_seed: int = 7) -> SeededRegistry:
    rng = np.random.default_rng(rng_seed)
    group = load_group("A")
    ref = tuned_reference("A")
    object_ids: dict[str, int] = {}
    with server.client(server.admin_key) as c:
        for p in group:
            r = c.post("/api/v1/objects", json=p.assembly.spec.model_dump(mode="json"))
            assert r.status_code == 201, r.text
            object_ids[p.assembly.name] = r.json()["id"]
        sources, names = [], []
        for i, p in enumerate(group[:4]):
            gains = reconfigure(p.assembly, [ref]).gains.as_dict()
            data = {"object_id": str(object_ids[p.assembly.name]), "name": f"{p.assembly.name} source", "gains": json.dumps(gains)}
            files = None
            if i == 0:  # one source with an agent, to test the download and its sha256
                files = {"actor": ("actor.safetensors", io.BytesIO(weights(1))), "critic": ("critic.safetensors", io.BytesIO(weights(2, "critic")))}
            r = c.post("/api/v1/controllers", data=data, files=files) if files else c.post("/api/v1/controllers", json={**data, "object_id": int(data["object_id"]), "gains": gains})
            assert r.status_code == 201, r.text
            sources.append(r.json()["id"])
            names.append(p.assembly.name)
            if i == 0:
                agent = r.json()["agent"]
                digests = {"actor": agent["actor"]["digest"], "critic": agent["critic"]["digest"]}
                sizes = {"actor": agent["actor"]["size_bytes"], "critic": agent["critic"]["size_bytes"]}
        target = group[4].assembly
        srcs = [c.get(f"/api/v1/controllers/{cid}").json() for cid in sources]
    refs = [Reference(parse_assembly_object(p.assembly.spec), gains=Gains.from_dict(s["gains"])) for p, s in zip(group[:4], srcs)]
    etcl = reconfigure(target, refs).as_dict()
    for pr, name in zip(etcl["per_reference"], names):
        pr.setdefault("reference", name)

    n_src, n_dim = len(sources), len(DIMENSIONS)
    n_step = rng.uniform(-40, -5, (n_src, n_dim))
    graph = rng.uniform(0, 0.4, (n_src, n_dim))
    sim = n_step / 100 + graph
    w = np.exp(sim * 5)
    w_matrix = w / w.sum(axis=0, keepdims=True)
    t = np.linspace(0, 4, 81)
    returns = list(np.cumsum(rng.normal(0.6, 2.0, 60)) - 80)
    baseline = list(np.cumsum(rng.normal(0.3, 2.0, 60)) - 85)
    force = np.column_stack([np.sin(3 * t) * 2, np.cos(2 * t), -10 * (1 - np.exp(-t))])
    moment = np.column_stack([0.05 * np.sin(5 * t), 0.04 * np.cos(4 * t), 0.01 * t])
    gains_eff = np.tile(np.array(list(etcl["gains"].values())), (len(t), 1)) * (1 + 0.3 * np.sin(t))[:, None]
    tcp = np.column_stack([2e-4 * np.sin(2 * t) * np.exp(-t), 1e-4 * np.cos(3 * t) * np.exp(-t), 0.02 - 0.005 * t])
    bundle_digest, bundle_size = _stand_in_bundle(server)

    def interval(m: np.ndarray) -> list:  # a bootstrap interval around each value (step 9's shape)
        half = np.abs(m) * 0.1 + 0.01
        return np.stack([m - half, m + half], axis=-1).round(4).tolist()

    result = {
        "etcl": etcl,
        "similarity": {
            "sources": names, "source_controller_ids": sources, "dimensions": list(DIMENSIONS),
            "n_step_reward": n_step.round(4).tolist(), "graph_term": graph.round(4).tolist(),
            "similarity": sim.round(4).tolist(), "weights": w_matrix.round(4).tolist(),
            "intervals": {"weights": interval(w_matrix.round(4)), "similarity": interval(sim.round(4))},
        },
        "training": {"returns": returns, "warmup_episodes": 10, "method": "wdpd"},
        "baseline": {"returns": baseline},
        "evaluation": step8_evaluation(rng, champion="best_constant"),
        "test_episode": {"t_s": t.tolist(), "force_n": force.tolist(), "moment_nm": moment.tolist(),
                         "gains_effective": gains_eff.tolist(), "tcp_m": tcp.tolist(), "success": True},
        "artefact": {"sha256": bundle_digest, "size_bytes": bundle_size},
    }
    old_result = {
        "etcl": etcl,
        "training": {"returns": list(np.cumsum(rng.normal(0.4, 2.0, 40)) - 82), "warmup_episodes": 10, "method": "equal"},
        "evaluation": {**{k: v for k, v in _evaluation(rng, 20).items() if k != "end_force_rms_n"},
                       "constant_gain": {k: v for k, v in _evaluation(rng, 20).items() if k != "end_force_rms_n"}},
    }
    db = Database(server.database_url)
    try:
        with db.session() as s:
            now = dt.datetime.now(dt.timezone.utc)
            job = Job(kind="reconfigure", state="succeeded", stage="packaging", progress=1.0, message="done",
                      target_object_id=object_ids[target.name], result=result, started_at=now, finished_at=now,
                      params={"target_object_id": object_ids[target.name], "source_controller_ids": sources, "episodes": 60, "seed": 0, "law": "theorem", "method": "wdpd"})
            s.add(job)
            s.add(Artefact(digest=bundle_digest, size_bytes=bundle_size, media_type="application/zip"))
            s.flush()
            ctrl = Controller(object_id=object_ids[target.name], kind="reconfigured", name=f"{target.name} reconfigured",
                              gains=etcl["gains"], metrics={"evaluation": result["evaluation"]}, parent_job_id=job.id,
                              source_controller_ids=sources, actor_digest=digests["actor"], critic_digest=digests["critic"],
                              bundle_digest=bundle_digest)
            s.add(ctrl)
            s.flush()
            job.result = {**result, "controller_id": ctrl.id}
            old = Job(kind="reconfigure", state="succeeded", stage="packaging", progress=1.0, message="done",
                      target_object_id=object_ids[target.name], result=old_result, started_at=now, finished_at=now,
                      params={"target_object_id": object_ids[target.name], "source_controller_ids": sources[:2], "episodes": 40, "seed": 1,
                              "law": "theorem", "method": "equal"})
            s.add(old)
            s.flush()
            results, controllers = {}, {}
            timings = {"etcl": 0.2, "similarity": 64.0, "transfer": 60.0, "schedule": 40.0, "evaluate": 30.0, "package": 3.0}
            started = now - dt.timedelta(seconds=197)
            for method, champion, kwargs, label, eval_starts in (
                    ("schedule", "schedule", {"policy": False, "schedule": True}, "gain schedule", 20),
                    ("equal", "policy", {"schedule": True}, "learned policy", 100)):
                res = {"etcl": etcl, "evaluation": step14_evaluation(rng, eval_starts, champion, **kwargs), "schedule": schedule_search_record(),
                       "test_episode": result["test_episode"], "artefact": result["artefact"], "timings": timings}
                if method != "schedule":
                    res["training"] = {"returns": returns, "warmup_episodes": 10, "method": method}
                params = {"target_object_id": object_ids[target.name], "source_controller_ids": sources, "episodes": 60, "seed": 3,
                          "law": "theorem", "method": method, "eval_starts": eval_starts, "similarity_samples": 8,
                          "schedule_episodes": 480, "scan_starts": 16}
                j = Job(kind="reconfigure", state="succeeded", stage="done", progress=1.0, message="succeeded", target_object_id=object_ids[target.name],
                        result=res, started_at=started, finished_at=now, params=params)
                s.add(j)
                s.flush()
                c_row = Controller(object_id=object_ids[target.name], kind="reconfigured", name=f"{target.name} ({label}, job {j.id})",
                                   gains=etcl["gains"], parent_job_id=j.id, source_controller_ids=sources, bundle_digest=bundle_digest,
                                   metrics={"evaluation": res["evaluation"], "shipped": champion,
                                            **({"schedule": SCHEDULE} if champion == "schedule" else {})})
                s.add(c_row)
                s.flush()
                j.result = {**res, "controller_id": c_row.id}
                results[j.id], controllers[j.id] = j.result, c_row.id
            schedule_id, policy_id = list(results)
            # cancelled during training: the stages it finished, and the episodes it trained
            cancelled = Job(kind="reconfigure", state="cancelled", stage="transfer", progress=0.3, message="cancelled by the client",
                            target_object_id=object_ids[target.name], started_at=started, finished_at=now,
                            params={"target_object_id": object_ids[target.name], "source_controller_ids": sources[:2], "episodes": 60, "seed": 4,
                                    "law": "theorem", "method": "wdpd", "eval_starts": 50, "similarity_samples": 16},
                            result={"etcl": etcl, "timings": {"etcl": 0.2, "similarity": 30.0},
                                    "live": {"episode": 29, "episodes": 60, "last_return": returns[28], "returns": returns[:29]}})
            s.add(cancelled)
            s.commit()
            results[cancelled.id] = cancelled.result
            job_id, ctrl_id, old_id, cancelled_id = job.id, ctrl.id, old.id, cancelled.id
    finally:
        db.dispose()
    return SeededRegistry(object_ids, sources, names, job_id, ctrl_id, {**result, "controller_id": ctrl_id}, digests,
                          old_job_id=old_id, old_result=old_result, agent_sizes=sizes, schedule_job_id=schedule_id,
                          policy_job_id=policy_id, cancelled_job_id=cancelled_id, results=results, controllers=controllers)

