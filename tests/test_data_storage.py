"""Storage + PlayDataset tests on small hand-built episodes (no simulator needed)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from defwam.data import storage
from defwam.data.dataset import PlayDataset, goals_from_dataset, split_episodes
from defwam.data.storage import EpisodeData


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def make_episode(seed: int, T: int = 20, n_s: int = 30, n_r: int = 12, n_o: int = 5, dof: int = 8,
                 partial: bool = False) -> EpisodeData:
    rng = np.random.default_rng(seed)
    # a random walk per point, so every frame differs and flows are non-trivial
    scene = np.cumsum(rng.normal(0, 0.01, (T, n_s, 3)), axis=0).astype(np.float32) + rng.uniform(0, 0.5, (1, n_s, 3)).astype(np.float32)
    robot = np.cumsum(rng.normal(0, 0.01, (T, n_r, 3)), axis=0).astype(np.float32)
    grasp = np.zeros(T, bool)
    grasp[T // 4: T // 2] = True
    grasp[3 * T // 4:] = True
    vis = rng.random((T, n_s)) > 0.3 if partial else np.ones((T, n_s), bool)
    return EpisodeData(
        joints=rng.normal(size=(T, dof)).astype(np.float32),
        grasp=grasp,
        action_joints=rng.normal(size=(T - 1, dof)).astype(np.float32),
        action_grasp=grasp[1:],
        robot_points=robot,
        scene_points=scene,
        visible=vis,
        obstacle_points=rng.normal(size=(n_o, 3)).astype(np.float32),
        held=np.zeros((T, n_s), bool),
        phase=np.zeros(T - 1, np.int8),
        attrs={"seed": seed, "task": "rope", "scene_config": {"shape": "arc"}},
    )


@pytest.fixture()
def dataset_dir(tmp_path):
    root = storage.ensure_root(tmp_path / "ds")
    eps = {}
    for e in range(6):
        ep = make_episode(100 + e, T=18 + e)
        storage.write_episode(root, e, ep)
        eps[e] = ep
    storage.write_meta(root, {"task": "rope", "horizon": 4})
    return root, eps


def test_roundtrip_and_goal_is_final_frame(dataset_dir):
    root, eps = dataset_dir
    assert storage.list_episodes(root) == list(range(6))
    for e, ep in eps.items():
        back = storage.read_episode(root, e)
        for k in ("joints", "grasp", "action_joints", "action_grasp", "robot_points", "scene_points",
                  "visible", "obstacle_points", "held", "phase"):
            np.testing.assert_array_equal(getattr(back, k), getattr(ep, k), err_msg=k)
        g = storage.open_episode(root, e)
        np.testing.assert_array_equal(g["goal"][:], ep.scene_points[-1])
        a = back.attrs
        assert a["complete"] is True and a["seed"] == 100 + e and a["scene_config"] == {"shape": "arc"}
        assert (a["grasp_events"], a["release_events"]) == (2, 1)
        assert a["init_l2"] == pytest.approx(float(np.linalg.norm(ep.scene_points[0] - ep.scene_points[-1], axis=-1).mean()))
    # a user can open it with plain zarr, chunked along time and compressed
    import zarr

    z = zarr.open(str(root), mode="r")
    arr = z["ep_000002"]["scene_points"]
    assert arr.chunks[0] == storage.TIME_CHUNK and arr.chunks[1:] == arr.shape[1:]
    assert len(arr.compressors) == 1
    with pytest.raises(FileExistsError):
        storage.write_episode(root, 0, eps[0])


def test_invalid_episode_rejected():
    ep = make_episode(0)
    bad = ep.scene_points.copy()
    bad[3, 2, 1] = np.nan
    with pytest.raises(ValueError, match="scene_points"):
        EpisodeData(ep.joints, ep.grasp, ep.action_joints, ep.action_grasp, ep.robot_points, bad, ep.visible, ep.obstacle_points)
    with pytest.raises(ValueError, match="action_joints"):
        EpisodeData(ep.joints, ep.grasp, ep.action_joints[:-2], ep.action_grasp, ep.robot_points, ep.scene_points, ep.visible, ep.obstacle_points)


def test_flows_exact_and_correspondence(dataset_dir):
    root, eps = dataset_dir
    H = 4
    ds = PlayDataset(root, split="all", horizon=H, num_scene_points=10, num_goal_points=7, seed=3)
    assert len(ds) == sum(ep.num_frames - 1 - H for ep in eps.values())
    for i in range(0, len(ds), 5):
        s = ds[i]
        e, t = int(s["episode"]), int(s["t"])
        ep = eps[e]
        assert 1 <= t <= ep.num_frames - 1 - H
        idx = s["scene_index"].numpy()
        assert s["scene_hist"].shape == (2, 10, 3) and s["scene_flow"].shape == (H, 10, 3)
        assert s["robot_hist"].shape == (2, 12, 3) and s["robot_flow"].shape == (H, 12, 3)
        assert s["goal"].shape == (7, 3) and s["obstacle"].shape == (5, 3)
        assert all(v.dtype == torch.float32 for k, v in s.items() if k in ("robot_hist", "scene_hist", "goal", "robot_flow", "scene_flow", "obstacle"))
        P = ep.scene_points
        np.testing.assert_array_equal(s["scene_hist"].numpy(), P[t - 1:t + 1][:, idx])
        exp_flow = P[t + 1:t + H + 1][:, idx] - P[t][idx][None]
        np.testing.assert_array_equal(s["scene_flow"].numpy(), exp_flow)  # bit-exact: same float32 ops
        R = ep.robot_points
        np.testing.assert_array_equal(s["robot_flow"].numpy(), R[t + 1:t + H + 1] - R[t][None])
        np.testing.assert_array_equal(s["robot_hist"].numpy(), R[t - 1:t + 1])
        # goal points are rows of the final frame (hindsight relabelling)
        fin = {tuple(r) for r in P[-1]}
        assert all(tuple(r) in fin for r in s["goal"].numpy())
        np.testing.assert_array_equal(s["action_joints"].numpy(), ep.action_joints[t:t + H])


def test_subsampling_seeded_and_consistent(dataset_dir):
    root, _ = dataset_dir
    a = PlayDataset(root, split="all", horizon=4, num_scene_points=10, num_goal_points=7, seed=3, preload=False)
    b = PlayDataset(root, split="all", horizon=4, num_scene_points=10, num_goal_points=7, seed=3, preload=True)
    lru = PlayDataset(root, split="all", horizon=4, num_scene_points=10, num_goal_points=7, seed=3, preload=False, cache_episodes=2)
    c = PlayDataset(root, split="all", horizon=4, num_scene_points=10, num_goal_points=7, seed=4)
    assert not a.preloaded and b.preloaded and c.preloaded  # auto preload for a small dataset
    assert not PlayDataset(root, split="all", horizon=4, preload_max_mb=0.001).preloaded
    for i in (0, 7, 20, 7, 45):
        sa, sb, sl, sc = a[i], b[i], lru[i], c[i]
        for k in sa:
            assert torch.equal(sa[k], sb[k]) and torch.equal(sa[k], sl[k]), k
        assert torch.equal(a[i]["scene_index"], sa["scene_index"])  # repeat reads identical
        assert not torch.equal(sa["scene_index"], sc["scene_index"])
    s0 = a[3]["scene_index"]
    a.set_epoch(1)
    assert not torch.equal(a[3]["scene_index"], s0)
    # more points requested than exist: fixed size, all points included
    d = PlayDataset(root, split="all", horizon=4, num_scene_points=45, num_goal_points=50)
    s = d[0]
    assert s["scene_hist"].shape == (2, 45, 3) and s["goal"].shape == (50, 3)
    assert set(s["scene_index"].tolist()) == set(range(30))
    # DataLoader collation adds a leading batch dimension
    dl = torch.utils.data.DataLoader(a, batch_size=4, shuffle=False)
    batch = next(iter(dl))
    assert batch["scene_flow"].shape == (4, 4, 10, 3) and batch["goal"].shape == (4, 7, 3)


def test_split_disjoint_by_episode(dataset_dir):
    root, _ = dataset_dir
    tr = PlayDataset(root, split="train", horizon=4, val_fraction=0.34, split_seed=5)
    va = PlayDataset(root, split="val", horizon=4, val_fraction=0.34, split_seed=5)
    assert set(tr.episodes).isdisjoint(va.episodes) and set(tr.episodes) | set(va.episodes) == set(range(6))
    assert len(va.episodes) == 2
    assert set(tr.index[:, 0].tolist()) == set(tr.episodes) and set(va.index[:, 0].tolist()) == set(va.episodes)
    other = split_episodes(list(range(6)), "val", 0.34, split_seed=6)
    assert split_episodes(list(range(6)), "val", 0.34, split_seed=5) == va.episodes
    assert len(other) == 2
    goals = goals_from_dataset(root, split="val", val_fraction=0.34, split_seed=5)
    assert [g.episode_id for g in goals] == va.episodes
    for g in goals:
        ep = storage.read_episode(root, g.episode_id)
        np.testing.assert_array_equal(g.goal_points, ep.scene_points[-1])
        np.testing.assert_array_equal(g.start_scene_points, ep.scene_points[0])
        assert g.seed == 100 + g.episode_id and g.task == "rope"


def test_pad_end_and_partial_visibility(tmp_path):
    root = storage.ensure_root(tmp_path / "p")
    ep = make_episode(7, T=12, partial=True)
    storage.write_episode(root, 0, ep)
    H = 4
    ds = PlayDataset(root, split="all", horizon=H, pad_end=True, num_scene_points=8, visible_only=True)
    assert len(ds) == ep.num_frames - 2
    s = ds[len(ds) - 1]
    t = int(s["t"])
    idx = s["scene_index"].numpy()
    assert ep.visible[t, idx].all()
    np.testing.assert_array_equal(s["scene_visible"].numpy(), ep.visible[t - 1:t + 1][:, idx])
    P = ep.scene_points
    for h in range(1, H + 1):
        np.testing.assert_array_equal(s["scene_flow"][h - 1].numpy(), P[min(t + h, 11)][idx] - P[t][idx])


def test_interrupted_write_never_readable(tmp_path):
    root = storage.ensure_root(tmp_path / "crash")
    storage.write_episode(root, 0, make_episode(1))
    # a writer killed mid-episode: a subprocess writes part of the arrays into its tmp dir and dies hard
    script = textwrap.dedent(f"""
        import os, numpy as np, zarr
        from defwam.data import storage
        root = {str(root)!r}
        g = zarr.open_group(os.path.join(root, 'ep_000001.tmp-' + str(os.getpid())), mode='w')
        g.create_array('scene_points', data=np.zeros((10, 4, 3), np.float32))
        os._exit(9)
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=60)
    assert r.returncode == 9
    # also a group with the final name but no complete marker (e.g. copied by hand while being written)
    import zarr

    g = zarr.open_group(str(root / "ep_000002"), mode="w")
    g.create_array("scene_points", data=np.zeros((10, 4, 3), np.float32))
    assert sorted(os.listdir(root)).count("ep_000002") == 1
    assert storage.list_episodes(root) == [0]
    with pytest.raises(FileNotFoundError):
        storage.open_episode(root, 1)
    with pytest.raises(FileNotFoundError):
        storage.open_episode(root, 2)
    ds = PlayDataset(root, split="all", horizon=4)
    assert ds.episodes == [0]
    # the next run cleans the dead writer's tmp dir and writes the episode for real
    storage.ensure_root(root)
    assert not any(storage.TMP_RE.match(n) for n in os.listdir(root))
    storage.write_episode(root, 1, make_episode(2))
    assert storage.list_episodes(root) == [0, 1]


def test_stats_and_plot(dataset_dir, tmp_path):
    from defwam.data.stats import dataset_stats, format_stats, plot_init_l2

    root, eps = dataset_dir
    st = dataset_stats(root)
    assert st["episodes"] == 6 and st["frames"] == sum(e.num_frames for e in eps.values())
    assert st["grasp_events"] == 12 and st["release_events"] == 6
    assert st["init_l2_quantiles"]["0.0"] <= st["init_l2_quantiles"]["0.5"] <= st["init_l2_quantiles"]["1.0"]
    assert "Init L2" in format_stats(st)
    png = plot_init_l2(st, tmp_path / "h.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    json.dumps(st)


@pytest.mark.parametrize("kw, field", [
    (dict(task="cloth"), "task"), (dict(episodes=0), "episodes"), (dict(steps=5), "steps"), (dict(batch=0), "batch"),
    (dict(device="tpu"), "device"), (dict(hang_share=1.5), "hang_share"), (dict(env_overrides={"num_envs": 3}), "env_overrides"),
    (dict(policy={"p_drop": 2.0}), "p_drop"), (dict(policy={"nope": 1}), "policy"),
])
def test_datagen_config_rejects_bad_values(kw, field):
    from defwam.data.generate import DatagenConfig

    with pytest.raises(ValueError, match=field):
        DatagenConfig(**kw)


def test_dataset_config_rejects_bad_values(dataset_dir):
    root, _ = dataset_dir
    for kw, field in [(dict(split="test"), "split"), (dict(horizon=0), "horizon"), (dict(num_scene_points=0), "num_scene_points"),
                      (dict(val_fraction=1.0), "val_fraction")]:
        with pytest.raises(ValueError, match=field):
            PlayDataset(root, **kw)
    with pytest.raises(FileNotFoundError):
        PlayDataset(root / "nope")


def test_pack_reads_like_the_directory_and_never_unpickles(dataset_dir, tmp_path):
    root, eps = dataset_dir
    info = storage.pack_dataset(root, tmp_path / "ds.npz")
    assert info["episodes"] == 6 and (tmp_path / "ds.npz").stat().st_size == info["bytes"]
    pack = tmp_path / "ds.npz"
    assert storage.is_pack(pack) and not storage.is_pack(root)
    assert storage.list_episodes(pack) == storage.list_episodes(root)
    assert storage.read_meta(pack) == storage.read_meta(root)
    assert storage.episode_attrs(pack, 3) == storage.episode_attrs(root, 3)
    a, b = PlayDataset(root, "all", horizon=4, seed=1), PlayDataset(pack, "all", horizon=4, seed=1)
    assert len(a) == len(b) > 0
    for i in (0, len(a) // 2, len(a) - 1):
        x, y = a[i], b[i]
        assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x), i
    ga, gb = goals_from_dataset(root, "all"), goals_from_dataset(pack, "all")
    assert [g.episode_id for g in ga] == [g.episode_id for g in gb]
    assert all(np.array_equal(p.goal_points, q.goal_points) and np.array_equal(p.start_joints, q.start_joints)
               for p, q in zip(ga, gb))
    with pytest.raises(FileNotFoundError):
        storage.open_episode(pack, 99)
    with pytest.raises(ValueError, match="npz"):
        storage.pack_dataset(root, tmp_path / "ds.zip")
    # an .npz holding a pickled object array is refused, not unpickled
    evil = tmp_path / "evil.npz"
    np.savez(evil, __meta__=np.frombuffer(b"{}", np.uint8), __attrs__=np.array([{"x": 1}], dtype=object))
    with pytest.raises(ValueError):
        storage.list_episodes(evil)


def test_packs_of_one_dataset_merge_into_the_whole_and_others_are_refused(dataset_dir, tmp_path):
    root, eps = dataset_dir
    ids = storage.list_episodes(root)
    storage.pack_dataset(root, tmp_path / "a.npz", episodes=ids[:2])
    storage.pack_dataset(root, tmp_path / "b.npz", episodes=ids[2:])
    storage.pack_dataset(root, tmp_path / "all.npz")
    info = storage.merge_packs([tmp_path / "a.npz", tmp_path / "b.npz"], tmp_path / "m.npz")
    assert info["episodes"] == len(ids)
    m, whole = np.load(tmp_path / "m.npz"), np.load(tmp_path / "all.npz")
    assert sorted(m.files) == sorted(whole.files)
    assert all(np.array_equal(m[k], whole[k]) for k in whole.files if not k.startswith("__"))
    assert storage.list_episodes(tmp_path / "m.npz") == ids
    assert storage.read_meta(tmp_path / "m.npz")["counts"]["episodes"] == len(ids)
    with pytest.raises(ValueError, match="already in"):  # the same episodes twice
        storage.merge_packs([tmp_path / "a.npz", tmp_path / "a.npz"], tmp_path / "x.npz")
    other = dict(storage.read_meta(root), task="granular")  # a pack of another dataset
    z = {k: np.load(tmp_path / "b.npz")[k] for k in np.load(tmp_path / "b.npz").files}
    z["__meta__"] = np.frombuffer(__import__("json").dumps(other).encode(), np.uint8)
    np.savez(tmp_path / "o.npz", **z)
    with pytest.raises(ValueError, match="task"):
        storage.merge_packs([tmp_path / "a.npz", tmp_path / "o.npz"], tmp_path / "x.npz")
    assert not (tmp_path / "x.npz").exists()


def test_approach_history_dropout_applies_before_the_first_close_only(dataset_dir):
    root, eps = dataset_dir
    kw = dict(horizon=4, seed=3, rest_start=True)
    base = PlayDataset(root, "all", history_dropout=0.0, **kw)
    ds = PlayDataset(root, "all", history_dropout=0.0, approach_history_dropout=1.0, **kw)
    n_before = n_after = 0
    for i in range(len(ds)):
        e, t = (int(x) for x in ds.index[i])
        first_close = int(np.argmax(eps[e].grasp))
        s, b = ds[i], base[i]
        zero_vel = torch.equal(s["robot_hist"][0], s["robot_hist"][1])
        if t < first_close:
            assert zero_vel, (e, t)  # the approach: always [P_t, P_t]
            n_before += 1
        else:
            assert torch.equal(s["robot_hist"], b["robot_hist"]), (e, t)  # afterwards: as without it
            n_after += 1
    assert n_before > 0 and n_after > 0
    with pytest.raises(ValueError, match="approach_history_dropout"):
        PlayDataset(root, "all", approach_history_dropout=1.5, **kw)
