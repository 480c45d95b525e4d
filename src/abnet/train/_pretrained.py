"""Pretrained policies shipped with the package: safetensors weights and a JSON card each.

A pretrained policy ``TASK/NAME`` (e.g. ``robot2d/abnet-10``) is two files in
``abnet/pretrained/TASK/``: ``NAME.safetensors`` (the model's ``state_dict``, no code) and
``NAME.json`` (the card: the architecture, the normalisation statistics, how the training data
were generated, the command that trained it, the evaluation settings and metrics, and the
sha256 of the weights file, checked on every load). ``scripts/build_pretrained.py`` writes
both from a checkpoint of :func:`abnet.train.train`.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch

from .._device import resolve_device
from ..checkpoint import FORMAT, atomic_write_text, format_problem, load_checkpoint
from ._api import TrainedPolicy, load_policy, policy_from_state

__all__ = [
    "CARD_FORMAT",
    "NOT_SHIPPED",
    "PREFIX",
    "PRETRAINED_DIR",
    "list_pretrained",
    "load_pretrained",
    "load_trained",
    "pretrained_name",
    "pretrained_test_set",
    "write_card",
    "write_pretrained",
]

PRETRAINED_DIR = Path(__file__).resolve().parent.parent / "pretrained"
CARD_FORMAT = "abnet-pretrained-v1"
PREFIX = "pretrained:"  # how the CLI's --checkpoint names a pretrained policy
# Trained like the others but left out of the package, with the reason (measured sizes).
NOT_SHIPPED = {
    "manipulator/abnet-100": "8,949,745 parameters, 35.8 MB in float32: more than twice the "
    "package's whole size budget (15 MB); train it with `abnet train manipulator --model abnet "
    "--heads 100`",
}


def _cards(root: Path) -> dict[str, dict[str, Any]]:
    """``{name: card}`` of the cards under ``root`` (``root/TASK/NAME.json``)."""
    cards = {}
    for path in sorted(root.glob("*/*.json")):
        try:
            card = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise ValueError(f"pretrained card {path}: not readable JSON ({err})") from None
        if not isinstance(card, dict) or card.get("format") != CARD_FORMAT:
            continue
        name = f"{path.parent.name}/{path.stem}"
        _check_card(card, name, path)
        cards[name] = card
    return cards


# a card's fields read by load_pretrained, with their types
_CARD_FIELDS = {"weights": dict, "weights.file": str, "weights.sha256": str,
                "normalization": dict, "checkpoint": dict, "checkpoint.model": dict,
                "checkpoint.metadata": dict, "checkpoint.epoch": int,
                "checkpoint.history": list, "checkpoint.finalized": bool,
                "checkpoint.finalize_info": dict}


def _check_card(card: dict[str, Any], name: str, path: Path) -> None:
    """A ValueError naming the card and the field unless ``card`` holds what a load reads."""
    def bad(field: str, problem: str) -> ValueError:
        return ValueError(f"pretrained card {path}: {field} {problem}")

    for field, kind in _CARD_FIELDS.items():
        value: Any = card
        for key in field.split("."):
            value = value.get(key) if isinstance(value, dict) else None
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise bad(field, f"is {'missing' if value is None else type(value).__name__} "
                      f"(must be a {kind.__name__})")
    if card.get("name") != name or card.get("task") != name.split("/")[0]:
        raise bad("name / task", f"are {card.get('name')!r} / {card.get('task')!r}, but the "
                  f"card's place names {name!r}")
    if card["checkpoint"]["metadata"].get("task") != card["task"]:
        raise bad("checkpoint.metadata.task", f"is {card['checkpoint']['metadata'].get('task')!r}"
                  f", the card's task is {card['task']!r}")
    file = card["weights"]["file"]
    if Path(file).name != file or file in ("", ".", ".."):
        raise bad("weights.file", f"is {file!r}: must be a file name beside the card")


def list_pretrained(*, root: str | os.PathLike[str] | None = None) -> list[dict[str, Any]]:
    """The cards of the shipped pretrained policies, sorted by name.

    Args:
        root: folder of the cards (default: the package's ``abnet/pretrained``).

    Returns:
        One dict per policy (its JSON card; ``card["name"]`` is what
        :func:`load_pretrained` takes).
    """
    return list(_cards(PRETRAINED_DIR if root is None else Path(root)).values())


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _safetensors() -> Any:
    try:
        import safetensors.torch
    except ImportError as err:  # a dependency of abnet: a broken install
        raise ImportError("the pretrained policies need the safetensors package (a dependency "
                          "of abnet): pip install safetensors") from err
    return safetensors.torch


def _card(name: str, root: Path) -> dict[str, Any]:
    if not isinstance(name, str):
        raise TypeError(f"name must be a str such as 'robot2d/abnet-10', got "
                        f"{type(name).__name__}")
    cards = _cards(root)
    if name not in cards:
        known = ", ".join(cards) or "none"
        why = f" (not shipped: {NOT_SHIPPED[name]})" if name in NOT_SHIPPED else ""
        raise ValueError(f"no pretrained policy {name!r}{why}; the known ones are: {known}")
    return cards[name]


def load_pretrained(name: str, *, device: str | torch.device | None = None,
                    root: str | os.PathLike[str] | None = None) -> TrainedPolicy:
    """A shipped pretrained policy, by name (see :func:`list_pretrained`).

    The result is what :func:`abnet.train.load_policy` returns for the checkpoint the policy
    was built from: the same model, weights (stored as trained, float32), normalisation
    statistics and metadata (plus ``metadata["pretrained"]``, the name).

    Args:
        name: ``"TASK/NAME"``, e.g. ``"robot2d/abnet-10"``.
        device: where the policy goes, as in :func:`abnet.train.load_policy` (``None`` or
            ``"cpu"``, ``"cuda"``, ``"cuda:N"``, ``"auto"``).
        root: folder of the cards and weights (default: the package's ``abnet/pretrained``).

    Returns:
        A :class:`abnet.train.TrainedPolicy` in eval mode.

    Raises:
        ValueError: an unknown name (the message lists the known ones), a device this
            machine does not have, or a weights file whose sha256 differs from the card's
            (changed or damaged).
    """
    device = resolve_device(device)
    folder = PRETRAINED_DIR if root is None else Path(root)
    card = _card(name, folder)
    weights = folder / name.split("/")[0] / card["weights"]["file"]
    if not weights.is_file():
        raise FileNotFoundError(f"pretrained {name}: its weights file {weights} is missing")
    digest = _sha256(weights)
    if digest != card["weights"]["sha256"]:
        raise ValueError(f"pretrained {name}: the weights file {weights} has sha256 {digest}, "
                         f"but its card records {card['weights']['sha256']}: the file was "
                         "changed or damaged; refusing to load it (reinstall abnet)")
    load_file = _safetensors().load_file
    saved = card["checkpoint"]
    metadata = {**saved["metadata"], "stats_mean": card["normalization"]["mean"],
                "stats_std": card["normalization"]["std"]}
    state = {"format": FORMAT, "model": saved["model"], "finalized": saved["finalized"],
             "model_state": load_file(str(weights)), "metadata": metadata,
             "epoch": saved["epoch"], "history": saved["history"],
             "finalize_info": saved["finalize_info"]}
    trained = policy_from_state(state, f"pretrained:{name}", device=device)
    trained.metadata["pretrained"] = name
    return trained


def pretrained_name(source: str | os.PathLike[str]) -> str | None:
    """``NAME`` when ``source`` is ``"pretrained:NAME"``, else ``None`` (a checkpoint path)."""
    text = os.fspath(source)
    return text[len(PREFIX):] if text.startswith(PREFIX) else None


def load_trained(source: str | os.PathLike[str], *,
                 device: str | torch.device | None = None) -> TrainedPolicy:
    """A checkpoint file or folder (:func:`load_policy`), or ``"pretrained:NAME"``."""
    name = pretrained_name(source)
    if name is None:
        return load_policy(source, device=device)
    return load_pretrained(name, device=device)


def pretrained_test_set(name: str, *, root: str | os.PathLike[str] | None = None) -> Any:
    """The test set of a pretrained policy's card, generated again (a ``TrajectoryDataset``).

    The card's ``evaluation.test_set`` records the expert, the number of trajectories, the
    seed and the exploration noise; the expert and simulators are deterministic, so this is
    the set its metrics were measured on.
    """
    from ..experts import generate_dataset
    from ..tasks import robot_task

    card = _card(name, PRETRAINED_DIR if root is None else Path(root))
    spec = card["evaluation"]["test_set"]
    env = robot_task(card["task"]).make_env()
    return generate_dataset(env, n_trajectories=int(spec["n_trajectories"]),
                            seed=int(spec["seed"]), explore=float(spec["explore"]))


def _split_name(name: str) -> tuple[str, str]:
    parts = name.split("/")
    if len(parts) != 2 or not all(parts) or any(p.startswith(".") for p in parts):
        raise ValueError(f"name must be 'TASK/NAME' such as 'robot2d/abnet-10', got {name!r}")
    return parts[0], parts[1]


def write_card(card: dict[str, Any], *, root: str | os.PathLike[str] | None = None) -> Path:
    """Write ``card`` as ``root/TASK/NAME.json`` (``card["name"]`` is ``"TASK/NAME"``)."""
    task, stem = _split_name(card["name"])
    folder = (PRETRAINED_DIR if root is None else Path(root)) / task
    return atomic_write_text(folder / f"{stem}.json", json.dumps(card, indent=2) + "\n")


def write_pretrained(checkpoint: str | os.PathLike[str], name: str, *,
                     root: str | os.PathLike[str] | None = None,
                     fields: dict[str, Any] | None = None) -> dict[str, Any]:
    """Turn a checkpoint of :func:`abnet.train.train` into a pretrained policy's two files.

    Writes ``root/TASK/STEM.safetensors`` (the model's ``state_dict`` as trained) and
    ``root/TASK/STEM.json`` (the card) for ``name = "TASK/STEM"``; the same checkpoint gives
    the same bytes.

    Args:
        checkpoint: checkpoint file or folder.
        name: ``"TASK/STEM"``; ``TASK`` must be the checkpoint's task.
        root: destination folder (default: the package's ``abnet/pretrained``).
        fields: more card entries (data, training, evaluation, ...), added as given.

    Returns:
        The card (a JSON-ready dict).
    """
    save_file = _safetensors().save_file
    task, stem = _split_name(name)
    state = load_checkpoint(checkpoint)
    problem = format_problem(state)
    if problem is not None:
        raise ValueError(f"the checkpoint at {checkpoint} is {problem}")
    meta = dict(state.get("metadata") or {})
    if meta.get("task") != task:
        raise ValueError(f"name {name!r} names task {task!r}, but the checkpoint at "
                         f"{checkpoint} holds a {meta.get('task')!r} model")
    parameters = sum(p.numel() for p in policy_from_state(state, checkpoint).policy
                     .parameters())  # (also checks every field before anything is written)
    folder = (PRETRAINED_DIR if root is None else Path(root)) / task
    folder.mkdir(parents=True, exist_ok=True)
    weights = folder / f"{stem}.safetensors"
    tensors = {k: v.detach().contiguous() for k, v in state["model_state"].items()}
    # (one metadata entry: safetensors writes a map's entries in no fixed order)
    save_file(tensors, str(weights), metadata={"format": CARD_FORMAT})
    cfg = state["model"]
    mean, std = meta.pop("stats_mean"), meta.pop("stats_std")
    card = {
        "format": CARD_FORMAT, "name": name, "task": task, "model": cfg["name"],
        "label": meta.get("label"), "heads": int(cfg["heads"]),
        "parameters": parameters,
        "weights": {"file": weights.name, "bytes": weights.stat().st_size,
                    "sha256": _sha256(weights),
                    "dtypes": sorted({str(v.dtype).replace("torch.", "")
                                      for v in tensors.values()})},
        "normalization": {"mean": mean, "std": std,
                          "note": "z_normalised = (z - mean) / std, per model input, of the "
                          "training split"},
        "checkpoint": {"model": cfg, "finalized": bool(state["finalized"]),
                       "epoch": int(state["epoch"]), "history": list(state.get("history", [])),
                       "finalize_info": dict(state.get("finalize_info", {})),
                       "train_config": dict(state.get("train_config") or {}),
                       "metadata": meta},
        **(fields or {}),
    }
    write_card(card, root=root)
    return card

