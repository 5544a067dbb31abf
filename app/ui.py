"""The viser inspector: goal authoring, rollout launch, timeline scrubbing and the steering inspector.

A thin face over :class:`app.service.Service`: every browser tab gets its own :class:`ClientUI` (its own GUI
panel and scene, on ``client.gui`` / ``client.scene``), so several users (and the headless screenshot
client) never disturb each other. All callbacks are plain ``def`` (viser runs them in its thread pool);
nothing here calls ``get_render`` from an ``async`` callback.
"""

from __future__ import annotations

import threading
import time
import traceback

import numpy as np

from app import goal_edit, presets, timeline
from app.scene import GOAL_RGB, SceneView
from app.service import Service, ServiceError

_HEX_GOAL = "#%02x%02x%02x" % GOAL_RGB
INITIAL = "(initial state)"


def _label(meta: dict) -> str:
    star = "★ " if meta.get("demo") else ""
    return f"{star}{meta.get('name') or meta['id']} [{meta['id']}]"


def _id_from_label(label: str) -> str | None:
    if "[" in label and label.endswith("]"):
        return label.rsplit("[", 1)[1][:-1]
    return None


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
        self.record = None  # RolloutRecord arrays of the selected rollout
        self.rollout_id: str | None = None
        self.preview_info: dict | None = None
        self.preview_seq = 0
        self.last_edit_t = 0.0
        self.last_preview_latency: float | None = None  # edit -> all K futures drawn, seconds
        self.last_first_future_latency: float | None = None  # edit -> first (unperturbed) future drawn
        self.last_preview_breakdown: dict = {}
        self.preview_done = threading.Event()
        self.job_id: str | None = None
        self.closed = False
        self._frame_dirty = True
        self._sculpt_anchor: np.ndarray | None = None
        self._gizmo_base: np.ndarray | None = None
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
        tab_goal, tab_roll, tab_insp, tab_sess = (tabs.add_tab("Goal"), tabs.add_tab("Rollout"), tabs.add_tab("Inspect"),
                                                  tabs.add_tab("Session"))
        with tab_sess:
            self.dd_session = gui.add_dropdown("Session", self._session_options())
            self.btn_load = gui.add_button("Load session")
            self.btn_load.on_click(lambda _e: self._safe(self._on_load))
            self.dd_task = gui.add_dropdown("Task", ("rope", "rope-hang", "granular"), initial_value="rope")
            self.num_seed = gui.add_number("Seed", 0, min=0, max=2**31 - 1, step=1)
            self.btn_new = gui.add_button("New session")
            self.btn_new.on_click(lambda _e: self._safe(self._on_new))
            self.txt_name = gui.add_text("Name", "")
            self.txt_notes = gui.add_text("Notes", "")
            self.btn_save = gui.add_button("Save session")
            self.btn_save.on_click(lambda _e: self._safe(self._on_save))

        with tab_goal:
            self.dd_preset = gui.add_dropdown("Preset", presets.preset_names("rope"))
            self.btn_preset = gui.add_button("Apply preset")
            self.btn_preset.on_click(lambda _e: self._safe(self._on_preset))
            self.cb_move = gui.add_checkbox("Move goal (gizmo)", False)
            self.cb_move.on_update(lambda _e: self._safe(self._update_gizmo))
            self.sl_scale = gui.add_slider("Scale", min=0.5, max=1.5, step=0.05, initial_value=1.0)
            self.btn_scale = gui.add_button("Apply scale")
            self.btn_scale.on_click(lambda _e: self._safe(self._on_scale))
            self.sl_yaw = gui.add_slider("Rotate (deg)", min=-180, max=180, step=5, initial_value=0)
            self.btn_yaw = gui.add_button("Apply rotation")
            self.btn_yaw.on_click(lambda _e: self._safe(self._on_yaw))
            self.cb_sculpt = gui.add_checkbox("Sculpt: click the goal", False)
            self.sl_brush = gui.add_slider("Brush radius (m)", min=0.01, max=0.2, step=0.005, initial_value=0.05)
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
            self.sl_steps = gui.add_slider("Max steps", min=2, max=200, step=1, initial_value=30)
            self.cb_steer = gui.add_checkbox("Steering", True)
            self.sl_k = gui.add_slider("K samples", min=1, max=16, step=1, initial_value=6)
            self.sl_sigma = gui.add_slider("Sigma (m)", min=0.0, max=0.05, step=0.002, initial_value=0.01)
            self.sl_depth = gui.add_slider("Depth D", min=1, max=6, step=1, initial_value=2)
            self.btn_launch = gui.add_button("Launch rollout", color="green")
            self.btn_launch.on_click(lambda _e: self._safe(self._on_launch))
            self.btn_cancel = gui.add_button("Cancel rollout", color="red", disabled=True)
            self.btn_cancel.on_click(lambda _e: self._safe(self._on_cancel))
            self.progress = gui.add_progress_bar(0.0)
            self.md_job = gui.add_markdown("")
            self.cb_preview = gui.add_checkbox("Live preview of imagined futures", True)

        with tab_insp, gui.add_folder("Timeline"):
            self.dd_rollout = gui.add_dropdown("Rollout", (INITIAL,))
            self.dd_rollout.on_update(lambda _e: self._safe(self._on_pick_rollout))
            self.sl_step = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0, disabled=True)
            self.sl_step.on_update(lambda _e: self._safe(self.redraw))
            self.cb_play = gui.add_checkbox("Playing", False)
            self.sl_fps = gui.add_slider("FPS", min=1, max=30, step=1, initial_value=8)
            self.plot = gui.add_uplot(
                (np.arange(2, dtype=np.float64), np.zeros(2)),
                ({"label": "step"}, {"label": "goal distance (m)", "stroke": _HEX_GOAL, "width": 2}),
                title="Goal distance (m) per step", aspect=2.0, scales={"x": {"time": False}, "y": {"auto": True}},
                legend={"show": False})
            self.md_metrics = gui.add_markdown("")

        with tab_insp, gui.add_folder("Steering inspector"):
            self.cb_futures = gui.add_checkbox("Show imagined futures", True)
            self.cb_futures.on_update(lambda _e: self._safe(self.redraw))
            self.cb_only_chosen = gui.add_checkbox("Chosen future only", False)
            self.cb_only_chosen.on_update(lambda _e: self._safe(self.redraw))
            self.sl_imag = gui.add_slider("Imagination depth", min=0, max=1, step=1, initial_value=0, disabled=True)
            self.sl_imag.on_update(lambda _e: self._safe(self.redraw))
            self.md_inspect = gui.add_markdown("")

        with tab_insp, gui.add_folder("View"):
            self.cb_goal = gui.add_checkbox("Show goal", True)
            self.cb_goal.on_update(lambda _e: self._safe(self.redraw))
            self.cb_obst_pts = gui.add_checkbox("Show obstacle points", False)
            self.cb_obst_pts.on_update(lambda _e: self._safe(self.redraw))
            self.btn_shot = gui.add_button("Screenshot (PNG)")
            self.btn_shot.on_click(lambda _e: self._safe(self._on_screenshot))
            self.md_shot = gui.add_markdown("")

        self.gizmo = None
        self.sculpt_gizmo = None
        self.client.scene.on_click()(lambda ev: self._safe(self._on_scene_click, ev))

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
            self.status(f"⚠ {exc}")
        except Exception as exc:  # noqa: BLE001
            self.status(f"⚠ {type(exc).__name__}: {exc}")
            traceback.print_exc()

    def status(self, text: str) -> None:
        try:
            self.md_status.content = text
        except Exception:
            pass

    # ------------------------------------------------------------------ sessions
    def _on_load(self) -> None:
        sid = _id_from_label(self.dd_session.value)
        if sid:
            self.load_session(sid)

    def _on_new(self) -> None:
        meta = self.service.create_session(self.dd_task.value, seed=int(self.num_seed.value), name=self.txt_name.value or "")
        self.dd_session.options = self._session_options()
        self.load_session(meta["id"])

    def _on_save(self) -> None:
        if not self.sid:
            return
        self.service.set_goal(self.sid, self.history.current, goal_name=self.meta.get("goal_name", "custom"))
        cam = self.client.camera
        camera = {"position": np.asarray(cam.position).tolist(), "look_at": np.asarray(cam.look_at).tolist(),
                  "fov": float(np.degrees(cam.fov))}
        self.meta = self.service.update_session(self.sid, name=self.txt_name.value, notes=self.txt_notes.value, camera=camera)
        self.dd_session.options = self._session_options()
        self.status(f"saved session **{self.meta['name']}**")

    def load_session(self, sid: str, rollout_id: str | None = None) -> None:
        """Open session ``sid``: scene, goal, camera, rollout list (and the newest rollout)."""
        with self.lock:
            meta = self.service.get_session(sid)
            arrays = self.service.session_arrays(sid)
            task = meta["task"]
            info = self.service.backend.task_info(task)
            self.sid, self.meta, self.state = sid, meta, arrays
            self.history = goal_edit.GoalHistory(arrays["goal"])
            self.view.clear()
            self._frame_dirty = True
            self.view.setup(task, meta.get("obstacles", []), self.service.workspace(), info.get("particle_radius", 0.005))
            self.dd_preset.options = tuple(presets.preset_names(task))
            if meta.get("goal_name") in self.dd_preset.options:
                self.dd_preset.value = meta["goal_name"]
            self.dd_session.value = _label(meta) if _label(meta) in self.dd_session.options else self.dd_session.value
            self.txt_name.value = meta.get("name", "")
            self.txt_notes.value = meta.get("notes", "")
            cks = self.service.checkpoints(task)
            self.dd_ckpt.options = ("newest",) + tuple(c["name"] for c in cks)
            self.preview_info = None
            self._set_camera(meta.get("camera"))
            rollouts = meta.get("rollouts", [])
            self._refresh_rollouts(rollout_id or (rollouts[-1]["id"] if rollouts else None))
            self._goal_changed(label=None)
            self.status(f"session **{meta.get('name')}** ({task}, seed {meta.get('seed')}, {len(rollouts)} rollouts)")

    def _set_camera(self, cam: dict | None) -> None:
        """Point this client's camera as in ``cam`` (after the browser reported its first camera state,
        otherwise the client's own default would override it)."""
        if not cam:
            return

        def apply():
            c = self.client.camera
            t0 = time.time()
            while c.update_timestamp == 0.0 and time.time() - t0 < 10 and not self.closed:
                time.sleep(0.05)
            try:
                with self.client.atomic():
                    c.up_direction = (0.0, 0.0, 1.0)
                    c.position = tuple(cam["position"])
                    c.look_at = tuple(cam["look_at"])
                    if cam.get("fov"):
                        c.fov = float(np.radians(cam["fov"]))
            except Exception as exc:  # noqa: BLE001
                self.status(f"camera not set: {exc}")

        threading.Thread(target=apply, daemon=True).start()

    # ------------------------------------------------------------------ rollouts / timeline
    def _refresh_rollouts(self, select: str | None) -> None:
        rolls = (self.meta or {}).get("rollouts", [])
        labels = tuple(f"{r['id']} · {r.get('goal_name', '')} · seed {r.get('seed')}{' · steer' if (r.get('steering') or {}).get('enabled') else ''}"
                       for r in rolls)
        self._building = True
        try:
            self.dd_rollout.options = (INITIAL,) + labels
            self.dd_rollout.value = INITIAL
        finally:
            self._building = False
        if select:
            lab = next((lab for lab in labels if lab.startswith(select + " ")), None)
            if lab:
                self.dd_rollout.value = lab
        self._on_pick_rollout()

    def _on_pick_rollout(self) -> None:
        if self._building:
            return
        val = self.dd_rollout.value
        rid = val.split(" ", 1)[0] if val and val != INITIAL else None
        if rid == self.rollout_id and self.record is not None:
            return
        self.record, self.rollout_id = None, None
        if rid and self.sid:
            summary, rec = self.service.rollout(self.sid, rid)
            self.record, self.rollout_id = rec.arrays, rid
            n = timeline.num_frames(rec.arrays)
            self.sl_step.max = max(n - 1, 1)
            self.sl_step.value = 0
            self.sl_step.disabled = False
            F = timeline.imagination_frames(rec.arrays)
            self.sl_imag.max = max(F - 1, 1)
            self.sl_imag.value = min(self.sl_imag.value, max(F - 1, 0))
            self.sl_imag.disabled = F == 0
            gd = rec.arrays.get("goal_distance", np.zeros(n))
            self.plot.data = (np.arange(len(gd), dtype=np.float64), np.asarray(gd, dtype=np.float64))
            m = summary.get("metrics", {})
            keys = ("initial_distance", "final_distance", "chamfer", "emd", "iou")
            parts = [f"{k.replace('_distance', '')}: {m[k]:.4f}" for k in keys if isinstance(m.get(k), float) and np.isfinite(m[k])]
            if m.get("success") is not None:
                parts.append(f"success: {m['success']}")
            self.md_metrics.content = f"**{rid}** · {summary.get('steps')} steps · " + " · ".join(parts)
        else:
            self.sl_step.disabled = True
            self.plot.data = (np.arange(2, dtype=np.float64), np.zeros(2))
            self.md_metrics.content = "_no rollout yet_"
        self.redraw()

    def _on_launch(self) -> None:
        if not self.sid:
            raise ServiceError("open or create a session first")
        self.service.set_goal(self.sid, self.history.current, goal_name=self.meta.get("goal_name", "custom"))
        ck = None if self.dd_ckpt.value == "newest" else self.dd_ckpt.value
        steering = {"enabled": bool(self.cb_steer.value), "num_samples": int(self.sl_k.value),
                    "sigma": float(self.sl_sigma.value), "depth": int(self.sl_depth.value)}
        jobs = self.service.submit_rollouts(self.sid, max_steps=int(self.sl_steps.value), steering=steering, checkpoint=ck,
                                            label="ui")
        self.job_id = jobs[0].id
        self.btn_cancel.disabled = False
        self.btn_launch.disabled = True
        self.progress.value = 0.0
        self.progress.animated = True
        self.md_job.content = f"job `{self.job_id}` queued"
        threading.Thread(target=self._watch_job, args=(self.job_id, self.sid), daemon=True).start()

    def _on_cancel(self) -> None:
        if self.job_id:
            self.service.cancel_job(self.job_id)

    def _watch_job(self, job_id: str, sid: str) -> None:
        while not self.closed:
            j = self.service.job(job_id)
            try:
                self.progress.value = float(np.clip(100 * j["progress"], 0, 100))
                self.md_job.content = f"job `{job_id}`: **{j['status']}** step {j['step']}/{j['max_steps']}"
            except Exception:
                return
            if j["status"] in ("done", "failed", "cancelled"):
                break
            time.sleep(0.2)
        if self.closed:
            return
        self.btn_cancel.disabled = True
        self.btn_launch.disabled = False
        self.progress.animated = False
        if j["status"] == "failed":
            self.md_job.content = f"job `{job_id}` **failed**: {j['error']}"
        elif j["status"] == "done" and self.sid == sid:
            with self.lock:
                self.meta = self.service.get_session(sid)
                self._refresh_rollouts(j["rollout_id"])
            self.md_job.content = f"job `{job_id}` **done** → rollout `{j['rollout_id']}`"

    def _play_loop(self) -> None:
        while not self.closed:
            fps = float(self.sl_fps.value) if not self.closed else 8.0
            time.sleep(1.0 / max(fps, 1.0))
            if self.cb_play.value and self.record is not None and not self.sl_step.disabled:
                nxt = int(self.sl_step.value) + 1
                self.sl_step.value = 0 if nxt > self.sl_step.max else nxt  # on_update redraws

    # ------------------------------------------------------------------ drawing
    def redraw(self, frame: bool = True) -> None:
        """Draw the executed frame at the step slider (unless ``frame=False``), the goal, and the imagined futures."""
        if self.sid is None or self._building:
            return
        if not frame:
            self.view.show_goal(self.history.current, visible=bool(self.cb_goal.value))
            self._draw_futures()
            return
        task = self.meta["task"]
        kind = self.meta.get("robot", {}).get("kind", "paddle" if task == "granular" else "gripper")
        if self.record is not None:
            fr = timeline.frame(self.record, int(self.sl_step.value))
            scene, robot, joints = fr["scene"], fr["robot"], fr["joints"]
            obst = self.record.get("obstacle_points")
        else:
            scene, robot, joints = self.state["scene_points"], self.state["robot_points"], self.state["joints"]
            obst = self.state.get("obstacle_points")
            fr = None
        self.view.show_particles(scene)
        self.view.show_robot(kind, joints, robot)
        self.view.show_goal(self.history.current, visible=bool(self.cb_goal.value))
        self.view.show_obstacle_points(obst, bool(self.cb_obst_pts.value))
        self._frame_dirty = False
        self._draw_futures()
        if fr is not None:
            self.md_metrics.content = self.md_metrics.content.split(" ‖ ")[0] + f" ‖ step {fr['t']}: distance {fr['distance']:.4f} m"

    def _draw_futures(self) -> None:
        fut = None
        if self.cb_futures.value:
            if self.record is not None:
                fut = timeline.futures(self.record, int(self.sl_step.value), int(self.sl_imag.value))
            elif self.preview_info is not None:
                fut = timeline.preview_futures(self.preview_info, int(self.sl_imag.value))
        if fut is not None:
            self.view.show_futures(fut.scene, fut.collide, fut.chosen, fut.robot, only_chosen=bool(self.cb_only_chosen.value))
            ncol = int(fut.collide.any(axis=1).sum())
            self.md_inspect.content = (
                f"plan {fut.plan} (made at step {fut.made_at}) · frame {fut.frame + 1}/{fut.num_frames} · "
                f"K={len(fut.scene)} · chosen **{fut.chosen}**{' (fallback: all collide)' if fut.fallback else ''} · "
                f"{ncol} sample(s) colliding at this frame · collisions per sample: {np.asarray(fut.collision_count).tolist()}")
        else:
            self.view.show_futures(None)
            self.md_inspect.content = "_no imagined futures (launch a steered rollout or enable the live preview)_"

    # ------------------------------------------------------------------ goal editing
    def _apply_goal(self, pts: np.ndarray, label: str) -> None:
        box = self.service.workspace()
        info = self.service.backend.task_info(self.meta["task"])
        pts = goal_edit.keep_sensible(pts, box, z_floor=float(info.get("particle_radius", 0.0)) * 0.5)
        self.history.push(pts, label)
        self.meta["goal_name"] = label
        self._goal_changed(label)

    def _goal_changed(self, label: str | None) -> None:
        self.last_edit_t = getattr(self, "edit_started", None) or time.perf_counter()
        self.edit_started = None
        g = self.history.current
        c = g.mean(axis=0)
        dist = ""
        try:
            from defwam.policy.tasks import get_task, goal_distance

            t = get_task(self.meta["task"])
            ref = timeline.frame(self.record, int(self.sl_step.value))["scene"] if self.record is not None else self.state["scene_points"]
            dist = f"distance to goal ({t.distance}): **{goal_distance(t, ref, g):.4f} m** · "
        except Exception:  # noqa: BLE001 - the metric is informative only
            pass
        self.md_goal.content = (f"{dist}{len(g)} points · centre ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) · "
                                f"last edit: {self.history.label} · undo {'✓' if self.history.can_undo else '–'} "
                                f"redo {'✓' if self.history.can_redo else '–'}")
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
        steering = {"num_samples": int(self.sl_k.value), "sigma": float(self.sl_sigma.value), "depth": int(self.sl_depth.value)}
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
                first = self.service.imagine(task, state, goal, dict(steering, num_samples=1, depth=1), checkpoint=ck)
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
        self.record, self.rollout_id = None, None
        self._building = True  # the dropdown change must not redraw before the edit is applied
        try:
            self.dd_rollout.value = INITIAL
        finally:
            self._building = False
        self.sl_step.disabled = True
        self.plot.data = (np.arange(2, dtype=np.float64), np.zeros(2))

    def _on_preset(self) -> None:
        if not self.sid:
            return
        self.edit_started = time.perf_counter()
        pts = self.service.preset(self.meta["task"], self.dd_preset.value, obstacles=self.meta.get("obstacles"))
        self._leave_rollout()
        self._apply_goal(pts, self.dd_preset.value)

    def _on_scale(self) -> None:
        self._leave_rollout()
        self._apply_goal(goal_edit.transform(self.history.current, scale=float(self.sl_scale.value)), f"scale {self.sl_scale.value:.2f}")
        self.sl_scale.value = 1.0

    def _on_yaw(self) -> None:
        self._leave_rollout()
        self._apply_goal(goal_edit.transform(self.history.current, yaw=np.radians(float(self.sl_yaw.value))), f"rotate {self.sl_yaw.value:.0f}°")
        self.sl_yaw.value = 0

    def _on_undo(self) -> None:
        self.history.undo()
        self._leave_rollout()
        self._goal_changed("undo")

    def _on_redo(self) -> None:
        self.history.redo()
        self._leave_rollout()
        self._goal_changed("redo")

    def _on_from_state(self) -> None:
        if self.record is not None:
            pts = timeline.frame(self.record, int(self.sl_step.value))["scene"]
        else:
            pts = self.state["scene_points"]
        self._leave_rollout()
        self._apply_goal(np.array(pts, dtype=np.float32), "current state")

    def _on_upload(self) -> None:
        f = self.up_goal.value
        pts = goal_edit.load_points_file(f.name, f.content)
        pts = self.service.validate_goal(self.meta["task"], pts)
        self._leave_rollout()
        self._apply_goal(pts, f"upload {f.name[:30]}")

    def _on_download(self, fmt: str) -> None:
        g = self.history.current
        data = goal_edit.to_npy(g) if fmt == "npy" else goal_edit.to_ply(g)
        self.client.send_file_download(f"{self.sid}-goal.{fmt}", data)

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
        self._leave_rollout()
        self._apply_goal(moved, "move")

    def _on_scene_click(self, ev) -> None:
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

    def sculpt(self, center, displacement) -> None:
        """Move goal points near ``center`` by ``displacement`` with the brush falloff (one undoable edit)."""
        self._leave_rollout()
        self._apply_goal(goal_edit.sculpt(self.history.current, center, displacement, float(self.sl_brush.value)), "sculpt")

    # ------------------------------------------------------------------ screenshots
    def _on_screenshot(self) -> None:
        if not self.sid:
            return
        t0 = time.perf_counter()
        img = self.client.get_render(720, 1280, transport_format="png", timeout=20.0)
        from PIL import Image
        import io

        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="PNG")
        png = buf.getvalue()
        name = f"ui-{time.strftime('%Y%m%d-%H%M%S')}"
        self.service.store.save_screenshot(self.sid, name, png, {"rollout_id": self.rollout_id, "step": int(self.sl_step.value),
                                                                 "depth": int(self.sl_imag.value), "render_s": time.perf_counter() - t0})
        self.client.send_file_download(f"{self.sid}-{name}.png", png)
        self.md_shot.content = f"saved `{name}.png` into the session ({(time.perf_counter() - t0):.2f} s)"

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
