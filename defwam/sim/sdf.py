"""Warp signed distances of the analytic obstacles (``defwam.sim.obstacles``: kinds, poses, sizes), for the kernels.

Each function returns ``vec4(nx, ny, nz, d)``: the outward unit normal (gradient of d) and the signed distance,
metres. Kinds as ``defwam.sim.obstacles.KINDS``: 0 box (half extents), 1 capsule (radius, half length of the
core segment), 2 cylinder (radius, half height), along the local z axis.
"""

from __future__ import annotations

import warp as wp

wp.config.quiet = True  # (Warp < 1.19)
if getattr(wp.config, "log_level", 0) < 30:  # Warp 1.19: no INFO messages (module loads)
    wp.config.log_level = 30
wp.set_module_options({"enable_backward": False})


@wp.func
def sdf_box(p: wp.vec3, h: wp.vec3) -> wp.vec4:
    q = wp.vec3(wp.abs(p[0]) - h[0], wp.abs(p[1]) - h[1], wp.abs(p[2]) - h[2])
    qm = wp.vec3(wp.max(q[0], 0.0), wp.max(q[1], 0.0), wp.max(q[2], 0.0))
    lo = wp.length(qm)
    if lo > 0.0:
        n = wp.vec3(qm[0] * wp.sign(p[0]), qm[1] * wp.sign(p[1]), qm[2] * wp.sign(p[2])) / lo
        return wp.vec4(n[0], n[1], n[2], lo)
    # inside: nearest face
    if q[0] >= q[1] and q[0] >= q[2]:
        return wp.vec4(wp.sign(p[0]), 0.0, 0.0, q[0])
    if q[1] >= q[2]:
        return wp.vec4(0.0, wp.sign(p[1]), 0.0, q[1])
    return wp.vec4(0.0, 0.0, wp.sign(p[2]), q[2])


@wp.func
def sdf_capsule(p: wp.vec3, r: float, hl: float) -> wp.vec4:
    z = wp.clamp(p[2], -hl, hl)
    d = p - wp.vec3(0.0, 0.0, z)
    l = wp.length(d)
    n = wp.vec3(1.0, 0.0, 0.0)
    if l > 1.0e-9:
        n = d / l
    return wp.vec4(n[0], n[1], n[2], l - r)


@wp.func
def sdf_cylinder(p: wp.vec3, r: float, hh: float) -> wp.vec4:
    rxy = wp.sqrt(p[0] * p[0] + p[1] * p[1])
    radial = wp.vec3(1.0, 0.0, 0.0)
    if rxy > 1.0e-9:
        radial = wp.vec3(p[0] / rxy, p[1] / rxy, 0.0)
    q0 = rxy - r
    q1 = wp.abs(p[2]) - hh
    ax = wp.vec3(0.0, 0.0, wp.sign(p[2]))
    if q0 > 0.0 and q1 > 0.0:
        l = wp.sqrt(q0 * q0 + q1 * q1)
        n = (radial * q0 + ax * q1) / l
        return wp.vec4(n[0], n[1], n[2], l)
    if q0 > q1:
        return wp.vec4(radial[0], radial[1], radial[2], q0)
    return wp.vec4(ax[0], ax[1], ax[2], q1)


@wp.func
def sdf_shape(kind: int, p: wp.vec3, size: wp.vec3) -> wp.vec4:
    if kind == 0:
        return sdf_box(p, size)
    if kind == 1:
        return sdf_capsule(p, size[0], size[1])
    return sdf_cylinder(p, size[0], size[1])


@wp.func
def sdf_world(kind: int, x: wp.vec3, pos: wp.vec3, rot: wp.quat, size: wp.vec3) -> wp.vec4:
    """Signed distance and world-frame normal of world point x to a posed shape."""
    pl = wp.quat_rotate_inv(rot, x - pos)
    r = sdf_shape(kind, pl, size)
    n = wp.quat_rotate(rot, wp.vec3(r[0], r[1], r[2]))
    return wp.vec4(n[0], n[1], n[2], r[3])
