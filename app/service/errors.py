"""The service's refusals: one exception per HTTP answer the faces give (the API maps them to status codes)."""

from __future__ import annotations


class ServiceError(ValueError):
    """A request the service refuses (bad input); the message says why (maps to HTTP 4xx)."""


class RendererUnavailable(ServiceError):
    """No headless screenshot renderer is running (maps to HTTP 503)."""


class NotInstalled(ServiceError):
    """The request needs an optional package this server lacks, e.g. rerun-sdk for ``.rrd`` recordings (HTTP 501);
    the message names the package and how to install it."""


class Cancelled(Exception):
    """Raised inside a rollout when its job was cancelled."""


class QueueFull(ServiceError):
    """The job queue is full (HTTP 429); ``retry_after`` estimates when there is room again (seconds)."""

    def __init__(self, msg: str, retry_after: float) -> None:
        super().__init__(msg)
        self.retry_after = retry_after


class Conflict(ServiceError):
    """The request clashes with the stored state: an existing id, a quota reached (HTTP 409)."""


class ReadOnly(Conflict):
    """A write to a demo session: demos stay as shipped for every user; fork one and edit the copy (HTTP 409)."""
