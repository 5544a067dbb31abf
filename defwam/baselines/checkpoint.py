"""Checkpoints of the diffusion baselines: safetensors + JSON, never pickle.

A checkpoint is a directory (written under a temporary name and renamed):

    model.safetensors        the weights used for inference (the EMA weights when training kept an EMA)
    config.json              {"format": "defwam-baseline-checkpoint", "format_version": 1,
                              "method": "gc-dp3" | "sculptdiff", "task": ..., "model_config": {...},
                              "code_version": ..., + extra: train_config, data_config, step, best_val, val}
    train_state.safetensors  (optional, for resuming) raw weights "model.<name>" and optimizer tensors
                             "opt.state.<param>.<name>"
    optimizer.json           (optional) optimizer param groups and scalars

``defwam.policy.factory`` dispatches on ``method``; the app's checkpoint list reads ``task``.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

__all__ = ["FORMAT", "save_baseline_checkpoint", "load_baseline_checkpoint", "load_train_state"]

FORMAT = "defwam-baseline-checkpoint"
FORMAT_VERSION = 1


def save_baseline_checkpoint(path_dir, model, extra: dict | None = None, raw_state: dict | None = None,
                             optimizer=None) -> Path:
    """Write a checkpoint directory atomically.

    model: a :class:`~defwam.baselines.model.GoalDiffusionPolicy` (its state dict is ``model.safetensors``);
    extra: JSON-able metadata (``task``, ``train_config``, ``data_config``, ``step``, ...);
    raw_state: training weights to resume from (when ``model`` holds EMA weights); optimizer: torch optimizer.
    """
    from defwam import code_version
    from defwam.io import json_dumps, publish_dir
    from defwam.model.checkpoint import optimizer_state_to_tensors

    path = Path(path_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, str(tmp / "model.safetensors"))
    info = {"format": FORMAT, "format_version": FORMAT_VERSION, "method": model.cfg.method,
            "model_config": model.cfg.to_dict(), "code_version": code_version()}
    for k, v in (extra or {}).items():
        if k in ("format", "format_version", "model_config", "method"):
            raise ValueError(f"extra key {k!r} is reserved")
        info[k] = v
    if raw_state is not None or optimizer is not None:
        tensors = {}
        if raw_state is not None:
            tensors.update({f"model.{k}": v.detach().cpu().contiguous() for k, v in raw_state.items()})
        if optimizer is not None:
            ot, meta = optimizer_state_to_tensors(optimizer.state_dict())
            tensors.update({f"opt.{k}": v for k, v in ot.items()})
            (tmp / "optimizer.json").write_text(json.dumps(meta, indent=1))
        save_file(tensors, str(tmp / "train_state.safetensors"))
    (tmp / "config.json").write_text(json_dumps(info))
    return publish_dir(tmp, path)


def _resolve(path) -> Path:
    from defwam.model.checkpoint import resolve_dir

    return resolve_dir(path, "checkpoint")


def load_baseline_checkpoint(path, device="cpu"):
    """(model in eval mode on ``device``, info dict) from a checkpoint directory (or a file in it)."""
    from .model import DiffusionConfig, GoalDiffusionPolicy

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
    from defwam.model.checkpoint import optimizer_state_from_tensors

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
