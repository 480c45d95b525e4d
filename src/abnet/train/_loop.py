"""The generic training loop: Adam + MSE mini-batches, per-epoch validation and checkpoints.

One loop serves every model of the registry (the model supplies its loss). It checkpoints
atomically after each epoch and resumes bit for bit on CPU (model, optimizer, every RNG and
the epoch are restored). Launched by ``torchrun`` (``WORLD_SIZE > 1``) it trains data
parallel with ``torch.distributed`` (gloo, ``DistributedDataParallel``): each global batch of
``batch_size`` samples is split across the ranks, gradients are averaged, and rank 0 writes the
checkpoint.
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn

from .._errors import NonFiniteLossError
from ..models import Policy
from ._checkpoint import CHECKPOINT_NAME, capture_rng, load_checkpoint, restore_rng, save_checkpoint

__all__ = ["Split", "TrainConfig", "TrainResult", "fit", "parameter_digest"]

FORMAT = "abnet-checkpoint-v1"


@dataclass(frozen=True)
class Split:
    """Training or validation samples as tensors.

    Attributes:
        x: ``(N, n)`` true states (for the HOCBF constraints).
        z: ``(N, d)`` normalised observations (the model input).
        u: ``(N, q)`` expert control labels.
    """

    x: Tensor
    z: Tensor
    u: Tensor

    def __post_init__(self) -> None:
        for name in ("x", "z", "u"):
            value = getattr(self, name)
            if not isinstance(value, Tensor) or value.ndim != 2:
                got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ValueError(f"{name} must be a 2-D tensor (N, features), got {got}")
        if not self.x.shape[0] == self.z.shape[0] == self.u.shape[0]:
            raise ValueError(
                "x, z and u must have the same number of rows, got "
                f"{self.x.shape[0]}, {self.z.shape[0]} and {self.u.shape[0]}"
            )

    def __len__(self) -> int:
        return self.x.shape[0]

    def take(self, index: Tensor) -> Split:
        """Rows ``index`` of every tensor."""
        return Split(self.x[index], self.z[index], self.u[index])


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (Appendix B: Adam, learning rate 1e-3, MSE; batch 64).

    Attributes:
        epochs: total number of epochs (a resumed run continues up to this number).
        batch_size: global mini-batch size (split across ranks under ``torchrun``).
        lr: Adam learning rate.
        seed: seed of the mini-batch shuffling generator.
        progress: show a tqdm bar and per-epoch lines (rank 0 only).
        val_batch: chunk size of the validation pass.
    """

    epochs: int = 20
    batch_size: int = 64
    lr: float = 1e-3
    seed: int = 0
    progress: bool = True
    val_batch: int = 2048

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "val_batch"):
            value = getattr(self, name)
            least = 0 if name == "epochs" else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"{name} must be an int >= {least}, got {value!r}")
        if not (isinstance(self.lr, (int, float)) and self.lr > 0):
            raise ValueError(f"lr must be a positive number, got {self.lr!r}")


@dataclass
class TrainResult:
    """What :func:`fit` did.

    Attributes:
        history: one dict per epoch (``epoch``, ``train_loss``, ``val_loss``, ``seconds``).
        checkpoint: the checkpoint file (``None`` without ``out``).
        resumed_from: the epoch a resumed run started from (``None`` for a fresh run).
        world_size: number of data-parallel processes.
        ranks_agree: under ``torchrun``, whether every rank ended with identical parameters.
        finalize: what :meth:`Policy.finalize` reported.
        seconds: wall time of this call.
    """

    history: list[dict[str, float]] = field(default_factory=list)
    checkpoint: Path | None = None
    resumed_from: int | None = None
    world_size: int = 1
    ranks_agree: bool | None = None
    finalize: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0


class _LossModule(nn.Module):
    """Wraps ``policy.loss`` as ``forward`` so that DDP sees (and syncs) the training step."""

    def __init__(self, policy: Policy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, x: Tensor, z: Tensor, u: Tensor) -> Tensor:
        return self.policy.loss(x, z, u)


def parameter_digest(module: nn.Module) -> str:
    """SHA-256 of every parameter and buffer (name, dtype, bytes), for exact comparisons."""
    digest = hashlib.sha256()
    for name, value in module.state_dict().items():
        digest.update(name.encode())
        digest.update(str(value.dtype).encode())
        digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def _distributed() -> tuple[int, int]:
    """(rank, world size), initialising a gloo process group under ``torchrun``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group("gloo")
        local = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // local))
    return dist.get_rank(), dist.get_world_size()


def _unused_parameters(policy: Policy, data: Split) -> bool:
    """Whether some trainable parameter gets no gradient from the loss (DDP must be told)."""
    with torch.random.fork_rng(devices=[]):
        sample = data.take(torch.arange(min(2, len(data))))
        policy.zero_grad(set_to_none=True)
        policy.loss(sample.x, sample.z, sample.u).backward()
        unused = any(p.grad is None for p in policy.parameters() if p.requires_grad)
        policy.zero_grad(set_to_none=True)
    return unused


@torch.no_grad()
def _validate(policy: Policy, data: Split, chunk: int) -> float:
    was_training = policy.training
    policy.eval()
    total = 0.0
    try:
        for start in range(0, len(data), chunk):
            part = data.take(torch.arange(start, min(start + chunk, len(data))))
            total += float((policy(part.x, part.z) - part.u).square().sum())
    finally:
        policy.train(was_training)
    return total / (len(data) * data.u.shape[1])


def _finite_parameters(module: nn.Module) -> bool:
    """Whether every parameter of ``module`` is finite (one device synchronisation).

    A NaN or an infinity makes its tensor's sum non-finite (``inf - inf`` is NaN), and
    summing costs far less than an elementwise ``isfinite`` per tensor.
    """
    sums = [p.detach().sum().double() for p in module.parameters()]
    return bool(torch.isfinite(torch.stack(sums).sum())) if sums else True


def _parameter_error(module: nn.Module, epoch: int, step: int) -> NonFiniteLossError:
    """The error for a module with a non-finite parameter (its first non-finite value)."""
    bad = next(v.detach() for v in module.parameters() if not torch.isfinite(v).all())
    return NonFiniteLossError("model parameters after the optimizer step",
                              float(bad[~torch.isfinite(bad)][0]), epoch, step)


def _log(message: str, show: bool) -> None:
    if show:
        from tqdm.auto import tqdm

        tqdm.write(message, file=sys.stderr)


def fit(
    policy: Policy,
    train: Split,
    valid: Split | None = None,
    *,
    config: TrainConfig | None = None,
    out: str | os.PathLike[str] | None = None,
    resume: bool = False,
    overwrite: bool = False,
    metadata: dict[str, Any] | None = None,
    on_epoch: Callable[[dict[str, float]], None] | None = None,
) -> TrainResult:
    """Train ``policy`` by Adam on its own loss, with per-epoch validation and checkpoints.

    Seed the global torch RNG before building ``policy`` for a reproducible initialisation;
    the mini-batch order comes from a generator seeded with ``config.seed``.

    Args:
        policy: a registry model (see :func:`abnet.models.build_policy`).
        train: training samples.
        valid: validation samples (per-epoch loss, and :meth:`Policy.finalize`); ``None``
            uses ``train``.
        config: optimisation settings.
        out: folder of ``checkpoint.pt``, written atomically after every epoch; ``None``
            keeps nothing on disk.
        resume: continue from the checkpoint in ``out`` (exactly, on CPU). A finished run
            returns at once. The run must be the same: model, training and validation
            data (compared by content), ``batch_size``, ``lr`` and ``seed``; ``epochs`` may
            grow an unfinished run (the new total is recorded), never end before the
            checkpoint. Any other change raises ``ValueError`` naming it.
        overwrite: replace a checkpoint already in ``out`` by a fresh run (without it, and
            without ``resume``, a checkpoint in ``out`` raises ``ValueError``).
        metadata: extra JSON-ready entries stored in the checkpoint (task, normalisation
            statistics, data source, ...).
        on_epoch: called with each epoch's record after its checkpoint is written.

    Returns:
        A :class:`TrainResult`.
    """
    config = config or TrainConfig()
    if not isinstance(policy, Policy):
        raise TypeError(f"policy must be an abnet.train Policy, got {type(policy).__name__}")
    if len(train) == 0:
        raise ValueError("train must hold at least one sample, got 0")
    valid = train if valid is None else valid
    if resume and out is None:
        raise ValueError("resume=True needs out= (the folder of the checkpoint to resume)")
    started = time.perf_counter()
    rank, world = _distributed()
    show = config.progress and rank == 0
    generator = torch.Generator().manual_seed(config.seed)
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.lr)
    result = TrainResult(world_size=world)
    start_epoch = 0
    target = None if out is None else Path(out) / CHECKPOINT_NAME
    data_digest = _data_digest(train, valid)
    if not resume and not overwrite and target is not None and target.is_file():
        raise ValueError(f"{out} already holds a checkpoint ({target}); continue that run "
                         "with resume=True (--resume) or replace it with overwrite=True "
                         "(--overwrite)")
    if resume:
        assert target is not None
        state = load_checkpoint(target)
        _check_compatible(state, policy)
        _check_same_run(state, config, data_digest, out)
        if state["finalized"] and state["epoch"] < config.epochs:
            raise ValueError(
                f"the checkpoint in {out} is finished at epoch {state['epoch']}; it cannot be "
                f"continued to epochs={config.epochs}"
            )
        start_epoch = int(state["epoch"])
        result.history = list(state["history"])
        result.resumed_from = start_epoch
        result.finalize = dict(state.get("finalize_info", {}))
        result.checkpoint = target
        if state["finalized"]:
            policy.mark_finalized()  # e.g. abnet-sc: the tied architecture
            policy.load_state_dict(state["model_state"])
            policy.eval()
            _log(f"{policy.name}: finished run in {target}, nothing to do", show)
            result.seconds = time.perf_counter() - started
            return result
        policy.load_state_dict(state["model_state"])
        optimizer.load_state_dict(state["optimizer"])
        restore_rng(state["rng"], generator)
        _log(f"resuming {policy.name} from epoch {start_epoch} ({target})", show)

    trainer: nn.Module = _LossModule(policy)
    if world > 1:
        find_unused = _unused_parameters(policy, train)
        trainer = nn.parallel.DistributedDataParallel(trainer, find_unused_parameters=find_unused)

    def checkpoint(epoch: int) -> None:
        if target is None:
            return
        if rank == 0:
            save_checkpoint(
                {
                    "format": FORMAT,
                    "epoch": epoch,
                    "model": policy.config(),
                    "model_state": policy.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "rng": capture_rng(generator),
                    "history": result.history,
                    "train_config": asdict(config),
                    "finalized": policy.finalized,
                    "finalize_info": result.finalize,
                    "world_size": world,
                    "data_digest": data_digest,
                    "metadata": dict(metadata or {}),
                },
                target,
            )
        if world > 1:
            dist.barrier()
        result.checkpoint = target

    batches = math.ceil(len(train) / config.batch_size)
    for epoch in range(start_epoch, config.epochs):
        t0 = time.perf_counter()
        policy.train()
        perm = torch.randperm(len(train), generator=generator)
        loss_sum, count = torch.zeros((), dtype=torch.float64), 0
        bar = None
        if show:
            from tqdm.auto import tqdm

            bar = tqdm(total=batches, desc=f"{policy.name} epoch {epoch + 1}/{config.epochs}",
                       leave=False, file=sys.stderr, dynamic_ncols=True)
        for b in range(batches):
            index = perm[b * config.batch_size:(b + 1) * config.batch_size]
            if world > 1:
                if index.numel() < world:  # every rank needs a sample for the collective
                    continue
                index = index[rank::world]
            batch = train.take(index)
            optimizer.zero_grad(set_to_none=True)
            loss = trainer(batch.x, batch.z, batch.u)
            if world == 1 and not bool(torch.isfinite(loss.detach())):
                if bar is not None:
                    bar.close()
                raise NonFiniteLossError("training loss", float(loss.detach()), epoch + 1, b + 1)
            loss.backward()
            optimizer.step()
            if not _finite_parameters(policy):  # the same on every rank (averaged gradients)
                if bar is not None:
                    bar.close()
                raise _parameter_error(policy, epoch + 1, b + 1)
            loss_sum += loss.detach().double() * index.numel()
            count += index.numel()
            if bar is not None:
                bar.update(1)
                if b % 10 == 0:
                    bar.set_postfix(loss=f"{loss.item():.3g}")
        if bar is not None:
            bar.close()
        if world > 1:
            stats = torch.stack([loss_sum, torch.tensor(float(count), dtype=torch.float64)])
            dist.all_reduce(stats)
            loss_sum, count = stats[0], int(stats[1])
        if not bool(torch.isfinite(loss_sum)):  # every rank sees the same reduced sum
            raise NonFiniteLossError("training loss", float(loss_sum), epoch + 1)
        record = {
            "epoch": epoch + 1,
            "train_loss": float(loss_sum) / max(count, 1),
            "val_loss": _validate(policy, valid, config.val_batch),
            "seconds": time.perf_counter() - t0,
        }
        if not math.isfinite(record["val_loss"]):
            raise NonFiniteLossError("validation loss", record["val_loss"], epoch + 1)
        result.history.append(record)
        _log(
            f"{policy.name} epoch {epoch + 1}/{config.epochs}: train loss "
            f"{record['train_loss']:.4g}, val loss {record['val_loss']:.4g} "
            f"({record['seconds']:.1f} s)", show,
        )
        checkpoint(epoch + 1)
        if on_epoch is not None:
            on_epoch(record)

    policy.eval()
    result.finalize = policy.finalize(valid.x, valid.z, valid.u)
    if result.finalize:
        _log(f"{policy.name} finalized: {_short(result.finalize)}", show)
    checkpoint(config.epochs)
    if world > 1:
        digest = parameter_digest(policy)
        digests: list[str | None] = [None] * world
        dist.all_gather_object(digests, digest)
        result.ranks_agree = all(d == digest for d in digests)
    result.seconds = time.perf_counter() - started
    return result


def _short(info: dict[str, Any]) -> str:
    parts = []
    for key, value in info.items():
        if isinstance(value, list):
            shown = ", ".join(f"{v:.3g}" for v in value[:5])
            value = f"[{shown}{', ...' if len(value) > 5 else ''}]"
        parts.append(f"{key}={value}")
    return "; ".join(parts)


def _check_compatible(state: dict[str, Any], policy: Policy) -> None:
    if state.get("format") != FORMAT:
        raise ValueError(f"not an abnet checkpoint (format {state.get('format')!r}, "
                         f"expected {FORMAT!r})")
    saved, mine = dict(state["model"]), policy.config()
    saved.pop("finalized", None)
    mine.pop("finalized", None)
    if saved != mine:
        raise ValueError(f"the checkpoint holds model {saved}, but the run builds {mine}; "
                         "resume with the same --model, --heads and options")


def _data_digest(train: Split, valid: Split) -> str:
    """SHA-256 of the training and validation tensors (dtype, shape and bytes)."""
    digest = hashlib.sha256()
    for split in (train, valid):
        for value in (split.x, split.z, split.u):
            digest.update(f"{value.dtype}{tuple(value.shape)}".encode())
            digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def _check_same_run(state: dict[str, Any], config: TrainConfig, data_digest: str,
                    out: str | os.PathLike[str] | None) -> None:
    """Refuse to resume a checkpoint with settings that would make it another run."""
    saved = dict(state.get("train_config", {}))
    problems = []
    for key, option in (("batch_size", "--batch-size"), ("lr", "--lr"), ("seed", "--seed")):
        if key in saved and saved[key] != getattr(config, key):
            problems.append(f"{key} ({option}) is {saved[key]!r} in the checkpoint, "
                            f"{getattr(config, key)!r} in this run")
    if config.epochs < int(state["epoch"]):
        problems.append(f"epochs (--epochs) {config.epochs} ends before the checkpoint's "
                        f"epoch {state['epoch']}")
    previous = state.get("data_digest")
    if previous is not None and previous != data_digest:
        source = dict(state.get("metadata", {})).get("data_source", "?")
        problems.append(f"the training / validation data (--data, --valid) differ from the "
                        f"checkpoint's (from {source}; content sha256 {previous[:12]} there, "
                        f"{data_digest[:12]} here)")
    if problems:
        raise ValueError(f"cannot resume the run in {out}: " + "; ".join(problems)
                         + ". Resume with the run's own settings, or start afresh with "
                         "overwrite=True (--overwrite)")
