"""Sketch a rope goal: a stroke clicked on the table becomes a goal cloud laid along it.

Pure numpy. :func:`stroke_point` intersects a click ray with the table plane; :func:`rope_from_stroke`
places the rope's ``n`` particles along the stroke at the rope's own spacing (its rest length / (n - 1)),
from the stroke's first point on; a stroke shorter than the rope is continued straight along its last
segment, a longer one is cut where the rope ends. :func:`preset_or_text` reads the "Goal from text" field
(a preset name, else a word for ``defwam.tasks.text_goal``). World frame z up, metres.
"""

from __future__ import annotations

import numpy as np


def rope_length(points: np.ndarray) -> float:
    """Length of a rope polyline ``points (N, 3)`` in particle order (sum of neighbour distances), metres."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def stroke_point(ray_origin, ray_direction, z: float) -> np.ndarray | None:
    """Where a click ray meets the plane at height ``z`` (metres), or None when it points away from it."""
    o = np.asarray(ray_origin, dtype=np.float64).reshape(3)
    d = np.asarray(ray_direction, dtype=np.float64).reshape(3)
    if not (np.isfinite(o).all() and np.isfinite(d).all()) or abs(d[2]) < 1e-9:
        return None
    s = (z - o[2]) / d[2]
    if s <= 0:
        return None
    return o + s * d


def rope_from_stroke(stroke: np.ndarray, n: int, length: float, z: float) -> np.ndarray:
    """``n`` goal points ``(n, 3) float32`` along ``stroke (M, 2|3)`` (x, y used; every point at height ``z``).

    Consecutive points are ``length / (n - 1)`` apart along the stroke; the stroke is continued straight past
    its last point when it is shorter than ``length``. Raises ValueError for fewer than 2 distinct stroke
    points, n < 2, or a length that is not positive and finite.
    """
    s = np.asarray(stroke, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] not in (2, 3):
        raise ValueError(f"stroke must be (M, 2) or (M, 3), got {s.shape}")
    if not np.isfinite(s).all():
        raise ValueError("stroke contains NaN/inf")
    if int(n) < 2:
        raise ValueError(f"n must be >= 2, got {n}")
    if not (np.isfinite(length) and length > 0):
        raise ValueError(f"length must be positive, got {length}")
    xy = s[:, :2]
    keep = np.r_[True, np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6]
    xy = xy[keep]
    if len(xy) < 2:
        raise ValueError("a stroke needs at least 2 distinct points")
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    cum = np.r_[0.0, np.cumsum(seg)]
    total = cum[-1]
    want = np.linspace(0.0, float(length), int(n))
    out = np.empty((int(n), 2))
    inside = want <= total
    out[inside, 0] = np.interp(want[inside], cum, xy[:, 0])
    out[inside, 1] = np.interp(want[inside], cum, xy[:, 1])
    if (~inside).any():  # continue straight along the last segment
        direction = (xy[-1] - xy[-2]) / seg[-1]
        out[~inside] = xy[-1] + (want[~inside] - total)[:, None] * direction
    return np.concatenate([out, np.full((int(n), 1), float(z))], axis=1).astype(np.float32)


def preset_or_text(text: str, names: list[str] | tuple[str, ...]) -> tuple[str, str]:
    """What a typed goal means: ``("preset", name)`` for a preset name in any case (``"circle"``, ``"U"``: the
    preset U, not the letter; ``"letter-W"``, ``"letter w"``), else ``("text", text)``: a word to write
    (``defwam.tasks.text_goal``; ``"letter q"`` without such a preset is the text ``"q"``). A known preset
    name wins. Raises ValueError for an empty text or one over 64 characters."""
    t = " ".join(str(text).strip().split())
    if not t:
        raise ValueError("type a goal: a word (letters A-Z, digits 0-9, spaces) or a preset name")
    if len(t) > 64:
        raise ValueError(f"the text has {len(t)} characters; type a short word or a preset name")
    by_lower = {n.lower(): n for n in names}
    if t.lower() in by_lower:
        return "preset", by_lower[t.lower()]
    low = t.lower()
    if low.startswith("letter") and len(low) > 6 and low[6] in " -":
        key = low[6:].strip(" -")
        if f"letter-{key}" in by_lower:
            return "preset", by_lower[f"letter-{key}"]
        if len(key) == 1:
            return "text", key.upper()
    return "text", t


def inside_polygon(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(P,) bool: which points ``xy (P, 2)`` lie inside the closed polygon ``poly (M, 2)`` (even-odd rule)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    poly = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
    x, y = xy[:, 0:1], xy[:, 1:2]
    a, b = poly, np.roll(poly, -1, axis=0)
    crosses = (a[None, :, 1] > y) != (b[None, :, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = a[None, :, 0] + (y - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (b[None, :, 1] - a[None, :, 1])
    return (crosses & (x < xint)).sum(1) % 2 == 1


def sand_from_footprint(footprint: np.ndarray, n: int, height: float, z0: float, seed: int = 0) -> np.ndarray:
    """``n`` sand goal points ``(n, 3) float32`` filling the prism over the painted ``footprint (M >= 3, 2|3)``
    polygon from ``z0`` up to ``z0 + height`` (metres): a flat-topped height field of that footprint,
    uniformly (seeded) sampled. Raises ValueError for fewer than 3 points, a degenerate polygon, n < 1 or
    a height that is not positive and finite."""
    f = np.asarray(footprint, dtype=np.float64)
    if f.ndim != 2 or f.shape[1] not in (2, 3) or len(f) < 3:
        raise ValueError(f"footprint must be (M >= 3, 2|3), got {f.shape}")
    if not np.isfinite(f).all():
        raise ValueError("footprint contains NaN/inf")
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not (np.isfinite(height) and height > 0):
        raise ValueError(f"height must be positive, got {height}")
    poly = f[:, :2]
    area = 0.5 * abs(np.dot(poly[:, 0], np.roll(poly[:, 1], -1)) - np.dot(poly[:, 1], np.roll(poly[:, 0], -1)))
    if area < 1e-5:
        raise ValueError(f"the footprint encloses {area * 1e4:.2f} cm^2: paint a larger area")
    rng = np.random.default_rng(int(seed))
    lo, hi = poly.min(0), poly.max(0)
    frac = area / float(np.prod(hi - lo))
    out = np.empty((0, 2))
    while len(out) < int(n):
        cand = rng.uniform(lo, hi, size=(int(2 * n / frac) + 16, 2))
        out = np.concatenate([out, cand[inside_polygon(cand, poly)]])
    z = rng.uniform(z0, z0 + float(height), size=(int(n), 1))
    return np.concatenate([out[: int(n)], z], axis=1).astype(np.float32)
