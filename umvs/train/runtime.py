"""Where a training loop runs: one plain process, or a Ray Train worker.

:class:`RayRuntime` maps the loop's needs (rank, device, last checkpoint, loaders, DDP,
reporting) onto Ray Train's context and is the only place of the loop that knows Ray.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
from pathlib import Path
from typing import Iterator

import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, RandomSampler

from umvs.devices import worker_device
from umvs.errors import DatasetFormatError
from umvs.io import storage as storage_io  # __init__'s argument 'storage' is a folder or a URI
from umvs.train.checkpoint import (
    CHECKPOINT_FILE,
    checkpoint_folders,
    commit_checkpoint,
    load_resumable,
    newest_intact,
    remove_uncommitted,
)
from umvs.train.ray_instance import placement

log = logging.getLogger(__name__)


class LocalRuntime:
    """One process, no Ray: checkpoints under ``storage/name/checkpoint_{epoch:06d}``,
    each committed by one rename (on an object store, ``storage`` a URI: uploaded file
    by file, :func:`commit_checkpoint`), the last ``num_to_keep`` kept; resume takes
    the newest that loads."""

    rank = 0
    world_size = 1
    #: A Ray worker process (its logging is set up by the loop), not the driver.
    remote = False

    def __init__(self, storage: str, name: str, num_to_keep: int = 2, device: str | None = None):
        self.folder = storage_io.join(storage, name)
        self.num_to_keep = num_to_keep
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))

    @contextlib.contextmanager
    def latest_checkpoint(self) -> Iterator[Path | str | None]:
        remove_uncommitted(self.folder)
        found = newest_intact(checkpoint_folders(self.folder))
        yield found[0] if found else None

    def prepare_model(self, model: torch.nn.Module, find_unused_parameters: bool = False) -> torch.nn.Module:
        return model.to(self.device)

    def loader(self, dataset: Dataset, batch_size: int, shuffle: bool, seed: int, workers: int = 0) -> DataLoader:
        sampler = EpochRandomSampler(dataset, seed) if shuffle else None
        return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=workers, drop_last=shuffle)

    def set_epoch(self, loader: DataLoader, epoch: int) -> None:
        if isinstance(loader.sampler, EpochRandomSampler):
            loader.sampler.set_epoch(epoch)

    def report(self, metrics: dict, checkpoint_dir: Path | None, epoch: int) -> None:
        if checkpoint_dir is None:
            return
        commit_checkpoint(checkpoint_dir, storage_io.join(self.folder, f"checkpoint_{epoch:06d}"))
        for old in checkpoint_folders(self.folder)[: -self.num_to_keep]:
            storage_io.remove(old)

    def all_reduce_mean(self, values: dict[str, float]) -> dict[str, float]:
        return values

    def params_in_sync(self, model: torch.nn.Module) -> bool:
        return True

    def placements(self, device: torch.device) -> list[dict]:
        """Where every worker runs (:func:`umvs.train.ray_instance.placement`), rank order."""
        return [placement(device)]


class RayRuntime(LocalRuntime):
    """A Ray Train worker (``TorchTrainer``'s ``train_loop_per_worker``)."""

    remote = True

    def __init__(self, gpus: float = 0.0):
        import ray.train
        import ray.train.torch

        self._train = ray.train
        context = ray.train.get_context()
        self.rank = context.get_world_rank()
        self.world_size = context.get_world_size()
        device = worker_device(gpus, f"Ray Train worker {self.rank}")  # raises where GPUs were given but CUDA is missing
        self.device = ray.train.torch.get_device() if device.type == "cuda" else device

    @contextlib.contextmanager
    def latest_checkpoint(self) -> Iterator[Path | None]:
        checkpoint = self._train.get_checkpoint()
        if checkpoint is None:
            yield None
            return
        with checkpoint.as_directory() as folder:
            problem = _damage(Path(folder))
            if problem is None:
                yield Path(folder)
                return
        yield _intact_predecessor(checkpoint, problem)

    def prepare_model(self, model: torch.nn.Module, find_unused_parameters: bool = False) -> torch.nn.Module:
        import ray.train.torch

        # Stages whose loss leaves a head unused (the supervised reference ignores the
        # aleatoric head) need DDP's extra autograd traversal.
        return ray.train.torch.prepare_model(
            model, move_to_device=self.device, parallel_strategy_kwargs={"find_unused_parameters": find_unused_parameters}
        )

    def placements(self, device: torch.device) -> list[dict]:
        here = placement(device)
        if self.world_size == 1 or not torch.distributed.is_initialized():
            return [here]
        gathered: list = [None] * self.world_size
        torch.distributed.all_gather_object(gathered, here)  # a collective: every rank
        return gathered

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
        return collective_device(self.device)


class EpochRandomSampler(RandomSampler):
    """A shuffle whose order in epoch ``e`` depends on ``(seed, e)`` only, like
    ``DistributedSampler``'s: a resumed run draws what the uninterrupted one drew."""

    def __init__(self, dataset: Dataset, seed: int):
        self.seed = seed
        self._epoch_generator = torch.Generator().manual_seed(seed)
        super().__init__(dataset, generator=self._epoch_generator)  # type: ignore[arg-type]  # map-style datasets have __len__

    def set_epoch(self, epoch: int) -> None:
        self._epoch_generator.manual_seed(epoch_seed(self.seed, epoch))


def epoch_seed(seed: int, epoch: int) -> int:
    """The shuffle seed of ``epoch`` in a run of base ``seed``."""
    return hash_seed(seed, epoch)


def _damage(folder: Path) -> str | None:
    """Why the checkpoint in ``folder`` cannot be resumed from, or ``None``."""
    try:
        load_resumable(folder)
    except DatasetFormatError as exc:
        return str(exc)
    return None


def _intact_predecessor(checkpoint, problem: str) -> Path:
    """The newest intact checkpoint older than Ray's damaged latest ``checkpoint``,
    looked for beside it; only on a local (or NFS-mounted) storage path, where the
    run's folders can be listed reliably.

    Raises:
        DatasetFormatError: naming the damaged file, when none is found.
    """
    damaged = Path(checkpoint.path)
    local = getattr(checkpoint.filesystem, "type_name", None) == "local"
    older = [folder for folder in map(Path, checkpoint_folders(damaged.parent)) if folder.name < damaged.name] if local else []
    found = newest_intact(older)
    if found is None:
        where = "" if local else f" (storage {checkpoint.filesystem.type_name}: older checkpoints are not searched)"
        raise DatasetFormatError(
            damaged / CHECKPOINT_FILE, f"an intact checkpoint to resume from, or an intact older one beside it{where}", found=problem
        )
    log.warning("Ray Train's latest checkpoint %s is damaged (%s): resuming from %s", damaged / CHECKPOINT_FILE, problem, found[0])
    return Path(found[0])


def collective_device(device: torch.device) -> torch.device:
    """Where the tensors of a ``torch.distributed`` collective live: ``device`` (a GPU)
    under NCCL, the CPU under gloo."""
    return device if torch.distributed.get_backend() == "nccl" else torch.device("cpu")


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
