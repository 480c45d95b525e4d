"""Exceptions shared across the package."""

from __future__ import annotations

__all__ = ["CheckpointError", "InfeasibleQPError", "NonFiniteLossError"]


class InfeasibleQPError(RuntimeError):
    """Raised by ``solve_qp(..., on_infeasible="raise")`` when some QPs have no feasible point.

    Attributes:
        indices: tuple of batch-index tuples (one per infeasible QP) into the broadcast
            leading shape of the problem.
        max_violation: the least achievable constraint violation of each listed QP.
    """

    def __init__(self, indices: tuple[tuple[int, ...], ...], max_violation: tuple[float, ...]):
        self.indices = indices
        self.max_violation = max_violation
        pairs = zip(indices[:10], max_violation[:10], strict=False)
        shown = ", ".join(f"{i} (violation {v:.3g})" for i, v in pairs)
        more = f" and {len(indices) - 10} more" if len(indices) > 10 else ""
        super().__init__(f"{len(indices)} infeasible QP(s) at batch indices {shown}{more}")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read safely.

    Raised when the file is empty, truncated, not a ``torch.save`` archive, or holds objects
    other than tensors and plain Python data (unpickling those could run code, so they are
    refused, never executed).

    Attributes:
        path: the file that was read.
        reason: what is wrong with it.
    """

    def __init__(self, path: object, reason: str):
        self.path = path
        self.reason = reason
        super().__init__(f"cannot load the checkpoint {path}: {reason}")


class NonFiniteLossError(ValueError):
    """Training stopped because the loss or the model's parameters became NaN or infinite.

    The usual causes are a learning rate that is too large (or infinite), non-finite values in
    the training data, or a model whose parameters are already non-finite. No checkpoint of
    the epoch in which it happened is written.

    Attributes:
        what: what was found non-finite (``"training loss"``, ``"validation loss"`` or
            ``"model parameters after the optimizer step"``).
        value: the offending value (``nan``, ``inf`` or ``-inf``).
        epoch: the 1-based epoch in which it happened.
        batch: the 1-based mini-batch of that epoch, or ``None`` when only the epoch total
            (data-parallel runs) or the validation loss was checked.
    """

    def __init__(self, what: str, value: float, epoch: int, batch: int | None = None):
        self.what = what
        self.value = value
        self.epoch = epoch
        self.batch = batch
        where = f"epoch {epoch}" + ("" if batch is None else f", batch {batch}")
        super().__init__(
            f"the {what} {'are' if what.startswith('model') else 'is'} not finite ({value}) "
            f"in {where}: training stopped (lower the learning rate, and check the data and "
            "the model's parameters for NaN / inf)"
        )
