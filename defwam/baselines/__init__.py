"""Baselines of the paper's comparison: GC-DP3 and SculptDiff (goal-conditioned diffusion policies).

- :mod:`defwam.baselines.model`: ``DiffusionConfig``, ``GoalDiffusionPolicy`` (network + diffusers schedules)
- :mod:`defwam.baselines.nets`: ``DP3Encoder``, ``ConditionalUnet1D``, ``PointBERTEncoder``, ``PointMAE``
- :mod:`defwam.baselines.policy`: ``DiffusionPolicyConfig``, ``DiffusionPolicy`` (``reset`` / ``act``)
- :mod:`defwam.baselines.checkpoint`: safetensors + JSON checkpoints (``method`` field)
- :mod:`defwam.baselines.train`: ``BaselineTrainConfig``, ``train_baseline`` (their recipe in the one training
  loop, ``defwam.train.loop``; ``defwam train --method ...``); :mod:`defwam.baselines.cli`: their training flags
- :mod:`defwam.baselines.compare`: ``compare`` (every method on the same held-out pairs and seeds)

The ablations DefWAM-grip and DefWAM-partial are DefWAM checkpoints (``defwam train --method defwam-grip``
/ ``defwam-partial``); every method loads through ``defwam.policy.factory.from_checkpoint``.

Importing this package registers GC-DP3 and SculptDiff in the method registry (``defwam.policy.methods``, which
imports this package the first time a method is looked up) and imports nothing heavy.
"""

from defwam.policy.methods import Method, register_method

_DIFFUSION = dict(predicts_scene=False, config="defwam.baselines.policy:DiffusionPolicyConfig",
                  policy="defwam.baselines.policy:DiffusionPolicy", loader="defwam.baselines.checkpoint:load_baseline_checkpoint",
                  execute_steps=8, trainer="defwam.baselines.train:run_cli",
                  train_arguments="defwam.baselines.cli:add_train_arguments", training="defwam.baselines.train:TRAINING")

register_method(Method("gc-dp3", "GC-DP3", **_DIFFUSION,
                       description="goal-conditioned 3D Diffusion Policy (DP3 point encoders)"))
register_method(Method("sculptdiff", "SculptDiff", **_DIFFUSION,
                       description="PointBERT-encoder goal-conditioned diffusion policy"))
