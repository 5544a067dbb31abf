"""Space-filling-curve serialization of voxel grid coordinates (PTv3's four orders).

The codes are bit-identical to the reference PTv3 (Pointcept/PointTransformerV3, ``serialization/``) for the
same grid coordinates and depth:

- ``"z"``: Morton code. Bit ``i`` (0 = least significant) of x goes to code bit ``3i+2``, of y to ``3i+1``, of z
  to ``3i``; bits at or above ``depth`` are dropped.
- ``"z-trans"``: the same on the columns (y, x, z).
- ``"hilbert"``: Skilling's (2004) transform as vectorised in the reference (numpy-hilbert-curve port): the
  coordinate bits, most significant level first, go through the "invert x / swap x with dim" transform, are
  interleaved level-major (x, y, z per level) and Gray-decoded (prefix XOR from the most significant bit).
  Here the per-level transform is run as a small state machine (signed axis permutations, one table lookup
  per level) instead of a bit loop: same codes, far fewer kernel launches on the GPU.
- ``"hilbert-trans"``: the same on (y, x, z).

With a batch index the code is ``batch << 3*depth | spatial_code`` (int64), so one argsort sorts by cloud first
and by curve position inside each cloud. ``depth`` <= 16 and ``3*depth + bit_length(num_clouds)`` <= 63.
"""

from __future__ import annotations

import torch

from .config import ORDERS

MAX_DEPTH = 16


def _check(grid_coord: torch.Tensor, depth: int) -> torch.Tensor:
    if not isinstance(depth, int) or not 1 <= depth <= MAX_DEPTH:
        raise ValueError(f"depth must be an int in [1, {MAX_DEPTH}], got {depth!r}")
    if grid_coord.ndim != 2 or grid_coord.shape[1] != 3:
        raise ValueError(f"grid_coord must be (N, 3), got {tuple(grid_coord.shape)}")
    if grid_coord.is_floating_point():
        raise ValueError("grid_coord must be an integer tensor")
    return grid_coord.long()


def _spread3(v: torch.Tensor) -> torch.Tensor:
    """Spread the low 21 bits of v (int64) so bit i lands on bit 3i."""
    v = v & 0x1FFFFF
    v = (v | (v << 32)) & 0x1F00000000FFFF
    v = (v | (v << 16)) & 0x1F0000FF0000FF
    v = (v | (v << 8)) & 0x100F00F00F00F00F
    v = (v | (v << 4)) & 0x10C30C30C30C30C3
    v = (v | (v << 2)) & 0x1249249249249249
    return v


def z_order_encode(grid_coord: torch.Tensor, depth: int = 16) -> torch.Tensor:
    """Morton code of grid coordinates.

    Args:
        grid_coord: (N, 3) non-negative integer voxel coordinates (x, y, z).
        depth: bits per axis kept (higher bits are dropped, as in the reference).
    Returns:
        (N,) int64 codes in [0, 2**(3*depth)).
    """
    g = _check(grid_coord, depth)
    m = (1 << depth) - 1
    x, y, z = g[:, 0] & m, g[:, 1] & m, g[:, 2] & m
    return (_spread3(x) << 2) | (_spread3(y) << 1) | _spread3(z)


def _build_hilbert_tables() -> tuple[list[int], list[int]]:
    """State machine equivalent to the reference's per-bit Skilling transform.

    A state is the transform the higher levels have applied to all lower-level bits: a signed axis
    permutation ``t[i] = raw[perm[i]] ^ inv[i]``. For each state and raw octant (x<<2 | y<<1 | z) the table
    gives the level's transformed 3 bits (t0<<2 | t1<<1 | t2) and the next state.
    Returns flat lists ``out[s*8+o]`` and ``nxt[s*8+o]``.
    """
    start = ((0, 1, 2), (0, 0, 0))
    states = [start]
    index = {start: 0}
    out: dict[tuple[int, int], int] = {}
    nxt: dict[tuple[int, int], int] = {}
    i = 0
    while i < len(states):
        perm, inv = states[i]
        for o in range(8):
            raw = ((o >> 2) & 1, (o >> 1) & 1, o & 1)
            t = [raw[perm[a]] ^ inv[a] for a in range(3)]
            p, v = list(perm), list(inv)
            for dim in range(3):
                if t[dim]:
                    v[0] ^= 1  # invert x's lower bits
                elif dim:
                    p[0], p[dim] = p[dim], p[0]  # exchange lower bits of x and dim
                    v[0], v[dim] = v[dim], v[0]
            ns = (tuple(p), tuple(v))
            if ns not in index:
                index[ns] = len(states)
                states.append(ns)
            out[(i, o)] = (t[0] << 2) | (t[1] << 1) | t[2]
            nxt[(i, o)] = index[ns]
        i += 1
    n = len(states)
    return [out[(s, o)] for s in range(n) for o in range(8)], [nxt[(s, o)] for s in range(n) for o in range(8)]


_HILBERT_OUT, _HILBERT_NEXT = _build_hilbert_tables()
_NUM_STATES = len(_HILBERT_OUT) // 8
# Two levels per lookup: index s*64 + o1*8 + o2 -> 6 output bits and the state after both levels.
_HILBERT_OUT2 = [0] * (_NUM_STATES * 64)
_HILBERT_NEXT2 = [0] * (_NUM_STATES * 64)
for _s in range(_NUM_STATES):
    for _o1 in range(8):
        _i1 = _s * 8 + _o1
        _s1 = _HILBERT_NEXT[_i1]
        for _o2 in range(8):
            _i2 = _s1 * 8 + _o2
            _HILBERT_OUT2[_s * 64 + _o1 * 8 + _o2] = (_HILBERT_OUT[_i1] << 3) | _HILBERT_OUT[_i2]
            _HILBERT_NEXT2[_s * 64 + _o1 * 8 + _o2] = _HILBERT_NEXT[_i2]
_TABLE_CACHE: dict[torch.device, tuple[torch.Tensor, ...]] = {}


def _tables(device: torch.device) -> tuple[torch.Tensor, ...]:
    if device not in _TABLE_CACHE:
        _TABLE_CACHE[device] = tuple(torch.tensor(t, dtype=torch.long, device=device)
                                     for t in (_HILBERT_OUT, _HILBERT_NEXT, _HILBERT_OUT2, _HILBERT_NEXT2))
    return _TABLE_CACHE[device]


def hilbert_encode(grid_coord: torch.Tensor, depth: int = 16) -> torch.Tensor:
    """Hilbert code of grid coordinates, equal to the reference ``hilbert.encode(g, 3, depth)``.

    Args:
        grid_coord: (N, 3) non-negative integer voxel coordinates (x, y, z), each < 2**depth (higher bits are
            ignored, as in the reference).
        depth: bits per axis. The curve's orientation depends on depth (mod 3), so use one depth consistently.
    Returns:
        (N,) int64 codes in [0, 2**(3*depth)).
    """
    g = _check(grid_coord, depth)
    n = g.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.long, device=g.device)
    out1, next1, out2, next2 = _tables(g.device)
    shifts = torch.arange(depth - 1, -1, -1, device=g.device)  # level l (MSB first) reads bit depth-1-l
    bits = (g[:, :, None] >> shifts) & 1  # (N, 3, depth)
    octant = (bits[:, 0] << 2) | (bits[:, 1] << 1) | bits[:, 2]  # (N, depth)
    state = torch.zeros(n, dtype=torch.long, device=g.device)
    code = torch.zeros(n, dtype=torch.long, device=g.device)
    lv = 0
    if depth % 2:  # odd depth: the most significant level alone
        idx = octant[:, 0]
        code = out1[idx]
        state = next1[idx]
        lv = 1
    pairs = octant[:, lv::2] * 8 + octant[:, lv + 1::2]  # (N, (depth - lv) / 2)
    for j in range(pairs.shape[1]):
        idx = state * 64 + pairs[:, j]
        code = (code << 6) | out2[idx]
        if j + 1 < pairs.shape[1]:
            state = next2[idx]
    # Gray -> binary over the 3*depth-bit string: prefix XOR from the most significant bit.
    for s in (1, 2, 4, 8, 16, 32):
        code = code ^ (code >> s)
    return code


def encode(grid_coord: torch.Tensor, batch: torch.Tensor | None = None, depth: int = 16, order: str = "z") -> torch.Tensor:
    """Serialization code for one order, with the batch index in the high bits (reference ``encode``).

    Args:
        grid_coord: (N, 3) non-negative integer voxel coordinates.
        batch: (N,) cloud index or None.
        depth: bits per axis (<= 16).
        order: one of ``ORDERS``.
    Returns:
        (N,) int64 codes.
    """
    if order == "z":
        code = z_order_encode(grid_coord, depth)
    elif order == "z-trans":
        code = z_order_encode(grid_coord[:, [1, 0, 2]], depth)
    elif order == "hilbert":
        code = hilbert_encode(grid_coord, depth)
    elif order == "hilbert-trans":
        code = hilbert_encode(grid_coord[:, [1, 0, 2]], depth)
    else:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
    if batch is not None:
        batch = batch.long()
        if batch.numel() and int(batch.max()).bit_length() + 3 * depth > 63:
            raise ValueError(f"too many clouds ({int(batch.max()) + 1}) for depth {depth} in int64 codes")
        code = (batch << (3 * depth)) | code
    return code


def encode_orders(grid_coord: torch.Tensor, batch: torch.Tensor | None, depth: int, orders,
                  num_clouds: int | None = None) -> torch.Tensor:
    """Codes for several orders at once, (k, N) int64, row r = ``encode(grid_coord, batch, depth, orders[r])``.

    Orders of the same curve family are encoded in one pass over stacked (transposed) coordinates, which cuts
    the number of kernel launches on the GPU.
    """
    orders = tuple(orders)
    for o in orders:
        if o not in ORDERS:
            raise ValueError(f"order must be one of {ORDERS}, got {o!r}")
    g = _check(grid_coord, depth)
    n = g.shape[0]
    cols = {"z": [0, 1, 2], "z-trans": [1, 0, 2], "hilbert": [0, 1, 2], "hilbert-trans": [1, 0, 2]}
    rows: dict[str, torch.Tensor] = {}
    for family, fn in (("z", z_order_encode), ("hilbert", hilbert_encode)):
        members = [o for o in orders if o.split("-")[0] == family]
        if members:
            stacked = torch.cat([g[:, cols[o]] for o in members]) if len(members) > 1 else g[:, cols[members[0]]]
            codes = fn(stacked, depth).view(len(members), n)
            rows.update(zip(members, codes))
    code = torch.stack([rows[o] for o in orders])
    if batch is not None:
        batch = batch.long()
        top = (num_clouds - 1) if num_clouds is not None else (int(batch.max()) if n else 0)
        if int(top).bit_length() + 3 * depth > 63:
            raise ValueError(f"too many clouds ({top + 1}) for depth {depth} in int64 codes")
        code = (batch[None] << (3 * depth)) | code
    return code


def z_order_decode(code: torch.Tensor, depth: int = 16) -> torch.Tensor:
    """Inverse of ``z_order_encode`` on the low 3*depth bits: (N,) int64 -> (N, 3) int64 (x, y, z)."""
    code = code.long()
    out = torch.zeros(code.shape[0], 3, dtype=torch.long, device=code.device)
    for i in range(depth):
        out[:, 0] |= ((code >> (3 * i + 2)) & 1) << i
        out[:, 1] |= ((code >> (3 * i + 1)) & 1) << i
        out[:, 2] |= ((code >> (3 * i)) & 1) << i
    return out


def sort_codes(code: torch.Tensor, tiebreak: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Order and inverse for each row of codes.

    Args:
        code: (k, N) int64 codes, one row per order.
        tiebreak: optional (N,) permutation of the points; points with equal codes are ordered by their rank in
            it (stable sort), which makes the order independent of the input order when the tiebreak is.
    Returns:
        order (k, N): point indices sorted by code; inverse (k, N) with ``inverse[r, order[r, j]] = j``.
    """
    k, n = code.shape
    if tiebreak is None:
        order = torch.sort(code, dim=1, stable=True).indices
    else:
        perm = tiebreak.long()
        sub = torch.sort(code[:, perm], dim=1, stable=True).indices
        order = perm[sub]
    inverse = torch.empty_like(order)
    inverse.scatter_(1, order, torch.arange(n, device=code.device).expand(k, n).contiguous())
    return order, inverse
