"""Granular play programs (privileged state): paddle pushes, sweeps, presses and flattening strokes.

The paddle's TCP is the centre of the blade's lower edge; at yaw 0 the blade lies along world x, so a
stroke in direction ``d`` uses yaw = angle(d) + pi/2 (blade face leading), and a sweep turns the blade
30-60 degrees off that. Strokes are aimed through sand picked from the current particle state (a random
particle, or the highest region for presses / flattening), start outside the aimed spot, run at a random
blade height and stay inside the tray (minus a margin for the blade's half length).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from defwam.data.play_common import PHASES, EnvView, Program, Waypoint, wrap_angle


@dataclass
class GranularPlayConfig:
    """Parameters of the granular play program (metres, m/s).

    Attributes:
        tray_low, tray_high: (x, y) inner tray bounds; TCP targets keep ``margin`` inside them.
        floor_z: tray floor height.
        margin: distance kept from the tray walls (about the blade's half length plus clearance).
        hover: TCP height above the sand surface for free-space moves.
        push_depth_range: (lo, hi) blade lower-edge height above the floor while pushing.
        stroke_range: (lo, hi) stroke length.
        speed_range: (lo, hi) stroke speed.
        approach_speed: speed of free-space moves.
        weights: relative frequencies of (push, sweep, press, flatten).
        p_small_turn: probability that a stroke direction is drawn near the blade's current orientation.
    """

    tray_low: tuple[float, float] = (0.37, -0.13)
    tray_high: tuple[float, float] = (0.63, 0.13)
    floor_z: float = 0.0
    margin: float = 0.07
    hover: float = 0.035
    push_depth_range: tuple[float, float] = (0.004, 0.03)
    stroke_range: tuple[float, float] = (0.06, 0.18)
    speed_range: tuple[float, float] = (0.05, 0.12)
    approach_speed: float = 0.25
    weights: tuple[float, float, float, float] = (0.35, 0.25, 0.2, 0.2)
    p_small_turn: float = 0.7

    def __post_init__(self) -> None:
        if any(lo >= hi for lo, hi in zip(self.tray_low, self.tray_high)):
            raise ValueError(f"tray_low {self.tray_low} must be below tray_high {self.tray_high}")
        for name in ("push_depth_range", "stroke_range", "speed_range"):
            lo, hi = getattr(self, name)
            if not (0 <= lo <= hi and hi > 0):
                raise ValueError(f"{name} must satisfy 0 <= lo <= hi, hi > 0, got {(lo, hi)}")
        if len(self.weights) != 4 or min(self.weights) < 0 or sum(self.weights) <= 0:
            raise ValueError(f"weights must be 4 non-negative numbers with a positive sum, got {self.weights}")
        if not 0 <= self.p_small_turn <= 1:
            raise ValueError(f"p_small_turn must be in [0, 1], got {self.p_small_turn}")
        if self.margin < 0 or 2 * self.margin >= min(h - l for l, h in zip(self.tray_low, self.tray_high)):
            raise ValueError(f"margin {self.margin} leaves no room inside the tray {self.tray_low}..{self.tray_high}")

    @classmethod
    def from_tray(cls, bounds, **kw) -> "GranularPlayConfig":
        """From ``GranularConfig.tray_bounds`` ((x0, x1), (y0, y1), (z0, z1))."""
        (x0, x1), (y0, y1), (z0, _) = bounds
        return cls(tray_low=(x0, y0), tray_high=(x1, y1), floor_z=z0, **kw)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _yaw_for(direction_angle: float, offset: float = 0.0, current: float = 0.0) -> float:
    """Blade perpendicular to the motion (+ offset). The blade is symmetric, so of the equivalent yaws
    (y + k pi) the one nearest ``current`` within the wrist's comfortable range [-2.6, 2.6] is chosen."""
    y = wrap_angle(direction_angle + math.pi / 2 + offset)
    cands = [c for c in (y - math.pi, y, y + math.pi) if abs(c) <= 2.6] or [y]
    return min(cands, key=lambda c: abs(c - current))


class _G:
    def __init__(self, cfg: GranularPlayConfig):
        self.cfg = cfg
        self.lo = np.array([cfg.tray_low[0] + cfg.margin, cfg.tray_low[1] + cfg.margin])
        self.hi = np.array([cfg.tray_high[0] - cfg.margin, cfg.tray_high[1] - cfg.margin])

    def clip_xy(self, xy) -> np.ndarray:
        return np.minimum(np.maximum(np.asarray(xy, dtype=np.float64), self.lo), self.hi)

    def wp(self, xy, z, yaw, phase, speed=None, hold=0, settle=False) -> Waypoint:
        xy = self.clip_xy(xy)
        z = max(float(z), self.cfg.floor_z + 0.002)
        return Waypoint((xy[0], xy[1], min(z, 0.35)), float(yaw), False, PHASES[phase], speed or self.cfg.approach_speed, hold, settle)


def _surface_height(scene: np.ndarray, xy: np.ndarray, r: float = 0.02) -> float:
    d = np.linalg.norm(scene[:, :2] - xy[None], axis=1)
    near = scene[d < r]
    return float(near[:, 2].max()) if len(near) else float(scene[:, 2].min())


def _stroke(g: _G, rng, view: EnvView, target: np.ndarray, ang: float, yaw_off: float, phase: str,
            depth: float, length: float, curve: float = 0.0, rise: bool = True, yaw_now: float | None = None) -> list[Waypoint]:
    cfg = g.cfg
    d = np.array([math.cos(ang), math.sin(ang)])
    start = g.clip_xy(target - d * rng.uniform(0.03, 0.07))
    end = g.clip_xy(start + d * length)
    top = float(view.scene_points[:, 2].max())
    hover_z = top + cfg.hover
    yaw = _yaw_for(ang, yaw_off, view.tcp_yaw if yaw_now is None else yaw_now)
    wps = []
    if rise and view.tcp_pos[2] < hover_z - 0.01:  # rise out of the sand first
        wps.append(g.wp(view.tcp_pos[:2], hover_z, view.tcp_yaw, "reposition"))
    wps += [
        g.wp(start, hover_z, yaw, "reposition"),
        g.wp(start, cfg.floor_z + depth, yaw, "reposition", speed=0.15, settle=True),
    ]
    speed = rng.uniform(*cfg.speed_range)
    if curve != 0.0:
        perp = np.array([-d[1], d[0]])
        mid = 0.5 * (start + end) + perp * curve
        wps.append(g.wp(mid, cfg.floor_z + depth, _yaw_for(ang + 0.5 * curve / max(length, 1e-3), yaw_off, yaw), phase, speed=speed))
    wps.append(g.wp(end, cfg.floor_z + depth + rng.uniform(-0.003, 0.006), yaw, phase, speed=speed))
    wps.append(g.wp(end, hover_z, yaw, "reposition", speed=0.2))
    return wps


def granular_program(rng: np.random.Generator, view: EnvView, cfg: GranularPlayConfig | None = None) -> Program:
    """Endless paddle play over the sand; yields primitives (lists of waypoints), receives EnvViews."""
    cfg = cfg or GranularPlayConfig()
    g = _G(cfg)
    w = np.asarray(cfg.weights, dtype=np.float64)
    w = w / w.sum()
    while True:
        scene = view.scene_points
        kind = rng.choice(4, p=w)
        i = int(rng.integers(0, len(scene)))
        target = g.clip_xy(scene[i, :2])
        if rng.random() < cfg.p_small_turn:
            # a stroke direction whose blade yaw is within +-0.8 rad of the current one (the wrist turns at
            # most 1.2 rad/s); either way along it. Over an episode the directions still cover the circle.
            ang = view.tcp_yaw - math.pi / 2 + rng.uniform(-0.8, 0.8) + (math.pi if rng.random() < 0.5 else 0.0)
        else:
            ang = rng.uniform(-math.pi, math.pi)
        if kind == 0:  # push: blade face on, through a random sand spot
            depth = rng.uniform(*cfg.push_depth_range)
            view = yield _stroke(g, rng, view, target, ang, 0.0, "push", depth, rng.uniform(*cfg.stroke_range))
        elif kind == 1:  # sweep: angled blade along a curved path
            off = rng.choice([-1.0, 1.0]) * rng.uniform(math.radians(30), math.radians(60))
            depth = rng.uniform(*cfg.push_depth_range)
            view = yield _stroke(g, rng, view, target, ang, off, "sweep", depth, rng.uniform(*cfg.stroke_range),
                                 curve=rng.uniform(-0.05, 0.05))
        elif kind == 2:  # press: descend into the sand (toward a high spot), hold, lift
            k = np.argsort(scene[:, 2])[-max(1, len(scene) // 10):]
            j = int(rng.choice(k)) if rng.random() < 0.6 else i
            xy = g.clip_xy(scene[j, :2])
            surf = _surface_height(scene, xy)
            depth = max(cfg.floor_z + 0.004, surf - rng.uniform(0.01, 0.03))
            yaw = float(np.clip(view.tcp_yaw + rng.uniform(-math.pi / 2, math.pi / 2), -2.6, 2.6))
            hover_z = float(scene[:, 2].max()) + cfg.hover
            view = yield [
                g.wp(view.tcp_pos[:2], max(hover_z, view.tcp_pos[2]), view.tcp_yaw, "reposition"),
                g.wp(xy, hover_z, yaw, "reposition"),
                g.wp(xy, depth, yaw, "press", speed=rng.uniform(0.04, 0.1), hold=int(rng.integers(1, 4))),
                g.wp(xy, hover_z, yaw, "reposition", speed=0.2),
            ]
        else:  # flatten: 2-3 parallel skimming strokes over the highest region
            k = np.argsort(scene[:, 2])[-max(1, len(scene) // 10):]
            c = g.clip_xy(scene[k, :2].mean(axis=0))
            top = float(scene[:, 2].max())
            h = max(cfg.floor_z + 0.006, rng.uniform(0.3, 0.7) * (top - cfg.floor_z))
            d = np.array([math.cos(ang), math.sin(ang)])
            perp = np.array([-d[1], d[0]])
            strokes = int(rng.integers(2, 4))
            wps: list[Waypoint] = []
            for s in range(strokes):
                off = (s - (strokes - 1) / 2) * rng.uniform(0.03, 0.06)
                tgt = c + perp * off
                seg = _stroke(g, rng, view, tgt, ang, 0.0, "flatten", h - cfg.floor_z, rng.uniform(*cfg.stroke_range),
                              rise=(s == 0), yaw_now=wps[-1].yaw if wps else None)
                wps.extend(seg)
            view = yield wps
