"""What a session can be made of: tasks, goal presets, the workspace, goal validation and checkpoints (resolved
by name, refused for another task, summarised for the inspector). A part of :class:`app.service.Service`
(uses its ``backend`` and ``checkpoint_dir``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from app import goal_edit
from app.service.errors import ServiceError
from defwam.tasks import get_task, presets, task_names


def _task(name: str):
    """The registered task ``name`` (``defwam.tasks``), else :class:`ServiceError` listing the names."""
    try:
        return get_task(name)
    except ValueError as exc:
        raise ServiceError(str(exc)) from None


class Catalog:
    """Tasks, presets, goal validation and checkpoints (mixed into :class:`app.service.Service`)."""

    def tasks(self) -> list[dict]:
        """Per task: name, particle count, robot kind, preset names, checkpoints."""
        out = []
        for t in task_names():
            info = self.backend.task_info(t)
            out.append(dict(info, name=t, presets=get_task(t).preset_names(), checkpoints=self.checkpoints(t)))
        return out

    def task_info(self, task: str) -> dict:
        """Facts about ``task``: ``num_particles``, ``robot`` kind, ``particle_radius`` (m), ``preset_kwargs``."""
        return self.backend.task_info(_task(task).name)

    def checkpoints(self, task: str | None = None) -> list[dict]:
        """Checkpoints under the checkpoint dir (newest first), optionally only those for ``task``."""
        return self.backend.list_checkpoints(self.checkpoint_dir, task)

    def resolve_checkpoint(self, task: str, name: str | None) -> Path:
        """The checkpoint directory for ``name`` (validated), or the default one for ``task``.

        A named checkpoint must be a checkpoint directory (config.json + model.safetensors) whose
        ``CheckpointInfo`` accepts ``task`` (``accepts_task``: its own task, a rope checkpoint on rope-hang, or
        a checkpoint that names no task and so cannot be checked). Anything else is refused (:class:`ServiceError`)."""
        if name:
            if not _safe_name(name):
                raise ServiceError(f"invalid checkpoint name {name!r}")
            p = (self.checkpoint_dir / name).resolve()
            if not p.is_relative_to(self.checkpoint_dir.resolve()) or not p.is_dir():
                raise ServiceError(f"checkpoint {name!r} not found in {self.checkpoint_dir}")
            try:
                info = self.backend.checkpoint_info(p)
            except FileNotFoundError:
                raise ServiceError(f"checkpoint {name!r} is not a checkpoint (needs config.json and model.safetensors)") from None
            except ValueError as exc:
                raise ServiceError(f"checkpoint {name!r}: config.json cannot be read ({exc})"[:500]) from None
            if not info.accepts_task(task):
                raise ServiceError(f"checkpoint {name!r} was trained for task {info.task!r} and cannot drive a "
                                   f"{task!r} session; choose one of {[c['name'] for c in self.checkpoints(task)]}")
            return p
        cks = self.checkpoints(task)
        if not cks:
            raise ServiceError(f"no checkpoint for task {task!r} in {self.checkpoint_dir}")
        return Path(cks[0]["path"])

    def _check_predicts_scene(self, path: Path, what: str) -> None:
        method = self.backend.checkpoint_info(path).spec
        try:
            method.require_scene(what, prefix=f"checkpoint {path.name!r}: ")
        except ValueError as exc:  # the method predicts no scene (the refusal is worded by the method registry)
            raise ServiceError(str(exc)) from None

    def preset(self, task: str, name: str, obstacles: list[dict] | None = None, **kw) -> np.ndarray:
        """Preset goal ``name`` for ``task`` with the task's particle count ``(N_s, 3)`` (``obstacles``: the
        session's, needed by rope-hang's ``hang``)."""
        t = _task(task)
        info = self.backend.task_info(task)
        kwargs = dict(info.get("preset_kwargs", {}), **kw)
        if name == "hang":
            kwargs = {k: v for k, v in kwargs.items() if k in ("rope_length", "bead_radius", "box")}
        try:
            return t.make_preset(name, info["num_particles"], obstacles=obstacles, **kwargs)
        except ValueError as exc:
            raise ServiceError(str(exc)) from None

    def workspace(self) -> np.ndarray:
        return presets.workspace()

    def validate_goal(self, task: str, points) -> np.ndarray:
        """Check goal points for ``task``: shape, finite, count == particle count, inside the workspace."""
        n = self.backend.task_info(task)["num_particles"]
        try:
            return goal_edit.validate_points(points, expected_n=n, box=self.workspace())
        except goal_edit.GoalError as exc:
            raise ServiceError(str(exc)) from None

    def checkpoint_card(self, task: str, name: str | None = None) -> dict | None:
        """What the inspector shows next to a checkpoint's name: ``{name, task, method, label, step, val, best_val,
        eval}`` from its ``CheckpointInfo`` (training step, validation losses from config.json; eval numbers,
        e.g. ``{"success_rate": ..., "l2": ...}``, from an ``eval.json`` shipped beside it); None if there is no
        such checkpoint."""
        cks = self.checkpoints(task)
        ck = cks[0] if (name in (None, "", "newest") and cks) else next((c for c in cks if c["name"] == name), None)
        if ck is None:
            return None
        try:
            info = self.backend.checkpoint_info(Path(ck["path"]))
        except (OSError, ValueError):
            return None

        def finite(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        out = {"name": ck["name"], "task": info.task, "method": info.method, "label": info.label, "step": info.step,
               "val": {k: v for k, v in info.val.items() if finite(v)} or None,
               "best_val": info.best_val if info.best_val is not None and math.isfinite(info.best_val) else None,
               "eval": {k: v for k, v in info.eval.items() if isinstance(v, (int, float, str, bool))} or None}
        return out


def _safe_name(name: str) -> bool:
    import re

    return bool(re.match(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}(/[A-Za-z0-9][A-Za-z0-9._-]{0,127})?$", name)) and ".." not in name
