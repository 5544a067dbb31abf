"""Checkpoints as safetensors + JSON; nothing is ever unpickled.

A checkpoint is a directory:
    model.safetensors      the DefWAM state dict
    config.json            {"format": "defwam-checkpoint", "format_version": 1, "model_config": {...},
                            "code_version": "...", ...extra (train/data config, step, ...)}
    optimizer.safetensors  (optional) optimizer tensors, keys "state.<param>.<name>"
    optimizer.json         (optional) optimizer param groups and non-tensor state
    rng.safetensors        (optional) RNG states (uint8 tensors) for exact resumption
Directories are written under a temporary name and renamed, so a reader never sees a half-written one.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch

from safetensors.torch import load_file, save_file

from defwam import code_version
from defwam.io import json_dumps, publish_dir, to_jsonable

from .config import DefWAMConfig
from .defwam import DefWAM

FORMAT = "defwam-checkpoint"
FORMAT_VERSION = 1


def optimizer_state_to_tensors(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """Split ``optimizer.state_dict()`` into safetensors-able tensors and a JSON-able rest."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict] = {}
    for pid, st in state["state"].items():
        for name, val in st.items():
            if isinstance(val, torch.Tensor):
                tensors[f"state.{pid}.{name}"] = val.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[name] = val
    meta = {"param_groups": state["param_groups"], "scalars": scalars}
    return tensors, to_jsonable(meta)


def optimizer_state_from_tensors(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    """Inverse of ``optimizer_state_to_tensors`` (param ids become ints again)."""
    state: dict[int, dict] = {}
    for key, val in tensors.items():
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = val
    for pid, st in meta.get("scalars", {}).items():
        state.setdefault(int(pid), {}).update(st)
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if "betas" in g and isinstance(g["betas"], list):
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    return {"state": state, "param_groups": groups}


def save_checkpoint(path_dir, model, extra: dict | None = None, optimizer=None,
                    rng: dict[str, torch.Tensor] | None = None, *, raw_state: dict | None = None,
                    format: str = FORMAT, header: dict | None = None) -> Path:
    """Write a checkpoint directory (atomically replacing an existing one): the one checkpoint writer, for
    DefWAM (``format="defwam-checkpoint"``) and the diffusion baselines (``defwam.baselines.checkpoint``).

    Args:
        path_dir: target directory.
        model: a module with ``cfg`` (a config: ``model_config``) and ``state_dict()`` (``model.safetensors``:
            the weights used for inference).
        extra: JSON-able metadata merged into config.json (train config, data config, step, ...).
        optimizer: optional torch optimizer whose state is saved as safetensors + ``optimizer.json``.
        rng: optional named uint8 RNG-state tensors (``rng.safetensors``).
        raw_state: training weights to resume from when ``model`` holds others (an average): saved with the
            optimizer tensors in ``train_state.safetensors`` (keys ``model.<name>`` and ``opt.<key>``; the
            baselines' layout); without it the optimizer tensors go to ``optimizer.safetensors``.
        format: config.json's ``format`` (what the loaders check).
        header: fields written right after ``format_version`` (the baselines' ``method``); reserved like
            ``format``, ``format_version`` and ``model_config``.
    Returns:
        the directory path.
    """
    path = Path(path_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(tmp / "model.safetensors"))
    header = dict(header or {})
    info = {"format": format, "format_version": FORMAT_VERSION, **header, "model_config": model.cfg.to_dict(),
            "code_version": code_version()}
    reserved = ("format", "format_version", "model_config", *header)
    for k, v in (extra or {}).items():
        if k in reserved:
            raise ValueError(f"extra key {k!r} is reserved")
        info[k] = v
    if raw_state is not None:
        tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in raw_state.items()}
        if optimizer is not None:
            ot, meta = optimizer_state_to_tensors(optimizer.state_dict())
            tensors.update({f"opt.{k}": v for k, v in ot.items()})
            (tmp / "optimizer.json").write_text(json.dumps(meta, indent=1))
        save_file(tensors, str(tmp / "train_state.safetensors"))
    elif optimizer is not None:
        tensors, meta = optimizer_state_to_tensors(optimizer.state_dict())
        save_file(tensors, str(tmp / "optimizer.safetensors"))
        (tmp / "optimizer.json").write_text(json.dumps(meta, indent=1))
    if rng:
        save_file({k: v.cpu().contiguous() for k, v in rng.items()}, str(tmp / "rng.safetensors"))
    (tmp / "config.json").write_text(json_dumps(info))
    return publish_dir(tmp, path)


def resolve_dir(path, what: str = "DefWAM checkpoint") -> Path:
    """The checkpoint directory of ``path`` (the directory or a file in it); FileNotFoundError unless it
    holds config.json + model.safetensors."""
    p = Path(path)
    if p.is_file():
        p = p.parent
    if not (p / "config.json").is_file() or not (p / "model.safetensors").is_file():
        raise FileNotFoundError(f"not a {what} (need config.json + model.safetensors): {path}")
    return p


_resolve = resolve_dir


def read_info(path) -> dict:
    """config.json of a checkpoint (directory or a file inside it)."""
    p = _resolve(path)
    info = json.loads((p / "config.json").read_text())
    if info.get("format") != FORMAT:
        raise ValueError(f"{p / 'config.json'} is not a {FORMAT} (format={info.get('format')!r})")
    if int(info.get("format_version", 0)) > FORMAT_VERSION:
        raise ValueError(f"checkpoint format_version {info.get('format_version')} is newer than supported {FORMAT_VERSION}")
    return info


def load_checkpoint(path, device="cpu"):
    """Load a checkpoint written by ``save_checkpoint``.

    Args:
        path: checkpoint directory, or its config.json / model.safetensors.
        device: where to put the model.
    Returns:
        (model in eval mode, info dict from config.json).
    """
    p = _resolve(path)
    info = read_info(p)
    model = DefWAM(DefWAMConfig.from_dict(info["model_config"]))
    state = load_file(str(p / "model.safetensors"), device="cpu")
    model.load_state_dict(state, strict=True)
    model.to(device).eval()
    return model, info


def load_optimizer_state(path, optimizer) -> bool:
    """Load optimizer state saved beside a checkpoint; False if none was saved."""
    p = _resolve(path)
    if not (p / "optimizer.safetensors").is_file():
        return False
    tensors = load_file(str(p / "optimizer.safetensors"), device="cpu")
    meta = json.loads((p / "optimizer.json").read_text())
    optimizer.load_state_dict(optimizer_state_from_tensors(tensors, meta))
    return True


def load_rng_state(path) -> dict[str, torch.Tensor]:
    p = _resolve(path)
    f = p / "rng.safetensors"
    return load_file(str(f), device="cpu") if f.is_file() else {}
