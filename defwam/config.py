"""One base for every configuration dataclass, and command-line flags generated from them (stdlib only).

``Config`` is a mixin for ``@dataclass`` classes (``class RopeConfig(Config)`` under ``@dataclass``):

- ``to_dict()``: JSON-safe values: tuples -> lists, nested configs -> their dicts, numpy scalars / arrays ->
  Python numbers / lists, ``Path`` -> str (what is saved with every checkpoint, dataset and session).
- ``from_dict(d)``: the inverse. A dict in a field whose type is a config becomes that config (by the field's
  type annotation); a list in a tuple-typed field becomes a tuple (nested lists too). An unknown key raises
  ``ValueError("<Class>: unknown fields [...]")``: no config has ever dropped keys silently, and every old
  checkpoint / dataset / session written by this code loads unchanged (the fields were only ever added with
  defaults). ``__post_init__`` validates as before.
- ``replace(**changes)``: a copy with some fields changed (``dataclasses.replace``, so validated again).
- ``Config.registry()``: every config class defined so far (for tests and tools).

Command-line flags (``argparse``; one flag per field, the help text from the class docstring's
``Attributes:`` section or the field's own docstring, the default from the dataclass)::

    add_config_args(parser, TrainConfig, skip={"model"}, names={"num_workers": "--workers"},
                    defaults={"steps": 20000})
    ...
    cfg = config_from_args(args, TrainConfig, model=mcfg)

Flag names are ``--<prefix><field>`` with ``_`` -> ``-``; ``names`` renames single fields. A bool field
whose default is False is a ``store_true`` flag; one whose default is True gets ``--x / --no-x``
(``BooleanOptionalAction``), unless ``names`` gives it a ``--no-...`` name: then it is one ``store_true``
flag that turns the field off. The namespace attribute (``dest``) is the flag's name, so code reading
``args.workers`` keeps working; ``config_from_args`` knows which attribute holds which field (the parser
records it in ``args._config_fields``). ``defaults`` are the command line's own defaults where they differ
from the dataclass's (shown in ``--help``). Types: int, float, str, bool, ``X | None`` of those, tuples of
numbers (``nargs``), ``Literal[...]`` (choices; or ``choices={field: [...]}``). Any other field must be
skipped (the error says which).
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re
import sys
import textwrap
import types
import typing
from typing import Any

__all__ = ["Config", "add_config_args", "config_from_args", "field_docs"]


class Config:
    """Mixin for configuration dataclasses: ``to_dict`` / ``from_dict`` / ``replace`` (see the module doc)."""

    _registry: dict[str, list[type]] = {}

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        Config._registry.setdefault(cls.__name__, []).append(cls)

    @classmethod
    def registry(cls) -> list[type]:
        """Every ``Config`` subclass defined (imported) so far."""
        return [c for group in Config._registry.values() for c in group]

    def to_dict(self) -> dict[str, Any]:
        """The fields as plain JSON types (see the module doc)."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self) if f.init}

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        """A config from ``to_dict``'s output (or a JSON load of it); unknown keys raise ValueError."""
        if not isinstance(d, dict):
            raise ValueError(f"{cls.__name__}.from_dict needs a dict, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
        types_ = _field_types(cls)
        return cls(**{k: _from_plain(types_.get(k), v) for k, v in d.items()})

    def replace(self, **changes):
        """A copy with ``changes`` applied (validated again by ``__post_init__``)."""
        return dataclasses.replace(self, **changes)


def _plain(v):
    if isinstance(v, Config):
        return v.to_dict()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if hasattr(v, "__fspath__"):
        return str(v.__fspath__())
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if hasattr(v, "tolist"):  # numpy scalars / arrays
        return _plain(v.tolist())
    return v


def _union_args(tp) -> tuple:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return typing.get_args(tp)
    return (tp,)


def _is_tuple_type(tp) -> bool:
    return any(a is tuple or typing.get_origin(a) is tuple for a in _union_args(tp))


def _config_type(tp):
    for a in _union_args(tp):
        if isinstance(a, type) and issubclass(a, Config):
            return a
    return None


def _tuplify(v):
    return tuple(_tuplify(x) for x in v) if isinstance(v, (list, tuple)) else v


def _from_plain(tp, v):
    if tp is None:
        return v
    sub = _config_type(tp)
    if sub is not None and isinstance(v, dict):
        return sub.from_dict(v)
    if isinstance(v, list) and _is_tuple_type(tp):
        return _tuplify(v)
    return v


_TYPES: dict[type, dict[str, Any]] = {}


def _field_types(cls) -> dict[str, Any]:
    """Field name -> resolved annotation (None where it cannot be resolved). Names of config classes resolve
    through the registry, so a config defined inside a function (``TrainConfig``) still finds its parts."""
    if cls in _TYPES:
        return _TYPES[cls]
    mod = sys.modules.get(cls.__module__)
    glob = dict(vars(mod)) if mod else {}
    local = {name: group[-1] for name, group in Config._registry.items()}
    local.update({k: v for k, v in glob.items()})
    out = {}
    for f in dataclasses.fields(cls):
        tp = f.type
        if isinstance(tp, str):
            try:
                tp = eval(tp, {"__builtins__": __builtins__, "typing": typing}, local)  # noqa: S307 - annotations
            except Exception:
                tp = None
        out[f.name] = tp
    _TYPES[cls] = out
    return out


# ---------------------------------------------------------------------- docs
_ATTR_LINE = re.compile(r"^(\w+(?:\s*,\s*\w+)*)\s*:\s*(.*)$")


def field_docs(cls) -> dict[str, str]:
    """Field name -> one-paragraph description, from the docstring's ``Attributes:`` section (``name: text``,
    ``a, b: text``, continuation lines indented deeper; without that heading, any docstring line that starts
    with a field's name and a colon) and from string literals placed right after a field (the latter win; the
    source is read only when the docstring misses a field)."""
    docs: dict[str, str] = {}
    doc = inspect.cleandoc(cls.__doc__ or "")
    lines = doc.splitlines()
    fields = {f.name for f in dataclasses.fields(cls)}
    try:
        start, anywhere = next(i for i, ln in enumerate(lines) if ln.strip() == "Attributes:") + 1, False
    except StopIteration:  # no section: any "field: text" line of the docstring (``a, b: text`` too)
        start, anywhere = 0, True
    cur: list[str] | None = None
    base = None
    for ln in lines[start:]:
        if not ln.strip():
            if cur is not None:
                cur = None
            continue
        ind = len(ln) - len(ln.lstrip())
        if base is None:
            base = ind
        if ind < base:
            break
        m = _ATTR_LINE.match(ln.strip()) if ind == base else None
        if m and anywhere and not set(re.split(r"\s*,\s*", m.group(1))) <= fields:
            m = None
        if m:
            cur = [m.group(2)]
            for name in re.split(r"\s*,\s*", m.group(1)):
                docs[name] = cur  # type: ignore[assignment]
        elif anywhere and ind == base:
            cur = None  # prose, not a field's description
        elif cur is not None:
            cur.append(ln.strip())
    docs = {k: " ".join(v).strip() for k, v in docs.items()}  # type: ignore[arg-type]
    if all(f.name in docs for f in dataclasses.fields(cls)):
        return docs  # no need to read the source (inspect.getsource parses the whole module: slow for --help)
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return docs
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) \
                and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str):
            docs[a.target.id] = " ".join(inspect.cleandoc(b.value.value).split())
    return docs


# ---------------------------------------------------------------------- argparse
_SCALARS = (int, float, str)


def _flag_kind(tp):
    """(kind, element type, nargs, choices): kind in scalar | bool | tuple, or None when unsupported."""
    args = [a for a in _union_args(tp) if a is not type(None)]
    if len(args) != 1:
        return None
    t = args[0]
    if t is bool:
        return ("bool", bool, None, None)
    if typing.get_origin(t) is typing.Literal:
        vals = typing.get_args(t)
        return ("scalar", type(vals[0]), None, list(vals))
    if t in _SCALARS:
        return ("scalar", t, None, None)
    if t is tuple or typing.get_origin(t) is tuple:
        el = [a for a in typing.get_args(t) if a is not Ellipsis]
        el_t = el[0] if el and el[0] in _SCALARS else float
        nargs = len(el) if el and Ellipsis not in typing.get_args(t) else "+"
        return ("tuple", el_t, nargs, None)
    return None


def _fmt_default(v) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, (tuple, list)):
        return " ".join(str(x) for x in v)
    return "none" if v is None else str(v)


def _field_default(f):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return dataclasses.MISSING


def add_config_args(parser, cls, *, prefix: str = "", skip=(), only=None, names: dict | None = None,
                    defaults: dict | None = None, help: dict | None = None, choices: dict | None = None,
                    group: str | None = None) -> dict[str, str]:
    """Add one flag per field of the config dataclass ``cls`` to ``parser`` (see the module doc).

    skip: fields without a flag (they keep the dataclass default unless ``config_from_args`` is given them);
    only: the fields to add, in this order (default: every field not skipped, in declaration order);
    names: field -> flag (``"--workers"``; ``"--no-augment"`` for an inverted bool); defaults: field -> the
    command line's default; help: field -> help text (else the docstring's); choices: field -> allowed values;
    group: title of an argument group to put the flags in. Returns field -> namespace attribute.
    """
    names, defaults, help, choices = dict(names or {}), dict(defaults or {}), dict(help or {}), dict(choices or {})
    fmap = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for opt in (names, defaults, help, choices):
        bad = set(opt) - set(fmap)
        if bad:
            raise ValueError(f"{cls.__name__} has no fields {sorted(bad)}")
    order = list(only) if only is not None else [n for n in fmap if n not in set(skip)]
    bad = set(order) - set(fmap)
    if bad:
        raise ValueError(f"{cls.__name__} has no fields {sorted(bad)}")
    docs = field_docs(cls)
    types_ = _field_types(cls)
    target = parser.add_argument_group(group) if group else parser
    dests: dict[str, str] = {}
    inverted: set[str] = set()
    for name in order:
        f = fmap[name]
        kind = _flag_kind(types_.get(name))
        if kind is None:
            raise ValueError(f"{cls.__name__}.{name} ({f.type}) has no command-line form: skip it")
        flag = names.get(name, "--" + (prefix + name).replace("_", "-"))
        default = defaults[name] if name in defaults else _field_default(f)
        if default is dataclasses.MISSING:
            raise ValueError(f"{cls.__name__}.{name} has no default: give one in defaults=")
        text = help.get(name, docs.get(name, "")).replace("``", "").rstrip().removesuffix(".")
        kw: dict[str, Any] = {}
        k, el_t, nargs, ch = kind
        if k == "bool":
            if flag.startswith("--no-") and default is True and name in names:
                kw.update(action="store_true", default=False)
                inverted.add(name)
                text = text or f"turn {name} off"
            elif default:
                import argparse

                kw.update(action=argparse.BooleanOptionalAction, default=True)
                text = f"{text} (default on)".strip()
            else:
                kw.update(action="store_true", default=False)
        else:
            kw.update(type=el_t, default=tuple(default) if k == "tuple" and default is not None else default)
            if nargs is not None:
                kw["nargs"] = nargs
            ch = choices.get(name, ch)
            if ch is not None:
                kw["choices"] = list(ch)
            text = f"{text} (default {_fmt_default(default)})".strip()
        dest = flag.lstrip("-").replace("-", "_")
        target.add_argument(flag, dest=dest, help=text.replace("%", "%%") or None, **kw)
        dests[name] = dest
    specs = dict(parser.get_default("_config_fields") or {})
    old = specs.get((cls.__qualname__, prefix), {"dests": {}, "inverted": set()})  # several calls add up
    specs[(cls.__qualname__, prefix)] = {"dests": {**old["dests"], **dests}, "inverted": old["inverted"] | inverted}
    parser.set_defaults(_config_fields=specs)
    return dests


def config_from_args(args, cls, *, prefix: str = "", **overrides):
    """The ``cls`` config from a namespace parsed with flags from :func:`add_config_args` (same ``prefix``):
    every flagged field from its attribute, ``overrides`` on top, the rest the dataclass defaults."""
    specs = getattr(args, "_config_fields", None) or {}
    spec = specs.get((cls.__qualname__, prefix))
    if spec is None:
        raise ValueError(f"no flags for {cls.__name__} (prefix {prefix!r}) in this namespace: call add_config_args")
    kw = {}
    types_ = _field_types(cls)
    for name, dest in spec["dests"].items():
        v = getattr(args, dest)
        kw[name] = (not v) if name in spec["inverted"] else _from_plain(types_.get(name), v)  # nargs: list -> tuple
    kw.update(overrides)
    return cls(**kw)
