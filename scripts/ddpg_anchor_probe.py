"""Step 8 probe of the action range: direct DDPG whose revision factors act on ETCL x ANCHOR (a = 0 is that
constant controller, the range [0, 2 x ANCHOR x ETCL]) instead of the ETCL gains, against that constant on the
same 50 evaluation starts. FINAL_INIT > 0 draws the actor's output layer from U(-FINAL_INIT, FINAL_INIT) (the DDPG
paper's 3e-3: the first policy is the constant). Prints one JSON line; the agent goes under data/probes/.
Usage: python scripts/ddpg_anchor_probe.py GROUP SEED EPISODES ANCHOR [DDPG overrides as JSON] [FINAL_INIT]"""
import sys, json, time, torch
torch.set_num_threads(1)
from app.presets import preset, target_label
from app.learning.runs import transfer_to
from app.learning.ddpg import DDPGConfig
from app.learning.wdpd import TransferConfig
from app.learning.envs import peg_in_hole
from app.learning.evaluation import evaluate_policy
from app.sim.env import default_gains
import app.learning.ddpg as D
g, seed, eps, anchor = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
over = json.loads(sys.argv[5]) if len(sys.argv) > 5 else {}
final_init = float(sys.argv[6]) if len(sys.argv) > 6 else 0
if final_init:
    orig = D.init_networks
    def init(spec, s):
        a, c = orig(spec, s)
        with torch.no_grad():
            a[-2].weight.uniform_(-final_init, final_init); a[-2].bias.uniform_(-final_init, final_init)
        return a, c
    D.init_networks = init
p = preset(g, target_label(g))
gains = default_gains(p.assembly).scaled(anchor)
t0 = time.time()
rec = transfer_to(p.assembly, [], f"data/probes/anchor_{g}_{seed}_{eps}_{anchor}_{final_init}_{len(over)}", DDPGConfig(episodes=eps, seed=seed, **over), TransferConfig(method="direct"), gains, eval_starts=50)
ev = rec["evaluation"]
obj = p.assembly.spec.model_dump(mode="json")
const = evaluate_policy(peg_in_hole(obj, gains), None, 50)
r = rec["episode_returns"]
print(json.dumps({"g": g, "seed": seed, "eps": eps, "anchor": anchor, "over": over, "final_init": final_init,
  "wall": round(time.time()-t0), "policy": round(ev["mean_return"], 2), "policy_succ": ev["success_rate"], "const": round(const["mean_return"], 2),
  "first10": round(sum(r[:10])/10, 1), "last10": round(sum(r[-10:])/10, 1)}), flush=True)
