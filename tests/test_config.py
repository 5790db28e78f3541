"""Strict configs: unknown keys and wrong types are rejected naming the key."""

import subprocess
import sys
import textwrap
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Literal, Optional

import pytest

from umvs import config
from umvs.errors import ConfigError


@dataclass(frozen=True)
class Inner:
    lr: float = 1e-3
    milestones: tuple[int, ...] = (2, 4)


@dataclass(frozen=True)
class Outer:
    name: str = "run"
    backbone: Literal["mvsnet", "casmvsnet"] = "mvsnet"
    workers: int = 2
    amp: bool = False
    limit: Optional[int] = None
    optim: Inner = field(default_factory=Inner)


def test_roundtrip_through_dict_and_yaml(tmp_path):
    cfg = Outer(name="a", limit=3, optim=Inner(lr=0.5, milestones=(1,)))
    assert config.from_dict(Outer, config.to_dict(cfg)) == cfg
    path = config.save_yaml(cfg, tmp_path / "c.yaml")
    assert config.load_yaml(Outer, path) == cfg


@pytest.mark.parametrize(
    "data, key",
    [
        ({"nmae": "x"}, "nmae"),
        ({"optim": {"lrr": 1}}, "optim.lrr"),
        ({"workers": "2"}, "workers"),
        ({"workers": 2.5}, "workers"),
        ({"amp": 1}, "amp"),
        ({"backbone": "resnet"}, "backbone"),
        ({"optim": {"milestones": [1, "x"]}}, "optim.milestones[1]"),
        ({"optim": 3}, "optim"),
    ],
)
def test_rejections_name_the_key(data, key):
    with pytest.raises(ConfigError) as info:
        config.from_dict(Outer, data)
    assert info.value.field == key
    assert key in str(info.value)


def test_yaml_source_is_named(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("optim:\n  lr: fast\n")
    with pytest.raises(ConfigError, match="bad.yaml.*optim.lr"):
        config.load_yaml(Outer, path)


def test_replace_merges_nested_and_checks():
    cfg = config.replace(Outer(), optim={"lr": 0.1})
    assert cfg.optim.lr == 0.1 and cfg.optim.milestones == (2, 4)
    with pytest.raises(ConfigError):
        config.replace(Outer(), workers="many")


def test_flatten_for_mlflow():
    assert config.flatten({"a": {"b": 1, "c": {"d": 2}}, "e": 3}) == {"a.b": 1, "a.c.d": 2, "e": 3}


def test_int_accepted_as_float():
    assert config.from_dict(Inner, {"lr": 1}).lr == 1.0


@dataclass(frozen=True)
class Checked:
    rate: float = 0.5

    def __post_init__(self):
        if not 0 <= self.rate < 1:
            raise ConfigError("rate", "a number in [0, 1)", self.rate)


@dataclass(frozen=True)
class Holder:
    dropout: Checked = field(default_factory=Checked)


def test_component_checks_get_the_dotted_key():
    with pytest.raises(ConfigError) as info:
        config.from_dict(Holder, {"dropout": {"rate": 2.0}})
    assert info.value.field == "dropout.rate"


# --------------------------------------------------------------------------- the project's configs

#: The repository root (``jobs`` and ``umvs`` import from there).
ROOT = Path(__file__).resolve().parents[1]

#: Modules that reading a config must not load.
HEAVY_MODULES = ("torch", "open3d", "ray", "mlflow", "cv2")


def test_reading_pipeline_configs_imports_no_heavy_module(tmp_path):
    """Every shipped pipeline YAML, every stage's TrainConfig built from it as the
    jobs build it (:func:`jobs.common.stage_config`), and every training preset: all
    read without torch, open3d, Ray, MLflow or OpenCV (checked in a fresh interpreter)."""
    (tmp_path / "data" / "test").mkdir(parents=True)
    code = textwrap.dedent(
        f"""
        import sys
        from jobs.common import stage_config
        from jobs.config import CONFIG_DIR, load_pipeline_config
        from umvs.config import replace
        from umvs.train import config as train_config

        paths = sorted(CONFIG_DIR.glob("*.yaml"))
        for path in paths:
            pipeline = replace(load_pipeline_config(path), data={str(tmp_path / "data")!r}, out={str(tmp_path / "out")!r})
            for stage in train_config.STAGES:
                stage_config(pipeline, stage)
        for name in train_config._PRESETS:
            for stage in train_config.STAGES:
                train_config.preset(name, stage)
        print(len(paths), sorted(m for m in {HEAVY_MODULES!r} if m in sys.modules))
        """
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    count, loaded = result.stdout.strip().split(" ", 1)
    assert int(count) >= 1 and loaded == "[]"


def test_stage_names_agree_everywhere():
    """The stage names live in umvs.train.config; what restates them must agree."""
    from jobs.config import StageOverrides
    from umvs.train.config import DEPTH_STAGES, FLOW_DEPTH_STAGES, STAGES
    from umvs.train.stages import TASKS, PretrainTask

    assert [f.name for f in fields(StageOverrides)] == list(STAGES)
    assert list(TASKS) == list(STAGES)
    assert DEPTH_STAGES == tuple(stage for stage in STAGES if stage != "flow")
    # L_fc is PretrainTask's (and its subclasses'): those stages need flows
    assert {stage for stage, task in TASKS.items() if issubclass(task, PretrainTask)} == set(FLOW_DEPTH_STAGES)


def test_backbone_scales_are_the_classes():
    from umvs.models import BACKBONES
    from umvs.models.casmvsnet import CasMVSNet
    from umvs.models.config import STAGE_SCALES, stage_scales
    from umvs.models.mvsnet import MVSNet

    assert set(BACKBONES) == set(STAGE_SCALES)
    assert MVSNet.stage_scales == stage_scales("mvsnet") == (0.25,)
    assert CasMVSNet.stage_scales == stage_scales("casmvsnet") == (0.25, 0.5, 1.0)
    with pytest.raises(ConfigError, match="model.name"):
        stage_scales("resnet")


#: Worker-group restarts per stage that each shipped pipeline YAML gets: 1 where it
#: runs on one machine, 3 on a cluster.
MAX_FAILURES = {"tiny_cpu": 1, "micro": 1, "mvsnet_dtu": 3, "casmvsnet_dtu": 3}


def test_every_stage_of_every_recipe_retries_failed_workers():
    from jobs.config import CONFIG_DIR, load_pipeline_config
    from umvs.train.config import _PRESETS, STAGES, preset

    assert {path.stem for path in CONFIG_DIR.glob("*.yaml")} == set(MAX_FAILURES)
    for name, retries in MAX_FAILURES.items():
        configs = load_pipeline_config(name).stage_configs()
        assert {stage: configs[stage].runtime.max_failures for stage in STAGES} == dict.fromkeys(STAGES, retries), name
    assert {name: preset(name).runtime.max_failures for name in _PRESETS} == {"tiny_cpu": 1, "mvsnet_dtu": 3, "casmvsnet_dtu": 3}


def test_the_tradeoff_drops_are_shares_each_given_once():
    from jobs.config import load_pipeline_config, parse_settings

    pipeline = load_pipeline_config("micro")
    assert pipeline.evaluate.tradeoff_drops == (0.0, 0.5)
    assert config.replace(pipeline, **parse_settings(["evaluate.tradeoff_drops=[]"])).evaluate.tradeoff_drops == ()
    for value, expected in (("[0.2, 1]", r"shares of a view's pixels in \[0, 1\)"), ("[0.2, 0.2]", "each share once")):
        with pytest.raises(ConfigError, match=expected) as info:
            config.replace(pipeline, **parse_settings([f"evaluate.tradeoff_drops={value}"]))
        assert info.value.field == "evaluate.tradeoff_drops"


def test_post_training_must_read_its_images_at_pre_trainings_size():
    """Its pseudo labels and flow cache are made at pre-training's size: a different one
    failed at post-training's first step, after the chain's other steps had run."""
    from jobs.config import load_pipeline_config, parse_settings

    pipeline = load_pipeline_config("tiny_cpu")
    half = "stages.pretrain.data.train.max_size=[80,64]"
    with pytest.raises(ConfigError, match=r"pre-training's training image size \(resize_to None, max_size \[80, 64\]") as info:
        config.replace(pipeline, **parse_settings([half]))
    assert info.value.field == "stages.posttrain.data.train.max_size" and "got [160, 128]" in str(info.value)
    both = config.replace(pipeline, **parse_settings([half, "stages.posttrain.data.train.max_size=[80,64]"]))
    assert both.stage_preset("posttrain").data.train.max_size == (80, 64)
    assert config.replace(pipeline, **parse_settings([half, "steps=[flow, pretrain]"])).steps == ("flow", "pretrain")
