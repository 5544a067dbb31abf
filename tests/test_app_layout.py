"""Issue 27, the app's rooms: ``app/ui/`` (one module per panel over a thin client shell) and ``app/service/`` (one
module per part of the Service) stay small (no class over 400 lines, no file over 700), nothing in ``app/`` imports
a private viser module, the public import paths the CLI, benchmarks, docs and tests use still resolve, and the
vendored slider marks are the ones viser itself makes."""

from __future__ import annotations

import ast
import dataclasses
import re

import pytest

from app.testing import ROOT

APP = ROOT / "app"
PACKAGES = ("ui", "service")
MAX_CLASS_LINES = 400
MAX_FILE_LINES = 700


def _modules(*packages: str):
    for pkg in packages:
        files = sorted((APP / pkg).glob("*.py"))
        assert files, f"app/{pkg}/ holds no modules"
        yield from files


@pytest.mark.parametrize("pkg", PACKAGES)
def test_no_big_files_or_classes(pkg):
    too_big = []
    for path in _modules(pkg):
        text = path.read_text()
        n = len(text.splitlines())
        if n > MAX_FILE_LINES:
            too_big.append(f"{path.relative_to(ROOT)}: {n} lines > {MAX_FILE_LINES}")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ClassDef):
                size = node.end_lineno - node.lineno + 1
                if size > MAX_CLASS_LINES:
                    too_big.append(f"{path.relative_to(ROOT)}: class {node.name} {size} lines > {MAX_CLASS_LINES}")
    assert not too_big, too_big


def _private_viser(module: str) -> bool:
    parts = module.split(".")
    return parts[0] == "viser" and any(p.startswith("_") for p in parts[1:])


def test_private_viser_check_sees_private_modules():
    assert _private_viser("viser._gui_api") and _private_viser("viser.infra._messages")
    assert not _private_viser("viser") and not _private_viser("viser.transforms") and not _private_viser("viser.extras")


def test_app_imports_no_private_viser_module():
    bad = []
    for path in sorted(APP.rglob("*.py")):
        text = path.read_text()
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                mods = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            bad += [f"{path.relative_to(ROOT)}:{node.lineno} imports {m}" for m in mods if _private_viser(m)]
        # a module named by string (importlib.import_module("viser._x")) counts too
        bad += [f"{path.relative_to(ROOT)} names {m}" for m in re.findall(r"[\"']viser\._\w*", text)]
    assert not bad, bad


def test_public_import_paths_resolve():
    from app import service, ui

    for name in ("Service", "ServiceError", "RendererUnavailable", "StoreError", "NotFound", "Damaged", "QueueFull",
                 "Conflict", "ReadOnly", "QuotaExceeded", "RolloutSpec", "Steering", "Job", "JobPool", "FINISHED",
                 "validate_camera", "camera_default", "CAMERA_MAX_M", "Cancelled"):
        assert hasattr(service, name), f"app.service.{name}"
    assert set(service.__all__) <= set(dir(service))
    for name in ("InspectorUI", "ClientUI", "export_size", "default_rollout", "outcome_badge", "rollout_label",
                 "steering_of", "legend_html"):
        assert hasattr(ui, name), f"app.ui.{name}"
    assert set(ui.__all__) <= set(dir(ui))
    # the one Service and the one per-client inspector are each one object made of their parts
    assert service.Service.__module__ == "app.service.service" and ui.ClientUI.__module__ == "app.ui.shell"
    assert issubclass(service.QueueFull, service.ServiceError) and issubclass(service.ReadOnly, service.Conflict)


def test_vendored_slider_marks_match_viser():
    import viser

    from app.testing import free_port
    from app.ui.widgets import set_marks, slider_marks

    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        made = server.gui.add_slider("made", min=0, max=10, step=1, initial_value=0, marks=(2, (5, "five"), 7.5))
        later = server.gui.add_slider("later", min=0, max=10, step=1, initial_value=0)
        assert later._marks is None
        set_marks(later, (2, (5, "five"), 7.5))
        # viser sends a mark by its fields (dataclass -> dict): the same fields and values are the same message
        assert [dataclasses.asdict(m) for m in later._marks] == [dataclasses.asdict(m) for m in made._marks]
        assert [vars(m) for m in later._marks] == [{"value": 2, "label": None}, {"value": 5.0, "label": "five"},
                                                  {"value": 7.5, "label": None}]
        set_marks(later, ())
        assert later._marks is None
        assert slider_marks(None) is None
    finally:
        server.stop()
