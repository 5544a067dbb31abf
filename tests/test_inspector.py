"""The inspector as a researcher uses it (issue 17), in a real browser: a real viser server + InspectorUI, Debian
Chromium through Playwright, the shipped rope-hang demo session (its steered rollout was made by the shipped
checkpoint and has imagined futures that collide with the peg) and a tiny random-init checkpoint for new
rollouts. Checks collision highlights and their counts, the ghosted robot, the plot axis, layers, camera
presets, the legend, keyboard playback, stale-state fixes, comparisons, the job queue and downloads."""

from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from app import timeline
from app.scene import CHOSEN_RGB, COLLIDE_RGB, FUTURE_RGB
from app.testing import ROOT, free_port, tiny_checkpoint

DEMO = ROOT / "sessions" / "demo-rope-hang"
pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not Path("/usr/bin/chromium").exists(), reason="needs Debian chromium"),
              pytest.mark.skipif(not (DEMO / "session.json").exists(), reason="needs the shipped demo-rope-hang session")]


from app.testing import wait_until as _until  # noqa: E402


@pytest.fixture(scope="module")
def ui(tmp_path_factory):
    import viser
    from playwright.sync_api import sync_playwright

    from app.screenshot import launch_chromium
    from app.service import Service
    from app.ui import InspectorUI

    root = tmp_path_factory.mktemp("inspector")
    shutil.copytree(DEMO, root / "sessions" / DEMO.name)
    if (DEMO.parent / "demo-granular" / "session.json").exists():
        shutil.copytree(DEMO.parent / "demo-granular", root / "sessions" / "demo-granular")
    tiny_checkpoint(root / "ck", name="tiny-rope", task="rope")  # drives rope and rope-hang
    svc = Service(root / "sessions", root / "ck")
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    insp = InspectorUI(server, svc)
    with sync_playwright() as pw:
        ctx, _ = launch_chromium(pw, user_data_dir=str(root / "profile"), viewport=(800, 500))
        page = ctx.pages[0] if ctx.pages else ctx.new_page()
        page.goto(f"http://127.0.0.1:{server.get_port()}/")
        cu = _until(lambda: next(iter(insp.clients.values()), None), what="client connect")
        _until(lambda: cu.sid is not None and cu.rollout_id is not None, what="session load")
        page.get_by_role("button", name="Apply preset").wait_for(timeout=60000)
        page.add_style_tag(content=".mantine-Notifications-root, .mantine-Notification-root {display: none !important}")
        yield cu, svc, page
        ctx.close()
    server.stop()
    svc.shutdown()


def _shot(page, name: str) -> None:
    """With DEFWAM_INSPECTOR_SHOTS=<dir>, keep a page screenshot (README material)."""
    import os

    d = os.environ.get("DEFWAM_INSPECTOR_SHOTS")
    if d:
        Path(d).mkdir(parents=True, exist_ok=True)
        size = page.viewport_size
        page.set_viewport_size({"width": 1500, "height": 850})
        page.wait_for_timeout(4000)
        page.screenshot(path=str(Path(d) / f"{name}.png"))
        page.set_viewport_size(size)


def _steered(svc, sid):
    return next(r for r in svc.get_session(sid)["rollouts"] if (r.get("steering") or {}).get("enabled"))


def _colliding_frame(cu):
    """(plan, imagination frame, step) of the first frame whose imagined futures collide."""
    a = cu.record
    cc = a["steer_collision_count"]
    p = int(np.flatnonzero(cc.sum(1) > 0)[0])
    step = int(np.flatnonzero(a["pred_index"] == p)[0])
    per = a["robot_collision"][p].sum(-1) + a["scene_collision"][p].sum(-1)  # (K, D, H)
    K, D, H = per.shape
    f = int(np.flatnonzero(per.reshape(K, D * H).sum(0) > 0)[0])
    return p, f, step


def test_default_rollout_is_the_steered_one_and_collisions_are_red_with_agreeing_counts(ui):
    cu, svc, page = ui
    st = _steered(svc, cu.sid)
    assert cu.rollout_id == st["id"] and st["steering"]["num_samples"] > 1  # not the K = 1 rollout
    cu.dd_robot_future.value = "predicted points"
    p, f, step = _colliding_frame(cu)
    cu.sl_step.value = step
    cu.sl_imag.value = f
    fut = cu.futures
    a = cu.record
    assert fut.plan == p and fut.frame == f
    D, H = a["robot_collision"].shape[2:4]
    rc = a["robot_collision"][p][:, f // H, f % H]
    sc = a["scene_collision"][p][:, f // H, f % H]
    here = rc.sum(1) + sc.sum(1)
    assert here.sum() > 0 and np.array_equal(fut.frame_counts, here)
    # per-sample totals: the steering criterion, equal to the per-frame flags summed over all frames
    assert np.array_equal(fut.collision_count, a["steer_collision_count"][p])
    assert np.array_equal(fut.counts_per_frame.sum(1), fut.collision_count)
    n = int((here > 0).sum())
    assert f"**{n} sample(s) colliding at this frame**" in cu.md_inspect.content
    assert f"collisions per sample (all frames): {a['steer_collision_count'][p].tolist()}" in cu.md_inspect.content
    # the colliding points are red in the scene state, the others keep their sample's colour
    for k in range(len(here)):
        col = np.asarray(cu.view._nodes[f"future/robot_{k}"].colors)
        red = (col == COLLIDE_RGB).all(1)
        assert np.array_equal(red, rc[k]), k
        base = CHOSEN_RGB if k == fut.chosen else FUTURE_RGB
        assert (col[~rc[k]] == base).all()
        scol = np.asarray(cu.view._nodes[f"future/scene_{k}"].colors)
        assert np.array_equal((scol == COLLIDE_RGB).all(1), sc[k])
    # the browser shows the same counts: the sample table lists one row per sample with its total
    page.get_by_role("tab", name="Inspect").click()
    _until(lambda: f"{n} sample(s) colliding at this frame" in page.inner_text("body"), what="count text in the page")
    rows = page.locator("table.defwam-samples tr").all_inner_texts()[1:]
    assert len(rows) == len(here)
    for k, row in enumerate(rows):
        cells = row.split("\t")
        assert cells[0].strip().endswith(f"#{k}") and int(cells[1]) == here[k] and int(cells[2]) == a["steer_collision_count"][p][k]
    # pixels: isolate the most colliding sample, frame the gripper; red appears with futures shown, not without
    k = int(np.argmax(here))
    page.get_by_role("button", name=str(k), exact=True).click()  # the "Samples" buttons isolate one
    _until(lambda: cu.dd_sample.value == cu.dd_sample.options[k + 1], what="sample isolated by its button")
    assert set(cu.view._nodes) >= {f"future/robot_{k}"} and f"future/robot_{(k + 1) % len(here)}" not in cu.view._nodes
    hit = cu.futures.robot[k][cu.futures.robot_collide[k]].mean(0)
    with cu.client.atomic():  # look at the collision from above the peg, robot hidden (it would occlude)
        cu.client.camera.look_at = tuple(hit)
        cu.client.camera.position = tuple(hit + np.array([0.15, -0.2, 0.25]))
    cu.cb_layers["robot"].value = False
    cu.cb_legend.value = False  # (its swatches are red too)

    def red_px():
        page.wait_for_timeout(800)
        from PIL import Image
        import io

        img = np.asarray(Image.open(io.BytesIO(page.locator("canvas").first.screenshot())).convert("RGB")).astype(int)
        img[-100:, :100] = 255  # the orientation gizmo's red x axis
        return int((np.abs(img - np.array(COLLIDE_RGB)).max(-1) < 30).sum())

    on = red_px()
    cu.cb_layers["futures"].value = False
    off = red_px()
    cu.cb_layers["futures"].value = True
    cu.cb_layers["robot"].value = True
    cu.cb_legend.value = True
    assert on > off + 15, (on, off)
    cu.camera_preset("frame")
    _shot(page, "inspector-collisions")
    cu.dd_sample.value = "all samples"


def test_ghosted_robot_future(ui):
    cu, svc, page = ui
    p, f, step = _colliding_frame(cu)
    cu.sl_step.value = step
    cu.sl_imag.value = 0
    page.get_by_role("tab", name="Inspect").click()
    page.get_by_label("Imagined robot", exact=True).click()
    page.get_by_role("option", name="ghost robot (IK meshes)").click()
    _until(lambda: cu.dd_robot_future.value.startswith("ghost") and "ghost/panda_hand" in cu.view._nodes, what="ghost drawn")
    fut = cu.futures
    K = len(fut.scene)
    hand = cu.view._nodes["ghost/panda_hand"]
    assert len(hand.batched_positions) == K and hand.opacity is not None and hand.opacity < 1
    assert len(cu.view._nodes["ghost/panda_link3"].batched_positions) == 1  # the arm only for the chosen sample
    # the chosen sample at the first imagination frame is the executed plan: the record's own IK solution
    from app import ghost

    gs = ghost.solver("gripper")
    T = gs.link_poses(cu.record["ik_q"][p][0][None])["panda_hand"][0]
    assert np.allclose(hand.batched_positions[fut.chosen], T[:3, 3], atol=1e-4)
    # the ghosts' IK fits the imagined points (the model's imagined hands are nearly rigid)
    assert cu.ghost_error is not None and cu.ghost_error < 0.03, cu.ghost_error
    # a ghost link is red where its own imagined points collide at this frame
    cu.sl_imag.value = f
    cu.camera_preset("frame")
    _shot(page, "inspector-ghost")
    hit = ghost.solver("gripper", cu.futures.robot.shape[1]).link_collisions(cu.futures.robot_collide)
    assert any(v.any() for v in hit.values())
    for link in ("panda_hand", "panda_leftfinger", "panda_rightfinger"):
        cols = np.asarray(cu.view._nodes[f"ghost/{link}"].batched_colors)
        for k in range(K):
            want = COLLIDE_RGB if hit[link][k] else (CHOSEN_RGB if k == fut.chosen else FUTURE_RGB)
            assert tuple(cols[k]) == tuple(want), (link, k)
    # raw predicted points instead: no ghost nodes, robot points for every sample
    cu.dd_robot_future.value = "predicted points"
    assert not any(k.startswith("ghost/") for k in cu.view._nodes)
    assert all(f"future/robot_{k}" in cu.view._nodes for k in range(K))
    cu.dd_robot_future.value = "ghost robot (IK meshes)"


def test_plot_marker_and_readable_axis(ui):
    cu, svc, page = ui
    page.get_by_role("tab", name="Inspect").click()
    cu.sl_step.value = 5
    gd = cu.record["goal_distance"]
    assert np.ptp(gd) < 1e-3  # the demo's distance barely moves: the case where ticks used to repeat
    lo, hi = cu.plot_range
    assert hi - lo >= 0.004 and lo <= gd.min() and hi >= gd.max()
    marker = np.asarray(cu.plot.data[2])
    assert np.flatnonzero(np.isfinite(marker)).tolist() == [5] and marker[5] == pytest.approx(gd[5])
    # the y-axis labels uPlot actually drew are all distinct
    labels = _until(lambda: page.evaluate(
        "() => { const u = Object.values((window.__viserTestpoints||{}).uplots||{}).map(x => x.chart)"
        ".filter(c => c.series.length >= 3 && c.axes[1]._values && (c.root.querySelector('.u-title') || {}).textContent"
        ".startsWith('Distance to goal')); return u.length ? u[0].axes[1]._values : null }"),
        what="uplot axis labels")
    assert len(labels) >= 3 and len(set(labels)) == len(labels), labels


def test_layers_camera_legend_and_keyboard(ui):
    cu, svc, page = ui
    legend = page.locator(".defwam-legend")
    assert legend.count() == 1 and "colliding (robot or scene)" in legend.inner_text()
    page.get_by_role("tab", name="View").click()
    page.get_by_label("Robot", exact=True).uncheck()
    _until(lambda: not any(v for k, v in cu.view.visible_nodes().items() if k.startswith("robot/")), what="robot hidden")
    assert cu.view.visible_nodes()["particles"]
    cu.cb_layers["ghost"].value = False  # (software WebGL: large translucent meshes filling a top view are slow)
    assert not any(v for k, v in cu.view.visible_nodes().items() if k.startswith("ghost/"))
    page.get_by_role("button", name="Side", exact=True).click()
    _until(lambda: abs(np.asarray(cu.client.camera.position)[2] - np.asarray(cu.client.camera.look_at)[2]) < 0.05, what="side camera")
    page.get_by_role("button", name="Top", exact=True).click()

    def is_top():
        pos, la = np.asarray(cu.client.camera.position), np.asarray(cu.client.camera.look_at)
        return pos[2] - la[2] > 0.3 and np.linalg.norm((pos - la)[:2]) < 0.1 * (pos[2] - la[2])

    _until(is_top, what="top-down camera")
    cu.camera_preset("frame")
    cu.cb_layers["robot"].value = True
    cu.cb_layers["ghost"].value = True
    assert all(v for k, v in cu.view.visible_nodes().items() if k.startswith(("robot/", "ghost/")))
    # keyboard: one key map (J / L step, U / I imagination frame, space or K plays); the arrow keys are the
    # camera's and step nothing (focus on the canvas, not an input)
    cu.cb_play.value = False
    cu.sl_step.value = 3
    page.mouse.click(700, 400)
    page.keyboard.press("l")
    _until(lambda: int(cu.sl_step.value) == 4, what="L steps")
    page.keyboard.press("j")
    page.keyboard.press("j")
    _until(lambda: int(cu.sl_step.value) == 2, what="J steps back")
    page.keyboard.press("ArrowRight")
    page.wait_for_timeout(700)
    assert int(cu.sl_step.value) == 2  # the arrow went to the camera only
    i0 = int(cu.sl_imag.value)
    page.keyboard.press("i")
    _until(lambda: int(cu.sl_imag.value) == min(i0 + 1, cu.sl_imag.max), what="I imagination frame")
    assert "J / L step" in cu.html_legend.content
    page.keyboard.press("Space")
    _until(lambda: cu.cb_play.value, what="space plays")
    _until(lambda: int(cu.sl_step.value) not in (2,), what="playback advances")
    page.keyboard.press("Space")
    _until(lambda: not cu.cb_play.value, what="space pauses")


def test_compare_two_rollouts(ui):
    cu, svc, page = ui
    rolls = svc.get_session(cu.sid)["rollouts"]
    other = next(r for r in rolls if r["id"] != cu.rollout_id)
    cu.sl_step.value = 10
    cu.dd_compare.value = next(o for o in cu.dd_compare.options if o.startswith(other["id"] + " "))
    _, rec = svc.rollout(cu.sid, other["id"])
    pts = np.asarray(cu.view._nodes["compare/other"].points, np.float32)
    assert np.allclose(pts, rec.arrays["scene_points"][10], atol=2e-3)  # viser keeps float16
    cu.cb_ov_start.value = True
    cu.cb_ov_final.value = True
    assert np.allclose(np.asarray(cu.view._nodes["compare/final"].points), cu.record["scene_points"][-1], atol=2e-3)
    assert np.allclose(np.asarray(cu.view._nodes["compare/start"].points), cu.record["scene_points"][0], atol=2e-3)
    page.get_by_role("tab", name="Inspect").click()
    cu.camera_preset("top")
    page.locator("table.defwam-compare").scroll_into_view_if_needed()
    _shot(page, "inspector-compare")
    txt = page.locator("table.defwam-compare").inner_text()
    assert cu.rollout_id in txt and other["id"] in txt and txt.count("fail") + txt.count("success") == 2
    assert len(cu.plot.data) == 4  # the compared rollout's distance curve too
    cu.dd_compare.value = "(none)"
    cu.cb_ov_start.value = cu.cb_ov_final.value = False
    assert not any(k.startswith("compare/") for k in cu.view._nodes)


def test_stale_state_jobs_and_downloads(ui):
    import viser.transforms  # noqa: F401

    cu, svc, page = ui
    demo_name = cu.meta["name"]
    # the goal used by a launched rollout is the goal as it is after undo, not the undone edit's label
    cu._safe(cu._on_preset)
    preset = cu.dd_preset.value
    cu._safe(cu._on_from_state)
    assert cu.goal_name() == "current state"
    # sculpt, then undo: the sculpt handle and its status go away
    cu.cb_sculpt.value = True
    g = cu.history.current
    cu._safe(cu._on_scene_click, SimpleNamespace(ray_origin=(g[5, 0], g[5, 1], 1.0), ray_direction=(0.0, 0.0, -1.0)))
    assert cu.sculpt_gizmo is not None and cu.sculpt_gizmo.visible
    cu._safe(cu._on_undo)
    assert not cu.sculpt_gizmo.visible and "sculpt" not in cu.md_status.content
    cu.cb_sculpt.value = False
    cu._safe(cu._on_undo)  # back to the preset
    assert cu.goal_name() == preset
    assert "checkpoint `tiny-rope`" in cu.md_ckpt.content and "no eval numbers" in cu.md_ckpt.content
    cu.sl_steps.value = 2
    cu.sl_k.value = 2
    cu.sl_depth.value = 1
    cu._safe(cu._on_launch)
    first = cu.job_id
    cu._safe(cu._on_launch)  # a second job waits in the queue (one worker): cancel it from the queue
    second = cu.job_id
    cu._refresh_jobs(force=True)
    sel = next(o for o in cu.dd_job.options if o.startswith(second))
    cu.dd_job.value = sel
    cu._safe(cu._on_cancel_selected)
    _until(lambda: svc.job(first)["status"] in ("done", "failed", "cancelled"), timeout=120, what="first job")
    assert svc.job(first)["status"] == "done", svc.job(first)
    assert svc.job(second)["status"] == "cancelled"
    rid = svc.job(first)["rollout_id"]
    assert svc.store.rollout_summary(cu.sid, rid)["goal_name"] == preset
    # the job table shows both outcomes
    page.get_by_role("tab", name="Rollout").click()
    _until(lambda: "cancelled" in page.locator("table.defwam-jobs").inner_text() and "done" in page.locator("table.defwam-jobs").inner_text(),
           what="job table")
    # the finished rollout is selected (the later job was cancelled), labelled with the goal it used
    _until(lambda: cu.rollout_id == rid, what="finished rollout selected")
    assert f"goal **{preset}**" in cu.md_metrics.content

    # downloads are downloads (not a toast with a link)
    page.get_by_role("tab", name="Goal").click()
    with page.expect_download(timeout=20000) as dl:
        page.get_by_role("button", name="Download goal .npy").click()
    d = dl.value
    assert d.suggested_filename == f"{cu.sid}-goal.npy"
    got = np.load(d.path(), allow_pickle=False)
    assert np.allclose(got, cu.history.current)

    # a new session is named for itself, not after the session loaded before it
    page.get_by_role("tab", name="Session").click()
    cu.dd_task.value = "rope"
    cu.num_seed.value = 5
    cu._safe(cu._on_new)
    assert cu.meta["task"] == "rope" and cu.meta["name"] == "rope seed 5" != demo_name
    assert cu.txt_name.value == "rope seed 5"


def test_finished_rollout_is_selected(ui):
    cu, svc, page = ui
    assert cu.meta["task"] == "rope"  # the session made by the previous test
    cu.sl_steps.value = 2
    cu.cb_steer.value = False
    cu._safe(cu._on_launch)
    jid = cu.job_id
    _until(lambda: svc.job(jid)["status"] in ("done", "failed", "cancelled"), timeout=120, what="job")
    assert svc.job(jid)["status"] == "done", svc.job(jid)
    rid = svc.job(jid)["rollout_id"]
    _until(lambda: cu.rollout_id == rid, what="rollout selected")
    assert cu.rollout_id == rid
    page.get_by_role("tab", name="Inspect").click()
    _until(lambda: rid in page.get_by_label("Rollout", exact=True).input_value(), what="dropdown shows the new rollout")


def test_sketch_becomes_a_goal(ui):
    from app import sketch

    cu, svc, page = ui
    assert cu.meta["task"] == "rope"
    page.get_by_role("tab", name="Goal").click()
    page.get_by_label("Sketch: click the table", exact=True).check()
    _until(lambda: cu.cb_sketch.value, what="sketch mode")
    cu.camera_preset("top")
    cu.cb_legend.value = False  # the floating legend would take clicks in its corner
    page.wait_for_timeout(500)
    box = page.locator("canvas").first.bounding_box()
    for i, (fx, fy) in enumerate(((0.3, 0.25), (0.6, 0.25), (0.6, 0.5))):  # an L drawn with the mouse on the table
        page.mouse.click(box["x"] + fx * box["width"], box["y"] + fy * box["height"])
        _until(lambda: len(getattr(cu, "sketch_points", [])) == i + 1, what=f"stroke point {i + 1} from a real click")
    cu.cb_legend.value = True
    stroke = np.asarray(cu.sketch_points)
    assert "goal/stroke" in cu.view._nodes
    page.get_by_role("button", name="Make goal", exact=True).click()
    _until(lambda: cu.history.label == "sketch", what="goal from the sketch")
    g = cu.history.current
    n = len(cu.state["scene_points"])
    length = sketch.rope_length(cu.state["scene_points"])
    assert g.shape == (n, 3)
    assert np.allclose(g[0, :2], stroke[0, :2], atol=1e-4)
    # the goal follows the stroke: every point within 1 mm of the polyline (or its straight continuation)
    legs = np.concatenate([stroke[:, :2], stroke[-1:, :2] + 2.0 * (stroke[-1:, :2] - stroke[-2:-1, :2])])

    def dist_to_polyline(p):
        d = []
        for a, b in zip(legs[:-1], legs[1:]):
            t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
            d.append(np.linalg.norm(p - (a + t * (b - a))))
        return min(d)

    assert max(dist_to_polyline(p) for p in g[:, :2]) < 1e-3
    arc = np.linalg.norm(np.diff(g, axis=0), axis=1).sum()
    assert arc == pytest.approx(length, rel=0.05)  # the rope's own length (corners cut a little)
    assert "goal/stroke" not in cu.view._nodes  # the stroke is consumed
    cu._safe(cu._on_undo)
    assert cu.history.label != "sketch"

    # a goal from typed text: a letter placed where asked
    cu.sl_scale.value, cu.sl_yaw.value = 1.0, 0
    cu.vec_place.value = (0.45, 0.1)
    box_in = page.locator("label", has_text="Goal from text").locator("xpath=ancestor::div[2]").locator("input")
    box_in.fill("w")
    box_in.press("Enter")
    _until(lambda: cu.txt_shape.value == "w", what="typed text reaches the server")
    page.get_by_role("button", name="Place text goal").click()
    _until(lambda: cu.history.label == "text W", what="goal from text")
    g = cu.history.current
    assert np.allclose(g[:, :2].mean(0), (0.45, 0.1), atol=2e-3) and len(g) == n
    from defwam.tasks import get_task

    want = get_task("rope").make_text_goal("W", n, **get_task("rope").preset_kwargs()).points  # the letter written
    assert np.allclose(g - g.mean(0), want - want.mean(0), atol=1e-4)  # the shape itself, only moved


def test_sand_footprint_sketch_becomes_a_goal(ui):
    cu, svc, page = ui
    if not svc.store.exists("demo-granular"):
        pytest.skip("no shipped demo-granular session")
    cu._safe(cu.load_session, "demo-granular")
    assert cu.meta["task"] == "granular"
    cu.cb_sketch.value = True
    corners = [(0.42, -0.08), (0.58, -0.08), (0.58, 0.08), (0.42, 0.08)]
    for x, y in corners:
        cu._safe(cu._on_scene_click, SimpleNamespace(ray_origin=(x, y, 1.0), ray_direction=(0.0, 0.0, -1.0)))
    assert len(cu.sketch_points) == 4
    assert "fills the footprint" in cu.md_status.content and "rope" not in cu.md_status.content  # (was "lays the rope")
    cu.sl_sketch_h.value = 0.03
    cu._safe(cu.sketch_to_goal)
    assert cu.history.label == "sketch", cu.md_status.content
    g = cu.history.current
    assert g.shape == cu.state["scene_points"].shape
    assert (g[:, 0] >= 0.42 - 1e-4).all() and (g[:, 0] <= 0.58 + 1e-4).all()
    assert (g[:, 1] >= -0.08 - 1e-4).all() and (g[:, 1] <= 0.08 + 1e-4).all()
    assert g[:, 2].max() <= 0.035 + 0.01 and np.ptp(g[:, 2]) > 0.02  # filled up to the sketch height
    cu.cb_sketch.value = False


def test_demo_sessions_stay_as_shipped_after_edits_and_rollouts_through_the_ui_and_rest(ui):
    from fastapi.testclient import TestClient

    from app.api import create_app

    cu, svc, page = ui
    demo = DEMO.name
    d = svc.store.root / demo
    before = {f.name: f.read_bytes() for f in (d / "session.json", d / "goal.npz", d / "state.npz")}
    n_roll = len(svc.get_session(demo)["rollouts"])
    cu._safe(cu.load_session, demo)
    assert cu.sid == demo
    # the UI: edit the goal and launch; the first change forks the demo and everything goes to the copy
    cu.dd_preset.value = next(p for p in cu.dd_preset.options if p != svc.get_session(demo)["goal_name"])
    cu._safe(cu._on_preset)
    cu.sl_steps.value = 2
    cu.cb_steer.value = False
    cu._safe(cu._on_launch)
    fork = cu.sid
    assert fork != demo and cu.meta["forked_from"] == demo and not cu.meta.get("demo")
    assert "demos stay as shipped" in cu.md_status.content
    _until(lambda: svc.job(cu.job_id)["status"] in ("done", "failed", "cancelled"), timeout=120, what="fork job")
    assert svc.job(cu.job_id)["status"] == "done"
    assert len(svc.get_session(fork)["rollouts"]) == n_roll + 1  # the demo's rollouts came along, plus the new one
    assert svc.get_session(fork)["goal_name"] == cu.dd_preset.value
    # REST: every write to the demo is 409 with the way out; a fork is 201 and writable
    with TestClient(create_app(svc), base_url="http://127.0.0.1") as c:
        for method, path, body in [("PATCH", f"/api/sessions/{demo}", {"name": "mine"}),
                                   ("PUT", f"/api/sessions/{demo}/goal", {"points": svc.session_arrays(demo)["goal"].tolist()}),
                                   ("POST", "/api/rollouts", {"session_id": demo, "max_steps": 1}),
                                   ("DELETE", f"/api/sessions/{demo}", None)]:
            r = c.request(method, path, json=body)
            assert r.status_code == 409 and "demo" in r.json()["detail"], (method, path, r.status_code, r.text)
        r = c.post(f"/api/sessions/{demo}/fork", json={"name": "my copy"})
        assert r.status_code == 201 and r.json()["name"] == "my copy" and r.json()["forked_from"] == demo, r.text
        assert c.patch(f"/api/sessions/{r.json()['id']}", json={"notes": "edited"}).status_code == 200
        assert c.post("/api/sessions/nosuch/fork", json={}).status_code == 404
    after = {f.name: f.read_bytes() for f in (d / "session.json", d / "goal.npz", d / "state.npz")}
    assert after == before  # byte for byte
    cu._safe(cu.load_session, demo)  # reopening the demo shows the shipped goal
    assert cu.meta["goal_name"] == svc.get_session(demo)["goal_name"] and np.allclose(cu.history.current, svc.session_arrays(demo)["goal"])


def test_cancel_running_rollout_cancels_the_running_job_not_the_last_launched(ui):
    cu, svc, page = ui
    cu._safe(cu._on_new)  # a fresh session of the task in the form (rope)
    cu.cb_steer.value = False
    cu.sl_steps.value = int(cu.sl_steps.max)
    cu._safe(cu._on_launch)
    first = cu.job_id
    _until(lambda: svc.job(first)["status"] == "running", timeout=60, what="first job running")
    cu.sl_steps.value = 2
    cu._safe(cu._on_launch)  # queued behind it (one worker)
    second = cu.job_id
    cu._safe(cu._on_cancel)
    _until(lambda: svc.job(first)["status"] in ("cancelled", "done", "failed"), timeout=120, what="first job ends")
    assert svc.job(first)["status"] == "cancelled", svc.job(first)
    _until(lambda: svc.job(second)["status"] in ("done", "failed", "cancelled"), timeout=120, what="second job")
    assert svc.job(second)["status"] == "done"  # the last launched one was not the one cancelled
