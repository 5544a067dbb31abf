"""defwam.policy: the closed-loop DefWAM policy, inference-time steering and tasks (the rollout loop that drives a
policy in an env and its record: ``defwam.rollout``, which imports this package, never the other way round).

Public API (imports are lazy, so ``defwam --help`` stays fast)::

    Policy, PolicyConfig, DefWAMPolicy                    # policy.py: reset(obs, goal) / act(obs)
    Predictor, SteeringConfig, SteeringResult, steer, imagine   # steering.py (paper Sec. III-B)
    collision_flags, nearest_obstacle_distance            # collision.py (point space, margin in metres)
    TaskSpec, TASKS, get_task, load_goal, validate_goal, goal_distance, Peg, find_peg, rope_hang_success
    CheckpointInfo, TaskMismatch, find_checkpoints, from_checkpoint   # factory.py: any method's checkpoint
"""

from __future__ import annotations

_WHERE = {
    "Policy": "policy", "PolicyConfig": "policy", "DefWAMPolicy": "policy", "select_indices": "policy",
    "Predictor": "steering", "SteeringConfig": "steering", "SteeringResult": "steering", "steer": "steering",
    "imagine": "steering",
    "collision_flags": "collision", "nearest_obstacle_distance": "collision",
    "TaskSpec": "tasks", "TASKS": "tasks", "get_task": "tasks", "load_goal": "tasks", "validate_goal": "tasks",
    "goal_distance": "tasks", "Peg": "tasks", "find_peg": "tasks", "rope_hang_success": "tasks",
    "CheckpointInfo": "factory", "TaskMismatch": "factory", "find_checkpoints": "factory", "from_checkpoint": "factory",
}
__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(f"defwam.policy.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'defwam.policy' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
