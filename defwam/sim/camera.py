"""Virtual pinhole depth camera: which particles are visible (partial observation).

Every point (scene particles, robot points, obstacle points) is rasterized as a disc of its radius into a
per-environment depth buffer (front depth = axial depth - radius, ``atomic_min``, order independent, so the
result is deterministic); a scene particle is visible if its front depth at its own centre pixel is within
``depth_tolerance`` of the buffer. Robot and obstacle points only occlude. One kernel launch rasterizes all
E environments, one more tests visibility.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from defwam.sim.config import CameraConfig

wp.config.quiet = True  # (Warp < 1.19)
if getattr(wp.config, "log_level", 0) < 30:  # Warp 1.19: no INFO messages (module loads)
    wp.config.log_level = 30
wp.set_module_options({"enable_backward": False})

_MAX_PIX_RADIUS = 24


@wp.func
def _project(p: wp.vec3, eye: wp.vec3, right: wp.vec3, up: wp.vec3, fwd: wp.vec3, f: float, cx: float, cy: float) -> wp.vec3:
    d = p - eye
    zc = wp.dot(d, fwd)
    u = cx + f * wp.dot(d, right) / zc
    v = cy - f * wp.dot(d, up) / zc
    return wp.vec3(u, v, zc)


@wp.kernel
def raster_kernel(
    pts: wp.array(dtype=wp.vec3),
    rad: wp.array(dtype=float),
    n_per_env: int,
    depth: wp.array3d(dtype=float),
    eye: wp.vec3, right: wp.vec3, up: wp.vec3, fwd: wp.vec3,
    f: float, cx: float, cy: float, near: float, width: int, height: int,
):
    tid = wp.tid()
    e = tid / n_per_env
    r = rad[tid % n_per_env]
    q = _project(pts[tid], eye, right, up, fwd, f, cx, cy)
    zc = q[2]
    if zc <= near:
        return
    zf = zc - r
    pr = wp.min(f * r / zc, float(_MAX_PIX_RADIUS))
    rr = (pr + 0.5) * (pr + 0.5)
    u0 = int(wp.floor(q[0] - pr))
    u1 = int(wp.floor(q[0] + pr))
    v0 = int(wp.floor(q[1] - pr))
    v1 = int(wp.floor(q[1] + pr))
    for vv in range(v0, v1 + 1):
        for uu in range(u0, u1 + 1):
            if uu >= 0 and uu < width and vv >= 0 and vv < height:
                du = float(uu) + 0.5 - q[0]
                dv = float(vv) + 0.5 - q[1]
                if du * du + dv * dv <= rr or (uu == int(wp.floor(q[0])) and vv == int(wp.floor(q[1]))):
                    wp.atomic_min(depth, e, vv, uu, zf)


@wp.kernel
def visible_kernel(
    pts: wp.array(dtype=wp.vec3),
    rad: wp.array(dtype=float),
    n_per_env: int,
    n_scene: int,
    depth: wp.array3d(dtype=float),
    eye: wp.vec3, right: wp.vec3, up: wp.vec3, fwd: wp.vec3,
    f: float, cx: float, cy: float, near: float, width: int, height: int, tol: float,
    out: wp.array(dtype=wp.int32),
):
    tid = wp.tid()
    e = tid / n_scene
    i = tid % n_scene
    j = e * n_per_env + i
    q = _project(pts[j], eye, right, up, fwd, f, cx, cy)
    out[tid] = 0
    if q[2] <= near:
        return
    uu = int(wp.floor(q[0]))
    vv = int(wp.floor(q[1]))
    if uu < 0 or uu >= width or vv < 0 or vv >= height:
        return
    if q[2] - rad[i] <= depth[e, vv, uu] + tol:
        out[tid] = 1


class DepthCamera:
    """Batched visibility test. ``visible(scene (E, N_s, 3), occluders [(E, M, 3) arrays], radii)``."""

    def __init__(self, cfg: CameraConfig, num_envs: int, device: str = "cpu"):
        self.cfg = cfg
        self.E = int(num_envs)
        self.device = wp.get_device(device)
        eye = np.asarray(cfg.eye, np.float64)
        fwd = np.asarray(cfg.target, np.float64) - eye
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, np.asarray(cfg.up, np.float64))
        if np.linalg.norm(right) < 1e-6:
            right = np.cross(fwd, np.array([0.0, 1.0, 0.0]))
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        self.eye, self.fwd, self.right, self.up = eye, fwd, right, up
        self.f = (cfg.height / 2) / math.tan(math.radians(cfg.fov_deg) / 2)
        self.cx, self.cy = cfg.width / 2, cfg.height / 2
        self.depth = wp.zeros((self.E, cfg.height, cfg.width), dtype=float, device=self.device)
        self._cache: dict = {}

    def _params(self):
        v = lambda a: wp.vec3(*[float(t) for t in a])  # noqa: E731
        return v(self.eye), v(self.right), v(self.up), v(self.fwd), float(self.f), float(self.cx), float(self.cy), 1e-3, self.cfg.width, self.cfg.height

    def visible(self, scene: np.ndarray, scene_radius: float, occluders: list[tuple[np.ndarray, float]]) -> np.ndarray:
        """scene: (E, N_s, 3) metres; occluders: [(points (E, M, 3), radius metres)] -> (E, N_s) bool."""
        E, Ns = scene.shape[0], scene.shape[1]
        parts = [np.asarray(scene, np.float32)] + [np.asarray(p, np.float32).reshape(E, -1, 3) for p, _ in occluders]
        radii = [np.full(Ns, scene_radius, np.float32)] + [np.full(p.shape[1], r, np.float32) for p, (_, r) in zip(parts[1:], occluders)]
        pts = np.concatenate(parts, axis=1)
        rad = np.concatenate(radii)
        P = pts.shape[1]
        key = (P, Ns)
        if key not in self._cache:
            self._cache = {key: (wp.zeros(E * P, dtype=wp.vec3, device=self.device), wp.zeros(P, dtype=float, device=self.device),
                                 wp.zeros(E * Ns, dtype=wp.int32, device=self.device))}
        wpts, wrad, out = self._cache[key]
        wpts.assign(pts.reshape(-1, 3))
        wrad.assign(rad)
        self.depth.fill_(1.0e9)
        prm = self._params()
        wp.launch(raster_kernel, dim=E * P, inputs=[wpts, wrad, P, self.depth, *prm], device=self.device)
        wp.launch(visible_kernel, dim=E * Ns, inputs=[wpts, wrad, P, Ns, self.depth, *prm, float(self.cfg.depth_tolerance), out], device=self.device)
        return out.numpy().reshape(E, Ns).astype(bool)

    def depth_image(self) -> np.ndarray:
        """(E, H, W) float32 front depth of the last call (inf where empty), metres along the optical axis."""
        d = self.depth.numpy().copy()
        d[d >= 1e8] = np.inf
        return d
