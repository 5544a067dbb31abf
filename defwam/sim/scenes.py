"""Random initial scenes (numpy, seeded): rope shapes on the table, the stand with a peg, sand piles.

Every generator takes a ``numpy.random.Generator`` and returns plain arrays, so a seed fully determines
the scene. The settings they take come from a ``scene_config`` checked by ``defwam.sim.scene_spec.validate``
(``Env.reset``), which also holds their vocabularies (``START_SHAPES``, ``START_PILES``) and ranges: the
generators trust them.
"""

from __future__ import annotations

import math

import numpy as np

from defwam.sim.config import WORKSPACE, GranularConfig, RopeConfig
from defwam.sim.obstacles import Obstacle
from defwam.sim.scene_spec import RANDOM, START_PILES, START_SHAPES


# ---------------------------------------------------------------------------------------------- rope
def _resample(poly: np.ndarray, n: int, seg: float) -> np.ndarray:
    """Points at arc length 0, seg, 2 seg, ... along the polyline (n points)."""
    d = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(d)])
    t = np.arange(n) * seg
    if t[-1] > s[-1] + 1e-9:
        raise ValueError("polyline shorter than the rope")
    return np.stack([np.interp(t, s, poly[:, k]) for k in range(poly.shape[1])], axis=-1)


def _curve_from_curvature(kappa: np.ndarray, ds: float) -> np.ndarray:
    heading = np.concatenate([[0.0], np.cumsum(kappa * ds)])
    xy = np.zeros((len(heading), 2))
    xy[1:, 0] = np.cumsum(np.cos(heading[:-1]) * ds)
    xy[1:, 1] = np.cumsum(np.sin(heading[:-1]) * ds)
    return xy


def rope_shape_2d(shape: str, cfg: RopeConfig, rng: np.random.Generator) -> np.ndarray:
    """(N, 2) bead centres of a rope shape in its own frame (not yet placed), spacing = segment length."""
    N, L, seg = cfg.num_particles, cfg.length, cfg.segment_length
    ds = seg / 8
    m = int(math.ceil(L / ds)) + 16
    s = np.arange(m) * ds
    if shape == "straight":
        kappa = np.zeros(m)
    elif shape == "bent":
        kappa = np.zeros(m)
        for _ in range(int(rng.integers(1, 3))):
            centre = rng.uniform(0.2, 0.8) * L
            width = rng.uniform(0.04, 0.15)
            angle = rng.uniform(math.radians(40), math.radians(150)) * rng.choice([-1.0, 1.0])
            bump = np.exp(-0.5 * ((s - centre) / width) ** 2)
            kappa += bump / (bump.sum() * ds) * angle
    elif shape == "coiled":
        # Archimedean spiral r = r0 + b phi, turns at least 2 bead diameters + 4 mm apart
        pitch = 4 * cfg.radius + 0.004 + rng.uniform(0.0, 0.01)
        b = pitch / (2 * math.pi)
        r0 = rng.uniform(0.025, 0.045)
        phi = np.linspace(0, 40 * math.pi, 40000)
        r = r0 + b * phi
        poly = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)
        if rng.uniform() < 0.5:
            poly[:, 1] *= -1
        pts = _resample(poly, N, seg)
        return pts[::-1].copy() if rng.uniform() < 0.5 else pts
    else:
        raise ValueError(f"unknown rope start shape {shape!r}; one of {START_SHAPES}")
    return _resample(_curve_from_curvature(kappa, ds), N, seg)


def place_rope(pts2: np.ndarray, cfg: RopeConfig, rng: np.random.Generator, center=None, yaw=None, margin: float = 0.02) -> np.ndarray:
    """Rotate by yaw and move the bounding-box centre to ``center`` (random inside the workspace when None).
    -> (N, 3) with z = bead radius (resting on the table)."""
    yaw = rng.uniform(-math.pi, math.pi) if yaw is None else float(yaw)
    c, s = math.cos(yaw), math.sin(yaw)
    p = pts2 @ np.array([[c, s], [-s, c]])
    lo, hi = p.min(0), p.max(0)
    p = p - 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    (x0, x1), (y0, y1), _ = WORKSPACE
    if center is None:
        cx_lo, cx_hi = x0 + margin + half[0], x1 - margin - half[0]
        cy_lo, cy_hi = y0 + margin + half[1], y1 - margin - half[1]
        cx = rng.uniform(cx_lo, cx_hi) if cx_hi > cx_lo else 0.5 * (x0 + x1)
        cy = rng.uniform(cy_lo, cy_hi) if cy_hi > cy_lo else 0.5 * (y0 + y1)
    else:
        cx, cy = float(center[0]), float(center[1])
    out = np.zeros((p.shape[0], 3))
    out[:, 0] = p[:, 0] + cx
    out[:, 1] = p[:, 1] + cy
    out[:, 2] = cfg.radius
    return out


def pick_rope_shape(shape: str | None, rng: np.random.Generator) -> str:
    """``shape`` (one of ``START_SHAPES``), or one drawn from ``rng`` for None / ``"random"``."""
    if shape is None or shape == RANDOM:
        return str(rng.choice(START_SHAPES, p=[0.3, 0.45, 0.25]))
    return shape


def random_rope(cfg: RopeConfig, rng: np.random.Generator, shape=None, center=None, yaw=None) -> tuple[np.ndarray, str]:
    shape = pick_rope_shape(shape, rng)
    return place_rope(rope_shape_2d(shape, cfg, rng), cfg, rng, center, yaw), shape


# ---------------------------------------------------------------------------------------------- stand
def _quat_z_to(d: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) rotating local +z onto unit vector d."""
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    s = np.linalg.norm(axis)
    if s < 1e-9:
        return np.array([1.0, 0, 0, 0]) if d[2] > 0 else np.array([0.0, 1.0, 0, 0])
    ang = math.atan2(s, float(np.dot(z, d)))
    axis /= s
    return np.concatenate([[math.cos(ang / 2)], axis * math.sin(ang / 2)])


def make_stand(rng: np.random.Generator, spec: dict | None = None) -> list[Obstacle]:
    """Stand = base box + vertical post (box) + horizontal peg (cylinder) sticking out of the post top.

    spec keys (all optional, checked by ``defwam.sim.scene_spec``): position (x, y) of the post, height (m,
    top of the post), peg_yaw (rad, direction of the peg about z), peg_length (m)."""
    spec = dict(spec or {})
    px, py = spec.get("position", (rng.uniform(0.52, 0.62), rng.uniform(-0.12, 0.12)))
    height = float(spec.get("height", rng.uniform(0.12, 0.17)))
    yaw = float(spec.get("peg_yaw", rng.uniform(-math.pi, math.pi)))
    peg_len = float(spec.get("peg_length", rng.uniform(0.08, 0.11)))
    base_h, post_w, peg_r = 0.008, 0.012, 0.008
    base = Obstacle("box", [px, py, base_h], [1, 0, 0, 0], [0.05, 0.05, base_h], name="stand_base")
    post_half = 0.5 * (height - 2 * base_h)
    post = Obstacle("box", [px, py, 2 * base_h + post_half], [1, 0, 0, 0], [post_w, post_w, post_half], name="stand_post")
    d = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    zc = height - peg_r - 0.004
    peg_c = np.array([px, py, zc]) + d * (post_w + 0.5 * peg_len)
    peg = Obstacle("cylinder", peg_c, _quat_z_to(d), [peg_r, 0.5 * peg_len + post_w * 0.5, 0.0], name="peg")
    return [base, post, peg]


def rope_clear_of(points: np.ndarray, obstacles: list[Obstacle], clearance: float) -> bool:
    return all(float(o.sdf(points).min()) > clearance for o in obstacles)


# ---------------------------------------------------------------------------------------------- sand
def pick_pile(pile: str | None, rng: np.random.Generator) -> str:
    """``pile`` (one of ``START_PILES``), or one drawn from ``rng`` for None / ``"random"``."""
    if pile is None or pile == RANDOM:
        return str(rng.choice(START_PILES, p=[0.4, 0.35, 0.25]))
    return pile


def pile_heightfield(pile: str, cfg: GranularConfig, rng: np.random.Generator, xy: np.ndarray) -> np.ndarray:
    """Unnormalised pile height (>= 0) at tray points xy (M, 2)."""
    cx, cy = cfg.tray_center
    h = cfg.tray_half_size
    u = (xy - np.array([cx, cy])) / h  # [-1, 1]
    out = np.zeros(len(xy))
    if pile == "mound":
        for _ in range(int(rng.integers(1, 4))):
            c = rng.uniform(-0.55, 0.55, size=2)
            sig = rng.uniform(0.3, 0.5)
            amp = rng.uniform(0.6, 1.0)
            out += amp * np.exp(-0.5 * np.sum((u - c) ** 2, axis=1) / sig**2)
    elif pile == "ridge":
        for _ in range(int(rng.integers(1, 3))):
            th = rng.uniform(0, math.pi)
            n = np.array([-math.sin(th), math.cos(th)])
            off = rng.uniform(-0.45, 0.45)
            sig = rng.uniform(0.12, 0.25)
            dist = u @ n - off
            along = u @ np.array([math.cos(th), math.sin(th)])
            taper = np.clip(1.2 - np.abs(along) * rng.uniform(0.2, 0.6), 0.3, 1.0)
            out += rng.uniform(0.6, 1.0) * np.exp(-0.5 * (dist / sig) ** 2) * taper
    elif pile == "spread":
        out += 1.0
        for _ in range(6):
            c = rng.uniform(-1, 1, size=2)
            out += rng.uniform(-0.25, 0.25) * np.exp(-0.5 * np.sum((u - c) ** 2, axis=1) / 0.3**2)
        out = np.maximum(out, 0.3)
    else:
        raise ValueError(f"unknown sand start pile {pile!r}; one of {START_PILES}")
    return out


def random_sand(cfg: GranularConfig, rng: np.random.Generator, pile=None, max_height: float = 0.065) -> tuple[np.ndarray, str]:
    """(N, 3) sand particles filling a random pile shape at the sampling density (dx / ppc^(1/3) jittered
    lattice); the height field is scaled until exactly N lattice points lie under it (the surplus points
    closest to the surface are dropped)."""
    pile = pick_pile(pile, rng)
    N = cfg.num_particles
    s = cfg.dx / cfg.particles_per_cell ** (1.0 / 3.0)
    (x0, x1), (y0, y1), (z0, z1) = cfg.tray_bounds
    max_height = min(max_height, z1 - z0 - 2 * cfg.dx)
    xs = np.arange(x0 + 0.5 * s, x1, s)
    ys = np.arange(y0 + 0.5 * s, y1, s)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    cols = np.stack([X.ravel(), Y.ravel()], axis=-1)
    cols = np.clip(cols + rng.uniform(-0.3 * s, 0.3 * s, size=cols.shape), [x0 + 1e-4, y0 + 1e-4], [x1 - 1e-4, y1 - 1e-4])
    hf = pile_heightfield(pile, cfg, rng, cols)
    nz = int((z1 - z0) / s)
    zl = z0 + (np.arange(nz) + 0.5) * s
    zj = zl[None, :] + rng.uniform(-0.3 * s, 0.3 * s, size=(len(cols), nz))
    zj = np.maximum(zj, z0 + 1e-4)

    def heights(k):
        H = np.minimum(k * hf, max_height)
        return np.where(H < 1.5 * s, 0.0, H)  # no sparse single-grain fringe: >= 1.5 layers or nothing

    def count(k):
        return int((zj - z0 < heights(k)[:, None]).sum())

    cap = count(1e9)
    if cap < N:
        raise ValueError(f"granular.num_particles={N}: at most {cap} fit in the tray below {max_height:.3f} m at this density")
    lo, hi = 0.0, 1.0
    while count(hi) < N:
        hi *= 2
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if count(mid) >= N:
            hi = mid
        else:
            lo = mid
    H = heights(hi)
    inside = zj - z0 < H[:, None]
    ci, zi = np.nonzero(inside)
    depth_below = H[ci] - (zj[ci, zi] - z0)
    order = np.argsort(-depth_below, kind="stable")[:N]
    ci, zi = ci[order], zi[order]
    pts = np.stack([cols[ci, 0], cols[ci, 1], zj[ci, zi]], axis=-1)
    return pts, pile
