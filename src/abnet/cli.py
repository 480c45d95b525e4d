"""Command line: ``abnet train | eval | reproduce``.

Examples::

    abnet train robot2d --model abnet --heads 10 --data dataM_train.mat --epochs 20 --out runs/ab10
    abnet eval robot2d --checkpoint runs/ab10 --test-data test.npz --runs 100 --json ab10.json
    abnet eval robot2d --checkpoint pretrained:robot2d/abnet-10 --json ab10.json
    abnet reproduce robot2d --quick --out runs/repro
    abnet train driving --model abnet-att --heads 10 --out runs/att
    abnet eval driving --checkpoint runs/att --runs 100 --noise 0.5 --json att.json
    abnet reproduce driving --quick
    torchrun --nproc_per_node 2 -m abnet train robot2d --model bnet --out runs/ddp
"""

from __future__ import annotations

import argparse
import errno
import importlib
import json
import os
import pickle
import signal
import sys
import tempfile
import threading
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

from ._version import __version__

__all__ = ["build_parser", "main"]

_TASKS = ("robot2d", "manipulator", "driving")
NOISE_DRAWS = ("shared", "per-member")  # abnet.data._noise.NOISE_DRAWS (no torch import here)
DEFAULT_THREADS = 1  # measured: benchmarks/threads.py, BENCHMARKS.md
SUMMARY_NAME = "train_summary.json"  # what abnet train writes into --out beside the checkpoint


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line on stderr (exit status 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {' '.join(message.split())} (see {self.prog} --help)\n")


def _option(text: str) -> tuple[str, Any]:
    """``key=value`` with the value parsed as JSON when it can be (numbers, booleans)."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"options are key=value, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _number(text: str, kind: type = float) -> Any:
    try:
        return kind(text)
    except ValueError:
        what = "a number" if kind is float else "an integer"
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def _fraction(text: str) -> float:
    value = _number(text)
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return value


def _rate(text: str) -> float:
    value = _number(text)
    if not 0.0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return value


def _share(text: str) -> float:
    value = _number(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1), got {text}")
    return value


def _seed(text: str) -> int:
    value = _number(text, int)
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, 2**63), got {text}")
    return value


def _count(text: str) -> int:
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The ``abnet`` argument parser."""
    from ._device import DEVICE_HELP, device_option
    from .models import DRIVING_MODELS, model_names

    models = sorted(set(model_names()) | set(DRIVING_MODELS))
    parser = _Parser(
        prog="abnet", description="Attention BarrierNet: train, evaluate and reproduce the "
        "paper's benchmarks (robot2d, manipulator, driving).",
    )
    parser.add_argument("--version", action="version", version=f"abnet {__version__}",
                        help="print the version and exit")
    sub = parser.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--threads", type=_positive, default=None,
                        help="torch intra-op threads (default 1 per process: these small "
                        "models gain little from more and slow down badly on a shared "
                        "machine; see BENCHMARKS.md)")

    tr = sub.add_parser("train", parents=[common],
                        help="train one model (data parallel under torchrun)")
    tr.add_argument("task", choices=_TASKS, help="the benchmark: " + ", ".join(_TASKS))
    tr.add_argument("--model", required=True, choices=models,
                    help=f"robots: {', '.join(model_names())}; driving: "
                    f"{', '.join(k for k, v in DRIVING_MODELS.items() if v[2])}")
    tr.add_argument("--heads", type=_positive, default=None,
                    help="heads / ensemble members / dropout samples (default: the model's)")
    tr.add_argument("--data", type=Path, default=None,
                    help="the authors' .mat file or a generated .npz dataset (driving: an "
                    "episode folder); default: generate expert data into --out")
    tr.add_argument("--valid", type=Path, default=None,
                    help="validation data (default: dataM_valid.mat beside dataM_train.mat, "
                    "else 10%% of the trajectories)")
    tr.add_argument("--trajectories", type=_positive, default=None,
                    help="expert trajectories generated when --data is not given (default 20)")
    tr.add_argument("--episodes", type=_positive, default=None,
                    help="driving: NMPC episodes generated when --data is not given "
                    "(default 200)")
    tr.add_argument("--epochs", type=_positive, default=None,
                    help="default 20 (robots), 5 (driving)")
    tr.add_argument("--batch-size", type=_positive, default=None,
                    help="default 64 samples (robots), 4 windows of --seq-len frames "
                    "(driving)")
    tr.add_argument("--seq-len", type=_positive, default=None,
                    help="driving: frames per training window (default 32, the authors')")
    tr.add_argument("--val-fraction", type=_share, default=None,
                    help="driving: share of the episodes held out for the validation loss "
                    "(default 0.1)")
    tr.add_argument("--lr", type=_rate, default=None, help="Adam learning rate (default 1e-3)")
    tr.add_argument("--fused-adam", action="store_true",
                    help="robots: torch's fused Adam kernel (a faster optimiser step for "
                    "many parameters, e.g. --heads 100; rounded differently)")
    tr.add_argument("--seed", type=_seed, default=None, help="default 0")
    tr.add_argument("--out", type=Path, required=True,
                    help="checkpoint folder (--data / --valid may lie in it only under names "
                    "it does not write: not data.npz, checkpoint.pt, ...)")
    tr.add_argument("--resume", action="store_true",
                    help="continue the run in --out (same data, --lr, --seed, --batch-size; "
                    "--epochs may grow an unfinished run)")
    tr.add_argument("--overwrite", action="store_true",
                    help="replace a checkpoint already in --out by a fresh run")
    tr.add_argument("--option", type=_option, action="append", default=[], metavar="KEY=VALUE",
                    help="model option, e.g. dropout=0.2 (e2e-mcd), aux=0.5 (abnet); each KEY "
                    "once")
    tr.add_argument("--explore", type=_fraction, default=0.1,
                    help="robots, generated data: exploration noise of the expert runs, as a "
                    "fraction of the control bounds (0: the expert's own trajectories)")
    tr.add_argument("--dagger", type=_count, default=0, metavar="K",
                    help="robots: K DAgger rounds (label the learner's visited states with "
                    "the HOCBF-QP expert and train on the aggregate); off by default")
    tr.add_argument("--train-noise", type=_fraction, default=None, metavar="LEVEL",
                    help="robots: noise-aware training, every mini-batch's inputs perturbed "
                    "anew as abnet eval --noise perturbs them (off by default)")
    tr.add_argument("--train-noise-mode", choices=("uniform", "gaussian"), default=None,
                    help="robots: the noise of --train-noise, as eval's --noise-mode "
                    "(default uniform)")
    tr.add_argument("--train-noise-shared", action="store_true",
                    help="robots: one draw of --train-noise for all heads (one sensor); "
                    "otherwise every head gets its own")
    tr.add_argument("--no-progress", action="store_true",
                    help="no progress bar and no per-epoch lines")
    tr.add_argument("--tensorboard", action="store_true",
                    help="also write TensorBoard events into --out/tensorboard (pip install "
                    "'abnet[logs]'); metrics.csv and loss.png are written either way")

    ev = sub.add_parser("eval", parents=[common],
                        help="closed-loop test of a checkpoint under input noise")
    ev.add_argument("task", choices=_TASKS, help="the benchmark the model was trained on")
    ev.add_argument("--checkpoint", type=Path, required=True,
                    help="checkpoint file or the folder abnet train wrote, or pretrained:NAME "
                    "(see abnet pretrained)")
    ev.add_argument("--test-data", type=Path, default=None,
                    help=".mat or .npz with the test trajectory (default: the data generated "
                    "next to the checkpoint; pretrained:NAME: its card's test set)")
    ev.add_argument("--trajectory", type=int, default=None,
                    help="id of the test trajectory (default: the one whose goal is nearest "
                    "to the mean goal)")
    ev.add_argument("--runs", type=_positive, default=100,
                    help="closed-loop runs, each with its own noise draws (driving: its own "
                    "scenario); default 100, as in the paper")
    ev.add_argument("--noise", type=_fraction, default=None,
                    help="input noise level (default 0.1); driving: image noise as a fraction "
                    "of the value range (default 0)")
    ev.add_argument("--noise-mode", choices=("uniform", "gaussian"), default="uniform",
                    help="uniform: ±noise·|input| on the raw input (the paper's text); "
                    "gaussian: std noise on the normalised input (the authors' code)")
    ev.add_argument("--noise-draws", choices=NOISE_DRAWS, default="shared",
                    help="shared: one noise draw per step for the whole model (one sensor; "
                    "the default); per-member: one draw per head / ensemble member / dropout "
                    "sample (the paper's protocol; driving: a model on one shared CNN trunk "
                    "still takes one image copy)")
    ev.add_argument("--steps", type=_positive, default=None,
                    help="control steps per run (default: the test trajectory's length; "
                    "driving: 100)")
    ev.add_argument("--seed", type=_seed, default=0,
                    help="seed of the noise and MC-dropout masks (driving: and of the "
                    "scenarios); default 0")
    ev.add_argument("--json", type=Path, default=None,
                    help="write the metrics here (not over a file the command reads, nor "
                    "inside the installed package)")

    rp = sub.add_parser("reproduce", parents=[common],
                        help="train and evaluate the models of Table 1 / 2 / 3 and 4")
    rp.add_argument("task", choices=_TASKS, help="the benchmark: " + ", ".join(_TASKS))
    rp.add_argument("--quick", action="store_true",
                    help="reduced run that ends within about 10 minutes (driving: aims at 15, "
                    "100 closed-loop runs per table) on 2 CPU cores")
    rp.add_argument("--data", type=Path, default=None,
                    help="training data (.mat or .npz); default: generate with the expert")
    rp.add_argument("--out", type=Path, default=None,
                    help="output folder (default runs/<task>); --data may not lie in it")
    rp.add_argument("--epochs", type=_positive, default=None,
                    help="training epochs of every model (default: the plan's)")
    rp.add_argument("--runs", type=_positive, default=None,
                    help="closed-loop test runs per model (default: the plan's)")
    rp.add_argument("--trajectories", type=_positive, default=None,
                    help="robots: generated training trajectories (default: the paper's 100 / "
                    "1000, --quick 50 / 30)")
    rp.add_argument("--explore", type=_fraction, default=None,
                    help="exploration noise of the generated training data, a fraction of the "
                    "control bounds (robots: default 0.1; driving: default 0, the expert's own "
                    "episodes)")
    rp.add_argument("--seed", type=_seed, default=0,
                    help="seed of data generation, training and the tests (default 0)")
    rp.add_argument("--noise-draws", choices=NOISE_DRAWS, default=None,
                    help="noise process of every row's tests: shared, one draw per step for "
                    "the whole model (one sensor; the plans' default), or per-member, one "
                    "draw per head / ensemble member (the paper's protocol); the cached "
                    "models are tested again, not trained again")
    rp.add_argument("--models", default=None,
                    help="comma-separated subset of the table rows, e.g. BNet,ABNet-10 "
                    "(driving: kinds or labels, e.g. bnet,ABNet-att)")
    rp.add_argument("--workers", type=_positive, default=2,
                    help="processes that train the models (driving: also run the tests), "
                    "each with --threads torch threads; the tables do not depend on it, "
                    "but for the full manipulator plan's ABNet-100, trained first alone on "
                    "the threads of all the workers (default 2)")
    rp.add_argument("--tensorboard", action="store_true",
                    help="every model trained also writes TensorBoard events into its folder "
                    "(models/<name>/tensorboard; pip install 'abnet[logs]'); metrics.csv and "
                    "loss.png are written either way")

    ex = sub.add_parser("export", parents=[common],
                        help="write a trained robot policy or a safety filter as one graph "
                        "(ONNX, torch.export or AOTInductor) for a control loop")
    source = ex.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", type=Path,
                        help="checkpoint file or folder of a robot2d / manipulator model, or "
                        "pretrained:NAME")
    source.add_argument("--filter", metavar="SPEC",
                        help="a safety filter instead of a policy: robot2d or manipulator "
                        "(the env's default abnet.cbf.SafetyFilter.from_env, checked at "
                        "states around its obstacles), or FILE.py:NAME, the SafetyFilter "
                        "object NAME of a Python file: this imports FILE.py and so runs its "
                        "code (only name a file you trust); checked at --check "
                        "standard-normal states (abnet.export.export_filter(states=...) "
                        "checks at states of your own)")
    ex.add_argument("--format", required=True, choices=("onnx", "pt2", "aoti"),
                    help="onnx (ONNX Runtime; pip install 'abnet[export]'), pt2 "
                    "(torch.export) or aoti (that program compiled to native code by "
                    "AOTInductor: a C++ compiler, about a minute)")
    ex.add_argument("--out", type=Path, required=True,
                    help="the file to write, FILE.onnx for onnx, FILE.pt2 for pt2 and aoti "
                    "(replaced only once written and checked; not the input checkpoint)")
    ex.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                    help="dtype of the graph's inputs, weights and control (its QPs compute "
                    "in float64 either way; default float64)")
    ex.add_argument("--check", type=int, default=1000,
                    help="states at which the written file is compared with PyTorch "
                    "(default 1000; 0: none)")
    pt = sub.add_parser("pretrained", help="list the pretrained policies shipped with abnet "
                        "(use them as --checkpoint pretrained:NAME)")
    pt.add_argument("--json", action="store_true", help="print their cards (JSON) instead of "
                    "the table")
    pt.set_defaults(threads=None)
    for command, default in ((tr, "auto"), (ev, "auto"), (rp, "auto"), (ex, "cpu")):
        # export: a control loop's program is built for the CPU unless asked
        command.add_argument("--device", type=device_option, default=default,
                             help=DEVICE_HELP)
    return parser


def _device(args: argparse.Namespace) -> Any:
    """``--device`` as a ``torch.device``; driving runs on the CPU (``auto`` picks it there)."""
    from ._device import resolve_device

    if getattr(args, "task", None) == "driving":
        if args.device not in ("auto", "cpu"):
            raise ValueError(f"--device {args.device}: the driving task runs on the CPU (its "
                             "renderer, NMPC expert and per-run road HOCBF are CPU code); "
                             "use --device cpu or auto")
        return resolve_device("cpu")
    return resolve_device(args.device, name="--device")


def _run_settings(args: argparse.Namespace) -> None:
    """Fill the options not given: from the run's checkpoint on ``--resume``, else defaults.

    A resumed run keeps its own settings unless an option is given again; a given value that
    differs from the run's is refused by the training functions, naming it.
    """
    from .checkpoint import CHECKPOINT_NAME, check_checkpoint, format_problem, load_checkpoint

    if args.resume and (args.out / CHECKPOINT_NAME).is_file():
        state = load_checkpoint(args.out)
        if format_problem(state) is None:
            check_checkpoint(state, args.out / CHECKPOINT_NAME, for_resume=True)
        model = dict(state.get("model") or {})
        saved = {**dict(state.get("plan") or {}), **dict(state.get("train_config") or {}),
                 "heads": model.get("heads", model.get("members"))}
        for key in ("heads", "epochs", "batch_size", "lr", "seed", "episodes", "seq_len",
                    "val_fraction"):
            if getattr(args, key) is None and saved.get(key) is not None:
                setattr(args, key, saved[key])
        args.fused_adam = args.fused_adam or bool(saved.get("fused_adam"))
        source = dict(state.get("metadata") or {}).get("data_source")
        if (args.task != "driving" and args.data is None and isinstance(source, str)
                and Path(source).suffix in (".mat", ".npz") and Path(source).is_file()
                and Path(source).resolve() != (args.out / "data.npz").resolve()):
            args.data = Path(source)  # the file the run was trained on (checked by content)
    robots = args.task != "driving"
    defaults = {"epochs": 20 if robots else 5, "batch_size": 64 if robots else 4, "lr": 1e-3,
                "seed": 0, "episodes": 200, "seq_len": 32, "val_fraction": 0.1}
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)


def _cmd_train(args: argparse.Namespace) -> int:
    from .checkpoint import atomic_write_text

    if args.resume and args.overwrite:
        raise ValueError("--resume and --overwrite exclude each other: continue the run in "
                         "--out, or replace it")
    if args.task == "driving" and args.fused_adam:
        raise ValueError("--fused-adam is for the robot tasks (robot2d, manipulator), not "
                         "driving")
    other = ({"--episodes": args.episodes, "--seq-len": args.seq_len,
              "--val-fraction": args.val_fraction} if args.task != "driving" else
             {"--trajectories": args.trajectories, "--dagger": args.dagger or None,
              "--train-noise": args.train_noise, "--train-noise-mode": args.train_noise_mode,
              "--train-noise-shared": args.train_noise_shared or None})
    given = [flag for flag, value in other.items() if value is not None]
    if given:
        family = "driving" if args.task != "driving" else "robot (robot2d, manipulator)"
        raise ValueError(f"{', '.join(given)}: for the {family} task(s), not {args.task}")
    _refuse_repeated_options(args.option)
    _check_tensorboard(args.tensorboard)
    _refuse_overwrite(args.out, args.data, args.valid, option="--out", folder=True,
                      writes=_run_folder_names())
    _device(args)  # a bad --device fails before any work
    _run_settings(args)
    summary = _train_driving(args) if args.task == "driving" else _train_robot(args)
    if int(os.environ.get("RANK", "0")) == 0:
        atomic_write_text(args.out / SUMMARY_NAME, json.dumps(summary, indent=2) + "\n")
        print(json.dumps(summary))
    _shutdown_distributed()
    if summary["ranks_agree"] is False:
        print("error: the data-parallel ranks ended with different parameters", file=sys.stderr)
        return 1
    return 0


def _summary(args: argparse.Namespace, heads: int, history: list[dict[str, Any]],
             **fields: Any) -> dict[str, Any]:
    last = history[-1] if history else {}
    return {"task": args.task, "model": args.model, "heads": heads, "epochs": len(history),
            "train_loss": last.get("train_loss"), "val_loss": last.get("val_loss"), **fields}


def _train_robot(args: argparse.Namespace) -> dict[str, Any]:
    from .models import model_names
    from .train import train

    if args.model not in model_names():
        raise ValueError(f"--model must be one of {', '.join(model_names())} for {args.task}, "
                         f"got {args.model!r}")
    options = _model_options(args.model, args.option)
    if args.train_noise is None and (args.train_noise_mode or args.train_noise_shared):
        raise ValueError("--train-noise-mode and --train-noise-shared need --train-noise LEVEL")
    train_noise = None
    if args.train_noise is not None:
        from .eval import InputNoise

        train_noise = InputNoise(level=args.train_noise,
                                 mode=args.train_noise_mode or "uniform",
                                 shared=args.train_noise_shared)
    trained = train(
        args.task, args.model, heads=args.heads, data=args.data, valid=args.valid,
        epochs=args.epochs, seed=args.seed, out=args.out,
        resume=args.resume, overwrite=args.overwrite,
        batch_size=args.batch_size, lr=args.lr, options=options,
        generate_trajectories=args.trajectories, explore=args.explore, dagger=args.dagger,
        fused_adam=args.fused_adam, progress=not args.no_progress,
        tensorboard=args.tensorboard, train_noise=train_noise,
        device=_device(args),
    )
    res = trained.result
    assert res is not None
    return _summary(args, trained.policy.heads, res.history, world_size=res.world_size,
                    ranks_agree=res.ranks_agree, resumed_from=res.resumed_from,
                    seconds=res.seconds, checkpoint=str(res.checkpoint), finalize=res.finalize)


def _train_driving(args: argparse.Namespace) -> dict[str, Any]:
    from .train._driving import train_driving

    res = train_driving(
        args.model, out=args.out, heads=args.heads, data=args.data, episodes=args.episodes,
        epochs=args.epochs, batch_size=args.batch_size, seq_len=args.seq_len,
        val_fraction=args.val_fraction, lr=args.lr, seed=args.seed,
        options=_driving_options(args.model, args.option),
        progress=not args.no_progress, resume=args.resume, overwrite=args.overwrite,
        tensorboard=args.tensorboard,
    )
    return _summary(args, res.model.members, res.history, world_size=res.world_size,
                    ranks_agree=res.ranks_agree, seconds=res.seconds,
                    checkpoint=str(res.checkpoint), data=str(res.data),
                    val_episodes=list(res.val_episodes),
                    dropped={str(k): v for k, v in (res.dropped or {}).items()})


def _refuse_repeated_options(given: list[tuple[str, Any]]) -> None:
    """A key given twice to ``--option`` is refused (otherwise one value would silently win)."""
    for key in dict.fromkeys(k for k, _ in given):
        values = [v if isinstance(v, str) else json.dumps(v) for k, v in given if k == key]
        if len(values) > 1:
            raise ValueError(f"--option {key} is given {len(values)} times ("
                             + ", ".join(f"{key}={v}" for v in values) + "): give it once")


def _model_options(model: str, given: list[tuple[str, Any]]) -> dict[str, Any]:
    """``--option`` values of a robot model, each parsed as its declared type (or refused)."""
    from .models import MODELS, check_option

    defaults = MODELS[model].factory.defaults
    unknown = sorted({key for key, _ in given} - set(defaults))
    if unknown:
        raise ValueError(f"--option {', '.join(unknown)}: not an option of model {model!r}; "
                         f"its options: {', '.join(sorted(defaults)) or 'none'}")
    try:
        return {key: check_option(model, key, value, defaults[key], text=True)
                for key, value in given}
    except ValueError as err:
        raise ValueError(f"--{err}") from None


def _driving_options(model: str, given: list[tuple[str, Any]]) -> dict[str, Any]:
    """``--option`` values of a driving model, each parsed as its declared type (or refused)."""
    from .models import check_driving_options

    try:
        return check_driving_options(model, dict(given), text=True)
    except ValueError as err:
        raise ValueError(f"--{err}") from None


def _shutdown_distributed() -> None:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        # every rank reaches teardown together: a gloo rank that destroys its group while a peer
        # is still writing the summary has aborted ("terminate called without an active
        # exception") under load
        dist.barrier()
        dist.destroy_process_group()


def _test_trajectory(args: argparse.Namespace, task: str) -> Any:
    from .data import select_test_trajectory
    from .train import load_test_set
    from .train._api import DATA_NAME
    from .train._pretrained import pretrained_name, pretrained_test_set

    path = args.test_data
    name = pretrained_name(args.checkpoint)
    if path is None and name is not None:
        data = pretrained_test_set(name)
        spec = ", ".join(f"{k} {v}" for k, v in data.metadata.items()
                         if k in ("n_trajectories", "seed", "explore"))
        source = f"{args.checkpoint}'s card test set (generated: {spec})"
    elif path is None:
        path = (args.checkpoint if args.checkpoint.is_dir() else args.checkpoint.parent) / DATA_NAME
        if not path.is_file():
            raise ValueError(f"--test-data is required (no generated {path} to use)")
    if path is not None:
        data, source = load_test_set(path, task), str(path)
    if args.trajectory is not None:
        ids = data.trajectories.tolist()
        if args.trajectory not in ids:
            raise ValueError(f"--trajectory {args.trajectory} not in {source} "
                             f"(ids {ids[0]}..{ids[-1]})")
        data = data.trajectory(args.trajectory)
    return select_test_trajectory(data), source


def _eval_driving(args: argparse.Namespace) -> int:
    from .data._noise import noise_process
    from .eval._driving import evaluate_driving
    from .train._pretrained import pretrained_name

    if pretrained_name(args.checkpoint) is not None:
        raise ValueError("the pretrained policies are robot2d and manipulator models (see "
                         "abnet pretrained); there are no pretrained driving models")
    if args.test_data is not None or args.trajectory is not None:
        raise ValueError("driving tests on random scenarios: --test-data / --trajectory do "
                         "not apply")
    noise = 0.0 if args.noise is None else args.noise
    _refuse_overwrite(args.json, args.checkpoint, option="--json")
    if args.json is not None:
        _check_output_file(args.json, "--json")
    shared = args.noise_draws == "shared"
    result = evaluate_driving(args.checkpoint, runs=args.runs, noise=noise, seed=args.seed,
                              steps=args.steps, shared_noise=shared, json_path=args.json)
    m = result.metrics
    print(f"{m['label']} ({m['members']} members), {args.runs} runs, image noise {noise:g}"
          + (f", {noise_process(m['noise_draws'] == 1)}" if noise else "") + ":")
    if m["diverged_rate"]:
        print(f"  {m['diverged_rate']:.0%} of the runs diverged (non-finite state or control); "
              "they count as crashes")
    print(f"  CRASH {m['crash_rate']:.0%} | PASS {m['pass_rate']:.0%} | SAFETY "
          f"{m['safety']:.3f} | CONSER. {m['conservativeness_mean']:.3f} ± "
          f"{m['conservativeness_std']:.3f} | u1 unc. {m['u1_uncertainty']:.4f} | u2 unc. "
          f"{m['u2_uncertainty']:.4f}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from .checkpoint import atomic_write_text
    from .data._noise import noise_process
    from .eval import InputNoise, evaluate
    from .models import MODELS
    from .train._pretrained import load_trained

    if args.task == "driving":
        _device(args)
        return _eval_driving(args)
    if args.noise is None:
        args.noise = 0.1
    _refuse_overwrite(args.json, args.checkpoint, args.test_data, option="--json")
    if args.json is not None:
        _check_output_file(args.json, "--json")
    trained = load_trained(args.checkpoint, device=_device(args))
    if trained.task.name != args.task:
        raise ValueError(f"{args.checkpoint} is a {trained.task.name!r} model, "
                         f"not {args.task!r}")
    test, source = _test_trajectory(args, args.task)
    noise = InputNoise(args.noise, args.noise_mode, shared=args.noise_draws == "shared")
    env = trained.task.make_env()
    result = evaluate(trained.policy, env, test, trained.stats, runs=args.runs, noise=noise,
                      seed=args.seed, steps=args.steps, goal_tol=trained.task.goal_tol,
                      overtime=trained.task.overtime)
    gap = result.settings["reference_step_error"]
    if gap is not None and gap > 1e-3:
        print(f"warning: the test trajectory is not a rollout of this simulator at dt (median "
              f"one-step state gap {gap:.3g}); the MSE compares controls with labels of the same "
              "row index, which is only approximately time aligned", file=sys.stderr)
    name = trained.policy.name
    report = {
        "model": name, "label": MODELS[name].label, "heads": trained.policy.heads,
        "task": args.task, "checkpoint": str(args.checkpoint), "test_data": source,
        **result.to_dict(),
    }
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
    m = result.metrics
    print(f"{report['label']} ({trained.policy.heads} heads), {args.runs} runs, noise "
          f"{args.noise} {args.noise_mode}, {noise_process(noise.shared)}:")
    print(f"  MSE {m.mse:.4g} ± {m.mse_std:.3g} | SAFETY {m.safety:.3f} | CONSER. "
          f"{m.conservativeness_mean:.3f} ± {m.conservativeness_std:.3f} | "
          + " | ".join(f"u{i + 1} unc. {v:.4f}" for i, v in enumerate(m.uncertainty))
          + f" | crash {m.crash_rate:.0%} | goal {m.goal_rate:.0%}"
          + (f" | diverged {m.diverged_rate:.0%}" if m.diverged_rate else ""))
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from .reproduce import reproduce

    _check_tensorboard(args.tensorboard)
    out = Path("runs") / args.task if args.out is None else args.out  # (reproduce's default)
    _refuse_overwrite(out, args.data, option="--out", folder=True)
    models = None if args.models is None else [s.strip() for s in args.models.split(",")]
    reproduce(args.task, quick=args.quick, data=args.data, out=args.out, epochs=args.epochs,
              runs=args.runs, seed=args.seed, models=models, trajectories=args.trajectories,
              explore=args.explore, noise_draws=args.noise_draws, workers=args.workers,
              tensorboard=args.tensorboard,
              device=_device(args))
    return 0


def _check_tensorboard(wanted: bool) -> None:
    """``--tensorboard`` without the tensorboard package: a user error, before any work."""
    if not wanted:
        return
    from .train._logs import require_tensorboard

    try:
        require_tensorboard()
    except ImportError as err:
        raise ValueError(str(err)) from err


def _set_threads(threads: int | None) -> None:
    """One intra-op thread per process unless asked otherwise (see ``--threads``)."""
    import torch

    if threads is None:
        world = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
        threads = 1 if world > 1 else DEFAULT_THREADS
    torch.set_num_threads(threads)


FILTER_ENVS = ("robot2d", "manipulator")  # `abnet export --filter NAME`: the env's default


def _filter_file(spec: str) -> tuple[Path, str]:
    """``FILE.py:NAME`` of ``--filter`` as ``(file, name)``; a ValueError names the forms."""
    file, sep, name = spec.rpartition(":")
    if not sep or not file or not name.isidentifier():
        raise ValueError(f"--filter {spec!r}: give {' or '.join(FILTER_ENVS)}, or FILE.py:NAME "
                         "(a Python file and the name of a SafetyFilter object in it)")
    return Path(file), name


def _load_filter(spec: str) -> tuple[Any, Any]:
    """The ``SafetyFilter`` of ``--filter`` and the env to draw its check states around.

    ``robot2d`` / ``manipulator``: ``SafetyFilter.from_env`` of the env; ``FILE.py:NAME``:
    the object ``NAME`` of the file, imported (its code runs) as a module of its own.
    """
    import importlib.util

    from .cbf import SafetyFilter

    if spec in FILTER_ENVS:
        from .envs import Manipulator, Robot2D

        env = (Robot2D if spec == "robot2d" else Manipulator)()
        return SafetyFilter.from_env(env), env
    file, name = _filter_file(spec)
    if not file.is_file():
        raise ValueError(f"--filter {spec}: no file {file}")
    module_name = f"_abnet_filter_{file.stem}"
    module_spec = importlib.util.spec_from_file_location(module_name, file)
    if module_spec is None or module_spec.loader is None:
        raise ValueError(f"--filter {spec}: {file} cannot be imported as Python (name it .py)")
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[module_name] = module  # (dataclasses and pickling look the module up)
    try:
        module_spec.loader.exec_module(module)
    finally:
        del sys.modules[module_name]
    if not hasattr(module, name):
        found = sorted(k for k, v in vars(module).items() if isinstance(v, SafetyFilter))
        raise ValueError(f"--filter {spec}: {file} defines no {name!r} (its SafetyFilter "
                         f"objects: {', '.join(found) or 'none'})")
    filt = getattr(module, name)
    if not isinstance(filt, SafetyFilter):
        raise ValueError(f"--filter {spec}: {name} in {file} is a {type(filt).__name__}, not "
                         "an abnet.cbf.SafetyFilter")
    return filt, None


def _cmd_export(args: argparse.Namespace) -> int:
    import torch

    from .export import export_filter, export_policy
    from .export._export import check_suffix
    from .train._pretrained import load_pretrained, pretrained_name

    if args.check < 0:
        raise ValueError(f"--check must be >= 0, got {args.check}")
    user_file = None
    if args.filter is not None and args.filter not in FILTER_ENVS:
        user_file = _filter_file(args.filter)[0]
    _refuse_overwrite(args.out, args.checkpoint, user_file, option="--out")
    check_suffix(args.format, args.out, names=("--format", "--out"))
    _check_output_file(args.out, "--out")
    options = {"format": args.format, "dtype": getattr(torch, args.dtype), "check": args.check,
               "device": _device(args)}
    try:
        if args.filter is not None:
            filt, env = _load_filter(args.filter)
            _, info = export_filter(filt, args.out, env=env, **options)
        else:
            name = pretrained_name(args.checkpoint)
            source = args.checkpoint if name is None else load_pretrained(name)
            _, info = export_policy(source, args.out, **options)
    except (ImportError, RuntimeError) as err:  # onnx / onnxscript, or no compiler for aoti
        raise ValueError(str(err)) from err
    print(json.dumps({"out": str(info.path), "format": info.format, "model": info.model,
                      "dtype": info.dtype, "checked_states": info.checked,
                      "max_error": info.max_error if info.checked else None,
                      "flag_mismatches": info.flag_mismatches}))
    return 0


def _cmd_pretrained(args: argparse.Namespace) -> int:
    from .data._noise import noise_process
    from .train import list_pretrained
    from .train._pretrained import NOT_SHIPPED

    cards = list_pretrained()
    if args.json:
        print(json.dumps(cards, indent=2))
        return 0
    print(f"{'name':<24} {'task':<12} {'heads':>5} {'params':>10} {'MB':>6}  closed loop "
          "(card's test)")
    for card in cards:
        m, ev = card["evaluation"]["metrics"], card["evaluation"]
        print(f"{card['name']:<24} {card['task']:<12} {card['heads']:>5} "
              f"{card['parameters']:>10,} {card['weights']['bytes'] / 1e6:>6.2f}  "
              f"MSE {m['mse']:.3g} | SAFETY {m['safety']:.3f} | crash {m['crash_rate']:.0%} | "
              f"goal {m['goal_rate']:.0%} ({ev['runs']} runs, noise {ev['noise']:g}, "
              f"{noise_process(ev['shared_noise'])})")
    for name, why in NOT_SHIPPED.items():
        print(f"not shipped: {name}: {why}")
    print("use: abnet eval TASK --checkpoint pretrained:NAME; "
          "abnet.train.load_pretrained(NAME)")
    return 0


def _same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` name one file (through links), or would once ``a`` is written."""
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet)
        return os.path.realpath(a) == os.path.realpath(b)


def _run_folder_names() -> tuple[str, ...]:
    """What ``abnet train`` writes at the top of its run folder, so what a run folder holds.

    Besides these, the temporary files of its atomic writes (``.NAME.XXXXXXXX.tmp``), which
    the next run that holds the folder removes.
    """
    from .checkpoint import CHECKPOINT_NAME, LOCK_NAME
    from .train._api import DATA_NAME
    from .train._logs import LOSS_PLOT_NAME, METRICS_NAME, TENSORBOARD_DIR

    return (CHECKPOINT_NAME, DATA_NAME, METRICS_NAME, LOSS_PLOT_NAME, SUMMARY_NAME,
            TENSORBOARD_DIR, LOCK_NAME)


def _pretrained_files(name: str) -> list[Path]:
    """The card and the weights file that ``pretrained:NAME`` reads."""
    from .train import _pretrained

    task, _, stem = name.partition("/")
    card = _pretrained.PRETRAINED_DIR / task / f"{stem}.json"
    try:
        weights = str(json.loads(card.read_text(encoding="utf-8"))["weights"]["file"])
    except (OSError, ValueError, KeyError, TypeError):  # not a policy: its load reports it
        weights = f"{stem}.safetensors"
    return [card, card.parent / Path(weights).name]


def _read_paths(given: Path | str) -> list[Path]:
    """The files and folders a command reads for its input ``given`` (as given, not resolved).

    ``pretrained:NAME``: its card and weights. A ``.npz`` or ``.py`` file: itself; a ``.mat``
    file: also the other file of an authors' ``*train*`` / ``*valid*`` pair, read with it.
    Anything else is a checkpoint file or folder: also the run folder's files
    (:func:`_run_folder_names`; eval's default test data is its ``data.npz``), in the folder
    named and, for a linked file, in the folder of the file it links to.
    """
    from .train._pretrained import pretrained_name

    name = pretrained_name(given)
    if name is not None:
        return _pretrained_files(name)
    path = Path(given)
    if path.suffix in (".mat", ".npz", ".py") and not path.is_dir():
        pair = [path.with_name(path.name.replace(a, b))
                for a, b in (("train", "valid"), ("valid", "train"))
                if path.suffix == ".mat" and a in path.name]
        return [path, *pair]
    folders = [path] if path.is_dir() else [path.parent, Path(os.path.realpath(path)).parent]
    return [path, *(folder / n for folder in folders for n in _run_folder_names())]


def _refuse_overwrite(out: Path | None, *inputs: Path | str | None, option: str = "--json",
                      folder: bool = False, writes: Sequence[str] | None = None) -> None:
    """Refuse, before any work, an output that would replace what the command reads.

    Every output of every command comes here first. ``out`` is an output file or, with
    ``folder``, an output folder in which the command writes the top-level names ``writes``
    (``None``: files anywhere in it). A ValueError names ``option`` and the path when

    - ``out`` is inside the installed abnet package (its code and pretrained policies);
    - ``out`` is an input or a file the inputs make the command read (:func:`_read_paths`:
      a run folder's files, a pretrained card and its weights, the other ``.mat`` file);
    - the output folder holds an input under a name it writes (or a link of that name to an
      input), or anywhere in it when ``writes`` is ``None``.

    Paths are compared with links resolved (``os.path.realpath``, also for an ``out`` that
    does not exist yet; ``os.path.samefile`` for hard links).
    """
    if out is None:
        return
    target = Path(os.path.realpath(out))
    package = Path(os.path.realpath(Path(__file__).parent))
    if target == package or package in target.parents:
        raise ValueError(f"{option} {out} is inside the installed abnet package ({package}); "
                         "abnet never writes there (its code and pretrained policies): give "
                         "a path outside it")
    for given in inputs:
        if given is None:
            continue
        for path in _read_paths(given):
            if _same_file(out, path):
                raise ValueError(f"{option} {out} is the input {path}; writing it would destroy "
                                 f"the input: give another {'folder' if folder else 'file name'}")
            if not folder:
                continue
            real = Path(os.path.realpath(path))
            first = real.relative_to(target).parts[0] if target in real.parents else None
            if first is not None and writes is None:
                raise ValueError(f"{option} {out} holds the input {path}; this command writes "
                                 f"and replaces files anywhere in {option} (its cache of data, "
                                 "models, tables and figures), so no input may lie in it: "
                                 f"move the input out of it, or give another {option}")
            temporary = first is not None and first.startswith(".") and first.endswith(".tmp")
            if first is not None and (first in (writes or ()) or temporary):
                raise ValueError(f"{option} {out} holds the input {path} under {first}, a name "
                                 f"this command writes there ({', '.join(writes or ())}, its "
                                 "temporary .NAME.XXXXXXXX.tmp files); writing it would "
                                 f"destroy the input: give another {option}, or an input from "
                                 "outside it (one under any other name there is kept)")
            for name in writes or ():
                if _same_file(Path(out) / name, path):
                    raise ValueError(f"{option} {out}: its {name} leads to the input {path}; "
                                     "writing it would destroy the input: remove that link, "
                                     f"or give another {option}")


def _check_output_file(path: Path, option: str) -> None:
    """Fail now, not after the work, when ``path`` cannot be written."""
    from .checkpoint import check_output_folder

    if path.is_dir():
        raise ValueError(f"{option} {path} is a folder; give a file name")
    parent = path.parent
    check_output_folder(parent, f"{option} {path}")
    if parent.exists() and not parent.is_dir():
        raise ValueError(f"{option} {path}: {parent} is a file, not a folder")
    parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryFile(dir=parent):  # PermissionError, read-only file system, ...
        pass
    if path.exists() and not os.access(path, os.W_OK):
        raise PermissionError(errno.EACCES, f"{option}: cannot write", str(path))


def _user_errors() -> tuple[type[BaseException], ...]:
    """Errors that a bad input or a failing disk raise: reported in one line, no traceback."""
    errors: list[type[BaseException]] = [ValueError, OSError, EOFError, zipfile.BadZipFile,
                                         pickle.UnpicklingError]
    try:
        from scipy.io.matlab import MatReadError
    except ImportError:  # pragma: no cover - scipy is a dependency
        pass
    else:
        errors.append(MatReadError)
    return tuple(errors)


class Terminated(BaseException):
    """Raised in the main process by ``SIGTERM`` (as ``KeyboardInterrupt`` by ``SIGINT``)."""


_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}
_SIGNALLED: list[int] = []  # the signals raised as exceptions in this main() call
# what each command imports (torch, matplotlib, scipy, ...): done while a signal still ends
# the process at once, since an exception raised inside an import can be caught and dropped
_COMMAND_MODULES = {"train": ("train", "train._driving", "checkpoint"),
                    "eval": ("eval", "eval._driving", "train._pretrained", "checkpoint"),
                    "reproduce": ("reproduce",), "export": ("export", "train._pretrained"),
                    "pretrained": ("train",)}


def _exit_at_once(signum: int, frame: Any) -> NoReturn:
    """While the command starts (nothing written yet): the one line, then exit."""
    os.write(2, b"interrupted\n")
    os._exit(_STATUS.get(signum, 1))


def _raise_signal(signum: int, frame: Any) -> NoReturn:
    """At work: raise (``KeyboardInterrupt`` / :class:`Terminated`) so the command cleans up.

    A second signal while the first is being handled, or after code that caught it, ends the
    process at once (the operating system still releases the run folder's lock).
    """
    if _SIGNALLED:
        _exit_at_once(signum, frame)
    _SIGNALLED.append(signum)
    if signum == signal.SIGTERM:
        raise Terminated(signum)
    raise KeyboardInterrupt


def _interrupted(args: argparse.Namespace | None) -> str:
    """The one line an interrupted command ends with."""
    if args is None or args.command != "train":  # (None: while the command starts)
        return "interrupted"
    try:  # an import the signal cut short leaves modules half made: import nothing new
        resumable = (args.out / "checkpoint.pt").is_file()
    except OSError:
        return "interrupted"
    if resumable:
        return f"interrupted: the run in {args.out} can be resumed with --resume"
    return f"interrupted: no checkpoint was written in {args.out} yet"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``abnet`` command; returns the exit status.

    A user error (bad option, unreadable file, folder in use, full disk, ...) prints one
    ``error: ...`` line on stderr and returns 2; ``ABNET_DEBUG=1`` raises it instead.
    ``SIGINT`` (Ctrl-C) and ``SIGTERM`` end the command with one ``interrupted`` line and
    status 130 / 143, its run folder's lock released and temporary files removed (a
    training run resumes from its last epoch's checkpoint with ``--resume``); while the
    command starts (imports, nothing written yet) and at a second signal, at once.
    """
    handlers = {"train": _cmd_train, "eval": _cmd_eval, "reproduce": _cmd_reproduce,
                "export": _cmd_export, "pretrained": _cmd_pretrained}
    handle = threading.current_thread() is threading.main_thread()  # where signals land
    previous = {s: signal.getsignal(s) for s in _STATUS} if handle else {}
    # a SIGINT ignored (a background job of a shell without job control) stays ignored
    watched = [s for s, h in previous.items() if s == signal.SIGTERM or h is not signal.SIG_IGN]
    _SIGNALLED.clear()
    for sig in watched:  # before the parser imports torch: a signal at any time: one line
        signal.signal(sig, _exit_at_once)
    args = None
    try:
        args = build_parser().parse_args(argv)
        _set_threads(args.threads)
        for name in _COMMAND_MODULES[args.command]:
            importlib.import_module(f"{__package__}.{name}")
        for sig in watched:
            signal.signal(sig, _raise_signal)
        return handlers[args.command](args)
    except (KeyboardInterrupt, Terminated, Exception) as err:
        if os.environ.get("ABNET_DEBUG"):
            raise
        # after a signal, any error is its exception re-raised as another by the code it cut
        # short (Python wraps one raised inside a class body's __set_name__ in a RuntimeError)
        if isinstance(err, (KeyboardInterrupt, Terminated)) or _SIGNALLED:
            if os.environ.get("RANK", "0") == "0":  # under torchrun: one line for all ranks
                print(_interrupted(args), file=sys.stderr, flush=True)
            if _SIGNALLED:
                return _STATUS[_SIGNALLED[0]]
            return 143 if isinstance(err, Terminated) else 130
        if not isinstance(err, _user_errors()):
            raise
        message = " ".join(str(err).split()) or type(err).__name__
        print(f"error: {message}", file=sys.stderr)
        return 2
    finally:
        for sig, handler in previous.items():
            if handler is not None:  # (None: a handler not set from Python)
                signal.signal(sig, handler)
        _SIGNALLED.clear()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
