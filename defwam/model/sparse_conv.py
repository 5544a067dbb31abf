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

Weight layout: ``weight[(dx+c)*k*k + (dy+c)*k + (dz+c), c_in, c_out]`` (x slowest, like spconv's KRSC
offsets), so ``weight.view(k, k, k, C_in, C_out).permute(4, 3, 0, 1, 2)`` is the matching ``conv3d`` weight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn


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

    @property
    def num_voxels(self) -> int:
        return int(self.voxel_count.shape[0])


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
    nkey = uniq[:, None] + off_key[None, :]  # (V, k^3)
    pos = torch.searchsorted(uniq, nkey).clamp_(max=v - 1)
    found = uniq[pos] == nkey
    if v == n:  # one point per voxel: index points directly
        point_of_voxel = torch.empty_like(inv).scatter_(0, inv, torch.arange(n, device=g.device))
        neighbors = torch.where(found, point_of_voxel[pos], torch.full_like(pos, n))[inv]
        return Rulebook(inv, counts.to(torch.float32), neighbors, kernel_size, unique=True)
    neighbors = torch.where(found, pos, torch.full_like(pos, v))
    return Rulebook(inv, counts.to(torch.float32), neighbors, kernel_size)


def submanifold_conv(feat: torch.Tensor, rulebook: Rulebook, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """Apply a submanifold convolution.

    Args:
        feat: (N, C_in) point features.
        rulebook: from ``build_rulebook`` for these points.
        weight: (k^3, C_in, C_out).
        bias: (C_out,) or None.
    Returns:
        (N, C_out) point features (points of one voxel share their output).
    """
    kk, cin, cout = weight.shape
    if kk != rulebook.kernel_size**3 or feat.shape[1] != cin:
        raise ValueError(f"weight {tuple(weight.shape)} does not match kernel {rulebook.kernel_size} / features {tuple(feat.shape)}")
    w = weight.reshape(kk * cin, cout)
    if rulebook.unique:  # neighbours are point indices; row N is the zero row
        padded = torch.cat([feat, feat.new_zeros(1, cin)], dim=0)
        gathered = padded[rulebook.neighbors].reshape(feat.shape[0], kk * cin)
        w = w.to(gathered.dtype)
        if bias is not None:
            return torch.addmm(bias.to(gathered.dtype), gathered, w)
        return gathered @ w
    v = rulebook.num_voxels
    vox = feat.new_zeros(v, cin).index_add(0, rulebook.voxel_of_point, feat)
    vox = vox / rulebook.voxel_count.to(feat.dtype)[:, None]
    vox = torch.cat([vox, vox.new_zeros(1, cin)], dim=0)  # row V: unoccupied neighbour
    gathered = vox[rulebook.neighbors].reshape(v, kk * cin)  # (V, k^3*C_in)
    out = torch.matmul(gathered, w.to(gathered.dtype))
    if bias is not None:
        out = out + bias.to(out.dtype)
    return out[rulebook.voxel_of_point]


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

    def forward(self, feat: torch.Tensor, rulebook: Rulebook) -> torch.Tensor:
        return submanifold_conv(feat, rulebook, self.weight, self.bias)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, bias={self.bias is not None}"
