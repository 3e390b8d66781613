"""Pictures of one episode in the paper's views (matplotlib, headless).

- Fig. 9 view (`fig9_forces.png`): contact force and moment in {A} (F_dec, what the controller
  estimates) over time, with the effective gains K_eff = (1 + a) K, each relative to K.
- Fig. 10 view (`fig10_trajectory.png`): the TCP trajectory in the hole frame, in 3D and in the
  x-z and y-z planes, with the hole's top outline.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.control.geometry import Assembly
from app.sim.env import EnvConfig, PegInHoleEnv
from app.sim.experiments import run_episode

LABELS = ("x", "y", "z", "alpha", "beta", "gamma")


def plot_episode(asm: Assembly, out_dir: str | Path, gains=None, seed: int = 0, policy=None, config: EnvConfig | None = None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = PegInHoleEnv(asm, gains, config)
    ep = run_episode(env, seed, policy=policy, keep_trace=True)
    trace = ep["trace"]
    t = np.arange(1, len(trace) + 1) * env.config.control_period_s
    f = np.array([i["f_dec"] for i in trace])
    k = np.array([i["gains_effective"] for i in trace]) / env.gains.as_array()
    tcp = np.array([i["tcp"] for i in trace]) * 1e3
    result = "success" if ep["success"] else (ep["failure"] or "step limit")
    title = f"{asm.name}, seed {seed}: {result} in {ep['time_s']:.2f} s"

    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for i, name in enumerate(("F_x", "F_y", "F_z")):
        axes[0].plot(t, f[:, i], label=name)
    axes[0].set_ylabel("force in {A} [N]")
    for i, name in enumerate(("M_x", "M_y", "M_z")):
        axes[1].plot(t, f[:, 3 + i], label=name)
    axes[1].set_ylabel("moment in {A} [N m]")
    for i, name in enumerate(LABELS):
        axes[2].plot(t, k[:, i], label=f"K_{name}")
    axes[2].set_ylabel("K_eff / K")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8, ncol=3)
    fig.suptitle(title)
    fig.tight_layout()
    f9 = out / "fig9_forces.png"
    fig.savefig(f9, dpi=120)
    plt.close(fig)

    hole = np.vstack([env.scene.hole_mm, env.scene.hole_mm[:1]])
    fig = plt.figure(figsize=(13, 4.8))
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    ax3.plot(tcp[:, 0], tcp[:, 1], tcp[:, 2], color="C0")
    ax3.plot(hole[:, 0], hole[:, 1], np.zeros(len(hole)), color="0.5", lw=0.8)
    ax3.set_xlabel("x [mm]")
    ax3.set_ylabel("y [mm]")
    ax3.set_zlabel("z [mm]")
    for j, (axis, name) in enumerate(((0, "x"), (1, "y"))):
        ax = fig.add_subplot(1, 3, 2 + j)
        ax.plot(tcp[:, axis], tcp[:, 2], color="C0")
        ax.axhline(0.0, color="0.5", lw=0.8)
        ax.axhline(-asm.spec.depth_mm, color="0.5", lw=0.8, ls="--")
        ax.set_xlabel(f"{name} [mm]")
        ax.set_ylabel("z [mm]")
        ax.grid(alpha=0.3)
    fig.suptitle(f"TCP trajectory in the hole frame: {title}")
    fig.subplots_adjust(left=0.02, right=0.98, wspace=0.5)
    f10 = out / "fig10_trajectory.png"
    fig.savefig(f10, dpi=120)
    plt.close(fig)
    return [f9, f10]


def schedule_plot(schedule, path: str | Path, title: str = "Gain schedule", best_constant: float | None = None) -> Path:
    """Gain scale (of the ETCL gains) against the filtered contact force, one line per dimension group,
    with the best constant as a dashed line when given: what a schedule does, at a glance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from app.control.schedule import GROUPS

    hi = max(3.0 * schedule.threshold_n + 4.0 * schedule.width_n, 1.0)
    force = np.linspace(0.0, hi, 300)
    scales = schedule.scales(force)
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    for name, dims in GROUPS.items():
        ax.plot(force, scales[:, dims[0]], label=name)
    if best_constant is not None:
        ax.axhline(best_constant, color="grey", linestyle="--", label=f"best constant x{best_constant:.3g}")
    ax.axhline(schedule.bounds.scale_max, color="red", linestyle=":", linewidth=1, label=f"stable limit x{schedule.bounds.scale_max:.3g}")
    ax.axvline(schedule.threshold_n, color="black", linewidth=0.5)
    ax.set_xlabel("filtered contact force |F| [N]")
    ax.set_ylabel("gain scale (x ETCL)")
    ax.set_ylim(0, schedule.bounds.scale_max * 1.15)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
