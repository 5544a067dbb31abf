"""Baselines of the paper's comparison: GC-DP3 and SculptDiff (goal-conditioned diffusion policies).

- :mod:`defwam.baselines.model`: ``DiffusionConfig``, ``GoalDiffusionPolicy`` (network + diffusers schedules)
- :mod:`defwam.baselines.nets`: ``DP3Encoder``, ``ConditionalUnet1D``, ``PointBERTEncoder``, ``PointMAE``
- :mod:`defwam.baselines.policy`: ``DiffusionPolicyConfig``, ``DiffusionPolicy`` (``reset`` / ``act``)
- :mod:`defwam.baselines.checkpoint`: safetensors + JSON checkpoints (``method`` field)
- :mod:`defwam.baselines.train`: ``BaselineTrainConfig``, ``train_baseline`` (``defwam train --method ...``)
- :mod:`defwam.baselines.compare`: ``compare`` (every method on the same held-out pairs and seeds)

The ablations DefWAM-grip and DefWAM-partial are DefWAM checkpoints (``defwam train --method defwam-grip``
/ ``defwam-partial``); every method loads through ``defwam.policy.factory.from_checkpoint``.
Importing this package imports nothing heavy.
"""
