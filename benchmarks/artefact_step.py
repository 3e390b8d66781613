"""Step 6: latency of `Controller.step` (ONNX Runtime policy + the MHCC step) against the same policy
evaluated with numpy alone (plus the same MHCC step) in the same run. Goal: p99 under 0.5 ms.
Then the exported policy's accuracy for the shipped A5 agent on 10,000 observations: ONNX Runtime
against torch (both float32; goal under 1e-5) and each against the same graph in float64."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from app.artefact.bundle import PolicyGraph, build_bundle, observation_divisors
from app.artefact.runtime import Controller
from app.control.controller import ControllerConfig, MHCCController, ObservationScale, decouple
from app.learning.agent import load_agent, save_agent
from app.learning.ddpg import init_networks
from app.learning.networks import NetworkSpec
from app.learning.seed_registry import seed_agent_dir
from app.presets import preset

STEPS = 20_000
GAINS = {"x": 8e-5, "y": 8e-5, "z": 4.8e-7, "alpha": 0.08, "beta": 0.08, "gamma": 0.0555}


def numpy_policy(actor, divisors: np.ndarray, clip: float):
    """The actor as plain numpy matmuls (the baseline)."""
    layers = [(m.weight.detach().numpy().astype(np.float32), m.bias.detach().numpy().astype(np.float32))
              for m in actor if hasattr(m, "weight")]

    def policy(raw: np.ndarray) -> np.ndarray:
        x = np.clip(raw / divisors, -clip, clip).astype(np.float32)
        for i, (w, b) in enumerate(layers):
            x = x @ w.T + b
            x = np.maximum(x, 0) if i < len(layers) - 1 else np.tanh(x)
        return x

    return policy


def percentiles(samples: list[float]) -> tuple[float, float, float]:
    a = np.array(samples) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def main() -> None:
    cfg, scale = ControllerConfig(depth_m=0.02), ObservationScale()
    with tempfile.TemporaryDirectory() as tmp:
        actor, critic = init_networks(NetworkSpec(), seed=0)
        save_agent(tmp, actor, critic, {"object": preset("A", 5).assembly.to_dict(), "gains": GAINS})
        bundle = Path(tmp) / "c.zip"
        build_bundle(tmp, bundle, controller=cfg, observation_scale=scale, env_config={})
        ctrl = Controller.load(bundle)
    policy = numpy_policy(actor, observation_divisors(scale, cfg.depth_m).astype(np.float32), scale.clip)
    mhcc = MHCCController(GAINS, cfg)
    rng = np.random.default_rng(0)
    poses = rng.normal(size=(STEPS, 6)) * [1e-3, 1e-3, 5e-3, 0.01, 0.01, 0.01]
    wrenches = rng.normal(size=(STEPS, 6)) * [5, 5, 5, 0.2, 0.2, 0.2]

    def runtime_step(i: int) -> np.ndarray:
        return ctrl.step(poses[i], wrenches[i])

    def numpy_step(i: int) -> np.ndarray:
        dec = decouple(poses[i], wrenches[i], cfg)
        raw = np.concatenate([poses[i], dec.wrench_comp]).astype(np.float32)
        return mhcc.step(poses[i], wrenches[i], policy(raw), decoupled=dec)

    results = {}
    for name, fn in (("runtime (onnxruntime)", runtime_step), ("numpy policy", numpy_step)):
        for i in range(500):  # warm-up
            fn(i)
        samples = []
        for i in range(STEPS):
            t0 = time.perf_counter()
            fn(i)
            samples.append(time.perf_counter() - t0)
        results[name] = percentiles(samples)
    diff = max(np.abs(runtime_step(i) - numpy_step(i)).max() for i in range(200))
    for name, (p50, p99, worst) in results.items():
        print(f"{name:>22}: p50 {p50:.3f} ms, p99 {p99:.3f} ms, max {worst:.2f} ms over {STEPS} steps")
    r, n = results["runtime (onnxruntime)"], results["numpy policy"]
    print(f"runtime / numpy: p50 x{r[0] / n[0]:.2f}, p99 x{r[1] / n[1]:.2f}; goal p99 < 0.5 ms; "
          f"largest increment difference {diff:.2e}")
    accuracy()


def accuracy(observations: int = 10_000) -> None:
    """Largest output difference of the shipped A5 policy: ONNX Runtime, torch float32, float64."""
    import torch

    with tempfile.TemporaryDirectory() as tmp:
        bundle = Path(tmp) / "A5.zip"
        build_bundle(seed_agent_dir("A", 5), bundle, lineage={"method": "ddpg", "sources": []})
        ctrl = Controller.load(bundle)
    cfg = ControllerConfig.from_dict(ctrl.manifest["controller"])
    scale = ObservationScale(**ctrl.manifest["observation_scale"])
    div = observation_divisors(scale, cfg.depth_m)
    raw = (np.random.default_rng(7).normal(size=(observations, 12)) * div * 4).astype(np.float32)
    graph = PolicyGraph(load_agent(seed_agent_dir("A", 5)).actor, div, scale.clip).eval()
    with torch.no_grad():
        torch32 = graph(torch.as_tensor(raw)).numpy()
    onnx, exact = ctrl.policy(raw), graph.in_float64(raw)
    print(f"A5 policy on {observations} observations, largest |difference|: ONNX vs torch (float32 both) "
          f"{np.abs(onnx - torch32).max():.1e} (goal < 1e-5); ONNX vs float64 {np.abs(onnx - exact).max():.1e}; "
          f"torch float32 vs float64 {np.abs(torch32 - exact).max():.1e}")


if __name__ == "__main__":
    main()
