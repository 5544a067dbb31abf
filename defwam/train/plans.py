"""Training plans: how a method trains from plain recipe dicts (a campaign's ``model`` / ``train`` fields), so a
caller that holds only JSON (``defwam.campaign``) trains every method through the one loop without knowing it.

A plan is the object a method names as ``Method.training`` in the registry (``defwam.policy.methods``):

- ``defaults``: campaign fields whose defaults the method changes (the baselines: DP3's lr, 8 executed steps);
- ``model_config(method, fields) -> config``: the model config of the recipe ``fields`` (validated), the method's
  ``train_flags`` applied (DefWAM-grip: ``robot_only_loss``);
- ``horizon(model_cfg) -> int``: the H its training samples need (``PlayDataset(horizon=)``);
- ``train_config(model_cfg, *, steps, batch_size, lr, warmup_steps, min_lr_ratio, seed, device, augment, ema_decay,
  extra) -> config``: the run's train config (no validation set, checkpoints only when the caller stops it;
  ``extra``: more fields of that config);
- ``fit(train_cfg, dataset, out_dir, *, resume, stop_check, data_config, task) -> (model, summary)``: train
  (``resume``: continue ``out_dir/checkpoint_last`` exactly; ``stop_check``: see :func:`defwam.train.loop.fit`).

:data:`DEFWAM` serves DefWAM and its ablations; ``defwam.baselines.train.TRAINING`` the diffusion baselines. This
module imports no torch (``defwam campaign status`` stays fast); ``fit`` imports the loop.
"""

from __future__ import annotations

from defwam.model.config import DefWAMConfig

from .config import TrainConfig

__all__ = ["DefWAMTraining", "DEFWAM", "check_extra", "CAMPAIGN_FIELDS"]

#: Train-config fields the caller of ``train_config`` sets itself (not in ``extra``).
CAMPAIGN_FIELDS = ("model", "steps", "batch_size", "lr", "warmup_steps", "min_lr_ratio", "seed", "device", "augment",
                   "ema_decay", "val_every", "ckpt_every", "log_every", "progress", "tensorboard", "amp")


def check_extra(cls, extra: dict | None) -> dict:
    """``extra`` as a dict of ``cls``'s fields that the caller does not set (ValueError naming the others)."""
    extra = dict(extra or {})
    fields = set(cls.__dataclass_fields__)
    bad = sorted(k for k in extra if k not in fields or k in CAMPAIGN_FIELDS)
    if bad:
        raise ValueError(f"train: fields {bad} are not {cls.__name__} fields the campaign leaves open")
    return extra


class DefWAMTraining:
    """DefWAM's plan. ``MODEL_BASE``: the recipe's defaults under the campaign's ``model`` fields (``bench/learn.py``'s:
    tiny, H = 8, the wta head with 6 modes, step-scaled flow, global context, Fourier and contact features)."""

    defaults: dict = {}
    MODEL_BASE = dict(preset="tiny", horizon=8, head="wta", num_modes=6, step_scaled_flow=True, global_context=True,
                      robot_relative_weight=4.0, coord_fourier=6, contact_features=True)

    def model_config(self, method, fields: dict) -> DefWAMConfig:
        flags = {f: True for f in method.train_flags if f in DefWAMConfig.__dataclass_fields__}
        return DefWAMConfig.from_dict({**self.MODEL_BASE, **fields, **flags})

    def horizon(self, model_cfg: DefWAMConfig) -> int:
        return int(model_cfg.horizon)

    def train_config(self, model_cfg, *, steps, batch_size, lr, warmup_steps, min_lr_ratio, seed, device, augment,
                     ema_decay, extra=None) -> TrainConfig:
        return TrainConfig(model=model_cfg, steps=steps, batch_size=batch_size, lr=lr, warmup_steps=warmup_steps,
                           min_lr_ratio=min_lr_ratio, val_every=0, ckpt_every=0, log_every=50, seed=seed,
                           augment=augment, tensorboard=False, progress=False, device=device,
                           amp=device.startswith("cuda"), ema_decay=ema_decay, **check_extra(TrainConfig, extra))

    def fit(self, train_cfg, dataset, out_dir, *, resume, stop_check=None, data_config=None, task=None):
        from .defwam import train  # lazy: the loop and torch, only when training (`campaign status` stays torch-free)

        return train(train_cfg, dataset, None, out_dir, resume=resume, stop_check=stop_check, data_config=data_config)


DEFWAM = DefWAMTraining()
"""The plan of ``defwam``, ``defwam-grip`` and ``defwam-partial`` (``Method.training``)."""
