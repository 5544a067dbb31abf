"""``defwam train``: train a method (``--method``, default DefWAM) on a play dataset.

    defwam train --data DIR --out DIR [--method NAME] [--preset tiny|small|base] [--steps N] [--batch-size B]
                 [--device cpu|cuda] [--resume] ...

The TrainConfig / DefWAMConfig / PlayDatasetConfig flags are generated (``defwam.config.add_config_args``);
``--method`` and each method's own flags come from the method registry (``defwam.policy.methods``:
``Method.train_arguments``; the diffusion baselines' group is ``defwam.baselines.cli``). ``run`` hands the
arguments to the method (``Method.train``): the baselines train in ``defwam.baselines.train``, the DefWAM methods
here (their ``train_flags`` set). Only argparse is imported at top level (``defwam train --help`` stays fast).
"""

from __future__ import annotations

import argparse

__all__ = ["add_arguments", "run", "MODEL_CLI_DEFAULTS", "DATA_CLI_DEFAULTS", "add_method_arguments",
           "dispatch_method", "stamp_checkpoints"]

#: ``defwam train``'s own defaults where they differ from the dataclasses' (the paper's settings): what
#: measured best (issue 11, RESULTS.md): the wta head, its loss terms, step-scaled flow, Fourier features of the
#: coordinates, nearest-point contact features and the relabelling.
MODEL_CLI_DEFAULTS = dict(head="wta", robot_relative_weight=4.0, global_context=True, mode_loss_weight=0.5,
                          step_scaled_flow=True, coord_fourier=6, contact_features=True)
# goal_final_prob 1.0 (the paper's final-frame relabelling; the evaluations' goals are final states too): on
# bench/learn.py it beat the 0.5 mixture on both the closed loop and goal-swap (RESULTS.md, 2026-12-21)
DATA_CLI_DEFAULTS = dict(goal_final_prob=1.0, goal_release_prob=0.5, rest_start=True, history_dropout=0.2)
_MODEL_FLAGS = ("preset", "horizon", "grid_size", "flow_scale", "robot_only_loss", "velocity_feature", "head",
                "num_modes", "huber_delta", "robot_loss_weight", "robot_relative_weight", "global_context",
                "mode_loss_weight", "step_scaled_flow", "coord_fourier", "contact_features")
_TRAIN_FLAGS = ("steps", "batch_size", "lr", "warmup_steps", "val_every", "val_batches", "ckpt_every", "log_every",
                "seed", "device", "num_workers", "augment", "compile", "amp", "progress", "mode_finetune_steps",
                "ema_decay")
_DATA_FLAGS = ("num_scene_points", "num_goal_points", "visible_only", "goal_final_prob", "goal_release_prob",
               "rest_start", "history_dropout", "approach_history_dropout", "pad_end")  # horizon and seed: the model's / the run's


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from defwam.config import add_config_args
    from defwam.data.dataset import PlayDatasetConfig
    from defwam.model.config import DefWAMConfig

    from .config import TrainConfig

    parser.add_argument("--data", required=True, help="play dataset root (written by `defwam datagen`)")
    parser.add_argument("--out", required=True, help="output directory (logs, plots, checkpoints)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint_last")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--stop-after", type=int, default=None,
                        help="stop after N steps of this call (checkpointed; continue with --resume)")
    add_config_args(parser, TrainConfig, only=_TRAIN_FLAGS, group="training (TrainConfig)",
                    names={"num_workers": "--workers", "augment": "--no-augment", "amp": "--no-amp",
                           "progress": "--no-progress"},
                    help={"augment": "disable rotation/translation augmentation", "amp": "no bf16 autocast on CUDA",
                          "progress": "no progress bar", "device": "cpu | cuda | cuda:N"})
    add_config_args(parser, DefWAMConfig, only=_MODEL_FLAGS, group="model (DefWAMConfig)",
                    defaults=MODEL_CLI_DEFAULTS, choices={"preset": ["tiny", "small", "base"],
                                                          "head": ["regression", "wta"]})
    add_config_args(parser, PlayDatasetConfig, only=_DATA_FLAGS, group="training samples (PlayDatasetConfig)",
                    defaults=DATA_CLI_DEFAULTS)
    add_method_arguments(parser)


def add_method_arguments(parser: argparse.ArgumentParser) -> None:
    """``--method`` (the registry's names) and every method's own training flags (``Method.train_arguments``,
    each group added once)."""
    from defwam.policy.methods import all_methods

    methods = all_methods()
    parser.add_argument("--method", default="defwam", choices=[m.name for m in methods],
                        help="defwam | defwam-grip (= --robot-only-loss) | defwam-partial (= --visible-only) | "
                             "gc-dp3 | sculptdiff (diffusion baselines, defwam.baselines); recorded in the checkpoint")
    seen = set()
    for m in methods:
        if m.train_arguments and m.train_arguments not in seen:
            seen.add(m.train_arguments)
            m.add_train_arguments(parser)


def dispatch_method(args):
    """For ``run``: hands ``args`` to the method's trainer (``Method.trainer``: the diffusion baselines'
    ``defwam.baselines.train.run_cli``) and returns its exit code, or (DefWAM methods) sets the method's
    ``train_flags`` on ``args`` (checking that a partial-view method has play data with visibility) and returns
    None so DefWAM training goes on."""
    from defwam.policy.methods import get_method, method_names

    name = getattr(args, "method", "defwam") or "defwam"
    if name not in method_names():
        raise ValueError(f"--method must be one of {method_names()}, got {name!r}")
    method = get_method(name)
    rc = method.train(args)
    if rc is None and method.partial:
        _require_partial_data(getattr(args, "data", None))
    return rc


def _require_partial_data(root) -> None:
    """DefWAM-partial needs play data recorded with camera visibility (``defwam datagen --partial``); on a
    dataset without it ``--visible-only`` would silently train on full views."""
    import json
    from pathlib import Path

    meta = Path(root or "") / "meta.json"
    if not meta.is_file():
        return  # a missing dataset is reported by the trainer
    env = (json.loads(meta.read_text()).get("env_config") or {})
    if not env.get("partial", False):
        raise ValueError(f"--method defwam-partial: {root} has no partial-view visibility (generate it with "
                         "`defwam datagen --partial`)")


def stamp_checkpoints(out_dir, args) -> None:
    """Record ``args.method`` in the DefWAM run's checkpoint_last / checkpoint_best config.json."""
    from pathlib import Path

    from defwam.policy.factory import stamp_method

    method = getattr(args, "method", "defwam") or "defwam"
    for d in ("checkpoint_last", "checkpoint_best"):
        stamp_method(Path(out_dir) / d, method)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    import torch

    from defwam.config import config_from_args
    from defwam.data import PlayDataset, PlayDatasetConfig
    from defwam.model import DefWAMConfig

    from .config import TrainConfig
    from .defwam import train

    if args.threads:
        torch.set_num_threads(args.threads)
    rc = dispatch_method(args)  # diffusion baselines train in defwam.baselines; ablations set their flags
    if rc is not None:
        return rc
    root = Path(args.data)
    if not root.is_dir():
        raise FileNotFoundError(f"--data: no such directory: {root}")
    for name in ("steps", "batch_size", "horizon"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    mcfg = config_from_args(args, DefWAMConfig)
    cfg = config_from_args(args, TrainConfig, model=mcfg)
    dcfg = config_from_args(args, PlayDatasetConfig, horizon=mcfg.horizon, seed=cfg.seed)
    kw = {k: getattr(dcfg, k) for k in ("horizon", "num_scene_points", "num_goal_points", "seed", "visible_only")}
    learn = {k: getattr(dcfg, k) for k in ("goal_final_prob", "goal_release_prob", "rest_start", "history_dropout", "approach_history_dropout", "pad_end")}
    ds_train = PlayDataset(root, "train", **kw, **learn)
    ds_val = PlayDataset(root, "val", **kw, rest_start=dcfg.rest_start)  # validation: the paper's final-frame goals
    data_config = {"root": str(root.resolve()), **ds_train.cfg.to_dict(), "meta": getattr(ds_train, "meta", None)}
    data_config.pop("split", None)
    print(f"train: {len(ds_train)} samples, val: {len(ds_val)} samples, preset {args.preset}, device {args.device}")
    _, summary = train(cfg, ds_train, ds_val if len(ds_val) else None, args.out, resume=args.resume,
                       data_config=json.loads(json.dumps(data_config, default=str)), stop_after=args.stop_after)
    stamp_checkpoints(args.out, args)
    print(json.dumps(summary))
    return 0
