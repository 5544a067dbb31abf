"""``defwam rollout``: one closed-loop rollout of any method's checkpoint (DefWAM with optional steering,
DefWAM-grip / -partial, GC-DP3, SculptDiff; loaded through ``defwam.policy.factory``), saved as a RolloutRecord.
With ``--data`` it is one trial of the evaluation (:func:`defwam.rollout.run_trial`: a held-out start and goal).
``build`` (env and policy factories from these flags) is shared with ``defwam eval``.

Prints a readable summary; the LAST line is one JSON object (final goal distance, success, steps, timings,
record path).
"""

from __future__ import annotations

import argparse


#: the flags of ``defwam rollout`` and ``defwam eval`` generated from the configs (``defwam.config``), by group
STEERING_FLAGS = ("samples", "sigma", "depth", "advance", "robot_margin", "scene_margin", "ignore_current_contacts")
ROLLOUT_FLAGS = ("max_steps", "patience")
POLICY_FLAGS = ("execute_steps", "num_scene_points", "num_goal_points", "subgoal_distance", "device")
#: the command line's own defaults where they differ from ``PolicyConfig``'s (None: the method's, see ``build``)
POLICY_CLI_DEFAULTS = dict(execute_steps=None)
_POLICY_HELP = {
    "execute_steps": "k plan steps executed per prediction (none: the checkpoint's, else the method's; DefWAM 2, diffusion baselines 8)",
    "num_scene_points": "model scene points (none: the checkpoint's data config)",
    "num_goal_points": "model goal points (none: the checkpoint's data config)",
    "subgoal_distance": "DefWAM: the model sees the goal pulled toward the current rope to at most this mean "
                        "per-point distance, metres (none: the checkpoint's policy setting; 0: off)",
    "device": "cpu | cuda | cuda:N (model, IK and simulator)",
}


def add_steering_arguments(p: argparse.ArgumentParser) -> None:
    """The "steering" group: ``--steer`` (``PolicyConfig.steer``) and the ``SteeringConfig`` fields (same names)."""
    from defwam.config import add_config_args
    from defwam.policy.config import PolicyConfig, SteeringConfig

    s = p.add_argument_group("steering")
    add_config_args(s, PolicyConfig, only=("steer",))
    add_config_args(s, SteeringConfig, only=STEERING_FLAGS)


def add_policy_arguments(p: argparse.ArgumentParser) -> None:
    """The rollout budget (``RolloutConfig``), the policy's inputs and device (``PolicyConfig``) and the env's
    options (``--partial``, ``--sim-device``, ``--threads``), shared by ``defwam rollout`` and ``defwam eval``."""
    from defwam.config import add_config_args
    from defwam.policy.config import PolicyConfig
    from defwam.rollout.loop import RolloutConfig

    add_config_args(p, RolloutConfig, only=ROLLOUT_FLAGS)
    add_config_args(p, PolicyConfig, only=POLICY_FLAGS, defaults=POLICY_CLI_DEFAULTS, help=_POLICY_HELP)
    p.add_argument("--partial", action="store_true", help="partial (camera-visible) observations")
    p.add_argument("--sim-device", default=None,
                   help="simulator device when it differs from --device (e.g. model on cuda, rope sim on cpu)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from defwam.config import add_config_args
    from defwam.policy.config import PolicyConfig
    from defwam.tasks import task_names

    p.add_argument("--task", required=True, choices=task_names())
    p.add_argument("--checkpoint", required=True,
                   help="checkpoint directory (config.json + model.safetensors) of any method; its config.json names it")
    g = p.add_argument_group("goal (one of; default: the task's first goal preset)")
    g.add_argument("--goal", default=None, help=".npy file with an (N, 3) goal point cloud, metres")
    g.add_argument("--goal-preset", default=None, metavar="NAME",
                   help="a goal preset of the task (defwam.tasks: Task.preset_names(), e.g. rope: line, U, S, circle, "
                        "letter-C; rope-hang: hang; granular: mound, ring), fitted to the scene at --seed")
    g.add_argument("--data", default=None, help="play dataset: use a held-out (validation) episode's start and goal")
    g.add_argument("--episode", type=int, default=0, help="index into the dataset's validation episodes (with --data)")
    add_steering_arguments(p)
    add_config_args(p, PolicyConfig, only=("seed",), help={"seed": "env seed (with --goal) and policy seed"})
    add_policy_arguments(p)
    p.add_argument("--out", default=None, help="record directory (default runs/rollout-<task>-<seed>)")


def build(args, task: str):
    """(env factory(num_envs=1), policy factory(seed), :class:`~defwam.policy.factory.CheckpointInfo`) from parsed
    CLI args (shared with ``defwam eval``): a :class:`~defwam.rollout.rig.Rig` (the checkpoint loaded once through
    the factory, any method; envs built once per size and reused). A DefWAM-partial checkpoint turns on partial
    views; steering a method that predicts no scene is refused; a checkpoint of another task is refused."""
    import sys

    import torch

    from defwam.config import config_from_args
    from defwam.policy.config import SteeringConfig
    from defwam.rollout.rig import open_rig

    if args.threads:
        torch.set_num_threads(int(args.threads))
    if args.execute_steps is not None and args.execute_steps < 1:
        raise ValueError(f"--execute-steps must be >= 1, got {args.execute_steps}")
    steer = bool(getattr(args, "steer", False))
    rig = open_rig(args.checkpoint, task, device=args.device, sim_device=getattr(args, "sim_device", None),
                   partial=True if getattr(args, "partial", False) else None, steer=steer,
                   steering=config_from_args(args, SteeringConfig, seed=args.seed).to_dict(),
                   execute_steps=args.execute_steps, num_scene_points=args.num_scene_points,
                   num_goal_points=args.num_goal_points, context="--steer: ",
                   subgoal_distance=getattr(args, "subgoal_distance", None))  # another task's checkpoint: TaskMismatch
    if rig.partial and not getattr(args, "partial", False):
        print(f"{rig.info.label} checkpoint: evaluating on partial (camera-visible) views", file=sys.stderr)
    rig.env(1)
    return rig.env, rig.policy, rig.info


def run(args) -> int:
    import json
    import time
    from pathlib import Path

    import numpy as np

    from defwam.config import config_from_args
    from defwam.rollout import RolloutConfig, run_rollout, run_trial, trial_specs
    from defwam.tasks import get_task, load_goal

    preset = getattr(args, "goal_preset", None)
    if sum(bool(x) for x in (args.goal, args.data, preset)) > 1:
        raise ValueError("give one of --goal, --data and --goal-preset")
    task = get_task(args.task)
    if not args.goal and not args.data:
        preset = preset or task.preset_names()[0]
        if preset not in task.preset_names():
            raise ValueError(f"--goal-preset {preset!r}: not a preset of {task.name}; choose one of {task.preset_names()}")
    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError(f"--max-steps must be >= 1, got {args.max_steps}")
    t0 = time.perf_counter()
    env_for, make_policy, info = build(args, args.task)
    env = env_for(1)
    policy = make_policy(args.seed)
    rcfg = config_from_args(args, RolloutConfig)
    extra = {"checkpoint": str(args.checkpoint), "method": info.method, "command": "defwam rollout"}
    if args.goal or preset:
        if args.goal:
            goal = load_goal(args.goal)
            extra["goal_file"] = str(args.goal)
        else:  # fitted to the scene the rollout starts from (the same seed: rope-hang's peg)
            env.reset(args.seed)
            goal = task.default_goal(env, preset)
            extra["goal_preset"] = preset
        rec = run_rollout(env, policy, goal, task=args.task, cfg=rcfg, seed=args.seed, config=extra)
    else:
        vf = info.val_fraction
        specs = trial_specs(args.data, val_fraction=0.1 if vf is None else vf,
                            split_seed=info.split_seed or 0, task=args.task)
        if not 0 <= args.episode < len(specs):
            raise ValueError(f"--episode must be in [0, {len(specs)}), got {args.episode}")
        spec = specs[args.episode]
        extra.update({"data": str(args.data), "episode_id": spec.episode_id})
        rec, mismatch = run_trial(env, policy, spec, task=args.task, cfg=rcfg, config=extra)
        rec.config["start_mismatch"] = mismatch
    out = Path(args.out) if args.out else Path("runs") / f"rollout-{args.task}-{args.seed}"
    rec.save(out)
    s = rec.summary
    print(f"method {info.label}  task {s['task']}  steps {s['steps']} (+{s['settle_steps']} settle)  stop: {s['stop_reason']}")
    print(f"goal distance: {s['initial_distance']:.4f} m -> {s['final_distance']:.4f} m (best {s['best_distance']:.4f})")
    fm = s["final_metrics"]
    print("final: " + "  ".join(f"{k} {v:.4f}" for k, v in fm.items()))
    if s.get("success") is not None:
        print(f"success: {s['success']}  {s.get('success_details')}")
    if args.steer:
        print(f"steering: {s['num_predictions']} steering steps, {s['fallbacks']} fallbacks")
    t = s["timings"]
    print(f"timings: policy {t['policy_step_ms']:.1f} ms/step (predict {t['predict_ms']:.1f} ms, IK {t['ik_ms']:.1f} ms), "
          f"env {1e3 * t['env_s'] / max(s['steps'], 1):.1f} ms/step, total {time.perf_counter() - t0:.1f} s")
    print(f"record: {out}")
    last = {"task": s["task"], "method": info.method, "final_distance": s["final_distance"], "initial_distance": s["initial_distance"],
            "success": s.get("success"), "steps": s["steps"], "stop_reason": s["stop_reason"],
            "fallbacks": s["fallbacks"], "timings": {k: (None if v != v else v) for k, v in t.items()}, "record": str(out)}
    print(json.dumps(last, allow_nan=False, default=lambda o: o.item() if isinstance(o, np.generic) else str(o)))
    return 0

