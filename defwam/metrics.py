"""Shape metrics between a final state and a goal state (numpy, metres).

All functions take point clouds as ``(N, 3)`` float arrays in metres (world frame) and return a Python
``float`` in metres (IoU: a fraction in [0, 1]). Definitions, with the conventions stated once here:

- **Per-particle L2** (rope; the paper's Fig. 3 and its "Init L2"): correspondence is known (particle i of
  the state is particle i of the goal), ``mean_i ||p_i - g_i||_2``.
- **Chamfer distance** (``chamfer``): with the directed mean nearest-neighbour distance
  ``d(A->B) = mean_{a in A} min_{b in B} ||a - b||_2`` (Euclidean, *not* squared), we report
  ``reduction="mean"``: ``(d(A->B) + d(B->A)) / 2`` (default; same units and scale as a per-point distance)
  or ``reduction="sum"``: ``d(A->B) + d(B->A)``. The paper does not state its convention; it compares
  against SculptDiff, whose evaluation code sums the two directed terms (as it sums the two directed
  maxima for its Hausdorff), so the paper's Table I most likely uses the *sum* convention. The eval harness
  writes both columns (``chamfer`` and ``chamfer_sum``).
- **Earth Mover's Distance** (``emd``): exact optimal transport with uniform weights and Euclidean ground
  cost, reported as the mean transported distance (for equal sizes: the mean matched distance of the best
  one-to-one assignment). Clouds larger than ``max_points`` are first subsampled without replacement with
  a seeded generator (exact EMD is O(N^3): ~0.7 s at 2k points with POT on this machine).
- **Hausdorff distance** (``hausdorff``): ``max(h(A->B), h(B->A))`` with the directed
  ``h(A->B) = max_{a} min_{b} ||a - b||``, the textbook definition (default, ``variant="max"``);
  ``variant="sum"`` gives SculptDiff's variant ``h(A->B) + h(B->A)``. Harness columns: ``hausdorff`` and
  ``hausdorff_sum``.
- **3D voxel IoU** (``voxel_iou``): both clouds are voxelised on one world-aligned grid with cubic cells of
  edge ``voxel_size`` (cell index ``floor(p / voxel_size)``); a cell is occupied if it holds at least one
  point; ``IoU = |occ(A) & occ(B)| / |occ(A) | occ(B)|`` (1.0 when both are empty).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "as_cloud",
    "per_particle_l2",
    "directed_nn_distances",
    "chamfer",
    "emd",
    "hausdorff",
    "voxel_iou",
    "shape_metrics",
]


def as_cloud(points, name: str = "points", allow_empty: bool = False) -> np.ndarray:
    """Validate and convert ``points`` to a ``(N, 3)`` float64 array; raises ValueError naming ``name``."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if arr.shape[0] == 0 and not allow_empty:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def per_particle_l2(state, goal) -> float:
    """Mean over particles of ``||state_i - goal_i||_2`` in metres; ``state``, ``goal``: (N, 3), same order."""
    a = as_cloud(state, "state")
    b = as_cloud(goal, "goal")
    if a.shape != b.shape:
        raise ValueError(f"per-particle L2 needs corresponding clouds, got {a.shape} vs {b.shape}")
    return float(np.linalg.norm(a - b, axis=1).mean())


def directed_nn_distances(a, b) -> np.ndarray:
    """For every point of ``a`` (N, 3), the Euclidean distance to its nearest point of ``b`` (M, 3): (N,)."""
    from scipy.spatial import cKDTree

    a = as_cloud(a, "a")
    b = as_cloud(b, "b")
    d, _ = cKDTree(b).query(a, k=1)
    return np.asarray(d, dtype=np.float64)


def chamfer(a, b, reduction: str = "mean") -> float:
    """Chamfer distance in metres; ``reduction`` "mean" (average of the two directed means) or "sum"."""
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
    ab = directed_nn_distances(a, b).mean()
    ba = directed_nn_distances(b, a).mean()
    total = float(ab + ba)
    return total / 2.0 if reduction == "mean" else total


def hausdorff(a, b, variant: str = "max") -> float:
    """Hausdorff distance in metres; ``variant`` "max" (textbook) or "sum" (SculptDiff's variant)."""
    if variant not in ("max", "sum"):
        raise ValueError(f"variant must be 'max' or 'sum', got {variant!r}")
    ab = directed_nn_distances(a, b).max()
    ba = directed_nn_distances(b, a).max()
    return float(max(ab, ba)) if variant == "max" else float(ab + ba)


def _subsample(x: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    if x.shape[0] <= n:
        return x
    return x[rng.choice(x.shape[0], size=n, replace=False)]


def emd(a, b, max_points: int = 1024, seed: int = 0) -> float:
    """Exact Earth Mover's Distance (mean transported Euclidean distance, metres).

    a: (N, 3), b: (M, 3). Each cloud larger than ``max_points`` is subsampled (seeded, without replacement)
    to ``max_points``. Equal sizes are solved as an assignment problem (scipy ``linear_sum_assignment``,
    fast for a few hundred points); unequal sizes with POT's exact network simplex ``ot.emd2`` and uniform
    weights.
    """
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    a = as_cloud(a, "a")
    b = as_cloud(b, "b")
    rng = np.random.default_rng(seed)
    a = _subsample(a, max_points, rng)
    b = _subsample(b, max_points, rng)
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    if a.shape[0] == b.shape[0] and a.shape[0] <= 512:
        from scipy.optimize import linear_sum_assignment

        r, c = linear_sum_assignment(cost)
        return float(cost[r, c].mean())
    import ot

    wa = np.full(a.shape[0], 1.0 / a.shape[0])
    wb = np.full(b.shape[0], 1.0 / b.shape[0])
    return float(ot.emd2(wa, wb, cost, numItermax=10_000_000))


def voxel_iou(a, b, voxel_size: float = 0.01) -> float:
    """3D occupancy IoU of two clouds on a world-aligned grid of cubic cells of edge ``voxel_size`` metres."""
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be a positive finite number, got {voxel_size}")
    a = as_cloud(a, "a", allow_empty=True)
    b = as_cloud(b, "b", allow_empty=True)
    va = {tuple(v) for v in np.floor(a / voxel_size).astype(np.int64)}
    vb = {tuple(v) for v in np.floor(b / voxel_size).astype(np.int64)}
    union = len(va | vb)
    if union == 0:
        return 1.0
    return len(va & vb) / union


def shape_metrics(state, goal, *, emd_points: int = 1024, voxel_size: float = 0.01, seed: int = 0,
                  correspondence: bool = False) -> dict[str, float]:
    """All shape metrics of ``state`` (N, 3) against ``goal`` (M, 3) as a dict of floats (metres / fraction).

    Keys: ``chamfer``, ``chamfer_sum``, ``emd``, ``hausdorff``, ``hausdorff_sum``, ``iou``, and, when
    ``correspondence`` is True (same particle order, e.g. rope), ``l2`` (per-particle L2).
    """
    out = {
        "chamfer": chamfer(state, goal, "mean"),
        "chamfer_sum": chamfer(state, goal, "sum"),
        "emd": emd(state, goal, max_points=emd_points, seed=seed),
        "hausdorff": hausdorff(state, goal, "max"),
        "hausdorff_sum": hausdorff(state, goal, "sum"),
        "iou": voxel_iou(state, goal, voxel_size),
    }
    if correspondence:
        out["l2"] = per_particle_l2(state, goal)
    return out
