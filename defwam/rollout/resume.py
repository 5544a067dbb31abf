"""Resumable rollouts: the closed loop's state saved every few steps and continued later.

The loop (:func:`defwam.rollout.loop.run_rollout` / ``run_rollouts``) takes a :class:`Checkpointer`: after an
env step it may capture the **loop state** — the step counter and clocks, every environment's
:class:`~defwam.rollout.loop.EnvBuffer` (the record so far), the env's dynamic state (``Env.loop_state``: the
joints, grasp command, collider poses and every simulator array) and the policy's (``loop_state()`` of
:class:`~defwam.policy.DefWAMPolicy` / the diffusion baselines: random generators, history frames, current plan,
plan step) — and hand it to ``save``. Passing that state back as ``resume=`` continues the loop from that step:
the env is reset with the same seed / scene (which rebuilds the static parts: obstacles, their points) and
then overwritten with the saved dynamic state, the policy is reset with the same goal and overwritten likewise.
On a deterministic device (the CPU simulator and model) a resumed rollout is bit-for-bit the uninterrupted
one (frames, actions, plans, final metrics); only wall-clock timings differ.

A policy or env without ``loop_state`` cannot be checkpointed: the checkpointer then stays off (its
``disabled`` says why) and a caller re-runs the rollout from the start instead.

On disk (:func:`save_state` / :func:`load_state`) a state is one ``.npz`` (no pickle: loaded with
``allow_pickle=False``): every array is an entry, the structure a strict-JSON tree in ``__tree__`` whose tagged
nodes name them (``{"__nd__": key}`` an array, ``{"__np__": key}`` a numpy scalar, ``{"__pt__": key}`` a torch
tensor, ``{"__tuple__": [...]}``, ``{"__float__": "nan"}``, ``{"__obs__": {...}}`` an Observation). Anything
else is refused (:class:`NotResumable`).

``stop``: a callable the checkpointer asks after every step; when it answers True (a server shutting down) the
state is saved at once and :class:`Suspended` is raised, so the next run continues exactly there.
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import fields
from pathlib import Path
from typing import Callable

import numpy as np

from defwam.io import atomic_write_bytes
from defwam.sim.types import Observation

__all__ = ["Checkpointer", "Suspended", "NotResumable", "encode", "decode", "save_state", "load_state",
           "dumps_state", "loads_state", "FORMAT", "VERSION"]

FORMAT = "defwam-loop-state"
VERSION = 1


class NotResumable(ValueError):
    """The loop state cannot be captured, written or restored (an object it cannot store, a state of another
    rollout, a damaged file)."""


class Suspended(Exception):
    """The loop stopped at ``step`` because ``Checkpointer.stop()`` asked it to; ``saved`` is True when its state
    was saved there (else the last periodic checkpoint, if any, is where it continues)."""

    def __init__(self, step: int, saved: bool) -> None:
        super().__init__(f"rollout suspended at step {step} ({'state saved' if saved else 'no state saved'})")
        self.step, self.saved = int(step), bool(saved)


class Checkpointer:
    """When the loop saves its state, and where it goes.

    save: ``save(state)`` stores a loop state (e.g. ``lambda s: save_state(path, s)``); it may raise OSError (a
        full disk): the rollout goes on, ``errors`` counts it.
    every: save after at least this many env steps since the last save...
    max_overhead: ...and, when saving costs more, after as many steps as keep it under this fraction of the
        loop's time (the record so far grows, so late saves cost more).
    stop: asked after every step; True: save now and raise :class:`Suspended`.
    """

    def __init__(self, save: Callable[[dict], None], every: int = 10, max_overhead: float = 0.1,
                 stop: Callable[[], bool] | None = None) -> None:
        if int(every) < 1:
            raise ValueError(f"Checkpointer.every must be >= 1, got {every}")
        self.save_fn, self.every, self.max_overhead, self.stop = save, int(every), float(max_overhead), stop
        self.interval = self.every
        self.last_step = 0
        self.saved_step: int | None = None
        self.saves = 0
        self.errors = 0
        self.disabled: str | None = None
        self._t_last = time.perf_counter()

    def start(self, step: int) -> None:
        """The loop starts (or resumes) at ``step``."""
        self.last_step = int(step)
        self._t_last = time.perf_counter()

    def after_step(self, step: int, capture: Callable[[], dict]) -> None:
        """Called by the loop after env step ``step`` (1-based count of steps done) while it is not finished."""
        stopping = bool(self.stop is not None and self.stop())
        saved = False
        if self.disabled is None and (stopping or step - self.last_step >= self.interval):
            saved = self._save(step, capture)
        if stopping:
            raise Suspended(step, saved)

    def _save(self, step: int, capture: Callable[[], dict]) -> bool:
        t0 = time.perf_counter()
        per_step = (t0 - self._t_last) / max(step - self.last_step, 1)
        try:
            state = capture()
        except NotResumable as exc:
            self.disabled = str(exc)
            return False
        try:
            self.save_fn(state)
        except OSError:
            self.errors += 1
            self.last_step, self._t_last = step, time.perf_counter()
            return False
        cost = time.perf_counter() - t0
        self.saves += 1
        self.saved_step = step
        self.last_step, self._t_last = step, time.perf_counter()
        if per_step > 0 and self.max_overhead > 0:
            self.interval = max(self.every, int(math.ceil(cost / (self.max_overhead * per_step))))
        return True


# ---------------------------------------------------------------------------------------------- codec
def encode(obj, arrays: dict[str, np.ndarray]):
    """``obj`` as a strict-JSON tree; arrays go into ``arrays`` (see the module docstring). NotResumable for
    anything else."""
    import torch

    def put(a: np.ndarray) -> str:
        if a.dtype.hasobject:
            raise NotResumable("an object array cannot be stored in a loop state")
        k = f"a{len(arrays)}"
        arrays[k] = a
        return k

    def enc(x):
        if isinstance(x, np.ndarray):
            return {"__nd__": put(np.ascontiguousarray(x))}
        if isinstance(x, np.generic):
            return {"__np__": put(np.asarray(x))}
        if isinstance(x, torch.Tensor):
            return {"__pt__": put(x.detach().cpu().contiguous().numpy().copy())}
        if x is None or isinstance(x, (bool, int, str)):
            return x
        if isinstance(x, float):
            return x if math.isfinite(x) else {"__float__": repr(x)}
        if isinstance(x, tuple):
            return {"__tuple__": [enc(v) for v in x]}
        if isinstance(x, list):
            return [enc(v) for v in x]
        if isinstance(x, dict):
            out = {}
            for k, v in x.items():
                if not isinstance(k, str) or k.startswith("__"):
                    raise NotResumable(f"a loop state's dict keys must be strings not starting with '__', got {k!r}")
                out[k] = enc(v)
            return out
        if isinstance(x, Observation):
            return {"__obs__": {f.name: enc(getattr(x, f.name)) for f in fields(x)}}
        raise NotResumable(f"a {type(x).__name__} cannot be stored in a loop state")

    return enc(obj)


def decode(tree, arrays) -> object:
    """The object :func:`encode` gave ``tree`` for (arrays by key from ``arrays``)."""
    import torch

    def arr(k):
        if not isinstance(k, str) or k not in arrays:
            raise NotResumable(f"loop state: missing array {k!r}")
        return arrays[k]

    def dec(x):
        if isinstance(x, list):
            return [dec(v) for v in x]
        if isinstance(x, dict):
            if len(x) == 1:
                (tag, v), = x.items()
                if tag == "__nd__":
                    return np.array(arr(v))
                if tag == "__np__":
                    return arr(v)[()]
                if tag == "__pt__":
                    return torch.from_numpy(np.array(arr(v)))
                if tag == "__tuple__":
                    return tuple(dec(i) for i in v)
                if tag == "__float__":
                    if v not in ("nan", "inf", "-inf"):
                        raise NotResumable(f"loop state: bad float {v!r}")
                    return float(v)
                if tag == "__obs__":
                    return Observation(**{k: dec(i) for k, i in v.items()})
            if any(k.startswith("__") for k in x):
                raise NotResumable(f"loop state: unknown tag in {sorted(x)[:3]}")
            return {k: dec(v) for k, v in x.items()}
        return x

    return dec(tree)


def dumps_state(state: dict) -> bytes:
    """A loop state as the bytes of its ``.npz`` (uncompressed: it is rewritten often and read once)."""
    arrays: dict[str, np.ndarray] = {}
    tree = encode({"format": FORMAT, "version": VERSION, "state": state}, arrays)
    arrays["__tree__"] = np.frombuffer(json.dumps(tree, allow_nan=False).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def loads_state(data: bytes) -> dict:
    """The loop state in ``data`` (bytes of :func:`dumps_state`); NotResumable when it is not one."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        tree = json.loads(arrays.pop("__tree__").tobytes())
        out = decode(tree, arrays)
    except NotResumable:
        raise
    except Exception as exc:  # truncated / foreign file
        raise NotResumable(f"loop state unreadable: {type(exc).__name__}: {exc}"[:300]) from None
    if not isinstance(out, dict) or out.get("format") != FORMAT or out.get("version") != VERSION \
            or not isinstance(out.get("state"), dict):
        raise NotResumable(f"not a {FORMAT} v{VERSION} file")
    return out["state"]


def save_state(path: str | Path, state: dict) -> Path:
    """Write a loop state atomically to ``path`` (``.npz``)."""
    return atomic_write_bytes(path, dumps_state(state))


def load_state(path: str | Path) -> dict:
    """The loop state saved at ``path`` (FileNotFoundError when there is none; NotResumable when damaged)."""
    return loads_state(Path(path).read_bytes())
