"""The inspector's view in a real browser (issue 26, items 2 and 4): a real viser server + InspectorUI, Debian
Chromium through Playwright, copies of the shipped rope-hang and sand demos, real clicks and keys, pixels read
from the page's canvas and from the exported PNG.

- the default view of a session frames the rope / sand with the arm out of the way (arm pixels, scene pixels);
- picking a sample steering rejected opens its first colliding frame, red on its ghost's colliding links;
- camera state per session: the Top preset's near-plane cut does not carry into the next session, and switching
  back restores it; "Follow gripper" follows the gripper and never leaves a blank view;
- the exported PNG honours the view: the Top preset's cut (the arm is not in it) and hidden layers.

Timings (printed, never asserted): pick -> red pixels, session switch -> restored camera."""

from __future__ import annotations

import io
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from app.scene import COLLIDE_RGB, GOAL_RGB, NEAR_DEFAULT, ROPE_RGB, SAND_RGB
from app.testing import ROOT, free_port, tiny_checkpoint

DEMOS = ROOT / "sessions"
pytestmark = [pytest.mark.browser,
              pytest.mark.skipif(not Path("/usr/bin/chromium").exists(), reason="needs Debian chromium"),
              pytest.mark.skipif(not all((DEMOS / d / "session.json").exists() for d in ("demo-rope-hang", "demo-granular")),
                                 reason="needs the shipped demo-rope-hang and demo-granular sessions")]

TIMINGS: dict = {}


from app.testing import wait_until as _until  # noqa: E402


@pytest.fixture(scope="module")
def ui(tmp_path_factory):
    import viser
    from playwright.sync_api import sync_playwright

    from app.screenshot import launch_chromium
    from app.service import Service
    from app.ui import InspectorUI

    root = tmp_path_factory.mktemp("view")
    for d in ("demo-rope-hang", "demo-granular"):
        shutil.copytree(DEMOS / d, root / "sessions" / d)
    tiny_checkpoint(root / "ck", name="tiny-rope", task="rope")
    svc = Service(root / "sessions", root / "ck")
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    insp = InspectorUI(server, svc)
    with sync_playwright() as pw:
        ctx, _ = launch_chromium(pw, user_data_dir=str(root / "profile"), viewport=(1000, 600))
        page = ctx.pages[0] if ctx.pages else ctx.new_page()
        page.goto(f"http://127.0.0.1:{server.get_port()}/")
        cu = _until(lambda: next(iter(insp.clients.values()), None), what="client connect")
        _until(lambda: cu.sid is not None, what="session load")
        reports = []  # the camera as the browser reports it (viser calls back on each of its camera messages)
        cu.client.camera.on_update(lambda cam: reports.append(
            (time.time(), np.asarray(cam.position, float).copy(), np.asarray(cam.look_at, float).copy(), float(cam.near))))
        cu._test_reports = reports
        page.get_by_role("button", name="Apply preset").wait_for(timeout=60000)
        page.add_style_tag(content=".mantine-Notifications-root, .mantine-Notification-root {display: none !important}")
        page.get_by_role("tab", name="View").click()
        page.get_by_label("Legend", exact=True).uncheck()  # its swatches carry the palette's colours
        _until(lambda: not cu.cb_legend.value, what="legend hidden")
        yield cu, svc, page
        ctx.close()
    server.stop()
    svc.shutdown()
    if TIMINGS:
        print("\nUI timings (load average %.2f %.2f %.2f):" % os.getloadavg(), TIMINGS)


def _canvas(page, settle_ms: int = 700) -> np.ndarray:
    from PIL import Image

    page.wait_for_timeout(settle_ms)
    img = np.asarray(Image.open(io.BytesIO(page.locator("canvas[data-engine]").first.screenshot())).convert("RGB")).astype(int)
    img[-110:, :110] = 255  # viser's orientation gizmo (its x axis is red)
    return img


def _png_rgb(data: bytes) -> np.ndarray:
    """A PNG as RGB on white (the capture's background is transparent)."""
    from PIL import Image

    im = Image.open(io.BytesIO(data)).convert("RGBA")
    bg = Image.new("RGBA", im.size, (255, 255, 255, 255))
    return np.asarray(Image.alpha_composite(bg, im).convert("RGB")).astype(int)


def _near(img, rgb, tol=40) -> np.ndarray:
    return np.abs(img - np.asarray(rgb)).max(-1) < tol


def _drawn(img) -> float:
    """Share of the picture that is drawn: far from the white background (the grid's light lines excluded)."""
    return float((np.abs(img - 255).max(-1) > 80).mean())


def _reddish(img) -> int:
    """Pixels of a red hue: the collision colour, opaque or through the translucent ghost (not the goal's
    magenta, whose blue is high)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(((r > 150) & (r - g > 45) & (r - b > 45)).sum())


def _camera_close(cu, cam, tol=2e-3, since: float | None = None) -> bool:
    """The camera is ``cam`` (position, look_at, near); with ``since``, as the browser reported it after then."""
    if since is None:
        c = cu.client.camera
        pos, look, near = np.asarray(c.position), np.asarray(c.look_at), float(c.near)
    else:
        rep = [r for r in cu._test_reports if r[0] > since]
        if not rep:
            return False
        _, pos, look, near = rep[-1]
    return (np.linalg.norm(pos - cam["position"]) < tol and np.linalg.norm(look - cam["look_at"]) < tol
            and abs(near - cam.get("near", NEAR_DEFAULT)) < 1e-3)


def _open_demo(cu, page, sid: str) -> None:
    name = cu.service.get_session(sid)["name"]
    page.get_by_role("button", name=f"Open demo: {name}").click()
    _until(lambda: cu.sid == sid and not cu._camera_pending, timeout=60, what=f"demo {sid} opened")


def test_default_view_frames_the_scene_with_the_arm_out_of_the_way(ui):
    from app.service import camera_default

    cu, svc, page = ui
    page.get_by_role("tab", name="View").click()
    page.get_by_label("Ghosted robot", exact=True).uncheck()  # the robot itself, not its imagined futures
    _until(lambda: not cu.view.layers["ghost"], what="ghost hidden")
    for sid, rgb in (("demo-granular", SAND_RGB), ("demo-rope-hang", ROPE_RGB)):
        t0 = time.time()
        _open_demo(cu, page, sid)
        want = cu.session_view(cu.meta, cu.state)
        _until(lambda: _camera_close(cu, want, since=t0), what="the default view reported by the browser")
        assert want["preset"] == "default"
        stock = {**camera_default(cu.meta["task"]), "near": NEAR_DEFAULT}
        out = {}
        for label, cam in (("default", want), ("stock", stock)):
            cu._set_camera(cam)
            _until(lambda: _camera_close(cu, cam), what=f"{label} camera")
            with_arm = _canvas(page)
            page.get_by_label("Robot", exact=True).uncheck()
            _until(lambda: not cu.cb_layers["robot"].value, what="robot hidden")
            without = _canvas(page)
            page.get_by_label("Robot", exact=True).check()
            _until(lambda: cu.cb_layers["robot"].value, what="robot shown")
            arm = float((np.abs(with_arm - without).max(-1) > 30).mean())  # pixels the arm changes
            ys, xs = np.nonzero(_near(without, rgb) | _near(without, GOAL_RGB))
            span = max(np.ptp(xs) / without.shape[1], np.ptp(ys) / without.shape[0]) if len(xs) else 0.0
            if os.environ.get("DEFWAM_VIEW_DEBUG"):
                from PIL import Image

                for tag, im in (("with", with_arm), ("without", without)):
                    Image.fromarray(im.astype(np.uint8)).save(f"{os.environ['DEFWAM_VIEW_DEBUG']}/{sid}-{label}-{tag}.png")
            scene_seen = int(_near(with_arm, rgb).sum())
            scene_all = int(_near(without, rgb).sum())
            out[label] = (round(arm, 3), scene_seen, scene_all, round(float(span), 2))
        TIMINGS[f"{sid} (arm share, scene px seen, scene px, scene+goal span): default / stock"] = (out["default"], out["stock"])
        arm, seen, total, span = out["default"]
        assert total > 300, out  # the rope / sand is in the picture
        assert seen >= 0.95 * total, out  # the arm hides (almost) none of it
        assert arm < 0.12, out  # and takes a small part of the view
        assert span > 0.4 and total >= out["stock"][2], out  # rope / sand and goal framed, at least as large as before
        cu._set_camera(want)
        _until(lambda: _camera_close(cu, want), what="default view back")
    page.get_by_label("Ghosted robot", exact=True).check()
    _until(lambda: cu.view.layers["ghost"], what="ghost shown")


def test_a_rejected_sample_opens_at_its_first_collision_red_on_its_ghost(ui):
    from app import ghost

    cu, svc, page = ui
    _open_demo(cu, page, "demo-rope-hang")  # the session shown again: its default view, the steered rollout
    _until(lambda: cu.rollout_id is not None and cu.futures is not None, what="steered rollout")
    assert int(cu.sl_step.value) == 0 and int(cu.sl_imag.value) == 0
    fut = cu.futures
    gs = ghost.solver(cu._kind(), fut.robot.shape[1])
    # a sample steering rejected for collisions of its own links, not colliding at the frame shown now
    from app import timeline

    cands = [k for k in range(len(fut.scene)) if fut.preselect_frame(k) not in (None, 0)
             and any(v[k] for v in gs.link_collisions(timeline.futures(cu.record, 0, fut.preselect_frame(k)).robot_collide).values())]
    assert cands, "the demo's first plan has no rejected sample with link collisions"
    k = max(cands, key=lambda j: int(timeline.futures(cu.record, 0, fut.preselect_frame(j)).robot_collide[j].sum()))
    first = fut.preselect_frame(k)
    # only the ghost can be red: the imagined points (red where they collide) hidden
    page.get_by_role("tab", name="View").click()
    page.get_by_label("Imagined futures", exact=True).uncheck()
    _until(lambda: not cu.view.layers["futures"], what="futures layer hidden")
    before = _reddish(_canvas(page))
    assert int(fut.frame_counts[k]) == 0
    page.get_by_role("tab", name="Inspect").click()
    t0 = time.perf_counter()
    page.get_by_role("button", name=str(k), exact=True).click()  # the "Samples" button isolates it
    TIMINGS["pick: Playwright click returns (s)"] = round(time.perf_counter() - t0, 3)
    reds = []

    def red_now():
        reds.append(_reddish(_canvas(page, settle_ms=0)))
        return reds[-1] > before + 40

    try:
        _until(red_now, timeout=30, what=f"red on the ghost of sample {k}")
    except AssertionError:
        page.screenshot(path="/tmp/helper26_red_fail.png")
        raise AssertionError(f"no red on the ghost of sample {k}: red px {reds[-3:]} (before {before}), frame "
                             f"{int(cu.sl_imag.value)} (want {first}), isolated {cu._isolated(len(fut.scene))}, "
                             f"status {cu.md_status.content!r}")
    TIMINGS["pick rejected sample -> red pixels (s)"] = round(time.perf_counter() - t0, 3)
    t1 = time.perf_counter()
    _canvas(page, settle_ms=0)
    TIMINGS["(one canvas screenshot, the poll's resolution (s))"] = round(time.perf_counter() - t1, 3)
    TIMINGS["(canvas polls until red)"] = len(reds)
    TIMINGS["pick -> scene update sent, server side (s)"] = round(cu.last_pick_redraw_s, 3)
    assert int(cu.sl_imag.value) == first and cu._isolated(len(fut.scene)) == k
    assert "showing its first colliding frame" in page.inner_text("body")
    now = cu.futures
    assert now.frame == first and now.frame_counts[k] > 0
    hit = gs.link_collisions(now.robot_collide)
    for link, flags in hit.items():
        col = tuple(np.asarray(cu.view._nodes[f"ghost/{link}"].batched_colors)[0])  # one instance: the isolated one
        assert (col == COLLIDE_RGB) == bool(flags[k]), (link, col)
    # the red is the ghost's: hiding the ghost layer takes it away
    page.get_by_role("tab", name="View").click()
    page.get_by_label("Ghosted robot", exact=True).uncheck()
    _until(lambda: not cu.view.layers["ghost"], what="ghost hidden")
    assert _reddish(_canvas(page)) <= before + 10
    # with the imagined points back, the colliding robot points are red too
    page.get_by_label("Imagined futures", exact=True).check()
    page.get_by_label("Ghosted robot", exact=True).check()
    _until(lambda: cu.view.layers["futures"] and cu.view.layers["ghost"], what="layers back")
    assert (np.asarray(cu.view._nodes[f"future/robot_{k}"].colors) == COLLIDE_RGB).all(1).sum() == now.robot_collide[k].sum()
    # the chosen sample keeps the frame
    cu.sl_imag.value = 0
    page.get_by_role("tab", name="Inspect").click()
    page.get_by_role("button", name=str(fut.chosen), exact=True).click()
    _until(lambda: cu._isolated(len(fut.scene)) == fut.chosen, what="chosen isolated")
    assert int(cu.sl_imag.value) == 0
    page.get_by_role("button", name="all", exact=True).click()
    _until(lambda: cu._isolated(len(fut.scene)) is None, what="all samples")


def test_top_cut_stays_with_its_session_and_is_restored_on_switching_back(ui):
    cu, svc, page = ui
    _open_demo(cu, page, "demo-rope-hang")
    page.get_by_role("tab", name="View").click()
    page.get_by_role("button", name="Top", exact=True).click()
    _until(lambda: float(cu.client.camera.near) > 0.05, what="the Top preset's near plane in the browser")
    top = cu.camera_state()
    assert top["preset"] == "top"
    t0, w0 = time.perf_counter(), time.time()
    _open_demo(cu, page, "demo-granular")
    want = cu.session_view(cu.meta, cu.state)
    _until(lambda: _camera_close(cu, want, since=w0), what="the sand demo's own view, near plane reset, in the browser")
    TIMINGS["open another session -> its camera reported by the browser (s)"] = round(time.perf_counter() - t0, 3)
    whole = _canvas(page)
    sand = int(_near(whole, SAND_RGB).sum())
    # the control: the same view with a near plane through the look-at point (what a carried-over cut did to the
    # old stock view: "the sand demo opened sliced in half") leaves far less sand in the picture
    half = float(np.linalg.norm(np.subtract(want["position"], want["look_at"])))

    def set_near(near):  # (with a camera move: a near plane alone does not make viser's canvas redraw)
        c = cu.client.camera
        with cu.client.atomic():
            c.near = near
            c.position = tuple(np.asarray(c.position) + [0.0, 0.0, 1e-3])
            c.look_at = tuple(want["look_at"])

    w1 = time.time()
    set_near(half)
    _until(lambda: any(r[0] > w1 and abs(r[3] - half) < 1e-3 for r in cu._test_reports), what="cut applied in the browser")
    sliced_img = _canvas(page)
    drawn, drawn_sliced = _drawn(whole), _drawn(sliced_img)
    if os.environ.get("DEFWAM_VIEW_DEBUG"):
        from PIL import Image

        Image.fromarray(sliced_img.astype(np.uint8)).save(f"{os.environ['DEFWAM_VIEW_DEBUG']}/sand-sliced.png")
        page.screenshot(path=f"{os.environ['DEFWAM_VIEW_DEBUG']}/sand-sliced-page.png")
    set_near(NEAR_DEFAULT)
    _until(lambda: float(cu.client.camera.near) < 0.02, what="cut removed")
    assert sand > 1000 and drawn > 0.2, (sand, drawn)  # the sand and its tray fill the view
    assert drawn_sliced < 0.75 * drawn, (drawn, drawn_sliced)  # (the measure sees a cut)
    # back to rope-hang through the session picker: its Top view, cut and all
    page.get_by_role("tab", name="Session").click()
    page.get_by_label("Session", exact=True).click()
    page.get_by_role("option", name="[demo-rope-hang]").click()
    t0, w0 = time.perf_counter(), time.time()
    page.get_by_role("button", name="Load session").click()
    _until(lambda: cu.sid == "demo-rope-hang" and _camera_close(cu, top, since=w0), what="rope-hang's Top view restored")
    TIMINGS["switch back -> restored Top view reported by the browser (s)"] = round(time.perf_counter() - t0, 3)
    assert cu._preset == "top"


def test_follow_gripper_follows_and_is_never_blank(ui):
    cu, svc, page = ui
    _until(lambda: cu.sid == "demo-rope-hang" and float(cu.client.camera.near) > 0.05, what="the Top view of rope-hang")
    page.get_by_role("tab", name="View").click()
    page.get_by_label("Follow gripper", exact=True).check()

    def on_tcp():
        c = cu.client.camera
        return np.linalg.norm(np.asarray(c.look_at) - cu._tcp()) < 1e-3 and float(c.near) < 0.02

    _until(on_tcp, what="camera on the gripper, near plane reset")
    img = _canvas(page)
    h, w = img.shape[:2]
    mid = img[h // 3: 2 * h // 3, w // 3: 2 * w // 3]
    assert img.std() > 10 and len(np.unique(img.reshape(-1, 3)[::7], axis=0)) > 50, "blank view"
    assert (np.abs(mid - 255).max(-1) > 25).mean() > 0.2, "nothing drawn where the gripper should be"
    # steps move the gripper; the camera goes with it
    tcps = [cu._tcp()]
    page.locator("canvas[data-engine]").first.click(position={"x": 40, "y": 40})
    for i in range(1, 4):
        page.keyboard.press("l")
        _until(lambda: int(cu.sl_step.value) == i, what=f"L -> step {i}")
        _until(on_tcp, what=f"camera on the gripper at step {i}")
        tcps.append(cu._tcp())
    assert np.linalg.norm(tcps[-1] - tcps[0]) > 1e-3  # the gripper did move (so the camera did)
    img = _canvas(page)
    assert img.std() > 10 and (np.abs(img[h // 3: 2 * h // 3, w // 3: 2 * w // 3] - 255).max(-1) > 25).mean() > 0.2
    # reopening the demo: its default view, not following, not blank
    w0 = time.time()
    _open_demo(cu, page, "demo-rope-hang")
    want = cu.session_view(cu.meta, cu.state)
    _until(lambda: _camera_close(cu, want, since=w0) and not cu.cb_follow.value, what="default view after reopening")
    img = _canvas(page)
    assert img.std() > 10 and int(_near(img, ROPE_RGB).sum()) > 300


def test_exported_png_honours_the_top_cut_and_hidden_layers(ui):
    cu, svc, page = ui
    _open_demo(cu, page, "demo-rope-hang")
    page.get_by_role("tab", name="View").click()
    page.get_by_label("Ghosted robot", exact=True).uncheck()  # the robot alone is what the Top cut removes here
    _until(lambda: not cu.view.layers["ghost"], what="ghost hidden")
    page.get_by_role("button", name="Top", exact=True).click()
    _until(lambda: float(cu.client.camera.near) > 0.05, what="Top cut")

    def export() -> np.ndarray:
        with page.expect_download(timeout=60000) as dl:
            page.get_by_role("button", name="Screenshot (PNG)").click()
        return _png_rgb(Path(dl.value.path()).read_bytes())

    shot = export()  # the session is a demo: the first screenshot forks it
    _until(lambda: not cu.meta.get("demo"), what="fork")
    info = svc.get_session(cu.sid)["screenshots"][-1]
    assert info["preset"] == "top" and info["camera"]["near"] > 0.05 and "ghost" in info["hidden_layers"]
    from app.screenshot import png_bytes

    c = cu.client.camera
    from app.ui import export_size

    W, H = export_size(c.image_width, c.image_height)
    assert shot.shape[:2] == (H, W) and abs(W / H - c.image_width / c.image_height) < 0.01  # the view's aspect
    plain = _png_rgb(png_bytes(cu.client.get_render(H, W, transport_format="png", timeout=60)))  # no cut: the old export
    page.get_by_label("Robot", exact=True).uncheck()
    _until(lambda: not cu.view.layers["robot"], what="robot hidden")
    no_robot = export()
    page.get_by_label("Robot", exact=True).check()
    arm_in_plain = float((np.abs(plain - no_robot).max(-1) > 40).mean())
    arm_in_shot = float((np.abs(shot - no_robot).max(-1) > 40).mean())
    TIMINGS["arm share of the Top PNG: exported / uncut capture"] = (round(arm_in_shot, 4), round(arm_in_plain, 4))
    assert arm_in_plain > 0.02, arm_in_plain  # uncut, the arm covers part of the top view
    assert arm_in_shot < 0.1 * arm_in_plain, (arm_in_shot, arm_in_plain)  # the export is cut like the view
    assert int(_near(shot, GOAL_RGB).sum()) > 30
    page.get_by_label("Goal", exact=True).uncheck()
    _until(lambda: not cu.view.layers["goal"], what="goal hidden")
    no_goal = export()
    assert int(_near(no_goal, GOAL_RGB).sum()) < 5  # a hidden layer stays hidden in the PNG
    page.get_by_label("Goal", exact=True).check()
    page.get_by_label("Ghosted robot", exact=True).check()


def test_letters_read_upright_in_the_top_view(ui):
    """A letter goal (x right, y up on the table) seen with the Top preset: its L stands upright in the picture,
    the bar on the left, the foot at the bottom (before, the Top view's up was +x and letters lay on their side)."""
    cu, svc, page = ui
    _open_demo(cu, page, "demo-rope-hang")
    page.get_by_role("tab", name="Goal").click()
    page.get_by_label("Preset", exact=True).click()
    page.get_by_role("option", name="letter-L", exact=True).click()
    page.get_by_role("button", name="Apply preset").click()
    _until(lambda: cu.history.label == "letter-L" or "letter-L" in str(cu.history.label), what="letter-L goal")
    hidden = ("robot", "scene", "obstacles", "futures", "ghost")
    for n in hidden:
        cu.cb_layers[n].value = False
    page.get_by_role("tab", name="View").click()
    page.get_by_role("button", name="Top", exact=True).click()
    _until(lambda: float(cu.client.camera.near) > 0.05, what="the Top preset in the browser")
    img = _canvas(page, settle_ms=1500)
    ys, xs = np.nonzero(_near(img, GOAL_RGB))
    for n in hidden:
        cu.cb_layers[n].value = True
    assert len(xs) > 200, len(xs)
    x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
    w, h = x1 - x0 + 1, y1 - y0 + 1
    assert h > 1.15 * w, (w, h)  # taller than wide: the bar stands (lying, the L was wider than tall)
    top = xs[ys < y0 + 0.3 * h]
    assert (top - x0).mean() < 0.3 * w, (top - x0).mean() / w  # the bar's upper part is at the left
    bottom = xs[ys > y1 - 0.1 * h]
    assert np.ptp(bottom) > 0.7 * w  # the foot runs along the bottom
