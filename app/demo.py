"""(Re)generate the shipped demo sessions under ``sessions/`` from checkpoints.

    python -m app.demo [--sessions sessions] [--checkpoint-dir static/checkpoints] [--checkpoint NAME]
                       [--max-steps N] [--tasks rope rope-hang granular] [--no-rollouts] [--device cpu]

One session per demo (fixed ids ``demo-rope``, ``demo-rope-hang``, ``demo-granular``), marked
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
        "id": "demo-rope", "task": "rope", "seed": 3, "goal_preset": "U",
        "name": "Rope: drag the rope into a U",
        "notes": "Goal-conditioned rope manipulation: grasp, drag, release toward a U-shaped goal.",
        "rollouts": [{"steering": {"enabled": False}}],
    },
    {
        "id": "demo-rope-hang", "task": "rope-hang", "seed": 1, "goal_preset": "hang",
        "name": "Rope-hang: steering around the peg",
        "notes": "Hang the rope over the peg. Rollout 1 steers (K=8 imagined futures, colliding points red, chosen "
                 "future green); rollout 2 is the same start without steering.",
        "rollouts": [{"steering": {"enabled": True, "num_samples": 8, "sigma": 0.015, "depth": 2}},
                     {"steering": {"enabled": False}}],
    },
    {
        "id": "demo-granular", "task": "granular", "seed": 0, "goal_preset": "ring",
        "name": "Sand: push the sand into a ring",
        "notes": "Granular shaping with the paddle toward a ring-shaped goal.",
        "rollouts": [{"steering": {"enabled": False}}],
    },
]


def generate(service, *, tasks=None, max_steps: int = 60, rollouts: bool = True, checkpoint: str | None = None,
             log=print) -> list[str]:
    """Build the demo sessions in ``service``'s store; returns their ids."""
    made = []
    for spec in DEMOS:
        if tasks and spec["task"] not in tasks:
            continue
        t0 = time.time()
        tmp_id = f"tmp-{spec['id']}"
        if service.store.exists(tmp_id):
            service.delete_session(tmp_id)
        service.create_session(spec["task"], seed=spec["seed"], goal_preset=spec["goal_preset"], name=spec["name"],
                               notes=spec["notes"], session_id=tmp_id)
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
        service.store.update_meta(spec["id"], lambda m: m.update(demo=True))
        if trash.exists():
            import shutil

            shutil.rmtree(trash, ignore_errors=True)
        made.append(spec["id"])
        log(f"demo session {spec['id']} ({spec['task']}) ready in {time.time() - t0:.1f} s")
    return made


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m app.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--sessions", default="sessions")
    p.add_argument("--checkpoint-dir", default="static/checkpoints")
    p.add_argument("--checkpoint", default=None, help="checkpoint name in --checkpoint-dir (default: newest per task)")
    p.add_argument("--max-steps", type=int, default=60)
    p.add_argument("--tasks", nargs="*", default=None, choices=["rope", "rope-hang", "granular"])
    p.add_argument("--no-rollouts", action="store_true", help="sessions with goals only (no checkpoint needed)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--torch-threads", type=int, default=None)
    args = p.parse_args(argv)
    from app.service import Service

    svc = Service(args.sessions, args.checkpoint_dir, device=args.device, torch_threads=args.torch_threads)
    try:
        generate(svc, tasks=args.tasks, max_steps=args.max_steps, rollouts=not args.no_rollouts, checkpoint=args.checkpoint)
    finally:
        svc.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
