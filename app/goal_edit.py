"""Goal editing, pure numpy: validation, whole-goal transforms, falloff sculpting, ray picking, undo/redo.

All point arrays are ``(N, 3)`` float32/float64 in metres, world frame, z up. Every edit returns a new array
(inputs are never modified) and keeps the point count; :func:`keep_sensible` keeps edited goals above the
table and inside the workspace box.
"""

from __future__ import annotations

import io
import tempfile
from dataclasses import dataclass, field

import numpy as np
import plyfile

#: Default cap on goal size accepted from users (uploads, REST).
MAX_POINTS = 200_000


class GoalError(ValueError):
    """A goal point cloud that cannot be used; the message says what is wrong."""


def validate_points(
    points,
    *,
    expected_n: int | None = None,
    box: np.ndarray | None = None,
    tolerance: float = 0.05,
    max_points: int = MAX_POINTS,
    name: str = "goal",
) -> np.ndarray:
    """Check a point cloud and return it as ``(N, 3) float32``; raise :class:`GoalError` with a clear message.

    Checks: numeric, shape ``(N, 3)``, non-empty, at most ``max_points``, finite, ``N == expected_n`` when
    given, and inside ``box`` ``(2, 3)`` grown by ``tolerance`` metres on every side when given.
    """
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GoalError(f"{name}: points must be numbers, got {exc}") from None
    if arr.ndim != 2 or arr.shape[-1] != 3:
        raise GoalError(f"{name}: points must have shape (N, 3), got {tuple(arr.shape)}")
    if arr.shape[0] == 0:
        raise GoalError(f"{name}: point cloud is empty")
    if arr.shape[0] > max_points:
        raise GoalError(f"{name}: too many points ({arr.shape[0]} > {max_points})")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise GoalError(f"{name}: {int(bad.sum())} point(s) contain NaN or inf (first at index {int(np.argmax(bad))})")
    if expected_n is not None and arr.shape[0] != expected_n:
        raise GoalError(f"{name}: expected {expected_n} points (the scene's particle count), got {arr.shape[0]}")
    if box is not None:
        box = np.asarray(box, dtype=np.float64)
        lo, hi = box[0] - tolerance, box[1] + tolerance
        out = ((arr < lo) | (arr > hi)).any(axis=1)
        if out.any():
            i = int(np.argmax(out))
            raise GoalError(
                f"{name}: {int(out.sum())} point(s) outside the workspace "
                f"x[{box[0,0]:.2f},{box[1,0]:.2f}] y[{box[0,1]:.2f},{box[1,1]:.2f}] z[{box[0,2]:.2f},{box[1,2]:.2f}] "
                f"(+-{tolerance} m), e.g. index {i} at {np.round(arr[i], 3).tolist()}"
            )
    return arr.astype(np.float32)


def keep_sensible(points: np.ndarray, box: np.ndarray, z_floor: float | None = None) -> np.ndarray:
    """Clamp ``points (N, 3)`` into ``box (2, 3)`` with z at least ``z_floor`` (default the box's bottom)."""
    box = np.asarray(box, dtype=np.float64)
    lo = box[0].copy()
    if z_floor is not None:
        lo[2] = max(lo[2], z_floor)
    return np.clip(np.asarray(points, dtype=np.float64), lo, box[1]).astype(np.float32)


def rot_z(yaw: float) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` for ``yaw`` radians about +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def transform(
    points: np.ndarray,
    *,
    translation=(0.0, 0.0, 0.0),
    yaw: float = 0.0,
    scale: float = 1.0,
    pivot=None,
    scale_z: bool = False,
) -> np.ndarray:
    """Scale then rotate (about z) ``points (N, 3)`` around ``pivot`` (default: centroid), then translate.

    ``scale`` is uniform in x and y (and z too when ``scale_z``; a rope stays on the table otherwise; with
    ``scale_z=False`` z is scaled about the lowest point, i.e. not at all). Returns a new ``(N, 3)`` array.
    """
    if not (np.isfinite(scale) and scale > 0):
        raise GoalError(f"scale must be a positive finite number, got {scale}")
    p = np.asarray(points, dtype=np.float64)
    piv = p.mean(axis=0) if pivot is None else np.asarray(pivot, dtype=np.float64)
    q = p - piv
    s = np.array([scale, scale, scale if scale_z else 1.0])
    q = (q * s) @ rot_z(yaw).T
    return (q + piv + np.asarray(translation, dtype=np.float64)).astype(np.float32)


def falloff(dist: np.ndarray, radius: float) -> np.ndarray:
    """Smooth brush weight in [0, 1]: ``(1 - (d/r)^2)^3`` inside ``radius``, 0 outside (C2 at the rim)."""
    if not (radius > 0):
        raise GoalError(f"brush radius must be > 0, got {radius}")
    u = np.clip(np.asarray(dist, dtype=np.float64) / radius, 0.0, 1.0)
    return (1.0 - u * u) ** 3


def sculpt(points: np.ndarray, center, displacement, radius: float) -> np.ndarray:
    """Move points near ``center (3,)`` by ``displacement (3,)`` weighted by :func:`falloff` of their distance.

    The point at the centre moves by the full displacement, points at or beyond ``radius`` stay put.
    Returns a new ``(N, 3)`` array.
    """
    p = np.asarray(points, dtype=np.float64)
    d = np.linalg.norm(p - np.asarray(center, dtype=np.float64), axis=1)
    w = falloff(d, radius)
    return (p + w[:, None] * np.asarray(displacement, dtype=np.float64)[None]).astype(np.float32)


def pick_on_ray(points: np.ndarray, origin, direction, max_distance: float = 0.03) -> int | None:
    """Index of the point closest to the ray ``origin + s*direction`` (s >= 0), or None if none within ``max_distance``.

    Among points within ``max_distance`` of the ray, the one nearest to the ray wins (ties: nearer the
    origin). Used for picking a goal region from ``scene.on_click`` rays (point clouds take no clicks).
    """
    p = np.asarray(points, dtype=np.float64)
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    nrm = np.linalg.norm(d)
    if not np.isfinite(nrm) or nrm == 0:
        raise GoalError("ray direction must be a non-zero finite vector")
    d = d / nrm
    v = p - o
    s = np.clip(v @ d, 0.0, None)
    perp = np.linalg.norm(v - s[:, None] * d[None], axis=1)
    ok = perp <= max_distance
    if not ok.any():
        return None
    cand = np.flatnonzero(ok)
    order = np.lexsort((s[cand], perp[cand]))
    return int(cand[order[0]])


def ray_plane_z(origin, direction, z: float) -> np.ndarray | None:
    """Where the ray meets the horizontal plane at height ``z`` ``(3,)``, or None if parallel / behind."""
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    if abs(d[2]) < 1e-9:
        return None
    s = (z - o[2]) / d[2]
    if s < 0:
        return None
    return o + s * d


MAX_PLY_LINE = 1024
"""Longest ASCII PLY vertex line accepted (bytes, newline included): 16 properties at full float precision fit."""

PLY_MAX_PROPS = 32
"""Most properties per PLY vertex (x, y, z, normals, colours, ... fit): bounds the values parsed per vertex."""

NPY_NUMBER_KINDS = "fiu"
"""dtype kinds an uploaded ``.npy`` may hold: floats, signed and unsigned integers (no bool, complex, object,
strings or structured records)."""


def read_npy_header(name: str, data: bytes, max_points: int = MAX_POINTS) -> tuple[np.dtype, tuple, bool, int]:
    """Check an ``.npy``'s header before any of its data is touched: ``(dtype, shape, fortran_order, offset)``.

    Reads only the magic and the header (``numpy.lib.format.read_magic`` / ``read_array_header_1_0`` /
    ``_2_0``) and refuses (:class:`GoalError`, naming what is wrong) an unknown format version, a dtype that is
    not a plain number (object dtypes, which would need a pickle, structured records, bool, complex, strings),
    a shape that is not ``(N, 3)`` with ``1 <= N <= max_points``, and a file shorter than its header says.
    """
    from numpy.lib import format as npf

    f = io.BytesIO(data)
    try:
        version = npf.read_magic(f)
    except ValueError as exc:
        raise GoalError(f"{name}: not a .npy file ({exc})"[:300]) from None
    try:
        if version == (1, 0):
            shape, fortran, dtype = npf.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = npf.read_array_header_2_0(f)
        else:
            raise GoalError(f"{name}: .npy format version {version[0]}.{version[1]} is not supported (use 1.0 or 2.0)")
    except GoalError:
        raise
    except Exception as exc:  # a header that is not a valid dict literal, too long, ...
        raise GoalError(f"{name}: the .npy header cannot be read ({type(exc).__name__}: {exc})"[:300]) from None
    if dtype.hasobject or dtype.names is not None or dtype.subdtype is not None or dtype.kind not in NPY_NUMBER_KINDS:
        raise GoalError(f"{name}: .npy must hold plain numbers (float or int), got dtype {dtype.str!r}"
                        + (" (object arrays are never loaded)" if dtype.hasobject else ""))
    if len(shape) != 2 or shape[1] != 3:
        raise GoalError(f"{name}: .npy must have shape (N, 3), got {tuple(shape)}")
    if shape[0] == 0:
        raise GoalError(f"{name}: .npy holds no points")
    if shape[0] > max_points:
        raise GoalError(f"{name}: too many points ({shape[0]} > {max_points})")
    offset = f.tell()
    need = shape[0] * 3 * dtype.itemsize
    if len(data) - offset < need:
        raise GoalError(f"{name}: .npy is truncated: its header says {shape[0]} x 3 {dtype.str} ({need} bytes), "
                        f"the file holds {len(data) - offset} bytes of data")
    return dtype, tuple(shape), bool(fortran), offset


def load_npy(name: str, data: bytes, max_points: int = MAX_POINTS) -> np.ndarray:
    """The ``(N, 3)`` points of an ``.npy`` whose header passed :func:`read_npy_header`: a read-only view of
    ``data`` (no copy, no conversion; :func:`validate_points` converts the at most ``max_points`` rows)."""
    dtype, shape, fortran, offset = read_npy_header(name, data, max_points)
    flat = np.frombuffer(data, dtype=dtype, count=shape[0] * 3, offset=offset)
    return flat.reshape(shape, order="F" if fortran else "C")


def load_points_file(name: str, data: bytes, max_points: int = MAX_POINTS) -> np.ndarray:
    """Parse an uploaded ``.npy`` (float array (N, 3), no pickles) or ASCII/binary ``.ply`` into ``(N, 3)``.

    Bounded work: an ``.npy`` is checked on its header (:func:`read_npy_header`) before its data is read; a
    PLY's vertex count is checked against ``max_points`` and against the body's size, and ASCII lines against
    :data:`MAX_PLY_LINE`, before any vertex is parsed. Raises :class:`GoalError` on an unknown extension or an
    unreadable file. Finiteness and the workspace are checked by :func:`validate_points` afterwards.
    """
    low = name.lower()
    if low.endswith(".npy"):
        return load_npy(name, data, max_points)
    if low.endswith(".ply"):
        return _read_ply(name, data, max_points)
    raise GoalError(f"{name}: unsupported file type; upload .npy or .ply")


_PLY_TYPES = {  # PLY scalar type -> numpy type (the minimum size a value takes in a binary body)
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}

_SCAN_CHUNK = 1 << 20  # bytes of an ASCII PLY body scanned for newlines at a time (bounded scratch memory)


def ply_lines_end(name: str, data: bytes, start: int, n_lines: int, what: str = "vertices",
                  max_line: int = MAX_PLY_LINE) -> int:
    """Where the first ``n_lines`` lines of an ASCII PLY body starting at ``start`` end (one past the last
    newline; the end of the data when the last line has none), found by a chunked newline scan that stops at
    the first line longer than ``max_line`` bytes. Refuses (:class:`GoalError`) a line too long and fewer lines
    than the header says (``what`` names them in the message); nothing is parsed."""
    found, prev, pos = 0, start - 1, start  # prev: offset of the last newline seen
    while found < n_lines and pos < len(data):
        chunk = np.frombuffer(data, dtype=np.uint8, count=min(_SCAN_CHUNK, len(data) - pos), offset=pos)
        nl = np.flatnonzero(chunk == 10) + pos
        nl = nl[: n_lines - found]
        if len(nl):
            gaps = np.diff(nl, prepend=prev)
            if gaps.max() > max_line:
                i = int(np.argmax(gaps > max_line))
                raise GoalError(f"{name}: PLY vertex line {found + i + 1} is longer than {max_line} bytes")
            found, prev = found + len(nl), int(nl[-1])
        if found < n_lines and pos + len(chunk) - prev - 1 > max_line:
            raise GoalError(f"{name}: PLY vertex line {found + 1} is longer than {max_line} bytes")
        pos += len(chunk)
    if found == n_lines:
        return prev + 1
    if found == n_lines - 1 and len(data) - prev - 1 > 0:  # a last line without a newline
        return len(data)
    raise GoalError(f"{name}: the PLY header says {n_lines} {what}, the body has only {found} lines")


def _ply_precheck(name: str, data: bytes, max_points: int) -> tuple[bytes, bool]:
    """Check a PLY's header and body size against the limits before any value is parsed; return the bytes
    plyfile is to read (the header cut after the vertex element, whose successors are never read, then the
    body) and whether the body is binary.

    Refused (:class:`GoalError`): no ``ply`` magic / ``end_header`` / newline after it; a count that is not a
    whole number; no vertex element with x, y, z; list properties on vertices; more than
    :data:`PLY_MAX_PROPS` properties per element; no vertices or more than ``max_points`` (rows of the
    elements before the vertices count too); an unknown format; a body too small for the header's counts;
    ASCII lines (up to the last vertex) longer than :data:`MAX_PLY_LINE`."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise GoalError(f"{name}: not a PLY file (missing 'ply' magic or 'end_header')")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise GoalError(f"{name}: PLY header: no newline after 'end_header'")
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt, elements, keep = None, [], len(lines)  # elements: [name, count, [(prop, type or None for a list)]]
    for no, line in enumerate(lines):
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format" and len(tok) > 1:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) > 1:
            if elements and elements[-1][0] == "vertex":
                keep = no  # the header is cut here: elements after the vertices are not read
                break
            if len(tok) != 3 or not tok[2].isdigit():
                what = "vertex count" if tok[1] == "vertex" else f"{tok[1]!r} count"
                raise GoalError(f"{name}: PLY {what} must be a whole number, got {line.strip()[:60]!r}")
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property" and elements:
            props = elements[-1][2]
            if len(tok) > 1 and tok[1] == "list":
                if elements[-1][0] == "vertex":
                    raise GoalError(f"{name}: list properties on vertices are not supported")
                if len(tok) != 5 or tok[2] not in _PLY_TYPES or tok[3] not in _PLY_TYPES:
                    raise GoalError(f"{name}: unknown PLY list type {' '.join(tok[2:4])!r}")
                props.append((tok[4], _PLY_TYPES[tok[2]], None))
            elif len(tok) != 3 or tok[1] not in _PLY_TYPES:
                raise GoalError(f"{name}: unknown PLY type {tok[1] if len(tok) > 1 else ''!r}")
            else:
                props.append((tok[2], _PLY_TYPES[tok[1]], _PLY_TYPES[tok[1]]))
            if len(props) > PLY_MAX_PROPS:
                raise GoalError(f"{name}: more than {PLY_MAX_PROPS} properties per PLY "
                                f"{'vertex' if elements[-1][0] == 'vertex' else 'element'}")
    if not elements or elements[-1][0] != "vertex" or not all(a in [p[0] for p in elements[-1][2]] for a in "xyz"):
        raise GoalError(f"{name}: PLY needs a vertex element with x, y, z properties")
    n_vert, rows = elements[-1][1], sum(e[1] for e in elements)
    if n_vert == 0:
        raise GoalError(f"{name}: the PLY holds no vertices")
    if n_vert > max_points or rows > max_points:
        raise GoalError(f"{name}: too many vertices ({n_vert} > {max_points})" if n_vert > max_points else
                        f"{name}: too many rows before the vertices ({rows} > {max_points})")
    body = len(data) - nl - 1
    first = len(elements) == 1
    if fmt == "ascii":  # each value takes at least 2 bytes (a digit and a separator), the last newline aside
        need = sum(e[1] * 2 * len(e[2]) for e in elements) - 1
        if body < need:
            raise GoalError(f"{name}: the PLY header says {n_vert} vertices of {len(elements[-1][2])} values"
                            f"{'' if first else ' after other rows'}, which need at least {need} bytes; "
                            f"the body holds {body}")
        ply_lines_end(name, data, nl + 1, rows, "vertices" if first else "rows up to the last vertex")
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        sizes = [sum(np.dtype(p[1]).itemsize for p in e[2]) for e in elements]  # lists: their count only
        need = sum(e[1] * s for e, s in zip(elements, sizes))
        if body < need:
            raise GoalError(f"{name}: the PLY header says {n_vert} vertices of {sizes[-1]} bytes "
                            f"({need} bytes{'' if first else ' with the rows before them'}), the body holds {body}")
    else:
        raise GoalError(f"{name}: unknown PLY format {fmt!r}")
    head = "\n".join(lines[:keep]).encode("ascii", "replace") + b"\nend_header\n"
    return head + data[nl + 1:], fmt != "ascii"


def _read_ply(name: str, data: bytes, max_points: int = MAX_POINTS) -> np.ndarray:
    """Vertices x, y, z ``(N, 3) float64`` of a PLY (ascii or binary little/big endian; other elements may
    come before or after the vertices), read by `plyfile <https://github.com/dranjan/python-plyfile>`_ once
    :func:`_ply_precheck` has bounded the work. A binary body is memory-mapped from a temporary file (plyfile
    reads a stream without a file number row by row in Python)."""
    ply, binary = _ply_precheck(name, data, max_points)
    try:
        if binary:
            with tempfile.TemporaryFile() as f:
                f.write(ply)
                f.seek(0)
                vert = plyfile.PlyData.read(f, mmap="c")["vertex"]
                return np.stack([np.asarray(vert[a], dtype=np.float64) for a in "xyz"], axis=1)
        vert = plyfile.PlyData.read(io.BytesIO(ply), mmap=False)["vertex"]
    except plyfile.PlyHeaderParseError as exc:
        raise GoalError(f"{name}: PLY header: {exc}"[:400]) from None
    except plyfile.PlyElementParseError as exc:
        what = "vertices" if exc.element is not None and exc.element.name == "vertex" else "rows"
        raise GoalError(f"{name}: could not read PLY {what} ({exc})"[:400]) from None
    except (plyfile.PlyParseError, ValueError, TypeError) as exc:
        raise GoalError(f"{name}: could not read the PLY ({type(exc).__name__}: {exc})"[:400]) from None
    return np.stack([np.asarray(vert[a], dtype=np.float64) for a in "xyz"], axis=1)


def to_ply(points: np.ndarray) -> bytes:
    """ASCII PLY bytes for ``points (N, 3)`` (for download)."""
    p = np.asarray(points, dtype=np.float64)
    head = f"ply\nformat ascii 1.0\nelement vertex {len(p)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    body = "\n".join(f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in p)
    return (head + body + "\n").encode()


def to_npy(points: np.ndarray) -> bytes:
    """``.npy`` bytes of ``points (N, 3) float32``."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(points, dtype=np.float32), allow_pickle=False)
    return buf.getvalue()


@dataclass
class GoalHistory:
    """Undo/redo history of goal point clouds.

    ``push`` records a new state (dropping any redo branch); ``undo``/``redo`` move through the states and
    return the current one. At most ``limit`` states are kept (the oldest are dropped).
    """

    initial: np.ndarray
    """The starting goal ``(N, 3)``."""
    limit: int = 64
    """Maximum number of states kept (>= 2)."""
    _states: list = field(default_factory=list, init=False, repr=False)
    _labels: list = field(default_factory=list, init=False, repr=False)
    _pos: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.limit < 2:
            raise ValueError(f"limit must be >= 2, got {self.limit}")
        self._states = [np.array(self.initial, dtype=np.float32, copy=True)]
        self._labels = ["initial"]
        self._pos = 0

    @property
    def current(self) -> np.ndarray:
        """The current goal (a copy) ``(N, 3) float32``."""
        return self._states[self._pos].copy()

    @property
    def label(self) -> str:
        """Name of the edit that produced the current state."""
        return self._labels[self._pos]

    @property
    def can_undo(self) -> bool:
        return self._pos > 0

    @property
    def can_redo(self) -> bool:
        return self._pos < len(self._states) - 1

    def push(self, points: np.ndarray, label: str = "edit") -> np.ndarray:
        """Record ``points`` as the new current state; returns it."""
        arr = np.array(points, dtype=np.float32, copy=True)
        del self._states[self._pos + 1 :]
        del self._labels[self._pos + 1 :]
        self._states.append(arr)
        self._labels.append(label)
        if len(self._states) > self.limit:
            self._states.pop(0)
            self._labels.pop(0)
        self._pos = len(self._states) - 1
        return arr.copy()

    def undo(self) -> np.ndarray:
        """Step back one state (no-op at the oldest) and return the current goal."""
        if self._pos > 0:
            self._pos -= 1
        return self.current

    def redo(self) -> np.ndarray:
        """Step forward one state (no-op at the newest) and return the current goal."""
        if self._pos < len(self._states) - 1:
            self._pos += 1
        return self.current
