"""The ``granular`` task: shape sand in a tray with the paddle (``defwam.sim.worlds.SandWorld``).

Sand grains have no correspondence to a goal cloud, so the goal distance is Chamfer (mean convention) and
goals may hold any number of points; presets fill height fields whose volume matches the sand's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from defwam.sim.worlds import SandWorld
from defwam.tasks import presets, text_goal
from defwam.tasks.base import Task, register_task
from defwam.tasks.play_granular import GranularPlayConfig, granular_program
from defwam.tasks.rope import PlayProgram

__all__ = ["GranularTask"]


@register_task
@dataclass(frozen=True)
class GranularTask(Task):
    """preset_margin: how far (m) sand presets keep inside the tray walls."""

    name: str = "granular"
    description: str = "shape sand in a tray (paddle)"
    world: SandWorld = field(default_factory=SandWorld)
    metric: str = "chamfer"
    start_region: tuple = ((0.42, 0.58), (-0.08, 0.08), (0.12, 0.22))
    sketch: str = "footprint"
    preset_margin: float = 0.01

    def _grain_spacing(self, g) -> float:
        return float((g.dx**3 / g.particles_per_cell) ** (1 / 3))

    def particle_radius(self, env_config=None) -> float:
        return self._grain_spacing(self.material_config(env_config)) / 2

    def preset_names(self) -> list[str]:
        return list(presets.SAND_GOAL_SHAPES) + presets.letter_names()

    def preset_kwargs(self, env_config=None) -> dict:
        g, m = self.material_config(env_config), self.preset_margin
        (x0, x1), (y0, y1), (z0, z1) = g.tray_bounds
        box = np.array([[x0 + m, y0 + m, z0], [x1 - m, y1 - m, min(z1, 0.4)]])
        return {"grain_spacing": self._grain_spacing(g), "size": float(min(x1 - x0, y1 - y0) - 2 * m), "box": box.tolist(),
                "center": (float(g.tray_center[0]), float(g.tray_center[1]))}

    def make_preset(self, name, n, *, obstacles=None, **kwargs):
        names = self.preset_names()
        if name not in names:
            raise ValueError(f"unknown preset {name!r} for task {self.name!r}; choose one of {names}")
        return presets.sand_preset(name, n, **kwargs)

    def make_text_goal(self, text, n, *, center=None, yaw=0.0, scale=1.0, seed=0, **kwargs):
        kw = {k: kwargs[k] for k in ("grain_spacing", "box", "volume") if k in kwargs}
        center = kwargs.get("center") if center is None else center
        return text_goal.sand_text_goal(text, n, center=center, yaw=yaw, scale=scale, seed=seed, **kw)

    def play_config(self, policy=None, env_config=None):
        if env_config is None:
            return GranularPlayConfig(**(policy or {}))
        return GranularPlayConfig.from_tray(env_config.granular.tray_bounds, **(policy or {}))

    def play_program(self, rng, datagen, env) -> PlayProgram:
        pc = self.play_config(datagen.policy, getattr(env, "cfg", None))
        return PlayProgram(lambda rng, view: granular_program(rng, view, pc), "granular")

    def demo_plan(self, env, obs):
        from defwam.sim.scripted import push_stroke  # lazy: torch

        return push_stroke(env, obs)
