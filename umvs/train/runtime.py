"""Where a training loop runs: one plain process, or a Ray Train worker.

:class:`RayRuntime` maps the loop's needs (rank, device, last checkpoint, loaders, DDP,
reporting) onto Ray Train's context and is the only place of the loop that knows Ray.
"""

from __future__ import annotations

import contextlib
import hashlib
import re
import shutil
from pathlib import Path
from typing import Iterator

import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, RandomSampler

#: Checkpoint folders of :class:`LocalRuntime`: ``checkpoint_000003`` for epoch 3.
_LOCAL_CHECKPOINT = re.compile(r"^checkpoint_(\d{6})$")


class LocalRuntime:
    """One process, no Ray: checkpoints under ``storage/name/checkpoint_{epoch:06d}``,
    the last ``num_to_keep`` kept."""

    rank = 0
    world_size = 1

    def __init__(self, storage: str, name: str, num_to_keep: int = 2, device: str | None = None):
        self.folder = Path(storage) / name
        self.num_to_keep = num_to_keep
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))

    @contextlib.contextmanager
    def latest_checkpoint(self) -> Iterator[Path | None]:
        found = sorted(p for p in self.folder.glob("checkpoint_*") if _LOCAL_CHECKPOINT.match(p.name))
        yield found[-1] if found else None

    def prepare_model(self, model: torch.nn.Module, find_unused_parameters: bool = False) -> torch.nn.Module:
        return model.to(self.device)

    def loader(self, dataset: Dataset, batch_size: int, shuffle: bool, seed: int, workers: int = 0) -> DataLoader:
        generator = torch.Generator().manual_seed(seed)
        sampler = RandomSampler(dataset, generator=generator) if shuffle else None  # type: ignore[arg-type]  # map-style datasets have __len__
        return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=workers, drop_last=shuffle)

    def set_epoch(self, loader: DataLoader, epoch: int) -> None:
        if isinstance(loader.sampler, RandomSampler) and loader.sampler.generator is not None:
            loader.sampler.generator.manual_seed(hash_seed(loader.sampler.generator.initial_seed(), epoch))

    def report(self, metrics: dict, checkpoint_dir: Path | None, epoch: int) -> None:
        if checkpoint_dir is None:
            return
        target = self.folder / f"checkpoint_{epoch:06d}"
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.exists():
            shutil.rmtree(target)
        shutil.copytree(checkpoint_dir, target)
        found = sorted(p for p in self.folder.glob("checkpoint_*") if _LOCAL_CHECKPOINT.match(p.name))
        for old in found[: -self.num_to_keep]:
            shutil.rmtree(old, ignore_errors=True)

    def all_reduce_mean(self, values: dict[str, float]) -> dict[str, float]:
        return values

    def params_in_sync(self, model: torch.nn.Module) -> bool:
        return True


class RayRuntime(LocalRuntime):
    """A Ray Train worker (``TorchTrainer``'s ``train_loop_per_worker``)."""

    def __init__(self):
        import ray.train
        import ray.train.torch

        self._train = ray.train
        context = ray.train.get_context()
        self.rank = context.get_world_rank()
        self.world_size = context.get_world_size()
        self.device = ray.train.torch.get_device()

    @contextlib.contextmanager
    def latest_checkpoint(self) -> Iterator[Path | None]:
        checkpoint = self._train.get_checkpoint()
        if checkpoint is None:
            yield None
            return
        with checkpoint.as_directory() as folder:
            yield Path(folder)

    def prepare_model(self, model: torch.nn.Module, find_unused_parameters: bool = False) -> torch.nn.Module:
        import ray.train.torch

        # Stages whose loss leaves a head unused (the supervised reference ignores the
        # aleatoric head) need DDP's extra autograd traversal.
        return ray.train.torch.prepare_model(model, parallel_strategy_kwargs={"find_unused_parameters": find_unused_parameters})

    def loader(self, dataset: Dataset, batch_size: int, shuffle: bool, seed: int, workers: int = 0) -> DataLoader:
        sampler: DistributedSampler = DistributedSampler(
            dataset, num_replicas=self.world_size, rank=self.rank, shuffle=shuffle, seed=seed, drop_last=shuffle
        )
        return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=workers, drop_last=shuffle)

    def set_epoch(self, loader: DataLoader, epoch: int) -> None:
        if isinstance(loader.sampler, DistributedSampler):
            loader.sampler.set_epoch(epoch)

    def report(self, metrics: dict, checkpoint_dir: Path | None, epoch: int) -> None:
        checkpoint = self._train.Checkpoint.from_directory(str(checkpoint_dir)) if checkpoint_dir is not None else None
        self._train.report(metrics, checkpoint=checkpoint, checkpoint_dir_name=f"checkpoint_{epoch:06d}")

    def all_reduce_mean(self, values: dict[str, float]) -> dict[str, float]:
        if self.world_size == 1 or not torch.distributed.is_initialized():
            return values
        keys = sorted(values)
        tensor = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=self._collective_device())
        torch.distributed.all_reduce(tensor)
        return {k: float(v) / self.world_size for k, v in zip(keys, tensor.tolist())}

    def params_in_sync(self, model: torch.nn.Module) -> bool:
        if self.world_size == 1 or not torch.distributed.is_initialized():
            return True
        digests: list = [None] * self.world_size
        torch.distributed.all_gather_object(digests, parameter_digest(model))
        return len(set(digests)) == 1

    def _collective_device(self) -> torch.device:
        return self.device if torch.distributed.get_backend() == "nccl" else torch.device("cpu")


def parameter_digest(model: torch.nn.Module) -> str:
    """SHA-256 over every parameter's bytes: equal digests mean identical weights.

    Buffers are left out: DDP broadcasts BatchNorm's running statistics from rank 0
    at the start of each forward, so after a step every rank holds its own."""
    digest = hashlib.sha256()
    for name, parameter in sorted(model.named_parameters()):
        digest.update(name.encode())
        digest.update(parameter.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def hash_seed(*parts: int) -> int:
    """A 63-bit seed from integers, stable across processes (unlike ``hash``)."""
    digest = hashlib.sha256(":".join(str(int(p)) for p in parts).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1
