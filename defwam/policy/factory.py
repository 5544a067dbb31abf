"""One way to load any method's checkpoint as a :class:`~defwam.policy.policy.Policy`.

``policy_from_checkpoint(path, robot, cfg, device)`` reads the checkpoint's ``config.json``
(:func:`read_checkpoint_info` -> :class:`CheckpointInfo`) and dispatches on its ``method``:

====================  =====================================================  ===========================
method                what it is                                             policy class
====================  =====================================================  ===========================
``defwam``            DefWAM (absent ``method`` means this)                  ``DefWAMPolicy``
``defwam-grip``       DefWAM trained with ``robot_only_loss``                ``DefWAMPolicy``
``defwam-partial``    DefWAM trained / evaluated on camera-visible points    ``DefWAMPolicy``
``gc-dp3``            goal-conditioned 3D Diffusion Policy                   ``DiffusionPolicy``
``sculptdiff``        PointBERT-encoder goal-conditioned diffusion policy    ``DiffusionPolicy``
====================  =====================================================  ===========================

DefWAM checkpoints written before ``method`` existed are identified from their configs (``robot_only_loss``
-> defwam-grip, ``data_config.visible_only`` -> defwam-partial). :func:`load_policy_maker` loads the weights
once and returns a maker of seeded policies (what ``defwam eval`` runs per trial).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

__all__ = ["METHODS", "DEFWAM_METHODS", "DIFFUSION_METHODS", "CheckpointInfo", "read_checkpoint_info",
           "load_policy_maker", "policy_from_checkpoint", "stamp_method"]

DEFWAM_METHODS = ("defwam", "defwam-grip", "defwam-partial")
DIFFUSION_METHODS = ("gc-dp3", "sculptdiff")
METHODS = DEFWAM_METHODS + DIFFUSION_METHODS


def _find_str(d, key: str):
    """First string value of ``key`` in a nested dict (breadth-first)."""
    todo = [d]
    while todo:
        cur = todo.pop(0)
        if isinstance(cur, dict):
            v = cur.get(key)
            if isinstance(v, str):
                return v
            todo.extend(v for v in cur.values() if isinstance(v, dict))
    return None


@dataclass
class CheckpointInfo:
    """The typed identity of a checkpoint directory (from its ``config.json``).

    path: the checkpoint directory.
    method: one of ``METHODS``.
    task: "rope" | "rope-hang" | "granular", or None when the checkpoint does not say.
    format: the ``format`` field ("defwam-checkpoint" | "defwam-baseline-checkpoint").
    model_config, train_config, data_config: the saved config dicts ({} when absent).
    step: optimisation steps trained (None when unknown).
    best_val: best validation loss (None when unknown).
    val: last validation figures ({}).
    eval: evaluation numbers stored with the checkpoint ({}; e.g. by ``defwam eval`` / compare).
    code_version: code version that wrote it.
    visible_only: trained on camera-visible points (partial views).
    num_scene_points, num_goal_points: the training data's point counts (None = all).
    val_fraction, split_seed: the training data's episode split (None when unknown).
    raw: the whole config.json.
    """

    path: Path
    method: str
    task: str | None = None
    format: str = "defwam-checkpoint"
    model_config: dict = field(default_factory=dict)
    train_config: dict = field(default_factory=dict)
    data_config: dict = field(default_factory=dict)
    step: int | None = None
    best_val: float | None = None
    val: dict = field(default_factory=dict)
    eval: dict = field(default_factory=dict)
    code_version: str | None = None
    visible_only: bool = False
    num_scene_points: int | None = None
    num_goal_points: int | None = None
    val_fraction: float | None = None
    split_seed: int | None = None
    raw: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        self.path = Path(self.path)
        if self.method not in METHODS:
            raise ValueError(f"CheckpointInfo.method must be one of {METHODS}, got {self.method!r}")

    @property
    def is_diffusion(self) -> bool:
        return self.method in DIFFUSION_METHODS

    @property
    def label(self) -> str:
        """Display name as in the paper: DefWAM, DefWAM-grip, DefWAM-partial, GC-DP3, SculptDiff."""
        return {"defwam": "DefWAM", "defwam-grip": "DefWAM-grip", "defwam-partial": "DefWAM-partial",
                "gc-dp3": "GC-DP3", "sculptdiff": "SculptDiff"}[self.method]

    def check_task(self, task: str) -> None:
        """Raise a ValueError when the checkpoint was trained on another task (rope-hang accepts rope)."""
        if self.task is not None and task != self.task and not (task == "rope-hang" and self.task == "rope"):
            raise ValueError(f"checkpoint {self.path} was trained on {self.task!r}, not {task!r}")

    def to_dict(self) -> dict:
        return {"path": str(self.path), "method": self.method, "task": self.task, "format": self.format,
                "step": self.step, "best_val": self.best_val, "code_version": self.code_version,
                "visible_only": self.visible_only, "num_scene_points": self.num_scene_points,
                "num_goal_points": self.num_goal_points, "val_fraction": self.val_fraction, "split_seed": self.split_seed,
                "eval": self.eval}


def _resolve_dir(path) -> Path:
    p = Path(path)
    if p.is_file():
        p = p.parent
    if not (p / "config.json").is_file() or not (p / "model.safetensors").is_file():
        raise FileNotFoundError(f"not a checkpoint (need config.json + model.safetensors): {path}")
    return p


def read_checkpoint_info(path) -> CheckpointInfo:
    """The :class:`CheckpointInfo` of a checkpoint directory (or a file in it); reads config.json only."""
    p = _resolve_dir(path)
    try:
        raw = json.loads((p / "config.json").read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{p / 'config.json'}: not valid JSON ({e})") from e
    if not isinstance(raw, dict):
        raise ValueError(f"{p / 'config.json'}: expected a JSON object")
    mc = raw.get("model_config") or {}
    dc = raw.get("data_config") or {}
    tc = raw.get("train_config") or {}
    visible = bool(dc.get("visible_only", False))
    method = raw.get("method")
    if method is None:  # DefWAM checkpoints from before the field existed
        if mc.get("robot_only_loss"):
            method = "defwam-grip"
        elif visible:
            method = "defwam-partial"
        else:
            method = "defwam"
    if method not in METHODS:
        raise ValueError(f"{p}: unknown method {method!r} (known: {', '.join(METHODS)})")
    task = raw.get("task") if isinstance(raw.get("task"), str) else _find_str(dc, "task")

    def num(d, key, kind=int):
        v = d.get(key)
        return kind(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    step = num(raw, "step")
    best = num(raw, "best_val", float)
    return CheckpointInfo(path=p, method=method, task=task, format=str(raw.get("format", "defwam-checkpoint")),
                          model_config=mc, train_config=tc, data_config=dc, step=step, best_val=best,
                          val=raw.get("val") or {}, eval=raw.get("eval") or {}, code_version=raw.get("code_version"),
                          visible_only=visible, num_scene_points=num(dc, "num_scene_points"),
                          num_goal_points=num(dc, "num_goal_points"), val_fraction=num(dc, "val_fraction", float),
                          split_seed=num(dc, "split_seed"), raw=raw)


COMMON_KEYS = ("seed", "device", "num_scene_points", "num_goal_points")


def _as_dict(cfg, target: str) -> dict:
    """``cfg`` as a dict for the ``target`` policy kind ("defwam" | "diffusion"). A config object of the OTHER
    kind contributes only the fields both share (``COMMON_KEYS``): its ``execute_steps`` default (DefWAM 2,
    DP3 8) is not the target's. Dicts are taken as given."""
    if cfg is None:
        return {}
    if isinstance(cfg, dict):
        return dict(cfg)
    if not hasattr(cfg, "to_dict"):
        raise TypeError(f"policy config must be a dict, a PolicyConfig or a DiffusionPolicyConfig, got {type(cfg).__name__}")
    d = cfg.to_dict()
    is_diffusion_cfg = type(cfg).__name__ == "DiffusionPolicyConfig"
    if is_diffusion_cfg != (target == "diffusion"):
        d = {k: d[k] for k in COMMON_KEYS if k in d}
    return d


def load_policy_maker(path, device: str = "cpu") -> tuple[Callable[..., Any], CheckpointInfo]:
    """Load a checkpoint's weights once: ``(make(robot, cfg=None, **overrides) -> Policy, CheckpointInfo)``.

    ``cfg``: a ``PolicyConfig`` (DefWAM methods), a ``DiffusionPolicyConfig`` (diffusion methods) or a dict;
    a config object of the other kind gives only the shared fields (seed, device, point counts); dict keys the
    target config does not have are dropped (``steer=True`` for a diffusion policy raises: baselines have no
    scene prediction to steer with).
    Point counts left None come from the checkpoint's data config.
    """
    info = read_checkpoint_info(path)
    if info.is_diffusion:
        from defwam.baselines.checkpoint import load_baseline_checkpoint
        from defwam.baselines.policy import DiffusionPolicy, DiffusionPolicyConfig

        model, raw = load_baseline_checkpoint(info.path, device=device)
        keys = set(DiffusionPolicyConfig.__dataclass_fields__)

        def make(robot, cfg=None, **overrides):
            d = {**_as_dict(cfg, "diffusion"), **overrides}
            if d.pop("steer", False):
                raise ValueError(f"{info.label} has no scene prediction: steering works only with DefWAM methods")
            d = {k: v for k, v in d.items() if k in keys}
            return DiffusionPolicy.from_loaded(model, raw, robot, DiffusionPolicyConfig.from_dict({**d, "device": str(device)}),
                                               device=device)

        return make, info

    from defwam.model import load_checkpoint
    from defwam.policy.policy import DefWAMPolicy, PolicyConfig

    model, raw = load_checkpoint(info.path, device=device)
    keys = set(PolicyConfig.__dataclass_fields__)

    def make(robot, cfg=None, **overrides):
        d = {k: v for k, v in {**_as_dict(cfg, "defwam"), **overrides}.items() if k in keys}
        d["device"] = str(device)
        for key in ("num_scene_points", "num_goal_points"):
            if d.get(key) is None:
                d[key] = getattr(info, key)
        pol = DefWAMPolicy(model, robot, PolicyConfig.from_dict(d))
        pol.checkpoint_info = raw
        return pol

    return make, info


def policy_from_checkpoint(path, robot, cfg=None, device: str = "cpu"):
    """A :class:`~defwam.policy.policy.Policy` for any method's checkpoint (dispatch on ``method``).

    DefWAM methods load through ``DefWAMPolicy.from_checkpoint``; diffusion baselines through
    ``DiffusionPolicy.from_checkpoint``. ``cfg``: see :func:`load_policy_maker`. The returned policy has
    ``checkpoint`` (its :class:`CheckpointInfo`).
    """
    info = read_checkpoint_info(path)
    d = _as_dict(cfg, "diffusion" if info.is_diffusion else "defwam")
    if info.is_diffusion:
        from defwam.baselines.policy import DiffusionPolicy, DiffusionPolicyConfig

        if d.pop("steer", False):
            raise ValueError(f"{info.label} has no scene prediction: steering works only with DefWAM methods")
        keys = set(DiffusionPolicyConfig.__dataclass_fields__)
        pcfg = DiffusionPolicyConfig.from_dict({k: v for k, v in d.items() if k in keys})
        pol = DiffusionPolicy.from_checkpoint(info.path, robot, pcfg, device=device)
    else:
        from defwam.policy.policy import DefWAMPolicy, PolicyConfig

        keys = set(PolicyConfig.__dataclass_fields__)
        pcfg = PolicyConfig.from_dict({k: v for k, v in d.items() if k in keys}) if d else None
        pol = DefWAMPolicy.from_checkpoint(info.path, robot, pcfg, device=device)
    pol.checkpoint = info
    return pol


def stamp_method(checkpoint_dir, method: str) -> bool:
    """Write ``method`` into a DefWAM checkpoint's config.json (atomic replace); False when no checkpoint."""
    from defwam.io import atomic_write_json, read_json

    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    p = Path(checkpoint_dir) / "config.json"
    if not p.is_file():
        return False
    raw = read_json(p)
    raw["method"] = method
    atomic_write_json(p, raw)
    return True
