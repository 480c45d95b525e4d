"""Many small MLPs evaluated together: weights stacked on a head dimension."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

__all__ = ["StackedMLP"]

# A shared input of at most this many rows is expanded over the heads (one batched product);
# more rows go through one (B, in) x (in, h * out) product (faster from a few dozen rows).
_SHARED_MAX_EXPAND = 16


class StackedMLP(nn.Module):
    """``heads`` independent MLPs whose layers are stored as stacked tensors.

    Layer ``i`` holds ``weight_i`` of shape ``(heads, in_i, out_i)`` and ``bias_i`` of shape
    ``(heads, 1, out_i)``; one forward pass evaluates every head with batched matrix
    products (``torch.baddbmm``), so the cost of ``heads`` MLPs is a few large kernels
    rather than a Python loop. Head ``k`` computes exactly what an ``nn.Sequential`` of
    ``nn.Linear`` layers with weights ``weight_i[k].T`` and biases ``bias_i[k, 0]`` would.

    Each head is initialised like ``nn.Linear``'s default: weights and biases uniform in
    ``[-1/sqrt(in_i), 1/sqrt(in_i)]`` (the bound ``kaiming_uniform_(a=sqrt(5))`` gives).

    Args:
        in_features: input size.
        hidden: hidden layer sizes (may be empty: one affine layer).
        out_features: output size.
        heads: number of MLPs.
        activation: module class (or zero-argument factory) applied after every hidden
            layer, e.g. ``nn.ReLU`` or ``nn.Tanh``. An ``nn.ReLU`` is set to run in place
            on each layer's output (which nothing else holds).
        dropout: dropout probability after every hidden activation (0 disables it).
        dtype: parameter dtype (default: torch's default dtype).
        device: parameter device.

    Example:
        >>> mlp = StackedMLP(5, (16, 8), 3, heads=4)
        >>> mlp(torch.zeros(10, 5)).shape
        torch.Size([4, 10, 3])
        >>> mlp(torch.zeros(4, 10, 5)).shape
        torch.Size([4, 10, 3])
    """

    def __init__(
        self,
        in_features: int,
        hidden: Sequence[int],
        out_features: int,
        *,
        heads: int,
        activation: Callable[[], nn.Module] = nn.ReLU,
        dropout: float = 0.0,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        hidden = tuple(hidden)
        for name, value in (("in_features", in_features), ("out_features", out_features),
                            ("heads", heads)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        for size in hidden:
            if isinstance(size, bool) or not isinstance(size, int) or size < 1:
                raise ValueError(f"hidden must be a sequence of positive ints, got {hidden!r}")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout!r}")
        self.in_features = in_features
        self.hidden = hidden
        self.out_features = out_features
        self.heads = heads
        self.dropout = dropout
        self._activation_factory = activation
        self.act = activation()
        if type(self.act) is nn.ReLU:
            # In place on the fresh layer output: same values and gradients (ReLU's backward
            # reads its output), one (heads, B, out) allocation less per layer. ABNet-100's
            # training step on 2 threads: ~10% faster (benchmarks/manipulator_threads.py).
            self.act.inplace = True
        self.drop = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        sizes = (in_features, *hidden, out_features)
        factory = {"dtype": dtype, "device": device}
        self.weights = nn.ParameterList(
            nn.Parameter(torch.empty(heads, n_in, n_out, **factory))
            for n_in, n_out in zip(sizes[:-1], sizes[1:], strict=True)
        )
        self.biases = nn.ParameterList(
            nn.Parameter(torch.empty(heads, 1, n_out, **factory)) for n_out in sizes[1:]
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Re-draw every head's parameters with ``nn.Linear``'s default distribution."""
        with torch.no_grad():
            for weight, bias in zip(self.weights, self.biases, strict=True):
                bound = 1.0 / math.sqrt(weight.shape[1])
                weight.uniform_(-bound, bound)
                bias.uniform_(-bound, bound)

    def forward(self, z: Tensor) -> Tensor:
        """Evaluate every head.

        Args:
            z: ``(B, in_features)`` input shared by all heads, or
                ``(heads, B, in_features)`` with one input per head.

        Returns:
            ``(heads, B, out_features)``; slice ``[k]`` is head ``k``'s output.
        """
        shared = z.dim() == 2 and z.shape[-1] == self.in_features
        if not shared and not (
            z.dim() == 3 and z.shape[0] == self.heads and z.shape[-1] == self.in_features
        ):
            raise ValueError(
                f"z must have shape (B, {self.in_features}) or ({self.heads}, B, "
                f"{self.in_features}), got {tuple(z.shape)}"
            )
        weights = self.weights._parameters.values()  # (the ParameterLists' own order)
        biases = self.biases._parameters.values()
        last = len(weights) - 1
        relu = type(self.act) is nn.ReLU and not self.act._forward_hooks \
            and not self.act._forward_pre_hooks
        for i, (weight, bias) in enumerate(zip(weights, biases, strict=True)):
            if i == 0 and shared and z.shape[0] > _SHARED_MAX_EXPAND:
                # A shared input meets all heads' first layers in one (B, in) x (in, h*out)
                # product instead of a batched product over an expanded input.
                z = torch.einsum("bi,hio->hbo", z, weight) + bias
            else:
                if i == 0 and shared:  # (a few rows: one batched product, no einsum plan)
                    z = z.expand(self.heads, *z.shape)
                z = torch.baddbmm(bias, z, weight)  # z_k <- b_k + z_k W_k for every head k
            if i < last:
                # (the in-place ReLU called directly: the module call costs more than it
                # at a few rows)
                z = torch.relu_(z) if relu else self.act(z)
                if self.dropout > 0:
                    z = self.drop(z)
        return z

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, hidden={self.hidden}, "
            f"out_features={self.out_features}, heads={self.heads}, dropout={self.dropout}"
        )

    def same_shape(self, other: StackedMLP) -> bool:
        """Whether ``other`` has the same layer sizes (any number of heads)."""
        return (
            self.in_features == other.in_features
            and self.hidden == other.hidden
            and self.out_features == other.out_features
        )

    @classmethod
    def stack(cls, mlps: Sequence[StackedMLP], index: Sequence[int] | None = None) -> StackedMLP:
        """Concatenate the heads of several stacked MLPs into a new one (copies parameters).

        Args:
            mlps: models with identical layer sizes, dtype and device; the activation and
                dropout of the first are used.
            index: optional head indices into the concatenation to keep (in this order).

        Returns:
            A ``StackedMLP`` whose heads are ``mlps[0]``'s heads, then ``mlps[1]``'s, ...
            (or the selected ones), with parameters detached from the inputs.
        """
        if len(mlps) == 0:
            raise ValueError("mlps must hold at least one StackedMLP, got an empty sequence")
        first = mlps[0]
        for other in mlps[1:]:
            if not first.same_shape(other):
                raise ValueError(
                    "StackedMLP.stack needs identical layer sizes, got "
                    f"({first.in_features}, {first.hidden}, {first.out_features}) and "
                    f"({other.in_features}, {other.hidden}, {other.out_features})"
                )
        weights = [torch.cat([m.weights[i].detach() for m in mlps]) for i in
                   range(len(first.weights))]
        biases = [torch.cat([m.biases[i].detach() for m in mlps]) for i in
                  range(len(first.biases))]
        if index is not None:
            index_t = torch.as_tensor(list(index), dtype=torch.long, device=weights[0].device)
            weights = [w[index_t] for w in weights]
            biases = [b[index_t] for b in biases]
        heads = weights[0].shape[0]
        # Building a throw-away initialisation must not advance the caller's RNG.
        with torch.random.fork_rng(devices=[]):
            out = cls(
                first.in_features, first.hidden, first.out_features, heads=heads,
                activation=first._activation_factory, dropout=first.dropout,
                dtype=weights[0].dtype, device=weights[0].device,
            )
        with torch.no_grad():
            for p, w in zip(out.weights, weights, strict=True):
                p.copy_(w)
            for p, b in zip(out.biases, biases, strict=True):
                p.copy_(b)
        out.train(first.training)
        return out
