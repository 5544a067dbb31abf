"""The client shell: :class:`ClientUI`, the inspector of one connected browser (its state, the tabs its panels
fill, error handling), and :class:`InspectorUI`, which gives each connecting client its own."""

from __future__ import annotations

import threading
import traceback

import numpy as np

from app import goal_edit, timeline
from app.scene import SceneView
from app.service import Service, ServiceError
from app.ui.compare import ComparePanel
from app.ui.goal import GoalPanel
from app.ui.inspect import TimelinePanel
from app.ui.keys import KeyMap
from app.ui.rollout import RolloutPanel
from app.ui.session import SessionPanel
from app.ui.share import SharePanel
from app.ui.signals import SignalsPanel
from app.ui.steering import SteeringPanel
from app.ui.text import _HEX_GOAL
from app.ui.trials import TrialsPanel
from app.ui.view import ViewPanel
from defwam.tasks import get_task, task_names


class ClientUI(SessionPanel, GoalPanel, RolloutPanel, TrialsPanel, TimelinePanel, SignalsPanel, SteeringPanel, ComparePanel,
               SharePanel, ViewPanel, KeyMap):
    """The inspector for one connected browser client.

    A thin shell over one module per panel (:mod:`app.ui.session`, :mod:`~app.ui.goal`, :mod:`~app.ui.rollout`,
    :mod:`~app.ui.trials`, :mod:`~app.ui.inspect`, :mod:`~app.ui.signals`, :mod:`~app.ui.steering`, :mod:`~app.ui.compare`, :mod:`~app.ui.share`, :mod:`~app.ui.view`): it holds the
    client's state (session, goal history, shown rollout, preview, camera), builds the tabs the panels fill and
    turns any error of a GUI action into a status line (:meth:`_safe`)."""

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
        tab_trials = tabs.add_tab("Trials")
        with tab_sess:
            self._build_session_panel(gui)
        with tab_goal:
            self._build_goal_panel(gui)
        with tab_roll:
            self._build_rollout_panel(gui)
        with tab_trials:
            self._build_trials_panel(gui)
        with tab_insp:
            self._build_timeline_panel(gui)
            self._build_steering_panel(gui)
            self._build_compare_panel(gui)
            self._build_share_panel(gui)
        with tab_view:
            self._build_view_panel(gui)
        self._build_legend(gui)
        self._build_hotkeys(gui)

        self.gizmo = None
        self.sculpt_gizmo = None
        self.client.scene.on_click()(lambda ev: self._safe(self._on_scene_click, ev))
        self.client.camera.on_update(lambda cam: (self._note_orbit(cam), self._on_camera_moved(cam)))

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

    def _kind(self) -> str:
        task = self.meta["task"] if self.meta else task_names()[0]
        return (self.meta or {}).get("robot", {}).get("kind", get_task(task).robot_kind)

    def close(self) -> None:
        self.closed = True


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
