"""Granular play programs (privileged state): the paddle builds shapes in the sand, or plays free strokes.

Two programs, picked by ``GranularPlayConfig.mode``:

* ``"shapes"`` (default, issue 11): one *shape* after another, each chosen at random (``shape_weights``)
  with a random centre, size and orientation, built by pushing and sweeping with the blade:

  - ridge:  face-on pushes from both sides (from as far as the tray allows) toward a line, stopping
    ``ridge_halfwidth`` short of it; one or two blade-length columns along the line. The line is moved
    (``shift_range``) away from the sand's centre of mass, so the long pushes carry the sand over to it; a
    line near a wall gets pushes from the open side only (a bank).
  - mound:  face-on pushes from 4 directions (opposite ones back to back) or 3 (blade yaws 60 degrees apart)
    toward a centre, also moved away from the sand.
  - trench: the blade, parallel to a line through the sand, starts on it, pushes out to one side, then back
    across to the other side in one continuous stroke (a cleared channel between two berms); 1-2 columns.
  - ring:   a crater: 2 or 3 diameters through the sand's centre, each pushed out to radius R and back across
    to -R (a cleared disc inside a polygonal ring berm), one continuous stroke; or an *arc*: the blade angled
    to the path (``plow_angle_range``) ploughs along a circular arc, throwing the sand outward (a berm arc).
  - letter: an L, V, Z, S, C or U drawn as a ploughed furrow (angled blade, the sand thrown to one side).

  Each shape runs ``passes`` times (default once). Every working stroke runs
  with the blade's lower edge ``work_depth_range`` (0.5-1.5 mm) above the tray floor: higher blades leave
  the bottom particle layer behind (measured, see the field). Free moves (phase "reposition") take the
  fewest-step path that keeps the blade clear of the sand under its footprint (straight, over an apex, or
  rise - traverse - descend), turn the blade only as far as the move's duration allows (the rest of the turn
  happens in the sand, while pushing), and shapes start near the blade's current yaw or a tray axis; this
  keeps repositioning at ~22 % of the steps (measured, RESULTS.md "Granular play (issue 11)").

* ``"strokes"``: the original program (before issue 11): single push / sweep / press / flatten strokes aimed
  at random sand spots (fields ``margin`` .. ``p_small_turn``).

Geometry: the paddle's TCP is the centre of the blade's lower edge; at yaw 0 the blade lies along world x
(``blade_half`` = half length, half thickness in x/y), so a face-on push in direction ``d`` uses
yaw = angle(d) + pi/2. The blade is symmetric, so of the equivalent yaws (y + k pi) the one nearest the
current yaw inside the wrist's comfortable range (|yaw| <= 2.6, never beyond 2.8) is used. In shapes mode
every TCP target keeps the blade's footprint (at that yaw) ``wall_clearance`` inside the tray walls.

Working phases: shape strokes are labelled with the shape's own primitive id ("ridge", "mound", "trench",
"ring", "arc", "letter") where ``defwam.tasks.play.PHASES`` defines one, else with the mechanical primitive ("push"
for face-on strokes, "sweep" for angled-blade ploughing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from defwam.config import Config
from defwam.tasks.play import PHASES, EnvView, Program, Waypoint, wrap_angle
from defwam.tasks.presets import LETTERS

#: Shape programs of ``mode="shapes"``, in the order of ``GranularPlayConfig.shape_weights``.
PLAY_SHAPES = ("ridge", "mound", "trench", "ring", "letter")
#: Letters the "letter" shape ploughs: a subset of the one alphabet (``defwam.tasks.presets.LETTERS``, whose strokes
#: are the goal presets ``letter-X``), in the order the seeded draw uses. Its plough paths (:func:`letter_polyline`)
#: trace the same letters with arcs for S, C and U, which the blade follows better than corners.
PLAY_LETTERS = ("L", "V", "Z", "S", "C", "U")
#: Mechanical primitive used as the phase label of each shape where PHASES has no id of the shape's name.
SHAPE_FALLBACK_PHASE = {"ridge": "push", "mound": "push", "trench": "push", "ring": "push", "arc": "sweep", "letter": "sweep"}
MODES = ("shapes", "strokes")
_YAW_LIMIT = 2.6  # |yaw| kept inside the wrist's comfortable range (joint 7: +-2.9 rad) where a shape allows
_YAW_HARD = 2.8  # never beyond this (a mirrored second plough pass may not fit the comfortable range)


@dataclass
class GranularPlayConfig(Config):
    """Parameters of the granular play programs (metres, m/s, radians).

    Attributes:
        tray_low, tray_high: (x, y) inner tray bounds.
        floor_z: tray floor height.
        margin: (strokes mode) distance kept from the tray walls by every TCP target.
        hover: (strokes mode) TCP height above the highest sand for free-space moves.
        push_depth_range: (strokes mode) (lo, hi) blade lower-edge height above the floor while pushing.
        stroke_range: (strokes mode) (lo, hi) stroke length.
        speed_range: (strokes mode) (lo, hi) stroke speed.
        approach_speed: (strokes mode) speed of free-space moves.
        weights: (strokes mode) relative frequencies of (push, sweep, press, flatten).
        p_small_turn: probability that a stroke direction (strokes mode) or a shape's orientation (shapes mode)
            is drawn near the blade's current orientation (the wrist turns at most 1.2 rad/s); otherwise uniform.
        mode: "shapes" (shape-building programs, default) or "strokes" (the original single strokes). Datasets
            written before this field existed used "strokes".
        shape_weights: (shapes mode) relative frequencies of (ridge, mound, trench, ring, letter).
        work_depth_range: (shapes mode) (lo, hi) blade lower-edge height above the floor on working strokes
            (drawn per stroke). Measured: one 20 cm push through the ~1 cm "spread" layer moves the sand by 3.4 cm
            (mean over all particles) at 1 mm, 3.1 at 2 mm, 1.6 at 5 mm, 1.0 at 7 mm (a layer stays under it).
        work_speed_range: (shapes mode) (lo, hi) TCP speed of working strokes.
        move_speed: (shapes mode) speed of free-space moves (rise, traverse).
        yaw_rate: (shapes mode) the follower's yaw rate (``PlayPolicyConfig.yaw_rate``, rad/s), used to plan
            how much of a turn fits into a free move.
        descend_speed: (shapes mode) speed of the descent into the sand at the start of a stroke.
        clearance: (shapes mode) free moves keep the blade's lower edge this far above the highest sand within
            reach of the blade along the move.
        wall_clearance: (shapes mode) gap kept between the blade's footprint and the tray walls.
        blade_half: (shapes mode) (half length, half thickness) of the blade's footprint (blade 0.12 x 0.02 m).
        center_jitter: (shapes mode) largest offset (each of x, y) of a shape's centre from the sand's centre of
            mass (ring, trench, letter) or from the tray centre (ridge, mound).
        axis_share: (shapes mode) share of shapes whose blade lies near a tray axis (strokes run longest there).
        axis_jitter: (shapes mode) largest deviation (radians) of those from the axis.
        size_range: (shapes mode) (lo, hi) scale of a shape relative to the largest that fits (drawn per shape).
        shift_range: (shapes mode) (lo, hi) share of the free room by which a ridge line / mound centre is moved
            from the tray centre away from the sand's centre of mass (the pushes then carry the sand farther).
        ridge_halfwidth: (shapes mode) (lo, hi) distance from the ridge line where ridge pushes stop (blade face).
        mound_radius: (shapes mode) (lo, hi) distance from the mound centre where mound pushes stop (blade face).
        trench_halfwidth: (shapes mode) (lo, hi) half width of a trench (blade face at the end of each push).
        ring_radius: (shapes mode) (lo, hi) radius of a crater ring / arc (TCP path).
        arc_share: (shapes mode) share of "ring" shapes drawn as a ploughed arc instead of a crater.
        min_push: (shapes mode) ridge pushes shorter than this are left out (a ridge near a wall is pushed
            from the open side only: a bank).
        passes: (shapes mode) times each shape's strokes are run (same geometry, the sand re-read each stroke);
            later passes gather the sand the first one spilled (ploughs go back along the path, mirrored).
        mound_k4_share: (shapes mode) share of mounds pushed from 4 directions (else 3, blade yaws 60 deg apart).
        mound_order: (shapes mode) K=4 mounds: "around" (each push 90 degrees on from the last) or "pairs"
            (opposite pushes back to back).
        arc_span: (shapes mode) (lo, hi) angle covered by an arc.
        plow_angle_range: (shapes mode) (lo, hi) angle of the blade away from face-on while ploughing (arcs,
            letters); the sand slides along the blade (paddle friction 0.4 -> needs > 0.38 rad).
        letter_height: (shapes mode) (lo, hi) height of a letter (shrunk until it fits the tray).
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
    mode: str = "shapes"
    shape_weights: tuple[float, float, float, float, float] = (0.5, 0.05, 0.2, 0.15, 0.1)
    work_depth_range: tuple[float, float] = (0.0005, 0.0015)
    work_speed_range: tuple[float, float] = (0.06, 0.1)
    move_speed: float = 0.4
    yaw_rate: float = 1.2
    descend_speed: float = 0.4
    clearance: float = 0.012
    wall_clearance: float = 0.006
    blade_half: tuple[float, float] = (0.06, 0.01)
    center_jitter: float = 0.03
    axis_share: float = 0.7
    axis_jitter: float = 0.12
    size_range: tuple[float, float] = (0.75, 1.0)
    shift_range: tuple[float, float] = (0.5, 1.0)
    ridge_halfwidth: tuple[float, float] = (0.005, 0.02)
    mound_radius: tuple[float, float] = (0.01, 0.03)
    trench_halfwidth: tuple[float, float] = (0.035, 0.06)
    ring_radius: tuple[float, float] = (0.06, 0.09)
    arc_share: float = 0.4
    passes: int = 1
    min_push: float = 0.04
    mound_k4_share: float = 0.8
    mound_order: str = "pairs"
    arc_span: tuple[float, float] = (2.2, 3.6)
    plow_angle_range: tuple[float, float] = (0.75, 1.1)
    letter_height: tuple[float, float] = (0.12, 0.16)

    def __post_init__(self) -> None:
        self.tray_low = tuple(float(v) for v in self.tray_low)
        self.tray_high = tuple(float(v) for v in self.tray_high)
        if len(self.tray_low) != 2 or len(self.tray_high) != 2:
            raise ValueError(f"tray_low / tray_high must be (x, y), got {self.tray_low}, {self.tray_high}")
        if any(lo >= hi for lo, hi in zip(self.tray_low, self.tray_high)):
            raise ValueError(f"tray_low {self.tray_low} must be below tray_high {self.tray_high}")
        ranges = ("push_depth_range", "stroke_range", "speed_range", "work_depth_range", "work_speed_range",
                  "size_range", "shift_range", "ridge_halfwidth", "mound_radius", "trench_halfwidth", "ring_radius", "arc_span",
                  "plow_angle_range", "letter_height")
        for name in ranges:
            v = getattr(self, name)
            if len(v) != 2:
                raise ValueError(f"{name} must be (lo, hi), got {v!r}")
            lo, hi = (float(x) for x in v)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi and hi > 0):
                raise ValueError(f"{name} must satisfy 0 <= lo <= hi, hi > 0, got {(lo, hi)}")
            setattr(self, name, (lo, hi))
        if len(self.weights) != 4 or min(self.weights) < 0 or sum(self.weights) <= 0:
            raise ValueError(f"weights must be 4 non-negative numbers with a positive sum, got {self.weights}")
        if len(self.shape_weights) != len(PLAY_SHAPES) or min(self.shape_weights) < 0 or sum(self.shape_weights) <= 0:
            raise ValueError(f"shape_weights must be {len(PLAY_SHAPES)} non-negative numbers {PLAY_SHAPES} with a positive sum, got {self.shape_weights}")
        if not 0 <= self.p_small_turn <= 1:
            raise ValueError(f"p_small_turn must be in [0, 1], got {self.p_small_turn}")
        if not 0 <= self.axis_share <= 1:
            raise ValueError(f"axis_share must be in [0, 1], got {self.axis_share}")
        if not 0 <= self.axis_jitter <= math.pi / 4:
            raise ValueError(f"axis_jitter must be in [0, pi/4], got {self.axis_jitter}")
        if not isinstance(self.passes, int) or not 1 <= self.passes <= 10:
            raise ValueError(f"passes must be an int in [1, 10], got {self.passes!r}")
        if not 0 <= self.mound_k4_share <= 1:
            raise ValueError(f"mound_k4_share must be in [0, 1], got {self.mound_k4_share}")
        if self.mound_order not in ("around", "pairs"):
            raise ValueError(f"mound_order must be 'around' or 'pairs', got {self.mound_order!r}")
        if not 0 <= self.arc_share <= 1:
            raise ValueError(f"arc_share must be in [0, 1], got {self.arc_share}")
        if self.margin < 0 or 2 * self.margin >= min(h - l for l, h in zip(self.tray_low, self.tray_high)):
            raise ValueError(f"margin {self.margin} leaves no room inside the tray {self.tray_low}..{self.tray_high}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name in ("approach_speed", "move_speed", "descend_speed", "yaw_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.min_push <= 0.2:
            raise ValueError(f"min_push must be in [0, 0.2] m, got {self.min_push}")
        if not 0 <= self.clearance <= 0.1:
            raise ValueError(f"clearance must be in [0, 0.1] m, got {self.clearance}")
        if len(self.blade_half) != 2 or not all(0 < float(v) < 0.5 for v in self.blade_half):
            raise ValueError(f"blade_half must be (half length, half thickness) in (0, 0.5) m, got {self.blade_half}")
        self.blade_half = tuple(float(v) for v in self.blade_half)
        room = min(h - l for l, h in zip(self.tray_low, self.tray_high)) / 2 - self.blade_half[0]
        if not 0 <= self.wall_clearance < room:
            raise ValueError(f"wall_clearance {self.wall_clearance} must be in [0, {room:.3f}) (the blade must fit the tray)")
        if not 0 <= self.center_jitter <= 0.1:
            raise ValueError(f"center_jitter must be in [0, 0.1] m, got {self.center_jitter}")
        if self.work_depth_range[1] > 0.05:
            raise ValueError(f"work_depth_range {self.work_depth_range}: the blade would skim above the sand (hi <= 0.05 m)")
        if self.size_range[1] > 1.0:
            raise ValueError(f"size_range must lie in (0, 1], got {self.size_range}")
        if self.shift_range[1] > 1.0:
            raise ValueError(f"shift_range must lie in [0, 1], got {self.shift_range}")
        if self.plow_angle_range[1] >= math.pi / 2:
            raise ValueError(f"plow_angle_range must lie below pi/2 (edge-on), got {self.plow_angle_range}")

    @classmethod
    def from_tray(cls, bounds, **kw) -> "GranularPlayConfig":
        """From ``GranularConfig.tray_bounds`` ((x0, x1), (y0, y1), (z0, z1))."""
        (x0, x1), (y0, y1), (z0, _) = bounds
        return cls(tray_low=(x0, y0), tray_high=(x1, y1), floor_z=z0, **kw)


def shape_phase(shape: str) -> int:
    """Primitive id of a shape's working strokes: PHASES[shape] if defined, else its mechanical fallback."""
    return PHASES.get(shape, PHASES[SHAPE_FALLBACK_PHASE[shape]])


def granular_program(rng: np.random.Generator, view: EnvView, cfg: GranularPlayConfig | None = None) -> Program:
    """Endless paddle play over the sand; yields primitives (lists of waypoints), receives EnvViews.
    ``cfg.mode`` picks the shape-building program (default) or the original single strokes."""
    cfg = cfg or GranularPlayConfig()
    if cfg.mode == "strokes":
        return stroke_program(rng, view, cfg)
    return shape_program(rng, view, cfg)


# ================================================================================================ shapes
def blade_footprint(yaw: float, half: tuple[float, float]) -> np.ndarray:
    """(x, y) half extents of the axis-aligned box around the blade's footprint at ``yaw``."""
    a, b = half
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    return np.array([a * c + b * s, a * s + b * c])


def yaw_sequence(yaws, current: float, limit: float = _YAW_LIMIT) -> np.ndarray:
    """A continuous blade-yaw path (radians, any branch) shifted by the k*pi (the blade is symmetric) that keeps
    it inside [-limit, limit] and starts nearest ``current``; if no shift fits, the one overshooting least."""
    y = np.unwrap(np.asarray(yaws, dtype=np.float64), period=math.pi)
    best, best_key = None, None
    for k in range(-4, 5):
        z = y + k * math.pi
        over = max(0.0, float(np.abs(z).max()) - limit)
        key = (over > 1e-9, over, abs(z[0] - current))
        if best_key is None or key < best_key:
            best, best_key = z, key
    return best


class _Shaper:
    """Builds the waypoints of shape strokes for one environment (tray geometry, free moves, clipping)."""

    def __init__(self, cfg: GranularPlayConfig, rng: np.random.Generator):
        self.cfg = cfg
        self.rng = rng
        self.lo = np.array(cfg.tray_low, dtype=np.float64)
        self.hi = np.array(cfg.tray_high, dtype=np.float64)
        self.center = 0.5 * (self.lo + self.hi)

    def fit(self, xy, yaw: float) -> np.ndarray:
        """TCP (x, y) clipped so the blade's footprint at ``yaw`` stays ``wall_clearance`` inside the tray."""
        h = blade_footprint(yaw, self.cfg.blade_half) + self.cfg.wall_clearance
        lo, hi = self.lo + h, self.hi - h
        return np.minimum(np.maximum(np.asarray(xy, dtype=np.float64), lo), np.maximum(hi, lo))

    def fits(self, xy, yaw: float, tol: float = 1e-6) -> bool:
        return bool(np.abs(self.fit(xy, yaw) - np.asarray(xy)).max() <= tol)

    def work_z(self) -> float:
        return self.cfg.floor_z + float(self.rng.uniform(*self.cfg.work_depth_range))

    def clear_z(self, scene: np.ndarray, a, b, yaw_a: float, yaw_b: float) -> float:
        """Lower-edge height that clears the sand the blade would sweep moving from a to b ((x, y) TCP) while
        turning from yaw_a to yaw_b: the highest particle inside the blade's footprint (+5 mm, none at a, where
        the sand heaped against the blade face stays behind) at any point along the move (a disc of the blade's
        half length where it turns by more than 0.3 rad), plus ``clearance``."""
        a = np.asarray(a, dtype=np.float64)[:2]
        b = np.asarray(b, dtype=np.float64)[:2]
        L, T = self.cfg.blade_half
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / 0.01)) + 1)
        turn = abs(yaw_b - yaw_a) > 0.3
        xy = scene[:, :2]
        top = -np.inf
        for k, f in enumerate(np.linspace(0.0, 1.0, n)):
            c = a + f * (b - a)
            rel = xy - c
            if turn and k > 0:
                inside = np.einsum("ij,ij->i", rel, rel) <= (L + 0.005) ** 2
            else:
                m = 0.0 if k == 0 else 0.005
                inside = np.zeros(len(xy), dtype=bool)
                for y in ((yaw_a,) if k == 0 else (yaw_a, yaw_b)):
                    ca, sa = math.cos(y), math.sin(y)
                    inside |= (np.abs(rel[:, 0] * ca + rel[:, 1] * sa) <= L + m) & (np.abs(-rel[:, 0] * sa + rel[:, 1] * ca) <= T + m)
            if inside.any():
                top = max(top, float(scene[inside, 2].max()))
        return max(top, self.cfg.floor_z) + self.cfg.clearance

    def _hits(self, scene: np.ndarray, xy, z: float, yaw: float, margin: float = 0.004) -> bool:
        """Whether the blade (lower edge at z, footprint + margin) at (xy, yaw) would touch sand."""
        L, T = self.cfg.blade_half
        rel = scene[:, :2] - np.asarray(xy)[None, :2]
        ca, sa = math.cos(yaw), math.sin(yaw)
        inside = (np.abs(rel[:, 0] * ca + rel[:, 1] * sa) <= L + margin) & (np.abs(-rel[:, 0] * sa + rel[:, 1] * ca) <= T + margin)
        return bool((scene[inside, 2] > z - 0.002).any())

    def _leg_clear(self, scene: np.ndarray, p, q, yaw_p: float, yaw_q: float, speed: float, near: list) -> tuple[bool, float]:
        """Whether a straight TCP move p -> q (3D) at ``speed``, the yaw turning from yaw_p toward yaw_q at
        ``yaw_rate`` meanwhile (as the follower does), keeps the blade out of the sand, except within 1.5 cm
        (horizontally) of the points in ``near`` (where the blade leaves / enters the sand). -> (clear, yaw at q)."""
        p, q = np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64)
        d = float(np.linalg.norm(q - p))
        dy = yaw_q - yaw_p
        n = max(2, int(math.ceil(d / 0.008)) + 1)
        for f in np.linspace(0.0, 1.0, n):
            x = p + f * (q - p)
            if any(np.linalg.norm(x[:2] - np.asarray(c)[:2]) < 0.015 for c in near):
                continue
            y = yaw_p + math.copysign(min(abs(dy), self.cfg.yaw_rate * f * d / speed), dy)
            if self._hits(scene, x[:2], x[2], y):
                return False, yaw_p
        turned = min(abs(dy), self.cfg.yaw_rate * d / speed)
        return True, yaw_p + math.copysign(turned, dy)

    def free_move(self, scene: np.ndarray, cur, yaw_cur: float, target, yaw_goal: float) -> tuple[list[Waypoint], float]:
        """Waypoints (phase "reposition") from the TCP at ``cur`` (3D) to ``target`` (3D, in the sand at a
        stroke's start) with the blade clear of the sand on the way: of a straight move, two-leg moves (over an
        apex, rise then diagonal, diagonal then descend) and rise - traverse - descend (at ``clear_z``), the
        clear one with the fewest control steps (each leg ends on a step boundary). The blade turns toward
        ``yaw_goal`` only as far as the move's duration allows (the follower would otherwise wait at the end
        of the move): -> (waypoints, the yaw reached)."""
        rep, v, rate = PHASES["reposition"], self.cfg.move_speed, self.cfg.yaw_rate
        cur, target = np.asarray(cur, dtype=np.float64), np.asarray(target, dtype=np.float64)
        near = [cur, target]
        dy = yaw_goal - yaw_cur
        hz = self.clear_z(scene, cur, target, yaw_cur, yaw_goal)
        top = max(hz, min(cur[2], hz + 0.03))
        above_cur = np.array([cur[0], cur[1], max(cur[2], hz)])
        above_tgt = np.array([target[0], target[1], top])
        cands = [[target]]
        for f in (0.5, 0.25, 0.75):
            cands.append([np.array([cur[0] + f * (target[0] - cur[0]), cur[1] + f * (target[1] - cur[1]), top]), target])
        cands += [[above_cur, target], [above_tgt, target], [above_cur, above_tgt, target]]

        def plan(legs):
            """(steps per leg, yaw at the end of each leg) for the follower at move_speed."""
            pts = [cur] + list(legs)
            steps = [max(1, math.ceil(np.linalg.norm(b - a) / (v * 0.1) - 1e-9)) for a, b in zip(pts[:-1], pts[1:])]
            cum = np.cumsum(steps)
            yaws = [yaw_cur + math.copysign(min(abs(dy), rate * 0.1 * c * 0.999), dy) for c in cum]
            return steps, yaws

        def clear(legs, yaws):
            y = yaw_cur
            for a, b, yb in zip([cur] + list(legs[:-1]), legs, yaws):
                ok, y = self._leg_clear(scene, a, b, y, yb, v, near)
                if not ok:
                    return False
            return True

        order = sorted(cands, key=lambda legs: sum(plan(legs)[0]))
        for legs in order:
            _, yaws = plan(legs)
            if clear(legs, yaws):
                return [self.wp(p[:2], p[2], y, rep) for p, y in zip(legs, yaws)], yaws[-1]
        legs = order[-1] if cur[2] >= hz - 0.003 else [above_cur, above_tgt, target]
        _, yaws = plan(legs)  # nothing cleared by the model: the highest path
        return [self.wp(p[:2], p[2], y, rep) for p, y in zip(legs, yaws)], yaws[-1]

    def wp(self, xy, z, yaw, phase: int, speed: float | None = None, hold: int = 0, settle: bool = False) -> Waypoint:
        """A TCP target; (x, y) clipped so the blade's footprint at ``yaw`` stays inside the tray."""
        xy = self.fit(xy, yaw)
        z = min(max(float(z), self.cfg.floor_z), 0.35)
        return Waypoint((float(xy[0]), float(xy[1]), z), float(yaw), False, phase, speed or self.cfg.move_speed, hold, settle)

    def stroke(self, view: EnvView, path, yaws, phase: int, speed: float | None = None,
               z: float | None = None, phases=None, turn_in_work: bool = True, start_slack: float = 0.01) -> list[Waypoint]:
        """Free move to path[0] in the sand (``free_move``, phase "reposition"), then the working path
        (TCP points (K, 2) with blade yaws (K,)) at one blade height; ``phases`` (K-1 ids, optional) labels the
        segments toward points 1..K-1 (default ``phase``; "reposition" ones run at ``move_speed``). Points
        are clipped into the tray. ``turn_in_work``: a turn toward yaws[0] longer than the free move finishes
        during the first working segment (else the blade turns in place at path[0] first), provided the
        unturned blade fits within ``start_slack`` of path[0] (else the turn finishes before the descent)."""
        rep = PHASES["reposition"]
        path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
        ys = np.clip(yaw_sequence(yaws, view.tcp_yaw), -_YAW_HARD, _YAW_HARD)
        pts = np.stack([self.fit(p, y) for p, y in zip(path, ys)])
        z = self.work_z() if z is None else z
        speed = speed or float(self.rng.uniform(*self.cfg.work_speed_range))
        scene = view.scene_points
        cur = np.asarray(view.tcp_pos, dtype=np.float64)
        wps: list[Waypoint] = []
        if np.linalg.norm(cur[:2] - pts[0]) > 0.004 or cur[2] > z + 0.01:
            # the blade turns only as far as the free move's duration allows; the rest of the turn happens in
            # the sand, during the first working segment (a sweeping start), instead of waiting in the air
            start = np.array([pts[0][0], pts[0][1], z])
            moves, y0 = self.free_move(scene, cur, view.tcp_yaw, start, ys[0])
            if abs(y0 - ys[0]) > 1e-6:
                moved = self.fit(pts[0], y0)
                if turn_in_work and np.linalg.norm(moved - pts[0]) <= start_slack:
                    start[:2] = moved
                    moves, y0 = self.free_move(scene, cur, view.tcp_yaw, start, ys[0])
                else:  # the unturned blade would not fit at the start (a wall): finish the turn on the way
                    moves[-1] = self.wp(start[:2], z, ys[0], rep)
            pts[0] = start[:2]
            wps += moves
        elif abs(ys[0] - view.tcp_yaw) > 0.05 and not turn_in_work:  # already down here: turn in place first
            wps.append(self.wp(pts[0], z, ys[0], rep, speed=self.cfg.descend_speed))
        for k, (p, y) in enumerate(zip(pts[1:], ys[1:])):
            ph = phase if phases is None else phases[k]
            wps.append(self.wp(p, z, y, ph, speed=self.cfg.move_speed if ph == rep else speed))
        return wps

    # ---------------------------------------------------------------------------------------- choices
    def orientation(self, view: EnvView, offset: float = 0.0) -> float:
        """A shape orientation (the first blade yaw is orientation + offset). With probability ``axis_share``
        the blade lies near a tray axis (+- ``axis_jitter``; of the two, the one nearer the current yaw), where
        its strokes run longest in the square tray; else, with probability p_small_turn, near the current yaw
        (the wrist turns at most 1.2 rad/s); else uniform. Turned by pi at random (same blade yaw)."""
        rng = self.rng
        flip = math.pi if rng.random() < 0.5 else 0.0
        if rng.random() < self.cfg.axis_share:
            k = round(view.tcp_yaw / (math.pi / 2))
            yaw = k * math.pi / 2 + float(rng.uniform(-self.cfg.axis_jitter, self.cfg.axis_jitter))
            return yaw - offset + flip
        if rng.random() < self.cfg.p_small_turn:
            return view.tcp_yaw - offset + float(rng.uniform(-0.7, 0.7)) + flip
        return float(rng.uniform(-math.pi, math.pi))

    def sand_center(self, scene: np.ndarray) -> np.ndarray:
        """Centre of mass of the sand above the floor layer (where a shape that digs finds material)."""
        above = scene[scene[:, 2] > self.cfg.floor_z + 0.006]
        c = (above if len(above) > 20 else scene)[:, :2].mean(axis=0)
        return c

    def jitter(self, c) -> np.ndarray:
        j = self.cfg.center_jitter
        return np.asarray(c, dtype=np.float64) + self.rng.uniform(-j, j, size=2)

    def size(self) -> float:
        return float(self.rng.uniform(*self.cfg.size_range))

    def reach(self, c, direction, yaw: float) -> float:
        """How far the TCP can go from c along the unit ``direction`` with the blade at ``yaw``."""
        h = blade_footprint(yaw, self.cfg.blade_half) + self.cfg.wall_clearance
        lo, hi = self.lo + h, self.hi - h
        best = np.inf
        for k in range(2):
            d = direction[k]
            if d > 1e-9:
                best = min(best, (hi[k] - c[k]) / d)
            elif d < -1e-9:
                best = min(best, (lo[k] - c[k]) / d)
        return float(max(best, 0.0))


def _unit(a: float) -> np.ndarray:
    return np.array([math.cos(a), math.sin(a)])


def _columns(g: _Shaper, c: np.ndarray, u: np.ndarray, n: np.ndarray, yaw: float, need: float, two: bool) -> list[float]:
    """Offsets along u of one or two blade-length columns through c (two: 9-11.5 cm apart, so they overlap
    slightly) where the blade (at ``yaw``) travels farthest along +-n in total, each way at least ``need``."""
    s = np.arange(-0.15, 0.1501, 0.005)
    reach = np.array([g.reach(c + v * u, n, yaw) + g.reach(c + v * u, -n, yaw) if g.fits(c + v * u, yaw) else -1.0 for v in s])
    each = np.array([min(g.reach(c + v * u, n, yaw), g.reach(c + v * u, -n, yaw)) for v in s])
    ok = (reach > 0) & (each >= need)
    if not ok.any():
        return [0.0]
    best1 = int(np.argmax(np.where(ok, reach, -1.0)))
    if not two:
        return [float(s[best1])]
    best, pair = -1.0, None
    for a in np.flatnonzero(ok):
        for b in np.flatnonzero(ok):
            gap = s[b] - s[a]
            if 0.09 - 1e-9 <= gap <= 0.115 + 1e-9 and reach[a] + reach[b] > best:
                best, pair = reach[a] + reach[b], (float(s[a]), float(s[b]))
    return list(pair) if pair is not None and best > 1.3 * reach[best1] else [float(s[best1])]


def _ridge(g: _Shaper, view: EnvView) -> Iterator[list[Waypoint]]:
    """Face-on pushes from both sides (as far out as the tray allows) toward a line, the blade parallel to it
    -> a ridge along the line; one or two columns along it."""
    cfg, rng = g.cfg, g.rng
    th = g.orientation(view)  # blade along the line: yaw = th
    u, n = _unit(th), _unit(th + math.pi / 2)
    w = float(rng.uniform(*cfg.ridge_halfwidth)) + cfg.blade_half[1]
    # the line moves away from the sand's centre of mass (long pushes carry the sand over to it)
    c0 = g.fit(g.jitter(g.center), th)
    com = float((g.sand_center(view.scene_points) - c0) @ n)
    away = -1.0 if com > 0 else 1.0
    room = max(0.0, g.reach(c0, away * n, th) - w - 0.01)
    c = c0 + away * float(rng.uniform(*cfg.shift_range)) * room * n
    cols = _columns(g, c, u, n, th, w + 0.03, two=g.size() > 0.5 * (cfg.size_range[0] + cfg.size_range[1]) or rng.random() < 0.5)
    ph = shape_phase("ridge")
    side = -away  # the sand's side first
    if rng.random() < 0.5:
        cols = cols[::-1]
    for _ in range(cfg.passes):
        for s in (side, -side):
            for col in cols:
                base = c + col * u
                far = g.reach(base, s * n, th)
                if far <= w + cfg.min_push:
                    continue
                view = yield g.stroke(view, [base + s * far * n, base + s * w * n], [th, th], ph)
            cols = cols[::-1]


def _mound(g: _Shaper, view: EnvView) -> Iterator[list[Waypoint]]:
    """Face-on pushes from K directions toward a centre -> a mound. K = 3 (blade yaws 60 degrees apart, mod pi)
    or 4 (opposite pushes back to back); the blade finishes each turn while already pushing."""
    cfg, rng = g.cfg, g.rng
    K = int(rng.choice([3, 4], p=[1.0 - cfg.mound_k4_share, cfg.mound_k4_share]))
    phi0 = g.orientation(view, offset=math.pi / 2)
    r = float(rng.uniform(*cfg.mound_radius)) + cfg.blade_half[1]
    # the centre moves away from the sand's centre of mass (the pushes carry the sand over to it)
    c0 = g.jitter(g.center)
    dvec = c0 - g.sand_center(view.scene_points)
    dn = float(np.linalg.norm(dvec))
    e_away = dvec / dn if dn > 0.005 else _unit(float(rng.uniform(-math.pi, math.pi)))
    room = max(0.0, g.reach(c0, e_away, 0.0) - r - 0.06)  # the push from that side keeps >= 6 cm
    c = c0 + float(rng.uniform(*cfg.shift_range)) * room * e_away
    ph = shape_phase("mound")
    sgn = 1.0 if rng.random() < 0.5 else -1.0
    if K == 3:  # directions 0, 240, 120 degrees: blade yaws +90, +330 = -30, +210 = +30 (mod 180): 60 degree steps
        order = [phi0, phi0 + sgn * 4 * math.pi / 3, phi0 + sgn * 2 * math.pi / 3]
    elif cfg.mound_order == "pairs":  # opposite pushes back to back (same blade yaw), one 90 degree turn
        order = [phi0, phi0 + math.pi, phi0 + sgn * math.pi / 2, phi0 + sgn * math.pi / 2 + math.pi]
    else:  # "around": 90 degrees on each time, the free moves run outward beside the pile, not over it
        order = [phi0 + sgn * k * math.pi / 2 for k in range(4)]
    for k in range(cfg.passes):
        for phi in (order if k % 2 == 0 else order[::-1]):  # back the same way: no long turn between passes
            e = _unit(phi)
            yaw = phi + math.pi / 2
            far = g.reach(c, e, yaw)
            if far <= r + 0.02:
                continue
            # a turn not finished in the air finishes while pushing, from where the unturned blade fits
            view = yield g.stroke(view, [c + far * e, c + r * e], [yaw, yaw], ph, start_slack=0.07)


def _trench(g: _Shaper, view: EnvView) -> Iterator[list[Waypoint]]:
    """The blade parallel to a line starts on it, pushes out to one side, then back across to the other side in
    one continuous stroke -> a channel between two berms; one or two columns along the line."""
    cfg, rng = g.cfg, g.rng
    th = g.orientation(view)
    u, n = _unit(th), _unit(th + math.pi / 2)
    c = g.fit(g.jitter(g.sand_center(view.scene_points)), th)
    w = float(rng.uniform(*cfg.trench_halfwidth))
    cols = _columns(g, c, u, n, th, 0.6 * w, two=rng.random() < 0.6)
    if rng.random() < 0.5:
        cols = cols[::-1]
    ph = shape_phase("trench")
    s = 1.0 if rng.random() < 0.5 else -1.0
    for col in [v for _ in range(cfg.passes) for v in cols]:
        base = c + col * u
        wa = min(w, g.reach(base, s * n, th))
        wb = min(w, g.reach(base, -s * n, th))
        start = base - s * 0.4 * cfg.blade_half[1] * n
        view = yield g.stroke(view, [start, base + s * wa * n, base - s * wb * n], [th, th, th], ph)
        s = -s


def _crater(g: _Shaper, view: EnvView) -> Iterator[list[Waypoint]]:
    """Diameters pushed out from a centre to +R and back across to -R (the blade turning to the next diameter
    on its way out) -> a cleared disc inside a ring berm. One continuous stroke."""
    cfg, rng = g.cfg, g.rng
    D = int(rng.choice([2, 3]))
    phi0 = g.orientation(view, offset=math.pi / 2)
    c = g.fit(g.jitter(g.sand_center(view.scene_points)), phi0 + math.pi / 2)
    R = g.size() * float(rng.uniform(*cfg.ring_radius))
    ph = shape_phase("ring")
    rep = PHASES["reposition"]
    sgn = 1.0 if rng.random() < 0.5 else -1.0
    path, yaws, phases = [c], [phi0 + math.pi / 2], []
    for k in range(D):
        phi = phi0 + sgn * math.pi * k / D
        e = _unit(phi)
        yaw = phi + math.pi / 2
        if k > 0:  # back to the centre over the cleared floor
            path.append(c)
            yaws.append(yaws[-1])
            phases.append(rep)
        path += [c + min(R, g.reach(c, e, yaw)) * e, c - min(R, g.reach(c, -e, yaw)) * e]
        yaws += [yaw, yaw]
        phases += [ph, ph]
    for _ in range(cfg.passes):
        view = yield g.stroke(view, path, yaws, ph, phases=phases)


def _plow_path(g: _Shaper, pts: np.ndarray, gamma: float, side: float, phase: int, view: EnvView) -> list[Waypoint]:
    """Plough along a polyline (TCP points (K, 2)): blade yaw = tangent + pi/2 - side*gamma (sand thrown to
    the right of the motion for side=+1). At sharp corners the blade turns in place (still in the sand)."""
    seg = np.diff(pts, axis=0)
    keep = np.concatenate([[True], np.linalg.norm(seg, axis=1) > 1e-6])
    pts = pts[keep]
    seg = np.diff(pts, axis=0)
    ang = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    path, yaws = [pts[0]], [ang[0] + math.pi / 2 - side * gamma]
    for i in range(len(seg)):
        y = ang[i] + math.pi / 2 - side * gamma
        if abs(y - yaws[-1]) > 0.35:  # corner: turn at the current point first
            path.append(path[-1])
            yaws.append(y)
        path.append(pts[i + 1])
        yaws.append(y)
    return g.stroke(view, np.array(path), np.array(yaws), phase)


def _range_shift(yaws, limit: float = _YAW_LIMIT) -> float:
    """The smallest rotation d such that the blade-yaw path ``yaws`` + d (+ some k pi) lies in [-limit, limit]
    (0 if it cannot: a path wider than 2 * limit)."""
    y = np.unwrap(np.asarray(yaws, dtype=np.float64), period=math.pi)
    lo, hi = float(y.min()), float(y.max())
    best = None
    for k in range(-5, 6):
        a, b = -limit - lo - k * math.pi, limit - hi - k * math.pi
        if a <= b:
            d = min(max(0.0, a), b)
            if best is None or abs(d) < abs(best):
                best = d
    return 0.0 if best is None else best


def _plow_yaws(pts: np.ndarray, gamma: float, side: float) -> np.ndarray:
    seg = np.diff(pts, axis=0)
    return np.unwrap(np.arctan2(seg[:, 1], seg[:, 0])) + math.pi / 2 - side * gamma


def _arc_points(center, radius: float, a0: float, a1: float, step: float = 0.025) -> np.ndarray:
    n = max(2, int(math.ceil(abs(a1 - a0) * radius / step)) + 1)
    a = np.linspace(a0, a1, n)
    return np.asarray(center)[None] + radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def _arc(g: _Shaper, view: EnvView) -> Iterator[list[Waypoint]]:
    """An angled blade ploughs along a circular arc, throwing the sand outward -> a berm arc."""
    cfg, rng = g.cfg, g.rng
    gamma = float(rng.uniform(*cfg.plow_angle_range))
    span = float(rng.uniform(*cfg.arc_span))
    ccw = 1.0 if rng.random() < 0.5 else -1.0
    # CCW: outward is the right of the motion (side +1); CW: the left
    side = ccw
    R = g.size() * float(rng.uniform(*cfg.ring_radius))
    a0 = g.orientation(view, offset=ccw * math.pi / 2 + math.pi / 2 - side * gamma)  # yaw at a0 near the current
    a0 += _range_shift(_plow_yaws(_arc_points((0.0, 0.0), R, a0, a0 + ccw * span), gamma, side))
    c = g.jitter(g.sand_center(view.scene_points))
    for _ in range(30):  # shrink / recentre until the whole arc fits the tray
        pts = _arc_points(c, R, a0, a0 + ccw * span)
        seg = np.diff(pts, axis=0)
        yaws = np.arctan2(seg[:, 1], seg[:, 0]) + math.pi / 2 - side * gamma
        if all(g.fits(p, y) for p, y in zip(pts[1:], yaws)) and g.fits(pts[0], yaws[0]):
            break
        c = 0.8 * c + 0.2 * g.center
        R *= 0.95
    for k in range(cfg.passes):
        view = yield _plow_path(g, pts if k % 2 == 0 else pts[::-1], gamma, side if k % 2 == 0 else -side, shape_phase("arc"), view)


def _ring(g: _Shaper, view: EnvView) -> Iterator[list[Waypoint]]:
    if g.rng.random() < g.cfg.arc_share:
        yield from _arc(g, view)
    else:
        yield from _crater(g, view)


def letter_polyline(letter: str) -> np.ndarray:
    """Centre line of a letter, (K, 2) in units of its height, centred at the origin, drawn in this order."""
    if letter == "L":
        p = [(0.0, 1.0), (0.0, 0.0), (0.65, 0.0)]
    elif letter == "V":
        p = [(-0.4, 1.0), (0.0, 0.0), (0.4, 1.0)]
    elif letter == "Z":
        p = [(-0.4, 1.0), (0.4, 1.0), (-0.4, 0.0), (0.4, 0.0)]
    elif letter == "S":
        up = _arc_points((0.0, 0.75), 0.25, math.radians(10), math.radians(270), step=0.08)
        lo = _arc_points((0.0, 0.25), 0.25, math.radians(90), math.radians(-170), step=0.08)
        p = np.concatenate([up, lo[1:]])
    elif letter == "C":
        p = _arc_points((0.0, 0.5), 0.5, math.radians(50), math.radians(310), step=0.12)
    elif letter == "U":
        down = [(-0.4, 1.0), (-0.4, 0.4)]
        bottom = _arc_points((0.0, 0.4), 0.4, math.pi, 2 * math.pi, step=0.12)
        p = np.concatenate([down, bottom[1:], [(0.4, 1.0)]])
    else:
        raise ValueError(f"no plough path for letter {letter!r}; one of {PLAY_LETTERS} (of the alphabet {''.join(LETTERS)})")
    p = np.asarray(p, dtype=np.float64)
    return p - 0.5 * (p.min(axis=0) + p.max(axis=0))


def _letter(g: _Shaper, view: EnvView) -> Iterator[list[Waypoint]]:
    """A letter drawn as a ploughed furrow (the sand thrown to one side of the stroke)."""
    cfg, rng = g.cfg, g.rng
    letter = str(rng.choice(PLAY_LETTERS))
    gamma = float(rng.uniform(*cfg.plow_angle_range))
    side = 1.0 if rng.random() < 0.5 else -1.0
    base = letter_polyline(letter)
    if rng.random() < 0.5:  # either end first
        base = base[::-1]
    seg0 = base[1] - base[0]
    first = math.atan2(seg0[1], seg0[0]) + math.pi / 2 - side * gamma
    rot = g.orientation(view, offset=first)  # first blade yaw near the current one
    rot += _range_shift(_plow_yaws(base, gamma, side) + rot)
    R = np.array([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]])
    h = float(rng.uniform(*cfg.letter_height))
    c = g.jitter(g.sand_center(view.scene_points))
    pts = None
    for _ in range(40):  # shrink / recentre until the letter fits the tray
        pts = c[None] + (base @ R.T) * h
        seg = np.diff(pts, axis=0)
        ys = np.arctan2(seg[:, 1], seg[:, 0]) + math.pi / 2 - side * gamma
        if all(g.fits(p, y) and g.fits(q, y) for p, q, y in zip(pts[:-1], pts[1:], ys)):
            break
        c = 0.8 * c + 0.2 * g.center
        h *= 0.95
    for k in range(cfg.passes):
        view = yield _plow_path(g, pts if k % 2 == 0 else pts[::-1], gamma, side if k % 2 == 0 else -side, shape_phase("letter"), view)


_SHAPE_FUNCS = {"ridge": _ridge, "mound": _mound, "trench": _trench, "ring": _ring, "letter": _letter}


def shape_program(rng: np.random.Generator, view: EnvView, cfg: GranularPlayConfig | None = None) -> Program:
    """Endless shape building: a random shape (``cfg.shape_weights``), its strokes one primitive each (every
    stroke re-reads the sand), then the next shape. ``program.shapes`` is not kept; the phase ids say it."""
    cfg = cfg or GranularPlayConfig()
    g = _Shaper(cfg, rng)
    w = np.asarray(cfg.shape_weights, dtype=np.float64)
    w = w / w.sum()
    while True:
        shape = PLAY_SHAPES[int(rng.choice(len(PLAY_SHAPES), p=w))]
        sub = _SHAPE_FUNCS[shape](g, view)
        produced = False
        try:
            wps = next(sub)
            while True:
                if wps:
                    produced = True
                    view = yield wps
                wps = sub.send(view)
        except StopIteration:
            pass
        if not produced:  # nothing to do (degenerate geometry): a short hold so the loop cannot spin
            view = yield [g.wp(view.tcp_pos[:2], view.tcp_pos[2], view.tcp_yaw, PHASES["reposition"], hold=1)]


# ================================================================================ strokes (pre-issue-11)
def _yaw_for(direction_angle: float, offset: float = 0.0, current: float = 0.0) -> float:
    """Blade perpendicular to the motion (+ offset). The blade is symmetric, so of the equivalent yaws
    (y + k pi) the one nearest ``current`` within the wrist's comfortable range [-2.6, 2.6] is chosen."""
    y = wrap_angle(direction_angle + math.pi / 2 + offset)
    cands = [c for c in (y - math.pi, y, y + math.pi) if abs(c) <= _YAW_LIMIT] or [y]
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


def stroke_program(rng: np.random.Generator, view: EnvView, cfg: GranularPlayConfig | None = None) -> Program:
    """The original (pre-issue-11) play: single push / sweep / press / flatten strokes through random sand."""
    cfg = cfg or GranularPlayConfig(mode="strokes")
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
