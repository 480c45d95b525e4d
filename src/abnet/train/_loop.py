"""The one training loop of every task: Adam mini-batches, validation, checkpoints, DDP.

The model supplies its loss (``model.training_loss(*inputs)``) and the task's data its
mini-batches (:class:`TrainData`: rows of a :class:`Split` for the robots, frame windows for
driving). The loop checkpoints atomically after each epoch and resumes bit for bit on CPU
(model, optimizer, every RNG and the epoch are restored). Launched by ``torchrun``
(``WORLD_SIZE > 1``) it trains data parallel with ``torch.distributed`` (gloo,
``DistributedDataParallel``; NCCL for a model on CUDA): each global batch is split across the
ranks, the ranks' losses weighted so that the averaged gradient is the whole batch's, and rank
0 writes the checkpoint. The model's device is the training's (a :class:`Split` moves there).
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
import torch.distributed as dist
from torch import Tensor, nn

from .._errors import NonFiniteLossError
from ..checkpoint import (
    CHECKPOINT_NAME,
    FORMAT,
    capture_rng,
    check_checkpoint,
    check_state_dict,
    checkpoint_error,
    contiguous_state,
    format_problem,
    load_checkpoint,
    restore_rng,
    save_checkpoint,
)
from ._logs import RunLog
from ._memory import keep_freed_memory

__all__ = ["NoisySplit", "Split", "TrainConfig", "TrainData", "TrainResult", "fit",
           "parameter_digest"]

_OPTIONS = {"lr": "--lr", "batch_size": "--batch-size", "seed": "--seed",
            "fused_adam": "--fused-adam"}


class TrainData(Protocol):
    """What :func:`fit` needs of a task's training or validation data.

    A batch is an index tensor into the data (rows, or ``(windows, frames)``); its number of
    elements is the weight of its loss in the epoch's mean.
    """

    def __len__(self) -> int:
        """Number of samples (rows, windows)."""

    def batches(self, batch_size: int, generator: torch.Generator) -> Sequence[Tensor]:
        """One epoch's mini-batches, drawn with ``generator`` (the same on every rank)."""

    def inputs(self, index: Tensor) -> tuple[Any, ...]:
        """The arguments of ``model.training_loss`` for a batch."""

    def validation_loss(self, model: nn.Module, chunk: int) -> float | None:
        """The model's validation loss in eval mode (``None``: no validation data)."""

    def finalize(self, model: nn.Module) -> dict[str, Any]:
        """The model's post-training step on this (validation) data; JSON-ready report."""

    def digest(self) -> str:
        """SHA-256 of the content (a resumed run must train on the same data)."""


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

    def to(self, device: str | torch.device) -> Split:
        """The same rows on ``device`` (``self`` when they are there)."""
        device = torch.device(device)
        if self.x.device == device and self.z.device == device and self.u.device == device:
            return self
        return Split(self.x.to(device), self.z.to(device), self.u.to(device))

    def take(self, index: Tensor) -> Split:
        """Rows ``index`` of every tensor."""
        return Split(self.x[index], self.z[index], self.u[index])

    def batches(self, batch_size: int, generator: torch.Generator) -> Sequence[Tensor]:
        """A random permutation of the rows cut into batches."""
        order = torch.randperm(len(self), generator=generator, device=generator.device)
        return order.to(self.x.device).split(batch_size)

    def inputs(self, index: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(x, z, u)`` of the rows."""
        return self.x[index], self.z[index], self.u[index]

    @torch.no_grad()
    def validation_loss(self, model: nn.Module, chunk: int) -> float:
        """MSE of the model's control against the labels, in chunks of ``chunk`` rows."""
        total = 0.0
        for index in torch.arange(len(self), device=self.x.device).split(chunk):
            x, z, u = self.inputs(index)
            total += float((model(x, z) - u).square().sum())
        return total / (len(self) * self.u.shape[1])

    def finalize(self, model: nn.Module) -> dict[str, Any]:
        """``model.finalize(x, z, u)`` (e.g. ABNet-sc's fusion weights, eq. 10)."""
        return model.finalize(self.x, self.z, self.u)

    def digest(self) -> str:
        """SHA-256 of the tensors (dtype, shape and bytes)."""
        return _digest(self.x, self.z, self.u)


@dataclass(frozen=True)
class NoisySplit:
    """A :class:`Split` whose model inputs are drawn anew with input noise at every batch.

    Noise-aware training: the model is trained on inputs perturbed as the closed-loop tests
    perturb them (:class:`abnet.eval.InputNoise`, one noisy copy per member or one shared
    draw), so that it learns a control that the noise moves less. The draws come from the
    global torch generator (the one :func:`fit` checkpoints, so a resumed run draws the same
    noise). Validation, ``finalize`` and the HOCBF read the clean samples.

    Attributes:
        split: the clean samples.
        obs: ``(N, d)`` raw observations of the rows (what uniform noise scales).
        mean: ``(d,)`` normalisation mean of ``split.z``.
        std: ``(d,)`` normalisation std.
        noise: an :class:`abnet.eval.InputNoise`.
        copies: noisy copies per sample, the model's ``input_copies``.
    """

    split: Split
    obs: Tensor
    mean: Tensor
    std: Tensor
    noise: Any
    copies: int

    def __post_init__(self) -> None:
        if self.obs.shape != self.split.z.shape:
            raise ValueError(f"obs must have the shape of split.z {tuple(self.split.z.shape)}, "
                             f"got {tuple(self.obs.shape)}")
        if isinstance(self.copies, bool) or not isinstance(self.copies, int) or self.copies < 1:
            raise ValueError(f"copies must be a positive int, got {self.copies!r}")

    def __len__(self) -> int:
        return len(self.split)

    def to(self, device: str | torch.device) -> NoisySplit:
        """The same rows on ``device``."""
        return NoisySplit(self.split.to(device), self.obs.to(device), self.mean.to(device),
                          self.std.to(device), self.noise, self.copies)

    def batches(self, batch_size: int, generator: torch.Generator) -> Sequence[Tensor]:
        return self.split.batches(batch_size, generator)

    def inputs(self, index: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(x, z, u)`` of the rows, ``z`` of shape ``(copies, B, d)`` with fresh noise."""
        x, _, u = self.split.inputs(index)
        z = self.noise.apply(self.obs[index], self.mean, self.std, self.copies)
        return x, z.to(x.dtype), u

    def validation_loss(self, model: nn.Module, chunk: int) -> float:
        return self.split.validation_loss(model, chunk)

    def finalize(self, model: nn.Module) -> dict[str, Any]:
        return self.split.finalize(model)

    def digest(self) -> str:
        """The clean samples' digest with the noise settings and the copies."""
        digest = hashlib.sha256(self.split.digest().encode())
        digest.update(repr(sorted(self.noise.describe().items())).encode())
        digest.update(f"copies={self.copies}".encode())
        hash_tensor(digest, self.obs)
        return digest.hexdigest()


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
        fused_adam: use torch's fused Adam kernel (``torch.optim.Adam(fused=True)``): the
            same update in one pass over the parameters instead of one tensor operation
            per update term. Measured on ABNet-100 of the full manipulator plan (8.9 M
            parameters, 1 thread): the optimiser step 35 -> 8 ms of a ~180 ms training step.
            Its rounding differs from the default kernel's (float32 parameters agree within
            ~1 ulp per step, not bitwise), so a run's trained weights, and the tables made
            from them, depend on the choice; the checkpoint records it.
    """

    epochs: int = 20
    batch_size: int = 64
    lr: float = 1e-3
    seed: int = 0
    progress: bool = True
    val_batch: int = 2048
    fused_adam: bool = False

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "val_batch"):
            value = getattr(self, name)
            least = 0 if name == "epochs" else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"{name} must be an int >= {least}, got {value!r}")
        if (isinstance(self.lr, bool) or not isinstance(self.lr, (int, float))
                or not 0 < self.lr <= LR_MAX):
            raise ValueError(f"lr must be a positive finite number <= {LR_MAX:g} (Adam's step "
                             f"lr / (1 - beta1) must stay a float32), got {self.lr!r}")
        if (isinstance(self.seed, bool) or not isinstance(self.seed, int)
                or not 0 <= self.seed < 2**63):
            raise ValueError(f"seed must be an int in [0, 2**63), got {self.seed!r}")
        if not isinstance(self.fused_adam, bool):
            raise ValueError(f"fused_adam must be a bool, got {self.fused_adam!r}")


# far below the float32 limit (3.4e38) on Adam's step size lr / (1 - beta1^t), 10 lr at first
LR_MAX = 1e30


@dataclass
class TrainResult:
    """What :func:`fit` did.

    Attributes:
        history: one dict per epoch (``epoch``, ``train_loss``, ``val_loss``, ``seconds``,
            ``lr``).
        checkpoint: the checkpoint file (``None`` without ``out``).
        resumed_from: the epoch a resumed run started from (``None`` for a fresh run).
        world_size: number of data-parallel processes.
        ranks_agree: under ``torchrun``, whether every rank ended with identical parameters.
        finalize: what the model's ``finalize`` reported.
        seconds: wall time of this call.
        logs: the folder of ``metrics.csv`` and ``loss.png`` (``None``: none written).
    """

    history: list[dict[str, float]] = field(default_factory=list)
    checkpoint: Path | None = None
    resumed_from: int | None = None
    world_size: int = 1
    ranks_agree: bool | None = None
    finalize: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    logs: Path | None = None


class _LossModule(nn.Module):
    """``model.training_loss`` as ``forward``, so that DDP sees (and syncs) the step."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, *inputs: Any) -> Tensor:
        return self.model.training_loss(*inputs)


def hash_tensor(digest: Any, value: Tensor) -> None:
    """Feed a tensor's dtype, shape and bytes to a ``hashlib`` digest."""
    digest.update(f"{value.dtype}{tuple(value.shape)}".encode())
    digest.update(value.detach().cpu().contiguous().numpy().tobytes())


def _digest(*values: Tensor) -> str:
    digest = hashlib.sha256()
    for value in values:
        hash_tensor(digest, value)
    return digest.hexdigest()


def parameter_digest(module: nn.Module) -> str:
    """SHA-256 of every parameter and buffer (name, dtype, bytes), for exact comparisons."""
    digest = hashlib.sha256()
    for name, value in module.state_dict().items():
        digest.update(name.encode())
        digest.update(str(value.dtype).encode())
        digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def _distributed(device: torch.device | None = None) -> tuple[int, int]:
    """(rank, world size), initialising a process group under ``torchrun``.

    The backend follows the model's device: NCCL for a model on CUDA (each rank's own
    ``cuda:LOCAL_RANK``, see :func:`abnet._device.resolve_device`), gloo on the CPU.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not dist.is_initialized():
        cuda = device is not None and device.type == "cuda"
        if cuda:
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if cuda else "gloo")
        local = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // local))
    return dist.get_rank(), dist.get_world_size()


def _device_of(model: nn.Module) -> torch.device:
    """The device of the model's parameters (the CPU for a model without any)."""
    param = next(model.parameters(), None)
    return torch.device("cpu") if param is None else param.device


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold ``SIGINT`` / ``SIGTERM`` until the block ends, then raise them to their handlers.

    A signal between an epoch's checkpoint and its ``metrics.csv`` left a run folder whose log
    missed the checkpoint's last epoch. (Masking the signals would not do: torch's worker
    threads would still take them.) Only the main thread can set handlers; elsewhere, and for
    an ignored signal or a handler not set from Python, the block runs as is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(sig)
        if handler is not None and handler is not signal.SIG_IGN:
            previous[sig] = signal.signal(sig, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for sig in pending[:1]:  # one signal, as if it came now
            signal.raise_signal(sig)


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
    model: nn.Module,
    train: TrainData,
    valid: TrainData | None = None,
    *,
    config: TrainConfig | None = None,
    out: str | os.PathLike[str] | None = None,
    resume: bool | None = False,
    overwrite: bool = False,
    metadata: dict[str, Any] | None = None,
    run: dict[str, Any] | None = None,
    on_epoch: Callable[[dict[str, float]], None] | None = None,
    logs: bool | str | os.PathLike[str] = True,
    tensorboard: bool = False,
) -> TrainResult:
    """Train ``model`` by Adam on its own loss, with per-epoch validation and checkpoints.

    Seed the global torch RNG before building ``model`` for a reproducible initialisation;
    the mini-batch order comes from a generator seeded with ``config.seed``. On glibc the
    process's allocator is set to keep freed memory for reuse (ABNet-100's step 1.2-1.4x
    faster; ``ABNET_KEEP_FREED_MEMORY=0`` opts out; ``abnet.train._memory``).

    Args:
        model: a module with ``training_loss(*train.inputs(batch)) -> scalar``,
            ``describe() -> dict`` (JSON-ready architecture, stored in the checkpoint),
            ``finalized`` and ``mark_finalized()`` (e.g. :class:`abnet.models.Policy`,
            :class:`abnet.models.DrivingModel`). The training runs on its parameters'
            device; a :class:`Split` is moved there, other data must yield tensors there.
        train: training data (a :class:`Split`, or any :class:`TrainData`).
        valid: validation data (per-epoch loss, and the model's ``finalize``); ``None``
            uses ``train``.
        config: optimisation settings.
        out: folder of ``checkpoint.pt``, written atomically after every epoch; ``None``
            keeps nothing on disk.
        resume: what to do with a checkpoint already in ``out``. ``True``: continue it
            (exactly, on CPU; it must exist). ``None``: continue it when it is the same run,
            else refuse it (or replace it, with ``overwrite``). ``False``: refuse it (or
            replace it, with ``overwrite``). A finished run returns at once. The same run
            means the same model, data (by content), ``batch_size``, ``lr``, ``seed`` and
            ``run`` entries; ``epochs`` may grow an unfinished run (the new total is
            recorded), never end before the checkpoint. A change raises ``ValueError``
            naming it.
        overwrite: replace a checkpoint that ``resume`` would refuse by a fresh run.
        metadata: extra JSON-ready entries stored in the checkpoint (task, normalisation
            statistics, data source, ...).
        run: further JSON-ready settings that make the run (e.g. the window length).
        on_epoch: called with each epoch's record after its checkpoint is written.
        logs: where the training logs go (:mod:`abnet.train._logs`: ``metrics.csv``, one
            row per epoch of the history, rewritten atomically after every epoch, and the
            loss curve ``loss.png``): ``True`` into ``out`` (none without ``out``), a
            folder, or ``False`` for none. A resumed run rebuilds them from the checkpoint's
            history. Only rank 0 writes them.
        tensorboard: also write TensorBoard events of the history into
            ``<logs folder>/tensorboard`` (needs ``pip install 'abnet[logs]'``, else
            ``ImportError`` before training).

    Returns:
        A :class:`TrainResult`.
    """
    config = config or TrainConfig()
    if not callable(getattr(model, "training_loss", None)):
        raise TypeError(f"model must have a training_loss method (an abnet.models model), got "
                        f"{type(model).__name__}")
    if len(train) == 0:
        raise ValueError("train must hold at least one sample, got 0")
    valid = train if valid is None else valid
    if resume and out is None:
        raise ValueError("resume=True needs out= (the folder of the checkpoint to resume)")
    started = time.perf_counter()
    keep_freed_memory()  # every step reuses its freed blocks instead of faulting them in again
    device = _device_of(model)
    train = train.to(device) if isinstance(train, (Split, NoisySplit)) else train
    valid = valid.to(device) if isinstance(valid, Split) else valid
    rank, world = _distributed(device)
    show = config.progress and rank == 0
    generator = torch.Generator(device="cpu").manual_seed(config.seed)  # the same on any device
    try:
        optimizer = torch.optim.Adam(model.parameters(), lr=config.lr,
                                     **({"fused": True} if config.fused_adam else {}))
    except RuntimeError as err:  # e.g. no fused CPU kernel before torch 2.4
        raise ValueError(f"fused_adam=True (--fused-adam): torch {torch.__version__} has no "
                         f"fused Adam for these parameters ({err})") from err
    result = TrainResult(world_size=world)
    start_epoch = 0
    target = None if out is None else Path(out) / CHECKPOINT_NAME
    plan = {"model": model.describe(), "batch_size": config.batch_size, "lr": config.lr,
            "seed": config.seed, "data": _digest_pair(train, valid), **(run or {})}
    if config.fused_adam:  # (recorded only when set: earlier checkpoints stay resumable)
        plan["fused_adam"] = True
    state = _resumable(target, plan, config, resume, overwrite, show)
    result.logs = _log_folder(logs, out) if rank == 0 else None
    run_log = RunLog(result.logs, tensorboard=tensorboard, title=_name(model))
    if state is not None:
        assert target is not None
        start_epoch = int(state["epoch"])
        result.history = list(state["history"])
        result.resumed_from = start_epoch
        result.finalize = dict(state.get("finalize_info", {}))
        result.checkpoint = target
        if state.get("finalized"):
            model.mark_finalized()  # e.g. abnet-sc: the tied architecture
            check_state_dict(model, state["model_state"], target)
            model.load_state_dict(state["model_state"])
            model.eval()
            _log(f"{_name(model)}: finished run in {target}, nothing to do", show)
            run_log.start(result.history)
            run_log.finish(result.history)
            result.seconds = time.perf_counter() - started
            return result
        check_state_dict(model, state["model_state"], target)
        model.load_state_dict(state["model_state"])
        for name, restore in (("optimizer", optimizer.load_state_dict),
                               ("rng", lambda rng: restore_rng(rng, generator))):
            try:
                restore(state[name])
            except (ValueError, TypeError, KeyError, IndexError, RuntimeError) as err:
                raise checkpoint_error(target, name, "cannot be restored "
                                       f"({type(err).__name__}: {err})") from None
        _check_moments(optimizer, target)
        _log(f"resuming {_name(model)} from epoch {start_epoch} ({target})", show)

    run_log.start(result.history)
    trainer: nn.Module = _LossModule(model)
    if world > 1:
        trainer = nn.parallel.DistributedDataParallel(
            trainer, device_ids=[device] if device.type == "cuda" else None,
            find_unused_parameters=True)

    def checkpoint(epoch: int) -> None:
        if target is None:
            return
        if rank == 0:
            save_checkpoint({
                "format": FORMAT, "epoch": epoch, "model": model.describe(),
                "model_state": contiguous_state(model.state_dict()),
                "optimizer": optimizer.state_dict(), "rng": capture_rng(generator),
                "history": result.history, "plan": plan, "train_config": asdict(config),
                "finalized": model.finalized, "finalize_info": result.finalize,
                "world_size": world, "metadata": dict(metadata or {}),
            }, target)
        if world > 1:
            dist.barrier()
        result.checkpoint = target

    for epoch in range(start_epoch, config.epochs):
        t0 = time.perf_counter()
        model.train()
        batches = train.batches(config.batch_size, generator)
        loss_sum, count = torch.zeros((), dtype=torch.float64, device=device), 0
        bar = None
        if show:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(batches), leave=False, file=sys.stderr, dynamic_ncols=True,
                       desc=f"{_name(model)} epoch {epoch + 1}/{config.epochs}")
        for b, index in enumerate(batches):
            share = 1.0
            if world > 1:
                if index.shape[0] < world:  # every rank needs a sample for the collective
                    continue
                # DDP averages the ranks' gradients: weighting each rank's mean loss by its
                # share of the batch makes that the whole batch's mean, shards unequal or not
                share = world * -(-(index.shape[0] - rank) // world) / index.shape[0]
                index = index[rank::world]
            optimizer.zero_grad(set_to_none=True)
            loss = trainer(*train.inputs(index))
            if world == 1 and not bool(torch.isfinite(loss.detach())):
                if bar is not None:
                    bar.close()
                raise NonFiniteLossError("training loss", float(loss.detach()), epoch + 1, b + 1)
            (loss * share if share != 1.0 else loss).backward()
            optimizer.step()
            if not _finite_parameters(model):  # the same on every rank (averaged gradients)
                if bar is not None:
                    bar.close()
                raise _parameter_error(model, epoch + 1, b + 1)
            loss_sum += loss.detach().double() * index.numel()
            count += index.numel()
            if bar is not None:
                bar.update(1)
                if b % 10 == 0:
                    bar.set_postfix(loss=f"{loss.item():.3g}")
        if bar is not None:
            bar.close()
        if world > 1:
            stats = torch.stack([loss_sum, torch.tensor(float(count), dtype=torch.float64,
                                                         device=device)])
            dist.all_reduce(stats)
            loss_sum, count = stats[0], int(stats[1])
        if not bool(torch.isfinite(loss_sum)):  # every rank sees the same reduced sum
            raise NonFiniteLossError("training loss", float(loss_sum), epoch + 1)
        model.eval()
        try:
            val_loss = valid.validation_loss(model, config.val_batch)
        finally:
            model.train()
        if val_loss is not None and not math.isfinite(val_loss):
            raise NonFiniteLossError("validation loss", val_loss, epoch + 1)
        record = {"epoch": epoch + 1, "train_loss": float(loss_sum) / max(count, 1),
                  "val_loss": val_loss, "seconds": time.perf_counter() - t0,
                  "lr": float(optimizer.param_groups[0]["lr"])}
        result.history.append(record)
        _log(f"{_name(model)} epoch {epoch + 1}/{config.epochs}: train loss "
             f"{record['train_loss']:.4g}, val loss "
             f"{'-' if val_loss is None else f'{val_loss:.4g}'} ({record['seconds']:.1f} s)",
             show)
        with _signals_deferred():  # the checkpoint and metrics.csv of one epoch, or neither
            checkpoint(epoch + 1)
            run_log.epoch(result.history)
        if on_epoch is not None:
            on_epoch(record)

    model.eval()
    result.finalize = valid.finalize(model)
    if result.finalize:
        _log(f"{_name(model)} finalized: {_short(result.finalize)}", show)
    checkpoint(config.epochs)
    run_log.finish(result.history)
    if world > 1:
        digest = parameter_digest(model)
        digests: list[str | None] = [None] * world
        dist.all_gather_object(digests, digest)
        result.ranks_agree = all(d == digest for d in digests)
    result.seconds = time.perf_counter() - started
    return result


def _log_folder(logs: bool | str | os.PathLike[str] | None,
                out: str | os.PathLike[str] | None) -> Path | None:
    """The folder of the training logs (see :func:`fit`'s ``logs``)."""
    if logs is None or logs is False:
        return None
    if logs is True:
        return None if out is None else Path(out)
    if not isinstance(logs, (str, os.PathLike)):
        raise TypeError(f"logs must be a bool or a folder, got {type(logs).__name__}")
    return Path(logs)


def _name(model: nn.Module) -> str:
    return str(getattr(model, "name", None) or getattr(model, "kind", type(model).__name__))


def _digest_pair(train: TrainData, valid: TrainData) -> str:
    return hashlib.sha256((train.digest() + valid.digest()).encode()).hexdigest()


def _short(info: dict[str, Any]) -> str:
    parts = []
    for key, value in info.items():
        if isinstance(value, list):
            shown = ", ".join(f"{v:.3g}" for v in value[:5])
            value = f"[{shown}{', ...' if len(value) > 5 else ''}]"
        parts.append(f"{key}={value}")
    return "; ".join(parts)


def _check_moments(optimizer: torch.optim.Optimizer, target: Path) -> None:
    """The restored optimizer state: every per-parameter tensor of its parameter's shape."""
    index = 0
    for group in optimizer.param_groups:
        for param in group["params"]:
            for key, value in optimizer.state.get(param, {}).items():
                if (isinstance(value, Tensor) and value.dim() > 0
                        and value.shape != param.shape):
                    raise checkpoint_error(target, f"optimizer.state[{index}].{key}",
                                           f"has shape {tuple(value.shape)}, its parameter "
                                           f"{tuple(param.shape)}")
            index += 1


def _resumable(target: Path | None, plan: dict[str, Any], config: TrainConfig,
               resume: bool | None, overwrite: bool, show: bool) -> dict[str, Any] | None:
    """The checkpoint in ``target`` to continue, ``None`` for a fresh run, or an error."""
    out = None if target is None else target.parent
    if target is None or not target.is_file():
        if resume:
            raise FileNotFoundError(f"--resume: no {CHECKPOINT_NAME} in {out}")
        return None
    if resume is False:
        if overwrite:
            return None
        raise ValueError(f"{out} already holds a checkpoint ({target}); continue that run "
                         "with resume=True (--resume) or replace it with overwrite=True "
                         "(--overwrite)")
    try:
        state = load_checkpoint(target)
        problem = format_problem(state)
        if problem is None:
            check_checkpoint(state, target, for_resume=True)
    except ValueError as err:  # a CheckpointError, or a field of the wrong kind
        if not overwrite:
            raise
        problems = [getattr(err, "reason", str(err))]
    else:
        problems = _run_changes(state, plan, config)
    if not problems:
        return state
    if overwrite:
        _log(f"replacing the checkpoint in {out} (" + "; ".join(problems) + ")", show)
        return None
    if resume:
        raise ValueError(f"cannot resume the run in {out}: " + "; ".join(problems)
                         + ". Resume with the run's own settings, or start afresh with "
                         "overwrite=True (--overwrite)")
    raise ValueError(f"{out} holds a checkpoint of another run (" + "; ".join(problems)
                     + "): resume with that run's settings, or replace it with --overwrite "
                     "(overwrite=True)")


def _run_changes(state: dict[str, Any], plan: dict[str, Any], config: TrainConfig) -> list[str]:
    """What makes this run another than the checkpoint's (empty: the same run)."""
    problem = format_problem(state)
    if problem is not None:
        return [problem]
    saved = dict(state.get("plan", {}))
    problems = []
    old, new = saved.get("model"), plan["model"]
    if old != new:
        old, new = dict(old or {}), dict(new)
        fields = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        problems.append("the model settings differ (" + ", ".join(
            f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in fields)
            + "); resume with the same --model, --heads and options")
    for key in dict.fromkeys([*plan, *saved]):  # a setting either run recorded must agree
        value = plan.get(key)
        if key in ("model", "data") or saved.get(key) == value:
            continue
        name = f"{key} ({_OPTIONS[key]})" if key in _OPTIONS else key
        problems.append(f"{name} is {saved.get(key)!r} in the checkpoint, {value!r} in this run")
    if config.epochs < int(state["epoch"]):
        problems.append(f"epochs (--epochs) {config.epochs} ends before the checkpoint's "
                        f"epoch {state['epoch']}")
    elif state.get("finalized") and int(state["epoch"]) < config.epochs:
        problems.append(f"the run is finished at epoch {state['epoch']}; it cannot be "
                        f"continued to epochs={config.epochs}")
    if saved.get("data") != plan["data"]:
        source = dict(state.get("metadata", {})).get("data_source", "?")
        problems.append(f"the training / validation data (--data, --valid) differ from the "
                        f"checkpoint's (from {source}; content sha256 "
                        f"{str(saved.get('data'))[:12]} there, {plan['data'][:12]} here)")
    return problems
