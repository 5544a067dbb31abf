"""defwam.io: atomic writes, JSON of numpy / configs / paths, directory publish."""

import json
import math
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from defwam.io import (atomic_write_bytes, atomic_write_json, atomic_write_text, json_dumps, publish_dir, read_json,
                       to_jsonable)


def test_atomic_write_bytes_and_text(tmp_path):
    p = tmp_path / "sub" / "a.bin"
    assert atomic_write_bytes(p, b"\x00\x01") == p  # parents created
    assert p.read_bytes() == b"\x00\x01"
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o644  # not mkstemp's 0600
    atomic_write_text(p, "héllo")
    assert p.read_text(encoding="utf-8") == "héllo"
    assert sorted(x.name for x in p.parent.iterdir()) == ["a.bin"]  # no temp file left


def test_atomic_write_keeps_old_file_on_error(tmp_path):
    p = tmp_path / "a.json"
    atomic_write_json(p, {"x": 1})
    with pytest.raises(TypeError):
        atomic_write_json(p, {"x": object()})  # not serialisable: fails before anything is replaced
    assert read_json(p) == {"x": 1}
    assert [x.name for x in tmp_path.iterdir()] == ["a.json"]


def test_to_jsonable_numpy_configs_paths():
    from defwam.sim import RopeConfig

    obj = {1: np.float32(0.5), "a": np.arange(3), "t": (1, (2, 3)), "p": Path("x/y"), "b": np.bool_(True),
           "cfg": RopeConfig(num_particles=10, length=0.09)}
    out = to_jsonable(obj)
    assert out["1"] == 0.5 and out["a"] == [0, 1, 2] and out["t"] == [1, [2, 3]] and out["p"] == "x/y"
    assert out["b"] is True and out["cfg"]["num_particles"] == 10
    json.dumps(out)  # plain types only
    assert to_jsonable([math.nan, np.float64("inf"), 1.0], strict=True) == [None, None, 1.0]
    assert math.isnan(to_jsonable(math.nan))
    assert json_dumps({"b": 1, "a": math.nan}, indent=None, sort_keys=True, strict=True) == '{"a": null, "b": 1}'


def test_read_json_default_and_errors(tmp_path):
    assert read_json(tmp_path / "missing.json", default={}) == {}
    with pytest.raises(FileNotFoundError):
        read_json(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(json.JSONDecodeError):
        read_json(tmp_path / "bad.json", default={})


def test_publish_dir_swaps(tmp_path):
    new = tmp_path / ".new"
    new.mkdir()
    (new / "f").write_text("2")
    dst = tmp_path / "ckpt"
    dst.mkdir()
    (dst / "f").write_text("1")
    assert publish_dir(new, dst) == dst
    assert (dst / "f").read_text() == "2" and sorted(x.name for x in tmp_path.iterdir()) == ["ckpt"]
