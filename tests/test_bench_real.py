"""bench/real.py's smoke run (its docstring's): the demo's chain on five views of the
shipped real DTU scan, every step in one process at 128x96, the clouds scored by the
object masks, the evaluation's own trade-off and the bench's."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SMOKE = [
    "--sets", "dtu_scan37", "--views", "5", "--steps", "1", "--size", "128x96", "--train-size", "128x96", "--workers", "0",
    "--set", "label.T=2", "--set", "evaluate.mc_samples=2",
    "--set", "evaluate.fusion.confidence_threshold=0", "--set", "evaluate.fusion.min_consistent_views=1",
]  # fmt: skip


def test_the_real_bench_scores_each_model_of_the_chain_on_the_real_dtu_scan(tmp_path):
    done = subprocess.run(
        [sys.executable, "bench/real.py", *SMOKE, "--work", str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-4000:]
    report = json.loads(done.stdout.splitlines()[-1])
    assert report["budget"]["size"] == report["budget"]["train_size"] == "128x96"
    scan = report["sets"]["dtu_scan37"]
    assert scan["num_views"] == 5 and scan["masks"] is True and set(scan["models"]) == {"pretrain", "posttrain"}
    for model, scores in scan["models"].items():
        assert scores["num_points"] > 0 and 0 < scores["mask_coverage"] <= 1 and 0 < scores["hull_consistency"] <= 1, model
    tradeoff = scan["tradeoff"]
    assert (tradeoff["accuracy"], tradeoff["completeness"]) == ("hull_consistency", "mask_coverage")
    for model, curve in tradeoff["curves"].items():
        counts = [entry["num_points"] for entry in curve]
        assert counts == sorted(counts, reverse=True) and counts[-1] < counts[0], model  # each drop a subset of the looser
    assert [row["reference"]["drop"] for row in tradeoff["matched"]] == ["demo", 0.0, 0.2, 0.4, 0.5, 0.6, 0.7, 0.8]
    assert "posttrain at no worse hull_consistency than pretrain's cloud:" in done.stdout

    # the chain's own evaluation swept the demo's drops too, scored by the masks
    recorded = json.loads((tmp_path / "dtu_scan37" / "pipeline" / "pipeline.json").read_text())
    for model in ("pretrain", "posttrain"):
        curve = recorded["steps"]["evaluate"][model]["tradeoff"]
        assert [entry["drop"] for entry in curve] == [0.0, 0.2, 0.4, 0.6, 0.8]
        assert all(0 < entry["mask_coverage"] <= 1 for entry in curve if entry["num_points"]), model
    assert (tmp_path / "dtu_scan37" / "pipeline" / "figures" / "tradeoff.png").is_file()
    assert recorded["steps"]["evaluate"]["posttrain"]["tradeoff_match"]["of"] == 5
