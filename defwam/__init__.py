"""DefWAM: a goal-conditioned 3D world action model for deformable objects.

Robot, scene and goal are all 3D points (world frame: z up, metres, right-handed). Sub-packages follow the
control loop: ``robot`` (URDF points, FK, IK, grasp) <- ``sim`` (Warp simulators behind one Env) <- ``data``
(play data, dataset) / ``policy`` (closed-loop policy, steering); ``model`` (PTv3 + DefWAM) <- ``policy`` / ``train``;
``policy`` <- ``rollout`` (the loop, records, trials) <- ``eval`` (harness); ``metrics`` is a leaf.
``defwam`` never imports ``app``.
"""

__version__ = "0.1.0"


def code_version() -> str:
    """Package version plus the git commit when run from a checkout (saved into every artifact)."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
        return f"{__version__}+g{sha}{'.dirty' if dirty else ''}"
    except Exception:
        return __version__
