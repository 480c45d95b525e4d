"""Vision backbones of the driving models (Appendix B.3): per-member CNNs and LSTMs, stacked.

``h`` members' CNN weights are stacked in one grouped convolution per layer; on the CPU they
run member by member over slices of those weights (faster there, see :class:`GroupedCNN`),
elsewhere as the grouped convolution. The LSTMs are batched products over stacked weights
(as :class:`~abnet.nn.StackedMLP` does for MLPs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["CNN_LAYERS", "DROPOUT", "LSTM_SIZE", "POOLS", "STRATEGIES", "GroupedCNN",
           "StackedLSTM"]

# Appendix B.3: [in, out, kernel, stride, padding] per convolution.
CNN_LAYERS: tuple[tuple[int, int, int, int, int], ...] = (
    (3, 24, 5, 2, 2), (24, 36, 5, 2, 2), (36, 48, 3, 2, 1), (48, 64, 3, 1, 1), (64, 64, 3, 1, 1),
)
LSTM_SIZE = 64
DROPOUT = 0.3  # Appendix B.3 and the authors' code
POOLS = ("max", "width", "flatten")
STRATEGIES = ("auto", "grouped", "members")
# "auto" runs head by head on the CPU from this many frames per call: below it the grouped
# convolution is faster (measured, 10 heads in eval mode, 1 thread: 0.019 vs 0.022 s at 2
# frames, 0.16 vs 0.13 s at 8, 0.92 vs 0.48 s at 32)
MEMBER_MIN_BATCH = 8


class GroupedCNN(nn.Module):
    """``heads`` CNNs (Appendix B.3 layers) evaluated as one grouped convolution per layer.

    Head ``k``'s layer ``i`` is the ``k``-th group of a ``Conv2d(heads * in_i, heads * out_i,
    groups=heads)``, so it computes exactly what a separate ``Conv2d(in_i, out_i)`` with
    weight ``conv_i.weight[k * out_i:(k + 1) * out_i]`` would. Inputs are kept in channels-last
    memory order, where the CPU convolution kernels are several times faster.

    How the heads are computed (``strategy``; the parameters and results are the same, to
    float rounding): ``"grouped"``, one grouped convolution (and one batch norm, ReLU and
    dropout) per layer over all heads; ``"members"``, head by head, each layer one plain
    convolution on that head's slice of the same weights (and its slice of the norm); the
    default ``"auto"`` takes ``"members"`` for CPU inputs of at least
    :data:`MEMBER_MIN_BATCH` frames and ``"grouped"`` otherwise. On the
    CPU the member-by-member pass is faster (``benchmarks/driving_step.py --strategies``): a
    head's activations (e.g. 24 x 23 x 78 floats per frame after the first layer) stay in the
    cache while its layer runs, where the grouped pass streams all heads' (ten times as
    large) through memory, and the convolution kernels for one group are faster than the
    grouped ones. With dropout, the heads' masks are drawn per head instead of in one draw:
    same distribution, other draws than ``"grouped"`` for the same seed.

    The last feature map ``(C, H', W')`` of each head is pooled to its features by ``pool``:
    ``"max"`` over height and width (``C`` features, as the authors' driving CNN),
    ``"width"`` over height only (``C * W'``, column order kept), ``"flatten"`` none
    (``C * H' * W'``).

    Args:
        heads: number of CNNs.
        layers: ``(in, out, kernel, stride, padding)`` per layer.
        dropout: dropout after every ReLU.
        image_shape: ``(H, W)`` of the input frames.
        pool: ``"max"``, ``"width"`` or ``"flatten"``.
        batch_norm: a ``BatchNorm2d`` between every convolution and its ReLU (per head:
            the normalised channels of a grouped convolution are its heads' channels), as
            in the authors' driving CNN. Without it, dropout 0.3 after every layer keeps the
            CNN from learning anything (``benchmarks/driving_probe.py``).
        strategy: ``"auto"``, ``"grouped"`` or ``"members"`` (see above; also settable as the
            attribute ``strategy``).
    """

    def __init__(
        self,
        heads: int,
        *,
        layers: Sequence[Sequence[int]] = CNN_LAYERS,
        dropout: float = DROPOUT,
        image_shape: tuple[int, int] = (45, 155),
        pool: str = "flatten",
        batch_norm: bool = False,
        strategy: str = "auto",
    ) -> None:
        super().__init__()
        if isinstance(heads, bool) or not isinstance(heads, int) or heads < 1:
            raise ValueError(f"heads must be a positive int, got {heads!r}")
        if pool not in POOLS:
            raise ValueError(f"pool must be one of {POOLS}, got {pool!r}")
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        self.heads = heads
        self.strategy = strategy
        self.pool = pool
        self.layers = tuple(tuple(int(v) for v in layer) for layer in layers)
        self.convs = nn.ModuleList(
            nn.Conv2d(heads * i, heads * o, k, s, p, groups=heads)
            for i, o, k, s, p in self.layers
        )
        self.norms = nn.ModuleList(
            nn.BatchNorm2d(heads * o) if batch_norm else nn.Identity()
            for _, o, _, _, _ in self.layers
        )
        # In place on the fresh convolution / batch-norm output (neither backward reads it; ReLU's
        # reads its own output): the same values and gradients, one feature map less per layer.
        self.act = nn.ReLU(inplace=True)
        self.drop = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        h, w = image_shape
        for _, _, k, s, p in self.layers:
            h, w = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
        self.out_shape = (self.layers[-1][1], h, w)
        self.stride = math.prod(layer[3] for layer in self.layers)

    @property
    def out_features(self) -> int:
        """Feature size per head after ``pool``.

        For 45 x 155 frames: 64 for ``"max"``, 64 x 20 for ``"width"``, 64 x 6 x 20 for
        ``"flatten"``.
        """
        c, h, w = self.out_shape
        return {"max": c, "width": c * w, "flatten": c * h * w}[self.pool]

    def _check(self, images: Tensor) -> None:
        if images.dim() != 5 or images.shape[0] != self.heads:
            raise ValueError(
                f"images must have shape ({self.heads}, B, 3, H, W), got {tuple(images.shape)}"
            )

    def _by_member(self, images: Tensor) -> bool:
        """Whether this call runs head by head (``strategy``; ``"auto"``: see the class)."""
        if self.strategy == "auto":
            return images.device.type == "cpu" and images.shape[1] >= MEMBER_MIN_BATCH
        return self.strategy == "members"

    def _grouped_map(self, images: Tensor) -> Tensor:
        h, b = images.shape[:2]
        x = images.transpose(0, 1).reshape(b, h * images.shape[2], *images.shape[3:])
        x = x.contiguous(memory_format=torch.channels_last)
        for conv, norm in zip(self.convs, self.norms, strict=True):
            x = self.drop(self.act(norm(conv(x))))
        return x

    @staticmethod
    def _norm(norm: nn.Module, x: Tensor, rows: slice) -> Tensor:
        """``norm`` (a ``BatchNorm2d`` over every head's channels) on one head's ``rows``.

        What ``nn.BatchNorm2d.forward`` computes for those channels; its counter
        ``num_batches_tracked`` moves once per call of :meth:`member_maps`, not here.
        """
        if not isinstance(norm, nn.BatchNorm2d):
            return norm(x)
        momentum = 0.0 if norm.momentum is None else norm.momentum
        if norm.training and norm.track_running_stats and norm.momentum is None:
            assert norm.num_batches_tracked is not None
            momentum = 1.0 / float(norm.num_batches_tracked)
        use_batch = norm.training or norm.running_mean is None
        track = not norm.training or norm.track_running_stats
        mean = norm.running_mean[rows] if norm.running_mean is not None and track else None
        var = norm.running_var[rows] if norm.running_var is not None and track else None
        weight = None if norm.weight is None else norm.weight[rows]
        bias = None if norm.bias is None else norm.bias[rows]
        return F.batch_norm(x, mean, var, weight, bias, use_batch, momentum, norm.eps)

    def member_maps(self, images: Tensor) -> list[Tensor]:
        """The last feature map of every head, computed head by head (``"members"``).

        Args:
            images: ``(heads, B, 3, H, W)``, head ``k`` sees ``images[k]``.

        Returns:
            ``heads`` maps ``(B, C, H', W')`` (channels-last memory), head ``k``'s first.
        """
        self._check(images)
        for norm in self.norms:  # what nn.BatchNorm2d.forward counts, once per call
            if isinstance(norm, nn.BatchNorm2d) and norm.training and (
                norm.track_running_stats and norm.num_batches_tracked is not None
            ):
                norm.num_batches_tracked.add_(1)
        h = self.heads
        # per layer: the heads' weight and bias slices (one split each: one gradient node)
        split = []
        for conv in self.convs:
            per = conv.out_channels // h
            split.append((conv.weight.split(per), conv.bias.split(per), per))
        same = images.stride(0) == 0  # every head reads the same frames (an expanded view)
        first = images[0].contiguous(memory_format=torch.channels_last) if same else None
        out = []
        for k in range(h):
            x = first if first is not None else images[k].contiguous(
                memory_format=torch.channels_last)
            for conv, norm, (weights, biases, per) in zip(self.convs, self.norms, split,
                                                          strict=True):
                x = F.conv2d(x, weights[k], biases[k], conv.stride, conv.padding)
                x = self.drop(self.act(self._norm(norm, x, slice(k * per, (k + 1) * per))))
            out.append(x)
        return out

    def feature_map(self, images: Tensor) -> Tensor:
        """The last feature map of every head, before pooling.

        Args:
            images: ``(heads, B, 3, H, W)``, head ``k`` sees ``images[k]``.

        Returns:
            ``(B, heads * C, H', W')`` (channels-last memory), head ``k``'s channels are
            ``[k * C, (k + 1) * C)``.
        """
        self._check(images)
        if self.heads > 1 and self._by_member(images):
            return torch.cat(self.member_maps(images), dim=1)
        return self._grouped_map(images)

    def _pool(self, x: Tensor) -> Tensor:
        """``(B, C', H', W')`` -> ``(B, C', ...)`` pooled as ``pool`` says."""
        if self.pool == "max":
            return x.amax(dim=(2, 3))
        if self.pool == "width":
            return x.amax(dim=2)
        return x

    def forward(self, images: Tensor) -> Tensor:
        """Pooled features of every head.

        Args:
            images: ``(heads, B, 3, H, W)``, head ``k`` sees ``images[k]``.

        Returns:
            ``(heads, B, out_features)``.
        """
        self._check(images)
        b, h = images.shape[1], self.heads
        if h > 1 and self._by_member(images):
            return torch.stack([self._pool(x).reshape(b, -1) for x in self.member_maps(images)])
        return self._pool(self._grouped_map(images)).reshape(b, h, -1).transpose(0, 1)


class StackedLSTM(nn.Module):
    """``heads`` independent one-layer LSTMs stored as stacked tensors.

    Gates follow ``nn.LSTM`` (input, forget, cell, output); the input projection of all time
    steps is one batched product, the recurrence one batched product per step.

    Args:
        heads: number of LSTMs.
        in_features: input size.
        hidden: state size (64 in Appendix B.3).
    """

    def __init__(self, heads: int, in_features: int, hidden: int = LSTM_SIZE) -> None:
        super().__init__()
        self.heads, self.in_features, self.hidden = heads, in_features, hidden
        self.weight_ih = nn.Parameter(torch.empty(heads, in_features, 4 * hidden))
        self.weight_hh = nn.Parameter(torch.empty(heads, hidden, 4 * hidden))
        self.bias = nn.Parameter(torch.empty(heads, 1, 4 * hidden))
        bound = 1.0 / math.sqrt(hidden)  # nn.LSTM's initialisation
        with torch.no_grad():
            for p in (self.weight_ih, self.weight_hh, self.bias):
                p.uniform_(-bound, bound)

    def forward(
        self, x: Tensor, state: tuple[Tensor, Tensor] | None = None
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """Run every LSTM over a sequence.

        Args:
            x: ``(heads, B, T, in)``.
            state: ``(h, c)``, each ``(heads, B, hidden)``; zeros when ``None``.

        Returns:
            outputs ``(heads, B, T, hidden)`` and the final ``(h, c)``.
        """
        heads, b, t, _ = x.shape
        if state is None:
            zero = x.new_zeros(heads, b, self.hidden)
            state = (zero, zero)
        h, c = state
        gates_x = torch.baddbmm(self.bias, x.reshape(heads, b * t, -1), self.weight_ih)
        gates_x = gates_x.reshape(heads, b, t, -1)
        outs = []
        for step in range(t):
            gates = gates_x[:, :, step] + torch.bmm(h, self.weight_hh)
            i, f, g, o = gates.chunk(4, dim=-1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
            outs.append(h)
        return torch.stack(outs, dim=2), (h, c)
