"""The embedded default: `refit serve` with REFIT_BROKER_URL empty runs the API and one worker over
the filesystem broker, on SQLite; no Redis, no PostgreSQL. Also the job's server-sent events."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from app.presets import preset
from pipeline.cluster import FAST_LEASES, REPO, wait_for
from servers import child_pids, pid_alive, start_api, wait_until

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def embedded(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("embedded")
    url = f"sqlite:///{workdir / 'refit.sqlite3'}"
    api = start_api(url, workdir, worker=True, REFIT_BROKER_URL="", **FAST_LEASES)
    env = {"REFIT_DATABASE_URL": url, "REFIT_STORE_DIR": str(api.store_dir), "REFIT_DATA_DIR": str(workdir / "data")}
    loaded = subprocess.run([sys.executable, "-m", "app.cli", "seed", "load"], env={**os.environ, **env}, cwd=REPO,
                            capture_output=True, text=True, timeout=300)
    assert loaded.returncode == 0, loaded.stderr
    again = subprocess.run([sys.executable, "-m", "app.cli", "seed", "load"], env={**os.environ, **env}, cwd=REPO,
                           capture_output=True, text=True, timeout=300)
    assert json.loads(again.stdout) == {"objects": 0, "controllers": 0, "reused": 8}  # twice changes nothing
    yield api
    api.stop()


def test_embedded_job_with_live_events(embedded):
    with embedded.client(embedded.admin_key) as client:
        target = client.post("/api/v1/objects", json=preset("B", 5).assembly.to_dict()).raise_for_status().json()
        sources = [c["id"] for c in client.get("/api/v1/controllers", params={"kind": "source", "limit": 100}).json()["items"]
                   if c["name"].startswith("B")]
        job = client.post("/api/v1/reconfigurations", json={
            "target_object_id": target["id"], "source_controller_ids": sources, "episodes": 4, "eval_starts": 2, "similarity_samples": 2,
            "schedule_episodes": 48, "scan_starts": 1,
            "with_direct_baseline": True,
        }).raise_for_status().json()
        events = []
        with client.stream("GET", f"/api/v1/reconfigurations/{job['id']}/events", params={"max_seconds": 600},
                           timeout=60) as resp:
            assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/event-stream")
            for line in resp.iter_lines():
                if line.startswith("data: "):
                    events.append(json.loads(line[6:]))
        assert events and events[-1]["state"] == "succeeded", f"{events[-1:]}\n{embedded.diagnostics()}"
        progress = [e["progress"] for e in events]
        assert progress == sorted(progress) and len(events) >= 3
        assert {e["stage"] for e in events} >= {"similarity", "transfer"}
        done = wait_for(client, job["id"], logs=embedded.diagnostics)
        assert done["result"]["controller_id"]
        assert len(done["result"]["baseline"]["returns"]) == len(done["result"]["training"]["returns"]) == 4
        assert set(done["result"]["timings"]) >= {"etcl", "similarity", "transfer", "baseline", "evaluate", "package"}
        sim = done["result"]["similarity"]  # step 9: the job's number of contact starts, intervals for every matrix
        assert sim["settings"]["samples"] == 2 and len(sim["sources"]) == len(sources)
        assert set(sim["intervals"]) >= {"similarity", "weights"} and len(sim["intervals"]["weights"]) == len(sources)
        # step 8: the constant controllers on the same starts, and the champion is what ships
        ev = done["result"]["evaluation"]
        # step 14: the searched schedule beside them (one generation of 8 candidates x 6 starts here)
        assert set(ev["baselines"]) == {"constant_etcl", "best_constant", "schedule"} and ev["baselines"]["constant_etcl"]["gain_scale"] == 1.0
        assert len(done["result"]["schedule"]["generations"]) == 1 and "schedule" in done["result"]["timings"]
        for e in (ev, *ev["baselines"].values()):
            assert e["starts"] == 2 and {"mean_return", "success_rate", "mean_force_n", "end_force_rms_n"} <= set(e)
        returns = {"policy": ev["mean_return"], **{k: v["mean_return"] for k, v in ev["baselines"].items()}}
        assert returns[ev["champion"]] == max(returns.values())
        blob = client.get(f"/api/v1/controllers/{done['result']['controller_id']}/artefact").raise_for_status().content
        manifest = json.loads(zipfile.ZipFile(io.BytesIO(blob)).read("manifest.json"))
        kinds = {"policy": "learned", "schedule": "schedule", "best_constant": "constant", "constant_etcl": "constant"}
        assert manifest["policy"]["kind"] == kinds[ev["champion"]]
        assert manifest["lineage"]["champion"] == ev["champion"]
        if ev["champion"] != "policy":
            assert manifest["gains"] == ev["baselines"]["best_constant"]["gains"] if ev["champion"] == "best_constant" \
                else manifest["gains"] == done["result"]["etcl"]["gains"]


def test_schedule_search_alone_ships_without_an_agent(embedded):
    """method = schedule: no similarity, no transfer; the bundle is the schedule or a constant, and runs."""
    from app.artefact.runtime import load_bytes

    with embedded.client(embedded.admin_key) as client:
        target = client.post("/api/v1/objects", json=preset("A", 1).assembly.to_dict()).raise_for_status().json()
        src = client.get("/api/v1/controllers", params={"kind": "source", "limit": 1}).json()["items"][0]
        job = client.post("/api/v1/reconfigurations", json={
            "target_object_id": target["id"], "source_controller_ids": [src["id"]], "method": "schedule",
            "schedule_episodes": 48, "scan_starts": 1, "eval_starts": 2}).raise_for_status().json()
        done = wait_for(client, job["id"], logs=embedded.diagnostics)
        assert done["state"] == "succeeded", done
        assert "training" not in done["result"] and "similarity" not in done["result"]
        assert set(done["result"]["timings"]) >= {"etcl", "schedule", "evaluate", "package"}
        ev = done["result"]["evaluation"]
        assert "mean_return" not in ev and ev["champion"] in ev["baselines"]  # no policy was trained
        controller = client.get(f"/api/v1/controllers/{done['result']['controller_id']}").raise_for_status().json()
        assert controller["agent"] is None and controller["metrics"]["shipped"] == ev["champion"]
        blob = client.get(f"/api/v1/controllers/{controller['id']}/artefact").raise_for_status().content
        runtime = load_bytes(blob)
        assert runtime.manifest["policy"]["kind"] in ("schedule", "constant")
        assert runtime.policy([0.0] * 12).shape == (6,)


def test_the_search_starts_from_the_sources_own_schedules(embedded):
    """Step 15: sources that carry their own searched schedule (as the seed registry's do after `refit
    seed schedules`); a job's search starts from their mixture (equal weights where no Algorithm 1 ran,
    in units of each object's stable limit), `schedule_start: cold` from the best constant, and
    by default (`source_reading: transfer`) from the source whose schedule did best on the scan's starts."""
    with embedded.client(embedded.admin_key) as client:
        objects = {o["name"]: o for o in client.get("/api/v1/objects", params={"limit": 100}).json()["items"]}
        gains = client.get("/api/v1/controllers", params={"kind": "source", "limit": 1}).json()["items"][0]["gains"]
        sources = []
        for label, limit in ((2, 0.5), (4, 0.5)):
            obj = objects[preset("A", label).assembly.name]
            schedule = {"parameters": {"contact_lateral": limit, "free_lateral": 0.1, "contact_axial": limit,
                                       "free_axial": 0.1, "contact_tilt": limit, "free_tilt": 0.1,
                                       "threshold_n": 0.3, "width_n": 0.05},
                        "bounds": {"scale_min": 0.05, "scale_max": limit}}
            body = {"object_id": obj["id"], "name": f"A{label} scheduled", "gains": gains, "metrics": {"schedule": schedule, "schedule_search": {"stable_limit": limit, "beats_best_constant": True}}}
            sources.append(client.post("/api/v1/controllers", json=body).raise_for_status().json())
        bad = {**body, "metrics": {"schedule": schedule, "schedule_search": {"stable_limit": 3, "beats_best_constant": True}}}
        r = client.post("/api/v1/controllers", json=bad)
        assert r.status_code == 422 and "metrics.schedule_search.stable_limit" in r.text
        target = client.post("/api/v1/objects", json=preset("A", 5).assembly.to_dict()).raise_for_status().json()
        base = {"target_object_id": target["id"], "source_controller_ids": [c["id"] for c in sources], "method": "schedule",
                "schedule_episodes": 0, "scan_starts": 1, "eval_starts": 2}
        r = client.post("/api/v1/reconfigurations", json={**base, "source_reading": "nearest"})
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == "source_reading"
        results = {}
        for key, extra in (("auto", {"source_reading": "similarity"}), ("cold", {"schedule_start": "cold"}), ("transfer", {})):
            job = client.post("/api/v1/reconfigurations", json={**base, **extra}).raise_for_status().json()
            done = wait_for(client, job["id"], logs=embedded.diagnostics)
            assert done["state"] == "succeeded", done
            results[key] = done["result"]
        warm = results["auto"]["schedule"]
        assert warm["start"]["from"] == "sources" and warm["start"]["weights"] == "equal"
        assert warm["start"]["sources"] == ["A2 scheduled", "A4 scheduled"] and warm["start"]["episodes_saved"] == 960
        # both sources at their limit in contact and 0.2 of it in free motion: so is the mixture, at the target's limit
        limit = warm["scan"]["stable_limit"]
        params = warm["schedule"]["parameters"]
        assert params["contact_lateral"] == pytest.approx(min(limit, warm["schedule"]["bounds"]["scale_max"]))
        assert params["free_axial"] == pytest.approx(0.2 * limit)
        # no search episodes: what the evaluation runs as the schedule is the mixture itself (zero-shot)
        assert warm["searched"]  # (through the search's unit space and back: equal to the last bit but one)
        assert warm["schedule"]["parameters"] == pytest.approx(warm["start"]["schedule"]["parameters"], rel=1e-12)
        assert "schedule" in results["auto"]["evaluation"]["baselines"]
        cold = results["cold"]["schedule"]
        assert cold["start"] == {"from": "best_constant"} and not cold["searched"]
        assert "schedule" not in results["cold"]["evaluation"]["baselines"]
        picked = results["transfer"]["schedule"]["start"]  # the default reading (stages.DEFAULT_SOURCE_READING)
        assert picked["weights"] == "transfer" and len(picked["transfer_returns"]) == 2
        best = picked["sources"][int(np.argmax(picked["transfer_returns"]))]
        assert picked["picked"] == best
        # the two sources agree in units of their limits, so the one picked carries the mixture's schedule
        assert picked["schedule"]["parameters"] == pytest.approx(warm["start"]["schedule"]["parameters"], rel=1e-12)


def test_train_a_source_controller_as_a_job(embedded):
    """POST /controllers/{id}/train: DDPG for the controller's own object; the agent is attached to it."""
    with embedded.client(embedded.admin_key) as client:
        src = next(c for c in client.get("/api/v1/controllers", params={"kind": "source", "limit": 100}).json()["items"]
                   if c["name"].startswith("A3"))
        before = src["agent"]["actor"]["digest"]
        job = client.post(f"/api/v1/controllers/{src['id']}/train", json={"episodes": 3, "seed": 11, "eval_starts": 2})
        assert job.status_code == 202, job.text
        done = wait_for(client, job.json()["id"], timeout=600, logs=embedded.diagnostics)
        assert done["state"] == "succeeded", done
        assert done["kind"] == "train" and len(done["result"]["training"]["returns"]) == 3
        after = client.get(f"/api/v1/controllers/{src['id']}").json()
        assert after["agent"]["actor"]["digest"] != before
        assert after["metrics"]["trained_by_job"] == done["id"]
        r = client.get(f"/api/v1/controllers/{src['id']}/agent", params={"part": "actor"})
        assert r.status_code == 200 and r.headers["ETag"].strip('"') == after["agent"]["actor"]["digest"]
        bad = client.post("/api/v1/controllers/999999/train", json={"episodes": 3})
        assert bad.status_code == 404
        wrong = client.post(f"/api/v1/controllers/{src['id']}/train", json={"episodes": 1})
        assert wrong.status_code == 422 and wrong.json()["errors"][0]["field"] == "episodes"


def test_a_dead_embedded_worker_is_replaced_and_jobs_go_on(embedded):
    """`refit serve` starts a new worker when its worker dies (here by SIGKILL); the next job runs on it."""
    pids = wait_until(lambda: child_pids(embedded.process.pid))
    assert len(pids) == 1, (pids, embedded.log()[-3000:])
    first = pids[0]
    with embedded.client(embedded.admin_key) as client:
        def workers() -> dict[int, bool]:
            return {w["pid"]: w["alive"] for w in client.get("/api/v1/workers").raise_for_status().json()["items"]}

        assert wait_until(lambda: workers().get(first)), workers()  # the live worker is listed
        os.kill(first, signal.SIGKILL)
        replacement = wait_until(lambda: [p for p in child_pids(embedded.process.pid) if p != first])
        assert replacement, embedded.log()[-3000:]
        assert f"embedded worker (pid {first}) exited with status -9" in embedded.log()
        # the new one is listed alive; the killed one's row was removed by serve when it saw it exit
        assert wait_until(lambda: workers().get(replacement[0]) and first not in workers()), workers()
        src = next(c for c in client.get("/api/v1/controllers", params={"kind": "source", "limit": 100}).json()["items"]
                   if c["name"].startswith("A1"))
        job = client.post(f"/api/v1/controllers/{src['id']}/train", json={"episodes": 2, "seed": 3, "eval_starts": 1})
        done = wait_for(client, job.raise_for_status().json()["id"], timeout=300, logs=embedded.diagnostics)
        assert done["state"] == "succeeded", done


def test_a_job_whose_embedded_worker_is_killed_resumes_on_the_next_one(embedded):
    """serve frees the dead worker's lease as soon as it exits (not when the lease expires) and sends the
    job again; the replacement resumes the training from its checkpoint."""
    with embedded.client(embedded.admin_key) as client:
        src = next(c for c in client.get("/api/v1/controllers", params={"kind": "source", "limit": 100}).json()["items"]
                   if c["name"].startswith("A2"))
        job = client.post(f"/api/v1/controllers/{src['id']}/train", json={"episodes": 24, "seed": 5, "eval_starts": 1})
        job_id = job.raise_for_status().json()["id"]
        wait_for(client, job_id, until=lambda j: ((j["result"] or {}).get("live") or {}).get("episode", 0) >= 12,
                 logs=embedded.diagnostics)
        (pid,) = child_pids(embedded.process.pid)
        os.kill(pid, signal.SIGKILL)
        done = wait_for(client, job_id, timeout=600, logs=embedded.diagnostics)
        assert done["state"] == "succeeded", done
        assert done["attempts"] == 2 and done["result"]["training"]["resumed_from_episode"] >= 10, done
        assert f"job {job_id}: re-queued, its worker (pid {pid}) exited" in embedded.log()
        assert not (embedded.store_dir / "jobs" / f"job-{job_id}").exists()  # checkpoints go once it succeeded


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_the_embedded_worker_ends_with_serve(tmp_path, how):
    """No orphan: the worker goes when `refit serve` goes, also when serve is killed and cannot clean up."""
    api = start_api(f"sqlite:///{tmp_path / 'refit.sqlite3'}", tmp_path, worker=True, REFIT_BROKER_URL="")
    try:
        (worker,) = wait_until(lambda: child_pids(api.process.pid))
        api.process.send_signal(how)
        assert api.process.wait(30) == (0 if how == signal.SIGTERM else -signal.SIGKILL)
        assert wait_until(lambda: not pid_alive(worker)), f"worker {worker} outlived serve:\n{api.log()[-3000:]}"
    finally:
        api.stop()
