"""The viser inspector: goal authoring, rollout launch, timeline scrubbing and the steering inspector.

A thin face over :class:`app.service.Service`: every browser tab gets its own :class:`ClientUI` (its own GUI
panel and scene, on ``client.gui`` / ``client.scene``), so several users (and the headless screenshot
client) never disturb each other. All callbacks are plain ``def`` (viser runs them in its thread pool);
nothing here calls ``get_render`` from an ``async`` callback.

What a researcher sees (issue 17):

- Imagined futures at the chosen imagination frame: the scene points of every sample (chosen green, others
  lilac, points colliding at that frame red, robot and scene alike) and the imagined robot as a ghosted
  robot (the IK solution's meshes, translucent; :mod:`app.ghost`), or as raw predicted points.
- A per-sample list (collisions at this frame / in total, first colliding frame, why it was chosen or
  rejected); a sample can be isolated, and a sample steering rejected for collisions opens at its first colliding
  frame. Ghost links are red where their own imagined points collide.
- Camera presets (top, side, frame scene + goal, gripper; follow gripper), a camera per session (left and
  restored on switching; a preset's near-plane cut stays with its view), a default view that frames the rope /
  sand with the arm out of the way (:func:`app.scene.default_view`), PNG export of the view as the user has it
  (hidden layers, the near-plane cut), per-layer visibility, a legend
  floating in the view, keyboard playback (space or K: play/pause, J / L: step, U / I: imagination frame;
  viser's command palette hotkeys), a multi-signal timeline (distance to goal, gripper width + grasp command,
  joint positions, per-sample collision counts on one step axis, each marking the shown step; a "Jump to" list of
  events), a step slider under it marked at steps whose futures collide.
- Recordings to share: the rollout with its imagined futures as a ``.viser`` file (viser's own player) or a Rerun
  ``.rrd`` (:mod:`app.recording`).
- A second rollout overlaid for comparison (its state at the same step, the start and final states, success
  or fail badges), a job queue with progress, cancel and errors.

The inspector is one package: :mod:`app.ui.shell` (:class:`ClientUI`, the thin client shell, and
:class:`InspectorUI`) over one module per panel: :mod:`~app.ui.session` (Session tab), :mod:`~app.ui.goal` (Goal
tab: goal authoring), :mod:`~app.ui.rollout` (Rollout tab: launch, job queue), :mod:`~app.ui.trials` (Trials tab: a checkpoint over N seeds,
table + histogram), :mod:`~app.ui.inspect` (the
timeline: rollout picker, step slider, playback, drawing), :mod:`~app.ui.signals` (distance, gripper, joints and
collision counts plotted on one step axis, the jump list), :mod:`~app.ui.steering` (steering inspector,
live preview), :mod:`~app.ui.compare` (a second rollout overlaid), :mod:`~app.ui.share` (the rollout as a
``.viser`` / ``.rrd`` download), :mod:`~app.ui.view` (View tab: camera,
layers, legend, PNG export); :mod:`~app.ui.text` (labels, badges, legend HTML) and :mod:`~app.ui.widgets` (slider
marks, without viser's private modules) are pure helpers.
"""

from app.ui.compare import NO_COMPARE
from app.ui.inspect import INITIAL, TRANSPORT
from app.ui.rollout import FINISHED
from app.ui.shell import ClientUI, InspectorUI
from app.ui.steering import ALL_SAMPLES, ROBOT_FUTURE_MODES
from app.ui.text import default_rollout, legend_html, outcome_badge, rollout_label, steering_of
from app.ui.view import CAMERA_PRESETS, LAYER_LABELS, export_size

__all__ = ["InspectorUI", "ClientUI", "default_rollout", "outcome_badge", "rollout_label", "steering_of", "legend_html",
           "export_size", "INITIAL", "NO_COMPARE", "ALL_SAMPLES", "ROBOT_FUTURE_MODES", "CAMERA_PRESETS", "TRANSPORT",
           "LAYER_LABELS", "FINISHED"]
