"""``defwam serve``: the inspector (viser UI) beside the FastAPI service (uvicorn), loopback by default.

Imports only argparse at top level; the app is imported lazily in ``run`` (``defwam`` never imports ``app``
otherwise).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="bind address for both servers (default: loopback)")
    p.add_argument("--port", type=int, default=8080, help="viser UI port (a busy port moves to the next free one)")
    p.add_argument("--api-port", type=int, default=8000, help="FastAPI port (docs at /docs)")
    p.add_argument("--checkpoint-dir", default="static/checkpoints", help="directory of checkpoints (newest per task is the default)")
    p.add_argument("--sessions", default="sessions", help="session store directory")
    p.add_argument("--workers", type=int, default=1, help="rollout worker threads")
    p.add_argument("--device", default="cpu", help="torch / warp device for rollouts (cpu, cuda)")
    p.add_argument("--torch-threads", type=int, default=None, help="torch intra-op threads for rollouts")
    p.add_argument("--render-port", type=int, default=None,
                   help="port of the private viser server the headless screenshot browser watches (default: --port + 10)")
    p.add_argument("--no-screenshots", action="store_true", help="do not start headless chromium (POST /api/screenshots -> 503)")
    p.add_argument("--open-session", default=None, help="session id opened in new browser tabs (default: the first demo)")


def run(args: argparse.Namespace) -> int:
    import logging
    import sys
    import threading

    for name, v in (("--port", args.port), ("--api-port", args.api_port)):
        if not (1 <= v <= 65535):
            raise ValueError(f"{name} must be in 1..65535, got {v}")
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")

    import uvicorn
    import viser

    from app.api import create_app
    from app.service import Service
    from app.ui import InspectorUI

    service = Service(args.sessions, args.checkpoint_dir, workers=args.workers, device=args.device,
                      torch_threads=args.torch_threads)
    server = viser.ViserServer(host=args.host, port=args.port, label="defwam inspector", verbose=False)
    InspectorUI(server, service, default_session=args.open_session)
    ui_port = server.get_port()
    renderer = None
    if not args.no_screenshots:
        from app.screenshot import HeadlessRenderer

        renderer = HeadlessRenderer(service, host="127.0.0.1", port=args.render_port or ui_port + 10)
        service.set_renderer(renderer)

        def warm():
            try:
                renderer.start(wait=True)
            except Exception as exc:  # screenshots unavailable; the rest keeps running
                print(f"defwam serve: screenshots disabled: {exc}", file=sys.stderr)
                service.set_renderer(None)

        threading.Thread(target=warm, daemon=True).start()
    cks = service.checkpoints()
    print(f"defwam inspector UI:  http://{args.host}:{ui_port}/", flush=True)
    print(f"defwam REST API:      http://{args.host}:{args.api_port}/docs", flush=True)
    print(f"sessions: {service.store.root} ({len(service.list_sessions())}) · checkpoints: {args.checkpoint_dir} ({len(cks)})",
          flush=True)
    if not cks:
        print("note: no checkpoint found; rollouts and previews need one (defwam train ... --out static/checkpoints/<name>)",
              file=sys.stderr)
    logging.getLogger("uvicorn.access").setLevel(logging.WARNING)
    try:
        uvicorn.run(create_app(service), host=args.host, port=args.api_port, log_level="warning")
    finally:
        service.shutdown()
        if renderer is not None:
            renderer.stop()
        server.stop()
    return 0
