"""The settings of the closed-loop policy and of its steering (:class:`PolicyConfig`, :class:`SteeringConfig`),
apart from the torch code that uses them, so ``defwam rollout`` / ``defwam eval`` build their flags from them
without importing torch (``--help`` stays fast). :mod:`defwam.policy.policy` and :mod:`defwam.policy.steering`
use them from here."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from defwam.config import Config

__all__ = ["PolicyConfig", "SteeringConfig"]


@dataclass
class SteeringConfig(Config):
    """Steering parameters.

    samples: K, number of perturbed histories (sample 0 unperturbed), >= 1.
    sigma: standard deviation (metres) of the global offset added to the previous robot frame, >= 0. The
        offset changes the velocity the model infers by -delta per step; the play data's robot moves a median
        ~1 cm per step (up to ~3.5 cm), so the default 1 cm keeps perturbed histories in distribution.
    depth: D, autoregressive prediction steps per steering step, >= 1.
    advance: which predicted step s becomes the next "current" frame (next history = (X_{s-1}, X_s));
        None means the model horizon H. Must be in 1..H.
    robot_margin: metres; an imagined robot point closer than this to an obstacle point collides.
    scene_margin: metres; the same for imagined scene points (keep it below the distance at which a
        particle rests on the obstacle's surface sample points, or resting contact counts as collision).
    check_robot: check imagined robot points.
    check_scene: check imagined scene points.
    ignore_current_contacts: do not count points (by index) that are already within their margin of an
        obstacle in the CURRENT observed frame (e.g. rope beads resting on the peg, the state rope-hang
        aims for); their flags are cleared in every imagined step. Off by default (the paper counts all).
    seed: seed of the generator that draws the offsets (the policy advances it every steering step).
    """

    samples: int = 8
    sigma: float = 0.01
    depth: int = 2
    advance: int | None = None
    robot_margin: float = 0.01
    scene_margin: float = 0.006
    check_robot: bool = True
    check_scene: bool = True
    ignore_current_contacts: bool = False
    seed: int = 0

    def __post_init__(self):
        if int(self.samples) != self.samples or self.samples < 1:
            raise ValueError(f"SteeringConfig.samples must be an integer >= 1, got {self.samples}")
        if not (np.isfinite(self.sigma) and self.sigma >= 0):
            raise ValueError(f"SteeringConfig.sigma must be finite and >= 0, got {self.sigma}")
        if int(self.depth) != self.depth or self.depth < 1:
            raise ValueError(f"SteeringConfig.depth must be an integer >= 1, got {self.depth}")
        if self.advance is not None and (int(self.advance) != self.advance or self.advance < 1):
            raise ValueError(f"SteeringConfig.advance must be None or an integer >= 1, got {self.advance}")
        for name in ("robot_margin", "scene_margin"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"SteeringConfig.{name} must be finite and >= 0, got {v}")
        if not (self.check_robot or self.check_scene):
            raise ValueError("SteeringConfig: at least one of check_robot / check_scene must be True")


@dataclass
class PolicyConfig(Config):
    """Settings of :class:`DefWAMPolicy`.

    execute_steps: k, plan steps executed before replanning (receding horizon), 1..H.
    num_scene_points: scene points given to the model (None = every particle; typically the training
        dataset's ``num_scene_points``).
    num_goal_points: goal points given to the model (None = all goal points).
    steer: use inference-time steering (``steering`` settings).
    steering: :class:`SteeringConfig` (K samples, sigma, depth D, margins, seed).
    seed: seed of the scene / goal point subsampling (the steering offsets use ``steering.seed``).
    device: torch device for the model inputs and the IK ("cpu", "cuda", "cuda:0").
    grasp_rule: "width-change" (default: a step's command from the predicted width change over it) or
        "threshold" (predicted width at the step's end below the threshold; reads commands late).
    grasp_change_eps: metres of predicted width change that count as closing / opening.
    mode_select: multimodal predictors: "consistent" (continue the previous plan) or "likely" (always the
        most likely mode).
    mode_min_prob: modes less likely than this are never chosen by "consistent" (the most likely always can).
    mode_switch_margin: the world model as critic of its own hypotheses (metres; None = off): after the
        ``mode_select`` rule has chosen, an allowed mode (probability >= ``mode_min_prob``) whose predicted
        scene at the plan's end is closer to the goal (Chamfer) by more than this replaces it.
    min_robot_z: table constraint of the action extraction: each plan step's IK targets are lifted as a
        whole so that no robot point lies below this height (metres; the table is z = 0). A predicted motion
        into the table cannot be executed by a real arm either; None = off.
    subgoal_distance: goal scheduling for goals beyond one interaction (metres; None or 0 = off): at every
        replan the goal the model sees is pulled toward the current scene along the point correspondence
        (goal point i <-> particle i, as the per-particle L2 of the rope tasks) until its mean per-point
        distance is at most this; the goal itself is unchanged (recorded, measured). Play data teaches one
        grasp-drag-release (held-out pairs start ~4.5 cm apart), a preset lies ~15 cm away; a near sub-goal
        keeps the model inside what it learned. Needs every scene particle and one goal point per particle.
    """

    execute_steps: int = 2
    num_scene_points: int | None = None
    num_goal_points: int | None = None
    steer: bool = False
    steering: SteeringConfig = field(default_factory=SteeringConfig)
    seed: int = 0
    device: str = "cpu"
    grasp_rule: str = "width-change"
    grasp_change_eps: float = 0.005
    mode_select: str = "consistent"
    mode_min_prob: float = 0.3
    mode_switch_margin: float | None = None
    min_robot_z: float | None = 0.0
    subgoal_distance: float | None = None

    def __post_init__(self):
        if isinstance(self.steering, dict):
            self.steering = SteeringConfig.from_dict(self.steering)
        if int(self.execute_steps) != self.execute_steps or self.execute_steps < 1:
            raise ValueError(f"PolicyConfig.execute_steps must be an integer >= 1, got {self.execute_steps}")
        for name in ("num_scene_points", "num_goal_points"):
            v = getattr(self, name)
            if v is not None and (int(v) != v or v < 1):
                raise ValueError(f"PolicyConfig.{name} must be None or an integer >= 1, got {v}")
        if not isinstance(self.device, str) or not (self.device == "cpu" or self.device.startswith("cuda")):
            raise ValueError(f"PolicyConfig.device must be 'cpu' or 'cuda[:i]', got {self.device!r}")
        if self.grasp_rule not in ("width-change", "threshold"):
            raise ValueError(f"PolicyConfig.grasp_rule must be 'width-change' or 'threshold', got {self.grasp_rule!r}")
        if self.mode_select not in ("consistent", "likely"):
            raise ValueError(f"PolicyConfig.mode_select must be 'consistent' or 'likely', got {self.mode_select!r}")
        if not (0.0 <= float(self.grasp_change_eps) < 0.1):
            raise ValueError(f"PolicyConfig.grasp_change_eps must be in [0, 0.1) m, got {self.grasp_change_eps!r}")
        if self.subgoal_distance is not None and not (0.0 <= float(self.subgoal_distance) < 1.0):
            raise ValueError(f"PolicyConfig.subgoal_distance must be None or in [0, 1) m, got {self.subgoal_distance!r}")
        if self.min_robot_z is not None and not (-1.0 < float(self.min_robot_z) < 1.0):
            raise ValueError(f"PolicyConfig.min_robot_z must be None or in (-1, 1) m, got {self.min_robot_z!r}")
        if not (0.0 <= float(self.mode_min_prob) <= 1.0):
            raise ValueError(f"PolicyConfig.mode_min_prob must be in [0, 1], got {self.mode_min_prob!r}")
        if self.mode_switch_margin is not None and not (0.0 <= float(self.mode_switch_margin) < 1.0):
            raise ValueError(f"PolicyConfig.mode_switch_margin must be None or in [0, 1) m, got {self.mode_switch_margin!r}")
