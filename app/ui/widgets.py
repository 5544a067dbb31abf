"""What the panels need from viser's GUI beyond its public ``add_*`` calls: marks under a slider after it was
made. viser (1.1) takes marks only at creation (``add_slider(..., marks=)``) and keeps them in the slider's
``_marks`` prop; the few lines that build that prop are vendored here (``viser._gui_api._build_slider_marks``
and its ``GuiSliderMark``), so nothing in ``app/`` imports a private viser module."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class SliderMark:
    """One mark under a slider, as viser sends it to the browser (its ``GuiSliderMark``: the same two fields, so
    the same message: viser serialises a mark by its fields)."""

    value: float
    label: str | None


def slider_marks(marks: tuple) -> tuple[SliderMark, ...] | None:
    """``marks`` as viser's ``add_slider(marks=...)`` takes them (values, or ``(value, label)`` pairs) in the form
    the slider keeps (None: no marks)."""
    if marks is None:
        return None
    return tuple(SliderMark(value=float(x[0]), label=x[1]) if isinstance(x, tuple) else SliderMark(value=x, label=None)
                 for x in marks)


def set_marks(slider, marks: tuple) -> None:
    """Marks under a slider (viser keeps them as a prop set at creation; updated here)."""
    try:
        slider._marks = slider_marks(tuple(marks)) if marks else None
    except Exception:  # noqa: BLE001 - marks are a convenience
        pass
