"""A safety filter around any controller: the HOCBF-QP nearest to a nominal control.

``u = argmin_u ½ (u - u_nom)ᵀ H (u - u_nom)`` subject to the HOCBF rows of eq. (8) with constant
penalties p_1..p_m (and the control bounds of the HOCBF), i.e. the QP of one BarrierNet head
whose reference control comes from outside: an RL agent, a teleoperator, an MPC, a trained
policy. The rows are built by :class:`~abnet.cbf.HOCBF` (autodiff of f, g and b), the QP is
:func:`abnet.qp.solve_qp` (exact, batched, differentiable), and every call returns the
certificate of the applied control (:class:`~abnet.cbf.Certificate`).

What it guarantees is Theorem 3.1's: in continuous time, from a state inside every set
``ψ_i >= 0``, a control that meets the top-order condition at every instant keeps ``b >= 0``.
A simulator that holds the control for a step of length dt samples that condition; see
docs/safety_filter.md for the discrete-time gap.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .._errors import InfeasibleQPError
from ..qp import solve_qp
from ..qp._check import _unravel
from ._certify import Certificate, _certificate
from ._hocbf import HOCBF

__all__ = ["FilterInfo", "SafetyFilter"]

ON_INFEASIBLE = ("relax", "fallback", "raise")
# the least-violation QP is solved by enumeration up to this many candidate active sets
_EXPLICIT_SETS = 4096
FALLBACKS = ("zero", "hold")
Fallback = Callable[[Tensor, Tensor], Tensor]


@dataclass(frozen=True)
class FilterInfo:
    """What a :class:`SafetyFilter` did at each sample of a batch (all tensors detached).

    Attributes:
        intervened: ``(...)`` bool, the applied control differs from the nominal one:
            ``max_k |u_k - u_nom,k| > tol (1 + max_k |u_nom,k|)``, or the fallback was used.
        margin: ``(..., J)`` top-order HOCBF margin
            ``L_f ψ_{m_j-1} + L_g ψ_{m_j-1} u + p_m α_m(ψ_{m_j-1})`` of the applied control
            (``>= 0``: eq. 8 holds at this state; NaN where the state is not finite).
        psi: ``(..., J)`` ``ψ_{m_j-1}(x)``, the highest-order barrier of each constraint
            (``b`` itself for relative degree 1).
        feasible: ``(...)`` bool, the state and nominal control were finite and the QP had a
            solution (verified by the solver); the applied control meets every row.
        relaxed: ``(...)`` bool, the QP had no solution and the applied control is the
            solver's least-violation one (``on_infeasible="relax"``).
        fallback: ``(...)`` bool, the fallback control was applied (a non-finite state,
            nominal control or QP row, or an infeasible QP with ``on_infeasible="fallback"``).
        certificate: the :class:`~abnet.cbf.Certificate` of the applied control at the state
            (leading dims ``(...)``): every ``ψ_i >= 0``, a feasible QP and a margin ``>= 0``.
    """

    intervened: Tensor
    margin: Tensor
    psi: Tensor
    feasible: Tensor
    relaxed: Tensor
    fallback: Tensor
    certificate: Certificate


def _float64(value: object, if_bool: str, what: str) -> Tensor:
    """``value`` as a float64 CPU tensor; a bool or a non-number is a TypeError.

    Args:
        value: a number, a sequence of numbers or a tensor.
        if_bool: the whole message for a bool.
        what: the message for anything else, to which ``", received <type>"`` is added.
    """
    if isinstance(value, bool):
        raise TypeError(if_bool)
    try:
        return torch.as_tensor(value.detach().cpu() if isinstance(value, Tensor) else value,
                               dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as err:
        raise TypeError(f"{what}, received {type(value).__name__}") from err


def _penalty_table(penalties: object, J: int, M: int) -> Tensor:
    """The constant penalties as a (J, M) float64 CPU tensor: p_1..p_M per constraint."""
    pen = _float64(penalties,
                   f"penalties must be a float, ({M},) or ({J}, {M}) values, received a bool",
                   f"penalties must be a float, ({M},) or ({J}, {M}) values (orders 1..{M})")
    if pen.ndim == 0 or (pen.ndim == 1 and pen.shape[0] == M):
        pen = pen.expand(J, M)
    if tuple(pen.shape) != (J, M):
        raise ValueError(
            f"penalties must be a float, ({M},) (one per order 1..{M}) or ({J}, {M}) (per "
            f"constraint and order), received shape {tuple(pen.shape)}"
        )
    if not bool(pen.isfinite().all()) or bool((pen < 0).any()):
        raise ValueError(f"penalties must be finite and >= 0, received {pen.tolist()}")
    return pen.contiguous()


def _margins(margin: object, J: int) -> Tensor:
    """The robustness margins as a (J,) float64 CPU tensor, finite and >= 0."""
    delta = _float64(margin, f"margin must be a float or ({J},) values, received a bool",
                     f"margin must be a float or ({J},) values")
    if delta.ndim == 0:
        delta = delta.expand(J)
    if tuple(delta.shape) != (J,):
        raise ValueError(f"margin must be a float or ({J},) values (one per constraint), "
                         f"received shape {tuple(delta.shape)}")
    if not bool(delta.isfinite().all()) or bool((delta < 0).any()):
        raise ValueError(f"margin must be finite and >= 0, received {delta.tolist()}")
    return delta.contiguous()


def _cost_matrix(H: object, q: int) -> Tensor | None:
    """H as a (q, q) symmetric positive definite float64 CPU tensor, or None for identity."""
    if H is None:
        return None
    h = _float64(H, "H must be None, a positive float, (q,) weights or a (q, q) matrix",
                 f"H must be None, a positive float, ({q},) weights or a ({q}, {q}) matrix")
    if h.ndim == 0:
        h = h.expand(q)
    if h.ndim == 1 and h.shape[0] == q:
        if not bool(h.isfinite().all()) or not bool((h > 0).all()):
            raise ValueError(f"H as weights must be {q} finite positive values, received "
                             f"{h.tolist()}")
        return torch.diag(h)
    if tuple(h.shape) != (q, q):
        raise ValueError(f"H must be a float, ({q},) weights or a ({q}, {q}) matrix, received "
                         f"shape {tuple(h.shape)}")
    if not bool(h.isfinite().all()) or not torch.allclose(h, h.T, rtol=1e-12, atol=0.0):
        raise ValueError("H must be a finite symmetric matrix")
    if bool(torch.linalg.cholesky_ex(h).info != 0):
        raise ValueError(f"H must be positive definite, received {h.tolist()}")
    return h.contiguous()


def _as_tensor(value: object, name: str, dim: int, what: str) -> Tensor:
    """A floating tensor of shape (..., dim); array-likes become float64 CPU tensors."""
    if not isinstance(value, Tensor):
        try:
            value = torch.as_tensor(np.asarray(value, dtype=np.float64))
        except (TypeError, ValueError) as err:
            raise TypeError(
                f"{name} must be a floating-point tensor of shape (..., {dim}) ({what}), "
                f"received {type(value).__name__}"
            ) from err
    if not value.is_floating_point() or value.is_complex():
        raise TypeError(f"{name} must be a floating-point tensor of shape (..., {dim}) ({what}), "
                        f"received dtype {value.dtype}")
    if value.ndim < 1 or value.shape[-1] != dim:
        raise ValueError(f"{name} must have shape (..., {dim}) ({what}), received "
                         f"{tuple(value.shape)}")
    if value.layout != torch.strided or value.device.type == "meta":
        raise ValueError(f"{name} must be a dense tensor with values, received layout "
                         f"{value.layout} on {value.device}")
    return value


class SafetyFilter:
    """The HOCBF-QP safety filter of a nominal control: ``u, info = filt(x, u_nom)``.

    Solves, at every state of a batch,

    ``min_u ½ (u - u_nom)ᵀ H (u - u_nom)  s.t.  L_f ψ_{m_j-1} + L_g ψ_{m_j-1} u
    + p_{m_j} α_{m_j}(ψ_{m_j-1}) >= 0`` for every constraint j, and the HOCBF's control
    bounds, with ψ_0 = b_j and ψ_i = ψ̇_{i-1} + p_i α_i(ψ_{i-1}) (eqs. 3, 5, 8) built from
    constant penalties. The result is differentiable with respect to ``x`` and ``u_nom``
    (through :func:`abnet.qp.solve_qp`'s backward), so the filter can sit inside a training
    graph.

    **Input rule** (the one check of :meth:`__call__`): ``x`` and ``u_nom`` are floating
    tensors (or array-likes, read as float64) of shapes ``(..., n)`` and ``(..., q)`` whose
    leading dims broadcast, on one device; the work and ``u`` are in their promoted dtype on
    that device.

    **Never a NaN control.** A sample whose state, nominal control or QP rows are not finite
    gets the fallback control with ``info.feasible = False``; the other samples are untouched.

    Args:
        hocbf: the :class:`~abnet.cbf.HOCBF`: system, constraints, class-K functions and
            control bounds (``u_min``/``u_max`` given to it become rows of the QP).
        penalties: the constant gains p_1..p_M (M = the highest relative degree): one float
            for every order, ``(M,)`` one per order, or ``(J, M)`` per constraint and order;
            finite and ``>= 0``. Constraint j uses p_1..p_{m_j}.
        H: the cost's metric: ``None`` (identity), a positive float, ``(q,)`` positive
            weights (a diagonal) or a ``(q, q)`` symmetric positive definite matrix.
        on_infeasible: where the QP has no solution: ``"relax"`` applies the solver's
            least-violation control (``info.relaxed``), ``"fallback"`` the fallback control
            (``info.fallback``), ``"raise"`` raises :class:`abnet.InfeasibleQPError` naming
            the samples.
        fallback: the control of a sample the filter cannot serve: ``"zero"``, ``"hold"``
            (the control this filter applied to the same sample at the previous call, zero at
            the first call or after :meth:`reset`), or a callable
            ``(x (k, n), u_nom (k, q)) -> (k, q)`` given the failing samples only (non-finite
            entries of its output become 0). It is clipped to the control bounds.
        tol: relative size of ``|u - u_nom|`` that counts as an intervention.
        margin: ``δ >= 0``, a float or ``(J,)`` per constraint: the top-order condition must
            hold with this much to spare, ``L_f ψ + L_g ψ u + p α(ψ) >= δ``, so that at the
            boundary ψ grows at rate ``>= δ``. A controller that holds ``u`` for a step ``dt``
            meets the condition only at the samples; ``δ`` of about ``½ dt max|ψ̈|`` covers
            the second-order drift between them (docs/safety_filter.md). The certificate
            still checks ``>= 0``.

    Example:
        >>> from abnet.envs import Robot2D
        >>> env = Robot2D()
        >>> hocbf = HOCBF(env.system, env.constraints, u_min=-1.0, u_max=1.0)
        >>> filt = SafetyFilter(hocbf, penalties=1.0)
        >>> x = torch.tensor([[30.0, 5.0, 0.0, 2.0]], dtype=torch.float64)
        >>> u, info = filt(x, torch.tensor([[0.0, 1.0]], dtype=torch.float64))
        >>> u.shape, bool(info.feasible), bool(info.certificate.holds)
        (torch.Size([1, 2]), True, True)
    """

    def __init__(
        self,
        hocbf: HOCBF,
        penalties: float | Sequence[float] | Tensor = 1.0,
        *,
        H: float | Sequence[float] | Tensor | None = None,
        on_infeasible: str = "relax",
        fallback: str | Fallback = "zero",
        tol: float = 1e-6,
        margin: float | Sequence[float] | Tensor = 0.0,
    ) -> None:
        if not isinstance(hocbf, HOCBF):
            raise TypeError(f"hocbf must be an abnet.cbf.HOCBF, received {type(hocbf).__name__}")
        if on_infeasible not in ON_INFEASIBLE:
            raise ValueError(
                f"on_infeasible must be one of {list(ON_INFEASIBLE)}, received {on_infeasible!r}"
            )
        if not callable(fallback) and fallback not in FALLBACKS:
            raise ValueError(
                f"fallback must be one of {list(FALLBACKS)} or a callable (x, u_nom) -> u, "
                f"received {fallback!r}"
            )
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (
                math.isfinite(tol) and tol >= 0):
            raise ValueError(f"tol must be a finite number >= 0, received {tol!r}")
        J, M = hocbf.num_constraints, hocbf.num_lower + 1
        q = hocbf.system.control_dim
        self.hocbf = hocbf
        self.penalties = _penalty_table(penalties, J, M)
        self.H = _cost_matrix(H, q)
        self.on_infeasible = on_infeasible
        self.fallback = fallback
        self.tol = float(tol)
        self.margin = _margins(margin, J)
        degrees = torch.tensor(hocbf.relative_degrees) - 1
        self._top = self.penalties.gather(1, degrees.view(J, 1)).squeeze(1)  # p_{m_j}: (J,)
        self._lower = self.penalties[:, : M - 1].contiguous() if M > 1 else None
        self._bounds = hocbf.control_limits()
        self._held: Tensor | None = None
        self._cache: dict[tuple[torch.dtype, torch.device], tuple[Any, ...]] = {}

    @classmethod
    def from_env(
        cls,
        env: Any,
        penalties: float | Sequence[float] | Tensor = 1.0,
        *,
        use_bounds: bool = True,
        class_k: Any = "linear",
        trace: bool = True,
        **kwargs: Any,
    ) -> SafetyFilter:
        """The filter of a library simulator (:class:`abnet.envs.BatchedEnv`).

        Its HOCBF is built from the env's ``system`` and ``constraints`` and, with
        ``use_bounds``, its control box; the other keyword arguments go to the constructor.
        ``trace`` (default True) traces the HOCBF terms of single states, 2-3x faster at
        batch 1 (the library's envs are pure functions of the state, as tracing needs).
        """
        for attr in ("system", "constraints", "control_bounds"):
            if not hasattr(env, attr):
                raise TypeError(f"env must be an abnet.envs.BatchedEnv (it has no {attr!r}), "
                                f"received {type(env).__name__}")
        lo, hi = env.control_bounds if use_bounds else (None, None)
        hocbf = HOCBF(env.system, env.constraints, class_k=class_k, u_min=lo, u_max=hi,
                      trace=trace)
        return cls(hocbf, penalties, **kwargs)

    def __repr__(self) -> str:
        fb = self.fallback if isinstance(self.fallback, str) else "callable"
        return (f"SafetyFilter({self.hocbf!r}, penalties={self.penalties.tolist()}, "
                f"on_infeasible={self.on_infeasible!r}, fallback={fb!r})")

    def reset(self) -> None:
        """Forget the held control of ``fallback="hold"`` (call it at the start of an episode)."""
        self._held = None

    # ------------------------------------------------------------------------------ helpers
    def _constants(self, dtype: torch.dtype, device: torch.device) -> tuple[Any, ...]:
        key = (dtype, device)
        if key not in self._cache:
            with torch.inference_mode(False):
                lower = None if self._lower is None else self._lower.to(device, dtype)
                H = None if self.H is None else self.H.to(device, dtype)
                lo, hi = (t.to(device, dtype) for t in self._bounds)
                delta = (None if not bool(self.margin.any())
                         else self.margin.to(device, dtype))
                self._cache[key] = (self._top.to(device, dtype), lower, H, lo, hi, delta)
        return self._cache[key]

    def _check(self, x: object, u_nom: object) -> tuple[Tensor, Tensor, torch.Size]:
        """The one input check: (x (B, n), u_nom (B, q), the broadcast leading shape)."""
        n, q = self.hocbf.system.state_dim, self.hocbf.system.control_dim
        if isinstance(x, Tensor) and not isinstance(u_nom, Tensor):
            u_nom = torch.as_tensor(np.asarray(u_nom, dtype=np.float64)).to(x)
        elif isinstance(u_nom, Tensor) and not isinstance(x, Tensor):
            x = torch.as_tensor(np.asarray(x, dtype=np.float64)).to(u_nom)
        x = _as_tensor(x, "x", n, "the state")
        u_nom = _as_tensor(u_nom, "u_nom", q, "the nominal control")
        if x.device != u_nom.device:
            raise ValueError(f"x is on {x.device} but u_nom is on {u_nom.device}; put both on "
                             "one device")
        try:
            batch = torch.broadcast_shapes(x.shape[:-1], u_nom.shape[:-1])
        except RuntimeError as err:
            raise ValueError(f"the leading dims of x {tuple(x.shape)} and u_nom "
                             f"{tuple(u_nom.shape)} do not broadcast") from err
        dtype = torch.promote_types(x.dtype, u_nom.dtype)
        x = x.to(dtype).expand(*batch, n).reshape(-1, n)
        u_nom = u_nom.to(dtype).expand(*batch, q).reshape(-1, q)
        return x, u_nom, batch

    def _fallback(self, x: Tensor, u_nom: Tensor, bad: Tensor) -> Tensor:
        """(B, q) fallback controls; rows outside ``bad`` are not read."""
        fb = self.fallback
        out = torch.zeros_like(u_nom)
        if fb == "hold":
            if self._held is not None and self._held.shape == u_nom.shape and (
                    self._held.device == u_nom.device):
                out = self._held.to(u_nom.dtype)
        elif callable(fb) and bool(bad.any()):
            idx = bad.nonzero().squeeze(-1)
            with torch.no_grad():
                got = fb(x.detach()[idx], u_nom.detach()[idx])
            got = torch.as_tensor(got, dtype=u_nom.dtype, device=u_nom.device)
            if tuple(got.shape) != (idx.numel(), u_nom.shape[-1]):
                raise ValueError(
                    f"fallback must return a ({idx.numel()}, {u_nom.shape[-1]}) control for the "
                    f"{idx.numel()} failing samples, returned {tuple(got.shape)}"
                )
            out = out.index_put((idx,), torch.nan_to_num(got, nan=0.0, posinf=0.0, neginf=0.0))
        _, _, _, lo, hi, _ = self._constants(u_nom.dtype, u_nom.device)
        return torch.maximum(torch.minimum(out, hi), lo)

    @staticmethod
    def _least_violation(H: Tensor | None, F: Tensor, A: Tensor, b: Tensor, rows: Tensor,
                         J: int) -> Tensor:
        """(B, q) controls of least HOCBF-row violation within the control bounds.

        ``min ½uᵀHu + Fᵀu + ρ (1ᵀs + ½|s|²)  s.t.  A_j u <= b_j + s_j (the J HOCBF rows),
        the bound rows exactly, s >= 0``, with ``ρ = 1e6 (1 + |H| + |F|)`` per sample: the
        actuator limits are physical, so only the barrier conditions give way. Solved for the
        samples in ``rows`` only; the other rows of the result are zero.
        """
        idx = rows.nonzero().squeeze(-1)
        k, q = idx.numel(), F.shape[-1]
        Fk, Ak, bk = F[idx], A[idx], b[idx]
        eye = torch.eye(q, dtype=F.dtype, device=F.device).expand(k, q, q)
        Hk = eye if H is None else H.expand(k, q, q)
        rho = 1e6 * (1 + torch.linalg.matrix_norm(Hk.detach()) + Fk.detach().norm(dim=-1))
        n_b = Ak.shape[-2] - J
        Hs = torch.zeros(k, q + J, q + J, dtype=F.dtype, device=F.device)
        Hs[:, :q, :q] = Hk
        Hs[:, q:, q:] = rho.view(k, 1, 1) * torch.eye(J, dtype=F.dtype, device=F.device)
        Fs = torch.cat([Fk, rho.view(k, 1).expand(k, J)], -1)
        slack = -torch.eye(J, dtype=F.dtype, device=F.device).expand(k, J, J)
        As = torch.cat([
            torch.cat([Ak[:, :J], slack], -1),  # A_j u - s_j <= b_j
            torch.cat([Ak[:, J:], Ak.new_zeros(k, n_b, J)], -1),  # the bounds, exact
            torch.cat([Ak.new_zeros(k, J, q), slack], -1),  # -s <= 0
        ], -2)
        bs = torch.cat([bk, bk.new_zeros(k, J)], -1)
        # ρ makes the objective large (1e6 and more), and the interior point's tolerance is
        # relative to it: enumerate the active sets wherever there are few of them
        rows, size = As.shape[-2], q + J
        sets = sum(math.comb(rows, r) for r in range(min(rows, size) + 1))
        us = solve_qp(Hs, Fs, As, bs, method="explicit" if sets <= _EXPLICIT_SETS else "auto")
        return F.new_zeros(F.shape).index_put((idx,), us[:, :q])

    # --------------------------------------------------------------------------------- call
    def __call__(self, x: Tensor, u_nom: Tensor) -> tuple[Tensor, FilterInfo]:
        """Filter nominal controls at states.

        Args:
            x: states ``(..., n)``.
            u_nom: nominal controls ``(..., q)``; leading dims broadcast with those of ``x``.

        Returns:
            ``(u, info)``: the applied controls ``(..., q)`` (broadcast leading dims, promoted
            dtype) and a :class:`FilterInfo`.

        Raises:
            abnet.InfeasibleQPError: ``on_infeasible="raise"`` and some QP has no solution.
        """
        x, u_nom, batch = self._check(x, u_nom)
        top, lower, H, _, _, delta = self._constants(x.dtype, x.device)
        B, q = u_nom.shape
        J = self.hocbf.num_constraints
        finite_in = x.isfinite().all(-1) & u_nom.isfinite().all(-1)
        all_finite = bool(finite_in.all())  # the common case skips every mask below
        xs = x if all_finite else torch.where(finite_in.unsqueeze(-1), x, torch.zeros_like(x))
        terms = self.hocbf.terms(xs, None if lower is None else lower.expand(B, *lower.shape))
        A, b = self.hocbf.rows(terms, top)
        if delta is not None:
            b = torch.cat([b[..., :J] - delta, b[..., J:]], -1)
        F = -(u_nom if H is None else u_nom @ H)  # H is symmetric
        good = (finite_in & A.isfinite().flatten(-2).all(-1) & b.isfinite().all(-1)
                & F.isfinite().all(-1))
        all_good = all_finite and bool(good.all())
        if not all_good:
            keep = good.unsqueeze(-1)
            A = torch.where(keep.unsqueeze(-1), A, torch.zeros_like(A))
            b = torch.where(keep, b, torch.ones_like(b))
            F = torch.where(keep, F, torch.zeros_like(F))
        u, qp = solve_qp(None if H is None else H.expand(B, q, q), F, A, b, return_info=True)
        # solve_qp's verdict is relative to |H⁻¹F| as well: at |u_nom| ~ 1e100 float64 cannot
        # tell the controls of a small box apart, and a row broken by 8 passes. The filter
        # asks each row to hold on the scale of the control it applies.
        with torch.no_grad():
            meets = _meets(A, b, u)
        solved = qp.feasible & good & meets.all(-1)
        relax = good & ~solved
        any_relax = bool(relax.any())
        if self.on_infeasible == "raise" and any_relax:
            flat = relax.nonzero().squeeze(-1).tolist()
            raise InfeasibleQPError(tuple(_unravel(k, tuple(batch)) for k in flat),
                                    tuple(float(qp.max_violation[k]) for k in flat))
        use_fb = ~good
        if self.on_infeasible == "relax" and any_relax and A.shape[-2] > J:
            # beyond 1e100 the least-violation weight ρ overflows the QP's float64 scaling
            tame = relax & (F.detach().abs().amax(-1) <= 1e100)
            if bool(tame.any()):
                u = torch.where(tame.unsqueeze(-1),
                                self._least_violation(H, F, A, b, tame, J), u)
            # a relaxed control must still meet the bounds; where float64 cannot, the fallback
            with torch.no_grad():
                bounded = _meets(A[..., J:, :], b[..., J:], u).all(-1)
            use_fb = use_fb | (relax & ~(tame & bounded))
        if self.on_infeasible == "fallback":
            use_fb = use_fb | relax
        if bool(use_fb.any()):
            u = torch.where(use_fb.unsqueeze(-1), self._fallback(x, u_nom, use_fb), u)
        relaxed = relax & ~use_fb
        with torch.no_grad():
            diff = (u - u_nom).abs().amax(-1)
            intervened = use_fb | ~(diff <= self.tol * (1 + u_nom.abs().amax(-1)))
        if self.fallback == "hold":
            self._held = u.detach().clone()
        if not all_finite:
            with torch.no_grad():  # a state that is not finite is outside every set
                seen = finite_in.view(B, 1)
                terms = replace(
                    terms, psi=torch.where(seen, terms.psi.detach(), math.nan),
                    lf=torch.where(seen, terms.lf.detach(), math.nan),
                    psi_all=torch.where(seen.unsqueeze(-1), terms.psi_all.detach(), math.nan))
        cert = _certificate(self.hocbf, terms, u, top, solved, None)
        info = FilterInfo(
            intervened=intervened.reshape(batch),
            margin=cert.margin.reshape(*batch, J),
            psi=terms.psi.detach().reshape(*batch, J),
            feasible=solved.reshape(batch),
            relaxed=relaxed.reshape(batch),
            fallback=use_fb.reshape(batch),
            certificate=_reshape_certificate(cert, batch),
        )
        return u.reshape(*batch, q), info


def _meets(A: Tensor, b: Tensor, u: Tensor) -> Tensor:
    """``(B, m)`` bool: ``A u <= b`` row by row, to ``tol (1 + |b_j| + |a_j| |u|)``.

    ``tol`` is 1e-7 in float64, 1e-4 otherwise. Traceable (the exported filter graph uses it).
    """
    tol = 1e-7 if u.dtype == torch.float64 else 1e-4
    au = (A * u.unsqueeze(-2)).sum(-1)
    scale = 1 + b.abs() + (A.abs() * u.abs().unsqueeze(-2)).sum(-1)
    return au - b <= tol * scale


def _reshape_certificate(cert: Certificate, batch: torch.Size) -> Certificate:
    J, M = cert.psi.shape[-2:]
    return Certificate(
        psi=cert.psi.reshape(*batch, J, M), margin=cert.margin.reshape(*batch, J),
        qp_feasible=cert.qp_feasible.reshape(batch), failed=cert.failed.reshape(batch),
        holds=cert.holds.reshape(batch), relative_degrees=cert.relative_degrees,
        names=cert.names, tol=cert.tol,
    )
