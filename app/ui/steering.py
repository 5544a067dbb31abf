"""The Inspect tab's steering inspector: the K imagined futures at the chosen imagination frame (chosen /
other / colliding points, the imagined robot as ghosted IK meshes or raw points), the per-sample table, sample
isolation, the jump to a first collision, and the live preview of futures from the initial state after every
goal edit."""

from __future__ import annotations

import threading
import time

import numpy as np

from app import timeline
from app.scene import CHOSEN_RGB, COLLIDE_RGB
from app.schemas import Steering
from app.service import ServiceError
from app.ui.text import _esc, _hex

ALL_SAMPLES = "all samples"
ROBOT_FUTURE_MODES = ("ghost robot (IK meshes)", "predicted points", "off")


class SteeringPanel:
    """Steering inspector of the Inspect tab of :class:`app.ui.ClientUI` (a part of it: every panel shares the
    client's state)."""

    def _build_steering_panel(self, gui) -> None:
        """Futures toggles, imagined robot, imagination depth, samples."""
        with gui.add_folder('Steering inspector'):
            self.cb_futures = gui.add_checkbox("Show imagined futures", True)
            self.cb_futures.on_update(lambda _e: self._safe(self._on_futures_toggle))
            self.cb_only_chosen = gui.add_checkbox("Chosen future only", False)
            self.cb_only_chosen.on_update(lambda _e: self._safe(self.redraw, False))
            self.dd_robot_future = gui.add_dropdown("Imagined robot", ROBOT_FUTURE_MODES, initial_value=ROBOT_FUTURE_MODES[0])
            self.dd_robot_future.on_update(lambda _e: self._safe(self.redraw, False))
            self.sl_imag = gui.add_slider("Imagination depth", min=0, max=1, step=1, initial_value=0, disabled=True)
            self.sl_imag.on_update(lambda e: (self._guard_arrows(e), self._safe(self.redraw, False)))
            self.dd_sample = gui.add_dropdown("Isolate sample", (ALL_SAMPLES,))
            self.dd_sample.on_update(lambda _e: self._safe(self._on_pick_sample))
            self.btn_samples = gui.add_button_group("Samples", ("all",))
            self.btn_samples.on_click(lambda e: self._safe(self.isolate, e.target.value))
            self.btn_first_collision = gui.add_button("Jump to the sample's first collision")
            self.btn_first_collision.on_click(lambda _e: self._safe(self._on_first_collision))
            self.md_inspect = gui.add_markdown("")
            self.html_samples = gui.add_html("")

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
