"""The Trials tab: a ``defwam eval``-style summary of one checkpoint on the session's goal over N seeds. "Run
trials" submits one batch (the session seed, +1, ..., with the Rollout tab's checkpoint, max steps and steering;
through the same service path as "Launch rollout", so a demo session is forked first), shows the batch's progress
while its jobs run, then a table of the trials (:meth:`app.service.Service.trials`: seed, final / initial goal
distance, final L2, grasped, success, steps), the success rate and a histogram of final / initial on the service's
fixed bins over [0, 1.5]."""

from __future__ import annotations

import threading
import time

import numpy as np

from app.schemas import Steering
from app.service import NotFound, ServiceError
from app.ui.rollout import FINISHED
from app.ui.text import _esc

TRIALS_HINT = ("one rollout per seed (the session's seed, +1, ...) toward the session's current goal, with the Rollout "
               "tab's checkpoint, max steps and steering")


def _f(v, fmt: str = ".3f", none: str = "–") -> str:
    return none if v is None else format(v, fmt)


def _yes(v) -> str:
    return "–" if v is None else ("✓" if v else "✗")


def trials_table(out: dict) -> str:
    """The per-trial rows of a :meth:`~app.service.Service.trials` answer as an HTML table."""
    rows = []
    for r in out["rows"]:
        ok = r["success"]
        col = "" if ok is None else f" style='color:{'#14a03c' if ok else '#d22'};font-weight:600'"
        rows.append(f"<tr class='defwam-trial'><td>{r['seed']}</td><td>{_f(r['final_over_initial'])}</td>"
                    f"<td>{_f(r['final_l2_cm'], '.2f')}</td><td>{_yes(r['grasped'])}</td><td{col}>{_yes(ok)}</td>"
                    f"<td>{r['steps'] if r['steps'] is not None else '–'}</td><td><code>{_esc(r['rollout_id'])}</code></td></tr>")
    if not rows:
        return "<i>no finished trials yet</i>"
    return ("<table class='defwam-trials' style='font-size:12px;width:100%'><tr><th>seed</th><th>final/initial</th>"
            "<th>final L2 (cm)</th><th>grasped</th><th>success</th><th>steps</th><th>rollout</th></tr>"
            f"{''.join(rows)}</table>")


def trials_headline(out: dict) -> str:
    """Markdown: N, success rate (or why there is none), grasp rate, median / mean / quartiles of final / initial."""
    s = out["summary"]
    parts = [f"**N = {s['n']}**"]
    if s["success_rate"] is not None:
        parts.append(f"**success rate {100 * s['success_rate']:.0f}%** ({s['successes']}/{s['success_n']})")
    else:
        parts.append(f"success rate: n/a (task `{out['task']}` defines no success check)")
    if s["grasp_rate"] is not None:
        parts.append(f"grasped {100 * s['grasp_rate']:.0f}%")
    r = s["final_over_initial"]
    if r is not None:
        parts.append(f"final/initial median **{r['median']:.3f}** (IQR {r['q1']:.3f}–{r['q3']:.3f}), mean {r['mean']:.3f}")
    l2 = s["final_l2_cm"]
    if l2 is not None:
        parts.append(f"final L2 median {l2['median']:.2f} cm")
    above = s["histogram"]["above"]
    if above:
        parts.append(f"{above} above 1.5 (not in the histogram)")
    return " · ".join(parts)


def histogram_outline(hist: dict) -> tuple[np.ndarray, np.ndarray]:
    """The histogram as a stepped outline uPlot can fill (it draws lines, not bars): x at every edge twice."""
    e = np.asarray(hist["edges"], np.float64)
    c = np.asarray(hist["counts"], np.float64)
    x = np.repeat(e, 2)
    y = np.concatenate([[0.0], np.repeat(c, 2), [0.0]])
    return x, y


class TrialsPanel:
    """Trials tab of :class:`app.ui.ClientUI` (a part of it: every panel shares the client's state)."""

    def _build_trials_panel(self, gui) -> None:
        """Number of seeds, run / cancel, progress, the success rate line, the table and the histogram."""
        self.trial_batch: str | None = None
        self.trial_jobs: list[str] = []
        self.trial_result: dict | None = None
        gui.add_markdown("A checkpoint over N seeds, as `defwam eval` reports it: " + TRIALS_HINT + ".")
        self.sl_trials = gui.add_slider("Seeds (N)", min=1, max=32, step=1, initial_value=8, hint=TRIALS_HINT)
        self.btn_trials = gui.add_button("Run trials", color="green")
        self.btn_trials.on_click(lambda _e: self._safe(self._on_run_trials))
        self.btn_trials_cancel = gui.add_button("Cancel trials", color="red", disabled=True)
        self.btn_trials_cancel.on_click(lambda _e: self._safe(self._on_cancel_trials))
        self.progress_trials = gui.add_progress_bar(0.0)
        self.md_trials = gui.add_markdown("_no trials run from this page yet_")
        self.md_trials_summary = gui.add_markdown("")
        self.html_trials = gui.add_html("")
        zero = (np.zeros(2), np.zeros(2))
        self.plot_trials = gui.add_uplot(
            zero, ({"label": "final / initial"}, {"label": "trials", "stroke": "#1c6fd1", "width": 2, "fill": "rgba(28,111,209,0.25)",
                                                   "points": {"show": False}}),
            title="final / initial goal distance (trials per bin of 0.1)", aspect=2.2, legend={"show": False},
            scales={"x": {"time": False, "auto": False, "range": (0.0, 1.5)}}, visible=False)

    def _on_run_trials(self) -> None:
        if not self.sid:
            raise ServiceError("open or create a session first")
        active = [j for j in self._trial_job_records() if j["status"] not in FINISHED]
        if active:
            raise ServiceError(f"trials of batch {self.trial_batch} are still running ({len(active)} jobs); cancel them first")
        gname = self.goal_name()
        self._ensure_writable()  # a demo is forked first, as for "Launch rollout"
        self.service.set_goal(self.sid, self.history.current, goal_name=gname)
        ck = None if self.dd_ckpt.value == "newest" else self.dd_ckpt.value
        steering = Steering(enabled=bool(self.cb_steer.value), samples=int(self.sl_k.value),
                            sigma=float(self.sl_sigma.value), depth=int(self.sl_depth.value))
        n = int(self.sl_trials.value)
        base = int((self.meta or {}).get("seed", 0))
        seeds = [(base + i) % (2**31) for i in range(n)]
        jobs = self.service.submit_rollouts(self.sid, goals=[{"session": True}], seeds=seeds, max_steps=int(self.sl_steps.value),
                                            steering=steering, checkpoint=ck, label="trials")
        self.trial_batch, self.trial_jobs, self.trial_result = jobs[0].spec.batch, [j.id for j in jobs], None
        self.session_jobs.extend(self.trial_jobs)
        self.btn_trials_cancel.disabled = False
        self.progress_trials.value = 0.0
        self.progress_trials.animated = True
        self.md_trials.content = (f"batch `{self.trial_batch}`: {n} trials queued (goal **{_esc(gname)}**, checkpoint "
                                  f"`{jobs[0].spec.checkpoint}`, seeds {seeds[0]}–{seeds[-1]}, {int(self.sl_steps.value)} steps)")
        self.md_trials_summary.content = ""
        self.html_trials.content = ""
        self.plot_trials.visible = False
        self._refresh_jobs(force=True)
        threading.Thread(target=self._watch_trials, args=(self.trial_batch, self.sid), daemon=True,
                         name=f"defwam-trials-{self.trial_batch}").start()

    def _trial_job_records(self) -> list[dict]:
        out = []
        for jid in self.trial_jobs:
            try:
                out.append(self.service.job(jid))
            except NotFound:  # dropped from the bounded job history: long finished
                continue
        return out

    def _on_cancel_trials(self) -> None:
        pending = [j for j in self._trial_job_records() if j["status"] not in FINISHED]
        for j in pending:
            self.service.cancel_job(j["id"])
        self.status(f"batch `{self.trial_batch}`: cancel requested for {len(pending)} jobs")

    def _watch_trials(self, batch: str, sid: str) -> None:
        """Progress of the batch while its jobs run; the table and histogram each time a trial finishes."""
        shown_done = -1
        while not self.closed and self.trial_batch == batch:
            jobs = self._trial_job_records()
            done = sum(j["status"] == "done" for j in jobs)
            finished = all(j["status"] in FINISHED for j in jobs)
            counts = {s: sum(j["status"] == s for j in jobs) for s in ("done", "running", "queued", "failed", "cancelled")}
            try:
                self.progress_trials.value = float(np.clip(100 * np.mean([j["progress"] for j in jobs] or [1.0]), 0, 100))
                self.md_trials.content = (f"batch `{batch}`: **{counts['done']}/{len(jobs)} done**"
                                          + "".join(f", {v} {k}" for k, v in counts.items() if v and k != "done")
                                          + ("" if finished else " …"))
                if done != shown_done or finished:
                    shown_done = done
                    self._show_trials(sid, batch)
            except Exception:  # noqa: BLE001 - the page went away
                return
            if finished:
                break
            time.sleep(0.3)
        if self.closed or self.trial_batch != batch:
            return
        self.btn_trials_cancel.disabled = True
        self.progress_trials.animated = False
        errors = [j for j in self._trial_job_records() if j["status"] == "failed"]
        if errors:
            self.md_trials.content += f" · first error: {_esc(errors[0]['error'] or '')[:300]}"
        self._refresh_jobs(force=True)
        if self.sid == sid:
            with self.lock:  # the new rollouts appear in the Inspect tab's list (the shown one stays)
                self.meta = self.service.get_session(sid)
                self._refresh_rollouts(self.rollout_id)

    def _show_trials(self, sid: str, batch: str) -> None:
        """The batch's trials: success rate line, table, histogram (:meth:`~app.service.Service.trials`)."""
        out = self.service.trials(sid, batch=batch)
        self.trial_result = out
        with self.client.atomic():
            self.md_trials_summary.content = trials_headline(out)
            self.html_trials.content = trials_table(out)
            hist = out["summary"]["histogram"]
            x, y = histogram_outline(hist)
            top = float(max(max(hist["counts"], default=0), 1))
            self.plot_trials.scales = {"x": {"time": False, "auto": False, "range": (0.0, 1.5)},
                                       "y": {"auto": False, "range": (0.0, top * 1.15)}}
            self.plot_trials.data = (x, y)
            self.plot_trials.visible = out["summary"]["n"] > 0
