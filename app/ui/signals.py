"""The Inspect tab's multi-signal timeline: distance to goal, gripper width + grasp command, joint positions and
the per-sample collision counts of the imagined futures, one uPlot each on the same step axis (x 0..T, cursors
synced, y axes one width so the plots line up), each with the shown step marked, and a "Jump to" list of the
steps worth seeing (:func:`app.timeline.events`: grasp changes, closest approach, first / most collisions) with
previous / next event buttons. viser's plots send no clicks back, so the jump is the list, the buttons and the
step slider under the plots (marked at steps whose futures collide)."""

from __future__ import annotations

import numpy as np

from app import timeline
from app.scene import CHOSEN_RGB, COMPARE_RGB
from app.ui.text import _HEX_GOAL, _hex

NO_EVENT = "(jump to a step)"
EVENT_BUTTONS = ("◀ event", "event ▶")
JOINT_HEX = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#7f7f7f", "#bcbd22")
SAMPLE_HEX = ("#4e79a7", "#f28e2b", "#b07aa1", "#76b7b2", "#edc948", "#ff9da7", "#9c755f", "#bab0ac")
NOW = {"stroke": "#222", "width": 0, "points": {"show": True, "size": 9, "fill": "#222"}}
AXIS_SIZE = 56  # px: every plot's y axis equally wide, so their step axes line up
SYNC = {"sync": {"key": "defwam-steps"}}


def _now(label: str) -> dict:
    return {"label": label, **NOW}


def _key(items: list[tuple[str, str]], prefix: str = "") -> str:
    """A one-line colour key under a plot (uPlot's own legend lists the marker series too)."""
    sw = "".join(f"<span style='white-space:nowrap;margin-right:8px'><span style='display:inline-block;width:14px;height:3px;"
                 f"vertical-align:middle;background:{c}'></span> {name}</span>" for name, c in items)
    return f"<div class='defwam-plot-key' style='font-size:11px;line-height:1.5;margin:-4px 0 6px 56px'>{prefix}{sw}</div>"


def _x_axes(extra: tuple = ()) -> tuple:
    return ({"size": 28}, {"size": AXIS_SIZE}) + tuple(extra)  # (x: the slider under the plots says "Step")


class SignalsPanel:
    """The signal plots and the jump list of the Inspect tab of :class:`app.ui.ClientUI` (a part of it: every
    panel shares the client's state). ``self.plot`` is the goal-distance plot (``data``: steps, distance, the
    shown step's dot, the compared rollout's distance); ``self.plots`` names all four."""

    def _build_signal_plots(self, gui) -> None:
        """The four plots (hidden until a rollout is selected: a new session has no signals to show)."""
        self.signals: timeline.Signals | None = None
        self.md_signals = gui.add_markdown("_select a rollout: its signals are plotted here on one step axis_")
        two = (np.arange(2, dtype=np.float64), np.full(2, np.nan), np.full(2, np.nan))
        self.plot = gui.add_uplot(
            two, ({"label": "step"}, {"label": "goal distance (m)", "stroke": _HEX_GOAL, "width": 2}, _now("now")),
            title="Distance to goal (m) · ● = shown step", aspect=2.4, axes=_x_axes(), cursor=SYNC,
            scales={"x": {"time": False}}, legend={"show": False}, visible=False)
        self.plot_gripper = gui.add_uplot(
            two + (np.full(2, np.nan), np.full(2, np.nan)),
            ({"label": "step"}, {"label": "width (m)", "stroke": "#2f4f4f", "width": 2}, _now("now"),
             {"label": "grasp command", "stroke": "#d97706", "width": 2, "scale": "grasp"}, {**_now("now"), "scale": "grasp"}),
            title="Gripper width (m) · grasp command (1 = close)", aspect=2.4, cursor=SYNC,
            axes=_x_axes(({"scale": "grasp", "side": 1, "size": 30, "grid": {"show": False}},)),
            scales={"x": {"time": False}, "grasp": {"auto": False, "range": (-0.1, 1.15)}}, legend={"show": False}, visible=False)
        self.plot_joints = gui.add_uplot(two, ({"label": "step"}, {"label": "q1"}, _now("now")), title="Joint positions",
                                         aspect=2.0, axes=_x_axes(), cursor=SYNC, scales={"x": {"time": False}},
                                         legend={"show": False}, visible=False)
        self.html_joints_key = gui.add_html("", visible=False)
        self.plot_collisions = gui.add_uplot(two, ({"label": "step"}, {"label": "sample 0"}, _now("now")),
                                             title="Imagined collisions per sample (plan behind each step)", aspect=2.0,
                                             axes=_x_axes(), cursor=SYNC, scales={"x": {"time": False}},
                                             legend={"show": False}, visible=False)
        self.html_collisions_key = gui.add_html("", visible=False)
        self.plots = {"distance": self.plot, "gripper": self.plot_gripper, "joints": self.plot_joints,
                      "collisions": self.plot_collisions}
        self.plot_range = (0.0, 1.0)

    def _build_jump(self, gui) -> None:
        """The jump list and previous / next event buttons (under the step slider)."""
        self.jump_events: list[tuple[int, str]] = []
        self.dd_jump = gui.add_dropdown("Jump to", (NO_EVENT,), disabled=True,
                                        hint="steps worth seeing, from the signals above: grasp changes, closest approach, collisions")
        self.dd_jump.on_update(lambda _e: self._safe(self._on_jump))
        self.btn_event = gui.add_button_group("Events", EVENT_BUTTONS)
        self.btn_event.on_click(lambda e: self._safe(self._on_event_button, e.target.value))

    # ------------------------------------------------------------------ data
    def _update_plot(self) -> None:
        """All four plots from the selected rollout (and the compared one's distance), or hidden without one."""
        if self.record is None:
            self.signals = None
            with self.client.atomic():
                for p in (*self.plots.values(), self.html_joints_key, self.html_collisions_key):
                    p.visible = False
                self.md_signals.content = "_select a rollout: its signals are plotted here on one step axis_"
                self.dd_jump.options = (NO_EVENT,)
                self.dd_jump.disabled = True
            self.jump_events = []
            return
        sig = timeline.signals(self.record, self._kind())
        self.signals = sig
        n = sig.num_steps
        x = sig.steps
        xs = {"time": False, "auto": False, "range": (0.0, float(max(n - 1, 1)))}
        t = int(self.sl_step.value)
        with self.client.atomic():
            self._plot_distance(sig, xs, t)
            self._plot_gripper(sig, xs, t)
            specs = [{"label": "step"}]
            data = [x]
            for j, name in enumerate(sig.joint_names):
                specs.append({"label": name, "stroke": JOINT_HEX[j % len(JOINT_HEX)], "width": 1.5})
                data.append(sig.joints[:, j])
            specs += [_now(f"now {name}") for name in sig.joint_names]
            data += [self._dot(sig.joints[:, j], t) for j in range(len(sig.joint_names))]
            lo, hi = timeline.axis_range(sig.joints, min_span=0.05)
            self._set(self.plot_joints, specs, data, {"x": xs, "y": {"auto": False, "range": (lo, hi)}})
            self.html_joints_key.content = _key([(name, JOINT_HEX[j % len(JOINT_HEX)]) for j, name in enumerate(sig.joint_names)])
            if sig.collisions is None:
                self.plot_collisions.visible = False
            else:
                K = sig.collisions.shape[1]
                specs = [{"label": "step"}] + [
                    {"label": f"sample {k}", "stroke": SAMPLE_HEX[k % len(SAMPLE_HEX)], "width": 1.5} for k in range(K)]
                specs.append({"label": "executed sample", "stroke": _hex(CHOSEN_RGB), "width": 2.5})
                specs.append(_now("now"))
                executed = np.array([sig.collisions[i, c] if c >= 0 else np.nan for i, c in enumerate(sig.chosen)])
                data = [x] + [sig.collisions[:, k] for k in range(K)] + [executed, self._dot(executed, t)]
                hi = float(max(np.nan_to_num(sig.collisions, nan=0.0).max(), 1.0))
                self._set(self.plot_collisions, specs, data, {"x": xs, "y": {"auto": False, "range": (0.0, hi * 1.08)}})
                self.html_collisions_key.content = _key([(f"{k}", SAMPLE_HEX[k % len(SAMPLE_HEX)]) for k in range(K)]
                                                        + [("executed", _hex(CHOSEN_RGB))], prefix="sample ")
            for key in ("distance", "joints"):
                self.plots[key].visible = True
            self.plot_gripper.visible = sig.width is not None
            self.plot_collisions.visible = self.html_collisions_key.visible = sig.collisions is not None
            self.html_joints_key.visible = True
            missing = ([] if sig.width is not None else ["gripper (a paddle has none)"]) + (
                [] if sig.collisions is not None else ["imagined collisions (no steering in this rollout)"])
            self.md_signals.content = (f"signals of **{self.rollout_id}** over {n - 1} steps" +
                                       (f" · not recorded: {', '.join(missing)}" if missing else ""))
            self.jump_events = timeline.events(sig)
            self._building_jump = True
            try:
                self.dd_jump.options = (NO_EVENT,) + tuple(f"step {s} · {lab}" for s, lab in self.jump_events)
                self.dd_jump.value = NO_EVENT
                self.dd_jump.disabled = False
            finally:
                self._building_jump = False

    def _plot_distance(self, sig: timeline.Signals, xs: dict, t: int) -> None:
        gd = sig.distance
        series = [gd]
        if self.compare_record is not None and "goal_distance" in self.compare_record:
            series.append(np.asarray(self.compare_record["goal_distance"], np.float64))
        n = max(len(s) for s in series)
        pad = [np.concatenate([s, np.full(n - len(s), np.nan)]) for s in series]
        lo, hi = timeline.axis_range(np.concatenate(series))
        specs = [{"label": "step"}, {"label": "goal distance (m)", "stroke": _HEX_GOAL, "width": 2}, _now("now")]
        data = [np.arange(n, dtype=np.float64), pad[0], self._dot(pad[0], t)]
        if len(pad) > 1:
            specs.append({"label": f"{self.compare_id}", "stroke": _hex(COMPARE_RGB), "width": 2, "dash": [6, 4]})
            data.append(pad[1])
        self._set(self.plot, specs, data, {"x": {**xs, "range": (0.0, float(max(n - 1, 1)))}, "y": {"auto": False, "range": (lo, hi)}})
        self.plot_range = (lo, hi)

    def _plot_gripper(self, sig: timeline.Signals, xs: dict, t: int) -> None:
        if sig.width is None:
            return
        w = sig.width
        lo, hi = timeline.axis_range(w)
        specs = list(self.plot_gripper.series)
        data = [sig.steps, w, self._dot(w, t), sig.grasp_command, self._dot(sig.grasp_command, t)]
        self._set(self.plot_gripper, specs, data, {"x": xs, "y": {"auto": False, "range": (lo, hi)},
                                                   "grasp": {"auto": False, "range": (-0.1, 1.15)}})

    @staticmethod
    def _dot(values: np.ndarray, t: int) -> np.ndarray:
        """NaN except ``values[t]``: the shown step's dot on a curve."""
        out = np.full(len(values), np.nan)
        if 0 <= t < len(values):
            out[t] = values[t]
        return out

    @staticmethod
    def _set(plot, specs: list, data: list, scales: dict) -> None:
        if len(plot.series) != len(specs) or tuple(plot.series) != tuple(specs):
            plot.series = tuple(specs)
        plot.scales = scales
        plot.data = tuple(np.asarray(d, np.float64) for d in data)

    def _update_marker(self) -> None:
        """Move every plot's dots to the shown step (the curves stay)."""
        if self.record is None or self.signals is None:
            return
        t = int(self.sl_step.value)
        with self.client.atomic():
            for plot in self.plots.values():
                if not plot.visible:
                    continue
                data = list(plot.data)
                specs = plot.series
                for i, s in enumerate(specs):
                    if str(s.get("label", "")).startswith("now"):
                        data[i] = self._dot(data[self._curve_of(specs, i)], t)
                plot.data = tuple(data)

    @staticmethod
    def _curve_of(specs, i: int) -> int:
        """The curve a "now" series marks: "now NAME" marks the series labelled NAME, a plain "now" the series
        just before it (on its scale)."""
        lab = str(specs[i].get("label"))
        if lab.startswith("now "):
            name = lab[4:]
            return next(j for j, s in enumerate(specs) if s.get("label") == name)
        return i - 1

    # ------------------------------------------------------------------ jumps
    def _on_jump(self) -> None:
        if getattr(self, "_building_jump", False) or self._building:
            return
        val = self.dd_jump.value
        if not val or val == NO_EVENT or self.record is None:
            return
        self._goto_step(int(val.split(" ", 2)[1]))

    def _goto_step(self, t: int) -> None:
        """Show step ``t`` (the slider's update redraws the frame and moves the markers)."""
        if self.record is None or self.sl_step.disabled:
            return
        self.sl_step.value = int(np.clip(t, 0, self.sl_step.max))

    def _on_event_button(self, which: str) -> None:
        """Previous / next event from the shown step."""
        if self.record is None or not self.jump_events:
            return
        t = int(self.sl_step.value)
        steps = sorted({s for s, _ in self.jump_events})
        if which == EVENT_BUTTONS[1]:
            nxt = [s for s in steps if s > t]
        else:
            nxt = [s for s in steps if s < t][::-1]
        if nxt:
            self._goto_step(nxt[0])
            self.status(f"step {nxt[0]}: " + "; ".join(lab for s, lab in self.jump_events if s == nxt[0]))
