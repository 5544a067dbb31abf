"""Simulator soak (issue 16): seeded random-action episodes per task; no NaN, no particle leaving its bounds.

    .venv/bin/python bench/sim_soak.py [--episodes 1000] [--steps 20] [--batch 50] [--tasks rope,rope-hang,granular]
                                       [--device cpu|cuda] [--seed 0]

Each episode resets at its own seed (``seed + episode``) and runs ``--steps`` control frames of random actions:
every 5 frames a random waypoint (the tool pointing down at a uniform position in the workspace, 0-0.12 m
above the table, random yaw; joints by IK), every frame that waypoint plus Gaussian joint noise (0.05 rad),
the gripper toggled at random (p = 0.2 per frame); ``--batch`` episodes at a time as batched environments.
Checked every frame: scene, robot and joint values finite; rope beads above the table (z >= -radius) and
within 1.5 m of the robot base in x / y; sand inside the tray grown by one grid cell. Prints a table; the
last line is one JSON object with the counts (``bad_*`` must all be 0).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path[:] = [q for q in sys.path if Path(q or ".").resolve() != Path(__file__).resolve().parent]  # bench/*.py shadow stdlib
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def bounds(env) -> tuple[np.ndarray, np.ndarray]:
    """(lo (3,), hi (3,)) a scene particle of ``env`` must stay inside, metres."""
    if env.world.material == "sand":
        g = env.cfg.granular
        (x0, x1), (y0, y1), (z0, z1) = g.tray_bounds
        d = g.dx
        return np.array([x0 - d, y0 - d, z0 - d]), np.array([x1 + d, y1 + d, z1 + d])
    r = env.cfg.rope.radius
    return np.array([-1.5, -1.5, -r - 1e-3]), np.array([1.5, 1.5, 2.0])


def soak(task: str, episodes: int, steps: int = 20, batch: int = 50, seed: int = 0, device: str = "cpu") -> dict:
    """Run ``episodes`` random-action episodes of ``task``; returns counts of frames and of failures."""
    import torch

    from defwam.sim import Action
    from defwam.tasks import make_env

    out = {"task": task, "episodes": 0, "frames": 0, "bad_nan": 0, "bad_bounds": 0, "worst_escape_m": 0.0,
           "max_speed_m_s": 0.0}
    env = None
    t0 = time.time()
    for start in range(0, episodes, batch):
        E = min(batch, episodes - start)
        if env is None or env.num_envs != E:
            env = make_env(task, num_envs=E, device=device)
            lo, hi = bounds(env)
        rng = np.random.default_rng(seed + start)
        obs = env.reset([seed + start + i for i in range(E)])
        q = obs.joints.astype(np.float64)
        prev = obs.scene_points.astype(np.float64)
        grasp = np.zeros(E, bool)
        for t in range(steps):
            if t % 5 == 0:  # a new random waypoint: the tool down in the workspace (to touch the scene), random yaw
                ws_lo, ws_hi = np.array([0.3, -0.3, 0.0]), np.array([0.7, 0.3, 0.12])
                pos = rng.uniform(ws_lo, ws_hi, size=(E, 3))
                with torch.no_grad():
                    way = env.robot.solve_tcp(torch.from_numpy(pos), torch.from_numpy(rng.uniform(-np.pi, np.pi, E)),
                                              torch.from_numpy(q)).numpy()
            tgt = np.clip(way + rng.normal(0.0, 0.05, size=way.shape), env.lower, env.upper)  # jitter in joint space
            grasp = np.where(rng.uniform(size=E) < 0.2, ~grasp, grasp)
            obs = env.step(Action(tgt.astype(np.float32), grasp))
            sp = obs.scene_points.astype(np.float64)
            q = obs.joints.astype(np.float64)
            finite = np.isfinite(sp).all(axis=(1, 2)) & np.isfinite(obs.robot_points).all(axis=(1, 2)) & np.isfinite(q).all(axis=1)
            out["bad_nan"] += int((~finite).sum())
            if finite.any():
                s = sp[finite]
                esc = np.maximum(lo - s, s - hi).max(axis=-1)  # (E', N) > 0 outside
                out["bad_bounds"] += int((esc > 0).any(axis=1).sum())
                out["worst_escape_m"] = max(out["worst_escape_m"], float(esc.max()))
                out["max_speed_m_s"] = max(out["max_speed_m_s"], float(np.linalg.norm(s - prev[finite], axis=-1).max() / 0.1))
            prev = sp
            out["frames"] += E
        out["episodes"] += E
    out["wall_s"] = round(time.time() - t0, 2)
    out["worst_escape_m"] = round(out["worst_escape_m"], 4)
    out["max_speed_m_s"] = round(out["max_speed_m_s"], 3)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--tasks", default="rope,rope-hang,granular")
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    import torch

    torch.set_num_threads(1)
    res = {"machine": f"{platform.machine()} {platform.python_version()}", "date": time.strftime("%Y-%m-%d"),
           "steps": args.steps, "tasks": {}}
    for t in args.tasks.split(","):
        res["tasks"][t] = soak(t, args.episodes, args.steps, args.batch, args.seed, args.device)
    print(f"{'task':<10} {'episodes':>8} {'frames':>8} {'NaN':>5} {'out':>5} {'worst esc m':>11} {'max v m/s':>9} {'wall s':>7}")
    for t, r in res["tasks"].items():
        print(f"{t:<10} {r['episodes']:>8} {r['frames']:>8} {r['bad_nan']:>5} {r['bad_bounds']:>5} {r['worst_escape_m']:>11} "
              f"{r['max_speed_m_s']:>9} {r['wall_s']:>7}")
    print(json.dumps(res))
    return 0 if all(r["bad_nan"] == 0 and r["bad_bounds"] == 0 for r in res["tasks"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
