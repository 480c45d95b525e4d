"""Vision models of the driving benchmark (Sec. 4.3, Appendix B.3).

Every model is ``CNN -> LSTM(64) -> FC`` per member (head, ensemble member or dropout
sample), with the Appendix B.3 sizes: CNN ``[[3, 24, 5, 2, 2], [24, 36, 5, 2, 2],
[36, 48, 3, 2, 1], [48, 64, 3, 1, 1], [64, 64, 3, 1, 1]]`` (in, out, kernel, stride,
padding), ReLU, dropout 0.3, FC hidden ``[32, 32]``. The members are computed together: the
per-member CNNs are one grouped convolution (``groups = members``) over the member-stacked
(masked) images, the LSTMs one stacked LSTM.

On the LSTM features sits the paper's model itself, the class the robots use
(:mod:`abnet.models`' ``MODELS``: the FCs one :class:`abnet.nn.StackedMLP`, the BarrierNet
models an :class:`abnet.nn.ABNet`), so each model's combination of members and training loss
is defined once. Its HOCBF is built per batch from the runs' scenarios (road and obstacle),
since the constraints use the simulator's true ego and obstacle states, as in the paper.

As in the authors' released driving code, the members predict by default the desired speed and
steering angle ``(v*, delta*)`` (``formulation="targets"``), the control is derived from them
and the measured state with a time constant ``tau`` (0.1 s). The authors max-pool the last CNN
feature map over height and width (64 features per CNN, ``pool="max"``); the default here
pools over the height only (``pool="width"``, 64 x 20 features), which keeps where things are.
"""

from __future__ import annotations

import math
import types
import typing
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from functools import lru_cache
from typing import Any

import torch
from torch import Tensor, nn

from ..cbf import HOCBFTerms
from ..envs.driving import (
    Camera,
    Obstacle,
    Road,
    Scenario,
    VehicleParams,
    driving_hocbf,
    driving_lower_floor,
)
from ..nn import ABNet, StackedMLP, merge
from ..nn._vision import LSTM_SIZE, POOLS, GroupedCNN, StackedLSTM
from ._policy import MODELS, ABNetOneShot, Policy, PolicyOutput, _ABNetPolicy, check_option

__all__ = [
    "DRIVING_MODELS",
    "FC_HIDDEN",
    "REGIONS",
    "DrivingModel",
    "DrivingModelConfig",
    "DrivingOutput",
    "attention_masks",
    "batch_hocbf",
    "build_driving_model",
    "check_driving_options",
    "merge_driving",
    "select_heads",
]

FC_HIDDEN = (32, 32)
# Default dropout per kind. Measured on 200 episodes (v-e2e, 2 epochs of windows, held-out
# episodes): dropout 0.3 after every layer leaves delta* constant (R² 0.00), 0.1 gives
# R² 0.54 and 0.0 gives 0.75; MC dropout needs some, so e2e-mcd keeps 0.1.
KIND_DROPOUT = {"e2e-mcd": 0.1}
# Default CNN trunk per kind: the ABNets share one CNN pass (their heads pool their own
# attention bands of it), 7x cheaper per training step than a CNN per head with 10 heads.
KIND_TRUNK = {"abnet": "shared", "abnet-att": "shared", "abnet-sc": "shared"}
# Default pooling of the last CNN feature map, every kind (measured, --quick data, 100 runs):
# keeping the columns ("width") lets the networks see where the parked car is (V-E2E 73% ->
# 10% crashes; BNet with its penalties detached: held-out delta* R² 0.71 -> 0.86, u1
# uncertainty 1.09 -> 0.40, 0% crashes and 100% passes with either).
DEFAULT_POOL = "width"
# The BarrierNet models learn their top-order penalties from the images, but stop that
# gradient at the LSTM features, and weigh the loss in standard units (measured, --quick
# data, BNet, held-out delta* R²: -0.02 with neither, -0.02 with the detached penalties alone,
# -0.02 with standard units alone, 0.71 with both; 0% crashes and 100% passes in all four).
# The penalty map 4 sigmoid saturates (p_2 > 3.8 on 99-100% of the frames): the loss always
# asks for a looser constraint, and through the features that pull drove the LSTM to
# saturation, so the steering target could not follow the image. In raw units delta*'s
# error (rad) weighs too little against the acceleration's (m/s^2).
_LEARNED_PENALTIES = ("bnet", "bnet-up", "abnet", "abnet-att", "abnet-sc")
KIND_DETACH_PENALTIES = dict.fromkeys(_LEARNED_PENALTIES, True)
KIND_LOSS_SCALE = dict.fromkeys(_LEARNED_PENALTIES, "std")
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
# kinds that may share one CNN trunk between their heads (bnet: a one-head sub-model)
_SHARED_KINDS = ("bnet", "abnet", "abnet-att", "abnet-sc")
# the model of abnet.models.MODELS each kind is: abnet-att is an ABNet on attention images,
# abnet-sc the ABNet merge_driving makes of two trained ones (Theorem 3.2; the robots'
# abnet-sc trains its heads one by one instead, Algorithm 1)
_POLICY_NAME = {"v-e2e": "e2e", "abnet-att": "abnet", "abnet-sc": "abnet"}
FORMULATIONS = ("targets", "direct")
REFERENCES = ("expert", "derived")
LABELS = ("next", "current")
TRUNKS = ("per_head", "shared")
# what a configuration dictionary without these keys was built with (older checkpoints)
_LEGACY = {"formulation": "direct", "pool": "flatten", "trunk": "per_head", "batch_norm": False,
           "constant_lower": False, "lower_floor": 0.0}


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
    cols = torch.arange(camera.width, dtype=torch.float64, device="cpu")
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


@lru_cache(maxsize=8)
def _default_floor(lane_margin: float | None) -> tuple[tuple[float, ...], ...]:
    return driving_lower_floor(lane_margin=lane_margin)


@lru_cache(maxsize=4)
def _template_hocbf(lane_margin: float | None) -> Any:
    """One HOCBF object shared by all driving models of a process (``merge`` compares it)."""
    z = torch.zeros(1, device="cpu")
    road = Road.straight(1)
    obstacle = Obstacle(z + 30.0, z, z + 2.0, torch.ones(1, 3, device="cpu"),
                        torch.ones(1, 3, device="cpu"))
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
        idx = torch.arange(scenario.num_runs, device=scenario.road.kappa.device)
        idx = idx.repeat_interleave(repeat)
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
            sc = self._scenario.index(
                torch.arange(n, device=self._scenario.road.kappa.device).repeat(h))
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
        regions: attention region of each CNN (``trunk="shared"``: of each head; default
            from ``kind``).
        dropout: dropout of the CNN and FC layers; ``None``: the kind's default
            (:data:`KIND_DROPOUT`, else 0: at this data size the paper's 0.3 keeps the
            networks from learning the steering target).
        penalty_scale: HOCBF penalties are ``penalty_scale * sigmoid(raw)``.
        dfb_penalty: the fixed penalties of DFB.
        aux: weight of ABNet's auxiliary per-head losses (Sec. 3.2).
        lane_margin: lane-edge constraints of the HOCBF: the car's centre keeps this
            distance [m] from each road edge (``None``: obstacle only). 0.5 m, half the NMPC
            expert's 1 m (``DrivingConfig.lane_margin``), so that the demonstrations lie
            inside the HOCBF's safe set rather than on its boundary (the authors likewise
            give their obstacle barrier a radius of 7.9 m against their MPC's 8 m), and a
            passage of at least R between the parked car (``|d0| <= 1.5`` m) and the road
            edge stays open on both sides. Measured (``--quick`` data, 100 runs of seed 1,
            crash / pass): BNet 0% / 89% with 1 m, 0% / 100% with 0.5 m; ABNet 0% / 91%
            and 0% / 100%. With 1 m the runs that did not pass stopped at the lane edge in
            front of a parked car that left less than R to it.
        image_shape: ``(H, W)`` of the frames.
        camera: :class:`abnet.envs.driving.Camera` fields (the attention regions' geometry).
        formulation: ``"targets"``: every member outputs the desired speed and steering
            angle ``(v*, delta*)`` and the reference control is derived from them and the
            measured state, ``((v* - v) / tau, (delta* - delta) / tau)`` (clamped to the
            vehicle's control bounds in eval mode); ``"direct"``: the members output the
            controls (acceleration, steering rate) themselves.
        tau: time constant of the derived reference [s].
        reference: the BarrierNet QP reference in training under ``"targets"``:
            ``"derived"`` (the default: the same reference as at test time) or
            ``"expert"`` (the expert's control, teacher forcing as in the authors' code:
            only the penalties learn through the QP, the targets through their own loss
            terms). Evaluation always uses the derived reference. Measured (``--quick``
            data, BNet, 100 runs of seed 4242): teacher forcing crashes in 51% of the runs,
            the derived reference in 0% (pass 49% vs 91%). The expert's control is already
            safe, so with teacher forcing the QP's constraints are never active in
            training and the lower-order penalty learns nothing about safety; at test time
            it is too small near the obstacle, psi_1 < 0 (the state leaves the HOCBF's
            safe set C_1) and the obstacle row never binds.
        labels: which state's ``(v, delta)`` label each frame's targets in training:
            ``"next"`` (the state after the frame's control) or ``"current"`` (the frame's
            own state).
        pool: pooling of the last CNN feature map, see :class:`GroupedCNN`; ``None``:
            :data:`DEFAULT_POOL`, ``"width"`` (max over the height only, the columns kept):
            the authors' max over height and width (``"max"``) keeps no horizontal position,
            so the network cannot tell where the parked car is. Measured (``--quick`` data,
            100 runs): V-E2E with ``"max"`` had a held-out δ* R² of 0.00 5–25 m before the
            obstacle (the swerve starts there) and crashed in 73% of the runs, with
            ``"width"`` 0.67 and 10%; BNet (penalties detached, standard units) has δ* R²
            0.71 with ``"max"`` and 0.86 with ``"width"``, 0% crashes and 100% passes with
            both, and a u1 uncertainty of 1.09 vs 0.40 (its swerve no longer waits for the
            HOCBF).
        trunk: ``None``: the kind's default (:data:`KIND_TRUNK`); ``"per_head"`` (every
            member its own CNN on its masked image) or
            ``"shared"`` (``bnet`` / ABNets: one CNN pass on the whole frame; head ``k``
            pools the feature-map columns of its attention band).
        trunk_of: under ``trunk="shared"``, the CNN of each head (default: all ``0``;
            :func:`merge_driving` of two shared-trunk models keeps both CNNs).
        batch_norm: batch normalisation after every convolution (see :class:`GroupedCNN`).
        target_loc: offset of the targets: ``(v*, delta*) = target_loc + target_scale *
            output``. :func:`abnet.train.train_driving` sets both to the mean and standard
            deviation of the training labels, so that the network's outputs start near the
            labels (a network initialised around 0 would otherwise need thousands of Adam
            steps to move ``v*`` to the ~8 m/s of the data, with a derived acceleration
            of -80 m/s^2 meanwhile).
        target_scale: positive scale of the targets (see ``target_loc``).
        constant_lower: the BarrierNet models' lower-order penalties ``p_1`` (one per
            constraint) are learned constants, not functions of the image (see
            :class:`abnet.nn.ABNet`): the sets ``C_1`` are then fixed, as Theorem 3.1
            needs. Measured (``--quick``, 100 runs of seed 4242): with ``p_1`` from the
            image, ABNet learned ``p_1 ≈ 0.05`` (BNet ``≈ 4``), every run started outside
            ``C_1`` (``ψ_1 = ḃ + p_1 b < 0``) and 46% crashed.
        detach_penalties: the BarrierNet models' top-order penalties do not backpropagate
            into the CNN and LSTM (see :class:`abnet.nn.ABNet`); ``None``: the kind's
            default (:data:`KIND_DETACH_PENALTIES`: True for every model that learns them).
            The values are the same either way. Measured (``--quick`` data, BNet, loss in
            standard units, held-out δ* R²): 0.71 detached, -0.02 not: the saturating
            penalty map (p_2 > 3.8 on 99–100% of the frames) drove the LSTM to saturation.
        lower_floor: added to the lower-order penalties, ``(J, 1)`` or a float; ``None``:
            :func:`abnet.envs.driving.driving_lower_floor` of the default
            :class:`~abnet.envs.driving.DrivingConfig` for ``lane_margin`` (every initial
            state of that scenario distribution inside every ``C_1``; pass the floor of your
            own distribution when it starts nearer or faster). :func:`abnet.train.train_driving`
            passes, for the HOCBF models unless given, the floor that also puts every
            training frame of the expert inside every ``C_1``
            (``driving_lower_floor(states=..., scenario=...)``).
        loss_scale: the error of each quantity ``(v*, delta*, a, omega)`` is divided by its
            entry in the training loss (``"direct"``: the last two). The default ``1`` is the
            authors' loss in raw units; :func:`abnet.train.train_driving` given ``"std"``
            sets the standard deviations of the training labels (the loss in standard
            units; its default for the models that learn penalties,
            :data:`KIND_LOSS_SCALE`). Measured (``--quick`` data, 100 runs of seed 1, crash /
            pass): standard units lift V-E2E's held-out δ* R² (0.65 -> 0.85 with ``"width"``
            pooling) but not its closed loop (10% / 90% -> 20% / 80%), so the E2E models and
            DFB keep raw units; for BNet with ``detach_penalties`` they lift δ* R² from -0.02
            to 0.71 (docs/notes, "Why the BarrierNets did not read the image").
    """

    kind: str
    members: int
    regions: tuple[str, ...] = ()
    dropout: float | None = None
    penalty_scale: float = 4.0
    dfb_penalty: float = 1.0
    aux: float = 1.0
    lane_margin: float | None = 0.5
    image_shape: tuple[int, int] = (45, 155)
    camera: dict[str, Any] = field(default_factory=dict)
    formulation: str = "targets"
    tau: float = 0.1
    reference: str = "derived"
    labels: str = "next"
    pool: str | None = None
    trunk: str | None = None
    trunk_of: tuple[int, ...] = ()
    batch_norm: bool = True
    target_loc: tuple[float, float] = (0.0, 0.0)
    target_scale: tuple[float, float] = (1.0, 1.0)
    constant_lower: bool = True
    detach_penalties: bool | None = None
    lower_floor: float | tuple[tuple[float, ...], ...] | None = None
    loss_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if self.lower_floor is None:
            object.__setattr__(self, "lower_floor", _default_floor(self.lane_margin))
        elif not isinstance(self.lower_floor, (int, float)):
            object.__setattr__(self, "lower_floor",
                               tuple(tuple(float(v) for v in row) for row in self.lower_floor))
        if self.dropout is None:
            object.__setattr__(self, "dropout", KIND_DROPOUT.get(self.kind, 0.0))
        if self.trunk is None:
            object.__setattr__(self, "trunk", KIND_TRUNK.get(self.kind, "per_head"))
        if self.pool is None:
            object.__setattr__(self, "pool", DEFAULT_POOL)
        if self.detach_penalties is None:
            object.__setattr__(self, "detach_penalties",
                               KIND_DETACH_PENALTIES.get(self.kind, False))
        for name, choices in (("formulation", FORMULATIONS), ("reference", REFERENCES),
                              ("labels", LABELS), ("pool", POOLS), ("trunk", TRUNKS)):
            value = getattr(self, name)
            if value not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {value!r}")
        if isinstance(self.tau, bool) or not isinstance(self.tau, (int, float)) or not (
            self.tau > 0
        ):
            raise ValueError(f"tau must be a positive number, got {self.tau!r}")
        for name in ("target_loc", "target_scale"):
            value = getattr(self, name)
            if len(value) != 2 or not all(math.isfinite(float(v)) for v in value):
                raise ValueError(f"{name} must be two finite numbers (v, delta), got {value!r}")
        if not all(float(v) > 0 for v in self.target_scale):
            raise ValueError(f"target_scale must be positive, got {self.target_scale!r}")
        if len(self.loss_scale) != 4 or not all(
            math.isfinite(float(v)) and float(v) > 0 for v in self.loss_scale
        ):
            raise ValueError(f"loss_scale must be four positive numbers (v*, delta*, a, omega), "
                             f"got {self.loss_scale!r}")
        if self.trunk_of and self.trunk != "shared":
            raise ValueError(f"trunk_of is only defined for trunk='shared', got trunk="
                             f"{self.trunk!r} with trunk_of={self.trunk_of}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        out = asdict(self)
        out["regions"] = list(self.regions)
        out["image_shape"] = list(self.image_shape)
        out["trunk_of"] = list(self.trunk_of)
        out["target_loc"] = list(self.target_loc)
        out["target_scale"] = list(self.target_scale)
        out["loss_scale"] = list(self.loss_scale)
        if not isinstance(self.lower_floor, (int, float)):
            out["lower_floor"] = [list(row) for row in self.lower_floor]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DrivingModelConfig:
        """Inverse of :meth:`to_dict`.

        A dictionary from before the ``formulation``, ``pool`` and ``trunk`` fields existed
        rebuilds the model it was saved from: direct controls, flattened CNN features, one
        CNN per member.
        """
        data = {**_LEGACY, **data}
        data["regions"] = tuple(data["regions"])
        data["image_shape"] = tuple(data["image_shape"])
        data["trunk_of"] = tuple(data.get("trunk_of", ()))
        for name in ("target_loc", "target_scale", "loss_scale"):
            if name in data:
                data[name] = tuple(float(v) for v in data[name])
        return cls(**data)


@dataclass(frozen=True)
class DrivingOutput(PolicyOutput):
    """A driving model's controls for a sequence.

    A :class:`abnet.models.PolicyOutput` whose fields are shaped per run and time step.

    Attributes:
        u: ``(B, T, 2)`` applied controls.
        members: ``(M, B, T, 2)`` every member's control, or ``None`` for one member.
        u_ref: ``(M, B, T, 2)`` the reference controls before any QP: the network outputs
            (``"direct"``) or the control derived from the targets; the expert's control in
            teacher-forced training of the BarrierNet models.
        goals: ``(M, B, T, 2)`` every member's ``(v*, delta*)`` under the ``"targets"``
            formulation, else ``None`` (also :attr:`targets`).
        weights: ``(M,)`` the fusion weights of the ABNets, else ``None``.
        info: the :class:`abnet.nn.ABNetInfo` of the BarrierNet models (``(h, B * T)``
            leading shape), else ``None``.
        state: LSTM state to pass to the next call.
        hocbf: the HOCBF used (BarrierNet models and DFB), else ``None``.
    """

    state: tuple[Tensor, Tensor] | None = None
    hocbf: Any = None

    @property
    def targets(self) -> Tensor | None:
        """:attr:`goals`: every member's ``(v*, delta*)``, or ``None``."""
        return self.goals


class DrivingModel(nn.Module):
    """One of the nine driving models: a CNN + LSTM backbone and the paper's model on it.

    The backbone gives every member its LSTM features; :attr:`policy` (an
    :class:`abnet.models.Policy` of ``MODELS``, e.g. ``DeepEnsemble`` for ``e2e-dr``) maps them
    to the control and defines the loss's structure, as for the robots.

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

    Under ``formulation="targets"`` each member's first two outputs are ``(v*, delta*)``; the
    derived control ``u_ref = ((v* - v) / tau, (delta* - delta) / tau)`` (clamped to the
    vehicle's control bounds in eval mode) is what the E2E models apply, what DFB filters
    with its fixed-penalty QP and, in eval mode (and in training with ``reference="derived"``),
    the QP reference of the BarrierNet models; in their training with ``reference="expert"``
    the QP reference is the expert's control (teacher forcing, ``u_expert``).

    Under ``trunk="shared"`` the heads of ``bnet`` / the ABNets share one CNN pass on the
    unmasked frame; head ``k`` max-pools the feature-map columns of its attention band (those
    centred nearest to the band's image columns, through the CNN's total stride; at least one
    column; ``"full"``: all columns), then has its own LSTM and BarrierNet head. Such a model
    takes ONE camera image per call (:attr:`input_copies` is 1): per-member image noise is not
    defined for it.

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
        shared = config.trunk == "shared"
        if shared and config.kind not in _SHARED_KINDS:
            raise ValueError(f"trunk='shared' is defined for {_SHARED_KINDS}, got kind "
                             f"{config.kind!r}")
        if shared:
            trunk_of = config.trunk_of or (0,) * config.members
            if len(trunk_of) != config.members or min(trunk_of) < 0 or (
                set(trunk_of) != set(range(max(trunk_of) + 1))
            ):
                raise ValueError(f"trunk_of must give each of the {config.members} heads a CNN "
                                 f"index, using every index 0..n-1, got {config.trunk_of}")
            config = DrivingModelConfig(**{**asdict(config), "trunk_of": tuple(trunk_of)})
        cnns = 1 if config.kind == "e2e-mcd" else config.members
        cnns = max(config.trunk_of) + 1 if shared else cnns
        # regions: one per CNN, or one per head on a shared trunk
        regions = config.members if shared else cnns
        if not config.regions:
            config = DrivingModelConfig(**{**asdict(config),
                                           "regions": head_regions(config.kind, regions)})
        self.config = config
        kind = config.kind
        if len(config.regions) != regions:
            what = "head" if shared else "CNN"
            raise ValueError(f"regions must name one region per {what} ({regions}), got "
                             f"{len(config.regions)}")
        camera = Camera(**config.camera) if config.camera else Camera()
        self.register_buffer(
            "masks", attention_masks(camera, regions=config.regions), persistent=False
        )
        self._unmasked = all(r == "full" for r in config.regions)  # masks of ones only
        self.cnn = GroupedCNN(cnns, dropout=config.dropout, image_shape=config.image_shape,
                              pool=config.pool, batch_norm=config.batch_norm)
        if shared:
            self.register_buffer("columns", self._band_columns(), persistent=False)
        self.lstm = StackedLSTM(config.members if shared else cnns, self.cnn.out_features,
                                LSTM_SIZE)
        factory = MODELS[_POLICY_NAME.get(kind, kind)].factory
        options: dict[str, Any] = {}
        if issubclass(factory, _ABNetPolicy):
            options = {"penalty_scale": config.penalty_scale,
                       "constant_lower": config.constant_lower, "net_options": {
                           "dropout": config.dropout, "lower_floor": config.lower_floor,
                           "detach_penalties": config.detach_penalties}}
            options.update({"aux": config.aux} if factory is ABNetOneShot else {})
        else:
            options = {"net_options": {"dropout": config.dropout}}
            options.update({"penalty": config.dfb_penalty} if kind == "dfb" else {})
        # the paper's model on the LSTM features (after the CNN and LSTM: the same order of
        # parameter creation, so the same initial weights, as a model of any earlier version)
        self.policy: Policy = factory(_template_hocbf(config.lane_margin), LSTM_SIZE,
                                      hidden=FC_HIDDEN, heads=config.members, **options)
        vehicle = VehicleParams()
        self.register_buffer("u_min", torch.tensor(vehicle.u_min, device="cpu"),
                             persistent=False)
        self.register_buffer("u_max", torch.tensor(vehicle.u_max, device="cpu"),
                             persistent=False)
        self.finalized = False

    def _band_columns(self) -> Tensor:
        """``(M, W')`` bool: the last feature map's columns in each head's attention band.

        Feature column ``j`` is centred on image column ``stride * j`` (centred kernels), so
        each image column of the band selects its nearest feature column (ties: the left).
        """
        width, stride = self.cnn.out_shape[2], self.cnn.stride
        cols = torch.zeros(len(self.config.regions), width, dtype=torch.bool, device="cpu")
        for k, region in enumerate(self.config.regions):
            image_cols = torch.nonzero(self.masks[k, 0] > 0).squeeze(1)
            if image_cols.numel() == 0:
                raise ValueError(f"region {region!r} has no image column for this camera")
            cols[k, ((image_cols + (stride - 1) // 2) // stride).clamp(max=width - 1)] = True
        return cols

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
    def shared_trunk(self) -> bool:
        """Whether the heads share CNN passes (``trunk="shared"``)."""
        return self.config.trunk == "shared"

    @property
    def input_copies(self) -> int:
        """Noisy image copies one call takes along dim 0 (one per member; 1 shared trunk)."""
        return 1 if self.shared_trunk else self.members

    # ------------------------------------------------------------- training (abnet.train.fit)
    def describe(self) -> dict[str, Any]:
        """The configuration as a JSON-ready dict (:meth:`DrivingModelConfig.from_dict`)."""
        return self.config.to_dict()

    def training_loss(self, frames: Tensor, x: Tensor, scenario: Scenario, u_star: Tensor,
                      targets: Tensor) -> Tensor:
        """:meth:`loss` of :meth:`forward` on a batch of windows.

        The expert's controls are the QP reference where the configuration asks for them.
        """
        return self.loss(self(frames, x, scenario, u_expert=u_star), u_star, targets)

    def mark_finalized(self) -> None:
        """Record that training ended (no architecture change for the driving models)."""
        self.finalized = True

    # --------------------------------------------------------------------------- forward
    def _images(self, frames: Tensor) -> Tensor:
        """``(B, T, 3, H, W)`` or ``(C, B, T, 3, H, W)`` -> masked ``(C, B, T, 3, H, W)``.

        ``C`` is :attr:`input_copies`.
        """
        m = self.input_copies
        if frames.dim() == 5:
            frames = frames.unsqueeze(0).expand(m, *frames.shape)
        if frames.dim() != 6 or frames.shape[0] != m:
            raise ValueError(f"frames must have shape (B, T, 3, H, W) or ({m}, B, T, 3, H, W), "
                             f"got {tuple(frames.shape)}")
        if self.kind == "e2e-mcd" or self.shared_trunk or self._unmasked:
            return frames  # one CNN pass on the whole frame, or every mask all ones
        return frames * self.masks[:, None, None, None]

    def _shared_features(self, images: Tensor) -> Tensor:
        """``(1, N, 3, H, W)`` -> ``(M, N, out_features)``: each head pools its band."""
        n = images.shape[1]
        trunks = self.cnn.heads
        fmap = self.cnn.feature_map(images.expand(trunks, *images.shape[1:]))
        c = self.cnn.out_shape[0]
        fmap = fmap.reshape(n, trunks, c, *fmap.shape[2:]).transpose(0, 1)  # (trunks, N, C, H', W')
        fmap = fmap[list(self.config.trunk_of)]  # (M, N, C, H', W')
        inside = self.columns[:, None, None, None, :]  # (M, 1, 1, 1, W')
        if self.config.pool == "max":
            return fmap.masked_fill(~inside, -math.inf).amax(dim=(-2, -1))
        # "width" / "flatten": the columns outside the band are zero
        fmap = fmap * inside
        if self.config.pool == "width":
            fmap = fmap.amax(dim=-2)
        return fmap.reshape(*fmap.shape[:2], -1)

    def features(
        self, frames: Tensor, state: tuple[Tensor, Tensor] | None = None
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """LSTM features ``(M, B, T, 64)`` of every member and the new LSTM state."""
        images = self._images(frames)
        m, b, t = images.shape[:3]
        if self.kind == "e2e-mcd":
            if self.training:
                # Training is one dropout pass (dropout as a regulariser); the M samples
                # of MC dropout are drawn at test time.
                images, m = images[:1], 1
            # The dropout samples are extra batch entries of the single CNN.
            images = images.reshape(1, m * b * t, *images.shape[3:])
            feats = self.cnn(images).reshape(1, m * b, t, -1)
            if state is not None:
                state = (state[0].reshape(1, m * b, -1), state[1].reshape(1, m * b, -1))
            out, (h, c) = self.lstm(feats, state)
            return out.reshape(m, b, t, -1), (h.reshape(m, b, -1), c.reshape(m, b, -1))
        if self.shared_trunk:
            feats = self._shared_features(images.reshape(1, b * t, *images.shape[3:]))
            return self.lstm(feats.reshape(self.members, b, t, -1), state)
        feats = self.cnn(images.reshape(m, b * t, *images.shape[3:])).reshape(m, b, t, -1)
        return self.lstm(feats, state)

    def targets_of(self, outputs: Tensor) -> Tensor:
        """``(v*, delta*) = target_loc + target_scale * outputs`` for outputs ``(..., 2)``."""
        loc = outputs.new_tensor(self.config.target_loc)
        return loc + outputs.new_tensor(self.config.target_scale) * outputs

    def derived_control(self, targets: Tensor, x: Tensor) -> Tensor:
        """Reference control of the targets formulation.

        ``((v* - v) / tau, (delta* - delta) / tau)``, clamped to the vehicle's control bounds
        in eval mode.

        Args:
            targets: ``(..., N, 2)`` desired ``(v*, delta*)``.
            x: ``(N, 5)`` measured states ``(x, y, theta, v, delta)``.

        Returns:
            ``(..., N, 2)`` (acceleration, steering rate).
        """
        u = (targets - x[:, 3:5]) / self.config.tau
        if not self.training:
            u = torch.clamp(u, self.u_min.to(u.dtype), self.u_max.to(u.dtype))
        return u

    def forward(
        self,
        frames: Tensor,
        x: Tensor,
        scenario: Scenario,
        state: tuple[Tensor, Tensor] | None = None,
        *,
        u_expert: Tensor | None = None,
    ) -> DrivingOutput:
        """Controls for a batch of frame sequences.

        Args:
            frames: ``(B, T, 3, H, W)`` camera frames in ``[0, 1]``, or
                ``(C, B, T, 3, H, W)`` one (noisy) copy per member (``C`` =
                :attr:`input_copies`).
            x: ``(B, T, 5)`` true states (the HOCBF's, and the measured ``v, delta`` of the
                derived reference).
            scenario: the ``B`` runs' roads and obstacles.
            state: LSTM state from the previous call (``None`` at the episode start).
            u_expert: ``(B, T, 2)`` the expert's controls: the QP reference of the
                BarrierNet models in training under ``formulation="targets"`` with
                ``reference="expert"`` (required then, unused otherwise).

        Returns:
            A :class:`DrivingOutput`.
        """
        if x.dim() != 3 or x.shape[-1] != 5:
            raise ValueError(f"x must have shape (B, T, 5), got {tuple(x.shape)}")
        b, t = x.shape[:2]
        targets_form = self.config.formulation == "targets"
        teacher = (targets_form and self.barrier is not None and self.training
                   and self.config.reference == "expert")
        if teacher:
            if u_expert is None:
                raise ValueError("u_expert (B, T, 2) is required in training with "
                                 "formulation='targets' and reference='expert'")
            if tuple(u_expert.shape) != (b, t, 2):
                raise ValueError(f"u_expert must have shape ({b}, {t}, 2) from x, got "
                                 f"{tuple(u_expert.shape)}")
        if self.kind == "e2e-mcd":
            self.cnn.drop.train(True)  # MC dropout: masks active at test time too
        feats, state = self.features(frames, state)
        m = feats.shape[0]
        flat = feats.reshape(m, b * t, -1)
        xs = x.reshape(b * t, -1)
        policy = self.policy
        hocbf = (batch_hocbf(scenario, t, lane_margin=self.config.lane_margin)
                 if policy.uses_qp else None)
        goals = control = None
        if targets_form:
            goals = self.targets_of

            def control(targets: Tensor) -> Tensor:
                return self.derived_control(targets, xs)

            if teacher:
                assert u_expert is not None
                control = u_expert.reshape(b * t, 2).to(xs.dtype)
        z, z_lower = flat, None
        if self.barrier is not None:  # member 0 (the full image) feeds a shared lower branch
            z, z_lower = (flat[0], None) if m == 1 else (
                flat, flat[0] if policy.shared_lower else None)
        out = policy.run(xs, z, z_lower=z_lower, hocbf=hocbf, goals=goals, control=control)

        def per_member(v: Tensor | None) -> Tensor | None:
            return None if v is None else v.reshape(m, b, t, -1)

        return DrivingOutput(
            out.u.reshape(b, t, 2), per_member(out.members), per_member(out.u_ref),
            per_member(out.goals), out.weights, out.info, state=state, hocbf=hocbf,
        )

    def loss(self, out: DrivingOutput, u_star: Tensor, targets: Tensor | None = None) -> Tensor:
        """Training loss (MSE family, Appendix B.3) of an output against labels ``(B, T, 2)``.

        The structure is the model's (:meth:`abnet.models.Policy.loss_of`, the same as the
        robots'), the error the formulation's. ``"direct"``: v-e2e / e2e-mcd / bnet: MSE of
        ``u``; dfb: MSE of the network output (trained without the QP); e2e-dr / bnet-up:
        sum of the members' MSEs (independent training in one batch); abnet / abnet-att:
        ``MSE(u) + aux (mean_k MSE(u_k) + mean_k MSE(u_ref,k))``.

        ``"targets"``: the same structure with every MSE replaced by
        ``0.25 (MSE v* + MSE delta* + MSE a + MSE omega)`` (equal weights, as the authors),
        each quantity's error divided by its entry of ``config.loss_scale`` (see there):
        the member's targets against ``targets`` and its control against ``u_star``. The
        control is the QP output (the derived control for the E2E models and DFB); the
        fused term of the ABNets uses the fused targets ``sum_k w_k (v*, delta*)_k``.

        Args:
            out: a :class:`DrivingOutput` of this model.
            u_star: ``(B, T, 2)`` the expert's controls.
            targets: ``(B, T, 2)`` the label ``(v, delta)``; required under ``"targets"``.

        Returns:
            The scalar loss.
        """
        scale = u_star.new_tensor(self.config.loss_scale)
        if self.config.formulation == "direct":
            def err(control: Tensor, goals: Tensor | None = None) -> Tensor:
                return ((control - u_star) / scale[2:]).square().mean(dim=(-3, -2, -1))

            return self.policy.loss_of(out, err)
        if targets is None:
            raise ValueError("targets (B, T, 2), the label (v, delta), is required by the "
                             "loss under formulation='targets'")
        if out.targets is None:
            raise ValueError("out has no targets: it was not computed under "
                             "formulation='targets'")
        if targets.shape != u_star.shape:
            raise ValueError(f"targets must have the shape of u_star {tuple(u_star.shape)}, "
                             f"got {tuple(targets.shape)}")

        def term(control: Tensor, goals: Tensor | None) -> Tensor:
            # 0.25 (MSE v* + MSE delta* + MSE a + MSE omega); (..., B, T, 2) -> (...)
            assert goals is not None
            per = (((goals - targets) / scale[:2]).square().mean(dim=(-3, -2))
                   + ((control - u_star) / scale[2:]).square().mean(dim=(-3, -2)))
            return 0.25 * per.sum(-1)

        return self.policy.loss_of(out, term)

    # ------------------------------------------------------------------------ the heads
    @property
    def fc(self) -> StackedMLP | None:
        """The FC heads of the E2E models and DFB (``policy.net``), else ``None``."""
        net = self.policy.net
        return net if isinstance(net, StackedMLP) else None

    @property
    def barrier(self) -> ABNet | None:
        """The :class:`abnet.nn.ABNet` of the BarrierNet models (``policy.net``), else ``None``."""
        net = self.policy.net
        return net if isinstance(net, ABNet) else None

    def load_state_dict(self, state_dict: Any, strict: bool = True, assign: bool = False) -> Any:
        """``nn.Module.load_state_dict``, also for the keys of earlier saves.

        Models saved before the heads became :attr:`policy` named them ``fc.*`` /
        ``barrier.*``.
        """
        renamed = {}
        for key, value in state_dict.items():
            head, _, rest = key.partition(".")
            renamed["policy.net." + rest if head in ("fc", "barrier") else key] = value
        return super().load_state_dict(renamed, strict, assign)


def _cnn_tensors(conv: nn.Module, norm: nn.Module) -> list[Tensor]:
    """The per-output-channel tensors of one CNN layer.

    Conv weight and bias, then (with batch norm) the norm's weight, bias, running mean and
    running variance.
    """
    out = [conv.weight, conv.bias]
    if isinstance(norm, nn.BatchNorm2d):
        out += [norm.weight, norm.bias, norm.running_mean, norm.running_var]
    return out


def _copy_parts(model: DrivingModel, cnn: list[Tensor], lstm: list[Tensor]) -> None:
    with torch.no_grad():
        values = iter(cnn)
        for conv, norm in zip(model.cnn.convs, model.cnn.norms, strict=True):
            for target in _cnn_tensors(conv, norm):
                target.copy_(next(values))
        if next(values, None) is not None:
            raise ValueError("more CNN tensors than the model's layers hold")
        for p, v in zip((model.lstm.weight_ih, model.lstm.weight_hh, model.lstm.bias), lstm,
                        strict=True):
            p.copy_(v)


def _member_params(model: DrivingModel, index: Tensor,
                   cnn_index: Tensor | None = None) -> tuple[list[Tensor], list[Tensor]]:
    """Copies of the CNN tensors of CNNs ``cnn_index`` and the LSTMs of members ``index``.

    CNN tensors as :func:`_cnn_tensors` lists them; ``cnn_index`` defaults to ``index``
    (one CNN per member).
    """
    cnn = []
    lstm_index, index = index, index if cnn_index is None else cnn_index
    for conv, norm in zip(model.cnn.convs, model.cnn.norms, strict=True):
        out_per = conv.weight.shape[0] // model.cnn.heads
        rows = (index[:, None] * out_per + torch.arange(out_per, device=index.device)).reshape(-1)
        cnn += [t.detach()[rows].clone() for t in _cnn_tensors(conv, norm)]
    lstm = [p.detach()[lstm_index].clone() for p in
            (model.lstm.weight_ih, model.lstm.weight_hh, model.lstm.bias)]
    return cnn, lstm


def merge_driving(a: DrivingModel, b: DrivingModel) -> DrivingModel:
    """ABNet-sc: merge two driving ABNets into one with ``h_a + h_b`` heads (Theorem 3.2).

    The CNN and LSTM members are concatenated (``a``'s first), the BarrierNet heads merged by
    :func:`abnet.nn.merge` with ``tie="first"``: the lower-order branch is ``a``'s, and it
    keeps reading member 0 (``a``'s first head) as in ``a``. Two shared-trunk models give a
    shared-trunk model that keeps every CNN of both (``trunk_of`` says which CNN each head
    pools), so every head computes what it did before; a shared-trunk model and a per-head
    one are not merged.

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
    for name in ("lane_margin", "formulation", "tau", "pool", "trunk", "batch_norm", "target_loc",
                 "target_scale"):
        va, vb = getattr(a.config, name), getattr(b.config, name)
        if va != vb:
            raise ValueError(f"merge_driving needs the same {name}, got {va!r} and {vb!r}")
    extra: dict[str, Any] = {}
    if a.shared_trunk:
        extra["trunk_of"] = a.config.trunk_of + tuple(i + a.cnn.heads for i in b.config.trunk_of)
    cfg = DrivingModelConfig(**{
        **asdict(a.config), "kind": "abnet-sc", "members": a.members + b.members,
        "regions": a.config.regions + b.config.regions, **extra,
    })
    with torch.random.fork_rng(devices=[]):
        out = DrivingModel(cfg)
    ca, la = _member_params(a, torch.arange(a.members, device="cpu"),
                            torch.arange(a.cnn.heads, device="cpu"))
    cb, lb = _member_params(b, torch.arange(b.members, device="cpu"),
                            torch.arange(b.cnn.heads, device="cpu"))
    _copy_parts(out, [torch.cat(p) for p in zip(ca, cb, strict=True)],
                [torch.cat(p) for p in zip(la, lb, strict=True)])
    assert a.barrier is not None and b.barrier is not None
    out.policy.net = merge(a.barrier, b.barrier, tie="first")
    out.train(a.training)
    return out


def select_heads(model: DrivingModel, index: Sequence[int]) -> DrivingModel:
    """A sub-ABNet of the heads ``index`` (member 0 must be kept: it feeds the lower branch).

    Fusion weights are the selected ``softmax(theta)`` entries renormalised.
    """
    if model.barrier is None or model.kind == "bnet-up":
        raise TypeError(f"select_heads needs a driving ABNet, got {model.kind!r}")
    idx = torch.as_tensor(list(index), dtype=torch.long, device="cpu")
    if idx.numel() == 0 or int(idx[0]) != 0 or len(set(idx.tolist())) != idx.numel() or (
        int(idx.max()) >= model.members
    ):
        raise ValueError(f"index must list distinct heads in [0, {model.members}) starting with "
                         f"0, got {list(index)}")
    kind = "abnet-sc" if model.kind == "abnet-sc" else model.kind
    extra: dict[str, Any] = {}
    cnn_idx = None
    if model.shared_trunk:  # keep the CNNs the selected heads pool, renumbered
        of = [model.config.trunk_of[i] for i in idx.tolist()]
        used = sorted(set(of))
        extra["trunk_of"] = tuple(used.index(i) for i in of)
        cnn_idx = torch.as_tensor(used, dtype=torch.long, device="cpu")
    cfg = DrivingModelConfig(**{
        **asdict(model.config), "kind": kind if idx.numel() > 1 else "bnet",
        "members": idx.numel(), "regions": tuple(model.config.regions[i] for i in idx), **extra,
    })
    with torch.random.fork_rng(devices=[]):
        out = DrivingModel(cfg)
    cnn, lstm = _member_params(model, idx, cnn_idx)
    _copy_parts(out, cnn, lstm)
    state = {}
    for key, value in model.barrier.state_dict().items():
        keep = key.startswith("trunk.") or key == "theta"
        state[key] = value[idx] if keep else value
    assert out.barrier is not None
    out.barrier.load_state_dict(state)
    out.train(model.training)
    return out


_SET_BY_TRAINING = ("kind", "members")  # --model and --heads, not options


def _typed(key: str, value: Any, hint: Any, kind: str, text: bool) -> Any:
    """``value`` as the declared type ``hint`` of option ``key`` (see check_driving_options)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        arms = typing.get_args(hint)
        if value is None and type(None) in arms:
            return None
        problems = []
        for arm in arms:
            if arm is type(None):
                continue
            try:
                return _typed(key, value, arm, kind, text)
            except ValueError as err:
                problems.append(str(err))
        raise ValueError(problems[0] if len(problems) == 1 else
                         f"option {key}={value!r} of model {kind!r}: expected "
                         f"{' or '.join(_hint_name(a) for a in arms)}")
    if origin is tuple:
        args = typing.get_args(hint)
        if isinstance(value, (list, tuple)):
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(_typed(key, v, args[0], kind, text) for v in value)
            if len(value) == len(args):
                return tuple(_typed(key, v, a, kind, text)
                             for v, a in zip(value, args, strict=True))
        raise ValueError(f"option {key}={value!r} of model {kind!r}: expected "
                         f"{_hint_name(hint)}")
    if origin is dict:
        if isinstance(value, dict):
            return dict(value)
        raise ValueError(f"option {key}={value!r} of model {kind!r}: expected a JSON object")
    if hint in (bool, int, float, str):
        return check_option(kind, key, value, hint(), text=text)
    return value  # pragma: no cover - every field is one of the above


def _hint_name(hint: Any) -> str:
    if hint is type(None):
        return "null"
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_hint_name(args[0])}"
        return f"a list of {len(args)} {_hint_name(args[0])}s"
    return getattr(hint, "__name__", str(hint))


def check_driving_options(kind: str, options: dict[str, Any] | None, *,
                          text: bool = False) -> dict[str, Any]:
    """Driving model options (:class:`DrivingModelConfig` fields) as their declared types.

    Every value is checked against its field's annotation: ``bool`` fields take ``True`` /
    ``False`` only (with ``text``, command line values: also ``true`` / ``false`` / ``1`` /
    ``0``), numbers must be finite and within the option's range
    (:data:`abnet.models._policy.OPTION_RANGES`), tuples are lists of the right length and
    element type, ``None`` only where the field allows it. ``loss_scale`` also takes ``"std"``
    (:func:`abnet.train.train_driving`).

    Args:
        kind: the model (a key of :data:`DRIVING_MODELS`), for the messages.
        options: ``{field: value}``.
        text: the values come from the command line (strings may spell booleans, numbers).

    Returns:
        The options with their values converted (ints to floats where a float is declared,
        lists to tuples).

    Raises:
        ValueError: naming the first option that is unknown, of the wrong type or out of range.
    """
    hints = typing.get_type_hints(DrivingModelConfig)
    known = [f.name for f in fields(DrivingModelConfig) if f.name not in _SET_BY_TRAINING]
    out: dict[str, Any] = {}
    for key, value in dict(options or {}).items():
        if key in _SET_BY_TRAINING:
            raise ValueError(f"option {key} of model {kind!r} is set by the training itself "
                             "(--model / --heads), not as an option")
        if key not in known:
            raise ValueError(f"option {key}: not an option of model {kind!r}; its options: "
                             f"{', '.join(sorted(known))}")
        if key == "loss_scale" and value == "std":
            out[key] = value
            continue
        out[key] = _typed(key, value, hints[key], kind, text)
    given = {k: v for k, v in out.items() if not (k == "loss_scale" and v == "std")}
    try:  # the choices and ranges the configuration checks (formulation, pool, camera, ...)
        probe = DrivingModelConfig(kind=kind, members=1, **given)
        if probe.camera:
            Camera(**probe.camera)
    except (TypeError, ValueError) as err:
        raise ValueError(f"option {', '.join(given)} of model {kind!r}: {err}") from None
    return out


def build_driving_model(kind: str, members: int | None = None, **options: Any) -> DrivingModel:
    """A fresh :class:`DrivingModel` of ``kind`` (default members from the registry)."""
    if kind not in DRIVING_MODELS:
        raise ValueError(f"model must be one of {', '.join(DRIVING_MODELS)}, got {kind!r}")
    m = DRIVING_MODELS[kind][1] if members is None else members
    return DrivingModel(DrivingModelConfig(kind=kind, members=m, **options))
