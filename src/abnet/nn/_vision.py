"""Vision backbones of the driving models (Appendix B.3): per-member CNNs and LSTMs, stacked.

``h`` members run as one computation: the CNNs as one grouped convolution per layer over the
member-stacked images, the LSTMs as batched products over stacked weights (as
:class:`~abnet.nn.StackedMLP` does for MLPs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["CNN_LAYERS", "DROPOUT", "LSTM_SIZE", "POOLS", "GroupedCNN", "StackedLSTM"]

# Appendix B.3: [in, out, kernel, stride, padding] per convolution.
CNN_LAYERS: tuple[tuple[int, int, int, int, int], ...] = (
    (3, 24, 5, 2, 2), (24, 36, 5, 2, 2), (36, 48, 3, 2, 1), (48, 64, 3, 1, 1), (64, 64, 3, 1, 1),
)
LSTM_SIZE = 64
DROPOUT = 0.3  # Appendix B.3 and the authors' code
POOLS = ("max", "width", "flatten")


class GroupedCNN(nn.Module):
    """``heads`` CNNs (Appendix B.3 layers) evaluated as one grouped convolution per layer.

    Head ``k``'s layer ``i`` is the ``k``-th group of a ``Conv2d(heads * in_i, heads * out_i,
    groups=heads)``, so it computes exactly what a separate ``Conv2d(in_i, out_i)`` with
    weight ``conv_i.weight[k * out_i:(k + 1) * out_i]`` would. Inputs are kept in channels-last
    memory order, where the CPU grouped-convolution kernels are several times faster.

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
    ) -> None:
        super().__init__()
        if isinstance(heads, bool) or not isinstance(heads, int) or heads < 1:
            raise ValueError(f"heads must be a positive int, got {heads!r}")
        if pool not in POOLS:
            raise ValueError(f"pool must be one of {POOLS}, got {pool!r}")
        self.heads = heads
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
        self.act = nn.ReLU()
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

    def feature_map(self, images: Tensor) -> Tensor:
        """The last feature map of every head, before pooling.

        Args:
            images: ``(heads, B, 3, H, W)``, head ``k`` sees ``images[k]``.

        Returns:
            ``(B, heads * C, H', W')`` (channels-last memory), head ``k``'s channels are
            ``[k * C, (k + 1) * C)``.
        """
        if images.dim() != 5 or images.shape[0] != self.heads:
            raise ValueError(
                f"images must have shape ({self.heads}, B, 3, H, W), got {tuple(images.shape)}"
            )
        h, b = images.shape[:2]
        x = images.transpose(0, 1).reshape(b, h * images.shape[2], *images.shape[3:])
        x = x.contiguous(memory_format=torch.channels_last)
        for conv, norm in zip(self.convs, self.norms, strict=True):
            x = self.drop(self.act(norm(conv(x))))
        return x

    def forward(self, images: Tensor) -> Tensor:
        """Pooled features of every head.

        Args:
            images: ``(heads, B, 3, H, W)``, head ``k`` sees ``images[k]``.

        Returns:
            ``(heads, B, out_features)``.
        """
        x = self.feature_map(images)
        b, h = x.shape[0], self.heads
        if self.pool == "max":
            x = x.amax(dim=(2, 3))
        elif self.pool == "width":
            x = x.amax(dim=2)
        return x.reshape(b, h, -1).transpose(0, 1)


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
