"""defwam.config: the Config base (to_dict / from_dict / replace) of every config dataclass, and the
command-line flags generated from them (``defwam train``)."""

import argparse
import importlib
import json
import pkgutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pytest

from defwam.config import Config, add_config_args, config_from_args, field_docs

ROOT = Path(__file__).resolve().parents[1]


def _all_configs() -> list[type]:
    """Every Config subclass in defwam/ and app/ (each module imported, so a new config is found)."""
    import app
    import defwam

    for pkg in (defwam, app):
        for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            importlib.import_module(m.name)
    importlib.import_module("defwam.train").TrainConfig  # built on first use
    return [c for c in Config.registry() if c.__module__.startswith(("defwam.", "app."))]


def _json_round_trip(cfg):
    return type(cfg).from_dict(json.loads(json.dumps(cfg.to_dict())))


def test_every_config_round_trips_through_json():
    classes = _all_configs()
    names = {c.__name__ for c in classes}
    assert {"EnvConfig", "RopeConfig", "RobotConfig", "IKConfig", "DefWAMConfig", "PTv3Config", "TrainConfig",
            "PolicyConfig", "SteeringConfig", "PlayDatasetConfig", "DatagenConfig", "DiffusionConfig",
            "BaselineTrainConfig", "EvalConfig", "RolloutConfig", "CompareConfig"} <= names
    for cls in classes:
        cfg = cls()  # every config has defaults for all fields
        back = _json_round_trip(cfg)
        assert back == cfg, cls.__name__
        assert back.to_dict() == cfg.to_dict(), cls.__name__
        json.dumps(cfg.to_dict(), allow_nan=False)  # plain JSON types only
        with pytest.raises(ValueError, match=f"{cls.__name__}: unknown fields \\['not_a_field'\\]"):
            cls.from_dict({"not_a_field": 1})


def test_round_trip_of_nested_tuples_and_numpy_values():
    import defwam.train
    from defwam.data.dataset import PlayDatasetConfig
    from defwam.model.config import DefWAMConfig
    from defwam.policy.policy import PolicyConfig
    from defwam.robot import RobotConfig
    from defwam.sim import EnvConfig

    env = EnvConfig(task="granular", camera={"eye": (1.0, 0.5, 0.7)}, granular={"tray_center": (0.45, 0.02)})
    d = env.to_dict()
    assert d["camera"]["eye"] == [1.0, 0.5, 0.7] and isinstance(d["granular"]["tray_center"], list)
    back = _json_round_trip(env)
    assert back == env and back.camera.eye == (1.0, 0.5, 0.7) and back.granular.tray_center == (0.45, 0.02)
    rc = RobotConfig(links=("panda_hand", "panda_leftfinger", "panda_rightfinger", "panda_link7"))
    assert _json_round_trip(rc).links == rc.links
    tc = defwam.train.TrainConfig(model=DefWAMConfig(preset="tiny", head="wta", backbone_overrides={"enc_depths": (1, 1, 1)}),
                                  aug_center=(0.5, 0.0), betas=(0.8, 0.9))
    back = _json_round_trip(tc)
    assert back == tc or back.to_dict() == tc.to_dict()
    assert isinstance(back.model, DefWAMConfig) and back.aug_center == (0.5, 0.0) and back.betas == (0.8, 0.9)
    pc = PolicyConfig(steer=True, steering={"samples": 4}, mode_switch_margin=0.01)
    assert _json_round_trip(pc) == pc and _json_round_trip(pc).steering.samples == 4
    assert _json_round_trip(pc).mode_switch_margin == 0.01
    from defwam.data.generate import DatagenConfig

    dg = DatagenConfig(task="granular", noise_seed_offset=1000, env_overrides={"robot_num_points": 64})
    assert _json_round_trip(dg) == dg
    from defwam.rollout.loop import RolloutConfig

    ro = RolloutConfig(max_steps=30, settle_steps=0)
    assert _json_round_trip(ro) == ro
    ds = PlayDatasetConfig(horizon=np.int64(4), goal_final_prob=np.float32(0.5))  # numpy scalars -> plain JSON
    assert ds.to_dict()["horizon"] == 4 and type(ds.to_dict()["horizon"]) is int
    assert type(ds.to_dict()["goal_final_prob"]) is float


def test_replace_validates():
    from defwam.sim import RopeConfig

    rc = RopeConfig()
    assert rc.replace(drag=2.0).drag == 2.0 and rc.drag == 1.0
    with pytest.raises(ValueError, match="rope.drag"):
        rc.replace(drag=-1.0)


@pytest.mark.parametrize("name", ["rope", "rope-hang", "granular"])
def test_shipped_checkpoint_configs_load_unchanged(name):
    """config.json written by older code (fewer fields): every saved value survives from_dict -> to_dict."""
    import defwam.train
    from defwam.model.config import DefWAMConfig

    raw = json.loads((ROOT / "static" / "checkpoints" / name / "config.json").read_text())
    m = DefWAMConfig.from_dict(raw["model_config"]).to_dict()
    assert {k: m[k] for k in raw["model_config"]} == raw["model_config"]
    t = defwam.train.TrainConfig.from_dict(raw["train_config"]).to_dict()
    assert {k: t[k] for k in raw["train_config"] if k != "model"} == {k: v for k, v in raw["train_config"].items() if k != "model"}


# ---------------------------------------------------------------------- flags from dataclasses
@dataclass
class _Demo(Config):
    """A config for the flag tests.

    Attributes:
        steps: optimisation steps.
        lr: peak learning
            rate (AdamW).
        name, tag: two strings.
        mode: one of the modes.
        limit: optional cap.
        fast: go fast.
        shuffle: shuffle each epoch.
        augment: augment samples.
        center: (x, y) centre.
        extra: not on the command line.
    """

    steps: int = 10
    lr: float = 1e-3
    name: str = "a"
    tag: str = "t"
    mode: Literal["x", "y"] = "x"
    limit: int | None = None
    fast: bool = False
    shuffle: bool = True
    augment: bool = True
    center: tuple[float, float] = (0.5, 0.0)
    extra: dict = field(default_factory=dict)
    documented: int = 0
    """From a field docstring."""


def _parser(**kw):
    p = argparse.ArgumentParser(prog="demo")
    add_config_args(p, _Demo, skip={"extra"}, names={"augment": "--no-augment", "steps": "--num-steps"}, **kw)
    return p


def test_field_docs_from_attributes_and_field_docstrings():
    docs = field_docs(_Demo)
    assert docs["lr"] == "peak learning rate (AdamW)." and docs["name"] == docs["tag"] == "two strings."
    assert docs["documented"] == "From a field docstring."


def test_flags_defaults_and_types():
    p = _parser()
    args = p.parse_args([])
    cfg = config_from_args(args, _Demo)
    assert cfg == _Demo()
    args = p.parse_args(["--num-steps", "5", "--lr", "0.5", "--mode", "y", "--limit", "3", "--fast", "--no-shuffle",
                         "--no-augment", "--center", "0.1", "0.2"])
    assert args.num_steps == 5 and args.no_augment is True  # the attribute is the flag's name
    cfg = config_from_args(args, _Demo, extra={"k": 1})
    assert cfg == _Demo(steps=5, lr=0.5, mode="y", limit=3, fast=True, shuffle=False, augment=False,
                        center=(0.1, 0.2), extra={"k": 1})
    with pytest.raises(SystemExit):
        p.parse_args(["--mode", "z"])  # Literal -> choices
    help_text = p.format_help()
    assert "optimisation steps (default 10)" in help_text and "--shuffle, --no-shuffle" in help_text
    assert "--extra" not in help_text and "--augment" not in help_text.replace("--no-augment", "")


def test_cli_defaults_prefix_and_errors():
    p = argparse.ArgumentParser()
    add_config_args(p, _Demo, prefix="demo_", only=["steps", "shuffle"], defaults={"steps": 7, "shuffle": False})
    args = p.parse_args([])
    assert config_from_args(args, _Demo, prefix="demo_") == _Demo(steps=7, shuffle=False)
    assert p.parse_args(["--demo-shuffle"]).demo_shuffle is True
    with pytest.raises(ValueError, match="no flags for _Demo"):
        config_from_args(args, _Demo)  # no prefix: those flags were never added
    with pytest.raises(ValueError, match="extra .* has no command-line form"):
        add_config_args(argparse.ArgumentParser(), _Demo)
    with pytest.raises(ValueError, match="has no fields \\['nope'\\]"):
        add_config_args(argparse.ArgumentParser(), _Demo, skip={"extra"}, defaults={"nope": 1})


def test_train_cli_defaults_are_the_documented_ones():
    """``defwam train`` keeps its own defaults (README: wta head, 6 modes, step-scaled flow, relabelling)."""
    from defwam.cli import build_parser
    from defwam.data.dataset import PlayDatasetConfig
    from defwam.model.config import DefWAMConfig

    import defwam.train

    args = build_parser().parse_args(["train", "--data", "d", "--out", "o"])
    m = config_from_args(args, DefWAMConfig)
    assert m == DefWAMConfig(head="wta", num_modes=6, step_scaled_flow=True, global_context=True,
                             robot_relative_weight=4.0, mode_loss_weight=0.5, coord_fourier=6, contact_features=True)
    assert config_from_args(build_parser().parse_args(["train", "--data", "d", "--out", "o", "--coord-fourier", "0"]),
                            DefWAMConfig).coord_fourier == 0
    assert not config_from_args(build_parser().parse_args(["train", "--data", "d", "--out", "o", "--no-contact-features"]),
                                DefWAMConfig).contact_features
    t = config_from_args(args, defwam.train.TrainConfig, model=m)
    assert t == defwam.train.TrainConfig(model=m) and (t.steps, t.batch_size, t.augment, t.amp) == (20000, 16, True, True)
    d = config_from_args(args, PlayDatasetConfig)
    assert (d.goal_final_prob, d.goal_release_prob, d.rest_start, d.history_dropout) == (1.0, 0.5, True, 0.2)
    d = config_from_args(build_parser().parse_args(["train", "--data", "d", "--out", "o", "--goal-final-prob", "0.5"]),
                         PlayDatasetConfig)
    assert d.goal_final_prob == 0.5  # the sub-goal mixture stays one flag away
    args = build_parser().parse_args(["train", "--data", "d", "--out", "o", "--workers", "2", "--no-augment",
                                      "--no-global-context", "--head", "regression", "--no-rest-start"])
    assert (args.workers, args.no_augment) == (2, True)  # the names the baselines' run_cli reads
    t = config_from_args(args, defwam.train.TrainConfig, model=config_from_args(args, DefWAMConfig))
    assert (t.num_workers, t.augment, t.model.global_context, t.model.head) == (2, False, False, "regression")
    assert config_from_args(args, PlayDatasetConfig).rest_start is False


def _cli_flags(module: str) -> tuple[argparse.ArgumentParser, dict]:
    """A subcommand's parser and its options: flag -> (default, type name or the action's kind, required)."""
    p = argparse.ArgumentParser()
    importlib.import_module(module).add_arguments(p)
    flags = {}
    for a in p._actions:
        if a.option_strings and "-h" not in a.option_strings:
            kind = "switch" if a.nargs == 0 else getattr(a.type, "__name__", "str")
            flags["/".join(a.option_strings)] = (a.default, kind, a.required)
    return p, flags


# ``defwam rollout`` / ``defwam eval``: every flag with its name, type and default as scripts use them
# (tools/gpu_pipeline.sh, bench/, README); the generated ones must not drift from these.
_STEERING_FLAGS = {"--steer": (False, "switch", False), "--samples": (8, "int", False), "--sigma": (0.01, "float", False),
                   "--depth": (2, "int", False), "--advance": (None, "int", False),
                   "--robot-margin": (0.01, "float", False), "--scene-margin": (0.006, "float", False),
                   "--ignore-current-contacts": (False, "switch", False)}
_POLICY_FLAGS = {"--seed": (0, "int", False), "--max-steps": (None, "int", False), "--patience": (40, "int", False),
                 "--execute-steps": (None, "int", False), "--num-scene-points": (None, "int", False),
                 "--num-goal-points": (None, "int", False), "--subgoal-distance": (None, "float", False),
                 "--partial": (False, "switch", False),
                 "--device": ("cpu", "str", False), "--sim-device": (None, "str", False),
                 "--threads": (None, "int", False)}
ROLLOUT_FLAGS = {"--task": (None, "str", True), "--checkpoint": (None, "str", True), "--goal": (None, "str", False),
                 "--goal-preset": (None, "str", False), "--data": (None, "str", False), "--episode": (0, "int", False),
                 "--out": (None, "str", False), **_STEERING_FLAGS, **_POLICY_FLAGS}
EVAL_FLAGS = {"--task": (None, "str", True), "--checkpoint": (None, "str", True), "--data": (None, "str", True),
              "--out": (None, "str", True), "--trials": (30, "int", False), "--val-fraction": (None, "float", False),
              "--split-seed": (None, "int", False), "--pairs": (None, "int", False), "--all-goals": (False, "switch", False),
              "--batch": (1, "int", False), "--filmstrip-trials": (4, "int", False), "--no-records": (False, "switch", False),
              "--no-progress": (False, "switch", False), **_STEERING_FLAGS, **_POLICY_FLAGS}


def test_rollout_cli_flags_are_pinned_and_build_the_configs():
    from defwam.policy.config import PolicyConfig, SteeringConfig
    from defwam.rollout.loop import RolloutConfig

    p, flags = _cli_flags("defwam.rollout.cli")
    assert flags == ROLLOUT_FLAGS
    args = p.parse_args(["--task", "rope", "--checkpoint", "c"])
    assert config_from_args(args, SteeringConfig) == SteeringConfig()
    assert config_from_args(args, RolloutConfig) == RolloutConfig()
    assert args.execute_steps is None and (args.seed, args.device) == (PolicyConfig().seed, PolicyConfig().device)
    args = p.parse_args(["--task", "rope", "--checkpoint", "c", "--steer", "--samples", "4", "--advance", "1",
                         "--ignore-current-contacts", "--seed", "3", "--max-steps", "7", "--patience", "0",
                         "--execute-steps", "5", "--device", "cuda", "--subgoal-distance", "0.04"])
    assert config_from_args(args, SteeringConfig, seed=args.seed) == SteeringConfig(
        samples=4, advance=1, ignore_current_contacts=True, seed=3)
    assert config_from_args(args, RolloutConfig) == RolloutConfig(max_steps=7, patience=0)
    assert (args.steer, args.execute_steps, args.device, args.subgoal_distance) == (True, 5, "cuda", 0.04)


def test_eval_cli_flags_are_pinned_and_build_the_configs():
    from defwam.eval.harness import EvalConfig
    from defwam.policy.config import SteeringConfig

    p, flags = _cli_flags("defwam.eval.cli")
    assert flags == EVAL_FLAGS
    base = ["--task", "rope", "--checkpoint", "c", "--data", "d", "--out", "o"]
    args = p.parse_args(base)
    assert config_from_args(args, EvalConfig, data="d") == EvalConfig(data="d")
    assert config_from_args(args, SteeringConfig) == SteeringConfig()
    args = p.parse_args(base + ["--trials", "3", "--no-records", "--pairs", "2", "--batch", "4", "--seed", "9",
                                "--filmstrip-trials", "0", "--val-fraction", "0.2", "--sigma", "0.02"])
    assert config_from_args(args, EvalConfig, data="d") == EvalConfig(
        trials=3, save_records=False, pairs=2, batch=4, seed=9, filmstrip_trials=0, val_fraction=0.2, data="d")
    assert (args.no_records, config_from_args(args, SteeringConfig).sigma) == (True, 0.02)


DATAGEN_FLAGS = {"--task/--env": (None, "str", False), "--episodes": (None, "int", False), "--out": (None, "str", False),
                 "--seed": (0, "int", False), "--workers": (1, "int", False), "--device": ("cpu", "str", False),
                 "--steps": (100, "int", False), "--action-noise": (0.0, "float", False),
                 "--action-noise-corr": (0.8, "float", False), "--batch": (1, "int", False),
                 "--partial": (False, "switch", False), "--home-start": (False, "switch", False),
                 "--hang-share": (0.7, "float", False), "--threads": (1, "int", False),
                 "--no-progress": (False, "switch", False), "--stats": (None, "str", False),
                 "--plot": (None, "str", False), "--json": (False, "switch", False),
                 "--policy": (None, "_json_object", False)}


def test_datagen_cli_flags_are_pinned_and_build_the_config():
    from defwam.data.generate import DatagenConfig

    p, flags = _cli_flags("defwam.data.cli")
    assert flags == DATAGEN_FLAGS
    args = p.parse_args([])
    assert config_from_args(args, DatagenConfig) == DatagenConfig()
    assert p.parse_args(["--env", "rope-hang"]).task == p.parse_args(["--task", "rope-hang"]).task == "rope-hang"
    args = p.parse_args(["--task", "granular", "--episodes", "5", "--out", "o", "--seed", "2", "--workers", "3",
                         "--steps", "20", "--action-noise", "0.01", "--batch", "2", "--partial", "--home-start",
                         "--hang-share", "0.3", "--threads", "2"])
    assert config_from_args(args, DatagenConfig, task=args.task, episodes=args.episodes, out=args.out,
                            random_start=not args.home_start) == DatagenConfig(
        task="granular", episodes=5, out="o", seed=2, workers=3, steps=20, action_noise=0.01, batch=2, partial=True,
        random_start=False, hang_share=0.3, threads=2)


def test_field_docs_reads_field_lines_without_an_attributes_heading():
    from defwam.policy.config import SteeringConfig

    docs = field_docs(SteeringConfig)  # "samples: K, ..." lines, continuation lines indented
    assert set(docs) == {f for f in SteeringConfig.__dataclass_fields__}
    assert docs["samples"].startswith("K, number of perturbed histories") and "(the paper counts all)" in docs["ignore_current_contacts"]


COMPARE_FLAGS = {"--task": (None, "str", True), "--methods": (None, "str", True), "--data": (None, "str", True),
                 "--out": (None, "str", True), "--trials": (30, "int", False), "--seed": (0, "int", False),
                 "--pairs": (None, "int", False), "--batch": (1, "int", False), "--val-fraction": (None, "float", False),
                 "--split-seed": (None, "int", False), "--all-goals": (False, "switch", False),
                 "--max-steps": (None, "int", False), "--patience": (40, "int", False), "--samples": (8, "int", False),
                 "--sigma": (0.01, "float", False), "--depth": (2, "int", False),
                 "--ignore-current-contacts": (False, "switch", False), "--device": ("cpu", "str", False),
                 "--sim-device": (None, "str", False), "--threads": (None, "int", False),
                 "--records": (False, "switch", False), "--no-progress": (False, "switch", False)}


def test_compare_cli_flags_are_pinned_and_build_the_config():
    from defwam.baselines.compare import CompareConfig

    p, flags = _cli_flags("defwam.baselines.compare")
    assert flags == COMPARE_FLAGS
    base = ["--task", "rope", "--methods", "a=b", "--data", "d", "--out", "o"]
    assert config_from_args(p.parse_args(base), CompareConfig, data="d") == CompareConfig(data="d")
    args = p.parse_args(base + ["--trials", "2", "--records", "--sim-device", "cpu", "--max-steps", "7", "--sigma", "0.5"])
    assert config_from_args(args, CompareConfig, data="d") == CompareConfig(
        data="d", trials=2, save_records=True, sim_device="cpu", max_steps=7)
    assert (args.records, args.sigma) == (True, 0.5)


def test_a_command_line_builds_only_its_own_subcommand():
    """``defwam X ...`` adds only X's flags (the other stages' configs are not imported: ``--help`` stays fast)."""
    from defwam.cli import COMMANDS, build_parser

    p = build_parser(only="datagen")
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == set(COMMANDS)
    assert p.parse_args(["datagen", "--seed", "3"]).seed == 3
    assert sub.choices["eval"]._actions[1:] == []  # listed, no flags
    assert vars(build_parser().parse_args(["datagen"])) == vars(p.parse_args(["datagen"]))
