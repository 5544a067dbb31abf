"""3D MLS-MPM sand for E batched environments (Warp, CPU and CUDA from the same kernels).

Per substep (docs: /work/shared/notes/SIMULATION_NOTES.md section A):
1. zero the grid (memset),
2. P2G (one thread per particle of every environment): trial F = (I + dt C) F, Drucker-Prager return
   mapping in log-strain space with volume correction (Klar 2016 / Tampubolon 2017), StVK-Hencky Kirchhoff
   stress, APIC scatter of mass and momentum into the particle's environment grid (E, nx, ny, nz),
3. grid update (one thread per node): gravity; tray floor / walls (separate + Coulomb friction); the paddle
   as a moving kinematic box (signed distance inflated by half a cell, velocity relative to the paddle,
   Coulomb friction, no penetration),
4. G2P: APIC gather, advection, particles inside the paddle pushed out, positions clamped into the tray.

Float atomics in P2G run single-threaded on CPU (fixed order: bit-for-bit repeatable); on CUDA the order
of the adds may vary in the last bits between runs.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from defwam.sim.config import GranularConfig
from defwam.sim.sdf import sdf_box

wp.config.quiet = True  # (Warp < 1.19)
if getattr(wp.config, "log_level", 0) < 30:  # Warp 1.19: no INFO messages (module loads)
    wp.config.log_level = 30
wp.set_module_options({"enable_backward": False})


@wp.func
def _bspline_w(f: float) -> wp.vec3:
    return wp.vec3(0.5 * (1.5 - f) * (1.5 - f), 0.75 - (f - 1.0) * (f - 1.0), 0.5 * (f - 0.5) * (f - 0.5))


@wp.func
def _jacobi_rot(B: wp.mat33, V: wp.mat33, p: int, q: int):
    """One Jacobi (Givens) rotation zeroing B[p, q] of the symmetric B: B <- J^T B J, V <- V J, written
    out for the two affected rows / columns only."""
    bpq = B[p, q]
    if wp.abs(bpq) > 1.0e-20:
        r = 3 - p - q
        th = (B[q, q] - B[p, p]) / (2.0 * bpq)
        t = wp.sign(th) / (wp.abs(th) + wp.sqrt(th * th + 1.0))
        c = 1.0 / wp.sqrt(t * t + 1.0)
        s = t * c
        bpp = B[p, p]
        bqq = B[q, q]
        brp = B[r, p]
        brq = B[r, q]
        B[p, p] = bpp - t * bpq
        B[q, q] = bqq + t * bpq
        B[p, q] = 0.0
        B[q, p] = 0.0
        nrp = c * brp - s * brq
        nrq = s * brp + c * brq
        B[r, p] = nrp
        B[p, r] = nrp
        B[r, q] = nrq
        B[q, r] = nrq
        for i in range(3):
            vp = V[i, p]
            vq = V[i, q]
            V[i, p] = c * vp - s * vq
            V[i, q] = s * vp + c * vq
    return B, V


@wp.func
def svd_warm(F: wp.mat33, Vp: wp.mat33, sweeps: int):
    """SVD of F warm-started from the previous right singular vectors Vp (F changes little per substep):
    cyclic Jacobi sweeps on Vp^T F^T F Vp, then U from Gram-Schmidt of F V. Returns U, sigma, V with
    U, V orthonormal (about 2.5x cheaper than wp.svd3 on CPU at 2 sweeps)."""
    B = wp.transpose(Vp) * (wp.transpose(F) * F) * Vp
    V = Vp
    for it in range(sweeps):
        B, V = _jacobi_rot(B, V, 0, 1)
        B, V = _jacobi_rot(B, V, 0, 2)
        B, V = _jacobi_rot(B, V, 1, 2)
    A = F * V
    a0 = wp.vec3(A[0, 0], A[1, 0], A[2, 0])
    a1 = wp.vec3(A[0, 1], A[1, 1], A[2, 1])
    a2 = wp.vec3(A[0, 2], A[1, 2], A[2, 2])
    s0 = wp.length(a0)
    u0 = wp.vec3(1.0, 0.0, 0.0)
    if s0 > 1.0e-12:
        u0 = a0 / s0
    w1 = a1 - u0 * wp.dot(u0, a1)
    lw = wp.length(w1)
    u1 = wp.vec3(0.0, 1.0, 0.0)
    if lw > 1.0e-12:
        u1 = w1 / lw
    else:
        u1 = wp.normalize(wp.cross(u0, wp.vec3(0.267, 0.535, 0.802)))
    s1 = wp.dot(u1, a1)
    u2 = wp.cross(u0, u1)
    s2 = wp.dot(u2, a2)
    U = wp.mat33(u0[0], u1[0], u2[0], u0[1], u1[1], u2[1], u0[2], u1[2], u2[2])
    return U, wp.vec3(s0, s1, s2), V


@wp.kernel
def p2g_kernel(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    C: wp.array(dtype=wp.mat33),
    F: wp.array(dtype=wp.mat33),
    Vsv: wp.array(dtype=wp.mat33),
    vc: wp.array(dtype=float),
    grid_mv: wp.array4d(dtype=wp.vec3),
    grid_m: wp.array4d(dtype=float),
    n_per_env: int,
    origin: wp.vec3,
    dx: float,
    dt: float,
    p_vol: float,
    p_mass: float,
    mu: float,
    lam: float,
    alpha_dp: float,
    svd_sweeps: int,
):
    tid = wp.tid()
    e = tid / n_per_env
    I = wp.identity(n=3, dtype=float)
    Ft = (I + dt * C[tid]) * F[tid]
    U, sig, V = svd_warm(Ft, Vsv[tid], svd_sweeps)
    Vsv[tid] = V
    s0 = wp.max(wp.abs(sig[0]), 1.0e-4)
    s1 = wp.max(wp.abs(sig[1]), 1.0e-4)
    s2 = wp.max(wp.abs(sig[2]), 1.0e-4)
    eps_raw = wp.vec3(wp.log(s0), wp.log(s1), wp.log(s2))
    vcp = vc[tid]
    eps = eps_raw + wp.vec3(vcp / 3.0, vcp / 3.0, vcp / 3.0)
    tr = eps[0] + eps[1] + eps[2]
    eps_new = eps
    plastic = int(1)
    if tr >= 0.0:
        # case II: tension -> cone tip
        eps_new = wp.vec3(0.0, 0.0, 0.0)
    else:
        mean = tr / 3.0
        eh = eps - wp.vec3(mean, mean, mean)
        ehn = wp.length(eh)
        dg = ehn + (3.0 * lam + 2.0 * mu) / (2.0 * mu) * tr * alpha_dp
        if dg > 0.0 and ehn > 1.0e-12:
            eps_new = eps - eh * (dg / ehn)
        elif vcp == 0.0:
            plastic = 0
    # volume correction: remember the volume change the projection threw away
    vc[tid] = vcp + (eps_raw[0] + eps_raw[1] + eps_raw[2]) - (eps_new[0] + eps_new[1] + eps_new[2])
    sE = wp.vec3(wp.exp(eps_new[0]), wp.exp(eps_new[1]), wp.exp(eps_new[2]))
    if plastic != 0:
        F[tid] = U * wp.diag(sE) * wp.transpose(V)
    else:
        F[tid] = Ft  # inside the cone: keep the trial F exactly
    tre = eps_new[0] + eps_new[1] + eps_new[2]
    tau_d = wp.vec3(2.0 * mu * eps_new[0] + lam * tre, 2.0 * mu * eps_new[1] + lam * tre, 2.0 * mu * eps_new[2] + lam * tre)
    tau = U * wp.diag(tau_d) * wp.transpose(U)
    affine = (-dt * p_vol * 4.0 / (dx * dx)) * tau + p_mass * C[tid]
    xp = x[tid]
    gx = (xp - origin) / dx
    bi = int(wp.floor(gx[0] - 0.5))
    bj = int(wp.floor(gx[1] - 0.5))
    bk = int(wp.floor(gx[2] - 0.5))
    fx = wp.vec3(gx[0] - float(bi), gx[1] - float(bj), gx[2] - float(bk))
    wx = _bspline_w(fx[0])
    wy = _bspline_w(fx[1])
    wz = _bspline_w(fx[2])
    mv = p_mass * v[tid]
    for i in range(3):
        for j in range(3):
            for k in range(3):
                w = wx[i] * wy[j] * wz[k]
                dpos = (wp.vec3(float(i), float(j), float(k)) - fx) * dx
                wp.atomic_add(grid_mv, e, bi + i, bj + j, bk + k, w * (mv + affine * dpos))
                wp.atomic_add(grid_m, e, bi + i, bj + j, bk + k, w * p_mass)


@wp.func
def _friction(vrel: wp.vec3, n: wp.vec3, mu: float) -> wp.vec3:
    """Remove the approaching normal component and apply Coulomb friction (vrel relative to the surface)."""
    vn = wp.dot(vrel, n)
    if vn >= 0.0:
        return vrel
    vt = vrel - n * vn
    lt = wp.length(vt)
    if lt < 1.0e-12:
        return wp.vec3(0.0, 0.0, 0.0)
    return vt * (wp.max(0.0, lt + mu * vn) / lt)


@wp.kernel
def grid_kernel(
    grid_mv: wp.array4d(dtype=wp.vec3),
    grid_m: wp.array4d(dtype=float),
    origin: wp.vec3,
    dx: float,
    dt: float,
    gravity: wp.vec3,
    lo: wp.vec3,
    hi: wp.vec3,
    mu_wall: float,
    pad_p0: wp.array(dtype=wp.vec3),
    pad_q0: wp.array(dtype=wp.quat),
    pad_p1: wp.array(dtype=wp.vec3),
    pad_q1: wp.array(dtype=wp.quat),
    pad_h: wp.array(dtype=wp.vec3),
    pad_vel: wp.array(dtype=wp.vec3),
    pad_omega: wp.array(dtype=wp.vec3),
    use_pad: int,
    a: float,
    mu_pad: float,
    nz: int,
):
    e, i, j = wp.tid()  # one thread per grid column (less per-thread overhead on CPU)
    bp = pad_p0[e] * (1.0 - a) + pad_p1[e] * a
    bq = wp.quat_slerp(pad_q0[e], pad_q1[e], a)
    for k in range(nz):
        m = grid_m[e, i, j, k]
        if m <= 1.0e-15:
            continue
        vel = grid_mv[e, i, j, k] / m + gravity * dt
        xi = origin + wp.vec3(float(i), float(j), float(k)) * dx
        # paddle (moving kinematic box), inflated by half a cell
        if use_pad != 0:
            pl = wp.quat_rotate_inv(bq, xi - bp)
            r = sdf_box(pl, pad_h[e])
            if r[3] < 0.5 * dx:
                nw = wp.quat_rotate(bq, wp.vec3(r[0], r[1], r[2]))
                vp = pad_vel[e] + wp.cross(pad_omega[e], xi - bp)
                vel = vp + _friction(vel - vp, nw, mu_pad)
        # tray floor and walls (separate + friction), at every height
        tol = 0.01 * dx
        if xi[2] <= lo[2] + tol:
            vel = _friction(vel, wp.vec3(0.0, 0.0, 1.0), mu_wall)
        if xi[2] >= hi[2] - tol:
            vel = _friction(vel, wp.vec3(0.0, 0.0, -1.0), mu_wall)
        if xi[0] <= lo[0] + tol:
            vel = _friction(vel, wp.vec3(1.0, 0.0, 0.0), mu_wall)
        if xi[0] >= hi[0] - tol:
            vel = _friction(vel, wp.vec3(-1.0, 0.0, 0.0), mu_wall)
        if xi[1] <= lo[1] + tol:
            vel = _friction(vel, wp.vec3(0.0, 1.0, 0.0), mu_wall)
        if xi[1] >= hi[1] - tol:
            vel = _friction(vel, wp.vec3(0.0, -1.0, 0.0), mu_wall)
        grid_mv[e, i, j, k] = vel


@wp.kernel
def g2p_kernel(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    C: wp.array(dtype=wp.mat33),
    grid_v: wp.array4d(dtype=wp.vec3),
    n_per_env: int,
    origin: wp.vec3,
    dx: float,
    dt: float,
    lo: wp.vec3,
    hi: wp.vec3,
    max_speed: float,
    pad_p0: wp.array(dtype=wp.vec3),
    pad_q0: wp.array(dtype=wp.quat),
    pad_p1: wp.array(dtype=wp.vec3),
    pad_q1: wp.array(dtype=wp.quat),
    pad_h: wp.array(dtype=wp.vec3),
    use_pad: int,
    a: float,
):
    tid = wp.tid()
    e = tid / n_per_env
    xp = x[tid]
    gx = (xp - origin) / dx
    bi = int(wp.floor(gx[0] - 0.5))
    bj = int(wp.floor(gx[1] - 0.5))
    bk = int(wp.floor(gx[2] - 0.5))
    fx = wp.vec3(gx[0] - float(bi), gx[1] - float(bj), gx[2] - float(bk))
    wx = _bspline_w(fx[0])
    wy = _bspline_w(fx[1])
    wz = _bspline_w(fx[2])
    nv = wp.vec3(0.0, 0.0, 0.0)
    nC = wp.mat33(0.0)
    for i in range(3):
        for j in range(3):
            for k in range(3):
                w = wx[i] * wy[j] * wz[k]
                dpos = (wp.vec3(float(i), float(j), float(k)) - fx) * dx
                gv = grid_v[e, bi + i, bj + j, bk + k]
                nv = nv + w * gv
                nC = nC + (4.0 * w / (dx * dx)) * wp.outer(gv, dpos)
    sp = wp.length(nv)
    if sp > max_speed:
        nv = nv * (max_speed / sp)
    xn = xp + dt * nv
    if use_pad != 0:
        bp = pad_p0[e] * (1.0 - a) + pad_p1[e] * a
        if wp.length(xn - bp) < wp.length(pad_h[e]):  # cheap bounding-sphere test first
            bq = wp.quat_slerp(pad_q0[e], pad_q1[e], a)
            pl = wp.quat_rotate_inv(bq, xn - bp)
            r = sdf_box(pl, pad_h[e])
            if r[3] < 0.0:
                xn = xn - wp.quat_rotate(bq, wp.vec3(r[0], r[1], r[2])) * r[3]
    xn = wp.vec3(wp.clamp(xn[0], lo[0], hi[0]), wp.clamp(xn[1], lo[1], hi[1]), wp.clamp(xn[2], lo[2], hi[2]))
    x[tid] = xn
    v[tid] = nv
    C[tid] = nC


class GranularSim:
    """E batched MLS-MPM sand trays. ``positions()`` / ``velocities()`` return numpy (E, N, 3).

    The paddle is one kinematic box per environment, given per frame by start / end poses (interpolated
    per substep) via ``set_paddle``; ``use_paddle=False`` disables it.
    """

    def __init__(self, cfg: GranularConfig, num_envs: int, device: str = "cpu"):
        self.cfg = cfg
        self.E = int(num_envs)
        self.N = cfg.num_particles
        self.device = wp.get_device(device)
        E, N, d = self.E, self.N, self.device
        self.nx = self.ny = cfg.grid_res
        self.nz = cfg.grid_res_z
        self.x = wp.zeros(E * N, dtype=wp.vec3, device=d)
        self.v = wp.zeros(E * N, dtype=wp.vec3, device=d)
        self.C = wp.zeros(E * N, dtype=wp.mat33, device=d)
        self.F = wp.zeros(E * N, dtype=wp.mat33, device=d)
        self.vc = wp.zeros(E * N, dtype=float, device=d)
        self.Vsv = wp.zeros(E * N, dtype=wp.mat33, device=d)
        self.grid_mv = wp.zeros((E, self.nx, self.ny, self.nz), dtype=wp.vec3, device=d)
        self.grid_m = wp.zeros((E, self.nx, self.ny, self.nz), dtype=float, device=d)
        ident = np.tile(np.array([0, 0, 0, 1], np.float32), (E, 1))
        self.pad_p0 = wp.zeros(E, dtype=wp.vec3, device=d)
        self.pad_p1 = wp.zeros(E, dtype=wp.vec3, device=d)
        self.pad_q0 = wp.array(ident, dtype=wp.quat, device=d)
        self.pad_q1 = wp.array(ident, dtype=wp.quat, device=d)
        self.pad_h = wp.zeros(E, dtype=wp.vec3, device=d)
        self.pad_vel = wp.zeros(E, dtype=wp.vec3, device=d)
        self.pad_omega = wp.zeros(E, dtype=wp.vec3, device=d)
        self.use_paddle = False
        self.svd_sweeps = 1  # Jacobi sweeps of the warm-started SVD per substep
        self.use_capture = True  # record the frame's launches once, replay them (see step_frame)
        self._graph = None
        self._graph_key = None
        E_mod, nu = cfg.youngs_modulus, cfg.poisson_ratio
        self.mu = E_mod / (2 * (1 + nu))
        self.lam = E_mod * nu / ((1 + nu) * (1 - 2 * nu))
        sphi = math.sin(math.radians(cfg.friction_angle))
        self.alpha_dp = math.sqrt(2.0 / 3.0) * 2.0 * sphi / (3.0 - sphi)
        self.p_vol = cfg.dx**3 / cfg.particles_per_cell
        self.p_mass = cfg.density * self.p_vol
        (x0, x1), (y0, y1), (z0, z1) = cfg.tray_bounds
        self.lo = wp.vec3(x0, y0, z0)
        self.hi = wp.vec3(x1, y1, z1)
        self.origin = wp.vec3(*cfg.grid_origin)

    def set_state(self, positions: np.ndarray, velocities: np.ndarray | None = None) -> None:
        """positions (E, N, 3) metres (clamped into the tray), velocities (E, N, 3) m/s; resets F, C, volume."""
        p = np.asarray(positions, np.float32).reshape(self.E * self.N, 3)
        if not np.all(np.isfinite(p)):
            raise ValueError("sand positions contain NaN/inf")
        (x0, x1), (y0, y1), (z0, z1) = self.cfg.tray_bounds
        p = np.clip(p, [x0, y0, z0], [x1, y1, z1]).astype(np.float32)
        self.x.assign(p)
        self.v.assign(np.zeros_like(p) if velocities is None else np.asarray(velocities, np.float32).reshape(-1, 3))
        self.C.zero_()
        self.F.assign(np.tile(np.eye(3, dtype=np.float32), (self.E * self.N, 1, 1)))
        self.Vsv.assign(np.tile(np.eye(3, dtype=np.float32), (self.E * self.N, 1, 1)))
        self.vc.zero_()

    def positions(self) -> np.ndarray:
        return self.x.numpy().reshape(self.E, self.N, 3).copy()

    def velocities(self) -> np.ndarray:
        return self.v.numpy().reshape(self.E, self.N, 3).copy()

    def set_paddle(self, p0, q0, p1, q1, half, frame_dt: float = 0.1) -> None:
        """Paddle box per environment at the start / end of the next frame: positions (E, 3), quats xyzw
        (E, 4), half extents (E, 3). Its linear / angular velocity over the frame drives the friction."""
        E = self.E
        p0 = np.asarray(p0, np.float64).reshape(E, 3)
        p1 = np.asarray(p1, np.float64).reshape(E, 3)
        q0 = np.asarray(q0, np.float64).reshape(E, 4)
        q1 = np.asarray(q1, np.float64).reshape(E, 4)
        self.pad_p0.assign(p0.astype(np.float32))
        self.pad_p1.assign(p1.astype(np.float32))
        self.pad_q0.assign(q0.astype(np.float32))
        self.pad_q1.assign(q1.astype(np.float32))
        self.pad_h.assign(np.asarray(half, np.float32).reshape(E, 3))
        self.pad_vel.assign(((p1 - p0) / frame_dt).astype(np.float32))
        self.pad_omega.assign((_quat_angular_velocity(q0, q1) / frame_dt).astype(np.float32))
        self.use_paddle = True

    def step_frame(self, frame_dt: float = 0.1) -> None:
        """Advance all environments by one control frame (cfg.substeps substeps).

        The frame's launch sequence is the same every frame (per-frame inputs live in device arrays), so it
        is recorded once with ``wp.ScopedCapture`` and replayed (CUDA graph on GPU, recorded command list on
        CPU), which removes the Python launch overhead (~25 us x 5 ops x substeps on CPU). Falls back to
        plain launches where capture is unavailable."""
        key = (int(self.use_paddle), float(frame_dt))
        if self.use_capture:
            if self._graph is None or self._graph_key != key:
                try:
                    with wp.ScopedCapture(device=self.device) as cap:
                        self._launch_frame(frame_dt)
                    self._graph, self._graph_key = cap.graph, key
                except Exception:  # capture unsupported here: launch directly from now on
                    self.use_capture = False
                    self._graph = None
            if self._graph is not None:
                wp.capture_launch(self._graph)
                return
        self._launch_frame(frame_dt)

    def _launch_frame(self, frame_dt: float) -> None:
        c = self.cfg
        S = c.substeps
        dt = frame_dt / S
        g = wp.vec3(0.0, 0.0, -9.81)
        use = int(self.use_paddle)
        d = self.device
        for s in range(S):
            a = (s + 1) / S
            self.grid_mv.zero_()
            self.grid_m.zero_()
            wp.launch(p2g_kernel, dim=self.E * self.N, device=d, inputs=[
                self.x, self.v, self.C, self.F, self.Vsv, self.vc, self.grid_mv, self.grid_m, self.N, self.origin, c.dx, dt,
                self.p_vol, self.p_mass, self.mu, self.lam, self.alpha_dp, self.svd_sweeps])
            wp.launch(grid_kernel, dim=(self.E, self.nx, self.ny), device=d, inputs=[
                self.grid_mv, self.grid_m, self.origin, c.dx, dt, g, self.lo, self.hi, c.wall_friction,
                self.pad_p0, self.pad_q0, self.pad_p1, self.pad_q1, self.pad_h, self.pad_vel, self.pad_omega, use, a,
                c.paddle_friction, self.nz])
            wp.launch(g2p_kernel, dim=self.E * self.N, device=d, inputs=[
                self.x, self.v, self.C, self.grid_mv, self.N, self.origin, c.dx, dt, self.lo, self.hi, c.max_speed,
                self.pad_p0, self.pad_q0, self.pad_p1, self.pad_q1, self.pad_h, use, a])


def _quat_angular_velocity(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """(E, 4) xyzw pairs -> (E, 3) rotation vector of q1 * q0^-1 (radians; divide by time for omega)."""
    out = np.zeros((q0.shape[0], 3))
    for e in range(q0.shape[0]):
        x0, y0, z0, w0 = q0[e]
        x1, y1, z1, w1 = q1[e]
        # q = q1 * conj(q0)
        cx, cy, cz, cw = -x0, -y0, -z0, w0
        w = w1 * cw - x1 * cx - y1 * cy - z1 * cz
        x = w1 * cx + x1 * cw + y1 * cz - z1 * cy
        y = w1 * cy - x1 * cz + y1 * cw + z1 * cx
        z = w1 * cz + x1 * cy - y1 * cx + z1 * cw
        if w < 0:
            w, x, y, z = -w, -x, -y, -z
        s = math.sqrt(x * x + y * y + z * z)
        if s > 1e-12:
            ang = 2 * math.atan2(s, w)
            out[e] = np.array([x, y, z]) / s * ang
    return out
