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


def write_manifest(root: str | Path, build: dict | None = None) -> dict:
    """(Re)write manifest.json from the agent directories under `root`."""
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
            "files": {f: sha256_of(d / f) for f in AGENT_FILES},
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
