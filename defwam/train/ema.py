"""Exponential moving averages of a model's weights, behind one interface the training loop drives:
``update(step)`` after every optimisation step (``step`` 0-based) and ``decay`` (the last decay used).

- :class:`WeightEMA` (DefWAM, ``TrainConfig.ema_decay``): a float copy of every state tensor, updated by one fused
  ``torch._foreach_lerp_`` over the float32 ones; decay_t = min(decay, (1 + t) / (10 + t)) (bias-corrected
  warm-up, as timm's ModelEmaV2). Saved as its own complete checkpoint (``checkpoint_ema``): :meth:`applied`
  swaps it into the model for the write.
- :class:`ModuleEMA` (the diffusion baselines, DP3's recipe): a deep copy of the module whose parameters follow
  decay_t = min(max_decay, 1 - (1 + t) ** -power) and whose buffers are copied; the copy is the inference model.

The two keep their own arithmetic (a lerp and a multiply-add round differently), so each method's averages are
what they were.
"""

from __future__ import annotations

import contextlib
import copy

import torch

__all__ = ["WeightEMA", "ModuleEMA"]


class WeightEMA:
    """DefWAM's average: ``state`` {name: float tensor} of ``model``'s state dict (on the model's device).

    model: the trained module (its float32 state tensors are the sources, updated in place by the optimizer);
    max_decay: ``TrainConfig.ema_decay``; saved: a state dict to resume the average from (``checkpoint_ema``).
    """

    def __init__(self, model, max_decay: float, saved: dict | None = None):
        self.max_decay, self.decay = float(max_decay), 0.0
        self.state = {k: v.detach().clone().float() for k, v in model.state_dict().items()}
        if saved is not None:
            self.state = {k: saved[k].to(v.device).float() for k, v in self.state.items()}
        live = model.state_dict()
        keys = [k for k, v in live.items() if v.is_floating_point() and v.dtype == torch.float32]
        self._dst, self._src = [self.state[k] for k in keys], [live[k] for k in keys]

    def update(self, step: int) -> None:
        self.decay = min(self.max_decay, (1.0 + step) / (10.0 + step))
        with torch.no_grad():  # one fused lerp over every float tensor (the optimizer updates them in place)
            torch._foreach_lerp_(self._dst, self._src, 1.0 - self.decay)

    @contextlib.contextmanager
    def applied(self, model):
        """``model`` holds the averaged weights inside the block (cast to its dtypes), its own ones after."""
        live = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict({k: v.to(live[k].dtype) for k, v in self.state.items()})
        try:
            yield model
        finally:
            model.load_state_dict(live)


class ModuleEMA:
    """DP3's average: ``model`` is a frozen deep copy (eval mode) of the trained module, the inference weights.

    source: the trained module; power, max_decay: decay_t = min(max_decay, max(0, 1 - (1 + t) ** -power)).
    """

    def __init__(self, source, power: float = 0.75, max_decay: float = 0.9999):
        self.source = source
        self.model = copy.deepcopy(source).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.power, self.max_decay, self.decay = power, max_decay, 0.0

    def update(self, step: int) -> None:
        self.decay = d = min(self.max_decay, max(0.0, 1 - (1 + step) ** -self.power))
        with torch.no_grad():
            for pe, p in zip(self.model.parameters(), self.source.parameters()):
                pe.mul_(d).add_(p.detach(), alpha=1 - d)
            for be, b in zip(self.model.buffers(), self.source.buffers()):
                be.copy_(b)
