"""rope-hang's success check: is the released, settled rope hanging over the stand's peg? (numpy)

``find_peg(obstacles)`` picks the peg among an env's obstacles; ``rope_hang_success(scene, peg, radius,
held)`` measures the four conditions (on the peg, both sides hanging, not through it, released).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from defwam import metrics

__all__ = ["Peg", "find_peg", "rope_hang_success"]


@dataclass
class Peg:
    """A (roughly horizontal) cylindrical peg: centre (3,), unit axis (3,), radius and half length, metres."""

    center: np.ndarray
    axis: np.ndarray
    radius: float
    half_length: float

    def __post_init__(self):
        self.center = np.asarray(self.center, dtype=np.float64).reshape(3)
        a = np.asarray(self.axis, dtype=np.float64).reshape(3)
        n = np.linalg.norm(a)
        if not np.isfinite(n) or n < 1e-9:
            raise ValueError(f"Peg.axis must be a non-zero vector, got {a}")
        self.axis = a / n
        if not self.radius > 0:
            raise ValueError(f"Peg.radius must be positive, got {self.radius}")
        if not self.half_length > 0:
            raise ValueError(f"Peg.half_length must be positive, got {self.half_length}")
        if abs(self.axis[2]) > 0.9:
            raise ValueError(f"Peg.axis {self.axis} is nearly vertical; the hang check needs a horizontal-ish peg")

    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(axis a, up u, side n): u = world z made perpendicular to a; n = a x u (horizontal)."""
        a = self.axis
        u = np.array([0.0, 0.0, 1.0]) - a[2] * a
        u /= np.linalg.norm(u)
        n = np.cross(a, u)
        return a, u, n


def find_peg(obstacles) -> Peg:
    """The peg among an env's obstacle descriptions (``Obstacle`` objects or their ``to_dict()``).

    Picks the obstacle named like "peg" (else the only capsule / cylinder). Raises ValueError if none.
    """
    items = list(obstacles or [])
    if items and isinstance(items[0], (list, tuple)):  # per-environment lists: take env 0
        items = list(items[0])
    cands = []
    for o in items:
        d = o if isinstance(o, dict) else o.to_dict()
        kind = d.get("type", d.get("kind"))
        if kind in ("capsule", "cylinder"):
            cands.append(d)
    named = [d for d in cands if "peg" in str(d.get("name", "")).lower()]
    pick = named or cands
    if len(pick) != 1:
        raise ValueError(f"cannot identify the peg among obstacles {[ (d.get('name'), d.get('type')) for d in cands]}")
    d = pick[0]
    return Peg(center=d["position"], axis=d["axis"], radius=float(d["radius"]), half_length=float(d["half_length"]))


def _rope_samples(p: np.ndarray, per_segment: int = 3) -> np.ndarray:
    """Bead centres plus points along each segment between consecutive beads (chain order)."""
    if p.shape[0] < 2 or per_segment <= 0:
        return p
    s = np.linspace(0, 1, per_segment + 2)[1:-1]
    seg = p[:-1, None, :] * (1 - s)[None, :, None] + p[1:, None, :] * s[None, :, None]
    return np.concatenate([p, seg.reshape(-1, 3)])


def rope_hang_success(scene_points, peg: Peg, particle_radius: float, held=None,
                      contact_tol: float = 0.004, axial_margin: float = 0.01) -> tuple[bool, dict]:
    """Is the rope hanging over the peg? Measured on the settled, released rope.

    scene_points: (N, 3) bead centres in chain order; peg: :class:`Peg`; particle_radius: bead radius (m);
    held: optional (N,) bool, beads still attached to the gripper (any -> failure).

    In the peg frame (axis a, up u = world z perpendicular to a, side n = a x u), for a bead at offset
    ``r = p - center`` with axial coordinate ``s = r.a``, radial distance ``rho = |r - s a|``:

    1. ``on_peg``: at least one bead rests on the top: ``|s| <= half_length``, ``r.u > 0`` and
       ``rho <= radius + particle_radius + contact_tol``.
    2. ``both_sides``: beads hang on both sides of the peg: at least one with ``r.n > radius`` and one with
       ``r.n < -radius``, each below the peg's axis (``r.u < 0``: hanging down) and within ``half_length +
       axial_margin + 0.2 m`` of the centre along the axis (the hanging part may swing off the end a bit).
    3. ``no_penetration``: no bead centre and no point on a segment between consecutive beads lies inside
       the peg cylinder (``rho < radius`` and ``|s| <= half_length``) - a rope "through" the peg fails.
    4. ``released``: no bead is held.

    Returns ``(success, details)`` with the four booleans and counts.
    """
    p = metrics.as_cloud(scene_points, "scene_points")
    a, u, n = peg.frame()
    rel = p - peg.center
    s = rel @ a
    perp = rel - s[:, None] * a
    rho = np.linalg.norm(perp, axis=1)
    up = rel @ u
    side = rel @ n
    within = np.abs(s) <= peg.half_length
    contact = within & (up > 0) & (rho <= peg.radius + particle_radius + contact_tol)
    near_axis = np.abs(s) <= peg.half_length + axial_margin + 0.2
    below_axis = up < 0.0
    pos_side = near_axis & below_axis & (side > peg.radius)
    neg_side = near_axis & below_axis & (side < -peg.radius)
    samples = _rope_samples(p)
    rs = samples - peg.center
    ss = rs @ a
    rho_s = np.linalg.norm(rs - ss[:, None] * a, axis=1)
    inside = (np.abs(ss) <= peg.half_length) & (rho_s < peg.radius)
    released = True if held is None else not bool(np.asarray(held, dtype=bool).any())
    details = {
        "on_peg": bool(contact.any()),
        "both_sides": bool(pos_side.any() and neg_side.any()),
        "no_penetration": not bool(inside.any()),
        "released": released,
        "num_contact": int(contact.sum()),
        "num_side_pos": int(pos_side.sum()),
        "num_side_neg": int(neg_side.sum()),
        "num_inside_samples": int(inside.sum()),
    }
    ok = details["on_peg"] and details["both_sides"] and details["no_penetration"] and released
    return bool(ok), details
