"""The Goal tab: goal authoring (presets, a typed word or preset name, scale / rotate, a move gizmo, sculpting,
sketching on the table, upload / download, undo / redo). Every edit is one step of the goal history and refreshes
the live preview (:meth:`app.ui.steering.SteeringPanel._request_preview`)."""

from __future__ import annotations

import time

import numpy as np

from app import goal_edit, timeline
from app.service import ServiceError
from defwam.tasks import get_task, task_names


class GoalPanel:
    """Goal tab of :class:`app.ui.ClientUI` (a part of it: every panel shares the client's state)."""

    def _build_goal_panel(self, gui) -> None:
        """Presets, text goal, transforms, sculpt, sketch, history, upload / download."""
        self.dd_preset = gui.add_dropdown("Preset", get_task(task_names()[0]).preset_names())
        self.btn_preset = gui.add_button("Apply preset")
        self.btn_preset.on_click(lambda _e: self._safe(self._on_preset))
        self.txt_shape = gui.add_text("Goal from text", "",
                                      hint="a word (A-Z, 0-9, spaces, e.g. DEF or W): the rope writes it with its whole "
                                           "length, sand as ridges; or a preset name (circle, U, letter-W, ...)")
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

    def goal_name(self) -> str:
        """Name of the goal as it is now (the edit that produced the current history state; the session's own
        goal name for the state it was loaded with), so a rollout is labelled with the goal it really used."""
        if self.history is None:
            return "session"
        return self.initial_goal_name if self.history.label == "initial" else self.history.label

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
        """A goal from typed text (:meth:`Service.goal_from_text`, as ``POST .../goal/text``): a preset name wins,
        anything else is a word the rope writes with its whole length (sand: ridges along the strokes); its
        centroid at "Place at (x, y)" (clipped to the workspace), rotated by the Rotate slider and sized by the
        Scale slider (presets and sand; a rope word keeps the rope's size). One undoable edit."""
        if not self.sid:
            raise ServiceError("open a session first")
        lo, hi = np.asarray(self.service.workspace()[0]), np.asarray(self.service.workspace()[1])
        target = np.clip(np.asarray(self.vec_place.value, dtype=np.float64), lo[:2], hi[:2])
        res = self.service.goal_from_text(self.sid, text, center=target.tolist(), yaw_deg=float(self.sl_yaw.value),
                                          scale=float(self.sl_scale.value), seed=int(self.meta.get("seed", 0)))
        self.edit_started = time.perf_counter()
        self._hide_sculpt()
        self._leave_rollout()
        self._apply_goal(res["points"], res["name"])
        info = res["info"]
        if res["kind"] == "text" and info.get("rest_spacing"):
            facts = (f" · letters {info['letter_height'] * 100:.1f} cm high, {len(res['points'])} beads "
                     f"{info['rest_spacing'] * 1000:.1f} mm apart (the rope's rest spacing)")
        elif res["kind"] == "text":
            facts = (f" · letters {info['letter_height'] * 100:.1f} cm high, ridges "
                     f"{info['ridge_half_width'] * 200:.1f} cm wide")
        else:
            facts = ""
        self.status(f"goal from text: **{res['text']}** at ({target[0]:.2f}, {target[1]:.2f}){facts}")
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
        sand = get_task(self.meta["task"]).sketch == "footprint"
        then = "fills the footprint up to the sketch height" if sand else "lays the rope along them"
        self.status(f"sketch: {len(self.sketch_points)} point(s); **Make goal** {then}")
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
