"""Resumable rollouts (issue 29 item 5, :mod:`defwam.rollout.resume`): the loop's state saved every few steps
and continued later gives the uninterrupted rollout bit for bit (CPU simulator and model are deterministic):
every recorded array (frames, actions, plans, steering futures) and the final metrics; only wall-clock
timings (``predict_s``, ``ik_s``, ``summary["timings"]``) differ. Rope with steering, rope-hang through its
settle phase, the GC-DP3 baseline and granular (MPM arrays); the on-disk format refuses what it cannot store."""

from __future__ import annotations

import numpy as np
import pytest

from app.testing import tiny_baseline_checkpoint, tiny_checkpoint
from defwam.rollout import RolloutConfig, run_rollout
from defwam.rollout.resume import Checkpointer, NotResumable, Suspended, dumps_state, load_state, loads_state, save_state
from defwam.rollout.rig import open_rig
from defwam.tasks import get_task

TIMINGS = ("predict_s", "ik_s")


@pytest.fixture(scope="module")
def cks(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume-ck")
    return {"rope": tiny_checkpoint(root, "tiny-rope", "rope"), "granular": tiny_checkpoint(root, "tiny-granular", "granular"),
            "dp3": tiny_baseline_checkpoint(root, "tiny-dp3", "rope")}


def _setup(cks, task, ck, steer):
    rig = open_rig(cks[ck], task, steer=steer, steering={"samples": 3, "depth": 2} if steer else {})
    env = rig.env(1)
    obs = env.reset(5)
    t = get_task(task)
    if task == "rope-hang":
        goal = obs.scene_points[0] + np.float32(0.01)
    else:
        goal = t.make_preset(t.preset_names()[0], obs.scene_points.shape[1], obstacles=env.obstacles_dict()[0])
    return rig, env, goal


def _same(a, b) -> list[str]:
    """Names of the record arrays that differ (timings aside); also checks summaries apart from timings."""
    assert set(a.arrays) == set(b.arrays)
    bad = [k for k in a.arrays if k not in TIMINGS and not np.array_equal(a.arrays[k], b.arrays[k], equal_nan=True)]
    sa = {k: v for k, v in a.summary.items() if k != "timings"}
    sb = {k: v for k, v in b.summary.items() if k != "timings"}
    if sa != sb:
        bad.append("summary")
    return bad


@pytest.mark.parametrize("task,ck,steer,steps", [("rope", "rope", True, 12), ("rope-hang", "rope", False, 6),
                                                 ("rope", "dp3", False, 8), ("granular", "granular", False, 4)])
def test_a_resumed_rollout_is_the_uninterrupted_one(cks, tmp_path, task, ck, steer, steps):
    rig, env, goal = _setup(cks, task, ck, steer)
    cfg = RolloutConfig(max_steps=steps, patience=0)
    plain = run_rollout(env, rig.policy(3), goal, task=task, cfg=cfg, seed=5)
    saved: list[bytes] = []
    cp = Checkpointer(lambda st: saved.append(dumps_state(st)), every=3, max_overhead=0)
    checked = run_rollout(env, rig.policy(3), goal, task=task, cfg=cfg, seed=5, checkpointer=cp)
    assert _same(plain, checked) == []  # checkpointing does not change the rollout
    total = plain.num_steps
    assert cp.saves == len(saved) == (total - 1) // 3 and cp.disabled is None
    for data in (saved[0], saved[-1]):
        path = save_state(tmp_path / "s.npz", loads_state(data))
        state = load_state(path)
        step = state["clocks"]["step"]
        assert 0 < step < total
        resumed = run_rollout(env, rig.policy(3), goal, task=task, cfg=cfg, seed=5, resume=state)
        assert _same(plain, resumed) == [], f"resumed from step {step}"
        assert resumed.summary["final_metrics"] == plain.summary["final_metrics"]
    if task == "rope-hang":  # the last state was saved during the settle phase
        assert loads_state(saved[-1])["bufs"][0]["phase"] == "settle"


def test_stop_saves_the_state_there_and_suspends(cks):
    rig, env, goal = _setup(cks, "rope", "rope", False)
    cfg = RolloutConfig(max_steps=9, patience=0)
    plain = run_rollout(env, rig.policy(1), goal, task="rope", cfg=cfg, seed=5)
    saved = []
    n = {"steps": 0}

    def cb(step, obs, info):
        n["steps"] = step + 1

    cp = Checkpointer(lambda st: saved.append(dumps_state(st)), every=100, stop=lambda: n["steps"] >= 4)
    with pytest.raises(Suspended) as e:
        run_rollout(env, rig.policy(1), goal, task="rope", cfg=cfg, seed=5, checkpointer=cp, callback=cb)
    assert e.value.step == 4 and e.value.saved and len(saved) == 1
    state = loads_state(saved[0])
    assert state["clocks"]["step"] == 4
    assert _same(plain, run_rollout(env, rig.policy(1), goal, task="rope", cfg=cfg, seed=5, resume=state)) == []


def test_a_state_of_another_rollout_is_refused(cks):
    rig, env, goal = _setup(cks, "rope", "rope", False)
    saved = []
    run_rollout(env, rig.policy(1), goal, task="rope", cfg=RolloutConfig(max_steps=6, patience=0), seed=5,
                checkpointer=Checkpointer(lambda st: saved.append(dumps_state(st)), every=2))
    state = loads_state(saved[0])
    for kw in ({"seed": 6}, {"cfg": RolloutConfig(max_steps=7, patience=0)}):
        args = {"seed": 5, "cfg": RolloutConfig(max_steps=6, patience=0), **kw}
        with pytest.raises(NotResumable, match="another rollout"):
            run_rollout(env, rig.policy(1), goal, task="rope", resume=state, **args)
    with pytest.raises(NotResumable, match="another rollout"):
        run_rollout(env, rig.policy(1), goal + np.float32(0.001), task="rope", seed=5,
                    cfg=RolloutConfig(max_steps=6, patience=0), resume=state)


def test_a_policy_without_loop_state_turns_checkpointing_off(cks):
    rig, env, goal = _setup(cks, "rope", "rope", False)

    class Opaque:  # the Policy interface without loop_state()
        def __init__(self, inner):
            self.inner = inner

        def reset(self, obs, goal):
            self.inner.reset(obs, goal)

        def act(self, obs):
            return self.inner.act(obs)

    saved = []
    cp = Checkpointer(lambda st: saved.append(st), every=1)
    rec = run_rollout(env, Opaque(rig.policy(1)), goal, task="rope", cfg=RolloutConfig(max_steps=4, patience=0), seed=5,
                      checkpointer=cp)
    assert rec.num_steps == 4 and saved == [] and "no loop_state" in cp.disabled


def test_state_files_hold_no_pickle_and_damaged_ones_are_refused(tmp_path):
    data = dumps_state({"a": np.arange(3), "t": (1, 2.5, float("nan")), "x": np.float32(2.0), "s": "ok", "n": None})
    back = loads_state(data)
    assert back["a"].tolist() == [0, 1, 2] and back["t"][:2] == (1, 2.5) and np.isnan(back["t"][2])
    assert back["x"].dtype == np.float32 and back["s"] == "ok" and back["n"] is None
    with pytest.raises(NotResumable, match="cannot be stored"):
        dumps_state({"f": object()})
    with pytest.raises(NotResumable):
        dumps_state({"o": np.array([object()], dtype=object)})
    with pytest.raises(NotResumable):
        dumps_state({"__nd__": 1})
    with pytest.raises(NotResumable, match="unreadable"):
        loads_state(data[: len(data) // 2])
    with pytest.raises(NotResumable, match="unreadable"):
        loads_state(b"garbage")
    import io

    buf = io.BytesIO()  # a valid npz that is not a loop state
    np.savez(buf, __tree__=np.frombuffer(b'{"format": "other"}', np.uint8))
    with pytest.raises(NotResumable, match="not a defwam-loop-state"):
        loads_state(buf.getvalue())
    with pytest.raises(FileNotFoundError):
        load_state(tmp_path / "none.npz")
