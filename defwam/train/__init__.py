"""Training: one loop for every method, DefWAM's recipe and ``defwam train``.

- :mod:`defwam.train.config`: ``TrainConfig`` (DefWAM's options; torch-free)
- :mod:`defwam.train.loop`: the one loop, ``fit(recipe, ...)`` over a method's ``Recipe`` (model, optimizer, loss,
  validation, checkpoint files); ``lr_at``, ``make_optimizer``, ``train_step``, RNG state
- :mod:`defwam.train.batches`: ``StepBatchSampler`` (batches as a pure function of (seed, step)), ``EpochItems``,
  ``augment_batch``, ``to_device``
- :mod:`defwam.train.ema`: ``WeightEMA`` (DefWAM), ``ModuleEMA`` (the diffusion baselines)
- :mod:`defwam.train.distributed`: torchrun / DDP pieces; :mod:`defwam.train.plots`: ``plot_curves``
- :mod:`defwam.train.defwam`: ``train`` (DefWAM through the loop), ``evaluate``, ``finetune_mode_head``
- :mod:`defwam.train.cli`: ``defwam train`` (``add_arguments``, ``run``; ``--method`` through the registry)

The diffusion baselines' recipe is ``defwam.baselines.train`` (it runs the same loop). ``TrainConfig`` and the CLI
import without torch; the other names load their module (and torch) on first use.
"""

from defwam._lazy import lazy_exports

from .cli import (DATA_CLI_DEFAULTS, MODEL_CLI_DEFAULTS, add_arguments, add_method_arguments, dispatch_method,
                  run, stamp_checkpoints)
from .config import TrainConfig

_LAZY = {"fit": "loop", "Recipe": "loop", "RunState": "loop", "lr_at": "loop", "make_optimizer": "loop",
         "train_step": "loop", "rng_state": "loop", "set_rng_state": "loop",
         "StepBatchSampler": "batches", "EpochItems": "batches", "_EpochItems": "batches", "augment_batch": "batches",
         "to_device": "batches", "_to_device": "batches", "POSITION_KEYS": "batches", "FLOW_KEYS": "batches",
         "WeightEMA": "ema", "ModuleEMA": "ema", "plot_curves": "plots",
         "train": "defwam", "evaluate": "defwam", "finetune_mode_head": "defwam", "LOG_FIELDS": "defwam",
         "DefWAMRecipe": "defwam"}
# lazy: the loop, batches, EMA and DefWAM's recipe import torch (``defwam train --help`` does not)
__getattr__, __dir__ = lazy_exports(__name__, _LAZY, aliases={"_EpochItems": "EpochItems", "_to_device": "to_device"})


__all__ = ["TrainConfig", "add_arguments", "run", "MODEL_CLI_DEFAULTS", "DATA_CLI_DEFAULTS", "add_method_arguments",
           "dispatch_method", "stamp_checkpoints", *(k for k in _LAZY if not k.startswith("_"))]
