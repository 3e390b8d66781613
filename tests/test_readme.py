"""Every command of the README's bash blocks, run as a newcomer would type it (in a fresh folder,
with no REFIT_* variables but those the README sets), against a real `refit serve`.

Budgets are made small (episodes, seeds, evaluation starts: `BUDGETS` and `EXTRA`), `refit serve`
runs in the background on a free port instead of :8000, `make demo` writes to a temporary folder
(REFIT_DEMO_DIR) and `make test` is not run (it is this suite). Everything else is the README's text.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from servers import free_port, wait_until

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow

#: Smaller budgets than the README's, applied to every command.
BUDGETS = [(r"--episodes \d+", "--episodes 2"), (r"--seeds \d+", "--seeds 1"),
           (r'"episodes": \d+', '"episodes": 2'), (r'"eval_starts": \d+', '"eval_starts": 2'),
           (r'"similarity_samples": \d+', '"similarity_samples": 2'), (r'"schedule_episodes": \d+', '"schedule_episodes": 16'),
           (r'"scan_starts": \d+', '"scan_starts": 1'), (r"--scan-starts \d+", "--scan-starts 1"),
           (r"--starts \d+", "--starts 2")]
#: Options appended to commands that start so: fewer evaluation starts, the experiment's output in the
#: test's folder (not docs/results/), a warm-up that fits 2 episodes (Fig. 8's runs need more than 10), and
#: of Fig. 8's methods WDPD alone beside the direct baseline that always runs.
EXTRA = {
    "refit train ": " --warmup 1 --eval-starts 2",
    "refit transfer ": " --warmup 1 --eval-starts 2 --samples 2",
    "refit experiment ": " --episodes 11 --eval-starts 2 --similarity-samples 2 --similarity-episodes 2 --methods wdpd --workers 1"
                         " --out results --runs exp-runs",
}
NOT_RUN = {"make test": "the whole test suite: this test is part of it"}


def strip_comment(line: str) -> str:
    """The command without its trailing `# comment` (a # inside quotes stays)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def bash_blocks(text: str) -> list[list[str]]:
    """The README's ```bash blocks as lists of commands (continuation lines joined, comments dropped)."""
    blocks = []
    for body in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        commands, current = [], ""
        for line in body.splitlines():
            if line.rstrip().endswith("\\"):
                current += line.rstrip()[:-1] + " "
                continue
            cmd = strip_comment(current + line).strip()
            current = ""
            if cmd:
                commands.append(cmd)
        blocks.append(commands)
    return blocks


def budgeted(cmd: str) -> str:
    for pattern, repl in BUDGETS:
        cmd = re.sub(pattern, repl, cmd)
    for prefix, extra in EXTRA.items():  # after each `refit X` of a `&&` chain
        cmd = " && ".join(part + extra if part.strip().startswith(prefix) else part for part in cmd.split(" && "))
    return cmd


def newcomer_env(**extra: str) -> dict[str, str]:
    """The shell of someone who just ran `make install` and activated the venv: no REFIT_* settings."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("REFIT_")}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["OMP_NUM_THREADS"] = "1"
    return {**env, **extra}


class Shell:
    """Runs commands one by one in `cwd`; `export` and `VAR=` lines carry over to the later ones."""

    def __init__(self, cwd: Path, env: dict[str, str]):
        self.cwd, self.env, self.prelude, self.background = cwd, env, [], []
        self.logs = cwd

    def run(self, cmd: str, timeout: float = 900) -> str:
        script = "\n".join(["set -euo pipefail", *self.prelude, cmd])
        proc = subprocess.run(["bash", "-c", script], cwd=self.cwd, env=self.env, capture_output=True, text=True, timeout=timeout)
        assert proc.returncode == 0, f"`{cmd}` exited {proc.returncode}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        if re.match(r"^(export )?[A-Za-z_]\w*=", cmd):
            self.prelude.append(cmd)
        return proc.stdout + proc.stderr

    def start(self, cmd: str, port: int) -> subprocess.Popen:
        """A server command in the background (its own process group); returns once it answers."""
        log = open(self.logs / f"bg-{len(self.background)}.log", "w")
        proc = subprocess.Popen(["bash", "-c", "\n".join([*self.prelude, f"exec {cmd}"])], cwd=self.cwd, env=self.env,
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.background.append(proc)

        def up() -> bool:
            try:
                return httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=2).status_code == 200
            except httpx.TransportError:
                return proc.poll() is not None
        assert wait_until(up, timeout=180) and proc.poll() is None, Path(log.name).read_text()
        return proc

    def log(self, i: int) -> str:
        return (self.logs / f"bg-{i}.log").read_text()

    def stop(self) -> None:
        for proc in self.background:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()


@pytest.fixture(scope="module")
def blocks() -> list[list[str]]:
    found = bash_blocks((REPO / "README.md").read_text())
    assert [b[0].split()[:2] for b in found] == [["make", "demo"], ["refit", "presets"], ["refit", "geometry"],
                                                 ["export", "REFIT_BOOTSTRAP_API_KEY=change-me-admin-key-000"]], \
        "the README's bash blocks changed: teach this test to run the new one"
    return found


@pytest.fixture
def demo_dir() -> Iterator[Path]:
    """Where this test's `make demo` writes: under the repository's git-ignored data/ as the real one
    (the demo names its files relative to the repository), not data/demo/ itself."""
    d = REPO / "data" / f"test-demo-{os.getpid()}"
    yield d
    shutil.rmtree(d, ignore_errors=True)


def test_quick_start_make_demo_then_the_printed_way_back_to_the_dashboard(blocks, demo_dir: Path, tmp_path: Path):
    from app.demo import API_KEY

    port = free_port()
    shell = Shell(REPO, newcomer_env(REFIT_DEMO_DIR=str(demo_dir), REFIT_DEMO_EPISODES="2", REFIT_DEMO_EVAL_STARTS="2",
                                     REFIT_DEMO_SCHEDULE_EPISODES="0", REFIT_DEMO_SCAN_STARTS="1", REFIT_DEMO_SIMILARITY_SAMPLES="2",
                                     REFIT_DEMO_PORT=str(port)))
    shell.logs = tmp_path
    ran = []
    try:
        for cmd in blocks[0]:
            if cmd in NOT_RUN:
                continue
            make = cmd.replace("make ", "make --no-print-directory -o install ", 1)  # .venv is there: no reinstall
            if cmd == "make demo-serve":
                shell.start(make, port)
                # the way back works: the dashboard, the key the demo printed, the demo's job
                assert httpx.get(f"http://127.0.0.1:{port}/").status_code == 200
                job = httpx.get(f"http://127.0.0.1:{port}/api/v1/reconfigurations/1", headers={"X-API-Key": API_KEY}).json()
                assert job["state"] == "succeeded" and job["result"]["controller_id"]
            else:
                out = shell.run(make)
                if cmd == "make demo":  # it ends by saying how to reopen its dashboard, with the key
                    assert "make demo-serve" in out and f"http://127.0.0.1:{port}/#/jobs/1" in out and API_KEY in out, out[-2000:]
            ran.append(cmd)
    finally:
        shell.stop()
    assert ran == [c for c in blocks[0] if c not in NOT_RUN]


def test_geometry_commands_run_on_the_shipped_examples(blocks, tmp_path: Path):
    shell = Shell(tmp_path, newcomer_env())
    for cmd in blocks[1]:
        out = shell.run(budgeted(cmd))
        if cmd.startswith("refit etcl"):
            gains = json.loads(out[out.index("{"):out.rindex("}") + 1])["gains"]
            assert set(gains) == {"x", "y", "z", "alpha", "beta", "gamma"} and all(v > 0 for v in gains.values())
    assert "<svg" in (tmp_path / "part.svg").read_text()
    assert zipfile.is_zipfile(tmp_path / "runs" / "controller.zip")
    assert any((tmp_path / "results").glob("fig8_step8_A*"))
    assert (tmp_path / "results" / "fig7_A.png").is_file()  # fig8-step8 draws fig7 from the similarity it distils with


def test_cad_commands_on_a_users_files(blocks, tmp_path: Path):
    """The CAD block: a user's STL (a hexagonal prism) and DXF (a circle outline), made here with the
    libraries a CAD tool's export would match."""
    import ezdxf
    import trimesh
    from shapely.geometry import Polygon

    hexagon = Polygon([(8 * math.cos(k * math.pi / 3), 8 * math.sin(k * math.pi / 3)) for k in range(6)])
    trimesh.creation.extrude_polygon(hexagon, 25.0).export(tmp_path / "part.stl")
    doc = ezdxf.new(units=4)  # millimetres, as the drawing header of a metric part says
    doc.modelspace().add_circle((0, 0), 7.5)
    doc.saveas(tmp_path / "outline.dxf")
    shell = Shell(tmp_path, newcomer_env())
    kinds = []
    for cmd in blocks[2]:
        shell.run(budgeted(cmd))
        kinds.append(json.loads((tmp_path / "part.json").read_text())["section"]["kind"])
    assert kinds == ["regular_polygon", "circle"]


def test_service_commands_with_the_ids_the_readme_gives(blocks, tmp_path: Path):
    port = free_port()
    shell = Shell(tmp_path, newcomer_env())
    outputs = {}
    try:
        for cmd in blocks[3]:
            cmd = budgeted(cmd).replace("127.0.0.1:8000", f"127.0.0.1:{port}")
            if cmd == "refit serve":
                shell.start(f"refit serve --port {port}", port)
                assert f"dashboard at http://127.0.0.1:{port}/" in shell.log(0)
                continue
            outputs[cmd] = shell.run(cmd)
    finally:
        shell.stop()
    assert "loading the seed registry into database sqlite:///data/refit.sqlite3" in outputs["refit seed load"]
    key = [out for c, out in outputs.items() if c.startswith("refit keys create")][0]
    assert re.search(r"^rk_\S+$", key, flags=re.M)
    posted = [json.loads(out) for c, out in outputs.items() if c.startswith("curl -s -X POST")]
    assert posted[0]["id"] == 11 and posted[0]["name"] == "pentagon"  # the README's object id
    assert posted[1]["id"] == 1 and posted[1]["params"]["target_object_id"] == 11  # and job id
    events = [out for c, out in outputs.items() if "/events" in c][0]
    last = json.loads([line for line in events.splitlines() if line.startswith("data: ")][-1][6:])
    assert last["state"] == "succeeded", last.get("error")
    assert last["result"]["controller_id"] == 9  # the README's controller id
    with zipfile.ZipFile(tmp_path / "controller.zip") as z:
        assert "manifest.json" in z.namelist()
    workers = json.loads([out for c, out in outputs.items() if "/workers" in c][0])
    assert [w for w in workers["items"] if w["alive"]]
