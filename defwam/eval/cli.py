"""``defwam eval``: N seeded closed-loop trials on held-out start/goal pairs; table, CSV, plots.

Any method's checkpoint (DefWAM, DefWAM-grip, DefWAM-partial, GC-DP3, SculptDiff) loads through
``defwam.policy.factory``: its config.json names the method.

Prints the results table; the LAST line is one JSON object with the aggregate figures.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from defwam.tasks import task_names

    p.add_argument("--task", required=True, choices=task_names())
    p.add_argument("--checkpoint", required=True, help="checkpoint directory of any method (config.json names it)")
    p.add_argument("--trials", type=int, default=30, help="number of closed-loop trials N")
    p.add_argument("--data", required=True, help="play dataset whose validation split gives held-out start/goal pairs")
    p.add_argument("--val-fraction", type=float, default=None, help="dataset split (default: checkpoint's, else 0.1)")
    p.add_argument("--split-seed", type=int, default=None, help="dataset split seed (default: checkpoint's, else 0)")
    p.add_argument("--pairs", type=int, default=None, help="use the first P held-out pairs (trial i -> pair i mod P)")
    p.add_argument("--all-goals", action="store_true", help="rope-hang: also goals that are not a hung rope")
    p.add_argument("--batch", type=int, default=1, help="trials run together on one batched env (E)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--filmstrip-trials", type=int, default=4)
    p.add_argument("--no-records", action="store_true", help="do not save per-trial rollout records")
    s = p.add_argument_group("steering")
    s.add_argument("--steer", action="store_true")
    s.add_argument("--samples", type=int, default=8)
    s.add_argument("--sigma", type=float, default=0.01)
    s.add_argument("--depth", type=int, default=2)
    s.add_argument("--advance", type=int, default=None)
    s.add_argument("--robot-margin", type=float, default=0.01)
    s.add_argument("--scene-margin", type=float, default=0.006)
    s.add_argument("--ignore-current-contacts", action="store_true")
    p.add_argument("--seed", type=int, default=0, help="base policy seed (trial i: seed + i)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--patience", type=int, default=40, help="stop after this many steps without improvement (0: never)")
    p.add_argument("--execute-steps", type=int, default=None, help="default: the method's (DefWAM 2, baselines 8)")
    p.add_argument("--num-scene-points", type=int, default=None)
    p.add_argument("--num-goal-points", type=int, default=None)
    p.add_argument("--partial", action="store_true")
    p.add_argument("--device", default="cpu")
    p.add_argument("--sim-device", default=None,
                   help="simulator device when it differs from --device (e.g. model on cuda, rope sim on cpu)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    import json

    from defwam.eval.harness import EvalConfig, results_markdown, run_eval
    from defwam.rollout import RolloutConfig, trial_specs
    from defwam.rollout.cli import build

    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {args.trials}")
    env_for, make_policy, info = build(args, args.task)
    vf = args.val_fraction if args.val_fraction is not None else info.val_fraction
    ss = args.split_seed if args.split_seed is not None else info.split_seed
    cfg = EvalConfig(task=args.task, trials=args.trials, seed=args.seed, data=str(args.data),
                     val_fraction=0.1 if vf is None else vf, split_seed=0 if ss is None else ss,
                     pairs=args.pairs, batch=args.batch, hung_goals_only=False if args.all_goals else None,
                     filmstrip_trials=args.filmstrip_trials, save_records=not args.no_records)
    specs = trial_specs(args.data, cfg.val_fraction, cfg.split_seed, task=args.task)
    rcfg = RolloutConfig(max_steps=args.max_steps, patience=args.patience)
    extra = {"checkpoint": str(args.checkpoint), "method": info.method, "steer": bool(args.steer), "command": "defwam eval"}
    summary = run_eval(cfg, specs, env_for, make_policy, args.out, rollout_cfg=rcfg,
                       progress=not args.no_progress, config=extra)
    md = results_markdown(summary, title=f"{info.label}{' + steering' if args.steer else ''} on {args.task}")
    if info.method != "defwam" or args.steer:  # the harness titles its results.md "DefWAM"
        from pathlib import Path

        from defwam.io import atomic_write_text

        atomic_write_text(Path(args.out) / "results.md", md)
    print(md)
    print(f"outputs in {args.out}: results.md, trials.csv, summary.json, plots")
    last = {k: v for k, v in summary.items() if k != "config"}
    print(json.dumps(last))
    return 0
