"""A pool of parser processes with a deadline per request (issue 29, item 2: one hostile body stalled everyone).

:class:`ParserPool` runs a pure, picklable function (``app.schemas.parse_json_body``, ``app.schemas.parse_upload``)
in one of ``workers`` ``spawn`` processes, each tied to the server's life (:func:`app.lifeline.tie_to_parent`:
the parent-death signal when started from the main thread, the ``getppid`` watchdog always). Each request gets
a deadline (``timeout`` seconds of wall time, counted from when it was submitted, waiting for a free worker
included) and, as a backstop, a CPU-time limit in the worker (``RLIMIT_CPU``, ``cpu_limit`` seconds per
request). A worker that misses the deadline is killed (SIGKILL) and replaced, and its request gets
:class:`ParseTimeout`; one that cannot be had in time gives :class:`ParserBusy`; the API answers both with 503
and ``Retry-After``. Other requests keep their own workers, so one body holds at most one worker for at most
``timeout`` seconds.

Workers are started lazily (up to ``workers``) and replaced at once when killed; a worker that dies before it
ever answered means processes cannot be started here (e.g. a ``__main__`` that cannot be re-imported) and
:attr:`ParserPool.available` turns False (the caller then parses in threads, as before the pool).
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import threading
import time

from app.lifeline import tie_to_parent

DEFAULT_WORKERS = 2
"""Parser processes (each ~50 MB)."""
DEFAULT_TIMEOUT_S = 10.0
"""Wall-clock deadline of one request (200,000 points parse in ~0.02 s from binary PLY or .npy, ~2.4 s from ASCII
PLY through plyfile, on a loaded 2-core machine; BENCHMARKS.md)."""


class ParserError(Exception):
    """The pool could not parse a request (maps to HTTP 503); ``retry_after`` in seconds."""

    retry_after = 5.0


class ParseTimeout(ParserError):
    """The request's worker missed its deadline (or its CPU limit) and was killed."""


class ParserBusy(ParserError):
    """No parser process became free before the request's deadline."""


class ParserUnavailable(ParserError):
    """Parser processes cannot be started here (the caller falls back to threads)."""


def _worker_main(conn, parent_pid: int, from_main_thread: bool) -> None:
    """A parser process: tie to the parent, say ready, then answer ``(fn, args, cpu_limit)`` messages with
    ``("ok", fn(*args))`` or ``("exc", text)`` until the pipe closes."""
    tie_to_parent(parent_pid, from_main_thread)
    try:
        import resource

        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))  # SIGXCPU's default action would dump core
        rl = resource
    except (ImportError, ValueError, OSError):
        rl = None
    conn.send(("ready", os.getpid()))
    while True:
        try:
            fn, args, cpu_limit = conn.recv()
        except (EOFError, OSError):
            os._exit(0)
        if rl is not None and cpu_limit:  # the soft limit: SIGXCPU kills this process after cpu_limit more seconds
            used = time.process_time()
            hard = rl.getrlimit(rl.RLIMIT_CPU)[1]
            soft = int(math.ceil(used + cpu_limit))
            if hard != rl.RLIM_INFINITY:
                soft = min(soft, hard)
            try:
                rl.setrlimit(rl.RLIMIT_CPU, (soft, hard))
            except (ValueError, OSError):
                pass
        try:
            out = ("ok", fn(*args))
        except BaseException as exc:  # noqa: BLE001 - reported to the server, never kills the worker
            out = ("exc", f"{type(exc).__name__}: {exc}"[:500])
        try:
            conn.send(out)
        except (BrokenPipeError, OSError):
            os._exit(0)


class _Worker:
    def __init__(self, ctx) -> None:
        parent, child = ctx.Pipe(duplex=True)
        from_main = threading.current_thread() is threading.main_thread()
        self.proc = ctx.Process(target=_worker_main, args=(child, os.getpid(), from_main),
                                name="defwam-parser", daemon=True)
        self.proc.start()
        child.close()
        self.conn = parent
        self.ready = False  # answered its "ready" message
        self.served = 0

    def kill(self) -> None:
        try:
            if self.proc.is_alive():
                os.kill(self.proc.pid, signal.SIGKILL)
        except (OSError, ValueError, AttributeError):
            pass
        try:
            self.proc.join(5.0)
        except (OSError, ValueError, AssertionError):
            pass
        try:
            self.conn.close()
        except OSError:
            pass


class _Dead(Exception):
    """The worker's pipe broke (it died: a CPU-limit kill, a crash)."""


class _Late(Exception):
    """The deadline passed before the worker answered."""


class ParserPool:
    """Parser processes with a per-request deadline (see the module docstring); safe to use from any event
    loop and thread."""

    def __init__(self, workers: int = DEFAULT_WORKERS, timeout: float = DEFAULT_TIMEOUT_S,
                 cpu_limit: float | None = None) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if not (timeout > 0):
            raise ValueError(f"timeout must be > 0, got {timeout}")
        self.size, self.timeout = int(workers), float(timeout)
        self.cpu_limit = float(cpu_limit) if cpu_limit else None
        """CPU seconds per request in the worker (None: the request's wall-clock limit; rounded up to whole
        seconds beyond what the worker used before, so a request gets at least this much)."""
        self._lock = threading.Lock()
        self._idle: list[_Worker] = []
        self._all: list[_Worker] = []
        self._free = threading.Semaphore(self.size)  # one per worker slot
        self._closed = False
        self.available = True
        self.stats = {"ok": 0, "killed": 0, "busy": 0, "replaced": 0}

    # ------------------------------------------------------------------ workers
    def _ctx(self):
        import multiprocessing

        return multiprocessing.get_context("spawn")

    def _new_worker(self) -> _Worker:
        if self._closed:
            raise ParserUnavailable("the parser pool is shut down")
        w = _Worker(self._ctx())
        with self._lock:
            self._all.append(w)
        return w

    def _take(self) -> _Worker | None:
        """An idle worker, or None when a new one should be started in this slot."""
        with self._lock:
            if self._closed:
                raise ParserUnavailable("the parser pool is shut down")
            return self._idle.pop() if self._idle else None

    def _give_back(self, w: _Worker | None) -> None:
        with self._lock:
            if w is not None and not self._closed:
                self._idle.append(w)
        self._free.release()

    def _drop(self, w: _Worker) -> None:
        w.kill()
        with self._lock:
            if w in self._all:
                self._all.remove(w)

    def pids(self) -> list[int]:
        """Process ids of the live workers."""
        with self._lock:
            return [w.proc.pid for w in self._all if w.proc.pid is not None]

    # ------------------------------------------------------------------ one request
    @staticmethod
    def _roundtrip(w: _Worker, fn, args, cpu_limit: float, deadline: float):
        """Send ``(fn, args)`` to ``w`` and wait for the answer until ``deadline`` (time.monotonic); runs in a
        thread. Raises :class:`_Dead` / :class:`_Late`."""
        try:
            if not w.ready:
                if not w.conn.poll(max(0.0, deadline - time.monotonic())):
                    raise _Late()
                msg = w.conn.recv()
                if not (isinstance(msg, tuple) and msg and msg[0] == "ready"):
                    raise _Dead()
                w.ready = True
            w.conn.send((fn, args, cpu_limit))
            if not w.conn.poll(max(0.0, deadline - time.monotonic())):
                raise _Late()
            return w.conn.recv()
        except (EOFError, OSError, BrokenPipeError):
            raise _Dead() from None

    async def run(self, fn, *args, timeout: float | None = None):
        """``fn(*args)`` in a parser process within ``timeout`` (default: the pool's) seconds. Returns its
        value; raises :class:`ParseTimeout` (worker killed and replaced), :class:`ParserBusy`,
        :class:`ParserUnavailable`, or RuntimeError with the worker's exception text."""
        from starlette.concurrency import run_in_threadpool

        limit = self.timeout if timeout is None else float(timeout)
        cpu = self.cpu_limit or limit
        deadline = time.monotonic() + limit
        if not self.available:
            raise ParserUnavailable("parser processes cannot be started here")
        got = self._free.acquire(blocking=False)
        while not got and time.monotonic() < deadline:  # polled: a waiting request holds no thread
            await asyncio.sleep(0.005)
            got = self._free.acquire(blocking=False)
        if not got:
            self.stats["busy"] += 1
            raise ParserBusy(f"all {self.size} parser processes stayed busy for {limit:g} s; retry later")
        w = None
        try:
            w = self._take()
            if w is None:
                w = self._new_worker()  # on the calling (event loop) thread: the main thread under `defwam serve`
            try:
                out = await run_in_threadpool(self._roundtrip, w, fn, args, cpu, deadline)
            except (_Late, _Dead) as exc:
                was_ready = w.ready
                self._drop(w)
                w = None
                if isinstance(exc, _Dead) and not was_ready:
                    self.available = False  # it died while starting: no processes here
                    raise ParserUnavailable("the parser process died while starting") from None
                self.stats["killed"] += 1
                try:  # the slot's replacement, started now so that the next request finds it booted
                    w = self._new_worker()
                    self.stats["replaced"] += 1
                except Exception:  # noqa: BLE001 - the next request starts one
                    w = None
                why = (f"its CPU limit ({cpu:g} s; or the parser process crashed)" if isinstance(exc, _Dead)
                       else f"the deadline ({limit:g} s)")
                raise ParseTimeout(f"parsing this request was stopped at {why}: the body is too "
                                   f"costly to parse; send a smaller or simpler one") from None
            w.served += 1
            status, value = out
            if status == "exc":
                raise RuntimeError(value)
            self.stats["ok"] += 1
            return value
        finally:
            self._give_back(w)

    def shutdown(self) -> None:
        """Kill every worker (they hold no state worth waiting for)."""
        with self._lock:
            self._closed = True
            ws, self._all, self._idle = list(self._all), [], []
        for w in ws:
            w.kill()


def run_sync(pool: ParserPool, fn, *args):
    """:meth:`ParserPool.run` from synchronous code (tests, tools)."""
    return asyncio.run(pool.run(fn, *args))


__all__ = ["ParserPool", "ParserError", "ParseTimeout", "ParserBusy", "ParserUnavailable", "DEFAULT_WORKERS",
           "DEFAULT_TIMEOUT_S"]
