"""The pointwise safety certificate of a control: every condition Theorems 3.1 and 3.2 use.

An HOCBF of relative degree m keeps b >= 0 (forward invariance of C_1 ∩ ... ∩ C_m, with
C_{i+1} = {ψ_i >= 0}) when (i) the initial state lies in every set, ψ_0 = b, ψ_1, ..., ψ_{m-1}
>= 0, and (ii) the control satisfies the top-order condition
``L_f ψ_{m-1} + L_g ψ_{m-1} u + p_m α_m(ψ_{m-1}) >= 0`` at every time (eq. 8). A margin
``>= 0`` alone is condition (ii) at one state: from a state with ψ_1 < 0 (near the obstacle
and fast towards it) b can still become negative although every margin is ``>= 0``.
:func:`certify` checks both at the given states and says which one failed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ._hocbf import _top_for

__all__ = ["CERTIFY_TOL", "FAILURES", "Certificate", "certify"]

# Names of the conditions, in the order they are checked; Certificate.failed indexes this.
FAILURES = ("none", "b", "psi", "qp", "margin")
# Default tolerance per dtype: ψ_i >= -tol and margin >= -tol (1 + |L_f ψ| + Σ|L_g ψ_k u_k|
# + |p_m α|), the same size as the QP solver's relative feasibility tolerance.
CERTIFY_TOL = {torch.float16: 1e-2, torch.bfloat16: 1e-2, torch.float32: 1e-4,
               torch.float64: 1e-7}


@dataclass(frozen=True)
class Certificate:
    """Which of the HOCBF safety conditions hold for controls ``u`` at states ``x``.

    A sample *holds* iff, for every constraint j, ``ψ_{j,i}(x) >= -tol`` for all orders
    ``i < m_j`` (the state is inside the safe set and every intermediate set), the QP that
    produced ``u`` was feasible (when known) and the top-order margin is ``>= -tol * scale``.
    What this does and does not guarantee is stated in the safety contract (docs/safety.md).

    Attributes:
        psi: ``(..., J, M)`` ψ_0 = b, ψ_1, ..., ψ_{M-1} at ``x`` with ``M = max_j m_j``;
            NaN where ``i >= m_j`` (constraint j has no such order).
        margin: ``(..., J)`` ``L_f ψ_{m_j-1} + L_g ψ_{m_j-1} u + p_m α_m(ψ_{m_j-1})``.
        qp_feasible: ``(...)`` bool, the QPs behind ``u`` were reported feasible (all True
            where no feasibility was given).
        failed: ``(...)`` long, index into :data:`FAILURES` of the first condition that
            fails in the order ``"b"`` (some ``b_j < 0``: outside the safe set), ``"psi"``
            (some ``ψ_{j,i} < 0``, ``1 <= i < m_j``: outside an intermediate set, so the
            HOCBF does not keep ``b >= 0``), ``"qp"`` (a QP was infeasible), ``"margin"``
            (the control violates eq. 8); 0 (``"none"``) where all hold. NaN values fail.
        holds: ``(...)`` bool, ``failed == 0``.
        relative_degrees: ``(m_1, ..., m_J)``.
        names: the constraints' names (``"b<j>"`` for unnamed ones).
        tol: the tolerance used.
    """

    psi: Tensor
    margin: Tensor
    qp_feasible: Tensor
    failed: Tensor
    holds: Tensor
    relative_degrees: tuple[int, ...]
    names: tuple[str, ...]
    tol: float

    def explain(self, *index: int) -> str:
        """A one-line account of sample ``index`` (leading indices; none for an unbatched one).

        Example: ``"fails (psi): constraint 0 ('obstacle0') has psi_1 = -267 < 0 ..."``.
        """
        if len(index) != self.holds.dim():
            raise ValueError(
                f"index must have {self.holds.dim()} entries (the leading dims "
                f"{tuple(self.holds.shape)}), received {index}"
            )
        code = int(self.failed[index])
        if code == 0:
            return "holds: the state is inside every set psi_i >= 0 and the margins are >= 0"
        what = FAILURES[code]
        if what == "qp":
            return "fails (qp): a QP behind this control was infeasible"
        if what == "margin":
            margin = self.margin[index]
            j = int(margin.nan_to_num(nan=-torch.inf).argmin())
            return (
                f"fails (margin): constraint {j} ({self.names[j]!r}) has HOCBF margin "
                f"{float(margin[j]):.4g} < 0"
            )
        psi = self.psi[index]
        orders = range(1) if what == "b" else range(1, psi.shape[-1])
        for i in orders:
            for j, m in enumerate(self.relative_degrees):
                val = float(psi[j, i])
                if i < m and not val >= -self.tol:
                    where = ("outside the safe set" if i == 0 else
                             f"outside the set psi_{i} >= 0: b can become negative although "
                             "every margin is >= 0")
                    return (
                        f"fails ({what}): constraint {j} ({self.names[j]!r}) has psi_{i} = "
                        f"{val:.4g} < 0, {where}"
                    )
        raise AssertionError("unreachable: a failed psi condition has a negative entry")


def _names(hocbf: Any, count: int) -> tuple[str, ...]:
    cons = tuple(getattr(hocbf, "constraints", ()))
    if len(cons) != count:
        return tuple(f"b{j}" for j in range(count))
    return tuple(getattr(c, "name", "") or f"b{j}" for j, c in enumerate(cons))


def _certificate(
    hocbf: Any,
    terms: Any,
    u: Tensor,
    top: Tensor,
    qp_feasible: Tensor | None,
    tol: float | None,
) -> Certificate:
    """The certificate from already computed HOCBF terms (no autograd graph is kept)."""
    if terms.psi_all is None:
        raise ValueError(
            "hocbf.terms returned no psi_all (psi per order), so the state conditions cannot "
            "be checked; pass an abnet.cbf.HOCBF"
        )
    with torch.no_grad():
        margin = terms.margin(u, top).detach()  # checks u and top
        batch = margin.shape[:-1]
        J, M = terms.psi_all.shape[-2:]
        psi = terms.psi_all.detach().expand(*batch, J, M)
        if tol is None:
            tol = CERTIFY_TOL.get(margin.dtype, 1e-4)
        elif isinstance(tol, bool) or not (isinstance(tol, (int, float)) and tol >= 0):
            raise ValueError(f"tol must be a nonnegative number, received {tol!r}")
        tol = float(tol)
        if qp_feasible is None:
            feasible = torch.ones(batch, dtype=torch.bool, device=margin.device)
        else:
            if not isinstance(qp_feasible, Tensor) or qp_feasible.dtype != torch.bool:
                got = qp_feasible.dtype if isinstance(qp_feasible, Tensor) else type(
                    qp_feasible).__name__
                raise TypeError(
                    f"qp_feasible must be a bool tensor of shape {tuple(batch)}, received {got}"
                )
            try:
                feasible = qp_feasible.to(margin.device).expand(batch)
            except RuntimeError as err:
                raise ValueError(
                    f"qp_feasible of shape {tuple(qp_feasible.shape)} does not broadcast to "
                    f"the certificate's {tuple(batch)}"
                ) from err
        degrees = tuple(int(m) for m in hocbf.relative_degrees)
        order = torch.arange(M, device=psi.device)
        defined = order < torch.tensor(degrees, device=psi.device).unsqueeze(-1)  # (J, M)
        psi_ok = (psi >= -tol) | ~defined  # NaN compares False: a NaN state fails
        lgu = (terms.lg.detach() * u.detach().unsqueeze(-2)).abs().sum(-1)
        top_alpha = (_top_for(top, J).detach() * terms.alpha.detach()).abs()
        scale = 1 + terms.lf.detach().abs() + lgu + top_alpha
        margin_ok = (margin >= -tol * scale).all(-1)
        checks = (psi_ok[..., 0].all(-1), psi_ok[..., 1:].flatten(-2).all(-1), feasible,
                  margin_ok)
        failed = torch.zeros(batch, dtype=torch.long, device=margin.device)
        for code in range(len(checks), 0, -1):  # the first failing condition wins
            failed = torch.where(checks[code - 1], failed, torch.full_like(failed, code))
    return Certificate(
        psi=psi, margin=margin, qp_feasible=feasible, failed=failed, holds=failed == 0,
        relative_degrees=degrees, names=_names(hocbf, J), tol=tol,
    )


def certify(
    hocbf: Any,
    x: Tensor,
    u: Tensor,
    lower: Tensor | None,
    top: Tensor,
    *,
    qp_feasible: Tensor | None = None,
    tol: float | None = None,
) -> Certificate:
    """Check the HOCBF safety conditions of controls ``u`` at states ``x`` (eq. 8, Thm. 3.1).

    Returns ψ_0 = b, ..., ψ_{m_j-1} of every constraint (the state must be in every set
    ``ψ_i >= 0``), the top-order margin ``L_f ψ_{m-1} + L_g ψ_{m-1} u + p_m α_m(ψ_{m-1})``
    (must be ``>= 0``) and, when given, the feasibility of the QPs behind ``u``.

    For one head pass that head's ``u_k`` and ``p_{m,k}``. For the fused control of an ABNet
    pass ``top = info.fused_top`` (``sum_k w_k p_{m,k}``): the proof of Theorem 3.1 shows the
    fused control satisfies the HOCBF constraint with that class-K coefficient, so its margin
    is ``sum_k w_k margin_k >= 0`` whenever every head's QP was feasible. ABNet's forward pass
    computes the same certificate (``info.certificate``) at no extra autodiff cost.

    This is a check at the given states: forward invariance needs the margin ``>= 0`` at
    every time along the trajectory, in continuous time, with the penalties stated; see the
    safety contract (docs/safety.md) for the sampled-data gap and varying penalties.

    Args:
        hocbf: the ``abnet.cbf.HOCBF`` the model was built on.
        x: ``(B, n)`` states.
        u: ``(B, q)`` controls (or ``(h, B, q)``, one per head).
        lower: ``(B, J, M_low)`` lower-order penalties (``info.lower``), or ``None`` when all
            relative degrees are 1.
        top: ``(B, J)`` top-order penalties (or ``(h, B, J)`` per head).
        qp_feasible: ``(B,)`` (or ``(h, B)``) bool, e.g. ``info.qp.feasible.all(0)``;
            ``None``: not checked.
        tol: tolerance: ``ψ_i >= -tol`` and ``margin >= -tol (1 + |L_f ψ| + Σ_k |L_g ψ_k u_k|
            + |p_m α|)``; default :data:`CERTIFY_TOL` of the dtype (1e-7 float64, 1e-4
            float32).

    Returns:
        A :class:`Certificate` with leading dims ``(B,)`` (``(h, B)`` for per-head inputs).

    Example:
        >>> u, info = model(x, z, return_info=True)  # doctest: +SKIP
        >>> cert = certify(model.hocbf, x, u, info.lower, info.fused_top)  # doctest: +SKIP
        >>> bool(cert.holds.all()), cert.explain(0)  # doctest: +SKIP
    """
    terms = hocbf.terms(x, lower)
    return _certificate(hocbf, terms, u, top, qp_feasible, tol)
