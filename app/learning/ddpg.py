"""DDPG for the MHCC environment (paper section 3.3.2), with hooks for the WDPD loss terms (eq. 22).

A small hand-written DDPG rather than SB3's: the WDPD terms enter both losses on every minibatch,
training must report per episode through a callback that can stop it, and a checkpoint must hold
the whole run (networks, targets, Adam states, replay buffer, RNG states) as plain tensors so a
killed job resumes bit-identically. SB3's DDPG would need its train() rewritten and its buffer and
optimisers pickled; what is left of it here (the update rule) is twenty lines.

Schedule: the first `warmup_episodes` act uniformly at random and only fill the replay buffer (the
paper's first 100 episodes, during which WDPD evaluates similarity); after that every
`train_every`-th environment step makes one gradient update of critic then actor, with Gaussian
exploration noise on the action.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F

from app.control.controller import reject_unknown_fields
from app.learning import checkpoint as ckpt
from app.learning.networks import Actor, Critic, NetworkSpec
from app.learning.replay import ReplayBuffer
from app.learning.seeding import episode_seed, make_generators, pick_device

EnvFactory = Callable[[], gym.Env]
OnEpisode = Callable[[int, int, float, dict], Any]


@dataclass
class DDPGConfig:
    """Training arguments (stored in agent.json as `settings`)."""

    episodes: int = 120
    """Total episodes, warm-up included."""
    warmup_episodes: int = 10
    """Episodes of uniform random actions that only fill the replay buffer (no updates)."""
    seed: int = 0
    """Seeds network init, exploration noise, minibatch sampling and every episode's reset."""
    gamma: float = 0.99
    """Discount rate."""
    tau: float = 0.005
    """Polyak rate of the target networks."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""
    batch_size: int = 128
    """Minibatch size."""
    buffer_size: int = 200_000
    """Replay capacity in transitions."""
    exploration_noise: float = 0.1
    """Std of the Gaussian noise added to the actor's action (action units, range [-1, 1])."""
    train_every: int = 2
    """Environment steps per gradient update after warm-up."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of actor and critic."""
    activation: str = "relu"
    """Hidden activation."""
    checkpoint_every: int = 10
    """Episodes between checkpoints (when a checkpoint directory is given)."""
    device: str = "cpu"
    """cpu (default), cuda or auto."""

    def network(self, obs_dim: int = 12, act_dim: int = 6) -> NetworkSpec:
        return NetworkSpec(obs_dim=obs_dim, act_dim=act_dim, hidden=tuple(self.hidden), activation=self.activation)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DDPGConfig":
        reject_unknown_fields(cls, d, "settings")
        d = dict(d)
        if "hidden" in d:
            d["hidden"] = tuple(d["hidden"])
        return cls(**d)

    def validate(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes: must be at least 1, got {self.episodes}")
        if not 0 <= self.warmup_episodes < self.episodes:
            raise ValueError(f"warmup_episodes: must be in [0, episodes), got {self.warmup_episodes}")
        if self.batch_size < 1 or self.train_every < 1:
            raise ValueError("batch_size and train_every: must be at least 1")


class Distillation(Protocol):
    """Extra loss terms added to DDPG's (eq. 22); WDPD's implementation is app.learning.wdpd."""

    def actor_term(self, obs: torch.Tensor, pi: torch.Tensor) -> torch.Tensor: ...

    def critic_term(self, obs: torch.Tensor, action: torch.Tensor, q: torch.Tensor) -> torch.Tensor: ...


def init_networks(spec: NetworkSpec, seed: int, actor_output_init: float | None = None) -> tuple[Actor, Critic]:
    """Actor and critic initialised from the seed alone (the global torch RNG is left untouched).

    `actor_output_init` > 0 redraws the actor's output layer from U(-x, x) (the DDPG paper's 3e-3), so
    that the first policy's actions are close to a = 0: for a residual actor, the controller it revises.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        actor, critic = Actor(spec), Critic(spec)
        if actor_output_init:
            output = actor[-2]  # the last Linear, before the tanh
            with torch.no_grad():
                output.weight.uniform_(-actor_output_init, actor_output_init)
                output.bias.uniform_(-actor_output_init, actor_output_init)
        return actor, critic


@dataclass
class TrainResult:
    """What a training run produced."""

    actor: Actor
    critic: Critic
    returns: list[float]
    episodes: list[dict]
    env_steps: int
    updates: int
    wall_s: float
    train_wall_s: float
    stopped: bool = False
    resumed_from: int = 0
    timing: dict = field(default_factory=dict)


def _episode_stats(forces: list[float], moments: list[float], steps: int, info: dict, phase: str) -> dict:
    return {
        "steps": steps,
        "success": bool(info.get("success", False)),
        "mean_force_n": float(np.mean(forces)) if forces else 0.0,
        "mean_moment_nm": float(np.mean(moments)) if moments else 0.0,
        "phase": phase,
    }


def train(
    env_fn: EnvFactory,
    cfg: DDPGConfig,
    *,
    distillation: Distillation | None = None,
    on_episode: OnEpisode | None = None,
    checkpoint_dir: str | Path | None = None,
    extra_state: dict | None = None,
    actor_output_init: float | None = None,
) -> TrainResult:
    """Train a DDPG agent (with optional distillation terms), resuming from `checkpoint_dir` if it holds one.

    `on_episode(episode, n_episodes, episode_return, info)` is called after each episode (episode
    counts from 1); returning False stops the run after a checkpoint, an exception propagates (the
    last periodic checkpoint stays). `extra_state` is stored in the checkpoint's JSON.
    `actor_output_init` goes to `init_networks` (a resumed run takes its networks from the checkpoint).
    """
    cfg.validate()
    t_start = time.perf_counter()
    device = pick_device(cfg.device)
    env = env_fn()
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    spec = cfg.network(obs_dim, act_dim)
    rng, tgen = make_generators(cfg.seed)
    actor, critic = init_networks(spec, cfg.seed, actor_output_init)
    actor, critic = actor.to(device), critic.to(device)
    actor_t, critic_t = copy.deepcopy(actor), copy.deepcopy(critic)
    for p in (*actor_t.parameters(), *critic_t.parameters()):
        p.requires_grad_(False)
    opt_a = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr)
    opt_c = torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr)
    buffer = ReplayBuffer(cfg.buffer_size, obs_dim, act_dim)
    returns: list[float] = []
    episodes: list[dict] = []
    env_steps = updates = 0
    train_wall = 0.0
    episode = 0

    nets = {"actor": actor, "critic": critic, "actor_target": actor_t, "critic_target": critic_t}
    if checkpoint_dir is not None and ckpt.exists(checkpoint_dir):
        arrays, state = ckpt.load(checkpoint_dir)
        if state["settings"] != cfg.as_dict():
            raise ValueError(f"checkpoint {checkpoint_dir}: was made with different settings; use a new --out")
        for name, net in nets.items():
            ckpt.restore_module(net, name, arrays)
        ckpt.restore_optimizer(opt_a, "opt_actor", arrays, state["opt_actor"])
        ckpt.restore_optimizer(opt_c, "opt_critic", arrays, state["opt_critic"])
        buffer.restore({k[7:]: v for k, v in arrays.items() if k.startswith("replay.")}, state["replay_pos"])
        tgen.set_state(torch.from_numpy(arrays["torch_rng"].copy()))
        rng.bit_generator.state = state["numpy_rng"]
        episode, returns, episodes = state["episode"], state["returns"], state["episodes"]
        env_steps, updates, train_wall = state["env_steps"], state["updates"], state["train_wall_s"]
    resumed_from = episode

    def save_checkpoint() -> None:
        if checkpoint_dir is None:
            return
        arrays: dict[str, np.ndarray] = {}
        for name, net in nets.items():
            arrays.update(ckpt.module_arrays(net, name))
        a_arr, a_groups = ckpt.optimizer_arrays(opt_a, "opt_actor")
        c_arr, c_groups = ckpt.optimizer_arrays(opt_c, "opt_critic")
        arrays.update(a_arr)
        arrays.update(c_arr)
        arrays.update({f"replay.{k}": v for k, v in buffer.arrays().items()})
        arrays["torch_rng"] = tgen.get_state().numpy()
        ckpt.save(checkpoint_dir, arrays, {
            "settings": cfg.as_dict(), "episode": episode, "returns": returns, "episodes": episodes,
            "env_steps": env_steps, "updates": updates, "train_wall_s": train_wall,
            "opt_actor": a_groups, "opt_critic": c_groups, "replay_pos": buffer.pos,
            "numpy_rng": rng.bit_generator.state, "extra": extra_state or {},
        })

    def update() -> None:
        o, a, r, o2, d = buffer.sample(cfg.batch_size, tgen, device)
        with torch.no_grad():
            q_target = r + cfg.gamma * (1.0 - d) * critic_t(o2, actor_t(o2))
        q = critic(o, a)
        critic_loss = F.mse_loss(q, q_target)
        if distillation is not None:
            critic_loss = critic_loss + distillation.critic_term(o, a, q)
        opt_c.zero_grad(set_to_none=True)
        critic_loss.backward()
        opt_c.step()
        pi = actor(o)
        actor_loss = -critic(o, pi).mean()
        if distillation is not None:
            actor_loss = actor_loss + distillation.actor_term(o, pi)
        opt_a.zero_grad(set_to_none=True)
        actor_loss.backward()
        opt_a.step()
        with torch.no_grad():
            for net, tgt in ((actor, actor_t), (critic, critic_t)):
                for p, pt in zip(net.parameters(), tgt.parameters()):
                    pt.lerp_(p, cfg.tau)

    stopped = False
    update_time = 0.0
    t_loop = time.perf_counter()
    steps_this_run = updates_this_run = 0
    while episode < cfg.episodes:
        t_ep = time.perf_counter()
        warm = episode < cfg.warmup_episodes
        obs, _ = env.reset(seed=episode_seed(cfg.seed, episode))
        ep_return, steps, forces, moments, info, done = 0.0, 0, [], [], {}, False
        while not done:
            if warm:
                action = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
            else:
                with torch.no_grad():
                    action = actor(torch.as_tensor(obs, device=device)[None])[0].cpu().numpy()
                action = np.clip(action + rng.normal(0.0, cfg.exploration_noise, act_dim), -1.0, 1.0).astype(np.float32)
            next_obs, reward, terminated, truncated, info = env.step(action)
            buffer.add(obs, action, float(reward), next_obs, bool(terminated))
            obs = next_obs
            ep_return += float(reward)
            steps += 1
            env_steps += 1
            steps_this_run += 1
            wrench = np.asarray(info.get("contact_wrench", np.zeros(6)), float)
            forces.append(float(np.linalg.norm(wrench[:3])))
            moments.append(float(np.linalg.norm(wrench[3:])))
            done = terminated or truncated
            if not warm and buffer.size >= cfg.batch_size and env_steps % cfg.train_every == 0:
                t_u = time.perf_counter()
                update()
                update_time += time.perf_counter() - t_u
                updates += 1
                updates_this_run += 1
        stats = _episode_stats(forces, moments, steps, info, "warmup" if warm else "train")
        returns.append(ep_return)
        episodes.append(stats)
        episode += 1
        train_wall += time.perf_counter() - t_ep
        if checkpoint_dir is not None and (episode % cfg.checkpoint_every == 0 or episode == cfg.episodes):
            save_checkpoint()
        if on_episode is not None and on_episode(episode, cfg.episodes, ep_return, stats) is False:
            save_checkpoint()
            stopped = True
            break
    loop_s = time.perf_counter() - t_loop
    env.close()
    timing = {
        "env_steps_this_run": steps_this_run,
        "loop_s": loop_s,
        "update_s": update_time,
        "env_steps_per_s_with_updates": steps_this_run / loop_s if loop_s > 0 else 0.0,
        "updates_this_run": updates_this_run,
        "updates_per_s": (updates_this_run / update_time) if update_time > 0 else 0.0,
    }
    return TrainResult(
        actor=actor.cpu(), critic=critic.cpu(), returns=returns, episodes=episodes, env_steps=env_steps,
        updates=updates, wall_s=time.perf_counter() - t_start, train_wall_s=train_wall, stopped=stopped,
        resumed_from=resumed_from, timing=timing,
    )
