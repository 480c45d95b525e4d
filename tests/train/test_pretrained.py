import fnmatch
import hashlib
import json
import math
import shutil
from pathlib import Path

import pytest
import torch

from abnet.cli import main
from abnet.train import list_pretrained, load_dataset, load_policy, load_pretrained, train
from abnet.train._pretrained import NOT_SHIPPED, PRETRAINED_DIR, write_pretrained

SHIPPED = ("manipulator/abnet-10", "manipulator/bnet", "robot2d/abnet-10", "robot2d/abnet-100",
           "robot2d/bnet")
CARDS = {card["name"]: card for card in list_pretrained()}
ROOT = Path(__file__).resolve().parents[2]


def test_the_shipped_policies_are_listed():
    assert tuple(CARDS) == SHIPPED
    files = sorted(p.relative_to(PRETRAINED_DIR).as_posix() for p in PRETRAINED_DIR.glob("*/*"))
    assert files == sorted(f"{n}{ext}" for n in SHIPPED for ext in (".json", ".safetensors"))


@pytest.mark.parametrize("name", SHIPPED)
def test_each_loads_by_name_as_its_card_says(name):
    card = CARDS[name]
    weights = PRETRAINED_DIR / name.split("/")[0] / card["weights"]["file"]
    assert hashlib.sha256(weights.read_bytes()).hexdigest() == card["weights"]["sha256"]
    assert weights.stat().st_size == card["weights"]["bytes"]
    trained = load_pretrained(name)
    assert trained.task.name == card["task"] == name.split("/")[0]
    assert trained.policy.name == card["model"] and trained.policy.heads == card["heads"]
    assert sum(p.numel() for p in trained.policy.parameters()) == card["parameters"]
    assert all(p.dtype == torch.float32 for p in trained.policy.parameters())
    assert trained.stats.mean.tolist() == card["normalization"]["mean"]
    assert trained.stats.std.tolist() == card["normalization"]["std"]
    assert trained.metadata["pretrained"] == name and trained.metadata["finalized"]
    assert trained.metadata["epoch"] == card["training"]["epochs"]
    assert not trained.policy.training
    # what the card says about its data and training run
    assert card["data"]["seed"] == 0 and card["data"]["trajectories"] in (30, 100)
    assert card["training"]["command"].startswith(f"abnet train {card['task']} --model ")
    assert card["evaluation"]["command"].startswith(
        f"abnet eval {card['task']} --checkpoint pretrained:{name}")


def test_the_package_data_fits_and_is_packaged():
    total = sum(p.stat().st_size for p in PRETRAINED_DIR.glob("*/*"))
    assert total < 15e6
    # (tomllib is Python >= 3.11): the package-data line of abnet.pretrained
    line = next(row for row in (ROOT / "pyproject.toml").read_text().splitlines()
                if row.startswith('"abnet.pretrained" = '))
    patterns = json.loads(line.split("=", 1)[1])
    for path in PRETRAINED_DIR.glob("*/*"):
        rel = path.relative_to(PRETRAINED_DIR).as_posix()
        assert any(fnmatch.fnmatch(rel, p) for p in patterns), rel


def test_the_pretrained_policy_is_the_checkpoints(tmp_path):
    out = tmp_path / "run"
    trained = train("robot2d", "abnet", heads=2, epochs=1, generate_trajectories=2, out=out,
                    progress=False)
    card = write_pretrained(out, "robot2d/tiny", root=tmp_path / "pt",
                            fields={"evaluation": {"test_set": {}}})
    assert card["parameters"] == sum(p.numel() for p in trained.policy.parameters())
    shipped = load_pretrained("robot2d/tiny", root=tmp_path / "pt")
    original = load_policy(out)
    gen = torch.Generator().manual_seed(0)
    ds = load_dataset(out / "data.npz", "robot2d")
    states = ds.states + 0.5 * torch.randn(ds.states.shape, generator=gen, dtype=torch.float64)
    a, info_a = shipped.control(states, ds.goals, return_info=True)
    b, info_b = original.control(states, ds.goals, return_info=True)
    assert torch.equal(a, b) and torch.equal(info_a.feasible, info_b.feasible)
    assert shipped.stats.mean.tolist() == original.stats.mean.tolist()
    for key, value in original.metadata.items():
        assert shipped.metadata[key] == value, key
    # the same checkpoint gives the same weight bytes
    again = write_pretrained(out, "robot2d/tiny", root=tmp_path / "pt2",
                             fields={"evaluation": {"test_set": {}}})
    assert again["weights"]["sha256"] == card["weights"]["sha256"]
    with pytest.raises(ValueError, match="names task 'manipulator', but the checkpoint"):
        write_pretrained(out, "manipulator/tiny", root=tmp_path / "pt3")
    with pytest.raises(ValueError, match=r"name must be 'TASK/NAME' .*, got 'tiny'"):
        write_pretrained(out, "tiny", root=tmp_path / "pt3")


def test_a_tampered_weights_file_is_refused(tmp_path):
    root = tmp_path / "pt"
    shutil.copytree(PRETRAINED_DIR / "robot2d", root / "robot2d")
    load_pretrained("robot2d/bnet", root=root)  # an intact copy loads
    weights = root / "robot2d" / "bnet.safetensors"
    raw = bytearray(weights.read_bytes())
    raw[-3] ^= 0x01  # one bit of one weight
    weights.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"robot2d/bnet: the weights file .* has sha256 .* but "
                       r"its card records .*changed or damaged; refusing"):
        load_pretrained("robot2d/bnet", root=root)
    weights.unlink()
    with pytest.raises(FileNotFoundError, match="its weights file .* is missing"):
        load_pretrained("robot2d/bnet", root=root)


def test_unknown_names_and_devices_are_refused():
    known = r"robot2d/bnet|robot2d/abnet-10"
    with pytest.raises(ValueError, match=rf"no pretrained policy 'robot2d/abnet-7'; the known "
                       rf"ones are: .*({known})"):
        load_pretrained("robot2d/abnet-7")
    assert "manipulator/abnet-100" in NOT_SHIPPED
    with pytest.raises(ValueError, match=r"'manipulator/abnet-100' \(not shipped: 8,949,745 "
                       r"parameters, 35.8 MB"):
        load_pretrained("manipulator/abnet-100")
    with pytest.raises(TypeError, match="name must be a str"):
        load_pretrained(3)
    with pytest.raises(ValueError, match=r"device must be 'auto', 'cpu', 'cuda' or 'cuda:N'"):
        load_pretrained("robot2d/bnet", device="gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"device cuda: .* sees no CUDA device"):
            load_pretrained("robot2d/bnet", device="cuda")
    assert load_pretrained("robot2d/bnet", device="cpu").policy.name == "bnet"


def test_reevaluating_robot2d_bnet_gives_its_cards_metrics(tmp_path, capsys):
    card = CARDS["robot2d/bnet"]
    ev = card["evaluation"]
    js = tmp_path / "eval.json"
    argv = ev["command"].split()[1:]  # the card's own command (its default test set)
    assert argv[:4] == ["eval", "robot2d", "--checkpoint", "pretrained:robot2d/bnet"]
    assert main([*argv, "--json", str(js)]) == 0
    report = json.loads(js.read_text())
    assert report["checkpoint"] == "pretrained:robot2d/bnet"
    assert "card test set" in report["test_data"]
    for key in ("runs", "noise", "noise_mode", "seed", "steps", "run_steps", "substeps",
                "test_trajectory"):
        assert report[key] == ev[key], key
    for key, value in ev["metrics"].items():
        # same machine: equal digit for digit; elsewhere the last digits of a sum may differ
        assert math.isclose(report[key], value, rel_tol=1e-6, abs_tol=1e-9), key
    assert "SAFETY" in capsys.readouterr().out


def test_abnet_pretrained_lists_them(capsys):
    assert main(["pretrained"]) == 0
    out = capsys.readouterr().out
    for name, card in CARDS.items():
        line = next(row for row in out.splitlines() if row.startswith(name + " "))
        assert f"{card['parameters']:,}" in line and f"{card['heads']}" in line
        assert f"MSE {card['evaluation']['metrics']['mse']:.3g}" in line
        assert line.endswith("noise 0.1, one draw per member)")  # (how the cards measured)
    assert "not shipped: manipulator/abnet-100" in out
    assert main(["pretrained", "--json"]) == 0
    assert [c["name"] for c in json.loads(capsys.readouterr().out)] == list(SHIPPED)


def test_the_cli_refuses_bad_pretrained_names(capsys):
    assert main(["eval", "robot2d", "--checkpoint", "pretrained:robot2d/nope", "--runs", "2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: no pretrained policy 'robot2d/nope'; the known ones are: ")
    assert len(err.splitlines()) == 1
    assert main(["eval", "manipulator", "--checkpoint", "pretrained:robot2d/bnet", "--runs",
                 "2"]) == 2
    assert "is a 'robot2d' model, not 'manipulator'" in capsys.readouterr().err
    assert main(["eval", "driving", "--checkpoint", "pretrained:robot2d/bnet"]) == 2
    assert "no pretrained driving models" in capsys.readouterr().err


def test_export_takes_a_pretrained_policy(tmp_path, capsys):
    out = tmp_path / "bnet.pt2"
    assert main(["export", "--checkpoint", "pretrained:robot2d/bnet", "--format", "pt2",
                 "--out", str(out), "--check", "20"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert out.is_file() and info["model"] == "bnet" and info["checked_states"] == 20
