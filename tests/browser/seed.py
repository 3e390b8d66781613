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


def _evaluation(rng: np.random.Generator, starts: int, **extra) -> dict:
    """Step 8's evaluation dict of one controller (values of the right size, not of a real run)."""
    return {"starts": starts, "success_rate": float(rng.choice([0.9, 0.95, 1.0])), "mean_return": float(rng.uniform(-60, -30)),
            "mean_force_n": float(rng.uniform(0.05, 0.3)), "peak_force_n": float(rng.uniform(1, 5)),
            "mean_moment_nm": float(rng.uniform(1e-4, 1e-3)), "end_force_rms_n": float(rng.uniform(0.01, 0.2)),
            "mean_steps": float(rng.uniform(200, 400)), **extra}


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
            s.commit()
            job_id, ctrl_id, old_id = job.id, ctrl.id, old.id
    finally:
        db.dispose()
    return SeededRegistry(object_ids, sources, names, job_id, ctrl_id, {**result, "controller_id": ctrl_id}, digests,
                          old_job_id=old_id, old_result=old_result, agent_sizes=sizes)

