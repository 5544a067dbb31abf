"""DefWAM model: pure-PyTorch Point Transformer V3 backbone + type embeddings + joint robot/scene flow head.

Public API: ``DefWAMConfig``, ``DefWAM`` (``forward``, ``loss``, ``predict``), ``save_checkpoint``,
``load_checkpoint``; the backbone pieces (``PTv3``, ``PTv3Config``, ``PRESETS``, ``Point``, serialization,
sparse conv, attention) for tests and reuse.
"""

from .checkpoint import load_checkpoint, load_optimizer_state, read_info, save_checkpoint
from .defwam import DefWAM, DefWAMConfig
from .point import Point
from .ptv3 import PRESETS, PTv3, PTv3Config, preset_config

__all__ = [
    "DefWAM", "DefWAMConfig", "PTv3", "PTv3Config", "PRESETS", "preset_config", "Point",
    "save_checkpoint", "load_checkpoint", "load_optimizer_state", "read_info",
]
