"""Schemathesis run (all checks) against a live ``defwam serve`` (issue 16 acceptance: 0 server errors).

    .venv/bin/python bench/api_fuzz.py [--schemathesis PATH] [--max-examples 100] [--screenshots]

schemathesis is in the test extra (``pip install -e .[test] -c constraints.txt``; the suite runs a small
in-process run, tests/test_api_schemathesis.py); this script drives its CLI against a live server, by default
the one on PATH (``.venv/bin/schemathesis`` when the venv is active), or another with ``--schemathesis``.

The server runs on free ports with a fresh session store and two random-init tiny checkpoints (rope and
granular), a job queue of 8 and (with ``--screenshots``) the headless renderer. Prints schemathesis' summary
lines; the last line is one JSON object: test cases generated, failures per check code, and
``server_errors`` (responses >= 500; must be 0).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:] = [q for q in sys.path if Path(q or ".").resolve() != Path(__file__).resolve().parent]  # bench/*.py shadow stdlib
sys.path.insert(0, str(ROOT))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    venv_cli = Path(sys.executable).with_name("schemathesis")
    p.add_argument("--schemathesis", default=str(venv_cli) if venv_cli.exists() else shutil.which("schemathesis") or "schemathesis")
    p.add_argument("--max-examples", type=int, default=100)
    p.add_argument("--screenshots", action="store_true", help="start the headless renderer (else screenshots answer 503)")
    args = p.parse_args()
    import httpx

    from app.testing import free_port, tiny_checkpoint

    tmp = Path(tempfile.mkdtemp(prefix="api-fuzz-"))
    ck = tmp / "ck"
    tiny_checkpoint(ck)
    tiny_checkpoint(ck, name="tiny-granular", task="granular")
    port = free_port()
    cmd = [sys.executable, "-m", "defwam.cli", "serve", "--port", str(free_port()), "--api-port", str(port),
           "--sessions", str(tmp / "sessions"), "--checkpoint-dir", str(ck), "--max-queued-jobs", "8"]
    cmd += ["--render-port", str(free_port())] if args.screenshots else ["--no-screenshots"]
    server = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        url = f"http://127.0.0.1:{port}"
        t0 = time.time()
        while True:
            try:
                if httpx.get(f"{url}/api/health").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if server.poll() is not None or time.time() - t0 > 120:
                raise RuntimeError("defwam serve did not come up")
            time.sleep(0.3)
        t0 = time.time()
        run = subprocess.run([args.schemathesis, "run", f"{url}/openapi.json", "--checks", "all", "--max-examples",
                              str(args.max_examples), "--request-timeout", "60", "--max-response-time", "30",
                              "--generation-deterministic"], capture_output=True, text=True, cwd=tmp)
        wall = time.time() - t0
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
        shutil.rmtree(tmp, ignore_errors=True)
    out = run.stdout + run.stderr
    failures = {m.group(1): int(m.group(3)) for m in re.finditer(r"❌ (ST\d+|[A-Za-z_]+) ([^:\n]+): (\d+)", out)}
    names = {m.group(1): m.group(2).strip() for m in re.finditer(r"❌ (ST\d+) ([^:\n]+): \d+", out)}
    gen = re.search(r"(\d+) generated", out)
    server_errors = sum(n for code, n in failures.items() if "server error" in names.get(code, "").lower())
    for line in out.splitlines():
        if "❌" in line or "generated" in line or "passed" in line:
            print(line)
    res = {"cases": int(gen.group(1)) if gen else None, "failures": {f"{c} {names.get(c, '')}".strip(): n for c, n in failures.items()},
           "server_errors": server_errors, "wall_s": round(wall, 1), "max_examples": args.max_examples,
           "screenshots": args.screenshots, "schemathesis_rc": run.returncode, "date": time.strftime("%Y-%m-%d")}
    print(json.dumps(res))
    return 0 if server_errors == 0 and gen else 1


if __name__ == "__main__":
    raise SystemExit(main())
