"""defwam.rollout: the closed loop apart from its file format, and the trial that starts it.

Public API (imports are lazy, so ``defwam --help`` stays fast)::

    RolloutConfig, EnvBuffer, run_rollout, run_rollouts, final_metrics   # loop.py: policy x env -> records
    RolloutRecord, FORMAT, VERSION                                       # record.py: npz + JSON (atomic, defwam.io)
    TrialSpec, trial_specs, prepare_start, prepare_starts, run_trial, run_trials  # trial.py: held-out starts
    Checkpointer, Suspended, NotResumable, save_state, load_state     # resume.py: loop state saved / continued

Imports: ``defwam.rollout`` -> ``defwam.tasks`` (goal distance, success, budgets), ``defwam.sim``, ``defwam.metrics``,
``defwam.data`` (trial specs), ``defwam.policy`` (cli.py: the checkpoint factory); ``defwam.eval`` builds on it;
nothing in ``defwam.policy`` imports it.
"""

from __future__ import annotations

_WHERE = {
    "RolloutConfig": "loop", "EnvBuffer": "loop", "run_rollout": "loop", "run_rollouts": "loop",
    "final_metrics": "loop",
    "RolloutRecord": "record", "FORMAT": "record", "VERSION": "record",
    "TrialSpec": "trial", "trial_specs": "trial", "prepare_start": "trial", "prepare_starts": "trial",
    "run_trial": "trial", "run_trials": "trial",
    "Checkpointer": "resume", "Suspended": "resume", "NotResumable": "resume", "save_state": "resume",
    "load_state": "resume",
}
__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(f"defwam.rollout.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'defwam.rollout' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
