"""The epoch loop shared by every stage, in one process or in a Ray Train worker.

``run_training(config, runtime, tracker)``: seed, build the stage's task, resume from
the runtime's newest intact checkpoint (else ``runtime.resume_from``), then per epoch
train, validate (rank 0), log, and report a checkpoint holding model, optimizer,
scheduler, epoch, step and config.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import random
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from umvs.config import to_dict
from umvs.io import storage
from umvs.models.outputs import subsample_step
from umvs.progress import Progress, configure_worker, track
from umvs.train.batchnorm import average_across_processes, recalibrate_batchnorm
from umvs.train.checkpoint import CHECKPOINT_FILE, load_resumable, save_checkpoint, unwrap
from umvs.train.config import TrainConfig
from umvs.train.runtime import LocalRuntime, hash_seed
from umvs.train.stages import GT_SCALE, Task, depth_error_maps, make_task, to_device
from umvs.train.tracking import NullTracker

log = logging.getLogger(__name__)

#: Name of the file, beside the run's checkpoints, that marks an injected crash as done.
CRASH_MARKER = ".crash_injected"


def run_training(config: TrainConfig, runtime: LocalRuntime, tracker: NullTracker | None = None) -> dict:
    """Train ``config``'s stage to ``schedule.epochs`` and return the last epoch's
    metrics (with ``epoch``, ``step``, ``lr`` and ``ddp/params_in_sync``: 1.0 when
    every worker holds bit-identical weights)."""
    tracker = tracker if (tracker is not None and runtime.rank == 0) else NullTracker()
    if runtime.remote:  # a Ray Train worker: its lines reach the driver tagged with stage and rank
        configure_worker(config.stage, runtime.rank)
    seed_everything(config.runtime.seed, runtime.rank)
    if config.runtime.threads_per_worker:
        torch.set_num_threads(config.runtime.threads_per_worker)
    task = make_task(config)
    device = runtime.device
    model = task.build_model().to(device)
    task.prepare(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.optim.lr, weight_decay=config.optim.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=config.optim.lr_decay_every, gamma=config.optim.lr_decay)
    use_amp = bool(config.runtime.amp and device.type == "cuda")
    scaler = torch.amp.GradScaler(device.type, enabled=use_amp)

    start_epoch, global_step = 0, 0
    with runtime.latest_checkpoint() as latest:
        folder: Path | str | None = latest
        if folder is None and config.runtime.resume_from:
            folder = config.runtime.resume_from  # a folder or a URI: load_resumable reads either
        if folder is not None:
            state = load_resumable(folder, map_location=device)
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            if state.get("scaler"):
                scaler.load_state_dict(state["scaler"])
            start_epoch, global_step = state["epoch"] + 1, state["step"]
            log.info("rank %d resumed from %s at epoch %d, step %d", runtime.rank, folder, start_epoch, global_step)
    model = runtime.prepare_model(model, find_unused_parameters=task.find_unused_parameters)
    placement = runtime.placements(device)  # where every worker runs, read inside each (a collective)
    tracker.log_dict({"workers": placement}, "placement.json")

    train_set = task.train_dataset()
    loader = runtime.loader(
        train_set, config.schedule.batch_size, shuffle=True, seed=config.runtime.seed, workers=config.data.loader_workers
    )
    val_set = task.val_dataset() if runtime.rank == 0 else None
    metrics: dict = {"epoch": start_epoch - 1, "step": global_step}
    for epoch in range(start_epoch, config.schedule.epochs):
        seed_everything(config.runtime.seed, runtime.rank, epoch)  # a resumed epoch draws what it would have
        runtime.set_epoch(loader, epoch)
        if hasattr(train_set, "set_epoch"):
            train_set.set_epoch(epoch)
        train_metrics, global_step = train_epoch(
            task, model, loader, optimizer, scaler, config, runtime, tracker, epoch, global_step, use_amp
        )
        scheduler.step()
        metrics = {f"train/{k}": v for k, v in runtime.all_reduce_mean(train_metrics).items()}
        if epoch == config.schedule.epochs - 1 and config.schedule.bn_recalibration_batches:
            metrics["bn/recalibration_batches"] = recalibrate(task, model, loader, config, runtime, use_amp)
        if val_set is not None:
            metrics.update(validate(task, unwrap(model), val_set, config, device, tracker, epoch))
        metrics.update(epoch=epoch, step=global_step, lr=optimizer.param_groups[0]["lr"])
        metrics["ddp/params_in_sync"] = float(runtime.params_in_sync(model))  # a collective: every rank
        tracker.log_metrics({f"epoch/{k}": v for k, v in metrics.items() if k not in ("epoch", "step")}, step=epoch)
        report_epoch(
            runtime, tracker, metrics, model, optimizer, scheduler, scaler, epoch, global_step, config, task.network_spec(model), placement
        )
    return {**metrics, "placement": placement}


def train_epoch(
    task: Task, model, loader, optimizer, scaler, config: TrainConfig, runtime, tracker, epoch: int, global_step: int, use_amp: bool
):
    """One epoch of steps; returns the epoch's mean of every term and the new step.
    Rank 0 shows its progress: step, loss, samples/s of all workers, ETA."""
    model.train()
    sums: dict[str, float] = defaultdict(float)
    count = 0
    started = time.perf_counter()
    window_start, window_samples = started, 0
    limit = config.schedule.max_steps_per_epoch
    steps = len(loader) if limit is None else min(len(loader), limit)
    desc = f"{config.stage} epoch {epoch + 1}/{config.schedule.epochs}"
    with Progress(steps, desc, "step", enabled=runtime.rank == 0) as bar:
        for index, batch in enumerate(loader):
            if limit is not None and index >= limit:
                break
            values = train_step(task, model, batch, optimizer, scaler, config, runtime, global_step, use_amp)
            global_step += 1
            for key, value in values.items():
                sums[key] += value
            count += 1
            window_samples += len(batch["images"])
            now = time.perf_counter()
            all_workers_rate = count * len(batch["images"]) * runtime.world_size / max(now - started, 1e-9)
            bar.update(1, loss=values["total"], **{"samples/s": all_workers_rate})
            if global_step % config.schedule.log_every == 0:
                rate = window_samples / max(now - window_start, 1e-9)
                tracker.log_metrics(
                    {**{f"step/{k}": v for k, v in values.items()}, "step/lr": optimizer.param_groups[0]["lr"], "step/samples_per_s": rate},
                    step=global_step,
                )
                if runtime.rank == 0:
                    log.info("epoch %d step %d loss %.4f (%.2f samples/s per worker)", epoch, global_step, values["total"], rate)
                window_start, window_samples = now, 0
    seconds = time.perf_counter() - started
    means = {k: v / max(count, 1) for k, v in sums.items()}
    means["samples_per_s"] = count * config.schedule.batch_size * runtime.world_size / max(seconds, 1e-9)
    means["steps"] = float(count)
    return means, global_step


def recalibrate(task: Task, model, loader, config: TrainConfig, runtime, use_amp: bool) -> float:
    """The final weights' BatchNorm statistics (:func:`recalibrate_batchnorm`) over
    ``schedule.bn_recalibration_batches`` of each worker's training batches, averaged
    over the workers; returns the batches used per worker (their mean). Rank 0 shows
    its progress.

    The batches go through ``task.predict``, the forward that labelling and evaluation
    run, not through ``task.step``: a step may augment its inputs (post-training's
    colour jitter and masked rectangles), and statistics of augmented images would
    not be those of the images the model is used on."""
    module = unwrap(model)  # not through DDP, which would broadcast rank 0's statistics at each forward
    count = min(len(loader), config.schedule.bn_recalibration_batches)

    def forward(network, batch):
        with torch.autocast(runtime.device.type, enabled=use_amp):
            task.predict(network, to_device(batch, runtime.device))

    desc = f"{config.stage} BatchNorm statistics"
    batches = track(itertools.islice(loader, count), desc, "batch", total=count, enabled=runtime.rank == 0)
    used = recalibrate_batchnorm(module, batches, forward, count)
    average_across_processes(module)
    return runtime.all_reduce_mean({"used": float(used)})["used"]


def train_step(
    task: Task, model, batch, optimizer, scaler, config: TrainConfig, runtime, global_step: int, use_amp: bool
) -> dict[str, float]:
    """One optimizer step on ``batch``; returns its scalar loss terms (``total`` among them)."""
    maybe_crash(config, runtime, global_step)
    batch = to_device(batch, runtime.device)
    with torch.autocast(runtime.device.type, enabled=use_amp):
        terms = task.step(model, batch, global_step)
    loss = terms["total"]
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    if config.optim.grad_clip is not None:
        scaler.unscale_(optimizer)
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip)
    scaler.step(optimizer)
    scaler.update()
    return {k: float(v.detach()) for k, v in terms.items() if isinstance(v, torch.Tensor) and v.numel() == 1}


@torch.no_grad()
def validate(task: Task, model, dataset, config: TrainConfig, device, tracker, epoch: int) -> dict[str, float]:
    """Depth error against GT on held-out scenes (only to measure) and PNG maps."""
    from umvs.eval.depth_metrics import depth_errors
    from umvs.eval.plots import depth_panel

    if config.stage == "flow":
        return {}
    model.eval()
    loader = torch.utils.data.DataLoader(dataset, batch_size=1, shuffle=False)
    errors: dict[str, list] = defaultdict(list)
    for index, batch in enumerate(loader):
        if config.schedule.val_max_batches is not None and index >= config.schedule.val_max_batches:
            break
        batch = to_device(batch, device)
        maps = depth_error_maps(task.predict(model, batch), batch, task.depth_scale)
        if "depth_gt" not in maps or not maps["has_gt"][0]:
            continue
        interval = float(batch["depth_values"][0, 1] - batch["depth_values"][0, 0])
        result = depth_errors(maps["depth"][0], maps["depth_gt"][0], maps["mask_gt"][0], interval=interval)
        for key, value in result.items():
            if isinstance(value, (int, float)) and np.isfinite(value):
                errors[key].append(float(value))
        if index == 0 and epoch % config.schedule.image_every == 0:
            step = subsample_step(1.0, GT_SCALE)  # the maps are at the ground truth's scale
            reference = batch["images"][0, 0].permute(1, 2, 0).cpu().numpy()[::step, ::step]
            sigma = np.sqrt(maps["sigma2"][0]) if "sigma2" in maps else None
            panel = depth_panel(reference, maps["depth"][0], maps["depth_gt"][0], sigma, maps["mask_gt"][0])
            tracker.log_image(panel, key=f"val/{batch['scene'][0]}_{int(batch['ref_view'][0])}", step=epoch)
    model.train()
    return {f"val/{k}": float(np.mean(v)) for k, v in errors.items()}


def report_epoch(
    runtime,
    tracker,
    metrics,
    model,
    optimizer,
    scheduler,
    scaler,
    epoch,
    step,
    config: TrainConfig,
    network: dict | None = None,
    placement: list[dict] | None = None,
) -> None:
    """Rank 0 writes the checkpoint and logs it; every rank calls ``report`` (a
    barrier). Rank 0's report also carries ``placement`` (JSON) to the driver."""
    scalar_metrics = {k: v for k, v in metrics.items() if isinstance(v, (int, float))}
    if runtime.rank != 0:
        runtime.report(scalar_metrics, None, epoch)
        return
    with tempfile.TemporaryDirectory(prefix="umvs-ckpt-") as folder:
        save_checkpoint(
            folder,
            model=model,
            optimizer=optimizer,
            scheduler=scheduler,
            scaler=scaler,
            epoch=epoch,
            step=step,
            config=to_dict(config),
            extra={"metrics": scalar_metrics},
            network=network,
        )
        tracker.log_artifact(Path(folder) / CHECKPOINT_FILE, "checkpoint")
        runtime.report({**scalar_metrics, "placement": json.dumps(placement or [])}, Path(folder), epoch)


def maybe_crash(config: TrainConfig, runtime, global_step: int) -> None:
    """Fault injection for tests (``runtime.crash_at_step``): one worker dies, once."""
    crash_at = config.runtime.crash_at_step
    victim = 1 if runtime.world_size > 1 else 0
    if crash_at is None or global_step != crash_at or runtime.rank != victim:
        return
    marker = storage.join(config.runtime.storage, config.runtime.name, CRASH_MARKER)
    if storage.exists(marker):
        return
    storage.write_bytes(marker, f"worker {runtime.rank} exited at step {global_step}\n".encode())
    log.warning("fault injection: worker %d exits at step %d", runtime.rank, global_step)
    os._exit(1)


def seed_everything(seed: int, rank: int, epoch: int = -1) -> None:
    """Per-worker, per-epoch seeds: ``(seed, rank, epoch)`` → python, numpy and torch."""
    worker_seed = hash_seed(seed, rank, epoch) % (2**31)
    random.seed(worker_seed)
    np.random.seed(worker_seed)
    torch.manual_seed(worker_seed)
