"""(Re)generate the shipped demo sessions under ``sessions/`` from checkpoints.

    python -m app.demo [--sessions sessions] [--checkpoint-dir static/checkpoints] [--checkpoint NAME]
                       [--max-steps N] [--tasks rope rope-hang granular] [--no-rollouts] [--device cpu]
                       [--seed TASK=N ...] [--readme-image docs/img/inspector.png] [--only-image]

One session per demo (fixed ids ``demo-rope-hang``, ``demo-rope-play``, ``demo-rope``, ``demo-granular``), marked
``"demo": true`` so the UI lists them first with a one-click "Open demo" button. Each demo's rollouts run
through the same service as the UI and API (the newest checkpoint for the task unless ``--checkpoint``).
The rope-hang demo holds two rollouts from the same start: with steering (K perturbed futures, the chosen
one avoids the peg) and without. An existing demo session is replaced only after its new version is
complete (built under a temporary id, then swapped in).
"""

from __future__ import annotations

import argparse
import sys
import time

DEMOS = [
    {
        "id": "demo-rope-hang", "task": "rope-hang", "seed": 1, "goal_preset": "hang",
        "name": "Rope-hang: steering around the peg",
        "notes": "Hang the rope over the peg. Rollout 1 steers (K=8 imagined futures, colliding points red, chosen "
                 "future green); rollout 2 is the same start without steering.",
        "rollouts": [{"steering": {"enabled": True, "samples": 8, "sigma": 0.015, "depth": 2}},
                     {"steering": {"enabled": False}}],
    },
    {
        # a held-out play pair: the start of episode 19 of the held-out play data (data seed 10000, never trained
        # on; its env seed below reproduces that start exactly, the arm from home) and, as the goal, where that
        # episode's one grasp-drag-release left the rope (static/goals/). What the shipped model is trained to do.
        "id": "demo-rope-play", "task": "rope", "seed": 1264590302, "goal_preset": None,
        "goal_file": "static/goals/rope-heldout-seed10000-ep19.npy", "goal_name": "held-out play goal",
        "name": "Rope: reproduce a held-out play goal",
        "notes": "Goal: where one grasp-drag-release left the rope in a held-out play episode (start and goal never "
                 "seen in training). This is one pair of 30; RESULTS.md has all of them.",
        "rollouts": [{"steering": {"enabled": False}}],
    },
    {
        "id": "demo-rope", "task": "rope", "seed": 3, "goal_preset": "U",
        "name": "Rope: drag the rope into a U",
        "notes": "Goal: the rope in a U. The task needs grasp, drag and release, chosen from the goal alone.",
        "rollouts": [{"steering": {"enabled": False}}],
    },
    {
        "id": "demo-granular", "task": "granular", "seed": 0, "goal_preset": "ring",
        "name": "Sand: push the sand into a ring",
        "notes": "Goal: the sand pushed into a ring with the paddle.",
        "rollouts": [{"steering": {"enabled": False}}],
    },
]


def model_statement(info) -> str:
    """What the checkpoint behind a demo does and does not do, from its shipped evaluation numbers
    (``config.json``'s ``eval``, written by ``defwam campaign ship``); plain about an unevaluated model."""
    ev = getattr(info, "eval", None) or {}
    preset = (getattr(info, "model_config", None) or {}).get("preset", "?")
    med = ev.get("heldout_final_over_init_median")
    if med is None:
        return (f"Model: {preset} DefWAM without a closed-loop evaluation on held-out pairs; expect it not to do the "
                f"task yet (RESULTS.md).")
    samples = ev.get("samples_seen")
    cpu_h = float((ev.get("compute_s") or {}).get("cpu", 0.0)) / 3600
    gpu_min = sum(float(v) for k, v in (ev.get("compute_s") or {}).items() if k.startswith("cuda")) / 60
    cost = " + ".join([f"{cpu_h:.1f} CPU core-hours"] * (cpu_h >= 0.05 or not gpu_min) +
                      [f"{gpu_min:.0f} GPU minutes"] * bool(gpu_min))
    text = (f"Model: {preset} DefWAM, {samples:,} training samples ({cost}). On held-out play pairs it ends at a median "
            f"{med:.2f} of the starting distance to the goal (mean {ev.get('heldout_mean_init_l2_cm', float('nan')):.1f} -> "
            f"{ev.get('heldout_mean_final_l2_cm', float('nan')):.1f} cm) and holds a bead in "
            f"{100 * float(ev.get('heldout_grasp_rate', 0.0)):.0f} % of runs.")
    pm = ev.get("presets_final_over_init_median")
    if pm is not None:
        text += (f" Toward the goal presets it ends at a median {pm:.2f}" + (": it does not shape the rope into them yet."
                                                                        if pm > 0.7 else "."))
    return text


def generate(service, *, tasks=None, max_steps: int = 60, rollouts: bool = True, checkpoint: str | None = None,
             seeds: dict | None = None, log=print) -> list[str]:
    """Build the demo sessions in ``service``'s store (``seeds``: task -> reset seed override); returns their ids."""
    made = []
    for spec in DEMOS:
        if tasks and spec["task"] not in tasks:
            continue
        spec = dict(spec, seed=int((seeds or {}).get(spec["task"], spec["seed"])))
        t0 = time.time()
        tmp_id = f"tmp-{spec['id']}"
        if service.store.exists(tmp_id):
            service.delete_session(tmp_id)
        notes = spec["notes"]
        from app.service import ServiceError
        from defwam.policy.factory import CheckpointInfo

        try:
            notes = f"{notes} {model_statement(CheckpointInfo.load(service.resolve_checkpoint(spec['task'], checkpoint)))}"
        except (FileNotFoundError, ValueError, KeyError, ServiceError):
            pass  # no checkpoint for the task: the demo says only what its goal is
        goal = None
        if spec.get("goal_file"):
            import numpy as np
            from pathlib import Path

            goal = np.load(Path(__file__).resolve().parents[1] / spec["goal_file"], allow_pickle=False)
        service.create_session(spec["task"], seed=spec["seed"], goal=goal, goal_preset=spec["goal_preset"],
                               name=spec["name"], notes=notes, session_id=tmp_id)
        if goal is not None and spec.get("goal_name"):
            service.store.update_meta(tmp_id, lambda m: m.update(goal_name=spec["goal_name"]))
        if rollouts:
            for r in spec["rollouts"]:
                (job,) = service.submit_rollouts(tmp_id, max_steps=max_steps, steering=r["steering"], checkpoint=checkpoint,
                                                 label="demo")
                while service.job(job.id)["status"] in ("queued", "running"):
                    time.sleep(0.2)
                j = service.job(job.id)
                if j["status"] != "done":
                    raise RuntimeError(f"demo {spec['id']}: rollout failed: {j['error']}")
                log(f"  {spec['id']}: rollout {j['rollout_id']} steering={r['steering'].get('enabled')} metrics={j['metrics']}")
        # swap in: rename the finished temp session to the demo id
        import os

        root = service.store.root
        old = root / spec["id"]
        trash = root / f".{spec['id']}.old"
        if old.exists():
            os.rename(old, trash)
        os.rename(root / tmp_id, old)
        order = [d["id"] for d in DEMOS].index(spec["id"])
        service.store.update_meta(spec["id"], lambda m: m.update(demo=True, demo_order=order))
        if trash.exists():
            import shutil

            shutil.rmtree(trash, ignore_errors=True)
        made.append(spec["id"])
        log(f"demo session {spec['id']} ({spec['task']}) ready in {time.time() - t0:.1f} s")
    return made


def capture_inspector(service, session_id: str, out_png, *, viewport=(1600, 900), log=print) -> dict:
    """Save a page screenshot of the inspector showing ``session_id``: its first steered rollout, at the step
    whose imagined futures have the most collisions (else mid-rollout), on the Inspect tab (for the README)."""
    from pathlib import Path

    import numpy as np
    import viser
    from playwright.sync_api import sync_playwright

    from app.screenshot import launch_chromium
    from app.testing import free_port
    from app.ui import InspectorUI

    meta = service.get_session(session_id)
    rolls = meta.get("rollouts", [])
    steered = [r for r in rolls if (r.get("steering") or {}).get("enabled")]
    pick = (steered or rolls or [None])[0]
    step = depth = 0
    if pick is not None:
        _, rec = service.rollout(session_id, pick["id"])
        a = rec.arrays
        n = a["scene_points"].shape[0]
        step = n // 2
        if "steer_collision_count" in a and a["steer_collision_count"].sum() > 0:
            p = int(np.argmax(a["steer_collision_count"].sum(axis=1)))
            step = int(np.flatnonzero(a["pred_index"] == p)[0])
            sc = a["scene_collision"][p].reshape(a["scene_collision"].shape[1], -1, a["scene_collision"].shape[-1])
            depth = int(np.argmax(sc.sum(axis=(0, 2))))
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    insp = InspectorUI(server, service, default_session=session_id)
    try:
        with sync_playwright() as pw:
            ctx, _ = launch_chromium(pw, viewport=viewport)
            page = ctx.pages[0] if ctx.pages else ctx.new_page()
            page.goto(f"http://127.0.0.1:{server.get_port()}/")
            page.get_by_role("button", name="Apply preset").wait_for(timeout=120000)
            t0 = time.time()
            while not insp.clients and time.time() - t0 < 60:
                time.sleep(0.1)
            cu = next(iter(insp.clients.values()))
            while cu.sid != session_id and time.time() - t0 < 60:
                time.sleep(0.1)
            if pick is not None:
                cu._safe(cu._refresh_rollouts, pick["id"])
                cu.sl_step.value = step
                cu.sl_imag.value = depth
            page.get_by_role("tab", name="Inspect").click()
            page.add_style_tag(content=".mantine-Notifications-root, .mantine-Notification-root {display: none !important}")
            page.wait_for_timeout(2500)
            Path(out_png).parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out_png))
            ctx.close()
    finally:
        server.stop()
    log(f"saved {out_png} (session {session_id}, rollout {pick and pick['id']}, step {step}, imagination frame {depth})")
    return {"rollout": pick and pick["id"], "step": step, "depth": depth}


def main(argv: list[str] | None = None) -> int:
    from defwam.tasks import task_names

    p = argparse.ArgumentParser(prog="python -m app.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--sessions", default="sessions")
    p.add_argument("--checkpoint-dir", default="static/checkpoints")
    p.add_argument("--checkpoint", default=None, help="checkpoint name in --checkpoint-dir (default: newest per task)")
    p.add_argument("--max-steps", type=int, default=60)
    p.add_argument("--tasks", nargs="*", default=None, choices=task_names())
    p.add_argument("--no-rollouts", action="store_true", help="sessions with goals only (no checkpoint needed)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--torch-threads", type=int, default=None)
    p.add_argument("--seed", action="append", default=[], metavar="TASK=N",
                   help="reset seed of a task's demo, e.g. --seed rope-hang=4 (repeatable)")
    p.add_argument("--readme-image", default=None, metavar="PNG",
                   help="afterwards save an inspector page screenshot of the rope-hang demo here (docs/img/inspector.png)")
    p.add_argument("--only-image", action="store_true", help="do not regenerate sessions, just take --readme-image")
    args = p.parse_args(argv)
    from app.service import Service

    seeds = {}
    for item in args.seed:
        task, _, val = item.partition("=")
        if task not in task_names() or not val.isdigit():
            p.error(f"--seed expects TASK=N with TASK in {', '.join(task_names())}; got {item!r}")
        seeds[task] = int(val)
    svc = Service(args.sessions, args.checkpoint_dir, device=args.device, torch_threads=args.torch_threads)
    try:
        if not args.only_image:
            generate(svc, tasks=args.tasks, max_steps=args.max_steps, rollouts=not args.no_rollouts, checkpoint=args.checkpoint,
                     seeds=seeds)
        if args.readme_image:
            capture_inspector(svc, "demo-rope-hang", args.readme_image)
    finally:
        svc.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
