"""The rope tasks: ``rope`` (reshape a rope on the table) and ``rope-hang`` (drape it over a stand's peg).

Both run the XPBD rope with the two-finger gripper (``defwam.sim.worlds.RopeWorld``); goals are rope states
with one point per bead (per-particle L2). rope-hang adds the stand, the ``hang`` preset, a success check
measured after the robot lets go and the rope settles (``defwam.tasks.hang``) and a play mix in which a
share of the episodes (``DatagenConfig.hang_share``) runs the peg program.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from defwam.sim.worlds import RopeWorld
from defwam.tasks import presets, text_goal
from defwam.tasks.base import Task, register_task
from defwam.tasks.hang import find_peg, rope_hang_success
from defwam.tasks.play_rope import RopePlayConfig, rope_hang_program, rope_program

__all__ = ["RopeTask", "RopeHangTask", "PlayProgram"]


@dataclass(frozen=True)
class PlayProgram:
    """One episode's play program: ``make(rng, view)`` -> generator of TCP waypoints; ``name`` is stored in
    the episode attrs; ``hang``: the rope-hang peg program was drawn."""

    make: object
    name: str
    hang: bool = False


@register_task
@dataclass(frozen=True)
class RopeTask(Task):
    name: str = "rope"
    description: str = "reshape a rope on the table (two-finger gripper)"
    world: RopeWorld = field(default_factory=lambda: RopeWorld(stand=False))
    metric: str = "l2"
    start_region: tuple = ((0.36, 0.64), (-0.2, 0.2), (0.1, 0.28))
    sketch: str = "stroke"

    def particle_radius(self, env_config=None) -> float:
        return float(self.material_config(env_config).radius)

    def preset_names(self) -> list[str]:
        return list(presets.ROPE_GOAL_SHAPES) + presets.letter_names()

    def preset_kwargs(self, env_config=None) -> dict:
        r = self.material_config(env_config)
        return {"rope_length": float(r.length), "bead_radius": float(r.radius)}

    def _check_preset(self, name: str) -> None:
        names = self.preset_names()
        if name not in names:
            raise ValueError(f"unknown preset {name!r} for task {self.name!r}; choose one of {names}")

    def make_preset(self, name, n, *, obstacles=None, **kwargs):
        self._check_preset(name)
        return presets.rope_preset(name, n, **kwargs)

    def make_text_goal(self, text, n, *, center=None, yaw=0.0, scale=1.0, seed=0, **kwargs):
        kw = {k: kwargs[k] for k in ("rope_length", "bead_radius", "box") if k in kwargs}
        return text_goal.rope_text_goal(text, n, center=center, yaw=yaw, scale=scale, **kw)

    def play_config(self, policy=None, env_config=None):
        return RopePlayConfig(**(policy or {}))

    def play_program(self, rng, datagen, env) -> PlayProgram:
        rc = self.play_config(datagen.policy)
        return PlayProgram(lambda rng, view: rope_program(rng, view, rc), "rope")

    def demo_plan(self, env, obs):
        from defwam.sim.scripted import grasp_lift_drag_release  # lazy: torch

        return grasp_lift_drag_release(env, obs)


@register_task
@dataclass(frozen=True)
class RopeHangTask(RopeTask):
    name: str = "rope-hang"
    description: str = "drape a rope over the peg of a stand (two-finger gripper)"
    world: RopeWorld = field(default_factory=lambda: RopeWorld(stand=True))
    release_at_end: bool = True
    settle_steps: int = 10
    start_region: tuple = ((0.36, 0.62), (-0.2, 0.2), (0.2, 0.3))
    compatible_checkpoints: tuple[str, ...] = ("rope",)

    def preset_names(self) -> list[str]:
        return ["hang"] + super().preset_names()

    def make_preset(self, name, n, *, obstacles=None, **kwargs):
        self._check_preset(name)
        if name == "hang":
            return presets.hang_preset(n, obstacles or [], **kwargs)
        return presets.rope_preset(name, n, **kwargs)

    def success(self, scene_points, obstacles, env_config, held=None):
        return rope_hang_success(scene_points, find_peg(obstacles), float(env_config.rope.radius), held=held)

    def play_program(self, rng, datagen, env) -> PlayProgram:
        if rng.random() < datagen.hang_share:
            rc = self.play_config(datagen.policy)
            return PlayProgram(lambda rng, view: rope_hang_program(rng, view, rc), "rope_hang", hang=True)
        return super().play_program(rng, datagen, env)

    def demo_plan(self, env, obs):
        from defwam.sim.scripted import hang_on_peg  # lazy: torch

        return hang_on_peg(env, obs)
