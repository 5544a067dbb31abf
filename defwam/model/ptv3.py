"""Point Transformer V3 (Wu et al., 2024) in pure PyTorch: encoder-decoder over serialized point clouds.

Follows the reference (Pointcept/PointTransformerV3, ``model.py``) block for block:
- Block (pre-norm): x += xCPE(x) [SubMConv3d(k=3) -> Linear -> LayerNorm]; x += DropPath(Attn(LN(x)));
  x += DropPath(MLP(LN(x))), MLP = Linear(C, rC) -> GELU -> Linear(rC, C). Block i of a level uses order row
  i % k of that level's (possibly shuffled) orders.
- SerializedPooling (stride 2): codes >> 3, clusters = unique codes (same for every order), features =
  segment-max of Linear(C_in, C_out)(feat), coordinates = segment mean, grid >> 1, then norm -> GELU; orders
  re-sorted from the shifted codes and re-shuffled in training.
- SerializedUnpooling: parent.feat = [Linear -> norm -> GELU](skip) + [Linear -> norm -> GELU](coarse)[cluster].
Differences, all deliberate: LayerNorm instead of BatchNorm in the embedding/pooling/unpooling (Sonata /
PointWorld style: results never depend on batch companions, stable at small batch); the embedding is
Linear -> (+ optional additive embedding) -> LayerNorm -> GELU instead of a k=5 sparse-conv stem (points of
different types share voxels; a conv stem would average them); the sparse conv is defined for several points
per voxel (mean per voxel, see ``sparse_conv``); attention pads short clouds with masked slots instead of
shrinking the patch size (``attention``); orders are not shuffled in eval (deterministic).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.profiler import record_function

from .attention import SerializedAttention
from .gather import gather_rows, inverse_table, use_tables
from .point import Point
from .config import PRESETS, PTv3Config, preset_config  # noqa: F401 - the backbone config lives in config.py
from .serialization import sort_codes
from .sparse_conv import SubMConv3d, build_rulebook


class DropPath(nn.Module):
    """Stochastic depth per point (row), scaled by 1/keep (timm semantics)."""

    def __init__(self, p: float = 0.0):
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.p == 0.0 or not self.training:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty(x.shape[0], *([1] * (x.ndim - 1))).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"p={self.p:.3f}"


class MLP(nn.Module):
    def __init__(self, channels: int, hidden: int):
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(channels, hidden), nn.GELU(), nn.Linear(hidden, channels)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


def _rulebook(point: Point, kernel: int):
    key = f"rulebook_{kernel}"
    if key not in point.cache:
        with record_function("ptv3.structure"):
            point.cache[key] = build_rulebook(point.grid_coord, point.batch, kernel)
    return point.cache[key]


class Block(nn.Module):
    """One PTv3 block (pre-norm) operating on ``point.feat`` in place of the attribute."""

    def __init__(self, channels: int, heads: int, patch_size: int, mlp_ratio: float, drop_path: float,
                 qkv_bias: bool, cpe_kernel: int = 3):
        super().__init__()
        self.cpe_kernel = cpe_kernel
        self.cpe_conv = SubMConv3d(channels, channels, cpe_kernel, bias=True)
        self.cpe_proj = nn.Linear(channels, channels)
        self.cpe_norm = nn.LayerNorm(channels)
        self.norm1 = nn.LayerNorm(channels)
        self.attn = SerializedAttention(channels, heads, patch_size, qkv_bias=qkv_bias)
        self.norm2 = nn.LayerNorm(channels)
        self.mlp = MLP(channels, int(round(channels * mlp_ratio)))
        self.drop_path = DropPath(drop_path)
        self._cpe_fn = self._cpe_residual  # replaced by compiled versions in PTv3.compile_blocks
        self._mlp_fn = self._mlp_residual

    def _cpe_residual(self, x, conv_out):
        return x + self.cpe_norm(self.cpe_proj(conv_out))

    def _mlp_residual(self, x):
        return x + self.drop_path(self.mlp(self.norm2(x)))

    def forward(self, point: Point, order_index: int) -> Point:
        x = point.feat
        rb = _rulebook(point, self.cpe_kernel)
        with record_function("ptv3.cpe"):
            x = self._cpe_fn(x, self.cpe_conv(x, rb))
        with record_function("ptv3.attn"):
            x = x + self.drop_path(self.attn(self.norm1(x), point, order_index))
        with record_function("ptv3.mlp"):
            x = self._mlp_fn(x)
        point.feat = x
        return point


class SerializedPooling(nn.Module):
    """Stride-2 grid pooling along the serialization codes (see module docstring)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 2):
        super().__init__()
        if stride < 2 or stride & (stride - 1):
            raise ValueError(f"stride must be a power of 2 >= 2, got {stride}")
        self.shift = (stride - 1).bit_length()
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = nn.LayerNorm(out_channels)
        self.act = nn.GELU()

    def forward(self, point: Point, shuffle: bool) -> Point:
        with record_function("ptv3.pool"):
            return self._forward(point, shuffle)

    def _forward(self, point: Point, shuffle: bool) -> Point:
        if point.depth < self.shift:
            raise ValueError(f"cannot pool a level of depth {point.depth} by {self.shift} bits")
        code = point.code >> (3 * self.shift)  # (k, N); batch bits shift along
        _, cluster, counts = torch.unique(code[0], sorted=True, return_inverse=True, return_counts=True)
        m = counts.shape[0]
        n = point.num_points
        ar = torch.arange(n, device=code.device)
        head = torch.full((m,), n, dtype=torch.long, device=code.device).scatter_reduce(0, cluster, ar, reduce="amin")
        new_code = code[:, head]
        order, inverse = sort_codes(new_code)
        x = self.proj(point.feat)
        feat = x.new_zeros(m, x.shape[1]).scatter_reduce(0, cluster[:, None].expand_as(x), x, reduce="amax", include_self=False)
        coord = point.coord.new_zeros(m, 3).index_add(0, cluster, point.coord) / counts[:, None].to(point.coord.dtype)
        batch = point.batch[head]
        offset = torch.cumsum(torch.bincount(batch, minlength=point.num_clouds), 0)
        child = Point(coord=coord, grid_coord=point.grid_coord[head] >> self.shift, batch=batch, offset=offset,
                      feat=self.act(self.norm(feat)), grid_size=point.grid_size, depth=point.depth - self.shift,
                      orders=point.orders, code=new_code, order=order, inverse=inverse,
                      pooling_parent=point, pooling_inverse=cluster)
        if shuffle:
            child.shuffle_orders()
        return child


class SerializedUnpooling(nn.Module):
    def __init__(self, in_channels: int, skip_channels: int, out_channels: int):
        super().__init__()
        self.proj = nn.Sequential(nn.Linear(in_channels, out_channels), nn.LayerNorm(out_channels), nn.GELU())
        self.proj_skip = nn.Sequential(nn.Linear(skip_channels, out_channels), nn.LayerNorm(out_channels), nn.GELU())

    def forward(self, point: Point) -> Point:
        parent = point.pooling_parent
        if parent is None:
            raise ValueError("unpooling needs a pooled Point")
        with record_function("ptv3.unpool"):
            coarse = self.proj(point.feat)
            back = None
            if use_tables(coarse):
                back = point.cache.get("unpool_back")
                if back is None:  # (M, max cluster size) parent points of each cluster
                    back = inverse_table(point.pooling_inverse, point.num_points)
                    point.cache["unpool_back"] = back
            parent.feat = self.proj_skip(parent.feat) + gather_rows(coarse, point.pooling_inverse, back)
        return parent


class PTv3(nn.Module):
    """The backbone: ``forward(point, extra_embedding=None) -> Point`` at full resolution, feat (N, dec_channels[0])."""

    def __init__(self, cfg: PTv3Config):
        super().__init__()
        self.cfg = cfg
        s = len(cfg.enc_channels)
        c0 = cfg.enc_channels[0]
        self.embed_proj = nn.Linear(cfg.in_channels, c0)
        self.embed_norm = nn.LayerNorm(c0)
        self.embed_act = nn.GELU()
        n_enc = sum(cfg.enc_depths)
        enc_dp = torch.linspace(0, cfg.drop_path, n_enc).tolist() if n_enc > 1 else [0.0]
        self.down = nn.ModuleList()
        self.enc = nn.ModuleList()
        i = 0
        for st in range(s):
            if st > 0:
                self.down.append(SerializedPooling(cfg.enc_channels[st - 1], cfg.enc_channels[st]))
            blocks = nn.ModuleList()
            for _ in range(cfg.enc_depths[st]):
                blocks.append(Block(cfg.enc_channels[st], cfg.enc_heads[st], cfg.patch_size[st], cfg.mlp_ratio,
                                    enc_dp[i], cfg.qkv_bias, cfg.cpe_kernel))
                i += 1
            self.enc.append(blocks)
        n_dec = sum(cfg.dec_depths)
        dec_dp = torch.linspace(0, cfg.drop_path, n_dec).tolist() if n_dec > 1 else [0.0] * n_dec
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        for st in range(s - 1):
            c_in = cfg.dec_channels[st + 1] if st + 1 < s - 1 else cfg.enc_channels[-1]
            self.up.append(SerializedUnpooling(c_in, cfg.enc_channels[st], cfg.dec_channels[st]))
            lo, hi = sum(cfg.dec_depths[:st]), sum(cfg.dec_depths[: st + 1])
            rates = dec_dp[lo:hi][::-1]
            self.dec.append(nn.ModuleList(
                Block(cfg.dec_channels[st], cfg.dec_heads[st], cfg.patch_size[st], cfg.mlp_ratio, rates[j],
                      cfg.qkv_bias, cfg.cpe_kernel) for j in range(cfg.dec_depths[st])))
        self.out_channels = cfg.dec_channels[0] if s > 1 else cfg.enc_channels[0]
        self.apply(self._init)

    def compile_blocks(self, **kwargs) -> None:
        """``torch.compile`` the dense per-point work of every block (xCPE projection + norm + residual; norm + MLP
        + drop path + residual) with dynamic shapes (point counts change every batch). The structure (sorting,
        neighbour maps, patches) and the gathers stay eager: their shapes are data dependent. Idempotent.
        ``kwargs`` go to ``torch.compile`` (default ``dynamic=True``)."""
        kw = {"dynamic": True, **kwargs}
        import torch._dynamo

        # every block is its own compiled callable (guards on the module): allow one entry per block and level
        n_blocks = sum(len(b) for b in list(self.enc) + list(self.dec))
        for name in ("recompile_limit", "cache_size_limit"):  # the name changed across torch versions
            if hasattr(torch._dynamo.config, name):
                setattr(torch._dynamo.config, name, max(getattr(torch._dynamo.config, name), 8 * n_blocks))
        if hasattr(torch._dynamo.config, "accumulated_recompile_limit"):
            torch._dynamo.config.accumulated_recompile_limit = max(torch._dynamo.config.accumulated_recompile_limit, 64 * n_blocks)
        for blocks in list(self.enc) + list(self.dec):
            for blk in blocks:
                if getattr(blk, "_compiled", False):
                    continue
                blk._cpe_fn = torch.compile(blk._cpe_residual, **kw)
                blk._mlp_fn = torch.compile(blk._mlp_residual, **kw)
                blk._compiled = True

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)

    def forward(self, point: Point, extra_embedding: torch.Tensor | None = None) -> Point:
        """Run the backbone.

        Args:
            point: level-0 ``Point`` with ``feat`` (N, in_channels), serialized with ``cfg.orders``.
            extra_embedding: optional (N, enc_channels[0]) added after the input projection (type embeddings).
        Returns:
            the level-0 Point with ``feat`` (N, out_channels), in input point order.
        """
        shuffle = self.training and self.cfg.shuffle_orders
        with record_function("ptv3.embed"):
            x = self.embed_proj(point.feat)
            if extra_embedding is not None:
                x = x + extra_embedding
            point.feat = self.embed_act(self.embed_norm(x))
        for st, blocks in enumerate(self.enc):
            if st > 0:
                point = self.down[st - 1](point, shuffle)
            for i, blk in enumerate(blocks):
                point = blk(point, i)
        for st in range(len(self.dec) - 1, -1, -1):
            point = self.up[st](point)
            for i, blk in enumerate(self.dec[st]):
                point = blk(point, i)
        return point
