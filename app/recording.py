"""Recordings of a rollout to share: a viser ``.viser`` file (plays offline in viser's own player, the client's
``?playbackPath=`` page or :meth:`viser.infra.StateSerializer.as_html`'s standalone page) and a Rerun ``.rrd`` file
(the Rerun viewer; needs the optional ``rerun-sdk``, extra ``defwam[rerun]``).

Both hold, per executed step t = 0..T on one timeline: the rope / sand, the robot, the goal, obstacles, and the
imagined futures of the plan behind step t at one imagination frame (default the last, where each sample's
imagination ends; chosen green, the others lilac, points colliding at that frame red: the inspector's palette,
:mod:`app.scene`). The ``.rrd`` also carries the timeline's signals (:func:`app.timeline.signals`: distance to goal,
gripper width, grasp command, joints, per-sample collision counts) as scalar series. The ``.viser`` file is drawn
by :class:`app.scene.SceneView` on a private, short-lived viser server whose scene serializer records it (robot
meshes sent once and posed per step; the imagined robot as points, not ghost meshes: no IK per frame).

Pure over a record's arrays (``defwam.rollout.RolloutRecord.arrays``); the service
(:meth:`app.service.Service.rollout_recording`) passes the session's facts.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from dataclasses import dataclass

import numpy as np

from app import timeline

FORMATS = ("viser", "rrd")
"""Recording formats: file extension = format name."""
MEDIA_TYPE = "application/octet-stream"
"""Content type of both files (neither has a registered media type; the file name carries the format)."""
RERUN_EXTRA = "pip install 'defwam[rerun]' (rerun-sdk)"


@dataclass
class RecordingScene:
    """What a recording draws besides the record: the session's task, robot kind, obstacles (``Obstacle.to_dict()``
    dicts), workspace box ``(2, 3)`` (min, max) and particle radius (m)."""

    task: str
    kind: str
    obstacles: list
    workspace: np.ndarray
    particle_radius: float = 0.005


def rerun_missing() -> str | None:
    """Why a ``.rrd`` cannot be written here (rerun-sdk not installed), else None."""
    try:
        import rerun  # noqa: F401
    except ImportError as exc:
        return f"Rerun recordings need rerun-sdk, which is not installed ({exc}); {RERUN_EXTRA}"
    return None


def check_frame(arrays: dict, frame: int | None) -> int | None:
    """The imagination frame to show (None: the last), validated against the record's ``F`` frames
    (ValueError naming the range)."""
    F = timeline.imagination_frames(arrays)
    if frame is None:
        return F - 1 if F else None
    if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)) or not 0 <= int(frame) < max(F, 1):
        raise ValueError(f"frame must be an imagination frame 0..{max(F - 1, 0)} of this rollout, got {frame!r}")
    return int(frame) if F else None


def step_text(arrays: dict, t: int) -> str:
    """The caption of frame ``t`` in a ``.viser`` recording: "step t/T · goal distance d m"."""
    fr = timeline.frame(arrays, t)
    d = fr["distance"]
    dist = f" · goal distance {d:.4f} m" if np.isfinite(d) else ""
    return f"step {fr['t']}/{timeline.num_frames(arrays) - 1}{dist}"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _futures(arrays: dict, t: int, frame: int | None):
    return None if frame is None else timeline.futures(arrays, t, frame)


def write_viser(arrays: dict, scene: RecordingScene, *, frame: int | None = None, futures: bool = True,
                fps: float = 8.0) -> bytes:
    """The rollout as a ``.viser`` recording (bytes): one frame per executed step at ``fps`` frames per second
    (frame t at time t / fps, captioned by the label ``/defwam/step``: :func:`step_text`), the imagined futures at
    imagination frame ``frame`` (None: the last) unless ``futures`` is False."""
    import viser

    from app.scene import SceneView, arm_surface_points, default_view

    f = check_frame(arrays, frame) if futures else None
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        server.scene.set_up_direction("+z")
        goal = np.asarray(arrays.get("goal", arrays["scene_points"][0]), np.float64)
        pts = np.concatenate([np.asarray(arrays["scene_points"][0], np.float64), goal])
        cam = default_view(pts, arm_surface_points(scene.kind, arrays["joints"][0]))
        server.initial_camera.position = tuple(cam["position"])
        server.initial_camera.look_at = tuple(cam["look_at"])
        view = SceneView(server.scene, root="/defwam")
        view.setup(scene.task, scene.obstacles, np.asarray(scene.workspace, np.float64), scene.particle_radius)
        view.show_goal(np.asarray(goal, np.float32))
        obst = arrays.get("obstacle_points")
        view.show_obstacle_points(obst, False)  # there to switch on in the player's scene tree
        T = timeline.num_frames(arrays) - 1
        label = server.scene.add_label("/defwam/step", step_text(arrays, 0),  # a caption over the scene
                                       position=tuple(np.asarray(cam["look_at"], np.float64) + (0.0, 0.0, 0.18)))
        ser = server.get_scene_serializer()
        for t in range(T + 1):
            if t:
                ser.insert_sleep(1.0 / fps)
            fr = timeline.frame(arrays, t)
            label.text = step_text(arrays, t)
            view.show_particles(fr["scene"])
            view.show_robot(scene.kind, fr["joints"], fr["robot"])
            fut = _futures(arrays, t, f)
            if fut is None:
                view.show_futures(None)
            else:
                view.show_futures(fut.scene, fut.collide, fut.chosen, fut.robot, robot_collide=fut.robot_collide,
                                  robot_points="all")
        ser.insert_sleep(1.0)  # the last frame stays a moment before the player loops
        return ser.serialize()
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()


def write_rrd(arrays: dict, scene: RecordingScene, *, frame: int | None = None, futures: bool = True,
              name: str = "defwam rollout") -> bytes:
    """The rollout as a Rerun ``.rrd`` recording (bytes): 3D entities under ``world/`` and the signals under
    ``signals/``, on the sequence timeline ``step``. RuntimeError when rerun-sdk is missing."""
    why = rerun_missing()
    if why:
        raise RuntimeError(why)
    import rerun as rr

    from app.scene import (CHOSEN_RGB, COLLIDE_RGB, FUTURE_RGB, GOAL_RGB, OBSTACLE_POINTS_RGB, ROBOT_RGB, ROPE_RGB,
                           SAND_RGB)
    from defwam.tasks import get_task

    f = check_frame(arrays, frame) if futures else None
    sig = timeline.signals(arrays, scene.kind)
    rgb = SAND_RGB if get_task(scene.task).material == "sand" else ROPE_RGB
    r = float(scene.particle_radius)
    rec = rr.RecordingStream(application_id="defwam", recording_id=name, make_default=False, make_thread_default=False)
    fd, path = tempfile.mkstemp(suffix=".rrd", prefix="defwam-")
    os.close(fd)
    try:
        rec.save(path)
        rec.send_recording_name(name)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world/goal", rr.Points3D(np.asarray(arrays.get("goal", arrays["scene_points"][0]), np.float32),
                                          colors=GOAL_RGB, radii=0.9 * r), static=True)
        ws = np.asarray(scene.workspace, np.float64)
        rec.log("world/workspace", rr.Boxes3D(centers=[0.5 * (ws[0] + ws[1])], half_sizes=[0.5 * (ws[1] - ws[0])],
                                              colors=[(150, 150, 150)]), static=True)
        obst = arrays.get("obstacle_points")
        if obst is not None and len(obst):
            rec.log("world/obstacle_points", rr.Points3D(np.asarray(obst, np.float32), colors=OBSTACLE_POINTS_RGB,
                                                         radii=0.002), static=True)
        K = 0
        for t in range(sig.num_steps):
            rec.set_time("step", sequence=t)
            fr = timeline.frame(arrays, t)
            rec.log("world/scene", rr.Points3D(np.asarray(fr["scene"], np.float32), colors=rgb, radii=r))
            rec.log("world/robot", rr.Points3D(np.asarray(fr["robot"], np.float32), colors=ROBOT_RGB, radii=0.003))
            fut = _futures(arrays, t, f)
            if fut is not None:
                K = max(K, len(fut.scene))
                for k in range(len(fut.scene)):
                    base = CHOSEN_RGB if k == fut.chosen else FUTURE_RGB
                    for part, pts, hit, rad in (("scene", fut.scene[k], fut.collide[k], 0.7 * r),
                                                ("robot", fut.robot[k], fut.robot_collide[k], 0.0025)):
                        col = np.tile(np.asarray(base, np.uint8), (len(pts), 1))
                        col[np.asarray(hit, bool)] = COLLIDE_RGB
                        rec.log(f"world/futures/sample_{k}/{part}", rr.Points3D(np.asarray(pts, np.float32), colors=col, radii=rad))
            if np.isfinite(sig.distance[t]):
                rec.log("signals/distance", rr.Scalars(float(sig.distance[t])))
            if sig.width is not None:
                rec.log("signals/gripper/width", rr.Scalars(float(sig.width[t])))
            if np.isfinite(sig.grasp_command[t]):
                rec.log("signals/gripper/grasp_command", rr.Scalars(float(sig.grasp_command[t])))
            for j, jn in enumerate(sig.joint_names):
                rec.log(f"signals/joints/{jn}", rr.Scalars(float(sig.joints[t, j])))
            if sig.collisions is not None and np.isfinite(sig.collisions[t]).all():
                for k, c in enumerate(sig.collisions[t]):
                    rec.log(f"signals/collisions/sample_{k}", rr.Scalars(float(c)))
        rec.flush()
        rec.disconnect()
        with open(path, "rb") as fh:
            return fh.read()
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)
