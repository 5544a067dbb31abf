"""defwam.sim: Warp simulators behind one batched Env.

Worlds (``defwam.sim.worlds``): an XPBD rope on a table with a two-finger gripper (optionally beside a stand
with a horizontal peg), or 3D MLS-MPM sand in a tray with a paddle. E environments run in one simulator
instance. Which world a task name means is ``defwam.tasks``' business (``defwam.tasks.make_env(name)``).

Public API::

    WORKSPACE, EnvConfig, RopeConfig, GranularConfig, CameraConfig   # defwam.sim.config (cheap)
    Action, Observation                                              # defwam.sim.types (numpy)
    Env                                                              # defwam.sim.env (imports warp, torch)
    World, RopeWorld, SandWorld                                      # defwam.sim.worlds (cheap)
    Obstacle                                                         # defwam.sim.obstacles (numpy)
"""

from __future__ import annotations

from defwam._lazy import lazy_exports
from defwam.sim.config import WORKSPACE, CameraConfig, EnvConfig, GranularConfig, RopeConfig
from defwam.sim.obstacles import Obstacle
from defwam.sim.types import Action, Observation
from defwam.sim.worlds import RopeWorld, SandWorld, World

__all__ = ["WORKSPACE", "EnvConfig", "RopeConfig", "GranularConfig", "CameraConfig", "Action", "Observation", "Env",
           "World", "RopeWorld", "SandWorld", "Obstacle"]

# lazy: the Env imports Warp and torch (``defwam --help`` and defwam.tasks stay free of them)
__getattr__, __dir__ = lazy_exports(__name__, {"Env": "env"})
