"""Tests of dit_policy.config: schema + YAML + CLI overrides -> validated dataclasses, one-line errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml
from omegaconf import DictConfig

from dit_policy.config import (
    Config,
    ConfigError,
    DataConfig,
    DiTConfig,
    PolicyConfig,
    TrainConfig,
    config_from_dict,
    load_config,
    to_yaml,
)

REPO = Path(__file__).resolve().parents[1]
DEBUG_YAML = REPO / "configs" / "debug.yaml"
DEFAULT_YAML = REPO / "configs" / "default.yaml"


def _assert_all_dataclasses(obj) -> None:
    """Every nested config node is a dataclass instance, never a DictConfig."""
    assert dataclasses.is_dataclass(obj) and not isinstance(obj, type)
    assert not isinstance(obj, DictConfig)
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        assert not isinstance(value, DictConfig), f.name
        if dataclasses.is_dataclass(value):
            _assert_all_dataclasses(value)


def test_overrides_give_dataclasses() -> None:
    cfg = load_config(DEBUG_YAML, ["train.steps=7", "policy.dit.width=48", "data.generate.tasks=[reach-v3]"])
    assert type(cfg) is Config
    assert type(cfg.train) is TrainConfig and type(cfg.policy) is PolicyConfig
    assert type(cfg.policy.dit) is DiTConfig and type(cfg.data) is DataConfig
    _assert_all_dataclasses(cfg)
    assert cfg.train.steps == 7
    assert cfg.policy.dit.width == 48
    assert cfg.data.generate.tasks == ["reach-v3"] and type(cfg.data.generate.tasks) is list
    # YAML values survive where not overridden; schema defaults fill the rest
    assert cfg.name == "debug" and cfg.policy.obs_horizon == 2 and cfg.policy.action_horizon == 8
    assert cfg.train.weight_decay == TrainConfig().weight_decay


def test_no_path_gives_schema_defaults() -> None:
    assert load_config() == Config()


def test_overrides_beat_yaml() -> None:
    cfg = load_config(DEBUG_YAML, ["name=other", "policy.action_horizon=12", "policy.action_exec=12"])
    assert cfg.name == "other"
    assert (cfg.policy.action_horizon, cfg.policy.action_exec) == (12, 12)
    assert cfg.run_dir == Path("runs") / "other"


@pytest.mark.parametrize(
    "override, key",
    [
        ("train.stepz=3", "train.stepz"),
        ("policy.dit.sizez=tiny", "policy.dit.sizez"),
        ("data.generate.episodez=3", "data.generate.episodez"),
        ("nonsense=1", "nonsense"),
    ],
)
def test_unknown_key_names_full_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(DEBUG_YAML, [override])
    assert f"'{key}'" in str(info.value)
    assert "\n" not in str(info.value)


def test_unknown_key_in_yaml_names_full_key(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("train:\n  stepz: 3\n")
    with pytest.raises(ConfigError, match=r"'train\.stepz'"):
        load_config(path)


@pytest.mark.parametrize(
    "override, key",
    [
        ("train.steps=abc", "train.steps"),
        ("train.lr=fast", "train.lr"),
        ("policy.obs_horizon=1.5", "policy.obs_horizon"),
    ],
)
def test_wrong_type_names_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(DEBUG_YAML, [override])
    assert f"'{key}'" in str(info.value)


def test_action_exec_beyond_horizon() -> None:
    with pytest.raises(ConfigError, match=r"'policy\.action_exec'"):
        load_config(DEBUG_YAML, ["policy.action_exec=9"])  # debug: action_horizon=8
    with pytest.raises(ConfigError, match=r"'policy\.action_exec'"):
        load_config(DEBUG_YAML, ["policy.action_horizon=3"])  # debug: action_exec=4
    assert load_config(DEBUG_YAML, ["policy.action_exec=8"]).policy.action_exec == 8


@pytest.mark.parametrize(
    "override, key",
    [
        ("data.state_norm=zscore", "data.state_norm"),
        ("data.shuffle_buffer=0", "data.shuffle_buffer"),
        ("policy.type=transformer", "policy.type"),
        ("policy.lang_dropout=1.0", "policy.lang_dropout"),
        ("policy.num_inference_steps=101", "policy.num_inference_steps"),
        ("policy.guidance_scale=2.0", "policy.guidance_scale"),  # guidance needs lang_dropout > 0
        ("train.lr=0", "train.lr"),
        ("train.mixed_precision=fp8", "train.mixed_precision"),
        ("train.ema_decay=1.0", "train.ema_decay"),
        ("train.stop_at=0", "train.stop_at"),  # was read as "no stop_at" and ran on
        ("train.stop_at=-2", "train.stop_at"),  # was a run of no steps
        ("train.min_lr_ratio=-0.5", "train.min_lr_ratio"),  # the cosine would end at a negative lr
        ("train.min_lr_ratio=1.5", "train.min_lr_ratio"),  # ... or rise
        ("train.keep_checkpoints=-1", "train.keep_checkpoints"),  # kept everything
        ("train.warmup_steps=-1", "train.warmup_steps"),
        ("data.max_corrupt_fraction=1.5", "data.max_corrupt_fraction"),
        ("data.max_corrupt_fraction=-0.1", "data.max_corrupt_fraction"),
        ("data.generate.options.state_layout=objects", "data.generate.options.state_layout"),
        # an ogbench layout, not metaworld's
        ("data.generate.options.state_layout=relative", "data.generate.options.state_layout"),
        ("data.segment_start_weight=0", "data.segment_start_weight"),
        # ogbench options (debug.yaml is metaworld)
        ("data.generate.options.oracle=markov", "data.generate.options.oracle"),
        ("data.generate.options.action_noise=0.1", "data.generate.options.action_noise"),
        ("data.generate.options.extra_steps=-1", "data.generate.options.extra_steps"),
        ("data.generate.options.extra_steps=two", "data.generate.options.extra_steps"),  # a type error
        # keys that moved into the generators' options name their new place
        ("data.generate.oracle=markov", "data.generate.oracle"),
        ("data.generate.state_layout=proprio", "data.generate.state_layout"),
        ("logger=tensorboard", "logger"),
        ("name=a/b", "name"),
    ],
)
def test_out_of_range_values_name_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(DEBUG_YAML, [override])
    assert str(info.value).startswith(f"config key '{key}'")


def test_config_error_is_value_error() -> None:
    assert issubclass(ConfigError, ValueError)


def test_malformed_override_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="train.steps"):
        load_config(DEBUG_YAML, ["train.steps"])
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError, match="nope.yaml"):
        load_config(missing)


def test_repo_configs_load() -> None:
    debug = load_config(DEBUG_YAML)
    assert debug.name == "debug" and debug.logger == "none"
    assert debug.policy.dit.size == "tiny" and debug.policy.obs_horizon == 2
    assert debug.policy.action_exec <= debug.policy.action_horizon
    assert debug.data.generate.tasks == ["reach-v3", "drawer-close-v3"]
    default = load_config(DEFAULT_YAML)
    assert default.name == "mt10_default"
    assert default.policy.dit.size == "s" and default.policy.action_horizon == 16
    assert default.eval.after_train is True
    _assert_all_dataclasses(debug)
    _assert_all_dataclasses(default)


def test_yaml_round_trip() -> None:
    cfg = load_config(DEBUG_YAML, ["train.steps=11", "data.generate.tasks=[reach-v3]"])
    back = config_from_dict(yaml.safe_load(to_yaml(cfg)))
    assert back == cfg
    _assert_all_dataclasses(back)


def test_generate_options_are_the_generators_own() -> None:
    """data.generate.options is the source's own Options dataclass (defaults filled in, the YAML's values kept),
    and the same dataclass gives `dit-data generate SOURCE` its flags, defaults and checks."""
    from data_tools import metaworld_gen, ogbench_gen
    from data_tools.cli import build_parser
    from data_tools.generate import options_from_args
    from dit_policy.data.generators import generator_options

    scene = load_config(REPO / "configs" / "ogbench_scene.yaml")
    assert scene.data.generate.options == {"subtasks_per_episode": 4, "oracle": "markov", "action_noise": 0.2}
    assert generator_options("ogbench", scene.data.generate.options) == ogbench_gen.Options(
        oracle="markov", action_noise=0.2)
    assert load_config(DEBUG_YAML).data.generate.options == {}  # no metaworld default leaks into other sources
    assert generator_options("metaworld", {}) == metaworld_gen.Options()
    back = config_from_dict(yaml.safe_load(to_yaml(scene)))
    assert back.data.generate.options == scene.data.generate.options

    parser = build_parser()
    args = parser.parse_args(["generate", "ogbench", "--episodes", "1", "--out", "x", "--oracle", "markov",
                              "--action-noise", "0.2", "--state", "relative"])
    assert options_from_args(ogbench_gen.Options, args) == ogbench_gen.Options(
        oracle="markov", action_noise=0.2, state_layout="relative")
    suite_args = parser.parse_args(["generate", "ogbench-scene", "--episodes", "1", "--out", "x"])
    assert options_from_args(ogbench_gen.Options, suite_args).env == "scene"  # fixed by the suite, no flag
    bad = parser.parse_args(["generate", "ogbench", "--episodes", "1", "--out", "x", "--action-noise", "2"])
    with pytest.raises(ConfigError, match=r"^config key 'data\.generate\.options\.action_noise': must be in"):
        options_from_args(ogbench_gen.Options, bad)
    for bad_value, message in (({"subtasks_per_episode": 0}, "subtasks_per_episode': must be >= 1"),
                               ({"env": "cube"}, "env': must be one of"),
                               ({"action_noise": -0.1}, r"action_noise': must be in \[0\.0, 1\.0\]")):
        with pytest.raises(ConfigError, match=message):  # each field's metadata bounds, checked by check_fields
            ogbench_gen.Options(**bad_value)
    args.overrides = ["subtasks_per_episode=2", "oracle=plan"]  # KEY=VALUE after the flags beat them
    assert options_from_args(ogbench_gen.Options, args) == ogbench_gen.Options(
        oracle="plan", action_noise=0.2, state_layout="relative", subtasks_per_episode=2)
    args.overrides = ["oracel=plan"]
    with pytest.raises(ConfigError, match=r"^config key 'data\.generate\.options\.oracel'"):
        options_from_args(ogbench_gen.Options, args)


def test_config_from_dict_rejects_unknown_key() -> None:
    with pytest.raises(ConfigError, match=r"'policy\.horizon'"):
        config_from_dict({"policy": {"horizon": 3}})


def test_one_eval_schema_for_training_dit_eval_and_evaluate() -> None:
    """A training run's eval section is the evaluation schema (EvalOptions) plus after_train and suite; the
    same range check guards every way in: a train override, EvalOptions itself and dit-eval's flags."""
    from dit_policy.eval import cli
    from dit_policy.eval.suite import EvalOptions
    from dit_policy.eval.suites import get_suite

    cfg = load_config(DEBUG_YAML, ["eval.videos=1", "eval.video_size=96", "eval.max_concurrent=4"])
    assert isinstance(cfg.eval, EvalOptions)
    assert (cfg.eval.videos, cfg.eval.video_size, cfg.eval.max_concurrent) == (1, 96, 4)
    with pytest.raises(ConfigError) as from_train:
        load_config(DEBUG_YAML, ["eval.seed=200"])
    with pytest.raises(ConfigError) as direct:
        EvalOptions(seed=200)
    assert str(from_train.value) == str(direct.value) == "config key 'eval.seed': must be in [0, 99) (got 200)"
    args = cli.build_parser().parse_args(["--policy", "expert", "--seed", "200"])
    with pytest.raises(SystemExit, match=r"^dit-eval: error: --seed must be in \[0, 99\) \(got 200\)$"):
        cli.options_from_args(args, get_suite("metaworld-mt10"))
    # flags and eval.KEY=VALUE overrides build the same dataclass; overrides come last
    args = cli.build_parser().parse_args(["--policy", "expert", "--seed", "3", "--no-heldout", "--tasks",
                                          "reach-v3", "eval.seed=4", "eval.video_fps=12"])
    opts = cli.options_from_args(args, get_suite("metaworld-mt10"))
    assert (opts.seed, opts.heldout, opts.swap, opts.tasks, opts.video_fps) == (4, False, True, ["reach-v3"], 12)
    assert opts.episodes_per_task == EvalOptions.episodes_per_task and opts.checkpoint == "expert"


@pytest.mark.parametrize(("options", "key"), [
    ({"episodes_per_task": 0}, "eval.episodes_per_task"), ({"workers": 0}, "eval.workers"),
    ({"calvin_chains": -1}, "eval.calvin_chains"), ({"max_steps": 0}, "eval.max_steps"),
    ({"videos": 11}, "eval.videos"), ({"tasks": []}, "eval.tasks"), ({"tasks": ["a", "a"]}, "eval.tasks"),
    ({"perturb": ["lan", "lan"]}, "eval.perturb"), ({"video_fps": 0}, "eval.video_fps"),
])
def test_eval_options_name_the_bad_key(options: dict, key: str) -> None:
    from dit_policy.eval.suite import EvalOptions

    with pytest.raises(ConfigError, match=rf"^config key '{key}': "):
        EvalOptions(**options)


def test_dit_eval_refuses_a_bad_override() -> None:
    from dit_policy.eval import cli

    with pytest.raises(SystemExit, match=r"^dit-eval: error: config key 'eval.sed': .*Did you mean"):
        cli.run(["--policy", "expert", "eval.sed=3"])
    with pytest.raises(SystemExit, match=r"^dit-eval: error: override 'seed=3' must be eval.KEY=VALUE"):
        cli.run(["--policy", "expert", "seed=3"])


def test_train_refuses_eval_options_the_suite_cannot_honour() -> None:
    from dit_policy.training.loop import check_eval

    cfg = load_config(DEBUG_YAML, ["eval.after_train=true", "eval.calvin_chains=5"])
    with pytest.raises(ConfigError, match="config key 'eval': suite 'metaworld-mt10' has no CALVIN-protocol chains"):
        check_eval(cfg)
    check_eval(load_config(DEBUG_YAML, ["eval.after_train=true", "eval.videos=1"]))  # out_dir: the run's eval/
