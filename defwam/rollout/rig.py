"""The one builder of checkpoint -> (env, policy): what ``defwam rollout`` / ``eval``, ``compare`` and the app's
backend drive a task with.

:func:`open_rig` reads the checkpoint's :class:`~defwam.policy.factory.CheckpointInfo`, refuses another task's
checkpoint (``TaskMismatch``) and steering a method that predicts no scene (``Method.require_scene``) before any
weights are read, loads the weights once (or takes an already loaded checkpoint) and returns a :class:`Rig`:

- ``rig.env(num_envs)``: the task's env, built once per size (and per partial views / robot points / device
  when several rigs share one ``envs`` cache), observing the robot points the checkpoint observed and partial
  views for a method trained on them (``Method.partial``) unless told otherwise;
- ``rig.robot``: the robot model policies plan with (given, else the env's);
- ``rig.policy(seed)``: a seeded policy (steering, executed plan steps and point counts as set; None: the
  checkpoint's, else the method's defaults).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from defwam.policy.config import SteeringConfig
from defwam.policy.factory import CheckpointInfo, LoadedCheckpoint, from_checkpoint
from defwam.policy.methods import Method
from defwam.robot.model import RobotConfig, RobotModel
from defwam.tasks import get_task, make_env

__all__ = ["Rig", "open_rig", "make_robot_for"]


def make_robot_for(env):
    """The RobotModel whose points the env observes (the env's own, else one built from its config)."""
    robot = getattr(env, "robot", None)
    if robot is not None and hasattr(robot, "fk_points"):
        return robot
    cfg = env.cfg
    kw = {"kind": get_task(cfg.task).robot_kind}
    if getattr(cfg, "robot_num_points", None):
        kw["num_points"] = cfg.robot_num_points
    return RobotModel(RobotConfig(**kw))


@dataclass
class Rig:
    """A loaded checkpoint set up to drive ``task`` (see the module docstring; build it with :func:`open_rig`).

    loaded: the checkpoint (weights loaded once, shared by every policy).
    task: the task it drives.
    sim_device: the simulator's device.
    partial: envs give partial (camera-visible) observations.
    steer, steering: inference-time steering and the ``SteeringConfig`` fields overriding its defaults (the
        seed is the policy's).
    execute_steps, num_scene_points, num_goal_points: policy settings (None: the checkpoint's, else the method's).
    subgoal_distance: DefWAM's goal scheduling (``PolicyConfig.subgoal_distance``; None: the checkpoint's, 0: off).
    envs: env cache (shareable between rigs: keyed by task, device, partial views, size and robot points).
    """

    loaded: LoadedCheckpoint
    task: str
    sim_device: str = "cpu"
    partial: bool = False
    steer: bool = False
    steering: dict = field(default_factory=dict)
    execute_steps: int | None = None
    num_scene_points: int | None = None
    num_goal_points: int | None = None
    subgoal_distance: float | None = None
    envs: dict = field(default_factory=dict, repr=False)
    given_robot: object = field(default=None, repr=False)

    @property
    def info(self) -> CheckpointInfo:
        return self.loaded.info

    @property
    def method(self) -> Method:
        return self.loaded.info.spec

    def env_kwargs(self) -> dict:
        """``make_env`` options: the device, partial views, the robot points the checkpoint observes."""
        kw = {"device": self.sim_device}
        if self.partial:
            kw["partial"] = True
        if self.info.robot_num_points is not None:
            kw["robot_num_points"] = int(self.info.robot_num_points)
        return kw

    def env(self, num_envs: int = 1):
        """The task's env of ``num_envs`` environments (built on first use, then reused)."""
        kw = self.env_kwargs()
        key = (self.task, str(kw["device"]), bool(self.partial), int(num_envs), kw.get("robot_num_points"))
        if key not in self.envs:
            self.envs[key] = make_env(self.task, num_envs=int(num_envs), **kw)
        return self.envs[key]

    @property
    def robot(self):
        """The robot model the policies plan with: the one given to :func:`open_rig`, else the env's."""
        if self.given_robot is None:
            self.given_robot = make_robot_for(self.env(1))
        return self.given_robot

    def policy_config(self, seed: int) -> dict:
        """The policy settings for ``seed`` as a dict (the factory fills what is None)."""
        d = {"num_scene_points": self.num_scene_points, "num_goal_points": self.num_goal_points, "seed": int(seed),
             "execute_steps": self.execute_steps}
        if self.subgoal_distance is not None:
            d["subgoal_distance"] = float(self.subgoal_distance)
        if self.method.predicts_scene:
            st = SteeringConfig.from_dict({**SteeringConfig().to_dict(), **self.steering, "seed": int(seed)})
            d.update(steer=bool(self.steer), steering=st.to_dict())
        return d

    def policy(self, seed: int):
        """A policy seeded with ``seed`` (any method, through the checkpoint's ``LoadedCheckpoint.policy``)."""
        return self.loaded.policy(self.robot, self.policy_config(seed))

    __call__ = policy


def open_rig(checkpoint, task: str, *, device: str = "cpu", sim_device: str | None = None, partial: bool | None = None,
             steer: bool = False, steering: dict | None = None, execute_steps: int | None = None,
             num_scene_points: int | None = None, num_goal_points: int | None = None, envs: dict | None = None,
             robot=None, context: str = "", subgoal_distance: float | None = None) -> Rig:
    """A :class:`Rig` for ``checkpoint`` (a path of any method, or a ``LoadedCheckpoint``) driving ``task``.

    Refused before any weights are read: another task's checkpoint (``TaskMismatch``), ``steer`` with a method
    that predicts no scene (ValueError from ``Method.require_scene``, prefixed with ``context``, e.g.
    ``"--steer: "``) and ``execute_steps`` < 1. ``device``: the model's; ``sim_device``: the simulator's (None:
    ``device``); ``partial`` None: the method's (``Method.partial``); ``robot``: the robot model policies plan
    with (None: the env's); ``envs``: an env cache to share."""
    if execute_steps is not None and (int(execute_steps) != execute_steps or execute_steps < 1):
        raise ValueError(f"execute_steps must be None or an integer >= 1, got {execute_steps}")
    loaded = checkpoint if isinstance(checkpoint, LoadedCheckpoint) else None
    info = loaded.info if loaded is not None else CheckpointInfo.load(checkpoint)
    info.check_task(task)
    if steer:
        info.spec.require_scene("steering", prefix=context)
    if loaded is None:
        loaded = from_checkpoint(info, device=device)
    return Rig(loaded, task, sim_device=str(sim_device or loaded.device), partial=info.spec.partial if partial is None else bool(partial),
               steer=bool(steer), steering=dict(steering or {}), execute_steps=execute_steps,
               num_scene_points=num_scene_points, num_goal_points=num_goal_points, subgoal_distance=subgoal_distance,
               envs={} if envs is None else envs, given_robot=robot)
