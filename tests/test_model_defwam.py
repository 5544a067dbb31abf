"""DefWAM on the pure-PyTorch PTv3: equivariance, masks and batching, loss (Eq. 2), DefWAM-grip, checkpoints."""

from __future__ import annotations

import json
import math
import pickle

import pytest
import torch

from defwam.model import DefWAM, DefWAMConfig, PTv3Config, load_checkpoint, save_checkpoint
from defwam.model.checkpoint import optimizer_state_from_tensors, optimizer_state_to_tensors


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def rope_samples(n: int, horizon: int = 4, n_r: int = 24, n_s: int = 40, n_g: int = 40, seed: int = 0) -> list[dict]:
    """Physics-free but meaningful samples: a rigid gripper-like box translating along a line in the workspace,
    dragging the rope points within 6 cm of it (the rest of the rope lies still); the goal is the rope after the
    drag continues. Flows are the exact P_{t+h} - P_t."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        grip0 = torch.tensor([0.45, 0.0, 0.04]) + (torch.rand(3, generator=g) - 0.5) * torch.tensor([0.1, 0.2, 0.02])
        box = (torch.rand(n_r, 3, generator=g) - 0.5) * torch.tensor([0.02, 0.06, 0.04])
        v = (torch.rand(3, generator=g) - 0.5) * torch.tensor([0.04, 0.04, 0.01])  # metres per step
        s = torch.linspace(-0.15, 0.15, n_s)
        ang = float(torch.rand(1, generator=g)) * math.pi
        rope0 = torch.stack([0.5 + s * math.cos(ang), s * math.sin(ang), torch.full((n_s,), 0.01)], 1)
        att = ((rope0[:, :2] - grip0[:2]).norm(dim=1) < 0.06).float()[:, None]
        ts = torch.arange(-1, horizon + 1).float()  # frames t-1 .. t+H
        robot = grip0 + box[None] + ts[:, None, None] * v
        scene = rope0[None] + att[None] * (ts[:, None, None] + 1) * v
        goal = (rope0 + att * (horizon + 8) * v)[torch.randperm(n_s, generator=g)[:n_g]]
        out.append({"robot_hist": robot[:2].clone(), "scene_hist": scene[:2].clone(), "goal": goal,
                    "robot_flow": (robot[2:] - robot[1:2]).clone(), "scene_flow": (scene[2:] - scene[1:2]).clone()})
    return out


def collate(samples):
    return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}


def tiny_model(seed=0, **kw) -> DefWAM:
    torch.manual_seed(seed)
    m = DefWAM(DefWAMConfig(preset="tiny", horizon=4, **kw))
    with torch.no_grad():  # outputs of order flow_scale, so tolerances are meaningful
        m.head[-1].weight.normal_(0, 0.3)
    return m.eval()


def test_forward_shapes_units_and_predict():
    m = tiny_model()
    b = collate(rope_samples(2))
    rf, sf = m(b)
    assert rf.shape == (2, 4, 24, 3) and sf.shape == (2, 4, 40, 3) and rf.dtype == torch.float32
    assert bool(torch.isfinite(rf).all()) and 0 < float(rf.abs().mean()) < 1.0
    m.train()
    rf2, sf2 = m.predict(b["robot_hist"].numpy(), b["scene_hist"], b["goal"])  # numpy accepted
    assert m.training and not rf2.requires_grad
    torch.testing.assert_close(rf2, rf)
    torch.testing.assert_close(sf2, sf)


def test_invalid_inputs_are_rejected():
    m = tiny_model()
    b = collate(rope_samples(1))
    bad = dict(b, robot_hist=b["robot_hist"].clone())
    bad["robot_hist"][0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="robot_hist contains NaN"):
        m(bad)
    with pytest.raises(ValueError, match="scene_hist"):
        m(dict(b, scene_hist=b["scene_hist"][:, :1]))
    with pytest.raises(ValueError, match="goal_valid"):
        m(dict(b, goal_valid=torch.ones(1, 3, dtype=torch.bool)))
    far = dict(b, goal=b["goal"] + 100.0)  # a cloud spanning 100 m cannot be serialized at 1 cm / depth 10
    with pytest.raises(ValueError, match="grid_size"):
        m(far)


@pytest.mark.parametrize("velocity_feature,coord_fourier,contact,change", [(False, 0, False, False), (True, 0, False, False),
                                                                          (False, 4, False, False), (False, 4, True, False),
                                                                          (False, 4, True, True)])
def test_permuting_points_permutes_outputs(velocity_feature, coord_fourier, contact, change):
    m = tiny_model(velocity_feature=velocity_feature, coord_fourier=coord_fourier, contact_features=contact,
                   change_features=change)
    b = collate(rope_samples(2, seed=3))
    pr, ps, pg = torch.randperm(24), torch.randperm(40), torch.randperm(40)
    bp = {"robot_hist": b["robot_hist"][:, :, pr], "scene_hist": b["scene_hist"][:, :, ps], "goal": b["goal"][:, pg]}
    rf, sf = m(b)
    rfp, sfp = m(bp)
    torch.testing.assert_close(rfp, rf[:, :, pr], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(sfp, sf[:, :, ps], rtol=1e-4, atol=1e-6)
    # and the model is not trivially invariant: outputs differ between points
    assert float(rf.std(dim=2).mean()) > 1e-4


def test_masks_and_variable_size_batch_equal_separate_runs():
    m = tiny_model()
    a, c = rope_samples(2, seed=5)
    ref_a = m(collate([a]))
    ref_c = m(collate([c]))
    # pad sample a to 60 scene / 55 goal points with junk (far away, NaN-free) marked invalid; c keeps more points
    pad_s = torch.full((2, 20, 3), 3.0)
    big = rope_samples(1, n_s=60, n_g=55, seed=9)[0]
    a_pad = dict(a, scene_hist=torch.cat([a["scene_hist"], pad_s], 1), goal=torch.cat([a["goal"], torch.full((15, 3), -2.0)]))
    batch = {"robot_hist": torch.stack([a["robot_hist"], big["robot_hist"]]),
             "scene_hist": torch.stack([a_pad["scene_hist"], big["scene_hist"]]),
             "goal": torch.stack([a_pad["goal"], big["goal"]]),
             "scene_valid": torch.tensor([[True] * 40 + [False] * 20, [True] * 60]),
             "goal_valid": torch.tensor([[True] * 40 + [False] * 15, [True] * 55])}
    rf, sf = m(batch)
    torch.testing.assert_close(rf[:1], ref_a[0], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(sf[:1, :, :40], ref_a[1], rtol=1e-4, atol=1e-6)
    assert float(sf[0, :, 40:].abs().max()) == 0.0  # invalid points get zero flow
    ref_big = m(collate([big]))
    torch.testing.assert_close(rf[1:], ref_big[0], rtol=1e-4, atol=1e-6)
    # a different batch companion (c instead of big) leaves a's outputs unchanged too
    rf2, _ = m(collate([a, c]))
    torch.testing.assert_close(rf2[:1], ref_a[0], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(rf2[1:], ref_c[0], rtol=1e-4, atol=1e-6)


def test_type_and_frame_embeddings_matter():
    m = tiny_model()
    b = collate(rope_samples(1, seed=2))
    rf, sf = m(b)
    swapped = dict(b, robot_hist=b["robot_hist"].flip(1))  # swap frames t-1 and t of the robot
    rf2, _ = m(swapped)
    assert float((rf2 - rf).abs().max()) > 1e-4


@pytest.mark.parametrize("delta", [1.0, 0.2])
def test_loss_is_eq2_huber_over_robot_and_scene_points(delta):
    m = tiny_model(flow_scale=0.05, huber_delta=delta)
    b = collate(rope_samples(2, seed=4))
    b["scene_valid"] = torch.rand(2, 40, generator=torch.Generator().manual_seed(0)) > 0.3
    loss, parts = m.loss(b)
    rf, sf = m(b)
    # Huber / delta = smooth L1 with beta = delta (identical to the plain Huber loss at delta 1)
    hub = lambda p, g: torch.nn.functional.smooth_l1_loss(p / 0.05, g / 0.05, reduction="none", beta=delta).sum(dim=(1, 3))  # noqa: E731
    er = hub(rf, b["robot_flow"])
    es = hub(sf, b["scene_flow"])[b["scene_valid"]]
    expected = (er.sum() + es.sum()) / (er.numel() + es.numel())
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-7)
    assert parts["loss_robot"] == pytest.approx(float(er.mean()), rel=1e-5)
    assert parts["loss_scene"] == pytest.approx(float(es.mean()), rel=1e-5)


def test_robot_only_loss_drops_scene_terms():
    b = collate(rope_samples(2, seed=6))
    b2 = dict(b, scene_flow=b["scene_flow"] + torch.randn_like(b["scene_flow"]))

    def loss_and_grad(model, batch):
        model.zero_grad()
        loss, _ = model.loss(batch)
        loss.backward()
        return float(loss), torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])

    grip = tiny_model(robot_only_loss=True)
    l1, g1 = loss_and_grad(grip, b)
    l2, g2 = loss_and_grad(grip, b2)
    assert l1 == l2 and torch.equal(g1, g2)
    full = tiny_model(robot_only_loss=False)
    l3, g3 = loss_and_grad(full, b)
    l4, g4 = loss_and_grad(full, b2)
    assert l4 > l3 * 1.5 and not torch.allclose(g3, g4)


def test_config_validation_names_field():
    with pytest.raises(ValueError, match="preset"):
        DefWAMConfig(preset="huge")
    with pytest.raises(ValueError, match="flow_scale"):
        DefWAMConfig(flow_scale=0.0)
    with pytest.raises(ValueError, match="horizon"):
        DefWAMConfig(horizon=0)
    with pytest.raises(ValueError, match="enc_heads"):
        PTv3Config(enc_channels=(16, 32), enc_depths=(1, 1), enc_heads=(1, 2, 3), patch_size=(8,), dec_channels=(16,),
                   dec_depths=(1,), dec_heads=(1,))
    cfg = DefWAMConfig(preset="tiny", horizon=3, patch_size=32, backbone_overrides={"enc_depths": [1, 2, 1]})
    back = DefWAMConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and back.backbone().enc_depths == (1, 2, 1) and back.backbone().patch_size == (32, 32, 32)


def test_checkpoint_roundtrip_and_optimizer_state(tmp_path):
    m = tiny_model(seed=3)
    m.train()
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    b = collate(rope_samples(2, seed=1))
    loss, _ = m.loss(b)
    loss.backward()
    opt.step()
    m.eval()
    path = save_checkpoint(tmp_path / "ck", m, extra={"step": 1, "note": "x"}, optimizer=opt)
    m2, info = load_checkpoint(path, "cpu")
    assert info["step"] == 1 and info["model_config"] == m.cfg.to_dict() and "code_version" in info
    assert not m2.training
    for x, y in zip(m(b), m2(b)):
        assert torch.equal(x, y)
    # optimizer state survives the safetensors + JSON split
    t, meta = optimizer_state_to_tensors(opt.state_dict())
    opt2 = torch.optim.AdamW(m2.parameters(), lr=1e-3)
    opt2.load_state_dict(optimizer_state_from_tensors(t, json.loads(json.dumps(meta))))
    for s1, s2 in zip(opt.state.values(), opt2.state.values()):
        assert torch.equal(s1["exp_avg"], s2["exp_avg"]) and torch.equal(s1["exp_avg_sq"], s2["exp_avg_sq"])


class _Boom:
    def __reduce__(self):  # unpickling this would create a marker file
        return (open, ("/tmp/defwam_unpickled_marker", "w"))


def test_loading_never_unpickles(tmp_path):
    import os

    marker = "/tmp/defwam_unpickled_marker"
    if os.path.exists(marker):
        os.remove(marker)
    m = tiny_model()
    path = save_checkpoint(tmp_path / "ck", m)
    (path / "model.safetensors").write_bytes(pickle.dumps({"w": _Boom()}))
    with pytest.raises(Exception):
        load_checkpoint(path)
    assert not os.path.exists(marker)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "nothing")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    m = tiny_model()
    b = collate(rope_samples(2))
    rf, sf = m(b)
    mc = m.to("cuda")
    rfc, sfc = mc({k: v.cuda() for k, v in b.items()})
    torch.testing.assert_close(rfc.cpu(), rf, rtol=1e-3, atol=1e-4)
    torch.testing.assert_close(sfc.cpu(), sf, rtol=1e-3, atol=1e-4)


def test_every_parameter_gets_a_finite_gradient_and_eval_is_deterministic():
    m = tiny_model()
    m.train()
    b = collate(rope_samples(2, seed=7))
    loss, _ = m.loss(b)
    loss.backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name
    assert any(float(p.grad.abs().sum()) > 0 for n, p in m.named_parameters() if n.startswith("type_embedding"))
    m.eval()
    r1, _ = m(b)
    r2, _ = m(b)
    assert torch.equal(r1, r2)


def test_coord_fourier_features_values_resolution_and_checkpoint(tmp_path):
    from defwam.model.defwam import fourier_features

    x = torch.tensor([[0.16, 0.0, 0.04], [0.16, 0.0, 0.045]])
    f = fourier_features(x, 3, 0.64)  # wavelengths 64, 32, 16 cm; layout [sin(3 axes x 3 bands), cos(...)]
    assert f.shape == (2, 18)
    ang = 2 * math.pi * torch.tensor([0.16, 0.0, 0.04])[:, None] / torch.tensor([0.64, 0.32, 0.16])
    torch.testing.assert_close(f[0], torch.cat([torch.sin(ang).reshape(-1), torch.cos(ang).reshape(-1)]))
    # 5 mm in z moves the finest band by 0.2 rad: 6x more than the raw normalised coordinate (0.005 / 0.3)
    assert float((f[1] - f[0]).abs().max()) > 0.1
    with pytest.raises(ValueError, match="coord_fourier"):
        DefWAMConfig(preset="tiny", coord_fourier=-1)
    m = tiny_model(coord_fourier=4)
    assert m.cfg.backbone().in_channels == 3 + 24
    b = collate(rope_samples(2, seed=4))
    path = save_checkpoint(tmp_path / "ck", m)
    m2, _ = load_checkpoint(path)
    assert m2.cfg.coord_fourier == 4
    torch.testing.assert_close(m2.eval()(b)[0], m(b)[0])


def test_contact_features_are_nearest_offsets_of_valid_points_and_checkpoint(tmp_path):
    from defwam.model.defwam import nearest_offsets, squash_offsets

    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(3, 7, 3, generator=g), torch.rand(3, 11, 3, generator=g)
    valid = torch.rand(3, 11, generator=g) > 0.4
    valid[2] = False  # a cloud without valid partners gets zeros
    for chunk in (1 << 24, 20):  # one distance matrix, and one sample at a time
        off = nearest_offsets(a, b, valid, max_elems=chunk)
        for i in range(2):
            cand = b[i][valid[i]]
            j = torch.cdist(a[i], cand).argmin(dim=1)
            torch.testing.assert_close(off[i], cand[j] - a[i])
        assert float(off[2].abs().max()) == 0.0
    o = torch.tensor([[0.0, 0.0, -0.005], [0.0, 0.0, -0.01], [3.0, 0.0, 0.0]])
    sq = squash_offsets(o, 0.05)
    # near contact ~linear: 5 mm and 10 mm stay 2x apart (20x the raw normalised coordinate's 0.005 / 0.3)
    assert 1.9 < float(sq[1, 2] / sq[0, 2]) < 2.0 and abs(float(sq[0, 2]) + 0.0995) < 1e-3
    assert abs(float(sq[2].norm()) - 1.0) < 1e-3  # far away: unit length
    m = tiny_model(contact_features=True, coord_fourier=2)
    assert m.cfg.backbone().in_channels == 3 + 6 + 12
    bt = collate(rope_samples(2, seed=4))
    feats = m._contact(bt["robot_hist"], bt["scene_hist"], bt["goal"], torch.ones(2, 40, dtype=torch.bool),
                       torch.ones(2, 40, dtype=torch.bool))
    assert feats.shape == (2, 2 * 24 + 2 * 40 + 40, 6)
    # robot at t: offset to the nearest scene point at t; goal tokens: offset to the scene at t, no goal part
    torch.testing.assert_close(feats[:, 24:48, :3], squash_offsets(nearest_offsets(bt["robot_hist"][:, 1], bt["scene_hist"][:, 1]), 0.05))
    torch.testing.assert_close(feats[:, -40:, :3], squash_offsets(nearest_offsets(bt["goal"], bt["scene_hist"][:, 1]), 0.05))
    assert float(feats[:, -40:, 3:].abs().max()) == 0.0
    # lowering the gripper by 5 mm toward the rope changes the model's output (the feature reaches it)
    low = dict(bt, robot_hist=bt["robot_hist"] - torch.tensor([0.0, 0.0, 0.005]))
    m.eval()
    assert float((m(low)[0] - m(bt)[0]).abs().max()) > 0
    path = save_checkpoint(tmp_path / "ck", m)
    m2, _ = load_checkpoint(path)
    assert m2.cfg.contact_features and m2.cfg.contact_scale == 0.05
    torch.testing.assert_close(m2.eval()(bt)[0], m(bt)[0])
    with pytest.raises(ValueError, match="contact_scale"):
        DefWAMConfig(preset="tiny", contact_scale=0.0)



def test_change_features_point_at_what_differs_from_the_goal_and_where_it_must_go():
    m = tiny_model(change_features=True)
    n = 40
    line = torch.stack([torch.linspace(0.3, 0.7, n), torch.zeros(n), torch.full((n,), 0.01)], dim=1)
    goal = line.clone()
    goal[:5, 1] += 0.12  # the first five beads are to be dragged 12 cm sideways
    robot = torch.tensor([[0.5, 0.2, 0.25]]).expand(24, 3)
    pts = torch.cat([robot, line, goal])[None]
    feat = m._change(pts, torch.stack([line, line])[None], goal[None], torch.ones(1, n, dtype=torch.bool),
                     torch.ones(1, n, dtype=torch.bool))
    s = m.cfg.change_scale

    def unsquash(o):  # o = v / sqrt(s^2 + |v|^2)  ->  v
        return o * s / torch.sqrt((1 - (o * o).sum(-1, keepdim=True)).clamp(min=1e-12))

    c_s = unsquash(feat[0, 0, :3]) + robot[0]
    c_g = unsquash(feat[0, 0, 3:]) + robot[0]
    # what has to move: inside the dragged segment (weighted toward its far end, whose nearest goal point is farthest)
    assert 0.299 <= float(c_s[0]) <= float(line[4, 0]) + 1e-3 and abs(float(c_s[1])) < 1e-3, c_s
    # where to: among the segment's goal positions, 12 cm to the side
    assert 0.299 <= float(c_g[0]) <= float(goal[4, 0]) + 1e-3 and abs(float(c_g[1]) - 0.12) < 1e-3, c_g
    # the robot's offsets point there (not at the rope's middle, which is what a plain centroid would say)
    assert float(c_s[0]) < 0.35 and float(line[:, 0].mean()) == pytest.approx(0.5)
    same = m._change(pts, torch.stack([goal, goal])[None], goal[None], torch.ones(1, n, dtype=torch.bool),
                     torch.ones(1, n, dtype=torch.bool))
    assert torch.isfinite(same).all()  # scene == goal: plain centroids, no division by zero
    assert m.cfg.backbone().in_channels == tiny_model().cfg.backbone().in_channels + 6


@pytest.mark.parametrize("kw", [{}, {"head": "wta", "num_modes": 3, "global_context": True, "contact_features": True,
                                     "change_features": True, "coord_fourier": 2, "use_color": True}])
def test_history_tokens_one_sees_t_minus_1_only_as_velocity(kw, tmp_path, monkeypatch):
    """``history_tokens=1``: the backbone gets only frame-t robot / scene tokens + goal (fewer points), the t-1
    frame still changes the prediction (through the velocity feature), a t-1 frame equal to t is the same as a
    still history, every head / feature combination trains, and the checkpoint round-trips."""
    m = tiny_model(velocity_feature=True, history_tokens=1, **kw)
    b = collate(rope_samples(2, seed=3))
    b["scene_valid"] = torch.rand(2, 40, generator=torch.Generator().manual_seed(1)) > 0.2
    seen = []
    orig = type(m.backbone).forward
    monkeypatch.setattr(type(m.backbone), "forward", lambda self, point, extra=None: (seen.append(point.coord.shape[0]), orig(self, point, extra))[1])
    rf, sf = m(b)
    assert rf.shape == (2, 4, 24, 3) and sf.shape == (2, 4, 40, 3)
    assert seen[-1] == 2 * 24 + int(b["scene_valid"].sum()) + 2 * 40  # robot at t + valid scene at t + goal
    moved = dict(b, robot_hist=b["robot_hist"].clone())
    moved["robot_hist"][:, 0] += 0.01  # only the t-1 frame
    assert float((m(moved)[0] - rf).abs().max()) > 1e-5
    still = dict(b, robot_hist=b["robot_hist"][:, 1:].repeat(1, 2, 1, 1), scene_hist=b["scene_hist"][:, 1:].repeat(1, 2, 1, 1))
    m2 = tiny_model(velocity_feature=True, history_tokens=1, **kw)
    torch.testing.assert_close(m2(still)[0], m(still)[0])  # same seed, same model
    m.train()
    loss, parts = m.loss(dict(b, robot_flow=b["robot_flow"], scene_flow=b["scene_flow"]))
    loss.backward()
    assert torch.isfinite(loss) and all(p.grad is not None for p in m.backbone.parameters() if p.requires_grad)
    m.eval()
    save_checkpoint(tmp_path / "ck", m)
    m3, _ = load_checkpoint(tmp_path / "ck")
    assert m3.cfg.history_tokens == 1
    torch.testing.assert_close(m3(b)[0], m(b)[0])


def test_history_tokens_validation():
    with pytest.raises(ValueError, match="velocity_feature"):
        DefWAMConfig(history_tokens=1)
    with pytest.raises(ValueError, match="history_tokens"):
        DefWAMConfig(history_tokens=3, velocity_feature=True)
    assert DefWAMConfig().history_tokens == 2  # the paper's cloud stays the default
