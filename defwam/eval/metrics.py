"""The shape metrics, re-exported: they live in :mod:`defwam.metrics` (a leaf module that policy, rollout and
eval all import)."""

from defwam.metrics import *  # noqa: F401,F403  (public path of the metrics before issue 15)
from defwam.metrics import __all__  # noqa: F401
