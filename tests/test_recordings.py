"""Recordings to share (issue 26): a rollout with its imagined futures as a ``.viser`` file (viser's own player) and
a Rerun ``.rrd``, from REST and from the inspector's download buttons.

A real `defwam serve` subprocess (uvicorn + viser), a real simulator rollout (rope-hang, steered, tiny random-init
DefWAM: the model forward and the collision checks are real), Debian Chromium through Playwright. The files are
read back, not just counted in bytes: the ``.viser`` file through viser's serializer format (zstd + msgpack +
aligned buffers) and played offline by viser's own client page (``?playbackPath=``, no viser server running); the
``.rrd`` with Rerun's own reader (``rerun.chunk.RrdReader``). Frame counts, point counts and the points themselves
are compared with the rollout record (``record.npz``, read without pickles)."""

from __future__ import annotations

import functools
import http.server
import io
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from app import recording, timeline
from app.testing import Server, free_port, read_rrd, read_viser, tiny_checkpoint, viser_point_frames
from app.testing import wait_until as _until

RERUN = recording.rerun_missing()
needs_rerun = pytest.mark.skipif(RERUN is not None, reason=f"rerun-sdk is an optional extra: {RERUN}")
needs_chromium = pytest.mark.skipif(not Path("/usr/bin/chromium").exists(), reason="needs Debian chromium")
FPS = 8.0  # app.recording.write_viser's default


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """A server with one rope-hang session and one steered rollout of 5 steps (K=3, D=2)."""
    root = tmp_path_factory.mktemp("recordings")
    tiny_checkpoint(root / "ck")  # a rope checkpoint drives rope-hang
    s = Server(root / "sessions", root / "ck")
    try:
        r = s.api.post("/api/sessions", json={"task": "rope-hang", "seed": 3, "goal_preset": "hang", "name": "share"})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        r = s.api.post("/api/rollouts", json={"session_id": sid, "max_steps": 5,
                                              "steering": {"enabled": True, "samples": 3, "depth": 2}})
        assert r.status_code == 202, r.text
        job = s.wait_job(r.json()["job_ids"][0], timeout=300)
        assert job["status"] == "done", job
        rid = job["rollout_id"]
        npz = s.api.get(f"/api/sessions/{sid}/rollouts/{rid}/record.npz")
        with np.load(io.BytesIO(npz.content), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        yield s, sid, rid, arrays, root
    finally:
        s.stop()


def _check_viser(data: bytes, a: dict, frame: int) -> dict:
    """The .viser file holds the rollout: T+1 captioned frames at t / fps, the rope and the imagined futures of
    each step equal to the record (float16, as viser sends points)."""
    rec = read_viser(data)
    T1 = timeline.num_frames(a)
    captions = [(t, (m.get("updates") or {}).get("text") or (m.get("props") or {}).get("text"))
                for t, m in rec["messages"] if m.get("name") == "/defwam/step"]
    captions = [(t, c) for t, c in captions if c]
    assert [c.split(" · ")[0] for _, c in captions] == [f"step {t}/{T1 - 1}" for t in range(T1)]
    assert [round(t * FPS) for t, _ in captions] == list(range(T1))
    assert rec["duration"] == pytest.approx((T1 - 1) / FPS + 1.0)

    def at(name, t):  # the node's points as the player shows them at step t
        frames = [p for tt, p in viser_point_frames(rec, name) if tt <= t / FPS + 1e-9]
        return frames[-1] if frames else None

    goal = viser_point_frames(rec, "/defwam/goal")
    np.testing.assert_allclose(goal[-1][1], a["goal"], atol=2e-3)
    K = a["steer_collision_count"].shape[1]
    for t in range(T1):
        np.testing.assert_allclose(at("/defwam/particles", t), a["scene_points"][t], atol=2e-3)
        fut = timeline.futures(a, t, frame)
        for k in range(K):
            sc = at(f"/defwam/future/scene_{k}", t)
            rb = at(f"/defwam/future/robot_{k}", t)
            assert sc.shape == a["scene_points"][t].shape and rb.shape == a["robot_points"][t].shape
            np.testing.assert_allclose(sc, fut.scene[k], atol=2e-3)
            np.testing.assert_allclose(rb, fut.robot[k], atol=2e-3)
    meshes = {m["name"] for _, m in rec["messages"] if m["type"] == "MeshMessage"}
    assert any(n.startswith("/defwam/robot/") for n in meshes)  # the robot as posed meshes
    return rec


def test_viser_recording_over_rest_reads_back_as_the_rollout(served):
    s, sid, rid, a, _ = served
    r = s.api.get(f"/api/sessions/{sid}/rollouts/{rid}/recording.viser")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/octet-stream"
    assert r.headers["content-disposition"] == f'attachment; filename="{sid}-{rid}.viser"'
    F = timeline.imagination_frames(a)
    assert F == 2 * a["imagined_scene"].shape[3]  # D=2 x H
    _check_viser(r.content, a, F - 1)  # default: the last imagination frame
    r0 = s.api.get(f"/api/sessions/{sid}/rollouts/{rid}/recording.viser", params={"frame": 0})
    assert r0.status_code == 200
    _check_viser(r0.content, a, 0)
    bare = read_viser(s.api.get(f"/api/sessions/{sid}/rollouts/{rid}/recording.viser", params={"futures": False}).content)
    assert not any(str(m.get("name", "")).startswith("/defwam/future/") for _, m in bare["messages"])


@needs_rerun
def test_rrd_recording_over_rest_reads_back_with_rerun(served):
    s, sid, rid, a, _ = served
    r = s.api.get(f"/api/sessions/{sid}/rollouts/{rid}/recording.rrd")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/octet-stream"
    assert r.headers["content-disposition"] == f'attachment; filename="{sid}-{rid}.rrd"'
    rr = read_rrd(r.content)
    T1 = timeline.num_frames(a)
    scene = rr["/world/scene"]["Points3D:positions"]
    assert [t for t, _ in scene] == list(range(T1))
    for t, pts in scene:
        np.testing.assert_allclose(pts, a["scene_points"][t], atol=1e-6)
    assert all(p.shape == a["robot_points"][t].shape for t, p in rr["/world/robot"]["Points3D:positions"])
    F = timeline.imagination_frames(a)
    K = a["steer_collision_count"].shape[1]
    for k in range(K):
        rows = rr[f"/world/futures/sample_{k}/scene"]["Points3D:positions"]
        assert [t for t, _ in rows] == list(range(T1))
        for t, pts in rows:
            np.testing.assert_allclose(pts, timeline.futures(a, t, F - 1).scene[k], atol=1e-6)
        counts = [v for _, v in rr[f"/signals/collisions/sample_{k}"]["Scalars:scalars"]]
        assert counts == [float(a["steer_collision_count"][timeline.plan_at(a, t), k]) for t in range(T1)]
    dist = rr["/signals/distance"]["Scalars:scalars"]
    np.testing.assert_allclose([v for _, v in dist], a["goal_distance"], rtol=1e-6)
    width = rr["/signals/gripper/width"]["Scalars:scalars"]
    np.testing.assert_allclose([v for _, v in width], 2 * a["joints"][:, -1], rtol=1e-6)
    assert [t for t, _ in rr["/signals/gripper/grasp_command"]["Scalars:scalars"]] == list(range(T1 - 1))
    assert len(rr["/signals/joints/q1"]["Scalars:scalars"]) == T1
    assert "/world/goal" in rr["static"] and "/world/workspace" in rr["static"]


def test_bad_recording_requests_are_clear_4xx(served):
    s, sid, rid, a, _ = served
    F = timeline.imagination_frames(a)
    base = f"/api/sessions/{sid}/rollouts/{rid}"
    r = s.api.get(f"{base}/recording.mp4")
    assert r.status_code == 422 and "viser" in r.text
    r = s.api.get(f"{base}/recording.viser", params={"frame": F})
    assert r.status_code == 422 and f"0..{F - 1}" in r.json()["detail"]
    assert s.api.get(f"{base}/recording.viser", params={"frame": -1}).status_code == 422
    assert s.api.get(f"{base}/recording.viser", params={"frame": "x"}).status_code == 422
    r = s.api.get(f"/api/sessions/{sid}/rollouts/r000000000000/recording.viser")
    assert r.status_code == 404 and "detail" in r.json()
    assert s.api.get(f"/api/sessions/nosuch/rollouts/{rid}/recording.rrd").status_code == 404
    assert s.api.get(f"/api/sessions/BAD!/rollouts/{rid}/recording.viser").status_code == 400
    paths = s.api.get("/openapi.json").json()["paths"]
    op = paths["/api/sessions/{sid}/rollouts/{rid}/recording.{fmt}"]["get"]
    assert "application/octet-stream" in op["responses"]["200"]["content"] and "501" in op["responses"]


def test_rrd_without_rerun_is_501_naming_the_extra(served, monkeypatch, tmp_path):
    """Where rerun-sdk is absent the service refuses the .rrd with the reason (HTTP 501), and .viser still works:
    shown in process with the optional import reported missing (the real server here has it, or not)."""
    from fastapi.testclient import TestClient

    from app.api import create_app
    from app.service import NotInstalled, Service

    s, sid, rid, a, root = served
    shutil.copytree(root / "sessions" / sid, tmp_path / "sessions" / sid)
    svc = Service(tmp_path / "sessions", root / "ck", persist_jobs=False)
    try:
        monkeypatch.setattr(recording, "rerun_missing", lambda: "rerun-sdk is not installed; " + recording.RERUN_EXTRA)
        with pytest.raises(NotInstalled, match="rerun"):
            svc.rollout_recording(sid, rid, "rrd")
        client = TestClient(create_app(svc, guard=False))
        r = client.get(f"/api/sessions/{sid}/rollouts/{rid}/recording.rrd")
        assert r.status_code == 501 and "defwam[rerun]" in r.json()["detail"]
        assert client.get(f"/api/sessions/{sid}/rollouts/{rid}/recording.viser").status_code == 200
    finally:
        svc.shutdown()


@needs_chromium
def test_download_buttons_and_offline_playback_in_viser_player(served, tmp_path):
    """The inspector's Share buttons download the same recordings (real clicks, the server's own UI); the .viser file
    then plays in viser's own client page served as plain static files (no viser server): the rope, the goal and
    the imagined futures are drawn and the player's clock runs."""
    from PIL import Image
    from playwright.sync_api import sync_playwright

    from app.screenshot import launch_chromium

    s, sid, rid, a, _ = served
    with sync_playwright() as pw:
        ctx, _ = launch_chromium(pw, user_data_dir=str(tmp_path / "profile"), viewport=(1000, 700))
        page = ctx.pages[0] if ctx.pages else ctx.new_page()
        page.goto(s.ui_url)
        page.get_by_role("button", name="Apply preset").wait_for(timeout=60000)
        page.add_style_tag(content=".mantine-Notifications-root, .mantine-Notification-root {display: none !important}")
        page.get_by_role("tab", name="Inspect").click()
        _until(lambda: rid in page.get_by_label("Rollout", exact=True).input_value(), timeout=60, what="the rollout shown")
        page.get_by_text("Share", exact=True).click()
        button = page.get_by_role("button", name="Download .viser recording")
        _until(lambda: button.is_enabled(), what="share enabled")
        with page.expect_download(timeout=120000) as dl:
            button.click()
        assert dl.value.suggested_filename == f"{sid}-{rid}.viser"
        data = Path(dl.value.path()).read_bytes()
        _check_viser(data, a, 0)  # the futures at the imagination frame shown (the first)
        assert "downloaded" in page.inner_text("body") and f"recording.viser?frame=0" in page.inner_text("body")
        if RERUN is None:
            with page.expect_download(timeout=120000) as dl2:
                page.get_by_role("button", name="Download .rrd (Rerun)").click()
            assert dl2.value.suggested_filename == f"{sid}-{rid}.rrd"
            rr = read_rrd(Path(dl2.value.path()).read_bytes())
            assert len(rr["/world/scene"]["Points3D:positions"]) == timeline.num_frames(a)
        # offline: viser's client build and the file as static files
        site = tmp_path / "site"
        site.mkdir()
        import viser

        shutil.copy(Path(viser.__file__).parent / "client" / "build" / "index.html", site / "index.html")
        (site / "rec.viser").write_bytes(data)
        handler = functools.partial(_QuietHandler, directory=str(site))
        httpd = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), handler)
        threading.Thread(target=httpd.serve_forever, daemon=True).start()
        try:
            s.stop()  # no defwam / viser server is needed to play it
            page.goto(f"http://127.0.0.1:{httpd.server_address[1]}/index.html?playbackPath=rec.viser")
            page.add_style_tag(content=".mantine-Notifications-root, .mantine-Notification-root {display: none !important}")
            canvas = page.locator("canvas[data-engine]").first

            def colours():
                img = np.asarray(Image.open(io.BytesIO(canvas.screenshot())).convert("RGB")).astype(int)
                near = lambda rgb: int((np.abs(img - np.asarray(rgb)).max(-1) < 40).sum())  # noqa: E731
                from app.scene import FUTURE_RGB, GOAL_RGB, ROPE_RGB

                return near(ROPE_RGB), near(GOAL_RGB), near(FUTURE_RGB)

            got = _until(lambda: (lambda c: c if min(c) > 30 else None)(colours()), timeout=60,
                         what="rope, goal and imagined futures drawn by the player")
            assert all(v > 30 for v in got), got
            clock = page.locator("input").first
            t0 = float(clock.input_value())
            _until(lambda: float(clock.input_value()) != t0, timeout=20, what="the player's clock runs")
        finally:
            httpd.shutdown()
        ctx.close()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:  # noqa: D102
        pass
