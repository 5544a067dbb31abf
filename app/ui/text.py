"""Text the inspector's panels show: dropdown labels (parsed back by the panels), steering summaries, the
outcome badge, the legend and HTML escaping. Pure functions of session / rollout / job records."""

from __future__ import annotations

import numpy as np

from app.scene import GOAL_RGB, LEGEND
from app.schemas import Steering

_HEX_GOAL = "#%02x%02x%02x" % GOAL_RGB


def _hex(rgb) -> str:
    return "#%02x%02x%02x" % tuple(int(c) for c in rgb)


def _label(meta: dict) -> str:
    star = "★ " if meta.get("demo") else ""
    return f"{star}{meta.get('name') or meta['id']} [{meta['id']}]"


def _id_from_label(label: str) -> str | None:
    if "[" in label and label.endswith("]"):
        return label.rsplit("[", 1)[1][:-1]
    return None


def steering_of(r: dict) -> Steering | None:
    """The :class:`~app.schemas.Steering` of a rollout summary / job record (stored with ``samples``, or
    ``num_samples`` by older servers), or None when it has none or it cannot be read."""
    try:
        return Steering.parse(r.get("steering")) if r.get("steering") is not None else None
    except ValueError:
        return None


def _steered(r: dict) -> bool:
    st = steering_of(r)
    return st is not None and st.enabled and st.samples > 1


def _steer_text(r: dict, fmt: str = "steer K={k}") -> str:
    st = steering_of(r)
    return fmt.format(k=st.samples, d=st.depth) if st is not None and st.enabled else "no steering"


def rollout_label(r: dict) -> str:
    """Dropdown label of a rollout summary: id first (the UI parses it back), goal, seed, steering K."""
    steer = f" · {_steer_text(r)}"
    return f"{r['id']} · goal {r.get('goal_name', '')} · seed {r.get('seed')}{steer}"


def default_rollout(rollouts: list[dict]) -> str | None:
    """The rollout a session opens at: the newest steered one with K > 1 (its steering inspector has
    something to show), else the newest."""
    if not rollouts:
        return None
    steered = [r for r in rollouts if _steered(r)]
    return (steered or rollouts)[-1]["id"]


def outcome_badge(metrics: dict | None) -> str:
    """HTML badge: success / fail where the task defines success (rope-hang), else improved / not improved."""
    m = metrics or {}
    fd, i0 = m.get("final_distance"), m.get("initial_distance")
    dist = f" · final {fd:.4f} m" if isinstance(fd, (int, float)) and np.isfinite(fd) else ""
    if m.get("success") is not None:
        ok = bool(m["success"])
        text, col = ("✓ success", "#14a03c") if ok else ("✗ fail", "#d22")
    elif isinstance(fd, (int, float)) and isinstance(i0, (int, float)):
        ok = fd < i0
        text, col = ("↓ improved", "#14a03c") if ok else ("– not improved", "#b07000")
    else:
        text, col = ("? unknown", "#888")
    return (f"<span style='background:{col};color:white;border-radius:4px;padding:1px 6px;font-weight:600'>"
            f"{text}</span>{dist}")


def legend_html() -> str:
    rows = "".join(
        f"<div style='display:flex;align-items:center;gap:6px;margin:1px 0'><span style='display:inline-block;width:12px;"
        f"height:12px;border-radius:6px;background:{_hex(rgb)}'></span><span>{name}</span></div>" for name, rgb in LEGEND)
    return (f"<div class='defwam-legend' style='font-size:12px;line-height:1.3'>{rows}"
            "<div style='margin-top:4px;color:#666'>keys: space or K play · J / L step back / on · U / I imagination "
            "frame · arrows, W A S D Q E, mouse: camera (a slider you clicked takes the arrows: click the view to turn it)"
            "</div><div style='margin-top:4px;color:#666'>goal from text (Goal tab): a word such as DEF or W, written by "
            "the whole rope (sand: ridges), or a preset name</div></div>")


def _esc(s: str) -> str:
    return str(s).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
