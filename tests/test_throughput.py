"""Frozen reference cases for the backbone speed-up (issue 12): inputs and the outputs/gradients of the
implementation as it was before the rewrite (commit c01984b), stored in ``tests/data/ptv3_reference.npz``.

    .venv/bin/python tests/test_throughput.py --record   # only ever run on the old implementation

``cases()`` rebuilds every case from the stored inputs; ``tests/test_throughput.py`` compares the current code
against the stored outputs.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
REF = Path(__file__).resolve().parent / "data" / "ptv3_reference.npz"


def _scene_inputs(seed: int, b: int, n_r: int, n_s: int, n_g: int, granular: bool) -> dict:
    """Task-like layout (robot arm + gripper above the table, rope or sand bed), as bench/model.py."""
    g = torch.Generator().manual_seed(seed)
    out = {k: [] for k in ("robot_hist", "scene_hist", "goal")}
    for _ in range(b):
        n_arm = int(0.6 * n_r)
        tcp = torch.tensor([0.5, 0.0, 0.12]) + (torch.rand(3, generator=g) - 0.5) * 0.1
        knots = torch.stack([torch.tensor([0.0, 0.0, 0.05]), torch.tensor([0.0, 0.0, 0.6]),
                             torch.tensor([0.3, 0.0, 0.65]), tcp + torch.tensor([0, 0, 0.1])])
        u = torch.rand(n_arm, generator=g) * 3
        i = u.floor().long().clamp(max=2)
        arm = knots[i] + (u - i)[:, None] * (knots[i + 1] - knots[i]) + (torch.rand(n_arm, 3, generator=g) - 0.5) * 0.08
        grip = tcp + (torch.rand(n_r - n_arm, 3, generator=g) - 0.5) * torch.tensor([0.02, 0.09, 0.1])
        robot = torch.cat([arm, grip])
        if granular:
            lo, hi = torch.tensor([0.35, -0.15, 0.0]), torch.tensor([0.65, 0.15, 0.04])
            scene = lo + torch.rand(n_s, 3, generator=g) * (hi - lo)
            goal = lo + torch.rand(n_g, 3, generator=g) * (hi - lo)
        else:
            s = torch.linspace(-0.3, 0.3, n_s) + torch.rand(1, generator=g) * 0.02
            scene = torch.stack([0.5 + 0.1 * torch.sin(3 * s), s, torch.full_like(s, 0.01)], 1)
            gs = torch.linspace(-0.3, 0.3, n_g)
            goal = torch.stack([0.45 + 0.1 * torch.cos(4 * gs), gs, torch.full_like(gs, 0.01)], 1)
        v = (torch.rand(3, generator=g) - 0.5) * 0.02
        dv = (torch.rand(n_s, 3, generator=g) - 0.5) * 0.01
        out["robot_hist"].append(torch.stack([robot - v, robot]))
        out["scene_hist"].append(torch.stack([scene - dv, scene]))
        out["goal"].append(goal)
    return {k: torch.stack(v) for k, v in out.items()}


def make_inputs() -> dict[str, np.ndarray]:
    """All stored inputs (float32 / bool numpy arrays)."""
    d = {}
    rope = _scene_inputs(11, 3, 256, 80, 80, granular=False)
    sv = torch.ones(3, 80, dtype=torch.bool)
    sv[1, 50:] = False  # variable cloud sizes inside the batch
    gv = torch.ones(3, 80, dtype=torch.bool)
    gv[2, ::3] = False
    for k, v in rope.items():
        d[f"rope_{k}"] = v.numpy()
    d["rope_scene_valid"], d["rope_goal_valid"] = sv.numpy(), gv.numpy()
    gran = _scene_inputs(12, 2, 256, 600, 500, granular=True)
    for k, v in gran.items():
        d[f"gran_{k}"] = v.numpy()
    return d


def backbone_case(preset: str, inputs: dict, prefix: str, seed: int):
    """A PTv3 backbone of ``preset`` (seeded init) in TRAIN mode (order shuffles, drop path) on the level-0
    Point DefWAM builds from these inputs; returns (output features, loss, {param name: grad})."""
    from defwam.model import PTv3, preset_config
    from defwam.model.point import Point

    rh = torch.as_tensor(inputs[f"{prefix}_robot_hist"])
    sh = torch.as_tensor(inputs[f"{prefix}_scene_hist"])
    goal = torch.as_tensor(inputs[f"{prefix}_goal"])
    b = rh.shape[0]
    pts = torch.cat([rh[:, 0], rh[:, 1], sh[:, 0], sh[:, 1], goal], dim=1)
    t = pts.shape[1]
    coord = pts.reshape(-1, 3)
    bidx = torch.arange(b).repeat_interleave(t)
    feat = (coord - torch.tensor([0.5, 0.0, 0.2])) / 0.3
    tie = torch.argsort(coord[:, 2], stable=True)
    for key in (coord[:, 1], coord[:, 0]):
        tie = tie[torch.argsort(key[tie], stable=True)]
    torch.manual_seed(seed)
    net = PTv3(preset_config(preset, drop_path=0.2)).train()
    point = Point.build(coord, bidx, b, feat, 0.01, depth=10, orders=net.cfg.orders, tiebreak=tie, shuffle_orders=True)
    out = net(point).feat
    w = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed + 1))
    loss = (out * w).sum() / out.shape[0]
    loss.backward()
    grads = {n: p.grad.detach().clone() for n, p in net.named_parameters() if p.grad is not None}
    return out.detach(), loss.detach(), grads


def checkpoint_case(name: str, inputs: dict, prefix: str, masks: bool):
    from defwam.model import load_checkpoint

    # the rope model these numbers were frozen from, kept as it was when static/checkpoints/rope moved on
    path = ROOT / "tests" / "data" / "pinned" / "rope-2026-12-13" if name == "rope" else ROOT / "static" / "checkpoints" / name
    model, _ = load_checkpoint(path)
    kw = {}
    if masks:
        kw = dict(scene_valid=inputs[f"{prefix}_scene_valid"], goal_valid=inputs[f"{prefix}_goal_valid"])
    rf, sf = model.predict(inputs[f"{prefix}_robot_hist"], inputs[f"{prefix}_scene_hist"], inputs[f"{prefix}_goal"], **kw)
    return rf, sf


def record() -> None:
    torch.set_num_threads(1)
    d = make_inputs()
    rf, sf = checkpoint_case("rope", d, "rope", masks=True)
    d["ckpt_rope_robot_flow"], d["ckpt_rope_scene_flow"] = rf.numpy(), sf.numpy()
    # granular checkpoint on granular-scale inputs (scaled down to keep the file small)
    rf, sf = checkpoint_case("granular", d, "gran", masks=False)
    d["ckpt_gran_robot_flow"], d["ckpt_gran_scene_flow"] = rf.numpy(), sf.numpy()
    for preset, prefix, seed in (("tiny", "rope", 3), ("small", "rope", 4), ("tiny", "gran", 5)):
        out, loss, grads = backbone_case(preset, d, prefix, seed)
        tag = f"bb_{preset}_{prefix}"
        d[f"{tag}_out"] = out[::3].numpy()  # every 3rd point (file size)
        d[f"{tag}_loss"] = loss.numpy()
        d[f"{tag}_gradnames"] = np.array(sorted(grads))
        d[f"{tag}_gradnorms"] = np.array([float(grads[k].norm()) for k in sorted(grads)], dtype=np.float64)
        # one full gradient per case: the first xCPE conv weight (sparse-conv backward)
        key = next(k for k in sorted(grads) if k.endswith("cpe_conv.weight"))
        d[f"{tag}_grad_cpe"] = grads[key].numpy()
        d[f"{tag}_grad_cpe_name"] = np.array(key)
    REF.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(REF, **d)
    print(f"wrote {REF} ({REF.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    if "--record" in sys.argv:
        record()
    else:
        print(__doc__)


# ---------------------------------------------------------------------- tests (current code vs the frozen outputs)
import pytest  # noqa: E402


@pytest.fixture(scope="module")
def ref():
    torch.set_num_threads(1)
    return dict(np.load(REF))


@pytest.mark.parametrize("name,prefix,masks", [("rope", "rope", True), ("granular", "gran", False)])
def test_shipped_checkpoint_predictions_unchanged(ref, name, prefix, masks):
    rf, sf = checkpoint_case(name, ref, prefix, masks)
    tag = "ckpt_rope" if prefix == "rope" else "ckpt_gran"
    np.testing.assert_allclose(rf.numpy(), ref[f"{tag}_robot_flow"], rtol=1e-4, atol=2e-6)
    np.testing.assert_allclose(sf.numpy(), ref[f"{tag}_scene_flow"], rtol=1e-4, atol=2e-6)


@pytest.mark.parametrize("preset,prefix,seed", [("tiny", "rope", 3), ("small", "rope", 4), ("tiny", "gran", 5)])
def test_backbone_train_forward_backward_unchanged(ref, preset, prefix, seed):
    """Train mode (order shuffles, drop path drawn from the global RNG in the same sequence): same features,
    same loss and the same gradient of every parameter as the implementation before the rewrite."""
    out, loss, grads = backbone_case(preset, ref, prefix, seed)
    tag = f"bb_{preset}_{prefix}"
    np.testing.assert_allclose(out[::3].numpy(), ref[f"{tag}_out"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(float(loss), float(ref[f"{tag}_loss"]), rtol=1e-4, atol=1e-7)
    names = [str(n) for n in ref[f"{tag}_gradnames"]]
    assert sorted(grads) == names
    np.testing.assert_allclose([float(grads[k].norm()) for k in names], ref[f"{tag}_gradnorms"], rtol=2e-3, atol=1e-7)
    key = str(ref[f"{tag}_grad_cpe_name"])
    g = grads[key].numpy()
    np.testing.assert_allclose(g, ref[f"{tag}_grad_cpe"], rtol=2e-3, atol=2e-5 * float(np.abs(g).max()))


@pytest.mark.parametrize("prefix,seed", [("rope", 3), ("gran", 5)])
def test_backbone_unchanged_on_the_cuda_code_path(ref, monkeypatch, prefix, seed):
    """The kernels CUDA runs (fused dense conv, transposed-table gathers), exercised on the CPU."""
    import defwam.model.gather as G
    import defwam.model.sparse_conv as S

    monkeypatch.setattr(G, "FORCE_TABLES", True)
    monkeypatch.setattr(S, "DEFAULT_MODE", "dense")
    test_backbone_train_forward_backward_unchanged(ref, "tiny", prefix, seed)


# ---------------------------------------------------------------------- the new kernels against plain autograd
@pytest.fixture(params=[False, True], ids=["cpu-index-add", "tables"])
def table_path(request, monkeypatch):
    """Run a test with the CPU kernels (index_add_) and with the transposed-table kernels that CUDA uses."""
    import defwam.model.gather as G

    monkeypatch.setattr(G, "FORCE_TABLES", request.param)
    return request.param


def test_inverse_table_and_gather_backward_equal_autograd(table_path):
    from defwam.model.gather import gather_rows, inverse_table, segment_sum

    g = torch.Generator().manual_seed(0)
    idx = torch.randint(0, 7, (40,), generator=g)
    back = inverse_table(idx, 9)  # rows 7, 8 never read
    assert back.shape == (9, int(torch.bincount(idx).max()))
    for r in range(9):
        listed = [int(j) for j in back[r] if j < 40]
        assert listed == [j for j in range(40) if int(idx[j]) == r]
    x = torch.randn(9, 5, dtype=torch.double, requires_grad=True)
    w = torch.randn(40, 5, dtype=torch.double)
    (gx,) = torch.autograd.grad((gather_rows(x, idx, back) * w).sum(), x)
    (rx,) = torch.autograd.grad((x[idx] * w).sum(), x)
    torch.testing.assert_close(gx, rx, rtol=0, atol=1e-12)
    # segment sums: y[v] = sum of the rows of x in segment v, backward dx = dy[seg]
    seg = torch.randint(0, 6, (40,), generator=g)
    members = inverse_table(seg, 6)
    xs = torch.randn(40, 3, dtype=torch.double, requires_grad=True)
    y = segment_sum(xs, members, seg)
    ref = torch.zeros(6, 3, dtype=torch.double).index_add(0, seg, xs)
    torch.testing.assert_close(y, ref)
    assert torch.autograd.gradcheck(lambda t: segment_sum(t, members, seg), (xs,))
    # a bounded multiplicity drops only the overflow entries
    capped = inverse_table(torch.tensor([0, 0, 0, 1]), 2, max_count=2)
    assert capped.tolist() == [[0, 1], [3, 4]]


@pytest.mark.parametrize("shared_voxels", [False, True])
@pytest.mark.parametrize("mode", ["dense", "pairs"])
def test_sparse_conv_kernels_gradcheck(mode, shared_voxels, table_path):
    """Both conv kernels (fused dense with the flipped-weight backward; per-offset pairs) pass gradcheck and
    match plain-autograd gathers, with one and with several points per voxel."""
    from defwam.model.sparse_conv import build_rulebook, submanifold_conv

    g = torch.Generator().manual_seed(1)
    n = 150
    grid = torch.randint(0, 5, (n, 3), generator=g)
    batch = torch.sort(torch.randint(0, 2, (n,), generator=g)).values
    if not shared_voxels:  # keep the first point of every voxel
        key = batch * 1000 + grid[:, 0] * 100 + grid[:, 1] * 10 + grid[:, 2]
        _, inv = torch.unique(key, return_inverse=True)
        first = torch.full((int(inv.max()) + 1,), n).scatter_reduce(0, inv, torch.arange(n), "amin")
        keep = torch.sort(first).values
        grid, batch, n = grid[keep], batch[keep], keep.shape[0]
    rb = build_rulebook(grid, batch, 3)
    assert rb.unique == (not shared_voxels)
    x = torch.randn(n, 3, dtype=torch.double, generator=g, requires_grad=True)
    w = torch.randn(27, 3, 2, dtype=torch.double, generator=g, requires_grad=True)
    b = torch.randn(2, dtype=torch.double, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, w, b: submanifold_conv(x, rb, w, b, mode), (x, w, b))
    # plain autograd reference (the implementation before issue 12)
    if rb.unique:
        ref = torch.addmm(b, torch.cat([x, x.new_zeros(1, 3)])[rb.neighbors].reshape(n, -1), w.reshape(-1, 2))
    else:
        v = rb.num_voxels
        vox = x.new_zeros(v, 3).index_add(0, rb.voxel_of_point, x) / rb.voxel_count.double()[:, None]
        vox = torch.cat([vox, vox.new_zeros(1, 3)])
        ref = (vox[rb.neighbors].reshape(v, -1) @ w.reshape(-1, 2) + b)[rb.voxel_of_point]
    torch.testing.assert_close(submanifold_conv(x, rb, w, b, mode), ref, rtol=1e-10, atol=1e-10)


def test_attention_backward_equals_plain_autograd_with_masked_patches(table_path):
    """Clouds longer and shorter than K (repeated last patch and masked filler slots): the gather-based
    backward equals autograd through plain indexing."""
    from defwam.model.attention import SerializedAttention, build_patches
    from defwam.model.point import Point

    g = torch.Generator().manual_seed(2)
    sizes = [150, 40, 64]
    coord = torch.cat([torch.rand(s, 3, generator=g) * 0.3 for s in sizes])
    batch = torch.cat([torch.full((s,), i) for i, s in enumerate(sizes)])
    point = Point.build(coord, batch, 3, torch.zeros(coord.shape[0], 1), grid_size=0.01, depth=6)
    attn = SerializedAttention(8, 2, 64).double()
    feat = torch.randn(coord.shape[0], 8, dtype=torch.double, generator=g, requires_grad=True)
    wout = torch.randn(coord.shape[0], 8, dtype=torch.double, generator=g)
    for oi in (0, 3):
        (got,) = torch.autograd.grad((attn(feat, point, oi) * wout).sum(), feat)
        part = build_patches(point.offset, 64)
        slot_pts = point.order[oi][part.position]
        pt_slot = part.slot_of_position[point.inverse[oi]]
        p, k = slot_pts.shape
        qkv = attn.qkv(feat)[slot_pts.reshape(-1)].view(p, k, 3, 2, 4).permute(2, 0, 3, 1, 4)
        mask = None if part.key_mask is None else part.key_mask[:, None, None, :]
        o = torch.nn.functional.scaled_dot_product_attention(*qkv.unbind(0), attn_mask=mask)
        ref_out = attn.proj(o.transpose(1, 2).reshape(p * k, 8)[pt_slot])
        (ref,) = torch.autograd.grad((ref_out * wout).sum(), feat)
        torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-11)
