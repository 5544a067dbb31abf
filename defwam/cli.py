"""The ``defwam`` command: one entry point, one subcommand per stage.

Each subcommand lives in its own module, which exposes ``add_arguments(parser)`` and ``run(args) -> int``.
Those modules import only ``argparse`` at top level (heavy imports go inside ``run``), so ``defwam --help``
stays fast. Register a new subcommand by adding one line to ``COMMANDS``.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "robot": ("defwam.robot.cli", "inspect the robot model: points, FK, IK round trip"),
    "sim": ("defwam.tasks.cli", "step a simulator with a scripted motion; record a .viser file"),
    "datagen": ("defwam.data.cli", "generate play data with hindsight relabelling; dataset stats"),
    "train": ("defwam.train", "train DefWAM on a play dataset"),
    "campaign": ("defwam.campaign", "a named training job whose compute adds up across sessions, machines and GPUs"),
    "rollout": ("defwam.rollout.cli", "closed-loop DefWAM rollout (optionally with steering)"),
    "eval": ("defwam.eval.cli", "seeded closed-loop evaluation with metrics, CSV and plots"),
    "compare": ("defwam.baselines.compare", "every method on the same held-out pairs and seeds, side by side"),
    "serve": ("app.cli", "start the inspector (viser UI + FastAPI)"),
}
"""``serve`` names a module of ``app/`` by string: the inspector's entry point lives with the inspector, and
``defwam/`` holds no import of ``app/`` (without ``app/`` installed the subcommand is simply absent)."""


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The full parser; ``only``: add the flags of that one subcommand (the others are listed, without flags), so a
    command line imports just its own stage's config classes (``main``: ``--help`` stays fast)."""
    parser = argparse.ArgumentParser(prog="defwam", description="DefWAM: goal-conditioned 3D world action model for deformable objects.")
    from defwam import __version__

    parser.add_argument("--version", action="version", version=f"defwam {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        if only is not None and name != only:
            if importlib.util.find_spec(module.partition(".")[0]) is not None:  # app/ absent: no serve
                sub.add_parser(name, help=help_text, description=help_text)
            continue
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:  # a stage not built yet in this checkout
            if exc.name and module.startswith(exc.name):
                continue
            raise
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), "")  # the top level has no options with values
    parser = build_parser(only=command)
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `defwam ... | head`: the reader left; nothing to report
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (ValueError, FileNotFoundError) as exc:  # bad input: a clear message, no traceback
        print(f"defwam {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
