"""The paper's models (Sec. 4), one definition each: ``build_policy("abnet", ...)``.

Every model is a :class:`Policy`: an ``nn.Module`` head that maps the true state ``x`` (used
only by HOCBF constraints) and features ``z`` to a control and knows its training loss. The
robots' models read the normalised observation vector (the Appendix B MLPs are the heads'
layers); the driving models (:class:`abnet.models.DrivingModel`) put the same classes on the
LSTM features of a CNN + LSTM backbone (Appendix B.3). At test time a model says how many
noisy input copies it consumes (one per head, ensemble member or dropout sample; see
:attr:`Policy.input_copies`).

=========== ============================================================================
name        model
=========== ============================================================================
e2e         MLP (Appendix B) trained by MSE.
e2e-mcd     MLP with dropout; at test time ``heads`` dropout samples are averaged.
e2e-dr      deep ensemble: ``heads`` independently trained MLPs, averaged.
dfb         MLP trained without the QP, filtered at test time by a fixed-parameter
            HOCBF-QP (Pereira et al.; the same ``solve_qp``).
bnet        one BarrierNet head.
bnet-up     ``heads`` independently trained BarrierNets (own lower branches) merged by the
            mode of a Gaussian KDE with Scott's bandwidth (Wang et al.).
abnet       ABNet trained in one shot: loss on the fused ``u`` plus auxiliary losses on
            every ``u_k`` and reference control (Sec. 3.2).
abnet-sc    ABNet trained head by head (per-head losses and lower branches), then tied to
            head 0's branch and fused by eq. (10) from validation losses (Algorithm 1).
=========== ============================================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from ..nn import ABNet, StackedMLP, tie_lower
from ._kde import kde_mode

__all__ = [
    "MODELS",
    "ModelSpec",
    "Policy",
    "PolicyOutput",
    "build_policy",
    "model_names",
]


@dataclass(frozen=True)
class PolicyOutput:
    """A policy's control and what its training loss reads.

    ``N`` is the batch (the robots: ``B`` states; driving: ``B * T`` frames, or ``(B, T)``
    after :class:`abnet.models.DrivingModel` reshapes every field), ``M`` the members.

    Attributes:
        u: ``(N, q)`` the control applied to the system.
        members: ``(M, N, q)`` per head / ensemble member / dropout sample, or ``None`` for
            one member.
        u_ref: ``(M, N, q)`` the reference controls before any QP: the networks' outputs
            (or the control derived from them, see ``control`` of :meth:`Policy.run`).
        goals: ``(M, N, k)`` what each member's outputs are supervised as besides the
            control (driving: the targets ``(v*, delta*)``), or ``None``.
        weights: ``(M,)`` the fusion weights of an ABNet, else ``None``.
        info: the :class:`abnet.nn.ABNetInfo` of the BarrierNet models, else ``None``.
    """

    u: Tensor
    members: Tensor | None = None
    u_ref: Tensor | None = None
    goals: Tensor | None = None
    weights: Tensor | None = None
    info: Any = None


# A task's error of a control against its labels: ``err(control (..., N, q), goals
# (..., N, k) or None) -> (...)`` (the mean over the batch; leading member axes kept).
Error = Callable[[Tensor, "Tensor | None"], Tensor]


def _mse(pred: Tensor, target: Tensor) -> Tensor:
    return (pred - target).square().mean()


def _per_member_mse(pred: Tensor, target: Tensor) -> Tensor:
    """``(M, B, q)`` vs ``(B, q)`` -> ``(M,)``."""
    return (pred - target.unsqueeze(0)).square().mean(dim=(1, 2))


def state_error(u_star: Tensor) -> Error:
    """The robots' error: the MSE of a control ``(B, q)`` or of each member's ``(M, B, q)``."""

    def err(control: Tensor, goals: Tensor | None = None) -> Tensor:
        return _mse(control, u_star) if control.dim() == 2 else _per_member_mse(control, u_star)

    return err


def _all_members(out: PolicyOutput) -> Tensor:
    return out.u.unsqueeze(0) if out.members is None else out.members


_TRUE, _FALSE = ("true", "True", "1"), ("false", "False", "0")
# the values an option may take beyond its type: (low, low included, high, high included)
OPTION_RANGES: dict[str, tuple[float, bool, float, bool]] = {
    "dropout": (0.0, True, 1.0, False),
    "penalty": (0.0, False, math.inf, False),        # DFB's fixed class-K gains
    "penalty_scale": (0.0, False, math.inf, False),
    "aux": (0.0, True, math.inf, False),
    "grid": (0, True, 1_000_000, True),              # KDE candidates: memory grows with it
    "dfb_penalty": (0.0, False, math.inf, False),
    "tau": (0.0, False, math.inf, False),
    "lane_margin": (0.0, True, math.inf, False),
}


def _range_problem(key: str, value: Any) -> str | None:
    """Why ``value`` is out of option ``key``'s range (non-finite floats never are allowed)."""
    if isinstance(value, float) and not math.isfinite(value):
        return "a finite number"
    if key not in OPTION_RANGES or isinstance(value, bool):
        return None
    low, low_in, high, high_in = OPTION_RANGES[key]
    ok = (value >= low if low_in else value > low) and (value <= high if high_in else value < high)
    if ok:
        return None
    if high == math.inf:
        return f"a number {'>=' if low_in else '>'} {low:g}"
    return f"in {'[' if low_in else '('}{low:g}, {high:g}{']' if high_in else ')'}"


def check_option(model: str, key: str, value: Any, default: Any, *, text: bool = False) -> Any:
    """``value`` of option ``key`` as the type of ``default``, or a ``ValueError`` naming both.

    A ``bool`` option takes ``True`` / ``False`` only (no ``0`` / ``1``, no strings), an
    ``int`` option an integer (not a bool), a ``float`` option a real number (not a bool). With
    ``text`` (command line values), a bool option also takes ``"true"`` / ``"True"`` / ``"1"``
    and ``"false"`` / ``"False"`` / ``"0"`` (and the JSON numbers ``1`` / ``0``), and numbers
    given as strings are parsed. A float option must be finite, and an option of
    :data:`OPTION_RANGES` within its range (``penalty`` > 0, ``dropout`` in [0, 1), ...).
    """
    kind = type(default)  # an option is declared by its default
    if text and isinstance(value, str) and kind is not str:
        if kind is bool and value in _TRUE + _FALSE:
            return value in _TRUE
        try:
            value = int(value) if kind is int else float(value) if kind is float else value
        except ValueError:
            pass
    if text and kind is bool and not isinstance(value, bool) and value in (0, 1):
        return bool(value)
    if kind is bool:
        ok = isinstance(value, (bool, np.bool_))
    elif kind is int:
        ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    elif kind is float:
        ok = (isinstance(value, (int, float, np.integer, np.floating))
              and not isinstance(value, (bool, np.bool_)))
    else:
        ok = isinstance(value, kind)
    if not ok:
        hint = " (true or false)" if kind is bool else ""
        article = "an" if kind.__name__[0] in "aeiou" else "a"
        raise ValueError(f"option {key}={value!r} of model {model!r}: expected {article} "
                         f"{kind.__name__}{hint}, got {type(value).__name__}")
    value = kind(value)
    problem = _range_problem(key, value)
    if problem is not None:
        raise ValueError(f"option {key}={value!r} of model {model!r}: expected {problem}")
    return value


class Policy(nn.Module):
    """Base class of the paper's models: the head on a backbone's features.

    A model is defined once for every kind of input. The robots give it the normalised
    observation itself (the Appendix B MLPs are the heads' layers, :meth:`act`); the driving
    models (:class:`abnet.models.DrivingModel`) give it the LSTM features of their CNN +
    LSTM backbone, one per member, with the batch's HOCBF and the map from the network
    outputs to the control (:meth:`run`). Subclasses set ``name`` and implement :meth:`run`
    (how the members' outputs become the control) and :meth:`loss_of` (the training loss on
    a :class:`PolicyOutput`).

    Args:
        hocbf: the task's ``abnet.cbf.HOCBF`` (true-state constraints).
        in_features: feature size (the robots: the observation size).
        hidden: hidden layer sizes of each MLP (Appendix B).
        heads: heads / ensemble members / dropout samples.
        net_options: extra keyword arguments of the network (``StackedMLP`` or ``ABNet``).
        options: model-specific options (see each class).
    """

    name: str = ""
    uses_qp: bool = False
    defaults: ClassVar[dict[str, Any]] = {}

    def __init__(
        self,
        hocbf: Any,
        in_features: int,
        *,
        hidden: Sequence[int],
        heads: int,
        net_options: dict[str, Any] | None = None,
        **options: Any,
    ) -> None:
        super().__init__()
        if isinstance(heads, bool) or not isinstance(heads, int) or heads < 1:
            raise ValueError(f"heads must be a positive int, got {heads!r}")
        self.hocbf = hocbf
        self.in_features = int(in_features)
        self.hidden = tuple(int(h) for h in hidden)
        self.heads = heads
        self.control_dim = int(hocbf.system.control_dim)
        unknown = sorted(set(options) - set(self.defaults))
        if unknown:
            raise ValueError(
                f"unknown option(s) {unknown} for model {self.name!r}; valid: "
                f"{sorted(self.defaults) or 'none'}"
            )
        self.options = {**self.defaults, **{k: check_option(self.name, k, v, self.defaults[k])
                                            for k, v in options.items()}}
        self.net_options = dict(net_options or {})
        self.finalized = False

    # ------------------------------------------------------------------------ interface
    @property
    def input_copies(self) -> int:
        """How many (noisy) copies of the observation :meth:`act` takes along dim 0."""
        return 1

    def config(self) -> dict[str, Any]:
        """JSON-ready description that :func:`build_policy` rebuilds the model from."""
        return {
            "name": self.name, "heads": self.heads, "in_features": self.in_features,
            "hidden": list(self.hidden), "options": dict(self.options),
            "finalized": self.finalized,
        }

    def describe(self) -> dict[str, Any]:
        """:meth:`config` without the training state (what makes the architecture)."""
        return {k: v for k, v in self.config().items() if k != "finalized"}

    def training_loss(self, x: Tensor, z: Tensor, u_star: Tensor) -> Tensor:
        """:meth:`loss` (the name :func:`abnet.train.fit` calls every model's loss by)."""
        return self.loss(x, z, u_star)

    def _copies(self, z: Tensor) -> Tensor:
        """``z`` as ``(input_copies, B, d)``."""
        c = self.input_copies
        if z.dim() == 2:
            return z.unsqueeze(0).expand(c, -1, -1)
        if z.dim() == 3 and z.shape[0] == c:
            return z
        raise ValueError(
            f"z must have shape (B, {self.in_features}) or ({c}, B, {self.in_features}) for "
            f"{self.name!r} with {self.heads} heads, got {tuple(z.shape)}"
        )

    def _split(self, zs: Tensor) -> tuple[Tensor, Tensor | None]:
        """The observation copies as :meth:`run`'s ``(z, z_lower)``."""
        return zs, None

    def run(
        self,
        x: Tensor,
        z: Tensor,
        *,
        z_lower: Tensor | None = None,
        hocbf: Any | None = None,
        goals: Callable[[Tensor], Tensor] | None = None,
        control: Callable[[Tensor], Tensor] | Tensor | None = None,
        for_loss: bool = False,
    ) -> PolicyOutput:
        """The members' outputs and the control of a batch of features.

        Args:
            x: ``(N, n)`` true states (the HOCBF's).
            z: ``(N, d)`` features shared by the members, or ``(M, N, d)`` one per member.
            z_lower: ``(N, d)`` features of an ABNet's shared lower-order branch (default
                ``z``).
            hocbf: the HOCBF of this batch instead of ``self.hocbf`` (driving: built from
                the runs' scenarios).
            goals: maps the network outputs ``(M, N, q)`` to what they are supervised as
                (:attr:`PolicyOutput.goals`); ``None``: nothing besides the control.
            control: maps the goals (or, without ``goals``, the outputs) to the reference
                control; ``None``: the outputs are the control. A tensor ``(N, q)``: the QP
                reference of the BarrierNet models itself (teacher forcing).
            for_loss: compute only what :meth:`loss_of` reads (BNet: no QP record and
                safety certificate; DFB: no filter).

        Returns:
            A :class:`PolicyOutput`.
        """
        raise NotImplementedError

    def loss_of(self, out: PolicyOutput, err: Error) -> Tensor:
        """The training loss of an output of :meth:`run`, with the task's error ``err``."""
        raise NotImplementedError

    def fused_goal(self, out: PolicyOutput) -> Tensor | None:
        """The members' goals ``(N, k)`` combined as their controls are (``None`` without).

        The mean; an ABNet's fusion weights (eq. 9) for the ABNets.
        """
        return None if out.goals is None else out.goals.mean(0)

    def act(self, x: Tensor, z: Tensor, *, hocbf: Any | None = None) -> PolicyOutput:
        """Control for states ``x`` (B, n) and observations ``z`` (B, d) or (copies, B, d).

        ``hocbf``: the constraints of this batch instead of ``self.hocbf`` (e.g. of an
        environment whose obstacles moved; same layout), see :meth:`run`.
        """
        z, z_lower = self._split(self._copies(z))
        return self.run(x, z, z_lower=z_lower, hocbf=hocbf)

    def forward(self, x: Tensor, z: Tensor, *, hocbf: Any | None = None) -> Tensor:
        """``act(x, z, hocbf=hocbf).u``: the ``(B, q)`` control."""
        return self.act(x, z, hocbf=hocbf).u

    def loss(self, x: Tensor, z: Tensor, u_star: Tensor) -> Tensor:
        """Scalar training loss on a batch (x (B, n), labels (B, q)).

        ``z``: ``(B, d)`` observations, or ``(input_copies, B, d)`` one (noisy) copy per member
        as :meth:`act` takes them (noise-aware training, :class:`abnet.train.NoisySplit`).
        """
        z_lower = None
        if z.dim() == 3:
            z, z_lower = self._split(self._copies(z))
        return self.loss_of(self.run(x, z, z_lower=z_lower, for_loss=True),
                            state_error(u_star))

    def member_losses(self, x: Tensor, z: Tensor, u_star: Tensor) -> Tensor | None:
        """``(M,)`` MSE of each member's control, or ``None`` for single-member models."""
        out = self.act(x, z)
        return None if out.members is None else _per_member_mse(out.members, u_star)

    def finalize(self, x: Tensor, z: Tensor, u_star: Tensor) -> dict[str, Any]:
        """Post-training step on validation data (only ``abnet-sc`` does something).

        Returns:
            JSON-ready information about what was done.
        """
        self.mark_finalized()
        return {}

    def mark_finalized(self) -> None:
        """Switch to the post-:meth:`finalize` architecture without data (for loading)."""
        self.finalized = True


def _reference_of(goals: Callable[[Tensor], Tensor] | None,
                  control: Callable[[Tensor], Tensor] | Tensor | None) -> Any:
    """The ``reference`` argument of ``ABNet.forward`` from :meth:`Policy.run`'s maps."""
    if control is None and goals is None:
        return None
    if isinstance(control, Tensor):
        return control
    if control is None:
        return goals
    if goals is None:
        return control
    return lambda outputs: control(goals(outputs))


# ------------------------------------------------------------------------------- MLP models
class E2E(Policy):
    """Plain MLP ``z -> u`` (Levine et al.), Appendix B layer sizes."""

    name = "e2e"

    def __init__(self, hocbf: Any, in_features: int, **kwargs: Any) -> None:
        super().__init__(hocbf, in_features, **kwargs)
        self.net = StackedMLP(self.in_features, self.hidden, self.control_dim,
                              heads=self._net_heads(),
                              **{"dropout": self._dropout(), **self.net_options})

    def _net_heads(self) -> int:
        return 1

    def _dropout(self) -> float:
        return 0.0

    def _outputs(self, z: Tensor) -> Tensor:
        """``(M, N, q)`` network outputs of the features (see :meth:`Policy.run`)."""
        return self.net(z)

    def _combine(self, x: Tensor, u_ref: Tensor, hocbf: Any, for_loss: bool) -> Tensor:
        return u_ref[0] if u_ref.shape[0] == 1 else u_ref.mean(dim=0)

    def run(self, x: Tensor, z: Tensor, *, z_lower: Tensor | None = None, hocbf: Any = None,
            goals: Callable[[Tensor], Tensor] | None = None,
            control: Callable[[Tensor], Tensor] | Tensor | None = None,
            for_loss: bool = False) -> PolicyOutput:
        if isinstance(control, Tensor):
            raise TypeError(f"control must be a callable or None for {self.name!r} (a given "
                            f"reference control is for the BarrierNet models)")
        outputs = self._outputs(z)
        targets = None if goals is None else goals(outputs)
        u_ref = outputs if control is None else control(outputs if targets is None else targets)
        u = self._combine(x, u_ref, self.hocbf if hocbf is None else hocbf, for_loss)
        return PolicyOutput(u, u_ref if u_ref.shape[0] > 1 else None, u_ref, targets)

    def loss_of(self, out: PolicyOutput, err: Error) -> Tensor:
        # one member (dropout: the training pass), or the mean of the samples
        return err(out.u, self.fused_goal(out))


class MCDropout(E2E):
    """MLP with dropout (Gal and Ghahramani); ``heads`` dropout samples averaged at test time.

    Features ``(N, d)`` give one pass in the module's mode (training: dropout as a
    regulariser); features ``(S, N, d)`` give ``S`` dropout samples, masks on in any mode.

    Options:
        dropout: dropout probability after each hidden layer (default 0.1).
    """

    name = "e2e-mcd"
    defaults: ClassVar[dict[str, Any]] = {"dropout": 0.1}

    def _dropout(self) -> float:
        return float(self.options["dropout"])

    @property
    def input_copies(self) -> int:
        return self.heads

    def _outputs(self, z: Tensor) -> Tensor:
        if z.dim() == 2:
            return self.net(z)
        s, n, d = z.shape
        was_training = self.net.training
        self.net.train(True)  # MC dropout: masks stay active at test time
        try:
            return self.net(z.reshape(1, s * n, d)).reshape(s, n, -1)
        finally:
            self.net.train(was_training)


class DeepEnsemble(E2E):
    """Deep ensemble (Lakshminarayanan et al.): ``heads`` MLPs, averaged at test time.

    The members have independent initialisations and losses and see the same mini-batches;
    the summed loss gives each member exactly the gradient of its own MSE (and Adam is
    per-parameter), so this is independent training run in one batch.
    """

    name = "e2e-dr"

    def _net_heads(self) -> int:
        return self.heads

    @property
    def input_copies(self) -> int:
        return self.heads

    def loss_of(self, out: PolicyOutput, err: Error) -> Tensor:
        assert out.u_ref is not None
        return err(out.u_ref, out.goals).sum()


class DFB(E2E):
    """MLP trained without the QP, filtered at test time by a fixed HOCBF-QP (Pereira et al.).

    ``u = argmin ||u - u_net||^2`` s.t. the HOCBF constraints with constant penalties.

    Options:
        penalty: the constant value of every penalty ``p_i`` (default 1.0).
    """

    name = "dfb"
    uses_qp = True
    defaults: ClassVar[dict[str, Any]] = {"penalty": 1.0}

    def _combine(self, x: Tensor, u_ref: Tensor, hocbf: Any, for_loss: bool) -> Tensor:
        from ..qp import solve_qp

        if for_loss:  # trained without the QP: the loss reads the network's control only
            return u_ref[0]
        lower, top = self._penalties(x, hocbf)
        A, b = hocbf.rows(hocbf.terms(x, lower), top)
        return solve_qp(None, -u_ref[0], A, b)

    def _penalties(self, x: Tensor, hocbf: Any = None) -> tuple[Tensor | None, Tensor]:
        """The constant lower-order ``(N, J, m - 1)`` (or ``None``) and top ``(N, J)``."""
        hocbf = self.hocbf if hocbf is None else hocbf
        p = float(self.options["penalty"])
        batch, low = x.shape[0], hocbf.num_lower
        lower = None if low == 0 else x.new_full((batch, hocbf.num_constraints, low), p)
        return lower, x.new_full((batch, hocbf.num_constraints), p)

    def loss_of(self, out: PolicyOutput, err: Error) -> Tensor:
        assert out.u_ref is not None
        return err(out.u_ref[0], None if out.goals is None else out.goals[0])


# --------------------------------------------------------------------------- BarrierNets
class _ABNetPolicy(Policy):
    """Common part of the BarrierNet models: one :class:`abnet.nn.ABNet`.

    Options (passed to ``ABNet``): ``penalty_scale`` (default 4.0), ``learn_H`` (False),
    ``constant_lower`` (False: the lower-order penalties are a function of the observation;
    True: learned constants, which no input noise reaches), ``input_subsets`` (False; True:
    with several heads, head ``k`` reads the features without feature ``k mod d``, set to 0,
    the normalised mean: heads that attend to different parts of the observation; the
    shared lower-order branch reads all of it).
    """

    uses_qp = True
    lower = "shared"
    loss_needs_info = True
    defaults: ClassVar[dict[str, Any]] = {"penalty_scale": 4.0, "learn_H": False,
                                          "constant_lower": False, "input_subsets": False}

    def __init__(self, hocbf: Any, in_features: int, **kwargs: Any) -> None:
        super().__init__(hocbf, in_features, **kwargs)
        self.net = ABNet(
            hocbf, self.in_features, hidden=self.hidden, heads=self.heads, lower=self.lower,
            penalty_scale=float(self.options["penalty_scale"]),
            learn_H=bool(self.options["learn_H"]),
            constant_lower=bool(self.options["constant_lower"]), **self.net_options,
        )
        mask = None
        if self.options["input_subsets"] and self.heads > 1:
            mask = torch.ones(self.heads, self.in_features, dtype=self.net.theta.dtype)
            mask[torch.arange(self.heads), torch.arange(self.heads) % self.in_features] = 0.0
        # (not in the state dict: rebuilt from the option; None: every head reads all)
        self.register_buffer("input_mask", mask, persistent=False)

    @property
    def shared_lower(self) -> bool:
        """Whether the heads share one lower-order branch that reads its own features."""
        return self.net.lower_branch is not None and self.net.lower == "shared"

    @property
    def input_copies(self) -> int:
        # One copy per head, plus one for the shared lower-order branch.
        return self.heads + 1 if self.shared_lower and self.heads > 1 else self.heads

    def _split(self, zs: Tensor) -> tuple[Tensor, Tensor | None]:
        if zs.shape[0] == self.heads:
            return (zs if self.heads > 1 else zs[0]), None
        return zs[: self.heads], zs[-1]

    def head_inputs(self, z: Tensor, z_lower: Tensor | None = None) -> tuple[Tensor,
                                                                             Tensor | None]:
        """The net's ``(z, z_lower)`` for observations ``z`` (``(B, d)`` or ``(h, B, d)``).

        Unchanged without ``input_subsets``; with it, every head's copy masked by
        ``input_mask`` ``(h, d)`` (the features each head reads) and the lower branch reading
        the unmasked observation.
        """
        mask = self.input_mask
        if mask is None:
            return z, z_lower
        if z.dim() == 2:
            z_lower = z if z_lower is None else z_lower
            z = z.unsqueeze(0).expand(self.heads, -1, -1)
        elif z_lower is None and self.shared_lower:
            raise ValueError("input_subsets with per-head observations needs z_lower")
        return z * mask.to(z)[:, None, :], z_lower

    def _fuse(self, u: Tensor, info: Any) -> Tensor:
        return u

    def run(self, x: Tensor, z: Tensor, *, z_lower: Tensor | None = None, hocbf: Any = None,
            goals: Callable[[Tensor], Tensor] | None = None,
            control: Callable[[Tensor], Tensor] | Tensor | None = None,
            for_loss: bool = False) -> PolicyOutput:
        reference = _reference_of(goals, control)
        z, z_lower = self.head_inputs(z, z_lower)
        if for_loss and not self.loss_needs_info:
            return PolicyOutput(self.net(x, z, z_lower=z_lower, hocbf=hocbf,
                                         reference=reference))
        u, info = self.net(x, z, z_lower=z_lower, hocbf=hocbf, reference=reference,
                           return_info=True)
        return PolicyOutput(
            self._fuse(u, info), info.u_heads if self.heads > 1 else None, info.u_ref,
            None if goals is None else goals(info.outputs), info.weights, info,
        )

    def fused_goal(self, out: PolicyOutput) -> Tensor | None:
        if out.goals is None or out.members is None:
            return super().fused_goal(out)
        return torch.einsum("h,h...->...", out.weights, out.goals)


class BNet(_ABNetPolicy):
    """One BarrierNet head (Xiao et al.), trained on the MSE of its QP output."""

    name = "bnet"
    loss_needs_info = False  # its loss reads the fused control only

    def __init__(self, hocbf: Any, in_features: int, **kwargs: Any) -> None:
        if kwargs.get("heads", 1) != 1:
            raise ValueError(f"heads must be 1 for 'bnet', got {kwargs['heads']!r}")
        super().__init__(hocbf, in_features, **kwargs)

    def loss_of(self, out: PolicyOutput, err: Error) -> Tensor:
        return err(out.u, self.fused_goal(out))


class BNetUP(_ABNetPolicy):
    """``heads`` independent BarrierNets merged per control by the KDE mode (Wang et al.).

    Options: ``grid`` candidate points of the KDE mode search (default 64).
    """

    name = "bnet-up"
    lower = "per_head"
    defaults: ClassVar[dict[str, Any]] = {**_ABNetPolicy.defaults, "grid": 64}

    fused_goal = Policy.fused_goal  # the mean: the KDE mode is taken of the controls

    def _fuse(self, u: Tensor, info: Any) -> Tensor:
        if self.heads == 1:
            return info.u_heads[0]
        return kde_mode(info.u_heads, grid=int(self.options["grid"]))

    def loss_of(self, out: PolicyOutput, err: Error) -> Tensor:
        return err(_all_members(out), out.goals).sum()


class ABNetSC(_ABNetPolicy):
    """ABNet trained head by head, then tied and fused by eq. (10) (Algorithm 1).

    Before :meth:`finalize` every head has its own lower-order branch and its own loss
    (independent training in one batch, as for ``e2e-dr``); :meth:`finalize` keeps head 0's
    branch for all heads (``tie="first"``) and sets ``w_k ∝ 1 / l_k`` from each tied head's
    validation MSE. (The driving ABNet-sc is an :class:`ABNetOneShot` that
    :func:`abnet.models.merge_driving` makes of two trained ABNets, Theorem 3.2.)
    """

    name = "abnet-sc"

    lower = "per_head"

    def __init__(self, hocbf: Any, in_features: int, *, finalized: bool = False,
                 **kwargs: Any) -> None:
        super().__init__(hocbf, in_features, **kwargs)
        if finalized:
            self.mark_finalized()

    def mark_finalized(self) -> None:
        """Tie every head to head 0's lower-order branch (Algorithm 1, ``tie="first"``)."""
        if self.net.lower == "per_head":
            self.net = tie_lower(self.net, "first")
        self.finalized = True

    def loss_of(self, out: PolicyOutput, err: Error) -> Tensor:
        return err(_all_members(out), out.goals).sum()

    def finalize(self, x: Tensor, z: Tensor, u_star: Tensor) -> dict[str, Any]:
        self.mark_finalized()
        with torch.no_grad():
            losses = self.member_losses(x, z, u_star)
        if losses is None:  # one head: nothing to fuse
            return {"head_losses": []}
        w = self.net.set_weights_from_losses(losses.clamp_min(1e-12))  # eq. (10)
        return {"head_losses": losses.tolist(), "weights": w.tolist()}


class ABNetOneShot(_ABNetPolicy):
    """ABNet trained in one shot (Sec. 3.2).

    Loss: ``err(u) + aux * (mean_k err(u_k) + mean_k err(u_ref,k))``; where the members'
    outputs have goals (driving's targets), ``err(u)`` is taken against the goals fused by the
    fusion weights and the members' terms against their own goals, which stand for the
    reference terms.

    Options: ``aux`` weight of the auxiliary losses (default 1.0).
    """

    name = "abnet"
    defaults: ClassVar[dict[str, Any]] = {**_ABNetPolicy.defaults, "aux": 1.0}

    def loss_of(self, out: PolicyOutput, err: Error) -> Tensor:
        aux = float(self.options["aux"])
        total = err(out.u, self.fused_goal(out))
        if aux > 0:
            extra = err(_all_members(out), out.goals).mean()
            if out.goals is None:
                assert out.u_ref is not None
                extra = extra + err(out.u_ref, None).mean()
            total = total + aux * extra
        return total


# --------------------------------------------------------------------------------- registry
@dataclass(frozen=True)
class ModelSpec:
    """A registry entry.

    Attributes:
        name: registry key (``--model``).
        label: the paper's name.
        factory: the :class:`Policy` subclass.
        default_heads: heads when not given.
        certified: whether the paper marks the model as having theoretical guarantees.
    """

    name: str
    label: str
    factory: Callable[..., Policy]
    default_heads: int
    certified: bool


MODELS: dict[str, ModelSpec] = {
    spec.name: spec
    for spec in (
        ModelSpec("e2e", "E2E", E2E, 1, False),
        ModelSpec("e2e-mcd", "E2Es-MCD", MCDropout, 10, False),
        ModelSpec("e2e-dr", "E2Es-DR", DeepEnsemble, 10, False),
        ModelSpec("dfb", "DFB", DFB, 1, True),
        ModelSpec("bnet", "BNet", BNet, 1, True),
        ModelSpec("bnet-up", "BNet-UP", BNetUP, 10, False),
        ModelSpec("abnet", "ABNet", ABNetOneShot, 10, True),
        ModelSpec("abnet-sc", "ABNet-sc", ABNetSC, 10, True),
    )
}


def model_names() -> tuple[str, ...]:
    """The registry keys, in the paper's table order."""
    return tuple(MODELS)


def build_policy(
    name: str,
    hocbf: Any,
    in_features: int,
    *,
    hidden: Sequence[int],
    heads: int | None = None,
    options: dict[str, Any] | None = None,
    finalized: bool = False,
) -> Policy:
    """Build a benchmark model by registry name.

    Args:
        name: one of :func:`model_names`.
        hocbf: the task's HOCBF.
        in_features: observation size.
        hidden: hidden layer sizes.
        heads: heads / members (default: the spec's ``default_heads``).
        options: model-specific options (see the classes).
        finalized: rebuild the post-:meth:`Policy.finalize` architecture (for loading a
            finished checkpoint).

    Returns:
        The :class:`Policy`.
    """
    if name not in MODELS:
        raise ValueError(f"model must be one of {', '.join(MODELS)}, got {name!r}")
    spec = MODELS[name]
    kwargs: dict[str, Any] = {
        "hidden": hidden, "heads": spec.default_heads if heads is None else heads,
        **(options or {}),
    }
    if spec.factory is ABNetSC:
        kwargs["finalized"] = finalized
    policy = spec.factory(hocbf, in_features, **kwargs)
    policy.finalized = finalized
    return policy
