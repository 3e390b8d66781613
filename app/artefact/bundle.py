"""Build the deployable controller bundle (format `refit-controller-bundle`, version 1).

One zip file:

- `manifest.json`: format and version; the object (geometry contract) and its sha256; the gains;
  action bounds and how a maps to K_eff; observation layout, units and normalisation; frames and
  units; control period, feed, saturation and limits; reward coefficients; lineage (sources,
  similarity weights, job); evaluation; library versions; the sha256 of every other file.
- `policy.onnx`: raw observation (N, 12) in, revision factors (N, 6) out; normalisation and
  clipping inside the graph. What ships (`policy.kind`): the learned actor, a gain schedule
  (step 14: the schedule's function of the contact force as the graph) or a constant (action zero).
- `policy.safetensors`: the actor's weights (for retraining), or the schedule's parameters.
- `ros2_controllers.yaml`: the gains as a ros2_control admittance-style parameter file with bounds.
- `README.md`: what the controller is for and how to run it.
- `refit_runtime/`: the runtime (this package's app/artefact/runtime.py, app/artefact/manifest.py (the
  manifest's schema), app/control/controller.py, app/control/schedule.py and app/control/supervisor.py (step
  17's tare and safety supervisor), numpy and onnxruntime only), importable from the zip itself: the bundle runs
  without the service and without this package installed.
- `manifest.sha256`: the sha256 of manifest.json's bytes (the manifest covers the rest).

Members carry a fixed timestamp and sorted order, so the same agent gives the same bytes.
"""

from __future__ import annotations

import copy
import hashlib
import importlib.metadata
import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import nn

from app.artefact.runtime import (
    FORMAT, FORMAT_VERSION, MANIFEST, MANIFEST_DIGEST, ONNX_INPUT, ONNX_OUTPUT, POLICY_ONNX, sha256,
)
from app.control.controller import DIMENSIONS, ControllerConfig, ObservationScale
from app.learning.agent import ACTOR_FILE, load_agent

ONNX_OPSET = 18
ZIP_DATE = (1980, 1, 1, 0, 0, 0)
OBS_LAYOUT = ["x", "y", "z", "th_x", "th_y", "th_z", "F_x", "F_y", "F_z", "M_x", "M_y", "M_z"]
OBS_UNITS = ["m", "m", "m", "rad", "rad", "rad", "N", "N", "N", "N m", "N m", "N m"]


def observation_divisors(scale: ObservationScale, depth_m: float) -> np.ndarray:
    """What `app.control.controller.observe` divides each raw observation component by."""
    return np.array([scale.lateral_m] * 2 + [depth_m] + [scale.angle_rad] * 3 + [scale.force_n] * 3 + [scale.moment_nm] * 3)


class PolicyGraph(nn.Module):
    """raw observation -> normalise and clip -> actor -> clip to [-1, 1] (what goes into policy.onnx)."""

    def __init__(self, actor: nn.Module, divisors: np.ndarray, clip: float):
        super().__init__()
        self.actor = actor
        self.register_buffer("divisors", torch.as_tensor(divisors, dtype=torch.float32))
        self.clip = float(clip)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        x = torch.clamp(observation / self.divisors, -self.clip, self.clip)
        return torch.clamp(self.actor(x), -1.0, 1.0)

    def in_float64(self, observations: np.ndarray) -> np.ndarray:
        """The graph's output for raw observations (N, 12), computed in float64 on a copy.

        The reference that float32 evaluations (ONNX Runtime's, torch's own) approximate: two float32
        evaluations differ by their kernels' rounding, so neither is the other's yardstick.
        """
        reference = copy.deepcopy(self).double().eval()
        with torch.no_grad():
            return reference(torch.as_tensor(np.asarray(observations, np.float64))).numpy()

    @classmethod
    def actor_only(cls, actor: nn.Module) -> "PolicyGraph":
        """The graph without normalisation, for inputs already normalised (as `observe` does)."""
        return cls(actor, np.ones(12), clip=np.inf)


def export_onnx(graph: PolicyGraph) -> bytes:
    """ONNX bytes of the policy graph (torch.export-based exporter, dynamic batch)."""
    import logging
    import warnings

    graph.eval()
    # the exporter logs a line per optional operator library it does not find (torchvision): not ours
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            graph, (torch.zeros(2, 12),), dynamo=True, input_names=[ONNX_INPUT], output_names=[ONNX_OUTPUT],
            dynamic_shapes=({0: torch.export.Dim("batch")},), opset_version=ONNX_OPSET, verbose=False,
        )
    return program.model_proto.SerializeToString()


RUNTIME_PACKAGE = "refit_runtime"
#: the runtime's modules: where each lives in this package (its imports of each other become relative)
_RUNTIME_MODULES = {"controller.py": "control/controller.py", "schedule.py": "control/schedule.py",
                    "supervisor.py": "control/supervisor.py",
                    "manifest.py": "artefact/manifest.py", "runtime.py": "artefact/runtime.py"}
_RUNTIME_INIT = '''"""The Refit controller runtime, shipped inside the bundle (numpy and onnxruntime only).

    import sys; sys.path.insert(0, "controller.zip")   # this bundle: Python imports from the zip
    from refit_runtime import Controller
'''
_RUNTIME_INIT += '"""\n\nfrom .runtime import BundleError, Controller, load_bytes, read_verified  # noqa: F401\n'


def runtime_files() -> dict[str, bytes]:
    """The bundle's `refit_runtime/` package: the runtime's sources with their imports made relative."""
    app_dir = Path(__file__).resolve().parents[1]
    files = {f"{RUNTIME_PACKAGE}/__init__.py": _RUNTIME_INIT.encode()}
    for name, source in _RUNTIME_MODULES.items():
        text = (app_dir / source).read_text()
        for other, other_source in _RUNTIME_MODULES.items():
            module = "app." + other_source.removesuffix(".py").replace("/", ".")
            text = text.replace(f"from {module} import", f"from .{other.removesuffix('.py')} import")
        if "from app." in text or "import app." in text:
            raise RuntimeError(f"{source}: imports more of the package than the bundle carries")
        files[f"{RUNTIME_PACKAGE}/{name}"] = text.encode()
    return files


def _versions() -> dict[str, str]:
    out = {}
    for dist in ("refit-assembly", "torch", "onnx", "onnxruntime", "numpy", "mujoco"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def ros2_yaml(gains: dict[str, float], cfg: ControllerConfig, shipped: str = "the constant-gain (ETCL) controller") -> str:
    """ros2_control admittance-style parameters: per axis the compliance K, its bounds, and the damping
    D = T / K of the equivalent admittance (force -> velocity) for controllers that take damping."""
    t = cfg.control_period_s
    axes = list(DIMENSIONS)
    params = {
        "refit_mhcc_admittance": {
            "ros__parameters": {
                "control_period_s": t,
                "feed_speed_m_per_s": cfg.feed_speed_m_per_s,
                "reference_force_z_n": cfg.f_ref_z_n,
                "axes": axes,
                "admittance": {
                    "selected_axes": [True] * 6,
                    "compliance_per_period": [gains[a] for a in axes],
                    "compliance_min": [0.0] * 6,
                    "compliance_max": [2.0 * gains[a] for a in axes],
                    "damping": [t / gains[a] for a in axes],
                    "stiffness": [0.0] * 6,
                    "units": {"compliance": "m/N (x, y, z), rad/(N m) (alpha, beta, gamma) per control period",
                              "damping": "N s/m (x, y, z), N m s/rad (angles)"},
                },
                "max_increment_per_period": list(cfg.max_increment),
            }
        }
    }
    header = ("# Refit MHCC controller gains as ros2_control admittance-style parameters.\n"
              f"# What ships: {shipped}.\n"
              "# policy.onnx revises each compliance within [min, max] = [0, 2] x K at run time (K_eff = (1 + a) K).\n")
    return header + yaml.safe_dump(params, sort_keys=False)


def _readme(manifest: dict) -> str:
    obj = manifest["object"]
    ev = shipped_evaluation(manifest.get("evaluation") or {})
    lines = [
        f"# Refit controller for `{obj['name']}`",
        "",
        "A force-guided peg-in-hole controller (model-hybrid compliance control) for this cross-section.",
        f"What ships: {manifest['policy']['summary']}.",
        "",
        "## Run it",
        "The runtime ships inside this zip (`refit_runtime/`); it needs numpy and onnxruntime only",
        "(`pip install numpy onnxruntime`). With the zip saved as `controller.zip` (the dashboard's download is",
        "named `controller-<id>-bundle.zip`: use that name in both places):",
        "```python",
        "import sys",
        "sys.path.insert(0, 'controller.zip')           # Python imports the runtime from the zip itself",
        "from refit_runtime import Controller",
        "ctrl = Controller.load('controller.zip')      # refuses a changed or unknown bundle",
        "ctrl.reset()                                  # before each insertion",
        "pose = [0.0, 0.0, 0.0005, 0.0, 0.0, 0.0]      # TCP in the hole frame (m, rad)",
        "wrench = [0.0, 0.0, -0.5, 0.0, 0.0, 0.0]      # wrist reading (N, N m)",
        "dr = ctrl.step(pose, wrench)                  # every control period: the TCP increment",
        "print(dr)",
        "```",
        f"- control period {manifest['controller']['control_period_s'] * 1e3:.0f} ms; feed "
        f"{manifest['controller']['feed_speed_m_per_s'] * 1e3:.1f} mm/s along -Z of the hole frame",
        "- pose: TCP [x, y, z, th_x, th_y, th_z] in the hole frame (origin on the hole axis at its top face,",
        "  Z out of the hole; intrinsic x-y-z Euler angles), metres and radians",
        "- wrench: wrist sensor [F, M] in the sensor frame (N, N m), as the sensor reads it",
        "- returns the TCP increment for this period (same frame and units), saturated per axis",
        "",
        *_safety_readme(manifest),
        "## The policy",
        f"`policy.onnx`: input `{ONNX_INPUT}` float32 (N, 12) = {', '.join(OBS_LAYOUT)} (raw, SI units;",
        f"normalisation and clipping are inside the graph); output `{ONNX_OUTPUT}` float32 (N, 6) = revision",
        "factors a in [-1, 1] for x, y, z, alpha, beta, gamma; K_eff = (1 + a) * K.",
        "",
        "## Evaluation in simulation (of what ships)",
        f"success rate {ev.get('success_rate', float('nan')):.0%} over {ev.get('starts', '?')} seeded starts, "
        f"mean return {ev.get('mean_return', float('nan')):.2f} (a penalty: higher is better), "
        f"mean contact force {ev.get('mean_force_n', float('nan')):.3f} N, mean peak {ev.get('peak_force_n', float('nan')):.3f} N",
        "",
        "Every file's sha256 is in manifest.json; `refit artefact verify` checks them.",
    ]
    return "\n".join(lines) + "\n"


def _safety_readme(manifest: dict) -> list[str]:
    """The README's lines on the tare and the supervisor (step 17), only where the manifest has them."""
    lines: list[str] = []
    tare = manifest.get("tare")
    if tare and tare.get("enabled", True):
        n = int(tare.get("samples", 10))
        period = manifest["controller"]["control_period_s"]
        lines += [
            "## Taring (what the caller must guarantee)",
            f"At the start of every insertion (after `ctrl.reset()`) the first {n} calls of `ctrl.step` "
            f"({n * period * 1e3:.0f} ms) tare the wrist sensor: they return zero increments and average the "
            "readings into the sensor's bias, which is subtracted from every later reading. **The caller must "
            f"guarantee that for those {n} periods the robot is still and the peg is in free space, touching "
            "nothing** (start above the part); `ctrl.taring` is true while the tare runs, and "
            "`ctrl.report()['tare_offset']` gives the bias removed.",
            "",
        ]
    sup = manifest.get("supervisor")
    if sup and sup.get("enabled", True):
        lines += [
            "## Safety supervisor",
            "Between the policy and the compliance law a supervisor may only lower the gains (never above the "
            "policy's, never below the floor scales of `manifest.json` `supervisor.floor_scales`): on chatter "
            f"(mode `{sup.get('mode', 'chatter')}`) or a filtered contact force above "
            f"{sup.get('force_ceiling_n', 10.0):g} N it holds the floor for the rest of the insertion. "
            "`ctrl.report()['supervisor']['events']` says when (control period, time) and why; "
            "`Controller.load(path, supervisor=False)` switches it off for comparison.",
            "",
        ]
    return lines


def shipped_evaluation(evaluation: dict) -> dict:
    """The evaluation of the controller that ships (the champion's), not of the policy it may have beaten."""
    champion = evaluation.get("champion", "policy")
    if champion != "policy" and champion in (evaluation.get("baselines") or {}):
        return evaluation["baselines"][champion]
    return evaluation


def simulation_specs(obj: dict, gains: dict) -> tuple[ControllerConfig, ObservationScale, dict]:
    """The controller settings, observation scales and environment configuration the agent was trained with."""
    from app.sim.env import PegInHoleEnv

    env = PegInHoleEnv(obj, gains)
    try:
        return env.controller_config, env.config.obs_scale, env.config.to_dict()
    finally:
        env.close()


def _zero_actor() -> nn.Module:
    """An actor whose action is exactly zero (a constant-gain controller without any agent)."""

    class Zero(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("zero", torch.zeros(6))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x[:, :6] * 0.0 + self.zero

    return Zero()


def safetensors_bytes(module: nn.Module) -> bytes:
    from safetensors.torch import save

    return save({k: v.contiguous() for k, v in module.state_dict().items()})


def canonical_sha256(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def build_bundle(
    agent_dir: str | Path | None,
    out_path: str | Path,
    *,
    record: dict | None = None,
    schedule: dict | None = None,
    lineage: dict | None = None,
    evaluation: dict | None = None,
    controller: ControllerConfig | None = None,
    observation_scale: ObservationScale | None = None,
    env_config: dict | None = None,
    constant: dict | None = None,
    safety: dict | None = None,
) -> dict:
    """Write the bundle for a saved agent; returns its manifest.

    Controller settings, observation scales and the environment's limits and reward coefficients
    default to those of the simulation environment built for the agent's object and gains.
    `constant` = {"gains": {...}, "name": str, "gain_scale": float} packages a constant-gain
    controller instead (step 8: when a constant controller beat the policy): the same bundle format,
    those gains, and a policy whose action is zero (the actor's output layer zeroed, so tanh(0) = 0
    exactly), said in the manifest's `policy.kind`. `schedule` (a `GainSchedule` dict) packages a gain
    schedule: the ETCL gains of `record` and the schedule as the graph. Without an agent (`agent_dir`
    None: a schedule search alone) `record` gives the object and gains. `safety` (step 17, a
    `SafetyConfig` dict: {"supervisor": {...}, "tare": {...}}) adds the manifest's `supervisor` / `tare`
    blocks, which the runtime then runs; without it the bundle is as before.
    """
    from app.control.schedule import GainSchedule, schedule_actor

    if agent_dir is not None:
        agent = load_agent(agent_dir)
        record, actor = agent.record, agent.actor
    elif record is None or (schedule is None and constant is None):
        raise ValueError("build_bundle: without an agent, give the record and a schedule or a constant")
    else:
        actor = None
    gains = record["gains"] if constant is None else constant["gains"]
    if schedule is not None:
        sched = GainSchedule.from_dict(schedule)
        actor = schedule_actor(sched)
        kind = {"kind": "schedule", "schedule": sched.to_dict(),
                "summary": "a gain schedule (scales of the gains below as a function of the filtered contact force, "
                           "found by CMA-ES search)"}
    elif constant is not None:
        kind = {"kind": "constant", "constant": {k: v for k, v in constant.items() if k != "gains"},
                "summary": f"constant gains ({constant['name']}, x{constant['gain_scale']:.3g} of ETCL): the policy's action is always zero",
                "why": "a constant-gain controller beat the learned policy on the same seeded starts: its action is always zero"}
    else:
        kind = {"kind": "learned", "summary": f"ETCL gains adapted at every control period by a policy learned with "
                                              f"{record.get('method', 'DDPG')}"}
    if constant is not None and actor is None:
        actor = _zero_actor()
    elif constant is not None:
        actor = copy.deepcopy(actor)
        last = [m for m in actor.modules() if isinstance(m, nn.Linear)][-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.zero_()
    if controller is None or observation_scale is None or env_config is None:
        c, s, e = simulation_specs(record["object"], gains)
        controller, observation_scale, env_config = controller or c, observation_scale or s, env_config or e
    divisors = observation_divisors(observation_scale, controller.depth_m)
    graph = PolicyGraph(actor, divisors, observation_scale.clip)
    learned = constant is None and schedule is None
    files = {
        POLICY_ONNX: export_onnx(graph),
        "policy.safetensors": (Path(agent_dir) / ACTOR_FILE).read_bytes() if learned else safetensors_bytes(actor),
        "ros2_controllers.yaml": ros2_yaml(gains, controller, kind["summary"]).encode(),
        **runtime_files(),
    }
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "object": record["object"],
        "object_sha256": canonical_sha256(record["object"]),
        "gains": gains,
        "gain_units": {"x": "m/N", "y": "m/N", "z": "m/N", "alpha": "rad/(N m)", "beta": "rad/(N m)", "gamma": "rad/(N m)"},
        "action": {"names": list(DIMENSIONS), "low": [-1.0] * 6, "high": [1.0] * 6,
                   "maps_to": "K_eff = (1 + a) * K, per dimension (eq. 12)"},
        "observation": {"names": OBS_LAYOUT, "units": OBS_UNITS, "divide_by": divisors.tolist(),
                        "clip": observation_scale.clip, "normalised_inside_onnx": True,
                        "wrench": "gravity-compensated wrist reading, sensor frame, moments about the sensor origin"},
        "frames": {
            "hole": "origin on the hole axis at its top face, Z along the axis pointing out of the hole",
            "tcp_pose": "[x, y, z] of the TCP in the hole frame and intrinsic x-y-z Euler angles",
            "assembly": "{A}: on the peg axis at mid-insertion; the compliance law acts there (DO, DS)",
            "units": "m, N, rad, s; geometry in mm",
        },
        "controller": controller.to_dict(),
        "observation_scale": {k: v for k, v in observation_scale.to_dict().items()},
        "environment": env_config,
        "network": record.get("network"),
        "policy": {"file": POLICY_ONNX, "input": {"name": ONNX_INPUT, "shape": ["N", 12], "dtype": "float32"},
                   "output": {"name": ONNX_OUTPUT, "shape": ["N", 6], "dtype": "float32"}, "opset": ONNX_OPSET,
                   **kind},
        "lineage": lineage or {"method": record.get("method"), "sources": record.get("sources", [])},
        "evaluation": evaluation if evaluation is not None else record.get("evaluation", {}),
        "libraries": _versions(),
    }
    if safety:
        from app.control.supervisor import SafetyConfig

        manifest.update(SafetyConfig.from_dict(safety).to_dict())  # checked, and in its canonical form
    files["README.md"] = _readme(manifest).encode()
    manifest["files"] = {name: sha256(data) for name, data in sorted(files.items())}
    files[MANIFEST] = json.dumps(manifest, indent=2, sort_keys=True).encode()
    files[MANIFEST_DIGEST] = (sha256(files[MANIFEST]) + "\n").encode()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(files):
            info = zipfile.ZipInfo(name, date_time=ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, files[name])
    tmp = out_path.with_suffix(out_path.suffix + ".tmp")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(out_path)
    return manifest
