"""defwam.policy: the closed-loop DefWAM policy and inference-time steering (the rollout loop that drives a
policy in an env and its record: ``defwam.rollout``, which imports this package, never the other way round;
tasks: goal distance, success, budgets, goal loading: ``defwam.tasks``).

Public API (imports are lazy, so ``defwam --help`` stays fast)::

    PolicyConfig, SteeringConfig                          # config.py: the settings (no torch: CLI flags)
    Policy, DefWAMPolicy                                  # policy.py: reset(obs, goal) / act(obs)
    Predictor, SteeringResult, steer, imagine             # steering.py (paper Sec. III-B)
    collision_flags, nearest_obstacle_distance            # collision.py (point space, margin in metres)
    CheckpointInfo, TaskMismatch, find_checkpoints, from_checkpoint   # factory.py: any method's checkpoint
    Method, get_method, all_methods, method_names, UnknownMethod      # methods.py: the method registry
"""

from __future__ import annotations

from defwam._lazy import lazy_exports

_WHERE = {
    "Policy": "policy", "PolicyConfig": "config", "DefWAMPolicy": "policy", "select_indices": "policy",
    "Predictor": "steering", "SteeringConfig": "config", "SteeringResult": "steering", "steer": "steering",
    "imagine": "steering",
    "collision_flags": "collision", "nearest_obstacle_distance": "collision",
    "CheckpointInfo": "factory", "TaskMismatch": "factory", "find_checkpoints": "factory", "from_checkpoint": "factory",
    "Method": "methods", "get_method": "methods", "all_methods": "methods", "method_names": "methods",
    "UnknownMethod": "methods",
}
__all__ = sorted(_WHERE)

# lazy: the policy, steering and collision modules import torch (the configs and the registry do not)
__getattr__, __dir__ = lazy_exports(__name__, _WHERE)
