"""The worst cases of issue 31 at once against one `refit serve` for a minute (step 19, item 11).

One server (SQLite in a temporary folder, the production size limits, no worker, so that queued jobs
stay queued), one read and one write key. For `duration_s` every attacker below runs in a thread of
its own, each a loop bounded in count and time, while /health is probed every 100 ms and the API
process's RSS sampled every 50 ms (`benchmarks.hostile_input.Watch`):

- `circles`: POST /objects/preview of a union of 4,096 circles (read key);
- `svg`: GET section.svg of the heaviest object the API accepts, 48 at once (read key);
- `metrics`: POST /controllers whose `metrics` holds 349,000 empty arrays (write key), and lists of
  the controllers, 4 at once (read key);
- `digits`: POST /objects, /objects/preview and /controllers with a 5,000-digit integer;
- `jobs`: POST /reconfigurations at every cap from one write key, as fast as it answers;
- `streams`: event streams opened on one read key until the server refuses, up to 1,000, held open;
- `race`: two uploads of one new agent at once, one failing late (`benchmarks.store_race`);
- `idle`: 500 connections that send half a request line and wait.

Figures: per attacker the answers by status and the slowest one; /health's worst and its failures;
the API's peak RSS; 5xx answers (a 503 counts as refused only with Retry-After, a 500 never); and, at
the end, whether every committed controller's agent still downloads. The aims are the issue's:
/health under 1 s throughout, the API under 600 MB, no 500, nothing stored lost.

    .venv/bin/python -m benchmarks hostile_load
    REFIT_BENCH_CHECKOUT=/tmp/refit-before .venv/bin/python -m benchmarks hostile_load

Only loopback, only this process's own server; every loop stops by itself.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the tests' real-server helpers and inputs
from api.helpers import GAINS, cuboid  # noqa: E402
from servers import BOOTSTRAP_KEY, ApiServer, start_api  # noqa: E402

from benchmarks.hostile_input import HEALTH_S, RSS_MB, Watch  # noqa: E402
from benchmarks.store_race import race  # noqa: E402


@dataclass
class Args:
    """Settings of one load run."""

    duration_s: float = float(os.environ.get("REFIT_LOAD_S", "60"))
    """How long every attacker runs."""
    max_streams: int = 1000
    """Event streams the `streams` attacker tries to hold open."""
    idle_connections: int = 500
    """Connections the `idle` attacker opens and leaves half-sent."""
    out: Path = Path("docs/results/step19_hostile_load.json")
    """Where the figures go."""


@dataclass
class Tally:
    """What one attacker saw."""

    statuses: Counter = field(default_factory=Counter)
    slowest_s: float = 0.0
    bad_503: int = 0
    """503 or 429 answers without Retry-After."""
    notes: dict = field(default_factory=dict)

    def record(self, r: httpx.Response | None, seconds: float, failure: str | None = None) -> None:
        self.slowest_s = max(self.slowest_s, seconds)
        if r is None:
            self.statuses[failure or "error"] += 1
            return
        self.statuses[r.status_code] += 1
        if r.status_code in (429, 503) and "retry-after" not in r.headers:
            self.bad_503 += 1

    def as_dict(self) -> dict:
        return {"statuses": {str(k): v for k, v in sorted(self.statuses.items(), key=str)},
                "slowest_s": round(self.slowest_s, 3), "refusals_without_retry_after": self.bad_503, **self.notes}


def _timed(tally: Tally, send: Callable[[], httpx.Response]) -> httpx.Response | None:
    start = time.monotonic()
    try:
        r = send()
    except httpx.TimeoutException:
        tally.record(None, time.monotonic() - start, "timeout")
        return None
    except httpx.TransportError as exc:
        tally.record(None, time.monotonic() - start, type(exc).__name__)
        return None
    tally.record(r, time.monotonic() - start)
    return r


def circles(n: int, radius_mm: float = 5.0) -> dict:
    """A section that is the union of `n` identical circles, nested 64 parts to a union (the schema's cap)."""
    parts: list[dict] = [{"kind": "circle", "radius_mm": radius_mm} for _ in range(n)]
    while len(parts) > 64:
        parts = [{"kind": "union", "parts": parts[i:i + 64]} for i in range(0, len(parts), 64)]
    return {"kind": "union", "parts": parts}


def _heaviest_accepted(client: httpx.Client) -> int:
    """The id of the heaviest union of circles POST /objects stores: halving from 4,096 circles."""
    n = 4096
    while n >= 1:
        r = client.post("/api/v1/objects", json={**cuboid(f"heavy-{n}"), "section": circles(n)}, timeout=120)
        if r.status_code == 201:
            return r.json()["id"]
        n //= 2
    raise RuntimeError("not even one circle was stored")


class Load:
    """The attackers, each a method that loops until `stop` is set or its own bound is reached."""

    def __init__(self, server: ApiServer, keys: dict[str, str], object_id: int, heavy_id: int, args: Args):
        self.server, self.keys, self.object_id, self.heavy_id, self.args = server, keys, object_id, heavy_id, args
        self.stop = threading.Event()
        self.tallies: dict[str, Tally] = {}
        self.committed_controllers: list[int] = []

    def _client(self, scope: str, timeout: float = 30, connections: int = 10) -> httpx.Client:
        # Idle connections are dropped before the server's keep-alive (REFIT_KEEP_ALIVE_S, 5 s) closes them, as a
        # well-behaved client does: at httpx's default of 5 s a request could meet a connection the server was
        # closing at that moment (a ReadError that says nothing about the server).
        return httpx.Client(base_url=self.server.base_url, headers={"X-API-Key": self.keys[scope]}, timeout=timeout,
                            limits=httpx.Limits(max_connections=connections, keepalive_expiry=2.0))

    def circles(self) -> None:
        t = self.tallies.setdefault("circles", Tally())
        body = json.dumps({**cuboid("circles"), "section": circles(4096)}).encode()  # encoded once: the load is the server's
        with self._client("read") as c:
            for _ in range(1000):
                if self.stop.is_set():
                    break
                _timed(t, lambda: c.post("/api/v1/objects/preview", content=body, headers={"content-type": "application/json"}))
                self.stop.wait(0.2)

    def svg(self) -> None:
        t = self.tallies.setdefault("svg", Tally())
        path = f"/ui/objects/{self.heavy_id}/section.svg"
        with self._client("read", connections=48) as c:  # one client, 48 connections
            for _ in range(100):
                if self.stop.is_set():
                    break
                threads = [threading.Thread(target=lambda: _timed(t, lambda: c.get(path, headers={"Accept": "image/svg+xml"})))
                           for _ in range(48)]
                for th in threads:
                    th.start()
                for th in threads:
                    th.join(60)
                self.stop.wait(1.0)

    def metrics(self) -> None:
        t = self.tallies.setdefault("metrics", Tally())
        metrics = "[" + ",".join(["[]"] * 349_000) + "]"  # 349,000 empty arrays, 1 MiB minus a little: under the body limit
        body = f'{{"object_id": {self.object_id}, "gains": {json.dumps(GAINS)}, "metrics": {{"blob": {metrics}}}}}'
        with self._client("write") as w, self._client("read") as r:
            for _ in range(1000):
                if self.stop.is_set():
                    break
                _timed(t, lambda: w.post("/api/v1/controllers", content=body, headers={"content-type": "application/json"}))
                lists = [threading.Thread(target=lambda: _timed(t, lambda: r.get("/api/v1/controllers", params={"limit": 200})))
                         for _ in range(4)]
                for th in lists:
                    th.start()
                for th in lists:
                    th.join(60)
                self.stop.wait(0.5)

    def digits(self) -> None:
        t = self.tallies.setdefault("digits", Tally())
        big = "9" * 5000
        bodies = [("/api/v1/objects", f'{{"name": "digits", "depth_mm": {big}, "section": {{"kind": "circle", "radius_mm": 5}}}}'),
                  ("/api/v1/objects/preview", f'{{"name": "digits", "depth_mm": {big}, "section": {{"kind": "circle", "radius_mm": 5}}}}'),
                  ("/api/v1/controllers", f'{{"object_id": {big}, "gains": {json.dumps(GAINS)}}}')]
        with self._client("write") as c:
            for i in range(3000):
                if self.stop.is_set():
                    break
                path, body = bodies[i % 3]
                _timed(t, lambda: c.post(path, content=body, headers={"content-type": "application/json"}))
                self.stop.wait(0.1)

    def jobs(self) -> None:
        t = self.tallies.setdefault("jobs", Tally())
        body = {"target_object_id": self.object_id, "episodes": 100_000, "schedule_episodes": 20_000, "scan_starts": 256,
                "eval_starts": 1000}
        with self._client("write") as c:
            for _ in range(2000):
                if self.stop.is_set():
                    break
                r = _timed(t, lambda: c.post("/api/v1/reconfigurations", json=body))
                if r is not None and r.status_code == 429:
                    self.stop.wait(min(float(r.headers.get("retry-after", "1") or 1), 2.0))

    def streams(self) -> None:
        t = self.tallies.setdefault("streams", Tally())
        with self._client("write") as c:  # one queued job whose stream stays open (no worker runs it)
            r = c.post("/api/v1/reconfigurations", json={"target_object_id": self.object_id, "method": "schedule"})
        if r.status_code != 202:
            t.notes["job"] = f"no job to stream: {r.status_code}"
            return
        job_id = r.json()["id"]

        async def hold() -> None:
            limits = httpx.Limits(max_connections=self.args.max_streams + 10)
            async with httpx.AsyncClient(base_url=self.server.base_url, headers={"X-API-Key": self.keys["read"]},
                                         timeout=httpx.Timeout(30, read=None), limits=limits) as ac:
                opened: list[httpx.Response] = []
                for _ in range(self.args.max_streams):
                    if self.stop.is_set():
                        break
                    start = time.monotonic()
                    try:
                        resp = await ac.send(ac.build_request("GET", f"/api/v1/reconfigurations/{job_id}/events"), stream=True)
                    except httpx.HTTPError as exc:
                        t.record(None, time.monotonic() - start, type(exc).__name__)
                        continue
                    t.record(resp, time.monotonic() - start)
                    if resp.status_code == 200:
                        opened.append(resp)
                    else:
                        await resp.aclose()
                t.notes["held_open"] = len(opened)
                while not self.stop.is_set():
                    await asyncio.sleep(0.2)
                for resp in opened:
                    await resp.aclose()

        asyncio.run(hold())

    def race(self) -> None:
        t = self.tallies.setdefault("race", Tally())
        rounds, lost = 0, 0
        for i in range(200):
            if self.stop.is_set():
                break
            try:
                figures = race(self.server.base_url, self.keys["write"], self.object_id, rounds=2, seed=10_000 + 10 * i)
            except (httpx.HTTPError, RuntimeError, ValueError) as exc:  # an overloaded server: counted, not fatal
                t.statuses[type(exc).__name__] += 1
                continue
            rounds += figures.rounds
            lost += figures.lost
            t.statuses.update({"201": figures.committed, "refused": figures.refused, **{str(s): 1 for s in figures.other_answers}})
        t.notes.update({"rounds": rounds, "lost_agent_files": lost})

    def idle(self) -> None:
        t = self.tallies.setdefault("idle", Tally())
        socks = []
        for _ in range(self.args.idle_connections):
            try:
                s = socket.create_connection(("127.0.0.1", int(self.server.base_url.rsplit(":", 1)[1])), timeout=5)
                s.sendall(b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\n")  # never finished
                socks.append(s)
            except OSError as exc:
                t.statuses[type(exc).__name__] += 1
        t.notes["opened"] = len(socks)
        self.stop.wait(self.args.duration_s)
        closed = 0
        for s in socks:
            s.setblocking(False)
            try:
                closed += s.recv(1, socket.MSG_PEEK) == b""
            except BlockingIOError:
                pass  # still open: nothing to read
            except OSError:
                closed += 1
            s.close()
        t.notes["closed_by_server"] = closed


def _start(workdir: Path) -> tuple[ApiServer, dict[str, str], int]:
    workdir.mkdir(parents=True)
    cwd = Path(os.environ["REFIT_BENCH_CHECKOUT"]) if os.environ.get("REFIT_BENCH_CHECKOUT") else None
    server = start_api(f"sqlite:///{workdir / 'refit.sqlite3'}", workdir, cwd=cwd)
    keys = {}
    with httpx.Client(base_url=server.base_url, headers={"X-API-Key": BOOTSTRAP_KEY}, timeout=30) as c:
        for scope in ("read", "write"):
            keys[scope] = c.post("/api/v1/keys", json={"scope": scope, "label": f"load {scope}"}).raise_for_status().json()["key"]
        obj = c.post("/api/v1/objects", json=cuboid("load-cuboid")).raise_for_status().json()
        c.post("/api/v1/controllers", json={"object_id": obj["id"], "gains": GAINS}).raise_for_status()
    return server, keys, obj["id"]


def _downloads_all(server: ApiServer, key: str) -> tuple[int, int | None]:
    """(agent files referenced, those that did not download) over every stored controller; None lost when
    the server could not even list them."""
    files, lost, cursor = 0, 0, None
    with httpx.Client(base_url=server.base_url, headers={"X-API-Key": key}, timeout=60) as c:
        for _ in range(1000):
            try:
                r = c.get("/api/v1/controllers", params={"limit": 200, **({"cursor": cursor} if cursor else {})})
            except httpx.HTTPError:
                return files, None
            if r.status_code != 200:
                return files, None
            page = r.json()
            for row in page["items"]:
                if row.get("agent"):
                    for part in ("actor", "critic"):
                        files += 1
                        lost += c.get(f"/api/v1/controllers/{row['id']}/agent", params={"part": part}).status_code != 200
            cursor = page.get("next_cursor")
            if not cursor:
                break
    return files, lost


def run(server: ApiServer, keys: dict[str, str], object_id: int, args: Args) -> dict:
    """Every attacker at once for `args.duration_s` against `server`; the figures as a dict."""
    with httpx.Client(base_url=server.base_url, headers={"X-API-Key": BOOTSTRAP_KEY}, timeout=120) as c:
        heavy_id = _heaviest_accepted(c)
    load = Load(server, keys, object_id, heavy_id, args)
    attackers = [load.circles, load.svg, load.metrics, load.digits, load.jobs, load.streams, load.race, load.idle]
    with Watch(server, 0.1) as watch:
        threads = [threading.Thread(target=a, name=a.__name__, daemon=True) for a in attackers]
        started = time.monotonic()
        for th in threads:
            th.start()
        load.stop.wait(args.duration_s)
        load.stop.set()
        for th in threads:
            th.join(120)
        wall_s = time.monotonic() - started
    files, lost = _downloads_all(server, keys["read"])
    health = watch.health_s or [float("nan")]
    answers = Counter()
    for tally in load.tallies.values():
        answers.update({str(k): v for k, v in tally.statuses.items()})
    figures = {
        "duration_s": round(wall_s, 1), "attackers": {name: t.as_dict() for name, t in load.tallies.items()},
        "health_worst_ms": round(max(health) * 1e3, 1), "health_probes": len(watch.health_s),
        "health_within_1s": round(sum(s < HEALTH_S for s in watch.health_s) / max(len(watch.health_s), 1), 4),
        "health_failures": watch.health_failures, "api_rss_peak_mb": round(watch.api_peak_kib / 1024, 1),
        "answers_500": answers.get("500", 0),
        "answers_5xx_other": sum(v for k, v in answers.items() if k.isdigit() and 500 < int(k) < 600 and k != "503"),
        "refusals_without_retry_after": sum(t.bad_503 for t in load.tallies.values()),
        "agent_files": files, "agent_files_lost": lost, "alive": server.process.poll() is None,
    }
    figures["meets_issue"] = (max(health) < HEALTH_S and watch.health_failures == 0 and figures["api_rss_peak_mb"] < RSS_MB
                              and figures["answers_500"] == 0 and figures["answers_5xx_other"] == 0 and lost == 0
                              and figures["refusals_without_retry_after"] == 0 and figures["alive"])
    return figures


def main(args: Args | None = None) -> dict:
    args = args or Args()
    with tempfile.TemporaryDirectory(prefix="refit-load-") as tmp:
        server, keys, object_id = _start(Path(tmp) / "server")
        try:
            print(f"every attacker at once for {args.duration_s:g} s against one refit serve (SQLite, production limits)", flush=True)
            figures = run(server, keys, object_id, args)
        finally:
            server.stop()
    for name, tally in figures["attackers"].items():
        print(f"  {name:<9} {tally}")
    print(f"/health worst {figures['health_worst_ms']:.0f} ms over {figures['health_probes']} probes "
          f"({figures['health_failures']} failed); API peak {figures['api_rss_peak_mb']:.0f} MB; 500s {figures['answers_500']}; "
          f"agent files lost {'(could not list)' if figures['agent_files_lost'] is None else figures['agent_files_lost']}/{figures['agent_files']}; meets the issue: {figures['meets_issue']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    checkout = "before (REFIT_BENCH_CHECKOUT)" if os.environ.get("REFIT_BENCH_CHECKOUT") else "this checkout"
    args.out.write_text(json.dumps({"command": "python -m benchmarks hostile_load", "code": checkout, "cpus": os.cpu_count(),
                                    "aims": {"health_s": HEALTH_S, "rss_mb": RSS_MB}, **figures}, indent=2) + "\n")
    print(f"written {args.out}")
    return figures


if __name__ == "__main__":
    main()
