"""defwam.sim: Warp simulators behind one batched Env.

Worlds (``defwam.sim.worlds``): an XPBD rope on a table with a two-finger gripper (optionally beside a stand
with a horizontal peg), or 3D MLS-MPM sand in a tray with a paddle. E environments run in one simulator
instance. Which world a task name means is ``defwam.tasks``' business (``defwam.tasks.make_env(name)``).

Public API::

    WORKSPACE, EnvConfig, RopeConfig, GranularConfig, CameraConfig   # defwam.sim.config (cheap)
    Action, Observation                                              # defwam.sim.types (numpy)
    Env                                                              # defwam.sim.env (imports warp, torch)
    World, RopeWorld, SandWorld                                      # defwam.sim.worlds (cheap)
    Obstacle                                                         # defwam.sim.obstacles

Imports are lazy so that ``defwam --help`` does not load Warp or torch.
"""

from __future__ import annotations

from defwam.sim.config import WORKSPACE, CameraConfig, EnvConfig, GranularConfig, RopeConfig
from defwam.sim.types import Action, Observation

__all__ = ["WORKSPACE", "EnvConfig", "RopeConfig", "GranularConfig", "CameraConfig", "Action", "Observation", "Env",
           "World", "RopeWorld", "SandWorld", "Obstacle"]

_LAZY = {"Env": "env", "World": "worlds", "RopeWorld": "worlds", "SandWorld": "worlds", "Obstacle": "obstacles"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"defwam.sim.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'defwam.sim' has no attribute {name!r}")
