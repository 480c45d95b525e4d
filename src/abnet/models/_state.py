"""The benchmark models of Sec. 4 as one registry: ``build_policy("abnet", ...)``.

Every model is a :class:`Policy`: an ``nn.Module`` that maps the true state ``x`` (used only
by HOCBF constraints) and the normalised observation ``z`` to a control, knows its training
loss, and says how many noisy input copies it consumes at test time (one per head, ensemble
member or dropout sample; see :attr:`Policy.input_copies`).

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

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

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
    """A policy's control and, when it has several members, every member's control.

    Attributes:
        u: ``(B, q)`` the control applied to the system.
        members: ``(M, B, q)`` per head / ensemble member / dropout sample, or ``None``.
    """

    u: Tensor
    members: Tensor | None = None


def _mse(pred: Tensor, target: Tensor) -> Tensor:
    return (pred - target).square().mean()


def _per_member_mse(pred: Tensor, target: Tensor) -> Tensor:
    """``(M, B, q)`` vs ``(B, q)`` -> ``(M,)``."""
    return (pred - target.unsqueeze(0)).square().mean(dim=(1, 2))


class Policy(nn.Module):
    """Base class of the benchmark models.

    Subclasses set ``name`` and implement :meth:`act` and :meth:`loss`.

    Args:
        hocbf: the task's ``abnet.cbf.HOCBF`` (true-state constraints).
        in_features: observation size.
        hidden: hidden layer sizes of each MLP (Appendix B).
        heads: heads / ensemble members / dropout samples.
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
        self.options = {**self.defaults, **options}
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

    def act(self, x: Tensor, z: Tensor) -> PolicyOutput:
        """Control for states ``x`` (B, n) and observations ``z`` (B, d) or (copies, B, d)."""
        raise NotImplementedError

    def forward(self, x: Tensor, z: Tensor) -> Tensor:
        """``act(x, z).u``: the ``(B, q)`` control."""
        return self.act(x, z).u

    def loss(self, x: Tensor, z: Tensor, u_star: Tensor) -> Tensor:
        """Scalar training loss on a batch (x (B, n), z (B, d), labels (B, q))."""
        raise NotImplementedError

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


# ------------------------------------------------------------------------------- MLP models
class E2E(Policy):
    """Plain MLP ``z -> u`` (Levine et al.), Appendix B layer sizes."""

    name = "e2e"

    def __init__(self, hocbf: Any, in_features: int, **kwargs: Any) -> None:
        super().__init__(hocbf, in_features, **kwargs)
        self.net = StackedMLP(self.in_features, self.hidden, self.control_dim,
                              heads=self._net_heads(), dropout=self._dropout())

    def _net_heads(self) -> int:
        return 1

    def _dropout(self) -> float:
        return 0.0

    def act(self, x: Tensor, z: Tensor) -> PolicyOutput:
        return PolicyOutput(self.net(self._copies(z))[0])

    def loss(self, x: Tensor, z: Tensor, u_star: Tensor) -> Tensor:
        return _mse(self.net(z)[0], u_star)


class MCDropout(E2E):
    """MLP with dropout (Gal and Ghahramani); ``heads`` dropout samples averaged at test time.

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

    def act(self, x: Tensor, z: Tensor) -> PolicyOutput:
        zs = self._copies(z)
        s, b, d = zs.shape
        was_training = self.net.training
        self.net.train(True)  # MC dropout: masks stay active at test time
        try:
            samples = self.net(zs.reshape(1, s * b, d))[0].reshape(s, b, -1)
        finally:
            self.net.train(was_training)
        return PolicyOutput(samples.mean(dim=0), samples)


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

    def act(self, x: Tensor, z: Tensor) -> PolicyOutput:
        members = self.net(self._copies(z))
        return PolicyOutput(members.mean(dim=0), members)

    def loss(self, x: Tensor, z: Tensor, u_star: Tensor) -> Tensor:
        return _per_member_mse(self.net(z), u_star).sum()


class DFB(E2E):
    """MLP trained without the QP, filtered at test time by a fixed HOCBF-QP (Pereira et al.).

    ``u = argmin ||u - u_net||^2`` s.t. the HOCBF constraints with constant penalties.

    Options:
        penalty: the constant value of every penalty ``p_i`` (default 1.0).
    """

    name = "dfb"
    uses_qp = True
    defaults: ClassVar[dict[str, Any]] = {"penalty": 1.0}

    def _penalties(self, x: Tensor) -> tuple[Tensor | None, Tensor]:
        p = float(self.options["penalty"])
        batch = x.shape[0]
        low = self.hocbf.num_lower
        lower = None if low == 0 else x.new_full((batch, self.hocbf.num_constraints, low), p)
        top = x.new_full((batch, self.hocbf.num_constraints), p)
        return lower, top

    def act(self, x: Tensor, z: Tensor) -> PolicyOutput:
        from ..qp import solve_qp

        u_net = self.net(self._copies(z))[0]
        lower, top = self._penalties(x)
        A, b = self.hocbf.rows(self.hocbf.terms(x, lower), top)
        return PolicyOutput(solve_qp(None, -u_net, A, b))


# --------------------------------------------------------------------------- BarrierNets
class _ABNetPolicy(Policy):
    """Common part of the BarrierNet models: one :class:`abnet.nn.ABNet`.

    Options (passed to ``ABNet``): ``penalty_scale`` (default 4.0), ``learn_H`` (False).
    """

    uses_qp = True
    lower = "shared"
    defaults: ClassVar[dict[str, Any]] = {"penalty_scale": 4.0, "learn_H": False}

    def __init__(self, hocbf: Any, in_features: int, **kwargs: Any) -> None:
        super().__init__(hocbf, in_features, **kwargs)
        self.net = ABNet(
            hocbf, self.in_features, hidden=self.hidden, heads=self.heads, lower=self.lower,
            penalty_scale=float(self.options["penalty_scale"]),
            learn_H=bool(self.options["learn_H"]),
        )

    @property
    def input_copies(self) -> int:
        # One copy per head, plus one for the shared lower-order branch.
        shared_branch = self.net.lower_branch is not None and self.net.lower == "shared"
        return self.heads + 1 if shared_branch and self.heads > 1 else self.heads

    def _run(self, x: Tensor, z: Tensor) -> tuple[Tensor, Any]:
        zs = self._copies(z)
        if zs.shape[0] == self.heads:
            return self.net(x, zs if self.heads > 1 else zs[0], return_info=True)
        return self.net(x, zs[: self.heads], z_lower=zs[-1], return_info=True)

    def act(self, x: Tensor, z: Tensor) -> PolicyOutput:
        u, info = self._run(x, z)
        return PolicyOutput(u, info.u_heads if self.heads > 1 else None)


class BNet(_ABNetPolicy):
    """One BarrierNet head (Xiao et al.), trained on the MSE of its QP output."""

    name = "bnet"

    def __init__(self, hocbf: Any, in_features: int, **kwargs: Any) -> None:
        if kwargs.get("heads", 1) != 1:
            raise ValueError(f"heads must be 1 for 'bnet', got {kwargs['heads']!r}")
        super().__init__(hocbf, in_features, **kwargs)

    def loss(self, x: Tensor, z: Tensor, u_star: Tensor) -> Tensor:
        return _mse(self.net(x, z), u_star)


class BNetUP(_ABNetPolicy):
    """``heads`` independent BarrierNets merged per control by the KDE mode (Wang et al.).

    Options: ``grid`` candidate points of the KDE mode search (default 64).
    """

    name = "bnet-up"
    lower = "per_head"
    defaults: ClassVar[dict[str, Any]] = {**_ABNetPolicy.defaults, "grid": 64}

    def act(self, x: Tensor, z: Tensor) -> PolicyOutput:
        _, info = self._run(x, z)
        if self.heads == 1:
            return PolicyOutput(info.u_heads[0])
        grid = int(self.options["grid"])
        return PolicyOutput(kde_mode(info.u_heads, grid=grid), info.u_heads)

    def loss(self, x: Tensor, z: Tensor, u_star: Tensor) -> Tensor:
        _, info = self.net(x, z, return_info=True)
        return _per_member_mse(info.u_heads, u_star).sum()


class ABNetSC(_ABNetPolicy):
    """ABNet trained head by head, then tied and fused by eq. (10) (Algorithm 1).

    Before :meth:`finalize` every head has its own lower-order branch and its own loss
    (independent training in one batch, as for ``e2e-dr``); :meth:`finalize` keeps head 0's
    branch for all heads (``tie="first"``) and sets ``w_k ∝ 1 / l_k`` from each tied head's
    validation MSE.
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

    def loss(self, x: Tensor, z: Tensor, u_star: Tensor) -> Tensor:
        _, info = self.net(x, z, return_info=True)
        return _per_member_mse(info.u_heads, u_star).sum()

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

    Loss: ``MSE(u) + aux * (mean_k MSE(u_k) + mean_k MSE(u_ref,k))``.

    Options: ``aux`` weight of the auxiliary losses (default 1.0).
    """

    name = "abnet"
    defaults: ClassVar[dict[str, Any]] = {**_ABNetPolicy.defaults, "aux": 1.0}

    def loss(self, x: Tensor, z: Tensor, u_star: Tensor) -> Tensor:
        aux = float(self.options["aux"])
        u, info = self.net(x, z, return_info=True)
        total = _mse(u, u_star)
        if aux > 0:
            total = total + aux * (
                _per_member_mse(info.u_heads, u_star).mean()
                + _per_member_mse(info.u_ref, u_star).mean()
            )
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
