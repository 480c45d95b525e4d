import pytest
import torch

from abnet.envs.driving import render_frames


def test_generation_resumes_only_missing_episodes(tmp_path):
    pytest.importorskip("casadi")
    from abnet.data._driving import DrivingDataset, episode_path, generate_driving_dataset

    rep = generate_driving_dataset(tmp_path, episodes=2, steps=4, workers=1, seed=3)
    assert rep.generated == (0, 1) and rep.skipped == ()
    first = torch.load(episode_path(tmp_path, 0), weights_only=True)
    keep = episode_path(tmp_path, 1).stat().st_mtime_ns
    episode_path(tmp_path, 0).unlink()
    rep = generate_driving_dataset(tmp_path, episodes=2, steps=4, workers=1, seed=3)
    assert rep.generated == (0,) and rep.skipped == (1,)
    assert episode_path(tmp_path, 1).stat().st_mtime_ns == keep
    again = torch.load(episode_path(tmp_path, 0), weights_only=True)
    assert torch.equal(again["states"], first["states"])  # same seed -> same episode
    assert not list(tmp_path.glob("*.tmp"))

    ds = DrivingDataset(tmp_path)
    assert len(ds) == 8
    item = ds[5]
    assert item["image"].shape == (3, 45, 155) and item["control"].shape == (2,)
    ep = ds.episode(1)
    assert ep["images"].shape == (4, 3, 45, 155) and ep["states"].shape == (5, 5)
    sc = ds.scenario.index(1)
    direct = render_frames(ep["states"][1:2], sc.road, sc.obstacle, sc.appearance)
    torch.testing.assert_close(ds[5]["image"], direct[0])
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=3)))
    assert batch["image"].shape == (3, 3, 45, 155)


def test_generation_errors(tmp_path):
    from abnet.data._driving import DrivingDataset, generate_driving_dataset

    with pytest.raises(ValueError, match="episodes must be a positive int"):
        generate_driving_dataset(tmp_path, episodes=0)
    with pytest.raises(ValueError, match="workers must be a positive int"):
        generate_driving_dataset(tmp_path, episodes=1, workers=0)
    with pytest.raises(ValueError, match="no episode files"):
        DrivingDataset(tmp_path)
