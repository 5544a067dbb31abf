"""The Session tab: pick, open, save (name, notes, goal, camera) and create sessions; a demo is forked at the
first change. :meth:`SessionPanel.load_session` opens a session in every panel."""

from __future__ import annotations

import numpy as np

from app import goal_edit
from app.ui.text import _id_from_label, _label, default_rollout
from defwam.tasks import get_task, task_names


class SessionPanel:
    """Session tab of :class:`app.ui.ClientUI` (a part of it: every panel shares the client's state)."""

    def _build_session_panel(self, gui) -> None:
        """Session picker, save, new session."""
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

    def _session_options(self) -> tuple[str, ...]:
        opts = tuple(_label(m) for m in sorted(self.service.list_sessions(), key=lambda m: (not m.get("demo"), m["id"])))
        return opts or ("(none)",)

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
            self._reset_lines()
            self.status(f"session **{meta.get('name')}** ({task}, seed {meta.get('seed')}, {len(rollouts)} rollouts)")

    def _reset_lines(self) -> None:
        """What belongs to the session left, not to the one opened: the "Goal from text" field, the job line and
        progress bar (a job of the other session keeps running; its line is in that session's queue), the
        screenshot and share lines."""
        self.txt_shape.value = ""
        self.md_job.content = ""
        self.progress.value = 0.0
        self.progress.animated = False
        self.md_shot.content = ""
        self.img_shot.visible = False
        self.md_share.content = f"_{self._rerun_missing}_" if self._rerun_missing else ""
