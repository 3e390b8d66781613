"""What one `refit serve` costs to start: CPU seconds until /health answers, with the CAD workers started
with it (REFIT_CAD_PRESTART=true, the default: the baseline) and without, and all of it with the
workers' CPU once the server is stopped. The test suite starts several dozen servers (docs/benchmarks.md,
"The test suite").

    .venv/bin/python -m benchmarks server_start
"""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

REPEATS = 3


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def one_start(prestart: bool, port: int) -> tuple[float, float, float]:
    """(seconds to /health, the server's CPU seconds then, CPU seconds of it and its workers in all)."""
    with tempfile.TemporaryDirectory() as d:
        env = {**os.environ, "REFIT_DATABASE_URL": f"sqlite:///{d}/refit.sqlite3", "REFIT_STORE_DIR": f"{d}/store",
               "REFIT_DATA_DIR": f"{d}/data", "REFIT_BOOTSTRAP_API_KEY": "rk_" + "b" * 40,
               "REFIT_CAD_PRESTART": "true" if prestart else "false"}
        before = _children_cpu()
        start = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-c", "from app.cli import main; main()", "serve", "--port", str(port),
                                 "--no-worker", "--log-level", "warning"], env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if proc.poll() is not None:
                raise SystemExit(f"refit serve exited with {proc.returncode}")
            time.sleep(0.05)
        up = time.perf_counter() - start
        fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        server_cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        time.sleep(4.0 if prestart else 0.5)  # the CAD workers finish loading their libraries
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
        return up, server_cpu, _children_cpu() - before


def main() -> None:
    port = 28000 + os.getpid() % 1000
    print(f"refit serve on a fresh SQLite registry, {REPEATS} starts each (load average {os.getloadavg()[0]:.1f})")
    print(f"{'CAD workers':>24} {'to /health s':>13} {'server CPU s':>13} {'with workers CPU s':>19}")
    for prestart, label in ((True, "with the API (default)"), (False, "on the first upload")):
        rows = [one_start(prestart, port) for _ in range(REPEATS)]
        mean = [sum(r[k] for r in rows) / len(rows) for k in range(3)]
        print(f"{label:>24} {mean[0]:13.2f} {mean[1]:13.2f} {mean[2]:19.2f}")


if __name__ == "__main__":
    main()
