"""The whole U-MVS chain: flow → pre-train → label → post-train → (supervised
reference) → evaluate. Each step is an MLflow run under one parent run and is skipped
when its output already exists, so a stopped pipeline continues where it was (a
training stage from its newest intact checkpoint).

    python -m jobs.pipeline --config tiny_cpu
    ray job submit --working-dir . -- python -m jobs.pipeline --config mvsnet_dtu
"""

from __future__ import annotations

import logging
import sys
import time

from jobs import evaluate, flow, label, posttrain, pretrain, report
from jobs.common import (
    config_params,
    has_ground_truth,
    job_parser,
    out_paths,
    pipeline_from_args,
    run_name,
    setup_logging,
    tracking_uri,
    write_json,
)
from jobs.config import PipelineConfig
from jobs.stage import run_stage
from umvs.train.loading import checkpoint_lineage
from umvs.train.tracking import (
    LOG_ATTEMPTS,
    LOG_BACKOFF_S,
    TAG_CHECKPOINT,
    TAG_CHECKPOINT_RUN,
    TAG_PIPELINE_RUN,
    TAG_STAGE,
    MLflowTracker,
    closing_run,
    is_transient,
    open_run,
    register_model,
    tracking_errors,
    viewing_hint,
)

log = logging.getLogger(__name__)

#: The record of a finished pipeline in its ``out`` (:func:`run`'s outcome).
PIPELINE_FILE = "pipeline.json"
#: Rows of the final table: the model of each step that is evaluated.
EVALUATED = {"pretrain": "after pre-training (L'_ssp)", "posttrain": "after post-training (U-MVS)", "supervised": "supervised reference"}


def run(pipeline: PipelineConfig, *, address: str | None = None) -> dict:
    """Run the chain and return ``{steps, evaluation, seconds, parent_run_id,
    tracking_uri, model}`` (``model``: the registered final model, see
    :func:`register_final_model`)."""
    started = time.perf_counter()
    uri = tracking_uri(pipeline)
    parent = open_run(uri, pipeline.experiment, run_name(pipeline, "pipeline"), "pipeline", config_params(pipeline))
    with closing_run(uri, parent):
        steps = run_steps(pipeline, parent, address)
        model = register_final_model(pipeline, steps, parent, uri)
        report.write_report(pipeline, steps, parent_run_id=parent)
    outcome = {
        "steps": steps,
        "evaluation": steps.get("evaluate", {}),
        "seconds": round(time.perf_counter() - started, 1),
        "parent_run_id": parent,
        "tracking_uri": uri,
        "model": model,
    }
    write_json(out_paths(pipeline).file(PIPELINE_FILE), outcome)
    return outcome


def run_steps(pipeline: PipelineConfig, parent: str, address: str | None) -> dict:
    wanted = set(pipeline.steps)
    steps: dict = {}
    if "flow" in wanted:
        steps["flow"] = flow.run(pipeline, parent_run_id=parent, address=address)
    if "pretrain" in wanted:
        steps["pretrain"] = pretrain.run(pipeline, parent_run_id=parent, address=address, flow_run_id=steps.get("flow", {}).get("run_id"))
    if "label" in wanted and "pretrain" in steps:
        steps["label"] = label.run(
            pipeline, steps["pretrain"]["checkpoint"], parent_run_id=parent, address=address, model_run_id=steps["pretrain"].get("run_id")
        )
    if "posttrain" in wanted and "label" in steps:
        lineage = {
            "umvs.pretrain_run": steps["pretrain"].get("run_id"),
            TAG_CHECKPOINT_RUN: steps["pretrain"].get("run_id"),
            "umvs.label_run": steps["label"].get("run_id"),
            "umvs.label_set": steps["label"]["label_set"],
        }
        steps["posttrain"] = posttrain.run(
            pipeline,
            steps["pretrain"]["checkpoint"],
            parent_run_id=parent,
            address=address,
            lineage={k: v for k, v in lineage.items() if v},
        )
    if "supervised" in wanted and has_ground_truth(pipeline):
        steps["supervised"] = run_stage(pipeline, "supervised", parent_run_id=parent, address=address)
    if "evaluate" in wanted:
        models = {name: steps[name]["checkpoint"] for name in EVALUATED if name in steps}
        steps["evaluate"] = evaluate.run(pipeline, models, parent_run_id=parent, address=address)
        tag_evaluations(tracking_uri(pipeline), steps)
    return steps


#: The steps whose model is the pipeline's product, the first present wins.
FINAL_MODEL_STEPS = ("posttrain", "pretrain", "supervised")


def register_final_model(pipeline: PipelineConfig, steps: dict, parent_run_id: str, uri: str) -> dict | None:
    """Log the final model (of the first of :data:`FINAL_MODEL_STEPS` that ran) to the
    run that trained it as an MLflow model, registered under the pipeline's name
    (:func:`umvs.train.tracking.register_model`), the version tagged with the pipeline's
    run; returns ``{name, version, model_uri, checkpoint_hash, new}``, or ``None``
    without a depth model or where the store fails (a warning: the models are trained
    either way). A transient failure (a timeout, a 5xx answer) is retried."""
    step = next((name for name in FINAL_MODEL_STEPS if (steps.get(name) or {}).get("checkpoint")), None)
    if step is None:
        return None
    trained = steps[step]
    host = trained.get("run_id") or parent_run_id
    tags = {TAG_CHECKPOINT: trained["checkpoint"], TAG_CHECKPOINT_RUN: trained.get("run_id"), TAG_STAGE: step}
    tags[TAG_PIPELINE_RUN] = parent_run_id
    for attempt in range(LOG_ATTEMPTS):
        try:
            model = register_model(uri, host, pipeline.name, trained["checkpoint"], tags=tags)
            break
        except tracking_errors() as exc:
            if attempt + 1 < LOG_ATTEMPTS and is_transient(exc):
                time.sleep(LOG_BACKOFF_S * 2**attempt)
                continue
            log.warning("the final model (%s) was not registered in %s: %s: %s", step, uri, type(exc).__name__, exc)
            log.debug("the registration's traceback", exc_info=True)
            return None
    state = "registered" if model["new"] else "already registered"
    print(f"[model] {step} model {state} as {model['model_uri']} (mlflow.pytorch.load_model loads it)", flush=True)
    return model


def tag_evaluations(uri: str, steps: dict) -> None:
    """Tag each evaluation run with the checkpoint it evaluated (spec, training run,
    weights hash), as the training stages tag the checkpoint they start from."""
    for name, result in (steps.get("evaluate") or {}).items():
        trained = steps.get(name) or {}
        if isinstance(result, dict) and result.get("run_id") and trained.get("checkpoint"):
            tags = checkpoint_lineage(trained["checkpoint"], uri, run_id=trained.get("run_id"))
            MLflowTracker(uri, result["run_id"]).set_tags(tags)


#: The final table's columns: (metric, title). A column no evaluated model has (DTU's
#: without its evaluation files, depth errors without ground truth, the mask scores
#: without object masks) is left out, so a real photograph's row shows what it has.
TABLE_COLUMNS = (
    ("depth/mean_abs", "depth MAE"),
    ("depth/pct_within_2_intervals", "<2 int %"),
    ("cloud/accuracy", "acc."),
    ("cloud/completeness", "comp."),
    ("cloud/overall", "overall"),
    ("ause", "AUSE"),
    ("cloud/hull_consistency", "in hull"),
    ("cloud/mask_coverage", "mask cov."),
    ("cloud/num_points", "points"),
)


def final_table(outcome: dict) -> str:
    """The comparison printed at the end: depth error and point-cloud metrics per model
    (the columns of :data:`TABLE_COLUMNS` some model has; the point count always)."""
    evaluation = outcome.get("evaluation", {})
    rows = {name: evaluation[name] for name in EVALUATED if name in evaluation}
    columns = [(key, title) for key, title in TABLE_COLUMNS if key == "cloud/num_points" or any(key in m for m in rows.values())]
    lines = [f"{'model':32s}" + "".join(f"{title:>11s}" for _, title in columns)]
    for name, metrics in rows.items():
        cells = "".join(f"{_cell(metrics.get(key)):>11s}" for key, _ in columns)
        lines.append(f"{EVALUATED[name]:32s}{cells}")
    return "\n".join(lines)


def _cell(value) -> str:
    if value is None:
        return "-"
    return f"{value:.0f}" if abs(value) >= 1000 else f"{value:.3g}"


def main(argv=None) -> int:
    args = job_parser(__doc__.splitlines()[0]).parse_args(argv)
    setup_logging(args.verbose)
    pipeline = pipeline_from_args(args)
    outcome = run(pipeline, address=args.address)
    print(final_table(outcome))
    print(f"pipeline finished in {outcome['seconds']:.0f}s; compare runs with: {viewing_hint(outcome['tracking_uri'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
