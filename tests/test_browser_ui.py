"""The inspector's goal tools in-process: a real viser server + InspectorUI, a real headless Chromium client,
the real simulator and a tiny random-init checkpoint. Drives the per-client UI object the way its callbacks
do (gizmo release, click ray, buttons) and checks the goal, the undo history, the live preview of imagined
futures, a rollout through the UI and the UI screenshot."""

from __future__ import annotations

import io
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from app import goal_edit
from app.testing import free_port, tiny_checkpoint, wait_until

pytestmark = [pytest.mark.browser, pytest.mark.skipif(not Path("/usr/bin/chromium").exists(), reason="needs Debian chromium")]


def _until(cond, timeout=60.0, what="condition"):
    return wait_until(cond, timeout=timeout, what=what)  # this file's pages wait longer (60 s) than the default


@pytest.fixture(scope="module")
def ui(tmp_path_factory):
    import viser
    from playwright.sync_api import sync_playwright

    from app.screenshot import launch_chromium
    from app.service import Service
    from app.ui import InspectorUI

    root = tmp_path_factory.mktemp("ui")
    tiny_checkpoint(root / "ck")
    svc = Service(root / "sessions", root / "ck")
    svc.create_session("rope", seed=2, goal_preset="line", name="ui test")
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    insp = InspectorUI(server, svc)
    with sync_playwright() as pw:
        ctx, _ = launch_chromium(pw, user_data_dir=str(root / "profile"), viewport=(800, 500))
        page = ctx.pages[0] if ctx.pages else ctx.new_page()
        page.goto(f"http://127.0.0.1:{server.get_port()}/")
        cu = _until(lambda: next(iter(insp.clients.values()), None), what="client connect")
        _until(lambda: cu.sid is not None, what="session load")
        yield cu, svc, page
        ctx.close()
    server.stop()
    svc.shutdown()


def test_live_preview_shows_imagined_futures(ui):
    cu, svc, _ = ui
    assert cu.preview_done.wait(60), cu.md_inspect.content
    info = cu.preview_info
    K, D = int(cu.sl_k.value), int(cu.sl_depth.value)
    assert info["imagined_scene"].shape[:2] == (K, D) and info["imagined_scene"].shape[-2:] == (len(cu.history.current), 3)
    assert {f"future/scene_{k}" for k in range(K)} <= set(cu.view._nodes)
    assert cu.last_preview_latency is not None and cu.last_preview_latency < 30
    assert cu.last_first_future_latency is not None and cu.last_first_future_latency <= cu.last_preview_latency
    from defwam.tasks import get_task

    d = get_task("rope").goal_distance(cu.state["scene_points"], cu.history.current)
    assert f"distance to goal (l2): **{d:.4f} m**" in cu.md_goal.content
    # scrubbing the imagination depth redraws the futures at that frame
    cu.sl_imag.value = 3
    pts = np.asarray(cu.view._nodes["future/scene_0"].points, dtype=np.float32)
    H = info["imagined_scene"].shape[2]
    assert np.allclose(pts, info["imagined_scene"][0, 3 // H, 3 % H], atol=1e-3)
    assert "frame 4/" in cu.md_inspect.content


def test_gizmo_sculpt_undo_redo_and_state_as_goal(ui):
    import viser.transforms as vtf

    cu, svc, _ = ui
    g0 = cu.history.current
    cu.cb_move.value = True
    assert cu.gizmo is not None and np.allclose(cu.gizmo.position, g0.mean(0), atol=1e-5)
    cu.gizmo.position = tuple(g0.mean(0) + [0.05, -0.02, 0.0])
    cu.gizmo.wxyz = tuple(vtf.SO3.from_z_radians(np.radians(30)).wxyz)
    cu._safe(cu._on_gizmo, SimpleNamespace(phase="update"))  # mid-drag: drawn, not yet an edit
    assert np.allclose(cu.history.current, g0)
    assert not np.allclose(np.asarray(cu.view._nodes["goal"].points, np.float32), g0, atol=1e-3)
    cu._safe(cu._on_gizmo, SimpleNamespace(phase="end"))
    g1 = cu.history.current
    assert np.allclose(g1, goal_edit.keep_sensible(goal_edit.transform(g0, translation=(0.05, -0.02, 0), yaw=np.radians(30)),
                                                    svc.workspace(), 0.0025), atol=1e-4)
    cu.cb_move.value = False

    # sculpt: click ray straight down onto goal point 10, drag its gizmo 4 cm in +y
    cu.cb_sculpt.value = True
    cu.sl_brush.value = 0.05
    p = g1[10]
    cu._safe(cu._on_scene_click, SimpleNamespace(ray_origin=(p[0], p[1], 1.0), ray_direction=(0.0, 0.0, -1.0)))
    assert cu.sculpt_gizmo is not None and np.allclose(cu.sculpt_gizmo.position, p, atol=1e-5)
    cu.sculpt_gizmo.position = tuple(p + [0.0, 0.04, 0.0])
    cu._safe(cu._on_sculpt_drag, SimpleNamespace(phase="end"))
    g2 = cu.history.current
    moved = np.linalg.norm(g2 - g1, axis=1)
    assert moved[10] == pytest.approx(0.04, abs=1e-4)
    far = np.linalg.norm(g1 - p, axis=1) >= 0.05
    assert far.any() and np.all(moved[far] < 1e-6)
    assert np.all(moved[~far] <= 0.04 + 1e-6)

    # undo / redo through the button group's handler
    cu._safe(cu._on_undo)
    assert np.allclose(cu.history.current, g1)
    cu._safe(cu._on_undo)
    assert np.allclose(cu.history.current, g0)
    cu._safe(cu._on_redo)
    cu._safe(cu._on_redo)
    assert np.allclose(cu.history.current, g2)
    # the scene shows the edited goal
    assert np.allclose(np.asarray(cu.view._nodes["goal"].points, np.float32), g2, atol=1e-3)

    cu._safe(cu._on_from_state)
    assert np.allclose(cu.history.current, cu.state["scene_points"], atol=1e-6)
    cu._safe(cu._on_undo)

    # save: the session on disk gets the goal
    cu._safe(cu._on_save)
    assert np.allclose(svc.session_arrays(cu.sid)["goal"], g2)


def test_rollout_timeline_and_screenshot_from_ui(ui):
    cu, svc, _ = ui
    cu.sl_steps.value = 3
    cu.cb_steer.value = True
    cu.sl_k.value = 3
    cu.sl_depth.value = 1
    cu._safe(cu._on_launch)
    assert cu.job_id is not None
    _until(lambda: cu.rollout_id is not None, timeout=120, what=f"rollout ({cu.md_job.content})")
    assert svc.job(cu.job_id)["status"] == "done"
    n = cu.record["scene_points"].shape[0]
    assert cu.sl_step.max == n - 1 and not cu.sl_step.disabled
    cu.sl_step.value = 2
    assert np.allclose(np.asarray(cu.view._nodes["particles"].points, np.float32), cu.record["scene_points"][2], atol=1e-3)
    assert "step 2: distance" in cu.md_metrics.content
    cu.sl_imag.value = 1
    assert "K=3" in cu.md_inspect.content and "frame 2/4" in cu.md_inspect.content
    # play / pause: the step advances (and wraps) while playing, stays when paused
    cu.sl_fps.value = 30
    cu.cb_play.value = True
    seen = set()
    _until(lambda: seen.add(int(cu.sl_step.value)) or len(seen) >= 3, timeout=30, what="playback")
    cu.cb_play.value = False
    time.sleep(0.3)
    s0 = int(cu.sl_step.value)
    time.sleep(0.5)
    assert int(cu.sl_step.value) == s0
    cu.sl_step.value = 2
    cu._safe(cu._on_screenshot)
    assert "saved" in cu.md_shot.content, cu.md_status.content
    shots = svc.get_session(cu.sid)["screenshots"]
    png = svc.store.screenshot_path(cu.sid, shots[-1]["name"]).read_bytes()
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    assert img.std() > 10 and len(np.unique(img.reshape(-1, 3)[::7], axis=0)) > 50


def test_checkpoint_of_another_task_is_a_visible_notification(ui):
    """A checkpoint trained for another task (here: a stale picker offering a granular checkpoint on a rope
    session) is refused before any job is queued, with the reason in the status line and in a red
    notification the browser shows."""
    import shutil

    cu, svc, page = ui
    ck = tiny_checkpoint(svc.checkpoint_dir, name="tiny-granular", task="granular")
    try:
        assert "tiny-granular" not in [c["name"] for c in svc.checkpoints("rope")]
        n_jobs = len(svc.list_jobs())
        cu.dd_ckpt.options = (*cu.dd_ckpt.options, "tiny-granular")
        cu.dd_ckpt.value = "tiny-granular"
        cu._safe(cu._on_launch)
        assert "trained for task 'granular'" in cu.md_status.content and "'rope' session" in cu.md_status.content
        assert len(svc.list_jobs()) == n_jobs
        note = cu.last_notification
        assert note is not None and "trained for task 'granular'" in note._impl.props.body
        page.locator(".mantine-Notification-root", has_text="trained for task 'granular'").first.wait_for(timeout=30000)
    finally:
        shutil.rmtree(ck)
        cu.dd_ckpt.value = "newest"


def test_goal_from_typed_word(ui):
    """Issue 26, goals beyond presets: "DEF" typed into "Goal from text" in the page becomes the goal the view shows,
    the rope's 80 beads at its rest spacing writing the word (Service.goal_from_text, as POST .../goal/text); a
    word too long for the rope is refused with the reason and how many characters fit, and the goal stays."""
    from defwam.tasks import get_task

    cu, svc, page = ui
    page.get_by_role("tab", name="Goal").click()
    cu.sl_scale.value, cu.sl_yaw.value = 1.0, 0
    cu.vec_place.value = (0.5, 0.0)
    before = np.asarray(cu.view._nodes["goal"].points, np.float32).copy()
    n = len(cu.state["scene_points"])
    box = page.locator("label", has_text="Goal from text").locator("xpath=ancestor::div[2]").locator("input")
    box.fill("DEF")
    box.press("Enter")
    _until(lambda: cu.txt_shape.value == "DEF", what="typed text reaches the server")
    page.get_by_role("button", name="Place text goal").click()
    _until(lambda: cu.history.label == "text DEF", what="goal from text")
    g = cu.history.current
    rope = get_task("rope")
    want = rope.make_text_goal("DEF", n, center=(0.5, 0.0), **rope.preset_kwargs())
    assert g.shape == (n, 3) == (80, 3) and np.allclose(g, want.points, atol=1e-5)
    assert np.allclose(np.linalg.norm(np.diff(g, axis=0), axis=1), 0.5 / 79, rtol=1e-4)
    shown = _until(lambda: (lambda p: [p] if len(p) == n and np.allclose(p, g, atol=1e-3) else None)(
        np.asarray(cu.view._nodes["goal"].points, np.float32)), what="the view shows the written goal")[0]
    assert len(before) != len(shown) or not np.allclose(before, shown, atol=1e-3)  # it changed
    _until(lambda: f"{n} points" in cu.md_goal.content and "goal name: **text DEF**" in cu.md_goal.content,
           what="the goal card")
    # the status line is written on the callback thread just after the goal (history) changes: wait for it
    _until(lambda: "letters 5.0 cm high, 80 beads 6.3 mm apart" in cu.md_status.content, what="the status line")
    # too long for the rope: refused in words, the goal kept
    box.fill("defwam")
    box.press("Enter")
    _until(lambda: cu.txt_shape.value == "defwam", what="typed text reaches the server")
    page.get_by_role("button", name="Place text goal").click()
    _until(lambda: "too long for the rope" in cu.md_status.content, what="the refusal")
    assert "at most 3 character(s)" in cu.md_status.content and np.allclose(cu.history.current, g)
    page.locator(".mantine-Notification-root", has_text="too long for the rope").first.wait_for(timeout=30000)
    cu._safe(cu._on_undo)
