"""Reading a ``RolloutRecord``'s arrays for display: the executed frame and the imagined futures at step t.

Pure numpy over the record layout of ``defwam/policy/rollout.py``. Frame ``t`` (0..T) is the state after t env
steps; the imagination shown at frame t is that of the plan that chose action t (``pred_index[t]``), so the
futures start where the robot is at frame t. The imagination depth index ``f`` runs over the D*H imagined
frames of one sample (depth ``f // H``, horizon step ``f % H + 1``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Futures:
    """Imagined futures at one executed frame and one imagination frame.

    scene: (K, S, 3) imagined scene points (S = the model's scene points), metres.
    collide: (K, S) bool, per-point collision flags (all False without steering).
    robot: (K, N_r, 3) imagined robot points.
    chosen: executed sample index; fallback: every sample collided.
    num_frames: F = D*H imagination frames available; frame: the clamped index used.
    plan: index of the prediction; made_at: env step the prediction was made at.
    collision_count: (K,) colliding (point, depth, step) triples per sample (zeros without steering).
    """

    scene: np.ndarray
    collide: np.ndarray
    robot: np.ndarray
    chosen: int
    fallback: bool
    num_frames: int
    frame: int
    plan: int
    made_at: int
    collision_count: np.ndarray


def num_frames(arrays: dict) -> int:
    """Executed frames T+1."""
    return int(arrays["scene_points"].shape[0])


def frame(arrays: dict, t: int) -> dict:
    """Executed frame ``t`` (clamped): scene (N_s, 3), robot (N_r, 3), joints (dof,), distance (float)."""
    t = int(np.clip(t, 0, num_frames(arrays) - 1))
    out = {"t": t, "scene": arrays["scene_points"][t], "robot": arrays["robot_points"][t], "joints": arrays["joints"][t]}
    gd = arrays.get("goal_distance")
    out["distance"] = float(gd[t]) if gd is not None and t < len(gd) else float("nan")
    return out


def imagination_frames(arrays: dict) -> int:
    """F = D*H for steered records, H for plain ones, 0 without predictions."""
    if "imagined_scene" in arrays:
        s = arrays["imagined_scene"].shape  # (P, K, D, H, S, 3)
        return int(s[2] * s[3])
    if "pred_scene" in arrays:
        return int(arrays["pred_scene"].shape[1])
    return 0


def plan_at(arrays: dict, t: int) -> int:
    """Prediction index behind action ``t`` (the last action's plan for the final frame); -1 if none."""
    pi = arrays.get("pred_index")
    if pi is None or len(pi) == 0:
        return -1
    t = int(np.clip(t, 0, len(pi) - 1))
    p = int(pi[t])
    if p < 0:  # a settle step: show the last plan before it
        prior = pi[: t + 1][pi[: t + 1] >= 0]
        p = int(prior[-1]) if len(prior) else -1
    return p


def futures(arrays: dict, t: int, f: int) -> Futures | None:
    """The imagined futures at executed frame ``t`` and imagination frame ``f`` (clamped); None if none."""
    p = plan_at(arrays, t)
    F = imagination_frames(arrays)
    if p < 0 or F == 0:
        return None
    f = int(np.clip(f, 0, F - 1))
    made_at = int(arrays["pred_t"][p]) if "pred_t" in arrays else -1
    if "imagined_scene" in arrays:
        im_s = arrays["imagined_scene"][p]  # (K, D, H, S, 3)
        H = im_s.shape[2]
        d, h = divmod(f, H)
        scene = np.asarray(im_s[:, d, h], dtype=np.float32)
        robot = np.asarray(arrays["imagined_robot"][p][:, d, h], dtype=np.float32)
        sc = arrays.get("scene_collision")
        collide = np.asarray(sc[p][:, d, h], bool) if sc is not None else np.zeros(scene.shape[:2], bool)
        chosen = int(arrays["steer_chosen"][p])
        fallback = bool(arrays["steer_fallback"][p])
        cc = np.asarray(arrays["steer_collision_count"][p]) if "steer_collision_count" in arrays else np.zeros(len(scene), np.int64)
        return Futures(scene, collide, robot, chosen, fallback, F, f, p, made_at, cc)
    scene = np.asarray(arrays["pred_scene"][p][f], dtype=np.float32)[None]
    robot = np.asarray(arrays["pred_robot"][p][f], dtype=np.float32)[None]
    return Futures(scene, np.zeros(scene.shape[:2], bool), robot, 0, False, F, f, p, made_at, np.zeros(1, np.int64))


def preview_futures(info: dict, f: int) -> Futures:
    """Futures from a one-shot steering preview (``SteeringResult.info``: (K, D, H, ...) arrays)."""
    im_s = np.asarray(info["imagined_scene"])
    K, D, H = im_s.shape[:3]
    F = D * H
    f = int(np.clip(f, 0, F - 1))
    d, h = divmod(f, H)
    return Futures(
        scene=im_s[:, d, h].astype(np.float32),
        collide=np.asarray(info["scene_collision"])[:, d, h].astype(bool),
        robot=np.asarray(info["imagined_robot"])[:, d, h].astype(np.float32),
        chosen=int(info["chosen"]), fallback=bool(info["fallback"]), num_frames=F, frame=f, plan=0, made_at=0,
        collision_count=np.asarray(info.get("collision_count", np.zeros(K, np.int64))),
    )
