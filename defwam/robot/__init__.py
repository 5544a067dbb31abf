"""defwam.robot: the robot as points.

A Franka Panda described by a URDF (``kind="gripper"``: arm + hand + two fingers, franka_ros' model from
the ``example-robot-data`` package; ``kind="paddle"``: the arm with our paddle, ``assets/panda_paddle.urdf``).
A fixed, seeded set of N_r surface points is sampled once on the chosen links (trimesh, area-weighted) and
moved by batched forward kinematics, ``RobotModel.fk_points(q (B, dof)) -> (B, N_r, 3)``; the same points,
in the same order, are used by the simulator, the data, the model and the IK. ``DLSIK`` recovers joint
angles from (predicted) robot points by damped least squares on the point-matching objective, per horizon
step with warm starts; ``RobotModel.gripper_width`` / ``grasp_closed`` turn predicted finger points into
the binary grasp action.

Public API::

    RobotConfig, RobotModel, calibrate_grasp_threshold   # defwam.robot.model
    IKConfig, IKResult, DLSIK                            # defwam.robot.ik
    FINGER_MAX, HOME_TCP                                 # constants (metres)

Imports are lazy (torch / pytorch-kinematics load on first use), so ``defwam --help`` stays fast.
"""

from __future__ import annotations

from defwam._lazy import lazy_exports

__all__ = ["RobotConfig", "RobotModel", "calibrate_grasp_threshold", "IKConfig", "IKResult", "DLSIK", "FINGER_MAX", "HOME_TCP"]

_WHERE = {
    "RobotConfig": "model", "RobotModel": "model", "calibrate_grasp_threshold": "model", "FINGER_MAX": "model",
    "HOME_TCP": "model", "IKConfig": "ik", "IKResult": "ik", "DLSIK": "ik",
}

# lazy: the model and the IK import torch and pytorch-kinematics (~1 s: it imports matplotlib)
__getattr__, __dir__ = lazy_exports(__name__, _WHERE)
