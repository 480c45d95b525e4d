import os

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
    torch.testing.assert_close(ds[5]["image"], direct[0], rtol=0, atol=0.5 / 255 + 1e-6)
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


def _copy_episodes(source, target):
    import shutil

    target.mkdir()
    for f in sorted(source.glob("episode_*.pt")):
        shutil.copy(f, target / f.name)
    return target


def _spoil(path, **changes):
    record = torch.load(path, weights_only=True)
    for key, edit in changes.items():
        record[key] = edit(record[key].clone())
    torch.save(record, path)


@pytest.mark.parametrize("spoil, reason", [
    ({"solver_success": lambda v: v.index_fill(0, torch.tensor([3, 5]), False)},
     "2 failed NMPC solves"),
    ({"min_barrier": lambda v: v.index_fill(0, torch.tensor([4]), -0.25)},
     "min barrier -0.25 < 0"),
    ({"states": lambda v: v.index_fill(0, torch.tensor([6]), 0.0).index_put_(
        (torch.tensor([6]), torch.tensor([1])), torch.tensor([4.5]))},
     r"left the road \(\|d\| = 4.5 > 4 m\)"),
])
def test_failed_expert_episodes_are_dropped_and_named(tmp_path, driving_episodes, spoil, reason):
    from abnet.data._driving import DrivingDataset, episode_path

    root = _copy_episodes(driving_episodes, tmp_path / "data")
    _spoil(episode_path(root, 1), **spoil)
    ds = DrivingDataset(root)
    assert ds.episode_ids == (0,) and len(ds) == 12 and list(ds.dropped) == [1]
    assert __import__("re").search(reason, ds.dropped[1])
    assert ds.scenario.num_runs == 1 and bool((ds.episode_of == 0).all())
    kept = DrivingDataset(root, drop_failed=False)
    assert kept.episode_ids == (0, 1) and len(kept) == 24 and kept.dropped == {}
    _spoil(episode_path(root, 0), **spoil)
    with pytest.raises(ValueError, match=r"every episode .* failed NMPC run \(2 dropped\)"):
        DrivingDataset(root)


def test_unspoiled_generated_episodes_are_all_kept(driving_episodes):
    from abnet.data._driving import DrivingDataset

    ds = DrivingDataset(driving_episodes)
    assert ds.dropped == {} and ds.episode_ids == (0, 1)


def test_speed_and_steering_targets_of_each_frame(driving_episodes):
    from abnet.data._driving import DrivingDataset

    ds = DrivingDataset(driving_episodes, cache_bytes=0)
    ep = ds.episode(1)["states"]  # (T + 1, 5)
    rows = torch.nonzero(ds.episode_of == 1).squeeze(1)
    torch.testing.assert_close(ds.targets("next")[rows], ep[1:, 3:5], rtol=0, atol=0)
    torch.testing.assert_close(ds.targets("current")[rows], ep[:-1, 3:5], rtol=0, atol=0)
    assert ds.targets().shape == (24, 2) and torch.equal(ds.targets(), ds.targets("next"))
    assert not torch.equal(ds.targets("next"), ds.targets("current"))
    with pytest.raises(ValueError, match="which must be 'next' or 'current', got 'previous'"):
        ds.targets("previous")


def test_frame_cache_serves_rendered_frames_within_one_level(driving_episodes):
    from abnet.data._driving import DrivingDataset

    ds = DrivingDataset(driving_episodes)
    every = torch.arange(len(ds))
    sc = ds.scenario.index(ds.episode_of)
    truth = render_frames(ds.states, sc.road, sc.obstacle, sc.appearance)
    assert ds.cached_frames == 24
    served = ds.render(every.flip(0)).flip(0)
    assert served.dtype == torch.float32 and served.shape == truth.shape
    assert float((served - truth).abs().max()) <= 0.5 / 255 + 1e-6
    torch.testing.assert_close(served * 255, (served * 255).round(), rtol=0, atol=1e-3)
    assert not torch.equal(served, truth)  # 8-bit levels, not the float render
    # the cache bound changes where frames come from, never their values
    frame = 3 * 45 * 155
    part = DrivingDataset(driving_episodes, cache_bytes=10 * frame + frame // 2)
    none = DrivingDataset(driving_episodes, cache_bytes=0)
    assert part.cached_frames == 10 and none.cached_frames == 0
    pick = torch.tensor([23, 2, 11, 9, 2])
    assert torch.equal(part.render(pick), served[pick])
    assert torch.equal(none.render(pick), served[pick])
    assert none._cache is None and part._cache.shape == (10, 3, 45, 155)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="cache_bytes must be an int >= 0"):
            DrivingDataset(driving_episodes, cache_bytes=bad)


def test_rendered_cache_is_kept_beside_the_episodes_and_checked_on_load(
        tmp_path, driving_episodes, monkeypatch):
    import abnet.data._driving as driving

    root = _copy_episodes(driving_episodes, tmp_path / "data")
    first = driving.DrivingDataset(root).render(torch.arange(24))
    files = list((root / ".frames").glob("*.u8"))
    assert len(files) == 1 and files[0].stat().st_size == 24 * 3 * 45 * 155
    mask = os.umask(0)
    os.umask(mask)
    assert files[0].stat().st_mode & 0o777 == 0o666 & ~mask  # readable like the episodes
    rendered = []

    def counting(x, *args, **kwargs):
        rendered.append(x.shape[0])
        return render_frames(x, *args, **kwargs)

    monkeypatch.setattr(driving, "render_frames", counting)
    again = driving.DrivingDataset(root).render(torch.arange(24))
    assert torch.equal(again, first) and rendered == [2]  # mapped; first and last checked
    raw = bytearray(files[0].read_bytes())
    raw[:100] = bytes(100)  # a renderer that changed since (or a damaged file)
    files[0].write_bytes(bytes(raw))
    rendered.clear()
    redone = driving.DrivingDataset(root).render(torch.arange(24))
    assert torch.equal(redone, first) and sum(rendered) == 2 + 24
    assert files[0].read_bytes()[:100] != bytes(100)  # rewritten
    other = driving.DrivingDataset(root, episodes=[1]).render(torch.arange(12))
    assert torch.equal(other, first[12:]) and len(list((root / ".frames").glob("*.u8"))) == 2
    alone = _copy_episodes(driving_episodes, tmp_path / "alone")
    driving.DrivingDataset(alone, persist=False).render(torch.arange(3))
    assert not (alone / ".frames").exists()

    def read_only(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(driving.tempfile, "mkstemp", read_only)
    locked = _copy_episodes(driving_episodes, tmp_path / "locked")
    assert torch.equal(driving.DrivingDataset(locked).render(torch.arange(24)), first)
    assert not list(locked.glob(".frames/*"))


def test_exploration_moves_the_car_and_keeps_the_expert_labels(tmp_path):
    """DART data: the car follows the perturbed control, the label is the expert's control at
    the state reached, and the next-step (v, delta) label follows the expert's control."""
    pytest.importorskip("casadi")
    from abnet.data._driving import DrivingDataset, episode_path, generate_driving_dataset
    from abnet.envs.driving import DrivingConfig, DrivingEnv, Scenario

    plain, noisy = tmp_path / "plain", tmp_path / "noisy"
    generate_driving_dataset(plain, episodes=1, steps=6, workers=1, seed=3)
    generate_driving_dataset(noisy, episodes=1, steps=6, workers=1, seed=3, explore=0.2)
    p = torch.load(episode_path(plain, 0), weights_only=True)
    r = torch.load(episode_path(noisy, 0), weights_only=True)
    assert p["explore"] == 0.0 and torch.equal(p["applied"], p["controls"])
    assert r["explore"] == 0.2 and not torch.allclose(r["applied"], r["controls"])
    torch.testing.assert_close(r["states"][0], p["states"][0])  # same scenario and start
    lo, hi = torch.tensor([-4.0, -1.0]), torch.tensor([4.0, 1.0])
    assert ((r["applied"] >= lo) & (r["applied"] <= hi)).all()
    # the stored states follow the applied controls through the simulator
    env = DrivingEnv(DrivingConfig())
    env.scenario = Scenario.from_dict(r["scenario"])
    x = r["states"][:1]
    for k in range(6):
        x, _ = env.step(x, r["applied"][k:k + 1])
        torch.testing.assert_close(x[0], r["states"][k + 1])
    ds_p, ds_r = DrivingDataset(plain, persist=False), DrivingDataset(noisy, persist=False)
    assert ds_p.explore == 0.0 and ds_r.explore == 0.2
    torch.testing.assert_close(ds_p.targets("next"), ds_p.next_states[:, 3:5])
    expected = ds_r.states[:, 3:5] + 0.1 * ds_r.controls  # v' = a, delta' = omega
    torch.testing.assert_close(ds_r.targets("next"), expected)
    assert not torch.allclose(ds_r.targets("next"), ds_r.next_states[:, 3:5])
    # the same seed draws the same noise
    again = tmp_path / "again"
    generate_driving_dataset(again, episodes=1, steps=6, workers=1, seed=3, explore=0.2)
    assert torch.equal(torch.load(episode_path(again, 0), weights_only=True)["applied"],
                       r["applied"])
    with pytest.raises(ValueError, match=r"explore=0.2, not explore=0.0: use another folder"):
        generate_driving_dataset(noisy, episodes=2, steps=6, workers=1, seed=3)
    with pytest.raises(ValueError, match="explore must be a finite number >= 0"):
        generate_driving_dataset(tmp_path / "bad", episodes=1, explore=-0.1)
