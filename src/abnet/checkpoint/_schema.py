"""The checkpoint schema: every field checked before anything is built from it.

A checkpoint that was edited, truncated to a few fields or written by other code is refused
with one :class:`ValueError` naming the file and the field (``checkpoint runs/x/checkpoint.pt:
metadata.stats_std has 3 values <= 0 (must be positive)``), never loaded into a model that
then computes nonsense, and never left to a ``KeyError`` or ``TypeError`` deep in the loader.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import torch

from ..data._dataset import MAX_MAGNITUDE

__all__ = ["check_checkpoint", "check_norm_stats", "check_state_dict", "checkpoint_error"]

# far above the std (about 3e-33) at which inputs of the data's magnitude overflow float32
STD_FLOOR = 1e-30


def checkpoint_error(path: object, field: str, problem: str) -> ValueError:
    """The error of a checkpoint field: ``checkpoint PATH: FIELD PROBLEM``."""
    return ValueError(f"checkpoint {path}: {field} {problem}")


def _kind(value: object) -> str:
    return "None" if value is None else type(value).__name__


def _is_int(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _need(state: dict[str, Any], key: str, types: type | tuple[type, ...], path: object,
          what: str, *, optional: bool = False) -> Any:
    if key not in state:
        if optional:
            return None
        raise checkpoint_error(path, key, f"is missing (must be {what})")
    value = state[key]
    if optional and value is None:
        return None
    if not isinstance(value, types) or isinstance(value, bool) and bool not in (
            types if isinstance(types, tuple) else (types,)):
        raise checkpoint_error(path, key, f"is a {_kind(value)} (must be {what})")
    return value


def _check_history(history: list[Any], path: object) -> None:
    for i, record in enumerate(history):
        if not isinstance(record, dict):
            raise checkpoint_error(path, f"history[{i}]", f"is a {_kind(record)} (must be a "
                                   "dict of per-epoch numbers)")
        for key, value in record.items():
            if value is not None and not _is_number(value):
                raise checkpoint_error(path, f"history[{i}].{key}", f"is a {_kind(value)} "
                                       f"({value!r:.40}; must be a number or None)")


def _check_optimizer(optimizer: dict[str, Any], path: object) -> None:
    if not isinstance(optimizer.get("state"), dict):
        raise checkpoint_error(path, "optimizer.state", f"is a {_kind(optimizer.get('state'))}"
                               " (must be a dict, torch.optim's state_dict())")
    groups = optimizer.get("param_groups")
    if not isinstance(groups, list) or not all(
            isinstance(g, dict) and isinstance(g.get("params"), list) for g in groups):
        raise checkpoint_error(path, "optimizer.param_groups", "must be a list of dicts, each "
                               "with a list of params (torch.optim's state_dict())")


def _check_rng(rng: dict[str, Any], path: object) -> None:
    python = rng.get("python")
    if not isinstance(python, tuple | list) or len(python) != 3:
        raise checkpoint_error(path, "rng.python", f"is a {_kind(python)} (must be the "
                               "3-tuple of random.getstate())")
    numpy_state = rng.get("numpy")
    if isinstance(numpy_state, dict):
        key = numpy_state.get("key")
        if not isinstance(key, torch.Tensor) or key.dtype != torch.int64 or key.ndim != 1:
            raise checkpoint_error(path, "rng.numpy.key", f"is a {_kind(key)} (must be a 1-D "
                                   "int64 tensor)")
        for name in ("pos", "has_gauss"):
            if not _is_int(numpy_state.get(name)):
                raise checkpoint_error(path, f"rng.numpy.{name}",
                                       f"is a {_kind(numpy_state.get(name))} (must be an int)")
        if not _is_number(numpy_state.get("cached_gaussian")):
            raise checkpoint_error(path, "rng.numpy.cached_gaussian",
                                   f"is a {_kind(numpy_state.get('cached_gaussian'))} "
                                   "(must be a number)")
    elif not isinstance(numpy_state, tuple | list):
        raise checkpoint_error(path, "rng.numpy", f"is a {_kind(numpy_state)} (must be a "
                               "dict, NumPy's random state)")
    for name in ("torch", "generator"):
        if name == "generator" and name not in rng:
            continue
        value = rng.get(name)
        if not isinstance(value, torch.Tensor) or value.dtype != torch.uint8:
            kind = f"{value.dtype} tensor" if isinstance(value, torch.Tensor) else _kind(value)
            raise checkpoint_error(path, f"rng.{name}", f"is a {kind} (must be a uint8 "
                                   "tensor, torch's RNG state)")
    cuda = rng.get("cuda")
    if "cuda" in rng and not (isinstance(cuda, list | tuple) and all(
            isinstance(t, torch.Tensor) and t.dtype == torch.uint8 for t in cuda)):
        raise checkpoint_error(path, "rng.cuda", "must be a list of uint8 tensors")


def check_checkpoint(state: dict[str, Any], path: object, *, for_resume: bool = False) -> None:
    """Check the fields every checkpoint of this release has, before anything is built.

    Checks the types of ``epoch`` (an int ``>= 0``, at most ``train_config.epochs`` where
    recorded), ``model`` (the model config, a dict), ``model_state`` (a dict of tensors, the
    floating ones finite), ``metadata`` (a dict), ``history`` (a list of dicts of numbers),
    ``finalized`` (a bool); with ``for_resume``, also ``optimizer`` and ``rng`` (their
    containers, as ``torch.optim`` and :func:`abnet.checkpoint.capture_rng` write them).
    The format itself is checked by :func:`abnet.checkpoint.format_problem`; the state dict
    against a built model by :func:`check_state_dict`.

    Args:
        state: the checkpoint's contents (:func:`abnet.checkpoint.load_checkpoint`).
        path: the file, named in errors.
        for_resume: also check what a resumed run restores.

    Raises:
        ValueError: naming the file and the first field that is wrong.
    """
    epoch = _need(state, "epoch", numbers.Integral, path, "an int >= 0")
    if epoch < 0:
        raise checkpoint_error(path, "epoch", f"is {epoch} (must be >= 0)")
    train_config = _need(state, "train_config", dict, path, "a dict", optional=True)
    if train_config is not None and "epochs" in train_config:
        epochs = train_config["epochs"]
        if not _is_int(epochs) or epochs < 0:
            raise checkpoint_error(path, "train_config.epochs", f"is {epochs!r:.40} (must be an "
                                   "int >= 0)")
        if epoch > epochs:
            raise checkpoint_error(path, "epoch", f"is {epoch}, beyond the run's "
                                   f"train_config.epochs {epochs}")
    _need(state, "model", dict, path, "a dict, the model config")
    weights = _need(state, "model_state", dict, path, "a dict of tensors, the state dict")
    for key, value in weights.items():
        if not isinstance(key, str) or not isinstance(value, torch.Tensor):
            raise checkpoint_error(path, f"model_state[{key!r}]", f"is a {_kind(value)} "
                                   "(must be a tensor)")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad = int((~torch.isfinite(value)).sum())
            raise checkpoint_error(path, f"model_state[{key!r}]", f"has {bad} non-finite "
                                   "values (NaN or infinite weights)")
    _need(state, "metadata", dict, path, "a dict")
    history = _need(state, "history", list, path, "a list of per-epoch dicts",
                    optional=not for_resume)
    _check_history(history or [], path)
    if "finalized" in state and not isinstance(state["finalized"], bool):
        raise checkpoint_error(path, "finalized", f"is a {_kind(state['finalized'])} (must be "
                               "a bool)")
    _need(state, "finalize_info", dict, path, "a dict", optional=True)
    if for_resume:
        _need(state, "plan", dict, path, "a dict, the run's settings", optional=True)
        if not state.get("finalized"):
            _check_optimizer(_need(state, "optimizer", dict, path,
                                   "a dict, the optimizer's state_dict()"), path)
            _check_rng(_need(state, "rng", dict, path, "a dict, the random states"), path)


def check_state_dict(model: torch.nn.Module, weights: dict[str, torch.Tensor],
                     path: object) -> None:
    """Check a state dict against the model built from the checkpoint's config.

    Every key of ``model.state_dict()`` must be in ``weights`` and no other, each with the
    model's shape; where the model's tensor is floating the saved one must be as well (an
    integer tensor would be cast into the weights silently).

    Raises:
        ValueError: naming the file, the key and both shapes (or dtypes).
    """
    own = model.state_dict()
    for key, mine in own.items():
        if key not in weights:
            raise checkpoint_error(path, f"model_state[{key!r}]", "is missing (the model "
                                   f"built from its config has it, shape {tuple(mine.shape)})")
        saved = weights[key]
        if tuple(saved.shape) != tuple(mine.shape):
            raise checkpoint_error(path, f"model_state[{key!r}]", f"has shape "
                                   f"{tuple(saved.shape)}, the model built from its config "
                                   f"{tuple(mine.shape)}")
        if mine.is_floating_point() != saved.is_floating_point() or (
                mine.dtype == torch.bool) != (saved.dtype == torch.bool):
            raise checkpoint_error(path, f"model_state[{key!r}]", f"is {saved.dtype}, the "
                                   f"model's {mine.dtype} (weights must keep their kind)")
    extra = [key for key in weights if key not in own]
    if extra:
        raise checkpoint_error(path, f"model_state[{extra[0]!r}]", "is not a key of the model "
                               f"built from its config ({len(extra)} unexpected key(s))")


def check_norm_stats(metadata: dict[str, Any], size: int, path: object) -> None:
    """Check ``metadata.stats_mean`` / ``stats_std``: ``size`` finite numbers, std ``> 0``.

    Raises:
        ValueError: naming the file and the field.
    """
    for name in ("stats_mean", "stats_std"):
        field = f"metadata.{name}"
        values = metadata.get(name)
        if isinstance(values, torch.Tensor):
            values = values.tolist()
        if not isinstance(values, list | tuple) or not all(_is_number(v) for v in values):
            found = "missing" if values is None else f"a {_kind(values)}"
            raise checkpoint_error(path, field, f"is {found} (must be a list of {size} "
                                   "numbers)")
        if len(values) != size:
            raise checkpoint_error(path, field, f"has {len(values)} values, the model's input "
                                   f"size is {size}")
        bad = sum(not math.isfinite(float(v)) for v in values)
        if bad:
            raise checkpoint_error(path, field, f"has {bad} non-finite values")
        if name == "stats_std":
            bad = sum(float(v) <= 0 for v in values)
            if bad:
                raise checkpoint_error(path, field, f"has {bad} values <= 0 (must be positive)")
        # what a data file abnet reads can give (values within MAX_MAGNITUDE); beyond it the
        # normalised input overflows float32 or loses every digit
        low, high = (STD_FLOOR, MAX_MAGNITUDE) if name == "stats_std" else (0.0, MAX_MAGNITUDE)
        bad = sum(not low <= abs(float(v)) <= high for v in values)
        if bad:
            where = f"in [{low:g}, {high:g}]" if low else f"at most {high:g} in magnitude"
            raise checkpoint_error(path, field, f"has {bad} values that are not {where} (the "
                                   "range of the data abnet reads)")
