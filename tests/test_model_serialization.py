"""Serialization codes (z-order, Hilbert, transposed variants), inverses, and the sparse-conv / patch-attention
building blocks of the pure-PyTorch PTv3, checked against hand-computed values and independent implementations."""

from __future__ import annotations

import itertools

import pytest
import torch
import torch.nn.functional as F

from defwam.model.attention import SerializedAttention, build_patches
from defwam.model.point import Point
from defwam.model.serialization import (encode, hilbert_encode, sort_codes, z_order_decode, z_order_encode)
from defwam.model.sparse_conv import SubMConv3d, build_rulebook


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def T(rows):
    return torch.tensor(rows, dtype=torch.long)


# ------------------------------------------------------------------ z-order
def test_z_order_hand_interleaving():
    # bit i of x -> code bit 3i+2, y -> 3i+1, z -> 3i
    assert z_order_encode(T([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [2, 0, 0]]), 4).tolist() == [4, 2, 1, 7, 32]
    # (3, 5, 6): x=011 y=101 z=110 -> level0 (1,1,0)=6, level1 (1,0,1)=5<<3, level2 (0,1,1)=3<<6
    assert z_order_encode(T([[3, 5, 6]]), 3).tolist() == [6 + 40 + 192]
    # z-trans interleaves (y, x, z): (5, 3, 6) -> 6 + (0,1,1)=3<<3 + (1,0,1)=5<<6
    assert encode(T([[3, 5, 6]]), depth=3, order="z-trans").tolist() == [6 + 24 + 320]
    # bits at or above depth are dropped (reference behaviour)
    assert z_order_encode(T([[8, 0, 0], [9, 0, 0]]), 3).tolist() == [0, 4]
    # 16-bit coordinates use all 48 bits
    assert z_order_encode(T([[65535, 0, 0]]), 16).tolist() == [sum(1 << (3 * i + 2) for i in range(16))]
    g = torch.randint(0, 1 << 16, (500, 3))
    assert torch.equal(z_order_decode(z_order_encode(g, 16), 16), g)


def test_batch_index_in_high_bits():
    g = T([[3, 5, 6], [3, 5, 6]])
    b = torch.tensor([0, 2])
    for order in ("z", "z-trans", "hilbert", "hilbert-trans"):
        c = encode(g, b, depth=3, order=order)
        assert c[1] == (2 << 9) | c[0]
    with pytest.raises(ValueError, match="depth"):
        encode(g, depth=17)


# ------------------------------------------------------------------ Hilbert
def skilling_hilbert(x: int, y: int, z: int, bits: int) -> int:
    """Independent scalar Hilbert index: Skilling (2004) AxestoTranspose on Python ints, then the transpose
    read out level-major (x, y, z bits per level, most significant level first)."""
    X = [x, y, z]
    M = 1 << (bits - 1)
    Q = M
    while Q > 1:  # inverse undo
        P = Q - 1
        for i in range(3):
            if X[i] & Q:
                X[0] ^= P
            else:
                t = (X[0] ^ X[i]) & P
                X[0] ^= t
                X[i] ^= t
        Q >>= 1
    for i in range(1, 3):  # Gray encode
        X[i] ^= X[i - 1]
    t = 0
    Q = M
    while Q > 1:
        if X[2] & Q:
            t ^= Q - 1
        Q >>= 1
    for i in range(3):
        X[i] ^= t
    h = 0
    for lv in range(bits - 1, -1, -1):
        for i in range(3):
            h = (h << 1) | ((X[i] >> lv) & 1)
    return h


def test_hilbert_2x2x2_hand_values():
    # one level: the code is the Gray-decoded (x y z) bit string -> a Gray-code walk of the cube
    walk = [(0, 0, 0), (0, 0, 1), (0, 1, 1), (0, 1, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1), (1, 0, 0)]
    codes = hilbert_encode(T(walk), 1).tolist()
    assert codes == list(range(8))
    assert [skilling_hilbert(*p, 1) for p in walk] == list(range(8))


@pytest.mark.parametrize("depth", [1, 2, 3, 4, 5])
def test_hilbert_full_grid_equals_independent_implementation(depth):
    side = 1 << depth
    if depth > 4:  # 32^3 would be slow in pure Python; sample it
        g = torch.randint(0, side, (3000, 3))
    else:
        g = T(list(itertools.product(range(side), repeat=3)))
    got = hilbert_encode(g, depth).tolist()
    exp = [skilling_hilbert(*p, depth) for p in g.tolist()]
    assert got == exp
    if depth <= 4:
        # a bijection onto [0, side^3) whose consecutive codes are face neighbours
        assert sorted(got) == list(range(side**3))
        walk = g[torch.argsort(torch.tensor(got))]
        assert bool(((walk[1:] - walk[:-1]).abs().sum(1) == 1).all())
        # coarsening by 3 bits equals the code of the parent voxel at depth - 1 (what pooling relies on)
        if depth > 1:
            assert torch.equal(hilbert_encode(g, depth) >> 3, hilbert_encode(g >> 1, depth - 1))


@pytest.mark.parametrize("depth", [10, 16])
def test_hilbert_deep_random_and_trans(depth):
    g = torch.randint(0, 1 << depth, (400, 3))
    assert hilbert_encode(g, depth).tolist() == [skilling_hilbert(*p, depth) for p in g.tolist()]
    trans = encode(g, depth=depth, order="hilbert-trans").tolist()
    assert trans == [skilling_hilbert(p[1], p[0], p[2], depth) for p in g.tolist()]


def test_order_inverse_and_tiebreak():
    g = torch.randint(0, 8, (300, 3))  # many duplicates
    b = torch.sort(torch.randint(0, 3, (300,))).values
    code = torch.stack([encode(g, b, 3, o) for o in ("z", "z-trans", "hilbert", "hilbert-trans")])
    order, inverse = sort_codes(code)
    ar = torch.arange(300)
    for r in range(4):
        assert torch.equal(order[r][inverse[r]], ar) and torch.equal(inverse[r][order[r]], ar)
        assert bool((code[r][order[r]][1:] >= code[r][order[r]][:-1]).all())
        # batch bits: sorted by cloud first
        assert bool((b[order[r]][1:] >= b[order[r]][:-1]).all())
    # with a tiebreak permutation, ties follow its ranking
    tb = torch.randperm(300)
    order2, _ = sort_codes(code, tb)
    rank = torch.empty(300, dtype=torch.long)
    rank[tb] = ar
    for r in range(4):
        c, rk = code[r][order2[r]], rank[order2[r]]
        same = c[1:] == c[:-1]
        assert bool((rk[1:][same] > rk[:-1][same]).all())


# ------------------------------------------------------------------ sparse conv
@pytest.mark.parametrize("extra_points", [0, 20])
def test_sparse_conv_equals_dense_conv3d_with_shared_voxels(extra_points):
    torch.manual_seed(0)
    side, cin, cout = 6, 5, 7
    conv = SubMConv3d(cin, cout, 3, bias=True).double()
    grids, batch = [], []
    for cloud, n_vox in ((0, 40), (1, 25)):
        vox = torch.randperm(side**3)[:n_vox]
        g = torch.stack([vox // (side * side), (vox // side) % side, vox % side], 1)
        extra = g[torch.randint(0, n_vox, (extra_points,))]  # more points inside occupied voxels
        g = torch.cat([g, extra])
        grids.append(g)
        batch.append(torch.full((g.shape[0],), cloud))
    g, b = torch.cat(grids), torch.cat(batch)
    feat = torch.randn(g.shape[0], cin, dtype=torch.float64)
    rb = build_rulebook(g, b, 3)
    assert rb.unique == (extra_points == 0)
    out = conv(feat, rb)
    for cloud in (0, 1):
        m = b == cloud
        gc, fc = g[m], feat[m]
        lin = (gc[:, 0] * side + gc[:, 1]) * side + gc[:, 2]
        dense = torch.zeros(side**3, cin, dtype=torch.float64).index_add(0, lin, fc)
        cnt = torch.zeros(side**3, dtype=torch.float64).index_add(0, lin, torch.ones(len(lin), dtype=torch.float64))
        dense = (dense / cnt.clamp(min=1)[:, None]).T.reshape(1, cin, side, side, side)
        ref = F.conv3d(dense, conv.dense_weight(), conv.bias, padding=1)[0].reshape(cout, -1).T[lin]
        torch.testing.assert_close(out[m], ref, rtol=1e-10, atol=1e-10)
    # points sharing a voxel share the output; a cloud never sees the other cloud's voxels
    alone = conv(feat[b == 0], build_rulebook(g[b == 0], b[b == 0], 3))
    torch.testing.assert_close(alone, out[b == 0], rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------ patch attention
def _point(n_per_cloud, seed=0, c=8):
    g = torch.Generator().manual_seed(seed)
    coords, feats, batch = [], [], []
    for i, n in enumerate(n_per_cloud):
        coords.append(torch.rand(n, 3, generator=g) * 0.3)
        feats.append(torch.randn(n, c, generator=g))
        batch.append(torch.full((n,), i))
    coord, feat, batch = torch.cat(coords), torch.cat(feats), torch.cat(batch)
    return Point.build(coord, batch, len(n_per_cloud), feat, grid_size=0.01, depth=6)


def test_patch_partition_layout():
    off = torch.tensor([150, 190, 190 + 64])  # clouds of 150, 40, 64 points; K = 64
    part = build_patches(off, 64)
    assert part.position.shape == (3 + 1 + 1, 64)
    pos = part.position.tolist()
    assert pos[0] == list(range(0, 64)) and pos[1] == list(range(64, 128))
    assert pos[2] == list(range(150 - 64, 150))  # last patch = the last K points of the cloud
    assert pos[3][:40] == list(range(150, 190))
    assert part.key_mask is not None and part.key_mask[3].sum() == 40 and bool(part.key_mask[[0, 1, 2, 4]].all())
    slot = part.slot_of_position
    # tail points 128..149 read from the last patch; the others from their own patch
    assert slot[:128].tolist() == list(range(128))
    assert slot[128:150].tolist() == [2 * 64 + (j - 86) for j in range(128, 150)]
    assert slot[150:190].tolist() == [3 * 64 + j for j in range(40)]
    # every cloud shorter than K: one patch each, padded only to the longest (rounded up to 8)
    small = build_patches(torch.tensor([30, 50]), 64)
    assert small.patch_size == 32 and small.position.shape == (2, 32) and small.key_mask.sum(1).tolist() == [30, 20]


def _naive_attention(attn: SerializedAttention, feat, point, oi):
    """Each point attends to the members of its patch (as listed by the partition), computed one by one."""
    part = build_patches(point.offset, attn.patch_size)
    qkv = attn.qkv(feat)
    c, h = attn.channels, attn.num_heads
    d = c // h
    out = torch.zeros_like(feat)
    order = point.order[oi]
    for p in range(part.position.shape[0]):
        real = part.position[p] if part.key_mask is None else part.position[p][part.key_mask[p]]
        members = order[torch.unique(real)]
        q, k, v = qkv[members].view(-1, 3, h, d).unbind(1)
        w = torch.softmax(torch.einsum("ihd,jhd->hij", q, k) / d**0.5, dim=-1)
        o = torch.einsum("hij,jhd->ihd", w, v).reshape(-1, c)
        for row, pt in enumerate(members.tolist()):
            s_pos = int(point.inverse[oi][pt])
            if int(part.slot_of_position[s_pos]) // part.patch_size == p:
                out[pt] = o[row]
    return attn.proj(out)


@pytest.mark.parametrize("oi", [0, 2])
def test_attention_equals_naive_per_patch(oi):
    torch.manual_seed(1)
    point = _point([150, 40, 64])
    attn = SerializedAttention(8, 2, 64).double().eval()
    feat = point.feat.double()
    got = attn(feat, point, oi)
    ref = _naive_attention(attn, feat, point, oi)
    torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-9)


def test_attention_padding_never_changes_real_outputs():
    torch.manual_seed(2)
    attn = SerializedAttention(8, 2, 50).eval()
    p1 = _point([50])
    out_exact = attn(p1.feat, p1, 1)  # one full patch, no padding
    attn.patch_size = 200  # same single patch, 150 masked filler slots
    p2 = _point([50])
    out_padded = attn(p2.feat, p2, 1)
    torch.testing.assert_close(out_padded, out_exact, rtol=1e-5, atol=1e-6)
    # batch companions of any size do not change a cloud's outputs
    p3 = _point([50, 7, 300], seed=0)
    out_batch = attn(p3.feat, p3, 1)[:50]
    torch.testing.assert_close(out_batch, out_exact, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------ pooling / unpooling
def test_serialized_pooling_clusters_max_and_unpooling_order():
    from torch import nn

    from defwam.model.ptv3 import SerializedPooling, SerializedUnpooling

    torch.manual_seed(3)
    point = _point([120, 60], seed=4)
    pool = SerializedPooling(8, 8)
    pool.norm, pool.act = nn.Identity(), nn.Identity()
    child = pool(point, shuffle=False)
    # clusters = occupied coarse voxels per cloud
    key = lambda g, b: ((b * 64 + g[:, 0]) * 64 + g[:, 1]) * 64 + g[:, 2]  # noqa: E731
    parent_keys = key(point.grid_coord >> 1, point.batch)
    assert child.num_points == torch.unique(parent_keys).numel()
    assert torch.equal(key(child.grid_coord, child.batch)[child.pooling_inverse], parent_keys)
    assert child.depth == point.depth - 1 and bool((child.batch[1:] >= child.batch[:-1]).all())
    assert child.offset.tolist() == [int((child.batch == 0).sum()), child.num_points]
    # features: segment max of the projection; coordinates: segment mean
    proj = pool.proj(point.feat)
    for c in range(child.num_points):
        m = child.pooling_inverse == c
        torch.testing.assert_close(child.feat[c], proj[m].max(0).values)
        torch.testing.assert_close(child.coord[c], point.coord[m].mean(0))
    # codes of the coarse level are the shifted fine codes, sorted per order
    for r in range(child.code.shape[0]):
        assert bool((child.code[r][child.order[r]][1:] > child.code[r][child.order[r]][:-1]).all())
    unpool = SerializedUnpooling(8, 8, 4)
    parent = unpool(child)
    assert parent is point and parent.feat.shape == (180, 4)


def test_encode_orders_equals_encode_per_order():
    from defwam.model.serialization import ORDERS, encode_orders

    g = torch.randint(0, 1 << 7, (300, 3))
    b = torch.sort(torch.randint(0, 4, (300,))).values
    for depth in (7, 8):
        for orders in (ORDERS, ("hilbert",), ("z-trans", "hilbert-trans", "z")):
            got = encode_orders(g, b, depth, orders, num_clouds=4)
            exp = torch.stack([encode(g, b, depth, o) for o in orders])
            assert torch.equal(got, exp)
