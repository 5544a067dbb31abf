"""The method registry: one identity per method a checkpoint can name.

A :class:`Method` says what the method is called (``name``, as config.json's ``method`` field; ``label``, as in
the paper), how its checkpoint loads and which policy it makes (``loader``, ``policy``, ``config``:
``"module:attribute"`` references resolved on use, so this module imports nothing heavy), whether it predicts
the scene (``predicts_scene``: steering and previews of imagined futures work only then; :meth:`Method.require_scene`
is the one refusal), its rollout defaults (``execute_steps``, ``partial``) and how ``defwam train --method`` trains
it (``trainer``, ``train_flags``, ``train_arguments``: its own flags; ``training``: its plan for campaigns).

====================  ================  ==============================  ===================================
name                  label             registered by                   policy
====================  ================  ==============================  ===================================
``defwam``            DefWAM            this module                     ``defwam.policy.policy.DefWAMPolicy``
``defwam-grip``       DefWAM-grip       this module                     ``defwam.policy.policy.DefWAMPolicy``
``defwam-partial``    DefWAM-partial    this module                     ``defwam.policy.policy.DefWAMPolicy``
``gc-dp3``            GC-DP3            ``defwam.baselines`` (import)   ``defwam.baselines.policy.DiffusionPolicy``
``sculptdiff``        SculptDiff        ``defwam.baselines`` (import)   ``defwam.baselines.policy.DiffusionPolicy``
====================  ================  ==============================  ===================================

The baselines sit above this package, so they register themselves when ``defwam.baselines`` is imported; the
registry imports the packages named in :data:`PROVIDERS` in one place (:func:`_load_providers`), the first time
a method is looked up or listed, never at import: ``import defwam.policy`` imports no baseline.
"""

from __future__ import annotations

import importlib
import threading
from dataclasses import dataclass

__all__ = ["Method", "UnknownMethod", "PROVIDERS", "register_method", "get_method", "all_methods", "method_names"]

PROVIDERS = ("defwam.baselines",)
"""Packages that register methods on import (looked up lazily, see :func:`_load_providers`)."""


class UnknownMethod(ValueError):
    """No method is registered under this name (the message lists the registered ones)."""


def _resolve(ref: str):
    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)


@dataclass(frozen=True)
class Method:
    """One method: its names, how its checkpoint loads into a policy, what it can do and its defaults.

    name: the checkpoint's ``method`` field and the ``--method`` choice (e.g. "gc-dp3").
    label: display name as in the paper (e.g. "GC-DP3").
    predicts_scene: the policy predicts scene flow: steering and previews of imagined futures work.
    config: ``"module:Class"`` of the policy's config (a ``defwam.config.Config``).
    policy: ``"module:Class"`` of the policy, built as ``Class(model, robot, config)``.
    loader: ``"module:function"``, ``function(path, device=...) -> (model, saved config.json dict)``.
    execute_steps: plan steps executed per prediction when neither the caller nor the checkpoint says.
    partial: trained on camera-visible points: ``defwam train`` needs play data with visibility and a rollout
        / evaluation of its checkpoints uses partial views unless told otherwise.
    trainer: ``"module:function"`` that ``defwam train --method NAME`` hands its args to (returns the exit
        code); None: ``defwam train``'s own DefWAM loop.
    train_arguments: ``"module:function"`` adding the method's own ``defwam train`` flags to a parser (an
        argparse-only module, so building the parser stays fast); methods sharing one are added once.
    training: ``"module:attribute"`` of the method's training plan (``defwam.train.plans``: recipe dicts -> model
        and train configs -> the one loop), what ``defwam campaign`` trains it with; None: no campaign.
    train_flags: boolean ``defwam train`` options the method turns on (defwam-grip: ``robot_only_loss``).
    description: one line for tables and help.
    """

    name: str
    label: str
    predicts_scene: bool
    config: str
    policy: str
    loader: str
    execute_steps: int
    partial: bool = False
    trainer: str | None = None
    train_flags: tuple[str, ...] = ()
    description: str = ""
    train_arguments: str | None = None
    training: str | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or self.name != self.name.strip().lower():
            raise ValueError(f"Method.name must be a non-empty lower-case string, got {self.name!r}")
        if not isinstance(self.label, str) or not self.label.strip():
            raise ValueError(f"Method.label must be a non-empty string, got {self.label!r}")
        optional = tuple(k for k in ("trainer", "train_arguments", "training") if getattr(self, k) is not None)
        for key in ("config", "policy", "loader") + optional:
            ref = getattr(self, key)
            if not isinstance(ref, str) or ref.count(":") != 1 or not all(ref.split(":")):
                raise ValueError(f"Method.{key} must be a 'module:attribute' reference, got {ref!r}")
        if isinstance(self.execute_steps, bool) or not isinstance(self.execute_steps, int) or self.execute_steps < 1:
            raise ValueError(f"Method.execute_steps must be an integer >= 1, got {self.execute_steps!r}")
        object.__setattr__(self, "train_flags", tuple(self.train_flags))

    # ------------------------------------------------------------------ what it is made of
    def config_class(self):
        """The policy's config class (imports its module)."""
        return _resolve(self.config)

    def policy_class(self):
        """The policy class (imports its module)."""
        return _resolve(self.policy)

    def load(self, path, device: str = "cpu"):
        """``(model, saved config.json dict)`` of a checkpoint of this method (imports the loader)."""
        return _resolve(self.loader)(path, device=device)

    def train(self, args):
        """``defwam train --method NAME``'s hand-over: the trainer's exit code, or None when the method trains
        with ``defwam train``'s DefWAM loop (its ``train_flags`` are then set on ``args``)."""
        if self.trainer is not None:
            return _resolve(self.trainer)(args)
        for flag in self.train_flags:
            setattr(args, flag, True)
        return None

    def add_train_arguments(self, parser) -> None:
        """Add the method's own ``defwam train`` flags (``train_arguments``; none: nothing)."""
        if self.train_arguments is not None:
            _resolve(self.train_arguments)(parser)

    def training_plan(self):
        """The method's training plan (``training``, imports its module); ValueError when it has none."""
        if self.training is None:
            raise ValueError(f"{self.label} has no training plan (Method.training)")
        return _resolve(self.training)

    # ------------------------------------------------------------------ questions
    def default_execute_steps(self, checkpoint_steps: int | None = None) -> int:
        """Plan steps per prediction when the caller gives none: the checkpoint's (``policy.execute_steps``,
        what it was tuned for), else the method's."""
        return int(checkpoint_steps) if checkpoint_steps else self.execute_steps

    def require_scene(self, what: str = "steering", prefix: str = "") -> None:
        """Refuse ``what`` (steering, a preview of imagined futures) for a method that predicts no scene: the one
        place this refusal is worded. ValueError ``"<prefix><label> predicts no scene flow; <what> needs a DefWAM
        checkpoint"``."""
        if not self.predicts_scene:
            raise ValueError(f"{prefix}{self.label} predicts no scene flow; {what} needs a DefWAM checkpoint")


# ---------------------------------------------------------------------- the registry
_REGISTRY: dict[str, Method] = {}
_LOCK = threading.RLock()
_providers_loaded = False


def register_method(method: Method) -> Method:
    """Add ``method`` (at import of the module that defines it). Registering an equal method again is a no-op
    (a re-imported module); another method under a taken name is refused."""
    if not isinstance(method, Method):
        raise TypeError(f"register_method needs a Method, got {type(method).__name__}")
    with _LOCK:
        old = _REGISTRY.get(method.name)
        if old is not None and old != method:
            raise ValueError(f"method {method.name!r} is already registered (as {old.label})")
        labels = {m.label: m.name for m in _REGISTRY.values()}
        if labels.get(method.label, method.name) != method.name:
            raise ValueError(f"label {method.label!r} is already {labels[method.label]!r}'s")
        _REGISTRY[method.name] = method
    return method


def _load_providers() -> None:
    """Import the packages in :data:`PROVIDERS` once (they register their methods on import): the registry's one
    reach into a package above it, made on the first look-up and never at import."""
    global _providers_loaded
    if _providers_loaded:
        return
    for name in PROVIDERS:  # not under _LOCK: a provider registering from another thread's import needs it
        importlib.import_module(name)
    _providers_loaded = True


def all_methods() -> tuple[Method, ...]:
    """Every registered method, in registration order (DefWAM's first)."""
    _load_providers()
    with _LOCK:
        return tuple(_REGISTRY.values())


def method_names() -> tuple[str, ...]:
    """The registered method names (the ``--method`` choices)."""
    return tuple(m.name for m in all_methods())


def get_method(name: str) -> Method:
    """The method registered under ``name``; :class:`UnknownMethod` (a ValueError) naming the registered ones."""
    _load_providers()
    with _LOCK:
        m = _REGISTRY.get(name) if isinstance(name, str) else None
        if m is None:
            raise UnknownMethod(f"unknown method {name!r} (known: {', '.join(_REGISTRY)})")
        return m


# ---------------------------------------------------------------------- DefWAM and its ablations
_DEFWAM = dict(predicts_scene=True, config="defwam.policy.config:PolicyConfig", policy="defwam.policy.policy:DefWAMPolicy",
               loader="defwam.model:load_checkpoint", execute_steps=2, training="defwam.train.plans:DEFWAM")

register_method(Method("defwam", "DefWAM", **_DEFWAM,
                       description="DefWAM: joint robot and scene flow, optional inference-time steering"))
register_method(Method("defwam-grip", "DefWAM-grip", **_DEFWAM, train_flags=("robot_only_loss",),
                       description="DefWAM supervised on robot flow only (robot_only_loss)"))
register_method(Method("defwam-partial", "DefWAM-partial", **_DEFWAM, partial=True, train_flags=("visible_only",),
                       description="DefWAM trained and evaluated on camera-visible points"))
