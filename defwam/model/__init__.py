"""DefWAM model: pure-PyTorch Point Transformer V3 backbone + type embeddings + joint robot/scene flow head.

Public API: ``DefWAMConfig``, ``DefWAM`` (``forward``, ``loss``, ``predict``), ``save_checkpoint``,
``load_checkpoint``; the backbone pieces (``PTv3``, ``PTv3Config``, ``PRESETS``, ``Point``, serialization,
sparse conv, attention) for tests and reuse. The configurations (``defwam.model.config``) import without
torch; everything else loads torch on first use.
"""

import importlib

from .config import PRESETS, DefWAMConfig, PTv3Config, preset_config

_LAZY = {"DefWAM": "defwam", "PTv3": "ptv3", "Point": "point", "save_checkpoint": "checkpoint",
         "load_checkpoint": "checkpoint", "load_optimizer_state": "checkpoint", "read_info": "checkpoint"}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "DefWAM", "DefWAMConfig", "PTv3", "PTv3Config", "PRESETS", "preset_config", "Point",
    "save_checkpoint", "load_checkpoint", "load_optimizer_state", "read_info",
]
