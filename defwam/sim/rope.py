"""XPBD rope for E batched environments (Warp, CPU and CUDA from the same kernel).

Model: a chain of N overlapping beads (radius r, segment rest length L0 = length / (N - 1)) with
- stretch distance constraints between neighbours (compliance ``stretch_compliance``; 0 = inextensible),
- bending distance constraints i <-> i+2 with rest length 2 L0 (compliance ``bend_compliance``),
- global drag, gravity, the table plane z = 0 with Coulomb friction (position-level, static + kinetic),
- analytic static obstacles (box / capsule / cylinder SDFs) and moving kinematic boxes (gripper fingers)
  with friction relative to the moving surface; all contacts are projected in every Gauss-Seidel
  iteration of every substep, so per-substep motion well below the bead radius cannot tunnel,
- bead-bead repulsion between non-neighbouring beads (once per substep, chain skipping),
- kinematic attachment: held beads follow a per-environment attach frame (w = 0 in the constraints).

One Warp thread owns one environment and runs every substep of a control frame (Gauss-Seidel sweeps in
alternating directions), so a frame is ONE kernel launch for all E environments, and results do not depend
on E or on thread scheduling (bit-for-bit repeatable on CPU and CUDA).
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from defwam.sim.config import RopeConfig
from defwam.sim.sdf import sdf_box, sdf_world

wp.config.quiet = True  # (Warp < 1.19)
if getattr(wp.config, "log_level", 0) < 30:  # Warp 1.19: no INFO messages (module loads)
    wp.config.log_level = 30
wp.set_module_options({"enable_backward": False})


@wp.func
def _contact(x: wp.vec3, xp: wp.vec3, n: wp.vec3, d: float, radius: float, mu: float, surf_disp: wp.vec3) -> wp.vec3:
    """Project bead x out of a surface (normal n, distance d of its centre) and apply Coulomb friction to
    its displacement this substep relative to the surface point (surf_disp)."""
    pen = radius - d
    x = x + n * pen
    rel = (x - xp) - surf_disp
    rel_t = rel - n * wp.dot(rel, n)
    lt = wp.length(rel_t)
    if lt > 0.0:
        if lt <= mu * pen:
            x = x - rel_t
        else:
            x = x - rel_t * (mu * pen / lt)
    return x


@wp.kernel
def rope_frame_kernel(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    x_prev: wp.array(dtype=wp.vec3),
    held: wp.array(dtype=wp.int32),
    held_local: wp.array(dtype=wp.vec3),
    lam_s: wp.array(dtype=float),
    lam_b: wp.array(dtype=float),
    nrm_s: wp.array(dtype=wp.vec3),
    cp_s: wp.array(dtype=float),
    dp_s: wp.array(dtype=float),
    att_p0: wp.array(dtype=wp.vec3),
    att_q0: wp.array(dtype=wp.quat),
    att_p1: wp.array(dtype=wp.vec3),
    att_q1: wp.array(dtype=wp.quat),
    box_p0: wp.array(dtype=wp.vec3),
    box_q0: wp.array(dtype=wp.quat),
    box_p1: wp.array(dtype=wp.vec3),
    box_q1: wp.array(dtype=wp.quat),
    box_h: wp.array(dtype=wp.vec3),
    box_bound: wp.array(dtype=float),
    bc_p: wp.array(dtype=wp.vec3),
    bc_q: wp.array(dtype=wp.quat),
    bpv_p: wp.array(dtype=wp.vec3),
    bpv_q: wp.array(dtype=wp.quat),
    num_boxes: int,
    obs_kind: wp.array(dtype=wp.int32),
    obs_pos: wp.array(dtype=wp.vec3),
    obs_rot: wp.array(dtype=wp.quat),
    obs_size: wp.array(dtype=wp.vec3),
    obs_bound: wp.array(dtype=float),
    num_obs: int,
    n: int,
    rest: float,
    radius: float,
    inv_mass: float,
    alpha_s: float,
    alpha_b: float,
    dt: float,
    substeps: int,
    iterations: int,
    gravity: wp.vec3,
    drag: float,
    mu_ground: float,
    mu_obs: float,
    max_speed: float,
    self_collision: int,
    self_gap: int,
):
    e = wp.tid()
    base = e * n
    damp = wp.exp(-drag * dt)
    at_s = alpha_s / (dt * dt)
    at_b = alpha_b / (dt * dt)
    rest_b = 2.0 * rest
    for s in range(substeps):
        a = float(s + 1) / float(substeps)
        a_prev = float(s) / float(substeps)
        ap = att_p0[e] * (1.0 - a) + att_p1[e] * a
        aq = wp.quat_slerp(att_q0[e], att_q1[e], a)
        # box poses at the end / start of this substep (scratch, computed once per substep)
        for b in range(num_boxes):
            bi = e * num_boxes + b
            bc_p[bi] = box_p0[bi] * (1.0 - a) + box_p1[bi] * a
            bc_q[bi] = wp.quat_slerp(box_q0[bi], box_q1[bi], a)
            bpv_p[bi] = box_p0[bi] * (1.0 - a_prev) + box_p1[bi] * a_prev
            bpv_q[bi] = wp.quat_slerp(box_q0[bi], box_q1[bi], a_prev)
        # ---- predict
        for i in range(n):
            j = base + i
            x_prev[j] = x[j]
            if held[j] != 0:
                xh = ap + wp.quat_rotate(aq, held_local[j])
                x[j] = wp.vec3(xh[0], xh[1], wp.max(xh[2], radius))  # held beads stay above the table
            else:
                vj = v[j] * damp + gravity * dt
                x[j] = x[j] + vj * dt
        for i in range(n - 1):
            lam_s[e * (n - 1) + i] = 0.0
        for i in range(n - 2):
            lam_b[e * (n - 2) + i] = 0.0
        # ---- Gauss-Seidel iterations
        # the last pass (it == iterations) only projects contacts, so no substep ends inside a shape
        for it in range(iterations + 1):
            fwd = it % 2 == 0
            # ---- contacts: table, obstacles, moving boxes. Table and finger friction act in the first
            # pass only (on the predicted motion: Coulomb friction on the velocity), obstacle friction in
            # every pass but the last (so a rope draped over a peg holds by friction, capstan-like); the
            # last pass only projects. Friction in the last pass would undo the constraint solve and
            # stretch dragged / wrapped ropes.
            mu_g = mu_ground
            mu_o = mu_obs
            mu_b = mu_obs
            if it > 0:
                mu_g = 0.0
                mu_b = 0.0
            if it == iterations:
                mu_o = 0.0
            for i in range(n):
                j = base + i
                if held[j] == 0:
                    xj = x[j]
                    xp = x_prev[j]
                    for o in range(num_obs):
                        oi = e * num_obs + o
                        kind = obs_kind[oi]
                        if kind >= 0 and wp.length(xj - obs_pos[oi]) < obs_bound[oi] + radius:
                            r = sdf_world(kind, xj, obs_pos[oi], obs_rot[oi], obs_size[oi])
                            if r[3] < radius:
                                xj = _contact(xj, xp, wp.vec3(r[0], r[1], r[2]), r[3], radius, mu_o, wp.vec3(0.0, 0.0, 0.0))
                    for b in range(num_boxes):
                        bi = e * num_boxes + b
                        bp = bc_p[bi]
                        if wp.length(xj - bp) < box_bound[bi] + radius:
                            bq = bc_q[bi]
                            pl = wp.quat_rotate_inv(bq, xj - bp)
                            r = sdf_box(pl, box_h[bi])
                            if r[3] < radius:
                                nw = wp.quat_rotate(bq, wp.vec3(r[0], r[1], r[2]))
                                # displacement of the box material point under the bead during this substep
                                disp = xj - (bpv_p[bi] + wp.quat_rotate(bpv_q[bi], pl))
                                xj = _contact(xj, xp, nw, r[3], radius, mu_b, disp)
                    # the table last: a finger pressing a bead down cannot push it through the table
                    if xj[2] < radius:
                        xj = _contact(xj, xp, wp.vec3(0.0, 0.0, 1.0), xj[2], radius, mu_g, wp.vec3(0.0, 0.0, 0.0))
                    x[j] = xj
            if it == iterations:
                continue
            # ---- bead-bead repulsion (first iteration of every substep). Chain skipping: beads along the
            # chain are at most ~L0 apart, so if bead k is d away from bead i, none of the next
            # (d - 2 r) / (1.2 L0) beads can touch bead i either: O(N) checks for an uncoiled rope.
            if self_collision != 0 and it == 0:
                skip_len = 1.2 * rest
                for i in range(n):
                    ja = base + i
                    k = i + self_gap
                    while k < n:
                        jb = base + k
                        dv = x[ja] - x[jb]
                        l2 = wp.dot(dv, dv)
                        if l2 < 4.0 * radius * radius:
                            if l2 > 1.0e-18:
                                wa = inv_mass
                                wb = inv_mass
                                if held[ja] != 0:
                                    wa = 0.0
                                if held[jb] != 0:
                                    wb = 0.0
                                wsum = wa + wb
                                if wsum > 0.0:
                                    l = wp.sqrt(l2)
                                    corr = (2.0 * radius - l) / wsum
                                    nrm = dv / l
                                    x[ja] = x[ja] + nrm * (wa * corr)
                                    x[jb] = x[jb] - nrm * (wb * corr)
                            k += 1
                        else:
                            k += wp.max(1, int((wp.sqrt(l2) - 2.0 * radius) / skip_len))
            for k in range(n - 2):
                i = k
                if not fwd:
                    i = n - 3 - k
                ja = base + i
                jb = ja + 2
                wa = inv_mass
                wb = inv_mass
                if held[ja] != 0:
                    wa = 0.0
                if held[jb] != 0:
                    wb = 0.0
                wsum = wa + wb
                if wsum > 0.0:
                    dv = x[ja] - x[jb]
                    l = wp.length(dv)
                    if l > 1.0e-9 and l < rest_b:
                        nrm = dv / l
                        li = e * (n - 2) + i
                        dl = (-(l - rest_b) - at_b * lam_b[li]) / (wsum + at_b)
                        lam_b[li] = lam_b[li] + dl
                        x[ja] = x[ja] + nrm * (wa * dl)
                        x[jb] = x[jb] - nrm * (wb * dl)
            # stretch: one exact Newton step on the whole chain (tridiagonal J W J^T + alpha, Thomas)
            m = n - 1
            cb = e * m
            for k in range(m):
                ja = base + k
                dv = x[ja] - x[ja + 1]
                l = wp.length(dv)
                nk = wp.vec3(1.0, 0.0, 0.0)
                if l > 1.0e-9:
                    nk = dv / l
                nrm_s[cb + k] = nk
                wa = inv_mass
                wb = inv_mass
                if held[ja] != 0:
                    wa = 0.0
                if held[ja + 1] != 0:
                    wb = 0.0
                diag = wa + wb + at_s
                rhs = -(l - rest) - at_s * lam_s[cb + k]
                sub = float(0.0)
                if k > 0:
                    sub = -wa * wp.dot(nrm_s[cb + k - 1], nk)
                sup = float(0.0)
                if k < m - 1:
                    wn = inv_mass
                    if held[ja + 2] != 0:
                        wn = 0.0
                    dvn = x[ja + 1] - x[ja + 2]
                    ln = wp.length(dvn)
                    if ln > 1.0e-9:
                        sup = -wb * wp.dot(nk, dvn / ln)
                if diag < 1.0e-12:
                    diag = 1.0
                    rhs = 0.0
                    sub = 0.0
                    sup = 0.0
                denom = diag
                dprev = float(0.0)
                if k > 0:
                    denom = diag - sub * cp_s[cb + k - 1]
                    dprev = dp_s[cb + k - 1]
                cp_s[cb + k] = sup / denom
                dp_s[cb + k] = (rhs - sub * dprev) / denom
            for kk in range(m - 1):
                k = m - 2 - kk
                dp_s[cb + k] = dp_s[cb + k] - cp_s[cb + k] * dp_s[cb + k + 1]
            for k in range(m):
                lam_s[cb + k] = lam_s[cb + k] + dp_s[cb + k]
            for i in range(n):
                j = base + i
                if held[j] == 0:
                    dxj = wp.vec3(0.0, 0.0, 0.0)
                    if i < m:
                        dxj = dxj + nrm_s[cb + i] * dp_s[cb + i]
                    if i > 0:
                        dxj = dxj - nrm_s[cb + i - 1] * dp_s[cb + i - 1]
                    x[j] = x[j] + dxj * inv_mass
        # ---- velocities
        for i in range(n):
            j = base + i
            vj = (x[j] - x_prev[j]) / dt
            sp = wp.length(vj)
            if sp > max_speed and held[j] == 0:
                vj = vj * (max_speed / sp)
            v[j] = vj


def _quat_arr(q: np.ndarray, device) -> wp.array:
    return wp.array(np.ascontiguousarray(q, dtype=np.float32).reshape(-1, 4), dtype=wp.quat, device=device)


class RopeSim:
    """E batched XPBD ropes. Positions live in Warp arrays; ``positions()`` / ``velocities()`` return numpy
    (E, N, 3) views/copies. Colliders are given per frame as start/end poses (interpolated per substep).

    Args:
        cfg: rope settings.
        num_envs: E.
        device: Warp device ("cpu", "cuda", "cuda:0").
        max_boxes: moving kinematic boxes per environment (gripper fingers); 0 allowed.
        max_obstacles: static analytic obstacles per environment; 0 allowed.
    """

    def __init__(self, cfg: RopeConfig, num_envs: int, device: str = "cpu", max_boxes: int = 2, max_obstacles: int = 0):
        self.cfg = cfg
        self.E = int(num_envs)
        self.N = cfg.num_particles
        self.device = wp.get_device(device)
        self.num_boxes = int(max_boxes)
        self.num_obs = int(max_obstacles)
        E, N, d = self.E, self.N, self.device
        z3 = lambda k: wp.zeros(max(1, k), dtype=wp.vec3, device=d)  # noqa: E731
        self.x = z3(E * N)
        self.v = z3(E * N)
        self.x_prev = z3(E * N)
        self.held = wp.zeros(E * N, dtype=wp.int32, device=d)
        self.held_local = z3(E * N)
        self.lam_s = wp.zeros(E * (N - 1), dtype=float, device=d)
        self.lam_b = wp.zeros(E * (N - 2), dtype=float, device=d)
        self.nrm_s = z3(E * (N - 1))
        self.cp_s = wp.zeros(E * (N - 1), dtype=float, device=d)
        self.dp_s = wp.zeros(E * (N - 1), dtype=float, device=d)
        ident = np.tile(np.array([0, 0, 0, 1], np.float32), (E, 1))
        self.att_p0, self.att_p1 = z3(E), z3(E)
        self.att_q0, self.att_q1 = _quat_arr(ident, d), _quat_arr(ident, d)
        B = max(1, E * self.num_boxes)
        identb = np.tile(np.array([0, 0, 0, 1], np.float32), (B, 1))
        self.box_p0, self.box_p1 = z3(B), z3(B)
        self.box_q0, self.box_q1 = _quat_arr(identb, d), _quat_arr(identb, d)
        self.box_h = z3(B)
        self.box_bound = wp.zeros(B, dtype=float, device=d)
        self.bc_p, self.bpv_p = z3(B), z3(B)
        self.bc_q, self.bpv_q = _quat_arr(identb, d), _quat_arr(identb, d)
        K = max(1, E * self.num_obs)
        self.obs_kind = wp.array(np.full(K, -1, np.int32), dtype=wp.int32, device=d)
        self.obs_pos = z3(K)
        self.obs_rot = _quat_arr(np.tile(np.array([0, 0, 0, 1], np.float32), (K, 1)), d)
        self.obs_size = wp.array(np.ones((K, 3), np.float32), dtype=wp.vec3, device=d)
        self.obs_bound = wp.zeros(K, dtype=float, device=d)
        self._held_np = np.zeros((E, N), bool)
        self.self_gap = int(math.ceil(2 * cfg.radius / cfg.segment_length)) + 1

    # ------------------------------------------------------------------ state
    def set_state(self, positions: np.ndarray, velocities: np.ndarray | None = None) -> None:
        """positions, velocities: (E, N, 3) metres, m/s. Clears all attachments."""
        p = np.asarray(positions, np.float32).reshape(self.E * self.N, 3)
        if not np.all(np.isfinite(p)):
            raise ValueError("rope positions contain NaN/inf")
        vel = np.zeros_like(p) if velocities is None else np.asarray(velocities, np.float32).reshape(self.E * self.N, 3)
        self.x.assign(p)
        self.x_prev.assign(p)
        self.v.assign(vel)
        self.release(np.ones(self.E, bool))

    def positions(self) -> np.ndarray:
        """(E, N, 3) float32 copy of the bead positions."""
        return self.x.numpy().reshape(self.E, self.N, 3).copy()

    def velocities(self) -> np.ndarray:
        """(E, N, 3) float32 copy of the bead velocities."""
        return self.v.numpy().reshape(self.E, self.N, 3).copy()

    @property
    def held_mask(self) -> np.ndarray:
        """(E, N) bool copy: beads attached to their environment's attach frame."""
        return self._held_np.copy()

    def set_obstacles(self, packed: dict) -> None:
        """packed: output of ``obstacles.pack_obstacles`` with K == max_obstacles."""
        if self.num_obs == 0:
            return
        if packed["K"] != self.num_obs or packed["kind"].shape[0] != self.E * self.num_obs:
            raise ValueError("obstacle arrays do not match (E, max_obstacles)")
        self.obs_kind.assign(packed["kind"])
        self.obs_pos.assign(packed["pos"])
        self.obs_rot.assign(packed["quat"])
        self.obs_size.assign(packed["size"])
        self.obs_bound.assign(_bounding_radius(packed["kind"], packed["size"]))

    # ------------------------------------------------------------------ grasp
    def attach(self, mask: np.ndarray, frame_pos: np.ndarray, frame_quat_xyzw: np.ndarray) -> None:
        """Attach beads mask (E, N) bool to the frames (E, 3) / (E, 4) (in addition to beads already held);
        their current positions are stored in the frame's local coordinates."""
        mask = np.asarray(mask, bool) & ~self._held_np
        if not mask.any():
            return
        x = self.x.numpy().reshape(self.E, self.N, 3)
        loc = self.held_local.numpy().reshape(self.E, self.N, 3).copy()
        for e in np.nonzero(mask.any(axis=1))[0]:
            R = _quat_xyzw_to_matrix(frame_quat_xyzw[e])
            loc[e, mask[e]] = (x[e, mask[e]] - frame_pos[e]) @ R
        self._held_np |= mask
        self.held_local.assign(loc.reshape(-1, 3).astype(np.float32))
        self.held.assign(self._held_np.reshape(-1).astype(np.int32))

    def release(self, env_mask: np.ndarray) -> None:
        """Drop every bead held in the environments env_mask (E,) bool (they keep their velocity)."""
        env_mask = np.asarray(env_mask, bool)
        if not self._held_np[env_mask].any():
            return
        self._held_np[env_mask] = False
        self.held.assign(self._held_np.reshape(-1).astype(np.int32))

    # ------------------------------------------------------------------ step
    def set_attach_frames(self, p0: np.ndarray, q0: np.ndarray, p1: np.ndarray, q1: np.ndarray) -> None:
        """Attach frame poses at the start / end of the next frame: (E, 3) positions, (E, 4) quats xyzw."""
        self.att_p0.assign(np.asarray(p0, np.float32).reshape(self.E, 3))
        self.att_p1.assign(np.asarray(p1, np.float32).reshape(self.E, 3))
        self.att_q0.assign(np.asarray(q0, np.float32).reshape(self.E, 4))
        self.att_q1.assign(np.asarray(q1, np.float32).reshape(self.E, 4))

    def set_boxes(self, p0: np.ndarray, q0: np.ndarray, p1: np.ndarray, q1: np.ndarray, half: np.ndarray) -> None:
        """Moving box colliders for the next frame: positions (E, B, 3), quats xyzw (E, B, 4) at the start and
        end of the frame (interpolated per substep), half extents (E, B, 3); B == max_boxes."""
        B = self.num_boxes
        if B == 0:
            return
        self.box_p0.assign(np.asarray(p0, np.float32).reshape(self.E * B, 3))
        self.box_p1.assign(np.asarray(p1, np.float32).reshape(self.E * B, 3))
        self.box_q0.assign(np.asarray(q0, np.float32).reshape(self.E * B, 4))
        self.box_q1.assign(np.asarray(q1, np.float32).reshape(self.E * B, 4))
        h = np.asarray(half, np.float32).reshape(self.E * B, 3)
        self.box_h.assign(h)
        self.box_bound.assign(np.linalg.norm(h, axis=1).astype(np.float32) + 1e-4)

    def step_frame(self, frame_dt: float = 0.1) -> None:
        """Advance every environment by one control frame (``cfg.substeps`` substeps, one kernel launch)."""
        c = self.cfg
        dt = frame_dt / c.substeps
        wp.launch(
            rope_frame_kernel,
            dim=self.E,
            inputs=[
                self.x, self.v, self.x_prev, self.held, self.held_local, self.lam_s, self.lam_b, self.nrm_s, self.cp_s, self.dp_s,
                self.att_p0, self.att_q0, self.att_p1, self.att_q1,
                self.box_p0, self.box_q0, self.box_p1, self.box_q1, self.box_h, self.box_bound,
                self.bc_p, self.bc_q, self.bpv_p, self.bpv_q, self.num_boxes,
                self.obs_kind, self.obs_pos, self.obs_rot, self.obs_size, self.obs_bound, self.num_obs,
                self.N, c.segment_length, c.radius, self.N / c.mass, c.stretch_compliance, c.bend_compliance,
                dt, c.substeps, c.iterations, wp.vec3(0.0, 0.0, -9.81), c.drag, c.ground_friction,
                c.obstacle_friction, c.max_speed, int(c.self_collision), self.self_gap,
            ],
            device=self.device,
        )


def _quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _bounding_radius(kind: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Radius of a sphere around each shape's centre that contains it (for a cheap contact pre-check)."""
    size = np.asarray(size, np.float64)
    box = np.linalg.norm(size, axis=1)
    cap = size[:, 0] + size[:, 1]
    cyl = np.hypot(size[:, 0], size[:, 1])
    r = np.where(kind == 0, box, np.where(kind == 1, cap, cyl))
    return (r + 1e-4).astype(np.float32)
