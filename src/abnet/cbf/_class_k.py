"""Class-K functions α used in the HOCBF recursion (paper eq. 7 and Def. 2)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["CUBIC", "LINEAR", "ClassK", "resolve_class_k"]


@dataclass(frozen=True)
class ClassK:
    """An (extended) class-K function α: strictly increasing with α(0) = 0.

    It is applied elementwise to ψ_{i-1} in ψ_i = ψ̇_{i-1} + p_i α_i(ψ_{i-1}) (eq. 8). Because ψ may
    be negative (an initially unsafe state), ``fn`` should be defined on the whole real line.

    Args:
        fn: elementwise torch function, (...) -> (...), differentiable (it is differentiated
            along the dynamics for all but the top order).
        name: label used in ``repr`` and error messages.

    Example:
        >>> quintic = ClassK(lambda psi: psi**5, name="quintic")
        >>> quintic(torch.tensor([2.0]))
        tensor([32.])
    """

    fn: Callable[[Tensor], Tensor]
    name: str = "custom"

    def __post_init__(self) -> None:
        if not callable(self.fn):
            raise TypeError(f"ClassK fn must be callable, received {type(self.fn).__name__}")

    def __call__(self, psi: Tensor) -> Tensor:
        """Evaluate α(ψ) elementwise; ψ (...) -> (...)."""
        return self.fn(psi)


def _identity(psi: Tensor) -> Tensor:
    return psi


def _cube(psi: Tensor) -> Tensor:
    return psi * psi * psi


LINEAR = ClassK(_identity, name="linear")
"""α(ψ) = ψ (the paper's default)."""
CUBIC = ClassK(_cube, name="cubic")
"""α(ψ) = ψ³."""

_BUILTIN = {"linear": LINEAR, "cubic": CUBIC}


def _one(spec: object, where: str) -> ClassK:
    if isinstance(spec, ClassK):
        k = spec
    elif isinstance(spec, str):
        if spec not in _BUILTIN:
            raise ValueError(
                f"{where} must be one of {sorted(_BUILTIN)}, a ClassK or a callable, "
                f"received {spec!r}"
            )
        return _BUILTIN[spec]
    elif callable(spec):
        k = ClassK(spec, name=getattr(spec, "__name__", "custom"))
    else:
        raise TypeError(
            f"{where} must be a string in {sorted(_BUILTIN)}, a ClassK or a callable, "
            f"received {type(spec).__name__}"
        )
    _check_class_k(k, where)
    return k


def _check_class_k(k: ClassK, where: str) -> None:
    # A cheap one-time sanity check of Def. 2 on [0, 1]: α(0) = 0 and strictly increasing.
    grid = torch.linspace(0.0, 1.0, 11, dtype=torch.float64)
    try:
        val = k(grid)
    except Exception as err:  # noqa: BLE001 - re-raised with context
        raise ValueError(f"{where} ({k.name}) failed on a float64 tensor: {err}") from err
    if not isinstance(val, Tensor) or val.shape != grid.shape:
        shape = tuple(val.shape) if isinstance(val, Tensor) else type(val).__name__
        raise ValueError(
            f"{where} ({k.name}) must map a tensor elementwise, shape (11,) -> (11,), "
            f"received {shape}"
        )
    if not abs(float(val[0])) <= 1e-12:
        raise ValueError(
            f"{where} ({k.name}) is not class-K: need alpha(0) = 0, received alpha(0) = "
            f"{float(val[0]):.3g}"
        )
    steps = val.diff()
    if not bool((steps > 0).all()):
        at = int((~(steps > 0)).nonzero()[0, 0])
        raise ValueError(
            f"{where} ({k.name}) is not class-K: need strictly increasing on [0, 1], received "
            f"alpha({float(grid[at]):.1f}) = {float(val[at]):.3g} >= "
            f"alpha({float(grid[at + 1]):.1f}) = {float(val[at + 1]):.3g}"
        )


def resolve_class_k(spec: object, orders: int) -> tuple[ClassK, ...]:
    """Normalise the ``class_k`` argument of :class:`HOCBF` to one ClassK per order.

    Args:
        spec: ``"linear"``, ``"cubic"``, a :class:`ClassK`, a callable, or a sequence of these
            with one entry per order i = 1..orders (α_i in eq. 8).
        orders: the highest relative degree M among the constraints.

    Returns:
        A tuple of ``orders`` ClassK objects; entry i-1 is α_i.
    """
    if isinstance(spec, Sequence) and not isinstance(spec, str):
        if len(spec) != orders:
            raise ValueError(
                f"class_k as a sequence needs one entry per order (max relative degree "
                f"{orders}), received {len(spec)} entries"
            )
        return tuple(_one(s, f"class_k[{i}]") for i, s in enumerate(spec))
    k = _one(spec, "class_k")
    return (k,) * orders
