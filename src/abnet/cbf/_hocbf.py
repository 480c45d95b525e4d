"""High-order control barrier functions from f, g and b by automatic differentiation.

ψ_0 = b, ψ_i = ψ̇_{i-1} + p_i α_i(ψ_{i-1}) for i < m (eqs. 3 and 8), and the HOCBF constraint
L_f ψ_{m-1} + L_g ψ_{m-1} u + p_m α_m(ψ_{m-1}) >= 0 (eqs. 5 and 8). Below the relative degree
the control does not appear, so ψ̇_{i-1} = L_f ψ_{i-1} = ∇ψ_{i-1} · f. Every gradient is taken
by autodiff of the batched user functions, either in reverse mode (nested
``torch.autograd.grad(..., create_graph=True)`` of the row-summed ψ, one gradient per order; the
default, and the faster one on the paper's systems) or in forward mode (nested
``torch.func.jvp`` along f, and at the top order one jvp along the q + 1 directions f, g_1..g_q
stacked into an extra batch axis). Penalties p_i are constants with respect to x (the paper
omits their derivatives) but stay in the autograd graph, so the results are differentiable with
respect to both the penalties and x.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.func import jvp

from . import _trace
from ._class_k import ClassK, resolve_class_k
from ._system import ControlAffineSystem, SafetyConstraint, _default_probe, _label

__all__ = ["HOCBF", "HOCBFTerms", "detect_relative_degree"]

_Fn = Callable[[Tensor], Tensor]


def _shape(value: object) -> object:
    return tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__


def _top_for(top: object, num_constraints: int, name: str = "top") -> Tensor:
    """Normalise p_m to (..., J): the last dim is read per constraint iff it equals J."""
    if not isinstance(top, Tensor) or not top.is_floating_point():
        raise TypeError(
            f"{name} must be a floating-point tensor of shape (..., {num_constraints}) or (...), "
            f"received {type(top).__name__ if not isinstance(top, Tensor) else top.dtype}"
        )
    if top.ndim >= 1 and top.shape[-1] == num_constraints:
        return top
    return top.unsqueeze(-1)


@dataclass(frozen=True)
class HOCBFTerms:
    """Top-order HOCBF quantities of every constraint at a batch of states.

    The HOCBF constraint of constraint j (eq. 8) reads
    ``lf[..., j] + lg[..., j, :] @ u + p_m * alpha[..., j] >= 0``.

    Attributes:
        psi: ψ_{m_j-1}(x), shape (..., J).
        lf: L_f ψ_{m_j-1}(x), shape (..., J).
        lg: L_g ψ_{m_j-1}(x), shape (..., J, q).
        alpha: α_{m_j}(ψ_{m_j-1}(x)), shape (..., J).
        psi_all: ψ_0(x) = b(x), ψ_1(x), ..., ψ_{M-1}(x) of every constraint, shape (..., J, M)
            with M = max_j m_j; entries i >= m_j are NaN (constraint j has no such order).
            Forward invariance (Theorem 3.1) needs every defined entry >= 0 at the initial
            state. ``None`` when the terms were assembled by hand.
    """

    psi: Tensor
    lf: Tensor
    lg: Tensor
    alpha: Tensor
    psi_all: Tensor | None = None

    @property
    def num_constraints(self) -> int:
        """J."""
        return self.psi.shape[-1]

    def margin(self, u: Tensor, top: Tensor) -> Tensor:
        """HOCBF margin lf + lg·u + p_m α (>= 0 means the constraint of eq. 8 holds).

        Args:
            u: controls (..., q).
            top: p_m, (..., J) per constraint or (...) shared; read per constraint iff its last
                dim equals J (pass (..., J) explicitly when J == 1 or a batch dim could equal J).

        Returns:
            Margins of shape (broadcast(...), J).
        """
        q = self.lg.shape[-1]
        if not isinstance(u, Tensor) or u.ndim < 1 or u.shape[-1] != q:
            raise ValueError(f"u must be a tensor of shape (..., {q}), received {_shape(u)}")
        top = _top_for(top, self.num_constraints)
        lgu = (self.lg * u.unsqueeze(-2)).sum(-1)
        return self.lf + lgu + top * self.alpha


def _stack(fns: Sequence[_Fn]) -> _Fn:
    if len(fns) == 1:
        (fn,) = fns
        return lambda y: fn(y).unsqueeze(-1)
    return lambda y: torch.stack([fn(y) for fn in fns], dim=-1)


def _psi_fn(
    system: ControlAffineSystem,
    b: _Fn,
    level: int,
    penalties: Tensor | None,
    alphas: Sequence[ClassK],
) -> _Fn:
    """ψ_level as a function of y (..., n) -> ((..., Jg), (..., Jg, level + 1)) for forward mode.

    The function returns ψ_level and, as an auxiliary output that is not differentiated,
    ψ_0..ψ_level stacked on a last axis (eq. 8). ``penalties`` (..., Jg, level) holds
    p_1..p_level broadcastable against the output of ``b``; ``None`` means p_i α_i dropped,
    i.e. ψ_level = L_f^level b (used to detect relative degree).
    """

    def psi(y: Tensor) -> tuple[Tensor, Tensor]:
        val = b(y)
        return val, val.unsqueeze(-1)

    for i in range(level):

        def nxt(y: Tensor, prev: Callable = psi, i: int = i) -> tuple[Tensor, Tensor]:
            # ψ̇_i = L_f ψ_i below degree m
            val, dval, seen = jvp(prev, (y,), (system.f(y),), has_aux=True)
            out = dval if penalties is None else dval + penalties[..., i] * alphas[i](val)
            return out, torch.cat([seen.expand(*out.shape, i + 1), out.unsqueeze(-1)], -1)

        psi = nxt
    return psi


def _lie_forward(
    system: ControlAffineSystem,
    fns: Sequence[_Fn],
    x: Tensor,
    pen: Tensor | None,
    alphas: Sequence[ClassK],
    level: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """ψ_level, L_f ψ_level, L_g ψ_level, ψ_0..ψ_level by nested jvps.

    One batched jvp along f, g_1..g_q gives the top-order derivatives.
    """
    p = None if pen is None else pen.unsqueeze(-3)  # extra axis for the q + 1 directions
    psi = _psi_fn(system, _stack(fns), level, p, alphas)
    dirs = torch.cat([system.f(x).unsqueeze(-2), system.g(x).transpose(-1, -2)], dim=-2)
    # the primal must own its memory (forward AD refuses expanded views)
    xs = x.unsqueeze(-2).expand(dirs.shape).contiguous()
    val, der, seen = jvp(psi, (xs,), (dirs,), has_aux=True)
    seen = seen.expand(*val.shape, level + 1)[..., 0, :, :]
    return val[..., 0, :], der[..., 0, :], der[..., 1:, :].transpose(-1, -2), seen


def _grad(out: Tensor, wrt: Tensor, create_graph: bool) -> Tensor:
    """Per-row gradient of out (...) w.r.t. wrt (..., n): rows are independent, so sum first."""
    if not out.requires_grad:
        return torch.zeros_like(wrt)
    (grad,) = torch.autograd.grad(out.sum(), wrt, create_graph=create_graph, allow_unused=True)
    return torch.zeros_like(wrt) if grad is None else grad


def _lie_reverse(
    system: ControlAffineSystem,
    fns: Sequence[_Fn],
    x: Tensor,
    pen: Tensor | None,
    alphas: Sequence[ClassK],
    level: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """ψ_level, L_f ψ_level, L_g ψ_level, ψ_0..ψ_level by nested reverse-mode gradients.

    Every constraint gets its own copy of the (broadcast) state so that the gradient of the
    summed output is the per-row, per-constraint gradient ∇ψ.
    """
    n, jg = system.state_dim, len(fns)
    batch = x.shape[:-1] if pen is None else torch.broadcast_shapes(x.shape[:-1], pen.shape[:-2])
    need_graph = torch.is_grad_enabled() and (
        x.requires_grad or (pen is not None and pen.requires_grad)
    )
    if x.is_inference():  # made under inference_mode, used outside it: autograd needs a copy
        x = x.clone()
    if pen is not None and pen.is_inference():
        pen = pen.clone()
    with torch.enable_grad():
        if x.requires_grad and need_graph:
            xs = x.unsqueeze(-2).expand(*batch, jg, n)
        else:
            xs = x.detach().unsqueeze(-2).expand(*batch, jg, n).requires_grad_()
        fx = system.f(xs)
        if jg == 1:
            psi = fns[0](xs[..., 0, :]).unsqueeze(-1)
        else:
            psi = torch.stack([fn(xs[..., j, :]) for j, fn in enumerate(fns)], dim=-1)
        seen = [psi]
        for i in range(level):
            lf = (_grad(psi, xs, create_graph=True) * fx).sum(-1)  # ψ̇_i = L_f ψ_i below m
            psi = lf if pen is None else lf + pen[..., i] * alphas[i](psi)
            seen.append(psi)
        grad = _grad(psi, xs, create_graph=need_graph)
        lf = (grad * fx).sum(-1)
        lg = (grad.unsqueeze(-2) @ system.g(xs)).squeeze(-2)
    levels = torch.stack(torch.broadcast_tensors(*seen), dim=-1)
    if not need_graph:
        return psi.detach(), lf.detach(), lg.detach(), levels.detach()
    return psi, lf, lg, levels


_AUTODIFF = ("reverse", "forward")


def _lie(
    system: ControlAffineSystem,
    fns: Sequence[_Fn],
    x: Tensor,
    pen: Tensor | None,
    alphas: Sequence[ClassK],
    level: int,
    autodiff: str,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """ψ_level (..., Jg), L_f ψ_level (..., Jg), L_g ψ_level (..., Jg, q), ψ_0..ψ_level (eq. 8).

    The last output stacks ψ_0 = b, ..., ψ_level on a last axis, (..., Jg, level + 1).

    ``pen`` (..., Jg, level) holds p_1..p_level, or None for ψ_level = L_f^level b. Reverse mode
    is faster on CPU for the small systems of the paper; forward mode also runs under
    ``torch.inference_mode`` (where reverse mode cannot), so it is used there.
    """
    if autodiff == "forward" or torch.is_inference_mode_enabled():
        return _lie_forward(system, fns, x, pen, alphas, level)
    return _lie_reverse(system, fns, x, pen, alphas, level)


def _probe_states(system: ControlAffineSystem, probe: Tensor | None) -> Tensor:
    if probe is None:
        return _default_probe(system.state_dim)
    if (
        not isinstance(probe, Tensor)
        or not probe.is_floating_point()
        or probe.ndim != 2
        or probe.shape[-1] != system.state_dim
    ):
        raise ValueError(
            f"probe must be a floating-point tensor of shape (N, {system.state_dim}), "
            f"received {_shape(probe)}"
        )
    return probe.detach()


def _check_constraint_fn(fn: _Fn, x: Tensor, label: str) -> None:
    val = fn(x)
    if not isinstance(val, Tensor) or tuple(val.shape) != tuple(x.shape[:-1]):
        raise ValueError(
            f"{label}: fn must map x of shape {tuple(x.shape)} to {tuple(x.shape[:-1])}, "
            f"received {_shape(val)}"
        )


def _first_control_order(
    system: ControlAffineSystem, fn: _Fn, x: Tensor, max_order: int, autodiff: str = "reverse"
) -> int | None:
    """Smallest m <= max_order with L_g L_f^{m-1} b not ≈ 0 at some probe state, else None."""
    eps = torch.finfo(x.dtype).eps
    with torch.no_grad():
        for k in range(max_order):
            psi, lf, lg, _ = _lie(system, [fn], x, None, (), k, autodiff)
            ok = psi.isfinite().all(-1) & lf.isfinite().all(-1) & lg.isfinite().flatten(-2).all(-1)
            if not bool(ok.any()):
                raise ValueError(
                    f"L_f^{k} b or L_g L_f^{k} b is not finite at any of the {x.shape[0]} probe "
                    "states; pass probe= states inside the domain of f, g and b"
                )
            scale = 1.0 + float(psi[ok].abs().max()) + float(lf[ok].abs().max())
            if float(lg[ok].abs().max()) > 1e3 * eps * scale:
                return k + 1
    return None


def detect_relative_degree(
    system: ControlAffineSystem,
    fn: _Fn | SafetyConstraint,
    *,
    probe: Tensor | None = None,
    max_order: int = 6,
) -> int:
    """Detect the relative degree of b with respect to a system numerically (Def. 3).

    b is differentiated along f until L_g L_f^{m-1} b is not ≈ 0 (relative to the size of
    L_f^{m-1} b and its derivative along f, at 1e3 machine epsilons) at some probe state.

    Args:
        system: the control-affine system.
        fn: b, x (..., n) -> (...), or a :class:`SafetyConstraint`.
        probe: states (N, n) at which to test; default 32 seeded standard-normal float64 states.
        max_order: the highest order tried.

    Returns:
        The relative degree m, 1 <= m <= max_order.

    Raises:
        ValueError: if L_g L_f^k b ≈ 0 at all probe states for every k < max_order.
    """
    _check_max_order(max_order, "max_order")
    label = "b"
    if isinstance(fn, SafetyConstraint):
        label = _label(fn, 0).replace("constraint 0", "constraint")
        fn = fn.fn
    x = _probe_states(system, probe)
    _guarded(system.check, x)
    _guarded(_check_constraint_fn, fn, x, label)
    m = _guarded(_first_control_order, system, fn, x, max_order)
    if m is None:
        raise _not_found(label, max_order, x.shape[0])
    return m


def _check_max_order(value: object, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, received {value!r}")


def _not_found(label: str, max_order: int, count: int) -> ValueError:
    return ValueError(
        f"could not detect the relative degree of {label} up to order {max_order}: "
        f"L_g L_f^k b ≈ 0 at all {count} probe states for k < {max_order}; pass "
        "relative_degree= explicitly or probe= states where the control acts"
    )


def _too_low(
    system: ControlAffineSystem,
    fn: _Fn,
    x: Tensor,
    given: int,
    max_order: int,
    label: str,
    autodiff: str,
) -> ValueError:
    """The error for a declared degree below the true one, naming the detected degree."""
    true = _guarded(_first_control_order, system, fn, x, max(max_order, given + 1), autodiff)
    found = (
        f"the detected relative degree is {true}; pass relative_degree={true}"
        if true is not None
        else f"the control does not appear up to derivative {max(max_order, given + 1)}"
    )
    return ValueError(
        f"{label} was given relative_degree={given} but the control does not appear in "
        f"derivative {given} (L_g L_f^{given - 1} b ≈ 0 at all {x.shape[0]} probe states, so "
        f"its HOCBF row would be A = 0): {found}, or pass probe= states where the control acts"
    )


def _guarded(fn: Callable[..., object], *args: object) -> object:
    """Run a probe-state check; a failure inside user code is re-raised with the probe's form."""
    x = next(a for a in args if isinstance(a, Tensor))
    try:
        return fn(*args)
    except (RuntimeError, TypeError, IndexError) as err:
        raise ValueError(
            f"evaluating f, g or b at probe states of shape {tuple(x.shape)} and dtype {x.dtype} "
            f"failed ({type(err).__name__}: {err}); pass probe= states of the dtype and domain "
            "the functions expect"
        ) from err


class HOCBF:
    """HOCBF constraints (eq. 8) of a set of safety constraints, as QP rows A u <= b.

    Only f, g (the system) and b (each constraint) are written by the user; every Lie
    derivative is computed by autodiff (see ``autodiff``). The state-dependent terms are computed
    once per batch by :meth:`terms` (given the lower-order penalties p_1..p_{m-1}) and turned
    into rows by :meth:`rows` (given the top-order penalty p_m, e.g. one per head).

    Penalties must be nonnegative (the paper requires p_i >= 0; e.g. a softplus output); this
    is not checked on the hot path, so negative ones silently give a non-HOCBF constraint.

    Results keep an autograd graph (to x and the penalties) only when grad mode is on and x or
    a penalty requires grad; tensors captured inside f, g or b get no gradient otherwise.

    Args:
        system: the control-affine system (eq. 2).
        constraints: one or more :class:`SafetyConstraint`. Those without a relative degree get
            one detected at ``probe`` states (see :func:`detect_relative_degree`); those with
            one are checked there: the control must appear in derivative m (L_g ψ_{m-1} not
            ≈ 0 at some probe state) and not earlier, else a ValueError names the detected
            degree.
        class_k: α for all orders (``"linear"``: α(ψ) = ψ, ``"cubic"``: α(ψ) = ψ³, a
            :class:`ClassK` or an elementwise callable) or a sequence with one per order
            1..max_j m_j.
        u_min: lower control bound, float or (q,); rows ``-u <= -u_min`` (infinite entries
            dropped).
        u_max: upper control bound, float or (q,); rows ``u <= u_max`` (infinite entries
            dropped).
        probe: states (N, n) used to check f, g, b shapes and relative degrees; default 32
            seeded standard-normal float64 states.
        max_relative_degree: highest order tried by detection.
        autodiff: ``"reverse"`` (nested ``torch.autograd.grad`` with ``create_graph``; the
            faster one for the paper's systems) or ``"forward"`` (nested ``torch.func.jvp``).
            Under ``torch.inference_mode`` forward mode is always used.
        trace: evaluate :meth:`terms` of a single state (batch 1, CPU, no gradient wanted)
            through a graph of the same operations, autodiff included, traced at the first
            call of each shape (a few times faster; see ``abnet/cbf/_trace.py``). Only for
            f, g and b that are pure functions of x: no branch on tensor values, no
            randomness, no outside constants that change later.

    Example:
        >>> def f(x):  # double integrator, x = (position, velocity)
        ...     return torch.stack([x[..., 1], torch.zeros_like(x[..., 0])], -1)
        >>> def g(x):
        ...     return torch.tensor([[0.0], [1.0]], dtype=x.dtype).expand(*x.shape[:-1], 2, 1)
        >>> system = ControlAffineSystem(f, g, state_dim=2, control_dim=1)
        >>> wall = SafetyConstraint(lambda x: 1.0 - x[..., 0], name="wall")
        >>> hocbf = HOCBF(system, [wall], u_min=-1.0, u_max=1.0)
        >>> hocbf.relative_degrees
        (2,)
        >>> x = torch.tensor([[0.0, 0.5]])
        >>> terms = hocbf.terms(x, torch.tensor([[1.0]]))
        >>> A, b = hocbf.rows(terms, torch.tensor([[2.0]]))
        >>> A.squeeze(0).tolist(), b.squeeze(0).tolist()
        ([[1.0], [1.0], [-1.0]], [0.5, 1.0, 1.0])
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        constraints: SafetyConstraint | Sequence[SafetyConstraint],
        *,
        class_k: str | ClassK | _Fn | Sequence[str | ClassK | _Fn] = "linear",
        u_min: float | Tensor | Sequence[float] | None = None,
        u_max: float | Tensor | Sequence[float] | None = None,
        probe: Tensor | None = None,
        max_relative_degree: int = 6,
        autodiff: str = "reverse",
        trace: bool = False,
    ) -> None:
        if not isinstance(system, ControlAffineSystem):
            raise TypeError(
                f"system must be a ControlAffineSystem, received {type(system).__name__}"
            )
        if isinstance(constraints, SafetyConstraint):
            constraints = [constraints]
        constraints = tuple(constraints)
        if not constraints:
            raise ValueError("constraints must hold at least one SafetyConstraint, received 0")
        for j, con in enumerate(constraints):
            if not isinstance(con, SafetyConstraint):
                raise TypeError(
                    f"constraints[{j}] must be a SafetyConstraint, received {type(con).__name__}"
                )
        if autodiff not in _AUTODIFF:
            raise ValueError(f"autodiff must be one of {list(_AUTODIFF)}, received {autodiff!r}")
        _check_max_order(max_relative_degree, "max_relative_degree")
        self.autodiff = autodiff
        if not isinstance(trace, bool):
            raise TypeError(f"trace must be a bool, received {type(trace).__name__}")
        self.trace = trace
        x = _probe_states(system, probe)
        _guarded(system.check, x)
        degrees = []
        for j, con in enumerate(constraints):
            label = _label(con, j)
            _guarded(_check_constraint_fn, con.fn, x, label)
            given = con.relative_degree
            top = max_relative_degree if given is None else given
            found = _guarded(_first_control_order, system, con.fn, x, top, autodiff)
            if given is None and found is None:
                raise _not_found(label, max_relative_degree, x.shape[0])
            if given is not None and found is not None and found < given:
                raise ValueError(
                    f"{label} was given relative_degree={given} but the control already "
                    f"appears in derivative {found} (L_g L_f^{found - 1} b != 0 at probe states)"
                )
            if given is not None and found is None:
                # L_g psi_{m-1} ≡ 0: the top-order row would be A = 0 and filter nothing.
                raise _too_low(system, con.fn, x, given, max_relative_degree, label, autodiff)
            degrees.append(given if given is not None else found)
        self.system = system
        self.constraints = constraints
        self.relative_degrees: tuple[int, ...] = tuple(degrees)
        self.class_k: tuple[ClassK, ...] = resolve_class_k(class_k, max(degrees))
        self._groups = self._group_by_degree()
        self._bounds64 = self._bound_rows(u_min, u_max)
        self._cache: dict[tuple[object, torch.device], object] = {}  # per-device constants
        self._traced: dict[tuple[object, ...], object] = {}  # trace=True: graph per shape

    def __getstate__(self) -> dict[str, object]:
        """The state for pickling and ``copy.deepcopy``, without the traced graphs."""
        return {**self.__dict__, "_traced": {}}

    # ----------------------------------------------------------------------------- properties
    @property
    def num_constraints(self) -> int:
        """J, the number of safety constraints."""
        return len(self.constraints)

    @property
    def num_lower(self) -> int:
        """M_low = max_j m_j - 1, the number of lower-order penalties p_1..p_{M_low}."""
        return max(self.relative_degrees) - 1

    @property
    def num_rows(self) -> int:
        """Rows of A: J HOCBF rows plus one per finite control bound entry."""
        return self.num_constraints + self._bounds64[0].shape[0]

    def control_limits(self) -> tuple[Tensor, Tensor]:
        """``(u_min, u_max)``, each ``(q,)`` float64 on the CPU (``-inf``/``inf``: unbounded)."""
        a, b = self._bounds64
        q = self.system.control_dim
        lo = torch.full((q,), -torch.inf, dtype=torch.float64)
        hi = torch.full((q,), torch.inf, dtype=torch.float64)
        for row, bound in zip(a, b, strict=True):
            k = int(row.abs().argmax())
            if float(row[k]) > 0:
                hi[k] = bound
            else:
                lo[k] = -bound
        return lo, hi

    def __repr__(self) -> str:
        names = [c.name or f"b{j}" for j, c in enumerate(self.constraints)]
        return (
            f"HOCBF(constraints={names}, relative_degrees={self.relative_degrees}, "
            f"class_k={[k.name for k in self.class_k]}, rows={self.num_rows})"
        )

    # ---------------------------------------------------------------------------- set-up
    def _group_by_degree(self) -> tuple[tuple[int, tuple[int, ...], tuple[_Fn, ...]], ...]:
        # constraints of equal degree share one autodiff pass
        groups: dict[int, list[int]] = {}
        for j, m in enumerate(self.relative_degrees):
            groups.setdefault(m, []).append(j)
        return tuple(
            (m, tuple(idx), tuple(self.constraints[j].fn for j in idx))
            for m, idx in sorted(groups.items())
        )

    def _bound_rows(self, u_min: object, u_max: object) -> tuple[Tensor, Tensor]:
        q = self.system.control_dim
        eye = torch.eye(q, dtype=torch.float64, device="cpu")  # moved per device by _bounds
        a_rows = [torch.zeros(0, q, dtype=torch.float64, device="cpu")]
        b_rows = [torch.zeros(0, dtype=torch.float64, device="cpu")]
        vals = {}
        for name, val in (("u_max", u_max), ("u_min", u_min)):
            if val is None:
                continue
            try:
                t = torch.as_tensor(val, dtype=torch.float64, device="cpu").detach()
            except (TypeError, ValueError, RuntimeError) as err:
                raise TypeError(f"{name} must be a float or a ({q},) tensor: {err}") from err
            if t.ndim == 0:
                t = t.expand(q)
            if tuple(t.shape) != (q,):
                raise ValueError(f"{name} must be a float or of shape ({q},), received {_shape(t)}")
            if bool(t.isnan().any()):
                raise ValueError(f"{name} must not contain NaN, received {t.tolist()}")
            vals[name] = t
        if "u_min" in vals and "u_max" in vals and bool((vals["u_min"] > vals["u_max"]).any()):
            raise ValueError(
                f"u_min must be <= u_max, received u_min={vals['u_min'].tolist()}, "
                f"u_max={vals['u_max'].tolist()}"
            )
        for name, sign in (("u_max", 1.0), ("u_min", -1.0)):
            if name in vals:
                keep = vals[name].isfinite()
                a_rows.append(sign * eye[keep])
                b_rows.append(sign * vals[name][keep])
        return torch.cat(a_rows), torch.cat(b_rows)

    def _bounds(self, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
        key = (dtype, device)
        if key not in self._cache:
            a, b = self._bounds64
            with torch.inference_mode(False):  # cached tensors must also serve autograd later
                self._cache[key] = (a.to(device, dtype), b.to(device, dtype))
        return self._cache[key]

    # ----------------------------------------------------------------------- input checks
    def _check_x(self, x: object) -> Tensor:
        n = self.system.state_dim
        if not isinstance(x, Tensor) or not x.is_floating_point():
            raise TypeError(
                f"x must be a floating-point tensor of shape (..., {n}), received "
                f"{type(x).__name__ if not isinstance(x, Tensor) else x.dtype}"
            )
        if x.ndim < 1 or x.shape[-1] != n:
            raise ValueError(f"x must have shape (..., {n}) (state_dim), received {_shape(x)}")
        return x

    def _check_penalties(
        self, x: Tensor, p: object, count: int, name: str, shared_ok: bool = True
    ) -> Tensor:
        """Return p as (..., J, count) in the common dtype of x and p (maybe a broadcast view)."""
        J = self.num_constraints
        if not isinstance(p, Tensor) or not p.is_floating_point():
            raise TypeError(
                f"{name} must be a floating-point tensor of shape (..., {J}, {count}) or "
                f"(..., {count}), received "
                f"{type(p).__name__ if not isinstance(p, Tensor) else p.dtype}"
            )
        if p.device != x.device:
            raise ValueError(f"{name} is on {p.device} but x is on {x.device}")
        if p.ndim >= 2 and tuple(p.shape[-2:]) == (J, count):
            batch = p.shape[:-2]
        elif p.ndim >= 1 and p.shape[-1] == count:
            batch = p.shape[:-1]
            p = p.unsqueeze(-2).expand(*batch, J, count)
        else:
            raise ValueError(
                f"{name} must have shape (..., {J}, {count}) (constraints, penalties) or "
                f"(..., {count}) shared by all constraints, with relative degrees "
                f"{self.relative_degrees}; received {_shape(p)}"
            )
        try:
            torch.broadcast_shapes(batch, x.shape[:-1])
        except RuntimeError as err:
            raise ValueError(
                f"leading dims of {name} {tuple(batch)} do not broadcast with those of x "
                f"{tuple(x.shape[:-1])}"
            ) from err
        dtype = torch.promote_types(x.dtype, p.dtype)
        return p.to(dtype)

    # --------------------------------------------------------------------------- compute
    def terms(self, x: Tensor, lower: Tensor | None = None) -> HOCBFTerms:
        """Top-order HOCBF terms at states x given the lower-order penalties (eq. 8).

        Args:
            x: states (..., n).
            lower: p_1..p_{M_low}, (..., J, M_low) per constraint or (..., M_low) shared by all
                constraints (read per constraint iff the last two dims equal (J, M_low));
                ``None`` when every relative degree is 1. Constraint j uses the first m_j - 1
                entries. Leading dims broadcast with those of x. Must be nonnegative.

        Returns:
            :class:`HOCBFTerms` with leading dims broadcast(x, lower) in the promoted dtype.
        """
        x = self._check_x(x)
        m_low = self.num_lower
        if lower is None:
            if m_low > 0:
                raise ValueError(
                    f"lower must hold {m_low} lower-order penalties per constraint (relative "
                    f"degrees {self.relative_degrees}), received None"
                )
            pen = None
        else:
            pen = self._check_penalties(x, lower, m_low, "lower")
            x = x.to(pen.dtype)
        return self._terms(x, pen)

    def _terms(self, x: Tensor, pen: Tensor | None) -> HOCBFTerms:
        """terms() on checked inputs; pen (..., J, M_low) or None."""
        if self.trace and _trace.usable(x, pen):
            key = ("trace", x.shape, x.dtype, x.stride(),
                   None if pen is None else (pen.shape, pen.dtype, pen.stride()))
            if key not in self._traced:
                self._traced[key] = _trace.trace(self._terms_tuple, x, pen)
            traced = self._traced[key]
            if traced is not None:
                return HOCBFTerms(*(traced(x) if pen is None else traced(x, pen)))
        return self._terms_eager(x, pen)

    def _terms_tuple(self, x: Tensor, pen: Tensor | None) -> tuple[Tensor, ...]:
        terms = self._terms_eager(x, pen)
        return terms.psi, terms.lf, terms.lg, terms.alpha, terms.psi_all

    def _terms_eager(self, x: Tensor, pen: Tensor | None) -> HOCBFTerms:
        """:meth:`_terms` by eager autodiff."""
        outs = []
        m_top, nan = self.num_lower + 1, float("nan")
        for m, idx, fns in self._groups:
            p = None
            if m > 1:
                p = pen[..., list(idx), :] if len(idx) < self.num_constraints else pen
                p = p[..., : m - 1]
            psi, lf, lg, seen = _lie(self.system, fns, x, p, self.class_k, m - 1, self.autodiff)
            if m < m_top:  # orders this group does not have
                seen = torch.cat([seen, seen.new_full((*seen.shape[:-1], m_top - m), nan)], -1)
            outs.append((psi, lf, lg, self.class_k[m - 1](psi), seen))  # α_m(ψ_{m-1})
        if len(outs) == 1:
            return HOCBFTerms(*outs[0])
        batch = torch.broadcast_shapes(*(o[0].shape[:-1] for o in outs))
        key = ("order", x.device)
        if key not in self._cache:
            order = [j for _, idx, _ in self._groups for j in idx]
            inv = sorted(range(len(order)), key=order.__getitem__)
            with torch.inference_mode(False):
                self._cache[key] = torch.tensor(inv, device=x.device)
        inv = self._cache[key]

        def merge(k: int, tail: tuple[int, ...]) -> Tensor:
            parts = [o[k].expand(*batch, o[k].shape[-1 - len(tail)], *tail) for o in outs]
            return torch.cat(parts, dim=-1 - len(tail)).index_select(-1 - len(tail), inv)

        q = self.system.control_dim
        return HOCBFTerms(
            merge(0, ()), merge(1, ()), merge(2, (q,)), merge(3, ()), merge(4, (m_top,))
        )

    def rows(self, terms: HOCBFTerms, top: Tensor) -> tuple[Tensor, Tensor]:
        """QP rows A u <= b of the HOCBF constraints and control bounds (solve_qp convention).

        HOCBF row j: -L_g ψ u <= L_f ψ + p_m α_m(ψ_{m_j-1}); then u <= u_max; then -u <= -u_min.

        Args:
            terms: output of :meth:`terms`, leading dims (...).
            top: p_m, (..., J) per constraint or (...) shared; read per constraint iff the last
                dim equals J (pass (..., J) explicitly when J == 1 or a batch dim could equal J).
                Leading dims broadcast with those of ``terms`` (e.g. (h, B, J) heads with
                terms of a (B,) batch). Must be nonnegative.

        Returns:
            A of shape (..., J + rows_bounds, q) with the leading dims of ``terms`` (broadcast
            against b's by the solver) and b of shape (broadcast(...), J + rows_bounds).
        """
        if not isinstance(terms, HOCBFTerms):
            raise TypeError(f"terms must be HOCBFTerms, received {type(terms).__name__}")
        J = self.num_constraints
        if terms.num_constraints != J:
            raise ValueError(
                f"terms hold {terms.num_constraints} constraints but this HOCBF has {J}"
            )
        top = _top_for(top, J)
        if top.device != terms.lf.device:
            raise ValueError(f"top is on {top.device} but terms are on {terms.lf.device}")
        try:
            batch = torch.broadcast_shapes(top.shape[:-1], terms.lf.shape[:-1])
        except RuntimeError as err:
            raise ValueError(
                f"leading dims of top {tuple(top.shape[:-1])} do not broadcast with those of "
                f"terms {tuple(terms.lf.shape[:-1])}"
            ) from err
        dtype = torch.promote_types(terms.lf.dtype, top.dtype)
        a = -terms.lg.to(dtype)
        b = terms.lf.to(dtype) + top.to(dtype) * terms.alpha.to(dtype)
        a_bnd, b_bnd = self._bounds(dtype, b.device)
        if a_bnd.shape[0] == 0:
            return a, b
        a = torch.cat([a, a_bnd.expand(*a.shape[:-2], *a_bnd.shape)], dim=-2)
        b = torch.cat([b.expand(*batch, J), b_bnd.expand(*batch, b_bnd.shape[0])], dim=-1)
        return a, b

    def __call__(self, x: Tensor, penalties: Tensor) -> tuple[Tensor, Tensor]:
        """Rows A u <= b from all penalties at once: ``rows(terms(x, lower), top)``.

        Args:
            x: states (..., n).
            penalties: p_1..p_M with M = max_j m_j, (..., J, M) per constraint or (..., M)
                shared (read per constraint iff the last two dims equal (J, M)). Constraint j
                uses p_1..p_{m_j - 1} as lower penalties and entry m_j - 1 as p_{m_j}.

        Returns:
            (A, b) as in :meth:`rows`.
        """
        x = self._check_x(x)
        M = self.num_lower + 1
        pen = self._check_penalties(x, penalties, M, "penalties")
        x = x.to(pen.dtype)
        key = ("top", x.device)
        if key not in self._cache:
            with torch.inference_mode(False):
                self._cache[key] = torch.tensor(self.relative_degrees, device=x.device) - 1
        top_idx = self._cache[key]  # constraint j takes p_{m_j} from entry m_j - 1
        J = self.num_constraints
        top = pen.gather(-1, top_idx.view(J, 1).expand(*pen.shape[:-1], 1)).squeeze(-1)
        terms = self._terms(x, pen[..., : M - 1] if M > 1 else None)
        return self.rows(terms, top)
