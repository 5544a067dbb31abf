"""Issue 26, "Goals beyond presets": free-text goals. The stroke font (A-Z, 0-9), the rope writing a word with its
whole length at its rest spacing (real task objects: rope, rope-hang), sand ridges along the strokes (granular),
the refusals (bad characters, a word too long for the rope / tray, one larger than the workspace), the one
service function and its REST route through the real FastAPI app over a real Service (real simulator resets)."""

from __future__ import annotations

import numpy as np
import pytest

from app import sketch
from defwam.tasks import get_task, presets
from defwam.tasks import text_goal as tg

WS = presets.workspace()


def _task_goal(task: str, text: str, **kw):
    t = get_task(task)
    return t.make_text_goal(text, t.num_particles(), **{**t.preset_kwargs(), **kw})


def _dist_to_polyline(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    return presets._stroke_distance(np.asarray(xy, np.float64), np.asarray(poly, np.float64))


# ---------------------------------------------------------------------------------------------- font
def test_font_covers_letters_and_digits_and_keeps_the_preset_letters():
    assert set(tg.GLYPHS) == set("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789")
    for c, strokes in tg.GLYPHS.items():
        assert strokes and all(len(s) >= 2 for s in strokes), c
        pts = np.concatenate([np.asarray(s) for s in strokes])
        assert (pts >= -0.5 - 1e-9).all() and (pts <= 0.5 + 1e-9).all(), c   # the unit box
        assert np.ptp(pts[:, 1]) > 0.9, c                                     # cap height ~1
    for c, poly in presets.LETTER_STROKES.items():                           # the 10 preset letters, as they are
        assert tg.GLYPHS[c] == [[tuple(map(float, p)) for p in poly]], c
    assert presets.LETTER_STROKES["W"][0] == (-0.5, 0.5) and len(presets.LETTER_STROKES) == 10


def test_normalize_text_and_bad_characters():
    assert tg.normalize_text("  def   w ") == "DEF W"
    with pytest.raises(ValueError, match=r"no glyph: '!' '#' 'É'"):
        tg.normalize_text("dÉf#!")
    for bad, word in (("", "empty"), ("   ", "empty"), ("ABCDEFGHIJKLM", "at most 12"), (3, "string")):
        with pytest.raises(ValueError, match=word):
            tg.normalize_text(bad)


def test_layout_spaces_glyphs_left_to_right():
    g = tg.layout("DEF")
    xs = [(np.concatenate(s)[:, 0].min(), np.concatenate(s)[:, 0].max()) for s in g]
    assert len(g) == 3 and all(b[0] - a[1] == pytest.approx(tg.LETTER_GAP) for a, b in zip(xs, xs[1:]))
    allp = np.concatenate([s for gl in g for s in gl])
    assert np.allclose(allp.min(0) + allp.max(0), 0.0)                       # centred
    wide = tg.layout("D F")
    gap = np.concatenate(wide[1])[:, 0].min() - np.concatenate(wide[0])[:, 0].max()
    assert gap == pytest.approx(tg.LETTER_GAP + tg.SPACE_WIDTH)


# ---------------------------------------------------------------------------------------------- rope
@pytest.mark.parametrize("task", ["rope", "rope-hang"])
def test_rope_writes_def_with_its_whole_length(task):
    t = get_task(task)
    cfg = t.env_config()
    n, L, r = t.num_particles(cfg), float(cfg.rope.length), float(cfg.rope.radius)
    g = _task_goal(task, "def")
    p = g.points
    assert p.shape == (n, 3) and p.dtype == np.float32 and g.text == "DEF"
    gaps = np.linalg.norm(np.diff(p.astype(np.float64), axis=0), axis=1)
    assert np.allclose(gaps, L / (n - 1), rtol=1e-4)                         # the rope's rest spacing, every bead
    assert gaps.sum() == pytest.approx(L, rel=1e-4)                          # the whole rope, no more
    assert np.allclose(p[:, 2], r) and (p[:, :2] >= WS[0, :2] + r - 1e-6).all() and (p[:, :2] <= WS[1, :2] - r + 1e-6).all()
    assert g.letter_height >= tg.ROPE_MIN_LETTER_BEADS * 2 * r               # legible: >= 4 bead diameters
    assert g.letter_height == pytest.approx(0.0499, abs=5e-4)                # measured: 5.0 cm for the 0.5 m rope
    # every bead lies on the word's one polyline (rope_path scaled by the letter height, moved as a whole)
    path = tg.rope_path("DEF") * g.letter_height
    path = path - path[0] + p[0, :2]
    assert _dist_to_polyline(p[:, :2], path).max() < 1e-5
    assert g.path_length >= L                                                # corners are cut, never stretched
    assert np.allclose(p[:, :2].mean(0), WS.mean(0)[:2], atol=1e-5)          # centroid at the workspace centre
    box = np.ptp(p[:, :2], axis=0)
    lay = np.ptp(np.concatenate([s for gl in tg.layout("DEF") for s in gl]), axis=0) * g.letter_height
    assert np.allclose(box, lay, atol=2 * r)                                 # three letters side by side


def test_rope_w_is_the_preset_letter_at_rest_spacing():
    g = _task_goal("rope", "W")
    p = g.points.astype(np.float64)
    poly = np.asarray(presets.LETTER_STROKES["W"]) * g.letter_height
    poly = poly - poly[0] + p[0, :2]
    assert _dist_to_polyline(p[:, :2], poly).max() < 1e-5                   # on the preset's own polyline
    assert np.allclose(np.linalg.norm(np.diff(p, axis=0), axis=1), 0.5 / 79, rtol=1e-4)
    tg.check_rope_goal(p, 0.5, 0.005)
    # the preset (arc-length resampling) cuts W's sharp corners into short links: not the rope's spacing
    with pytest.raises(ValueError, match="rest spacing"):
        tg.check_rope_goal(presets.rope_preset("letter-W", 80, rope_length=0.5, bead_radius=0.005), 0.5, 0.005)


def test_rope_refuses_a_word_too_long_to_write_legibly():
    with pytest.raises(ValueError) as e:
        _task_goal("rope", "defwam")
    msg = str(e.value)
    assert "too long for the rope" in msg and "2.8 cm high" in msg and "4.0 cm minimum" in msg
    assert "at most 3 character(s) of it legibly ('DEF')" in msg
    # a longer rope writes it
    g = get_task("rope").make_text_goal("defwam", 160, rope_length=1.0, bead_radius=0.005)
    assert g.letter_height >= 0.04 and len(g.points) == 160


def test_rope_word_must_fit_the_workspace_without_shrinking():
    g = _task_goal("rope", "I")                                              # a 0.5 m stroke fits y (0.6 m) ...
    assert np.ptp(g.points[:, 1]) == pytest.approx(0.5, abs=1e-4)
    with pytest.raises(ValueError, match="larger than the 0.390 x 0.590 m"):  # ... not x (0.4 m)
        _task_goal("rope", "I", yaw=np.pi / 2)
    edge = _task_goal("rope", "DEF", center=(0.69, 0.29))                    # near a corner: shifted in, not shrunk
    e = edge.points
    assert (e[:, 0] <= WS[1, 0] - 0.005 + 1e-6).all() and (e[:, 1] <= WS[1, 1] - 0.005 + 1e-6).all()
    assert np.allclose(np.linalg.norm(np.diff(e, axis=0), axis=1), 0.5 / 79, rtol=1e-4)
    rot = _task_goal("rope", "DEF", yaw=np.radians(90))
    assert np.ptp(rot.points[:, 1]) > np.ptp(rot.points[:, 0])               # rotated: the word runs along y
    with pytest.raises(ValueError, match="scale"):
        _task_goal("rope", "DEF", scale=0.8)


def test_retraced_bars_are_counted_as_self_overlaps():
    assert _task_goal("rope", "I").overlaps == 0                                # one straight stroke
    g = _task_goal("rope", "E")                                              # the middle bar is laid twice
    p = g.points.astype(np.float64)
    gap = int(np.ceil(2 * 0.005 / (0.5 / 79))) + 1                           # as defwam.sim.rope's self-collision
    i, j = np.triu_indices(len(p), gap)
    close = np.linalg.norm(p[i] - p[j], axis=1) < 0.01
    assert g.overlaps == close.sum() > 0
    mid_y = np.asarray(g.origin)[1]                                          # the bar is at the layout's y = 0
    assert np.all(np.abs(p[np.r_[i[close], j[close]], 1] - mid_y) < 0.005 + 1e-6)


def test_check_rope_goal_catches_a_stretched_or_misplaced_rope():
    p = _task_goal("rope", "DEF").points
    with pytest.raises(ValueError, match="rest spacing"):
        tg.check_rope_goal(p * np.array([1.1, 1.1, 1.0], np.float32), 0.5, 0.005)
    with pytest.raises(ValueError, match="outside the workspace"):
        tg.check_rope_goal(p + np.array([0.3, 0, 0], np.float32), 0.5, 0.005)
    with pytest.raises(ValueError, match="below the table"):
        tg.check_rope_goal(p - np.array([0, 0, 0.004], np.float32), 0.5, 0.005)


# ---------------------------------------------------------------------------------------------- sand
def test_sand_writes_def_as_ridges_with_the_sands_volume():
    t = get_task("granular")
    kw = t.preset_kwargs()
    box = np.asarray(kw["box"])
    n, gs = t.num_particles(), kw["grain_spacing"]
    g = _task_goal("granular", "DEF", seed=3)
    p = g.points
    assert p.shape == (n, 3) and (p >= box[0] - 1e-6).all() and (p <= box[1] + 1e-6).all()
    assert g.volume == pytest.approx(n * gs**3, rel=1e-6)                    # matched to the sand, as the presets
    assert g.letter_height >= tg.SAND_MIN_LETTER_GRAINS * gs and g.letter_height == pytest.approx(0.089, abs=1e-3)
    # the sand lies on the strokes: 99 % of the points within a ridge half-width (+ a grid cell) of one
    strokes = [s * g.letter_height + np.asarray(g.origin) for gl in tg.layout("DEF") for s in gl]
    d = np.min([_dist_to_polyline(p[:, :2], s) for s in strokes], axis=0)
    assert np.quantile(d, 0.99) < g.ridge_half_width + 0.004 and np.median(d) < 0.6 * g.ridge_half_width
    assert np.allclose(_task_goal("granular", "DEF", seed=3).points, p)          # seeded
    assert not np.allclose(_task_goal("granular", "DEF", seed=4).points, p)
    big = _task_goal("granular", "DEF", scale=0.7)
    assert big.letter_height == pytest.approx(0.7 * g.letter_height)
    with pytest.raises(ValueError, match="larger than"):
        _task_goal("granular", "DEF", scale=1.3)


def test_sand_draws_no_pen_up_moves():
    g = _task_goal("granular", "LI")
    lay = tg.layout("LI")
    l_foot, i_foot = lay[0][0][-1], lay[1][0][-1]                            # L's right end, I's bottom (baseline)
    assert l_foot[1] == i_foot[1] == -0.5 and i_foot[0] - l_foot[0] == pytest.approx(tg.LETTER_GAP)
    gap = (l_foot + i_foot) / 2 * g.letter_height + np.asarray(g.origin)     # where the rope's connector would run
    assert np.linalg.norm(g.points[:, :2] - gap, axis=1).min() > 0.5 * tg.LETTER_GAP * g.letter_height - g.ridge_half_width
    rope = _task_goal("rope", "LI")                                          # the rope does run there
    assert np.linalg.norm(rope.points[:, :2] - (gap - np.asarray(g.origin)) / g.letter_height * rope.letter_height
                          - np.asarray(rope.origin), axis=1).min() < 0.5 * 0.5 / 79


def test_sand_refuses_a_word_too_long_for_the_tray():
    with pytest.raises(ValueError, match=r"too long for the tray.*at most 4 character\(s\) of it fit \('DEFW'\)"):
        _task_goal("granular", "defwam")


# ---------------------------------------------------------------------------------------------- what typed text means
def test_preset_or_text():
    rope, sand = get_task("rope").preset_names(), get_task("granular").preset_names()
    assert sketch.preset_or_text("CIRCLE", rope) == ("preset", "circle")
    assert sketch.preset_or_text("U", rope) == ("preset", "U")                   # the preset U, not the letter
    assert sketch.preset_or_text(" Letter  w ", rope) == ("preset", "letter-W")
    assert sketch.preset_or_text("letter-Z", sand) == ("preset", "letter-Z")
    assert sketch.preset_or_text("w", rope) == ("text", "w")                     # a bare letter is text now
    assert sketch.preset_or_text("letter q", rope) == ("text", "Q")
    assert sketch.preset_or_text("def", rope) == ("text", "def")
    assert sketch.preset_or_text("U", sand) == ("text", "U")                     # sand has no U preset
    with pytest.raises(ValueError, match="type a goal"):
        sketch.preset_or_text("  ", rope)


# ---------------------------------------------------------------------------------------------- service + REST
@pytest.fixture(scope="module")
def client(tmp_path_factory, request):
    import torch
    from fastapi.testclient import TestClient

    from app.api import create_app
    from app.service import Service

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("text")
    svc = Service(root / "sessions", root / "ck")
    request.addfinalizer(lambda: svc.shutdown(timeout=5))
    with TestClient(create_app(svc), base_url="http://127.0.0.1") as c:
        yield c, svc


def test_text_goal_over_http(client):
    c, svc = client
    rope = c.post("/api/sessions", json={"task": "rope", "seed": 1}).json()["id"]
    before = c.get(f"/api/sessions/{rope}").json()["goal_name"]
    r = c.post(f"/api/sessions/{rope}/goal/text", json={"text": "DEF"})
    assert r.status_code == 200, r.text
    out = r.json()
    pts = np.asarray(out["points"])
    assert pts.shape == (80, 3) and out["num_points"] == 80 and out["saved"] is False
    assert out["kind"] == "text" and out["name"] == "text DEF" and out["info"]["letter_height"] >= 0.04
    assert np.allclose(np.linalg.norm(np.diff(pts, axis=0), axis=1), out["info"]["rest_spacing"], rtol=1e-4)
    assert np.allclose(pts, _task_goal("rope", "DEF").points, atol=1e-6)    # the task's own goal, nothing changed
    assert c.get(f"/api/sessions/{rope}").json()["goal_name"] == before     # not saved
    r = c.post(f"/api/sessions/{rope}/goal/text", json={"text": "def", "center": [0.45, 0.1], "yaw_deg": 30, "save": True})
    assert r.status_code == 200, r.text
    assert np.allclose(np.asarray(r.json()["points"])[:, :2].mean(0), [0.45, 0.1], atol=1e-5)
    assert c.get(f"/api/sessions/{rope}").json()["goal_name"] == "text DEF"
    assert np.allclose(c.get(f"/api/sessions/{rope}/goal").json()["points"], r.json()["points"], atol=1e-6)
    # a preset name wins
    r = c.post(f"/api/sessions/{rope}/goal/text", json={"text": "Circle", "center": [0.5, -0.1]})
    assert r.status_code == 200 and r.json()["kind"] == "preset" and r.json()["name"] == "text circle"
    assert np.allclose(np.asarray(r.json()["points"])[:, :2].mean(0), [0.5, -0.1], atol=1e-5)
    # refusals: 422 with the reason
    for body, word in (({"text": "DE#F"}, "'#'"), ({"text": "defwam"}, "at most 3 character"),
                       ({"text": "DEF", "scale": 0.8}, "scale"), ({"text": "DEF", "center": [2.0, 0.0]}, "workspace"),
                       ({"text": "I", "yaw_deg": 90}, "larger than"), ({"text": ""}, "text"),
                       ({"text": "DEF", "extra": 1}, "extra"), ({"text": 5}, "text"), ({"text": "DEF", "seed": -1}, "seed"),
                       ({"text": "DEF", "save": "yes"}, "save")):
        r = c.post(f"/api/sessions/{rope}/goal/text", json=body)
        assert r.status_code == 422 and word in r.json()["detail"], (body, r.text)
    assert c.post("/api/sessions/nosuch/goal/text", json={"text": "DEF"}).status_code == 404
    assert "/api/sessions/{sid}/goal/text" in c.get("/openapi.json").json()["paths"]
    # sand
    sand = c.post("/api/sessions", json={"task": "granular", "seed": 0}).json()["id"]
    r = c.post(f"/api/sessions/{sand}/goal/text", json={"text": "DEF", "seed": 2})
    assert r.status_code == 200, r.text
    assert r.json()["num_points"] == 3000 and r.json()["info"]["ridge_half_width"] > 0
    r = c.post(f"/api/sessions/{sand}/goal/text", json={"text": "defwam"})
    assert r.status_code == 422 and "too long for the tray" in r.json()["detail"]


def test_text_goal_leaves_a_demo_session_as_shipped(client):
    c, svc = client
    sid = c.post("/api/sessions", json={"task": "rope", "seed": 0, "goal_preset": "line"}).json()["id"]
    svc.store.update_meta(sid, lambda m: m.update(demo=True))
    goal = c.get(f"/api/sessions/{sid}/goal").json()["points"]
    r = c.post(f"/api/sessions/{sid}/goal/text", json={"text": "DEF"})         # computing is reading: allowed
    assert r.status_code == 200 and r.json()["saved"] is False
    r = c.post(f"/api/sessions/{sid}/goal/text", json={"text": "DEF", "save": True})
    assert r.status_code == 409 and "demo" in r.json()["detail"]
    assert c.get(f"/api/sessions/{sid}/goal").json()["points"] == goal
    assert c.get(f"/api/sessions/{sid}").json()["goal_name"] == "line"
