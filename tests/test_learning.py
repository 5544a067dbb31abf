"""Issue 11 (make DefWAM learn): the multimodal head, goal relabelling, rest starts, history dropout, corrective
noise in play, and the policy's mode selection — each against the real model / simulator / dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from defwam.model.defwam import DefWAM, DefWAMConfig


def _toy_batch(b, rng, sign):
    """One fixed cloud; the robot flow target is +x or -x (per sample), growing linearly with h."""
    g = torch.Generator().manual_seed(0)
    rh = (torch.rand(1, 2, 16, 3, generator=g) * 0.1 + torch.tensor([0.45, -0.05, 0.05])).expand(b, -1, -1, -1)
    sh = (torch.rand(1, 2, 12, 3, generator=g) * 0.1 + torch.tensor([0.45, -0.05, 0.0])).expand(b, -1, -1, -1)
    goal = (torch.rand(1, 12, 3, generator=g) * 0.1 + torch.tensor([0.45, -0.05, 0.0])).expand(b, -1, -1)
    h = torch.arange(1, 5, dtype=torch.float32).view(1, 4, 1, 1)
    d = torch.as_tensor(sign, dtype=torch.float32).view(b, 1, 1, 1) * torch.tensor([0.02, 0.0, 0.0])
    return {"robot_hist": rh.contiguous(), "scene_hist": sh.contiguous(), "goal": goal.contiguous(),
            "robot_flow": (h * d).expand(b, 4, 16, 3).contiguous(), "scene_flow": torch.zeros(b, 4, 12, 3)}


@pytest.mark.parametrize("head", ["wta", "regression"])
def test_wta_head_keeps_both_modes_where_regression_averages(head):
    """Same input, two continuations (+x / -x, 8 cm at h = 4): the WTA head's hypotheses cover both within
    1 cm with ~50/50 mode probabilities; the regressor predicts something in between (>= 3 cm off both)."""
    torch.manual_seed(0)
    m = DefWAM(DefWAMConfig(preset="tiny", horizon=4, head=head, num_modes=2, drop_path=0.0, shuffle_orders=False))
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    for _ in range(120):
        sign = rng.choice([-1.0, 1.0], size=8)
        loss, parts = m.loss(_toy_batch(8, rng, sign))
        opt.zero_grad()
        loss.backward()
        opt.step()
    b = _toy_batch(1, rng, [1.0])
    m.eval()
    with torch.no_grad():
        out = m.forward_modes(b)
    end = out["robot_flow"][0, :, -1].mean(dim=1)[:, 0]  # (K,) x displacement at h = 4
    if head == "wta":
        assert out["robot_flow"].shape == (1, 2, 4, 16, 3) and out["mode_logits"].shape == (1, 2)
        assert sorted(end.tolist())[0] < -0.07 and sorted(end.tolist())[1] > 0.07, end
        p = torch.softmax(out["mode_logits"], dim=1)[0]
        assert 0.2 < float(p[0]) < 0.8, p
        # forward / predict return the most likely mode, or the one asked for
        r, _ = m.predict(b["robot_hist"], b["scene_hist"], b["goal"], mode=torch.tensor([1]))
        assert torch.allclose(r, out["robot_flow"][:, 1])
        assert {"loss_mode", "mode_acc"} <= set(parts)
    else:
        # between the modes, far from both (the averaged motion that makes the gripper hover between beads)
        assert out["mode_logits"] is None and abs(float(end[0])) < 0.05, end


def test_step_scaled_flow_and_robot_weight_change_the_loss_not_the_output_units():
    torch.manual_seed(0)
    base = DefWAM(DefWAMConfig(preset="tiny", horizon=4))
    scaled = DefWAM(DefWAMConfig(preset="tiny", horizon=4, step_scaled_flow=True, robot_loss_weight=4.0))
    scaled.load_state_dict(base.state_dict())
    assert torch.allclose(scaled.step_scale(), torch.tensor([0.0125, 0.025, 0.0375, 0.05]))
    b = _toy_batch(2, None, [1.0, -1.0])
    with torch.no_grad():
        r0, _ = base.predict(b["robot_hist"], b["scene_hist"], b["goal"])
        r1, _ = scaled.predict(b["robot_hist"], b["scene_hist"], b["goal"])
    # same weights: step h's output is scaled by h / H (metres out either way)
    assert torch.allclose(r1, r0 * (torch.arange(1, 5).view(1, 4, 1, 1) / 4), atol=1e-6)
    for bad in ({"head": "mdn"}, {"head": "wta", "num_modes": 1}, {"wta_epsilon": 1.0}, {"robot_loss_weight": -1}):
        with pytest.raises(ValueError):
            DefWAMConfig(preset="tiny", **bad)


@pytest.fixture(scope="module")
def rope_data(tmp_path_factory):
    from defwam.data.generate import DatagenConfig, generate

    root = tmp_path_factory.mktemp("learn") / "rope"
    generate(DatagenConfig(task="rope", episodes=2, steps=40, out=str(root), seed=3, batch=2), progress=False)
    return root


def test_rest_starts_history_dropout_and_goal_relabelling(rope_data):
    from defwam.data import PlayDataset, storage

    plain = PlayDataset(rope_data, "all", horizon=4)
    ds = PlayDataset(rope_data, "all", horizon=4, rest_start=True)
    assert len(ds) == len(plain) + 2 and 0 not in plain.index[:, 1]
    s0 = ds[0]
    assert int(s0["t"]) == 0 and torch.equal(s0["robot_hist"][0], s0["robot_hist"][1])
    assert torch.equal(s0["scene_hist"][0], s0["scene_hist"][1])
    g = storage.open_episode(rope_data, 0)
    rp = np.asarray(g["robot_points"][:])
    assert np.allclose(s0["robot_flow"].numpy(), rp[1:5] - rp[0], atol=1e-6)

    drop = PlayDataset(rope_data, "all", horizon=4, history_dropout=0.5)
    still = [torch.equal(drop[i]["robot_hist"][0], drop[i]["robot_hist"][1]) for i in range(len(drop))]
    moving = [not torch.equal(plain[i]["robot_hist"][0], plain[i]["robot_hist"][1]) for i in range(len(plain))]
    frac = np.mean([s for s, mv in zip(still, moving) if mv])
    assert 0.3 < frac < 0.7, frac
    # the flows are unchanged by history dropout (targets are from t)
    assert torch.equal(drop[5]["robot_flow"], plain[5]["robot_flow"])

    # the paper's relabelling (default): the final frame
    T = plain.num_frames(0)
    assert all(int(plain[i]["goal_frame"]) == T - 1 for i in range(0, len(plain), 7))
    # the uniform t + delta rule: goal = scene at that frame, delta in [H, T-1-t]
    uni = PlayDataset(rope_data, "all", horizon=4, goal_final_prob=0.0, goal_release_prob=0.0)
    sp = np.asarray(g["scene_points"][:])
    frames = []
    for i in range(len(uni)):
        s = uni[i]
        if int(s["episode"]) != 0:
            continue
        t, f = int(s["t"]), int(s["goal_frame"])
        assert min(t + 4, T - 1) <= f <= T - 1
        frames.append(f)
        assert np.allclose(np.sort(s["goal"].numpy(), axis=0), np.sort(sp[f], axis=0))
    assert len(set(frames)) > 5
    # "after the next release": the frame release_settle steps after the first open-after-closed command
    rel = PlayDataset(rope_data, "all", horizon=4, goal_final_prob=0.0, goal_release_prob=1.0, release_settle=3)
    ag = np.asarray(g["action_grasp"][:], bool)
    release = np.flatnonzero(ag[:-1] & ~ag[1:]) + 1
    assert release.size >= 1
    s = rel[1]
    assert int(s["goal_frame"]) == max(int(s["t"]) + 4, int(release[0]) + 3)


def test_corrective_noise_perturbs_the_executed_path_reproducibly(tmp_path):
    from defwam.data import storage
    from defwam.data.generate import DatagenConfig, generate

    def run(name, noise, seed=4, offset=0):
        root = tmp_path / name
        generate(DatagenConfig(task="rope", episodes=1, steps=30, out=str(root), seed=seed, action_noise=noise,
                               noise_seed_offset=offset), progress=False)
        return np.asarray(storage.open_episode(root, 0)["robot_points"][:])

    clean, noisy, again = run("a", 0.0), run("b", 0.01), run("c", 0.01)
    assert np.array_equal(noisy, again)
    # another noise stream: another noisy variant of the same episode (bench/learn.py --noise-variants)
    variant = run("d", 0.01, offset=1000)
    assert not np.array_equal(variant, noisy) and np.array_equal(variant[0], clean[0])
    assert 0.002 < np.linalg.norm(variant - clean, axis=-1).mean() < 0.03
    dev = np.linalg.norm(noisy - clean, axis=-1).mean(-1)
    assert dev[0] == 0 and 0.002 < dev[1:].mean() < 0.03, dev
    with pytest.raises(ValueError):
        DatagenConfig(task="rope", action_noise=0.5)


class _TwoModes:
    """A multimodal predictor: mode 0 moves the robot +y, mode 1 -y; the likelier mode alternates per call."""

    def __init__(self):
        self.cfg = type("C", (), {"modes": 2})()
        self.calls = 0

    def predict_modes(self, rh, sh, goal):
        self.calls += 1
        B, _, nr, _ = rh.shape
        h = torch.arange(1, 5, dtype=torch.float32).view(1, 1, 4, 1, 1)
        d = torch.tensor([[0.0, 0.01, 0.0], [0.0, -0.01, 0.0]]).view(1, 2, 1, 1, 3)
        rf = (h * d).expand(B, 2, 4, nr, 3).clone()
        lg = torch.tensor([[0.5, 0.0]] if self.calls % 2 else [[0.0, 0.5]]).expand(B, 2)  # p = 0.62 / 0.38
        return {"robot_flow": rf, "scene_flow": torch.zeros(B, 2, 4, sh.shape[2], 3), "mode_logits": lg}


@pytest.mark.parametrize("select", ["consistent", "likely"])
def test_policy_keeps_one_mode_across_replans(select):
    from defwam.policy.policy import DefWAMPolicy, PolicyConfig
    from defwam.robot import RobotConfig, RobotModel
    from defwam.sim.types import Observation

    robot = RobotModel(RobotConfig(kind="gripper"))
    q = robot.home_q[None]
    obs = Observation(robot_points=robot.fk_points(q).numpy(), scene_points=np.full((1, 8, 3), 0.5, np.float32),
                      visible=np.ones((1, 8), bool), obstacle_points=np.zeros((1, 0, 3), np.float32),
                      joints=q.numpy(), grasp=np.zeros(1, bool), held=np.zeros((1, 8), bool),
                      particle_vel=np.zeros((1, 8, 3), np.float32), t=0)
    pol = DefWAMPolicy(_TwoModes(), robot, PolicyConfig(execute_steps=1, mode_select=select))
    pol.reset(obs, obs.scene_points[0])
    modes = []
    for _ in range(4):
        _, info = pol.act(obs)
        modes.append(int(info["plan"]["mode"][0]))
    assert modes[0] == 0
    assert modes == ([0, 0, 0, 0] if select == "consistent" else [0, 1, 0, 1])


class _CriticModes(_TwoModes):
    """Mode 0 (p = 0.62) leaves the scene where it is; mode 1 (p = 0.38) carries it 3 cm along +y."""

    def predict_modes(self, rh, sh, goal):
        out = super().predict_modes(rh, sh, goal)
        B, S = sh.shape[0], sh.shape[2]
        out["mode_logits"] = torch.tensor([[0.5, 0.0]]).expand(B, 2)
        out["scene_flow"][:, 1] = torch.linspace(0.0075, 0.03, 4).view(1, 4, 1, 1) * torch.tensor([0.0, 1.0, 0.0])
        return out


@pytest.mark.parametrize("margin", [None, 0.005, 0.05])
def test_mode_switch_margin_lets_the_world_model_pick_the_mode_that_reaches_the_goal(margin):
    from defwam.policy.policy import DefWAMPolicy, PolicyConfig
    from defwam.robot import RobotConfig, RobotModel
    from defwam.sim.types import Observation

    robot = RobotModel(RobotConfig(kind="gripper"))
    q = robot.home_q[None]
    scene = np.random.default_rng(0).uniform([0.45, -0.05, 0.0], [0.55, 0.05, 0.02], (1, 8, 3)).astype(np.float32)
    obs = Observation(robot_points=robot.fk_points(q).numpy(), scene_points=scene,
                      visible=np.ones((1, 8), bool), obstacle_points=np.zeros((1, 0, 3), np.float32),
                      joints=q.numpy(), grasp=np.zeros(1, bool), held=np.zeros((1, 8), bool),
                      particle_vel=np.zeros((1, 8, 3), np.float32), t=0)
    pol = DefWAMPolicy(_CriticModes(), robot, PolicyConfig(execute_steps=1, mode_switch_margin=margin))
    pol.reset(obs, scene[0] + np.float32([0.0, 0.03, 0.0]))  # the goal: the scene moved 3 cm along +y
    _, info = pol.act(obs)
    plan = info["plan"]
    # None: the likelier mode; 5 mm: mode 1 is predicted ~3 cm closer to the goal, so it wins; 5 cm: too little
    assert int(plan["mode"][0]) == (1 if margin == 0.005 else 0)
    if margin is not None:
        pd = plan["mode_pred_distance"][0]
        assert pd[1] < 0.005 < 0.02 < pd[0], pd
    with pytest.raises(ValueError):
        PolicyConfig(mode_switch_margin=-0.01)


def test_finetune_mode_head_trains_only_the_classifier():
    """The classifier-only stage: every weight but ``mode_head``'s stays; the classifier learns which
    hypothesis wins (here: the sign of the motion, told apart by nothing but a shifted goal)."""
    from defwam.train import finetune_mode_head

    torch.manual_seed(0)
    m = DefWAM(DefWAMConfig(preset="tiny", horizon=4, head="wta", num_modes=2, drop_path=0.0, shuffle_orders=False,
                            global_context=True))
    rng = np.random.default_rng(0)
    items = []
    for sign in (-1.0, 1.0):
        b = _toy_batch(1, rng, [sign])
        b["goal"] = b["goal"] + torch.tensor([0.05 * sign, 0.0, 0.0])  # the goal says which way
        items.append({k: v[0] for k, v in b.items()})
    data = items * 8
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)  # hypotheses first: joint WTA training
    for _ in range(60):
        batch = {k: torch.stack([it[k] for it in data[:8]]) for k in data[0]}
        loss, _ = m.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    before = {k: v.clone() for k, v in m.state_dict().items()}
    out = finetune_mode_head(m, data, steps=60, batch_size=8, lr=1e-2, seed=0)
    after = m.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("mode_head.") for k in changed), changed
    assert out["mode_acc"] == 1.0 and not m.training
    assert all(p.requires_grad for p in m.parameters())  # restored
    with pytest.raises(ValueError):
        finetune_mode_head(DefWAM(DefWAMConfig(preset="tiny", horizon=4)), data, steps=1)


def test_overfit_one_episode_then_grasp_in_closed_loop(tmp_path):
    """The fast version of bench/learn.py's overfit check (~30-50 s): a tiny WTA DefWAM trained 300 steps on
    ONE rope play episode follows that episode in closed loop (the real simulator, IK, grasp extraction) from
    its exact start with its own final goal, and closes the gripper on the rope. Before issue 11's changes a
    model overfit on 8 episodes grasped 0/8 of its own training pairs."""
    from defwam.data import PlayDataset, goals_from_dataset, storage
    from defwam.data.generate import DatagenConfig, generate
    from defwam.model import DefWAMConfig
    from defwam.policy import DefWAMPolicy, PolicyConfig
    from defwam.rollout import RolloutConfig, run_rollouts
    from defwam.tasks import make_env
    from defwam.train import TrainConfig, train

    root = tmp_path / "data"
    generate(DatagenConfig(task="rope", episodes=1, steps=30, out=str(root), seed=0,
                           env_overrides={"robot_num_points": 96}), progress=False)
    ds = PlayDataset(root, "all", horizon=8, goal_final_prob=1.0, rest_start=True, history_dropout=0.2)
    cfg = TrainConfig(model=DefWAMConfig(preset="tiny", head="wta", global_context=True, step_scaled_flow=True,
                                         robot_relative_weight=4.0, mode_loss_weight=0.5, coord_fourier=6,
                                         contact_features=True),  # the `defwam train` defaults
                      steps=300, batch_size=8, lr=2e-3, warmup_steps=20, val_every=0, ckpt_every=300, log_every=50,
                      augment=False, tensorboard=False, progress=False)
    model, _ = train(cfg, ds, None, str(tmp_path / "run"))
    model.eval()
    # open loop on its own samples: the first step is predicted to a fraction of its size
    errs, mags = [], []
    for i in range(len(ds)):
        s = ds[i]
        f, _ = model.predict(s["robot_hist"][None], s["scene_hist"][None], s["goal"][None])
        errs.append(float((f[0, 0] - s["robot_flow"][0]).norm(dim=-1).mean()))
        mags.append(float(s["robot_flow"][0].norm(dim=-1).mean()))
    assert np.mean(errs) < 0.3 * np.mean(mags), (np.mean(errs), np.mean(mags))
    # closed loop from the episode's exact start, its final state as the goal
    spec = goals_from_dataset(root, split="all")[0]
    data_grasp = np.asarray(storage.open_episode(root, 0)["action_grasp"][:], bool)
    assert data_grasp.any()
    env = make_env("rope", num_envs=1, robot_num_points=96)
    pol = DefWAMPolicy(model, env.robot, PolicyConfig())
    rec = run_rollouts(env, pol, spec.goal_points[None], task="rope", cfg=RolloutConfig(max_steps=30, patience=0),
                       seeds=[spec.seed], scene_config={"particles": spec.start_scene_points[None].astype(np.float64),
                                                        "q": spec.start_joints[None].astype(np.float64)})[0]
    assert rec["held"].any(), "the policy never held the rope"
    first = int(np.argmax(rec["action_grasp"]))
    assert abs(first - int(np.argmax(data_grasp))) <= 3, (first, int(np.argmax(data_grasp)))


def test_granular_stats_report_init_chamfer(tmp_path):
    from defwam.data import storage
    from defwam.data.generate import DatagenConfig, generate
    from defwam.data.stats import dataset_stats, format_stats
    from defwam.eval.metrics import chamfer

    root = tmp_path / "g"
    generate(DatagenConfig(task="granular", episodes=1, out=str(root), seed=5, steps=12, batch=1,
                           env_overrides={"granular": {"num_particles": 1000}}), progress=False)
    st = dataset_stats(root)
    g = storage.open_episode(root, 0)
    want = chamfer(np.asarray(g["scene_points"][0], np.float64), np.asarray(g["goal"][:], np.float64))
    assert st["init_chamfer"] == pytest.approx([want]) and want > 0
    assert "Init Chamfer quantiles" in format_stats(st)


def _stop_height_batch(b, g):
    """A gripper (16 points) at height z in [3, 9] cm over a rope lying on the table; its z flow descends at
    1.5 cm per step and stops at 3.3 cm (the play data's grasp height): a kink in z."""
    z = torch.rand(b, generator=g) * 0.06 + 0.03
    box = (torch.rand(1, 16, 3, generator=torch.Generator().manual_seed(0)) - 0.5) * torch.tensor([0.02, 0.04, 0.02])
    rob = torch.tensor([0.45, 0.0, 0.0]) + box + torch.stack([torch.zeros(b), torch.zeros(b), z], 1)[:, None]
    rope = torch.stack([torch.full((12,), 0.45), torch.linspace(-0.1, 0.1, 12), torch.full((12,), 0.005)], 1)
    rope = rope[None].expand(b, -1, -1)
    dz = torch.maximum(-0.015 * torch.arange(1, 5).float()[None], (0.033 - z)[:, None])  # (b, 4)
    rf = torch.zeros(b, 4, 16, 3)
    rf[..., 2] = dz[:, :, None]
    return {"robot_hist": torch.stack([rob, rob], 1), "scene_hist": torch.stack([rope, rope], 1), "goal": rope.clone(),
            "robot_flow": rf, "scene_flow": torch.zeros(b, 4, 12, 3)}, dz


def test_coord_fourier_features_sharpen_the_stop_height():
    """The same tiny model and 100 training steps, with and without Fourier features of the coordinates: the
    stop height (the 4-step z flow) comes out at least 1.6x more precise with them (measured ~2.3x, 2.4 vs
    6.0 mm over seeds), the precision a grasp needs (pads +-9 mm)."""
    errs = {}
    for bands in (0, 6):
        torch.manual_seed(0)
        m = DefWAM(DefWAMConfig(preset="tiny", horizon=4, coord_fourier=bands, drop_path=0.0, shuffle_orders=False,
                                step_scaled_flow=True))
        opt = torch.optim.Adam(m.parameters(), lr=3e-3)
        g = torch.Generator().manual_seed(1)
        for _ in range(100):
            loss, _ = m.loss(_stop_height_batch(16, g)[0])
            opt.zero_grad()
            loss.backward()
            opt.step()
        b, dz = _stop_height_batch(128, torch.Generator().manual_seed(7))
        with torch.no_grad():
            r, _ = m.eval()(b)
        errs[bands] = float((r[..., 2].mean(2) - dz)[:, -1].abs().mean())
    assert errs[6] < 0.004 and errs[6] < errs[0] / 1.6, errs
