"""Latency and throughput of the registry API on loopback, against GET /health in the same run.

Load tool: a small asyncio + httpx load generator (below): C concurrent keep-alive connections,
each sending its next request as soon as the previous answer arrived, for a fixed time per
endpoint. The server is `refit serve` (one uvicorn process) on SQLite and on PostgreSQL (durable
defaults, fsync on), started exactly as the integration tests start it. The client shares the
machine's cores with the server, so the absolute figures are a lower bound; the ratio to
GET /health (same server, same client, same minute) is the registry's own cost.

    .venv/bin/python -m benchmarks api_latency
"""

from __future__ import annotations

import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the tests' real-server helpers
from servers import BOOTSTRAP_KEY, PostgresServer, start_api  # noqa: E402


@dataclass
class Args:
    """Settings of one benchmark run."""

    seconds: float = 4.0
    """Measuring time per endpoint and backend."""
    concurrency: int = 8
    """Concurrent connections of the load generator."""
    preload: int = 200
    """Objects stored before GET /objects is measured (it returns pages of `limit`)."""
    limit: int = 50
    """Page size of GET /objects."""
    out: Path = Path("docs/results/api_latency.json")
    """Where the figures go (a PNG of the same name beside it)."""
    tree: Path | None = None
    """The checkout `refit serve` runs from (default: this one); another tree measures its code with this
    same script, e.g. a worktree of the commit before a change."""


@dataclass
class Result:
    latencies_ms: list[float] = field(default_factory=list)
    errors: int = 0
    wall_s: float = 0.0
    server_cpu_s: float = 0.0

    def summary(self) -> dict[str, float]:
        lat = sorted(self.latencies_ms)
        q = statistics.quantiles(lat, n=100) if len(lat) >= 2 else [lat[0]] * 99
        return {"requests": len(lat), "errors": self.errors, "p50_ms": q[49], "p95_ms": q[94], "throughput_rps": len(lat) / self.wall_s,
                "server_cpu_ms_per_request": self.server_cpu_s / max(len(lat), 1) * 1e3}


def process_cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc), in seconds: the server's own cost, which
    other load on the machine changes far less than it changes latencies."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cuboid(i: int) -> dict:
    return {"name": f"bench-{i}", "section": {"kind": "rectangle", "width_mm": 5 + (i % 50) * 0.1, "height_mm": 8.0}, "depth_mm": 20.0}


async def load(base_url: str, method: str, path: str, args: Args, body_of=None) -> Result:
    """Keep `concurrency` requests in flight for `seconds`; every answer must be 2xx."""
    res = Result()
    counter = iter(range(10**9))
    limits = httpx.Limits(max_connections=args.concurrency, max_keepalive_connections=args.concurrency)
    async with httpx.AsyncClient(base_url=base_url, headers={"X-API-Key": BOOTSTRAP_KEY}, limits=limits, timeout=30) as client:
        await client.get("/api/v1/health")  # open a connection before the clock starts
        deadline = time.perf_counter() + args.seconds

        async def worker() -> None:
            while time.perf_counter() < deadline:
                kw = {"json": body_of(next(counter))} if body_of else {}
                t0 = time.perf_counter()
                r = await client.request(method, path, **kw)
                res.latencies_ms.append((time.perf_counter() - t0) * 1e3)
                res.errors += r.status_code >= 300

        start = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(args.concurrency)))
        res.wall_s = time.perf_counter() - start
    return res


def bench_backend(name: str, url: str, workdir: Path, args: Args, progress: Progress, task) -> dict[str, dict]:
    server = start_api(url, workdir, cwd=args.tree)
    try:
        with httpx.Client(base_url=server.base_url, headers={"X-API-Key": BOOTSTRAP_KEY}) as c:
            for i in range(args.preload):
                c.post("/api/v1/objects", json=cuboid(10**6 + i)).raise_for_status()
        out = {}
        for label, method, path, body in (
            ("GET /health", "GET", "/api/v1/health", None),
            (f"GET /objects?limit={args.limit}", "GET", f"/api/v1/objects?limit={args.limit}", None),
            ("POST /objects", "POST", "/api/v1/objects", cuboid),
        ):
            progress.update(task, description=f"{name}: {label}")
            cpu_before = process_cpu_s(server.process.pid)
            result = asyncio.run(load(server.base_url, method, path, args, body))
            result.server_cpu_s = process_cpu_s(server.process.pid) - cpu_before  # the client's last answers included
            out[label] = result.summary()
            progress.advance(task)
        return out
    finally:
        server.stop()


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    labels = list(next(iter(results.values())))
    width = 0.38
    for i, (backend, rows) in enumerate(results.items()):
        xs = [j + (i - 0.5) * width for j in range(len(labels))]
        axes[0].bar(xs, [rows[lab]["p50_ms"] for lab in labels], width, label=f"{backend} p50")
        axes[0].scatter(xs, [rows[lab]["p95_ms"] for lab in labels], color="k", marker="_", s=200, zorder=3)
        axes[1].bar(xs, [rows[lab]["throughput_rps"] for lab in labels], width, label=backend)
    for ax, title in zip(axes, ("latency (ms): bars p50, ticks p95", "throughput (requests/s)")):
        ax.set_xticks(range(len(labels)), labels, rotation=12, fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def page_serialisation(limit: int, repeats: int = 200) -> dict[str, float]:
    """One page of objects as JSON: validated through pydantic (`Page[ObjectOut]`, as a response_model
    would) against the direct dict of stored columns that GET /objects sends (ms per page)."""
    import datetime as dt

    from fastapi.encoders import jsonable_encoder

    from app.api.schemas import ObjectOut, Page
    from app.control.etcl import features
    from app.control.geometry import parse_assembly_object

    rows = []
    for i in range(limit):
        geometry = parse_assembly_object(cuboid(i)).spec.model_dump(mode="json")
        rows.append({"id": i + 1, "name": geometry["name"], "geometry": geometry, "features": features(parse_assembly_object(geometry)), "created_at": dt.datetime.now(dt.timezone.utc)})

    def via_pydantic() -> bytes:
        page = Page[ObjectOut](items=[ObjectOut.model_validate(r) for r in rows], next_cursor=None)
        return json.dumps(jsonable_encoder(Page[ObjectOut].model_validate(page.model_dump()))).encode()

    def direct() -> bytes:
        return json.dumps({"items": [{**r, "created_at": r["created_at"].isoformat()} for r in rows], "next_cursor": None}).encode()

    out = {}
    for name, fn in (("pydantic_ms", via_pydantic), ("direct_ms", direct)):
        fn()
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        out[name] = (time.perf_counter() - t0) / repeats * 1e3
    return out


def main(args: Args | None = None) -> dict:
    args = args or Args()
    results: dict[str, dict] = {}
    ser = page_serialisation(args.limit)
    print(f"one page of {args.limit} objects to JSON: via pydantic {ser['pydantic_ms']:.2f} ms, direct {ser['direct_ms']:.2f} ms "
          f"(x{ser['pydantic_ms'] / ser['direct_ms']:.1f})")
    pg = PostgresServer.start(durable=True)
    try:
        with tempfile.TemporaryDirectory(prefix="refit-bench-") as tmp, Progress(
            TextColumn("{task.description}"), BarColumn(), TimeRemainingColumn()
        ) as progress:
            task = progress.add_task("api", total=6)
            backends = {"sqlite": f"sqlite:///{Path(tmp) / 'bench.sqlite3'}", "postgresql": pg.create_database("refit_bench")}
            for name, url in backends.items():
                workdir = Path(tmp) / name
                workdir.mkdir()
                results[name] = bench_backend(name, url, workdir, args, progress, task)
    finally:
        pg.stop()
    print(f"concurrency {args.concurrency}, {args.seconds:.0f} s per endpoint; ratio = p50 / p50 of GET /health")
    print("server CPU = the API process's CPU time per request (PostgreSQL's own not counted); x health: of the same run")
    print(f"{'backend':<11}{'endpoint':<24}{'p50 ms':>9}{'p95 ms':>9}{'req/s':>9}{'x health':>10}{'CPU ms':>8}{'x health':>10}{'errors':>8}")
    for backend, rows in results.items():
        base, base_cpu = rows["GET /health"]["p50_ms"], rows["GET /health"]["server_cpu_ms_per_request"]
        for label, r in rows.items():
            r["ratio_to_health_p50"] = r["p50_ms"] / base
            r["cpu_ratio_to_health"] = r["server_cpu_ms_per_request"] / base_cpu
            print(f"{backend:<11}{label:<24}{r['p50_ms']:>9.2f}{r['p95_ms']:>9.2f}{r['throughput_rps']:>9.0f}{r['ratio_to_health_p50']:>10.2f}"
                  f"{r['server_cpu_ms_per_request']:>8.2f}{r['cpu_ratio_to_health']:>10.2f}{r['errors']:>8}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items() if k != "tree"},
                                   "tree": "this checkout" if args.tree is None else f"another checkout ({args.tree.name})", "page_serialisation": ser, "results": results}, indent=2))
    plot(results, args.out.with_suffix(".png"))
    print(f"written {args.out} and {args.out.with_suffix('.png')}")
    return results


if __name__ == "__main__":
    main()
