"""`make demo`: the main job end to end on the embedded default (SQLite, the filesystem broker, the
local artefact store; no Redis, no PostgreSQL).

1. starts `refit serve` (the API and one embedded worker process) on a free loopback port;
2. loads the shipped seed registry (objects and source controllers with trained agents);
3. submits the paper's group A target (label 5, the pentagonal prism) through the REST API, to be
   reconfigured from the group's four other objects with ETCL and WDPD;
4. follows the job's server-sent events with a progress bar;
5. prints the gains, the similarity weights, the evaluation, and where the bundle is.

Everything lives under data/demo/ (wiped at the start, so each run is a fresh registry). Run in a
terminal, the demo then keeps its server (and the dashboard) up until Ctrl-C; otherwise, and after
Ctrl-C, it prints how to reopen the dashboard on the same data: `make demo-serve`
(`python -m app.demo serve`, `refit serve` on data/demo/ with the demo's key, port REFIT_DEMO_PORT).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
DEMO_DIR = Path(os.environ.get("REFIT_DEMO_DIR") or ROOT / "data" / "demo")
API_KEY = "demo-admin-key-please-change-0123456789"
GROUP, TARGET_LABEL = "A", 5
EPISODES = int(os.environ.get("REFIT_DEMO_EPISODES", "120"))
SERVE_PORT = int(os.environ.get("REFIT_DEMO_PORT", "8000"))
EVAL_STARTS = int(os.environ.get("REFIT_DEMO_EVAL_STARTS", "100"))
#: the gain-schedule search's budget (unset: the API's default, 240 from the sources' schedules, 960 from
#: the best constant) and the constant scan's starts (steps 14-15)
SCHEDULE_EPISODES = int(os.environ["REFIT_DEMO_SCHEDULE_EPISODES"]) if os.environ.get("REFIT_DEMO_SCHEDULE_EPISODES") else None
SCAN_STARTS = int(os.environ.get("REFIT_DEMO_SCAN_STARTS", "16"))
#: Algorithm 1's start states per source (the API's default; a test's 2-episode demo asks for fewer)
SIMILARITY_SAMPLES = int(os.environ.get("REFIT_DEMO_SIMILARITY_SAMPLES", "16"))
console = Console(width=None if sys.stdout.isatty() else 120)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demo_env() -> dict[str, str]:
    return {
        **os.environ,
        "REFIT_DATA_DIR": str(DEMO_DIR),
        "REFIT_DATABASE_URL": f"sqlite:///{DEMO_DIR / 'refit.sqlite3'}",
        "REFIT_STORE_DIR": str(DEMO_DIR / "store"),
        "REFIT_BROKER_URL": "",
        "REFIT_BOOTSTRAP_API_KEY": API_KEY,
        "OMP_NUM_THREADS": "1",
    }


def start_server(env: dict[str, str]) -> tuple[subprocess.Popen, str]:
    port = free_port()
    log = open(DEMO_DIR / "server.log", "ab")
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--log-level", "warning"],
                            env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"the server exited ({proc.returncode}); see {DEMO_DIR / 'server.log'}")
        try:
            if httpx.get(f"{base}/api/v1/health", timeout=2).status_code == 200:
                return proc, base
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    proc.terminate()
    raise SystemExit("the server did not become healthy in 90 s")


def follow(client: httpx.Client, job_id: int) -> dict:
    """Read the job's server-sent events and draw the progress until the job is finished."""
    job: dict = {}
    columns = (TextColumn("[bold]{task.fields[stage]:<10}"), BarColumn(), TaskProgressColumn(),
               TextColumn("{task.fields[note]}"), TextColumn("elapsed"), TimeElapsedColumn(),
               TextColumn("left"), TimeRemainingColumn())
    with Progress(*columns, console=console) as bar:
        task = bar.add_task("job", total=1.0, stage="queued", note="")
        while True:
            try:
                with client.stream("GET", f"/api/v1/reconfigurations/{job_id}/events", params={"max_seconds": 3600},
                                   timeout=None) as resp:
                    resp.raise_for_status()
                    event = "job"
                    for line in resp.iter_lines():
                        if line.startswith("event: "):
                            event = line[7:].strip()
                        if not line.startswith("data: "):
                            continue
                        if event == "end":  # the stream's own end: max_seconds reached (reconnect) or the key refused
                            reason = json.loads(line[6:]).get("reason", "")
                            if "max_seconds" not in reason:
                                raise SystemExit(f"the job's event stream ended: {reason}")
                            break
                        job = json.loads(line[6:])
                        live = (job.get("result") or {}).get("live") or {}
                        if job.get("stage") == "transfer" and "episode" in live:
                            note = f"episode {live['episode']}/{live['episodes']}, return {live['last_return']:.1f}"
                        else:
                            note = job.get("message") or ""
                        bar.update(task, completed=job["progress"], stage=job.get("stage") or job["state"], note=note)
                if job.get("state") in ("succeeded", "failed", "cancelled"):
                    return job
            except httpx.TransportError:
                time.sleep(1)


def report_evaluation(ev: dict) -> None:
    """The policy, the constant controllers and the searched schedule on the same seeded starts, and the
    champion (steps 8 and 14): what ships, and by how much it beats the best constant."""
    rows = ([("policy", ev)] if "mean_return" in ev else []) + list((ev.get("baselines") or {}).items())
    baselines = ev.get("baselines") or {}
    starts = ev.get("starts") or next(iter(baselines.values()))["starts"]
    t = Table(title=f"evaluation over {starts} seeded starts (return: a penalty, higher is better; "
                    f"champion: {ev.get('champion', 'policy')}, the bundle)")
    for col in ("controller", "gain scale", "mean return", "success", "mean |F| N", "peak |F| N", "hold RMS |F| N"):
        t.add_column(col, justify="right")
    for name, e in rows:
        hold = e.get("end_force_rms_n")
        kind = f"x{e['gain_scale']:.3g}" if "gain_scale" in e else ("scheduled" if name == "schedule" else "adaptive")
        t.add_row(name, kind, f"{e['mean_return']:.2f}",
                  f"{e['success_rate']:.0%}", f"{e['mean_force_n']:.3f}", f"{e['peak_force_n']:.2f}",
                  f"{hold:.3f}" if hold is not None else "-")
    console.print(t)
    console.print(f"champion rule: {ev.get('champion_rule', 'the highest mean return')}")
    d = ev.get("vs_best_constant")
    if d:
        console.print(f"[bold]ships {ev['champion']}[/]: {d['mean_difference']:+.2f} return per insertion over the best constant "
                      f"({100 * (d['relative'] or 0):+.1f} %, 90 % interval {d['interval_90'][0]:+.2f} to {d['interval_90'][1]:+.2f}), "
                      f"better on {d['fraction_better']:.0%} of the {d['starts']} starts")
    elif ev.get("champion") == "best_constant":
        console.print("[bold]ships the best constant[/]: nothing searched or learned beat it on these starts")


def report(client: httpx.Client, job: dict, base: str) -> None:
    result = job["result"] or {}
    if job["state"] != "succeeded":
        console.print(f"[red]job {job['id']} {job['state']}[/]: {job.get('error')}")
        raise SystemExit(1)
    etcl = result["etcl"]
    t = Table(title=f"ETCL gains for the target ({etcl['law']} law), from each source")
    t.add_column("dim")
    t.add_column("gain", justify="right")
    for ref in etcl["per_reference"]:
        t.add_column(ref["reference"], justify="right")
    for d, v in etcl["gains"].items():
        t.add_row(d, f"{v:.3g}", *[f"{r['gains'][d]:.3g}" for r in etcl["per_reference"]])
    console.print(t)
    sim = result.get("similarity")
    if sim:
        w = Table(title="similarity weights W (sources x action dimensions)")
        w.add_column("source")
        for d in sim["dimensions"]:
            w.add_column(d, justify="right")
        for name, row in zip(sim["sources"], sim["weights"]):
            w.add_row(name, *[f"{v:.2f}" for v in row])
        console.print(w)
    report_evaluation(result["evaluation"])
    from app.presets import preset

    sched = (result["evaluation"].get("baselines") or {}).get("schedule")
    if sched:
        from app.control.schedule import GainSchedule
        from app.sim.plots import schedule_plot

        best = result["evaluation"]["baselines"]["best_constant"]["gain_scale"]
        png = schedule_plot(GainSchedule.from_dict(sched["schedule"]), DEMO_DIR / "schedule.png",
                            title=f"{preset(GROUP, TARGET_LABEL).name}: searched gain schedule",
                            best_constant=best)
        console.print(f"the searched schedule (gain scale against contact force): {png.relative_to(ROOT)}")
    start = (result.get("schedule") or {}).get("start") or {}
    if start.get("from") == "sources":
        done = result["schedule"]["config"]["episodes"]
        how = (f"{start['picked']}'s, the best of the {len(start['sources'])} sources' schedules on the scan's starts"
               if start["weights"] == "transfer" else
               f"the mixture of the {len(start['sources'])} sources' own schedules ({start['weights']} weights)")
        console.print(f"the search started from {how}: {done} search episodes against the cold search's "
                      f"{start['cold_budget']} ({start['episodes_saved']} saved)")
    cid = result["controller_id"]
    r = client.get(f"/api/v1/controllers/{cid}/artefact")
    r.raise_for_status()
    bundle = DEMO_DIR / f"controller-{cid}.zip"
    bundle.write_bytes(r.content)
    digest = hashlib.sha256(r.content).hexdigest()
    assert digest == result["artefact"]["sha256"] == r.headers["ETag"].strip('"'), "bundle digest mismatch"
    console.print(f"reconfigured controller {cid}: bundle {bundle.relative_to(ROOT)} ({len(r.content)} bytes, sha256 {digest[:16]}...)")
    console.print(f"run it without the service: refit artefact run {bundle.relative_to(ROOT)} --episodes 10")


def main() -> None:
    from app.presets import preset

    t0 = time.monotonic()
    shutil.rmtree(DEMO_DIR, ignore_errors=True)
    DEMO_DIR.mkdir(parents=True)
    env = demo_env()
    proc, base = start_server(env)
    try:
        load = subprocess.run([sys.executable, "-m", "app.cli", "seed", "load"], env=env, cwd=ROOT,
                              capture_output=True, text=True)
        if load.returncode != 0:
            raise SystemExit(f"seed load failed:\n{load.stderr}")
        console.print(f"seed registry loaded: {load.stdout.strip()}")
        with httpx.Client(base_url=base, headers={"X-API-Key": API_KEY}, timeout=60) as client:
            target = preset(GROUP, TARGET_LABEL).assembly.to_dict()
            obj = client.post("/api/v1/objects", json=target).raise_for_status().json()
            sources = [c for c in client.get("/api/v1/controllers", params={"kind": "source", "limit": 100}).json()["items"]
                       if c["name"].startswith(f"{GROUP}") and c["agent"]]
            console.print(f"target {obj['name']} (object {obj['id']}); sources: {', '.join(c['name'] for c in sources)}")
            body = {"target_object_id": obj["id"], "source_controller_ids": [c["id"] for c in sources],
                    "method": "wdpd", "episodes": EPISODES, "seed": 0, "eval_starts": EVAL_STARTS,
                    "scan_starts": SCAN_STARTS, "similarity_samples": SIMILARITY_SAMPLES}
            if SCHEDULE_EPISODES is not None:
                body["schedule_episodes"] = SCHEDULE_EPISODES
            job = client.post("/api/v1/reconfigurations", json=body,
                              headers={"Idempotency-Key": "demo-A5"}).raise_for_status().json()
            console.print(f"job {job['id']} queued")
            job = follow(client, job["id"])
            report(client, job, base)
            finish(proc, base, job)
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
    console.print(f"demo took {time.monotonic() - t0:.0f} s")


# ------------------------------------------------------------------- after the demo: its dashboard


def reopen_lines(job: dict | None = None) -> list[str]:
    """How to look at the demo's registry again once its server has stopped."""
    page = f"#/jobs/{job['id']}" if job else ""
    return ["reopen the dashboard on this demo's data: make demo-serve   (or: python -m app.demo serve)",
            f"  then open http://127.0.0.1:{SERVE_PORT}/{page} and enter the API key {API_KEY}",
            f"  (the next `make demo` wipes {_shown(DEMO_DIR)}/ and starts a fresh registry)"]


def _shown(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def finish(proc: subprocess.Popen, base: str, job: dict) -> None:
    """In a terminal, keep the server (and its dashboard) up until Ctrl-C; in any case say how to reopen it."""
    interactive = sys.stdin.isatty() and sys.stdout.isatty()
    if interactive:
        console.print(f"[bold]dashboard:[/] {base}/#/jobs/{job['id']}   API key: {API_KEY}", highlight=False)
        console.print("the server keeps running for the dashboard; press Ctrl-C to stop it")
        try:
            proc.wait()
        except KeyboardInterrupt:
            console.print()
    for line in reopen_lines(job):
        console.print(line, highlight=False)


def serve() -> None:
    """`refit serve` on the last demo's data (no wipe, no new job) with the demo's key, until Ctrl-C."""
    if not (DEMO_DIR / "refit.sqlite3").exists():
        raise SystemExit(f"no demo registry at {DEMO_DIR}: run `make demo` first")
    console.print(f"dashboard: http://127.0.0.1:{SERVE_PORT}/   API key: {API_KEY}   (Ctrl-C stops it)", highlight=False)
    sys.stdout.flush()
    os.chdir(ROOT)
    # become `refit serve` (exec, not a child): Ctrl-C and SIGTERM reach the server, which stops its worker
    os.execve(sys.executable, [sys.executable, "-m", "app.cli", "serve", "--port", str(SERVE_PORT)], demo_env())


if __name__ == "__main__":
    serve() if sys.argv[1:] == ["serve"] else main()
