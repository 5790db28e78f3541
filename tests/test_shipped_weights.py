"""The weights that ship with umvs (``shipped:<name>``): the RGB2Flow prior that the
demo's flow stage fine-tunes (bench/flow_prior.py trains it)."""

from __future__ import annotations

import pytest
import torch

from jobs import demo
from jobs.common import stage_config
from jobs.flow import measure_flow
from jobs.stage import run_stage
from umvs.config import replace
from umvs.data import synthetic
from umvs.errors import ConfigError, MissingFileError
from umvs.train.checkpoint import checkpoint_hash, load_checkpoint
from umvs.train.loading import SHIPPED_WEIGHTS, load_model, shipped_weights
from umvs.train.stages import FlowTask
from umvs.train.tracking import TAG_CHECKPOINT
from umvs.train.trainer import train

pytestmark = pytest.mark.usefixtures("one_thread")

PRIOR = "shipped:rgb2flow_synthetic"


def test_the_prior_ships_and_is_the_demos_rgb2flow(tmp_path):
    assert PRIOR in shipped_weights()
    pipeline = demo.demo_pipeline(tmp_path, tmp_path / "data", user_data=False)
    flow = pipeline.stage_configs()["flow"]
    assert flow.init_checkpoint == PRIOR
    loaded = load_model(PRIOR, kind="flow")
    for field in FlowTask.FIXED_BY_WEIGHTS:
        assert getattr(loaded.config, field) == getattr(flow.model.flow, field), field
    extra = load_checkpoint(loaded.path)["extra"]
    # trained on other scenes than the demo's (whose seed is the default preset's)
    assert extra["trained_by"] == "bench/flow_prior.py" and extra["synthetic_seed"] != synthetic.preset("default").seed


def test_the_prior_finds_flow_on_scenes_it_never_saw(tmp_path, capsys):
    """On the demo's own scene 1 (the prior's scenes have another seed) its EPE is a
    fraction of zero flow's: an untrained or damaged RGB2Flow is about as good as zero
    flow (ratio ~1); the bench measured 5.6 on the demo's three scenes."""
    data = tmp_path / "data"
    synthetic.generate(synthetic.preset("default", num_scenes=1, num_holdout_scenes=1), data)
    pipeline = demo.demo_pipeline(tmp_path, data, user_data=False)
    metrics = measure_flow(replace(pipeline, train_list=None), PRIOR, None)
    assert metrics["flow/epe_ratio"] > 3.0, metrics
    assert "ratio" in capsys.readouterr().out


def test_the_demos_flow_stage_fine_tunes_the_prior_at_its_own_image_scale(micro_data, tmp_path, capsys):
    """The flow stage starts from the prior's weights and says so; fields that leave
    the weights' shapes alone (``image_scale``) are the stage's; the run's lineage
    names the prior."""
    settings = ["stages.flow.model.flow.image_scale=0.5", "stages.flow.schedule.epochs=1", "stages.flow.schedule.max_steps_per_epoch=1"]
    pipeline = demo.demo_pipeline(tmp_path, micro_data, user_data=False, workers=0, settings=settings)
    network = FlowTask(stage_config(pipeline, "flow")).build_model()
    prior = load_model(PRIOR, kind="flow").model.state_dict()
    assert all(torch.equal(tensor, prior[name]) for name, tensor in network.state_dict().items())
    assert network.config.image_scale == 0.5 and network.training

    outcome = run_stage(pipeline, "flow")
    assert f"[flow] training PWC-Lite from {PRIOR} on " in capsys.readouterr().out
    tuned = load_model(outcome["checkpoint"], kind="flow")
    assert tuned.config.image_scale == 0.5
    assert any(not torch.equal(tensor, prior[name]) for name, tensor in tuned.model.state_dict().items())  # one step moved them
    import mlflow

    tags = mlflow.MlflowClient(outcome["tracking_uri"]).get_run(outcome["run_id"]).data.tags
    assert tags[TAG_CHECKPOINT] == PRIOR
    assert tags[f"{TAG_CHECKPOINT}_hash"] == checkpoint_hash(SHIPPED_WEIGHTS / "rgb2flow_synthetic.pt")


def test_a_prior_of_another_shape_or_name_is_refused_naming_the_field(micro_data, tmp_path):
    pipeline = demo.demo_pipeline(tmp_path, micro_data, user_data=False, workers=0)
    smaller = stage_config(pipeline, "flow", model={"flow": {"pyramid_channels": [8, 8, 16, 16, 24, 24]}})
    with pytest.raises(ConfigError, match=r"model\.flow\.pyramid_channels: expected \[8, 16, 24, 32, 48, 64\], as in init_checkpoint"):
        FlowTask(smaller).build_model()
    with pytest.raises(MissingFileError, match="weights that ship with umvs: shipped:rgb2flow_synthetic"):
        train(stage_config(pipeline, "flow", init_checkpoint="shipped:no_such_prior"))
