"""Goal-shape generators behind the tasks' goal presets (``Task.preset_names`` / ``Task.make_preset``), numpy.

Every preset returns exactly ``n`` points ``(n, 3) float32`` (metres, world frame, z up) that lie above the
table (``z >= z_floor``) and inside the workspace box, so a preset is always a physically sensible goal for a
scene with ``n`` particles.

- Rope shapes (rope tasks, ``ROPE_GOAL_SHAPES`` + letters): a curve of the rope's length resampled by arc length into ``n``
  beads resting on the table: ``line``, ``U``, ``S``, ``circle`` and single-stroke letters
  (``letter-C``, ``letter-J``, ``letter-L``, ``letter-M``, ``letter-N``, ``letter-S``, ``letter-U``,
  ``letter-V``, ``letter-W``, ``letter-Z``).
- Sand shapes (sand tasks, ``SAND_GOAL_SHAPES`` + letters): a height field whose volume matches the sand's volume, filled with ``n``
  jittered points: ``mound``, ``ring``, ``line`` (a ridge) and letters (ridges along the same strokes).
- ``hang_preset``: the rope draped over a peg (rope-hang's ``hang``).

Free-text goals (any word in a stroke font whose C J L M N S U V W Z are these letters) are
``defwam.tasks.text_goal``; they reuse :func:`_fit_in_box`, :func:`_stroke_distance` and :func:`sand_fill`.
"""

from __future__ import annotations

import numpy as np

from defwam.sim.config import WORKSPACE

# Single-stroke letters as polylines in a unit box [-0.5, 0.5]^2 (x right, y up), traced in order.
LETTER_STROKES: dict[str, list[tuple[float, float]]] = {
    "C": [(0.45, 0.35), (0.2, 0.5), (-0.2, 0.5), (-0.45, 0.25), (-0.45, -0.25), (-0.2, -0.5), (0.2, -0.5), (0.45, -0.35)],
    "J": [(0.15, 0.5), (0.15, -0.3), (0.0, -0.5), (-0.25, -0.5), (-0.4, -0.3)],
    "L": [(-0.35, 0.5), (-0.35, -0.5), (0.4, -0.5)],
    "M": [(-0.45, -0.5), (-0.45, 0.5), (0.0, -0.1), (0.45, 0.5), (0.45, -0.5)],
    "N": [(-0.4, -0.5), (-0.4, 0.5), (0.4, -0.5), (0.4, 0.5)],
    "S": [(0.4, 0.4), (0.15, 0.5), (-0.2, 0.5), (-0.4, 0.3), (-0.3, 0.05), (0.3, -0.05), (0.4, -0.3), (0.2, -0.5), (-0.2, -0.5), (-0.4, -0.4)],
    "U": [(-0.4, 0.5), (-0.4, -0.25), (-0.2, -0.5), (0.2, -0.5), (0.4, -0.25), (0.4, 0.5)],
    "V": [(-0.45, 0.5), (0.0, -0.5), (0.45, 0.5)],
    "W": [(-0.5, 0.5), (-0.25, -0.5), (0.0, 0.2), (0.25, -0.5), (0.5, 0.5)],
    "Z": [(-0.4, 0.5), (0.4, 0.5), (-0.4, -0.5), (0.4, -0.5)],
}
LETTERS = tuple(sorted(LETTER_STROKES))

ROPE_GOAL_SHAPES = ("line", "U", "S", "circle")
"""Rope goal shapes (presets; the start shapes are ``defwam.sim.scene_spec.START_SHAPES``)."""
SAND_GOAL_SHAPES = ("mound", "ring", "line")
"""Sand goal shapes (presets; the start piles are ``defwam.sim.scene_spec.START_PILES``)."""


def workspace() -> np.ndarray:
    """The workspace box ``(2, 3)`` float64 [[lo], [hi]] (``defwam.sim.WORKSPACE``)."""
    return as_box(WORKSPACE)


def as_box(ws) -> np.ndarray:
    """Normalise a workspace description into a ``(2, 3)`` array [[lo], [hi]].

    Accepts a (2, 3) array-like, a (3, 2) array-like of per-axis (lo, hi), a dict with ``lo``/``hi`` (or
    ``min``/``max``) keys, or an object with such attributes.
    """
    if isinstance(ws, dict):
        lo = ws.get("lo", ws.get("min"))
        hi = ws.get("hi", ws.get("max"))
        return np.array([lo, hi], dtype=np.float64)
    for a, b in (("lo", "hi"), ("low", "high"), ("lower", "upper")):
        if not isinstance(ws, (np.ndarray, list, tuple)) and hasattr(ws, a) and hasattr(ws, b):
            return np.array([getattr(ws, a), getattr(ws, b)], dtype=np.float64)
    arr = np.asarray(ws, dtype=np.float64)
    if arr.shape == (2, 3):
        return arr
    if arr.shape == (3, 2):
        return arr.T.copy()
    if arr.shape == (6,):
        return arr.reshape(3, 2).T.copy()
    raise ValueError(f"cannot read a workspace box from shape {arr.shape}")


def letter_names() -> list[str]:
    """``letter-C`` ... ``letter-Z``: the single-stroke letters every task offers."""
    return [f"letter-{c}" for c in LETTERS]


def _resample_polyline(poly: np.ndarray, n: int) -> np.ndarray:
    """``n`` points equally spaced by arc length along polyline ``poly (M, 2)`` -> ``(n, 2)``."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])], axis=1)


def _polyline_length(poly: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())


def _unit_shape(name: str) -> np.ndarray:
    """A 2D polyline for a rope shape, roughly in a unit box around the origin, ``(M, 2)``."""
    if name == "line":
        return np.array([[0.0, -0.5], [0.0, 0.5]])
    if name == "circle":
        t = np.linspace(0.0, 2 * np.pi, 200, endpoint=False)
        return np.stack([0.5 * np.cos(t), 0.5 * np.sin(t)], axis=1)
    if name == "U":
        t = np.linspace(np.pi, 2 * np.pi, 60)
        arc = np.stack([0.25 * np.cos(t), 0.25 * np.sin(t) - 0.1], axis=1)
        left = np.array([[-0.25, 0.5], [-0.25, -0.1]])
        right = np.array([[0.25, -0.1], [0.25, 0.5]])
        return np.concatenate([left, arc[1:-1], right])
    if name == "S":
        t = np.linspace(0.0, 1.0, 200)
        return np.stack([0.3 * np.sin(2 * np.pi * t), t - 0.5], axis=1)
    if name.startswith("letter-") and name[7:] in LETTER_STROKES:
        return np.array(LETTER_STROKES[name[7:]], dtype=np.float64)
    raise ValueError(f"unknown rope preset {name!r}")


def _fit_in_box(xy: np.ndarray, box: np.ndarray, margin: float) -> np.ndarray:
    """Shift, then shrink about ``center`` if needed, so every xy point is inside the box minus ``margin``."""
    lo, hi = box[0, :2] + margin, box[1, :2] - margin
    out = xy.copy()
    ext_lo, ext_hi = out.min(axis=0), out.max(axis=0)
    half = np.maximum((ext_hi - ext_lo) / 2, 1e-9)
    avail = (hi - lo) / 2
    shrink = float(min(1.0, np.min(avail / half)))
    mid = (ext_lo + ext_hi) / 2
    out = (out - mid) * shrink + mid
    ext_lo, ext_hi = out.min(axis=0), out.max(axis=0)
    shift = np.zeros(2)
    shift = np.where(ext_lo < lo, lo - ext_lo, shift)
    shift = np.where(ext_hi > hi, hi - ext_hi, shift)
    return out + shift


def rope_preset(
    name: str,
    n: int,
    *,
    rope_length: float = 0.5,
    bead_radius: float = 0.01,
    center: tuple[float, float] | None = None,
    yaw: float = 0.0,
    box: np.ndarray | None = None,
) -> np.ndarray:
    """A rope goal ``(n, 3) float32``: shape ``name`` with arc length ``rope_length`` m resting at z = bead_radius.

    The shape is scaled so its arc length equals the rope's, rotated by ``yaw`` (rad) about z, centred at
    ``center`` (xy, default: the workspace centre) and, if it does not fit, shrunk into the workspace (a
    shrunk shape is shorter than the rope: still reachable, the rope just bunches).
    """
    if n < 2:
        raise ValueError(f"n must be >= 2 for a rope, got {n}")
    if not (rope_length > 0):
        raise ValueError(f"rope_length must be > 0, got {rope_length}")
    box = workspace() if box is None else as_box(box)
    poly = _unit_shape(name)
    if name == "circle":
        poly = np.concatenate([poly, poly[:1]])
    poly = poly * (rope_length / _polyline_length(poly))
    if name == "circle":
        # closed curve: n beads around it, the last bead one spacing before the first
        xy = _resample_polyline(poly, n + 1)[:-1]
    else:
        xy = _resample_polyline(poly, n)
    c, s = np.cos(yaw), np.sin(yaw)
    xy = xy @ np.array([[c, s], [-s, c]])
    ctr = box.mean(axis=0)[:2] if center is None else np.asarray(center, dtype=np.float64)
    xy = xy - (xy.min(axis=0) + xy.max(axis=0)) / 2 + ctr
    xy = _fit_in_box(xy, box, margin=bead_radius)
    z = np.full((n, 1), max(bead_radius, box[0, 2] + bead_radius))
    return np.concatenate([xy, z], axis=1).astype(np.float32)


def _stroke_distance(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance from each 2D point ``(P, 2)`` to polyline ``(M, 2)`` -> ``(P,)``."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    ap = xy[:, None, :] - a[None]
    t = np.clip((ap * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)[None], 0.0, 1.0)
    proj = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(xy[:, None, :] - proj, axis=-1).min(axis=1)


def _sand_profile(name: str, xy: np.ndarray, size: float) -> np.ndarray:
    """Unnormalised height profile (>= 0) of a sand shape at local xy ``(P, 2)`` (metres), footprint ~``size``."""
    r = np.linalg.norm(xy, axis=1)
    if name == "mound":
        return np.clip(1.0 - (r / (0.5 * size)) ** 2, 0.0, None)
    if name == "ring":
        w = 0.12 * size
        return np.clip(1.0 - ((r - 0.35 * size) / w) ** 2, 0.0, None)
    if name == "line":
        poly = np.array([[0.0, -0.5 * size], [0.0, 0.5 * size]])
    elif name.startswith("letter-") and name[7:] in LETTER_STROKES:
        poly = np.array(LETTER_STROKES[name[7:]], dtype=np.float64) * size
    else:
        raise ValueError(f"unknown sand preset {name!r}")
    w = 0.09 * size
    d = _stroke_distance(xy, poly)
    return np.clip(1.0 - (d / w) ** 2, 0.0, None)


def sand_preset(
    name: str,
    n: int,
    *,
    volume: float | None = None,
    grain_spacing: float = 0.006,
    size: float = 0.3,
    center: tuple[float, float] | None = None,
    yaw: float = 0.0,
    seed: int = 0,
    box: np.ndarray | None = None,
) -> np.ndarray:
    """A sand goal ``(n, 3) float32``: ``n`` jittered points filling a height field of shape ``name``.

    The height field's volume is ``volume`` m^3 (default ``n * grain_spacing**3``, the volume the grains fill
    at that spacing), its footprint spans about ``size`` m, rotated by ``yaw`` about z and centred at
    ``center`` (xy; default workspace centre). Points are sampled with probability proportional to the
    column height (stratified, seeded) with z uniform in ``[z_lo, z_lo + h]``; heights are capped at the
    workspace's top (:func:`sand_fill`).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    return sand_fill(lambda local: _sand_profile(name, local, size), 0.6 * size, n, volume=volume,
                     grain_spacing=grain_spacing, center=center, yaw=yaw, seed=seed, box=box,
                     what=f"preset {name!r}", size=size)[0]


def sand_fill(
    profile,
    half_extent: float,
    n: int,
    *,
    volume: float | None = None,
    grain_spacing: float = 0.006,
    center: tuple[float, float] | None = None,
    yaw: float = 0.0,
    seed: int = 0,
    box: np.ndarray | None = None,
    what: str = "shape",
    size: float | None = None,
    fit: bool = True,
) -> tuple[np.ndarray, float, float]:
    """``n`` sand points filling the height field ``profile(local (P, 2)) -> (P,)`` (unnormalised, >= 0; local
    xy in metres about the shape's origin) sampled on a 96 x 96 grid over ``[-half_extent, half_extent]^2``,
    scaled to ``volume`` m^3 (default ``n * grain_spacing**3``) and capped at the box's top; rotated by ``yaw``
    about z, the origin placed at ``center`` (default the box centre) and, with ``fit``, shifted / shrunk into
    the box (:func:`_fit_in_box`). The sand presets and the sand text goals (``defwam.tasks.text_goal``) share it.

    Returns ``(points (n, 3) float32, peak height m, volume m^3)``."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    box = workspace() if box is None else as_box(box)
    volume = n * grain_spacing**3 if volume is None else float(volume)
    if not (volume > 0):
        raise ValueError(f"volume must be > 0, got {volume}")
    rng = np.random.default_rng(seed)
    res = 96
    g = np.linspace(-half_extent, half_extent, res)
    cell = g[1] - g[0]
    gx, gy = np.meshgrid(g, g, indexing="ij")
    local = np.stack([gx.ravel(), gy.ravel()], axis=1)
    prof = profile(local)
    if prof.sum() <= 0:
        raise ValueError(f"{what} has an empty footprint at size {size if size is not None else 2 * half_extent}")
    height = prof * (volume / (prof.sum() * cell * cell))
    z_lo = float(box[0, 2])
    height = np.minimum(height, box[1, 2] - z_lo - 1e-3)
    # columns chosen proportionally to height, stratified for an even fill
    cdf = np.cumsum(height)
    cdf /= cdf[-1]
    u = (np.arange(n) + rng.random(n)) / n
    idx = np.searchsorted(cdf, u, side="right").clip(0, len(cdf) - 1)
    xy = local[idx] + (rng.random((n, 2)) - 0.5) * cell
    z = z_lo + rng.random(n) * height[idx]
    c, s = np.cos(yaw), np.sin(yaw)
    xy = xy @ np.array([[c, s], [-s, c]])
    ctr = box.mean(axis=0)[:2] if center is None else np.asarray(center, dtype=np.float64)
    xy = xy + ctr
    if fit:
        xy = _fit_in_box(xy, box, margin=1e-3)
    z = np.clip(z, z_lo + 1e-4, box[1, 2] - 1e-4)
    pts = np.concatenate([xy, z[:, None]], axis=1).astype(np.float32)
    return pts, float(height.max()), float(height.sum() * cell * cell)


def _peg(obstacles) -> dict:
    cands = [o for o in obstacles or [] if (o.get("type") or o.get("kind")) in ("cylinder", "capsule")]
    named = [o for o in cands if "peg" in str(o.get("name", "")).lower()]
    pick = named or cands
    if len(pick) != 1:
        raise ValueError("the 'hang' preset needs exactly one peg (cylinder) among the scene's obstacles")
    return pick[0]


def hang_preset(
    n: int,
    obstacles: list[dict],
    *,
    rope_length: float = 0.5,
    bead_radius: float = 0.005,
    box: np.ndarray | None = None,
    along: float = 0.25,
) -> np.ndarray:
    """Rope draped over the peg ``(n, 3) float32``: an arc over the peg's top, straight drops on both sides
    and the rest lying on the table, in the vertical plane across the peg at ``along`` (fraction of the peg
    length from its centre toward the tip)."""
    box = workspace() if box is None else as_box(box)
    peg = _peg(obstacles)
    c = np.asarray(peg["position"], dtype=np.float64)
    a = np.asarray(peg.get("axis", (1.0, 0.0, 0.0)), dtype=np.float64)
    a /= np.linalg.norm(a)
    c = c + a * float(peg["half_length"]) * along
    side = np.cross(a, [0.0, 0.0, 1.0])
    side[2] = 0.0
    side /= np.linalg.norm(side)
    R = float(peg["radius"]) + bead_radius
    th = np.linspace(np.pi, 0.0, 64)
    arc = np.stack([R * np.cos(th), c[2] + R * np.sin(th)], axis=1)  # (u along side, z)
    drop = max(c[2] - bead_radius, 0.0)
    rest = 0.5 * (rope_length - np.pi * R - 2 * drop)
    left = [(-R - max(rest, 0.0), bead_radius), (-R, bead_radius)] if rest > 0 else [(-R, c[2] - (0.5 * (rope_length - np.pi * R)))]
    right = [(R, bead_radius), (R + max(rest, 0.0), bead_radius)] if rest > 0 else [(R, c[2] - (0.5 * (rope_length - np.pi * R)))]
    poly = np.concatenate([np.array(left), arc, np.array(right)])
    uz = _resample_polyline(poly, n)
    pts = c[None] * np.array([1.0, 1.0, 0.0]) + uz[:, :1] * side[None] + np.stack([np.zeros(n), np.zeros(n), uz[:, 1]], 1)
    pts[:, :2] = np.clip(pts[:, :2], box[0, :2] + bead_radius, box[1, :2] - bead_radius)
    pts[:, 2] = np.clip(pts[:, 2], bead_radius, box[1, 2])
    return pts.astype(np.float32)
