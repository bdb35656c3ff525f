"""Issue 14: can recovery succeed at all, and can training see it? Success rate of robots dropped as training
drops them, on the default-pose targets plus Gaussian action noise of std 0, 0.3, 1.0 (training starts at 1.0);
then the leg-pose error and base rate of a robot standing on the default targets, with and without noise.
Run: python benchmarks/recovery_reachability.py (2-3 min on one core). Numbers: docs/decisions.md."""
import torch
from mujica.env.config import EnvConfig
from mujica.env.env import MujicaEnv
torch.manual_seed(0)
for std in (0.0, 0.3, 1.0):
    cfg = EnvConfig(num_envs=256, ground="flat", flat_skill="recover", num_threads=1)
    env = MujicaEnv(cfg)
    env.restart()
    succ=[]; tilts=[]; dc=[]
    for t in range(300):
        a = std*torch.randn(256, 16)
        obs, r, d, ex = env.step(a)
        dc.append(float(ex["costs"][:,0].mean()))
        e = ex["episodes"]
        if len(e["env_ids"]): succ += e["success"].tolist()
    print(f"std {std}: episodes {len(succ)} success {sum(succ)/max(1,len(succ)):.3f}  dc/step {sum(dc)/len(dc):.3f}")

for std in (0.0, 0.5, 0.85):
    env = MujicaEnv(EnvConfig(num_envs=128, ground="flat", num_threads=1).override("commands.lin_vel_x=(0.0,0.0)").override("commands.lin_vel_y=(0.0,0.0)").override("commands.ang_vel_z=(0.0,0.0)"))
    env.restart()
    errs=[]; ws=[]
    for t in range(150):
        a = std*torch.randn(128,16); a[:,12:]=0
        env.step(a)
        if t>50:
            errs.append((env.joint_pos[:,:12]-env.default_joint_pos[:12]).norm(dim=1)); ws.append(env.base_ang_vel_b.norm(dim=1))
    e=torch.cat(errs); w=torch.cat(ws)
    print(f"std {std}: pose err median {e.median():.2f} p90 {e.quantile(0.9):.2f}  |w| median {w.median():.2f} p90 {w.quantile(0.9):.2f}  share standing(0.5,0.5) {((e<=0.5)&(w<=0.5)).float().mean():.2f}  share(1.0) {(e<=1.0).float().mean():.2f}")
