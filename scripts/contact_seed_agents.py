"""The seed registry's agents of the circle and the unions (trained on the scene before step 14's cheaper
contact) evaluated on that scene and on today's, on the same 20 evaluation starts: the same numbers?
python scripts/contact_seed_agents.py -> docs/results/contact_seed_agents.json"""
import json
from pathlib import Path

import torch

from app.control.etcl import Gains
from app.learning.agent import load_agent
from app.learning.evaluation import evaluate_policy
from app.learning.seed_registry import seed_agent_dir
from app.sim.env import EnvConfig, PegInHoleEnv
from app.sim.scene import SceneConfig

torch.set_num_threads(1)
SCENES = {"before": SceneConfig(hidden_block_collides=True), "after": SceneConfig()}
rows = {}
for group, label in [("A", 1), ("B", 1), ("B", 5)]:
    agent = load_agent(seed_agent_dir(group, label))
    obj, gains = agent.record["object"], Gains.from_dict(agent.record["gains"])
    res = {name: evaluate_policy(lambda cfg=cfg: PegInHoleEnv(obj, gains, EnvConfig(scene=cfg)), agent.act, starts=20)
           for name, cfg in SCENES.items()}
    rows[obj["name"]] = {**res, "identical": res["before"] == res["after"]}
    print(obj["name"], res["before"]["mean_return"], res["after"]["mean_return"], rows[obj["name"]]["identical"], flush=True)
Path("docs/results/contact_seed_agents.json").write_text(json.dumps({"about": __doc__.strip(), "rows": rows}, indent=1) + "\n")
