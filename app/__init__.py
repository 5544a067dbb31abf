"""The DefWAM inspector: one service layer (``app.service``) with two faces that never call each other:
the viser UI (``app.ui``: goal authoring, rollout launch, timeline and steering inspector) and the FastAPI
routes (``app.api``: sessions, batch rollouts, screenshots). ``defwam serve`` (``app/cli.py``)
starts both; ``python -m app.demo`` (re)generates the shipped demo sessions under ``sessions/``.
"""
