"""``train``: data, normalisation, seeding, model building and :func:`fit` in one call."""

from __future__ import annotations

import contextlib
import os
import pickle
import random
import sys
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .._device import resolve_device
from ..checkpoint import (
    CHECKPOINT_NAME,
    check_checkpoint,
    check_norm_stats,
    check_state_dict,
    checkpoint_error,
    format_problem,
    load_checkpoint,
    run_lock,
)
from ..data import (
    NormStats,
    TrajectoryDataset,
    load_mat,
    merge_every,
    split_every,
    split_trajectories,
)
from ..data._noise import InputNoise
from ..models import MODELS, Policy, build_policy
from ..tasks import Task, robot_task
from ._control import CONTROL_PLAN, policy_control
from ._logs import require_tensorboard
from ._loop import NoisySplit, Split, TrainConfig, TrainResult, fit

__all__ = [
    "DATA_NAME",
    "TrainedPolicy",
    "generate_data",
    "load_dataset",
    "load_policy",
    "seed_everything",
    "to_split",
    "train",
]

DATA_NAME = "data.npz"  # generated data kept next to the checkpoint (resume uses it)
MODEL_DTYPE = torch.float32


@dataclass
class TrainedPolicy:
    """A trained model with what is needed to run it.

    Attributes:
        policy: the :class:`Policy` (in eval mode).
        task: its :class:`Task`.
        stats: input normalisation statistics of its training data.
        metadata: the checkpoint's metadata (data source, seed, ...).
        result: the :class:`TrainResult` when it comes from :func:`train`, else ``None``.
    """

    policy: Policy
    task: Task
    stats: NormStats
    metadata: dict[str, Any]
    result: TrainResult | None = None

    def control(self, state: torch.Tensor, goal: torch.Tensor, *,
                return_info: bool = False) -> Any:
        """The applied control in raw units, normalisation inside (no input noise).

        Args:
            state: ``(B, n)`` true states.
            goal: ``(B, g)`` goals (robot2d: destination offset; manipulator: target).
            return_info: also return a ``ControlInfo`` (``feasible (B,)``: every QP of the
                sample was feasible).

        Returns:
            ``u (B, q)`` in the policy's dtype and on its device (the inputs move there),
            or ``(u, info)``.
        """
        return policy_control(self, state, goal, return_info=return_info)

    def __getstate__(self) -> dict[str, Any]:
        """The state for pickling and ``copy.deepcopy``, without :meth:`control`'s graphs."""
        state = dict(self.__dict__)
        state.pop(CONTROL_PLAN, None)
        return state


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _read_data(path: Path, read: Any) -> Any:
    """``read(path)``, with the errors of an unreadable file as one ``ValueError`` naming it."""
    if path.is_dir():
        raise ValueError(f"data file {path} is a folder")
    if not path.is_file():
        raise FileNotFoundError(f"no data file {path}")
    try:
        return read(path)
    except FileNotFoundError:
        raise
    except ValueError as err:
        if str(path) in str(err):  # the readers' own messages name the file
            raise
        raise ValueError(f"cannot read the data file {path}: {' '.join(str(err).split())}") \
            from err
    except (OSError, EOFError, KeyError, IndexError, TypeError, zipfile.BadZipFile,
            pickle.UnpicklingError) as err:
        raise ValueError(f"cannot read the data file {path}: {type(err).__name__}: "
                         f"{' '.join(str(err).split())}") from err
    except Exception as err:  # scipy's MatReadError (empty or not a MATLAB file), ...
        if type(err).__module__.split(".")[0] not in ("scipy", "numpy"):
            raise
        raise ValueError(f"cannot read the data file {path}: {type(err).__name__}: "
                         f"{' '.join(str(err).split())}") from err


def load_dataset(path: str | os.PathLike[str], task: Task | str) -> TrajectoryDataset:
    """Read the authors' ``.mat`` file or a dataset saved by ``TrajectoryDataset.save``.

    Raises:
        FileNotFoundError: when there is no file at ``path``.
        ValueError: when the file is of another task, of an unknown type, empty, truncated
            or otherwise unreadable.
    """
    task = robot_task(task)
    path = Path(path)
    if path.suffix == ".mat":
        return _read_data(path, lambda p: load_mat(p, env=task.name))
    if path.suffix == ".npz":
        data = _read_data(path, TrajectoryDataset.load)
        if data.env != task.name:
            raise ValueError(f"{path} holds {data.env!r} data, not {task.name!r}")
        return data
    raise ValueError(f"data must be a .mat or .npz file, got {str(path)!r}")


def load_test_set(path: str | os.PathLike[str], task: Task | str) -> TrajectoryDataset:
    """Like :func:`load_dataset`, but an authors' ``.mat`` file comes at full rate.

    Their ``*train*.mat`` / ``*valid*.mat`` pair is an every-tenth-row split of the same
    trajectories (:func:`abnet.data.merge_every`); given either file, the pair is merged back
    when both exist, so a closed-loop test compares controls with labels step by step.
    """
    path = Path(path)
    if path.suffix != ".mat":
        return load_dataset(path, task)
    task = robot_task(task)
    if "valid" in path.name:
        train_path, valid_path = path.with_name(path.name.replace("valid", "train")), path
    else:
        train_path, valid_path = path, path.with_name(path.name.replace("train", "valid"))
    if train_path != valid_path and train_path.is_file() and valid_path.is_file():
        return merge_every(load_dataset(train_path, task), load_dataset(valid_path, task))
    return load_dataset(path, task)


def generate_data(
    task: Task | str, *, n_trajectories: int, steps: int | None = None, seed: int = 0,
    explore: float = 0.1,
) -> TrajectoryDataset:
    """Label ``n_trajectories`` expert runs of ``steps`` steps (default ``task.steps``).

    The expert is ``task.expert(env)``, or the env's default ``abnet.experts.CBFQPExpert``.
    """
    from ..experts import generate_dataset

    task = robot_task(task)
    env = task.make_env()
    expert = None if task.expert is None else task.expert(env)
    return generate_dataset(env, expert, n_trajectories=n_trajectories,
                            steps=task.steps if steps is None else steps, seed=seed,
                            explore=explore)


def _sibling_valid(path: Path) -> Path | None:
    """``dataM_train.mat`` -> ``dataM_valid.mat`` when that file exists."""
    if "train" not in path.name:
        return None
    other = path.with_name(path.name.replace("train", "valid"))
    return other if other.is_file() else None


def _splits(
    dataset: TrajectoryDataset, valid: TrajectoryDataset | None, seed: int
) -> tuple[TrajectoryDataset, TrajectoryDataset]:
    if valid is not None:
        train = dataset.with_stats()
        return train, valid.with_stats(train.stats)
    if dataset.num_trajectories >= 2:
        return split_trajectories(dataset, 0.1, seed=seed)
    return split_every(dataset, 10)


def to_split(data: TrajectoryDataset, stats: NormStats, dtype: torch.dtype = MODEL_DTYPE,
             device: str | torch.device | None = None) -> Split:
    """Model tensors of a dataset: true states, normalised inputs, labels (on ``device``)."""
    device = None if device is None else torch.device(device)
    return Split(
        x=data.states.to(device=device, dtype=dtype),
        z=stats.normalize(data.inputs).to(device=device, dtype=dtype),
        u=data.labels.to(device=device, dtype=dtype),
    )


def _say(message: str, show: bool) -> None:
    if show:
        print(message, file=sys.stderr, flush=True)


def train(
    task: Task | str,
    model: str,
    *,
    heads: int | None = None,
    data: str | os.PathLike[str] | TrajectoryDataset | None = None,
    valid: str | os.PathLike[str] | TrajectoryDataset | None = None,
    epochs: int = 20,
    seed: int = 0,
    out: str | os.PathLike[str] | None = None,
    resume: bool = False,
    overwrite: bool = False,
    batch_size: int = 64,
    lr: float = 1e-3,
    options: dict[str, Any] | None = None,
    generate_trajectories: int | None = None,
    explore: float = 0.1,
    dagger: int = 0,
    fused_adam: bool = False,
    progress: bool = True,
    tensorboard: bool = False,
    device: str | torch.device | None = None,
    train_noise: InputNoise | None = None,
) -> TrainedPolicy:
    """Train a registry model on a task (Appendix B: Adam, lr 1e-3, MSE, batch 64).

    The model sees the observation normalised by the training split's mean and std; its
    HOCBF uses the true state.

    Args:
        task: ``"robot2d"``, ``"manipulator"`` or a :class:`Task`.
        model: registry name (see :func:`abnet.models.model_names`).
        heads: heads / members (default: the model's).
        data: the authors' ``.mat`` file, a saved ``.npz`` dataset, a dataset, or ``None``
            to generate ``generate_trajectories`` expert trajectories (kept in ``out``).
        valid: validation data; default: ``dataM_valid.mat`` beside a ``dataM_train.mat``,
            else 10% of the trajectories (seeded by ``seed``).
        epochs: epochs (a resumed run continues up to this number).
        seed: seeds the initialisation, the shuffling and the data split.
        out: checkpoint folder (``checkpoint.pt`` after every epoch). The run holds it
            (:func:`abnet.checkpoint.run_lock`): a second run into the same folder
            is refused while this one lives.
        resume: continue the run in ``out``; it must be the same run (model, data by
            content, generated trajectories, batch size, lr, seed), else ``ValueError``
            names what differs. ``epochs`` may grow an unfinished run.
        overwrite: start afresh in an ``out`` that holds a checkpoint (without it, or
            ``resume``, such a folder is refused).
        batch_size: mini-batch size.
        lr: Adam learning rate.
        options: model options (see :mod:`abnet.train`).
        generate_trajectories: trajectories generated when ``data`` is ``None`` (default 20;
            ``None`` also accepts the generated data kept in ``out`` whatever its size).
        explore: exploration noise of generated data (see
            :func:`abnet.experts.generate_dataset`).
        dagger: DAgger rounds after the first training (see :mod:`abnet.train._dagger`):
            each rolls the policy out from as many starts as the training data has
            trajectories, labels the visited states with the task's HOCBF-QP expert, and
            trains ``epochs`` more epochs on all data so far. Only the last round writes
            ``out`` (a run killed before it restarts from scratch; ``resume`` is refused).
        fused_adam: torch's fused Adam kernel (see :class:`abnet.train.TrainConfig`): a
            faster optimiser step for many parameters, rounded differently.
        progress: progress bar and messages on stderr.
        tensorboard: also write TensorBoard events into ``out/tensorboard`` (needs
            ``pip install 'abnet[logs]'``). With or without it, ``out`` gets the training
            logs ``metrics.csv`` (one row per epoch of the checkpoint's history) and
            ``loss.png`` (see :func:`abnet.train.fit`'s ``logs``; with ``dagger``, those of
            the last round).
        device: where the model trains: ``None`` or ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or
            ``"auto"`` (see :func:`abnet._device.resolve_device`). The training and
            validation tensors move there once; the expert data and DAgger's rollouts are
            simulated on the CPU. A run may resume on another device (bitwise only on the
            same one).
        train_noise: noise-aware training: every mini-batch's inputs are drawn anew with
            this :class:`abnet.eval.InputNoise` (one copy per member, or one shared draw),
            as the closed-loop tests perturb them (:class:`abnet.train.NoisySplit`); the
            validation loss reads clean inputs. ``None``: clean inputs.

    Returns:
        A :class:`TrainedPolicy` with the policy on ``device``.

    Raises:
        ValueError: for a bad setting, a folder that holds another run (or is in use by a
            live one), or a resume that would change the run.
        ImportError: for ``tensorboard=True`` without the ``tensorboard`` package.
    """
    device = resolve_device(device)
    task = robot_task(task)
    if model not in MODELS:
        raise ValueError(f"model must be one of {', '.join(MODELS)}, got {model!r}")
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other: continue the run in out, "
                         "or replace it")
    if isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 1:
        raise ValueError(f"epochs must be an int >= 1, got {epochs!r}")
    if options is not None and not isinstance(options, Mapping):
        raise TypeError(f"options must be a dict of model options, got "
                        f"{type(options).__name__}")
    if isinstance(dagger, bool) or not isinstance(dagger, int) or dagger < 0:
        raise ValueError(f"dagger must be an int >= 0, got {dagger!r}")
    if dagger and resume:
        raise ValueError("resume is not supported with dagger > 0 (only the last DAgger round "
                         "writes a checkpoint); train again without resume")
    if train_noise is not None and not isinstance(train_noise, InputNoise):
        raise TypeError(f"train_noise must be an InputNoise or None, got "
                        f"{type(train_noise).__name__}")
    if train_noise is not None and dagger:
        raise ValueError("train_noise is not supported with dagger > 0")
    if tensorboard:
        require_tensorboard()  # before any data is generated
    config = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                         progress=progress, fused_adam=fused_adam)
    rank0 = int(os.environ.get("RANK", "0")) == 0
    out_path = None if out is None else Path(out)
    with contextlib.ExitStack() as stack:
        if out_path is not None and rank0:
            stack.enter_context(run_lock(out_path))  # also checks that out is a writable folder
        has_checkpoint = out_path is not None and (out_path / CHECKPOINT_NAME).is_file()
        if resume and not has_checkpoint:
            raise FileNotFoundError(f"--resume: no {CHECKPOINT_NAME} in {out}")
        if has_checkpoint and not (resume or overwrite):
            raise ValueError(f"{out} already holds a checkpoint ({CHECKPOINT_NAME}): continue "
                             "that run with --resume (resume=True), or replace it with "
                             "--overwrite (overwrite=True)")
        return _train(
            task, model, config, heads=heads, data=data, valid=valid, out_path=out_path,
            resume=resume, overwrite=overwrite, options=options,
            generate_trajectories=generate_trajectories, explore=explore, dagger=dagger,
            show=progress and rank0, rank0=rank0, tensorboard=tensorboard, device=device,
            train_noise=train_noise,
        )


def _generated(
    task: Task, out_path: Path | None, trajectories: int | None, seed: int, explore: float,
    resume: bool, show: bool, rank0: bool,
) -> tuple[TrajectoryDataset, str]:
    """Expert data for a run without ``data``: the copy kept in ``out`` when it matches."""
    cached = None if out_path is None else out_path / DATA_NAME
    if cached is not None and cached.is_file():
        from ..experts import generation_settings

        dataset = load_dataset(cached, task)
        wanted = {"n_trajectories": trajectories, "seed": seed, "explore": explore}
        have = generation_settings(dataset)
        differ = {k: (have[k], v) for k, v in wanted.items()
                  if v is not None and have[k] is not None and have[k] != v}
        if not differ:
            _say(f"using the generated data in {cached}", show)
            return dataset, str(cached)
        shown = ", ".join(f"{k} {a} there, {b} asked" for k, (a, b) in differ.items())
        if resume:
            raise ValueError(f"cannot resume the run in {out_path}: its generated data "
                             f"{cached} differ ({shown}); resume with the run's own "
                             "--trajectories, --seed and --explore")
        _say(f"the generated data in {cached} differ ({shown}): generating them again", show)
    trajectories = 20 if trajectories is None else trajectories
    _say(f"no data given: generating {trajectories} expert trajectories (seed {seed})", show)
    dataset = generate_data(task, n_trajectories=trajectories, seed=seed, explore=explore)
    if cached is not None and rank0:
        dataset.save(cached)
    return dataset, str(cached) if cached is not None else "generated"


def _train(
    task: Task, model: str, config: TrainConfig, *, heads: int | None,
    data: str | os.PathLike[str] | TrajectoryDataset | None,
    valid: str | os.PathLike[str] | TrajectoryDataset | None, out_path: Path | None,
    resume: bool, overwrite: bool, options: dict[str, Any] | None,
    generate_trajectories: int | None, explore: float, dagger: int, show: bool, rank0: bool,
    tensorboard: bool = False,
    device: torch.device,
    train_noise: InputNoise | None = None,
) -> TrainedPolicy:
    seed = config.seed
    source: str
    if isinstance(data, TrajectoryDataset):
        dataset, source = data, str(data.metadata.get("source", "in-memory dataset"))
    elif data is not None:
        dataset, source = load_dataset(data, task), str(data)
        if valid is None:
            sibling = _sibling_valid(Path(data))
            if sibling is not None:
                valid = sibling
                _say(f"validation data: {sibling}", show)
    else:
        dataset, source = _generated(task, out_path, generate_trajectories, seed, explore,
                                     resume, show, rank0)
    if isinstance(valid, (str, os.PathLike)):
        valid = load_dataset(valid, task)
    train_ds, valid_ds = _splits(dataset, valid, seed)
    stats = train_ds.stats
    assert stats is not None

    env = task.make_env()
    hocbf = task.hocbf(env)
    seed_everything(seed)
    policy = build_policy(model, hocbf, env.obs_dim, hidden=task.hidden, heads=heads,
                          options=options).to(device)  # initialised on the CPU: same weights
    _say(f"{task.name}: training {model} ({policy.heads} head(s)) on {len(train_ds)} samples "
         f"/ {train_ds.num_trajectories} trajectories, validating on {len(valid_ds)}", show)
    metadata = {
        "task": task.name,
        "data_source": source,
        "train_samples": len(train_ds),
        "valid_samples": len(valid_ds),
        "stats_mean": stats.mean.tolist(),
        "stats_std": stats.std.tolist(),
        "seed": seed,
        "label": MODELS[model].label,
    }
    valid_split = to_split(valid_ds, stats, device=device)
    train_split: Split | NoisySplit = to_split(train_ds, stats, device=device)
    if train_noise is not None and train_noise.level != 0:
        metadata["train_noise"] = train_noise.describe()
        train_split = NoisySplit(train_split, train_ds.inputs.to(device), stats.mean.to(device),
                                 stats.std.to(device), train_noise, int(policy.input_copies))
    result = fit(policy, train_split, valid_split, config=config,
                 out=None if dagger else out_path, resume=resume, overwrite=overwrite,
                 metadata=metadata, tensorboard=tensorboard and not dagger)
    if dagger:
        result = _dagger(env, policy, train_ds, valid_split, stats, rounds=dagger,
                         config=config, out=out_path, overwrite=overwrite, metadata=metadata,
                         show=show, tensorboard=tensorboard)
    policy.eval()
    return TrainedPolicy(policy, task, stats, metadata, result)


def _dagger(
    env: Any, policy: Policy, train_ds: TrajectoryDataset, valid: Split, stats: NormStats, *,
    rounds: int, config: TrainConfig, out: Path | None, overwrite: bool,
    metadata: dict[str, Any], show: bool, tensorboard: bool = False,
) -> TrainResult:
    """DAgger rounds 1..``rounds`` after the first fit (see :func:`train`)."""
    from ..experts import CBFQPExpert
    from ._dagger import concat_datasets, learner_rollout

    expert = CBFQPExpert(env)
    steps = int(train_ds.time_index.max()) + 1
    aggregate = train_ds
    history: list[dict[str, Any]] = []
    result = None
    for r in range(1, rounds + 1):
        new, summary = learner_rollout(
            policy, env, expert, stats, n_trajectories=train_ds.num_trajectories, steps=steps,
            seed=config.seed + 7919 * r, first_id=int(aggregate.trajectory_ids.max()) + 1,
        )
        aggregate = concat_datasets(aggregate, new)
        history.append({"round": r, **summary, "samples": len(aggregate)})
        _say(f"DAgger round {r}/{rounds}: learner vs expert MSE on visited states "
             f"{summary['expert_gap']:.4g}, min b {summary['min_barrier']:.3g}; training on "
             f"{len(aggregate)} samples", show)
        metadata.update(dagger=history, train_samples=len(aggregate))
        result = fit(policy, to_split(aggregate, stats, device=valid.x.device), valid,
                     config=replace(config, seed=config.seed + r),
                     out=out if r == rounds else None, overwrite=overwrite, metadata=metadata,
                     tensorboard=tensorboard and r == rounds)
    assert result is not None
    return result


def load_policy(path: str | os.PathLike[str], *,
                device: str | torch.device | None = None) -> TrainedPolicy:
    """Rebuild a trained model from a checkpoint file or folder written by :func:`train`.

    Args:
        path: the checkpoint file or its folder.
        device: where the policy goes: ``None`` or ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or
            ``"auto"`` (see :func:`abnet._device.resolve_device`); a checkpoint written on
            any device loads on any other.
    """
    device = resolve_device(device)
    state = load_checkpoint(path)
    shown = Path(path) / CHECKPOINT_NAME if Path(path).is_dir() else path
    return policy_from_state(state, shown, device=device)


def policy_from_state(state: dict[str, Any], path: object, *,
                      device: str | torch.device | None = None) -> TrainedPolicy:
    """The :class:`TrainedPolicy` of a checkpoint's contents (``path`` names it in errors)."""
    device = resolve_device(device)
    raw_meta = state.get("metadata", {})
    meta = dict(raw_meta) if isinstance(raw_meta, dict) else {}
    problem = format_problem(state) or (
        "it holds a driving model" if meta.get("task") == "driving" else None)
    if problem is not None:
        raise ValueError(f"the checkpoint at {path} is not a robot-task model of train "
                         f"({problem})")
    check_checkpoint(state, path)
    if "task" not in meta:
        raise ValueError(f"the checkpoint at {path} has no task metadata (not written by train)")
    if not isinstance(meta["task"], str):
        raise checkpoint_error(path, "metadata.task", f"is a {type(meta['task']).__name__} "
                               "(must be a task name)")
    try:
        task = robot_task(meta["task"])
    except ValueError as err:
        raise checkpoint_error(path, "metadata.task", f"is not a robot task ({err})") from None
    env = task.make_env()
    cfg = _model_config(state["model"], path)
    finalized = bool(state.get("finalized", False))
    try:
        policy = build_policy(
            cfg["name"], task.hocbf(env), cfg["in_features"], hidden=cfg["hidden"],
            heads=cfg["heads"], options=cfg["options"], finalized=finalized,
        )
    except (ValueError, TypeError, KeyError) as err:
        raise checkpoint_error(path, "model", f"does not build a model ({err})") from None
    check_state_dict(policy, state["model_state"], path)
    check_norm_stats(meta, cfg["in_features"], path)
    policy.load_state_dict(state["model_state"])
    policy.to(device).eval()
    stats = NormStats(
        torch.tensor(meta["stats_mean"], dtype=torch.float64),
        torch.tensor(meta["stats_std"], dtype=torch.float64),
    )
    meta["epoch"] = int(state["epoch"])
    meta["finalized"] = finalized
    meta["history"] = list(state.get("history", []))
    meta["finalize"] = dict(state.get("finalize_info", {}))
    return TrainedPolicy(policy, task, stats, meta)


def _model_config(cfg: dict[str, Any], path: object) -> dict[str, Any]:
    """A robot model's recorded config, its fields checked (``path`` names it in errors)."""
    def bad(field: str, what: str) -> ValueError:
        value = cfg.get(field)
        found = "missing" if field not in cfg else f"{value!r:.40}"
        return checkpoint_error(path, f"model.{field}", f"is {found} (must be {what})")

    if not isinstance(cfg.get("name"), str):
        raise bad("name", "a model name")
    size = cfg.get("in_features")
    if not isinstance(size, int) or isinstance(size, bool) or size < 1:
        raise bad("in_features", "an int >= 1")
    hidden = cfg.get("hidden")
    if not isinstance(hidden, list | tuple) or not all(
            isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in hidden):
        raise bad("hidden", "a list of ints >= 1")
    heads = cfg.get("heads")
    if heads is not None and (not isinstance(heads, int) or isinstance(heads, bool)
                              or heads < 1):
        raise bad("heads", "an int >= 1")
    if not isinstance(cfg.get("options", {}), dict):
        raise bad("options", "a dict")
    return {"name": cfg["name"], "in_features": size, "hidden": tuple(hidden),
            "heads": heads, "options": dict(cfg.get("options", {}))}
