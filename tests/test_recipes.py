"""Every shipped recipe runs: each YAML of ``jobs/configs/`` × both backbones, shrunk to
the micro size through the keys a user has (``stages.<stage>``, ``*_list``, ``workers``),
runs every step it lists for one step each (``workers: 0``: every step in this
process, no Ray), and the split, the resolution contract and the load-time
checks hold for them. A new YAML is covered by adding the file."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from jobs import pipeline as pipeline_job
from jobs.common import flow_cache_changes, stage_config
from jobs.config import CONFIG_DIR, PipelineConfig, Resources, load_pipeline_config
from jobs.stage import run_stage
from umvs.config import from_dict, to_dict
from umvs.data.datasets import DTU_LISTS, build_dataset
from umvs.errors import ConfigError, DatasetFormatError, UMVSError
from umvs.io.labelset import LabelSet
from umvs.models.outputs import depth_scale
from umvs.train.config import STAGES
from umvs.train.loading import load_model

CONFIGS = sorted(CONFIG_DIR.glob("*.yaml"))
BACKBONES = ("mvsnet", "casmvsnet")
#: The micro size: one step of every stage, 16 (cascade: 16-8-8) hypotheses, 3 views.
SMALL_DATA = {"num_views": 3, "num_depths": 16}
SMALL_MODEL = {"mvsnet": {"num_depths": 16}, "casmvsnet": {"ndepths": [16, 8, 8]}, "flow": {"pyramid_channels": [8, 8, 16, 16, 24, 24]}}
ONE_STEP = {"epochs": 1, "max_steps_per_epoch": 1, "val_max_batches": 1, "batch_size": 1}


def micro_recipe(path: Path, backbone: str, data: Path, out: Path) -> dict:
    """The YAML at ``path`` with a user's overrides that shrink it to the micro size:
    one scan to train on (scan1), one to validate and evaluate on (scan2)."""
    recipe = yaml.safe_load(path.read_text())
    out.mkdir(parents=True, exist_ok=True)
    (out / "train.txt").write_text("scan1\n")
    (out / "test.txt").write_text("scan2\n")
    stages = copy.deepcopy(recipe.get("stages") or {})
    for stage in STAGES:
        override = stages.setdefault(stage, {})
        override["schedule"] = {**override.get("schedule", {}), **ONE_STEP}
        override["model"] = {**copy.deepcopy(SMALL_MODEL), "name": backbone}
        # the shrink's RGB2Flow is smaller than a shipped prior the flow stage would
        # fine-tune (tiny_cpu's: tests/test_shipped_weights.py runs that path)
        override.pop("init_checkpoint", None)
        override["data"] = {split: dict(SMALL_DATA) for split in ("train", "val", "test")}
    recipe.update(
        data=str(data),
        out=str(out),
        name=f"{path.stem}-{backbone}",
        workers=0,
        gpus_per_worker=0.0,
        cpus_per_worker=1.0,
        train_list=str(out / "train.txt"),
        val_list=str(out / "test.txt"),
        test_list=str(out / "test.txt"),
        stages=stages,
        label={**(recipe.get("label") or {}), "T": 2},
        # MC-Dropout's U for AUSE once per backbone (the session chain has it too);
        # fusion's tests that a one-step model cannot pass off, its texture test kept
        evaluate={
            "num_views": 3,
            "mc_samples": 2 if path.stem == "casmvsnet_dtu" else 0,
            "fusion": {**_texture_test(recipe), "min_consistent_views": 1, "confidence_threshold": 0.0},
        },
    )
    return recipe


def _texture_test(recipe: dict) -> dict:
    """The recipe's ``evaluate.fusion.min_texture``, where it sets one."""
    fusion = (recipe.get("evaluate") or {}).get("fusion") or {}
    return {"min_texture": fusion["min_texture"]} if "min_texture" in fusion else {}


#: The shrunk recipes this session has run and passed, by :func:`recipe_run`.
RUN_RECIPES: set[str] = set()


def recipe_run(pipeline: PipelineConfig) -> str:
    """What a shrunk recipe runs: its config less its name, outputs and list files
    (the same scans for every recipe)."""
    fields = to_dict(pipeline)
    for name in ("name", "experiment", "out", "train_list", "val_list", "test_list"):
        fields.pop(name)
    return json.dumps(fields, sort_keys=True)


@pytest.mark.parametrize("backbone", BACKBONES)
@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_every_recipe_runs_every_step_with_both_backbones(path, backbone, micro_data, tmp_path, one_thread):
    pipeline = from_dict(PipelineConfig, micro_recipe(path, backbone, micro_data, tmp_path / "out"), source=str(path))
    run = recipe_run(pipeline)
    if run in RUN_RECIPES:
        return  # shrunk, this YAML is a recipe already run (tiny_cpu and micro differ only in sizes the shrink sets)
    outcome = pipeline_job.run(pipeline)
    steps = outcome["steps"]
    assert set(steps) == set(pipeline.steps) - ({"supervised"} if not pipeline_job.has_ground_truth(pipeline) else set())
    # the one stage no pipeline step runs, with the flows the pipeline cached
    steps["semisupervised"] = run_stage(pipeline, "semisupervised", **flow_cache_changes(pipeline, "semisupervised"))
    for name in ("pretrain", "posttrain", "supervised", "semisupervised"):
        if name in steps:
            assert np.isfinite(steps[name]["metrics"]["train/total"]), (name, steps[name]["metrics"])
            assert load_model(steps[name]["checkpoint"], expect=backbone).name == backbone
    labels = LabelSet(steps["label"]["label_set"])  # at the final depth's resolution
    record = labels.manifest["scenes"][labels.scenes[0]]
    assert record["depth_scale"] == depth_scale(backbone)
    assert labels.shape(labels.scenes[0])[0] == round(record["image_size"][0] * depth_scale(backbone))
    for name, metrics in outcome["evaluation"].items():
        assert np.isfinite(metrics["depth/mean_abs"]) and metrics["cloud/num_points"] > 0, (name, metrics)
        assert np.isfinite(metrics["ause"]) if pipeline.evaluate.mc_samples else "ause" not in metrics, (name, metrics)
    RUN_RECIPES.add(run)


def test_dtu_presets_never_train_on_an_evaluation_scan(tmp_path):
    lists = {split: (DTU_LISTS / f"{split}.txt").read_text().split() for split in ("train", "val", "test")}
    assert [len(lists[s]) for s in ("train", "val", "test")] == [79, 18, 22]
    assert not set(lists["train"]) & set(lists["test"]) and not set(lists["val"]) & set(lists["test"])
    data = tmp_path / "dtu"
    for folder in ("Cameras", "Rectified"):
        (data / "dtu_train" / folder).mkdir(parents=True)
    (data / "test").mkdir()
    for name in ("mvsnet_dtu", "casmvsnet_dtu"):
        pipeline = from_dict(PipelineConfig, {**yaml.safe_load((CONFIG_DIR / f"{name}.yaml").read_text()), "data": str(data)})
        for stage in STAGES:
            config = stage_config(pipeline, stage)
            train = Path(config.data.train.scan_list).read_text().split()
            assert train == lists["train"], (name, stage)
            assert Path(config.data.val.scan_list).read_text().split() == lists["val"]
            assert Path(config.data.test.scan_list).read_text().split() == lists["test"]


def test_a_scan_list_naming_a_missing_scan_names_the_list(micro_data, tmp_path):
    scan_list = tmp_path / "train.txt"
    scan_list.write_text("scan1\nscan99\n")
    config = stage_config(
        from_dict(PipelineConfig, {"preset": "mvsnet_dtu", "data": str(micro_data), "train_list": str(scan_list)}), "pretrain"
    )
    with pytest.raises(DatasetFormatError, match=r"train\.txt.*scan99"):
        build_dataset(config.data.train)


@pytest.mark.parametrize(
    "change, field",
    [
        ({"stages": {"posttrain": {"schedul": {"epochs": 1}}}}, "stages.posttrain.schedul"),
        ({"stages": {"posttrain": {"schedule": {"epochs": "two"}}}}, "stages.posttrain.schedule.epochs"),
        ({"label": {"cascade": "stage2"}}, "label.cascade"),
        ({"label": {"cascade": "stage1"}}, "label.cascade"),  # MVSNet has no later stages
        ({"label": {"workers": 4}}, "label.workers"),  # resources live under resources:
        ({"label": {"xi": 0.5}}, "label.xi"),  # the labels' certainty test is post-training's
        ({"label": {"uncertainty_unit": "interval"}}, "label.uncertainty_unit"),
        (
            {"stages": {"posttrain": {"loss": {"self_training": {"uncertainty_unit": "plane"}}}}},
            "stages.posttrain.loss.self_training.uncertainty_unit",
        ),
        ({"stages": {"pretrain": {"runtime": {"gpus_per_worker": 1.0}}}}, "stages.pretrain.runtime.gpus_per_worker"),
        ({"resources": {"label": {"gpus": -1}}}, "resources.label.gpus"),
        ({"resources": {"evaluat": {"gpus": 1}}}, "resources.evaluat"),
        ({"steps": ["label", "posttrain"]}, "steps"),  # no pretrain to label with
        ({"steps": ["pretrain", "evaluate"]}, "steps"),  # L_fc without the flow step
        ({"stages": {"posttrain": {"model": {"name": "casmvsnet"}}}}, "stages.posttrain.model.name"),
        (
            {"stages": {"pretrain": {"loss": {"stage_weights": [1.0]}, "model": {"name": "casmvsnet"}}}},
            "stages.pretrain.loss.stage_weights",
        ),
    ],
)
def test_a_config_is_checked_whole_when_it_is_read(change, field, tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"preset": "tiny_cpu", **change}))
    with pytest.raises(ConfigError) as error:
        load_pipeline_config(path)
    assert error.value.field == field and str(path) in str(error.value)


def test_one_place_sets_every_steps_resources_with_per_step_overrides(micro_data):
    pipeline = from_dict(
        PipelineConfig,
        {
            "preset": "tiny_cpu",
            "data": str(micro_data),
            "workers": 4,
            "gpus_per_worker": 1.0,
            "cpus_per_worker": 4.0,
            "resources": {"label": {"workers": 8}, "evaluate": {"gpus": 0.0, "cpus": 2.0}, "posttrain": {"workers": 2}},
        },
    )
    runtime = stage_config(pipeline, "pretrain").runtime
    assert (runtime.workers, runtime.gpus_per_worker, runtime.cpus_per_worker) == (4, 1.0, 4.0)
    assert stage_config(pipeline, "posttrain").runtime.workers == 2
    label = pipeline.label_job_config()
    assert (label.workers, label.gpus_per_worker, label.cpus_per_worker) == (8, 1.0, 4.0)
    assert pipeline.resources_for("evaluate") == Resources(workers=4, gpus=0.0, cpus=2.0)
    assert pipeline.resources_for("flow_cache") == Resources(workers=4, gpus=1.0, cpus=4.0)


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_the_label_step_marks_certain_what_post_training_trains_on(path):
    """The label set's certain mask is post-training's test (Eq. 11): ξ and the unit of
    U of ``stages.posttrain.loss.self_training``, in every recipe and where a user
    changes them."""
    pipeline = load_pipeline_config(path)
    certainty = pipeline.stage_configs()["posttrain"].loss.self_training
    label = pipeline.label_job_config()
    assert (label.xi, label.uncertainty_unit) == (certainty.xi, certainty.uncertainty_unit)
    changed = from_dict(
        PipelineConfig,
        {**to_dict(pipeline), "stages": {"posttrain": {"loss": {"self_training": {"xi": 0.5, "uncertainty_unit": "interval"}}}}},
    )
    assert (changed.label_job_config().xi, changed.label_job_config().label_config().uncertainty_unit) == (0.5, "interval")


def test_lambda_fc_zero_trains_without_the_flow_step():
    pipeline = from_dict(PipelineConfig, {"preset": "tiny_cpu", "steps": ["pretrain", "evaluate"], "lambda_fc": 0})
    assert not pipeline.stage_configs()["pretrain"].loss.use_flow_depth


def test_a_casmvsnet_checkpoint_is_refused_by_an_mvsnet_consumer(tmp_path, micro_data):
    from umvs.models import build_model
    from umvs.train.checkpoint import save_checkpoint
    from umvs.train.loading import network_spec

    model = build_model("casmvsnet", {"ndepths": [16, 8, 8]})
    path = save_checkpoint(tmp_path, model=model, epoch=0, step=0, config={}, network=network_spec("casmvsnet", model.backbone.config))
    with pytest.raises(ConfigError, match="casmvsnet"):
        load_model(path, expect="mvsnet")
    loaded = load_model(path)
    assert loaded.name == "casmvsnet" and loaded.config.ndepths == (16, 8, 8)
    assert all(torch.equal(a, b) for a, b in zip(loaded.model.state_dict().values(), model.state_dict().values()))
    with pytest.raises(UMVSError, match="RGB2Flow"):
        load_model(path, kind="flow")


def test_labels_at_another_resolution_than_the_model_predicts_are_refused(micro_data, tmp_path):
    from umvs.data.labels import WithPseudoLabels
    from umvs.io import labelset
    from umvs.io.labelset import SceneLabels
    from umvs.train.config import preset
    from umvs.train.stages import make_task

    config = preset(
        "tiny_cpu",
        "posttrain",
        model={"name": "casmvsnet"},
        data={"train": {"root": str(micro_data / "dtu_train"), "layout": "dtu_train", "light": 0}},
    )
    dataset = make_task(config).dataset_config(config.data.train, load_gt=False)
    dataset = build_dataset(dataset)
    root = tmp_path / "labels"
    manifest = labelset.open_label_set(root, {"checkpoint_hash": "c0ffee"}, config={})
    height, width = dataset.image_size()
    for scene in dataset.scans:
        views = sorted({item.ref_view for item in dataset.items if item.scene == scene})
        quarter = (len(views), height // 4, width // 4)  # an MVSNet label set
        labels = SceneLabels.from_maps(
            scene,
            ref_view=views,
            src_views=[[v] for v in views],
            depth=np.full(quarter, 500.0),
            uncertainty=np.zeros(quarter),
            aleatoric_var=np.ones(quarter),
            xi=0.3,
            depth_min=[400.0] * len(views),
            depth_max=[900.0] * len(views),
            T=2,
            seed=0,
            view_seed=views,
            checkpoint_hash="c0ffee",
        )
        manifest = labelset.commit_scene(root, manifest, labels, image_size=[height, width], depth_scale=0.25)
    with pytest.raises(DatasetFormatError, match=r"manifest\.json.*scale 1 .*labelled at scale 0\.25"):
        WithPseudoLabels(dataset, root)


def test_semi_supervised_cascade_hides_every_stage_of_the_unlabelled_scenes_gt(micro_data):
    from umvs.train.config import preset
    from umvs.train.stages import make_task

    train = {"root": str(micro_data / "dtu_train"), "layout": "dtu_train", "light": 0, "num_views": 3}
    config = preset(
        "tiny_cpu",
        "semisupervised",
        model={"name": "casmvsnet"},
        data={"train": train},
        loss={"use_flow_depth": False, "semi": {"labeled_fraction": 0.5}},
    )
    dataset = make_task(config).train_dataset()
    seen = {}
    for index in range(len(dataset)):
        sample = dataset[index]
        assert len(sample["depth_gt_stages"]) == 3  # the cascade's stages, whatever the preset's data said
        has_gt = bool(sample["has_gt"])
        assert all(bool((stage > 0).any()) == has_gt for stage in sample["depth_gt_stages"])
        seen[sample["scene"]] = has_gt
    assert sorted(seen.values()) == [False, True]
