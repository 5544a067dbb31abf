"""``scene_config``: the start-scene settings ``Env.reset(seed, scene_config)`` takes, declared once (the spec).

A world accepts some of these keys (``World.scene_keys``); what each key means, its JSON schema and its check
live here, once (:data:`KEYS`), beside the vocabularies the scene samplers draw from:

- ``shape`` (rope worlds): a rope start shape, one of :data:`START_SHAPES` or ``"random"``
- ``center`` (rope worlds): ``[x, y]`` centre of the rope's bounding box, metres, inside the workspace
- ``yaw`` (rope worlds): rotation of the rope shape about z, radians, within +-:data:`ANGLE_LIMIT`
- ``stand`` (the rope world with a stand): any of ``position [x, y]`` (in the workspace), ``height`` and
  ``peg_length`` (metres, in :data:`STAND_RANGES`), ``peg_yaw`` (radians)
- ``pile`` (the sand world): a sand start pile, one of :data:`START_PILES` or ``"random"``
- ``particles`` (every world): explicit start particles ``(N_s, 3)`` metres
- ``q`` (every world): start joint positions ``(dof,)``

:func:`validate` is the one check. ``Env.reset`` runs it (``strict=False``: a library caller may replay
recorded starts, so particles may lie anywhere finite, ``(E, N_s, 3)`` / ``(E, dof)`` per environment, and
joints are clipped to their limits by the Env); ``defwam.tasks.Task.validate_scene_config`` runs it strict for
outside input (REST, UI: one environment's ``(N_s, 3)`` particles inside the world's particle box, joints
inside their limits). :func:`schema` is the JSON schema ``Task.scene_schema()`` hands the REST API. The
samplers in :mod:`defwam.sim.scenes` trust what :func:`validate` returned. numpy only (cheap to import).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["START_SHAPES", "START_PILES", "RANDOM", "STAND_KEYS", "STAND_RANGES", "ANGLE_LIMIT", "SCENE_MARGIN",
           "KEYS", "SceneConfigError", "SceneLimits", "validate", "schema", "key_doc"]

START_SHAPES = ("straight", "bent", "coiled")
"""Rope start shapes (``defwam.sim.scenes.rope_shape_2d``; ``"random"`` draws them 0.3 / 0.45 / 0.25). Not the
goal shapes: those are the tasks' goal presets (``defwam.tasks.presets.ROPE_GOAL_SHAPES``)."""
START_PILES = ("mound", "ridge", "spread")
"""Sand start piles (``defwam.sim.scenes.pile_heightfield``; ``"random"`` draws them 0.4 / 0.35 / 0.25)."""
RANDOM = "random"
"""The value of ``shape`` / ``pile`` that draws one from the seed (the default)."""
STAND_KEYS = ("position", "height", "peg_yaw", "peg_length")
"""Keys of ``scene_config["stand"]`` (``defwam.sim.scenes.make_stand``)."""
STAND_RANGES = {"height": (0.05, 0.35), "peg_length": (0.03, 0.2)}
"""Allowed ``[lo, hi]`` of the stand's lengths, metres: post top height, peg length."""
ANGLE_LIMIT = 100.0
"""Largest ``|yaw|`` / ``|peg_yaw|`` accepted, radians (any angle is meant modulo 2 pi; this only refuses junk)."""
SCENE_MARGIN = 0.1
"""How far (m, in x and y) rope particles set by ``scene_config`` (explicit ``particles``, or a rope placed by
``center`` / ``yaw``) may lie beyond the workspace: the rope (0.5 m) is longer than the workspace is deep
(0.4 m), so even the simulator's own centred straight rope pokes out 0.05 m on both sides."""


class SceneConfigError(ValueError):
    """A ``scene_config`` the simulator cannot use; the message names the key and the value (HTTP 422)."""


_NUM = {"type": "number"}
_XY = {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}
_ANGLE = {"type": "number", "minimum": -ANGLE_LIMIT, "maximum": ANGLE_LIMIT}


def _range(key: str) -> dict:
    lo, hi = STAND_RANGES[key]
    return {"type": "number", "minimum": lo, "maximum": hi}


KEYS: dict[str, tuple[dict, str]] = {
    "shape": ({"enum": [*START_SHAPES, RANDOM]}, f"rope start shape: {' | '.join(START_SHAPES)} | {RANDOM} (default)"),
    "center": (_XY, "[x, y] m: centre of the rope's bounding box, inside the workspace (default random)"),
    "yaw": (_ANGLE, "rad: rotation of the rope shape about z (default random)"),
    "pile": ({"enum": [*START_PILES, RANDOM]}, f"sand start pile: {' | '.join(START_PILES)} | {RANDOM} (default)"),
    "stand": ({"type": "object", "additionalProperties": False, "properties": {
        "position": _XY, "height": _range("height"), "peg_yaw": _ANGLE, "peg_length": _range("peg_length")}},
        "the stand: position [x, y] (m, in the workspace), height (post top, m), peg_yaw (rad), peg_length (m)"),
    "particles": ({"type": "array", "items": {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}},
                  "(N_s, 3) m explicit start particles, N_s the task's particle count"),
    "q": ({"type": "array", "items": _NUM}, "(dof,) start joint positions inside the joint limits"),
}
"""Every ``scene_config`` key: (JSON schema of its value, one line saying what it is)."""


@dataclass(frozen=True)
class SceneLimits:
    """What one world's ``scene_config`` is checked against (``World.scene_limits(cfg)``).

    keys: the keys the world accepts.
    num_particles: N_s, the particle count explicit ``particles`` must have.
    workspace: ``(2, 3)`` [[lo], [hi]] metres: where ``center`` and ``stand.position`` lie (x, y).
    particle_box: ``(2, 3)`` [[lo], [hi]] metres: where strict explicit ``particles`` lie.
    particle_region: ``particle_box`` in words, for messages ("the sand tray").
    """

    keys: tuple[str, ...]
    num_particles: int
    workspace: tuple
    particle_box: tuple
    particle_region: str = "the workspace"


def schema(keys) -> dict:
    """JSON schema of a ``scene_config`` holding any of ``keys`` (an object; other keys refused)."""
    return {"type": "object", "additionalProperties": False,
            "properties": {k: {**KEYS[k][0], "description": KEYS[k][1]} for k in keys}}


def key_doc(key: str) -> str:
    """One line saying what ``key`` is."""
    return KEYS[key][1]


def validate(sc, limits: SceneLimits, *, joint_limits=None, num_envs: int = 1, strict: bool = True,
             label: str = "") -> dict:
    """Check ``sc`` (a ``scene_config`` dict or None) against ``limits``; return it normalised: names as str,
    numbers as float, ``center`` / ``stand.position`` as lists of float, ``particles`` / ``q`` as float64 arrays
    of the shapes given. Raises :class:`SceneConfigError` naming the key and the value.

    joint_limits: ``(lower (dof,), upper (dof,))`` or a callable returning them (called only when ``q`` is set).
    num_envs / strict: see the module docstring (strict: one environment's particles inside
    ``limits.particle_box`` and joints inside their limits; not strict: ``(num_envs, ...)`` accepted too,
    particles anywhere finite, joints unchecked against the limits).
    label: the task name, for the unknown-key message.
    """
    if sc is None:
        return {}
    if not isinstance(sc, dict):
        raise SceneConfigError(f"scene_config must be an object, got {type(sc).__name__}")
    unknown = sorted(set(sc) - set(limits.keys), key=str)
    if unknown:
        where = f" for task {label!r}" if label else ""
        raise SceneConfigError(f"scene_config: unknown keys {unknown[:10]}{where}; known: {sorted(limits.keys)}"[:500])
    ws = np.asarray(limits.workspace, dtype=np.float64)
    out: dict = {}
    for key, v in sc.items():
        if key == "shape" or key == "pile":
            allowed = [*(START_SHAPES if key == "shape" else START_PILES), RANDOM]
            if not isinstance(v, str) or v not in allowed:
                raise SceneConfigError(f"scene_config['{key}'] must be one of {allowed}, got {v!r}"[:300])
            out[key] = v
        elif key == "center":
            out[key] = _inside("center", _vec("center", v, 2), ws)
        elif key == "yaw":
            out[key] = _angle("scene_config['yaw']", "yaw", v)
        elif key == "stand":
            out[key] = _stand(v, ws)
        elif key == "particles":
            out[key] = _particles(v, limits, num_envs, strict)
        elif key == "q":
            out[key] = _joints(v, joint_limits, num_envs, strict)
    return out


# ---------------------------------------------------------------------------------------------- checks
def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _finite(key: str, v) -> float:
    if not _is_number(v) or not math.isfinite(float(v)):
        raise SceneConfigError(f"scene_config['{key}'] must be a finite number, got {v!r}"[:300])
    return float(v)


def _vec(key: str, v, n: int) -> list[float]:
    if not isinstance(v, (list, tuple, np.ndarray)) or np.ndim(v) != 1 or len(v) != n:
        raise SceneConfigError(f"scene_config['{key}'] must be a list of {n} numbers, got {v!r}"[:300])
    return [_finite(f"{key}[{i}]", x) for i, x in enumerate(v)]


def _inside(key: str, xy: list[float], ws: np.ndarray) -> list[float]:
    for i, axis in enumerate("xyz"[: len(xy)]):
        if not (ws[0, i] <= xy[i] <= ws[1, i]):
            raise SceneConfigError(f"scene_config['{key}']: {axis}={xy[i]:g} m is outside the workspace "
                                   f"[{ws[0, i]:g}, {ws[1, i]:g}] m")
    return xy


def _angle(where: str, key: str, v) -> float:
    a = _finite(key, v)
    if abs(a) > ANGLE_LIMIT:
        raise SceneConfigError(f"{where}={a:g} must be within [-{ANGLE_LIMIT:g}, {ANGLE_LIMIT:g}] rad")
    return a


def _stand(v, ws: np.ndarray) -> dict:
    if not isinstance(v, dict):
        raise SceneConfigError(f"scene_config['stand'] must be an object with any of {', '.join(STAND_KEYS)}, got {v!r}"[:300])
    unknown = sorted(set(v) - set(STAND_KEYS), key=str)
    if unknown:
        raise SceneConfigError(f"scene_config['stand']: unknown keys {unknown[:10]}; known: {list(STAND_KEYS)}"[:300])
    out: dict = {}
    for k, x in v.items():
        if k == "position":
            out[k] = _inside("stand.position", _vec("stand.position", x, 2), ws)
        elif k == "peg_yaw":
            out[k] = _angle("scene_config['stand']['peg_yaw']", "stand.peg_yaw", x)
        else:
            f = _finite(f"stand.{k}", x)
            lo, hi = STAND_RANGES[k]
            if not (lo <= f <= hi):
                raise SceneConfigError(f"scene_config['stand']['{k}']={f:g} must be in [{lo:g}, {hi:g}] m")
            out[k] = f
    return out


def _particles(v, limits: SceneLimits, num_envs: int, strict: bool) -> np.ndarray:
    where, n = "scene_config['particles']", int(limits.num_particles)
    if not isinstance(v, (list, tuple, np.ndarray)):
        raise SceneConfigError(f"{where} must be a list of [x, y, z] points, got {type(v).__name__}")
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SceneConfigError(f"{where}: points must be [x, y, z] numbers, got {exc}"[:300]) from None
    shapes = [(n, 3)] if strict else [(n, 3), (int(num_envs), n, 3)]
    if arr.shape not in shapes:
        if (arr.ndim == 2 and arr.shape[1] == 3) or (strict and len(arr) != n):
            raise SceneConfigError(f"{where}: expected {n} points (the task's particle count), got {len(arr)}")
        raise SceneConfigError(f"{where}: points must have shape {' or '.join(map(str, shapes))}, got {tuple(arr.shape)}")
    flat = arr.reshape(-1, 3)
    bad = ~np.isfinite(flat).all(axis=1)
    if bad.any():
        raise SceneConfigError(f"{where}: {int(bad.sum())} point(s) contain NaN or inf (first at index {int(np.argmax(bad))})")
    if strict:
        box = np.asarray(limits.particle_box, dtype=np.float64)
        out = ((flat < box[0]) | (flat > box[1])).any(axis=1)
        if out.any():
            i = int(np.argmax(out))
            raise SceneConfigError(
                f"{where}: {int(out.sum())} point(s) outside {limits.particle_region} x[{box[0, 0]:.2f},{box[1, 0]:.2f}] "
                f"y[{box[0, 1]:.2f},{box[1, 1]:.2f}] z[{box[0, 2]:.2f},{box[1, 2]:.2f}] m, e.g. index {i} at "
                f"{np.round(flat[i], 3).tolist()}")
    return arr


def _joints(v, joint_limits, num_envs: int, strict: bool) -> np.ndarray:
    lo, hi = joint_limits() if callable(joint_limits) else joint_limits
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    dof = len(lo)
    if strict:
        q = np.asarray(_vec("q", v, dof), np.float64)
        for i, x in enumerate(q):
            if not (lo[i] - 1e-6 <= x <= hi[i] + 1e-6):
                raise SceneConfigError(f"scene_config['q'][{i}]={x:g} is outside the joint limits [{lo[i]:.4g}, {hi[i]:.4g}]")
        return q
    try:
        q = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        q = np.zeros(0)
    if q.shape not in ((dof,), (int(num_envs), dof)) or not np.isfinite(q).all():
        raise SceneConfigError(f"scene_config['q']: expected finite ({dof},) or ({num_envs}, {dof}) joint positions, "
                               f"got {v!r}"[:300])
    return q
