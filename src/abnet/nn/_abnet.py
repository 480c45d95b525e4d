"""Multi-head BarrierNet (ABNet, paper Sec. 3) and the single-head BarrierNet.

Equation numbers follow the published paper (system eq. 2, head QP eq. 7, its HOCBF constraints
and cross connection eq. 8, fusion eq. 9, loss-based weights eq. 10).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ..cbf import _trace
from ..cbf._certify import Certificate, _certificate
from ..qp import QPInfo, solve_qp
from ..qp._check import METHODS as QP_METHODS
from ..qp._check import ON_INFEASIBLE as QP_ON_INFEASIBLE
from ._stacked import StackedMLP

__all__ = ["ABNet", "ABNetInfo", "BarrierNet"]

_LOWER_CHOICES = ("shared", "per_head")
_PENALTY_CHOICES = ("sigmoid", "softplus")


@dataclass(frozen=True)
class ABNetInfo:
    """What one ABNet forward pass computed, besides the fused control.

    Attributes:
        u_heads: ``(h, B, q)`` each head's QP solution ``u_k`` (eq. 7).
        u_ref: ``(h, B, q)`` each head's reference control ``-H_k^{-1} F_k``: the network
            output before the QP, or the ``reference`` passed to :meth:`ABNet.forward`.
        top: ``(h, B, J)`` top-order penalties ``p_{m,k}`` per head and constraint (eq. 8).
        lower: lower-order penalties ``p_1..p_{m-1}`` (eq. 8, the cross connection):
            ``(B, J, M_low)`` when shared by the heads, ``(h, B, J, M_low)`` for
            ``lower="per_head"``, ``None`` when every constraint has relative degree 1.
        weights: ``(h,)`` fusion weights ``w = softmax(theta)`` (eq. 9).
        H: ``(h, B, q, q)`` learned QP cost matrices, or ``None`` for ``H = I``.
        qp: the ``QPInfo`` of the single batched solve, leading shape ``(h, B)``.
        certified: ``True`` iff the heads share one lower-order branch (so every
            ``psi_{j, i}`` is the same for all heads, as Theorem 3.1 needs) and
            ``certificate.holds`` for every sample: each state is inside the safe set and
            every intermediate set (all ``psi_{j, i} >= 0``), every head's QP was reported
            feasible and the fused control's margin is ``>= 0``. It is a check at the
            batch's states, not a guarantee along a trajectory (docs/safety.md).
        certificate: the :class:`Certificate` ``(B,)`` of the fused control (what
            ``certify(hocbf, x, u, lower, fused_top, qp_feasible=qp.feasible.all(0))``
            returns), or ``None`` for ``lower="per_head"`` (no common ``psi`` to certify) and
            for an HOCBF whose terms carry no ``psi_all``; ``certified`` is False then.
        outputs: ``(h, B, q)`` the heads' raw first ``q`` network outputs; equal to
            ``u_ref`` unless a ``reference`` replaced them in the QP.
    """

    u_heads: Tensor
    u_ref: Tensor
    top: Tensor
    lower: Tensor | None
    weights: Tensor
    H: Tensor | None
    qp: QPInfo
    certified: bool
    certificate: Certificate | None = None
    outputs: Tensor | None = None

    @property
    def fused_top(self) -> Tensor:
        """``(B, J)`` top penalty of the fused control, ``sum_k w_k p_{m,k}``.

        This is the class-K coefficient of the new HOCBF constraint in the proof of
        Theorem 3.1 (Appendix A) that the fused control ``u`` satisfies.
        """
        return torch.einsum("h,hbj->bj", self.weights, self.top)


def _control_dim(hocbf: Any) -> int:
    system = getattr(hocbf, "system", None)
    q = getattr(system, "control_dim", None)
    if not isinstance(q, int):
        raise TypeError(
            "hocbf must be an abnet.cbf.HOCBF (with .system.control_dim), got "
            f"{type(hocbf).__name__}"
        )
    return q


class ABNet(nn.Module):
    """Attention BarrierNet: ``h`` BarrierNet heads fused by convex weights (eqs. 7-9).

    Head ``k`` maps its observation ``z_k`` to a reference control ``u_ref,k`` and top-order
    penalties ``p_{m,k} >= 0`` (one per safety constraint), then solves the HOCBF-QP (eq. 7)

        ``u_k = argmin_u 1/2 u^T H_k u + F_k^T u``  s.t. ``A u <= b_k``  (rows of eq. 8)

    with ``F_k = -H_k u_ref,k``, so the network output is the reference control the QP
    filters (``H = I`` unless ``learn_H``). The lower-order penalties ``p_1..p_{m-1}``
    enter every head's ``psi_{j, i}`` and come from one branch shared by all heads
    (``lower="shared"``, the cross connection of eq. 8 that Theorem 3.1 needs), or from one
    branch per head (``lower="per_head"``, only for head-by-head "scalable" training,
    Algorithm 1; its fused output is not certified, see :func:`tie_lower`). The fused
    control is ``u = sum_k w_k u_k`` with ``w = softmax(theta)`` (eq. 9).

    Penalties are ``penalty_scale * sigmoid(raw)`` (``penalty="sigmoid"``, the default,
    with scale 4 as in the authors' models) or ``penalty_scale * softplus(raw)``; the lower
    ones get ``lower_floor`` added.

    Theorem 3.1 keeps ``C_1 ∩ ... ∩ C_m`` forward invariant from a state inside it. A lower
    penalty that is a function of ``z`` moves ``C_i`` with the observation (the derivative of
    ``p_i`` is omitted from ``ψ̇_{i}``), and one that learns to be small leaves the initial
    states outside ``C_1``: the top-order row then only pulls ``ψ_1`` back at rate ``p_m``.
    ``constant_lower=True`` makes ``p_1..p_{m-1}`` learned constants per constraint (fixed
    sets ``C_i``), and ``lower_floor`` (e.g. from :func:`abnet.cbf.lower_penalty_floor` on
    the task's initial states) keeps them large enough for those states to start inside.

    All heads are evaluated by one :class:`StackedMLP` and all ``h * B`` QPs by one
    ``solve_qp`` call; the HOCBF terms are computed once per batch.

    Args:
        hocbf: an ``abnet.cbf.HOCBF`` (system, constraints, class-K functions, bounds).
        in_features: observation size.
        hidden: hidden sizes of each head's MLP (the paper's 2D robot: ``(128, 32, 32)``).
        heads: number of heads ``h``.
        learn_H: learn ``H_k = L_k L_k^T + h_eps I`` per head, ``L_k`` lower-triangular with a
            softplus diagonal, from ``q (q + 1) / 2`` extra head outputs. ``False``: ``H = I``.
        lower: ``"shared"`` or ``"per_head"`` lower-order penalty branch(es).
        lower_hidden: hidden sizes of the lower branch (default: ``hidden``).
        constant_lower: the lower-order penalties are learned constants (one per constraint
            and order, shared by the heads under ``lower="shared"``) instead of a function
            of the observation; ``lower_hidden`` is then unused.
        lower_floor: added to every lower-order penalty: a float, or ``(J, M_low)`` per
            constraint and order (nonnegative, finite).
        lower_branches: number of stored lower branches. ``lower="per_head"``: must be
            ``heads`` (the default). ``lower="shared"``: default 1; ``n > 1`` averages the
            penalties of ``n`` branches (what :func:`merge` / :func:`tie_lower` with
            ``tie="mean"`` build; pass it to rebuild such a model from a ``state_dict``).
        penalty: ``"sigmoid"`` or ``"softplus"`` map from raw outputs to penalties ``>= 0``.
        penalty_scale: positive factor of the penalty map.
        detach_penalties: the top-order penalties' gradient trains the heads' MLPs but does
            not reach ``z`` (a second MLP pass on ``z.detach()`` computes them, only where
            ``z`` requires grad: an observation from an encoder trained with the layer). A
            penalty map that saturates at ``penalty_scale`` pulls its input ever further;
            through ``z`` that pull saturates the encoder's features, and the reference
            control loses what the encoder saw (docs/notes, "Why the BarrierNets did not read
            the image"). The values are the same either way.
        h_eps: the ``eps`` added to ``L L^T`` when ``learn_H``.
        activation: activation module class of the MLPs.
        dropout: dropout after hidden activations.
        qp_method: ``method`` passed to ``solve_qp``.
        on_infeasible: ``on_infeasible`` passed to ``solve_qp``.
        dtype: parameter dtype.
        device: parameter device.
    """

    def __init__(
        self,
        hocbf: Any,
        in_features: int,
        *,
        hidden: Sequence[int] = (128, 32, 32),
        heads: int = 1,
        learn_H: bool = False,
        lower: str = "shared",
        lower_hidden: Sequence[int] | None = None,
        lower_branches: int | None = None,
        constant_lower: bool = False,
        lower_floor: float | Sequence[Sequence[float]] | Tensor = 0.0,
        penalty: str = "sigmoid",
        penalty_scale: float = 4.0,
        detach_penalties: bool = False,
        h_eps: float = 1e-3,
        activation: Callable[[], nn.Module] = nn.ReLU,
        dropout: float = 0.0,
        qp_method: str = "auto",
        on_infeasible: str = "relax",
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        q = _control_dim(hocbf)
        if isinstance(heads, bool) or not isinstance(heads, int) or heads < 1:
            raise ValueError(f"heads must be a positive int, got {heads!r}")
        if lower not in _LOWER_CHOICES:
            raise ValueError(f"lower must be one of {_LOWER_CHOICES}, got {lower!r}")
        branches = lower_branches
        if branches is None:
            branches = heads if lower == "per_head" else 1
        if isinstance(branches, bool) or not isinstance(branches, int) or branches < 1 or (
            lower == "per_head" and branches != heads
        ):
            expected = f"{heads} (= heads)" if lower == "per_head" else "a positive int"
            raise ValueError(
                f"lower_branches must be {expected} for lower={lower!r}, got {lower_branches!r}"
            )
        if penalty not in _PENALTY_CHOICES:
            raise ValueError(f"penalty must be one of {_PENALTY_CHOICES}, got {penalty!r}")
        if not (isinstance(penalty_scale, (int, float)) and penalty_scale > 0):
            raise ValueError(f"penalty_scale must be a positive number, got {penalty_scale!r}")
        if not (isinstance(h_eps, (int, float)) and h_eps > 0):
            raise ValueError(f"h_eps must be a positive number, got {h_eps!r}")
        if not isinstance(learn_H, bool):
            raise TypeError(f"learn_H must be a bool, got {type(learn_H).__name__}")
        if not isinstance(constant_lower, bool):
            raise TypeError(f"constant_lower must be a bool, got {type(constant_lower).__name__}")
        if not isinstance(detach_penalties, bool):
            raise TypeError(
                f"detach_penalties must be a bool, got {type(detach_penalties).__name__}"
            )
        floor = _lower_floor(lower_floor, int(hocbf.num_constraints), int(hocbf.num_lower))
        if isinstance(activation, nn.Module) or not callable(activation):
            raise TypeError(
                "activation must be a callable that returns an nn.Module (a class such as "
                f"nn.ReLU), got {activation!r}"
            )
        # checked here as well as by solve_qp, so a bad option fails at construction
        for name, value, choices in (("qp_method", qp_method, QP_METHODS),
                                     ("on_infeasible", on_infeasible, QP_ON_INFEASIBLE)):
            if not (isinstance(value, str) and value in choices):
                raise ValueError(f"{name} must be one of {choices}, got {value!r}")
        self.hocbf = hocbf
        self.in_features = in_features
        self.control_dim = q
        self.num_constraints = int(hocbf.num_constraints)
        self.num_lower = int(hocbf.num_lower)
        self.learn_H = bool(learn_H)
        self.lower = lower
        self.penalty = penalty
        self.penalty_scale = float(penalty_scale)
        self.detach_penalties = detach_penalties
        self.h_eps = float(h_eps)
        self.qp_method = qp_method
        self.on_infeasible = on_infeasible
        # Everything needed to rebuild a model of the same kind with other head counts.
        self._config = {
            "hidden": tuple(hidden), "learn_H": self.learn_H,
            "lower_hidden": tuple(hidden if lower_hidden is None else lower_hidden),
            "constant_lower": constant_lower, "lower_floor": floor,
            "penalty": penalty, "penalty_scale": self.penalty_scale,
            "detach_penalties": detach_penalties, "h_eps": self.h_eps,
            "activation": activation, "dropout": dropout, "qp_method": qp_method,
            "on_infeasible": on_infeasible,
        }
        n_tril = q * (q + 1) // 2 if self.learn_H else 0
        # eq. (7)-(8) per head: [u_ref (q) | raw p_{m,k} (J) | raw L_k (q(q+1)/2 if learn_H)]
        self.trunk = StackedMLP(
            in_features, hidden, q + self.num_constraints + n_tril, heads=heads,
            activation=activation, dropout=dropout, dtype=dtype, device=device,
        )
        n_low = self.num_constraints * self.num_lower
        self.constant_lower = constant_lower
        if n_low > 0:
            # eq. (8) cross connection: p_1..p_{m-1} per constraint, from z (not z_k); a
            # constant is the affine layer of the input 1.
            self.lower_branch: StackedMLP | None = StackedMLP(
                1 if constant_lower else in_features,
                () if constant_lower else self._config["lower_hidden"], n_low,
                heads=branches,
                activation=activation, dropout=dropout, dtype=dtype, device=device,
            )
        else:
            self.lower_branch = None
        self.register_buffer(
            "lower_floor", torch.tensor(floor, dtype=dtype, device=device).reshape(
                self.num_constraints, self.num_lower), persistent=False,
        )
        # eq. (9): w = softmax(theta); zeros give uniform weights.
        self.theta = nn.Parameter(torch.zeros(heads, dtype=dtype, device=device))

    # ----------------------------------------------------------------------------- properties
    @property
    def heads(self) -> int:
        """Number of BarrierNet heads ``h``."""
        return self.trunk.heads

    @property
    def weights(self) -> Tensor:
        """``(h,)`` fusion weights ``softmax(theta)`` (eq. 9), differentiable."""
        return torch.softmax(self.theta, dim=0)

    @property
    def certifiable(self) -> bool:
        """Whether the architecture satisfies Theorem 3.1's shared cross connection."""
        return self.lower_branch is None or self.lower == "shared"

    def extra_repr(self) -> str:
        return (
            f"heads={self.heads}, in_features={self.in_features}, q={self.control_dim}, "
            f"J={self.num_constraints}, M_low={self.num_lower}, lower={self.lower!r}, "
            f"constant_lower={self.constant_lower}, learn_H={self.learn_H}"
        )

    # -------------------------------------------------------------------------------- forward
    def _penalty_map(self, raw: Tensor) -> Tensor:
        if self.penalty == "sigmoid":
            return self.penalty_scale * torch.sigmoid(raw)
        return self.penalty_scale * nn.functional.softplus(raw)

    def _check_inputs(self, x: Tensor, z: Tensor, z_lower: Tensor | None) -> int:
        p = self.theta
        for name, t in (("x", x), ("z", z), ("z_lower", z_lower)):
            if t is None:
                continue
            if not isinstance(t, Tensor):
                raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
            if t.dtype != p.dtype or t.device != p.device:
                raise TypeError(
                    f"{name} must have the model's dtype {p.dtype} and device {p.device}, got "
                    f"dtype {t.dtype} on {t.device}"
                )
        n = self.hocbf.system.state_dim
        if x.dim() != 2 or x.shape[-1] != n:
            raise ValueError(f"x must have shape (B, {n}), got {tuple(x.shape)}")
        batch = x.shape[0]
        h, m = self.heads, self.in_features
        if not (z.shape == (batch, m) or z.shape == (h, batch, m)):
            raise ValueError(
                f"z must have shape (B, {m}) or ({h}, B, {m}) with B={batch} from x, "
                f"got {tuple(z.shape)}"
            )
        if z_lower is not None and z_lower.shape != (batch, m):
            raise ValueError(
                f"z_lower must have shape (B, {m}) with B={batch} from x, got "
                f"{tuple(z_lower.shape)}"
            )
        return batch

    def lower_penalties(self, z: Tensor) -> Tensor | None:
        """Lower-order penalties ``p_1..p_{m-1}`` per constraint (eq. 8).

        Args:
            z: ``(B, in)`` observation (``(h, B, in)`` allowed for ``lower="per_head"``).

        Returns:
            ``(B, J, M_low)`` when shared (the mean over the stored branches' penalties,
            see :func:`merge` with ``tie="mean"``), ``(h, B, J, M_low)`` per head, or
            ``None`` without lower-order terms.
        """
        if self.lower_branch is None:
            return None
        if self.lower == "shared" and z.dim() != 2:
            raise ValueError(
                "the shared lower-order branch needs one observation (B, in) for all heads; "
                f"got z of shape {tuple(z.shape)} -- pass z_lower=... with per-head z"
            )
        pen = self._lower_of(z.new_ones(z.shape[-2], 1) if self.constant_lower else z)
        if self.lower == "shared":
            # one branch (its penalties as they are), or tie="mean" of several (Algorithm 1)
            return pen[0] if pen.shape[0] == 1 else pen.mean(dim=0)
        return pen

    def _lower_of(self, source: Tensor) -> Tensor:
        """``(branches, B, J, M_low)`` penalties of every stored lower branch for its input.

        ``source``: ``(B, in)`` shared by the branches or ``(branches, B, in)``.
        """
        assert self.lower_branch is not None
        pen = self._penalty_map(self.lower_branch(source))  # (branches, B, J * M_low)
        return pen.unflatten(-1, (self.num_constraints, self.num_lower)) + self.lower_floor

    def _batch_hocbf(self, hocbf: Any | None) -> Any:
        """``self.hocbf``, or a per-batch replacement after checking it is compatible."""
        if hocbf is None or hocbf is self.hocbf:
            return self.hocbf
        ref = self.hocbf

        def layout(h: Any) -> tuple[object, ...]:
            system = getattr(h, "system", None)
            return (
                getattr(system, "state_dim", None), getattr(system, "control_dim", None),
                getattr(h, "num_constraints", None), tuple(getattr(h, "relative_degrees", ())),
            )

        if layout(hocbf) != layout(ref):
            raise ValueError(
                "hocbf must match the model's HOCBF (state_dim, control_dim, num_constraints, "
                f"relative_degrees) = {layout(ref)}, got {layout(hocbf)}"
            )
        return hocbf

    def _qp_data(self, x: Tensor, z: Tensor, z_lower: Tensor | None = None
                 ) -> tuple[Tensor, ...]:
        """``(H,) F, A, b`` of eq. (7) as ``forward(x, z, z_lower=z_lower)`` computes them."""
        hocbf = self.hocbf
        q, nc = self.control_dim, self.num_constraints
        out = self.trunk(z)
        top = self._penalty_map(out[..., q:q + nc])
        lower = self.lower_penalties(z if z_lower is None else z_lower)
        x_terms = x if lower is None or lower.dim() == 3 else x.expand(self.heads, -1, -1)
        A, b = hocbf.rows(hocbf.terms(x_terms, lower), top)
        if not self.learn_H:
            return -out[..., :q], A, b
        ltri = _tril_from_vector(out[..., q + nc:], q)
        eye = torch.eye(q, dtype=out.dtype, device=out.device)
        H = ltri @ ltri.transpose(-1, -2) + self.h_eps * eye
        return H, -(H @ out[..., :q].unsqueeze(-1)).squeeze(-1), A, b

    def _traced_qp_data(self, x: Tensor, z: Tensor) -> tuple[Tensor, ...] | None:
        """:meth:`_qp_data` by a traced graph, or None where none applies.

        Applies to one CPU state with gradients off, for an HOCBF built with ``trace=True``
        (its f, g and b declared pure functions of x). The graph is traced once per input
        layout, parameter set and mode, with the parameters and buffers as its inputs (so it
        reads their current values), and checked bit for bit against :meth:`_qp_data` at
        tracing (see ``abnet/cbf/_trace.py``); a refused graph leaves that layout eager.
        """
        hocbf = self.hocbf
        if (torch.is_grad_enabled() or not getattr(hocbf, "trace", False)
                or not _trace.usable(x, z) or z.dim() != 2):
            return None  # (usable: one plain CPU state, outside compilers and traces)
        cache = self.__dict__.get("_traced_qp")
        if cache is None or not _trace.same_tree(cache["slots"][2]):
            cache = self._new_slots(cache)
        slots, names, _, generation = cache["slots"]
        tensors = tuple(getattr(m, kind)[k] for m, kind, k in slots)  # (their current tensors)
        key = (x.shape, x.stride(), z.shape, z.stride(), x.dtype, self.training, generation,
               tuple(map(id, tensors)))
        entry = cache.get(key)
        if entry is None or entry[0] is not hocbf:
            entry = cache[key] = (hocbf, self._trace_qp_data(x, z, tensors, names))
        return None if entry[1] is None else entry[1](x, z, *tensors)

    def _new_slots(self, old: dict[Any, Any] | None) -> dict[Any, Any]:
        """Where the parameters and buffers live, and the module tree they were read from.

        ``slots``: ``(module, "_parameters" | "_buffers", name)`` per tensor; the tree: as
        ``abnet.cbf._trace.module_tree`` records it (a module, parameter or buffer added,
        removed or replaced changes it: the slots are read again, and the generation keeps
        graphs of the old tree from matching).
        """
        slots = [(m, "_parameters" if kind == 0 else "_buffers", k)
                 for kind, named in enumerate((self.named_parameters(), self.named_buffers()))
                 for full, _ in named
                 for m, k in [(self.get_submodule(full.rpartition(".")[0]),
                               full.rpartition(".")[2])]]
        names = [*(k for k, _ in self.named_parameters()), *(k for k, _ in self.named_buffers())]
        tree = _trace.module_tree(self)
        generation = 0 if old is None else old["slots"][3] + 1
        cache = self.__dict__["_traced_qp"] = {"slots": (slots, names, tree, generation)}
        return cache

    def _trace_qp_data(self, x: Tensor, z: Tensor, tensors: tuple[Tensor, ...],
                       names: list[str]) -> Any:
        if len(names) != len(tensors) or any(t is None for t in tensors):
            return None
        holder = _QPData(self)

        def pure(x: Tensor, z: Tensor, *values: Tensor) -> tuple[Tensor, ...]:
            state = {f"net.{k}": v for k, v in zip(names, values, strict=True)}
            return torch.func.functional_call(holder, state, (x, z))

        return _trace.trace_args(pure, (x, z, *tensors))

    def __getstate__(self) -> dict[str, object]:
        """The state for pickling and ``copy.deepcopy``, without the traced graphs."""
        state = dict(self.__dict__)
        state.pop("_traced_qp", None)
        return state

    def forward(
        self,
        x: Tensor,
        z: Tensor,
        *,
        z_lower: Tensor | None = None,
        hocbf: Any | None = None,
        reference: Tensor | Callable[[Tensor], Tensor] | None = None,
        return_info: bool = False,
    ) -> Tensor | tuple[Tensor, ABNetInfo]:
        """Fused safe control for a batch of states.

        Args:
            x: ``(B, n)`` true states, used by the HOCBF constraints.
            z: ``(B, in)`` observation shared by all heads or ``(h, B, in)`` one per head
                (attention on different features).
            z_lower: ``(B, in)`` observation of the lower-order branch; defaults to ``z``.
                Required when ``z`` is per head and the lower branch is shared.
            hocbf: an HOCBF to use for this batch instead of ``self.hocbf``, e.g. one built
                from per-run scenario tensors (driving: each run has its own road and
                obstacle). It must have the same state / control sizes, constraint count
                and relative degrees as ``self.hocbf``.
            reference: the QP reference control instead of the heads' first ``q`` outputs.
                ``None``: those outputs (eq. 7). A tensor ``(B, q)`` (shared by the heads) or
                ``(h, B, q)``: a given reference, e.g. the expert's control (teacher forcing);
                the outputs then reach the loss only through ``info.outputs``. A callable:
                maps the outputs ``(h, B, q)`` to the reference ``(h, B, q)`` (a reference
                derived from the outputs and the state, e.g. targets and a time constant).
            return_info: also return an :class:`ABNetInfo`.

        Returns:
            ``u`` of shape ``(B, q)``, or ``(u, info)``.
        """
        self._check_inputs(x, z, z_lower)
        if not return_info and reference is None and z_lower is None and (
                hocbf is None or hocbf is self.hocbf):
            data = self._traced_qp_data(x, z)  # one state, no gradient: a traced graph
            if data is not None:
                H_t, (F_t, A_t, b_t) = (data[0], data[1:]) if self.learn_H else (None, data)
                u_heads = solve_qp(H_t, F_t, A_t, b_t, method=self.qp_method,
                                   on_infeasible=self.on_infeasible)
                return _fuse(self.weights, u_heads)
        hocbf = self._batch_hocbf(hocbf)
        q, nc = self.control_dim, self.num_constraints
        second_pass = self.detach_penalties and z.requires_grad
        replay = _rng_state(z.device) if second_pass and self.training else None
        out = self.trunk(z)  # (h, B, q + J [+ q(q+1)/2])
        outputs = out[..., :q]
        u_ref = outputs if reference is None else self._reference(reference, outputs)
        raw_top = out[..., q:q + nc]
        if second_pass:
            # the same values; their gradient trains the heads' MLPs but stops at z. In
            # training the pass replays the first pass's random stream, so dropout draws the
            # same mask, and the stream ends where one pass would have left it.
            with _replayed_rng(z.device, replay):
                raw_top = self.trunk(z.detach())[..., q:q + nc]
        top = self._penalty_map(raw_top)  # eq. (8): p_{m,k} >= 0
        if self.learn_H:
            ltri = _tril_from_vector(out[..., q + nc:], q)
            eye = torch.eye(q, dtype=out.dtype, device=out.device)
            H = ltri @ ltri.transpose(-1, -2) + self.h_eps * eye
            F = -(H @ u_ref.unsqueeze(-1)).squeeze(-1)  # reference control -H^{-1}F = u_ref
        else:
            H, F = None, -u_ref
        lower = self.lower_penalties(z if z_lower is None else z_lower)
        # One set of Lie-derivative terms for the batch serves every head (shared lower).
        x_terms = x if lower is None or lower.dim() == 3 else x.expand(self.heads, -1, -1)
        terms = hocbf.terms(x_terms, lower)
        A, b = hocbf.rows(terms, top)  # b: (h, B, m), A broadcasts over heads
        # eq. (7) for all heads and the whole batch in one solve (without the info record
        # when none is asked for: solve_qp then takes its small-problem path where it can)
        if not return_info:
            u_heads = solve_qp(H, F, A, b, method=self.qp_method,
                               on_infeasible=self.on_infeasible)
            return _fuse(self.weights, u_heads)
        u_heads, qp = solve_qp(
            H, F, A, b, method=self.qp_method, on_infeasible=self.on_infeasible,
            return_info=True,
        )
        w = self.weights
        u = _fuse(w, u_heads)
        certificate = None
        # the terms of the shared lower branch serve the fused control
        if self.certifiable and getattr(terms, "psi_all", None) is not None:
            fused_top = torch.einsum("h,hbj->bj", w, top)
            certificate = _certificate(hocbf, terms, u, fused_top, qp.feasible.all(0), None)
        certified = certificate is not None and bool(certificate.holds.all())
        info = ABNetInfo(
            u_heads=u_heads, u_ref=u_ref, top=top, lower=lower, weights=w, H=H, qp=qp,
            certified=certified, certificate=certificate, outputs=outputs,
        )
        return u, info

    def _reference(self, reference: Tensor | Callable[[Tensor], Tensor], outputs: Tensor
                   ) -> Tensor:
        """The QP reference ``(h, B, q)`` from a ``reference`` argument of :meth:`forward`."""
        h, batch, q = outputs.shape
        if isinstance(reference, Tensor):
            ref, shapes = reference, f"({batch}, {q}) or ({h}, {batch}, {q})"
            if ref.dtype != outputs.dtype or ref.device != outputs.device:
                raise TypeError(
                    f"reference must have the model's dtype {outputs.dtype} and device "
                    f"{outputs.device}, got dtype {ref.dtype} on {ref.device}"
                )
            if ref.shape == (batch, q):
                ref = ref.expand(h, batch, q)
        elif callable(reference):
            ref, shapes = reference(outputs), f"({h}, {batch}, {q}) from the callable"
            if not isinstance(ref, Tensor):
                raise TypeError(
                    f"reference callable must return a torch.Tensor, got {type(ref).__name__}"
                )
        else:
            raise TypeError(
                "reference must be None, a torch.Tensor or a callable, got "
                f"{type(reference).__name__}"
            )
        if ref.shape != (h, batch, q):
            raise ValueError(
                f"reference must have shape {shapes} (h heads, B from x, q controls), got "
                f"{tuple(ref.shape)}"
            )
        return ref

    # ------------------------------------------------------------------ fusion-weight helpers
    def set_weights_from_losses(self, losses: Tensor | Sequence[float]) -> Tensor:
        """Set the fusion weights from per-head test losses, eq. (10): ``w_k ∝ 1 / l_k``.

        Sets ``theta = log(w)`` in place (softmax is shift-invariant, so this is eq. 10
        exactly) and returns the new weights.

        Args:
            losses: ``(h,)`` positive, finite losses, one per head.

        Returns:
            ``(h,)`` the new weights (detached).
        """
        losses_t = torch.as_tensor(losses, dtype=self.theta.dtype, device=self.theta.device)
        if losses_t.shape != (self.heads,):
            raise ValueError(
                f"losses must have shape ({self.heads},), one per head, got "
                f"{tuple(losses_t.shape)}"
            )
        if not bool(torch.all(torch.isfinite(losses_t) & (losses_t > 0))):
            raise ValueError(f"losses must be positive and finite, got {losses_t.tolist()}")
        inv = 1.0 / losses_t
        w = inv / inv.sum()  # eq. (10)
        with torch.no_grad():
            self.theta.copy_(torch.log(w))
        return w.detach()

    def _rebuild(self, heads: int, trunk: StackedMLP, lower_branch: StackedMLP | None,
                 lower: str, theta: Tensor) -> ABNet:
        """A new ABNet of this configuration around the given (already copied) parts."""
        # The throw-away initialisation must not advance the caller's RNG.
        with torch.random.fork_rng(devices=[]):
            new = ABNet(
                self.hocbf, self.in_features, heads=heads, lower=lower,
                lower_branches=None if lower_branch is None else lower_branch.heads,
                dtype=self.theta.dtype, device=self.theta.device, **self._config,
            )
        new.load_state_dict({
            **{f"trunk.{k}": v for k, v in trunk.state_dict().items()},
            **({} if lower_branch is None else
               {f"lower_branch.{k}": v for k, v in lower_branch.state_dict().items()}),
            "theta": theta.detach(),
        })
        new.train(self.training)
        return new


class BarrierNet(ABNet):
    """A single BarrierNet head (Xiao et al.): an :class:`ABNet` with ``heads=1``.

    Takes every keyword argument of :class:`ABNet` except ``heads`` and ``lower``. Several
    independently trained BarrierNets can be fused into an ABNet with :func:`merge`
    (Algorithm 1, scalable training).
    """

    def __init__(self, hocbf: Any, in_features: int, **kwargs: Any) -> None:
        for name in ("heads", "lower"):
            if name in kwargs:
                raise TypeError(f"BarrierNet has one head and no '{name}' argument; use ABNet")
        super().__init__(hocbf, in_features, heads=1, lower="shared", **kwargs)


class _QPData(nn.Module):
    """``net._qp_data`` as a module's forward (for ``functional_call`` at tracing)."""

    def __init__(self, net: ABNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: Tensor, z: Tensor) -> tuple[Tensor, ...]:
        return self.net._qp_data(x, z)


def _fuse(w: Tensor, u_heads: Tensor) -> Tensor:
    """Eq. (9): ``sum_k w_k u_k``; ``w (h,)``, ``u_heads (h, B, q)`` -> ``(B, q)``."""
    # (w @ M as matmul computes it, with one dispatch less)
    return torch.mm(w.unsqueeze(0), u_heads.flatten(1)).view(u_heads.shape[1:])


def _lower_floor(value: object, num_constraints: int, num_lower: int) -> tuple[
        tuple[float, ...], ...]:
    """``lower_floor`` as a ``(J, M_low)`` nested tuple of nonnegative finite floats."""
    if isinstance(value, bool):
        raise TypeError("lower_floor must be a float or a (J, M_low) table, got a bool")
    try:
        t = torch.as_tensor(value.detach().cpu() if isinstance(value, Tensor) else value,
                            dtype=torch.float64, device="cpu")
    except (TypeError, ValueError, RuntimeError) as err:
        raise TypeError(f"lower_floor must be a float or a (J, M_low) table, got "
                        f"{type(value).__name__}") from err
    shape = (num_constraints, num_lower)
    if t.dim() == 0:
        t = t.expand(shape)
    if tuple(t.shape) != shape:
        raise ValueError(f"lower_floor must be a float or of shape (J, M_low) = {shape}, got "
                         f"{tuple(t.shape)}")
    if not bool((t.isfinite() & (t >= 0)).all()):
        raise ValueError(f"lower_floor must be nonnegative and finite, got {t.tolist()}")
    return tuple(tuple(row) for row in t.tolist())


def _tril_from_vector(vec: Tensor, q: int) -> Tensor:
    """``(..., q(q+1)/2)`` -> ``(..., q, q)`` lower-triangular, softplus on the diagonal."""
    rows, cols = torch.tril_indices(q, q, device=vec.device)
    flat = vec.new_zeros(*vec.shape[:-1], q * q).index_copy(-1, rows * q + cols, vec)
    ltri = flat.unflatten(-1, (q, q))
    diag = torch.diagonal(ltri, dim1=-2, dim2=-1)
    # A positive diagonal keeps L nonsingular, so L L^T is positive definite on its own.
    return ltri - torch.diag_embed(diag) + torch.diag_embed(nn.functional.softplus(diag))


def _rng_state(device: torch.device) -> Tensor:
    """The state of the random stream that dropout on ``device`` draws from."""
    if device.type == "cuda":
        return torch.cuda.get_rng_state(device)
    return torch.get_rng_state()


@contextlib.contextmanager
def _replayed_rng(device: torch.device, state: Tensor | None) -> Iterator[None]:
    """Run the block from the random ``state`` (None: as is), then restore the stream."""
    if state is None:
        yield
        return
    after = _rng_state(device)
    set_state = ((lambda s: torch.cuda.set_rng_state(s, device)) if device.type == "cuda"
                 else torch.set_rng_state)
    set_state(state)
    try:
        yield
    finally:
        set_state(after)
