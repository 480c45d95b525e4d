"""Validation and normalisation of ``solve_qp`` inputs (one place, torchdiffeq style).

Every argument is checked once here; the numerical code then sees one standard form: tensors
flattened over the broadcast leading shape to a batch of ``N`` problems, ``H`` symmetrised (or
``None`` for the identity) together with its inverse, and a resolved method string.

The derivatives ``solve_qp`` has are decided here too: first derivatives in reverse mode. Inputs
of a ``torch.func`` transform or with a forward-mode tangent are refused on entry
(:func:`refuse_transforms`), and every autograd node of the solvers wraps its backward in
:func:`first_derivatives_only`, so that a second derivative raises wherever it is taken; all
with the one text :data:`FIRST_DERIVATIVES_ONLY` (the C++ operator's node, ``_op.cpp``, too).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
from torch.autograd import forward_ad

from . import _native
from ._linalg import inverse_2x2, spd_inverse

METHODS = ("auto", "explicit", "general")
ON_INFEASIBLE = ("relax", "raise")

# ``method="auto"`` uses the explicit method for m <= AUTO_MAX_M[q], set by measurement
# (benchmarks/qp_switch.py, BENCHMARKS.md): on CPU at batch 1024 the explicit method is faster
# up to m = 256 (q = 1), 96 (q = 2), 12 (q = 3), 7 (q = 4, 5); for q = 1, 2 the switch is lower
# to bound the memory of the explicit KKT fallback (~ 8 C(m, q) m bytes per fallback sample).
AUTO_MAX_M = {1: 64, 2: 32, 3: 12, 4: 7, 5: 7}
# Unmeasured q > 5: the explicit method while there are at most this many candidate sets.
AUTO_MAX_CANDIDATES = 64
# ``method="explicit"`` refuses problems with more candidates than this (memory grows with it).
EXPLICIT_MAX_CANDIDATES = 20_000

# |H - H^T| <= SYMMETRY_TOL * max|H| is accepted (H is symmetrised afterwards); the slack lets
# finite-difference checks perturb single entries.
SYMMETRY_TOL = {torch.float32: 1e-4, torch.float64: 1e-5}
# Float64 problems with an entry above SCALE_ABOVE, or with a nonzero row of A, max|H| or
# max(|F|, |b|) below SCALE_BELOW are rescaled exactly before they are solved: the solvers
# square entries and invert H, and the interior point's residuals have absolute terms.
SCALE_ABOVE = 1e60
SCALE_BELOW = 1e-60
# The explicit method's closed forms start from u0 = -H⁻¹F with an explicit inverse (measured:
# objective off by ~1e-9 at cond(H) 1e14, by 1e-2 at 1e16). Samples whose estimate
# max|H| max|H⁻¹| (within a factor q² of cond(H)) exceeds this are solved by the interior point.
EXPLICIT_MAX_COND = 1e10
# What every other kind of derivative gets, on every path (_op.cpp holds the same text).
FIRST_DERIVATIVES_ONLY = (
    "solve_qp has first derivatives in reverse mode only (backward, torch.autograd.grad; its "
    "backward is once_differentiable): second derivatives (hessian, gradgradcheck, the grad of "
    "a create_graph=True gradient), forward-mode AD (forward_ad, jvp, jacfwd), torch.func "
    "transforms (vmap, grad, jacrev) and batched gradients (is_grads_batched, "
    "jacobian(vectorize=True)) are refused; solve_qp batches along leading dimensions itself"
)


@dataclass(frozen=True)
class Problem:
    """A batch of ``N`` QPs in standard form, in float64 whatever the input dtype.

    Attributes:
        H: ``(N, q, q)`` symmetric positive definite, or ``None`` for the identity.
        H_inv: ``(N, q, q)`` inverse of ``H`` (detached), or ``None`` for the identity.
        F: ``(N, q)``.
        A: ``(N, m, q)``.
        b: ``(N, m)``.
        batch_shape: broadcast leading shape; ``N = prod(batch_shape)``.
        method: ``"explicit"`` or ``"general"`` (``"auto"`` already resolved).
        on_infeasible: ``"relax"`` or ``"raise"``.
        dtype: dtype of the inputs, in which ``u`` is returned.
        u_scale: ``(N,)`` when the tensors above were rescaled (``u = u_scale * v`` with ``v``
            the solution of the stored problem), else ``None``.
        b_scale: ``(N, m)`` with ``u_scale``: row ``j`` of the stored problem is row ``j`` of the
            caller's divided by ``b_scale[:, j]``.
        zero_rows: whether some row of ``A`` may be zero (False: none is).
        well_conditioned: whether every ``H`` is known to have ``cond(H) <=
            EXPLICIT_MAX_COND`` (False: unknown; ``solve_qp`` then estimates it per sample).
        native: whether the explicit method may run its compiled ``q <= 2`` path (see
            ``_native.py``; the tensors are plain CPU tensors in eager mode).
    """

    H: torch.Tensor | None
    H_inv: torch.Tensor | None
    F: torch.Tensor
    A: torch.Tensor
    b: torch.Tensor
    batch_shape: torch.Size
    method: str
    on_infeasible: str
    dtype: torch.dtype = torch.float64
    u_scale: torch.Tensor | None = None
    b_scale: torch.Tensor | None = None
    zero_rows: bool = True
    native: bool = False
    well_conditioned: bool = False

    @property
    def q(self) -> int:
        """Number of decision variables."""
        return self.F.shape[-1]

    @property
    def m(self) -> int:
        """Number of inequality constraints."""
        return self.A.shape[-2]


def num_candidates(m: int, q: int) -> int:
    """Number of active sets of size ``<= min(q, m)`` drawn from ``m`` rows."""
    return sum(math.comb(m, k) for k in range(min(q, m) + 1))


def _choice(name: str, value: object, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        listed = ", ".join(repr(c) for c in choices)
        raise ValueError(f"{name} must be one of {listed}, received {value!r}")
    return value


def _tensor(name: str, value: object, min_dim: int, layout: str) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, received {type(value).__name__}")
    if value.dtype not in (torch.float32, torch.float64):
        raise TypeError(
            f"{name} must have dtype torch.float32 or torch.float64, received {value.dtype}"
        )
    if value.layout != torch.strided:
        raise ValueError(
            f"{name} must be a dense tensor (layout torch.strided), received layout "
            f"{value.layout}: call .to_dense() on it"
        )
    if value.dim() < min_dim:
        raise ValueError(
            f"{name} must have shape {layout} (at least {min_dim} dimensions), "
            f"received shape {tuple(value.shape)}"
        )
    # a negated view (torch._neg_view) holds -value in memory: the compiled code reads memory
    return value.resolve_neg()


class EmptyProblem(NamedTuple):
    """What :func:`check_inputs` returns for a batch of no problems (a leading size 0)."""

    batch_shape: torch.Size
    q: int
    m: int
    method: str
    on_infeasible: str
    dtype: torch.dtype
    F: torch.Tensor
    H: torch.Tensor | None
    A: torch.Tensor
    b: torch.Tensor

    def solution(self) -> torch.Tensor:
        """``(*batch_shape, q)`` empty, in the graph of the inputs (a backward pass runs)."""
        parts = [self.F.sum(-1), self.A.sum((-2, -1)), self.b.sum(-1)]
        if self.H is not None:
            parts.append(self.H.sum((-2, -1)))
        total = sum(p.expand(self.batch_shape) for p in parts)
        return (0 * total)[..., None].expand(*self.batch_shape, self.q)


def check_inputs(
    H: torch.Tensor | None,
    F: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    method: str,
    on_infeasible: str,
) -> Problem | EmptyProblem:
    """Validate the arguments of ``solve_qp`` and bring them to standard form.

    Args:
        H: ``(..., q, q)`` symmetric positive definite, or ``None`` (identity).
        F: ``(..., q)``.
        A: ``(..., m, q)``.
        b: ``(..., m)``.
        method: ``"auto"``, ``"explicit"`` or ``"general"``.
        on_infeasible: ``"relax"`` or ``"raise"``.

    Returns:
        The standard-form :class:`Problem` (float64; rescaled when entries are extreme), or
        an :class:`EmptyProblem` when the batch holds no problem.

    Raises:
        TypeError: non-tensor arguments, non-floating or mixed dtypes.
        ValueError: bad shapes, leading dimensions that do not broadcast, mixed devices or
            the meta device, sparse layouts, NaN/Inf entries, ``H`` not symmetric positive
            definite, unknown option strings.
        RuntimeError: inputs of a ``torch.func`` transform or with a forward-mode tangent
            (:func:`refuse_transforms`).
    """
    method = _choice("method", method, METHODS)
    on_infeasible = _choice("on_infeasible", on_infeasible, ON_INFEASIBLE)
    F = _tensor("F", F, 1, "(..., q)")
    A = _tensor("A", A, 2, "(..., m, q)")
    b = _tensor("b", b, 1, "(..., m)")
    named = {"F": F, "A": A, "b": b}
    if H is not None:
        H = _tensor("H", H, 2, "(..., q, q)")
        named = {"H": H, **named}
    refuse_transforms(*named.values())

    dtypes = {t.dtype for t in named.values()}
    if len(dtypes) > 1:
        got = ", ".join(f"{k}: {t.dtype}" for k, t in named.items())
        raise TypeError(f"H, F, A, b must share one dtype, received {got}")
    dtype = F.dtype
    devices = {t.device for t in named.values()}
    if len(devices) > 1:
        got = ", ".join(f"{k}: {t.device}" for k, t in named.items())
        raise ValueError(f"H, F, A, b must be on one device, received {got}")
    if F.is_meta:
        got = ", ".join(f"{k}: meta" for k in named)
        raise ValueError(f"H, F, A, b must hold values to solve with, received tensors on the "
                         f"meta device ({got})")

    q = F.shape[-1]
    if q < 1:
        raise ValueError(f"F must have shape (..., q) with q >= 1, received {tuple(F.shape)}")
    m = A.shape[-2]
    if A.shape[-1] != q:
        raise ValueError(
            f"A must have shape (..., m, q) with q = F.shape[-1] = {q}, "
            f"received A.shape = {tuple(A.shape)}"
        )
    if b.shape[-1] != m:
        raise ValueError(
            f"b must have shape (..., m) with m = A.shape[-2] = {m}, "
            f"received b.shape = {tuple(b.shape)}"
        )
    if H is not None and H.shape[-2:] != (q, q):
        raise ValueError(
            f"H must have shape (..., q, q) with q = F.shape[-1] = {q}, "
            f"received H.shape = {tuple(H.shape)}"
        )

    leading = {"F": F.shape[:-1], "A": A.shape[:-2], "b": b.shape[:-1]}
    if H is not None:
        leading["H"] = H.shape[:-2]
    shapes = list(leading.values())
    try:
        # (equal shapes, the common case, need no broadcasting logic)
        same = all(shape == shapes[0] for shape in shapes[1:])
        batch_shape = shapes[0] if same else torch.broadcast_shapes(*shapes)
    except RuntimeError as err:
        got = ", ".join(f"{k}: {tuple(s)}" for k, s in leading.items())
        raise ValueError(
            f"leading dimensions of H, F, A, b do not broadcast, received {got}"
        ) from err
    n = math.prod(batch_shape)

    if method == "auto":
        if q in AUTO_MAX_M:
            method = "explicit" if m <= AUTO_MAX_M[q] else "general"
        else:
            method = "explicit" if num_candidates(m, q) <= AUTO_MAX_CANDIDATES else "general"
    elif method == "explicit" and num_candidates(m, q) > EXPLICIT_MAX_CANDIDATES:
        raise ValueError(
            f"method='explicit' enumerates {num_candidates(m, q)} active sets for m = {m}, "
            f"q = {q} (at most {EXPLICIT_MAX_CANDIDATES} allowed); use method='general'"
        )

    if n == 0:  # nothing to solve: no value checks, an empty answer of the batch's shape
        return EmptyProblem(batch_shape, q, m, method, on_infeasible, dtype, F, H, A, b)

    compiling = torch.compiler.is_compiling()
    spd = None
    symmetric = False  # H known to be symmetric
    native = 1 <= m and q <= _native.MAX_Q and _native.usable(*named.values())
    if native and n > 0:
        # The common CBF case (CPU tensors, q <= 2): the magnitudes below and H⁻¹ in one pass
        # of compiled code (see _native.py), on the float64 tensors broadcast to the batch
        # (as the tensor path solves them; float32 magnitudes are exact in float64).
        if dtype != torch.float64:
            named = {k: t.to(torch.float64) for k, t in named.items()}
        if not same:
            named = _broadcast(named, batch_shape)
        F, A, b, H = named["F"], named["A"], named["b"], named.get("H")
        ok, H_sym, H_inv = _native.check(H, F, A, b)
        rows = None
        if H is not None and not H.requires_grad:
            H, symmetric = H_sym, True  # (else symmetrised below, in the autograd graph)
    else:
        flags, named, H_inv, spd, rows = _magnitudes(named, q, compiling)
        F, A, b, H = named["F"], named["A"], named["b"], named.get("H")
        if compiling:
            # torch.compile: the value checks as tensor ops (asserts, a blended rescaling), so
            # that the call is one graph without host synchronisation.
            need = _traced_checks(named, flags, rows, dtype)
            H_f, F_f, A_f, b_f = (
                None if t is None else _flat(t, batch_shape, t.shape[-k:])
                for t, k in ((H, 2), (F, 1), (A, 2), (b, 1))
            )
            return _traced_problem(
                H_f, None if H_inv is None else _flat(H_inv, batch_shape, (q, q)),
                None if H is None else spd.expand(batch_shape).reshape(n), F_f, A_f, b_f, need,
                batch_shape, method, on_infeasible, dtype,
            )
        ok = flags.tolist()
    for name, mag in zip(named, ok[: len(named)], strict=True):
        if not math.isfinite(mag):
            raise ValueError(f"{name} must be finite, received a tensor containing NaN or Inf")
    # Magnitudes whose squares or inverses leave the float64 range are solved after an exact
    # power-of-two rescaling (float32 inputs never need it: they are solved in float64).
    mag = dict(zip(named, ok[: len(named)], strict=False))
    smallest_row = ok[len(named)] if A.numel() else 1.0
    zero_rows = smallest_row == 0
    if dtype != torch.float64:  # (float32 rows never underflow in float64)
        smallest_row = 1.0
    elif zero_rows:  # zero rows (0 <= b_j) do not count: the smallest nonzero one
        rows = A.detach().abs().amax(-1) if rows is None else rows
        smallest_row = float(torch.where(rows > 0, rows, torch.inf).amin())
    data = max(mag["F"], mag["b"])
    rescale = (
        max(mag.values()) > SCALE_ABOVE
        or smallest_row < SCALE_BELOW
        or 0 < data < SCALE_BELOW
        or (H is not None and 0 < mag["H"] < SCALE_BELOW)
    )
    if H is not None:
        if not ok[-2] <= SYMMETRY_TOL[dtype] * ok[0]:
            raise ValueError(
                f"H must be symmetric: received max|H - H^T| = {ok[-2]:.3g} > "
                f"{SYMMETRY_TOL[dtype]:g} * max|H| = {SYMMETRY_TOL[dtype] * ok[0]:.3g}"
            )
        if not ok[-1] > 0 and not rescale:
            # (index in the broadcast batch where the native path flattened H)
            _not_spd(H.reshape(*batch_shape, q, q) if H.numel() == n * q * q else H, spd)
        if ok[-2] > 0 and spd is None and not symmetric:  # (the q = 2 paths above)
            H = 0.5 * (H + H.mT)

    # For q = 2 the batch bound cond(H) <= λ_max² / det <= (2 max|H|)² / min(h_00, det) is
    # free (both are magnitudes above); q = 1 is always well conditioned.
    well_conditioned = H is None or q == 1 or (
        q == 2 and not rescale and ok[-1] > 0 and 4 * ok[0] ** 2 <= EXPLICIT_MAX_COND * ok[-1]
    )

    def flat(t: torch.Tensor, tail: tuple[int, ...]) -> torch.Tensor:
        return _flat(t, batch_shape, tail)

    H_flat = None if H is None else flat(H, (q, q))
    F, A, b = flat(F, (q,)), flat(A, (m, q)), flat(b, (m,))
    u_scale = b_scale = None
    if rescale:
        H_flat, F, A, b, u_scale, b_scale = _rescale(H_flat, F, A, b)
        if H_flat is not None:
            with torch.no_grad():
                H_inv, spd = spd_inverse(H_flat)
            if not bool(spd.all()):
                _not_spd(H_flat.view(*batch_shape, q, q), spd)
    return Problem(
        H=H_flat,
        H_inv=None if H_inv is None else flat(H_inv, (q, q)),
        F=F,
        A=A,
        b=b,
        batch_shape=batch_shape,
        method=method,
        on_infeasible=on_infeasible,
        dtype=dtype,
        u_scale=u_scale,
        b_scale=b_scale,
        zero_rows=zero_rows,
        native=native,
        well_conditioned=well_conditioned,
    )


def _flat(t: torch.Tensor, batch_shape: torch.Size, tail: tuple[int, ...]) -> torch.Tensor:
    """``t (..., *tail)`` expanded to ``batch_shape`` and flattened to ``(N, *tail)``."""
    n = math.prod(batch_shape)
    if t.shape == (n, *tail):  # already flat: no view, no extra autograd node
        return t
    return t.expand(*batch_shape, *tail).reshape(n, *tail)


def _broadcast(named: dict[str, torch.Tensor], batch_shape: torch.Size) -> dict[str, torch.Tensor]:
    """The named tensors expanded to ``batch_shape`` and flattened: ``(N, *tail)`` each."""
    return {k: _flat(t, batch_shape, t.shape[t.dim() - (2 if k in ("H", "A") else 1):])
            for k, t in named.items()}


def _magnitudes(
    named: dict[str, torch.Tensor], q: int, compiling: bool
) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor | None, torch.Tensor | None,
           torch.Tensor | None]:
    """The value checks' magnitudes as tensor ops (see :func:`check_inputs`).

    Returns:
        ``(flags, named, H_inv, spd, rows)``: ``flags`` stacks ``max|t|`` of each named tensor,
        ``min_j max|a_j|`` (when ``A`` is not empty) and, with ``H``, ``max|H - Hᵀ|`` and a value
        positive iff every ``H`` is positive definite; ``named`` in float64 (``H`` symmetrised
        for ``q != 2``); ``H⁻¹`` (detached) or None; ``spd`` per matrix (``q != 2``) or None;
        the per-row magnitudes of ``A`` or None.
    """
    A, F = named["A"], named["F"]
    # One host synchronisation for all value checks (this runs on the training hot path).
    # max|t| is NaN exactly when t holds a NaN and infinite when it holds an infinity; it also
    # tells whether the problem must be rescaled before it is solved.
    # per-row magnitudes of A: zero rows, and in float64 rows whose squares underflow
    rows = A.detach().abs().amax(-1) if A.numel() else None
    mags = [
        rows.amax() if k == "A" and rows is not None else t.detach().abs().amax()
        if t.numel() else F.new_zeros(())
        for k, t in named.items()
    ]
    if rows is not None:
        mags.append(rows.amin())
    # Everything below runs in float64: the systems are tiny, and float32 selection and
    # solves lose digits on nearly parallel rows (the result is cast back at the end).
    if F.dtype != torch.float64:
        named = {k: t.to(torch.float64) for k, t in named.items()}
    H = named.get("H")
    H_inv = spd = None
    if H is not None and q == 2 and not compiling:
        # The common CBF case in few operations: asymmetry, and the inverse and positive
        # definiteness of the symmetrised H from its entries; H itself is symmetrised by the
        # caller only when it is not symmetric already (the same values and gradients).
        with torch.no_grad():
            h00, h01, h10, h11 = H.flatten(-2).unbind(-1)
            asym = (h01 - h10).abs().amax()  # against max|H| = mags[0]
            off = (h01 + h10).mul_(0.5)
            H_inv, det = inverse_2x2(h00, off, off, h11)
            H_inv = H_inv.view(H.shape)
            mags += [asym, torch.minimum(h00, det).amin()]  # > 0 iff every H is SPD
    elif H is not None:
        # H^T through a flat gather: a strided transpose of (N, q, q) is slow on CPU.
        H_t = H.flatten(-2).index_select(-1, _transpose_index(q, H.device)).view(H.shape)
        asym = (H.detach() - H_t.detach()).abs().amax()  # against max|H| = mags[0]
        named = {**named, "H": 0.5 * (H + H_t)}
        # The SPD test also yields H⁻¹, which the explicit method reuses (as a constant: its
        # backward pass differentiates with respect to H directly).
        with torch.no_grad():
            H_inv, spd = spd_inverse(named["H"])
        mags += [asym, spd.all().to(asym.dtype)]
    return torch.stack(mags), named, H_inv, spd, rows  # (one transfer in the caller)


def _traced_checks(
    named: dict[str, torch.Tensor], flags: torch.Tensor, rows: torch.Tensor | None,
    dtype: torch.dtype,
) -> torch.Tensor:
    """:func:`check_inputs`' value checks under ``torch.compile``; returns "rescale" (0-dim bool).

    Failing checks raise ``RuntimeError`` (``torch._assert_async``) with the eager messages'
    content; the checks that depend on the rescaling (``H`` positive definite) follow in
    :func:`_traced_problem`.
    """
    mags = flags
    for i, name in enumerate(named):
        torch._assert_async(
            torch.isfinite(mags[i]),
            f"{name} must be finite, received a tensor containing NaN or Inf",
        )
    if "H" in named:
        torch._assert_async(
            flags[-2] <= SYMMETRY_TOL[dtype] * flags[0],
            "H must be symmetric (max|H - H^T| above tolerance)",
        )
    mag = dict(zip(named, mags, strict=False))
    data = torch.maximum(mag["F"], mag["b"])
    need = (mags[: len(named)].amax() > SCALE_ABOVE) | ((data > 0) & (data < SCALE_BELOW))
    if "H" in named:
        need = need | ((mag["H"] > 0) & (mag["H"] < SCALE_BELOW))
    if rows is not None:
        smallest_row = torch.where(rows > 0, rows, torch.inf).amin()
        need = need | (smallest_row < SCALE_BELOW)
    return need


def _traced_problem(
    H: torch.Tensor | None,
    H_inv: torch.Tensor | None,
    spd: torch.Tensor | None,
    F: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    need: torch.Tensor,
    batch_shape: torch.Size,
    method: str,
    on_infeasible: str,
    dtype: torch.dtype,
) -> Problem:
    """The flat :class:`Problem` under ``torch.compile``: the rescaled problem where ``need``.

    The rescaled tensors are computed always and selected by ``need``; the factors are 1
    elsewhere, so the problem equals the eager one exactly (and so do its solutions).
    """
    H_r, F_r, A_r, b_r, u_scale, b_scale = _rescale(H, F, A, b)
    pick = lambda x, y: torch.where(need, x, y)  # noqa: E731
    if H is not None:
        with torch.no_grad():
            H_inv_r, spd_r = spd_inverse(H_r)
        H, H_inv, spd = pick(H_r, H), pick(H_inv_r, H_inv), pick(spd_r, spd)
        torch._assert_async(spd.all(), "H must be positive definite, received a matrix that is not")
    return Problem(
        H=H,
        H_inv=H_inv,
        F=pick(F_r, F),
        A=pick(A_r, A),
        b=pick(b_r, b),
        batch_shape=batch_shape,
        method=method,
        on_infeasible=on_infeasible,
        dtype=dtype,
        u_scale=pick(u_scale, torch.ones_like(u_scale)),
        b_scale=pick(b_scale, torch.ones_like(b_scale)),
    )


def _not_spd(H: torch.Tensor, spd: torch.Tensor | None) -> None:
    """Raise for the first of the matrices ``H (..., q, q)`` that is not positive definite."""
    if spd is None:
        spd = spd_inverse(0.5 * (H + H.mT).detach())[1]
    shape = H.shape[:-2]
    bad = torch.nonzero(~spd.reshape(-1))[0, 0].item()
    raise ValueError(
        "H must be positive definite, received a matrix that is not at leading index "
        f"{_unravel(bad, tuple(shape))}"
    )


def _pow2(x: torch.Tensor) -> torch.Tensor:
    """A power of two ``p`` with ``p <= x < 2p`` (1 where ``x = 0``): scaling by it is exact.

    (At or below ``x``, not above: the power above the largest floats is infinite.)
    """
    e = torch.frexp(x).exponent
    return torch.ldexp(torch.ones_like(x), torch.where(x > 0, e - 1, 0))


def _rescale(
    H: torch.Tensor | None, F: torch.Tensor, A: torch.Tensor, b: torch.Tensor
) -> tuple[
    torch.Tensor | None, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor
]:
    """Bring a batch of QPs with extreme magnitudes to entries of order one, exactly.

    With powers of two ``c`` (objective, ``max|H|``), ``r_j`` (row ``j``, ``max|a_j|``) and
    ``σ`` (variables, the largest of ``|F|/c`` and ``|b_j|/r_j``), ``u = σ v`` where ``v``
    solves the QP ``(H/c, F/(cσ), A/r, b/(rσ))``: same minimiser, same active set. The factors
    are constants for autograd (piecewise constant in the data).

    Args:
        H: ``(N, q, q)`` or ``None``.
        F: ``(N, q)``.
        A: ``(N, m, q)``.
        b: ``(N, m)``.

    Returns:
        ``(H', F', A', b', σ (N,), rσ (N, m))``.
    """
    with torch.no_grad():
        c = None if H is None else _pow2(H.abs().flatten(-2).amax(-1))
        r = _pow2(A.abs().amax(-1)) if A.shape[-2] else b.new_ones(b.shape)
        f = F.abs().amax(-1) if c is None else F.abs().amax(-1) / c
        bb = (b.abs() / r).amax(-1) if A.shape[-2] else torch.zeros_like(f)
        if not torch.compiler.is_compiling() and not bool(torch.isfinite(bb).all()):
            # |b_j| / max|a_j| beyond the float64 range: the bound sits beyond every
            # representable control, so the rescaled problem cannot be formed.
            raise ValueError(
                "b must be within the float64 range of A's rows: received |b_j| / max|a_j| "
                "above 1.8e308 (rescale the problem's units)"
            )
        sigma = _pow2(torch.maximum(f, bb))
    if H is not None:
        H = H / c[:, None, None]
        F = F / c[:, None]
    # b / r / σ in two exact steps: r σ itself may exceed the float64 range (rows near 1e308
    # with |F| > |b_j| / r_j); the reported scale of b saturates at the largest float there,
    # which only the size of ``info.max_violation`` sees (feasibility is decided scaled).
    b = b / r / sigma[:, None]
    b_scale = (r * sigma[:, None]).clamp_(max=torch.finfo(b.dtype).max)
    return H, F / sigma[:, None], A / r[..., None], b, sigma, b_scale


@functools.cache
def _transpose_index(q: int, device: torch.device) -> torch.Tensor:
    """Flat indices ``(q * q,)`` that transpose a row-major ``q x q`` matrix."""
    return torch.arange(q * q, device=device).view(q, q).mT.flatten()


def _unravel(flat_index: int, shape: tuple[int, ...]) -> tuple[int, ...]:
    """Multi-dimensional index of ``flat_index`` in a C-ordered array of ``shape``."""
    out = []
    for size in reversed(shape):
        out.append(flat_index % size)
        flat_index //= size
    return tuple(reversed(out))


_functorch = torch._C._functorch


def _batched(t: torch.Tensor) -> bool:
    """Whether ``t`` is a batch of a ``vmap`` (``torch.func`` or autograd's batched gradients)."""
    return _functorch.is_batchedtensor(t) or _functorch.is_legacy_batchedtensor(t)


def refuse_transforms(*tensors: torch.Tensor) -> None:
    """Raise ``RuntimeError(FIRST_DERIVATIVES_ONLY)`` for inputs of ``torch.func`` or forward AD.

    ``torch.func`` transforms hand ``solve_qp`` wrapped tensors (batched for ``vmap``, tracking
    gradients for ``grad``, ``jacrev``, ``jvp``, ``jacfwd``); forward-mode AD hands it tensors
    with a tangent. Neither is refused under ``torch.compile`` (which traces these transforms
    itself).
    """
    if torch.compiler.is_compiling():
        return
    for t in tensors:
        if _functorch.is_functorch_wrapped_tensor(t) and (  # (functionalisation passes)
                _functorch.is_batchedtensor(t) or _functorch.is_gradtrackingtensor(t)):
            raise RuntimeError(FIRST_DERIVATIVES_ONLY)
    if forward_ad._current_level >= 0 and any(
            forward_ad.unpack_dual(t).tangent is not None for t in tensors):
        raise RuntimeError(FIRST_DERIVATIVES_ONLY)


class _Refused(torch.autograd.Function):
    """Gradients of a ``create_graph=True`` pass whose own derivative ``solve_qp`` does not have.

    ``forward(count, *tensors)`` returns copies of the first ``count`` tensors; the others
    only give the node its edges. Its backward, i.e. any second derivative through it, raises.
    """

    @staticmethod
    def forward(ctx: Any, count: int, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:  # noqa: D102
        return tuple(t.clone() for t in tensors[:count])

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> Any:  # noqa: D102
        raise RuntimeError(FIRST_DERIVATIVES_ONLY)


def first_derivatives_only(backward: Callable[..., tuple[Any, ...]]) -> Callable[..., Any]:
    """``once_differentiable`` for the solvers' autograd nodes, refusing their second derivatives.

    The backward runs without gradients. In a ``create_graph=True`` pass its gradients come back
    as outputs of a node whose backward raises ``RuntimeError(FIRST_DERIVATIVES_ONLY)``, linked
    to the node's inputs (``ctx.inputs``, which ``forward`` sets; kept as references, not saved
    tensors, since their values are never read; empty under ``torch.compile``, whose backward
    graphs are first-order) and to the incoming gradients. torch's
    ``once_differentiable`` links its error node to fresh leaves only, so a second derivative
    with respect to the QP's inputs never reached it: ``autograd.grad`` called the input
    unused, ``hessian`` returned zeros. A batched incoming gradient (``is_grads_batched``,
    ``jacobian(vectorize=True)``) is refused as well: the compiled backward passes read the
    gradient's memory, which a batched one does not have, and the paths agree.
    """
    @functools.wraps(backward)
    def wrapper(ctx: Any, *grad_outputs: Any) -> tuple[Any, ...]:
        if not torch.compiler.is_compiling() and any(
                isinstance(g, torch.Tensor) and _batched(g) for g in grad_outputs):
            raise RuntimeError(FIRST_DERIVATIVES_ONLY)
        with torch.no_grad():
            grads = backward(ctx, *grad_outputs)
        if not torch.is_grad_enabled():
            return grads
        links = [t for t in (*ctx.inputs, *grad_outputs)
                 if isinstance(t, torch.Tensor) and t.requires_grad]
        present = [g for g in grads if isinstance(g, torch.Tensor)]
        if not links or not present:
            return grads
        out = iter(_Refused.apply(len(present), *present, *links))
        return tuple(next(out) if isinstance(g, torch.Tensor) else g for g in grads)

    return wrapper
