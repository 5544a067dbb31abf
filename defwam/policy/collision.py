"""Point-space collision checks: are (imagined) points within a margin of obstacle points?

The paper's steering (Sec. III-B) checks collisions "directly on the predicted points": the obstacle is a
point cloud (``Observation.obstacle_points``, surface samples of the stand / peg), the query points are the
imagined robot and scene points. A query point collides when its Euclidean distance to the nearest
obstacle point is below ``margin`` (metres). With surface samples of spacing ``s``, a point inside a thin
obstacle of radius ``r`` is within ``r + s/2`` of a sample, so choose ``margin`` about that large to catch
penetration, and smaller than the distance at which a particle legitimately rests on the surface.

Two backends with identical results: ``torch.cdist`` in chunks (any device, used for CUDA tensors) and a
SciPy KD-tree (CPU; fastest for many queries against a few thousand obstacle points).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["nearest_obstacle_distance", "collision_flags"]


def _check(points: torch.Tensor, obstacles: torch.Tensor) -> None:
    if points.shape[-1] != 3:
        raise ValueError(f"points must end in 3 coordinates, got shape {tuple(points.shape)}")
    if obstacles.ndim != 2 or obstacles.shape[-1] != 3:
        raise ValueError(f"obstacle points must have shape (M, 3), got {tuple(obstacles.shape)}")


def nearest_obstacle_distance(points: torch.Tensor, obstacles: torch.Tensor, backend: str = "auto",
                              max_pairs: int = 1 << 24) -> torch.Tensor:
    """Distance (metres) from every point to its nearest obstacle point.

    points: (..., 3) float tensor; obstacles: (M, 3). Returns (...) float32 on ``points.device``; +inf
    everywhere when M == 0. ``backend``: "auto" (KD-tree on CPU, cdist on CUDA), "kdtree" or "cdist"; ``max_pairs`` bounds the cdist chunk size (query rows x M).
    """
    points = torch.as_tensor(points)
    obstacles = torch.as_tensor(obstacles)
    _check(points, obstacles)
    lead = points.shape[:-1]
    if obstacles.shape[0] == 0 or points.numel() == 0:
        return torch.full(lead, float("inf"), dtype=torch.float32, device=points.device)
    if backend == "auto":
        backend = "cdist" if points.device.type != "cpu" else "kdtree"
    flat = points.reshape(-1, 3)
    if backend == "kdtree":
        from scipy.spatial import cKDTree

        tree = cKDTree(obstacles.detach().cpu().double().numpy())
        d, _ = tree.query(flat.detach().cpu().double().numpy(), k=1)
        return torch.from_numpy(np.asarray(d, dtype=np.float32)).reshape(lead).to(points.device)
    if backend != "cdist":
        raise ValueError(f"backend must be 'auto', 'kdtree' or 'cdist', got {backend!r}")
    obs = obstacles.to(device=flat.device, dtype=torch.float32)
    out = torch.empty(flat.shape[0], dtype=torch.float32, device=flat.device)
    step = max(1, max_pairs // obs.shape[0])  # bound the (step, M) distance matrix in memory
    for i in range(0, flat.shape[0], step):
        q = flat[i:i + step].to(torch.float32)
        out[i:i + step] = torch.cdist(q, obs, compute_mode="donot_use_mm_for_euclid_dist").min(dim=1).values
    return out.reshape(lead)


def collision_flags(points: torch.Tensor, obstacles: torch.Tensor, margin: float, backend: str = "auto") -> torch.Tensor:
    """Per-point collision flags: ``nearest_obstacle_distance(points, obstacles) < margin``.

    points: (..., 3); obstacles: (M, 3); margin: metres (>= 0). Returns (...) bool; all False when M == 0.
    Only points inside the obstacles' bounding box grown by ``margin`` are tested (the others cannot
    collide); the KD-tree query is bounded by ``margin``, so far points terminate early.
    """
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a finite number >= 0, got {margin}")
    points = torch.as_tensor(points)
    obstacles = torch.as_tensor(obstacles)
    _check(points, obstacles)
    lead = points.shape[:-1]
    out = torch.zeros(lead, dtype=torch.bool, device=points.device)
    if obstacles.shape[0] == 0 or points.numel() == 0 or margin == 0:
        return out
    obs = obstacles.to(device=points.device, dtype=torch.float32)
    flat = points.reshape(-1, 3).to(torch.float32)
    lo = obs.min(0).values - margin
    hi = obs.max(0).values + margin
    cand = ((flat >= lo) & (flat <= hi)).all(-1)
    idx = torch.nonzero(cand).flatten()
    if idx.numel() == 0:
        return out
    q = flat[idx]
    if backend == "auto":
        backend = "cdist" if points.device.type != "cpu" else "kdtree"
    if backend == "kdtree":
        from scipy.spatial import cKDTree

        d, _ = cKDTree(obs.detach().cpu().double().numpy()).query(q.detach().cpu().double().numpy(), k=1,
                                                                    distance_upper_bound=float(margin))
        hit = torch.from_numpy(np.asarray(d) < margin).to(points.device)
    else:
        hit = nearest_obstacle_distance(q, obs, backend=backend) < margin
    flat_out = out.reshape(-1)
    flat_out[idx] = hit
    return flat_out.reshape(lead)
