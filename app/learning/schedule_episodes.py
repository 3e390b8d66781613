"""Seeded episodes of gain schedules on one object, in this process or over a small process pool.

`ScheduleEpisodes(assembly, gains, processes=N)` is the `EpisodeRunner` of
`app.learning.schedule_search`: every (schedule, seed) pair is one episode of `refit/PegInHole-v0`
with the schedule as the policy (a float is a constant scale of the gains). Episodes are independent,
so a pool splits a generation's candidates x starts over processes; the records come back in order
and are the same numbers whatever the pool's size (each episode resets from its own seed).

On the cluster the same episodes travel as JSON (`encode_schedule`, `run_episodes`: app/pipeline/
schedule_fanout.py shares them out over the workers); each process keeps its envs (`cached_env`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections import OrderedDict
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Callable, Sequence

import numpy as np

from app.control.schedule import GainSchedule

_ENV: Any = None  # the pool worker's env (one per process, reused across episodes)
#: fewer episodes than this run in this process: a pool's start (seconds of imports) would cost more
POOL_MIN_EPISODES = 16
#: most episodes a pool process takes at a time: results (and the caller's cancel check) come back at least
#: this often (4 episodes, about half a second), and a pool shut down mid-batch waits for no more than that
POOL_CHUNK_EPISODES = 4
#: envs a process keeps for `cached_env` (one per object and gains; a worker may serve a few jobs in turn)
CACHED_ENVS = 4
_ENVS: "OrderedDict[str, Any]" = OrderedDict()


def _make_env(assembly: dict, gains: dict | None, config: dict | None, safety: dict | None = None):
    from app.sim.env import EnvConfig, PegInHoleEnv

    return PegInHoleEnv(assembly, gains, EnvConfig.from_dict(config) if config else None, safety=safety)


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
    record = {"seed": int(seed), "return": float(total), "success": bool(info["success"]), "steps": steps,
              "peak_force_n": peak, "end_force_rms_n": info["end_force_rms_n"], "failure": info["failure"]}
    safety = getattr(getattr(env, "unwrapped", env), "safety", None)
    if safety is not None:  # step 17: what the supervisor and the tare did (only where they run)
        record["safety"] = safety.report()
    return record


def encode_schedule(schedule: GainSchedule | float | None) -> dict | float | None:
    """A schedule as JSON (its dict), a constant scale as itself: `decode_schedule` gives back the same
    numbers (JSON keeps a float's every bit), so an episode run from the JSON is the same episode."""
    return schedule.to_dict() if isinstance(schedule, GainSchedule) else schedule


def decode_schedule(value: dict | float | None) -> GainSchedule | float | None:
    return GainSchedule.from_dict(value) if isinstance(value, dict) else value


def cached_env(assembly: dict, gains: dict | None, config: dict | None = None, safety: dict | None = None):
    """This process's env for (object, gains, config, safety), built once: a MuJoCo model takes a second to
    compile, a chunk of episodes a few. The least recently used of more than CACHED_ENVS is closed."""
    parts = [assembly, gains, config] + ([safety] if safety else [])  # without safety: the keys of before
    key = hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()
    env = _ENVS.pop(key, None)
    if env is None:
        env = _make_env(assembly, gains, config, safety)
    _ENVS[key] = env
    while len(_ENVS) > CACHED_ENVS:
        _ENVS.popitem(last=False)[1].close()
    return env


def run_episodes(env_spec: dict, episodes: Sequence[tuple[dict | float | None, int]],
                 after_episode: Callable[[int], Any] | None = None) -> list[dict]:
    """Records of encoded (schedule, seed) pairs on the cached env of `env_spec` {"assembly", "gains",
    "config", optionally "safety"}; `after_episode(done)` runs after each one (a claim's renewal)."""
    env = cached_env(env_spec["assembly"], env_spec.get("gains"), env_spec.get("config"), env_spec.get("safety"))
    out = []
    for schedule, seed in episodes:
        out.append(run_one(env, decode_schedule(schedule), int(seed)))
        if after_episode is not None:
            after_episode(len(out))
    return out


def _init(assembly: dict, gains: dict | None, config: dict | None, safety: dict | None = None) -> None:
    global _ENV
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _ENV = _make_env(assembly, gains, config, safety)


def _work(job: tuple) -> dict:
    schedule, seed = job
    return run_one(_ENV, schedule, seed)


class ScheduleEpisodes:
    """Runs schedules on seeded starts of one object (the search's `EpisodeRunner`). `check()`, if given,
    runs after every episode's result (a job's cancel check: it raises to stop the batch)."""

    def __init__(self, assembly: dict, gains: dict | None = None, config: dict | None = None, processes: int = 1,
                 check: Callable[[], Any] | None = None, safety: dict | None = None):
        self.assembly, self.gains, self.config = assembly, gains, config
        #: step 17: the supervisor and tare the episodes run with (`SafetyConfig.to_dict()`); None: none
        self.safety = safety
        self.processes = max(1, int(processes))
        self.check = check or (lambda: None)
        self._env = None
        self._pool: ProcessPoolExecutor | None = None
        self.episodes = 0

    def __call__(self, schedules: Sequence[GainSchedule | float | None], seeds: Sequence[int]) -> list[list[dict]]:
        jobs = [(s, int(seed)) for s in schedules for seed in seeds]
        if self.processes > 1 and len(jobs) >= POOL_MIN_EPISODES:
            if self._pool is None:
                import multiprocessing

                self._pool = ProcessPoolExecutor(self.processes, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_init, initargs=(self.assembly, self.gains, self.config, self.safety))
            chunksize = max(1, min(POOL_CHUNK_EPISODES, len(jobs) // (4 * self.processes)))
            flat = []
            for record in self._pool.map(_work, jobs, chunksize=chunksize):
                flat.append(record)
                self.check()
        else:
            if self._env is None:
                self._env = _make_env(self.assembly, self.gains, self.config, self.safety)
            flat = []
            for s, seed in jobs:
                flat.append(run_one(self._env, s, seed))
                self.check()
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
