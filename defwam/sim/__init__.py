"""defwam.sim: Warp simulators behind one batched Env.

Tasks: "rope" (XPBD rope on a table, two-finger gripper), "rope-hang" (rope + a stand with a horizontal
peg), "granular" (3D MLS-MPM sand in a tray, paddle). E environments run in one simulator instance.

Public API::

    WORKSPACE, EnvConfig, RopeConfig, GranularConfig, CameraConfig   # defwam.sim.config (cheap)
    Action, Observation                                              # defwam.sim.types (numpy)
    Env, make_env                                                    # defwam.sim.env (imports warp, torch)
    Obstacle                                                         # defwam.sim.obstacles

Imports are lazy so that ``defwam --help`` does not load Warp or torch.
"""

from __future__ import annotations

from defwam.sim.config import WORKSPACE, CameraConfig, EnvConfig, GranularConfig, RopeConfig
from defwam.sim.types import Action, Observation

__all__ = ["WORKSPACE", "EnvConfig", "RopeConfig", "GranularConfig", "CameraConfig", "Action", "Observation", "Env", "make_env", "Obstacle"]

_LAZY = {"Env": "env", "make_env": "env", "Obstacle": "obstacles"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"defwam.sim.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'defwam.sim' has no attribute {name!r}")
