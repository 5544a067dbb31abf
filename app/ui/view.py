"""The View tab and the camera: presets (top, side, frame, gripper), follow gripper, a camera per session, layer
visibility, the floating legend, and PNG export of the view as the user has it."""

from __future__ import annotations

import io
import threading
import time

import numpy as np

from app import timeline
from app.scene import LAYERS, NEAR_DEFAULT, arm_surface_points, camera_preset, default_view
from app.service import ServiceError
from app.ui.text import legend_html
from defwam.tasks import get_task

CAMERA_PRESETS = ("Top", "Side", "Frame", "Gripper")
TRANSPORT = ("«", "‹", "play/pause", "›", "»")  # first, back one, play/pause, forward one, last
LAYER_LABELS = {"robot": "Robot", "scene": "Rope / sand", "goal": "Goal", "obstacles": "Obstacles",
                "futures": "Imagined futures", "ghost": "Ghosted robot", "table": "Table + workspace",
                "compare": "Comparison overlays"}


class ViewPanel:
    """View tab and camera of :class:`app.ui.ClientUI` (a part of it: every panel shares the client's state)."""

    def _build_view_panel(self, gui) -> None:
        """Camera presets, follow, layers, legend toggle, screenshot."""
        with gui.add_folder("Camera"):
            self.btn_camera = gui.add_button_group("Preset", CAMERA_PRESETS)
            self.btn_camera.on_click(lambda e: self._safe(self.camera_preset, e.target.value.lower()))
            self.cb_follow = gui.add_checkbox("Follow gripper", False)
            self.cb_follow.on_update(lambda _e: self._safe(self._follow))
        with gui.add_folder("Layers"):
            self.cb_layers = {}
            for name in LAYERS:
                cb = gui.add_checkbox(LAYER_LABELS[name], True)
                cb.on_update(lambda _e, n=name: self._safe(self._on_layer, n))
                self.cb_layers[name] = cb
            self.cb_goal = self.cb_layers["goal"]
            self.cb_obst_pts = gui.add_checkbox("Obstacle points (steering's view)", False)
            self.cb_obst_pts.on_update(lambda _e: self._safe(self.redraw))
            self.cb_legend = gui.add_checkbox("Legend", True)
            self.cb_legend.on_update(lambda _e: self._safe(self._on_legend))
        with gui.add_folder("Screenshot"):
            self.btn_shot = gui.add_button("Screenshot (PNG)")
            self.btn_shot.on_click(lambda _e: self._safe(self._on_screenshot))
            self.md_shot = gui.add_markdown("")
            self.img_shot = gui.add_image(np.full((9, 16, 3), 255, np.uint8), label="last screenshot", visible=False)

    def _build_legend(self, gui) -> None:
        """The legend floats in the view (bottom left)."""
        self.legend_panel = gui.add_panel()
        with self.legend_panel.add_tab("Legend"):
            self.html_legend = gui.add_html(legend_html())
        self.legend_panel.float(x=12, y=-12, width=230)

    def session_view(self, meta: dict, arrays: dict) -> dict:
        """The camera a session opens with: the one saved with it, or where it holds only the stock default
        (every new session and demo), :func:`app.scene.default_view`: rope / sand and goal framed, the arm out
        of the way. Near plane at viser's default, no preset, not following."""
        from app.service import camera_default

        task = meta["task"]
        saved = meta.get("camera") or {}
        stock = camera_default(task)
        fov = float(saved.get("fov") or stock["fov"])
        is_stock = not saved or all(np.allclose(saved.get(k, stock[k]), stock[k]) for k in ("position", "look_at"))
        if not is_stock:
            return {"position": list(saved["position"]), "look_at": list(saved["look_at"]), "fov": fov,
                    "near": NEAR_DEFAULT, "preset": None, "follow": False}
        kind = meta.get("robot", {}).get("kind", get_task(task).robot_kind)
        pts = np.concatenate([np.asarray(arrays["scene_points"], np.float64), np.asarray(arrays["goal"], np.float64)])
        v = default_view(pts, arm_surface_points(kind, arrays["joints"]), fov_deg=fov)
        return {"position": v["position"], "look_at": v["look_at"], "fov": fov, "near": NEAR_DEFAULT, "preset": "default",
                "follow": False}

    def camera_state(self) -> dict | None:
        """This client's camera as the browser last reported it: position, look_at, up, fov (deg), near (m), the
        preset it is in and whether it follows the gripper; None before the browser reported one."""
        c = self.client.camera
        if c.update_timestamp == 0.0:
            return None
        return {"position": np.asarray(c.position, np.float64).tolist(), "look_at": np.asarray(c.look_at, np.float64).tolist(),
                "up": np.asarray(c.up_direction, np.float64).tolist(), "fov": float(np.degrees(c.fov)), "near": float(c.near),
                "preset": self._preset, "follow": bool(self.cb_follow.value)}

    def _set_camera(self, cam: dict | None) -> None:
        """Point this client's camera as in ``cam`` (:meth:`camera_state`'s keys; near defaults to viser's 0.01 m,
        so no preset's clipping carries over), after the browser reported its first camera state (otherwise the
        client's own default would override it); "Follow gripper" as ``cam`` says."""
        if not cam:
            return
        self._preset = cam.get("preset")
        self._top_near = float(cam.get("near") or NEAR_DEFAULT) if self._preset == "top" else None
        self._camera_pending = True
        follow = bool(cam.get("follow"))
        if bool(self.cb_follow.value) != follow:
            self.cb_follow.value = follow  # (its callback waits for the camera below)

        def apply():
            c = self.client.camera
            t0 = time.time()
            while c.update_timestamp == 0.0 and time.time() - t0 < 10 and not self.closed:
                time.sleep(0.05)
            try:
                with self.client.atomic():
                    c.up_direction = tuple(cam.get("up") or (0.0, 0.0, 1.0))
                    c.position = tuple(cam["position"])
                    c.look_at = tuple(cam["look_at"])
                    if cam.get("fov"):
                        c.fov = float(np.radians(cam["fov"]))
                    c.near = float(cam.get("near") or NEAR_DEFAULT)
                self._camera_ready = True
            except Exception as exc:  # noqa: BLE001
                self.last_camera_error = str(exc)
                self.status(f"camera not set: {exc}")
            finally:
                self._camera_pending = False
            if follow:
                self._safe(self._follow)

        threading.Thread(target=apply, daemon=True).start()

    def _on_camera_moved(self, cam) -> None:
        """The Top preset's near-plane cut belongs to the top view: once the user orbits well away from
        straight down (more than 30 degrees), the near plane goes back to viser's default. Only reports of a
        browser that shows the cut count (one still in flight from before the preset is not the user orbiting)."""
        if self._preset != "top" or self._camera_pending or self._top_near is None:
            return
        try:
            if abs(float(cam.near) - self._top_near) > 1e-4:
                return
            f = np.asarray(cam.look_at, np.float64) - np.asarray(cam.position, np.float64)
            n = np.linalg.norm(f)
            if n > 1e-9 and -f[2] / n < np.cos(np.radians(30.0)):
                self._preset, self._top_near = None, None
                cam.near = NEAR_DEFAULT
        except Exception:  # noqa: BLE001 - the client went away
            pass

    # ------------------------------------------------------------------ camera / layers / legend
    def _tcp(self) -> np.ndarray | None:
        """World position of the tool centre point at the shown frame."""
        import torch

        from app.scene import RobotPoser

        joints = timeline.frame(self.record, int(self.sl_step.value))["joints"] if self.record is not None else self.state["joints"]
        kind = self.meta.get("robot", {}).get("kind", get_task(self.meta["task"]).robot_kind)
        with torch.no_grad():
            T = RobotPoser.model(kind).tcp_pose(torch.as_tensor(np.asarray(joints, np.float32))[None])
        return T[0, :3, 3].double().cpu().numpy()

    def camera_preset(self, name: str) -> dict:
        """Move the camera to preset ``name`` (top, side, frame, gripper); returns {position, look_at}."""
        if self.sid is None:
            raise ServiceError("open a session first")
        scene = timeline.frame(self.record, int(self.sl_step.value))["scene"] if self.record is not None else self.state["scene_points"]
        pts = np.concatenate([np.asarray(scene, np.float64), np.asarray(self.history.current, np.float64)])
        cam = self.client.camera
        fov = float(np.degrees(cam.fov)) if cam.fov else 50.0
        out = camera_preset(name, pts, fov_deg=fov, tcp=self._tcp() if name == "gripper" else None,
                            avoid=self._arm_points() if name == "frame" else None)
        self._preset = name
        self._top_near = out["near"] if name == "top" else None
        with self.client.atomic():
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.position = tuple(out["position"])
            cam.look_at = tuple(out["look_at"])
            cam.near = out["near"]  # the top view cuts the arm away with the near plane; others reset it
        if name != "gripper" and self.cb_follow.value:
            self.cb_follow.value = False
        self.status(f"camera: {name}")
        return out

    def _arm_points(self) -> np.ndarray:
        """Surface samples of the whole robot at the shown frame (what a default view keeps off the scene)."""
        joints = timeline.frame(self.record, int(self.sl_step.value))["joints"] if self.record is not None else self.state["joints"]
        return arm_surface_points(self._kind(), joints)

    def _follow(self) -> None:
        """With "Follow gripper" on, look at the gripper at the shown frame. Turned on, the camera starts from the
        gripper preset's close-up offset; while following it keeps the offset the user orbits to. The near
        plane is viser's default (a Top view's cut would slice the close-up away). The position is set before
        the look-at: viser's position setter shifts look_at by the same offset, so the other order (as before)
        aimed the camera past the gripper at empty table, the blank view of issue 26."""
        if not self.cb_follow.value or self.sid is None or self._camera_pending:
            return
        cam = self.client.camera
        tcp = self._tcp()
        off = np.asarray(cam.position, np.float64) - np.asarray(cam.look_at, np.float64)
        n = float(np.linalg.norm(off))
        if self._preset != "follow" or not np.isfinite(off).all() or not 0.05 < n < 1.5 or abs(off[2]) > 0.97 * n:
            off = np.asarray(camera_preset("gripper", tcp[None], tcp=tcp)["position"]) - tcp
        self._preset = "follow"
        with self.client.atomic():  # position first: viser moves look_at along with a new position
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.near = NEAR_DEFAULT
            cam.position = tuple(tcp + off)
            cam.look_at = tuple(tcp)

    def _on_layer(self, name: str) -> None:
        self.view.set_layer(name, bool(self.cb_layers[name].value))

    def _on_legend(self) -> None:
        self.legend_panel.visible = bool(self.cb_legend.value)

    # ------------------------------------------------------------------ screenshots
    def _on_screenshot(self) -> None:
        if not self.sid:
            return
        t0 = time.perf_counter()
        cam = self.client.camera
        view = {"position": np.asarray(cam.position, np.float64).tolist(), "look_at": np.asarray(cam.look_at, np.float64).tolist(),
                "fov": float(np.degrees(cam.fov)), "near": float(cam.near)}
        # the picture the user has: hidden layers stay hidden (they are hidden in the scene), and the near plane
        # (viser's capture always renders at 0.01 m) is applied to the scene for the capture
        W, H = export_size(getattr(cam, "image_width", 0), getattr(cam, "image_height", 0))
        with self.view.near_clipped(cam.position, cam.wxyz, view["near"]):
            img = self.client.get_render(H, W, transport_format="png", timeout=60.0)
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="PNG")
        png = buf.getvalue()
        name = f"ui-{time.strftime('%Y%m%d-%H%M%S')}"
        self._ensure_writable()
        self.service.save_screenshot(self.sid, name, png, {"rollout_id": self.rollout_id, "step": int(self.sl_step.value),
                                                           "depth": int(self.sl_imag.value), "render_s": time.perf_counter() - t0,
                                                           "camera": view, "preset": self._preset,
                                                           "hidden_layers": [k for k, v in self.view.layers.items() if not v]})
        self.client.send_file_download(f"{self.sid}-{name}.png", png, save_immediately=True)
        small = np.asarray(Image.fromarray(np.asarray(img)[..., :3]).resize((320, 180)))
        self.img_shot.image = small
        self.img_shot.visible = True
        path = f"/api/sessions/{self.sid}/screenshots/{name}"
        self.last_screenshot = {"name": name, "path": path}
        self.md_shot.content = (f"saved {name}.png into the session ({(time.perf_counter() - t0):.2f} s) and downloaded it · "
                                f"REST: [`{path}`]({path}) (on the API port)")


def export_size(view_w: int, view_h: int, long_side: int = 1280) -> tuple[int, int]:
    """(width, height) of an exported PNG: the browser's view aspect (so the picture shows what the user frames),
    the longer side ``long_side`` pixels; 1280 x 720 when the view size is unknown."""
    try:
        w, h = float(view_w), float(view_h)
    except (TypeError, ValueError):
        w = h = 0.0
    if not (w > 0 and h > 0 and np.isfinite(w) and np.isfinite(h)):
        return long_side, round(long_side * 9 / 16)
    if w >= h:
        return long_side, max(int(round(long_side * h / w)), 1)
    return max(int(round(long_side * w / h)), 1), long_side
