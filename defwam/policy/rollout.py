"""The rollout loop and record before issue 15; they live in :mod:`defwam.rollout` (this path stays importable)."""

from defwam.rollout import FORMAT, VERSION, RolloutConfig, RolloutRecord, atomic_write_bytes, atomic_write_json, final_metrics, run_rollout, run_rollouts  # noqa: F401,E501
