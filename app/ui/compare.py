"""The Inspect tab's comparison: a second rollout of the session overlaid (teal) at the same step, start / final
state overlays, and both rollouts' outcomes side by side."""

from __future__ import annotations

import numpy as np

from app import timeline
from app.scene import COMPARE_RGB, FINAL_RGB, START_RGB
from app.ui.text import _hex, _steer_text, outcome_badge, rollout_label

NO_COMPARE = "(none)"


class ComparePanel:
    """Comparison folder of the Inspect tab of :class:`app.ui.ClientUI` (a part of it: every panel shares the
    client's state)."""

    def _build_compare_panel(self, gui) -> None:
        """Compared rollout, start / final overlays, the side-by-side table."""
        with gui.add_folder('Compare rollouts'):
            self.dd_compare = gui.add_dropdown("Compare with", (NO_COMPARE,))
            self.dd_compare.on_update(lambda _e: self._safe(self._on_pick_compare))
            self.cb_ov_start = gui.add_checkbox("Overlay start state", False)
            self.cb_ov_start.on_update(lambda _e: self._safe(self.redraw))
            self.cb_ov_final = gui.add_checkbox("Overlay final state", False)
            self.cb_ov_final.on_update(lambda _e: self._safe(self.redraw))
            self.html_compare = gui.add_html("")

    def _compare_options(self) -> tuple[str, ...]:
        rolls = (self.meta or {}).get("rollouts", [])
        return (NO_COMPARE,) + tuple(rollout_label(r) for r in rolls if r["id"] != self.rollout_id)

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
