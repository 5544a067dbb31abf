"""DefWAM model: pure-PyTorch Point Transformer V3 backbone + type embeddings + joint robot/scene flow head.

Public API: ``DefWAMConfig``, ``DefWAM`` (``forward``, ``loss``, ``predict``), ``save_checkpoint``,
``load_checkpoint``; the backbone pieces (``PTv3``, ``PTv3Config``, ``PRESETS``, ``Point``, serialization,
sparse conv, attention) for tests and reuse. The configurations (``defwam.model.config``) import without
torch; everything else loads torch on first use.
"""

from defwam._lazy import lazy_exports

from .config import PRESETS, DefWAMConfig, PTv3Config, preset_config

# lazy: everything but the configurations imports torch
__getattr__, __dir__ = lazy_exports(__name__, {
    "DefWAM": "defwam", "PTv3": "ptv3", "Point": "point", "save_checkpoint": "checkpoint",
    "load_checkpoint": "checkpoint", "load_optimizer_state": "checkpoint", "read_info": "checkpoint"})


__all__ = [
    "DefWAM", "DefWAMConfig", "PTv3", "PTv3Config", "PRESETS", "preset_config", "Point",
    "save_checkpoint", "load_checkpoint", "load_optimizer_state", "read_info",
]
