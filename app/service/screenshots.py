"""Screenshots of a session: validated, rendered by the installed headless renderer (``defwam serve``,
:mod:`app.screenshot`) one at a time, kept in the session within its disk quota. A part of
:class:`app.service.Service` (uses its ``store``, ``quota`` and ``_writable``)."""

from __future__ import annotations

import time

from app.service.camera import validate_camera
from app.service.errors import RendererUnavailable, ServiceError
from app.store import NotFound, new_id


class Screenshots:
    """The screenshot renderer and stored screenshots (mixed into :class:`app.service.Service`)."""

    def set_renderer(self, renderer) -> None:
        """Install the renderer: ``renderer.render(session_id, rollout_id, step, depth, camera, width, height) -> png bytes``."""
        self._renderer = renderer

    @property
    def can_render(self) -> bool:
        return self._renderer is not None

    def screenshot(
        self,
        sid: str,
        *,
        rollout_id: str | None = None,
        step: int = 0,
        depth: int = 0,
        camera: dict | None = None,
        width: int = 1280,
        height: int = 720,
        save: bool = True,
    ) -> tuple[bytes, dict]:
        """PNG of session ``sid`` at rollout ``rollout_id`` step ``step`` seen from ``camera`` (validated)."""
        meta = self.store.meta(sid)
        cam = validate_camera(camera if camera is not None else meta.get("camera"), meta["task"])
        if not (64 <= width <= 1920 and 64 <= height <= 1080):
            raise ServiceError(f"width/height must be within 64..1920 x 64..1080, got {width}x{height}")
        if rollout_id is not None:
            rm = self.store.rollout_summary(sid, rollout_id)
            self.store.listed_rollout_dir(sid, rollout_id)  # NotFound when its folder is gone
            last = int(rm.get("frames", rm.get("steps", 0) + 1)) - 1
            if not (0 <= step <= last):
                raise ServiceError(f"step must be in [0, {last}] for rollout {rollout_id}, got {step}")
        elif step != 0:
            raise ServiceError("step needs a rollout_id")
        if self._renderer is None:
            raise RendererUnavailable("no screenshot renderer: start with `defwam serve` (viser + headless chromium)")
        if save and not meta.get("demo"):
            self.quota.check(sid, "screenshot", "a new screenshot")  # 507 before rendering when it could not be kept
        with self._render_lock:
            t0 = time.time()
            try:
                png = self._renderer.render(sid, rollout_id, int(step), int(depth), cam, int(width), int(height))
            except (TimeoutError, RuntimeError, OSError) as exc:  # the headless browser died / hung: 503, not 500
                raise RendererUnavailable(f"screenshot renderer failed: {type(exc).__name__}: {exc}"[:400]) from None
            dt = time.time() - t0
        info = {"rollout_id": rollout_id, "step": step, "depth": depth, "camera": cam, "width": width, "height": height,
                "render_s": round(dt, 3), "created": time.time()}
        if save and not meta.get("demo"):  # a demo is rendered, never changed: no copy is kept in it
            name = f"shot-{time.strftime('%Y%m%d-%H%M%S')}-{new_id()[:4]}"
            self.store.save_screenshot(sid, name, png, info,
                                       admit=lambda n: self.quota.admit(sid, n, "screenshot", "the screenshot"))
            info["name"] = name
        return png, info

    def screenshot_png(self, sid: str, name: str) -> bytes:
        """A stored screenshot's PNG bytes (:class:`NotFound` when there is none)."""
        p = self.store.screenshot_path(sid, name)
        if not p.is_file():
            raise NotFound(f"screenshot {name!r} not found")
        return p.read_bytes()

    def save_screenshot(self, sid: str, name: str, png: bytes, info: dict) -> None:
        """Keep ``png`` as screenshot ``name`` of session ``sid`` (listed in session.json with ``info``)."""
        self._writable(sid)
        self.store.save_screenshot(sid, name, png, info,
                                   admit=lambda n: self.quota.admit(sid, n, "screenshot", "the screenshot"))
