"""Seeded episodes of gain schedules on one object, in this process or over a small process pool.

`ScheduleEpisodes(assembly, gains, processes=N)` is the `EpisodeRunner` of
`app.learning.schedule_search`: every (schedule, seed) pair is one episode of `refit/PegInHole-v0`
with the schedule as the policy (a float is a constant scale of the gains). Episodes are independent,
so a pool splits a generation's candidates x starts over processes; the records come back in order
and are the same numbers whatever the pool's size (each episode resets from its own seed).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Sequence

import numpy as np

from app.control.schedule import GainSchedule

_ENV: Any = None  # the pool worker's env (one per process, reused across episodes)
#: fewer episodes than this run in this process: a pool's start (seconds of imports) would cost more
POOL_MIN_EPISODES = 16


def _make_env(assembly: dict, gains: dict | None, config: dict | None):
    from app.sim.env import EnvConfig, PegInHoleEnv

    return PegInHoleEnv(assembly, gains, EnvConfig.from_dict(config) if config else None)


def run_one(env, schedule: GainSchedule | float | None, seed: int) -> dict:
    """One seeded episode; `schedule` None or a float: constant gains (scale of the env's gains)."""
    if isinstance(schedule, (int, float)):
        schedule = GainSchedule.constant(float(schedule))
    obs, info = env.reset(seed=int(seed))
    total, peak, steps = 0.0, 0.0, 0
    zero = np.zeros(6, np.float32)
    while True:
        obs, r, term, trunc, info = env.step(zero if schedule is None else schedule.action(obs))
        w = info["contact_wrench"]
        peak = max(peak, math.sqrt(float(w[0] ** 2 + w[1] ** 2 + w[2] ** 2)))
        total += r
        steps += 1
        if term or trunc:
            break
    return {"seed": int(seed), "return": float(total), "success": bool(info["success"]), "steps": steps,
            "peak_force_n": peak, "end_force_rms_n": info["end_force_rms_n"], "failure": info["failure"]}


def _init(assembly: dict, gains: dict | None, config: dict | None) -> None:
    global _ENV
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _ENV = _make_env(assembly, gains, config)


def _work(job: tuple) -> dict:
    schedule, seed = job
    return run_one(_ENV, schedule, seed)


class ScheduleEpisodes:
    """Runs schedules on seeded starts of one object (the search's `EpisodeRunner`)."""

    def __init__(self, assembly: dict, gains: dict | None = None, config: dict | None = None, processes: int = 1):
        self.assembly, self.gains, self.config = assembly, gains, config
        self.processes = max(1, int(processes))
        self._env = None
        self._pool: ProcessPoolExecutor | None = None
        self.episodes = 0

    def __call__(self, schedules: Sequence[GainSchedule | float | None], seeds: Sequence[int]) -> list[list[dict]]:
        jobs = [(s, int(seed)) for s in schedules for seed in seeds]
        if self.processes > 1 and len(jobs) >= POOL_MIN_EPISODES:
            if self._pool is None:
                import multiprocessing

                self._pool = ProcessPoolExecutor(self.processes, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_init, initargs=(self.assembly, self.gains, self.config))
            flat = list(self._pool.map(_work, jobs, chunksize=max(1, len(jobs) // (4 * self.processes))))
        else:
            if self._env is None:
                self._env = _make_env(self.assembly, self.gains, self.config)
            flat = [run_one(self._env, s, seed) for s, seed in jobs]
        self.episodes += len(jobs)
        n = len(seeds)
        return [flat[i * n:(i + 1) * n] for i in range(len(schedules))]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
        if self._env is not None:
            self._env.close()
            self._env = None

    def __enter__(self) -> "ScheduleEpisodes":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
