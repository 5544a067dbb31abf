"""Submanifold sparse 3D convolution in pure PyTorch (PTv3's conditional positional encoding, xCPE).

Semantics. Points are grouped into occupied voxels (per cloud). A voxel's input feature is the MEAN of the
features of the points inside it (several points may share a voxel: robot frames t-1/t, goal over scene).
For every occupied voxel v:

    out[v] = bias + sum over offsets d in {-c..c}^3 with v+d occupied in the same cloud of  W[d] @ in[v+d]

(c = k // 2), and every point reads the output of its voxel. This equals a dense ``conv3d`` (padding c) over
the grid of mean features, read at the occupied sites, so it is independent of point order and of how many
points a voxel holds. With one point per voxel it is exactly spconv's ``SubMConv3d``.

Implementation: voxel keys (cloud, x+c, y+c, z+c) packed into int64 with a per-axis range that cannot alias,
``torch.unique`` (sorted), ``searchsorted`` of the k^3 shifted keys, a gather of the (V, k^3, C_in) neighbour
features (missing neighbours read a zero row) and one (V, k^3*C_in) x (k^3*C_in, C_out) matmul.

Compute (issue 12): the rulebook is built once per level and batch and shared by every block (encoder and
decoder) and by the backward. Two kernels, same numbers up to float rounding, both with a gather-based backward
(custom autograd functions; no scatter-add of gradients):
- ``"dense"`` (CUDA default): one (V, k^3*C_in) x (k^3*C_in, C_out) matmul over the gathered neighbour map;
  backward: dW = G^T dout, d_in = the same convolution of dout with the flipped, transposed weights
  (submanifold neighbour maps are symmetric: v+d is a neighbour of v iff v is one of v+d at -d).
- ``"pairs"`` (CPU default): the centre offset as one matmul plus, per other offset, a matmul over only the
  occupied (out, in) pairs (typically 4-13 of the 26, so 2-5x fewer FLOPs), accumulated with ``index_add_``
  (serial and deterministic on the CPU); backward the transposed pairs.
Several points per voxel: the voxel mean and the broadcast back are gather-only segment sums (``gather``).

Weight layout: ``weight[(dx+c)*k*k + (dy+c)*k + (dz+c), c_in, c_out]`` (x slowest, like spconv's KRSC
offsets), so ``weight.view(k, k, k, C_in, C_out).permute(4, 3, 0, 1, 2)`` is the matching ``conv3d`` weight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from .gather import gather_rows, inverse_table, segment_sum, use_tables


@dataclass
class Rulebook:
    """Neighbour table of one level.

    Attributes:
        voxel_of_point: (N,) int64 voxel index of each point.
        voxel_count: (V,) float points per voxel (>= 1).
        neighbors: (V, k^3) int64 neighbour voxel index per offset, ``V`` (a zero row) where unoccupied. When every
            point has its own voxel (``unique``), rows and entries are POINT indices instead (V == N), which
            skips the per-voxel averaging and the scatter back.
        kernel_size: k.
        unique: one point per voxel.
    """

    voxel_of_point: torch.Tensor
    voxel_count: torch.Tensor
    neighbors: torch.Tensor
    kernel_size: int
    unique: bool = False
    _pairs: tuple | None = None
    _members: torch.Tensor | None = None

    @property
    def num_voxels(self) -> int:
        return int(self.voxel_count.shape[0])

    def pairs(self) -> tuple[torch.Tensor, torch.Tensor, list]:
        """Occupied (out, in) pairs of the non-centre offsets, grouped by offset (built once, one host sync).

        Returns ``pair_out`` (P,), ``pair_in`` (P,) row indices (voxels; points when ``unique``) and
        ``spans``: a list of (offset index, start, end) into the pair arrays, for non-empty offsets only."""
        if self._pairs is None:
            nb = self.neighbors
            v, kk = nb.shape
            centre = kk // 2
            missing = nb.shape[0]
            cols = torch.cat([torch.arange(centre, device=nb.device), torch.arange(centre + 1, kk, device=nb.device)])
            sub = nb[:, cols].t()  # (kk-1, V), offset-major
            found = sub < missing
            counts = found.sum(1).tolist()  # the host sync
            flat = found.reshape(-1).nonzero().squeeze(1)
            pair_out = flat % v
            pair_in = sub.reshape(-1)[flat]
            spans, pos = [], 0
            for j, c in enumerate(counts):
                if c:
                    spans.append((int(cols[j]), pos, pos + c))
                pos += c
            self._pairs = (pair_out, pair_in, spans)
        return self._pairs

    def members(self) -> torch.Tensor:
        """(V, m) point indices of each voxel, ascending, padded with N (several points per voxel only)."""
        if self._members is None:
            self._members = inverse_table(self.voxel_of_point, self.num_voxels)
        return self._members


def kernel_offsets(kernel_size: int, device=None) -> torch.Tensor:
    """(k^3, 3) int64 offsets (dx, dy, dz) in weight order: x slowest, z fastest."""
    c = kernel_size // 2
    r = torch.arange(-c, c + 1, device=device)
    return torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)


def build_rulebook(grid_coord: torch.Tensor, batch: torch.Tensor, kernel_size: int = 3) -> Rulebook:
    """Occupied voxels and their neighbour table.

    Args:
        grid_coord: (N, 3) non-negative int voxel coordinates.
        batch: (N,) int cloud index.
        kernel_size: odd k.
    """
    if kernel_size % 2 != 1 or kernel_size < 1:
        raise ValueError(f"kernel_size must be odd and >= 1, got {kernel_size}")
    c = kernel_size // 2
    g = grid_coord.long()
    b = batch.long()
    n = g.shape[0]
    if n == 0:
        empty = torch.zeros(0, dtype=torch.long, device=g.device)
        return Rulebook(empty, empty.float(), empty.view(0, kernel_size**3), kernel_size)
    gmin, gmax, bmax = torch.stack([g.min(), g.max(), b.max()]).tolist()  # one host sync
    if gmin < 0:
        raise ValueError("grid_coord must be non-negative")
    r = gmax + 2 * c + 1  # per-axis key range: shifted neighbours never alias another axis or cloud
    if (bmax + 1) * r**3 >= 2**62:
        raise ValueError(f"voxel keys overflow int64 (range {r} per axis, {bmax + 1} clouds)")
    key = ((b * r + (g[:, 0] + c)) * r + (g[:, 1] + c)) * r + (g[:, 2] + c)
    uniq, inv, counts = torch.unique(key, sorted=True, return_inverse=True, return_counts=True)
    v = uniq.shape[0]
    off = kernel_offsets(kernel_size, g.device)
    off_key = (off[:, 0] * r + off[:, 1]) * r + off[:, 2]  # exact shift of the packed key (no carries)
    kk = off.shape[0]
    half = kk // 2  # offsets 0..half-1; offset kk-1-i is the negation of offset i; half is the centre
    nkey = uniq[:, None] + off_key[None, :half]  # (V, half)
    pos = torch.searchsorted(uniq, nkey).clamp_(max=v - 1)
    found = uniq[pos] == nkey
    ar = torch.arange(v, device=g.device)
    nb = torch.full((v + 1, kk), v, dtype=torch.long, device=g.device)  # row v: trash for the transposed writes
    nb[:v, :half] = torch.where(found, pos, torch.full_like(pos, v))
    nb[:v, half] = ar
    # symmetry: u = v + d  <=>  v = u + (-d), so the second half is the transpose of the first (no search)
    rows = torch.where(found, pos, torch.full_like(pos, v))  # (V, half) target rows, v = trash
    cols = (kk - 1 - torch.arange(half, device=g.device)).expand(v, half)
    nb[rows, cols] = ar[:, None].expand(v, half)
    nb = nb[:v]
    if v == n:  # one point per voxel: index points directly
        point_of_voxel = torch.empty_like(inv).scatter_(0, inv, torch.arange(n, device=g.device))
        pv = torch.cat([point_of_voxel, point_of_voxel.new_full((1,), n)])
        neighbors = pv[nb][inv]
        return Rulebook(inv, counts.to(torch.float32), neighbors, kernel_size, unique=True)
    return Rulebook(inv, counts.to(torch.float32), nb, kernel_size)


DEFAULT_MODE: str | None = None  # override the per-device kernel choice ("dense" / "pairs"), e.g. in tests


def _compute_dtype(x: torch.Tensor) -> torch.dtype:
    """The matmul dtype: the autocast dtype of x's device type when autocast is on there, else x's dtype."""
    dev = x.device.type
    return torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else x.dtype


class _DenseConv(torch.autograd.Function):
    """out = G @ W (+ bias), G = (V, k^3*C_in) gathered neighbour rows; gather-based backward."""

    @staticmethod
    def forward(ctx, x, weight, bias, neighbors):
        kk, cin, cout = weight.shape
        dt = _compute_dtype(x)
        with torch.autocast(x.device.type, enabled=False):
            g = torch.cat([x, x.new_zeros(1, cin)]).to(dt).index_select(0, neighbors.reshape(-1)).view(x.shape[0], kk * cin)
            w = weight.reshape(kk * cin, cout).to(dt)
            out = torch.addmm(bias.to(dt), g, w) if bias is not None else g @ w
        ctx.save_for_backward(x, weight, neighbors)
        ctx.has_bias = bias is not None
        ctx.dt = dt
        return out

    @staticmethod
    def backward(ctx, dout):
        x, weight, neighbors = ctx.saved_tensors
        kk, cin, cout = weight.shape
        v = x.shape[0]
        dt = ctx.dt
        dout = dout.to(dt)
        dx = dw = db = None
        if ctx.needs_input_grad[1]:
            g = torch.cat([x, x.new_zeros(1, cin)]).to(dt).index_select(0, neighbors.reshape(-1)).view(v, kk * cin)
            dw = (g.t() @ dout).view(kk, cin, cout).to(weight.dtype)
        if ctx.needs_input_grad[0]:
            d = torch.cat([dout, dout.new_zeros(1, cout)]).index_select(0, neighbors.reshape(-1)).view(v, kk * cout)
            wf = weight.flip(0).transpose(1, 2).reshape(kk * cout, cin).to(dt)  # W'[d] = W[-d]^T
            dx = (d @ wf).to(x.dtype)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            db = dout.to(weight.dtype).sum(0)
        return dx, dw, db, None


class _PairsConv(torch.autograd.Function):
    """Centre offset as one matmul + per-offset matmuls over occupied pairs, accumulated with index_add_."""

    @staticmethod
    def forward(ctx, x, weight, bias, pair_out, pair_in, spans):
        kk, cin, cout = weight.shape
        centre = kk // 2
        dt = _compute_dtype(x)
        with torch.autocast(x.device.type, enabled=False):
            xc, w = x.to(dt), weight.to(dt)
            out = torch.addmm(bias.to(dt), xc, w[centre]) if bias is not None else xc @ w[centre]
            if spans:
                xg = xc.index_select(0, pair_in)
                y = xg.new_empty(xg.shape[0], cout)
                for d, a, b in spans:
                    torch.mm(xg[a:b], w[d], out=y[a:b])
                out.index_add_(0, pair_out, y)
        ctx.save_for_backward(xc, weight, pair_out, pair_in)
        ctx.spans, ctx.has_bias, ctx.in_dtype = spans, bias is not None, x.dtype
        return out

    @staticmethod
    def backward(ctx, dout):
        x, weight, pair_out, pair_in = ctx.saved_tensors  # x in the compute dtype
        spans = ctx.spans
        kk, cin, cout = weight.shape
        centre = kk // 2
        dout = dout.contiguous().to(x.dtype)
        w = weight.to(x.dtype)
        dx = dw = db = None
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        dy = dout.index_select(0, pair_out) if spans else None
        if need_w:
            dw = torch.zeros_like(weight)
            dw[centre] = (x.t() @ dout).to(weight.dtype)
            if spans:
                xg = x.index_select(0, pair_in)
                for d, a, b in spans:
                    dw[d] = (xg[a:b].t() @ dy[a:b]).to(weight.dtype)
        if need_x:
            dx = dout @ w[centre].t()
            if spans:
                dxg = dx.new_empty(dy.shape[0], cin)
                for d, a, b in spans:
                    torch.mm(dy[a:b], w[d].t(), out=dxg[a:b])
                dx.index_add_(0, pair_in, dxg)
            dx = dx.to(ctx.in_dtype)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            db = dout.to(weight.dtype).sum(0)
        return dx, dw, db, None, None, None


def _conv_rows(x, rulebook: Rulebook, weight, bias, mode: str):
    if mode == "dense":
        return _DenseConv.apply(x, weight, bias, rulebook.neighbors)
    pair_out, pair_in, spans = rulebook.pairs()
    return _PairsConv.apply(x, weight, bias, pair_out, pair_in, spans)


def submanifold_conv(feat: torch.Tensor, rulebook: Rulebook, weight: torch.Tensor, bias: torch.Tensor | None,
                     mode: str | None = None) -> torch.Tensor:
    """Apply a submanifold convolution.

    Args:
        feat: (N, C_in) point features.
        rulebook: from ``build_rulebook`` for these points.
        weight: (k^3, C_in, C_out).
        bias: (C_out,) or None.
        mode: "dense" (one fused matmul over the neighbour map) or "pairs" (per-offset matmuls over occupied
            pairs); None = "pairs" on the CPU, "dense" elsewhere. Same result up to float rounding.
    Returns:
        (N, C_out) point features (points of one voxel share their output).
    """
    kk, cin, cout = weight.shape
    if kk != rulebook.kernel_size**3 or feat.shape[1] != cin:
        raise ValueError(f"weight {tuple(weight.shape)} does not match kernel {rulebook.kernel_size} / features {tuple(feat.shape)}")
    if mode is None:
        mode = DEFAULT_MODE or ("pairs" if feat.device.type == "cpu" else "dense")
    if mode not in ("dense", "pairs"):
        raise ValueError(f"mode must be 'dense', 'pairs' or None, got {mode!r}")
    if rulebook.unique:  # rows are points
        return _conv_rows(feat, rulebook, weight, bias, mode)
    members = rulebook.members() if use_tables(feat) else None  # CPU: index_add_ (serial) instead
    vox = segment_sum(feat, members, rulebook.voxel_of_point, rulebook.num_voxels)
    vox = vox / rulebook.voxel_count.to(vox.dtype)[:, None]
    out = _conv_rows(vox, rulebook, weight, bias, mode)
    back = rulebook.members() if use_tables(out) else None
    return gather_rows(out, rulebook.voxel_of_point, back)


class SubMConv3d(nn.Module):
    """Submanifold 3D convolution module (see the module docstring for semantics and weight layout)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = True):
        super().__init__()
        if kernel_size % 2 != 1:
            raise ValueError(f"kernel_size must be odd, got {kernel_size}")
        self.in_channels, self.out_channels, self.kernel_size = in_channels, out_channels, kernel_size
        self.weight = nn.Parameter(torch.empty(kernel_size**3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        fan_in = self.in_channels * self.kernel_size**3
        bound = 1.0 / math.sqrt(fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def dense_weight(self) -> torch.Tensor:
        """The equivalent ``conv3d`` weight (C_out, C_in, k, k, k) over (x, y, z)."""
        k = self.kernel_size
        return self.weight.view(k, k, k, self.in_channels, self.out_channels).permute(4, 3, 0, 1, 2)

    def forward(self, feat: torch.Tensor, rulebook: Rulebook, mode: str | None = None) -> torch.Tensor:
        return submanifold_conv(feat, rulebook, self.weight, self.bias, mode)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, bias={self.bias is not None}"
