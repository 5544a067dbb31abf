"""defwam.rollout: the closed loop apart from its file format, and the trial that starts it.

Public API (numpy-cheap: no torch, no Warp)::

    RolloutConfig, EnvBuffer, run_rollout, run_rollouts, final_metrics   # loop.py: policy x env -> records
    RolloutRecord, FORMAT, VERSION                                       # record.py: npz + JSON (atomic, defwam.io)
    TrialSpec, trial_specs, prepare_start, prepare_starts, run_trial, run_trials  # trial.py: held-out starts
    Checkpointer, Suspended, NotResumable, save_state, load_state     # resume.py: loop state saved / continued

Imports: ``defwam.rollout`` -> ``defwam.tasks`` (goal distance, success, budgets), ``defwam.sim``, ``defwam.metrics``,
``defwam.data`` (trial specs), ``defwam.policy`` (cli.py: the checkpoint factory); ``defwam.eval`` builds on it;
nothing in ``defwam.policy`` imports it.
"""

from __future__ import annotations

from defwam.rollout.loop import EnvBuffer, RolloutConfig, final_metrics, run_rollout, run_rollouts
from defwam.rollout.record import FORMAT, VERSION, RolloutRecord
from defwam.rollout.resume import Checkpointer, NotResumable, Suspended, load_state, save_state
from defwam.rollout.trial import TrialSpec, prepare_start, prepare_starts, run_trial, run_trials, trial_specs

__all__ = ["Checkpointer", "EnvBuffer", "FORMAT", "NotResumable", "RolloutConfig", "RolloutRecord", "Suspended",
           "TrialSpec", "VERSION", "final_metrics", "load_state", "prepare_start", "prepare_starts", "run_rollout",
           "run_rollouts", "run_trial", "run_trials", "save_state", "trial_specs"]
