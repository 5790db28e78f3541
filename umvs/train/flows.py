"""RGB2Flow at work: flows for stage 1, on the fly or into a flow cache.

Flows are estimated at the image resolution by PWC-Lite and brought to the depth
map's resolution by sampling every ``1/scale``-th pixel and scaling the vectors — the
project's convention that a 1/4-resolution map is the full one at ``[::4, ::4]``.
"""

from __future__ import annotations

import logging
import time

import torch

from umvs.errors import ConfigError
from umvs.io.flowcache import FlowCache
from umvs.models.pwcnet import PWCLite, estimate_flow
from umvs.progress import track

log = logging.getLogger(__name__)


def flows_for_views(flow_model: PWCLite, images: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference-to-source flows of every source view of ``images (B, V, 3, H, W)``
    (view 0 the reference), and back: ``flow_fw, flow_bw (B, V-1, 2, h, w)`` at
    ``scale`` of the images, in pixels of ``(h, w)``."""
    batch, views = images.shape[:2]
    reference = images[:, :1].expand(-1, views - 1, -1, -1, -1).reshape(batch * (views - 1), *images.shape[2:])
    sources = images[:, 1:].reshape(batch * (views - 1), *images.shape[2:])
    flow_fw, flow_bw = estimate_flow(flow_model, reference, sources)
    flow_fw, flow_bw = downscale_flow(flow_fw, scale), downscale_flow(flow_bw, scale)
    shape = (batch, views - 1) + tuple(flow_fw.shape[1:])
    return flow_fw.reshape(shape), flow_bw.reshape(shape)


def downscale_flow(flow: torch.Tensor, scale: float) -> torch.Tensor:
    """``(N, 2, H, W)`` flow → the same flow at ``scale`` (1 / an integer), in pixels of
    the new resolution."""
    step = round(1.0 / scale)
    if step < 1 or abs(step * scale - 1.0) > 1e-9:
        raise ConfigError("scale", "1 / an integer (e.g. 0.25)", scale)
    return flow[:, :, ::step, ::step] * scale


def build_flow_cache(
    flow_model: PWCLite, dataset, root: str, scale: float, *, model_hash: str = "", progress: bool = True, manifest: bool = True
) -> dict:
    """Estimate and store the flows of every (reference, source) pair of ``dataset``
    (an :class:`~umvs.data.datasets.MVSDataset`); pairs already cached are skipped, so
    an interrupted build resumes. Returns a summary (pairs written, skipped, seconds).
    ``manifest=False``: one shard of a cache built by several workers; the caller
    writes the manifest once every shard is done."""
    cache = FlowCache(root)
    started = time.perf_counter()
    written = skipped = 0
    device = next(flow_model.parameters()).device
    for index in track(range(len(dataset)), "flow cache", "view", enabled=progress):
        item = dataset.items[index]
        todo = [src for src in item.src_views if not cache.has(item.scene, item.ref_view, src)]
        if not todo:
            skipped += len(item.src_views)
            continue
        sample = dataset[index]
        flow_fw, flow_bw = flows_for_views(flow_model, sample["images"].unsqueeze(0).to(device), scale)
        for j, src in enumerate(int(s) for s in sample["src_views"]):
            if src in todo:
                cache.write(item.scene, item.ref_view, src, flow_fw[0, j].cpu().numpy(), flow_bw[0, j].cpu().numpy())
                written += 1
            else:
                skipped += 1
    summary = {"pairs_written": written, "pairs_skipped": skipped, "seconds": round(time.perf_counter() - started, 3)}
    if manifest:
        write_flow_manifest(root, scale, model_hash, written + skipped)
    log.info("flow cache %s: %s", root, summary)
    return summary


def write_flow_manifest(root: str, scale: float, model_hash: str, pairs: int) -> None:
    """Mark the flow cache at ``root`` complete: ``pairs`` flows of model ``model_hash``."""
    FlowCache(root).write_manifest(scale=scale, dtype="float16", model_hash=model_hash, pairs=pairs)
