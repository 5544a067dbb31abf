"""The viser inspector: goal authoring, rollout launch, timeline scrubbing and the steering inspector.

A thin face over :class:`app.service.Service`: every browser tab gets its own :class:`ClientUI` (its own GUI
panel and scene, on ``client.gui`` / ``client.scene``), so several users (and the headless screenshot
client) never disturb each other. All callbacks are plain ``def`` (viser runs them in its thread pool);
nothing here calls ``get_render`` from an ``async`` callback.

What a researcher sees (issue 17):

- Imagined futures at the chosen imagination frame: the scene points of every sample (chosen green, others
  lilac, points colliding at that frame red, robot and scene alike) and the imagined robot as a ghosted
  robot (the IK solution's meshes, translucent; :mod:`app.ghost`), or as raw predicted points.
- A per-sample list (collisions at this frame / in total, first colliding frame, why it was chosen or
  rejected); a sample can be isolated, and a sample steering rejected for collisions opens at its first colliding
  frame. Ghost links are red where their own imagined points collide.
- Camera presets (top, side, frame scene + goal, gripper; follow gripper), a camera per session (left and
  restored on switching; a preset's near-plane cut stays with its view), a default view that frames the rope /
  sand with the arm out of the way (:func:`app.scene.default_view`), PNG export of the view as the user has it
  (hidden layers, the near-plane cut), per-layer visibility, a legend
  floating in the view, keyboard playback (space or K: play/pause, J / L: step, U / I: imagination frame;
  viser's command palette hotkeys), a goal-distance plot with a current-step marker and a readable axis, a
  step slider under it marked at steps whose futures collide.
- A second rollout overlaid for comparison (its state at the same step, the start and final states, success
  or fail badges), a job queue with progress, cancel and errors.
"""

from __future__ import annotations

import io
import threading
import time
import traceback

import numpy as np

from app import goal_edit, timeline
from defwam.tasks import get_task, task_names
from app.scene import (CHOSEN_RGB, COLLIDE_RGB, COMPARE_RGB, FINAL_RGB, FUTURE_RGB, GOAL_RGB, LAYERS, LEGEND, NEAR_DEFAULT,
                       START_RGB, SceneView, arm_surface_points, camera_preset, default_view)
from app.schemas import Steering
from app.service import NotFound, Service, ServiceError

_HEX_GOAL = "#%02x%02x%02x" % GOAL_RGB
INITIAL = "(initial state)"
NO_COMPARE = "(none)"
ALL_SAMPLES = "all samples"
ROBOT_FUTURE_MODES = ("ghost robot (IK meshes)", "predicted points", "off")
CAMERA_PRESETS = ("Top", "Side", "Frame", "Gripper")
TRANSPORT = ("«", "‹", "play/pause", "›", "»")  # first, back one, play/pause, forward one, last
LAYER_LABELS = {"robot": "Robot", "scene": "Rope / sand", "goal": "Goal", "obstacles": "Obstacles",
                "futures": "Imagined futures", "ghost": "Ghosted robot", "table": "Table + workspace",
                "compare": "Comparison overlays"}
FINISHED = ("done", "failed", "cancelled")


def _hex(rgb) -> str:
    return "#%02x%02x%02x" % tuple(int(c) for c in rgb)


def _label(meta: dict) -> str:
    star = "★ " if meta.get("demo") else ""
    return f"{star}{meta.get('name') or meta['id']} [{meta['id']}]"


def _id_from_label(label: str) -> str | None:
    if "[" in label and label.endswith("]"):
        return label.rsplit("[", 1)[1][:-1]
    return None


def steering_of(r: dict) -> Steering | None:
    """The :class:`~app.schemas.Steering` of a rollout summary / job record (stored with ``samples``, or
    ``num_samples`` by older servers), or None when it has none or it cannot be read."""
    try:
        return Steering.parse(r.get("steering")) if r.get("steering") is not None else None
    except ValueError:
        return None


def _steered(r: dict) -> bool:
    st = steering_of(r)
    return st is not None and st.enabled and st.samples > 1


def _steer_text(r: dict, fmt: str = "steer K={k}") -> str:
    st = steering_of(r)
    return fmt.format(k=st.samples, d=st.depth) if st is not None and st.enabled else "no steering"


def rollout_label(r: dict) -> str:
    """Dropdown label of a rollout summary: id first (the UI parses it back), goal, seed, steering K."""
    steer = f" · {_steer_text(r)}"
    return f"{r['id']} · goal {r.get('goal_name', '')} · seed {r.get('seed')}{steer}"


def default_rollout(rollouts: list[dict]) -> str | None:
    """The rollout a session opens at: the newest steered one with K > 1 (its steering inspector has
    something to show), else the newest."""
    if not rollouts:
        return None
    steered = [r for r in rollouts if _steered(r)]
    return (steered or rollouts)[-1]["id"]


def outcome_badge(metrics: dict | None) -> str:
    """HTML badge: success / fail where the task defines success (rope-hang), else improved / not improved."""
    m = metrics or {}
    fd, i0 = m.get("final_distance"), m.get("initial_distance")
    dist = f" · final {fd:.4f} m" if isinstance(fd, (int, float)) and np.isfinite(fd) else ""
    if m.get("success") is not None:
        ok = bool(m["success"])
        text, col = ("✓ success", "#14a03c") if ok else ("✗ fail", "#d22")
    elif isinstance(fd, (int, float)) and isinstance(i0, (int, float)):
        ok = fd < i0
        text, col = ("↓ improved", "#14a03c") if ok else ("– not improved", "#b07000")
    else:
        text, col = ("? unknown", "#888")
    return (f"<span style='background:{col};color:white;border-radius:4px;padding:1px 6px;font-weight:600'>"
            f"{text}</span>{dist}")


def legend_html() -> str:
    rows = "".join(
        f"<div style='display:flex;align-items:center;gap:6px;margin:1px 0'><span style='display:inline-block;width:12px;"
        f"height:12px;border-radius:6px;background:{_hex(rgb)}'></span><span>{name}</span></div>" for name, rgb in LEGEND)
    return (f"<div class='defwam-legend' style='font-size:12px;line-height:1.3'>{rows}"
            "<div style='margin-top:4px;color:#666'>keys: space or K play · J / L step back / on · U / I imagination "
            "frame · arrows, mouse: camera</div></div>")


class ClientUI:
    """The inspector for one connected browser client."""

    def __init__(self, client, service: Service, *, default_session: str | None = None) -> None:
        self.client = client
        self.service = service
        self.lock = threading.RLock()
        self.view = SceneView(client.scene, root="/inspector")
        self.sid: str | None = None
        self.meta: dict | None = None
        self.state: dict | None = None
        self.history: goal_edit.GoalHistory | None = None
        self.initial_goal_name = "session"
        self.record = None  # RolloutRecord arrays of the selected rollout
        self.summary: dict | None = None
        self.rollout_id: str | None = None
        self.compare_record = None
        self.compare_summary: dict | None = None
        self.compare_id: str | None = None
        self._records: dict = {}  # (sid, rid) -> (summary, arrays), small cache for comparisons
        self.preview_info: dict | None = None
        self.preview_seq = 0
        self.last_edit_t = 0.0
        self.last_preview_latency: float | None = None  # edit -> all K futures drawn, seconds
        self.last_first_future_latency: float | None = None  # edit -> first (unperturbed) future drawn
        self.last_preview_breakdown: dict = {}
        self.preview_done = threading.Event()
        self.job_id: str | None = None
        self.session_jobs: list[str] = []  # ids of jobs launched from this client (newest last)
        self.futures: timeline.Futures | None = None  # what the steering inspector shows now
        self.ghost_error: float | None = None  # mean |FK(ghost q) - imagined robot points| of the shown samples, m
        self.last_screenshot: dict | None = None
        self.closed = False
        self.last_notification = None  # the newest error notification shown in the browser
        self._frame_dirty = True
        self._sculpt_anchor: np.ndarray | None = None
        self._gizmo_base: np.ndarray | None = None
        self._camera_ready = False
        self.cameras: dict[str, dict] = {}  # session id -> the camera as this client left it (see camera_state)
        self._preset: str | None = None  # the camera preset the view is in (its near plane belongs to it)
        self._top_near: float | None = None  # the near plane of the Top view shown now
        self._camera_pending = False  # a session's camera is being applied (follow waits for it)
        self.sample_picked_t: float | None = None  # when a sample was last picked (for timings)
        self.last_pick_redraw_s: float | None = None
        self.last_camera_error: str | None = None
        self._jobs_text = ""
        self._building = True
        self._build_gui()
        self._building = False
        threading.Thread(target=self._play_loop, daemon=True, name=f"defwam-play-{client.client_id}").start()
        sessions = service.list_sessions()
        demos = sorted((s for s in sessions if s.get("demo")), key=lambda s: (s.get("demo_order", 99), s["id"]))
        first = default_session or (demos[0]["id"] if demos else None) or (sessions[0]["id"] if sessions else None)
        if first is not None:
            try:
                self.load_session(first)
            except Exception as exc:  # a broken session must not break the page
                self.status(f"could not open session {first}: {exc}")

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.client.gui
        gui.configure_theme(control_width="large", dark_mode=False)
        try:  # docked, the panel no longer covers the middle of the view (where the camera presets aim)
            gui.main_panel.dock_right()
            gui.main_panel.set_width(400)
        except Exception:  # noqa: BLE001 - placement is cosmetic
            pass
        gui.add_markdown("**DefWAM inspector** — author a goal, launch a rollout, scrub imagined futures. "
                         f"Goal: <span style='color:{_HEX_GOAL}'>■ magenta</span>, futures: pale / "
                         "<span style='color:#eb1e1e'>■ colliding</span> / <span style='color:#14be3c'>■ chosen</span>.")
        self.md_status = gui.add_markdown("_no session_")

        self.demo_buttons = []
        with gui.add_folder("Demos"):
            for s in sorted((s for s in self.service.list_sessions() if s.get("demo")), key=lambda s: (s.get("demo_order", 99), s["id"])):
                b = gui.add_button(f"Open demo: {s['name']}", hint=s.get("notes") or s["id"])
                b.on_click(lambda _e, sid=s["id"]: self._safe(self.load_session, sid))
                self.demo_buttons.append(b)

        tabs = gui.add_tab_group()
        self.tabs = tabs
        tab_goal, tab_roll, tab_insp, tab_view, tab_sess = (tabs.add_tab("Goal"), tabs.add_tab("Rollout"), tabs.add_tab("Inspect"),
                                                            tabs.add_tab("View"), tabs.add_tab("Session"))
        with tab_sess:
            self.dd_session = gui.add_dropdown("Session", self._session_options())
            self.btn_load = gui.add_button("Load session")
            self.btn_load.on_click(lambda _e: self._safe(self._on_load))
            self.txt_name = gui.add_text("Name", "")
            self.txt_notes = gui.add_text("Notes", "")
            self.btn_save = gui.add_button("Save session")
            self.btn_save.on_click(lambda _e: self._safe(self._on_save))
            gui.add_markdown("**New session**")
            self.dd_task = gui.add_dropdown("Task", tuple(task_names()), initial_value=task_names()[0])
            self.num_seed = gui.add_number("Seed", 0, min=0, max=2**31 - 1, step=1)
            self.txt_new_name = gui.add_text("New name", "", hint="empty: '<task> seed <seed>'")
            self.btn_new = gui.add_button("New session")
            self.btn_new.on_click(lambda _e: self._safe(self._on_new))

        with tab_goal:
            self.dd_preset = gui.add_dropdown("Preset", get_task(task_names()[0]).preset_names())
            self.btn_preset = gui.add_button("Apply preset")
            self.btn_preset.on_click(lambda _e: self._safe(self._on_preset))
            self.txt_shape = gui.add_text("Goal from text", "", hint="a letter (e.g. W) or a preset name (circle, U, ...)")
            self.vec_place = gui.add_vector2("Place at (x, y) m", (0.5, 0.0), step=0.01)
            self.btn_shape = gui.add_button("Place text goal")
            self.btn_shape.on_click(lambda _e: self._safe(self.goal_from_text, self.txt_shape.value))
            self.cb_move = gui.add_checkbox("Move goal (gizmo)", False)
            self.cb_move.on_update(lambda _e: self._safe(self._update_gizmo))
            self.sl_scale = gui.add_slider("Scale", min=0.5, max=1.5, step=0.05, initial_value=1.0)
            self.btn_scale = gui.add_button("Apply scale")
            self.btn_scale.on_click(lambda _e: self._safe(self._on_scale))
            self.sl_yaw = gui.add_slider("Rotate (deg)", min=-180, max=180, step=5, initial_value=0)
            self.btn_yaw = gui.add_button("Apply rotation")
            self.btn_yaw.on_click(lambda _e: self._safe(self._on_yaw))
            self.cb_sculpt = gui.add_checkbox("Sculpt: click the goal", False)
            self.cb_sculpt.on_update(lambda _e: self._safe(self._on_sculpt_toggle))
            self.sl_brush = gui.add_slider("Brush radius (m)", min=0.01, max=0.2, step=0.005, initial_value=0.05)
            self.cb_sketch = gui.add_checkbox("Sketch: click the table", False,
                                              hint="rope: click points along the table, the rope is laid along the stroke; "
                                                   "sand: click a footprint polygon, filled up to the sketch height")
            self.sl_sketch_h = gui.add_slider("Sketch height (sand, m)", min=0.005, max=0.08, step=0.005, initial_value=0.02)
            self.cb_sketch.on_update(lambda _e: self._safe(self._on_sketch_toggle))
            self.btn_sketch = gui.add_button_group("Sketch", ("Make goal", "Clear stroke"))
            self.btn_sketch.on_click(lambda e: self._safe(self.sketch_to_goal if e.target.value == "Make goal" else self._sketch_clear))
            self.btn_history = gui.add_button_group("History", ("Undo", "Redo"))
            self.btn_history.on_click(lambda e: self._safe(self._on_undo if e.target.value == "Undo" else self._on_redo))
            self.btn_from_state = gui.add_button("Use current state as goal")
            self.btn_from_state.on_click(lambda _e: self._safe(self._on_from_state))
            self.up_goal = gui.add_upload_button("Upload goal (.npy/.ply)")
            self.up_goal.on_upload(lambda _e: self._safe(self._on_upload))
            self.btn_dl_npy = gui.add_button("Download goal .npy")
            self.btn_dl_npy.on_click(lambda _e: self._safe(self._on_download, "npy"))
            self.btn_dl_ply = gui.add_button("Download goal .ply")
            self.btn_dl_ply.on_click(lambda _e: self._safe(self._on_download, "ply"))
            self.md_goal = gui.add_markdown("")

        with tab_roll:
            self.dd_ckpt = gui.add_dropdown("Checkpoint", ("newest",))
            self.md_ckpt = gui.add_markdown("")
            self.dd_ckpt.on_update(lambda _e: self._safe(self._show_checkpoint_info))
            self.sl_steps = gui.add_slider("Max steps", min=2, max=200, step=1, initial_value=30)
            self.cb_steer = gui.add_checkbox("Steering", True)
            self.sl_k = gui.add_slider("K samples", min=1, max=16, step=1, initial_value=6)
            self.sl_sigma = gui.add_slider("Sigma (m)", min=0.0, max=0.05, step=0.002, initial_value=0.01)
            self.sl_depth = gui.add_slider("Depth D", min=1, max=6, step=1, initial_value=2)
            self.btn_launch = gui.add_button("Launch rollout", color="green")
            self.btn_launch.on_click(lambda _e: self._safe(self._on_launch))
            self.btn_cancel = gui.add_button("Cancel running rollout", color="red", disabled=True)
            self.btn_cancel.on_click(lambda _e: self._safe(self._on_cancel))
            self.progress = gui.add_progress_bar(0.0)
            self.md_job = gui.add_markdown("")
            self.cb_preview = gui.add_checkbox("Live preview of imagined futures", True)
            with gui.add_folder("Job queue"):
                self.html_jobs = gui.add_html("<i>no jobs yet</i>")
                self.dd_job = gui.add_dropdown("Job", ("(none)",))
                self.btn_cancel_job = gui.add_button("Cancel selected job", color="red")
                self.btn_cancel_job.on_click(lambda _e: self._safe(self._on_cancel_selected))

        with tab_insp, gui.add_folder("Timeline"):
            self.dd_rollout = gui.add_dropdown("Rollout", (INITIAL,))
            self.dd_rollout.on_update(lambda _e: self._safe(self._on_pick_rollout))
            self.md_badge = gui.add_html("")
            self.plot = gui.add_uplot(
                (np.arange(2, dtype=np.float64), np.zeros(2), np.full(2, np.nan)),
                ({"label": "step"}, {"label": "goal distance (m)", "stroke": _HEX_GOAL, "width": 2},
                 {"label": "now", "stroke": "#222", "width": 0, "points": {"show": True, "size": 11, "fill": "#222"}}),
                title="Goal distance (m) per step · ● = shown step", aspect=2.0,
                scales={"x": {"time": False}, "y": {"auto": False, "range": (0.0, 1.0)}}, legend={"show": False})
            self.sl_step = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0, disabled=True,
                                          hint="click the track or a mark (steps whose imagined futures collide) to jump")
            self.sl_step.on_update(lambda e: (self._note_slider_key(e), self._safe(self._on_step)))
            self.btn_transport = gui.add_button_group("Playback", TRANSPORT)
            self.btn_transport.on_click(lambda e: self._safe(self._on_transport, e.target.value))
            self.cb_play = gui.add_checkbox("Playing", False)
            self.sl_fps = gui.add_slider("FPS", min=1, max=30, step=1, initial_value=8)
            self.md_metrics = gui.add_markdown("")

        with tab_insp, gui.add_folder("Steering inspector"):
            self.cb_futures = gui.add_checkbox("Show imagined futures", True)
            self.cb_futures.on_update(lambda _e: self._safe(self._on_futures_toggle))
            self.cb_only_chosen = gui.add_checkbox("Chosen future only", False)
            self.cb_only_chosen.on_update(lambda _e: self._safe(self.redraw, False))
            self.dd_robot_future = gui.add_dropdown("Imagined robot", ROBOT_FUTURE_MODES, initial_value=ROBOT_FUTURE_MODES[0])
            self.dd_robot_future.on_update(lambda _e: self._safe(self.redraw, False))
            self.sl_imag = gui.add_slider("Imagination depth", min=0, max=1, step=1, initial_value=0, disabled=True)
            self.sl_imag.on_update(lambda e: (self._note_slider_key(e), self._safe(self.redraw, False)))
            self.dd_sample = gui.add_dropdown("Isolate sample", (ALL_SAMPLES,))
            self.dd_sample.on_update(lambda _e: self._safe(self._on_pick_sample))
            self.btn_samples = gui.add_button_group("Samples", ("all",))
            self.btn_samples.on_click(lambda e: self._safe(self.isolate, e.target.value))
            self.btn_first_collision = gui.add_button("Jump to the sample's first collision")
            self.btn_first_collision.on_click(lambda _e: self._safe(self._on_first_collision))
            self.md_inspect = gui.add_markdown("")
            self.html_samples = gui.add_html("")

        with tab_insp, gui.add_folder("Compare rollouts"):
            self.dd_compare = gui.add_dropdown("Compare with", (NO_COMPARE,))
            self.dd_compare.on_update(lambda _e: self._safe(self._on_pick_compare))
            self.cb_ov_start = gui.add_checkbox("Overlay start state", False)
            self.cb_ov_start.on_update(lambda _e: self._safe(self.redraw))
            self.cb_ov_final = gui.add_checkbox("Overlay final state", False)
            self.cb_ov_final.on_update(lambda _e: self._safe(self.redraw))
            self.html_compare = gui.add_html("")

        with tab_view:
            with gui.add_folder("Camera"):
                self.btn_camera = gui.add_button_group("Preset", CAMERA_PRESETS)
                self.btn_camera.on_click(lambda e: self._safe(self.camera_preset, e.target.value.lower()))
                self.cb_follow = gui.add_checkbox("Follow gripper", False)
                self.cb_follow.on_update(lambda _e: self._safe(self._follow))
            with gui.add_folder("Layers"):
                self.cb_layers = {}
                for name in LAYERS:
                    cb = gui.add_checkbox(LAYER_LABELS[name], True)
                    cb.on_update(lambda _e, n=name: self._safe(self._on_layer, n))
                    self.cb_layers[name] = cb
                self.cb_goal = self.cb_layers["goal"]
                self.cb_obst_pts = gui.add_checkbox("Obstacle points (steering's view)", False)
                self.cb_obst_pts.on_update(lambda _e: self._safe(self.redraw))
                self.cb_legend = gui.add_checkbox("Legend", True)
                self.cb_legend.on_update(lambda _e: self._safe(self._on_legend))
            with gui.add_folder("Screenshot"):
                self.btn_shot = gui.add_button("Screenshot (PNG)")
                self.btn_shot.on_click(lambda _e: self._safe(self._on_screenshot))
                self.md_shot = gui.add_markdown("")
                self.img_shot = gui.add_image(np.full((9, 16, 3), 255, np.uint8), label="last screenshot", visible=False)

        # the legend floats in the view (bottom left)
        self.legend_panel = gui.add_panel()
        with self.legend_panel.add_tab("Legend"):
            self.html_legend = gui.add_html(legend_html())
        self.legend_panel.float(x=12, y=-12, width=230)

        # keyboard playback through viser's command palette hotkeys (ignored while typing in inputs). One key map:
        # the arrow keys belong to the camera (viser orbits with them), so playback takes the video players' J K L
        # (and U / I for the imagination frame); nothing does two things at once. The legend lists them.
        self.commands = {}
        self._slider_key_t = 0.0
        for label, key, fn in (("Play / pause", "space", self._toggle_play), ("Play / pause (K)", "K", self._toggle_play),
                               ("Next step", "L", lambda: self._step_by(1)),
                               ("Previous step", "J", lambda: self._step_by(-1)),
                               ("Next imagination frame", "I", lambda: self._imag_by(1)),
                               ("Previous imagination frame", "U", lambda: self._imag_by(-1))):
            cmd = gui.add_command(label, hotkey=key)
            cmd.on_trigger(lambda _e, fn=fn, key=key: self._on_hotkey(key, fn))
            self.commands[key] = cmd

        self.gizmo = None
        self.sculpt_gizmo = None
        self.client.scene.on_click()(lambda ev: self._safe(self._on_scene_click, ev))
        self.client.camera.on_update(self._on_camera_moved)

    def _session_options(self) -> tuple[str, ...]:
        opts = tuple(_label(m) for m in sorted(self.service.list_sessions(), key=lambda m: (not m.get("demo"), m["id"])))
        return opts or ("(none)",)

    def _safe(self, fn, *args) -> None:
        """Run a GUI action; any error becomes a status message, never an exception in viser's loop."""
        if self.closed:
            return
        try:
            with self.lock:
                fn(*args)
        except (ServiceError, goal_edit.GoalError, ValueError) as exc:
            self.error(str(exc))
        except Exception as exc:  # noqa: BLE001
            self.error(f"{type(exc).__name__}: {exc}")
            traceback.print_exc()

    def status(self, text: str) -> None:
        try:
            self.md_status.content = text
        except Exception:
            pass

    def error(self, text: str) -> None:
        """A refused action: the status line and a red notification in the browser (closed by the user or after
        20 s), e.g. a checkpoint trained for another task."""
        self.status(f"⚠ {text}")
        try:
            self.last_notification = self.client.add_notification("defwam: refused", text[:500], color="red",
                                                                  with_close_button=True, auto_close_seconds=20.0)
        except Exception:
            pass

    # ------------------------------------------------------------------ sessions
    def _on_load(self) -> None:
        sid = _id_from_label(self.dd_session.value)
        if sid:
            self.load_session(sid)

    def _on_new(self) -> None:
        # The new session's name comes from its own field, never from the loaded session's "Name".
        meta = self.service.create_session(self.dd_task.value, seed=int(self.num_seed.value), name=self.txt_new_name.value.strip())
        self.txt_new_name.value = ""
        self.dd_session.options = self._session_options()
        self.load_session(meta["id"])

    def _ensure_writable(self) -> None:
        """Before the first change to a demo session: fork it (demos stay as shipped for every user) and carry
        on in the copy, with the view, the edited goal and the rollout list as they are."""
        if not self.sid or not (self.meta or {}).get("demo"):
            return
        fork = self.service.fork_session(self.sid)
        self.sid, self.meta = fork["id"], fork
        self.dd_session.options = self._session_options()
        self.dd_session.value = _label(fork)
        self.status(f"demo copied to your session **{fork['name']}** (`{fork['id']}`): demos stay as shipped")

    def _on_save(self) -> None:
        if not self.sid:
            return
        self._ensure_writable()
        self.service.set_goal(self.sid, self.history.current, goal_name=self.goal_name())
        cam = self.client.camera
        camera = {"position": np.asarray(cam.position).tolist(), "look_at": np.asarray(cam.look_at).tolist(),
                  "fov": float(np.degrees(cam.fov))}
        self.meta = self.service.update_session(self.sid, name=self.txt_name.value, notes=self.txt_notes.value, camera=camera)
        self.dd_session.options = self._session_options()
        self.dd_session.value = _label(self.meta)
        self.status(f"saved session **{self.meta['name']}**")

    def load_session(self, sid: str, rollout_id: str | None = None) -> None:
        """Open session ``sid``: scene, goal, camera, rollout list (and its default rollout: the newest
        steered one with K > 1, else the newest)."""
        with self.lock:
            meta = self.service.get_session(sid)
            arrays = self.service.session_arrays(sid)
            task = meta["task"]
            info = self.service.task_info(task)
            prev = self.sid
            if prev is not None:
                left = self.camera_state()
                if left is not None:
                    self.cameras[prev] = left
            # switching back restores the view as it was left; opening the session shown now again resets it
            camera = self.cameras.get(sid) if sid != prev else None
            self.sid, self.meta, self.state = sid, meta, arrays
            self.history = goal_edit.GoalHistory(arrays["goal"])
            self.initial_goal_name = meta.get("goal_name") or "session"
            self.preview_seq += 1  # a preview still running for the previous session is stale
            self._hide_sculpt()
            self.sketch_points = []
            self.cb_move.value = False
            if self.gizmo is not None:
                self.gizmo.visible = False
            self.view.clear()
            self._frame_dirty = True
            self.view.setup(task, meta.get("obstacles", []), self.service.workspace(), info.get("particle_radius", 0.005))
            self._building = True
            try:
                self.dd_preset.options = tuple(get_task(task).preset_names())
                if meta.get("goal_name") in self.dd_preset.options:
                    self.dd_preset.value = meta["goal_name"]
                self.dd_session.options = self._session_options()
                self.dd_session.value = _label(meta) if _label(meta) in self.dd_session.options else self.dd_session.value
                self.txt_name.value = meta.get("name", "")
                self.txt_notes.value = meta.get("notes", "")
                cks = self.service.checkpoints(task)
                self.dd_ckpt.options = ("newest",) + tuple(c["name"] for c in cks)
                self.dd_ckpt.value = "newest"
            finally:
                self._building = False
            self._show_checkpoint_info()
            self.preview_info = None
            self.compare_record, self.compare_summary, self.compare_id = None, None, None
            self._set_camera(camera or self.session_view(meta, arrays))
            rollouts = meta.get("rollouts", [])
            self._refresh_rollouts(rollout_id or default_rollout(rollouts))
            self._goal_changed(label=None)
            self.status(f"session **{meta.get('name')}** ({task}, seed {meta.get('seed')}, {len(rollouts)} rollouts)")

    def goal_name(self) -> str:
        """Name of the goal as it is now (the edit that produced the current history state; the session's own
        goal name for the state it was loaded with), so a rollout is labelled with the goal it really used."""
        if self.history is None:
            return "session"
        return self.initial_goal_name if self.history.label == "initial" else self.history.label

    def _show_checkpoint_info(self) -> None:
        """The checkpoint's training step and validation numbers (and shipped eval numbers) beside its name."""
        if self._building or not self.meta:
            return
        card = self.service.checkpoint_card(self.meta["task"], self.dd_ckpt.value)
        if card is None:
            self.md_ckpt.content = "_no checkpoint for this task_"
            return
        parts = [f"checkpoint `{card['name']}`"]
        if card.get("step") is not None:
            parts.append(f"trained {card['step']} steps")
        val = card.get("val")
        if isinstance(val, dict):
            nums = [f"{k} {val[k]:.4f} m" for k in ("robot_l2", "scene_l2") if k in val]
            if "loss" in val:
                nums.insert(0, f"loss {val['loss']:.3f}")
            if nums:
                parts.append("validation: " + ", ".join(nums))
        ev = card.get("eval")
        if ev:
            parts.append("eval: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in list(ev.items())[:5]))
        else:
            parts.append("no eval numbers shipped with it")
        self.md_ckpt.content = " · ".join(parts)

    def session_view(self, meta: dict, arrays: dict) -> dict:
        """The camera a session opens with: the one saved with it, or where it holds only the stock default
        (every new session and demo), :func:`app.scene.default_view`: rope / sand and goal framed, the arm out
        of the way. Near plane at viser's default, no preset, not following."""
        from app.service import camera_default

        task = meta["task"]
        saved = meta.get("camera") or {}
        stock = camera_default(task)
        fov = float(saved.get("fov") or stock["fov"])
        is_stock = not saved or all(np.allclose(saved.get(k, stock[k]), stock[k]) for k in ("position", "look_at"))
        if not is_stock:
            return {"position": list(saved["position"]), "look_at": list(saved["look_at"]), "fov": fov,
                    "near": NEAR_DEFAULT, "preset": None, "follow": False}
        kind = meta.get("robot", {}).get("kind", get_task(task).robot_kind)
        pts = np.concatenate([np.asarray(arrays["scene_points"], np.float64), np.asarray(arrays["goal"], np.float64)])
        v = default_view(pts, arm_surface_points(kind, arrays["joints"]), fov_deg=fov)
        return {"position": v["position"], "look_at": v["look_at"], "fov": fov, "near": NEAR_DEFAULT, "preset": "default",
                "follow": False}

    def camera_state(self) -> dict | None:
        """This client's camera as the browser last reported it: position, look_at, up, fov (deg), near (m), the
        preset it is in and whether it follows the gripper; None before the browser reported one."""
        c = self.client.camera
        if c.update_timestamp == 0.0:
            return None
        return {"position": np.asarray(c.position, np.float64).tolist(), "look_at": np.asarray(c.look_at, np.float64).tolist(),
                "up": np.asarray(c.up_direction, np.float64).tolist(), "fov": float(np.degrees(c.fov)), "near": float(c.near),
                "preset": self._preset, "follow": bool(self.cb_follow.value)}

    def _set_camera(self, cam: dict | None) -> None:
        """Point this client's camera as in ``cam`` (:meth:`camera_state`'s keys; near defaults to viser's 0.01 m,
        so no preset's clipping carries over), after the browser reported its first camera state (otherwise the
        client's own default would override it); "Follow gripper" as ``cam`` says."""
        if not cam:
            return
        self._preset = cam.get("preset")
        self._top_near = float(cam.get("near") or NEAR_DEFAULT) if self._preset == "top" else None
        self._camera_pending = True
        follow = bool(cam.get("follow"))
        if bool(self.cb_follow.value) != follow:
            self.cb_follow.value = follow  # (its callback waits for the camera below)

        def apply():
            c = self.client.camera
            t0 = time.time()
            while c.update_timestamp == 0.0 and time.time() - t0 < 10 and not self.closed:
                time.sleep(0.05)
            try:
                with self.client.atomic():
                    c.up_direction = tuple(cam.get("up") or (0.0, 0.0, 1.0))
                    c.position = tuple(cam["position"])
                    c.look_at = tuple(cam["look_at"])
                    if cam.get("fov"):
                        c.fov = float(np.radians(cam["fov"]))
                    c.near = float(cam.get("near") or NEAR_DEFAULT)
                self._camera_ready = True
            except Exception as exc:  # noqa: BLE001
                self.last_camera_error = str(exc)
                self.status(f"camera not set: {exc}")
            finally:
                self._camera_pending = False
            if follow:
                self._safe(self._follow)

        threading.Thread(target=apply, daemon=True).start()

    def _on_camera_moved(self, cam) -> None:
        """The Top preset's near-plane cut belongs to the top view: once the user orbits well away from
        straight down (more than 30 degrees), the near plane goes back to viser's default. Only reports of a
        browser that shows the cut count (one still in flight from before the preset is not the user orbiting)."""
        if self._preset != "top" or self._camera_pending or self._top_near is None:
            return
        try:
            if abs(float(cam.near) - self._top_near) > 1e-4:
                return
            f = np.asarray(cam.look_at, np.float64) - np.asarray(cam.position, np.float64)
            n = np.linalg.norm(f)
            if n > 1e-9 and -f[2] / n < np.cos(np.radians(30.0)):
                self._preset, self._top_near = None, None
                cam.near = NEAR_DEFAULT
        except Exception:  # noqa: BLE001 - the client went away
            pass

    # ------------------------------------------------------------------ camera / layers / legend
    def _tcp(self) -> np.ndarray | None:
        """World position of the tool centre point at the shown frame."""
        import torch

        from app.scene import RobotPoser

        joints = timeline.frame(self.record, int(self.sl_step.value))["joints"] if self.record is not None else self.state["joints"]
        kind = self.meta.get("robot", {}).get("kind", get_task(self.meta["task"]).robot_kind)
        with torch.no_grad():
            T = RobotPoser.model(kind).tcp_pose(torch.as_tensor(np.asarray(joints, np.float32))[None])
        return T[0, :3, 3].double().cpu().numpy()

    def camera_preset(self, name: str) -> dict:
        """Move the camera to preset ``name`` (top, side, frame, gripper); returns {position, look_at}."""
        if self.sid is None:
            raise ServiceError("open a session first")
        scene = timeline.frame(self.record, int(self.sl_step.value))["scene"] if self.record is not None else self.state["scene_points"]
        pts = np.concatenate([np.asarray(scene, np.float64), np.asarray(self.history.current, np.float64)])
        cam = self.client.camera
        fov = float(np.degrees(cam.fov)) if cam.fov else 50.0
        out = camera_preset(name, pts, fov_deg=fov, tcp=self._tcp() if name == "gripper" else None,
                            avoid=self._arm_points() if name == "frame" else None)
        self._preset = name
        self._top_near = out["near"] if name == "top" else None
        with self.client.atomic():
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.position = tuple(out["position"])
            cam.look_at = tuple(out["look_at"])
            cam.near = out["near"]  # the top view cuts the arm away with the near plane; others reset it
        if name != "gripper" and self.cb_follow.value:
            self.cb_follow.value = False
        self.status(f"camera: {name}")
        return out

    def _arm_points(self) -> np.ndarray:
        """Surface samples of the whole robot at the shown frame (what a default view keeps off the scene)."""
        joints = timeline.frame(self.record, int(self.sl_step.value))["joints"] if self.record is not None else self.state["joints"]
        return arm_surface_points(self._kind(), joints)

    def _follow(self) -> None:
        """With "Follow gripper" on, look at the gripper at the shown frame. Turned on, the camera starts from the
        gripper preset's close-up offset; while following it keeps the offset the user orbits to. The near
        plane is viser's default (a Top view's cut would slice the close-up away). The position is set before
        the look-at: viser's position setter shifts look_at by the same offset, so the other order (as before)
        aimed the camera past the gripper at empty table, the blank view of issue 26."""
        if not self.cb_follow.value or self.sid is None or self._camera_pending:
            return
        cam = self.client.camera
        tcp = self._tcp()
        off = np.asarray(cam.position, np.float64) - np.asarray(cam.look_at, np.float64)
        n = float(np.linalg.norm(off))
        if self._preset != "follow" or not np.isfinite(off).all() or not 0.05 < n < 1.5 or abs(off[2]) > 0.97 * n:
            off = np.asarray(camera_preset("gripper", tcp[None], tcp=tcp)["position"]) - tcp
        self._preset = "follow"
        with self.client.atomic():  # position first: viser moves look_at along with a new position
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.near = NEAR_DEFAULT
            cam.position = tuple(tcp + off)
            cam.look_at = tuple(tcp)

    def _on_layer(self, name: str) -> None:
        self.view.set_layer(name, bool(self.cb_layers[name].value))

    def _on_legend(self) -> None:
        self.legend_panel.visible = bool(self.cb_legend.value)

    # ------------------------------------------------------------------ rollouts / timeline
    def _rollout_data(self, rid: str):
        """(summary, arrays) of rollout ``rid`` of this session (cached: comparisons reload often)."""
        key = (self.sid, rid)
        if key not in self._records:
            summary, rec = self.service.rollout(self.sid, rid)
            if len(self._records) >= 4:
                self._records.pop(next(iter(self._records)))
            self._records[key] = (summary, rec.arrays)
        return self._records[key]

    def _refresh_rollouts(self, select: str | None) -> None:
        rolls = (self.meta or {}).get("rollouts", [])
        labels = tuple(rollout_label(r) for r in rolls)
        self._building = True
        try:
            self.dd_rollout.options = (INITIAL,) + labels
            self.dd_rollout.value = INITIAL
            if select:
                lab = next((lab for lab in labels if lab.startswith(select + " ")), None)
                if lab:
                    self.dd_rollout.value = lab
        finally:
            self._building = False
        self.record, self.rollout_id = None, None  # force a reload of the selection
        self._on_pick_rollout()

    def _compare_options(self) -> tuple[str, ...]:
        rolls = (self.meta or {}).get("rollouts", [])
        return (NO_COMPARE,) + tuple(rollout_label(r) for r in rolls if r["id"] != self.rollout_id)

    def _on_pick_rollout(self) -> None:
        if self._building:
            return
        val = self.dd_rollout.value
        rid = val.split(" ", 1)[0] if val and val != INITIAL else None
        if rid == self.rollout_id and self.record is not None:
            return
        self.record, self.rollout_id, self.summary = None, None, None
        self._building = True
        try:
            if rid and self.sid:
                summary, arrays = self._rollout_data(rid)
                n = timeline.num_frames(arrays)
                self.sl_step.max = max(n - 1, 1)
                self.sl_step.value = 0
                self.sl_step.disabled = False
                _set_marks(self.sl_step, tuple(timeline.collision_marks(arrays)[:24]))
                F = timeline.imagination_frames(arrays)
                self.sl_imag.max = max(F - 1, 1)
                self.sl_imag.value = min(self.sl_imag.value, max(F - 1, 0))
                self.sl_imag.disabled = F == 0
                m = summary.get("metrics", {})
                keys = ("initial_distance", "final_distance", "chamfer", "emd", "iou")
                parts = [f"{k.replace('_distance', '')}: {m[k]:.4f}" for k in keys if isinstance(m.get(k), float) and np.isfinite(m[k])]
                if m.get("success") is not None:
                    parts.append(f"success: {m['success']}")
                steer = _steer_text(summary, "steering K={k} D={d}")
                self.md_metrics.content = (f"**{rid}** · goal **{summary.get('goal_name')}** · {steer} · {summary.get('steps')} steps · "
                                           + " · ".join(parts))
                self.md_badge.content = outcome_badge(m)
                self.record, self.summary, self.rollout_id = arrays, summary, rid  # last: watchers poll rollout_id
            else:
                self.sl_step.value = 0
                self.sl_step.disabled = True
                _set_marks(self.sl_step, ())
                self.md_metrics.content = "_no rollout selected: the live preview shows futures from the initial state_"
                self.md_badge.content = ""
            opts = self._compare_options()
            self.dd_compare.options = opts
            if self.compare_id is None or self.compare_id == self.rollout_id or not any(o.startswith(f"{self.compare_id} ") for o in opts):
                self.dd_compare.value = NO_COMPARE
                self.compare_record, self.compare_summary, self.compare_id = None, None, None
        finally:
            self._building = False
        self._update_plot()
        self.redraw()

    def _on_pick_compare(self) -> None:
        if self._building:
            return
        val = self.dd_compare.value
        rid = val.split(" ", 1)[0] if val and val != NO_COMPARE else None
        if rid:
            self.compare_summary, self.compare_record = self._rollout_data(rid)
            self.compare_id = rid
        else:
            self.compare_record, self.compare_summary, self.compare_id = None, None, None
        self._update_plot()
        self.redraw()

    def _update_plot(self) -> None:
        """Goal distance per step (this rollout, and the compared one), the shown step as a dot, a y axis
        spanning at least 4 mm so its ticks read as distinct values."""
        if self.record is None:
            self.plot.data = (np.arange(2, dtype=np.float64), np.zeros(2), np.full(2, np.nan))
            self.plot.scales = {"x": {"time": False}, "y": {"auto": False, "range": (0.0, 1.0)}}
            return
        gd = np.asarray(self.record.get("goal_distance", np.zeros(timeline.num_frames(self.record))), np.float64)
        series = [gd]
        if self.compare_record is not None and "goal_distance" in self.compare_record:
            series.append(np.asarray(self.compare_record["goal_distance"], np.float64))
        n = max(len(s) for s in series)
        pad = [np.concatenate([s, np.full(n - len(s), np.nan)]) for s in series]
        t = int(self.sl_step.value)
        marker = np.full(n, np.nan)
        if t < len(gd):
            marker[t] = gd[t]
        lo, hi = timeline.axis_range(np.concatenate(series))
        specs = [{"label": "step"}, {"label": "goal distance (m)", "stroke": _HEX_GOAL, "width": 2},
                 {"label": "now", "stroke": "#222", "width": 0, "points": {"show": True, "size": 11, "fill": "#222"}}]
        data = [np.arange(n, dtype=np.float64), pad[0], marker]
        if len(pad) > 1:
            specs.append({"label": f"{self.compare_id}", "stroke": _hex(COMPARE_RGB), "width": 2, "dash": [6, 4]})
            data.append(pad[1])
        with self.client.atomic():
            if len(self.plot.series) != len(specs):
                self.plot.series = tuple(specs)
            self.plot.scales = {"x": {"time": False, "auto": False, "range": (0.0, float(max(n - 1, 1)))},
                                "y": {"auto": False, "range": (lo, hi)}}
            self.plot.data = tuple(data)
        self.plot_range = (lo, hi)

    def _update_marker(self) -> None:
        if self.record is None or len(self.plot.data) < 3:
            return
        data = list(self.plot.data)
        gd = data[1]
        marker = np.full(len(gd), np.nan)
        t = int(self.sl_step.value)
        if t < len(gd):
            marker[t] = gd[t]
        data[2] = marker
        self.plot.data = tuple(data)

    def _on_step(self) -> None:
        if self._building:
            return
        self._update_marker()
        self.redraw()
        self._follow()

    def _step_by(self, d: int) -> None:
        if self.record is None or self.sl_step.disabled:
            return
        self.sl_step.value = int(np.clip(int(self.sl_step.value) + d, 0, self.sl_step.max))

    def _imag_by(self, d: int) -> None:
        if self.sl_imag.disabled:
            return
        self.sl_imag.value = int(np.clip(int(self.sl_imag.value) + d, 0, self.sl_imag.max))

    def _note_slider_key(self, event) -> None:
        """Remember when a slider moved by the user's own input (a focused slider takes arrow keys itself)."""
        if getattr(event, "client", None) is not None:
            self._slider_key_t = time.monotonic()

    def _on_hotkey(self, key: str, fn) -> None:
        """A hotkey from the browser. Arrow keys on a focused slider move that slider *and* reach the page's
        hotkeys; the slider's own update arrives at about the same time, so an arrow hotkey waits a moment
        and is dropped when a slider just moved by user input (no double steps)."""
        if key.startswith("arrow"):
            t0 = time.monotonic()
            time.sleep(0.25)
            if self._slider_key_t >= t0 - 0.5:
                return
        self._safe(fn)

    def _toggle_play(self) -> None:
        self.cb_play.value = not bool(self.cb_play.value)

    def _on_transport(self, which: str) -> None:
        first, back, play, fwd, last = TRANSPORT
        if which == play:
            self._toggle_play()
        elif which == back:
            self._step_by(-1)
        elif which == fwd:
            self._step_by(1)
        elif which == first and self.record is not None:
            self.sl_step.value = 0
        elif which == last and self.record is not None:
            self.sl_step.value = int(self.sl_step.max)

    def _on_launch(self) -> None:
        if not self.sid:
            raise ServiceError("open or create a session first")
        gname = self.goal_name()
        self._ensure_writable()
        self.service.set_goal(self.sid, self.history.current, goal_name=gname)
        ck = None if self.dd_ckpt.value == "newest" else self.dd_ckpt.value
        steering = Steering(enabled=bool(self.cb_steer.value), samples=int(self.sl_k.value),
                            sigma=float(self.sl_sigma.value), depth=int(self.sl_depth.value))
        jobs = self.service.submit_rollouts(self.sid, goals=[{"session": True}], max_steps=int(self.sl_steps.value),
                                            steering=steering, checkpoint=ck, label="ui")
        self.job_id = jobs[0].id
        self.session_jobs.append(self.job_id)
        self.btn_cancel.disabled = False
        self.progress.value = 0.0
        self.progress.animated = True
        self.md_job.content = f"job `{self.job_id}` queued (goal **{gname}**)"
        self._refresh_jobs(force=True)
        threading.Thread(target=self._watch_job, args=(self.job_id, self.sid), daemon=True).start()

    def _on_cancel(self) -> None:
        """Cancel this client's running rollout (the one the progress bar shows moving), else its newest queued
        one; "Cancel selected job" cancels any other."""
        jobs = []
        for jid in self.session_jobs:
            try:
                jobs.append(self.service.job(jid))
            except NotFound:  # dropped from the bounded job history: long finished
                continue
        running = [j for j in jobs if j["status"] == "running"]
        queued = [j for j in jobs if j["status"] == "queued"]
        target = (running or queued[-1:] or [None])[0]
        if target is None:
            self.status("no running or queued rollout to cancel")
            return
        j = self.service.cancel_job(target["id"])
        self.status(f"job `{target['id']}` ({target['status']}): cancel requested ({j['status']})")
        self._refresh_jobs(force=True)

    def _on_cancel_selected(self) -> None:
        jid = self.dd_job.value.split(" ", 1)[0]
        if jid and jid != "(none)":
            j = self.service.cancel_job(jid)
            self.status(f"job `{jid}`: cancel requested ({j['status']})")
            self._refresh_jobs(force=True)

    def _watch_job(self, job_id: str, sid: str) -> None:
        j = None
        while not self.closed:
            j = self.service.job(job_id)
            if job_id == self.job_id:
                try:
                    self.progress.value = float(np.clip(100 * j["progress"], 0, 100))
                    self.md_job.content = f"job `{job_id}`: **{j['status']}** step {j['step']}/{j['max_steps']}"
                except Exception:
                    return
            if j["status"] in FINISHED:
                break
            time.sleep(0.2)
        if self.closed or j is None:
            return
        self._refresh_jobs(force=True)
        latest = job_id == self.job_id
        if latest:
            self.btn_cancel.disabled = True
            self.progress.animated = False
        if j["status"] == "failed":
            self.md_job.content = f"job `{job_id}` **failed**: {j['error']}"
        elif j["status"] == "cancelled" and latest:
            self.md_job.content = f"job `{job_id}` **cancelled** at step {j['step']}"
        elif j["status"] == "done" and self.sid == sid:
            with self.lock:  # every rollout this client launched is selected and shown when it finishes
                self.meta = self.service.get_session(sid)
                self._refresh_rollouts(j["rollout_id"])
            self.md_job.content = f"job `{job_id}` **done** → rollout `{j['rollout_id']}` (selected in Inspect)"

    def _refresh_jobs(self, force: bool = False) -> None:
        """The job queue / history of this session: status, progress, errors (newest first)."""
        if self.sid is None:
            return
        jobs = self.service.session_jobs(self.sid, limit=50)
        rows = []
        for j in jobs[:10]:
            col = {"done": "#14a03c", "failed": "#d22", "cancelled": "#888", "running": "#1c6fd1", "queued": "#b07000"}.get(j["status"], "#444")
            err = f"<br><span style='color:#d22'>{_esc(j['error'])}</span>" if j.get("error") else ""
            res = f" → {j['rollout_id']}" if j.get("rollout_id") else ""
            rows.append(f"<tr><td><code>{j['id']}</code></td><td style='color:{col};font-weight:600'>{j['status']}</td>"
                        f"<td>{int(round(100 * j['progress']))}% ({j['step']}/{j['max_steps']})</td>"
                        f"<td>{_esc(str(j['goal_name']))}{res}{err}</td></tr>")
        text = ("<table class='defwam-jobs' style='font-size:12px;width:100%'><tr><th>job</th><th>status</th><th>progress</th>"
                f"<th>goal / result</th></tr>{''.join(rows)}</table>") if rows else "<i>no jobs for this session yet</i>"
        if text == self._jobs_text and not force:
            return
        self._jobs_text = text
        self.html_jobs.content = text
        active = tuple(f"{j['id']} · {j['status']}" for j in jobs if j["status"] not in FINISHED)
        self.dd_job.options = active or ("(none)",)

    def _play_loop(self) -> None:
        last_jobs = 0.0
        while not self.closed:
            fps = float(self.sl_fps.value) if not self.closed else 8.0
            time.sleep(1.0 / max(fps, 1.0))
            try:
                if self.cb_play.value and self.record is not None and not self.sl_step.disabled:
                    nxt = int(self.sl_step.value) + 1
                    self.sl_step.value = 0 if nxt > self.sl_step.max else nxt  # on_update redraws
                if time.time() - last_jobs > 0.5:
                    last_jobs = time.time()
                    with self.lock:
                        self._refresh_jobs()
            except Exception:  # noqa: BLE001 - the client went away mid-update
                if self.closed:
                    return

    # ------------------------------------------------------------------ drawing
    def redraw(self, frame: bool = True) -> None:
        """Draw the executed frame at the step slider (unless ``frame=False``), the goal, and the imagined futures."""
        if self.sid is None or self._building:
            return
        if not frame and not self._frame_dirty:
            self.view.show_goal(self.history.current, visible=True)
            self._draw_futures()
            return
        task = self.meta["task"]
        kind = self.meta.get("robot", {}).get("kind", get_task(task).robot_kind)
        t = int(self.sl_step.value)
        if self.record is not None:
            fr = timeline.frame(self.record, t)
            scene, robot, joints = fr["scene"], fr["robot"], fr["joints"]
            obst = self.record.get("obstacle_points")
        else:
            scene, robot, joints = self.state["scene_points"], self.state["robot_points"], self.state["joints"]
            obst = self.state.get("obstacle_points")
            fr = None
        self.view.show_particles(scene)
        self.view.show_robot(kind, joints, robot)
        self.view.show_goal(self.history.current, visible=True)
        self.view.show_obstacle_points(obst, bool(self.cb_obst_pts.value))
        self._draw_overlays(t)
        self._frame_dirty = False
        self._draw_futures()
        if fr is not None:
            self.md_metrics.content = self.md_metrics.content.split(" ‖ ")[0] + f" ‖ step {fr['t']}: distance {fr['distance']:.4f} m"

    def _draw_overlays(self, t: int) -> None:
        """Comparison overlays: start / final state of this rollout, the compared rollout at the same step."""
        rec = self.record
        self.view.show_overlay("start", rec["scene_points"][0] if rec is not None and self.cb_ov_start.value else None, START_RGB)
        self.view.show_overlay("final", rec["scene_points"][-1] if rec is not None and self.cb_ov_final.value else None, FINAL_RGB)
        cr = self.compare_record
        if cr is None:
            self.view.show_overlay("other", None, COMPARE_RGB)
            self.html_compare.content = "<i>pick a second rollout of this session to overlay it (teal) and compare</i>"
            return
        ct = int(np.clip(t, 0, timeline.num_frames(cr) - 1))
        self.view.show_overlay("other", cr["scene_points"][ct], COMPARE_RGB, 0.7)

        def row(name, summary, arrays, tt):
            m = (summary or {}).get("metrics", {})
            steer = _steer_text(summary or {})
            d = timeline.frame(arrays, tt)["distance"]
            return (f"<tr><td><b>{name}</b></td><td>{steer}</td><td>{outcome_badge(m)}</td>"
                    f"<td>step {tt}: {d:.4f} m</td></tr>")

        self.html_compare.content = (
            "<table class='defwam-compare' style='font-size:12px;width:100%'>"
            + row(f"{self.rollout_id} (shown)", self.summary, rec, t)
            + row(f"<span style='color:{_hex(COMPARE_RGB)}'>{self.compare_id}</span> (overlay)", self.compare_summary, cr, ct)
            + "</table>")

    def _on_futures_toggle(self) -> None:
        self.cb_layers["futures"].value = bool(self.cb_futures.value)
        self.cb_layers["ghost"].value = bool(self.cb_futures.value)
        self.view.set_layer("futures", bool(self.cb_futures.value))
        self.view.set_layer("ghost", bool(self.cb_futures.value))
        self._draw_futures()

    def current_futures(self) -> timeline.Futures | None:
        """The futures the steering inspector shows (rollout at the step slider, or the live preview)."""
        if self.record is not None:
            return timeline.futures(self.record, int(self.sl_step.value), int(self.sl_imag.value))
        if self.preview_info is not None:
            return timeline.preview_futures(self.preview_info, int(self.sl_imag.value))
        return None

    def _isolated(self, K: int) -> int | None:
        v = self.dd_sample.value
        if v == ALL_SAMPLES or not v.startswith("#"):
            return None
        k = int(v[1:].split(" ", 1)[0])
        return k if 0 <= k < K else None

    def _sample_options(self, fut: timeline.Futures) -> tuple[str, ...]:
        return (ALL_SAMPLES,) + tuple(f"#{k} · {int(fut.collision_count[k])} collisions"
                                      f"{' · chosen' if k == fut.chosen else ''}" for k in range(len(fut.scene)))

    def _draw_futures(self) -> None:
        fut = self.current_futures() if self.cb_futures.value else None
        self.futures = fut
        if fut is None:
            self.view.show_futures(None)
            self.view.show_ghost("gripper", None)
            self.ghost_error = None
            self.md_inspect.content = "_no imagined futures (launch a steered rollout or enable the live preview)_"
            self.html_samples.content = ""
            return
        K = len(fut.scene)
        opts = self._sample_options(fut)
        if tuple(self.dd_sample.options) != opts:
            keep = self._isolated(K)
            self._building = True
            try:
                self.dd_sample.options = opts
                self.dd_sample.value = opts[keep + 1] if keep is not None else ALL_SAMPLES
            finally:
                self._building = False
        names = ("all",) + tuple(str(k) for k in range(K))
        if tuple(self.btn_samples.options) != names:
            self.btn_samples.options = names
        iso = self._isolated(K)
        mode = self.dd_robot_future.value
        ghost = mode == ROBOT_FUTURE_MODES[0]
        self.view.show_futures(fut.scene, fut.collide, fut.chosen, None if mode == "off" else fut.robot,
                               only_chosen=bool(self.cb_only_chosen.value), robot_collide=fut.robot_collide, isolate=iso,
                               robot_points="colliding" if ghost else "all")
        if ghost:
            self._draw_ghost(fut, iso)
        else:
            self.view.show_ghost(self._kind(), None)
            self.ghost_error = None
        ncol = int(fut.colliding.sum())
        cc = np.asarray(fut.collision_count).tolist()
        d, h = divmod(fut.frame, max(fut.horizon, 1))
        self.md_inspect.content = (
            f"plan {fut.plan} (made at step {fut.made_at}) · frame {fut.frame + 1}/{fut.num_frames} · "
            f"K={K} · depth {d + 1}, horizon step {h + 1} · chosen **{fut.chosen}**{' (fallback: all collide)' if fut.fallback else ''} · "
            f"**{ncol} sample(s) colliding at this frame** · collisions per sample (all frames): {cc}")
        self.html_samples.content = self._samples_table(fut, iso)

    def _on_pick_sample(self) -> None:
        """A sample picked (dropdown or its button): a sample steering rejected for collisions opens at its first
        colliding imagination frame, so its red (ghost links, scene points) is on screen at once."""
        if self._building:
            return
        fut = self.current_futures()
        k = self._isolated(len(fut.scene)) if fut is not None else None
        f = fut.preselect_frame(k) if k is not None else None
        self.sample_picked_t = time.perf_counter()
        if f is not None and f != int(self.sl_imag.value) and not self.sl_imag.disabled:
            self._building = True  # one redraw below, not one for the slider too
            try:
                self.sl_imag.value = f
            finally:
                self._building = False
            self.status(f"sample #{k}: {fut.reason(k)}; showing its first colliding frame ({f + 1}/{fut.num_frames})")
        self.redraw(False)
        self.client.flush()
        self.last_pick_redraw_s = time.perf_counter() - self.sample_picked_t  # pick -> scene updates sent

    def isolate(self, which: str | int | None) -> None:
        """Show only sample ``which`` (an index, or "all" / None for every sample)."""
        opts = tuple(self.dd_sample.options)
        if which in (None, "all", ALL_SAMPLES):
            self.dd_sample.value = ALL_SAMPLES
            return
        k = int(which)
        if not 0 <= k < len(opts) - 1:
            raise ServiceError(f"no sample {k} here (K={len(opts) - 1})")
        self.dd_sample.value = opts[k + 1]

    def _samples_table(self, fut: timeline.Futures, iso: int | None) -> str:
        rows = []
        for k in range(len(fut.scene)):
            first = fut.first_collision_frame(k)
            here = int(fut.frame_counts[k])
            col = _hex(COLLIDE_RGB) if here else (_hex(CHOSEN_RGB) if k == fut.chosen else "#444")
            mark = "▶ " if iso == k else ""
            rows.append(f"<tr style='color:{col}'><td>{mark}#{k}</td><td>{here}</td><td>{int(fut.collision_count[k])}</td>"
                        f"<td>{'-' if first is None else first + 1}</td><td>{_esc(fut.reason(k))}</td></tr>")
        return ("<table class='defwam-samples' style='font-size:12px;width:100%'><tr><th>sample</th><th>here</th><th>total</th>"
                "<th>1st hit</th><th>why</th></tr>" + "".join(rows) + "</table>"
                "<div style='font-size:11px;color:#666'>here: colliding points at this frame · total: over all D×H frames "
                "(the steering criterion) · 1st hit: first colliding imagination frame · click a sample above to isolate it</div>")

    def _kind(self) -> str:
        task = self.meta["task"] if self.meta else task_names()[0]
        return (self.meta or {}).get("robot", {}).get("kind", get_task(task).robot_kind)

    def _draw_ghost(self, fut: timeline.Futures, iso: int | None) -> None:
        """Ghosted robots of the shown samples: gripper links for each, the whole arm for the chosen (or
        isolated) one; IK on the imagined points, or the record's own IK solution where it has one."""
        from app import ghost

        K = len(fut.scene)
        shown = [iso] if iso is not None else ([fut.chosen] if self.cb_only_chosen.value else list(range(K)))
        if self.record is not None:
            q0 = self.record["joints"][int(np.clip(fut.made_at, 0, timeline.num_frames(self.record) - 1))]
            key = (self.sid, self.rollout_id, fut.plan, fut.frame)
        else:
            q0 = self.state["joints"]
            key = ("preview", self.sid, self.preview_seq, id(self.preview_info), fut.frame)
        poses, cols, err = ghost.ghost_instances(self._kind(), fut, q0, key=key, shown=shown, main=iso)
        self.ghost_error = err
        self.ghost_samples = shown
        self.view.show_ghost(self._kind(), poses, cols)

    def _on_first_collision(self) -> None:
        fut = self.current_futures()
        if fut is None:
            raise ServiceError("no imagined futures here")
        iso = self._isolated(len(fut.scene))
        cands = [iso] if iso is not None else list(range(len(fut.scene)))
        firsts = [(fut.first_collision_frame(k), k) for k in cands if fut.first_collision_frame(k) is not None]
        if not firsts:
            self.status("no collisions in these futures")
            return
        f, k = min(firsts)
        self.sl_imag.value = f
        self.status(f"sample #{k} first collides at imagination frame {f + 1}")

    # ------------------------------------------------------------------ goal editing
    def _apply_goal(self, pts: np.ndarray, label: str) -> None:
        box = self.service.workspace()
        info = self.service.task_info(self.meta["task"])
        pts = goal_edit.keep_sensible(pts, box, z_floor=float(info.get("particle_radius", 0.0)) * 0.5)
        self.history.push(pts, label)
        self._goal_changed(label)

    def _goal_changed(self, label: str | None) -> None:
        self.last_edit_t = getattr(self, "edit_started", None) or time.perf_counter()
        self.edit_started = None
        self.meta["goal_name"] = self.goal_name()
        g = self.history.current
        c = g.mean(axis=0)
        dist = ""
        try:
            t = get_task(self.meta["task"])
            ref = timeline.frame(self.record, int(self.sl_step.value))["scene"] if self.record is not None else self.state["scene_points"]
            dist = f"distance to goal ({t.metric}): **{t.goal_distance(ref, g):.4f} m** · "
        except Exception:  # noqa: BLE001 - the metric is informative only
            pass
        self.md_goal.content = (f"{dist}{len(g)} points · centre ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) · "
                                f"last edit: {self.history.label} · goal name: **{self.goal_name()}** · "
                                f"undo {'✓' if self.history.can_undo else '–'} redo {'✓' if self.history.can_redo else '–'}")
        self._update_gizmo()
        if self.cb_preview.value and self.record is None:
            self._request_preview()
        self.redraw(frame=self._frame_dirty)

    def _request_preview(self) -> None:
        self.preview_seq += 1
        seq = self.preview_seq
        self.preview_done.clear()
        t_edit = self.last_edit_t
        goal = self.history.current
        state = dict(self.state)
        task = self.meta["task"]
        steering = Steering(enabled=True, samples=int(self.sl_k.value), sigma=float(self.sl_sigma.value),
                            depth=int(self.sl_depth.value))
        ck = None if self.dd_ckpt.value == "newest" else self.dd_ckpt.value

        def show(info: dict) -> bool:
            """Draw a preview result if it is still the newest request; False if it is stale."""
            with self.lock:
                if seq != self.preview_seq or self.record is not None or self.closed:
                    return False
                self.preview_info = info
                F = info["imagined_scene"].shape[1] * info["imagined_scene"].shape[2]
                self._building = True  # slider limits change without a redraw each
                try:
                    self.sl_imag.max = max(F - 1, 1)
                    self.sl_imag.disabled = False
                finally:
                    self._building = False
                self._draw_futures()
                self.client.flush()
                return True

        def work():
            # Progressive: first the unperturbed sample one prediction deep (one forward at batch 1), drawn
            # at once; then all K samples D deep (D forwards at batch K) replace it.
            t_start = time.perf_counter()
            try:
                first = self.service.imagine(task, state, goal, steering.model_copy(update={"samples": 1, "depth": 1}), checkpoint=ck)
                t_first = time.perf_counter()
                if not show(first):
                    return
                t_shown = time.perf_counter()
                self.last_first_future_latency = t_shown - t_edit
                info = self.service.imagine(task, state, goal, steering, checkpoint=ck)
                t_imag = time.perf_counter()
            except Exception as exc:  # e.g. no checkpoint yet: the editor keeps working
                self.md_inspect.content = f"_preview unavailable: {exc}_"
                self.preview_done.set()
                return
            if not show(info):
                return
            t_end = time.perf_counter()
            self.last_preview_latency = t_end - t_edit
            self.last_preview_breakdown = {"to_thread_s": t_start - t_edit, "first_imagine_s": t_first - t_start,
                                           "first_draw_s": t_shown - t_first, "all_imagine_s": t_imag - t_shown,
                                           "all_draw_s": t_end - t_imag}
            self.md_goal.content += (f" · first future {self.last_first_future_latency * 1e3:.0f} ms, "
                                     f"all K {self.last_preview_latency * 1e3:.0f} ms")
            self.preview_done.set()

        threading.Thread(target=work, daemon=True).start()

    def _leave_rollout(self) -> None:
        """Goal edits show the live preview at the session's initial state (no rollout selected)."""
        if self.record is not None:
            self._frame_dirty = True
        self.record, self.rollout_id, self.summary = None, None, None
        self._building = True  # the dropdown change must not redraw before the edit is applied
        try:
            self.dd_rollout.value = INITIAL
            self.sl_step.value = 0
            _set_marks(self.sl_step, ())
        finally:
            self._building = False
        self.sl_step.disabled = True
        self.md_badge.content = ""
        self._update_plot()

    def _hide_sculpt(self) -> None:
        """Drop the sculpt handle: after any edit other than a sculpt drag, its anchor no longer lies on the goal."""
        self._sculpt_anchor = None
        if self.sculpt_gizmo is not None:
            self.sculpt_gizmo.visible = False

    def _on_sculpt_toggle(self) -> None:
        if self.cb_sculpt.value and self.cb_sketch.value:
            self.cb_sketch.value = False
        if not self.cb_sculpt.value:
            self._hide_sculpt()
            self.status("sculpt off")
        else:
            self.status("sculpt: click a goal point, then drag the small gizmo")

    def _on_preset(self) -> None:
        if not self.sid:
            return
        self.edit_started = time.perf_counter()
        pts = self.service.preset(self.meta["task"], self.dd_preset.value, obstacles=self.meta.get("obstacles"))
        self._hide_sculpt()
        self._leave_rollout()
        self._apply_goal(pts, self.dd_preset.value)

    def _on_scale(self) -> None:
        self._hide_sculpt()
        self._leave_rollout()
        self._apply_goal(goal_edit.transform(self.history.current, scale=float(self.sl_scale.value)), f"scale {self.sl_scale.value:.2f}")
        self.sl_scale.value = 1.0

    def _on_yaw(self) -> None:
        self._hide_sculpt()
        self._leave_rollout()
        self._apply_goal(goal_edit.transform(self.history.current, yaw=np.radians(float(self.sl_yaw.value))), f"rotate {self.sl_yaw.value:.0f}°")
        self.sl_yaw.value = 0

    def _on_undo(self) -> None:
        self.history.undo()
        self._hide_sculpt()
        self._leave_rollout()
        self._goal_changed("undo")
        self.status(f"undo → goal **{self.goal_name()}**")

    def _on_redo(self) -> None:
        self.history.redo()
        self._hide_sculpt()
        self._leave_rollout()
        self._goal_changed("redo")
        self.status(f"redo → goal **{self.goal_name()}**")

    def _on_from_state(self) -> None:
        if self.record is not None:
            pts = timeline.frame(self.record, int(self.sl_step.value))["scene"]
        else:
            pts = self.state["scene_points"]
        self._hide_sculpt()
        self._leave_rollout()
        self._apply_goal(np.array(pts, dtype=np.float32), "current state")

    def _on_upload(self) -> None:
        f = self.up_goal.value
        pts = goal_edit.load_points_file(f.name, f.content)
        pts = self.service.validate_goal(self.meta["task"], pts)
        self._hide_sculpt()
        self._leave_rollout()
        self._apply_goal(pts, f"upload {f.name[:30]}")

    def _on_download(self, fmt: str) -> None:
        g = self.history.current
        data = goal_edit.to_npy(g) if fmt == "npy" else goal_edit.to_ply(g)
        name = f"{self.sid}-goal.{fmt}"
        self.client.send_file_download(name, data, save_immediately=True)  # a download, not a toast with a link
        self.status(f"downloaded `{name}` ({len(data)} bytes)")

    def _update_gizmo(self) -> None:
        if self._building or self.history is None:
            return
        if self.cb_move.value:
            c = self.history.current.mean(axis=0)
            if self.gizmo is None:
                self.gizmo = self.client.scene.add_transform_controls(
                    "/inspector/goal_gizmo", scale=0.15, active_axes=(True, True, True), disable_sliders=False,
                    depth_test=False)
                self.gizmo.on_update(lambda ev: self._safe(self._on_gizmo, ev))
            self._gizmo_base = c
            self.gizmo.position = tuple(c)
            self.gizmo.wxyz = (1.0, 0.0, 0.0, 0.0)
            self.gizmo.visible = True
        elif self.gizmo is not None:
            self.gizmo.visible = False

    def _on_gizmo(self, ev) -> None:
        """While dragging the goal follows the gizmo (drawn only); on release the move becomes one edit."""
        if self._gizmo_base is None:
            return
        import viser.transforms as vtf

        R = vtf.SO3(np.asarray(self.gizmo.wxyz)).as_matrix()
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))  # keep only the rotation about z
        t = np.asarray(self.gizmo.position) - self._gizmo_base
        moved = goal_edit.transform(self.history.current, translation=t, yaw=yaw)
        if getattr(ev, "phase", "end") != "end":
            self.view.show_goal(moved, visible=True)
            return
        self._hide_sculpt()
        self._leave_rollout()
        self._apply_goal(moved, "move")

    def goal_from_text(self, text: str) -> np.ndarray:
        """A goal from a typed shape (a letter or a preset name), centred at "Place at (x, y)" and scaled /
        rotated by the Scale and Rotate sliders; one undoable edit."""
        from app import sketch

        if not self.sid:
            raise ServiceError("open a session first")
        task = self.meta["task"]
        name = sketch.shape_from_text(text, get_task(task).preset_names())
        pts = self.service.preset(task, name, obstacles=self.meta.get("obstacles"))
        pts = goal_edit.transform(pts, scale=float(self.sl_scale.value), yaw=np.radians(float(self.sl_yaw.value)))
        target = np.asarray(self.vec_place.value, dtype=np.float64)
        lo, hi = np.asarray(self.service.workspace()[0]), np.asarray(self.service.workspace()[1])
        target = np.clip(target, lo[:2], hi[:2])
        shift = np.r_[target - pts[:, :2].mean(0), 0.0]
        self.edit_started = time.perf_counter()
        self._hide_sculpt()
        self._leave_rollout()
        self._apply_goal(goal_edit.transform(pts, translation=shift), f"text {name}")
        self.status(f"goal from text: **{name}** at ({target[0]:.2f}, {target[1]:.2f})")
        return self.history.current

    # ------------------------------------------------------------------ sketching a rope goal
    def _on_sketch_toggle(self) -> None:
        if self.cb_sketch.value:
            self.cb_sculpt.value = False
            footprint = bool(self.meta) and get_task(self.meta["task"]).sketch == "footprint"
            what = "the corners of a footprint" if footprint else "points along the table"
            self.status(f"sketch: click {what}, then **Make goal**")
        else:
            self.status("sketch off")

    def _sketch_clear(self) -> None:
        self.sketch_points = []
        self.view.show_stroke(None)

    def sketch_add(self, ray_origin, ray_direction) -> np.ndarray | None:
        """Add the point where a click ray meets the table (at rope height) to the stroke; returns it."""
        from app import sketch

        info = self.service.task_info(self.meta["task"])
        z = float(info.get("particle_radius", 0.005))
        p = sketch.stroke_point(ray_origin, ray_direction, z)
        if p is None:
            self.status("sketch: the click did not hit the table")
            return None
        lo, hi = np.asarray(self.service.workspace()[0]), np.asarray(self.service.workspace()[1])
        p[:2] = np.clip(p[:2], lo[:2], hi[:2])
        self.sketch_points = getattr(self, "sketch_points", []) + [p]
        self.view.show_stroke(np.asarray(self.sketch_points))
        self.status(f"sketch: {len(self.sketch_points)} point(s); **Make goal** lays the rope along them")
        return p

    def sketch_to_goal(self) -> np.ndarray:
        """The goal from the sketch, one undoable edit (:meth:`Service.goal_from_sketch`): rope tasks lay the
        rope along the stroke (its particle count and length); sand fills the painted footprint polygon up
        to the sketch height."""
        pts = np.asarray(getattr(self, "sketch_points", []), dtype=np.float64).reshape(-1, 3)
        sand = get_task(self.meta["task"]).sketch == "footprint"
        if len(pts) < (3 if sand else 2):
            raise ServiceError(f"sketch: click at least {3 if sand else 2} points on the table first")
        goal = self.service.goal_from_sketch(self.sid, pts[:, :2], height=float(self.sl_sketch_h.value),
                                             seed=int(self.meta.get("seed", 0)))
        self._sketch_clear()
        self._hide_sculpt()
        self._leave_rollout()
        self._apply_goal(goal, "sketch")
        what = f"the footprint filled {self.sl_sketch_h.value:.3f} m high" if sand else "laid along the sketch"
        self.status(f"goal: {what} ({len(goal)} particles)")
        return self.history.current

    def _on_scene_click(self, ev) -> None:
        if getattr(self, "cb_sketch", None) is not None and self.cb_sketch.value and self.history is not None:
            self.sketch_add(ev.ray_origin, ev.ray_direction)
            return
        if not self.cb_sculpt.value or self.history is None:
            return
        g = self.history.current
        radius = float(self.sl_brush.value)
        idx = goal_edit.pick_on_ray(g, ev.ray_origin, ev.ray_direction, max_distance=max(0.5 * radius, 0.02))
        if idx is None:
            hit = goal_edit.ray_plane_z(ev.ray_origin, ev.ray_direction, float(np.median(g[:, 2])))
            if hit is None:
                return
            idx = int(np.argmin(np.linalg.norm(g - hit, axis=1)))
            if np.linalg.norm(g[idx] - hit) > radius:
                self.status("sculpt: no goal point near the click")
                return
        self._sculpt_anchor = g[idx].astype(np.float64)
        if self.sculpt_gizmo is None:
            self.sculpt_gizmo = self.client.scene.add_transform_controls(
                "/inspector/sculpt_gizmo", scale=0.08, disable_rotations=True, depth_test=False)
            self.sculpt_gizmo.on_update(lambda e: self._safe(self._on_sculpt_drag, e))
        self.sculpt_gizmo.position = tuple(self._sculpt_anchor)
        self.sculpt_gizmo.visible = True
        self.status(f"sculpt: picked goal point {idx}; drag the small gizmo (brush {radius:.3f} m)")

    def _on_sculpt_drag(self, ev) -> None:
        """While dragging the sculpted goal is drawn; on release it becomes one undoable edit."""
        if self._sculpt_anchor is None:
            return
        disp = np.asarray(self.sculpt_gizmo.position) - self._sculpt_anchor
        if getattr(ev, "phase", "end") != "end":
            self.view.show_goal(goal_edit.sculpt(self.history.current, self._sculpt_anchor, disp, float(self.sl_brush.value)))
            return
        self.sculpt(self._sculpt_anchor, disp)
        self._sculpt_anchor = np.asarray(self.sculpt_gizmo.position, dtype=np.float64)
        self.sculpt_gizmo.visible = True  # keep sculpting from where the drag ended

    def sculpt(self, center, displacement) -> None:
        """Move goal points near ``center`` by ``displacement`` with the brush falloff (one undoable edit)."""
        self._leave_rollout()
        self._apply_goal(goal_edit.sculpt(self.history.current, center, displacement, float(self.sl_brush.value)), "sculpt")

    # ------------------------------------------------------------------ screenshots
    def _on_screenshot(self) -> None:
        if not self.sid:
            return
        t0 = time.perf_counter()
        cam = self.client.camera
        view = {"position": np.asarray(cam.position, np.float64).tolist(), "look_at": np.asarray(cam.look_at, np.float64).tolist(),
                "fov": float(np.degrees(cam.fov)), "near": float(cam.near)}
        # the picture the user has: hidden layers stay hidden (they are hidden in the scene), and the near plane
        # (viser's capture always renders at 0.01 m) is applied to the scene for the capture
        W, H = export_size(getattr(cam, "image_width", 0), getattr(cam, "image_height", 0))
        with self.view.near_clipped(cam.position, cam.wxyz, view["near"]):
            img = self.client.get_render(H, W, transport_format="png", timeout=60.0)
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="PNG")
        png = buf.getvalue()
        name = f"ui-{time.strftime('%Y%m%d-%H%M%S')}"
        self._ensure_writable()
        self.service.save_screenshot(self.sid, name, png, {"rollout_id": self.rollout_id, "step": int(self.sl_step.value),
                                                           "depth": int(self.sl_imag.value), "render_s": time.perf_counter() - t0,
                                                           "camera": view, "preset": self._preset,
                                                           "hidden_layers": [k for k, v in self.view.layers.items() if not v]})
        self.client.send_file_download(f"{self.sid}-{name}.png", png, save_immediately=True)
        small = np.asarray(Image.fromarray(np.asarray(img)[..., :3]).resize((320, 180)))
        self.img_shot.image = small
        self.img_shot.visible = True
        path = f"/api/sessions/{self.sid}/screenshots/{name}"
        self.last_screenshot = {"name": name, "path": path}
        self.md_shot.content = (f"saved {name}.png into the session ({(time.perf_counter() - t0):.2f} s) and downloaded it · "
                                f"REST: [`{path}`]({path}) (on the API port)")

    def close(self) -> None:
        self.closed = True


def export_size(view_w: int, view_h: int, long_side: int = 1280) -> tuple[int, int]:
    """(width, height) of an exported PNG: the browser's view aspect (so the picture shows what the user frames),
    the longer side ``long_side`` pixels; 1280 x 720 when the view size is unknown."""
    try:
        w, h = float(view_w), float(view_h)
    except (TypeError, ValueError):
        w = h = 0.0
    if not (w > 0 and h > 0 and np.isfinite(w) and np.isfinite(h)):
        return long_side, round(long_side * 9 / 16)
    if w >= h:
        return long_side, max(int(round(long_side * h / w)), 1)
    return max(int(round(long_side * w / h)), 1), long_side


def _set_marks(slider, marks: tuple) -> None:
    """Marks under a slider (viser keeps them as a private prop, set at creation; updated here)."""
    try:
        from viser._gui_api import _build_slider_marks

        slider._marks = _build_slider_marks(tuple(marks)) if marks else None
    except Exception:  # noqa: BLE001 - marks are a convenience
        pass


def _esc(s: str) -> str:
    return str(s).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


class InspectorUI:
    """Attach the inspector to a viser server: one :class:`ClientUI` per connecting browser client."""

    def __init__(self, server, service: Service, *, default_session: str | None = None) -> None:
        self.server = server
        self.service = service
        self.default_session = default_session
        self.clients: dict[int, ClientUI] = {}
        self._lock = threading.Lock()
        server.scene.set_up_direction("+z")
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)

    def _connect(self, client) -> None:
        ui = ClientUI(client, self.service, default_session=self.default_session)
        with self._lock:
            self.clients[client.client_id] = ui

    def _disconnect(self, client) -> None:
        with self._lock:
            ui = self.clients.pop(client.client_id, None)
        if ui is not None:
            ui.close()
