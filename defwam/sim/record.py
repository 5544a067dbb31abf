"""Recordings of simulated episodes: a viser scene recording (.viser) and matplotlib snapshots (PNG).

``write_viser(path, env, observations)`` draws the scene and robot point clouds and updates them in place
along the serializer's timeline (``insert_sleep`` at 10 Hz), plus the table, workspace and obstacles, so the
file plays back in viser's standalone client (``viser-client`` / the embedded HTML player). Both draw with
:mod:`defwam.viz`: the inspector's palette, table and obstacle shapes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from defwam import viz
from defwam.sim.config import WORKSPACE


def _material(env) -> str:
    """The deformable material of ``env``'s task (``defwam.viz.MATERIALS``)."""
    return env.world.material


def _scene_colors(env, obs, e: int) -> np.ndarray:
    """Particle colours of env ``e`` (held beads yellow, unseen particles grey, sand shaded by height)."""
    material = _material(env)
    hidden = ~obs.visible[e] if env.camera is not None else None
    col = viz.particle_colors(obs.scene_points.shape[1], material, held=obs.held[e], hidden=hidden)
    if material == "sand":
        z = obs.scene_points[e, :, 2]
        shade = np.clip(0.35 + 12.0 * z, 0.35, 1.0)
        col = (col.astype(np.float32) * shade[:, None]).astype(np.uint8)
    return col


def _finger_mask(env) -> np.ndarray:
    return env.robot.finger_mask.numpy() if env.is_gripper else np.zeros(env.num_robot_points, bool)


def write_viser(path: str | Path, env, observations: list, env_index: int = 0, fps: float = 10.0) -> Path:
    """Write a viser recording of one environment's episode (observations from reset + every step).

    One point cloud for the scene and one for the robot, updated in place every 1 / fps seconds of the
    recording's timeline; obstacles (and the tray) as shapes; the table as a grid at z = 0 with the
    workspace outlined (``defwam.viz``: the inspector's table, obstacles and colours)."""
    import contextlib
    import io

    import viser

    path = Path(path)
    e = env_index
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        scene = server.scene
        scene.set_up_direction("+z")
        server.initial_camera.position = (1.15, 0.55, 0.55)
        server.initial_camera.look_at = (0.5, 0.0, 0.06)
        viz.add_table(scene, "/table")
        viz.add_workspace(scene, "/workspace", np.asarray(WORKSPACE, dtype=np.float64).T)
        for k, o in enumerate(env.obstacles[e]):
            viz.add_obstacle(scene, f"/obstacles/{k}_{o.name or o.kind}", o.to_dict())
        ser = server.get_scene_serializer()
        rcol = viz.robot_point_colors(env.num_robot_points, _finger_mask(env))
        o0 = observations[0]
        scene_pc = viz.add_points(scene, "/scene", o0.scene_points[e], _scene_colors(env, o0, e),
                                  viz.particle_size(env.scene_point_radius))
        robot_pc = viz.add_points(scene, "/robot", o0.robot_points[e], rcol, viz.ROBOT_POINT_SIZE)
        if o0.obstacle_points.shape[1]:
            viz.add_points(scene, "/obstacle_points", o0.obstacle_points[e], viz.OBSTACLE_POINTS_RGB,
                           viz.OBSTACLE_POINT_SIZE, visible=False)
        for obs in observations[1:]:
            ser.insert_sleep(1.0 / fps)
            scene_pc.points = obs.scene_points[e]
            scene_pc.colors = _scene_colors(env, obs, e)
            robot_pc.points = obs.robot_points[e]
        ser.insert_sleep(1.0)
        data = ser.serialize()
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def snapshot_png(path: str | Path, env, observations: list, frames: list[int], env_index: int = 0, title: str = "",
                 elev: float = 28.0, azim: float = -60.0, zoom_to_scene: bool = True) -> Path:
    """matplotlib 3D panels of selected frames in the :mod:`defwam.viz` palette (robot light grey / fingers
    dark slate, rope blue / held yellow, hidden particles grey, obstacle points near black); sand as top views."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e = env_index
    n = len(frames)
    fig = plt.figure(figsize=(3.2 * n, 3.4), dpi=90)
    fmask = _finger_mask(env)
    allp = np.concatenate([observations[f].scene_points[e] for f in frames])
    lo, hi = allp.min(0) - 0.05, allp.max(0) + 0.05
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 0.25))
    cx, cy = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
    if _material(env) == "sand":
        return _sand_panels(fig, path, env, observations, frames, e, title)
    for i, f in enumerate(frames):
        obs = observations[f]
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        sp = obs.scene_points[e]
        col = _scene_colors(env, obs, e) / 255.0
        ax.scatter(sp[:, 0], sp[:, 1], sp[:, 2], c=col, s=6, depthshade=False)
        rp = obs.robot_points[e]
        ax.scatter(rp[~fmask, 0], rp[~fmask, 1], rp[~fmask, 2], c=[np.array(viz.ROBOT_RGB) / 255], s=1, depthshade=False)
        ax.scatter(rp[fmask, 0], rp[fmask, 1], rp[fmask, 2], c=[np.array(viz.FINGER_RGB) / 255], s=2, depthshade=False)
        if obs.obstacle_points.shape[1]:
            op = obs.obstacle_points[e]
            ax.scatter(op[:, 0], op[:, 1], op[:, 2], c=[np.array(viz.OBSTACLE_POINTS_RGB) / 255], s=1, depthshade=False)
        if zoom_to_scene:
            ax.set_xlim(cx - span / 2, cx + span / 2)
            ax.set_ylim(cy - span / 2, cy + span / 2)
            ax.set_zlim(0, span * 0.8)
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(f"t={obs.t}", fontsize=8)
        ax.tick_params(labelsize=5)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _sand_panels(fig, path, env, observations, frames, e, title):
    """Top views of the sand coloured by particle height (viridis, 0..6 cm), the paddle's low points
    (its blade) dark slate, like gripper fingers."""
    import matplotlib.pyplot as plt

    (x0, x1), (y0, y1), _ = env.cfg.granular.tray_bounds
    n = len(frames)
    for i, f in enumerate(frames):
        obs = observations[f]
        ax = fig.add_subplot(1, n, i + 1)
        sp = obs.scene_points[e]
        order = np.argsort(sp[:, 2])
        sc = ax.scatter(sp[order, 0], sp[order, 1], c=sp[order, 2], cmap="viridis", vmin=0.0, vmax=0.06, s=4)
        rp = obs.robot_points[e]
        low = rp[:, 2] < 0.12
        ax.scatter(rp[low, 0], rp[low, 1], c=[np.array(viz.FINGER_RGB) / 255], s=2)
        ax.set_xlim(x0 - 0.01, x1 + 0.01)
        ax.set_ylim(y0 - 0.01, y1 + 0.01)
        ax.set_aspect("equal")
        ax.set_title(f"t={obs.t}  max z={sp[:, 2].max() * 100:.1f} cm", fontsize=8)
        ax.tick_params(labelsize=5)
    fig.colorbar(sc, ax=fig.axes, shrink=0.7, label="height (m)")
    if title:
        fig.suptitle(title, fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
