"""A CAD import beside busy processes: the 2,000-circle DXF of the hostile-input tests (0.47 s of CPU on an
idle core, refused by the point cap) through a real `CadPool`, alone (the baseline) and beside N busy
nice-0 loops, R times each: how long the refusal took and which refusal it was. The workers run at
`app.cad.isolation.WORKER_NICENESS`; at 10 the time limit refused it beside 3 loops (docs/benchmarks.md).

    .venv/bin/python -m benchmarks cad_under_load
"""

from __future__ import annotations

import io
import os
import subprocess
import sys
import time

from app.cad import ImportOptions
from app.cad.isolation import WORKER_NICENESS, CadLimits, CadPool
from app.control.geometry import GeometryError

LOOPS = (0, 3)
REPEATS = 3


def drawing(circles: int = 2000) -> bytes:
    import ezdxf

    doc = ezdxf.new(units=4)  # millimetres
    for i in range(circles):
        doc.modelspace().add_circle(((i % 50) * 12.0, (i // 50) * 12.0), 5)
    out = io.StringIO()
    doc.write(out)
    return out.getvalue().encode()


def main() -> None:
    data = drawing()
    pool = CadPool(CadLimits(workers=1))
    try:
        pool.run(drawing(1), "warm.dxf", ImportOptions(depth_mm=10))  # the worker is up before anything is timed
        print(f"CAD worker at nice {WORKER_NICENESS}, limits {pool.limits.time_s:g} s wall / {pool.limits.cpu_s:g} s CPU")
        for n in LOOPS:
            loops = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(n)]
            try:
                time.sleep(0.5 if n else 0)
                for _ in range(REPEATS):
                    start = time.perf_counter()
                    try:
                        pool.run(data, "drawing.dxf", ImportOptions(depth_mm=10))
                        verdict = "read (unexpected)"
                    except GeometryError as exc:  # the reader's refusal, or the pool's (CadError)
                        reason = exc.errors[0].reason
                        verdict = "point cap" if "points" in reason else "time limit" if "time limit" in reason else reason[:60]
                    print(f"  beside {n} busy loops: {time.perf_counter() - start:5.2f} s, refused by the {verdict}", flush=True)
            finally:
                for p in loops:
                    p.kill()
                    p.wait()
    finally:
        pool.close()
    print(f"(load average at the end {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
