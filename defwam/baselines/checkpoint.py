"""Checkpoints of the diffusion baselines: safetensors + JSON, never pickle.

A checkpoint is a directory (written under a temporary name and renamed):

    model.safetensors        the weights used for inference (the EMA weights when training kept an EMA)
    config.json              {"format": "defwam-baseline-checkpoint", "format_version": 1,
                              "method": "gc-dp3" | "sculptdiff", "task": ..., "model_config": {...},
                              "code_version": ..., + extra: train_config, data_config, step, best_val, val}
    train_state.safetensors  (optional, for resuming) raw weights "model.<name>" and optimizer tensors
                             "opt.state.<param>.<name>"
    optimizer.json           (optional) optimizer param groups and scalars
    rng.safetensors          (optional, for resuming) the global RNG state

``defwam.policy.factory`` dispatches on ``method``; the app's checkpoint list reads ``task``.
"""

from __future__ import annotations

import json
from pathlib import Path

from safetensors.torch import load_file

from defwam.model.checkpoint import optimizer_state_from_tensors, resolve_dir, save_checkpoint

from .model import DiffusionConfig, GoalDiffusionPolicy

__all__ = ["FORMAT", "save_baseline_checkpoint", "load_baseline_checkpoint", "load_train_state"]

FORMAT = "defwam-baseline-checkpoint"
FORMAT_VERSION = 1


def save_baseline_checkpoint(path_dir, model, extra: dict | None = None, raw_state: dict | None = None,
                             optimizer=None, rng: dict | None = None) -> Path:
    """Write a checkpoint directory atomically (through the one writer, ``defwam.model.checkpoint.save_checkpoint``).

    model: a :class:`~defwam.baselines.model.GoalDiffusionPolicy` (its state dict is ``model.safetensors``);
    extra: JSON-able metadata (``task``, ``train_config``, ``data_config``, ``step``, ...);
    raw_state: training weights to resume from (when ``model`` holds EMA weights); optimizer: torch optimizer;
    rng: global RNG state tensors (``rng.safetensors``, restored on resume).
    """
    return save_checkpoint(path_dir, model, extra=extra, optimizer=optimizer, rng=rng, raw_state=raw_state,
                           format=FORMAT, header={"method": model.cfg.method})


def _resolve(path) -> Path:
    return resolve_dir(path, "checkpoint")


def load_baseline_checkpoint(path, device="cpu"):
    """(model in eval mode on ``device``, info dict) from a checkpoint directory (or a file in it)."""
    p = _resolve(path)
    info = json.loads((p / "config.json").read_text())
    if info.get("format") != FORMAT:
        raise ValueError(f"{p}: not a baseline checkpoint (format {info.get('format')!r})")
    cfg = DiffusionConfig.from_dict(info["model_config"])
    model = GoalDiffusionPolicy(cfg)
    state = load_file(str(p / "model.safetensors"), device="cpu")
    missing, unexpected = model.load_state_dict(state, strict=False)
    # checkpoints written before the relative action frame existed lack its (then unused) offset range
    allowed = {"delta_lo", "delta_hi"} if cfg.action_frame == "absolute" else set()
    if unexpected or set(missing) - allowed:
        raise ValueError(f"{p}: weights do not match the model config (missing {sorted(set(missing) - allowed)}, "
                         f"unexpected {sorted(unexpected)})")
    return model.to(device).eval(), info


def load_train_state(path) -> tuple[dict | None, dict | None]:
    """(raw model state dict or None, optimizer state dict or None) saved for resuming."""
    p = _resolve(path)
    f = p / "train_state.safetensors"
    if not f.is_file():
        return None, None
    t = load_file(str(f), device="cpu")
    raw = {k[6:]: v for k, v in t.items() if k.startswith("model.")} or None
    opt = None
    if (p / "optimizer.json").is_file():
        opt = optimizer_state_from_tensors({k[4:]: v for k, v in t.items() if k.startswith("opt.")},
                                           json.loads((p / "optimizer.json").read_text()))
    return raw, opt
