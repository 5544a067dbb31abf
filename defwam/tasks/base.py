"""The ``Task`` base class and the registry (``register_task``, ``get_task``, ``task_names``, ``make_env``).

A task is everything that one task name means across the project, in one place: the world it simulates
(``defwam.sim.worlds``, which fixes the robot tool), its goal presets, its goal distance and success check,
how a closed-loop rollout ends, the scripted play programs that generate its data and the start poses they
begin from. Code outside ``defwam.tasks`` asks the task (``get_task(name).robot_kind``, ``.make_env()``,
``.goal_distance(...)``) and never compares task names.

The registry follows LeRobot's ``EnvConfig.register_subclass``: a frozen dataclass per task registered
under its name::

    @register_task
    @dataclass(frozen=True)
    class MyTask(Task):
        name: str = "my-task"
        ...

Everything heavy (Warp, torch: the Env, the robot model, the scripted demo plans) is imported inside the methods
that need it, so importing ``defwam.tasks`` is cheap (numpy: ``defwam --help`` and the REST schemas use the names).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from defwam import metrics
from defwam.sim.config import EnvConfig
from defwam.sim.worlds import World

if TYPE_CHECKING:  # pragma: no cover
    from defwam.sim.env import Env

__all__ = ["Task", "register_task", "get_task", "task_names", "make_env"]

_REGISTRY: dict[str, "Task"] = {}


@dataclass(frozen=True)
class Task:
    """One task. Subclasses set the fields' defaults and override the methods that differ.

    name: the registry key (also ``EnvConfig.task`` and the ``task`` saved in datasets, checkpoints, records).
    description: one line for ``--help``, the API and the UI.
    world: what the Env simulates (``defwam.sim.worlds.RopeWorld`` / ``SandWorld``); fixes the robot tool.
    metric: goal distance for early stopping and per-step logging: "l2" (per-particle, goal point i is
        particle i) or "chamfer" (mean convention, for unordered particles).
    release_at_end: after the policy stops, open the gripper and hold the arm for ``settle_steps``.
    settle_steps: env steps simulated after the release before final metrics / success are measured.
    max_steps: default step budget of a closed-loop rollout (1.5x the play episodes' default 100 steps).
    start_region: ((x lo, hi), (y lo, hi), (z lo, hi)) metres: the box a random start TCP is drawn from
        (data generation), clear of the scene.
    sketch: how the UI / service turn a drawn sketch into a goal: "stroke" (a rope along a line) or
        "footprint" (sand filling a painted polygon).
    compatible_checkpoints: other tasks whose checkpoints can drive this one (same robot and particle count).
    """

    name: str = ""
    description: str = ""
    world: World = field(default_factory=World)
    metric: str = "l2"
    release_at_end: bool = False
    settle_steps: int = 0
    max_steps: int = 150
    start_region: tuple = ((0.36, 0.64), (-0.2, 0.2), (0.1, 0.28))
    sketch: str = "stroke"
    compatible_checkpoints: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("Task.name must be a non-empty string")
        if self.metric not in ("l2", "chamfer"):
            raise ValueError(f"Task.metric={self.metric!r}: 'l2' or 'chamfer'")
        if self.sketch not in ("stroke", "footprint"):
            raise ValueError(f"Task.sketch={self.sketch!r}: 'stroke' or 'footprint'")

    # ------------------------------------------------------------------ facts
    @property
    def robot_kind(self) -> str:
        """"gripper" or "paddle" (``defwam.robot.RobotConfig.kind``), fixed by the world."""
        return self.world.robot_kind

    @property
    def is_gripper(self) -> bool:
        return self.world.robot_kind == "gripper"

    @property
    def material(self) -> str:
        """"rope" or "sand": what the scene particles are (drawing colours, the UI's wording)."""
        return self.world.material

    @property
    def correspondence(self) -> bool:
        """Goal points correspond one-to-one to the scene particles (goals need exactly N_s points)."""
        return self.metric == "l2"

    @property
    def scene_keys(self) -> tuple[str, ...]:
        """The ``scene_config`` keys that mean something for this task (see :meth:`scene_schema`)."""
        return tuple(self.world.scene_keys)

    @property
    def has_success(self) -> bool:
        """Whether :meth:`success` answers (else it returns None)."""
        return type(self).success is not Task.success

    # ------------------------------------------------------------------ simulator
    def env_config(self, **overrides) -> EnvConfig:
        """``EnvConfig(task=self.name, **overrides)`` (nested configs as dicts or config objects)."""
        return EnvConfig(task=self.name, **overrides)

    def make_env(self, **overrides) -> "Env":
        """The batched Env of this task; overrides are EnvConfig fields, e.g. ``num_envs=16``."""
        from defwam.sim.env import Env  # lazy: Warp + torch; defwam.tasks stays cheap for --help and the REST schemas

        return Env(self.env_config(**overrides), self.world)

    def material_config(self, env_config: EnvConfig | None = None):
        """The nested config of the simulated material (``EnvConfig.rope`` / ``EnvConfig.granular``)."""
        return getattr(env_config or self.env_config(), self.world.config_key)

    def num_particles(self, env_config: EnvConfig | None = None) -> int:
        """N_s of an env built from ``env_config`` (default: the task's defaults)."""
        return self.world.num_scene_points(env_config or self.env_config())

    def num_particles_override(self, n: int) -> dict:
        """EnvConfig overrides giving ``n`` particles, e.g. ``{"rope": {"num_particles": n}}``."""
        return {self.world.config_key: {"num_particles": int(n)}}

    def particle_radius(self, env_config: EnvConfig | None = None) -> float:
        """Radius of one particle, metres (rope: the bead; sand: half the grain spacing)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ scene_config
    def scene_schema(self) -> dict:
        """JSON schema of this task's ``scene_config`` (``defwam.sim.scene_spec``: its keys, their vocabularies
        and ranges); the REST API's schema is made from it."""
        return self.world.scene_schema()

    def validate_scene_config(self, scene_config, env_config: EnvConfig | None = None) -> dict:
        """Check a ``scene_config`` from outside input (REST, UI) for an env built from ``env_config`` (default:
        the task's defaults) and return it normalised as plain JSON (str / float / lists): known keys, names
        from the vocabularies, finite numbers, centres and stand positions inside the workspace, stand lengths in
        their ranges, exactly N_s explicit particles inside the world's particle box, ``q`` (dof,) inside the joint
        limits. ``Env.reset`` runs the same check, not strict. Raises ``SceneConfigError`` (a ValueError)."""
        cfg = env_config or self.env_config()
        sc = self.world.validate_scene_config(cfg, scene_config, joint_limits=lambda: joint_limits(self.robot_kind),
                                              strict=True)
        return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in sc.items()}

    def check_start(self, scene_config: dict | None, scene_points: np.ndarray) -> None:
        """Check the start ``Env.reset`` sampled from a validated outside ``scene_config``: ``scene_points (N_s, 3)``
        of one environment (rope: a rope placed by ``center`` / ``yaw`` must fit the workspace). Raises
        ``SceneConfigError``."""
        self.world.check_start(scene_config or {}, scene_points)

    # ------------------------------------------------------------------ goals
    def preset_names(self) -> list[str]:
        """Names of the goal presets (the first is the default goal)."""
        raise NotImplementedError

    def preset_kwargs(self, env_config: EnvConfig | None = None) -> dict:
        """Keyword arguments that fit the presets to an env's scene (rope length / sand tray)."""
        return {}

    def make_preset(self, name: str, n: int, *, obstacles: list[dict] | None = None, **kwargs) -> np.ndarray:
        """Goal preset ``name`` with exactly ``n`` points ``(n, 3) float32``; unknown names raise ValueError
        listing the valid ones. ``obstacles``: the scene's (for presets placed relative to them)."""
        raise NotImplementedError

    def make_text_goal(self, text: str, n: int, *, center=None, yaw: float = 0.0, scale: float = 1.0, seed: int = 0,
                       **kwargs):
        """A goal that writes ``text`` (letters A-Z, digits, spaces; ``defwam.tasks.text_goal``) with ``n`` points:
        a ``TextGoal`` (``.points (n, 3) float32`` and what was measured). ``kwargs``: :meth:`preset_kwargs`
        (rope length / bead radius, sand tray); ``center``: where its centroid goes (xy), ``yaw`` (rad) about z,
        ``scale`` the size (sand; a rope's length fixes its letters), ``seed`` the sand jitter. ValueError names
        what is wrong (bad characters, a word too long to write legibly, one larger than the workspace)."""
        raise ValueError(f"task {self.name!r} has no text goals")

    def default_goal(self, env, name: str | None = None, env_index: int = 0) -> np.ndarray:
        """Preset ``name`` (default: the first) fitted to a reset ``env``: its particle count, its config and
        environment ``env_index``'s obstacles -> ``(N_s, 3) float32``."""
        name = name or self.preset_names()[0]
        obstacles = [o.to_dict() for o in env.obstacles[env_index]]
        kw = self.preset_kwargs(env.cfg)
        return self.make_preset(name, int(env.num_scene_points), obstacles=obstacles, **kw)

    def goal_distance(self, scene_points: np.ndarray, goal: np.ndarray) -> float:
        """The task's goal distance (metres) between the full scene state (N_s, 3) and the goal (N_g, 3)."""
        if self.metric == "l2":
            return metrics.per_particle_l2(scene_points, goal)
        return metrics.chamfer(scene_points, goal, "mean")

    def validate_goal(self, goal, num_particles: int, max_points: int = 200_000) -> np.ndarray:
        """Check a goal against an env with ``num_particles`` particles; returns it as (N_g, 3) float32.

        With ``correspondence`` (rope) exactly ``num_particles`` points (one per bead, same order); otherwise
        (granular) any count in [1, max_points]. Raises ValueError naming the problem (shape, NaN/inf, size,
        range)."""
        g = np.asarray(goal)
        if g.ndim != 2 or g.shape[1] != 3:
            raise ValueError(f"goal must have shape (N, 3), got {g.shape}")
        if not np.issubdtype(g.dtype, np.number):
            raise ValueError(f"goal must be numeric, got dtype {g.dtype}")
        g = g.astype(np.float32)
        if not np.all(np.isfinite(g)):
            raise ValueError("goal contains NaN or inf")
        if self.correspondence and g.shape[0] != num_particles:
            raise ValueError(f"{self.name} goal must have one point per particle ({num_particles}), got {g.shape[0]}")
        if not 1 <= g.shape[0] <= max_points:
            raise ValueError(f"goal must have between 1 and {max_points} points, got {g.shape[0]}")
        if np.abs(g).max() > 5.0:
            raise ValueError(f"goal coordinates must be metres in the workspace (|x| <= 5 m), got max {np.abs(g).max():.3g}")
        return g

    def success(self, scene_points: np.ndarray, obstacles, env_config: EnvConfig, held=None) -> tuple[bool, dict] | None:
        """Task success of a final (settled) scene ``(N_s, 3)`` among ``obstacles`` (one env's list of
        ``Obstacle`` or dicts), ``held (N_s,)`` beads still held -> ``(success, details)``, or None for a
        task without a success criterion."""
        return None

    def accepts_checkpoint(self, checkpoint_task: str | None) -> bool:
        """Can a checkpoint trained for ``checkpoint_task`` drive this task? The same task, one of
        ``compatible_checkpoints``, or an unknown one (None: it cannot be checked)."""
        return checkpoint_task is None or checkpoint_task == self.name or checkpoint_task in self.compatible_checkpoints

    # ------------------------------------------------------------------ data generation
    def play_config(self, policy: dict | None = None, env_config: EnvConfig | None = None):
        """The play-program config with ``policy`` overrides (raises TypeError on unknown fields)."""
        raise NotImplementedError

    def play_program(self, rng: np.random.Generator, datagen, env) -> tuple[Callable, str]:
        """One episode's scripted play program: ``(factory(rng, view) -> generator, program name)``.
        ``datagen``: the ``DatagenConfig``; ``rng``: the episode's policy rng (a task may draw from it)."""
        raise NotImplementedError

    def demo_plan(self, env, obs) -> list:
        """A short scripted TCP plan for ``defwam sim`` (``defwam.sim.scripted``)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ misc
    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "world"}
        d.update(world=repr(self.world), robot_kind=self.robot_kind, material=self.material)
        return d


@functools.lru_cache(maxsize=None)
def joint_limits(robot_kind: str) -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)`` joint limits ``(dof,)`` float64 (rad, finger m) of the robot ``robot_kind``."""
    from defwam.robot import RobotConfig, RobotModel  # lazy: torch + pytorch-kinematics (~1 s), only once a q is checked

    rm = RobotModel(RobotConfig(kind=robot_kind))
    return rm.lower.numpy().astype(np.float64), rm.upper.numpy().astype(np.float64)


def register_task(cls: type[Task]) -> type[Task]:
    """Class decorator: register one instance of the Task subclass ``cls`` under its default ``name``."""
    task = cls()
    if task.name in _REGISTRY:
        raise ValueError(f"task {task.name!r} is already registered ({type(_REGISTRY[task.name]).__name__})")
    _REGISTRY[task.name] = task
    return cls


def task_names() -> list[str]:
    """Registered task names, in registration order."""
    return list(_REGISTRY)


def get_task(name: "str | Task") -> Task:
    """The registered task ``name`` (a Task is returned as is); unknown names raise ValueError listing the
    registered ones."""
    if isinstance(name, Task):
        return name
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown task {name!r}; registered tasks: {', '.join(_REGISTRY)}") from None


def make_env(task: "str | Task" = "rope", **overrides) -> "Env":
    """The Env for ``task`` (a name or a Task); overrides are EnvConfig fields (nested configs as dicts or
    config objects), e.g. ``make_env("granular", num_envs=16, granular={"num_particles": 5000})``."""
    return get_task(task).make_env(**overrides)
