"""Jobs that survive a server crash or stop (issue 29 item 5).

A running rollout job saves its loop state every few steps (``sessions/.jobs/<job>.loop.npz``,
:mod:`defwam.rollout.resume`). After ``kill -9`` or SIGTERM a restarted ``defwam serve`` on the same sessions
dir continues it from that state ("resumed_from_step": N), or, when the state is unusable, runs it again from
step 0 with the same seed ("rerun_after_restart": true); either way it ends ``done`` with the final metrics
and the very record (every array but wall-clock timings) of the same job run uninterrupted: the CPU simulator
and model are deterministic and the resumed loop is restored bit for bit. Finished jobs are never run again
and no rollout is stored twice (also when the server died between storing the record and marking the job done).
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from app.backend import Backend
from app.service import Service
from app.store import JobStore
from app.testing import Server, tiny_checkpoint
from defwam.rollout import RolloutRecord
from defwam.rollout.resume import load_state

TIMINGS = ("predict_s", "ik_s")
STEER = {"enabled": True, "samples": 2, "depth": 1}


@pytest.fixture(scope="module")
def ck(tmp_path_factory):
    d = tmp_path_factory.mktemp("resume-ck")
    tiny_checkpoint(d)
    return d


def _jobs_dir(sessions: Path) -> Path:
    return sessions / ".jobs"


def _submit(s: Server, sid: str, seed: int, max_steps: int, steering=None) -> str:
    r = s.api.post("/api/rollouts", json={"session_id": sid, "seeds": [seed], "max_steps": max_steps,
                                          **({"steering": steering} if steering else {})})
    assert r.status_code == 202, r.text
    return r.json()["job_ids"][0]


def _until(cond, what: str, timeout: float = 120.0):
    t0 = time.time()
    while True:
        v = cond()
        if v:
            return v
        assert time.time() - t0 < timeout, f"timed out waiting for {what}"
        time.sleep(0.05)


def _running_with_loop_state(s: Server, sessions: Path, jid: str) -> Path:
    """Wait until job ``jid`` runs and its first loop state is on disk; its path."""
    loop = _jobs_dir(sessions) / f"{jid}.loop.npz"
    _until(lambda: loop.exists(), f"the loop state of {jid}")
    assert s.api.get(f"/api/jobs/{jid}").json()["status"] == "running"
    return loop


def _kill9(s: Server) -> None:
    s.proc.kill()
    s.proc.wait(timeout=30)
    s.stop()


def _record(sessions: Path, sid: str, rid: str) -> RolloutRecord:
    return RolloutRecord.load(sessions / sid / "rollouts" / rid)


def _same_record(a: RolloutRecord, b: RolloutRecord) -> list[str]:
    assert set(a.arrays) == set(b.arrays)
    bad = [k for k in a.arrays if k not in TIMINGS and not np.array_equal(a.arrays[k], b.arrays[k], equal_nan=True)]
    if a.summary["final_metrics"] != b.summary["final_metrics"]:
        bad.append("final_metrics")
    return bad


def _disk(sessions: Path, jid: str) -> dict:
    return json.loads((_jobs_dir(sessions) / f"{jid}.json").read_text())


def test_kill9_resumes_a_running_job_reruns_one_whose_state_is_lost_and_keeps_finished_ones(ck, tmp_path):
    sessions = tmp_path / "sessions"
    s1 = Server(sessions, ck)
    try:
        sid = s1.api.post("/api/sessions", json={"task": "rope"}).json()["id"]
        fin = _submit(s1, sid, 1, 3)
        fin_before = s1.wait_job(fin)
        assert fin_before["status"] == "done"
        long = _submit(s1, sid, 7, 120, STEER)
        loop = _running_with_loop_state(s1, sessions, long)
    finally:
        _kill9(s1)
    assert _disk(sessions, long)["status"] == "running"  # it died mid-run
    saved_step = load_state(loop)["clocks"]["step"]
    assert 0 < saved_step < 120

    s2 = Server(sessions, ck)
    try:
        j = s2.wait_job(long, timeout=180)
        assert j["status"] == "done", j
        assert j["resumed"] and j["resumed_from_step"] == saved_step and j["rerun_after_restart"] is False
        assert j["restarts"] == 1 and j["attempts"] == 2 and [h["how"] for h in j["restart_history"]] == ["resumed"]
        assert f"continued from step {saved_step}" in j["note"]
        assert not loop.exists()  # dropped once the job finished
        fin_after = s2.api.get(f"/api/jobs/{fin}").json()
        assert fin_after == fin_before  # the finished job was not run again (same record, same finish time)
        ref = s2.wait_job(_submit(s2, sid, 7, 120, STEER), timeout=180)  # the same job, uninterrupted
        assert ref["status"] == "done" and ref["restarts"] == 0
        assert j["metrics"] == ref["metrics"]
        rec, ref_rec = _record(sessions, sid, j["rollout_id"]), _record(sessions, sid, ref["rollout_id"])
        assert _same_record(rec, ref_rec) == []
        assert rec.config["app"]["restart"]["resumed_from_step"] == saved_step and "restart" not in ref_rec.config["app"]
        listed = next(r for r in s2.api.get(f"/api/sessions/{sid}").json()["rollouts"] if r["id"] == j["rollout_id"])
        assert listed["restart"]["restarts"] == 1
        # a second job dies too, and its loop state is lost (damaged): it runs again from step 0
        long2 = _submit(s2, sid, 8, 120)
        loop2 = _running_with_loop_state(s2, sessions, long2)
    finally:
        _kill9(s2)
    loop2.write_bytes(b"not a loop state")

    s3 = Server(sessions, ck)
    try:
        j2 = s3.wait_job(long2, timeout=180)
        assert j2["status"] == "done", j2
        assert j2["rerun_after_restart"] is True and j2["resumed_from_step"] is None and j2["restarts"] == 1
        assert j2["restart_history"][0]["how"] == "rerun" and "unusable" in j2["restart_history"][0]["reason"]
        ref2 = s3.wait_job(_submit(s3, sid, 8, 120), timeout=180)
        assert j2["metrics"] == ref2["metrics"]
        assert _same_record(_record(sessions, sid, j2["rollout_id"]), _record(sessions, sid, ref2["rollout_id"])) == []
        # nothing finished was run again by this restart, nothing stored twice
        assert s3.api.get(f"/api/jobs/{long}").json() == j
        assert s3.api.get(f"/api/jobs/{fin}").json() == fin_before
        ids = [r["id"] for r in s3.api.get(f"/api/sessions/{sid}").json()["rollouts"]]
        expect = [fin_before["rollout_id"], j["rollout_id"], ref["rollout_id"], j2["rollout_id"], ref2["rollout_id"]]
        assert sorted(ids) == sorted(expect) and len(set(ids)) == 5
        assert sorted(p.name for p in (sessions / sid / "rollouts").iterdir()) == sorted(expect)
    finally:
        s3.stop()
    assert s3.proc.returncode == 0


def test_sigterm_continues_the_job_from_the_step_it_stopped_at(ck, tmp_path):
    sessions = tmp_path / "sessions"
    s1 = Server(sessions, ck)
    try:
        sid = s1.api.post("/api/sessions", json={"task": "rope"}).json()["id"]
        jid = _submit(s1, sid, 3, 120)
        _until(lambda: s1.api.get(f"/api/jobs/{jid}").json()["step"] >= 15, "step 15")
    finally:
        s1.proc.send_signal(signal.SIGTERM)
        rc = s1.proc.wait(timeout=60)
        s1.stop()
    assert rc == 0, s1.log()
    disk = _disk(sessions, jid)
    assert disk["status"] == "queued" and "saved there" in disk["note"], disk
    stopped_at = disk["step"]
    assert 15 <= stopped_at < 120 and load_state(_jobs_dir(sessions) / f"{jid}.loop.npz")["clocks"]["step"] == stopped_at

    s2 = Server(sessions, ck)
    try:
        j = s2.wait_job(jid, timeout=180)
        assert j["status"] == "done" and j["resumed_from_step"] == stopped_at and not j["rerun_after_restart"], j
        assert j["restarts"] == 1 and "shutdown" in j["note"]
        ref = s2.wait_job(_submit(s2, sid, 3, 120), timeout=180)
        assert j["metrics"] == ref["metrics"]
        assert _same_record(_record(sessions, sid, j["rollout_id"]), _record(sessions, sid, ref["rollout_id"])) == []
    finally:
        s2.stop()


# ---------------------------------------------------------------------------------------------- in process
@pytest.fixture(scope="module")
def backend():
    return Backend()


def _wait(svc: Service, jid: str, timeout: float = 120.0):
    return _until(lambda: (j := svc.jobs.get(jid)).finished_status and j, f"job {jid}", timeout)


def test_a_record_stored_just_before_a_crash_is_kept_not_stored_twice(ck, backend, tmp_path):
    sessions = tmp_path / "sessions"
    a = Service(sessions, ck, backend=backend)
    sid = a.create_session("rope", seed=0)["id"]
    done = _wait(a, a.submit_rollouts(sid, max_steps=12)[0].id)
    a.shutdown()
    first = done.public()
    assert first["status"] == "done" and first["attempts"] == 1
    # the crash came after the record was listed in session.json but before the job was marked done
    rec = _disk(sessions, done.id)
    assert rec["planned_rollout_id"] == done.rollout_id
    rec.update(status="running", rollout_id=None, metrics=None, finished=None, progress=0.5, step=6)
    jobs = JobStore(_jobs_dir(sessions))
    jobs.save(done.id, rec, goal=a.store.goal(sid))  # a job that has not finished still has its goal file
    b = Service(sessions, ck, backend=backend)
    try:
        j = _wait(b, done.id).public()
        assert j["status"] == "done" and j["rollout_id"] == first["rollout_id"] and j["metrics"] == first["metrics"]
        assert j["restart_history"][-1]["how"] == "kept" and not j["rerun_after_restart"]
        assert [r["id"] for r in b.get_session(sid)["rollouts"]] == [first["rollout_id"]]
    finally:
        b.shutdown()
    # the crash came after the record folder was put in place but before it was listed: it is run again
    # (no loop state is left after a finished job) and stored once under its planned id
    rec.update(status="running", attempts=1, restarts=0, restart_history=[])
    jobs.save(done.id, rec, goal=a.store.goal(sid))
    meta_path = sessions / sid / "session.json"
    meta = json.loads(meta_path.read_text())
    meta["rollouts"] = []
    meta_path.write_text(json.dumps(meta))
    c = Service(sessions, ck, backend=backend)
    try:
        j = _wait(c, done.id).public()
        assert j["status"] == "done" and j["rerun_after_restart"] and j["rollout_id"] == first["rollout_id"], j
        assert j["metrics"] == first["metrics"]
        assert [r["id"] for r in c.get_session(sid)["rollouts"]] == [first["rollout_id"]]
        assert [p.name for p in (sessions / sid / "rollouts").iterdir()] == [first["rollout_id"]]
    finally:
        c.shutdown()


def test_without_job_persistence_a_shutdown_still_stops_a_running_job(ck, backend, tmp_path):
    svc = Service(tmp_path / "sessions", ck, backend=backend, persist_jobs=False)
    sid = svc.create_session("rope", seed=0)["id"]
    job = svc.submit_rollouts(sid, max_steps=2000)[0]
    _until(lambda: job.step >= 2, "two steps")
    svc.shutdown(timeout=30)
    assert job.status == "queued" and "shutdown" in job.note  # interrupted and re-queued, not run to the end


def test_a_job_running_at_every_crash_is_given_up_after_max_attempts(ck, backend, tmp_path):
    from app.service import JobPool

    sessions = tmp_path / "sessions"
    a = Service(sessions, ck, backend=backend)
    sid = a.create_session("rope", seed=0)["id"]
    done = _wait(a, a.submit_rollouts(sid, max_steps=2)[0].id)
    a.shutdown()
    rec = _disk(sessions, done.id)
    for attempts, status in ((JobPool.MAX_ATTEMPTS - 1, "done"), (JobPool.MAX_ATTEMPTS, "failed")):
        rec.update(status="running", rollout_id=None, metrics=None, finished=None, attempts=attempts,
                   planned_rollout_id=None)
        JobStore(_jobs_dir(sessions)).save(done.id, rec, goal=a.store.goal(sid))
        b = Service(sessions, ck, backend=backend)
        try:
            j = _wait(b, done.id).public()
            assert j["status"] == status, j
            if status == "failed":
                assert f"{JobPool.MAX_ATTEMPTS} times" in j["error"] and j["attempts"] == JobPool.MAX_ATTEMPTS
            else:
                assert j["rerun_after_restart"] and j["attempts"] == JobPool.MAX_ATTEMPTS
        finally:
            b.shutdown()
