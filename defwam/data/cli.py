"""``defwam datagen``: generate play data (hindsight-relabelled, resumable) or print dataset statistics.

    defwam datagen --task rope --episodes 200 --out data/rope [--seed 0] [--workers 2] [--device cpu]
                   [--steps 100] [--batch 4] [--partial]
    defwam datagen --stats data/rope [--plot data/rope/init_l2.png]
"""

from __future__ import annotations

import argparse


#: ``DatagenConfig`` fields that are flags, under their own names (--task / --episodes / --out are checked in ``run``:
#: generation needs them, --stats does not; --home-start turns ``random_start`` off)
DATAGEN_FLAGS = ("seed", "workers", "device", "steps", "action_noise", "action_noise_corr", "batch", "partial",
                 "hang_share", "threads")


def _json_object(text: str) -> dict:
    import json

    try:
        v = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from None
    if not isinstance(v, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object, got {text!r}")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from defwam.config import add_config_args
    from defwam.data.generate import DatagenConfig
    from defwam.tasks import task_names

    parser.add_argument("--task", "--env", dest="task", choices=task_names(),
                        help="task to play in (--env: the old name, still accepted)")
    parser.add_argument("--episodes", type=int, help="total episodes in the dataset (ids 0..N-1; finished ones are skipped)")
    parser.add_argument("--out", help="dataset directory (zarr root + meta.json)")
    add_config_args(parser, DatagenConfig, only=DATAGEN_FLAGS, help={"seed": "base seed (every episode's seeds derive from it)"})
    parser.add_argument("--policy", type=_json_object, default=None, metavar="JSON",
                        help="overrides of the task's play-program config, e.g. '{\"final_approach\": 0}' "
                             "(rope: RopePlayConfig, granular: GranularPlayConfig fields)")
    parser.add_argument("--home-start", action="store_true", help="start every episode from the home pose (default: random start configuration)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--stats", metavar="DIR", help="print statistics of the dataset in DIR and save the Init-L2 histogram")
    parser.add_argument("--plot", metavar="PNG", help="with --stats: where to save the histogram (default DIR/init_l2.png)")
    parser.add_argument("--json", action="store_true", help="with --stats: also print the statistics as one JSON line")


def run(args: argparse.Namespace) -> int:
    import json
    import os

    if args.stats:
        from defwam.data.stats import dataset_stats, format_stats, plot_init_l2

        if not os.path.isdir(args.stats):
            raise FileNotFoundError(f"dataset directory not found: {args.stats}")
        st = dataset_stats(args.stats)
        if st["episodes"] == 0:
            raise ValueError(f"no complete episodes in {args.stats}")
        print(format_stats(st))
        png = plot_init_l2(st, args.plot or os.path.join(args.stats, "init_l2.png"))
        print(f"Init-L2 histogram: {png}")
        if args.json:
            st = dict(st)
            st.pop("init_l2")
            print(json.dumps(st))
        return 0

    missing = [n for n in ("task", "episodes", "out") if getattr(args, n) is None]
    if missing:
        raise ValueError(f"generation needs --{' --'.join(missing)} (or use --stats DIR)")
    from defwam.config import config_from_args
    from defwam.data.generate import DatagenConfig, generate

    cfg = config_from_args(args, DatagenConfig, task=args.task, episodes=args.episodes, out=args.out,
                           random_start=not args.home_start, policy=args.policy or {})
    res = generate(cfg, progress=not args.no_progress)
    c = res["counts"]
    print(f"{cfg.task}: wrote {res['written']} episodes ({res['skipped']} already there, {res['failed']} failed) "
          f"in {res['seconds']:.1f} s -> {cfg.out}: {c['episodes']} episodes, {c['frames']} frames, "
          f"{c['grasp_events']} grasps, {c['release_events']} releases")
    return 0 if res["failed"] == 0 else 1
