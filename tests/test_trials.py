"""Issue 26, the trial summary: a checkpoint over N seeds as one batch (one ``submit_rollouts`` call, one batch id),
summarised by :meth:`app.service.Service.trials` and ``GET /api/sessions/{sid}/trials``: per-trial rows that are the
rollouts' own numbers, aggregates and a histogram whose counts add up to N. Real rollouts (rope-hang, which has a
success check) on a tiny random-init checkpoint, 3 steps each."""

from __future__ import annotations

import time

import numpy as np
import pytest

from app.service.trials import RATIO_BINS, aggregate, histogram
from app.testing import tiny_checkpoint

N_SEEDS, STEPS = 3, 3


def _wait(svc, ids, timeout=300.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        jobs = [svc.job(j) for j in ids]
        if all(j["status"] in ("done", "failed", "cancelled") for j in jobs):
            return jobs
        time.sleep(0.1)
    raise TimeoutError(ids)


def test_histogram_bins_and_aggregate_numbers():
    h = histogram([0.05, 0.5, 1.49, 1.5, 2.0, 0.0])
    assert h["edges"] == list(RATIO_BINS) and len(h["counts"]) == 15 and h["edges"][-1] == 1.5
    assert h["counts"][0] == 2 and h["counts"][5] == 1 and h["counts"][14] == 2 and h["above"] == 1
    assert sum(h["counts"]) + h["above"] == 6
    rows = [{"final_over_initial": v, "success": s, "grasped": g, "final_l2_cm": c}
            for v, s, g, c in ((0.2, True, True, 1.0), (0.4, False, True, 3.0), (1.0, False, False, 5.0), (None, None, None, None))]
    a = aggregate(rows)
    assert a["n"] == 4 and a["success_n"] == 3 and a["successes"] == 1 and a["success_rate"] == pytest.approx(1 / 3)
    assert a["grasp_rate"] == pytest.approx(2 / 3)
    r = a["final_over_initial"]
    assert [r[k] for k in ("n", "median", "q1", "q3", "min", "max")] == pytest.approx([3, 0.4, 0.3, 0.7, 0.2, 1.0])
    assert r["mean"] == pytest.approx(1.6 / 3) and a["final_l2_cm"]["median"] == 3.0
    assert aggregate([])["success_rate"] is None and aggregate([])["histogram"]["counts"] == [0] * 15


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    from app.backend import Backend
    from app.service import Service

    root = tmp_path_factory.mktemp("trials")
    tiny_checkpoint(root / "ck")
    svc = Service(root / "sessions", root / "ck", backend=Backend(), max_pending_jobs=16)
    sid = svc.create_session("rope-hang", seed=4, goal_preset="hang", name="trials")["id"]
    jobs = svc.submit_rollouts(sid, seeds=[4, 5, 6], max_steps=STEPS, label="trials")
    done = _wait(svc, [j.id for j in jobs])
    assert all(j["status"] == "done" for j in done), [j["error"] for j in done]
    yield svc, sid, jobs[0].spec.batch, done
    svc.shutdown(timeout=5)


def test_trials_of_a_batch_are_the_rollouts_own_metrics(env):
    svc, sid, batch, done = env
    assert batch and {j["batch"] for j in done} == {batch}  # one id for the whole submit
    out = svc.trials(sid, batch=batch)
    assert out["complete"] and out["jobs"]["done"] == N_SEEDS and out["jobs"]["total"] == N_SEEDS
    rows = out["rows"]
    assert len(rows) == N_SEEDS and sorted(r["seed"] for r in rows) == [4, 5, 6]
    by_job = {j["rollout_id"]: j for j in done}
    for row in rows:
        summary, rec = svc.rollout(sid, row["rollout_id"])
        m, jm = summary["metrics"], by_job[row["rollout_id"]]["metrics"]
        assert summary["batch"] == batch and row["seed"] == summary["seed"] == rec.summary["seed"]
        assert row["final_over_initial"] == pytest.approx(m["final_distance"] / m["initial_distance"], rel=1e-12)
        assert row["final_over_initial"] == pytest.approx(jm["final_distance"] / jm["initial_distance"], rel=1e-12)
        assert row["final_over_initial"] == pytest.approx(rec.summary["final_distance"] / rec.summary["initial_distance"])
        assert row["final_l2_cm"] == pytest.approx(100 * m["l2"], rel=1e-12)
        assert isinstance(row["success"], bool) and row["success"] == m["success"] == rec.summary["success"]
        assert row["grasped"] == bool(np.asarray(rec.arrays["held"]).any())
        assert row["steps"] == summary["steps"] == rec.num_steps and row["checkpoint"] == "tiny-rope"
    s = out["summary"]
    ratios = [r["final_over_initial"] for r in rows]
    assert s["n"] == N_SEEDS and sum(s["histogram"]["counts"]) + s["histogram"]["above"] == N_SEEDS
    assert s["final_over_initial"]["median"] == pytest.approx(float(np.median(ratios)))
    assert s["final_over_initial"]["q1"] == pytest.approx(float(np.percentile(ratios, 25)))
    assert s["success_rate"] == pytest.approx(np.mean([r["success"] for r in rows]))
    assert s["grasp_rate"] == pytest.approx(np.mean([r["grasped"] for r in rows]))
    for r in ratios:  # each trial is counted in its own bin
        if r <= 1.5:
            i = min(int(np.searchsorted(RATIO_BINS, r, side="right")) - 1, 14)
            assert s["histogram"]["counts"][i] >= 1


def test_batches_apart_checkpoint_together_and_refusals(env):
    from app.service import NotFound, ServiceError

    svc, sid, batch, _ = env
    more = svc.submit_rollouts(sid, seeds=[9], max_steps=2)
    _wait(svc, [more[0].id])
    b2 = more[0].spec.batch
    assert b2 != batch
    assert [r["seed"] for r in svc.trials(sid, batch=b2)["rows"]] == [9]
    assert len(svc.trials(sid, batch=batch)["rows"]) == N_SEEDS
    ck = svc.trials(sid, checkpoint="tiny-rope")
    assert ck["summary"]["n"] == N_SEEDS + 1 and sorted(r["seed"] for r in ck["rows"]) == [4, 5, 6, 9]
    with pytest.raises(ServiceError, match="exactly one"):
        svc.trials(sid)
    with pytest.raises(ServiceError, match="exactly one"):
        svc.trials(sid, batch=batch, checkpoint="tiny-rope")
    with pytest.raises(NotFound):
        svc.trials(sid, batch="bdoesnotexist")
    with pytest.raises(NotFound):
        svc.trials(sid, checkpoint="no-such-checkpoint")
    with pytest.raises(NotFound):
        svc.trials("nosuchsession", batch=batch)


def test_rest_trials(env):
    from fastapi.testclient import TestClient

    from app.api import create_app

    svc, sid, batch, _ = env
    with TestClient(create_app(svc), base_url="http://127.0.0.1") as c:
        r = c.post("/api/rollouts", json={"session_id": sid, "seeds": [11, 12], "max_steps": 2})
        assert r.status_code == 202, r.text
        body = r.json()
        assert body["batch_id"] and body["trials"] == f"/api/sessions/{sid}/trials?batch={body['batch_id']}"
        _wait(svc, body["job_ids"])
        got = c.get(body["trials"])
        assert got.status_code == 200, got.text
        out = got.json()
        assert out["complete"] and sorted(r["seed"] for r in out["rows"]) == [11, 12]
        assert out == svc.trials(sid, batch=body["batch_id"])
        assert sum(out["summary"]["histogram"]["counts"]) + out["summary"]["histogram"]["above"] == 2
        assert c.get(f"/api/sessions/{sid}/trials", params={"batch": batch}).json()["summary"]["n"] == N_SEEDS
        assert c.get(f"/api/sessions/{sid}/trials", params={"checkpoint": "tiny-rope"}).json()["summary"]["n"] == N_SEEDS + 3
        for params, code in (({}, 422), ({"batch": batch, "checkpoint": "tiny-rope"}, 422), ({"batch": "Bad Id!"}, 422),
                             ({"checkpoint": "../x"}, 422), ({"batch": "bnothere"}, 404), ({"checkpoint": "nothere"}, 404)):
            res = c.get(f"/api/sessions/{sid}/trials", params=params)
            assert res.status_code == code, (params, res.status_code, res.text)
            assert res.json()["detail"]
        assert c.get("/api/sessions/nosuchsession/trials", params={"batch": batch}).status_code == 404
