"""WDPD with gain-schedule teachers (issue 22 item 3): the student's actor distilled towards the sources'
searched schedules, each carried to the target.

    teachers = [schedule_transfer.carried(s, target_scan.bounds(), target_scan.stable_limit) for s in sources]
    distill = ScheduleDistillation(teachers, W, omega_a=2.0)
    ddpg.train(env_fn, cfg, distillation=distill)

The actor term is eq. 22's, per action dimension j and source i:
    omega_a sum_j sum_i W_i^j MSE(pi^j(s), a_i^j(s)),  a_i(s) = schedule_i.action(s)
on every minibatch of the replay buffer, with the schedule run on the batch's observations
(`schedule_actor`, the same torch module a bundle exports; it equals `GainSchedule.action` to float32).
With W normalised over the sources per dimension (Algorithm 1's default, `per_dimension`), the term's
minimum is, per dimension, the W-weighted mean of the teachers' revision factors.

The critic term is omitted. Eq. 22 pulls the student's Q(s, a) towards each source's critic Q_i(s, a),
a value the source learned in its own domain; a schedule is a policy only, it has no Q. Its value on the
target could be estimated only by rollouts from each replayed (s, a), which the replay buffer cannot
give. The student's critic therefore learns from the TD error alone, as direct DDPG's does. Step 9
measured the same omission with the DDPG teachers (`docs/results/wdpd_alternatives.json`, omega_c = 0):
WDPD gained +0.95 (A) and +0.30 (B) on 5 of 5 seeds each, equal weights +0.63 (A) and +0.02 (B).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch

from app.control.schedule import GainSchedule, schedule_actor


def distillation_target(schedules: Sequence[GainSchedule], weights: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """The policy at the actor term's minimum: per dimension j, the teachers' revision factors weighted by
    W_i^j / sum_i W_i^j. What the student is pulled towards, run as it is (no DDPG): it separates what the
    weights do from what the DDPG part of the loss does."""
    w = np.asarray(weights, dtype=float)
    w = w / np.where(w.sum(axis=0) > 0, w.sum(axis=0), 1.0)

    def act(observation: np.ndarray) -> np.ndarray:
        return np.einsum("ij,ij->j", w, np.stack([s.action(observation) for s in schedules])).astype(np.float32)

    return act


class ScheduleTeacher(torch.nn.Module):
    """A schedule's revision factors for a batch of normalised observations (N, 12) -> (N, 6)."""

    def __init__(self, schedule: GainSchedule):
        super().__init__()
        self.schedule = schedule
        self.actor = schedule_actor(schedule)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs)


class ScheduleDistillation:
    """The eq. 22 actor term towards schedule teachers with weights W (sources x 6); no critic term."""

    def __init__(self, schedules: Sequence[GainSchedule], weights: np.ndarray, omega_a: float = 2.0,
                 device: torch.device | str = "cpu"):
        w = np.asarray(weights, dtype=float)
        if w.shape != (len(schedules), 6) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(f"weights: need a non-negative ({len(schedules)} x 6) array, got shape {w.shape}")
        self.teachers = [ScheduleTeacher(s).to(device).eval() for s in schedules]
        self.w = torch.as_tensor(w, dtype=torch.float32, device=device)
        self.omega_a = float(omega_a)

    def teacher_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """(sources, batch, 6)."""
        with torch.no_grad():
            return torch.stack([t(obs) for t in self.teachers])

    def actor_term(self, obs: torch.Tensor, pi: torch.Tensor) -> torch.Tensor:
        mse = ((pi[None] - self.teacher_actions(obs)) ** 2).mean(dim=1)  # (sources, 6): MSE per sub-policy
        return self.omega_a * (self.w * mse).sum()

    def critic_term(self, obs: torch.Tensor, action: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Zero: a schedule has no critic (module docstring)."""
        return q.new_zeros(())
