"""The pipeline's report (jobs.report): its content, its loss curves from MLflow, and
that it renders in a real headless browser (Debian's ``chromium``, which
scripts/bootstrap.sh installs); and the report the ``chain`` run wrote."""

from __future__ import annotations

import base64
import html.parser
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from jobs import report
from jobs.pipeline import EVALUATED, final_table
from umvs.eval.plots import save_png
from umvs.io.images import read_image

#: Size of the browser window the report is rendered in (width, height).
WINDOW = (1200, 1600)
#: Seconds the browser may take for one page.
BROWSER_TIMEOUT_S = 120


class _Page(html.parser.HTMLParser):
    """The images (their attributes) and the text of each element id of an HTML page."""

    def __init__(self, text: str):
        super().__init__()
        self.images: list[dict] = []
        self.body: dict = {}
        self.ids: dict[str, str] = {}
        self._open: list[str] = []
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        attributes = dict(attrs)
        if tag == "img":
            self.images.append(attributes)
        elif tag == "body":
            self.body = attributes
        if "id" in attributes and tag != "img":
            self._open.append(attributes["id"])
            self.ids[attributes["id"]] = ""

    def handle_endtag(self, tag):
        if self._open and tag in ("pre", "table", "section"):
            self._open.pop()

    def handle_data(self, data):
        for ident in self._open:
            self.ids[ident] += data


def _png(path, seed, shape=(30, 40)):
    rgb = np.random.default_rng(seed).integers(0, 255, size=(*shape, 3), dtype=np.uint8)
    return str(save_png(path, rgb))


def _evaluation(folder: Path) -> dict:
    """A posttrain and a pretrain model's metrics with figures, as jobs.evaluate returns them."""
    evaluation = {}
    for index, name in enumerate(("pretrain", "posttrain")):
        figures = folder / "figures" / name
        cloud = figures / "error_clouds" / "vis_001_d2s.ply"
        cloud.parent.mkdir(parents=True)
        cloud.write_bytes(b"ply\n")
        evaluation[name] = {
            "depth/mean_abs": 1.5 + index,
            "cloud/overall": 0.25,
            "ause": 0.125,
            "run_id": f"run-{name}",
            "placement": {"predict": []},
            "figures": {
                "panels": [_png(figures / "scan1_0000.png", index)],
                "sparsification": _png(figures / "sparsification.png", 10 + index),
                "previews": {"scan1": _png(figures / "previews" / "scan1.png", 20 + index), "scan2": str(figures / "gone.png")},
                "error_clouds": {"scan1": [str(cloud)]},
            },
        }
    return evaluation


def _build(tmp_path, evaluation, loss_plot=None) -> str:
    return report.build_report(
        title="U-MVS report: <test>",
        table=final_table({"evaluation": evaluation}),
        evaluation=evaluation,
        labels=EVALUATED,
        loss_plot=loss_plot,
        root=tmp_path,
        facts={"experiment": "exp & co"},
    )


def test_the_report_holds_the_table_every_metric_and_the_figures_inline(tmp_path):
    evaluation = _evaluation(tmp_path)
    page = _Page(_build(tmp_path, evaluation))
    assert page.ids["final-table"].strip() == final_table({"evaluation": evaluation}).strip()
    metrics = page.ids["metrics"]
    assert EVALUATED["posttrain"] in metrics and "depth/mean_abs" in metrics and "2.5" in metrics and "run-" not in metrics
    # per model: a panel, the sparsification plot, one preview (the other file is missing and named instead)
    assert len(page.images) == 6
    for image in page.images:
        assert image["src"].startswith("data:image/png;base64,")
        assert base64.b64decode(image["src"].split(",", 1)[1]).startswith(b"\x89PNG")
    text = "".join(page.ids.values())
    assert "tradeoff" not in page.ids and "trade-off" not in _build(tmp_path, evaluation)  # no drops swept: no section
    assert "model-posttrain" in page.ids and "AUSE 0.125" in text and "gone.png is missing" in text
    built = _build(tmp_path, evaluation)
    assert 'href="figures/posttrain/error_clouds/vis_001_d2s.ply"' in built
    assert "&lt;test&gt;" in built and "exp &amp; co" in built and "No training stage logged a loss" in built


def test_the_report_of_a_pipeline_record_has_its_loss_curves_and_is_logged(tmp_path, capsys):
    from umvs.train.tracking import local_tracking_uri, mlflow_client, open_run

    out = tmp_path / "out"
    uri = local_tracking_uri(out)
    parent = open_run(uri, "exp", "t-pipeline", "pipeline", {})
    stage = open_run(uri, "exp", "t-pretrain", "pretrain", {}, parent_run_id=parent)
    client = mlflow_client(uri)
    for step, loss in enumerate([3.0, 2.0, 1.5]):
        client.log_metric(stage, "step/total", loss, step=step)
    steps = {"pretrain": {"run_id": stage}, "label": {"run_id": "not a training stage"}, "evaluate": _evaluation(out)}
    (out / "pipeline.json").write_text(json.dumps({"steps": steps, "parent_run_id": parent}))
    assert report.main(["--config", "micro", "--out", str(out), "--set", f"mlflow_uri={uri}"]) == 0
    assert f"report written to {out / 'report.html'}" in capsys.readouterr().out
    page = _Page((out / "report.html").read_text(encoding="utf-8"))
    assert "loss-curves" in page.ids or any(image.get("id") == "loss-curves" for image in page.images)
    assert read_image(out / "figures" / "loss_curves.png").shape[1] > 100
    assert [a.path for a in client.list_artifacts(parent)] == ["report.html"]
    assert report.loss_curves(uri, steps) == {"pretrain (step/total)": ([0, 1, 2], [3.0, 2.0, 1.5])}

    # a re-run in another store (a cluster's pipeline re-run locally): each finished stage
    # is read where it was trained, and a run that is nowhere drops only its own curve
    elsewhere = local_tracking_uri(tmp_path / "elsewhere")
    steps = {"pretrain": {"run_id": stage, "tracking_uri": uri}, "posttrain": {"run_id": "0" * 32}}
    assert report.loss_curves(elsewhere, steps) == {"pretrain (step/total)": ([0, 1, 2], [3.0, 2.0, 1.5])}
    assert report.main(["--config", "micro", "--out", str(tmp_path / "nothing")]) == 2
    assert "pipeline.json" in capsys.readouterr().err


def test_the_report_shows_the_tradeoff_plot_once_and_each_verdict(tmp_path):
    evaluation = _evaluation(tmp_path)
    plot = _png(tmp_path / "figures" / "tradeoff.png", 30)
    for metrics in evaluation.values():
        metrics["figures"]["tradeoff"] = plot
    evaluation["posttrain"]["tradeoff_match"] = {"reference": "pretrain", "as_complete": 3, "of": 5, "rows": []}
    built = _build(tmp_path, evaluation)
    page = _Page(built)
    assert [image.get("id") for image in page.images].count("tradeoff") == 1 and len(page.images) == 7
    assert f"{EVALUATED['posttrain']}: as complete at no worse accuracy as 3 of 5 of {EVALUATED['pretrain']}" in html.unescape(built)


def test_the_report_renders_in_a_headless_browser(tmp_path):
    evaluation = _evaluation(tmp_path)
    path = tmp_path / "report.html"
    path.write_text(_build(tmp_path, evaluation), encoding="utf-8")
    shown = render_in_browser(path, tmp_path / "screenshot.png")
    assert shown["images_shown"] == shown["images"] == 6
    assert EVALUATED["posttrain"] in shown["dom"] and "final-table" in shown["dom"]


def test_the_chains_report(chain, tmp_path):
    """The report ``umvs demo --preset micro`` wrote and logged, in a browser; the cloud
    previews, error clouds and sparsification plots of the evaluation it shows. Read
    from ``pipeline.json``: a later test may run the pipeline again in its folder."""
    from mlflow.tracking import MlflowClient

    out = chain["root"] / "pipeline"
    recorded = json.loads((out / "pipeline.json").read_text())
    path = out / report.REPORT_FILE
    page = _Page(path.read_text(encoding="utf-8"))
    assert page.ids["final-table"].strip() == final_table(recorded).strip()
    client = MlflowClient(recorded["tracking_uri"])
    assert "report.html" in [a.path for a in client.list_artifacts(recorded["parent_run_id"])]
    expected_images = 2  # the loss curves, the trade-off (micro.yaml's evaluate.tradeoff_drops)
    assert Path(recorded["evaluation"]["posttrain"]["figures"]["tradeoff"]).is_file()
    assert any(image.get("id") == "tradeoff" for image in page.images)
    found = recorded["evaluation"]["posttrain"]["tradeoff_match"]
    assert f"as complete at no worse accuracy as {found['as_complete']} of 2 of " in path.read_text(encoding="utf-8")
    for name in EVALUATED:
        figures = recorded["evaluation"][name]["figures"]
        assert Path(figures["sparsification"]).is_file() and figures["previews"] and figures["error_clouds"], figures
        assert all(Path(preview).is_file() for preview in figures["previews"].values())
        for scan, clouds in figures["error_clouds"].items():
            assert scan in figures["previews"] and [Path(c).name[-7:] for c in clouds] == ["d2s.ply", "s2d.ply"]
        expected_images += len(figures["panels"]) + 1 + len(figures["previews"])
        logged = {a.path for a in client.list_artifacts(recorded["evaluation"][name]["run_id"])}
        assert {"plots", "previews", "point_clouds"} <= logged, logged
    assert len(page.images) == expected_images
    shown = render_in_browser(path, tmp_path / "report.png")
    assert shown["images_shown"] == expected_images


def render_in_browser(page: Path, screenshot: Path) -> dict:
    """Open ``page`` in headless Chromium: its DOM after loading (``dom``), the images
    on the page and those the browser decoded (``images``, ``images_shown``), and a
    screenshot at ``screenshot``, checked not to be blank."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.fail("no chromium: scripts/bootstrap.sh installs it as root (apt-get install -y chromium)")
    command = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", f"--window-size={WINDOW[0]},{WINDOW[1]}"]
    command += [f"--screenshot={screenshot}", "--dump-dom", page.as_uri()]
    dom = subprocess.run(command, capture_output=True, text=True, timeout=BROWSER_TIMEOUT_S, check=True).stdout
    parsed = _Page(dom)
    image = read_image(screenshot)
    assert image.shape[:2] == (WINDOW[1], WINDOW[0])
    colours = np.unique((image.reshape(-1, 3) * 255).round(), axis=0)
    assert len(colours) > 100 and image.std() > 0.04, "the screenshot is blank"
    return {"dom": dom, "images": len(parsed.images), "images_shown": int(parsed.body.get("data-images-shown", -1))}
