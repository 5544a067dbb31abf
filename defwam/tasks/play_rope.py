"""Rope play programs (privileged state): grasp a chosen bead, drag / carry, release or drop, re-grasp.

``rope_program`` composes, until the episode ends:
  * grasp cycle (most of the time): pick a bead (uniform, or near an end), turn the hand so the fingers close
    across the local rope tangent, approach at a random hover height, descend, close; if nothing is held
    (a miss) lift and try elsewhere; else drag along the table through 1-3 random waypoints, or lift and
    carry (pick-and-place) to a random spot, then release low, or drop from height; retreat up.
  * random displacement: an open gripper swept low across the rope (pushes it without grasping).
``rope_hang_program`` (rope-hang scene) grasps near an end or the middle, lifts above the peg and carries
the rope toward / over / around the peg at random offsets (so the hanging rope drapes on it or brushes
past), lowers and releases on the far side, then continues with ordinary rope play.

All targets are clipped to the workspace and to a minimum TCP height; every waypoint carries its
primitive id (stored per step in the episode's ``phase`` array).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from defwam.config import Config
from defwam.tasks.play import PHASES, EnvView, Program, Waypoint, wrap_angle


@dataclass
class RopePlayConfig(Config):
    """Parameters of the rope play programs (metres, m/s, control steps).

    Attributes:
        xy_low, xy_high: TCP x/y bounds of the play area (within ``defwam.sim.WORKSPACE``).
        grasp_z: TCP height when closing on a bead lying on the table (TCP = between the fingertips).
        min_z: lowest TCP height ever commanded (keeps the fingertips off the table).
        hover_range: (lo, hi) hover height above the bead before descending.
        lift_range: (lo, hi) height while dragging (small) is drawn from drag_z_range; carry height from here.
        drag_z_range: (lo, hi) TCP height while dragging.
        move_range: (lo, hi) length of one drag / carry leg.
        speed_range: (lo, hi) TCP speed while moving the rope.
        approach_speed: TCP speed of free-space moves.
        descend_speed: TCP speed of the descent from the hover height onto a bead.
        final_approach: the last this many metres of that descent are done at ``final_approach_speed`` (the
            hand slows down before it closes, so the stop is not an abrupt 1.5 cm-per-step -> 0 at the bead;
            0 = one speed all the way down).
        final_approach_speed: TCP speed of the final approach, m/s.
        close_steps: steps held with the gripper closing (finger: 0.04 m at 0.1 m/s = 4 steps).
        release_steps: steps held while opening.
        p_displace: probability of a random-displacement primitive instead of a grasp cycle.
        p_carry: probability that a successful grasp is carried (lifted) rather than dragged.
        p_drop: probability that a carried rope is released from height (dropped) rather than lowered.
        p_end_grasp: probability of grasping within the first/last 15% of the rope.
        p_near: probability of choosing the bead with weights exp(-distance to the tool / 8 cm) (short
            re-grasps) instead of uniformly / at an end.
    """

    xy_low: tuple[float, float] = (0.32, -0.26)
    xy_high: tuple[float, float] = (0.68, 0.26)
    grasp_z: float = 0.012
    min_z: float = 0.010
    hover_range: tuple[float, float] = (0.04, 0.10)
    lift_range: tuple[float, float] = (0.06, 0.16)
    drag_z_range: tuple[float, float] = (0.015, 0.035)
    move_range: tuple[float, float] = (0.05, 0.20)
    speed_range: tuple[float, float] = (0.08, 0.16)
    approach_speed: float = 0.35
    descend_speed: float = 0.15
    final_approach: float = 0.02
    final_approach_speed: float = 0.05
    close_steps: int = 4
    release_steps: int = 2
    p_displace: float = 0.15
    p_carry: float = 0.45
    p_drop: float = 0.35
    p_end_grasp: float = 0.3
    p_near: float = 0.4

    def __post_init__(self) -> None:
        for name in ("hover_range", "lift_range", "drag_z_range", "move_range", "speed_range"):
            lo, hi = getattr(self, name)
            if not (0 < lo <= hi):
                raise ValueError(f"{name} must satisfy 0 < lo <= hi, got {(lo, hi)}")
        for name in ("p_displace", "p_carry", "p_drop", "p_end_grasp", "p_near"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if any(lo >= hi for lo, hi in zip(self.xy_low, self.xy_high)):
            raise ValueError(f"xy_low {self.xy_low} must be below xy_high {self.xy_high}")
        for name in ("approach_speed", "descend_speed", "final_approach_speed"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.final_approach < 0:
            raise ValueError(f"final_approach must be >= 0, got {self.final_approach}")
        if self.close_steps < 1 or self.release_steps < 1:
            raise ValueError(f"close_steps / release_steps must be >= 1, got {self.close_steps}, {self.release_steps}")


@dataclass
class PegInfo:
    """Peg of the rope-hang stand: tip (3,), base (3,) (where it meets the stand), radius (m), top_z (m,
    highest obstacle point)."""

    tip: np.ndarray
    base: np.ndarray
    radius: float
    top_z: float


def _obstacle_fields(o) -> dict[str, Any]:
    if isinstance(o, dict):
        return o
    if hasattr(o, "to_dict"):
        return o.to_dict()
    return dict(vars(o))


def find_peg(view: EnvView) -> PegInfo | None:
    """The peg from ``view.obstacles`` (an obstacle named "peg", capsule/cylinder with an axis), falling back
    to the obstacle points (the highest points). None when the scene has no obstacle."""
    top_z = float(view.obstacle_points[:, 2].max()) if len(view.obstacle_points) else None
    for o in view.obstacles or []:
        d = _obstacle_fields(o)
        if "peg" in str(d.get("name", "")).lower() and "axis" in d:
            c = np.asarray(d["position"], dtype=np.float64)
            ax = np.asarray(d["axis"], dtype=np.float64)
            hl = float(d.get("half_length", 0.0))
            r = float(d.get("radius", 0.01))
            a, b = c - ax * hl, c + ax * hl
            # the tip is the end farther from the other obstacles (the stand), else the higher one
            others = [np.asarray(_obstacle_fields(q)["position"], dtype=np.float64) for q in view.obstacles
                      if _obstacle_fields(q) is not d and "peg" not in str(_obstacle_fields(q).get("name", "")).lower()]
            if others:
                m = np.mean(others, axis=0)
                tip, base = (a, b) if np.linalg.norm((a - m)[:2]) > np.linalg.norm((b - m)[:2]) else (b, a)
            else:
                tip, base = (a, b) if a[2] >= b[2] else (b, a)
            return PegInfo(tip=tip, base=base, radius=r, top_z=top_z if top_z is not None else float(max(a[2], b[2]) + r))
    if top_z is None:
        return None
    pts = view.obstacle_points
    top = pts[pts[:, 2] > top_z - 0.02]
    c = top.mean(axis=0)
    return PegInfo(tip=c, base=c, radius=0.01, top_z=top_z)


class _Builder:
    """Small helper turning (pos, yaw, grasp, phase) tuples into clipped Waypoints."""

    def __init__(self, cfg: RopePlayConfig):
        self.cfg = cfg
        self.lo = np.array([cfg.xy_low[0], cfg.xy_low[1], cfg.min_z])
        self.hi = np.array([cfg.xy_high[0], cfg.xy_high[1], 0.38])

    def wp(self, pos, yaw, grasp, phase, speed=None, hold=0, settle=False) -> Waypoint:
        p = np.minimum(np.maximum(np.asarray(pos, dtype=np.float64), self.lo), self.hi)
        return Waypoint(p, float(yaw), bool(grasp), PHASES[phase], speed or self.cfg.approach_speed, hold, settle)


def grasp_yaw(scene: np.ndarray, i: int, current_yaw: float, rng: np.random.Generator, tolerance: float = 0.5) -> float:
    """Yaw that closes the fingers across the rope at bead i (yaw 0: fingers close along world y, so the
    hand's x axis is put along the tangent, +- a small jitter). Of the two symmetric solutions the one
    nearest ``current_yaw`` is used, kept within [-2.6, 2.6] rad (the wrist's range), and the hand turns
    only as far as needed to come within ``tolerance`` rad of it (a grasp up to ~30 degrees off the
    perpendicular still closes on the rope; the wrist turns at most 1.2 rad/s)."""
    n = len(scene)
    tang = scene[min(i + 1, n - 1)] - scene[max(i - 1, 0)]
    ang = math.atan2(tang[1], tang[0]) + rng.normal(0.0, 0.1)
    cands = [c for c in (wrap_angle(ang) - math.pi, wrap_angle(ang), wrap_angle(ang) + math.pi) if abs(c) <= 2.6]
    best = min(cands, key=lambda c: abs(c - current_yaw))
    dev = current_yaw - best
    if abs(dev) <= tolerance:
        return float(current_yaw)
    return float(best + math.copysign(tolerance, dev))


def graspable(view: EnvView, clearance: float = 0.03) -> np.ndarray:
    """(N_s,) bool: beads whose horizontal distance to every obstacle point is at least ``clearance`` (the
    fingers descend beside them without entering the stand; the robot is not collided with obstacles)."""
    n = len(view.scene_points)
    ob = view.obstacle_points
    if ob is None or len(ob) == 0:
        return np.ones(n, dtype=bool)
    d = np.linalg.norm(view.scene_points[:, None, :2] - ob[None, :, :2], axis=-1).min(axis=1)
    ok = d >= clearance
    return ok if ok.any() else np.ones(n, dtype=bool)


def _pick_bead(rng: np.random.Generator, n: int, cfg: RopePlayConfig, view: EnvView | None = None,
               allowed: np.ndarray | None = None) -> int:
    """A bead index: near the tool (p_near), near an end (p_end_grasp) or uniform, among ``allowed``."""
    allowed = np.ones(n, dtype=bool) if allowed is None else allowed
    w = allowed.astype(np.float64)
    if view is not None and rng.random() < cfg.p_near:
        d = np.linalg.norm(view.scene_points[:, :2] - view.tcp_pos[None, :2], axis=1)
        w = w * np.exp(-(d - d[allowed].min()) / 0.08)
    elif rng.random() < cfg.p_end_grasp:
        k = max(1, int(0.15 * n))
        end = np.zeros(n, dtype=bool)
        if rng.random() < 0.5:
            end[:k] = True
        else:
            end[n - k:] = True
        w = w * end if (w * end).sum() > 0 else w
    return int(rng.choice(n, p=w / w.sum()))


def _grasp(b: _Builder, cfg: RopePlayConfig, rng, view: EnvView, i: int):
    """Waypoints approach -> descend (the last ``final_approach`` slower) -> close at bead i (returns list, yaw)."""
    p = view.scene_points[i].astype(np.float64)
    yaw = grasp_yaw(view.scene_points, i, view.tcp_yaw, rng)
    hover = rng.uniform(*cfg.hover_range)
    gz = max(cfg.grasp_z, float(p[2]) + 0.002)
    fa = min(cfg.final_approach, hover)
    wps = [b.wp((p[0], p[1], gz + hover), yaw, False, "approach")]
    if fa < hover:
        wps.append(b.wp((p[0], p[1], gz + fa), yaw, False, "descend", speed=cfg.descend_speed))
    wps += [b.wp((p[0], p[1], gz), yaw, False, "descend", speed=cfg.final_approach_speed if fa > 0 else cfg.descend_speed,
                 settle=True),
            b.wp((p[0], p[1], gz), yaw, True, "close", hold=cfg.close_steps)]
    return wps, yaw


def _random_xy_from(rng, start_xy, lo, hi, length_range) -> np.ndarray:
    for _ in range(20):
        ang = rng.uniform(-math.pi, math.pi)
        L = rng.uniform(*length_range)
        q = start_xy + L * np.array([math.cos(ang), math.sin(ang)])
        if np.all(q >= lo) and np.all(q <= hi):
            return q
    return np.clip(start_xy + rng.normal(0, 0.05, 2), lo, hi)


def _move_and_release(b: _Builder, cfg: RopePlayConfig, rng, view: EnvView, yaw: float) -> list[Waypoint]:
    """After a successful grasp: drag or carry, then release (low) or drop (high), then retreat."""
    lo, hi = np.array(cfg.xy_low), np.array(cfg.xy_high)
    pos = view.tcp_pos.copy()
    wps: list[Waypoint] = []
    speed = rng.uniform(*cfg.speed_range)
    if rng.random() < cfg.p_carry:
        z = rng.uniform(*cfg.lift_range)
        wps.append(b.wp((pos[0], pos[1], z), yaw, True, "lift", speed=0.15))
        xy = pos[:2]
        for _ in range(int(rng.integers(1, 3))):
            xy = _random_xy_from(rng, xy, lo, hi, cfg.move_range)
            y2 = yaw + rng.normal(0, 0.3)
            wps.append(b.wp((xy[0], xy[1], z + rng.normal(0, 0.01)), float(np.clip(y2, -1.5, 1.5)), True, "carry", speed=speed))
        if rng.random() < cfg.p_drop:
            wps.append(b.wp(wps[-1].pos, wps[-1].yaw, False, "drop", hold=cfg.release_steps))
        else:
            zl = rng.uniform(cfg.grasp_z, cfg.grasp_z + 0.03)
            wps.append(b.wp((xy[0], xy[1], zl), wps[-1].yaw, True, "carry", speed=0.1))
            wps.append(b.wp((xy[0], xy[1], zl), wps[-1].yaw, False, "release", hold=cfg.release_steps))
    else:
        z = rng.uniform(*cfg.drag_z_range)
        wps.append(b.wp((pos[0], pos[1], z), yaw, True, "lift", speed=0.08))
        xy = pos[:2]
        for _ in range(int(rng.integers(1, 3))):
            xy = _random_xy_from(rng, xy, lo, hi, cfg.move_range)
            wps.append(b.wp((xy[0], xy[1], z), float(np.clip(yaw + rng.normal(0, 0.3), -1.5, 1.5)), True, "drag", speed=speed))
        wps.append(b.wp(wps[-1].pos, wps[-1].yaw, False, "release", hold=cfg.release_steps))
    last = wps[-1]
    wps.append(b.wp((last.pos[0], last.pos[1], last.pos[2] + rng.uniform(*cfg.hover_range)), last.yaw, False, "retreat"))
    return wps


def _displace(b: _Builder, cfg: RopePlayConfig, rng, view: EnvView) -> list[Waypoint]:
    """Sweep the open gripper low across the rope near a random bead (a push without grasping)."""
    scene = view.scene_points
    i = int(rng.integers(0, len(scene)))
    p = scene[i, :2].astype(np.float64)
    ang = rng.uniform(-math.pi, math.pi)
    d = np.array([math.cos(ang), math.sin(ang)])
    start = p - d * rng.uniform(0.04, 0.08)
    end = p + d * rng.uniform(0.04, 0.15)
    yaw = wrap_angle(ang)  # hand x along the motion: the fingers' broad side leads
    yaw = yaw if abs(yaw) <= math.pi / 2 else wrap_angle(yaw + math.pi)
    z = rng.uniform(cfg.min_z, cfg.min_z + 0.01)
    hover = rng.uniform(*cfg.hover_range)
    return [
        b.wp((start[0], start[1], z + hover), yaw, False, "approach"),
        b.wp((start[0], start[1], z), yaw, False, "descend", speed=0.12, settle=True),
        b.wp((end[0], end[1], z), yaw, False, "displace", speed=rng.uniform(*cfg.speed_range)),
        b.wp((end[0], end[1], z + hover), yaw, False, "retreat"),
    ]


def rope_program(rng: np.random.Generator, view: EnvView, cfg: RopePlayConfig | None = None, first_cycles: int = 0) -> Program:
    """Endless rope play (the episode's step budget ends it). Yields primitives; receives EnvViews."""
    cfg = cfg or RopePlayConfig()
    b = _Builder(cfg)
    grasped_once, last_displace = False, False
    while True:
        # displacements only after the first successful grasp and never twice in a row, so every
        # episode of reasonable length contains grasp -> release (-> re-grasp) contact changes
        if grasped_once and not last_displace and rng.random() < cfg.p_displace:
            last_displace = True
            view = yield _displace(b, cfg, rng, view)
            continue
        last_displace = False
        i = _pick_bead(rng, len(view.scene_points), cfg, view, graspable(view))
        wps, yaw = _grasp(b, cfg, rng, view, i)
        view = yield wps
        if not bool(np.asarray(view.held).any()):
            # missed: open, lift, choose again
            view = yield [b.wp(view.tcp_pos, view.tcp_yaw, False, "release", hold=1),
                          b.wp(view.tcp_pos + np.array([0, 0, rng.uniform(*cfg.hover_range)]), view.tcp_yaw, False, "retreat")]
            continue
        grasped_once = True
        view = yield _move_and_release(b, cfg, rng, view, yaw)


def rope_hang_program(rng: np.random.Generator, view: EnvView, cfg: RopePlayConfig | None = None) -> Program:
    """Rope-hang play: carry the rope toward, over and around the peg (draping, near-collisions), release,
    then ordinary rope play. Falls back to ``rope_program`` without a peg."""
    cfg = cfg or RopePlayConfig()
    peg = find_peg(view)
    if peg is None:
        yield from rope_program(rng, view, cfg)
        return
    b = _Builder(cfg)
    b.hi[2] = 0.40
    for _attempt in range(3):
        n = len(view.scene_points)
        # middle-ish grasps hang both halves; end grasps trail the whole rope
        ok = graspable(view)
        if rng.random() < 0.5:
            mid = np.zeros(n, dtype=bool)
            mid[int(0.35 * n):int(0.65 * n) + 1] = True
            i = _pick_bead(rng, n, RopePlayConfig(p_end_grasp=0.0, p_near=0.0), None, ok & mid if (ok & mid).any() else ok)
        else:
            i = _pick_bead(rng, n, RopePlayConfig(p_end_grasp=1.0, p_near=0.0), None, ok)
        wps, yaw = _grasp(b, cfg, rng, view, i)
        view = yield wps
        if bool(np.asarray(view.held).any()):
            break
        view = yield [b.wp(view.tcp_pos + np.array([0, 0, 0.08]), view.tcp_yaw, False, "retreat")]
    else:
        yield from rope_program(rng, view, cfg)
        return
    tip, base = peg.tip, peg.base
    over_z = min(0.38, peg.top_z + rng.uniform(0.03, 0.12))
    pos = view.tcp_pos.copy()
    mode = rng.choice(["drape", "drape", "around", "near"])
    peg_dir = tip[:2] - base[:2]
    if np.linalg.norm(peg_dir) < 1e-6:
        peg_dir = np.array([0.0, 1.0])
    peg_dir = peg_dir / np.linalg.norm(peg_dir)
    side = np.array([-peg_dir[1], peg_dir[0]])  # horizontal, perpendicular to the peg
    mid = 0.5 * (tip[:2] + base[:2]) + peg_dir * rng.uniform(-0.01, 0.02)
    s0 = 1.0 if np.dot(pos[:2] - mid, side) >= 0 else -1.0  # start on the rope's side of the peg
    wps = [b.wp((pos[0], pos[1], over_z), yaw, True, "lift", speed=0.2)]
    near = mid + side * s0 * rng.uniform(0.05, 0.10)
    wps.append(b.wp((near[0], near[1], over_z), yaw, True, "hang_carry", speed=rng.uniform(0.12, 0.2)))
    if mode == "drape":
        off = rng.normal(0, 0.01)
        over = mid + side * off
        far = mid - side * s0 * rng.uniform(0.03, 0.10)
        wps.append(b.wp((over[0], over[1], over_z), yaw, True, "hang_carry", speed=0.08))
        wps.append(b.wp((far[0], far[1], over_z), yaw, True, "hang_carry", speed=0.08))
        low_z = max(cfg.min_z + 0.02, peg.top_z - rng.uniform(0.0, 0.06))
        wps.append(b.wp((far[0], far[1], low_z), yaw, True, "hang_lower", speed=0.06))
        wps.append(b.wp((far[0], far[1], low_z), yaw, False, "release", hold=cfg.release_steps))
    elif mode == "around":
        r = rng.uniform(0.03, 0.06)
        z = peg.top_z + rng.uniform(-0.04, 0.04)
        # half circle around the tip from the rope's side, through the outward direction (away from the
        # post), to the other side
        a0 = math.atan2(s0 * side[1], s0 * side[0])
        sweep = 2.0 * wrap_angle(math.atan2(peg_dir[1], peg_dir[0]) - a0)
        for k in range(1, 5):
            a = a0 + sweep * k / 4 * rng.uniform(0.9, 1.1)
            c = tip[:2] + r * np.array([math.cos(a), math.sin(a)])
            wps.append(b.wp((c[0], c[1], z), yaw, True, "around_peg", speed=0.08))
        wps.append(b.wp(wps[-1].pos, yaw, False, "release", hold=cfg.release_steps))
    else:  # near: pass close beside / just above the peg, then place on the table
        off = s0 * rng.uniform(0.015, 0.05) * rng.choice([-1.0, 1.0])
        p1 = mid + side * off - peg_dir * rng.uniform(-0.05, 0.05)
        z = peg.top_z + rng.uniform(0.0, 0.05)  # the tool stays above the peg; the hanging rope brushes it
        wps.append(b.wp((p1[0], p1[1], z), yaw, True, "hang_carry", speed=0.08))
        far = mid - side * s0 * rng.uniform(0.08, 0.15)
        wps.append(b.wp((far[0], far[1], z), yaw, True, "hang_carry", speed=0.08))
        wps.append(b.wp((far[0], far[1], cfg.grasp_z + 0.02), yaw, True, "hang_lower", speed=0.08))
        wps.append(b.wp(wps[-1].pos, yaw, False, "release", hold=cfg.release_steps))
    last = wps[-1]
    wps.append(b.wp((last.pos[0], last.pos[1], min(0.38, last.pos[2] + 0.08)), last.yaw, False, "retreat"))
    view = yield wps
    yield from rope_program(rng, view, cfg)
