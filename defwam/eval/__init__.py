"""defwam.eval: shape metrics (``metrics.py``), the seeded evaluation harness (``harness.py``), plots
(``plots.py``) and the ``defwam eval`` command (``cli.py``). Submodules are imported explicitly."""
