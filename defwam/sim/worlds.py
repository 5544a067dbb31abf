"""What one Env simulates: a rope on the table (optionally beside a stand with a peg) or sand in a tray.

A world is the physics-level half of a task (``defwam.tasks`` builds one per task and hands it to
:class:`defwam.sim.env.Env`): which simulator runs, which robot tool it is made for, how a seeded start
state is sampled from ``scene_config``, what obstacles exist, and how the tool's collider boxes drive the
simulator each frame. The Env itself is the same for every world; it never asks which task it runs. Importing this
module is cheap (numpy only: the scene samplers and obstacle descriptions); the simulators (Warp) load when an Env
is built.

- :class:`RopeWorld` (``stand=False``: rope; ``stand=True``: rope-hang): XPBD bead chain
  (``defwam.sim.rope.RopeSim``), two-finger gripper, beads can be held.
- :class:`SandWorld`: MLS-MPM sand (``defwam.sim.granular.GranularSim``) in a tray, paddle; random piles
  settle for ``granular.settle_frames`` frames inside ``reset``.
"""

from __future__ import annotations

import numpy as np

from defwam.sim import scene_spec
from defwam.sim.config import WORKSPACE, EnvConfig
from defwam.sim.obstacles import Obstacle, pack_obstacles
from defwam.sim.scene_spec import SCENE_MARGIN, SceneConfigError, SceneLimits
from defwam.sim.scenes import make_stand, random_rope, random_sand, rope_clear_of

__all__ = ["World", "RopeWorld", "SandWorld"]


class World:
    """Interface every world implements (attributes and methods the Env calls)."""

    material: str = ""
    """What the scene particles are: "rope" (ordered beads) or "sand" (unordered grains)."""
    config_key: str = ""
    """The ``EnvConfig`` field holding the material's simulator settings ("rope" / "granular")."""
    robot_kind: str = "gripper"
    """The tool the world is made for (``defwam.robot.RobotConfig.kind``)."""
    scene_keys: tuple[str, ...] = ("particles", "q")
    """``scene_config`` keys ``Env.reset`` accepts for this world (``defwam.sim.scene_spec.KEYS`` says what each is)."""

    def num_scene_points(self, cfg: EnvConfig) -> int:
        """N_s: particles per environment."""
        raise NotImplementedError

    def num_obstacle_points(self, cfg: EnvConfig) -> int:
        """N_o: points sampled on the obstacle surfaces (0: none observed)."""
        return 0

    def make_sim(self, cfg: EnvConfig, num_envs: int):
        """The batched simulator (``positions()``, ``velocities()``, ``set_state``, ``step_frame``)."""
        raise NotImplementedError

    def sample(self, cfg: EnvConfig, rng: np.random.Generator, scene_config: dict,
               particles: np.ndarray | None) -> tuple[np.ndarray, list, dict]:
        """One environment's start: (particles (N_s, 3), obstacles, scene_info additions). ``particles``: the
        explicit start state from ``scene_config["particles"]`` for this env, or None (sample one)."""
        raise NotImplementedError

    def start(self, env) -> None:
        """After the start state is set (``env.sim``, ``env.obstacles``, robot at its start joints)."""

    def advance(self, sim, boxes0, boxes1, pad0, pad1, dt: float) -> None:
        """Hand the tool's collider motion over one frame to the simulator (before ``sim.step_frame``)."""
        raise NotImplementedError

    def held(self, sim, num_envs: int, num_points: int) -> np.ndarray:
        """(E, N_s) bool: particles attached to the gripper."""
        return np.zeros((num_envs, num_points), bool)

    def point_radius(self, cfg: EnvConfig) -> float:
        """Radius a scene particle is drawn / rasterized with, metres."""
        raise NotImplementedError

    # ------------------------------------------------------------------ scene_config (defwam.sim.scene_spec)
    def particle_box(self, cfg: EnvConfig) -> tuple[list, str]:
        """Where explicit start particles from outside input may lie: ``((2, 3) [[lo], [hi]] m, in words)``."""
        raise NotImplementedError

    def scene_limits(self, cfg: EnvConfig) -> SceneLimits:
        """What this world's ``scene_config`` is checked against under ``cfg``."""
        box, region = self.particle_box(cfg)
        return SceneLimits(keys=tuple(self.scene_keys), num_particles=self.num_scene_points(cfg),
                           workspace=tuple(map(tuple, np.asarray(WORKSPACE, np.float64).T)), particle_box=box,
                           particle_region=region)

    def scene_schema(self) -> dict:
        """JSON schema of this world's ``scene_config`` (its keys only)."""
        return scene_spec.schema(self.scene_keys)

    def validate_scene_config(self, cfg: EnvConfig, scene_config, *, joint_limits, num_envs: int = 1,
                              strict: bool = False) -> dict:
        """``defwam.sim.scene_spec.validate`` against this world under ``cfg`` (``Env.reset``: not strict;
        ``Task.validate_scene_config``: strict). Raises ``SceneConfigError``."""
        return scene_spec.validate(scene_config, self.scene_limits(cfg), joint_limits=joint_limits,
                                   num_envs=num_envs, strict=strict, label=cfg.task)

    def check_start(self, scene_config: dict, particles: np.ndarray) -> None:
        """Check a start sampled from a strictly validated ``scene_config``: ``particles (N_s, 3)`` of one
        environment right after ``Env.reset``. Raises ``SceneConfigError`` (outside input only: ``Env.reset``
        itself does not call it, so rollouts from other seeds of the same settings never fail on it)."""


class RopeWorld(World):
    """The XPBD rope on the table, grasped by the two-finger gripper; ``stand=True`` adds the stand with a
    horizontal peg (its obstacles are simulated and observed as ``num_obstacle_points`` surface points)."""

    material = "rope"
    config_key = "rope"
    robot_kind = "gripper"

    def __init__(self, stand: bool = False):
        self.stand = bool(stand)
        self.scene_keys = ("shape", "center", "yaw") + (("stand",) if self.stand else ()) + ("particles", "q")

    def __repr__(self) -> str:
        return f"RopeWorld(stand={self.stand})"

    def num_scene_points(self, cfg: EnvConfig) -> int:
        return int(cfg.rope.num_particles)

    def num_obstacle_points(self, cfg: EnvConfig) -> int:
        return int(cfg.num_obstacle_points) if self.stand else 0

    def make_sim(self, cfg: EnvConfig, num_envs: int):
        from defwam.sim.rope import RopeSim  # lazy: Warp; a world stays numpy-cheap for defwam.tasks

        return RopeSim(cfg.rope, num_envs, cfg.device, max_boxes=2, max_obstacles=3 if self.stand else 0)

    def sample(self, cfg, rng, scene_config, particles):
        obstacles = make_stand(rng, scene_config.get("stand")) if self.stand else []
        if particles is not None:
            return particles, obstacles, {}
        for _attempt in range(200):
            p, shape = random_rope(cfg.rope, rng, scene_config.get("shape"), scene_config.get("center"), scene_config.get("yaw"))
            if rope_clear_of(p, obstacles, 0.015):
                return p, obstacles, {"shape": shape}
        raise ValueError("scene_config: could not place the rope clear of the stand")

    def start(self, env) -> None:
        if self.stand:
            env.sim.set_obstacles(pack_obstacles(env.obstacles, 3))

    def advance(self, sim, boxes0, boxes1, pad0, pad1, dt):
        sim.set_boxes(boxes0[0], boxes0[1], boxes1[0], boxes1[1], boxes0[2])
        m0, qq0, *_ = pad0
        m1, qq1, *_ = pad1
        sim.set_attach_frames(m0, qq0, m1, qq1)

    def held(self, sim, num_envs, num_points):
        return sim.held_mask

    def point_radius(self, cfg):
        return cfg.rope.radius

    def particle_box(self, cfg):
        ws = np.asarray(WORKSPACE, np.float64).T + np.array([[-SCENE_MARGIN, -SCENE_MARGIN, 0.0], [SCENE_MARGIN, SCENE_MARGIN, 0.0]])
        return ws.tolist(), f"the workspace grown by {SCENE_MARGIN:g} m in x and y"

    def check_start(self, scene_config, particles):
        """A rope placed by an explicit ``center`` / ``yaw`` may poke out of the workspace by at most
        ``SCENE_MARGIN`` (a rope longer than the workspace is wide does so even when centred, as the sampler's
        own random scenes do)."""
        if "center" not in scene_config and "yaw" not in scene_config:
            return
        (x0, x1), (y0, y1), _ = WORKSPACE
        xy = np.asarray(particles, np.float64)[:, :2]
        m = SCENE_MARGIN
        if ((xy < np.array([x0, y0]) - m) | (xy > np.array([x1, y1]) + m)).any():
            raise SceneConfigError(f"scene_config: the rope does not fit: at center={scene_config.get('center')} it lies more "
                                   f"than {m:g} m outside the workspace x[{x0:g}, {x1:g}] y[{y0:g}, {y1:g}] m; "
                                   "move the centre inwards or turn the rope (yaw)")


class SandWorld(World):
    """MLS-MPM sand in a tray, shaped by the paddle; the tray walls are grid boundaries (drawn as boxes)."""

    material = "sand"
    config_key = "granular"
    robot_kind = "paddle"
    scene_keys = ("pile", "particles", "q")

    def __repr__(self) -> str:
        return "SandWorld()"

    def num_scene_points(self, cfg: EnvConfig) -> int:
        return int(cfg.granular.num_particles)

    def make_sim(self, cfg: EnvConfig, num_envs: int):
        from defwam.sim.granular import GranularSim  # lazy: Warp; a world stays numpy-cheap for defwam.tasks

        return GranularSim(cfg.granular, num_envs, cfg.device)

    def sample(self, cfg, rng, scene_config, particles):
        g = cfg.granular
        info = {}
        if particles is None:
            particles, info["pile"] = random_sand(g, rng, scene_config.get("pile"))
        return particles, tray_boxes(g), info

    def start(self, env) -> None:
        for _ in range(env.cfg.granular.settle_frames):
            env._advance_physics(env.boxes, env.boxes, env.pad, env.pad)

    def advance(self, sim, boxes0, boxes1, pad0, pad1, dt):
        p0, q0, h0, _ = boxes0
        p1, q1, _, _ = boxes1
        sim.set_paddle(p0[:, 0], q0[:, 0], p1[:, 0], q1[:, 0], h0[:, 0], dt)

    def point_radius(self, cfg):
        g = cfg.granular
        return 0.6 * g.dx / g.particles_per_cell ** (1 / 3)

    def particle_box(self, cfg):
        (x0, x1), (y0, y1), (z0, z1) = cfg.granular.tray_bounds
        return [[x0, y0, z0], [x1, y1, z1]], "the sand tray"


def tray_boxes(g) -> list:
    """The tray as ``Obstacle`` boxes for the UI (floor + 4 walls, 5 mm thick); the MPM treats them as boundaries."""
    (x0, x1), (y0, y1), _ = g.tray_bounds
    t, H, z = 0.005, g.tray_wall_height, g.tray_floor
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    hx, hy = 0.5 * (x1 - x0), 0.5 * (y1 - y0)
    q = [1, 0, 0, 0]
    return [
        Obstacle("box", [cx, cy, z - t], q, [hx + 2 * t, hy + 2 * t, t], name="tray_floor"),
        Obstacle("box", [x0 - t, cy, z + H / 2], q, [t, hy + 2 * t, H / 2], name="tray_wall_x0"),
        Obstacle("box", [x1 + t, cy, z + H / 2], q, [t, hy + 2 * t, H / 2], name="tray_wall_x1"),
        Obstacle("box", [cx, y0 - t, z + H / 2], q, [hx, t, H / 2], name="tray_wall_y0"),
        Obstacle("box", [cx, y1 + t, z + H / 2], q, [hx, t, H / 2], name="tray_wall_y1"),
    ]
