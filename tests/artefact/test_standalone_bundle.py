"""A bundle runs on its own: a fresh venv outside the checkout with numpy and onnxruntime only runs the
bundle README's own example, as written (step 16, item 8)."""

from __future__ import annotations

import re
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

from app.artefact.bundle import build_bundle
from app.control.schedule import GainSchedule, ScheduleBounds
from app.presets import preset

pytestmark = pytest.mark.slow


def test_the_readme_example_runs_in_a_fresh_venv_with_numpy_and_onnxruntime_only(tmp_path):
    bundle = tmp_path / "controller.zip"
    sched = GainSchedule(0.6, 0.2, 0.5, 0.15, 0.55, 0.25, 0.3, 0.1, bounds=ScheduleBounds(scale_max=0.7))
    gains = {"x": 8e-5, "y": 8e-5, "z": 4.8e-7, "alpha": 0.08, "beta": 0.08, "gamma": 0.0555}
    build_bundle(None, bundle, record={"object": preset("A", 5).assembly.to_dict(), "gains": gains},
                 schedule=sched.to_dict())
    readme = zipfile.ZipFile(bundle).read("README.md").decode()
    example = re.search(r"```python\n(.*?)```", readme, re.DOTALL).group(1)

    env_dir = tmp_path / "venv"
    # no pip inside it (ensurepip takes seconds and is not what is tested): this interpreter's pip installs into it
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    pip = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "numpy", "onnxruntime"],
                         capture_output=True, text=True, timeout=600)
    assert pip.returncode == 0, pip.stderr
    work = tmp_path / "elsewhere"
    work.mkdir()
    (work / "controller.zip").write_bytes(bundle.read_bytes())
    run = subprocess.run([str(py), "-I", "-c", example], cwd=work, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    increment = [float(v) for v in re.findall(r"-?\d+\.?\d*(?:e[-+]?\d+)?", run.stdout)]
    assert len(increment) == 6 and increment[2] < 0  # the feed moves the TCP down into the hole
    listed = subprocess.run([str(py), "-I", "-c", "import refit_runtime"], cwd=work, capture_output=True, text=True)
    assert listed.returncode != 0  # nothing was installed: the runtime came from the zip
