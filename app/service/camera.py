"""Session cameras: the default view of a task and the validation of a camera dict (REST, UI, screenshots)."""

from __future__ import annotations

import numpy as np

from app.service.errors import ServiceError


def camera_default(task: str) -> dict:
    """Default camera for a task: position, look_at (metres), fov (degrees)."""
    return {"position": [0.9, -0.45, 0.38], "look_at": [0.5, 0.02, 0.1], "fov": 50.0}


CAMERA_MAX_M = 100.0
"""A camera farther than this from the world origin (metres, per axis) is refused: the scene spans ~1 m."""


def validate_camera(cam: dict | None, task: str) -> dict:
    """Fill defaults and check a camera dict (finite 3-vectors, position != look_at, fov in (5, 120) deg)."""
    out = camera_default(task)
    if cam:
        for k in ("position", "look_at"):
            if cam.get(k) is not None:
                v = np.asarray(cam[k], dtype=np.float64)
                if v.shape != (3,) or not np.isfinite(v).all() or np.abs(v).max() > CAMERA_MAX_M:
                    raise ServiceError(f"camera.{k} must be 3 finite numbers within {CAMERA_MAX_M:g} m of the origin, "
                                       f"got {cam[k]!r}"[:300])
                out[k] = v.tolist()
        if cam.get("fov") is not None:
            f = float(cam["fov"])
            if not (5.0 < f < 120.0):
                raise ServiceError(f"camera.fov must be in (5, 120) degrees, got {f}")
            out["fov"] = f
    if np.linalg.norm(np.subtract(out["position"], out["look_at"])) < 1e-6:
        raise ServiceError("camera.position and camera.look_at must differ")
    return out
