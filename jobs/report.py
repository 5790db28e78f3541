"""The pipeline's final report: one self-contained ``report.html`` beside its outputs.

It holds the final table (as the pipeline prints it) and every scalar each model was
scored with, the loss curves of every training stage (from their MLflow runs), and per
evaluated model the depth / uncertainty panel, the previews of its fused clouds and the
sparsification plot, and fusion's trade-off of every model where the evaluation swept
confidence drops (:mod:`jobs.evaluate` writes them under ``<out>/figures/``). Images
are embedded as data URIs, so the file can be moved, mailed or opened from MLflow's
artifact view, where it is logged too (in the pipeline's run); the error-cloud PLYs are
linked relative to the report.

    python -m jobs.report --config tiny_cpu     # the report of a finished pipeline, again
"""

from __future__ import annotations

import base64
import html
import logging
import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path

from jobs.common import out_paths, read_json, run_main, tracking_uri
from jobs.config import PipelineConfig
from umvs.errors import MissingFileError, first_line
from umvs.eval.plots import plot_loss_curves
from umvs.io import storage
from umvs.train.tracking import MLflowTracker, mlflow_client, viewing_hint

log = logging.getLogger(__name__)

#: The report's file name in the pipeline's ``out``.
REPORT_FILE = "report.html"
#: Training steps whose loss curves are drawn, in the chain's order.
TRAINED_STEPS = ("flow", "pretrain", "posttrain", "supervised", "semisupervised")
#: The loss metrics a stage's curve may come from (per logged step, per epoch): the one
#: with the most values is drawn, the first of them on a tie.
LOSS_KEYS = ("step/total", "epoch/train/total")
#: What each tile of a depth panel shows (:func:`umvs.eval.plots.depth_panel`).
PANEL_TILES = "reference image · predicted depth · ground-truth depth · |error| · uncertainty σ = √U"


def write_report(pipeline: PipelineConfig, steps: Mapping, *, parent_run_id: str | None = None) -> Path | str:
    """Write ``<out>/report.html`` for the pipeline's ``steps`` (what
    :func:`jobs.pipeline.run_steps` returned) and log it to ``parent_run_id``'s run;
    returns where it is (a URI where ``out`` is one)."""
    from jobs.pipeline import EVALUATED, final_table  # here: jobs.pipeline imports this module

    outputs = out_paths(pipeline)
    root = outputs.root
    uri = tracking_uri(pipeline)
    curves = loss_curves(uri, steps)
    evaluation = steps.get("evaluate", {})
    with storage.staged(outputs.figures()) as figures:  # published under a URI out when the block ends
        loss_plot = None
        if curves:
            axes = {title: "epoch" if "(epoch/" in title else "step" for title in curves}
            loss_plot = plot_loss_curves(curves, figures / "loss_curves.png", xlabel=axes)
        page = build_report(
            title=f"U-MVS report: {pipeline.name}",
            table=final_table({"evaluation": evaluation}),
            evaluation={name: evaluation[name] for name in EVALUATED if name in evaluation},
            labels=EVALUATED,
            loss_plot=loss_plot,
            root=root,
            facts={
                "experiment": pipeline.experiment,
                "pipeline run": parent_run_id or "-",
                "tracking": viewing_hint(uri),
                "written": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            },
        )
    path = storage.write_bytes(outputs.file(REPORT_FILE), page.encode("utf-8"))
    if parent_run_id:
        MLflowTracker(uri, parent_run_id).log_artifact(path)
    return path


def build_report(
    *,
    title: str,
    table: str,
    evaluation: Mapping[str, Mapping],
    labels: Mapping[str, str],
    loss_plot: Path | None,
    root: Path | str,
    facts: Mapping[str, str],
) -> str:
    """The report's HTML.

    Args:
        table: the final table as printed.
        evaluation: ``model -> metrics`` (:func:`jobs.evaluate.run`'s, with
            ``figures``: ``panels``, ``sparsification``, ``previews``, ``error_clouds``).
        labels: ``model -> row label`` of the final table.
        root: the folder (or URI) the report is written to (links are relative to
            it); the figures named in ``evaluation`` are files or URIs.
        facts: shown under the title.
    """
    parts = [
        f"<h1>{_text(title)}</h1>",
        "<dl>" + "".join(f"<dt>{_text(k)}</dt><dd>{_text(v)}</dd>" for k, v in facts.items()) + "</dl>",
        "<h2>Results</h2>",
        f'<pre id="final-table">{_text(table)}</pre>',
        _metrics_table(evaluation, labels),
        "<h2>Loss curves</h2>",
        _image(loss_plot, "loss curves of every training stage", "loss-curves")
        if loss_plot is not None
        else "<p>No training stage logged a loss.</p>",
    ]
    parts.append(_tradeoff_section(evaluation, labels))
    for name, metrics in evaluation.items():
        parts.append(_model_section(name, labels.get(name, name), metrics, root))
    return _PAGE.format(title=_text(title), style=_STYLE, body="\n".join(parts), script=_SCRIPT)


def loss_curves(tracking_uri: str, steps: Mapping) -> dict[str, tuple[list[int], list[float]]]:
    """``"stage (key)" -> (steps, values)``: per training step of ``steps`` with an
    MLflow run, the :data:`LOSS_KEYS` metric it logged most values of, read from the
    store the step recorded as its ``tracking_uri`` (the ``tracking_uri`` argument where
    it recorded none). A run that cannot be read gives no curve of its own (warned)."""
    curves: dict[str, tuple[list[int], list[float]]] = {}
    runs = {
        stage: (steps[stage]["run_id"], steps[stage].get("tracking_uri") or tracking_uri)
        for stage in TRAINED_STEPS
        if isinstance(steps.get(stage), Mapping) and steps[stage].get("run_id")
    }
    if not runs:
        return curves
    from mlflow.exceptions import MlflowException

    for stage, (run_id, uri) in runs.items():
        try:
            client = mlflow_client(uri)
            histories = {key: sorted(client.get_metric_history(run_id, key), key=lambda m: (m.step, m.timestamp)) for key in LOSS_KEYS}
        except (MlflowException, OSError) as exc:
            log.warning("the report has no loss curve of %s: its run %s in %s was not read (%s)", stage, run_id, uri, first_line(exc)[:200])
            continue
        key = max(LOSS_KEYS, key=lambda k: len(histories[k]))
        if histories[key]:
            curves[f"{stage} ({key})"] = ([m.step for m in histories[key]], [m.value for m in histories[key]])
    return curves


# --------------------------------------------------------------------------- helpers


def _metrics_table(evaluation: Mapping[str, Mapping], labels: Mapping[str, str]) -> str:
    """Every scalar metric of every model: one row per model, one column per metric."""
    keys = sorted({key for metrics in evaluation.values() for key, value in metrics.items() if _is_number(value)})
    if not keys:
        return "<p>No model was evaluated.</p>"
    head = "<tr><th>model</th>" + "".join(f"<th>{_text(key)}</th>" for key in keys) + "</tr>"
    rows = []
    for name, metrics in evaluation.items():
        cells = "".join(f"<td>{_number(metrics.get(key))}</td>" for key in keys)
        rows.append(f"<tr><th>{_text(labels.get(name, name))}</th>{cells}</tr>")
    return f'<div class="wide"><table id="metrics"><thead>{head}</thead><tbody>{"".join(rows)}</tbody></table></div>'


def _tradeoff_section(evaluation: Mapping[str, Mapping], labels: Mapping[str, str]) -> str:
    """Fusion's trade-off (:func:`jobs.evaluate._compare_tradeoffs`): the plot of every
    model's clouds at each confidence drop, and each later model's verdict against the
    first; empty where the evaluation swept no drops."""
    plot = next((m["figures"]["tradeoff"] for m in evaluation.values() if (m.get("figures") or {}).get("tradeoff")), None)
    if plot is None:
        return ""
    parts = ["<h2>Fusion's trade-off</h2>", _image(plot, "every model's clouds at each confidence drop", "tradeoff")]
    for name, metrics in evaluation.items():
        found = metrics.get("tradeoff_match")
        if found:
            reference = labels.get(found["reference"], found["reference"])
            parts.append(
                f"<p>{_text(labels.get(name, name))}: as complete at no worse accuracy as {found['as_complete']} of"
                f" {found['of']} of {_text(reference)}'s clouds.</p>"
            )
    return "\n".join(parts)


def _model_section(name: str, label: str, metrics: Mapping, root: Path | str) -> str:
    figures = metrics.get("figures") or {}
    parts = [f'<section class="model" id="model-{_text(name)}">', f"<h2>{_text(label)}</h2>"]
    parts.append("<h3>Depth and uncertainty</h3>")
    panels = [str(p) for p in figures.get("panels") or []]
    if panels:
        parts.append(f'<p class="legend">{_text(PANEL_TILES)}</p>')
        parts += [_image(panel, f"{name}: {storage.name(panel).rsplit('.', 1)[0]}", None, css_class="panel") for panel in panels]
    else:
        parts.append("<p>No view with ground truth was scored.</p>")
    parts.append("<h3>Point clouds</h3>")
    previews = figures.get("previews") or {}
    if not previews:
        parts.append("<p>No scan was fused into a point cloud.</p>")
    for scan, preview in previews.items():
        parts.append(f"<figure>{_image(preview, f'{name}: {scan}', None)}<figcaption>{_text(scan)}")
        for cloud in (figures.get("error_clouds") or {}).get(scan, []):
            parts.append(f' · <a href="{_text(_relative(str(cloud), root))}">{_text(storage.name(cloud))}</a>')
        parts.append("</figcaption></figure>")
    parts.append("<h3>Sparsification</h3>")
    if figures.get("sparsification"):
        ause = metrics.get("ause")
        if _is_number(ause):
            parts.append(f"<p>AUSE {_number(ause)}: the area between the uncertainty's curve and the oracle's.</p>")
        parts.append(_image(figures["sparsification"], f"{name}: sparsification curve", None))
    else:
        parts.append("<p>No uncertainty was sampled (mc_samples: 0), or no view had ground truth.</p>")
    parts.append("</section>")
    return "\n".join(parts)


def _image(path: Path | str, alt: str, element_id: str | None, css_class: str | None = None) -> str:
    """An ``<img>`` with the PNG at ``path`` (a file or a URI) inline; a note where the
    file is missing."""
    try:
        data = storage.read_bytes(path)
    except OSError:
        return f'<p class="missing">{_text(alt)}: {_text(str(path))} is missing</p>'
    encoded = base64.b64encode(data).decode("ascii")
    ident = f' id="{_text(element_id)}"' if element_id else ""
    ident += f' class="{_text(css_class)}"' if css_class else ""
    return f'<img{ident} alt="{_text(alt)}" src="data:image/png;base64,{encoded}">'


def _relative(path: str, root: Path | str) -> str:
    """``path`` relative to the report's ``root``: both files, or both URIs of one store."""
    if storage.is_uri(path) or storage.is_uri(root):
        prefix = str(root).rstrip("/") + "/"
        return path[len(prefix) :] if path.startswith(prefix) else path
    try:
        return os.path.relpath(path, root)
    except ValueError:  # another drive
        return Path(path).as_uri()


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(value) -> str:
    if not _is_number(value):
        return "-"
    return f"{value:.0f}" if abs(value) >= 1000 else f"{value:.4g}"


def _text(value) -> str:
    return html.escape(str(value), quote=True)


_STYLE = """
body { font-family: sans-serif; margin: 1.5em; color: #222; }
pre { background: #f4f4f4; padding: 0.8em; overflow-x: auto; }
table { border-collapse: collapse; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; text-align: right; }
dl { display: grid; grid-template-columns: max-content auto; gap: 0.2em 1em; }
dt { font-weight: bold; }
dd { margin: 0; font-family: monospace; }
img { max-width: 100%; display: block; margin: 0.4em 0; }
img.panel { width: 960px; image-rendering: pixelated; }
.wide { overflow-x: auto; }
figure { margin: 0.6em 0; }
.legend { font-size: 0.85em; color: #555; }
"""

#: Counts the images the browser decoded (``data-images-shown`` on ``<body>``), so a
#: headless browser's DOM dump tells a shown image from a broken one.
_SCRIPT = """
window.addEventListener("load", function () {
  var shown = Array.prototype.filter.call(document.images, function (img) { return img.complete && img.naturalWidth > 0; });
  document.body.setAttribute("data-images-shown", String(shown.length));
});
"""

_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>{style}</style>
</head>
<body>
{body}
<script>{script}</script>
</body>
</html>
"""


def regenerate(pipeline: PipelineConfig, *, address: str | None = None) -> Path:
    """Write the report of a finished pipeline again, from its ``pipeline.json``
    (``address`` is unused: the report needs no cluster)."""
    from jobs.pipeline import PIPELINE_FILE  # here: jobs.pipeline imports this module

    recorded = out_paths(pipeline).file(PIPELINE_FILE)
    if not storage.is_file(recorded):
        raise MissingFileError(recorded, "the record of a finished pipeline (python -m jobs.pipeline writes it)")
    outcome = read_json(recorded)
    path = write_report(pipeline, outcome.get("steps", {}), parent_run_id=outcome.get("parent_run_id"))
    print(f"report written to {path}")
    return path


def main(argv=None) -> int:
    return run_main(__doc__.splitlines()[0], regenerate, argv)


if __name__ == "__main__":
    sys.exit(main())
