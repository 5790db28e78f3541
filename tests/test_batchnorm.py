"""Precise BatchNorm statistics for the final weights (umvs.train.batchnorm), alone
and at the end of a stage's last epoch."""

from __future__ import annotations

import json
import socket
import types
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from umvs.train.batchnorm import average_across_processes, batchnorm_layers, recalibrate_batchnorm


def _network() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Conv2d(3, 4, 3, padding=1, bias=False), nn.BatchNorm2d(4), nn.ReLU(), nn.Conv2d(4, 2, 1), nn.BatchNorm2d(2))


def _batches(count: int) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(1)
    # batches of different means and spreads: an exponential average would weight the last ones most
    return [torch.randn(2, 3, 5, 6, generator=generator) * (1 + i) + i for i in range(count)]


def test_running_statistics_become_the_plain_mean_over_the_batches():
    network, batches = _network(), _batches(4)
    weights = {k: v.clone() for k, v in network.named_parameters()}
    used = recalibrate_batchnorm(network, batches, lambda model, batch: model(batch), max_batches=10)
    assert used == 4
    # the first layer's expected statistics, batch by batch with the same weights
    conv, norm = network[0], network[1]
    with torch.no_grad():
        features = [conv(batch) for batch in batches]
    means = torch.stack([f.mean(dim=(0, 2, 3)) for f in features])
    variances = torch.stack([f.transpose(0, 1).reshape(4, -1).var(dim=1, unbiased=True) for f in features])
    torch.testing.assert_close(norm.running_mean, means.mean(0))
    torch.testing.assert_close(norm.running_var, variances.mean(0))
    assert int(norm.num_batches_tracked) == 4
    assert all(layer.momentum == 0.1 for layer in batchnorm_layers(network))
    assert all(torch.equal(weights[k], v) for k, v in network.named_parameters())
    assert network.training


def test_max_batches_caps_the_pass_and_nothing_seen_keeps_the_statistics():
    network = _network()
    calls: list[int] = []

    def forward(model, batch):
        calls.append(1)
        model(batch)

    assert recalibrate_batchnorm(network, _batches(5), forward, max_batches=2) == 2 and len(calls) == 2
    before = network[1].running_mean.clone()
    assert recalibrate_batchnorm(network, [], forward, max_batches=3) == 0
    assert torch.equal(network[1].running_mean, before) and int(network[1].num_batches_tracked) == 2
    assert recalibrate_batchnorm(network, _batches(2), forward, max_batches=0) == 0 and len(calls) == 2
    plain = nn.Sequential(nn.Conv2d(3, 2, 1))
    assert recalibrate_batchnorm(plain, _batches(2), forward, max_batches=4) == 0 and len(calls) == 2


def _average_in_a_group(rank: int, port: int, folder: str) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    try:
        network = _network()
        norm = network[1]
        norm.running_mean.fill_(float(rank))  # rank 0: 0, rank 1: 1
        norm.running_var.fill_(1.0 + 2.0 * rank)  # rank 0: 1, rank 1: 3
        weight = network[0].weight.clone()
        average_across_processes(network)
        kept = torch.equal(weight, network[0].weight)
        result = {"mean": norm.running_mean.tolist(), "var": norm.running_var.tolist(), "weights_kept": kept}
        (Path(folder) / f"rank{rank}.json").write_text(json.dumps(result))
    finally:
        dist.destroy_process_group()


def test_workers_end_with_the_mean_of_their_statistics(tmp_path):
    """Two gloo processes on loopback, each with its own running statistics. They are
    spawned and report through files: a forked helper (a ``multiprocessing.Manager``)
    would hold a copy of the pytest-xdist worker's pipes and its Ray driver's sockets,
    and outlive the worker if the worker died."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    mp.spawn(_average_in_a_group, args=(port, str(tmp_path)), nprocs=2, join=True)
    for rank in (0, 1):
        result = json.loads((tmp_path / f"rank{rank}.json").read_text())
        assert result == {"mean": [0.5] * 4, "var": [2.0] * 4, "weights_kept": True}, (rank, result)
    alone = _network()
    before = alone[1].running_var.clone()
    average_across_processes(alone)  # no process group: nothing to average
    assert torch.equal(alone[1].running_var, before)


class _AugmentingTask:
    """A task's two forwards: the training step's on augmented images (scaled and
    shifted here), ``predict``'s on the images as they are."""

    def step(self, model, batch, global_step):
        return {"total": model(batch["images"] * 3.0 + 1.0).sum()}

    def predict(self, model, batch):
        return {"out": model(batch["images"])}


def test_the_stage_pass_forwards_the_batches_un_augmented(tmp_path):
    """The loop's pass gives the statistics of the batches as ``predict`` sees them,
    not those of the step's augmented inputs."""
    from umvs.train.config import ScheduleSection
    from umvs.train.loop import recalibrate
    from umvs.train.runtime import LocalRuntime

    batches = _batches(3)
    network, reference = _network(), _network()
    config = types.SimpleNamespace(stage="posttrain", schedule=ScheduleSection(bn_recalibration_batches=2))
    runtime = LocalRuntime(str(tmp_path), "bn", device="cpu")
    used = recalibrate(_AugmentingTask(), network, [{"images": b} for b in batches], config, runtime, False)
    assert used == 2.0
    recalibrate_batchnorm(reference, batches[:2], lambda model, batch: model(batch), max_batches=2)
    for mine, expected in zip(batchnorm_layers(network), batchnorm_layers(reference), strict=True):
        torch.testing.assert_close(mine.running_mean, expected.running_mean)
        torch.testing.assert_close(mine.running_var, expected.running_var)


def test_a_stage_recomputes_the_statistics_after_its_last_epoch(micro_data, tmp_path):
    """One process: the same run with and without recalibration ends with the same
    weights (it trains nothing) and different running statistics, counted in the
    checkpoint's metrics."""
    from umvs.train.checkpoint import load_checkpoint  # here, not at the top: the spawned processes above import this module
    from umvs.train.trainer import train

    from .test_train import tiny_config

    def run(name: str, batches: int) -> dict:
        config = tiny_config(micro_data, tmp_path, "pretrain", name, runtime={"workers": 0}, schedule={"bn_recalibration_batches": batches})
        return load_checkpoint(train(config).checkpoint)

    plain, precise = run("plain", 0), run("precise", 2)
    assert precise["extra"]["metrics"]["bn/recalibration_batches"] == 2.0
    assert "bn/recalibration_batches" not in plain["extra"]["metrics"]
    tracked = [k for k in precise["model"] if k.endswith("num_batches_tracked")]
    assert tracked and all(int(precise["model"][k]) == 2 for k in tracked), {k: int(precise["model"][k]) for k in tracked}
    for key, value in plain["model"].items():
        if key.endswith(("running_mean", "running_var", "num_batches_tracked")):
            continue
        assert torch.equal(value, precise["model"][key]), key
    assert any(not torch.equal(plain["model"][k], precise["model"][k]) for k in plain["model"] if k.endswith("running_mean"))
