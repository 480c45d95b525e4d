"""A safety filter as one graph: :class:`SafetyFilterGraph` and :func:`export_filter`.

The graph maps a state ``x (B, n)`` and a nominal control ``u_nom (B, q)`` to the control of
:class:`abnet.cbf.SafetyFilter`, ``argmin ½ |u - u_nom|²_H`` subject to the filter's HOCBF rows
and control bounds, and its ``feasible (B,)`` flag, with nothing left in Python:

* the HOCBF rows are computed by the library itself (``HOCBF.terms`` and ``HOCBF.rows``,
  reverse-mode autodiff that ``torch.export`` records as plain tensor operations), as in
  :class:`~abnet.export.SafePolicyGraph`;
* the QP is :func:`abnet.qp.graph_qp`'s enumeration of active sets (its one-row closed form
  for a single row). Where the QP has no solution, the eager filter relaxes the HOCBF rows
  only and keeps the control bounds exact (the actuator limits are physical), while
  ``graph_qp`` relaxes every row; so the graph solves the filter's own least-violation problem
  ``min ½uᵀHu + Fᵀu + ρ(1ᵀs + ½|s|²)  s.t.  A_j u <= b_j + s_j, the bounds, s >= 0``
  (``ρ = 1e6 (1 + |H|_F + |F|)``) by the same enumeration over ``(u, s)``. Without bounds
  this is ``graph_qp``'s own least-violation problem.

The file is written, locked, checked and loaded by the machinery of :mod:`._export`.
"""

from __future__ import annotations

import copy
import math
import os
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ..cbf import SafetyFilter
from ..cbf._filter import _meets
from ..envs import Manipulator, Robot2D
from ..qp._explicit import HADAMARD_TOL
from ..qp._graph import _enumerate, _one_row
from ..qp._interior import RELAX_WEIGHT
from ._export import (
    FILTER_INPUT_NAMES,
    ExportInfo,
    _check_options,
    _solvable,
    _trace,
    _write_checked,
)

__all__ = ["SafetyFilterGraph", "export_filter"]

MODEL_NAME = "safety-filter"  # ExportInfo.model and the record's "model" of a filter file


def _refuse_unexportable(filt: SafetyFilter) -> None:
    """A ValueError for the settings a graph cannot reproduce (before any work)."""
    if not isinstance(filt, SafetyFilter):
        raise TypeError(f"filt must be an abnet.cbf.SafetyFilter, got {type(filt).__name__}")
    if filt.on_infeasible == "raise":
        raise ValueError("a SafetyFilter with on_infeasible='raise' cannot be exported: an "
                         "exported graph cannot raise; export one with on_infeasible='relax' "
                         "(least violation, feasible False) or 'fallback' (the fallback "
                         "control where the QP is infeasible)")
    if filt.fallback == "hold":
        raise ValueError("a SafetyFilter with fallback='hold' cannot be exported: it applies "
                         "the control of the previous call, a state the graph does not keep; "
                         "export one with fallback='zero' and hold the last control in the "
                         "control loop where feasible is False")
    if callable(filt.fallback):
        raise ValueError("a SafetyFilter with a callable fallback cannot be exported: its "
                         "Python code, called on the failing samples only, does not trace "
                         "into the graph; export one with fallback='zero' and apply your "
                         "fallback in the control loop where feasible is False")


class SafetyFilterGraph(nn.Module):
    """A :class:`~abnet.cbf.SafetyFilter` as a traceable module: ``forward(x, u_nom)``.

    Holds a copy of the filter's HOCBF and its constants (penalties, ``H``, control bounds,
    the margin δ) in ``dtype``. Equal to the eager filter ``filt(x, u_nom)`` (the control and
    ``info.feasible``), without data-dependent control flow. Exportable filters have
    ``on_infeasible="relax"`` or ``"fallback"`` and ``fallback="zero"``.

    Args:
        filt: the safety filter.
        dtype: dtype of the inputs, the constants and ``u`` (the QP computes in float64).

    Raises:
        ValueError: ``on_infeasible="raise"``, ``fallback="hold"`` or a callable fallback
            (named in the message with what to do instead), or another dtype.
    """

    def __init__(self, filt: SafetyFilter, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        _refuse_unexportable(filt)
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.hocbf = copy.deepcopy(filt.hocbf)  # its per-device caches stay the filter's own
        self.hocbf.trace = False  # the terms by autodiff, which torch.export records
        self.num_constraints = filt.hocbf.num_constraints
        self.relax = filt.on_infeasible == "relax"
        lo, hi = filt.hocbf.control_limits()
        H = filt.H
        constants = {
            # (names that no intermediate value of the graph takes: ONNX needs unique names)
            "penalty_top": filt._top.to(dtype),
            "penalty_lower": None if filt._lower is None else filt._lower.to(dtype),
            # SafetyFilter(margin=δ): the HOCBF rows with δ to spare (b_j - δ_j)
            "margin_delta": filt.margin.to(dtype) if bool(filt.margin.any()) else None,
            "cost_H": None if H is None else H.to(dtype),
            "cost_H_inv": None if H is None else torch.cholesky_inverse(torch.linalg.cholesky(H)),
            # the fallback control: zero clipped to the bounds, as the eager filter's "zero"
            "u_fallback": torch.zeros_like(lo).clamp(lo, hi).to(dtype),
        }
        for name, value in constants.items():
            # absent ones are plain None attributes: torch.export (2.13) pairs the buffers
            # with the graph's inputs by position, counting None buffers too
            if value is None:
                setattr(self, name, None)
            else:  # (own storage: torch.export.save warns at a view of the filter's tables)
                self.register_buffer(name, value.clone(memory_format=torch.contiguous_format))
        h = filt.H if filt.H is not None else torch.eye(lo.shape[0], dtype=torch.float64)
        self.h_norm = float(torch.linalg.matrix_norm(h))  # |H|_F of the relaxation weight
        self.eval()

    def forward(self, x: Tensor, u_nom: Tensor) -> tuple[Tensor, Tensor]:
        """The filtered control and its feasibility flag.

        A sample whose state or nominal control is not finite, or whose QP rows are not
        (an overflow) or are rows the eager filter's QP solver refuses (a ``b_j`` beyond the
        float64 range of its row's scale), gets the fallback control (zero clipped to the
        bounds) and ``feasible = False``; it is computed from zeros in its place (masks, no
        branch), so the other samples are unchanged. Where the QP is infeasible: the
        least-violation control (``on_infeasible="relax"``) or the fallback control
        (``"fallback"``), with ``feasible = False``.

        Args:
            x: ``(B, n)`` states.
            u_nom: ``(B, q)`` nominal controls.

        Returns:
            ``u (B, q)`` and ``feasible (B,)`` bool.
        """
        finite = torch.isfinite(x).all(-1) & torch.isfinite(u_nom).all(-1)
        x = torch.where(finite[:, None], x, torch.zeros_like(x))
        u_nom = torch.where(finite[:, None], u_nom, torch.zeros_like(u_nom))
        lower = self.penalty_lower
        if lower is not None:
            lower = lower.expand(x.shape[0], *lower.shape)
        A, b = self.hocbf.rows(self.hocbf.terms(x, lower), self.penalty_top)
        A = A.expand(x.shape[0], *A.shape[-2:])
        if self.margin_delta is not None:
            J = self.num_constraints
            b = torch.cat([b[:, :J] - self.margin_delta, b[:, J:]], -1)
        F = -(u_nom if self.cost_H is None else u_nom @ self.cost_H)  # H is symmetric
        # (rows that are not finite, or a b_j beyond the range of its row's scale, which
        # the eager filter's solve_qp refuses with an error)
        good = finite & _solvable(None, F, A, b)
        A = torch.where(good[:, None, None], A, torch.zeros_like(A))
        b = torch.where(good[:, None], b, torch.ones_like(b))
        F = torch.where(good[:, None], F, torch.zeros_like(F))
        u, found = self._qp(F, A, b)
        # the graph has no rescaling: a control that breaks a row it was meant to meet (the
        # bounds always; every row where the QP was found feasible) at extreme magnitudes is
        # refused rather than applied (the eager filter rescales and solves those)
        meets = _meets(A, b, u)
        J = self.num_constraints
        bounds_met = meets[:, J:].all(-1)
        usable = good & torch.isfinite(u).all(-1) & bounds_met
        ok = usable & found & meets[:, :J].all(-1)
        use_fallback = ~ok if not self.relax else ~usable
        u = torch.where(use_fallback[:, None], self.u_fallback.expand_as(u), u)
        return u, ok

    def _qp(self, F: Tensor, A: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
        """``u (B, q)`` in F's dtype and ``found (B,)``: the QP, or its least violation."""
        f64 = torch.float64
        F64, A64, b64 = F.to(f64), A.to(f64), b.to(f64)
        batch, rows, q = A64.shape
        H_inv = None if self.cost_H_inv is None else self.cost_H_inv.expand(batch, q, q)
        if rows == 1:  # one HOCBF row, no bounds: graph_qp's closed form (never relaxed)
            u, found = _one_row(H_inv, F64, A64[:, 0], b64[:, 0])
            return u.to(F.dtype), found
        u, found = _enumerate(H_inv, F64, A64, b64)
        u = torch.where(found[:, None], u, self._least_violation(H_inv, F64, A64, b64))
        return u.to(F.dtype), found

    def _least_violation(self, H_inv: Tensor | None, F: Tensor, A: Tensor,
                         b: Tensor) -> Tensor:
        """``(B, q)``: the least violation of the J HOCBF rows, the bound rows kept exact.

        ``min ½uᵀHu + Fᵀu + ρ(1ᵀs + ½|s|²)  s.t.  A_j u - s_j <= b_j, bounds, -s <= 0``, the
        eager filter's problem, divided by ``ρ`` (Hessian ``blockdiag(H/ρ, I)``) and solved
        by :func:`abnet.qp.graph_qp`'s enumeration over ``(u, s)``, as graph_qp's own
        least-violation problem.
        """
        f64, J = torch.float64, self.num_constraints
        batch, rows, q = A.shape
        rho = RELAX_WEIGHT * (1 + self.h_norm + F.square().sum(-1).sqrt())  # (B,)
        eye_q = torch.eye(q, dtype=f64, device=F.device).expand(batch, q, q)
        eye_j = torch.eye(J, dtype=f64, device=F.device).expand(batch, J, J)
        zeros_qj = F.new_zeros(batch, q, J)
        Hq_inv = eye_q if H_inv is None else H_inv
        Q_inv = torch.cat((torch.cat((Hq_inv * rho[:, None, None], zeros_qj), -1),
                           torch.cat((zeros_qj.mT, eye_j), -1)), -2)
        p = torch.cat((F / rho[:, None], F.new_ones(batch, J)), -1)
        G = torch.cat((torch.cat((A[:, :J], -eye_j), -1),  # A_j u - s_j <= b_j
                       torch.cat((A[:, J:], A.new_zeros(batch, rows - J, J)), -1),  # bounds
                       torch.cat((zeros_qj.mT, -eye_j), -1)), -2)  # -s <= 0
        h = torch.cat((b, b.new_zeros(batch, J)), -1)
        y, _ = _enumerate(Q_inv, p, G, h, HADAMARD_TOL[f64] / rho.square())
        return y[:, :q]


# ------------------------------------------------------------------------ the check inputs
def _uniform(gen: torch.Generator, count: int, low: float, high: float) -> Tensor:
    return low + (high - low) * torch.rand(count, generator=gen, dtype=torch.float64)


def _robot2d_states(env: Robot2D, count: int, gen: torch.Generator) -> Tensor:
    """Around each obstacle: approaching it, inside it, at its centre; and the workspace."""
    k = count // 4
    obstacle = torch.randint(len(env.obstacles), (3 * k,), generator=gen)
    table = torch.tensor(env.obstacles, dtype=torch.float64)[obstacle]
    c, r = table[:, :2], table[:, 2]
    phi = _uniform(gen, 3 * k, 0.0, 2 * math.pi)
    ring = torch.stack([phi.cos(), phi.sin()], -1)
    near = c[:k] + (r[:k] + _uniform(gen, k, 0.0, 4.0))[:, None] * ring[:k]
    depth = r[k:2 * k] * _uniform(gen, k, 0.0, 1.0).sqrt()
    inside = c[k:2 * k] + depth[:, None] * ring[k:2 * k]
    heading = torch.cat([phi[:k] + math.pi + _uniform(gen, k, -0.5, 0.5),  # towards the centre
                         _uniform(gen, 2 * k, -math.pi, math.pi)])
    speed = torch.cat([_uniform(gen, k, 1.0, 8.0), _uniform(gen, k, 0.0, 6.0),
                       _uniform(gen, k, 0.0, 2.0)])  # slow at the centre: infeasible QPs
    rest = count - 3 * k
    wide = torch.stack([_uniform(gen, rest, min(env.start[0], 0.0), env.goal_x + 6.0),
                        _uniform(gen, rest, env.y_ref - 15.0, env.y_ref + 15.0)], -1)
    pos = torch.cat([near, inside, c[2 * k:], wide])
    heading = torch.cat([heading, _uniform(gen, rest, -math.pi, math.pi)])
    speed = torch.cat([speed, _uniform(gen, rest, 0.0, 6.0)])
    return torch.cat([pos, heading[:, None], speed[:, None]], -1)


def _manipulator_states(env: Manipulator, count: int, gen: torch.Generator) -> Tensor:
    """End effector near and inside each obstacle (both elbows), starts, and any angles."""
    k = count // 4
    obstacle = torch.randint(len(env.obstacles), (2 * k,), generator=gen)
    table = torch.tensor(env.obstacles, dtype=torch.float64)[obstacle]
    c, r = table[:, :2], table[:, 2]
    phi = _uniform(gen, 2 * k, 0.0, 2 * math.pi)
    dist = torch.cat([r[:k] + _uniform(gen, k, 0.0, 3.0),
                      r[k:] * _uniform(gen, k, 0.0, 1.0).sqrt()])
    points = c + dist[:, None] * torch.stack([phi.cos(), phi.sin()], -1)
    half = k  # one elbow branch for each half (the IK projects unreachable points)
    angles = torch.cat([env.inverse_kinematics(points[:half], elbow=1),
                        env.inverse_kinematics(points[half:], elbow=-1)])
    starts = env.initial_state(k, generator=gen).to(torch.float64)[:, [0, 2]]
    rest = count - 3 * k
    wide = torch.stack([_uniform(gen, rest, -math.pi, 2 * math.pi),
                        _uniform(gen, rest, -math.pi, 2 * math.pi)], -1)
    theta = torch.cat([angles, starts, wide])
    omega = torch.stack([_uniform(gen, count, -3.0, 3.0), _uniform(gen, count, -3.0, 3.0)], -1)
    return torch.stack([theta[:, 0], omega[:, 0], theta[:, 1], omega[:, 1]], -1)


def _draw_controls(lo: Tensor, hi: Tensor, count: int, gen: torch.Generator) -> Tensor:
    """``(count, q)`` nominal controls around the control bounds ``lo``, ``hi`` ``(q,)``.

    Uniform over the bound box widened by a quarter of its width each side (some beyond the
    bounds); N(bound, 1) for a component bounded on one side only, N(0, 1) if unbounded.
    """
    z = torch.randn(count, lo.shape[0], generator=gen, dtype=torch.float64)
    t = torch.rand(count, lo.shape[0], generator=gen, dtype=torch.float64)
    both = lo.isfinite() & hi.isfinite()
    width = torch.where(both, hi - lo, 0.0)
    boxed = torch.where(both, lo, 0.0) - width / 4 + 1.5 * width * t
    centre = torch.where(lo.isfinite(), lo, torch.where(hi.isfinite(), hi, 0.0))
    return torch.where(both, boxed, centre + z)


def _check_inputs(filt: SafetyFilter, count: int, seed: int, states: Tensor | None,
                  controls: Tensor | None, env: Any) -> tuple[Tensor, Tensor]:
    """The states and nominal controls of the check, float64 on the CPU (see export_filter)."""
    n, q = filt.hocbf.system.state_dim, filt.hocbf.system.control_dim
    given = {}
    for name, value, dim in (("states", states, n), ("controls", controls, q)):
        if value is None:
            continue
        if not isinstance(value, Tensor) or not value.is_floating_point():
            got = value.dtype if isinstance(value, Tensor) else type(value).__name__
            raise TypeError(f"{name} must be a floating-point torch.Tensor of shape (N, {dim}), "
                            f"got {got}")
        if value.ndim != 2 or value.shape[1] != dim or value.shape[0] == 0:
            raise ValueError(f"{name} must have shape (N, {dim}) with N >= 1 for this filter, "
                             f"got {tuple(value.shape)}")
        given[name] = value.detach().to("cpu", torch.float64)
    if len(given) == 2 and given["states"].shape[0] != given["controls"].shape[0]:
        raise ValueError(f"states and controls must have the same number of rows, got "
                         f"{given['states'].shape[0]} and {given['controls'].shape[0]}")
    if given:
        count = next(iter(given.values())).shape[0]
    gen = torch.Generator().manual_seed(seed)
    if "states" in given:
        x = given["states"]
    elif env is None:
        x = torch.randn(count, n, generator=gen, dtype=torch.float64)  # the HOCBF's probe law
    else:
        draw = (_robot2d_states if isinstance(env, Robot2D) else
                _manipulator_states if isinstance(env, Manipulator) else None)
        if draw is None:
            raise ValueError(f"env must be an abnet.envs.Robot2D or Manipulator to draw check "
                             f"states around, got {type(env).__name__}; pass states= instead")
        if env.state_dim != n or env.control_dim != q:
            raise ValueError(f"env has state and control sizes ({env.state_dim}, "
                             f"{env.control_dim}) but the filter ({n}, {q})")
        x = draw(env, count, gen)
    if "controls" in given:
        return x, given["controls"]
    lo, hi = filt.hocbf.control_limits()
    return x, _draw_controls(lo, hi, count, gen)


# --------------------------------------------------------------------------------- export
def export_filter(
    filt: SafetyFilter,
    out: str | os.PathLike[str],
    *,
    format: str = "onnx",
    dtype: torch.dtype = torch.float64,
    check: int = 1000,
    seed: int = 0,
    states: Tensor | None = None,
    controls: Tensor | None = None,
    env: Any = None,
    device: str | torch.device | None = None,
) -> tuple[Path, ExportInfo]:
    """Write a :class:`~abnet.cbf.SafetyFilter` as one graph (``torch.export``, AOTI or ONNX).

    The graph (:class:`SafetyFilterGraph`) has inputs ``x (B, n)`` and ``u_nom (B, q)`` with a
    dynamic batch ``B`` and outputs ``u (B, q)`` and ``feasible (B,)``: the filter's control
    and ``info.feasible``. A sample whose state or nominal control is not finite gets the
    fallback control (zero clipped to the bounds) and ``feasible = False`` inside the graph;
    where the QP is infeasible, the least-violation control (``on_infeasible="relax"``) or
    the fallback (``"fallback"``), ``feasible = False`` either way. :func:`load_exported`
    runs the file as ``(x, u_nom) -> (u, feasible)``; its abnet record says it is a filter.

    After writing, the file is run at check states and nominal controls and compared with
    the eager ``filt(x, u_nom)`` (controls within ``1e-6`` in float64, ``1e-3`` in float32,
    and every feasibility flag equal). They are, in this order of precedence:

    * ``states`` ``(N, n)`` and ``controls`` ``(N, q)`` when given (either may be given
      alone; the other is drawn with N rows);
    * with ``env`` (a :class:`~abnet.envs.Robot2D` or :class:`~abnet.envs.Manipulator`),
      ``check`` states around its obstacles (approaching, inside, at the centre, for the
      manipulator both elbow branches) and over its workspace, what ``abnet export
      --filter robot2d`` uses;
    * otherwise ``check`` seeded standard-normal states (the law of the HOCBF's default
      probe states): pass ``states=`` from your system's operating region instead.

    Nominal controls are drawn uniformly over the control-bound box widened by a quarter
    of its width on each side (so the bounds act), around a one-sided bound with unit
    spread, and standard normal where unbounded. The writing (temporary file, lock,
    replacement only once checked) is :func:`export_policy`'s.

    Args:
        filt: the filter; ``on_infeasible="relax"`` or ``"fallback"`` and ``fallback="zero"``.
        out: the file to write: ``.onnx`` for ``onnx``, ``.pt2`` for ``pt2`` and ``aoti``.
        format: ``"onnx"``, ``"pt2"`` or ``"aoti"`` (see :func:`export_policy`).
        dtype: ``torch.float64`` or ``torch.float32``: dtype of the inputs, the constants and
            ``u`` (the QP computes in float64 either way).
        check: number of drawn check states (0: no check).
        seed: seeds the drawn check states and controls.
        states: ``(N, n)`` states to check at instead of drawn ones.
        controls: ``(N, q)`` nominal controls to check at instead of drawn ones.
        env: the library simulator the filter was built for, to draw check states around.
        device: where the program is traced and runs (see :func:`export_policy`).

    Returns:
        ``(path, info)``: the written file and an :class:`~abnet.export.ExportInfo` (its
        ``model`` is ``"safety-filter"``).

    Raises:
        TypeError: ``filt`` is not a SafetyFilter, or ``states`` / ``controls`` not tensors.
        ValueError: a filter that cannot be exported (``on_infeasible="raise"``,
            ``fallback="hold"`` or a callable fallback), check inputs of the wrong shape, a
            file that differs from the eager filter, and the errors of
            :func:`export_policy`'s writing (format, extension, lock, disk).
        ImportError, RuntimeError: as :func:`export_policy`.
    """
    _refuse_unexportable(filt)
    device = _check_options(format, out, check, device)
    if check > 0:  # the check inputs' errors before any work
        x_check, u_check = _check_inputs(filt, check, seed, states, controls, env)
    graph = SafetyFilterGraph(filt, dtype).to(device)
    n, q = filt.hocbf.system.state_dim, filt.hocbf.system.control_dim
    program = _trace(graph, (n, q), FILTER_INPUT_NAMES, dtype, device)

    def reference() -> tuple[tuple[Tensor, Tensor], Tensor, Tensor]:
        x, u_nom = x_check.to(device, dtype), u_check.to(device, dtype)
        with torch.no_grad():
            u, info = filt(x, u_nom)
        return (x, u_nom), u, info.feasible

    path = Path(out)
    checked, max_error, mismatches = _write_checked(
        program, path, format, dtype, "filter", MODEL_NAME, {"state_dim": n, "control_dim": q},
        reference if check > 0 else None, "filter differs from the eager SafetyFilter")
    info = ExportInfo(path=path, format=format, model=MODEL_NAME,
                      dtype=str(dtype).removeprefix("torch."), checked=checked,
                      max_error=max_error, flag_mismatches=mismatches)
    return path, info
