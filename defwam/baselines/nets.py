"""Networks of the diffusion baselines (written from the papers' descriptions, not copied).

- :class:`DP3Encoder`: DP3's light point encoder (Ze et al. 2024, "3D Diffusion Policy"): a shared per-point
  MLP (Linear + LayerNorm + ReLU) and a max-pool over points, then a linear projection + LayerNorm to a
  compact vector.
- :class:`ConditionalUnet1D`: the conditional 1D temporal U-Net of Diffusion Policy (Chi et al. 2023) that
  DP3 uses: residual Conv1d blocks (GroupNorm + Mish) with FiLM conditioning (per-channel scale and bias from
  the diffusion-step embedding concatenated with the observation / goal vector), two down- and up-sampling
  stages along time, skip connections.
- :class:`PointBERTEncoder` + :class:`PointMAE`: the PointBERT-style point transformer SculptDiff builds on
  (Yu et al. 2022): farthest point sampling of G patch centres, k nearest neighbours per centre, a mini-
  PointNet per patch (token), a learned positional embedding of the centre, a transformer over the tokens
  (+ a CLS token). Pretrained here by masked point modelling in the style of Point-MAE (Pang et al. 2022):
  a random share of patches is masked, the encoder sees only the visible tokens, a light transformer decoder
  with mask tokens predicts the masked patches' points, Chamfer loss. (SculptDiff starts from PointBERT
  weights pretrained on ShapeNet with a dVAE tokenizer; none can be downloaded here, so this is a
  departure: Point-MAE-style pretraining on our own play scenes.)

Shapes: points (B, N, C) float32 in normalised coordinates; sequences (B, T, C).
"""

from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F

__all__ = ["DP3Encoder", "ConditionalUnet1D", "PointBERTEncoder", "PointMAE", "fps", "knn_group", "chamfer_l2"]


# ---------------------------------------------------------------------------------------------- DP3
class DP3Encoder(nn.Module):
    """Per-point MLP + max-pool: (B, N, in_dim) -> (B, out_dim)."""

    def __init__(self, in_dim: int = 3, hidden: tuple[int, ...] = (64, 128, 256), out_dim: int = 64):
        super().__init__()
        layers: list[nn.Module] = []
        d = in_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.LayerNorm(h), nn.ReLU()]
            d = h
        self.mlp = nn.Sequential(*layers)
        self.proj = nn.Sequential(nn.Linear(d, out_dim), nn.LayerNorm(out_dim))
        self.out_dim = out_dim

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.proj(self.mlp(points).max(dim=1).values)


# ---------------------------------------------------------------------------------------------- U-Net
class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000.0) / max(half - 1, 1)))
        x = t.float()[:, None] * freq[None]
        return torch.cat([x.sin(), x.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    def __init__(self, cin: int, cout: int, kernel: int, groups: int):
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), nn.Mish())

    def forward(self, x):
        return self.block(x)


class CondResBlock1D(nn.Module):
    """Two conv blocks; FiLM (scale, bias per channel) from ``cond`` after the first one."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.b1 = Conv1dBlock(cin, cout, kernel, groups)
        self.b2 = Conv1dBlock(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.cout = cout

    def forward(self, x, cond):
        h = self.b1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.b2(h * (1 + scale) + bias)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Denoiser eps/x0(sample (B, T, C), timestep (B,), global_cond (B, G)) -> (B, T, C).

    T must be divisible by 2 ** (len(down_dims) - 1).
    """

    def __init__(self, input_dim: int, global_cond_dim: int, step_embed_dim: int = 128,
                 down_dims: tuple[int, ...] = (256, 512, 1024), kernel_size: int = 5, n_groups: int = 8):
        super().__init__()
        dims = [input_dim, *down_dims]
        self.step_emb = nn.Sequential(SinusoidalPosEmb(step_embed_dim), nn.Linear(step_embed_dim, 4 * step_embed_dim),
                                      nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim))
        cond_dim = step_embed_dim + global_cond_dim
        pairs = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([CondResBlock1D(a, b, cond_dim, kernel_size, n_groups),
                                            CondResBlock1D(b, b, cond_dim, kernel_size, n_groups),
                                            nn.Conv1d(b, b, 3, stride=2, padding=1) if not last else nn.Identity()]))
        mid = dims[-1]
        self.mid = nn.ModuleList([CondResBlock1D(mid, mid, cond_dim, kernel_size, n_groups),
                                  CondResBlock1D(mid, mid, cond_dim, kernel_size, n_groups)])
        self.up = nn.ModuleList()
        for a, b in reversed(pairs[1:]):  # each stage undoes one downsampling
            self.up.append(nn.ModuleList([CondResBlock1D(2 * b, a, cond_dim, kernel_size, n_groups),
                                          CondResBlock1D(a, a, cond_dim, kernel_size, n_groups),
                                          nn.ConvTranspose1d(a, a, 4, stride=2, padding=1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                   nn.Conv1d(down_dims[0], input_dim, 1))
        self.downsample_factor = 2 ** (len(down_dims) - 1)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        B, T, _ = sample.shape
        if T % self.downsample_factor:
            raise ValueError(f"sequence length {T} must be divisible by {self.downsample_factor}")
        if not torch.is_tensor(timestep):
            timestep = torch.tensor([timestep], device=sample.device)
        timestep = timestep.to(sample.device).reshape(-1).expand(B)
        cond = torch.cat([self.step_emb(timestep), global_cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for r1, r2, ds in self.down:
            x = r2(r1(x, cond), cond)
            skips.append(x)
            x = ds(x)
        for m in self.mid:
            x = m(x, cond)
        for r1, r2, us in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = r2(r1(x, cond), cond)
            x = us(x)
        return self.final(x).transpose(1, 2)


# ---------------------------------------------------------------------------------------------- PointBERT
def fps(points: torch.Tensor, k: int) -> torch.Tensor:
    """Farthest point sampling: (B, N, 3) -> (B, k) indices (deterministic, starting at point 0)."""
    B, N, _ = points.shape
    idx = torch.zeros(B, k, dtype=torch.long, device=points.device)
    dist = torch.full((B, N), float("inf"), device=points.device)
    far = torch.zeros(B, dtype=torch.long, device=points.device)
    ar = torch.arange(B, device=points.device)
    for i in range(k):
        idx[:, i] = far
        c = points[ar, far][:, None]
        dist = torch.minimum(dist, ((points - c) ** 2).sum(-1))
        far = dist.argmax(-1)
    return idx


def knn_group(points: torch.Tensor, centers: torch.Tensor, k: int) -> torch.Tensor:
    """(B, G, k) indices of each centre's k nearest points (k clipped to N)."""
    d = torch.cdist(centers, points)
    return d.topk(min(k, points.shape[1]), dim=-1, largest=False).indices


def chamfer_l2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric squared-L2 Chamfer between point sets (M, k, 3) and (M, k', 3), mean over M."""
    d = torch.cdist(a, b) ** 2
    return d.min(-1).values.mean(-1).mean() + d.min(-2).values.mean(-1).mean()


class MiniPointNet(nn.Module):
    """PointBERT's patch embedding: shared MLP, max-pool, concat global to each point, MLP, max-pool."""

    def __init__(self, dim: int, mlp: tuple[int, int, int] = (128, 256, 512)):
        super().__init__()
        c1, c2, c3 = mlp
        self.first = nn.Sequential(nn.Linear(3, c1), nn.LayerNorm(c1), nn.ReLU(), nn.Linear(c1, c2))
        self.second = nn.Sequential(nn.Linear(2 * c2, c3), nn.LayerNorm(c3), nn.ReLU(), nn.Linear(c3, dim))

    def forward(self, patches: torch.Tensor) -> torch.Tensor:  # (B, G, k, 3) -> (B, G, dim)
        f = self.first(patches)
        g = f.max(dim=2, keepdim=True).values.expand_as(f)
        return self.second(torch.cat([g, f], dim=-1)).max(dim=2).values


class PointBERTEncoder(nn.Module):
    """FPS + kNN patches -> mini-PointNet tokens -> transformer. ``forward(points (B, N, 3)) -> (B, 2*dim)``
    (CLS token and max-pooled patch tokens, as PointBERT's classification head reads them)."""

    def __init__(self, num_groups: int = 32, group_size: int = 16, dim: int = 128, depth: int = 4, heads: int = 4,
                 mlp: tuple[int, int, int] = (128, 256, 512)):
        super().__init__()
        self.num_groups, self.group_size, self.dim = num_groups, group_size, dim
        self.embed = MiniPointNet(dim, mlp)
        self.pos = nn.Sequential(nn.Linear(3, 128), nn.GELU(), nn.Linear(128, dim))
        self.cls = nn.Parameter(torch.zeros(1, 1, dim))
        self.cls_pos = nn.Parameter(torch.zeros(1, 1, dim))
        nn.init.trunc_normal_(self.cls, std=0.02)
        nn.init.trunc_normal_(self.cls_pos, std=0.02)
        layer = nn.TransformerEncoderLayer(dim, heads, 4 * dim, dropout=0.0, activation="gelu", batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)
        self.out_dim = 2 * dim

    def group(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(centres (B, G, 3), neighbourhoods relative to their centre (B, G, k, 3))."""
        B, N, _ = points.shape
        G = min(self.num_groups, N)
        with torch.no_grad():
            cidx = fps(points.detach(), G)
        ar = torch.arange(B, device=points.device)[:, None]
        centers = points[ar, cidx]
        nidx = knn_group(points.detach(), centers.detach(), self.group_size)
        nb = points[ar[:, :, None], nidx] - centers[:, :, None]
        return centers, nb

    def run_blocks(self, tokens: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        B = tokens.shape[0]
        x = torch.cat([self.cls.expand(B, -1, -1), tokens], 1) + torch.cat([self.cls_pos.expand(B, -1, -1), pos], 1)
        return self.norm(self.blocks(x))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        centers, nb = self.group(points)
        x = self.run_blocks(self.embed(nb), self.pos(centers))
        return torch.cat([x[:, 0], x[:, 1:].max(dim=1).values], dim=-1)


class PointMAE(nn.Module):
    """Masked point modelling around a :class:`PointBERTEncoder` (Point-MAE style)."""

    def __init__(self, encoder: PointBERTEncoder, decoder_depth: int = 2, mask_ratio: float = 0.6):
        super().__init__()
        if not 0 < mask_ratio < 1:
            raise ValueError(f"PointMAE.mask_ratio must be in (0, 1), got {mask_ratio}")
        self.encoder, self.mask_ratio = encoder, mask_ratio
        dim = encoder.dim
        self.mask_token = nn.Parameter(torch.zeros(1, 1, dim))
        nn.init.trunc_normal_(self.mask_token, std=0.02)
        self.dec_pos = nn.Sequential(nn.Linear(3, 128), nn.GELU(), nn.Linear(128, dim))
        layer = nn.TransformerEncoderLayer(dim, max(1, encoder.blocks.layers[0].self_attn.num_heads), 4 * dim, dropout=0.0,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.decoder = nn.TransformerEncoder(layer, decoder_depth, enable_nested_tensor=False)
        self.dec_norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, 3 * encoder.group_size)

    def loss(self, points: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Chamfer-L2 between predicted and true points of the masked patches (relative to their centres)."""
        enc = self.encoder
        centers, nb = enc.group(points)
        B, G, k, _ = nb.shape
        n_mask = min(G - 1, max(1, int(round(self.mask_ratio * G))))
        noise = torch.rand(B, G, generator=generator).to(points.device)
        order = noise.argsort(dim=1)
        vis_idx, mask_idx = order[:, n_mask:], order[:, :n_mask]
        ar = torch.arange(B, device=points.device)[:, None]
        tokens = enc.embed(nb)
        pos = enc.pos(centers)
        x = enc.run_blocks(tokens[ar, vis_idx], pos[ar, vis_idx])[:, 1:]  # visible tokens only (drop CLS)
        dpos = self.dec_pos(centers)
        y = torch.cat([x, self.mask_token.expand(B, n_mask, -1)], 1) + torch.cat([dpos[ar, vis_idx], dpos[ar, mask_idx]], 1)
        y = self.dec_norm(self.decoder(y))[:, -n_mask:]
        pred = self.head(y).reshape(B * n_mask, enc.group_size, 3)
        true = nb[ar, mask_idx].reshape(B * n_mask, k, 3)
        return chamfer_l2(pred, true)
