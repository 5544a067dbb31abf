"""``defwam eval``: N seeded closed-loop trials on held-out start/goal pairs; table, CSV, plots.

Any method's checkpoint (DefWAM, DefWAM-grip, DefWAM-partial, GC-DP3, SculptDiff) loads through
``defwam.policy.factory``: its config.json names the method.

Prints the results table; the LAST line is one JSON object with the aggregate figures.
"""

from __future__ import annotations

import argparse


#: ``EvalConfig`` fields that are flags (task and data are required flags; --all-goals sets hung_goals_only)
EVAL_FLAGS = ("trials", "val_fraction", "split_seed", "pairs", "batch", "filmstrip_trials", "save_records", "seed")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from defwam.config import add_config_args
    from defwam.eval.harness import EvalConfig
    from defwam.rollout.cli import add_policy_arguments, add_steering_arguments
    from defwam.tasks import task_names

    p.add_argument("--task", required=True, choices=task_names())
    p.add_argument("--checkpoint", required=True, help="checkpoint directory of any method (config.json names it)")
    p.add_argument("--data", required=True, help="play dataset whose validation split gives held-out start/goal pairs")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--all-goals", action="store_true", help="rope-hang: also goals that are not a hung rope")
    add_config_args(p, EvalConfig, only=EVAL_FLAGS, names={"save_records": "--no-records"},
                    help={"save_records": "do not save per-trial rollout records"})
    add_steering_arguments(p)
    add_policy_arguments(p)
    p.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    import json

    from defwam.config import config_from_args
    from defwam.eval.harness import EvalConfig, results_markdown, run_eval
    from defwam.rollout import RolloutConfig, trial_specs
    from defwam.rollout.cli import build

    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {args.trials}")
    env_for, make_policy, info = build(args, args.task)
    vf = args.val_fraction if args.val_fraction is not None else info.val_fraction
    ss = args.split_seed if args.split_seed is not None else info.split_seed
    cfg = config_from_args(args, EvalConfig, task=args.task, data=str(args.data), val_fraction=0.1 if vf is None else vf,
                           split_seed=0 if ss is None else ss, hung_goals_only=False if args.all_goals else None)
    specs = trial_specs(args.data, cfg.val_fraction, cfg.split_seed, task=args.task)
    rcfg = config_from_args(args, RolloutConfig)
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
