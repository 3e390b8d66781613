"""One source training or one transfer, from an assembly object to a saved agent directory.

Output directory layout: the agent (actor.safetensors, critic.safetensors, agent.json), plus
`curve.json` (per-episode returns), `similarity.json` (transfers that evaluate it), `curve.png`,
and `checkpoint/` while the run is unfinished (a rerun with the same --out resumes from it).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np

from app.control.etcl import Gains
from app.control.geometry import Assembly, load_assembly_object
from app.learning import ddpg
from app.learning.agent import Agent, load_agent, save_agent
from app.learning.envs import agent_domain
from app.learning.evaluation import evaluate_policy
from app.learning.wdpd import TransferConfig, transfer

EnvMaker = Callable[[Assembly, Gains | None], Callable[[], gym.Env]]


def default_env_maker(assembly: Assembly, gains: Gains | None) -> Callable[[], gym.Env]:
    from app.learning.envs import peg_in_hole

    return peg_in_hole(assembly.spec.model_dump(mode="json"), gains)


def _space(space: gym.spaces.Box) -> dict:
    return {"shape": list(space.shape), "low": np.asarray(space.low).tolist(), "high": np.asarray(space.high).tolist()}


def _env_gains(env_fn: Callable[[], gym.Env], given: Gains | None) -> tuple[dict | None, dict, dict]:
    env = env_fn()
    used = getattr(env.unwrapped, "gains", given)
    obs_space, act_space = _space(env.observation_space), _space(env.action_space)
    env.close()
    if isinstance(used, Gains):
        used = used.as_dict()
    return used, obs_space, act_space


def _plot_curve(path: Path, returns: list[float], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from app.learning.evaluation import moving_average

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(returns, alpha=0.3, label="episode return")
    ax.plot(moving_average(returns), label="moving average (10)")
    ax.set_xlabel("episode")
    ax.set_ylabel("return")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _finish(out: Path, result: ddpg.TrainResult, record: dict, env_fn, eval_starts: int) -> dict:
    evaluation = evaluate_policy(env_fn, Agent(result.actor, result.critic).act, eval_starts) if eval_starts else {}
    record = {
        **record,
        "episode_returns": result.returns,
        "episodes": result.episodes,
        "env_steps": result.env_steps,
        "updates": result.updates,
        "evaluation": evaluation,
        "timing": {"train_wall_s": result.train_wall_s, **result.timing},
    }
    save_agent(out, result.actor, result.critic, record)
    (out / "curve.json").write_text(json.dumps({"returns": result.returns, "episodes": result.episodes}))
    _plot_curve(out / "curve.png", result.returns, record.get("method", "ddpg") + " on " + record["object"]["name"])
    shutil.rmtree(out / "checkpoint", ignore_errors=True)
    return record


def train_source(
    assembly_object: Any,
    out: str | Path,
    cfg: ddpg.DDPGConfig,
    gains: Gains | None = None,
    *,
    on_episode: ddpg.OnEpisode | None = None,
    eval_starts: int = 100,
    env_maker: EnvMaker = default_env_maker,
) -> dict | None:
    """DDPG on one object; writes the agent to `out` and returns its record (None if stopped early)."""
    assembly = load_assembly_object(assembly_object)
    out = Path(out)
    env_fn = env_maker(assembly, gains)
    used_gains, obs_space, act_space = _env_gains(env_fn, gains)
    result = ddpg.train(env_fn, cfg, on_episode=on_episode, checkpoint_dir=out / "checkpoint")
    if result.stopped:
        return None
    record = {
        "method": "ddpg", "object": assembly.spec.model_dump(mode="json"), "gains": used_gains,
        "settings": cfg.as_dict(), "observation_space": obs_space, "action_space": act_space,
    }
    return _finish(out, result, record, env_fn, eval_starts)


def transfer_to(
    assembly_object: Any,
    source_dirs: Sequence[str | Path],
    out: str | Path,
    cfg: ddpg.DDPGConfig,
    tcfg: TransferConfig,
    gains: Gains | None = None,
    *,
    on_episode: ddpg.OnEpisode | None = None,
    eval_starts: int = 100,
    env_maker: EnvMaker = default_env_maker,
    sources: Sequence[tuple[str, Agent]] | None = None,
    similarity=None,
) -> dict | None:
    """Transfer the source agents to a target object by `tcfg.method`; writes the new agent to `out`."""
    assembly = load_assembly_object(assembly_object)
    out = Path(out)
    if sources is None:
        sources = []
        for d in source_dirs:
            agent = load_agent(d)
            sources.append((agent.record.get("object", {}).get("name", Path(d).name), agent))
    env_fn = env_maker(assembly, gains)
    used_gains, obs_space, act_space = _env_gains(env_fn, gains)
    domains = [agent_domain(a.record, env_maker) for _, a in sources]
    res = transfer(env_fn, sources, cfg, tcfg, similarity=similarity, on_episode=on_episode,
                   checkpoint_dir=out / "checkpoint", source_env_fns=domains)
    if res.train.stopped:
        return None
    record = {
        "method": tcfg.method, "object": assembly.spec.model_dump(mode="json"), "gains": used_gains,
        "settings": {**cfg.as_dict(), "transfer": asdict(tcfg)},
        "observation_space": obs_space, "action_space": act_space,
        "sources": [name for name, _ in sources],
        "weights": None if res.weights is None else res.weights.tolist(),
        "similarity_s": res.similarity_s,
    }
    if res.similarity is not None:
        record["similarity"] = res.similarity.as_dict()
        out.mkdir(parents=True, exist_ok=True)
        res.similarity.write(out / "similarity.json")
    rec = _finish(out, res.train, record, env_fn, eval_starts)
    sim_tmp = (out / "checkpoint").with_name("checkpoint.similarity.json")
    sim_tmp.unlink(missing_ok=True)
    return rec
