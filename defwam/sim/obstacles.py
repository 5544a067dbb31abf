"""Analytic rigid obstacles: descriptions, surface point sampling and the kernels' packed arrays (numpy only; their
Warp signed distances are :mod:`defwam.sim.sdf`).

Shapes are given in their own frame: ``box`` with half extents (hx, hy, hz); ``capsule`` and ``cylinder``
along the local z axis with ``radius`` and ``half_length`` (capsule: half length of the core segment;
cylinder: half height). Pose = world position + unit quaternion (w, x, y, z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KINDS = {"box": 0, "capsule": 1, "cylinder": 2}


@dataclass
class Obstacle:
    """One analytic obstacle.

    kind: "box" | "capsule" | "cylinder".
    position: (3,) world position of the shape centre, metres.
    quat_wxyz: (4,) unit quaternion (w, x, y, z), local -> world rotation.
    size: (3,) box half extents (hx, hy, hz); capsule / cylinder (radius, half_length, 0), axis = local z.
    name: label for the UI ("stand_base", "peg", ...).
    """

    kind: str
    position: np.ndarray
    quat_wxyz: np.ndarray
    size: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"Obstacle.kind={self.kind!r}: one of {sorted(KINDS)}")
        self.position = np.asarray(self.position, dtype=np.float64).reshape(3)
        q = np.asarray(self.quat_wxyz, dtype=np.float64).reshape(4)
        n = np.linalg.norm(q)
        if not np.isfinite(n) or n < 1e-8:
            raise ValueError(f"Obstacle.quat_wxyz={q}: not a rotation")
        self.quat_wxyz = q / n
        self.size = np.asarray(self.size, dtype=np.float64).reshape(3)
        if self.kind == "box" and not np.all(self.size > 0):
            raise ValueError(f"Obstacle.size={self.size}: box half extents must be positive")
        if self.kind != "box" and not (self.size[0] > 0 and self.size[1] >= 0):
            raise ValueError(f"Obstacle.size={self.size}: need radius > 0 and half_length >= 0")

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) local -> world rotation matrix."""
        return quat_to_matrix(self.quat_wxyz)

    def to_dict(self) -> dict:
        """JSON-friendly description for the UI: type, pose and size."""
        d = {"name": self.name, "type": self.kind, "position": self.position.tolist(), "quat_wxyz": self.quat_wxyz.tolist()}
        if self.kind == "box":
            d["half_extents"] = self.size.tolist()
        else:
            d["radius"] = float(self.size[0])
            d["half_length"] = float(self.size[1])
            d["axis"] = (self.rotation[:, 2]).tolist()
        return d

    def area(self) -> float:
        s = self.size
        if self.kind == "box":
            return 8.0 * (s[0] * s[1] + s[1] * s[2] + s[0] * s[2])
        r, h = s[0], s[1]
        if self.kind == "cylinder":
            return 2 * np.pi * r * (2 * h) + 2 * np.pi * r * r
        return 2 * np.pi * r * (2 * h) + 4 * np.pi * r * r

    def sample_surface(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) points uniformly on the surface, world frame."""
        s = self.size
        if n <= 0:
            return np.zeros((0, 3))
        if self.kind == "box":
            areas = np.array([s[1] * s[2], s[1] * s[2], s[0] * s[2], s[0] * s[2], s[0] * s[1], s[0] * s[1]])
            face = rng.choice(6, size=n, p=areas / areas.sum())
            p = rng.uniform(-1, 1, size=(n, 3)) * s
            axis = face // 2
            sign = np.where(face % 2 == 0, 1.0, -1.0)
            p[np.arange(n), axis] = sign * s[axis]
        else:
            r, h = s[0], s[1]
            side = 2 * np.pi * r * 2 * h
            ends = 2 * np.pi * r * r if self.kind == "cylinder" else 4 * np.pi * r * r
            on_side = rng.uniform(size=n) < side / (side + ends)
            th = rng.uniform(0, 2 * np.pi, size=n)
            p = np.zeros((n, 3))
            p[:, 0], p[:, 1] = r * np.cos(th), r * np.sin(th)
            p[:, 2] = rng.uniform(-h, h, size=n)
            m = ~on_side
            k = int(m.sum())
            if self.kind == "cylinder":
                rr = r * np.sqrt(rng.uniform(size=k))
                p[m, 0], p[m, 1] = rr * np.cos(th[m]), rr * np.sin(th[m])
                p[m, 2] = np.where(rng.uniform(size=k) < 0.5, h, -h)
            else:
                d = rng.normal(size=(k, 3))
                d /= np.linalg.norm(d, axis=1, keepdims=True)
                p[m] = r * d
                p[m, 2] += np.where(d[:, 2] >= 0, h, -h)
        return p @ self.rotation.T + self.position

    def sdf(self, x: np.ndarray) -> np.ndarray:
        """Signed distance (numpy) of world points x (..., 3); negative inside. For tests and the UI."""
        p = (np.asarray(x, dtype=np.float64) - self.position) @ self.rotation
        s = self.size
        if self.kind == "box":
            q = np.abs(p) - s
            return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)
        r, h = s[0], s[1]
        if self.kind == "capsule":
            z = np.clip(p[..., 2], -h, h)
            c = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=-1)
            return np.linalg.norm(p - c, axis=-1) - r
        q0 = np.linalg.norm(p[..., :2], axis=-1) - r
        q1 = np.abs(p[..., 2]) - h
        return np.minimum(np.maximum(q0, q1), 0) + np.hypot(np.maximum(q0, 0), np.maximum(q1, 0))


def quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q_wxyz, dtype=np.float64)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (x, y, z, w) with w >= 0 (vectorised
    Shepperd: each matrix uses the numerically largest of w, x, y, z as pivot)."""
    R = np.asarray(R, dtype=np.float64)
    shp = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], axis=1)  # pivot: 4w^2-1, 4x^2-1, ... up to a common offset
    k = np.argmax(cand, axis=1)
    q = np.zeros((m.shape[0], 4))
    s0 = np.sqrt(np.maximum(1.0 + tr, 1e-12)) * 2  # k == 0 (w)
    s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-12)) * 2
    s2 = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-12)) * 2
    s3 = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-12)) * 2
    d21, d02, d10 = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]
    a01, a02, a12 = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]
    opts = [
        np.stack([d21 / s0, d02 / s0, d10 / s0, 0.25 * s0], 1),
        np.stack([0.25 * s1, a01 / s1, a02 / s1, d21 / s1], 1),
        np.stack([a01 / s2, 0.25 * s2, a12 / s2, d02 / s2], 1),
        np.stack([a02 / s3, a12 / s3, 0.25 * s3, d10 / s3], 1),
    ]
    for i in range(4):
        q = np.where((k == i)[:, None], opts[i], q)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(q[:, 3:4] < 0, -q, q)
    return q.reshape(*shp, 4)


def sample_obstacle_points(obstacles: list[Obstacle], n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) float32 points spread over all obstacles by area (zeros((0, 3)) without obstacles)."""
    if not obstacles or n == 0:
        return np.zeros((0, 3), np.float32)
    areas = np.array([o.area() for o in obstacles])
    out = []
    for k, o in enumerate(obstacles):  # oversample, drop points buried inside another obstacle
        p = o.sample_surface(int(np.ceil(2.0 * n * areas[k] / areas.sum())) + 4, rng)
        others = [q for j, q in enumerate(obstacles) if j != k]
        if others:
            p = p[np.min(np.stack([q.sdf(p) for q in others]), axis=0) > 1e-4]
        out.append(p)
    allp = np.concatenate(out)
    w = np.concatenate([np.full(len(p), areas[k] / max(len(p), 1)) for k, p in enumerate(out)])
    idx = rng.choice(len(allp), size=n, replace=len(allp) < n, p=w / w.sum())
    return allp[np.sort(idx)].astype(np.float32)


def pack_obstacles(per_env: list[list[Obstacle]], max_obstacles: int) -> dict[str, np.ndarray]:
    """Flat arrays (E * K) for the kernels: kind int32 (-1 = empty slot), pos (3), quat xyzw (4), size (3)."""
    E = len(per_env)
    K = max(1, max_obstacles)
    kind = np.full((E * K,), -1, np.int32)
    pos = np.zeros((E * K, 3), np.float32)
    quat = np.tile(np.array([0, 0, 0, 1], np.float32), (E * K, 1))
    size = np.ones((E * K, 3), np.float32)
    for e, obs in enumerate(per_env):
        if len(obs) > K:
            raise ValueError(f"{len(obs)} obstacles exceed max_obstacles={K}")
        for k, o in enumerate(obs):
            i = e * K + k
            kind[i] = KINDS[o.kind]
            pos[i] = o.position
            w, x, y, z = o.quat_wxyz
            quat[i] = (x, y, z, w)
            size[i] = o.size
    return {"kind": kind, "pos": pos, "quat": quat, "size": size, "K": K}
