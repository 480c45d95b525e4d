"""Vision models of the driving benchmark (Sec. 4.3, Appendix B.3).

Every model is ``CNN -> LSTM(64) -> FC`` per member (head, ensemble member or dropout
sample), with the Appendix B.3 sizes: CNN ``[[3, 24, 5, 2, 2], [24, 36, 5, 2, 2],
[36, 48, 3, 2, 1], [48, 64, 3, 1, 1], [64, 64, 3, 1, 1]]`` (in, out, kernel, stride,
padding), ReLU, dropout 0.3, FC hidden ``[32, 32]``. The members are computed together: the
per-member CNNs are one grouped convolution (``groups = members``) over the member-stacked
(masked) images, the LSTMs one stacked LSTM, the FCs one :class:`abnet.nn.StackedMLP`.

The BarrierNet models put an :class:`abnet.nn.ABNet` on the LSTM features; its HOCBF is built
per batch from the runs' scenarios (road and obstacle) and passed to ``ABNet.forward``, since
the constraints use the simulator's true ego and obstacle states, as in the paper.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from typing import Any

import torch
from torch import Tensor, nn

from ..cbf import HOCBFTerms
from ..envs.driving import Camera, Obstacle, Road, Scenario, driving_hocbf
from ..nn import ABNet, StackedMLP, merge
from ..qp import solve_qp
from ._kde import kde_mode

__all__ = [
    "CNN_LAYERS",
    "DRIVING_MODELS",
    "REGIONS",
    "DrivingModel",
    "DrivingModelConfig",
    "DrivingOutput",
    "GroupedCNN",
    "StackedLSTM",
    "attention_masks",
    "batch_hocbf",
    "merge_driving",
    "select_heads",
]

# Appendix B.3: [in, out, kernel, stride, padding] per convolution.
CNN_LAYERS: tuple[tuple[int, int, int, int, int], ...] = (
    (3, 24, 5, 2, 2), (24, 36, 5, 2, 2), (36, 48, 3, 2, 1), (48, 64, 3, 1, 1), (64, 64, 3, 1, 1),
)
LSTM_SIZE = 64
FC_HIDDEN = (32, 32)
DROPOUT = 0.3
# Fig. 8: the attention images of ABNet-att.
REGIONS = ("full", "left_most", "left_lane", "centre", "right_lane", "right_most")

# name -> (paper label, default members, trained, uses the HOCBF-QP)
DRIVING_MODELS: dict[str, tuple[str, int, bool, bool]] = {
    "v-e2e": ("V-E2E", 1, True, False),
    "e2e-mcd": ("E2Es-MCD", 10, True, False),
    "e2e-dr": ("E2Es-DR", 10, True, False),
    "dfb": ("DFB", 1, True, True),
    "bnet": ("BNet", 1, True, True),
    "bnet-up": ("BNet-UP", 10, True, True),
    "abnet": ("ABNet", 10, True, True),
    "abnet-att": ("ABNet-att", 10, True, True),
    "abnet-sc": ("ABNet-sc", 20, False, True),
}
_E2E = ("v-e2e", "e2e-mcd", "e2e-dr", "dfb")


def attention_masks(
    camera: Camera | None = None,
    *,
    lane_width: float = 8.0,
    distance: float = 10.0,
    regions: Sequence[str] = REGIONS,
) -> Tensor:
    """Binary image masks of the attention regions of Fig. 8.

    Each region is a vertical band of columns (so a parked car in it is seen whole): the
    columns where the ground ``distance`` m ahead lies in a lateral band around the lane
    (straight road, ego on the centre line): left-most part beyond the left edge, the left
    lane boundary (edge ± 1.75 m), the lane centre (± 2.25 m), the right boundary and the
    right-most part; ``"full"`` is the whole image.

    Args:
        camera: the camera model (default :class:`abnet.envs.driving.Camera`).
        lane_width: road width [m].
        distance: forward distance at which the bands are laid out [m].
        regions: names from :data:`REGIONS`.

    Returns:
        ``(R, H, W)`` float masks in ``{0, 1}``.
    """
    camera = camera if camera is not None else Camera()
    edge = 0.5 * lane_width
    bands = {  # lateral intervals [m], left positive
        "full": (-math.inf, math.inf),
        "left_most": (edge + 0.5, math.inf),
        "left_lane": (edge - 1.75, edge + 1.75),
        "centre": (-2.25, 2.25),
        "right_lane": (-edge - 1.75, -edge + 1.75),
        "right_most": (-math.inf, -edge - 0.5),
    }
    unknown = [r for r in regions if r not in bands]
    if unknown:
        raise ValueError(f"regions must be among {REGIONS}, got unknown {unknown}")
    cols = torch.arange(camera.width, dtype=torch.float64)
    # column_of is affine in the lateral offset: recover lateral(column) from two points.
    c0, c1 = camera.column_of(0.0, distance), camera.column_of(1.0, distance)
    lateral = (cols - c0) / (c1 - c0)
    masks = []
    for r in regions:
        lo, hi = bands[r]
        keep = ((lateral >= lo) & (lateral <= hi)).to(torch.float32)
        masks.append(keep.expand(camera.height, -1))
    return torch.stack(masks)


def head_regions(kind: str, members: int) -> tuple[str, ...]:
    """Attention region of each member: :data:`REGIONS` cycled for ``abnet-att``, else full."""
    if kind == "abnet-att":
        return tuple(REGIONS[k % len(REGIONS)] for k in range(members))
    return ("full",) * members


class GroupedCNN(nn.Module):
    """``heads`` CNNs (Appendix B.3 layers) evaluated as one grouped convolution per layer.

    Head ``k``'s layer ``i`` is the ``k``-th group of a ``Conv2d(heads * in_i, heads * out_i,
    groups=heads)``, so it computes exactly what a separate ``Conv2d(in_i, out_i)`` with
    weight ``conv_i.weight[k * out_i:(k + 1) * out_i]`` would. Inputs are kept in channels-last
    memory order, where the CPU grouped-convolution kernels are several times faster.

    Args:
        heads: number of CNNs.
        layers: ``(in, out, kernel, stride, padding)`` per layer.
        dropout: dropout after every ReLU.
        image_shape: ``(H, W)`` of the input frames.
    """

    def __init__(
        self,
        heads: int,
        *,
        layers: Sequence[Sequence[int]] = CNN_LAYERS,
        dropout: float = DROPOUT,
        image_shape: tuple[int, int] = (45, 155),
    ) -> None:
        super().__init__()
        if isinstance(heads, bool) or not isinstance(heads, int) or heads < 1:
            raise ValueError(f"heads must be a positive int, got {heads!r}")
        self.heads = heads
        self.layers = tuple(tuple(int(v) for v in layer) for layer in layers)
        self.convs = nn.ModuleList(
            nn.Conv2d(heads * i, heads * o, k, s, p, groups=heads)
            for i, o, k, s, p in self.layers
        )
        self.act = nn.ReLU()
        self.drop = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        h, w = image_shape
        for _, _, k, s, p in self.layers:
            h, w = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
        self.out_shape = (self.layers[-1][1], h, w)

    @property
    def out_features(self) -> int:
        """Flattened feature size per head (64 x 6 x 20 for 45 x 155 frames)."""
        c, h, w = self.out_shape
        return c * h * w

    def forward(self, images: Tensor) -> Tensor:
        """Features of every head.

        Args:
            images: ``(heads, B, 3, H, W)``, head ``k`` sees ``images[k]``.

        Returns:
            ``(heads, B, out_features)``.
        """
        if images.dim() != 5 or images.shape[0] != self.heads:
            raise ValueError(
                f"images must have shape ({self.heads}, B, 3, H, W), got {tuple(images.shape)}"
            )
        h, b = images.shape[:2]
        x = images.transpose(0, 1).reshape(b, h * images.shape[2], *images.shape[3:])
        x = x.contiguous(memory_format=torch.channels_last)
        for conv in self.convs:
            x = self.drop(self.act(conv(x)))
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


@lru_cache(maxsize=4)
def _template_hocbf(lane_margin: float | None) -> Any:
    """One HOCBF object shared by all driving models of a process (``merge`` compares it)."""
    z = torch.zeros(1)
    road = Road.straight(1)
    obstacle = Obstacle(z + 30.0, z, z + 2.0, torch.ones(1, 3), torch.ones(1, 3))
    return driving_hocbf(road, obstacle, lane_margin=lane_margin)


def batch_hocbf(scenario: Scenario, repeat: int = 1, *, lane_margin: float | None = 1.0) -> Any:
    """The driving HOCBF of a batch of runs, each run repeated ``repeat`` times (time steps).

    Args:
        scenario: ``B`` runs.
        repeat: copies of each run (consecutive), for states flattened from ``(B, T, 5)``.
        lane_margin: passed to :func:`abnet.envs.driving.driving_hocbf`.

    Returns:
        An HOCBF over ``B * repeat`` states.
    """
    if repeat > 1:
        idx = torch.arange(scenario.num_runs).repeat_interleave(repeat)
        scenario = scenario.index(idx)
    return _RunFirst(scenario, lane_margin)


class _RunFirst:
    """An HOCBF view that accepts head-major states ``(h, N, 5)`` of run-first constraints.

    The driving constraints close over per-run tensors, so their states must be ``(N, 5)``
    (run axis first); an ABNet with per-head lower branches (BNet-UP) passes ``(h, N, 5)``.
    This view evaluates those on an HOCBF over the runs tiled ``h`` times (built once per
    ``h``) with the head axis folded into the run axis, and unfolds the result.
    """

    def __init__(self, scenario: Scenario, lane_margin: float | None) -> None:
        self._scenario = scenario
        self._lane_margin = lane_margin
        self._hocbf = driving_hocbf(scenario.road, scenario.obstacle, lane_margin=lane_margin)
        self._tiled: dict[int, Any] = {}

    def __getattr__(self, name: str) -> Any:
        return getattr(self._hocbf, name)

    def terms(self, x: Tensor, lower: Tensor | None = None) -> HOCBFTerms:
        if x.dim() == 2:
            return self._hocbf.terms(x, lower)
        h, n = x.shape[:2]
        if h not in self._tiled:
            sc = self._scenario.index(torch.arange(n).repeat(h))
            self._tiled[h] = driving_hocbf(sc.road, sc.obstacle, lane_margin=self._lane_margin)
        flat = None if lower is None else lower.reshape(h * n, *lower.shape[2:])
        t = self._tiled[h].terms(x.reshape(h * n, -1), flat)

        def unfold(v: Tensor) -> Tensor:
            return v.reshape(h, n, *v.shape[1:])

        return HOCBFTerms(unfold(t.psi), unfold(t.lf), unfold(t.lg), unfold(t.alpha))


@dataclass(frozen=True)
class DrivingModelConfig:
    """What :class:`DrivingModel` is rebuilt from (stored in checkpoints).

    Attributes:
        kind: a key of :data:`DRIVING_MODELS`.
        members: heads / ensemble members / dropout samples.
        regions: attention region of each CNN (default from ``kind``).
        dropout: dropout of the CNN and FC layers.
        penalty_scale: HOCBF penalties are ``penalty_scale * sigmoid(raw)``.
        dfb_penalty: the fixed penalties of DFB.
        aux: weight of ABNet's auxiliary per-head losses (Sec. 3.2).
        lane_margin: lane-edge constraints of the HOCBF (``None``: obstacle only).
        image_shape: ``(H, W)`` of the frames.
    """

    kind: str
    members: int
    regions: tuple[str, ...] = ()
    dropout: float = DROPOUT
    penalty_scale: float = 4.0
    dfb_penalty: float = 1.0
    aux: float = 1.0
    lane_margin: float | None = 1.0
    image_shape: tuple[int, int] = (45, 155)
    camera: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        out = asdict(self)
        out["regions"] = list(self.regions)
        out["image_shape"] = list(self.image_shape)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DrivingModelConfig:
        """Inverse of :meth:`to_dict`."""
        data = dict(data)
        data["regions"] = tuple(data["regions"])
        data["image_shape"] = tuple(data["image_shape"])
        return cls(**data)


@dataclass(frozen=True)
class DrivingOutput:
    """A driving model's controls for a sequence.

    Attributes:
        u: ``(B, T, 2)`` applied controls.
        members: ``(M, B, T, 2)`` every member's control, or ``None`` for one member.
        u_ref: ``(M, B, T, 2)`` the network outputs before any QP.
        state: LSTM state to pass to the next call.
        info: the :class:`abnet.nn.ABNetInfo` of the BarrierNet models (``(h, B * T)``
            leading shape), else ``None``.
        hocbf: the HOCBF used (BarrierNet models and DFB), else ``None``.
    """

    u: Tensor
    members: Tensor | None
    u_ref: Tensor
    state: tuple[Tensor, Tensor]
    info: Any = None
    hocbf: Any = None


class DrivingModel(nn.Module):
    """One of the nine driving models: member CNNs + LSTMs, then FC / BarrierNet heads.

    ========== =================================================================
    kind       model
    ========== =================================================================
    v-e2e      one CNN-LSTM-FC, MSE.
    e2e-mcd    one CNN-LSTM-FC with dropout, ``members`` dropout samples averaged.
    e2e-dr     ``members`` independently trained CNN-LSTM-FCs, averaged.
    dfb        v-e2e trained without the QP; a fixed-penalty HOCBF-QP filters it.
    bnet       one BarrierNet head.
    bnet-up    ``members`` independent BarrierNets merged by the KDE mode.
    abnet      ABNet, ``members`` heads on the full image, one-shot training.
    abnet-att  ABNet whose heads see the attention regions of Fig. 8.
    abnet-sc   ABNet and ABNet-att merged (Theorem 3.2), see :func:`merge_driving`.
    ========== =================================================================

    The shared lower-order branch (eq. 8 cross connection) of the ABNets reads member 0's
    features (the full image).

    Args:
        config: a :class:`DrivingModelConfig`.
    """

    def __init__(self, config: DrivingModelConfig) -> None:
        super().__init__()
        if config.kind not in DRIVING_MODELS:
            raise ValueError(f"kind must be one of {tuple(DRIVING_MODELS)}, got {config.kind!r}")
        if isinstance(config.members, bool) or not isinstance(config.members, int) or (
            config.members < 1
        ):
            raise ValueError(f"members must be a positive int, got {config.members!r}")
        single = ("v-e2e", "dfb", "bnet")
        if config.kind in single and config.members != 1:
            raise ValueError(f"members must be 1 for {config.kind!r}, got {config.members}")
        cnns = 1 if config.kind == "e2e-mcd" else config.members
        if not config.regions:
            config = DrivingModelConfig(**{**asdict(config),
                                           "regions": head_regions(config.kind, cnns)})
        self.config = config
        kind = config.kind
        if len(config.regions) != cnns:
            raise ValueError(f"regions must name one region per CNN ({cnns}), got "
                             f"{len(config.regions)}")
        camera = Camera(**config.camera) if config.camera else Camera()
        self.register_buffer(
            "masks", attention_masks(camera, regions=config.regions), persistent=False
        )
        self.cnn = GroupedCNN(cnns, dropout=config.dropout, image_shape=config.image_shape)
        self.lstm = StackedLSTM(cnns, self.cnn.out_features, LSTM_SIZE)
        if kind in _E2E:
            self.fc: StackedMLP | None = StackedMLP(
                LSTM_SIZE, FC_HIDDEN, 2, heads=cnns, dropout=config.dropout
            )
            self.barrier: ABNet | None = None
        else:
            self.fc = None
            self.barrier = ABNet(
                _template_hocbf(config.lane_margin), LSTM_SIZE, hidden=FC_HIDDEN,
                heads=config.members, lower="per_head" if kind == "bnet-up" else "shared",
                penalty_scale=config.penalty_scale, dropout=config.dropout,
            )

    # ------------------------------------------------------------------------ properties
    @property
    def kind(self) -> str:
        """The model kind."""
        return self.config.kind

    @property
    def members(self) -> int:
        """Heads / ensemble members / dropout samples."""
        return self.config.members

    @property
    def input_copies(self) -> int:
        """Noisy image copies one call takes along dim 0 (one per member)."""
        return self.members

    # --------------------------------------------------------------------------- forward
    def _images(self, frames: Tensor) -> Tensor:
        """``(B, T, 3, H, W)`` or ``(M, B, T, 3, H, W)`` -> masked ``(M, B, T, 3, H, W)``."""
        m = self.input_copies
        if frames.dim() == 5:
            frames = frames.unsqueeze(0).expand(m, *frames.shape)
        if frames.dim() != 6 or frames.shape[0] != m:
            raise ValueError(f"frames must have shape (B, T, 3, H, W) or ({m}, B, T, 3, H, W), "
                             f"got {tuple(frames.shape)}")
        if self.kind == "e2e-mcd":
            return frames  # one CNN, no masks
        return frames * self.masks[:, None, None, None]

    def features(
        self, frames: Tensor, state: tuple[Tensor, Tensor] | None = None
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """LSTM features ``(M, B, T, 64)`` of every member and the new LSTM state."""
        images = self._images(frames)
        m, b, t = images.shape[:3]
        if self.kind == "e2e-mcd":
            # The dropout samples are extra batch entries of the single CNN.
            images = images.reshape(1, m * b * t, *images.shape[3:])
            feats = self.cnn(images).reshape(1, m * b, t, -1)
            if state is not None:
                state = (state[0].reshape(1, m * b, -1), state[1].reshape(1, m * b, -1))
            out, (h, c) = self.lstm(feats, state)
            return out.reshape(m, b, t, -1), (h.reshape(m, b, -1), c.reshape(m, b, -1))
        feats = self.cnn(images.reshape(m, b * t, *images.shape[3:])).reshape(m, b, t, -1)
        return self.lstm(feats, state)

    def forward(
        self,
        frames: Tensor,
        x: Tensor,
        scenario: Scenario,
        state: tuple[Tensor, Tensor] | None = None,
    ) -> DrivingOutput:
        """Controls for a batch of frame sequences.

        Args:
            frames: ``(B, T, 3, H, W)`` camera frames in ``[0, 1]``, or
                ``(M, B, T, 3, H, W)`` one (noisy) copy per member.
            x: ``(B, T, 5)`` true states (used by the HOCBF only).
            scenario: the ``B`` runs' roads and obstacles.
            state: LSTM state from the previous call (``None`` at the episode start).

        Returns:
            A :class:`DrivingOutput`.
        """
        b, t = x.shape[:2]
        if self.kind == "e2e-mcd":
            self.cnn.drop.train(True)  # MC dropout: masks active at test time too
            assert self.fc is not None
            self.fc.drop.train(True)
        feats, state = self.features(frames, state)
        m = feats.shape[0]
        flat = feats.reshape(m, b * t, -1)
        xs = x.reshape(b * t, -1)
        if self.fc is not None:
            net = self.fc
            u_ref = net(flat if self.kind != "e2e-mcd" else flat.reshape(1, m * b * t, -1))
            u_ref = u_ref.reshape(m, b * t, 2)
            info, hocbf = None, None
            if self.kind == "dfb":
                hocbf = batch_hocbf(scenario, t, lane_margin=self.config.lane_margin)
                p = float(self.config.dfb_penalty)
                lower = xs.new_full((b * t, hocbf.num_constraints, hocbf.num_lower), p)
                top = xs.new_full((b * t, hocbf.num_constraints), p)
                A, bb = hocbf.rows(hocbf.terms(xs, lower), top)
                u = solve_qp(None, -u_ref[0], A, bb)  # fixed-parameter CBF-QP (DFB)
                members = None
            elif m == 1:
                u, members = u_ref[0], None
            else:
                u, members = u_ref.mean(0), u_ref
        else:
            assert self.barrier is not None
            hocbf = batch_hocbf(scenario, t, lane_margin=self.config.lane_margin)
            z = flat[0] if m == 1 else flat
            z_lower = None if m == 1 or self.kind == "bnet-up" else flat[0]
            u, info = self.barrier(xs, z, z_lower=z_lower, hocbf=hocbf, return_info=True)
            u_ref = info.u_ref
            members = info.u_heads if m > 1 else None
            if self.kind == "bnet-up" and m > 1:
                u = kde_mode(info.u_heads)
        shape = (b, t, 2)
        return DrivingOutput(
            u.reshape(shape),
            None if members is None else members.reshape(m, *shape),
            u_ref.reshape(m, *shape), state, info, hocbf,
        )

    def loss(self, out: DrivingOutput, u_star: Tensor) -> Tensor:
        """Training loss (MSE family, Appendix B.3) of an output against labels ``(B, T, 2)``.

        v-e2e / e2e-mcd / bnet: MSE of ``u``; dfb: MSE of the network output (trained without
        the QP); e2e-dr / bnet-up: sum of the members' MSEs (independent training in one
        batch); abnet / abnet-att: ``MSE(u) + aux (mean_k MSE(u_k) + mean_k MSE(u_ref,k))``.
        """
        def mse(pred: Tensor) -> Tensor:
            return (pred - u_star).square().mean(dim=(-3, -2, -1))

        kind = self.kind
        if kind == "dfb":
            return mse(out.u_ref[0])
        if kind == "e2e-dr":
            return mse(out.u_ref).sum()
        if kind == "bnet-up":
            return mse(out.u if out.members is None else out.members).sum()
        if kind in ("abnet", "abnet-att", "abnet-sc"):
            total = mse(out.u)
            if self.config.aux > 0 and out.members is not None:
                total = total + self.config.aux * (mse(out.members).mean()
                                                   + mse(out.u_ref).mean())
            return total
        return mse(out.u)


def _copy_parts(model: DrivingModel, cnn: list[Tensor], lstm: list[Tensor]) -> None:
    with torch.no_grad():
        for conv, (w, b) in zip(model.cnn.convs, zip(cnn[0::2], cnn[1::2], strict=True),
                                strict=True):
            conv.weight.copy_(w)
            assert conv.bias is not None
            conv.bias.copy_(b)
        for p, v in zip((model.lstm.weight_ih, model.lstm.weight_hh, model.lstm.bias), lstm,
                        strict=True):
            p.copy_(v)


def _member_params(model: DrivingModel, index: Tensor) -> tuple[list[Tensor], list[Tensor]]:
    """Conv weights/biases and LSTM tensors of the members ``index`` (copies)."""
    cnn = []
    for conv in model.cnn.convs:
        out_per = conv.weight.shape[0] // model.cnn.heads
        rows = (index[:, None] * out_per + torch.arange(out_per)).reshape(-1)
        assert conv.bias is not None
        cnn += [conv.weight.detach()[rows].clone(), conv.bias.detach()[rows].clone()]
    lstm = [p.detach()[index].clone() for p in
            (model.lstm.weight_ih, model.lstm.weight_hh, model.lstm.bias)]
    return cnn, lstm


def merge_driving(a: DrivingModel, b: DrivingModel) -> DrivingModel:
    """ABNet-sc: merge two driving ABNets into one with ``h_a + h_b`` heads (Theorem 3.2).

    The CNN and LSTM members are concatenated (``a``'s first), the BarrierNet heads merged by
    :func:`abnet.nn.merge` with ``tie="first"``: the lower-order branch is ``a``'s, and it
    keeps reading member 0 (``a``'s first head) as in ``a``.

    Args:
        a: an ``abnet`` or ``abnet-att`` model.
        b: another one with the same HOCBF settings.

    Returns:
        A new ``abnet-sc`` :class:`DrivingModel`.
    """
    for name, m in (("a", a), ("b", b)):
        if not isinstance(m, DrivingModel) or m.barrier is None or m.kind == "bnet-up":
            raise TypeError(f"{name} must be a driving ABNet (abnet, abnet-att, abnet-sc, bnet), "
                            f"got {getattr(m, 'kind', type(m).__name__)!r}")
    if a.config.lane_margin != b.config.lane_margin:
        raise ValueError("merge_driving needs the same lane_margin, got "
                         f"{a.config.lane_margin} and {b.config.lane_margin}")
    cfg = DrivingModelConfig(**{
        **asdict(a.config), "kind": "abnet-sc", "members": a.members + b.members,
        "regions": a.config.regions + b.config.regions,
    })
    with torch.random.fork_rng(devices=[]):
        out = DrivingModel(cfg)
    ca, la = _member_params(a, torch.arange(a.members))
    cb, lb = _member_params(b, torch.arange(b.members))
    _copy_parts(out, [torch.cat(p) for p in zip(ca, cb, strict=True)],
                [torch.cat(p) for p in zip(la, lb, strict=True)])
    assert a.barrier is not None and b.barrier is not None
    out.barrier = merge(a.barrier, b.barrier, tie="first")
    out.train(a.training)
    return out


def select_heads(model: DrivingModel, index: Sequence[int]) -> DrivingModel:
    """A sub-ABNet of the heads ``index`` (member 0 must be kept: it feeds the lower branch).

    Fusion weights are the selected ``softmax(theta)`` entries renormalised.
    """
    if model.barrier is None or model.kind == "bnet-up":
        raise TypeError(f"select_heads needs a driving ABNet, got {model.kind!r}")
    idx = torch.as_tensor(list(index), dtype=torch.long)
    if idx.numel() == 0 or int(idx[0]) != 0 or len(set(idx.tolist())) != idx.numel() or (
        int(idx.max()) >= model.members
    ):
        raise ValueError(f"index must list distinct heads in [0, {model.members}) starting with "
                         f"0, got {list(index)}")
    kind = "abnet-sc" if model.kind == "abnet-sc" else model.kind
    cfg = DrivingModelConfig(**{
        **asdict(model.config), "kind": kind if idx.numel() > 1 else "bnet",
        "members": idx.numel(), "regions": tuple(model.config.regions[i] for i in idx),
    })
    with torch.random.fork_rng(devices=[]):
        out = DrivingModel(cfg)
    cnn, lstm = _member_params(model, idx)
    _copy_parts(out, cnn, lstm)
    state = {}
    for key, value in model.barrier.state_dict().items():
        keep = key.startswith("trunk.") or key == "theta"
        state[key] = value[idx] if keep else value
    assert out.barrier is not None
    out.barrier.load_state_dict(state)
    out.train(model.training)
    return out


def build_driving_model(kind: str, members: int | None = None, **options: Any) -> DrivingModel:
    """A fresh :class:`DrivingModel` of ``kind`` (default members from the registry)."""
    if kind not in DRIVING_MODELS:
        raise ValueError(f"model must be one of {', '.join(DRIVING_MODELS)}, got {kind!r}")
    m = DRIVING_MODELS[kind][1] if members is None else members
    return DrivingModel(DrivingModelConfig(kind=kind, members=m, **options))
