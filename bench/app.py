"""Inspector benchmark: goal edit -> first imagined future shown, REST batch rollout throughput, screenshot latency.

    .venv/bin/python bench/app.py [--device cpu|cuda] [--threads 1] [--checkpoint-dir static/checkpoints]
                                  [--preset small] [--edits 10] [--batch-goals 2] [--batch-seeds 2] [--steps 10]
                                  [--shots 5] [--skip-ui] [--skip-rest] [--skip-shots]

1. edit -> future: an in-process viser server + InspectorUI with a headless Chromium client on a rope session;
   each edit applies a goal preset through the UI's handler; the preview is progressive: the clock stops when
   the first imagined future (the unperturbed sample, one prediction deep) is drawn and flushed to the client
   (``ClientUI.last_first_future_latency``), and again when all K=8 samples D=2 deep are
   (``last_preview_latency``).
2. REST batch: ``defwam serve`` in a subprocess; one POST /api/rollouts of goals x seeds rope jobs (``--steps``
   env steps each, no steering and steering K=8 D=2), polled to completion; rollouts/s and env steps/s.
3. screenshots: POST /api/screenshots (1280x720, rope-hang session with a steered rollout) through the headless
   renderer, after one warm-up render; median latency.

The model is the newest checkpoint for the task in ``--checkpoint-dir`` when there is one, else a random-init
DefWAM of ``--preset`` (same cost as a trained one of that size). Prints a table; the last line is one JSON
object with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _model_dir(args, tmp: Path) -> tuple[Path, str]:
    from app.backend import Backend

    cks = Backend().list_checkpoints(Path(args.checkpoint_dir), "rope") if Path(args.checkpoint_dir).is_dir() else []
    if cks:
        return Path(args.checkpoint_dir), f"checkpoint {cks[0]['name']}"
    import torch

    from defwam.model import DefWAM, DefWAMConfig, save_checkpoint

    torch.manual_seed(0)
    save_checkpoint(tmp / "ck" / f"random-{args.preset}", DefWAM(DefWAMConfig(preset=args.preset)), extra={"task": "rope"})
    return tmp / "ck", f"random-init {args.preset}"


def bench_ui(args, ckdir: Path, tmp: Path) -> dict:
    import viser
    from playwright.sync_api import sync_playwright

    from app.screenshot import launch_chromium
    from app.service import Service
    from app.testing import free_port
    from app.ui import InspectorUI

    svc = Service(tmp / "ui-sessions", ckdir, device=args.device)
    svc.create_session("rope", seed=0, goal_preset="line", name="bench")
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    insp = InspectorUI(server, svc)
    lat, lat_all, parts = [], [], []
    with sync_playwright() as pw:
        ctx, _ = launch_chromium(pw, user_data_dir=str(tmp / "profile"), viewport=(1024, 700))
        page = ctx.pages[0] if ctx.pages else ctx.new_page()
        page.goto(f"http://127.0.0.1:{server.get_port()}/")
        t0 = time.time()
        while not insp.clients or next(iter(insp.clients.values())).sid is None:
            if time.time() - t0 > 120:
                raise TimeoutError("UI client did not connect")
            time.sleep(0.05)
        cu = next(iter(insp.clients.values()))
        cu.sl_k.value, cu.sl_depth.value = 8, 2
        cu.preview_done.wait(120)  # first preview loads the model (not timed)
        names = ["U", "S", "circle", "letter-C", "line"]
        for i in range(args.edits + 1):
            cu.dd_preset.value = names[i % len(names)]
            cu._safe(cu._on_preset)
            if not cu.preview_done.wait(120):
                raise TimeoutError("preview did not finish")
            if i > 0:  # first edit is a warm-up
                lat.append(cu.last_first_future_latency)
                lat_all.append(cu.last_preview_latency)
                parts.append(cu.last_preview_breakdown)
        ctx.close()
    server.stop()
    svc.shutdown()
    out = {"edit_to_future_s": statistics.median(lat), "edit_to_future_max_s": max(lat),
           "edit_to_all_futures_s": statistics.median(lat_all), "edits": len(lat)}
    for k in parts[0]:
        out[f"edit_{k}"] = statistics.median(p[k] for p in parts)
    return out


def bench_rest(args, ckdir: Path, tmp: Path) -> dict:
    from app.testing import Server

    out = {}
    s = Server(tmp / "rest-sessions", ckdir, workers=args.workers)
    try:
        sid = s.api.post("/api/sessions", json={"task": "rope", "seed": 0, "goal_preset": "U"}).json()["id"]
        goals = [{"preset": p} for p in ["U", "S", "circle", "line"][: args.batch_goals]]
        seeds = list(range(args.batch_seeds))
        # warm-up (model load, kernels)
        s.wait_job(s.api.post("/api/rollouts", json={"session_id": sid, "max_steps": 2}).json()["job_ids"][0])
        for name, steer in (("plain", {"enabled": False}), ("steer", {"enabled": True, "samples": 8, "depth": 2})):
            t0 = time.perf_counter()
            r = s.api.post("/api/rollouts", json={"session_id": sid, "goals": goals, "seeds": seeds, "max_steps": args.steps,
                                                  "steering": steer})
            jobs = [s.wait_job(j, timeout=1800) for j in r.json()["job_ids"]]
            dt = time.perf_counter() - t0
            assert all(j["status"] == "done" for j in jobs), [j["error"] for j in jobs]
            n = len(jobs)
            out[f"rest_{name}_rollouts_per_s"] = n / dt
            out[f"rest_{name}_env_steps_per_s"] = n * args.steps / dt
            out[f"rest_{name}_batch_s"] = dt
        out["rest_jobs"] = len(goals) * len(seeds)
    finally:
        s.stop()
    return out


def bench_shots(args, ckdir: Path, tmp: Path) -> dict:
    from app.testing import Server

    s = Server(tmp / "shot-sessions", ckdir, screenshots=True)
    try:
        t0 = time.time()
        while not s.api.get("/api/health").json()["renderer"] and time.time() - t0 < 120:
            time.sleep(0.2)
        sid = s.api.post("/api/sessions", json={"task": "rope-hang", "seed": 1, "goal_preset": "hang"}).json()["id"]
        j = s.wait_job(s.api.post("/api/rollouts", json={"session_id": sid, "max_steps": 4, "steering": {"enabled": True}}).json()["job_ids"][0])
        body = {"session_id": sid, "rollout_id": j["rollout_id"], "step": 0, "depth": 0, "width": 1280, "height": 720, "save": False}
        t = time.perf_counter()
        r = s.api.post("/api/screenshots", json=body)
        cold = time.perf_counter() - t
        assert r.status_code == 200, r.text
        lat = []
        for i in range(args.shots):
            body.update(step=(i % 4) + 1, depth=i % 8)
            t = time.perf_counter()
            r = s.api.post("/api/screenshots", json=body)
            lat.append(time.perf_counter() - t)
            assert r.status_code == 200, r.text
        return {"screenshot_cold_s": cold, "screenshot_warm_s": statistics.median(lat), "screenshot_warm_max_s": max(lat),
                "screenshots": len(lat)}
    finally:
        s.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--checkpoint-dir", default=str(ROOT / "static" / "checkpoints"))
    ap.add_argument("--preset", default="small", help="model preset for the random-init fallback")
    ap.add_argument("--edits", type=int, default=10)
    ap.add_argument("--batch-goals", type=int, default=2)
    ap.add_argument("--batch-seeds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--shots", type=int, default=5)
    ap.add_argument("--skip-ui", action="store_true")
    ap.add_argument("--skip-rest", action="store_true")
    ap.add_argument("--skip-shots", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))

    import torch

    torch.set_num_threads(args.threads)
    res: dict = {"device": args.device, "threads": args.threads, "machine": platform.machine(), "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory(prefix="defwam-bench-app-") as td:
        tmp = Path(td)
        ckdir, model = _model_dir(args, tmp)
        res["model"] = model
        if not args.skip_ui:
            res.update(bench_ui(args, ckdir, tmp))
        if not args.skip_rest:
            res.update(bench_rest(args, ckdir, tmp))
        if not args.skip_shots:
            res.update(bench_shots(args, ckdir, tmp))
    rows = [
        ("goal edit -> first imagined future shown (rope)", "edit_to_future_s", "s", "<= 1 s"),
        ("goal edit -> all K=8 D=2 imagined futures shown", "edit_to_all_futures_s", "s", ""),
        ("REST batch, no steering", "rest_plain_rollouts_per_s", "rollouts/s", ""),
        ("REST batch, no steering", "rest_plain_env_steps_per_s", "env steps/s", ""),
        ("REST batch, steering K=8 D=2", "rest_steer_rollouts_per_s", "rollouts/s", ""),
        ("REST batch, steering K=8 D=2", "rest_steer_env_steps_per_s", "env steps/s", ""),
        ("screenshot 1280x720, cold", "screenshot_cold_s", "s", ""),
        ("screenshot 1280x720, warm (median)", "screenshot_warm_s", "s", "<= 2 s"),
    ]
    print(f"App benchmark · model: {model} · device {args.device} · torch threads {args.threads}")
    print(f"{'measure':<52} {'value':>10}  {'unit':<12} target")
    for label, key, unit, target in rows:
        if key in res:
            print(f"{label:<52} {res[key]:>10.3f}  {unit:<12} {target}")
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
