"""Serialized patch attention (PTv3) on ``torch.nn.functional.scaled_dot_product_attention``.

Points are taken in the block's serialization order and cut, per cloud, into patches of K consecutive points.
A cloud of n > K points gets ceil(n / K) patches; when K does not divide n, the last patch is the last K points
of the cloud (as the reference's padding, which re-uses real points of the previous patch as context) and only
the n mod K tail points read their output from it. A cloud of n <= K points is one patch of n real points padded
to K with filler slots that are masked out of the keys, so padded slots never change a real point's output
(and no query row is ever fully masked). Batches without any padding call SDPA without a mask, so the GPU can
use its flash kernel.

Compute (issue 12): the partition depends only on the cloud sizes and is built once per level and batch
(``Point.cache``); per order, the slot -> point and point -> slot index maps and their transposed tables are
built once and shared by every block of the level (encoder and decoder) and by the backward. Both gathers
(qkv rows into slots, slot outputs back to points) backpropagate by gathers (``gather.gather_rows``): a point
is read by at most 2 real slots (its own patch and the last patch's repetition); filler slots are masked keys
whose outputs are never read, so their gradient is exactly zero and they are left out of the tables.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .gather import gather_rows, inverse_table, use_tables


@dataclass
class PatchPartition:
    """Patch layout of one level, in serialized positions (independent of which order is used).

    Attributes:
        position: (P, K) int64 global serialized position of each slot (filler slots point at a real position
            of the same cloud; they are masked).
        key_mask: (P, K) bool, True for real slots; None when every slot is real.
        slot_of_position: (N,) int64 flat slot index (patch * K + column) each serialized position reads its
            output from.
        patch_size: K.
    """

    position: torch.Tensor
    key_mask: torch.Tensor | None
    slot_of_position: torch.Tensor
    patch_size: int


def build_patches(offset: torch.Tensor, patch_size: int) -> PatchPartition:
    """Cut each cloud (``offset``: (B,) cumulative counts, clouds non-empty) into patches of ``patch_size``.

    When every cloud is shorter than ``patch_size`` the patch length shrinks to the longest cloud (rounded up
    to a multiple of 8): each cloud is one patch either way and filler slots are masked, so outputs are
    unchanged while short levels cost less. ``PatchPartition.patch_size`` is the length actually used.
    """
    k = int(patch_size)
    if k < 1:
        raise ValueError(f"patch_size must be >= 1, got {patch_size}")
    device = offset.device
    counts = torch.diff(offset, prepend=offset.new_zeros(1))
    start_of_cloud = offset - counts
    num_clouds = counts.shape[0]
    npatch = torch.where(counts > 0, (counts + k - 1) // k, torch.zeros_like(counts))
    if num_clouds == 0:
        raise ValueError("build_patches needs at least one cloud")
    # one host sync: patch count, point count, longest and shortest cloud
    num_patches, total, longest, shortest = torch.stack([npatch.sum(), offset[-1], counts.max(), counts.min()]).tolist()
    if longest < k:  # every cloud fits one patch: pad only to the longest cloud (rounded up to 8); exact, masks
        k = -(-longest // 8) * 8
    short = shortest < k  # some patch has filler slots -> key mask
    cloud = torch.repeat_interleave(torch.arange(num_clouds, device=device), npatch, output_size=num_patches)
    first = torch.cumsum(npatch, 0) - npatch
    j = torch.arange(num_patches, device=device) - first[cloud]
    n = counts[cloud]
    start = torch.minimum(j * k, (n - k).clamp(min=0))  # (P,) local start; the last patch ends at n
    local = start[:, None] + torch.arange(k, device=device)[None, :]  # (P, K)
    valid = local < n[:, None]
    position = start_of_cloud[cloud][:, None] + torch.where(valid, local, torch.zeros_like(local))
    key_mask = valid if short else None
    # Serialized position i -> its patch and column. Clouds stay contiguous in every order.
    pos_cloud = torch.repeat_interleave(torch.arange(num_clouds, device=device), counts, output_size=total)
    li = torch.arange(total, device=device) - start_of_cloud[pos_cloud]
    pidx = torch.minimum(li // k, npatch[pos_cloud] - 1) + first[pos_cloud]
    slot = pidx * k + (li - start[pidx])
    return PatchPartition(position, key_mask, slot, k)


class SerializedAttention(nn.Module):
    """Multi-head self-attention inside serialized patches.

    Args:
        channels: C (divisible by ``num_heads``).
        num_heads: H.
        patch_size: K.
        qkv_bias: bias in the qkv projection.
        attn_drop: dropout on attention weights (training only).
        proj_drop: dropout after the output projection.
    """

    def __init__(self, channels: int, num_heads: int, patch_size: int, qkv_bias: bool = True,
                 attn_drop: float = 0.0, proj_drop: float = 0.0):
        super().__init__()
        if channels % num_heads:
            raise ValueError(f"channels {channels} not divisible by num_heads {num_heads}")
        self.channels, self.num_heads, self.patch_size = channels, num_heads, int(patch_size)
        self.qkv = nn.Linear(channels, 3 * channels, bias=qkv_bias)
        self.proj = nn.Linear(channels, channels)
        self.attn_drop = float(attn_drop)
        self.proj_drop = nn.Dropout(proj_drop)

    def forward(self, feat: torch.Tensor, point, order_index: int) -> torch.Tensor:
        """feat: (N, C) features of ``point`` (a ``Point``); returns (N, C)."""
        key = f"patches_{self.patch_size}"
        part = point.cache.get(key)
        if part is None:
            part = build_patches(point.offset, self.patch_size)
            point.cache[key] = part
        oi = order_index % point.order.shape[0]
        ikey = f"{key}_order{oi}"
        idx = point.cache.get(ikey)
        if idx is None:  # shared by every block of this level using this order (encoder and decoder)
            idx = (point.order[oi][part.position],  # (P, K) point index per slot
                   part.slot_of_position[point.inverse[oi]])  # (N,) flat slot per point
            point.cache[ikey] = idx
        slot_pts, pt_slot = idx
        p, k = slot_pts.shape
        h, c = self.num_heads, self.channels
        qkv = self.qkv(feat)
        back_in = back_out = None
        if use_tables(qkv):  # CUDA: transposed tables for gather-based backward (CPU: serial index_add_)
            bkey = f"{ikey}_back"
            backs = point.cache.get(bkey)
            if backs is None:
                backs = _back_tables(slot_pts, pt_slot, part.key_mask, feat.shape[0])
                point.cache[bkey] = backs
            back_in, back_out = backs
        qkv = gather_rows(qkv, slot_pts.reshape(-1), back_in).view(p, k, 3, h, c // h).permute(2, 0, 3, 1, 4)
        q, kk, v = qkv.unbind(0)  # (P, H, K, d)
        mask = None if part.key_mask is None else part.key_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(q, kk, v, attn_mask=mask,
                                             dropout_p=self.attn_drop if self.training else 0.0)
        out = gather_rows(out.transpose(1, 2).reshape(p * k, c), pt_slot, back_out)
        return self.proj_drop(self.proj(out))


def _back_tables(slot_pts: torch.Tensor, pt_slot: torch.Tensor, key_mask: torch.Tensor | None, n: int):
    """Transposed index tables for the two gathers (see the module docstring); no host sync."""
    p, k = slot_pts.shape
    flat = slot_pts.reshape(-1)
    slots = torch.arange(p * k, device=flat.device)
    if key_mask is not None:  # filler slots carry zero gradient: leave them out
        real = key_mask.reshape(-1)
        flat = torch.where(real, flat, torch.full_like(flat, n))  # row n: a dummy source, dropped below
        back_in = inverse_table(flat, n + 1, values=slots, pad=p * k, max_count=2)[:n]
    else:
        back_in = inverse_table(flat, n, values=slots, pad=p * k, max_count=2)
    back_out = inverse_table(pt_slot, p * k, pad=n, max_count=1)
    return back_in, back_out
