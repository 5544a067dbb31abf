"""defwam.tasks: one registered :class:`Task` per task name (rope, rope-hang, granular).

Public API (cheap to import: numpy + the config dataclasses)::

    Task, register_task, get_task, task_names, make_env     # base.py: the class and the registry
    RopeTask, RopeHangTask, GranularTask, PlayProgram       # rope.py, granular.py: the registered tasks
    load_goal, validate_goal                                # goals.py
    presets                                                 # presets.py: the goal-shape generators
    text_goal                                               # text_goal.py: free-text goals (a stroke font A-Z 0-9)
    Peg, find_peg, rope_hang_success                        # hang.py: rope-hang's success check

The play programs that generate a task's data are its own modules (numpy): ``play`` (the program interface),
``play_rope``, ``play_granular``.

``get_task(name)`` answers everything a task name means: its world and robot (``make_env``,
``robot_kind``), goal presets and text goals (``make_text_goal``), goal distance and success, rollout budget and release, play programs.
"""

from __future__ import annotations

from defwam.tasks import presets, text_goal
from defwam.tasks.base import Task, get_task, make_env, register_task, task_names
from defwam.tasks.goals import load_goal, validate_goal
from defwam.tasks.hang import Peg, find_peg, rope_hang_success
from defwam.tasks.rope import PlayProgram, RopeHangTask, RopeTask
from defwam.tasks.granular import GranularTask

__all__ = ["Task", "register_task", "get_task", "task_names", "make_env", "RopeTask", "RopeHangTask",
           "GranularTask", "PlayProgram", "load_goal", "validate_goal", "presets", "text_goal", "Peg", "find_peg",
           "rope_hang_success"]
