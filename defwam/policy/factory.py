"""A checkpoint's typed identity and the one way to load any method's checkpoint as a policy.

:class:`CheckpointInfo` is what a checkpoint directory says about itself (read from its ``config.json``, plus an
``eval.json`` shipped beside it): method, task, model / data / training configs, eval numbers, code version.
:func:`find_checkpoints` lists the checkpoints under a folder (optionally those that can drive a task), and
:func:`from_checkpoint` loads one (weights once; ``.policy(robot, cfg)`` makes seeded policies) after checking
that it fits the task. The CLI (``rollout`` / ``eval`` / ``compare``), the eval harness and the app all load
through it; nobody else reads config.json.

``from_checkpoint`` looks the checkpoint's ``method`` up in the method registry (:mod:`defwam.policy.methods`:
defwam, defwam-grip, defwam-partial, gc-dp3, sculptdiff; an absent ``method`` means defwam) and uses what the
:class:`~defwam.policy.methods.Method` names: its loader, its policy and config classes, its default
``execute_steps``; steering a method that predicts no scene is refused by ``Method.require_scene``. This module
names no method beyond DefWAM checkpoints written before ``method`` existed, which are identified from their
configs (``robot_only_loss`` -> defwam-grip, ``data_config.visible_only`` -> defwam-partial).

Which tasks a checkpoint drives is the task registry's answer (:meth:`CheckpointInfo.accepts_task` asks
``defwam.tasks``: its own task plus every task whose ``Task.accepts_checkpoint`` takes it, e.g. a rope checkpoint
drives rope-hang, whose ``compatible_checkpoints`` name rope: same robot, same particle count; the peg only adds
obstacle points); a checkpoint that names no task cannot be checked and is accepted. Another
task's checkpoint is refused with :class:`TaskMismatch` (a ``ValueError``: the CLI prints it and exits 2, the
REST API answers 422, the UI shows a notification).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from defwam.io import atomic_write_json, read_json
from defwam.policy.methods import Method, get_method
from defwam.tasks import get_task, task_names

__all__ = ["CheckpointInfo", "TaskMismatch", "LoadedCheckpoint", "find_checkpoints", "from_checkpoint", "stamp_method"]

EVAL_JSON_MAX_BYTES = 4_000_000
"""An ``eval.json`` beside a checkpoint larger than this is ignored (it is display material, not data)."""


class TaskMismatch(ValueError):
    """A checkpoint trained for another task was asked to drive ``task`` (the message names both)."""


@dataclass
class CheckpointInfo:
    """The typed identity of a checkpoint directory (from its ``config.json`` and an optional ``eval.json``).

    path: the checkpoint directory.
    method: a registered method name (``defwam.policy.methods``).
    task: a task name (``defwam.tasks``: the task it was trained on), or None when the checkpoint does not say.
    format: the ``format`` field ("defwam-checkpoint" | "defwam-baseline-checkpoint").
    model_config, train_config, data_config: the saved config dicts ({} when absent).
    step: optimisation steps trained (None when unknown).
    best_val: best validation loss (None when unknown).
    val: last validation figures ({}).
    eval: evaluation numbers: config.json's ``eval`` updated with ``eval.json`` beside the checkpoint ({}).
    code_version: code version that wrote it.
    visible_only: trained on camera-visible points (partial views).
    num_scene_points, num_goal_points: the training data's point counts (None = all).
    val_fraction, split_seed: the training data's episode split (None when unknown).
    robot_num_points: robot surface points the model observed in training (``observation.robot_num_points``,
        else the training data's env config; None = unknown, the env default 256): envs and robots built for
        this checkpoint use it.
    execute_steps: plan steps executed per prediction it was tuned for (``policy.execute_steps``; None = the
        method's default): a policy built without an explicit value uses it.
    subgoal_distance: the goal scheduling it is deployed with (``policy.subgoal_distance``, metres; None = none):
        a DefWAM policy built without an explicit value uses it (0 turns it off).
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
    robot_num_points: int | None = None
    execute_steps: int | None = None
    subgoal_distance: float | None = None
    raw: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        self.path = Path(self.path)
        get_method(self.method)  # UnknownMethod (a ValueError) naming the registered methods

    # ------------------------------------------------------------------ reading
    @classmethod
    def load(cls, path) -> "CheckpointInfo":
        """The info of a checkpoint directory (or a file in it): reads config.json (and eval.json) only.

        FileNotFoundError when it is not a checkpoint (needs config.json + model.safetensors); ValueError when
        config.json is not a JSON object or names an unknown method."""
        p = Path(path)
        if p.is_file():
            p = p.parent
        if not (p / "config.json").is_file() or not (p / "model.safetensors").is_file():
            raise FileNotFoundError(f"not a checkpoint (need config.json + model.safetensors): {path}")
        try:
            raw = json.loads((p / "config.json").read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{p / 'config.json'}: not valid JSON ({e})") from e
        info = cls.from_config(raw, p)
        ev = p / "eval.json"
        if ev.is_file() and ev.stat().st_size <= EVAL_JSON_MAX_BYTES:
            try:
                shipped = json.loads(ev.read_text())
            except (OSError, ValueError):
                shipped = None
            if isinstance(shipped, dict):
                info.eval = {**info.eval, **shipped}
        return info

    @classmethod
    def from_config(cls, raw: dict, path) -> "CheckpointInfo":
        """The info described by a config.json dict ``raw`` of the checkpoint at ``path``.

        Fields are read where the writers put them: ``task`` at the top level (baselines, the app's test
        checkpoints) or in ``data_config`` (``data_config.task`` / ``data_config.meta.task``, as ``defwam train``
        saves the dataset's meta); point counts, split and ``visible_only`` in ``data_config``."""
        if not isinstance(raw, dict):
            raise ValueError(f"{Path(path) / 'config.json'}: expected a JSON object")
        mc = _dict(raw.get("model_config"))
        dc = _dict(raw.get("data_config"))
        tc = _dict(raw.get("train_config"))
        visible = bool(dc.get("visible_only", False))
        method = raw.get("method")
        if method is None:  # DefWAM checkpoints from before the field existed
            method = "defwam-grip" if mc.get("robot_only_loss") else "defwam-partial" if visible else "defwam"
        try:
            get_method(method)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
        task = next((t for t in (raw.get("task"), dc.get("task"), _dict(dc.get("meta")).get("task")) if isinstance(t, str)), None)
        cv = raw.get("code_version")
        obs, pol = _dict(raw.get("observation")), _dict(raw.get("policy"))
        env_cfg = _dict(_dict(dc.get("meta")).get("env_config"))
        rnp = next((v for v in (_num(obs, "robot_num_points"), _num(dc, "robot_num_points"),
                                _num(env_cfg, "robot_num_points")) if v is not None), None)
        return cls(robot_num_points=rnp, execute_steps=_num(pol, "execute_steps"),
                   subgoal_distance=_num(pol, "subgoal_distance", float), path=Path(path), method=method, task=task, format=str(raw.get("format", "defwam-checkpoint")),
                   model_config=mc, train_config=tc, data_config=dc, step=_num(raw, "step"), best_val=_num(raw, "best_val", float),
                   val=_dict(raw.get("val")), eval=_dict(raw.get("eval")), code_version=cv if isinstance(cv, str) else None,
                   visible_only=visible, num_scene_points=_num(dc, "num_scene_points"), num_goal_points=_num(dc, "num_goal_points"),
                   val_fraction=_num(dc, "val_fraction", float), split_seed=_num(dc, "split_seed"), raw=raw)

    # ------------------------------------------------------------------ questions
    @property
    def spec(self) -> Method:
        """The registered :class:`~defwam.policy.methods.Method` this checkpoint names."""
        return get_method(self.method)

    @property
    def predicts_scene(self) -> bool:
        """The method predicts scene flow (DefWAM methods): steering and previews of imagined futures work."""
        return self.spec.predicts_scene

    @property
    def label(self) -> str:
        """Display name as in the paper: DefWAM, DefWAM-grip, DefWAM-partial, GC-DP3, SculptDiff."""
        return self.spec.label

    @property
    def preset(self) -> str | None:
        """The model size preset (tiny | small | base) when the model config names one."""
        p = self.model_config.get("preset")
        return p if isinstance(p, str) else None

    @property
    def tasks(self) -> tuple[str, ...] | None:
        """The tasks this checkpoint drives (its own first), or None when it names no task (unchecked)."""
        if self.task is None:
            return None
        return (self.task, *(t for t in task_names() if t != self.task and get_task(t).accepts_checkpoint(self.task)))

    def accepts_task(self, task: str) -> bool:
        """Can this checkpoint drive ``task``? Its own task, a task that accepts it (``Task.accepts_checkpoint``:
        rope-hang takes rope checkpoints), or any task when the checkpoint names none (it cannot be checked; it
        fails later if it does not fit)."""
        return self.tasks is None or task in self.tasks

    def check_task(self, task: str) -> None:
        """Raise :class:`TaskMismatch` when the checkpoint cannot drive ``task`` (a rope checkpoint drives rope-hang)."""
        if not self.accepts_task(task):
            raise TaskMismatch(f"checkpoint {self.path} was trained on {self.task!r}, not {task!r} "
                               f"(it drives {', '.join(map(repr, self.tasks))})")

    def to_dict(self) -> dict:
        return {"path": str(self.path), "method": self.method, "label": self.label, "task": self.task,
                "format": self.format, "preset": self.preset, "step": self.step, "best_val": self.best_val,
                "code_version": self.code_version, "visible_only": self.visible_only,
                "num_scene_points": self.num_scene_points, "num_goal_points": self.num_goal_points,
                "val_fraction": self.val_fraction, "split_seed": self.split_seed, "eval": self.eval}


def _dict(v) -> dict:
    return v if isinstance(v, dict) else {}


def _num(d: dict, key: str, kind=int):
    v = d.get(key)
    return kind(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _is_checkpoint_dir(d: Path) -> bool:
    return d.is_dir() and not d.name.startswith(".") and (d / "config.json").is_file() and (d / "model.safetensors").is_file()


def find_checkpoints(root, task: str | None = None) -> list[CheckpointInfo]:
    """The checkpoints directly under ``root`` and one level down (``rope/checkpoint_best``, as ``defwam train``
    writes them), DefWAM and baselines alike; with ``task``, only those that accept it.

    Order: the exact task first, then ``checkpoint_best`` before others, then newest (directory mtime).
    Directories whose config.json cannot be read (or names an unknown method) are skipped: they could be
    neither checked nor loaded.
    """
    root = Path(root)
    if not root.is_dir():
        return []
    cands = []
    for d in sorted(root.iterdir()):
        if not d.is_dir() or d.name.startswith("."):
            continue
        if (d / "config.json").is_file():
            cands.append(d)
        else:
            cands.extend(c for c in sorted(d.iterdir()) if _is_checkpoint_dir(c))
    out = []
    for d in cands:
        try:
            info = CheckpointInfo.load(d)
        except (OSError, ValueError):
            continue
        if task is None or info.accepts_task(task):
            out.append((info, d.stat().st_mtime))
    out.sort(key=lambda im: (im[0].task != task, im[0].path.name != "checkpoint_best", -im[1]))
    return [info for info, _ in out]


COMMON_KEYS = ("seed", "device", "num_scene_points", "num_goal_points")


def _as_dict(cfg, config_class) -> dict:
    """``cfg`` as a dict for a policy configured by ``config_class`` (the method's). A config object of
    another class contributes only the fields all share (``COMMON_KEYS``): its ``execute_steps`` default
    (DefWAM 2, DP3 8) is not the target's. Dicts are taken as given."""
    if cfg is None:
        return {}
    if isinstance(cfg, dict):
        return dict(cfg)
    if not hasattr(cfg, "to_dict"):
        raise TypeError(f"policy config must be a dict or a policy config object (PolicyConfig, "
                        f"DiffusionPolicyConfig), got {type(cfg).__name__}")
    d = cfg.to_dict()
    if not isinstance(cfg, config_class):
        d = {k: d[k] for k in COMMON_KEYS if k in d}
    return d


@dataclass
class LoadedCheckpoint:
    """A checkpoint whose weights are loaded (once): its :class:`CheckpointInfo` and a maker of policies.

    ``policy(robot, cfg=None, **overrides)`` (also ``loaded(robot, ...)``) builds a seeded policy sharing the
    loaded model; ``cfg`` is the method's policy config (``Method.config_class()``: ``PolicyConfig`` for the
    DefWAM methods, ``DiffusionPolicyConfig`` for the baselines) or a dict. A config object of another kind
    gives only the shared fields (seed, device, point counts); dict keys the target config does not have are
    dropped; ``steer=True`` for a method that predicts no scene raises (``Method.require_scene``). Point counts
    left None come from the checkpoint's data config, ``execute_steps`` left None from the checkpoint's
    ``policy.execute_steps``, else the method's default. The policy's ``checkpoint`` attribute is the info,
    its ``checkpoint_info`` the saved config.json.
    """

    info: CheckpointInfo
    model: Any
    device: str = "cpu"
    saved: dict = field(default_factory=dict, repr=False)
    """config.json as the weights loader returned it."""

    def policy(self, robot, cfg=None, **overrides):
        info = self.info
        n = getattr(robot, "num_points", None)
        if info.robot_num_points is not None and n is not None and int(n) != info.robot_num_points:
            raise ValueError(f"{info.label} checkpoint observes {info.robot_num_points} robot points, the robot given "
                             f"has {n}: build the env / robot with robot_num_points={info.robot_num_points}")
        method = info.spec
        config_class = method.config_class()
        d = {**_as_dict(cfg, config_class), **overrides}
        if d.get("steer"):
            method.require_scene("steering")
        keys = {f.name for f in dataclasses.fields(config_class)}
        d = {k: v for k, v in d.items() if k in keys}
        if d.get("execute_steps") is None:
            d["execute_steps"] = method.default_execute_steps(info.execute_steps)
        if "subgoal_distance" in keys and d.get("subgoal_distance") is None:
            d["subgoal_distance"] = info.subgoal_distance
        d["device"] = str(self.device)
        for key in ("num_scene_points", "num_goal_points"):
            if d.get(key) is None:
                d[key] = getattr(info, key)
        pol = method.policy_class()(self.model, robot, config_class.from_dict(d))
        pol.checkpoint_info = self.saved
        pol.checkpoint = info
        return pol

    __call__ = policy


def from_checkpoint(path, *, task: str | None = None, device: str = "cpu") -> LoadedCheckpoint:
    """Load any method's checkpoint (a directory or a file in it, or its already read :class:`CheckpointInfo`):
    read its info, refuse it with :class:`TaskMismatch` when ``task`` is given and the checkpoint cannot drive
    it (before any weights are read), then load the weights on ``device`` with the loader its method names
    (DefWAM: ``defwam.model.load_checkpoint``; baselines: ``defwam.baselines.checkpoint.load_baseline_checkpoint``).
    ``.policy(robot, cfg)`` makes policies."""
    info = path if isinstance(path, CheckpointInfo) else CheckpointInfo.load(path)
    if task is not None:
        info.check_task(task)
    model, saved = info.spec.load(info.path, device=device)
    return LoadedCheckpoint(info, model, str(device), saved)


def stamp_method(checkpoint_dir, method: str) -> bool:
    """Write ``method`` into a DefWAM checkpoint's config.json (atomic replace); False when no checkpoint."""
    get_method(method)  # UnknownMethod naming the registered ones
    p = Path(checkpoint_dir) / "config.json"
    if not p.is_file():
        return False
    raw = read_json(p)
    raw["method"] = method
    atomic_write_json(p, raw)
    return True
