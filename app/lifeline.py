"""Child processes that die with the server (issue 29, item 3: ``kill -9`` of ``defwam serve`` left its body-parser
process and multiprocessing's resource tracker running).

:func:`tied_process_pool` is a ``spawn`` :class:`~concurrent.futures.ProcessPoolExecutor` whose workers run
:func:`tie_to_parent` first:

- Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills the worker the moment its parent dies, even while
  the worker is deep in C code (a 16 MiB ``json.loads``). The kernel ties this signal to the parent *thread*
  that started the worker, not to the process, so it is only set when the worker was started from the
  server's main thread (which lives as long as the process); the pool records that when it pickles the
  worker's arguments, which happens in the starting thread.
- a watchdog thread in the worker that exits it (``os._exit``) as soon as ``os.getppid()`` is no longer the
  server (every :data:`POLL_S` seconds; the fallback for workers started from other threads, or where prctl
  is missing).
- a check right after both are set, for a server that died while the worker was still starting.

The resource tracker needs nothing of its own: it exits when the last holder of its pipe (the server and the
workers it passed the pipe to) is gone.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

POLL_S = 0.2
"""Seconds between the watchdog's ``getppid`` checks."""

PR_SET_PDEATHSIG = 1


def set_parent_death_signal(sig: int = signal.SIGKILL) -> bool:
    """``prctl(PR_SET_PDEATHSIG, sig)`` for the calling process; False where that is not available (not Linux)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def parent_death_signal() -> int:
    """The calling process's parent-death signal (0: none, or not Linux)."""
    if not sys.platform.startswith("linux"):
        return 0
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    out = ctypes.c_int(0)
    if libc.prctl(2, ctypes.byref(out), 0, 0, 0) != 0:  # PR_GET_PDEATHSIG
        return 0
    return out.value


def _watch(parent_pid: int, poll_s: float) -> None:
    import time

    while True:
        if os.getppid() != parent_pid:
            os._exit(1)
        time.sleep(poll_s)


def tie_to_parent(parent_pid: int, from_main_thread: bool = True, poll_s: float = POLL_S) -> None:
    """Process initializer: end this process when ``parent_pid`` (its parent) dies (see the module docstring).

    ``from_main_thread``: the parent started this process from its main thread (only then is the parent-death
    signal set; from another thread the kernel would send it when that thread ends)."""
    if from_main_thread:
        set_parent_death_signal(signal.SIGKILL)
    threading.Thread(target=_watch, args=(parent_pid, poll_s), daemon=True, name="defwam-lifeline").start()
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)


class _StartedFromMainThread:
    """Pickles to whether the pickling thread is the main thread: a process pool pickles its initializer's
    arguments in the thread that starts each worker, so the worker learns which kind of thread started it."""

    def __reduce__(self):
        return bool, (threading.current_thread() is threading.main_thread(),)


def tied_process_pool(max_workers: int = 1, **kw):
    """A ``spawn`` ProcessPoolExecutor whose workers end with this process (:func:`tie_to_parent`); ``kw``
    goes to the executor (an ``initializer`` of its own is not supported)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    if "initializer" in kw:
        raise TypeError("tied_process_pool sets the initializer itself")
    return ProcessPoolExecutor(max_workers=max_workers, mp_context=kw.pop("mp_context", multiprocessing.get_context("spawn")),
                               initializer=tie_to_parent, initargs=(os.getpid(), _StartedFromMainThread()), **kw)


__all__ = ["tied_process_pool", "tie_to_parent", "set_parent_death_signal", "parent_death_signal", "POLL_S"]
