"""Configuration dataclasses for the simulators (numpy/stdlib only, cheap to import).

All lengths in metres, times in seconds, world frame z up. Every config validates itself in
``__post_init__`` (the error names the field and the value) and round-trips through ``to_dict``/``from_dict`` (``defwam.config.Config``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from defwam.config import Config

#: Workspace box for the deformable: ((x_min, x_max), (y_min, y_max), (z_min, z_max)), metres.
WORKSPACE: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] = ((0.3, 0.7), (-0.3, 0.3), (0.0, 0.4))


def _check(cond: bool, name: str, value: Any, why: str) -> None:
    if not cond:
        raise ValueError(f"{name}={value!r}: {why}")


@dataclass
class RopeConfig(Config):
    """XPBD rope: a chain of overlapping spherical beads with stretch and bending distance constraints.

    Solved per environment by one Warp thread with Gauss-Seidel sweeps (alternating direction), so a
    whole control frame (all substeps) is one kernel launch for all E environments.
    """

    num_particles: int = 80
    """Beads along the rope (N_s)."""
    length: float = 0.5
    """Rest length of the rope, metres (segment rest length = length / (num_particles - 1))."""
    radius: float = 0.005
    """Bead radius, metres; used for ground / obstacle / finger contact. Must be >= half the segment length
    so beads overlap and thin obstacles cannot slip between them."""
    mass: float = 0.04
    """Total rope mass, kg."""
    substeps: int = 30
    """Physics substeps per 0.1 s control frame."""
    iterations: int = 5
    """Gauss-Seidel constraint iterations per substep."""
    stretch_compliance: float = 0.0
    """XPBD compliance of the stretch constraints, m/N (0 = inextensible)."""
    bend_compliance: float = 0.05
    """XPBD compliance of the i <-> i+2 bending constraints, m/N (larger = floppier)."""
    drag: float = 1.0
    """Global velocity damping rate, 1/s (v *= exp(-drag * dt) each substep)."""
    ground_friction: float = 0.5
    """Coulomb friction coefficient against the table (z = 0)."""
    obstacle_friction: float = 0.4
    """Coulomb friction coefficient against obstacles and fingers."""
    max_speed: float = 4.0
    """Safety clamp on particle speed, m/s."""
    grasp_margin: float = 0.003
    """Extra gap, metres: a closing gripper attaches the beads between its pads once the pad gap is below
    2 * radius + grasp_margin; the finger then stops at a gap of 2 * radius (it never squeezes a bead)."""
    self_collision: bool = True
    """Bead-bead repulsion between beads at least ceil(2 r / L0) + 1 apart along the chain (first iteration of
    every substep; chain skipping keeps it ~O(N) per env unless the rope is tightly coiled)."""

    def __post_init__(self) -> None:
        _check(isinstance(self.num_particles, int) and 4 <= self.num_particles <= 100000, "rope.num_particles", self.num_particles, "int in [4, 100000]")
        _check(self.length > 0 and math.isfinite(self.length), "rope.length", self.length, "positive")
        _check(self.radius > 0, "rope.radius", self.radius, "positive")
        seg = self.length / (self.num_particles - 1)
        _check(self.radius >= 0.5 * seg - 1e-9, "rope.radius", self.radius, f"must be >= half the segment length ({0.5 * seg:.4g}) so beads overlap")
        _check(self.mass > 0, "rope.mass", self.mass, "positive")
        _check(isinstance(self.substeps, int) and self.substeps >= 1, "rope.substeps", self.substeps, "int >= 1")
        _check(isinstance(self.iterations, int) and self.iterations >= 1, "rope.iterations", self.iterations, "int >= 1")
        _check(self.stretch_compliance >= 0, "rope.stretch_compliance", self.stretch_compliance, ">= 0")
        _check(self.bend_compliance >= 0, "rope.bend_compliance", self.bend_compliance, ">= 0")
        _check(self.drag >= 0, "rope.drag", self.drag, ">= 0")
        _check(0 <= self.ground_friction <= 2, "rope.ground_friction", self.ground_friction, "in [0, 2]")
        _check(0 <= self.obstacle_friction <= 2, "rope.obstacle_friction", self.obstacle_friction, "in [0, 2]")
        _check(self.max_speed > 0, "rope.max_speed", self.max_speed, "positive")
        _check(self.grasp_margin >= 0, "rope.grasp_margin", self.grasp_margin, ">= 0")

    @property
    def segment_length(self) -> float:
        return self.length / (self.num_particles - 1)


@dataclass
class GranularConfig(Config):
    """3D MLS-MPM sand (Drucker-Prager plasticity in log-strain space, volume correction) in a tray.

    The tray interior is ``tray_center +- tray_half_size`` in x/y with its floor at ``tray_floor``; the
    grid covers it with ``pad`` boundary cells on each side. Walls act at every height in the simulation
    (drawn ``tray_wall_height`` tall).
    """

    num_particles: int = 3000
    """Sand particles per environment (N_s)."""
    grid_res: int = 32
    """Grid nodes along x and y (including 2 * pad boundary cells); dx = 2 * tray_half_size / (grid_res - 2 * pad)."""
    grid_res_z: int = 16
    """Grid nodes along z (the floor sits at node index ``pad``)."""
    pad: int = 3
    """Boundary cells around the tray interior."""
    tray_center: tuple[float, float] = (0.5, 0.0)
    """Tray centre (x, y), metres."""
    tray_half_size: float = 0.13
    """Half the inner side length of the (square) tray, metres."""
    tray_floor: float = 0.0
    """Height of the tray floor, metres."""
    tray_wall_height: float = 0.06
    """Drawn wall height above the floor, metres (for obstacles / UI)."""
    particles_per_cell: float = 4.0
    """Particle volume = dx^3 / particles_per_cell; also the initial sampling density."""
    density: float = 1500.0
    """Sand density, kg/m^3."""
    youngs_modulus: float = 5.0e3
    """Young's modulus E, Pa: soft, so 30 explicit substeps per frame keep the elastic CFL number c dt / dx
    at 0.71 (/work/shared/notes/SIMULATION_NOTES.md A5; gravitational squash of a 4 cm bed ~ g H / c^2 = 9 %)."""
    poisson_ratio: float = 0.3
    """Poisson ratio nu."""
    friction_angle: float = 35.0
    """Drucker-Prager friction angle, degrees."""
    substeps: int = 30
    """MPM substeps per 0.1 s control frame (dt = 0.1 / substeps); checked against the elastic CFL."""
    cfl: float = 0.9
    """Maximum allowed elastic CFL number c * dt / dx (checked in __post_init__)."""
    wall_friction: float = 0.4
    """Coulomb friction on the tray floor and walls (grid nodes)."""
    paddle_friction: float = 0.4
    """Coulomb friction between paddle and sand (grid nodes)."""
    max_speed: float = 2.0
    """Safety clamp on particle speed, m/s."""
    settle_frames: int = 5
    """Control frames simulated inside reset() (robot still) so random piles settle."""

    def __post_init__(self) -> None:
        _check(isinstance(self.num_particles, int) and 1 <= self.num_particles <= 5_000_000, "granular.num_particles", self.num_particles, "int in [1, 5e6]")
        _check(isinstance(self.pad, int) and self.pad >= 3, "granular.pad", self.pad, "int >= 3 (quadratic stencil)")
        _check(isinstance(self.grid_res, int) and self.grid_res >= 2 * self.pad + 4, "granular.grid_res", self.grid_res, f"int >= {2 * self.pad + 4}")
        _check(isinstance(self.grid_res_z, int) and self.grid_res_z >= 2 * self.pad + 4, "granular.grid_res_z", self.grid_res_z, f"int >= {2 * self.pad + 4}")
        _check(self.tray_half_size > 0, "granular.tray_half_size", self.tray_half_size, "positive")
        _check(len(self.tray_center) == 2, "granular.tray_center", self.tray_center, "(x, y)")
        _check(self.particles_per_cell > 0, "granular.particles_per_cell", self.particles_per_cell, "positive")
        _check(self.density > 0, "granular.density", self.density, "positive")
        _check(self.youngs_modulus > 0, "granular.youngs_modulus", self.youngs_modulus, "positive")
        _check(0 <= self.poisson_ratio < 0.5, "granular.poisson_ratio", self.poisson_ratio, "in [0, 0.5)")
        _check(0 < self.friction_angle < 90, "granular.friction_angle", self.friction_angle, "in (0, 90) degrees")
        _check(isinstance(self.substeps, int) and self.substeps >= 1, "granular.substeps", self.substeps, "int >= 1")
        _check(0 <= self.wall_friction <= 2, "granular.wall_friction", self.wall_friction, "in [0, 2]")
        _check(0 <= self.paddle_friction <= 2, "granular.paddle_friction", self.paddle_friction, "in [0, 2]")
        _check(isinstance(self.settle_frames, int) and self.settle_frames >= 0, "granular.settle_frames", self.settle_frames, "int >= 0")
        c = self.wave_speed
        _check(c * self.dt <= self.cfl * self.dx, "granular.substeps", self.substeps,
               f"elastic CFL c*dt/dx = {c * self.dt / self.dx:.3f} > cfl={self.cfl}; raise substeps or lower youngs_modulus")

    @property
    def dx(self) -> float:
        return 2.0 * self.tray_half_size / (self.grid_res - 2 * self.pad)

    @property
    def dt(self) -> float:
        return 0.1 / self.substeps

    @property
    def wave_speed(self) -> float:
        E, nu, rho = self.youngs_modulus, self.poisson_ratio, self.density
        return math.sqrt(E * (1 - nu) / ((1 + nu) * (1 - 2 * nu) * rho))

    @property
    def grid_origin(self) -> tuple[float, float, float]:
        """World position of grid node (0, 0, 0)."""
        h, dx = self.tray_half_size, self.dx
        return (self.tray_center[0] - h - self.pad * dx, self.tray_center[1] - h - self.pad * dx, self.tray_floor - self.pad * dx)

    @property
    def tray_bounds(self) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        """Region the sand particles are kept in: ((x0, x1), (y0, y1), (z0, z1))."""
        cx, cy = self.tray_center
        h = self.tray_half_size
        ztop = self.grid_origin[2] + (self.grid_res_z - 1 - self.pad) * self.dx
        return ((cx - h, cx + h), (cy - h, cy + h), (self.tray_floor, ztop))


@dataclass
class CameraConfig(Config):
    """Virtual pinhole depth camera for the partial view (a particle is visible if it is the nearest
    surface along its pixel ray, within ``depth_tolerance``)."""

    eye: tuple[float, float, float] = (1.05, 0.45, 0.6)
    """Camera position, metres."""
    target: tuple[float, float, float] = (0.5, 0.0, 0.03)
    """Point the optical axis passes through, metres."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """World up hint for the image's vertical axis."""
    width: int = 320
    """Image width, pixels."""
    height: int = 240
    """Image height, pixels."""
    fov_deg: float = 45.0
    """Vertical field of view, degrees."""
    depth_tolerance: float = 0.006
    """A particle's front depth may exceed the buffer by this much and still count as visible, metres."""
    scene_point_radius: float | None = None
    """Disc radius for scene particles, metres (None: rope bead radius, or ~0.6 * sand spacing)."""
    robot_point_radius: float = 0.008
    """Disc radius the robot points are rasterized with (they occlude), metres."""
    obstacle_point_radius: float = 0.008
    """Disc radius the obstacle points are rasterized with (they occlude), metres."""

    def __post_init__(self) -> None:
        for name in ("eye", "target", "up"):
            v = getattr(self, name)
            _check(len(v) == 3 and all(math.isfinite(float(a)) for a in v), f"camera.{name}", v, "3 finite floats")
        _check(sum((a - b) ** 2 for a, b in zip(self.eye, self.target)) > 1e-8, "camera.eye", self.eye, "must differ from target")
        _check(isinstance(self.width, int) and 8 <= self.width <= 4096, "camera.width", self.width, "int in [8, 4096]")
        _check(isinstance(self.height, int) and 8 <= self.height <= 4096, "camera.height", self.height, "int in [8, 4096]")
        _check(1 < self.fov_deg < 170, "camera.fov_deg", self.fov_deg, "in (1, 170)")
        _check(self.depth_tolerance >= 0, "camera.depth_tolerance", self.depth_tolerance, ">= 0")
        _check(self.scene_point_radius is None or self.scene_point_radius > 0, "camera.scene_point_radius", self.scene_point_radius, "None or positive")
        _check(self.robot_point_radius > 0, "camera.robot_point_radius", self.robot_point_radius, "positive")
        _check(self.obstacle_point_radius > 0, "camera.obstacle_point_radius", self.obstacle_point_radius, "positive")


@dataclass
class EnvConfig(Config):
    """One batched environment: a task, E parallel copies, the robot and observation options."""

    task: str = "rope"
    """Name of the task the environment runs (``defwam.tasks.task_names()``); which world is simulated is
    decided by the task (``defwam.tasks.get_task(task).world``), not read from this field by the Env."""
    num_envs: int = 1
    """E: environments stepped together in one simulator instance."""
    device: str = "cpu"
    """Warp / torch device: "cpu" or "cuda" / "cuda:0"."""
    partial: bool = False
    """Partial observation: Observation.visible marks only the camera-visible scene points."""
    control_hz: float = 10.0
    """Control rate; fixed at 10 Hz (the substep counts are per 0.1 s frame)."""
    joint_speed: float = 1.2
    """Arm joint velocity limit, rad/s (targets are approached at most this fast)."""
    finger_speed: float = 0.1
    """Finger joint velocity limit, m/s (opening of one finger)."""
    robot_num_points: int | None = None
    """Robot surface points (None: the robot model's default)."""
    num_obstacle_points: int = 384
    """Points sampled on the obstacle surfaces (rope-hang); 0 for the other tasks."""
    rope: RopeConfig = field(default_factory=RopeConfig)
    """Rope simulator settings (rope, rope-hang)."""
    granular: GranularConfig = field(default_factory=GranularConfig)
    """Sand simulator settings (granular)."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    """Depth camera for the partial view."""

    def __post_init__(self) -> None:
        _check(isinstance(self.task, str) and bool(self.task), "task", self.task, "a task name (defwam.tasks.task_names())")
        _check(isinstance(self.num_envs, int) and 1 <= self.num_envs <= 4096, "num_envs", self.num_envs, "int in [1, 4096]")
        _check(isinstance(self.device, str) and (self.device == "cpu" or self.device.startswith("cuda")), "device", self.device, '"cpu" or "cuda[:i]"')
        _check(self.control_hz == 10.0, "control_hz", self.control_hz, "only 10.0 is supported")
        _check(self.joint_speed > 0, "joint_speed", self.joint_speed, "positive")
        _check(self.finger_speed > 0, "finger_speed", self.finger_speed, "positive")
        _check(self.robot_num_points is None or (isinstance(self.robot_num_points, int) and self.robot_num_points > 0), "robot_num_points", self.robot_num_points, "None or positive int")
        _check(isinstance(self.num_obstacle_points, int) and self.num_obstacle_points >= 0, "num_obstacle_points", self.num_obstacle_points, "int >= 0")
        for name, cls in (("rope", RopeConfig), ("granular", GranularConfig), ("camera", CameraConfig)):
            v = getattr(self, name)
            if isinstance(v, dict):
                setattr(self, name, cls.from_dict(v))
            elif not isinstance(v, cls):
                raise ValueError(f"{name}={v!r}: expected {cls.__name__} or dict")
