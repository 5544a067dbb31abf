"""Files written whole or not at all, and JSON that numpy / configs / paths survive (stdlib only at import).

Every writer here puts the bytes in a temporary file beside the target (``.<name>.<random>.tmp``), flushes
and fsyncs it, gives it normal permissions (0644: ``mkstemp`` makes 0600) and renames it over the target
with ``os.replace``, then fsyncs the directory: a reader sees the old file or the new one, never half of
one, and a crash leaves at most a hidden temp file. Directories are published the same way
(:func:`publish_dir`: build under a temp name, swap in).

- :func:`atomic_write_bytes` ``(path, data)``, :func:`atomic_write_text` ``(path, text)``,
  :func:`atomic_write_json` ``(path, obj, sort_keys=False, strict=False, indent=2)``.
- :func:`to_jsonable` ``(obj, strict=False)``: numpy arrays / scalars, torch tensors, tuples, ``Path``,
  anything with ``to_dict()`` (the configs) -> plain JSON types; ``strict`` also turns NaN / inf into None
  (browsers reject them). :func:`json_dumps` is ``json.dumps`` over it.
- :func:`read_json` ``(path, default=...)``: the parsed file; ``default`` (when given) for a missing file.
- :func:`publish_dir` ``(tmp, path)``: move a finished directory into place atomically.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["FILE_MODE", "atomic_write_bytes", "atomic_write_text", "atomic_write_json", "to_jsonable", "json_dumps",
           "read_json", "publish_dir", "fsync_dir"]

FILE_MODE = 0o644  # plain files a user can open
_MISSING = object()


def fsync_dir(path: str | os.PathLike) -> None:
    """fsync a directory (so a rename inside it is durable); silently skipped where not supported."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same directory, fsync, rename); returns the path.
    Missing parent directories are created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """:func:`atomic_write_bytes` of ``text`` encoded as UTF-8."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def to_jsonable(obj: Any, strict: bool = False) -> Any:
    """``obj`` with every container, numpy / torch value, tuple, Path and config turned into plain JSON types.

    Dict keys become strings; objects with ``to_dict()`` are converted through it; arrays and tensors through
    ``tolist()``, numpy / torch scalars through ``item()``. ``strict``: NaN and +-inf become None. Anything
    else is returned as is (``json.dumps`` then names its type)."""
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return None if strict and not math.isfinite(obj) else obj
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v, strict) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v, strict) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if hasattr(obj, "to_dict") and callable(obj.to_dict):
        return to_jsonable(obj.to_dict(), strict)
    if hasattr(obj, "tolist") and callable(obj.tolist):  # numpy arrays / scalars, torch tensors
        return to_jsonable(obj.tolist(), strict)
    if hasattr(obj, "item") and callable(obj.item):
        return to_jsonable(obj.item(), strict)
    return obj


def json_dumps(obj: Any, *, indent: int | None = 2, sort_keys: bool = False, strict: bool = False) -> str:
    """``json.dumps(to_jsonable(obj, strict))``; ``strict`` output is standard JSON (no NaN / Infinity)."""
    return json.dumps(to_jsonable(obj, strict), indent=indent, sort_keys=sort_keys, allow_nan=not strict)


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2, sort_keys: bool = False,
                      strict: bool = False) -> Path:
    """Write ``obj`` as JSON (see :func:`json_dumps`, plus a final newline) atomically."""
    return atomic_write_text(path, json_dumps(obj, indent=indent, sort_keys=sort_keys, strict=strict) + "\n")


def read_json(path: str | os.PathLike, default: Any = _MISSING) -> Any:
    """The parsed JSON file at ``path``. With ``default``, a missing file gives ``default`` (a damaged one still
    raises ``json.JSONDecodeError``); without it, FileNotFoundError."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        if default is _MISSING:
            raise
        return default
    return json.loads(data)


def publish_dir(tmp: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Move the finished directory ``tmp`` to ``path`` atomically (an existing ``path`` is swapped out and
    removed only after the new one is in place). Returns ``path``."""
    tmp, path = Path(tmp), Path(path)
    old = path.with_name(f".{path.name}.old-{os.getpid()}")
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    if old.exists():
        shutil.rmtree(old)
    return path
