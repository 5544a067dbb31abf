"""The Rollout tab: checkpoint (with its training and eval numbers), steering settings, launch / cancel with a
progress bar, and the session's job queue."""

from __future__ import annotations

import threading
import time

import numpy as np

from app.schemas import Steering
from app.service import NotFound, ServiceError
from app.ui.text import _esc

FINISHED = ("done", "failed", "cancelled")


def job_steps(j: dict) -> str:
    """"step s/max", or past the policy's ``max_steps`` "max/max + k settle" (rope-hang's settle steps)."""
    s, m = int(j.get("step") or 0), int(j.get("max_steps") or 0)
    return f"step {m}/{m} + {s - m} settle" if m and s > m else f"step {s}/{m}"


class RolloutPanel:
    """Rollout tab of :class:`app.ui.ClientUI` (a part of it: every panel shares the client's state)."""

    def _build_rollout_panel(self, gui) -> None:
        """Checkpoint, steps, steering, launch / cancel, progress, job queue."""
        self.dd_ckpt = gui.add_dropdown("Checkpoint", ("newest",))
        self.md_ckpt = gui.add_markdown("")
        self.dd_ckpt.on_update(lambda _e: self._safe(self._show_checkpoint_info))
        self.sl_steps = gui.add_slider("Max steps", min=2, max=200, step=1, initial_value=30,
                                       hint="steps the policy acts; a task that releases at the end (rope-hang) then "
                                            "adds its settle steps, gripper open and arm held")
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
            if job_id == self.job_id and self.sid == sid:  # (another session's job does not write this one's line)
                try:
                    self.progress.value = float(np.clip(100 * j["progress"], 0, 100))
                    self.md_job.content = f"job `{job_id}`: **{j['status']}** {job_steps(j)}"
                except Exception:
                    return
            if j["status"] in FINISHED:
                break
            time.sleep(0.2)
        if self.closed or j is None:
            return
        self._refresh_jobs(force=True)
        latest = job_id == self.job_id and self.sid == sid
        if job_id == self.job_id:
            self.btn_cancel.disabled = True
            self.progress.animated = False
        if j["status"] == "failed" and self.sid == sid:
            self.md_job.content = f"job `{job_id}` **failed**: {j['error']}"
        elif j["status"] == "failed":  # launched in a session this client has left: said once, not in this one's line
            self.error(f"job {job_id} of session {sid} failed: {j['error']}")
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
                        f"<td>{int(round(100 * j['progress']))}% ({job_steps(j)})</td>"
                        f"<td>{_esc(str(j['goal_name']))}{res}{err}</td></tr>")
        text = ("<table class='defwam-jobs' style='font-size:12px;width:100%'><tr><th>job</th><th>status</th><th>progress</th>"
                f"<th>goal / result</th></tr>{''.join(rows)}</table>") if rows else "<i>no jobs for this session yet</i>"
        if text == self._jobs_text and not force:
            return
        self._jobs_text = text
        self.html_jobs.content = text
        active = tuple(f"{j['id']} · {j['status']}" for j in jobs if j["status"] not in FINISHED)
        self.dd_job.options = active or ("(none)",)
