"""The diffusion baselines' ``defwam train`` flags (``--method gc-dp3 | sculptdiff``), registered as their
``Method.train_arguments``; only argparse is imported here, so ``defwam train --help`` stays fast (the training
itself is :func:`defwam.baselines.train.run_cli`)."""

from __future__ import annotations

import argparse

__all__ = ["add_train_arguments"]


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the diffusion baselines, added to ``defwam train``."""
    g = parser.add_argument_group("diffusion baselines (--method gc-dp3 | sculptdiff)")
    g.add_argument("--action-horizon", type=int, default=16, help="predicted action steps H (DP3: 16)")
    g.add_argument("--inference-steps", type=int, default=10, help="DDIM steps at inference (DP3: 10)")
    g.add_argument("--train-timesteps", type=int, default=100, help="diffusion steps of the noise schedule (DP3: 100)")
    g.add_argument("--baseline-lr", type=float, default=None, help="learning rate of the baselines (default: --lr)")
    g.add_argument("--pretrain-steps", type=int, default=2000, help="SculptDiff masked-point pretraining steps (0: none)")
    g.add_argument("--freeze-encoder", action="store_true", help="SculptDiff: keep the pretrained encoder fixed")
    g.add_argument("--no-ema", action="store_true", help="no EMA of the weights")
    g.add_argument("--action-frame", default="absolute", choices=["absolute", "relative"],
                   help="absolute joint targets (DP3) or targets relative to the current joints")
