"""The shipped seed registry: source agents for every preset of groups A and B, with a manifest.

Layout: `models_store/seed/manifest.json` and one agent directory per preset,
`models_store/seed/<group>/<label>/` (actor.safetensors, critic.safetensors, agent.json). The
manifest lists, per agent, the object, gains, settings, metrics and the sha256 of every file, so
`load_seed` can refuse a tampered or truncated registry before anything reads a weight.
"""

from __future__ import annotations

import hashlib
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path
from typing import Callable

from app.learning.agent import ACTOR_FILE, CRITIC_FILE, RECORD_FILE
from app.learning.ddpg import DDPGConfig

FORMAT = "refit-seed/1"
DEFAULT_ROOT = Path(__file__).resolve().parents[2] / "models_store" / "seed"
AGENT_FILES = (ACTOR_FILE, CRITIC_FILE, RECORD_FILE)
#: a source's searched gain schedule for its own object (step 15), beside the agent: `build_schedules`
SCHEDULE_FILE = "schedule.json"


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _train_one(args: tuple[str, int, dict, str, int]) -> dict:
    import torch

    from app.learning.runs import train_source
    from app.presets import preset

    torch.set_num_threads(1)
    group, label, cfg_dict, out, eval_starts = args
    p = preset(group, label)
    t0 = time.perf_counter()
    record = train_source(p.assembly, out, DDPGConfig.from_dict(cfg_dict), gains=None, eval_starts=eval_starts)
    assert record is not None
    return {"group": group, "label": label, "wall_s": time.perf_counter() - t0}


def build_seed(root: str | Path = DEFAULT_ROOT, cfg: DDPGConfig = DDPGConfig(), groups=("A", "B"),
               eval_starts: int = 100, workers: int = 2,
               on_done: Callable[[int, int, dict], None] | None = None) -> dict:
    """Train a source agent for every preset of `groups` (ETCL gains), `workers` in parallel, and write the manifest."""
    from app.presets import load_group

    root = Path(root)
    jobs = [(g, p.label, cfg.as_dict(), str(root / g / str(p.label)), eval_starts) for g in groups for p in load_group(g)]
    t0 = time.perf_counter()
    timings = []
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        for k, done in enumerate(pool.map(_train_one, jobs)):
            timings.append(done)
            if on_done is not None:
                on_done(k + 1, len(jobs), done)
    manifest = write_manifest(root, build={"settings": cfg.as_dict(), "workers": workers,
                                           "eval_starts": eval_starts, "wall_s": time.perf_counter() - t0,
                                           "per_agent": timings})
    return manifest


def search_own_schedule(args: tuple[str, int, str, int, int, int]) -> dict:
    """Step 14's search on a source's own object (the constant scan, CMA-ES, `episodes`, seed 0) and the
    schedule against the best constant on `eval_starts` held-out starts, written to SCHEDULE_FILE."""
    import torch

    from app.learning.envs import peg_in_hole
    from app.learning.evaluation import evaluate_policy, paired_difference
    from app.learning.schedule_episodes import ScheduleEpisodes
    from app.learning.schedule_search import ScanConfig, ScheduleSearchConfig, constant_scan, search_schedule
    from app.control.schedule import GainSchedule
    from app.presets import preset

    torch.set_num_threads(1)
    group, label, out, episodes, eval_starts, scan_starts = args
    obj = preset(group, label).assembly.to_dict()
    t0 = time.perf_counter()
    with ScheduleEpisodes(obj) as run:
        scan = constant_scan(run, ScanConfig(starts=scan_starts))
        res = search_schedule(run, ScheduleSearchConfig(episodes=episodes, seed=0), scan=scan)
    env_fn = peg_in_hole(obj, None)
    sched = evaluate_policy(env_fn, res.schedule.action, eval_starts)
    const = evaluate_policy(env_fn, GainSchedule.constant(scan.best_scale).action, eval_starts)
    diff = paired_difference(sched, const)
    record = {
        "schedule": res.schedule.to_dict(),
        "scan": {k: v for k, v in scan.to_dict().items() if k != "rows"},
        "search": {"episodes": episodes, "seed": 0, "scan_episodes": scan.episodes},
        "evaluation": {"schedule": {k: v for k, v in sched.items() if k != "per_start"},
                       "best_constant": {k: v for k, v in const.items() if k != "per_start"}},
        "vs_best_constant": diff,
        # the paired 90 % interval wholly above zero: better than the constant, not by chance
        "beats_best_constant": bool(diff["interval_90"][0] > 0.0),
        "wall_s": time.perf_counter() - t0,
    }
    (Path(out) / SCHEDULE_FILE).write_text(json.dumps(record, indent=1) + "\n")
    return {"group": group, "label": label, "wall_s": record["wall_s"],
            "beats_best_constant": record["beats_best_constant"], "relative": diff["relative"]}


def build_schedules(root: str | Path = DEFAULT_ROOT, episodes: int = 960, eval_starts: int = 100, workers: int = 2,
                    scan_starts: int = 16, on_done: Callable[[int, int, dict], None] | None = None) -> dict:
    """Search every seed agent's object's own schedule (the sources only: not the groups' targets), in
    parallel, and rewrite the manifest with them."""
    from app.presets import target_label

    root = Path(root)
    manifest = verify_seed(root)
    jobs = [(e["group"], e["label"], str(root / e["dir"]), episodes, eval_starts, scan_starts)
            for e in manifest["agents"] if e["label"] != target_label(e["group"])]
    t0 = time.perf_counter()
    timings = []
    if on_done is not None:
        on_done(0, len(jobs), {})
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        for k, done in enumerate(pool.map(search_own_schedule, jobs)):
            timings.append(done)
            if on_done is not None:
                on_done(k + 1, len(jobs), done)
    build = dict(manifest.get("build", {}))
    build["schedules"] = {"episodes": episodes, "eval_starts": eval_starts, "scan_starts": scan_starts, "workers": workers,
                          "wall_s": time.perf_counter() - t0, "per_source": timings}
    return write_manifest(root, build=build)


def write_manifest(root: str | Path, build: dict | None = None) -> dict:
    """(Re)write manifest.json from the agent directories under `root` (each one's schedule file too, if searched)."""
    root = Path(root)
    agents = []
    for rec_path in sorted(root.glob("*/*/" + RECORD_FILE)):
        d = rec_path.parent
        rec = json.loads(rec_path.read_text())
        agents.append({
            "group": d.parent.name, "label": int(d.name), "name": rec["object"]["name"],
            "dir": str(d.relative_to(root)), "object": rec["object"], "gains": rec.get("gains"),
            "settings": rec.get("settings"), "metrics": rec.get("evaluation", {}),
            "final_return": sum(rec["episode_returns"][-10:]) / max(1, len(rec["episode_returns"][-10:])),
            "files": {f: sha256_of(d / f) for f in AGENT_FILES + (SCHEDULE_FILE,) if (d / f).is_file()},
        })

    manifest = {"format": FORMAT, "build": build or {}, "agents": agents}
    (root / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest


def verify_seed(root: str | Path = DEFAULT_ROOT) -> dict:
    """Check the manifest's format and every file's sha256; raises ValueError naming the first bad file."""
    root = Path(root)
    mpath = root / "manifest.json"
    if not mpath.is_file():
        raise ValueError(f"seed registry {root}: no manifest.json (run `refit seed build`)")
    manifest = json.loads(mpath.read_text())
    if manifest.get("format") != FORMAT:
        raise ValueError(f"manifest.format: must be {FORMAT!r}, got {manifest.get('format')!r}")
    for entry in manifest["agents"]:
        for name, digest in entry["files"].items():
            f = root / entry["dir"] / name
            if not f.is_file():
                raise ValueError(f"seed agent {entry['dir']}: missing {name}")
            if sha256_of(f) != digest:
                raise ValueError(f"seed agent {entry['dir']}: {name} does not match its sha256 in the manifest")
    return manifest


Loader = Callable[[dict, Path], None]


def load_seed(root: str | Path = DEFAULT_ROOT, loader: Loader | None = None) -> dict:
    """Verify the registry, then hand each agent (manifest entry, directory) to `loader`.

    The service step supplies `loader` (it stores the agent in its registry); without one this
    only verifies and returns the manifest.
    """
    root = Path(root)
    manifest = verify_seed(root)
    if loader is not None:
        for entry in manifest["agents"]:
            loader(entry, root / entry["dir"])
    return manifest


def seed_agent_dir(group: str, label: int, root: str | Path = DEFAULT_ROOT) -> Path:
    d = Path(root) / group / str(label)
    if not (d / RECORD_FILE).is_file():
        raise ValueError(f"seed registry: no agent for group {group} label {label} under {root} (run `refit seed build`)")
    return d
