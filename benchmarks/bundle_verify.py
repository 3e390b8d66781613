"""`refit artefact verify` on crafted bundles, and `refit serve --worker` stopped while a job runs (issue 31,
items 7 and 8): what each costs and how it ends.

Verify: each crafted file (the zip64 end record declaring the 1.2M entries its directory holds, a
manifest that is a JSON list, one nested 100,000 deep, members named `../../x` and `/tmp/x`, a manifest
without `controller`) is verified by `refit artefact verify` in a child of a small wrapper process:
the wall time, the exit status, the child's peak RSS (getrusage RUSAGE_CHILDREN in the wrapper, whose
only child it is), whether a traceback was printed, and the first line of the message.

Serve: `refit serve --worker` (SQLite, embedded broker) with a schedule job running gets SIGTERM: the
seconds until serve exited, its processes still alive 10 s after the signal, and the job's row then.

The checkout under test is this one, or REFIT_BENCH_CHECKOUT (e.g. the unchanged code of a worktree):

    .venv/bin/python -m benchmarks bundle_verify
    REFIT_BENCH_CHECKOUT=/path/to/before .venv/bin/python -m benchmarks bundle_verify
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the tests' crafted inputs and real-server helpers
from cli.test_serve_shutdown import descendants, job_row, start_schedule_job  # noqa: E402
from security.test_bundle_bomb import good_manifest, manifest_bundle, zip64_directory_bomb  # noqa: E402
from servers import pid_alive, start_api  # noqa: E402


def crafted(folder: Path) -> dict[str, Path]:
    """The cases of issue 31, item 7, as files."""
    files = {}
    zip64_directory_bomb(files.setdefault("zip64 end record, 1.2M entries", folder / "zip64.zip"))
    files["manifest a JSON list"] = manifest_bundle(folder / "list.zip", [good_manifest()])
    files["manifest 100,000 deep"] = manifest_bundle(folder / "deep.zip", None, raw=b"[" * 100_000 + b"]" * 100_000)
    for label, name in (("member ../../x", "../../x"), ("member /tmp/x", "/tmp/x")):
        members = {"policy.onnx": b"policy", name: b"x"}
        files[label] = manifest_bundle(folder / f"name{len(files)}.zip", good_manifest(members), members)
    no_controller = good_manifest()
    del no_controller["controller"]
    files["manifest without controller"] = manifest_bundle(folder / "no_controller.zip", no_controller)
    return files


def verify(checkout: Path, bundle: Path) -> dict:
    wrapper = textwrap.dedent(f"""
        import resource, subprocess, sys, time
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", "from app.cli import main; main()", "artefact", "verify", {str(bundle)!r}],
                              capture_output=True, text=True, timeout=300)
        wall = time.perf_counter() - start
        sys.stdout.write(proc.stdout)
        sys.stderr.write(proc.stderr)
        print("figures", wall, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr)
        sys.exit(proc.returncode)
    """)
    proc = subprocess.run([sys.executable, "-c", wrapper], capture_output=True, text=True, cwd=checkout, timeout=600,
                          env={**os.environ, "COLUMNS": "400"})
    said, figures = proc.stderr.rsplit("figures", 1)
    wall, rss_kib = figures.split()
    message = next((line for line in (said + proc.stdout).splitlines() if line.strip()), "")
    return {"exit": proc.returncode, "wall_s": round(float(wall), 2), "peak_rss_mb": round(int(rss_kib) / 1024, 1),
            "traceback": "Traceback" in said, "message": message.replace(str(bundle.parent), "<tmp>")[:160]}


def serve_stop(checkout: Path, workdir: Path) -> dict:
    database = workdir / "refit.sqlite3"
    api = start_api(f"sqlite:///{database}", workdir, worker=True, cwd=checkout, REFIT_BROKER_URL="")
    try:
        job_id = start_schedule_job(api, database)
        time.sleep(2.0)  # well inside the job
        tree = descendants(api.process.pid)
        api.process.send_signal(signal.SIGTERM)
        sent = time.monotonic()
        try:
            api.process.wait(60)
        except subprocess.TimeoutExpired:
            pass
        exited = time.monotonic() - sent
        time.sleep(max(0.0, 10.0 - exited))
        alive = [p for p in tree if pid_alive(p)]
        row = job_row(database, job_id)
    finally:
        for pid in descendants(api.process.pid) + [p for p in tree if pid_alive(p)]:
            os.kill(pid, signal.SIGKILL)  # what the old code left: only this benchmark's own processes
        api.stop()
    return {"serve_exit_s": round(exited, 2), "processes": len(tree), "alive_after_10_s": len(alive),
            "job_state": row["state"], "job_lease_held": row["lease_owner"] is not None, "job_attempts": row["attempts"]}


def main() -> None:
    checkout = Path(os.environ.get("REFIT_BENCH_CHECKOUT", str(REPO))).resolve()
    label = "this checkout" if checkout == REPO else checkout.name
    out: dict = {"checkout": label, "verify": {}}
    with tempfile.TemporaryDirectory(prefix="refit-bundle-verify-") as tmp:
        for case, path in crafted(Path(tmp)).items():
            figures = out["verify"][case] = verify(checkout, path)
            print(f"{label}: {case}: exit {figures['exit']} in {figures['wall_s']} s, peak {figures['peak_rss_mb']} MB, "
                  f"traceback {'yes' if figures['traceback'] else 'no'}: {figures['message']}", flush=True)
        serve = out["serve_sigterm"] = serve_stop(checkout, Path(tmp))
        print(f"{label}: SIGTERM to serve with a job running: serve exited after {serve['serve_exit_s']} s; "
              f"{serve['alive_after_10_s']} of its {serve['processes']} processes alive 10 s after the signal; job "
              f"{serve['job_state']}, lease {'held' if serve['job_lease_held'] else 'free'}, attempts {serve['job_attempts']}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
