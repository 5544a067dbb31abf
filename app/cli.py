"""``defwam serve``: the inspector (viser UI) beside the FastAPI service (uvicorn), loopback by default.

Safe by default: both servers bind 127.0.0.1; every request's ``Host`` (and, for state-changing requests and
websockets, ``Origin``: this server's own origins, plus ``--allow-origin``) must name this server
(:mod:`app.guard`); JSON bodies must be ``application/json``; binding beyond loopback needs an access token
(``--token`` or ``DEFWAM_TOKEN``, never printed; one is generated and printed once when neither is given); the
private render server takes a token of its own; request heads and pauses in bodies have a read timeout. Bounded: request
bodies are capped, the job queue and job history are bounded, sessions have a quota, rollouts use one torch
thread per worker unless told otherwise. Jobs are kept on disk: SIGTERM / Ctrl-C stops cleanly (running jobs
save their rollout loop state and are re-queued, the headless browser and its profile folder are removed), and
the next start resumes queued jobs; a running rollout saves its loop state every few steps, so a job that was
running when a server died (kill -9) is continued from there, or run again from step 0 with the same seed when
that state is unusable (the job says which: ``resumed_from_step`` / ``rerun_after_restart``, ``restarts``).

The entry point lives in the app (the only package that knows both servers); the ``defwam`` command
reaches it by module name (``defwam.cli.COMMANDS["serve"] = "app.cli"``), so ``defwam serve`` and
``python -m app.cli`` are the same command and ``defwam/`` never imports ``app/``. Imports only argparse at
top level (``defwam --help`` stays fast); the servers are imported in ``run``.
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1",
                   help="bind address for both servers (default: loopback; anything else requires a token)")
    p.add_argument("--port", type=int, default=8080, help="viser UI port (a busy port moves to the next free one)")
    p.add_argument("--api-port", type=int, default=8000, help="FastAPI port (docs at /docs); a busy port is an error")
    p.add_argument("--token", default=None,
                   help="access token for REST and UI (default: $DEFWAM_TOKEN; generated and printed when binding "
                        "beyond loopback without one)")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="extra host name accepted in Host / Origin headers (repeatable; '*' accepts any)")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="extra web origin (scheme://host[:port], e.g. https://inspector.lab behind a TLS proxy) whose "
                        "pages may send state-changing requests and open the UI websocket (repeatable; by default "
                        "only this server's own origins: its host names on its UI and API ports)")
    p.add_argument("--read-timeout", type=float, default=20.0, metavar="S",
                   help="seconds a client may take to send a request head, or pause inside a body (408 / closed "
                        "beyond; default 20)")
    p.add_argument("--checkpoint-dir", default="static/checkpoints", help="directory of checkpoints (newest per task is the default)")
    p.add_argument("--sessions", default="sessions", help="session store directory (jobs are kept in its .jobs/)")
    p.add_argument("--workers", type=int, default=1, help="rollout worker threads")
    p.add_argument("--device", default="cpu", help="torch / warp device for rollouts (cpu, cuda)")
    p.add_argument("--torch-threads", type=int, default=1,
                   help="torch intra-op threads per rollout worker (default 1; 0: torch's default)")
    p.add_argument("--max-body-mb", type=float, default=16.0, help="cap on JSON request bodies, MiB (413 beyond)")
    p.add_argument("--max-upload-mb", type=float, default=64.0, help="cap on goal file uploads, MiB (413 beyond)")
    p.add_argument("--max-queued-jobs", type=int, default=256, help="jobs queued or running at once (429 beyond)")
    p.add_argument("--job-history", type=int, default=500, help="finished jobs kept (older ones are dropped)")
    p.add_argument("--max-sessions", type=int, default=1000, help="session quota (409 beyond)")
    p.add_argument("--max-rollouts-per-session", type=int, default=1000, help="rollouts per session (409 beyond)")
    p.add_argument("--session-quota-mb", type=float, default=500.0, metavar="MB",
                   help="disk quota of one session's rollout records + screenshots, MiB (default 500)")
    p.add_argument("--total-quota-mb", type=float, default=5120.0, metavar="MB",
                   help="disk quota of all sessions' rollout records + screenshots, MiB (default 5120)")
    p.add_argument("--quota-full", choices=("evict", "refuse"), default="evict",
                   help="over a quota: evict the oldest records of non-demo sessions (default), or refuse (507); "
                        "507 too when eviction cannot make room")
    p.add_argument("--parsers", type=int, default=2, help="parser processes for large bodies and uploads (default 2)")
    p.add_argument("--parse-timeout", type=float, default=10.0, metavar="S",
                   help="deadline of one body in a parser process, seconds; the process is then killed and "
                        "replaced and the request answered 503 (default 10)")
    p.add_argument("--no-resume-jobs", action="store_true",
                   help="mark jobs still queued or running from the last run as failed instead of continuing them")
    p.add_argument("--render-port", type=int, default=None,
                   help="port of the private viser server the headless screenshot browser watches (default: --port + 10)")
    p.add_argument("--no-screenshots", action="store_true", help="do not start headless chromium (POST /api/screenshots -> 503)")
    p.add_argument("--open-session", default=None, help="session id opened in new browser tabs (default: the first demo)")


def _check_args(args: argparse.Namespace) -> None:
    for name, v in (("--port", args.port), ("--api-port", args.api_port)):
        if not (1 <= v <= 65535):
            raise ValueError(f"{name} must be in 1..65535, got {v}")
    if args.render_port is not None and not (1 <= args.render_port <= 65535):
        raise ValueError(f"--render-port must be in 1..65535, got {args.render_port}")
    for name in ("workers", "max_queued_jobs", "max_sessions", "max_rollouts_per_session", "parsers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.job_history < 0:
        raise ValueError(f"--job-history must be >= 0, got {args.job_history}")
    if args.torch_threads < 0:
        raise ValueError(f"--torch-threads must be >= 0, got {args.torch_threads}")
    for name in ("max_body_mb", "max_upload_mb"):
        v = getattr(args, name)
        if not (v > 0 and v <= 4096):
            raise ValueError(f"--{name.replace('_', '-')} must be in (0, 4096] MiB, got {v}")
    for name in ("session_quota_mb", "total_quota_mb"):
        v = getattr(args, name)
        if not (v > 0 and v <= 2**24):
            raise ValueError(f"--{name.replace('_', '-')} must be in (0, {2**24}] MiB, got {v}")
    if not (0 < args.parse_timeout <= 600):
        raise ValueError(f"--parse-timeout must be in (0, 600] seconds, got {args.parse_timeout}")
    if args.token is not None and len(args.token) < 8:
        raise ValueError("--token must be at least 8 characters")
    if not (0 < args.read_timeout <= 3600):
        raise ValueError(f"--read-timeout must be in (0, 3600] seconds, got {args.read_timeout}")
    from app.guard import normalize_origin

    for o in args.allow_origin:
        if normalize_origin(o) is None:
            raise ValueError(f"--allow-origin {o!r} is not an origin (expected scheme://host[:port], e.g. https://inspector.lab)")


def bind_socket(host: str, port: int):
    """A listening TCP socket on (host, port); raises OSError (e.g. address in use) before anything is printed."""
    import socket

    family, stype, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    s = socket.socket(family, stype, proto)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if family == socket.AF_INET6:
            s.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
        s.bind(addr)
        s.listen(2048)
    except BaseException:
        s.close()
        raise
    s.set_inheritable(True)
    return s


def _url(host: str, port: int, path: str = "/") -> str:
    if host in ("0.0.0.0", "::", ""):  # a wildcard bind: name this machine (an allowed Host)
        import socket

        host = socket.gethostname()
    h = f"[{host}]" if ":" in host else host
    return f"http://{h}:{port}{path}"


def banner(host: str, ui_port: int, api_port: int, token: str | None, generated: bool) -> list[str]:
    """The start-up lines naming both servers and the token: a generated token appears exactly once, a token the
    user gave (``--token`` / ``$DEFWAM_TOKEN``) never (it is theirs already, and logs are shared)."""
    out = [f"defwam inspector UI:  {_url(host, ui_port, '/')}", f"defwam REST API:      {_url(host, api_port, '/docs')}"]
    use = "REST: 'Authorization: Bearer <token>'; browser: open a URL above once with ?token=<token>"
    if token and generated:
        out.append(f"access token (generated; set --token or DEFWAM_TOKEN to choose it): {token}  ({use})")
    elif token:
        out.append(f"access token: the one given with --token / DEFWAM_TOKEN (not shown)  ({use})")
    return out


def private_tmpdir():
    """A temp folder of this server (``defwam-serve-<random>`` with a ``pid`` file) made the process's TMPDIR, so
    the headless browser's profile and Chromium's own temp files land inside and are removed with it on exit.
    Folders left by servers that were killed (their pid is gone) are removed first."""
    import os
    import shutil
    import tempfile

    base = tempfile.gettempdir()
    for d in os.listdir(base):
        if not d.startswith("defwam-serve-"):
            continue
        p = os.path.join(base, d)
        try:
            pid = int(open(os.path.join(p, "pid")).read().strip())
            os.kill(pid, 0)  # alive: leave it
        except ProcessLookupError:
            shutil.rmtree(p, ignore_errors=True)
        except (OSError, ValueError):
            pass
    d = tempfile.mkdtemp(prefix="defwam-serve-", dir=base)
    with open(os.path.join(d, "pid"), "w") as f:
        f.write(str(os.getpid()))
    os.environ["TMPDIR"] = d
    tempfile.tempdir = d
    return d


def run(args: argparse.Namespace) -> int:
    import logging
    import os
    import signal
    import threading
    from pathlib import Path

    _check_args(args)
    from app.guard import Guard, guard_viser, is_loopback, timed_h11_protocol

    try:
        api_sock = bind_socket(args.host, args.api_port)
    except OSError as exc:
        print(f"defwam serve: cannot bind the REST API to {args.host}:{args.api_port}: {exc.strerror or exc}"
              " (is another server running? choose --api-port)", file=sys.stderr)
        return 2

    stop: list[int] = []

    def on_signal(sig, _frame):  # recorded; uvicorn's own handler (installed while it serves) stops the server
        stop.append(sig)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    import shutil
    import tempfile

    old_tmp = os.environ.get("TMPDIR"), tempfile.tempdir
    tmp = private_tmpdir()

    token = args.token or os.environ.get("DEFWAM_TOKEN") or None
    generated = False
    if token is None and not is_loopback(args.host):
        token, generated = Guard.new_token(), True
    guard = Guard(args.host, token=token, allow_hosts=args.allow_host, allow_origins=args.allow_origin,
                  ports=[args.api_port])  # + the UI's port once it is bound

    import uvicorn
    import viser

    from app.api import create_app
    from app.service import Service
    from app.ui import InspectorUI

    service = server = renderer = None
    try:
        service = Service(args.sessions, args.checkpoint_dir, workers=args.workers, device=args.device,
                          torch_threads=args.torch_threads or None, max_pending_jobs=args.max_queued_jobs,
                          job_history=args.job_history, max_sessions=args.max_sessions,
                          max_rollouts_per_session=args.max_rollouts_per_session, resume_jobs=not args.no_resume_jobs,
                          session_quota_bytes=max(1, int(args.session_quota_mb * 2**20)),
                          total_quota_bytes=max(1, int(args.total_quota_mb * 2**20)),
                          quota_evict=args.quota_full == "evict")
        with guard_viser(guard):
            server = viser.ViserServer(host=args.host, port=args.port, label="defwam inspector", verbose=False)
        InspectorUI(server, service, default_session=args.open_session)
        ui_port = server.get_port()
        guard.add_port(ui_port)
        if not args.no_screenshots:
            from app.screenshot import HeadlessRenderer

            # private, loopback: only the headless browser talks to it, with a token of its own (any local
            # process can reach 127.0.0.1, so it is never open, token mode or not)
            rguard = Guard("127.0.0.1", token=Guard.new_token())
            with guard_viser(rguard):
                renderer = HeadlessRenderer(service, host="127.0.0.1", port=args.render_port or ui_port + 10,
                                            token=rguard.token)
            rguard.add_port(renderer.port)
            service.set_renderer(renderer)

            def warm():
                try:
                    renderer.start(wait=True)
                except Exception as exc:  # screenshots unavailable; the rest keeps running
                    print(f"defwam serve: screenshots disabled: {exc}", file=sys.stderr)
                    service.set_renderer(None)

            threading.Thread(target=warm, daemon=True).start()
        cks = service.checkpoints()
        for line in banner(args.host, ui_port, args.api_port, token, generated):
            print(line, flush=True)
        r = service.restored
        print(f"sessions: {Path(args.sessions).resolve()} ({service.health()['sessions']}) · checkpoints: {args.checkpoint_dir} ({len(cks)})"
              + (f" · jobs from the last run: {r['resumed']} resumed, {r['failed']} failed (interrupted)"
                 if r["resumed"] or r["failed"] else ""), flush=True)
        if not cks:
            print("note: no checkpoint found; rollouts and previews need one (defwam train ... --out static/checkpoints/<name>)",
                  file=sys.stderr)
        logging.getLogger("uvicorn.access").setLevel(logging.WARNING)
        app = create_app(service, guard=guard, max_body_bytes=int(args.max_body_mb * 2**20),
                         max_upload_bytes=int(args.max_upload_mb * 2**20), read_timeout=args.read_timeout,
                         parsers=args.parsers, parse_timeout=args.parse_timeout)
        # read timeouts: the request head (timed_h11_protocol), pauses in a body (the app's 408), idle keep-alive
        userver = uvicorn.Server(uvicorn.Config(app, host=args.host, port=args.api_port, log_level="warning",
                                                http=timed_h11_protocol(args.read_timeout), timeout_keep_alive=5,
                                                timeout_graceful_shutdown=5))
        if not stop:
            userver.run(sockets=[api_sock])
    finally:
        # runs on SIGTERM / SIGINT too: uvicorn re-raises the signal into on_signal, which only records it
        if service is not None:
            service.shutdown(timeout=10.0)
        if renderer is not None:
            renderer.stop()
        if server is not None:
            server.stop()
        api_sock.close()
        shutil.rmtree(tmp, ignore_errors=True)
        if old_tmp[0] is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = old_tmp[0]
        tempfile.tempdir = old_tmp[1]
        for s, h in old.items():
            signal.signal(s, h)
    if stop:
        print(f"defwam serve: stopped ({signal.Signals(stop[0]).name})", flush=True)
        # everything is shut down and on disk; skip the interpreter's module teardown (torch / warp take ~3 s)
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m app.cli [flags]``: the same as ``defwam serve [flags]``."""
    from defwam.cli import main as defwam_main

    return defwam_main(["serve", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
