"""End-to-end in a real browser: Playwright drives Debian's Chromium against a real `defwam serve`.

Open the UI, load a demo session in one click, edit the goal (preset, undo/redo), launch a steered rollout,
scrub the timeline and imagination sliders, export a screenshot from the UI and through the REST API, and
check the PNGs are not blank and show the scene (pixel variance, the goal's magenta present).
"""

from __future__ import annotations

import io
import re
import time
from pathlib import Path

import numpy as np
import pytest

from app.scene import GOAL_RGB
from app.testing import Server, tiny_checkpoint

CHROMIUM = Path("/usr/bin/chromium")
pytestmark = [pytest.mark.browser, pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian chromium")]


def _png(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def _goal_pixels(img: np.ndarray, tol: int = 40) -> int:
    return int((np.abs(img.astype(int) - np.array(GOAL_RGB)).max(axis=-1) < tol).sum())


def _assert_scene_png(img: np.ndarray, min_goal_px: int = 30) -> None:
    assert img.ndim == 3 and img.shape[0] >= 100 and img.shape[1] >= 100
    assert img.std() > 10.0, "image is (nearly) blank"
    assert len(np.unique(img.reshape(-1, 3)[::7], axis=0)) > 50, "too few colours for a rendered scene"
    assert _goal_pixels(img) >= min_goal_px, "the goal (magenta) is not visible"


def _slider(page, label: str):
    fid = page.get_by_text(label, exact=True).first.get_attribute("for")
    return page.locator(f'[id="{fid}"]').get_by_role("slider")


def _wait_text(page, pattern: str, timeout: float = 60.0) -> str:
    t0 = time.time()
    rx = re.compile(pattern)
    while time.time() - t0 < timeout:
        txt = page.inner_text("body")
        if rx.search(txt):
            return txt
        page.wait_for_timeout(200)
    raise AssertionError(f"text {pattern!r} did not appear; page says:\n{page.inner_text('body')[:3000]}")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    import torch

    from app import demo
    from app.service import Service

    root = tmp_path_factory.mktemp("browser")
    ck = root / "checkpoints"
    tiny_checkpoint(ck)
    torch.set_num_threads(1)
    svc = Service(root / "sessions", ck)
    demo.generate(svc, tasks=["rope-hang"], max_steps=3, log=lambda *a: None)
    svc.shutdown()
    s = Server(root / "sessions", ck, screenshots=True)
    t0 = time.time()
    while not s.api.get("/api/health").json()["renderer"] and time.time() - t0 < 60:
        time.sleep(0.3)
    yield s, root
    s.stop()


def test_ui_end_to_end(served):
    from playwright.sync_api import sync_playwright

    from app.screenshot import launch_chromium

    server, root = served
    with sync_playwright() as pw:
        ctx, _ = launch_chromium(pw, user_data_dir=str(root / "profile"), viewport=(800, 500))
        try:
            page = ctx.pages[0] if ctx.pages else ctx.new_page()
            page.goto(server.ui_url)
            page.get_by_role("button", name="Apply preset").wait_for(timeout=60000)

            # one-click demo
            page.get_by_role("button", name=re.compile("Open demo: Rope-hang")).click()
            _wait_text(page, r"session Rope-hang: steering around the peg \(rope-hang")

            # edit the goal: a preset, then undo / redo
            page.get_by_label("Preset", exact=True).click()
            page.get_by_role("option", name="circle", exact=True).click()
            page.get_by_role("button", name="Apply preset").click()
            _wait_text(page, r"last edit: circle")
            page.get_by_role("button", name="Undo").click()
            _wait_text(page, r"last edit: initial")
            page.get_by_role("button", name="Redo").click()
            _wait_text(page, r"last edit: circle")
            # upload a goal file through the upload button's file input
            g = np.array(server.api.get("/api/sessions/demo-rope-hang/goal").json()["points"], np.float32) + [0.0, 0.02, 0.0]
            buf = io.BytesIO()
            np.save(buf, g)
            page.locator("input[type=file]").first.set_input_files(
                files=[{"name": "mygoal.npy", "mimeType": "application/octet-stream", "buffer": buf.getvalue()}])
            _wait_text(page, r"last edit: upload mygoal\.npy")

            # launch a short steered rollout
            page.get_by_role("tab", name="Rollout").click()
            steps = _slider(page, "Max steps")
            steps.focus()
            steps.press("Home")
            steps.press("ArrowRight")  # min 2 -> 3 steps
            page.get_by_role("button", name="Launch rollout").click()
            txt = _wait_text(page, r"done → rollout r[0-9a-f]+", timeout=120)
            rid = re.search(r"done → rollout (r[0-9a-f]+)", txt).group(1)
            # the demo stays as shipped: the first change went to a working copy, and everything after it too
            import json as _json

            forks = [p.parent.name for p in (root / "sessions").glob("*/session.json")
                     if _json.loads(p.read_text()).get("forked_from") == "demo-rope-hang"]
            assert len(forks) == 1, forks
            sid = forks[0]
            assert rid not in [r["id"] for r in server.api.get("/api/sessions/demo-rope-hang").json()["rollouts"]]

            # scrub the timeline and the imagination depth
            page.get_by_role("tab", name="Inspect").click()
            step = _slider(page, "Step")
            step.focus()
            for _ in range(2):
                step.press("ArrowRight")
            _wait_text(page, r"step 2: distance \d")
            imag = _slider(page, "Imagination depth")
            imag.focus()
            for _ in range(3):
                imag.press("ArrowRight")
            _wait_text(page, r"frame 4/8 · K=6")

            # screenshot from the UI: rendered by this browser, saved into the session (and offered for download)
            page.get_by_role("tab", name="View").click()
            with page.expect_download(timeout=60000) as dl:  # saved into the session and downloaded
                page.get_by_role("button", name="Screenshot (PNG)").click()
            assert dl.value.suggested_filename.endswith(".png")
            txt = _wait_text(page, r"saved ui-[0-9-]+\.png into the session")
            assert page.get_by_role("img", name="last screenshot").count() + page.locator("img").count() >= 1
            name = re.search(r"saved (ui-[0-9-]+)\.png", txt).group(1)
            meta = server.api.get(f"/api/sessions/{sid}").json()
            info = next(s for s in meta["screenshots"] if s["name"] == name)
            assert info["rollout_id"] == rid and info["step"] == 2 and info["depth"] == 3
            shot = server.api.get(f"/api/sessions/{sid}/screenshots/{name}")
            assert shot.status_code == 200 and shot.headers["content-type"] == "image/png"
            _assert_scene_png(_png(shot.content))
            assert rid in [r["id"] for r in meta["rollouts"]]

            # a page screenshot with viser's software-WebGL notice hidden
            page.add_style_tag(content=".mantine-Notifications-root, .mantine-Notification-root {display: none !important}")
            page.wait_for_timeout(300)
            full = _png(page.screenshot())
            _assert_scene_png(full)
        finally:
            ctx.close()

    # the REST screenshot of the same rollout, step and imagination frame through the headless renderer
    r = server.api.post("/api/screenshots", json={"session_id": sid, "rollout_id": rid, "step": 2, "depth": 3,
                                                  "width": 960, "height": 540})
    assert r.status_code == 200, r.text
    img = _png(r.content)
    assert img.shape == (540, 960, 3)
    _assert_scene_png(img)
    # a different camera gives a different picture; out-of-range steps are refused before rendering
    r2 = server.api.post("/api/screenshots", json={"session_id": sid, "rollout_id": rid, "step": 2,
                                                   "camera": {"position": [0.5, -0.01, 1.2], "look_at": [0.5, 0.0, 0.0]},
                                                   "width": 960, "height": 540})
    assert r2.status_code == 200 and np.abs(_png(r2.content).astype(int) - img).mean() > 3
    bad = server.api.post("/api/screenshots", json={"session_id": sid, "rollout_id": rid, "step": 999})
    assert bad.status_code == 422 and "step" in bad.json()["detail"]
    saved = server.api.get(r.headers["x-screenshot"])
    assert saved.status_code == 200 and saved.content == r.content
    # a demo is rendered but never changed: no copy is kept in it
    shots = len(server.api.get("/api/sessions/demo-rope-hang").json()["screenshots"])
    r3 = server.api.post("/api/screenshots", json={"session_id": "demo-rope-hang", "width": 320, "height": 180})
    assert r3.status_code == 200 and "x-screenshot" not in r3.headers
    assert len(server.api.get("/api/sessions/demo-rope-hang").json()["screenshots"]) == shots
