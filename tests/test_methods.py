"""The method registry (``defwam.policy.methods``): one identity per method, baselines registering from their
own package, the one steering refusal, and the import boundary (the policy package never imports the
baselines; only the registry's look-up does)."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from defwam.policy.methods import Method, UnknownMethod, all_methods, get_method, method_names

ROOT = Path(__file__).resolve().parent.parent
STEER_REFUSAL = "GC-DP3 predicts no scene flow; steering needs a DefWAM checkpoint"


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture()
def dp3(tmp_path):
    from app.testing import tiny_baseline_checkpoint

    return tiny_baseline_checkpoint(tmp_path, "tiny-dp3")


def test_the_registry_lists_exactly_the_five_methods_with_their_identities():
    assert [(m.name, m.label) for m in all_methods()] == [
        ("defwam", "DefWAM"), ("defwam-grip", "DefWAM-grip"), ("defwam-partial", "DefWAM-partial"),
        ("gc-dp3", "GC-DP3"), ("sculptdiff", "SculptDiff")]
    assert method_names() == ("defwam", "defwam-grip", "defwam-partial", "gc-dp3", "sculptdiff")
    scene = {m.name: m.predicts_scene for m in all_methods()}
    assert scene == {"defwam": True, "defwam-grip": True, "defwam-partial": True, "gc-dp3": False, "sculptdiff": False}
    assert {m.name: m.execute_steps for m in all_methods()} == {"defwam": 2, "defwam-grip": 2, "defwam-partial": 2,
                                                                 "gc-dp3": 8, "sculptdiff": 8}
    assert [m.name for m in all_methods() if m.partial] == ["defwam-partial"]
    assert get_method("defwam-grip").train_flags == ("robot_only_loss",)
    assert get_method("defwam-partial").train_flags == ("visible_only",)
    assert get_method("defwam").trainer is None and get_method("gc-dp3").trainer == "defwam.baselines.train:run_cli"
    # the references resolve to the classes the policies are built from
    from defwam.baselines.policy import DiffusionPolicy, DiffusionPolicyConfig
    from defwam.policy.config import PolicyConfig
    from defwam.policy.policy import DefWAMPolicy

    assert get_method("defwam").policy_class() is DefWAMPolicy and get_method("defwam").config_class() is PolicyConfig
    assert get_method("sculptdiff").policy_class() is DiffusionPolicy
    assert get_method("sculptdiff").config_class() is DiffusionPolicyConfig
    # the `defwam train --method` choices are the registry's
    from defwam.baselines.train import METHOD_CHOICES

    assert METHOD_CHOICES == method_names()


def test_an_unknown_method_is_refused_with_the_registered_names(tmp_path):
    with pytest.raises(UnknownMethod) as e:
        get_method("cloth-diffusion")
    assert isinstance(e.value, ValueError)
    assert str(e.value) == ("unknown method 'cloth-diffusion' "
                            "(known: defwam, defwam-grip, defwam-partial, gc-dp3, sculptdiff)")
    # a checkpoint naming it is refused with the same list
    from defwam.policy.factory import CheckpointInfo

    d = tmp_path / "ck"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"method": "cloth-diffusion"}))
    (d / "model.safetensors").write_bytes(b"")
    with pytest.raises(ValueError, match=r"unknown method 'cloth-diffusion' \(known: defwam, .*sculptdiff\)"):
        CheckpointInfo.load(d)
    # a taken name cannot be registered again with another identity; bad references are refused
    from defwam.policy.methods import register_method

    with pytest.raises(ValueError, match="already registered"):
        register_method(Method("gc-dp3", "GC-DP3 v2", predicts_scene=False, config="a:B", policy="a:B", loader="a:b",
                               execute_steps=8))
    register_method(get_method("gc-dp3"))  # the same one again: a no-op (a re-imported module)
    with pytest.raises(ValueError, match="module:attribute"):
        Method("x", "X", predicts_scene=True, config="no-colon", policy="a:B", loader="a:b", execute_steps=1)
    assert method_names().count("gc-dp3") == 1


def test_steering_a_baseline_is_refused_once_before_its_weights_load(dp3, tmp_path, capsys, monkeypatch):
    from defwam.cli import main
    from defwam.policy.factory import from_checkpoint
    from defwam.robot import RobotConfig, RobotModel

    calls = {"refused": 0, "loaded": 0}
    require = Method.require_scene
    load = Method.load

    def counting_require(self, *a, **kw):
        try:
            require(self, *a, **kw)
        except ValueError:
            calls["refused"] += 1
            raise

    def counting_load(self, *a, **kw):
        calls["loaded"] += 1
        return load(self, *a, **kw)

    monkeypatch.setattr(Method, "require_scene", counting_require)
    monkeypatch.setattr(Method, "load", counting_load)
    rc = main(["rollout", "--task", "rope", "--checkpoint", str(dp3), "--steer", "--max-steps", "2",
               "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 2 and f"defwam rollout: error: --steer: {STEER_REFUSAL}" in err, err
    assert calls == {"refused": 1, "loaded": 0}          # one refusal, no weights read, no record written
    assert not (tmp_path / "r").exists()
    # the factory, the comparison and the app's service word it the same (one place: Method.require_scene)
    loaded = from_checkpoint(dp3)
    with pytest.raises(ValueError) as e:
        loaded.policy(RobotModel(RobotConfig(kind="gripper")), {"steer": True})
    assert str(e.value) == STEER_REFUSAL
    from defwam.baselines.compare import CompareConfig, MethodSpec, compare

    with pytest.raises(ValueError) as e:
        compare([MethodSpec("DP3+steer", str(dp3), steer=True)], CompareConfig(task="rope", data=str(tmp_path)),
                tmp_path / "cmp", progress=False)
    assert str(e.value) == f"DP3+steer: {STEER_REFUSAL}"
    from app.service import Service, ServiceError

    svc = Service(tmp_path / "sessions", dp3.parent)
    try:
        sid = svc.create_session("rope")["id"]
        with pytest.raises(ServiceError) as e:
            svc.submit_rollouts(sid, steering={"enabled": True}, checkpoint="tiny-dp3")
        assert str(e.value) == f"checkpoint 'tiny-dp3': {STEER_REFUSAL}"
        assert svc.jobs.list() == []                    # refused before any job was queued
    finally:
        svc.shutdown(timeout=5)
    assert calls["refused"] == 4
    # without steering the baseline rolls out with its method's default plan steps
    assert main(["rollout", "--task", "rope", "--checkpoint", str(dp3), "--max-steps", "2", "--out", str(tmp_path / "r")]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["method"] == "gc-dp3" and last["steps"] == 2
    from defwam.rollout import RolloutRecord

    assert RolloutRecord.load(tmp_path / "r").config["policy"]["execute_steps"] == 8


def test_the_rig_takes_the_methods_defaults(dp3, tmp_path):
    """open_rig: partial views for DefWAM-partial (unless told), the method's / checkpoint's plan steps."""
    from defwam.model import DefWAM, DefWAMConfig, save_checkpoint
    from defwam.policy.factory import TaskMismatch, stamp_method
    from defwam.robot import RobotConfig, RobotModel
    from defwam.rollout.rig import open_rig

    torch.manual_seed(0)
    part = save_checkpoint(tmp_path / "part", DefWAM(DefWAMConfig(preset="tiny", horizon=4)),
                           extra={"data_config": {"task": "rope"}, "policy": {"execute_steps": 3}})
    assert stamp_method(part, "defwam-partial")
    robot = RobotModel(RobotConfig(kind="gripper"))
    rig = open_rig(part, "rope", robot=robot)
    assert rig.partial and rig.env_kwargs() == {"device": "cpu", "partial": True}
    assert rig.policy(1).cfg.execute_steps == 3 and rig.policy(1).cfg.seed == 1
    assert not open_rig(part, "rope", partial=False, robot=robot).partial
    assert open_rig(part, "rope", execute_steps=1, robot=robot).policy(0).cfg.execute_steps == 1
    base = open_rig(dp3, "rope", robot=robot)
    assert not base.partial and base.policy(0).cfg.execute_steps == 8 and base.policy_config(0).get("steer") is None
    with pytest.raises(TaskMismatch):
        open_rig(dp3, "granular")
    with pytest.raises(ValueError, match="execute_steps"):
        open_rig(dp3, "rope", execute_steps=0)


def _imports_in(path: Path) -> set[str]:
    mods = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            mods.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            mods.add(node.module)
    return mods


def test_the_policy_package_does_not_import_the_baselines():
    code = ("import sys, defwam.policy, defwam.policy.factory, defwam.policy.methods, defwam.policy.policy\n"
            "from defwam.policy import CheckpointInfo, from_checkpoint\n"
            "before = sorted(m for m in sys.modules if m.split('.')[:2] == ['defwam', 'baselines'])\n"
            "from defwam.policy.methods import get_method\n"
            "get_method('gc-dp3')\n"
            "after = sorted(m for m in sys.modules if m.split('.')[:2] == ['defwam', 'baselines'])\n"
            "print(before, after)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    # importing the policy package imports no baseline; the first look-up imports the (light) package only
    assert out.stdout.strip() == "[] ['defwam.baselines']", out.stdout
    # and no module of defwam/policy names defwam.baselines in an import, function-local ones included
    for f in sorted((ROOT / "defwam" / "policy").glob("*.py")):
        assert not any(m == "defwam.baselines" or m.startswith("defwam.baselines.") for m in _imports_in(f)), f
