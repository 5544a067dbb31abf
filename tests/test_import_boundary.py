"""Issue 27, build item 5: imports that say what a file depends on, pinned.

Read from the source (``ast``: top-level and function-local imports alike, ``if TYPE_CHECKING:`` blocks left out),
so a tie hidden inside a function counts as much as one at the top:

- defwam's folders are layers (:data:`LAYERS`, the loop from robot / sim up to the campaigns); no import points from
  a layer to a higher one or across one layer's folders: no upward arrows, hence no cycle between folders.
  Subcommand modules (``*/cli.py``) are the entry points: they may import any library layer (``defwam sim`` builds an
  env by task name). ``defwam/`` never imports ``app/``.
- The app's faces (``app/ui/``, ``app/api.py``) reach the library only through ``app.service``'s public surface
  (its ``__all__``, compared by object, so ``app.store.NotFound`` is the service's ``NotFound``) and the pure
  helpers :data:`FACE_HELPERS` names; never ``app.backend`` or a part of ``app.service``.
- One lazy-export helper (``defwam._lazy.lazy_exports``): no package writes its own ``__getattr__``.
- Function-local project imports in the library modules stay at most :data:`MAX_LOCAL_IMPORTS`, and each says why it
  is lazy (a ``lazy:`` comment on its line or the line above).

Each checker is also run on a small made-up violation, so a checker that sees nothing fails.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

LAYERS: list[tuple[str, ...]] = [
    ("defwam", "defwam._lazy", "defwam.config", "defwam.io", "defwam.metrics", "defwam.viz"),  # leaves
    ("defwam.robot", "defwam.model"),  # robot points / FK / IK; the network
    ("defwam.sim",),  # worlds, simulators, the Env
    ("defwam.tasks",),  # one Task per name: world, presets, goal distance, success, play programs
    ("defwam.data", "defwam.policy"),  # play data (asks the task); the closed-loop policy
    ("defwam.rollout", "defwam.train"),  # the loop and its records; the one training loop
    ("defwam.eval",),  # trials, metrics tables, plots
    ("defwam.baselines",),  # GC-DP3 / SculptDiff: their policy, recipe (in the train loop) and compare
    ("defwam.campaign",),  # resumable campaigns of any method
]
"""defwam's folders (and top-level modules), lowest first; one tuple is one layer."""

LIBRARY_APP = ("backend", "schemas", "scene", "store", "quota", "guard", "parsepool")
"""The app's library modules (counted with defwam's for the function-local import budget)."""
MAX_LOCAL_IMPORTS = 30

FACE_HELPERS: dict[str, dict[str, str]] = {
    "ui": {
        "app.schemas": "the request / response models both faces share",
        "app.goal_edit": "goal point edits and checks (numpy)",
        "app.sketch": "a drawn stroke / footprint as a goal shape (numpy)",
        "app.timeline": "a rollout record's signals and events for display (numpy)",
        "app.scene": "the viser drawing layer",
        "app.ghost": "the robot ghost drawn at a pose (drawing layer)",
        "app.recording": "a rollout drawn into a .viser / .rrd file (drawing layer)",
        "defwam.tasks": "task names, presets and facts for labels and menus",
    },
    "api": {
        "app.schemas": "the request / response models both faces share",
        "app.goal_edit": "goal point edits and checks (numpy)",
        "app.recording": "the recording formats a download names",
        "app.guard": "HTTP guards: token, Origin / Host, body caps",
        "app.parsepool": "the process pool that parses big request bodies",
        "defwam.tasks": "task names and presets for the OpenAPI enums",
    },
}
"""What each face may import besides ``app.service``'s public surface (module -> why)."""


# ---------------------------------------------------------------------------------------------- reading imports
def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def _exists(module: str) -> bool:
    p = ROOT.joinpath(*module.split("."))
    return p.with_suffix(".py").exists() or (p / "__init__.py").exists()


def imports(source: str, module: str, package: bool = False):
    """``(target module, imported names, line, function-local, source line)`` for every project import in ``source``
    (the text of ``module``); relative imports resolved, ``from pkg import sub`` read as module ``pkg.sub``."""
    tree = ast.parse(source)
    lines = source.splitlines()
    base = module.split(".") if package else module.split(".")[:-1]
    out = []

    def visit(node, local, type_checking):
        for ch in ast.iter_child_nodes(node):
            is_func = isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            tc = type_checking or (isinstance(ch, ast.If) and "TYPE_CHECKING" in ast.unparse(ch.test))
            if not type_checking and isinstance(ch, ast.ImportFrom):
                mod = ".".join(base[: len(base) - ch.level + 1] + ([ch.module] if ch.module else [])) if ch.level else ch.module
                if mod and mod.split(".")[0] in ("defwam", "app"):
                    names = [a.name for a in ch.names]
                    subs = [n for n in names if _exists(f"{mod}.{n}")]
                    for n in subs:
                        out.append((f"{mod}.{n}", [], ch.lineno, local, lines[ch.lineno - 1]))
                    rest = [n for n in names if n not in subs]
                    if rest or not subs:
                        out.append((mod, rest, ch.lineno, local, lines[ch.lineno - 1]))
            elif not type_checking and isinstance(ch, ast.Import):
                for a in ch.names:
                    if a.name.split(".")[0] in ("defwam", "app"):
                        out.append((a.name, [], ch.lineno, local, lines[ch.lineno - 1]))
            visit(ch, local or is_func, tc)

    visit(tree, False, False)
    return out


def _files(*globs: str) -> list[Path]:
    return sorted(p for g in globs for p in ROOT.glob(g) if "__pycache__" not in p.parts)


# ---------------------------------------------------------------------------------------------- layers
def _unit(module: str) -> str:
    parts = module.split(".")
    if parts[0] == "app":
        return "app"
    return ".".join(parts[:2])


_LAYER_OF = {unit: i for i, layer in enumerate(LAYERS) for unit in layer}


def layer_violations(source: str, module: str, package: bool = False) -> list[str]:
    """Imports of ``module`` (a defwam library module) that point up or across the layers, or into ``app``."""
    me = _unit(module)
    bad = []
    for target, _names, line, local, _text in imports(source, module, package):
        there = _unit(target)
        where = f"{module}:{line}{' (function-local)' if local else ''} imports {target}"
        if there == "app":
            bad.append(f"{where}: defwam never imports app")
        elif there != me:
            if there not in _LAYER_OF or me not in _LAYER_OF:
                bad.append(f"{where}: {there if there not in _LAYER_OF else me} has no layer in LAYERS")
            elif _LAYER_OF[there] >= _LAYER_OF[me]:
                bad.append(f"{where}: layer {_LAYER_OF[there]} ({there}) is not below layer {_LAYER_OF[me]} ({me})")
    return bad


def _is_entry(module: str) -> bool:
    return module.split(".")[-1] == "cli"


def test_every_defwam_folder_has_a_layer():
    units = {_unit(_module_name(p)) for p in _files("defwam/**/*.py") if not _is_entry(_module_name(p))}
    assert units == set(_LAYER_OF), f"folders without a layer: {sorted(units - set(_LAYER_OF))}; " \
                                    f"layers without a folder: {sorted(set(_LAYER_OF) - units)}"


def test_no_upward_or_sideways_imports_in_defwam():
    bad = []
    for path in _files("defwam/**/*.py"):
        module = _module_name(path)
        if _is_entry(module):  # entry points may use any library layer; they still never import app
            bad += [v for v in layer_violations(path.read_text(), module, _is_package(path)) if "never imports app" in v]
        else:
            bad += layer_violations(path.read_text(), module, _is_package(path))
    assert not bad, "\n".join(bad)


def test_layer_checker_sees_violations():
    src = "from defwam.tasks import get_task\n\ndef f():\n    from defwam.rollout import run_rollout\n    from ..policy import x\n"
    bad = layer_violations(src, "defwam.sim.something")
    assert len(bad) == 3 and "function-local" in bad[1] and "defwam.policy" in bad[2], bad
    assert layer_violations("from defwam.data import storage\n", "defwam.policy.x")  # one layer, two folders
    assert layer_violations("import app.service\n", "defwam.campaign")
    assert not layer_violations("from defwam.sim import Env\nfrom . import presets\n", "defwam.tasks.base")


# ---------------------------------------------------------------------------------------------- the app's faces
def face_violations(source: str, module: str, face: str, surface: dict[int, str], package: bool = False) -> list[str]:
    """Imports of ``module`` (in ``app/ui/`` or ``app/api.py``) beyond the service's surface and the face's helpers.
    ``surface``: ``id(object) -> name`` of ``app.service.__all__``."""
    helpers = FACE_HELPERS[face]
    bad = []
    for target, names, line, _local, _text in imports(source, module, package):
        where = f"{module}:{line} imports {target}"
        if face == "ui" and target.startswith("app.ui"):
            continue
        if target in helpers:
            continue
        if target == "app.service":
            extra = sorted(set(names) - set(surface.values()))
            if extra:
                bad.append(f"{where} {extra}: not in app.service.__all__")
            continue
        if target.startswith("app.service."):
            bad.append(f"{where}: a part of the service, not its surface (import from app.service)")
            continue
        try:
            mod = importlib.import_module(target)
        except ImportError:
            bad.append(f"{where}: no such module")
            continue
        off = [n for n in names if id(getattr(mod, n, None)) not in surface] or ([] if names else [target])
        if off:
            bad.append(f"{where} {off}: neither app.service's surface nor a named helper of the {face}")
    return bad


@pytest.fixture(scope="module")
def surface() -> dict[int, str]:
    import app.service as service

    return {id(getattr(service, n)): n for n in service.__all__}


def test_the_faces_use_only_the_service_surface_and_named_helpers(surface):
    bad = []
    for face, paths in (("ui", _files("app/ui/*.py")), ("api", [ROOT / "app" / "api.py"])):
        assert paths, face
        for path in paths:
            bad += face_violations(path.read_text(), _module_name(path), face, surface, _is_package(path))
    assert not bad, "\n".join(bad)


def test_face_checker_sees_violations(surface):
    src = ("from app.backend import Backend\nfrom app.service.jobs import JobPool\nfrom app.service import Service, _task\n"
           "from app.store import NotFound, SessionStore\nfrom defwam.policy import from_checkpoint\n")
    bad = face_violations(src, "app.ui.panel", "ui", surface)
    assert len(bad) == 5, bad
    assert "['_task']" in bad[2] and "['SessionStore']" in bad[3] and "NotFound" not in bad[3]
    assert not face_violations("from app.guard import Guard\n", "app.api", "api", surface)
    assert face_violations("from app.guard import Guard\n", "app.ui.x", "ui", surface)  # the API's helper, not the UI's


# ---------------------------------------------------------------------------------------------- lazy imports
def test_one_lazy_export_helper():
    own = [str(p.relative_to(ROOT)) for p in _files("defwam/**/*.py", "app/**/*.py")
           if p.name != "_lazy.py" and any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__"
                                           for n in ast.parse(p.read_text()).body)]
    assert not own, f"module __getattr__ written by hand (use defwam._lazy.lazy_exports): {own}"


def library_files() -> list[Path]:
    return [p for p in _files("defwam/**/*.py") if not _is_entry(_module_name(p))] + \
        [ROOT / "app" / f"{m}.py" for m in LIBRARY_APP]


def local_imports(source: str, module: str, package: bool = False) -> list[tuple[int, bool]]:
    """``(line, says why)`` of every function-local project import in ``source``."""
    lines = source.splitlines()
    return [(line, "lazy" in text or (line > 1 and "lazy" in lines[line - 2]))
            for _t, _n, line, local, text in imports(source, module, package) if local]


def test_library_imports_at_the_top_and_says_why_where_not():
    found = {}
    for path in library_files():
        for line, why in local_imports(path.read_text(), _module_name(path), _is_package(path)):
            found[f"{path.relative_to(ROOT)}:{line}"] = why
    assert len(found) <= MAX_LOCAL_IMPORTS, f"{len(found)} function-local project imports > {MAX_LOCAL_IMPORTS}: {sorted(found)}"
    silent = sorted(k for k, why in found.items() if not why)
    assert not silent, f"function-local imports without a 'lazy: <reason>' comment: {silent}"


def test_local_import_reader_sees_them():
    src = "import numpy\nfrom defwam.io import x\n\ndef f():\n    from defwam.sim import Env  # lazy: warp\n\n" \
          "    # lazy: torch\n    from .model import M\n    import defwam.tasks\n"
    assert local_imports(src, "defwam.a.b") == [(5, True), (8, True), (9, False)]
