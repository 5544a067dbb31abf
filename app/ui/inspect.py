"""The Inspect tab's timeline: the rollout picker, its outcome badge, the signal plots (:mod:`app.ui.signals`:
distance, gripper, joints, collisions on one step axis), the step slider (marked at steps whose futures collide)
with the jump list, playback (buttons, the "Playing" ticker, J K L / U I hotkeys) and the drawing of the
executed frame."""

from __future__ import annotations

import time

import numpy as np

from app import timeline
from app.ui.compare import NO_COMPARE
from app.ui.text import _steer_text, outcome_badge, rollout_label
from app.ui.widgets import set_marks
from defwam.tasks import get_task

INITIAL = "(initial state)"
TRANSPORT = ("«", "‹", "play/pause", "›", "»")  # first, back one, play/pause, forward one, last


class TimelinePanel:
    """Timeline of the Inspect tab of :class:`app.ui.ClientUI` (a part of it: every panel shares the client's
    state)."""

    def _build_timeline_panel(self, gui) -> None:
        """Rollout picker, badge, signal plots, step slider, jump list, playback."""
        with gui.add_folder('Timeline'):
            self.dd_rollout = gui.add_dropdown("Rollout", (INITIAL,))
            self.dd_rollout.on_update(lambda _e: self._safe(self._on_pick_rollout))
            self.md_badge = gui.add_html("")
            self._build_signal_plots(gui)
            self.sl_step = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0, disabled=True,
                                          hint="click the track or a mark (steps whose imagined futures collide) to jump")
            self.sl_step.on_update(lambda e: (self._guard_arrows(e), self._safe(self._on_step)))
            self._build_jump(gui)
            self.btn_transport = gui.add_button_group("Playback", TRANSPORT)
            self.btn_transport.on_click(lambda e: self._safe(self._on_transport, e.target.value))
            self.cb_play = gui.add_checkbox("Playing", False)
            self.sl_fps = gui.add_slider("FPS", min=1, max=30, step=1, initial_value=8)
            self.sl_fps.on_update(self._guard_arrows)
            self.md_metrics = gui.add_markdown("")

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
                set_marks(self.sl_step, tuple(timeline.collision_marks(arrays)[:24]))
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
                settle = int(np.asarray(arrays.get("settling", ()), bool).sum())
                steps = f"{n - 1 - settle} policy + {settle} settle steps" if settle else f"{n - 1} steps"
                self.md_metrics.content = (f"**{rid}** · goal **{summary.get('goal_name')}** · {steer} · {steps} · "
                                           + " · ".join(parts))
                self.md_badge.content = outcome_badge(m)
                self.record, self.summary, self.rollout_id = arrays, summary, rid  # last: watchers poll rollout_id
            else:
                self.sl_step.value = 0
                self.sl_step.disabled = True
                set_marks(self.sl_step, ())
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
        self._share_enable()
        self.redraw()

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

    def _leave_rollout(self) -> None:
        """Goal edits show the live preview at the session's initial state (no rollout selected)."""
        if self.record is not None:
            self._frame_dirty = True
        self.record, self.rollout_id, self.summary = None, None, None
        self._building = True  # the dropdown change must not redraw before the edit is applied
        try:
            self.dd_rollout.value = INITIAL
            self.sl_step.value = 0
            set_marks(self.sl_step, ())
        finally:
            self._building = False
        self.sl_step.disabled = True
        self.md_badge.content = ""
        self._update_plot()
        self._share_enable()
