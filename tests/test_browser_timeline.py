"""The inspector's multi-signal timeline in a real browser (issue 26): a real viser server + InspectorUI, Debian
Chromium through Playwright, copies of the shipped rope-hang demo (a steered K=8 rollout of the shipped model
whose imagined futures collide with the peg) and the sand demo (no gripper, no steering).

The charts are read back from the page (viser's uPlot testpoints: the data uPlot draws), not from the server:

- distance to goal, gripper width + grasp command, joint positions and per-sample collision counts, all on the
  x axis 0..T of the rollout, each equal to the record's arrays (the collision counts of the plan behind each step);
- every plot marks the shown step (one dot per curve, at that step), and the marks move with the step;
- jumps: an event picked in the "Jump to" list (real clicks) and the "event ▶" button move the step (scene and
  marks), the collision count at a jump equals what the steering inspector shows for that step;
- no plot on a fixed 0..1 axis without a rollout: the plots are hidden; the sand demo shows only its signals."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from app import timeline
from app.testing import ROOT, free_port, tiny_checkpoint
from app.testing import wait_until as _until

DEMOS = ROOT / "sessions"
pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not Path("/usr/bin/chromium").exists(), reason="needs Debian chromium"),
              pytest.mark.skipif(not all((DEMOS / d / "session.json").exists() for d in ("demo-rope-hang", "demo-granular")),
                                 reason="needs the shipped demo-rope-hang and demo-granular sessions")]

CHARTS_JS = """() => Object.values((window.__viserTestpoints || {}).uplots || {}).map(x => ({
  title: (x.chart.root.querySelector('.u-title') || {}).textContent || '',
  labels: x.chart.series.map(s => s.label),
  data: x.chart.data.map(a => Array.from(a, v => (v === null || v === undefined || Number.isNaN(v)) ? null : v)),
  xmin: x.chart.scales.x.min, xmax: x.chart.scales.x.max,
  visible: x.chart.root.offsetParent !== null}))"""


@pytest.fixture(scope="module")
def ui(tmp_path_factory):
    import viser
    from playwright.sync_api import sync_playwright

    from app.screenshot import launch_chromium
    from app.service import Service
    from app.ui import InspectorUI

    root = tmp_path_factory.mktemp("timeline")
    for d in ("demo-rope-hang", "demo-granular"):
        shutil.copytree(DEMOS / d, root / "sessions" / d)
    tiny_checkpoint(root / "ck", name="tiny-rope", task="rope")
    svc = Service(root / "sessions", root / "ck")
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    insp = InspectorUI(server, svc, default_session="demo-rope-hang")
    with sync_playwright() as pw:
        ctx, _ = launch_chromium(pw, user_data_dir=str(root / "profile"), viewport=(1000, 700))
        page = ctx.pages[0] if ctx.pages else ctx.new_page()
        page.goto(f"http://127.0.0.1:{server.get_port()}/")
        cu = _until(lambda: next(iter(insp.clients.values()), None), what="client connect")
        _until(lambda: cu.sid == "demo-rope-hang" and cu.rollout_id is not None, timeout=60, what="session load")
        page.get_by_role("button", name="Apply preset").wait_for(timeout=60000)
        page.add_style_tag(content=".mantine-Notifications-root, .mantine-Notification-root {display: none !important}")
        cu.cb_layers["ghost"].value = False  # (software WebGL: the translucent ghost meshes make the page slow)
        page.get_by_role("tab", name="Inspect").click(timeout=90000)
        yield cu, svc, page
        ctx.close()
    server.stop()
    svc.shutdown()


def _charts(page) -> dict:
    """The page's uPlot charts by title prefix (distance, gripper, joints, collisions), as uPlot holds them."""
    keys = {"Distance to goal": "distance", "Gripper width": "gripper", "Joint positions": "joints",
            "Imagined collisions": "collisions"}
    out = {}
    for c in page.evaluate(CHARTS_JS):
        for prefix, key in keys.items():
            if c["title"].startswith(prefix) and c["visible"]:
                out[key] = c
    return out


def _col(chart, label) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in chart["data"][chart["labels"].index(label)]], np.float64)


def _marks(chart) -> list[int]:
    """The steps where the chart's "now" dots are (one per curve)."""
    out = set()
    for lab, col in zip(chart["labels"], chart["data"]):
        if str(lab).startswith("now"):
            out |= {i for i, v in enumerate(col) if v is not None}
    return sorted(out)


def _charts_at(page, t: int, n_charts: int = 4) -> dict:
    def ok():
        ch = _charts(page)
        return ch if len(ch) == n_charts and all(_marks(c) == [t] for c in ch.values()) else None

    try:
        return _until(ok, timeout=20, what=f"{n_charts} charts marking step {t}")
    except AssertionError:
        raise AssertionError(f"charts: {[(k, _marks(c)) for k, c in _charts(page).items()]}") from None


def test_signals_on_one_step_axis_equal_the_record(ui):
    cu, svc, page = ui
    a = cu.record
    T1 = timeline.num_frames(a)
    ch = _charts_at(page, int(cu.sl_step.value))
    for key, c in ch.items():  # one step axis: x = 0..T everywhere, the same visible range
        assert c["data"][0] == list(range(T1)), key
        assert (c["xmin"], c["xmax"]) == (0, T1 - 1), key
    np.testing.assert_allclose(_col(ch["distance"], "goal distance (m)"), a["goal_distance"], rtol=1e-6)
    joints = np.asarray(a["joints"], np.float64)
    np.testing.assert_allclose(_col(ch["gripper"], "width (m)"), 2 * joints[:, -1], rtol=1e-6)
    cmd = _col(ch["gripper"], "grasp command")
    np.testing.assert_array_equal(cmd[:-1], np.asarray(a["action_grasp"], np.float64))
    assert np.isnan(cmd[-1])  # no action after the final frame
    names = [f"q{i + 1}" for i in range(7)] + ["finger"]
    for j, name in enumerate(names):
        np.testing.assert_allclose(_col(ch["joints"], name), joints[:, j], rtol=1e-6, atol=1e-9)
    K = a["steer_collision_count"].shape[1]
    cc = np.array([a["steer_collision_count"][timeline.plan_at(a, t)] for t in range(T1)], np.float64)
    for k in range(K):
        np.testing.assert_array_equal(_col(ch["collisions"], f"sample {k}"), cc[:, k])
    chosen = np.array([a["steer_chosen"][timeline.plan_at(a, t)] for t in range(T1)])
    np.testing.assert_array_equal(_col(ch["collisions"], "executed sample"), cc[np.arange(T1), chosen])
    assert cc.max() > 0  # the demo's futures collide: the plot is not a flat zero
    # the step axis says what it holds: the policy's max_steps, then rope-hang's settle steps
    settle = int(a["settling"].sum())
    assert settle > 0 and f"{T1 - 1 - settle} policy + {settle} settle steps" in page.inner_text("body")
    assert any("settle steps" in o for o in cu.dd_jump.options)


def test_jump_from_the_signals_moves_the_step_scene_and_marks(ui):
    cu, svc, page = ui
    a = cu.record
    cu.cb_play.value = False
    events = timeline.events(timeline.signals(a, cu._kind()))
    step, label = next((s, lab) for s, lab in events if lab.startswith("most imagined collisions"))
    if step == int(cu.sl_step.value):  # start elsewhere so the jump is seen
        cu.sl_step.value = min(step + 3, int(cu.sl_step.max))
        _charts_at(page, int(cu.sl_step.value))
    page.get_by_label("Jump to", exact=True).click()
    page.get_by_role("option", name=f"step {step} · {label}", exact=True).click()
    _until(lambda: int(cu.sl_step.value) == step, what=f"jump to step {step}")
    ch = _charts_at(page, step)
    np.testing.assert_allclose(np.asarray(cu.view._nodes["particles"].points), a["scene_points"][step], atol=1e-3)  # (viser sends float16)
    # the count the plot shows there is what the steering inspector shows for the step
    counts = [_col(ch["collisions"], f"sample {k}")[step] for k in range(a["steer_collision_count"].shape[1])]
    np.testing.assert_array_equal(counts, np.asarray(cu.futures.collision_count, np.float64))
    assert max(counts) == int(label.split("(")[1].split(",")[0])
    # next event: the first event step after this one
    later = sorted({s for s, _ in events if s > step})
    page.get_by_role("button", name="event ▶", exact=True).click()
    _until(lambda: int(cu.sl_step.value) == later[0], what="next event")
    _charts_at(page, later[0])
    page.get_by_role("button", name="◀ event", exact=True).click()
    _until(lambda: int(cu.sl_step.value) == step, what="previous event")
    # a key step moves every mark by one
    page.mouse.click(300, 400)  # focus the canvas (not an input)
    page.keyboard.press("l")
    _until(lambda: int(cu.sl_step.value) == step + 1, what="L steps")
    _charts_at(page, step + 1)


def test_no_rollout_no_empty_plot_and_the_sand_demo_shows_its_own_signals(ui):
    cu, svc, page = ui
    page.get_by_label("Rollout", exact=True).click()
    page.get_by_role("option", name="(initial state)", exact=True).click()
    _until(lambda: cu.record is None, what="no rollout selected")
    _until(lambda: not _charts(page), what="the plots hidden (no 0..1 axis with nothing on it)")
    assert "select a rollout" in page.inner_text("body")
    page.get_by_role("button", name="Open demo: " + svc.get_session("demo-granular")["name"]).click()
    _until(lambda: cu.sid == "demo-granular" and cu.record is not None, timeout=60, what="sand demo with its rollout")
    ch = _charts_at(page, 0, n_charts=2)  # distance and joints: a paddle has no gripper, no steering in it
    assert set(ch) == {"distance", "joints"}
    np.testing.assert_allclose(_col(ch["distance"], "goal distance (m)"), cu.record["goal_distance"], rtol=1e-6)
    assert "not recorded" in page.inner_text("body")


def test_one_key_map_a_focused_slider_keeps_the_arrows_and_the_camera_stays(ui):
    """A clicked slider keeps focus and its thumb takes the arrow keys, which viser's camera also took (one press
    stepped and orbited): the slider steps, the camera turns back to where it was; with the view focused the arrows
    turn the camera and step nothing; J / L step without moving the camera; a click on the track is kept."""
    cu, svc, page = ui
    if cu.sid != "demo-rope-hang":
        page.get_by_role("button", name="Open demo: " + svc.get_session("demo-rope-hang")["name"]).click()
        _until(lambda: cu.sid == "demo-rope-hang" and cu.record is not None, timeout=60, what="rope-hang demo")
    page.get_by_role("tab", name="Inspect").click()
    cu.cb_play.value = False
    cu.sl_step.value = 5
    T = int(cu.sl_step.max)
    thumb = next(page.get_by_role("slider").nth(i) for i in range(page.get_by_role("slider").count())
                 if page.get_by_role("slider").nth(i).get_attribute("aria-valuemax") == str(T))
    _until(lambda: thumb.get_attribute("aria-valuenow") == "5", what="the step slider at 5")
    thumb.click()
    page.wait_for_timeout(1500)
    s0 = int(cu.sl_step.value)
    assert page.evaluate("() => !!document.activeElement.closest('.mantine-Slider-root')")  # the slider has focus
    pos0 = np.asarray(cu.client.camera.position).copy()
    reverts = cu.arrow_reverts
    page.keyboard.press("ArrowRight")
    _until(lambda: int(cu.sl_step.value) == s0 + 1, what="the focused slider steps")
    _until(lambda: cu.arrow_reverts > reverts, timeout=20, what="the camera's turn undone")
    _until(lambda: np.linalg.norm(np.asarray(cu.client.camera.position) - pos0) < 2e-3, timeout=15,
           what="the browser's camera back")
    page.wait_for_timeout(800)
    assert int(cu.sl_step.value) == s0 + 1 and thumb.get_attribute("aria-valuenow") == str(s0 + 1)
    _charts_at(page, s0 + 1)
    page.keyboard.press("l")  # focus still on the thumb: J / L are no camera keys
    _until(lambda: int(cu.sl_step.value) == s0 + 2, what="L steps")
    page.wait_for_timeout(800)
    assert np.linalg.norm(np.asarray(cu.client.camera.position) - pos0) < 2e-3
    # the view focused: the arrow turns the camera and steps nothing
    page.mouse.click(300, 400)
    page.keyboard.press("ArrowRight")
    _until(lambda: np.linalg.norm(np.asarray(cu.client.camera.position) - pos0) > 1e-2, timeout=15, what="camera turns")
    page.wait_for_timeout(1500)
    assert int(cu.sl_step.value) == s0 + 2
    box = thumb.locator("xpath=ancestor::div[contains(@class, 'mantine-Slider-root')]").bounding_box()
    page.mouse.click(box["x"] + 0.8 * box["width"], box["y"] + box["height"] / 2)  # a click on the track: a jump
    _until(lambda: int(cu.sl_step.value) > s0 + 10, what="track click jumps")
    t = int(cu.sl_step.value)
    page.wait_for_timeout(1200)
    assert int(cu.sl_step.value) == t  # kept
    assert "a slider you clicked takes the arrows" in cu.html_legend.content


def test_lines_of_the_session_left_do_not_follow_and_max_steps_then_settle(ui):
    """Typed text, the job line and progress belong to their session: opening another one clears them, and a job
    still running in the session left does not write into the new one's line. A rope-hang rollout launched with
    Max steps 4 runs 4 policy steps, then the task's settle steps, and the inspector says so."""
    cu, svc, page = ui
    page.get_by_role("button", name="Open demo: " + svc.get_session("demo-rope-hang")["name"]).click()
    _until(lambda: cu.sid == "demo-rope-hang", timeout=60, what="rope-hang demo")
    page.get_by_role("tab", name="Goal").click()
    box = page.locator("label", has_text="Goal from text").locator("xpath=ancestor::div[2]").locator("input")
    box.fill("w")
    box.press("Enter")
    _until(lambda: cu.txt_shape.value == "w", what="typed text reaches the server")
    page.get_by_role("tab", name="Rollout").click()
    cu.cb_steer.value = False
    cu.sl_steps.value = 4
    page.get_by_role("button", name="Launch rollout").click()
    _until(lambda: cu.job_id is not None and cu.sid != "demo-rope-hang", timeout=60, what="launched in a fork")
    fork, jid = cu.sid, cu.job_id
    _until(lambda: cu.md_job.content.startswith(f"job `{jid}`"), what="the job line")
    page.get_by_role("button", name="Open demo: " + svc.get_session("demo-granular")["name"]).click()
    name = svc.get_session("demo-granular")["name"]
    _until(lambda: cu.sid == "demo-granular" and f"session **{name}**" in cu.md_status.content, timeout=60, what="sand demo")
    assert cu.txt_shape.value == "" and cu.md_job.content == "" and cu.progress.value == 0.0
    page.get_by_role("tab", name="Goal").click()
    _until(lambda: box.input_value() == "", what="the text field empty in the page")
    job = _until(lambda: (lambda j: j if j["status"] in ("done", "failed", "cancelled") else None)(svc.job(jid)),
                 timeout=180, what="the fork's job")
    assert job["status"] == "done", job
    page.wait_for_timeout(1000)
    assert cu.md_job.content == "" and cu.sid == "demo-granular"  # the other session's job left this line alone
    # Max steps 4: 4 policy steps, then rope-hang's settle steps
    settle = svc.rollout(fork, job["rollout_id"])[1].summary["settle_steps"]
    assert settle > 0 and job["step"] == 4 + settle and job["max_steps"] == 4
    cu._safe(cu.load_session, fork, job["rollout_id"])
    _until(lambda: cu.sid == fork and cu.rollout_id == job["rollout_id"], timeout=60, what="the fork's rollout")
    assert int(cu.sl_step.max) == 4 + settle
    page.get_by_role("tab", name="Inspect").click()
    _until(lambda: f"4 policy + {settle} settle steps" in page.inner_text("body"), what="the steps explained")
    page.get_by_role("tab", name="Rollout").click()
    _until(lambda: f"step 4/4 + {settle} settle" in page.locator("table.defwam-jobs").inner_text(), what="job table")
