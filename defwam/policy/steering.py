"""Inference-time steering through imagined robot-scene futures (paper Sec. III-B).

K samples are made by perturbing the PREVIOUS robot frame of the 2-frame history with one global offset
each, ``P~_{t-1}^r = P_{t-1}^r + delta_k``, ``delta_k ~ N(0, sigma^2 I_3)``, with ``delta_0 = 0`` (sample 0
is the unperturbed prediction). The current frame and the scene history are not touched. Each sample is
rolled forward ``D`` prediction ("depth") steps on predicted points alone, all K samples (times B
environments) in ONE batched ``predict`` call per depth step, so a steering step costs exactly D forwards.

Autoregressive feedback (which predicted step becomes the next frame). At depth d the history is
``(X^d_prev, X^d_cur)`` and the predictor returns flows ``F^d_h`` (h = 1..H) relative to ``X^d_cur``; the
imagined absolute frames are ``X^d_h = X^d_cur + F^d_h`` with ``X^d_0 = X^d_cur``. The next history is the
consecutive pair at the configured ``advance`` step ``s`` (default ``s = H``)::

    (X^{d+1}_prev, X^{d+1}_cur) = (X^d_{s-1}, X^d_s)

for robot and scene points alike, so the model always sees two consecutive control-rate frames, as in
training. With ``s = 1`` this is ``(P_t, P_t + F_1)``; with the default ``s = H`` one steering step looks
``D * H`` control steps ahead. The depth-0 perturbation is part of depth 0's input only (depth 1 starts from
the predicted frames, which carry the perturbation's effect, not the offset itself).

Collision check (point space): every imagined robot point and scene point of every depth and horizon step,
``X^d_h`` for d < D and h = 1..H, is compared with the obstacle points (``collision.collision_flags``) with
separate margins for robot and scene points; per-point flags are kept.

Greedy choice: the first sample (in index order 0..K-1) whose imagined future has no colliding point is
executed; if every sample collides, the one with the fewest colliding (point, step) pairs is executed
(lowest index on ties) and ``fallback`` is set. The executed plan is the chosen sample's depth-0 prediction.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from .collision import collision_flags
from .config import SteeringConfig

__all__ = ["Predictor", "SteeringConfig", "SteeringResult", "steer", "imagine"]


@runtime_checkable
class Predictor(Protocol):
    """Anything with DefWAM's ``predict`` signature (the model, a scripted stand-in in tests).

    ``predict(robot_hist (B, 2, N_r, 3), scene_hist (B, 2, N_s, 3), goal (B, N_g, 3))`` returns
    ``(robot_flow (B, H, N_r, 3), scene_flow (B, H, N_s, 3))``: displacements in metres from the current
    (last) history frame, for steps t+1..t+H.
    """

    def predict(self, robot_hist: torch.Tensor, scene_hist: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ...


@dataclass
class SteeringResult:
    """What one steering step imagined and chose (torch tensors, leading B = environments).

    robot_flow: (B, H, N_r, 3) flow of the chosen sample at depth 0 (what gets executed), metres.
    scene_flow: (B, H, N_s, 3) likewise for the scene points.
    chosen: (B,) int64 index of the executed sample.
    fallback: (B,) bool, True where every sample collided and the least-colliding one was taken.
    deltas: (B, K, 3) offsets added to the previous robot frame (row 0 is zeros).
    imagined_robot: (B, K, D, H, N_r, 3) absolute imagined robot points X^d_h, metres.
    imagined_scene: (B, K, D, H, N_s, 3) absolute imagined scene points.
    robot_collision: (B, K, D, H, N_r) bool per-point flags (all False when robot points are not checked).
    scene_collision: (B, K, D, H, N_s) bool per-point flags.
    collision_count: (B, K) int64 number of colliding (point, depth, step) triples per sample.
    """

    robot_flow: torch.Tensor
    scene_flow: torch.Tensor
    chosen: torch.Tensor
    fallback: torch.Tensor
    deltas: torch.Tensor
    imagined_robot: torch.Tensor
    imagined_scene: torch.Tensor
    robot_collision: torch.Tensor
    scene_collision: torch.Tensor
    collision_count: torch.Tensor

    def info(self, b: int = 0) -> dict:
        """Numpy view of environment ``b`` for step info / records (keys as the field names)."""
        out = {}
        for k in ("chosen", "fallback", "deltas", "imagined_robot", "imagined_scene", "robot_collision",
                  "scene_collision", "collision_count"):
            out[k] = getattr(self, k)[b].detach().cpu().numpy()
        out["chosen"] = int(out["chosen"])
        out["fallback"] = bool(out["fallback"])
        return out


def _check_hist(name: str, x: torch.Tensor) -> None:
    if x.ndim != 4 or x.shape[1] != 2 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (B, 2, N, 3), got {tuple(x.shape)}")


@torch.no_grad()
def imagine(predictor: Predictor, robot_hist: torch.Tensor, scene_hist: torch.Tensor, goal: torch.Tensor,
            depth: int, advance: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Roll ``predictor`` forward ``depth`` steps on its own predictions (one forward per depth step).

    robot_hist: (B, 2, N_r, 3), scene_hist: (B, 2, N_s, 3), goal: (B, N_g, 3). Returns absolute imagined
    points ``(robot (B, D, H, N_r, 3), scene (B, D, H, N_s, 3))``; next history as in the module docstring.
    """
    _check_hist("robot_hist", robot_hist)
    _check_hist("scene_hist", scene_hist)
    rob_out, sc_out = [], []
    r_hist, s_hist = robot_hist, scene_hist
    for _ in range(depth):
        r_flow, s_flow = predictor.predict(r_hist, s_hist, goal)
        H = r_flow.shape[1]
        if r_flow.shape != (r_hist.shape[0], H, r_hist.shape[2], 3) or s_flow.shape != (s_hist.shape[0], H, s_hist.shape[2], 3):
            raise ValueError(f"predictor returned shapes {tuple(r_flow.shape)}, {tuple(s_flow.shape)} for inputs "
                             f"{tuple(r_hist.shape)}, {tuple(s_hist.shape)}")
        s = H if advance is None else int(advance)
        if not 1 <= s <= H:
            raise ValueError(f"advance must be in 1..H={H}, got {s}")
        r_abs = r_hist[:, 1:2] + r_flow  # (B, H, N_r, 3)
        s_abs = s_hist[:, 1:2] + s_flow
        rob_out.append(r_abs)
        sc_out.append(s_abs)
        r_full = torch.cat([r_hist[:, 1:2], r_abs], dim=1)  # X_0..X_H
        s_full = torch.cat([s_hist[:, 1:2], s_abs], dim=1)
        r_hist = r_full[:, s - 1:s + 1]
        s_hist = s_full[:, s - 1:s + 1]
    return torch.stack(rob_out, dim=1), torch.stack(sc_out, dim=1)


@torch.no_grad()
def steer(predictor: Predictor, robot_hist: torch.Tensor, scene_hist: torch.Tensor, goal: torch.Tensor,
          obstacles: torch.Tensor | list, cfg: SteeringConfig, generator: torch.Generator | None = None) -> SteeringResult:
    """One steering step for B environments.

    robot_hist: (B, 2, N_r, 3) frames [t-1, t]; scene_hist: (B, 2, N_s, 3); goal: (B, N_g, 3);
    obstacles: (B, M, 3) tensor or a list of B (M_b, 3) arrays (M may be 0: nothing collides).
    ``generator``: a CPU torch.Generator for the offsets (seeded from ``cfg.seed`` when None), so that the
    same seed gives the same offsets on every device.
    """
    _check_hist("robot_hist", robot_hist)
    _check_hist("scene_hist", scene_hist)
    B, _, N_r, _ = robot_hist.shape
    N_s = scene_hist.shape[2]
    K, D = int(cfg.samples), int(cfg.depth)
    dev = robot_hist.device
    if generator is None:
        generator = torch.Generator().manual_seed(int(cfg.seed))
    deltas = torch.randn(B, K, 3, generator=generator, dtype=torch.float32) * float(cfg.sigma)
    deltas[:, 0] = 0.0
    deltas = deltas.to(device=dev, dtype=robot_hist.dtype)

    r = robot_hist.unsqueeze(1).repeat(1, K, 1, 1, 1)  # (B, K, 2, N_r, 3)
    r[:, :, 0] = r[:, :, 0] + deltas[:, :, None, :]      # previous robot frame only
    s = scene_hist.unsqueeze(1).expand(B, K, 2, N_s, 3)
    g = goal.unsqueeze(1).expand(B, K, *goal.shape[1:])
    im_r, im_s = imagine(predictor, r.reshape(B * K, 2, N_r, 3), s.reshape(B * K, 2, N_s, 3).contiguous(),
                         g.reshape(B * K, *goal.shape[1:]).contiguous(), D, cfg.advance)
    H = im_r.shape[2]
    im_r = im_r.reshape(B, K, D, H, N_r, 3)
    im_s = im_s.reshape(B, K, D, H, N_s, 3)

    rc = torch.zeros(B, K, D, H, N_r, dtype=torch.bool, device=dev)
    sc = torch.zeros(B, K, D, H, N_s, dtype=torch.bool, device=dev)
    for b in range(B):
        obs_b = torch.as_tensor(obstacles[b], dtype=torch.float32, device=dev).reshape(-1, 3)
        if obs_b.shape[0] == 0:
            continue
        if cfg.check_robot:
            rc[b] = collision_flags(im_r[b], obs_b, cfg.robot_margin)
            if cfg.ignore_current_contacts:
                rc[b] &= ~collision_flags(robot_hist[b, 1], obs_b, cfg.robot_margin)
        if cfg.check_scene:
            sc[b] = collision_flags(im_s[b], obs_b, cfg.scene_margin)
            if cfg.ignore_current_contacts:
                sc[b] &= ~collision_flags(scene_hist[b, 1], obs_b, cfg.scene_margin)
    count = rc.flatten(2).sum(-1) + sc.flatten(2).sum(-1)  # (B, K)
    free = count == 0
    any_free = free.any(dim=1)
    first_free = torch.argmax(free.to(torch.int64), dim=1)           # first True index
    least = torch.argmin(count, dim=1)                                 # first minimum on ties
    chosen = torch.where(any_free, first_free, least)
    bidx = torch.arange(B, device=dev)
    cur_r = robot_hist[:, 1].unsqueeze(1)
    cur_s = scene_hist[:, 1].unsqueeze(1)
    return SteeringResult(
        robot_flow=im_r[bidx, chosen, 0] - cur_r,
        scene_flow=im_s[bidx, chosen, 0] - cur_s,
        chosen=chosen,
        fallback=~any_free,
        deltas=deltas,
        imagined_robot=im_r,
        imagined_scene=im_s,
        robot_collision=rc,
        scene_collision=sc,
        collision_count=count,
    )
