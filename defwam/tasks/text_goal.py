"""Free-text goals: a word (A-Z, 0-9, spaces) drawn by the rope or raised as sand ridges (numpy).

The stroke font :data:`GLYPHS` holds one entry per character: a list of strokes, each a polyline in the unit box
[-0.5, 0.5]^2 (x right, y up; cap height 1, baseline y = -0.5). The ten single-stroke letters of the goal presets
(``defwam.tasks.presets.LETTER_STROKES``: C J L M N S U V W Z) are those very polylines; the others are drawn here
for a rope: every glyph is one stroke, retracing a bar where the letter needs it (the middle bar of E and F, the
crossbar of A and H, ...), so a rope can lay it without lifting. (A font outline such as matplotlib's TextPath
is a closed contour around each stroke: a rope would have to trace every letter twice.)

- :func:`normalize_text`: upper case, runs of spaces collapsed; anything but A-Z, 0-9 and spaces is a ValueError
  naming the bad characters.
- :func:`layout`: the glyphs side by side (``LETTER_GAP`` between glyphs, ``SPACE_WIDTH`` more for a space),
  centred at the origin, in cap-height units.
- :func:`rope_text_goal` (rope tasks): ONE continuous polyline, the glyph strokes in order joined by straight
  connectors (each glyph traced forwards or backwards, whichever makes the connectors cheapest: along the baseline
  or cap line rather than across the letters), scaled so the
  rope's ``n`` beads laid along it are exactly the rope's rest spacing ``rope_length / (n - 1)`` apart (beads
  are stepped along the path at that straight-line distance, so corners are cut by less than a bead spacing and
  the path is a little longer than the rope), at z = bead radius, rotated by ``yaw`` and placed with its centroid
  at ``center`` inside the workspace. Refused (ValueError saying why and how many characters fit) when the letters
  would be lower than :data:`ROPE_MIN_LETTER_BEADS` bead diameters, or when the word at the rope's length does
  not fit the workspace (a shrunk word would be shorter than the rope). Where a bar is retraced the goal lays the
  rope on itself; ``TextGoal.overlaps`` counts those bead pairs.
- :func:`sand_text_goal` (sand tasks): ridges along every stroke (connectors, i.e. pen-up moves, are not drawn)
  whose volume matches the sand's, filled with jittered points exactly like the sand letter presets
  (:func:`defwam.tasks.presets.sand_fill`); the word is as large as fits the tray (times ``scale``) and its
  letters must be at least :data:`SAND_MIN_LETTER_GRAINS` grain spacings high.

Both return a :class:`TextGoal`: the points ``(n, 3) float32`` and what was measured (letter height, bead
spacing, path length, ...). The tasks reach them through ``Task.make_text_goal``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from defwam.tasks import presets

__all__ = ["GLYPHS", "CHARSET", "MAX_TEXT_CHARS", "LETTER_GAP", "SPACE_WIDTH", "ROPE_MIN_LETTER_BEADS",
           "SAND_MIN_LETTER_GRAINS", "TextGoal", "normalize_text", "layout", "rope_path", "rope_text_goal",
           "sand_text_goal", "check_rope_goal", "self_overlaps"]

MAX_TEXT_CHARS = 12
"""Most characters (spaces included) of one text goal."""
LETTER_GAP = 0.3
"""Gap between neighbouring glyphs, cap heights."""
SPACE_WIDTH = 0.5
"""Extra gap a space adds, cap heights."""
ROPE_MIN_LETTER_BEADS = 4.0
"""Smallest rope letter: cap height >= this many bead diameters (4 cm for the 5 mm beads of the default rope).
Below it the bars of an E (half a cap height apart) come closer than two bead diameters and the letter blurs."""
ROPE_SPACING_TOL = 0.03
"""Neighbouring beads of a rope text goal must be the rope's rest spacing apart within this fraction."""
SAND_MIN_LETTER_GRAINS = 8.0
"""Smallest sand letter: cap height >= this many grain spacings (5 cm for the default sand). Lower letters have
ridges narrower than ~1.5 grains, which the sand cannot hold apart."""
SAND_RIDGE_FRAC = 0.09
"""Sand ridge half-width as a fraction of the cap height (as the sand letter presets: 0.09 x their size)."""
SAND_MIN_RIDGE_GRAINS = 1.5
"""Sand ridges are at least this many grain spacings wide on each side of the stroke."""


def _arc(cx: float, cy: float, rx: float, ry: float, deg0: float, deg1: float, step: float = 15.0) -> list:
    """Points of an elliptic arc from angle ``deg0`` to ``deg1`` (degrees, counter-clockwise when increasing)."""
    k = max(2, int(round(abs(deg1 - deg0) / step)))
    t = np.radians(np.linspace(deg0, deg1, k + 1))
    return [(float(cx + rx * np.cos(a)), float(cy + ry * np.sin(a))) for a in t]


def _glyphs() -> dict[str, list[list[tuple[float, float]]]]:
    g: dict[str, list] = {c: [list(p)] for c, p in presets.LETTER_STROKES.items()}  # the presets' own letters
    w = 0.3  # half-width of most glyphs
    g["A"] = [[(-w, -0.5), (-0.15, 0.0), (0.15, 0.0), (-0.15, 0.0), (0.0, 0.5), (w, -0.5)]]
    g["B"] = [[(-w, -0.5), (-w, 0.5), (0.02, 0.5)] + _arc(0.02, 0.25, 0.25, 0.25, 90, -90)
              + [(-w, 0.0), (0.05, 0.0)] + _arc(0.05, -0.25, 0.25, 0.25, 90, -90) + [(-w, -0.5)]]
    g["D"] = [[(-w, -0.5), (-w, 0.5), (-0.05, 0.5)] + _arc(-0.05, 0.0, 0.35, 0.5, 90, -90) + [(-w, -0.5)]]
    g["E"] = [[(w, 0.5), (-w, 0.5), (-w, 0.0), (0.2, 0.0), (-w, 0.0), (-w, -0.5), (w, -0.5)]]
    g["F"] = [[(w, 0.5), (-w, 0.5), (-w, 0.0), (0.2, 0.0), (-w, 0.0), (-w, -0.5)]]
    g["G"] = [_arc(0.0, 0.0, 0.32, 0.5, 40, 330) + [(0.32, -0.05), (0.05, -0.05)]]
    g["H"] = [[(-w, -0.5), (-w, 0.0), (-w, 0.5), (-w, 0.0), (w, 0.0), (w, 0.5), (w, 0.0), (w, -0.5)]]
    g["I"] = [[(0.0, 0.5), (0.0, -0.5)]]
    g["K"] = [[(-w, 0.5), (-w, -0.5), (-w, -0.1), (w, 0.5), (-0.03, 0.17), (w, -0.5)]]
    g["O"] = [_arc(0.0, 0.0, 0.33, 0.5, -90, 270)]
    g["P"] = [[(-w, -0.5), (-w, 0.5), (0.05, 0.5)] + _arc(0.05, 0.22, 0.25, 0.28, 90, -90) + [(-w, -0.06)]]
    # Q: from inside the ring out across its lower right, once round, then the tail
    g["Q"] = [[(0.02, -0.15)] + _arc(0.0, 0.0, 0.33, 0.5, -60, 300) + [(0.33, -0.5)]]
    g["R"] = [[(-w, -0.5), (-w, 0.5), (0.05, 0.5)] + _arc(0.05, 0.22, 0.25, 0.28, 90, -90)
              + [(-w, -0.06), (0.0, -0.06), (w, -0.5)]]
    g["T"] = [[(-w, 0.5), (w, 0.5), (0.0, 0.5), (0.0, -0.5)]]
    g["X"] = [[(-w, -0.5), (w, 0.5), (0.0, 0.0), (-w, 0.5), (w, -0.5)]]
    g["Y"] = [[(-w, 0.5), (0.0, 0.0), (w, 0.5), (0.0, 0.0), (0.0, -0.5)]]
    # digits
    g["0"] = [_arc(0.0, 0.0, 0.25, 0.5, -90, 270)]
    g["1"] = [[(-0.17, 0.3), (0.05, 0.5), (0.05, -0.5), (-0.17, -0.5), (0.27, -0.5)]]
    g["2"] = [_arc(0.0, 0.22, 0.27, 0.28, 165, -30) + [(-w, -0.5), (w, -0.5)]]
    g["3"] = [_arc(0.0, 0.25, 0.24, 0.25, 150, -90) + [(-0.05, 0.0)] + _arc(0.0, -0.25, 0.27, 0.25, 90, -150)]
    g["4"] = [[(0.12, -0.5), (0.12, 0.5), (-w, -0.15), (w, -0.15)]]
    g["5"] = [[(0.27, 0.5), (-0.22, 0.5), (-0.25, 0.06)] + _arc(0.0, -0.2, 0.29, 0.3, 120, -150)]
    six = [(0.22, 0.42), (0.0, 0.5), (-0.2, 0.4), (-0.28, 0.1)] + _arc(0.0, -0.22, 0.28, 0.28, 180, 540)
    g["6"] = [six]
    g["7"] = [[(-w, 0.5), (w, 0.5), (-0.05, -0.5)]]
    g["8"] = [_arc(0.0, 0.25, 0.22, 0.25, 270, 630) + _arc(0.0, -0.25, 0.28, 0.25, 90, -270)[1:]]
    g["9"] = [[(-x, -y) for x, y in six]]
    return {c: [[(float(x), float(y)) for x, y in s] for s in strokes] for c, strokes in sorted(g.items())}


GLYPHS: dict[str, list[list[tuple[float, float]]]] = _glyphs()
"""Character -> list of strokes, each a polyline ``[(x, y), ...]`` in the unit box [-0.5, 0.5]^2 (A-Z, 0-9)."""
CHARSET = "".join(sorted(GLYPHS)) + " "
"""Characters a text goal may hold (letters case-insensitive)."""


def normalize_text(text) -> str:
    """``text`` upper-cased with surrounding white space stripped and runs of white space collapsed to one space.

    Raises ValueError for a non-string, an empty text, more than :data:`MAX_TEXT_CHARS` characters, or any
    character outside ASCII letters, digits and space (the message names them)."""
    if not isinstance(text, str):
        raise ValueError(f"text must be a string, got {type(text).__name__}")
    raw = " ".join(text.split())
    if not raw:
        raise ValueError("text is empty: type a word (letters A-Z, digits 0-9, spaces)")
    bad = sorted({c for c in raw if not (c.isascii() and c.upper() in CHARSET)})  # ASCII only: no "ß" -> "SS"
    if bad:
        raise ValueError(f"text {text[:40]!r} has characters with no glyph: {' '.join(repr(c) for c in bad)}; "
                         f"use letters A-Z, digits 0-9 and spaces")
    t = raw.upper()
    if len(t) > MAX_TEXT_CHARS:
        raise ValueError(f"text {t!r} has {len(t)} characters; at most {MAX_TEXT_CHARS} are drawn")
    return t


def layout(text: str) -> list[list[np.ndarray]]:
    """The glyphs of ``text`` (normalised first) side by side: per character (spaces skipped) its strokes as
    ``(M, 2) float64`` arrays in cap-height units, the whole word centred on its bounding box at the origin."""
    t = normalize_text(text)
    out: list[list[np.ndarray]] = []
    x = 0.0
    for c in t:
        if c == " ":
            x += SPACE_WIDTH
            continue
        strokes = [np.asarray(s, dtype=np.float64) for s in GLYPHS[c]]
        lo = min(s[:, 0].min() for s in strokes)
        hi = max(s[:, 0].max() for s in strokes)
        out.append([s + np.array([x - lo, 0.0]) for s in strokes])
        x += (hi - lo) + LETTER_GAP
    allp = np.concatenate([s for g in out for s in g])
    mid = (allp.min(axis=0) + allp.max(axis=0)) / 2
    return [[s - mid for s in g] for g in out]


def _reverse(glyph: list[np.ndarray]) -> list[np.ndarray]:
    return [s[::-1] for s in glyph[::-1]]


def _connector_cost(a: np.ndarray, b: np.ndarray) -> float:
    """How much a straight connector from ``a`` to ``b`` spoils the word: its length, a vertical run counted
    three times (a connector along the baseline or the cap line reads as a ligature; a diagonal one crosses
    the letters)."""
    return float(abs(b[0] - a[0]) + 3.0 * abs(b[1] - a[1]))


def rope_path(text: str) -> np.ndarray:
    """The rope's polyline for ``text`` ``(M, 2) float64`` in cap-height units: every glyph's strokes in order,
    joined by straight connectors; each glyph is traced forwards or backwards, whichever gives the cheapest
    connectors in all (:func:`_connector_cost`; dynamic programming over the glyphs; a tie keeps it forwards).
    A single glyph is its strokes as drawn (a preset letter is then exactly its preset's polyline)."""
    glyphs = layout(text)
    opts = [(g, _reverse(g)) for g in glyphs]
    # cost[i][o]: shortest connectors up to glyph i traced with orientation o; back[i][o]: previous orientation
    cost = [[0.0, 0.0 if len(glyphs) > 1 else np.inf]]
    back: list[list[int]] = [[0, 0]]
    for i in range(1, len(glyphs)):
        row, brow = [], []
        for o in (0, 1):
            start = opts[i][o][0][0]
            c = [cost[i - 1][p] + _connector_cost(opts[i - 1][p][-1][-1], start) for p in (0, 1)]
            p = int(np.argmin(c))
            row.append(c[p])
            brow.append(p)
        cost.append(row)
        back.append(brow)
    o = int(np.argmin(cost[-1]))
    seq = []
    for i in range(len(glyphs) - 1, -1, -1):
        seq.append(opts[i][o])
        o = back[i][o]
    pts = np.concatenate([s for g in seq[::-1] for s in g])
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9]
    return pts[keep]


@dataclass(frozen=True)
class TextGoal:
    """A text goal and what was measured on it (metres).

    points: ``(n, 3) float32`` goal points. text: the normalised text. letter_height: cap height.
    origin: world (x, y) of the word's layout origin (the centre of :func:`layout`'s box): a layout point ``q``
    (cap-height units) lies at ``origin + R(yaw) (q * letter_height)``.
    rope (else None): rest_spacing (rope_length / (n - 1)), spacing_min / spacing_max (neighbouring beads),
    path_length (the scaled polyline, >= the rope's length: corners are cut), overlaps (pairs of beads closer than
    a bead diameter that the rope simulator's self-collision would push apart, i.e. at least ``ceil(2 r /
    spacing) + 1`` apart along the chain: where a bar is retraced the goal lays the rope on itself).
    sand (else None): ridge_half_width, volume (of the height field), peak_height.
    """

    points: np.ndarray = field(repr=False)
    text: str
    letter_height: float
    origin: tuple[float, float] = (0.0, 0.0)
    rest_spacing: float | None = None
    spacing_min: float | None = None
    spacing_max: float | None = None
    path_length: float | None = None
    overlaps: int | None = None
    ridge_half_width: float | None = None
    volume: float | None = None
    peak_height: float | None = None

    def info(self) -> dict:
        """Everything but the points, as plain JSON numbers (None where it does not apply)."""

        def plain(v):
            if isinstance(v, (tuple, list)):
                return [plain(x) for x in v]
            return round(float(v), 6) if isinstance(v, (float, np.floating)) else v

        return {k: plain(v) for k, v in asdict(self).items() if k != "points"}


# ---------------------------------------------------------------------------------------------- rope
def _path_arc(poly: np.ndarray) -> np.ndarray:
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))]


def _chord_walk(poly: np.ndarray, n: int, d: float) -> tuple[np.ndarray, bool]:
    """Beads stepped along ``poly (M, 2)``: bead 0 at its start, each next one the first point further along the
    path at straight-line distance ``d`` from the previous one. Returns ``(beads (k, 2), reached)``: ``reached``
    when all ``n`` beads fit on the path (else the k < n that did)."""
    out = [poly[0].copy()]
    seg, t0 = 0, 0.0  # the current bead lies on segment seg at parameter t0
    M = len(poly)
    while len(out) < n:
        c = out[-1]
        found = False
        while seg < M - 1:
            a, b = poly[seg], poly[seg + 1]
            ab, ac = b - a, a - c
            A = float(ab @ ab)
            B = 2.0 * float(ab @ ac)
            C = float(ac @ ac) - d * d
            disc = B * B - 4 * A * C
            if A > 0 and disc >= 0:
                t = (-B + np.sqrt(disc)) / (2 * A)  # the larger root: where the path leaves the circle
                if t >= t0 - 1e-12 and t <= 1.0:
                    out.append(a + t * ab)
                    t0 = t
                    found = True
                    break
            seg, t0 = seg + 1, 0.0
        if not found:
            return np.asarray(out), False
    return np.asarray(out), True


def _fit_path(poly_unit: np.ndarray, n: int, rope_length: float) -> tuple[np.ndarray, float]:
    """The scale ``s`` (cap height, m) at which ``n`` beads stepped ``rope_length / (n - 1)`` apart along
    ``s * poly_unit`` end at the path's end, and those beads ``(n, 2)``. Starts from the scale at which the
    path's arc length is the rope's length (every chord is at most its arc, so the beads fall short of the end
    there) and bisects up."""
    d = rope_length / (n - 1)
    arc = _path_arc(poly_unit)[-1]
    lo = rope_length / arc
    hi = lo
    for _ in range(60):
        hi *= 1.25
        if _chord_walk(poly_unit * hi, n, d)[1]:
            break
    else:  # pragma: no cover - a polyline always admits a long enough scale
        raise ValueError("cannot lay the rope along the text path")
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _chord_walk(poly_unit * mid, n, d)[1]:
            hi = mid
        else:
            lo = mid
        if hi - lo < 1e-9 * hi:
            break
    beads, ok = _chord_walk(poly_unit * hi, n, d)
    assert ok
    return beads, hi


def _fits(text: str, n: int, rope_length: float, min_height: float) -> bool:
    return _fit_path(rope_path(text), n, rope_length)[1] >= min_height


def _max_prefix(text: str, ok) -> str:
    """The longest prefix of ``text`` (whole characters, trailing spaces dropped) for which ``ok(prefix)``."""
    best = ""
    for k in range(1, len(text) + 1):
        p = text[:k].rstrip()
        if p and p != best and ok(p):
            best = p
        elif p and p != best:
            break
    return best


def _place(xy: np.ndarray, anchor: np.ndarray, center, box: np.ndarray, margin: float, what: str) -> np.ndarray:
    """``xy (P, 2)`` moved so ``anchor`` (its centroid) is at ``center`` (default: the box centre), then shifted
    (never shrunk) into ``box`` minus ``margin``; a ValueError when it is larger than that."""
    ctr = box.mean(axis=0)[:2] if center is None else np.asarray(center, dtype=np.float64).reshape(2)
    out = xy - anchor + ctr
    lo, hi = box[0, :2] + margin, box[1, :2] - margin
    ext = out.max(axis=0) - out.min(axis=0)
    if np.any(ext > hi - lo + 1e-9):
        raise ValueError(f"{what} is {ext[0]:.3f} x {ext[1]:.3f} m, larger than the {hi[0] - lo[0]:.3f} x "
                         f"{hi[1] - lo[1]:.3f} m it must fit in (it would have to shrink)")
    return presets._fit_in_box(out, box, margin)  # the presets' fit: only a shift here (nothing to shrink)


def self_overlaps(points: np.ndarray, bead_radius: float, spacing: float) -> int:
    """Pairs of beads of ``points (n, 3)`` closer than ``2 * bead_radius`` that are at least ``ceil(2 r / spacing)
    + 1`` apart along the chain (the pairs ``defwam.sim.rope`` self-collides)."""
    p = np.asarray(points, dtype=np.float64)
    gap = int(np.ceil(2 * bead_radius / spacing)) + 1
    i, j = np.triu_indices(len(p), gap)
    return int((np.linalg.norm(p[i] - p[j], axis=1) < 2 * bead_radius - 1e-9).sum())


def check_rope_goal(points: np.ndarray, rope_length: float, bead_radius: float, box=None,
                    tol: float = ROPE_SPACING_TOL) -> dict:
    """Can the rope form ``points (n, 3)``? Neighbouring beads ``rope_length / (n - 1)`` apart within ``tol``,
    every bead inside the workspace box (x / y minus a bead radius) and above the table (z >= bead radius).
    Returns ``{"rest_spacing", "spacing_min", "spacing_max"}``; raises ValueError naming the failed check."""
    box = presets.workspace() if box is None else presets.as_box(box)
    p = np.asarray(points, dtype=np.float64)
    rest = rope_length / (len(p) - 1)
    gaps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    if np.any(np.abs(gaps / rest - 1.0) > tol):
        raise ValueError(f"bead spacing {gaps.min():.4f}..{gaps.max():.4f} m is not the rope's rest spacing "
                         f"{rest:.4f} m within {tol:.0%}")
    lo, hi = box[0, :2] + bead_radius - 1e-6, box[1, :2] - bead_radius + 1e-6
    if np.any(p[:, :2] < lo) or np.any(p[:, :2] > hi):
        raise ValueError("a bead lies outside the workspace")
    if np.any(p[:, 2] < bead_radius - 1e-6):
        raise ValueError("a bead lies below the table")
    return {"rest_spacing": float(rest), "spacing_min": float(gaps.min()), "spacing_max": float(gaps.max())}


def rope_text_goal(text: str, n: int, *, rope_length: float = 0.5, bead_radius: float = 0.005,
                   center: tuple[float, float] | None = None, yaw: float = 0.0, scale: float = 1.0,
                   box=None, min_letter_beads: float = ROPE_MIN_LETTER_BEADS) -> TextGoal:
    """A rope goal that writes ``text`` with the whole rope: ``n`` beads ``(n, 3) float32`` at z = ``bead_radius``
    along :func:`rope_path` scaled to the rope (see the module docstring), rotated by ``yaw`` (rad) about z, its
    centroid at ``center`` (xy; default the workspace centre) and shifted, never shrunk, into the workspace
    ``box`` (default ``presets.workspace()``) minus a bead radius.

    ``scale`` must be 1: a rope draws a word with all its length, so the rope fixes the letter height.
    Raises ValueError: bad text (:func:`normalize_text`), letters lower than ``min_letter_beads`` bead diameters
    (the message says how many characters of the text fit), a word larger than the workspace, or a goal that
    fails :func:`check_rope_goal`."""
    t = normalize_text(text)
    if int(n) < 2:
        raise ValueError(f"n must be >= 2 for a rope, got {n}")
    if not (np.isfinite(rope_length) and rope_length > 0):
        raise ValueError(f"rope_length must be > 0, got {rope_length}")
    if not (np.isfinite(scale) and abs(scale - 1.0) < 1e-6):
        raise ValueError(f"scale {scale:g}: a rope writes a word with its whole length ({rope_length:.2f} m), so the "
                         "rope fixes the letter size; set scale to 1 (scale applies to sand text and to presets)")
    box = presets.workspace() if box is None else presets.as_box(box)
    n = int(n)
    min_h = float(min_letter_beads) * 2 * bead_radius
    beads, h = _fit_path(rope_path(t), n, rope_length)
    if h < min_h:
        fit = _max_prefix(t, lambda p: _fits(p, n, rope_length, min_h))
        raise ValueError(
            f"text {t!r} is too long for the rope: its {rope_length:.2f} m would write letters {h * 100:.1f} cm high, "
            f"below the {min_h * 100:.1f} cm minimum ({min_letter_beads:g} bead diameters); this rope writes at most "
            f"{len(fit.replace(' ', ''))} character(s) of it legibly" + (f" ({fit!r})" if fit else ""))
    c, s = np.cos(yaw), np.sin(yaw)
    turned = beads @ np.array([[c, s], [-s, c]])
    xy = _place(turned, turned.mean(axis=0), center, box, bead_radius, f"text {t!r} written with the whole rope")
    origin = xy[0] - turned[0]
    pts = np.concatenate([xy, np.full((n, 1), max(bead_radius, box[0, 2] + bead_radius))], axis=1).astype(np.float32)
    facts = check_rope_goal(pts, rope_length, bead_radius, box)
    path = rope_path(t) * h
    return TextGoal(pts, t, float(h), (float(origin[0]), float(origin[1])), path_length=float(_path_arc(path)[-1]),
                    overlaps=self_overlaps(pts, bead_radius, rope_length / (n - 1)), **facts)


# ---------------------------------------------------------------------------------------------- sand
def sand_text_goal(text: str, n: int, *, grain_spacing: float = 0.006, center: tuple[float, float] | None = None,
                   yaw: float = 0.0, scale: float = 1.0, seed: int = 0, box=None, volume: float | None = None,
                   min_letter_grains: float = SAND_MIN_LETTER_GRAINS) -> TextGoal:
    """A sand goal that writes ``text`` as ridges along its strokes: ``n`` points ``(n, 3) float32`` filling a
    height field of volume ``volume`` (default ``n * grain_spacing**3``, as the sand presets; heights capped at
    the box's top), seeded jitter (:func:`defwam.tasks.presets.sand_fill`).

    The word is as large as fits ``box`` (the sand task passes its tray minus a margin) rotated by ``yaw`` (rad)
    with its ridges, times ``scale`` (a word larger than the box is refused); its centroid goes to ``center``
    (default the box centre), shifted, never shrunk, into the box. Ridge half-width ``max(SAND_RIDGE_FRAC * h,
    SAND_MIN_RIDGE_GRAINS * grain_spacing)`` for cap height ``h``. Raises ValueError: bad text, letters lower
    than ``min_letter_grains`` grain spacings (the message says how many characters fit), a word that does not
    fit the box."""
    t = normalize_text(text)
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not (np.isfinite(scale) and 0 < scale <= 10):
        raise ValueError(f"scale must be in (0, 10], got {scale}")
    if not (np.isfinite(grain_spacing) and grain_spacing > 0):
        raise ValueError(f"grain_spacing must be > 0, got {grain_spacing}")
    box = presets.workspace() if box is None else presets.as_box(box)
    min_h = float(min_letter_grains) * grain_spacing
    c, s_ = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, s_], [-s_, c]])
    avail = 0.98 * (box[1, :2] - box[0, :2] - 2e-3)  # 2 % left for the fill's jitter (half a grid cell)

    def geometry(word: str):
        """The word's strokes (cap height 1) and the largest cap height at which it fits the box, ridges included."""
        strokes = [s for g in layout(word) for s in g]
        allp = np.concatenate(strokes) @ rot
        ext = allp.max(axis=0) - allp.min(axis=0)
        h = float(np.min(avail / np.maximum(ext, 1e-9)))
        for _ in range(50):
            need = ext * h + 2 * max(SAND_RIDGE_FRAC * h, SAND_MIN_RIDGE_GRAINS * grain_spacing)
            if np.all(need <= avail + 1e-9):
                break
            h *= 0.99 * float(np.min(avail / need))
        return strokes, h

    strokes, h = geometry(t)
    if h < min_h:
        fit = _max_prefix(t, lambda p: geometry(p)[1] >= min_h)
        raise ValueError(
            f"text {t!r} is too long for the tray: its letters would be {h * 100:.1f} cm high, below the "
            f"{min_h * 100:.1f} cm minimum ({min_letter_grains:g} grain spacings); at most "
            f"{len(fit.replace(' ', ''))} character(s) of it fit" + (f" ({fit!r})" if fit else ""))
    h *= float(scale)
    if h < min_h:
        raise ValueError(f"text {t!r} at scale {scale:g} has letters {h * 100:.1f} cm high, below the "
                         f"{min_h * 100:.1f} cm minimum ({min_letter_grains:g} grain spacings); use a scale of at "
                         f"least {min_h / h * scale:.2f}")
    ridge = max(SAND_RIDGE_FRAC * h, SAND_MIN_RIDGE_GRAINS * grain_spacing)
    polys = [p * h for p in strokes]
    extent = 0.5 * float(np.max(np.ptp(np.concatenate(polys), axis=0))) + 1.5 * ridge

    def profile(local: np.ndarray) -> np.ndarray:
        d = np.min([presets._stroke_distance(local, p) for p in polys], axis=0)
        return np.clip(1.0 - (d / ridge) ** 2, 0.0, None)

    # filled about the box centre, then moved: centroid to `center`, shifted (never shrunk) into the box
    pts, peak, vol = presets.sand_fill(profile, extent, n, volume=volume, grain_spacing=grain_spacing, yaw=yaw,
                                       seed=seed, box=box, what=f"text {t!r}", fit=False)
    made = pts[:, :2].astype(np.float64)
    xy = _place(made, made.mean(axis=0), center, box, 1e-3, f"text {t!r} at scale {scale:g}")
    origin = box.mean(axis=0)[:2] + (xy[0] - made[0])  # sand_fill put the layout origin at the box centre
    pts = np.concatenate([xy, pts[:, 2:].astype(np.float64)], axis=1).astype(np.float32)
    return TextGoal(pts, t, float(h), (float(origin[0]), float(origin[1])), ridge_half_width=float(ridge),
                    volume=float(vol), peak_height=float(peak))
