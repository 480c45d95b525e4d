"""Noise-aware training: NoisySplit's draws, the policies' loss on per-member inputs, train()."""

import pytest
import torch

from abnet.eval import InputNoise
from abnet.models import build_policy
from abnet.train import NoisySplit, TrainConfig, fit, train


def _noisy(split, noise, copies):
    obs = split.z.double() * 2.0 + 0.5  # raw observations of a mean 0.5, std 2 normalisation
    mean = torch.full((split.z.shape[1],), 0.5, dtype=torch.float64)
    std = torch.full((split.z.shape[1],), 2.0, dtype=torch.float64)
    return NoisySplit(split, obs, mean, std, noise, copies), obs


def test_inputs_draw_one_copy_per_member_within_the_uniform_band(toy_split):
    data, obs = _noisy(toy_split, InputNoise(0.1, "uniform", shared=False), copies=3)
    index = torch.arange(10)
    x, z, u = data.inputs(index)
    assert z.shape == (3, 10, toy_split.z.shape[1]) and z.dtype == toy_split.z.dtype
    torch.testing.assert_close(x, toy_split.x[:10])
    torch.testing.assert_close(u, toy_split.u[:10])
    assert not torch.equal(z[0], z[1])  # one draw per member
    noisy_obs = z.double() * 2.0 + 0.5
    band = 0.1 * obs[:10].abs() + 1e-6
    assert bool(((noisy_obs - obs[:10]).abs() <= band).all())
    assert not torch.equal(data.inputs(index)[1], z)  # drawn anew every batch


def test_shared_noise_gives_every_member_the_same_draw(toy_split):
    data, _ = _noisy(toy_split, InputNoise(0.1, "gaussian", shared=True), copies=4)
    z = data.inputs(torch.arange(8))[1]
    assert all(torch.equal(z[0], z[k]) for k in range(1, 4))
    assert not torch.allclose(z[0], toy_split.z[:8])


def test_level_zero_reads_the_clean_inputs(toy_split):
    data, _ = _noisy(toy_split, InputNoise(0.0), copies=2)
    z = data.inputs(torch.arange(5))[1]
    torch.testing.assert_close(z, toy_split.z[:5].expand(2, -1, -1))


def test_digest_names_the_noise(toy_split):
    a, _ = _noisy(toy_split, InputNoise(0.1, "uniform"), copies=2)
    b, _ = _noisy(toy_split, InputNoise(0.1, "gaussian"), copies=2)
    c, _ = _noisy(toy_split, InputNoise(0.1, "uniform"), copies=3)
    assert len({a.digest(), b.digest(), c.digest(), toy_split.digest()}) == 4


def test_bad_obs_or_copies_are_refused(toy_split):
    with pytest.raises(ValueError, match="obs must have the shape"):
        NoisySplit(toy_split, toy_split.z[:3], toy_split.z[0], toy_split.z[0], InputNoise(), 2)
    with pytest.raises(ValueError, match="copies must be a positive int"):
        NoisySplit(toy_split, toy_split.z, toy_split.z[0], toy_split.z[0], InputNoise(), 0)


@pytest.mark.parametrize("model,heads", [("abnet", 3), ("bnet", 1), ("e2e-dr", 3)])
def test_loss_of_per_member_copies_equals_the_loss_of_one_shared_input(toy_hocbf, toy_split,
                                                                       model, heads):
    torch.manual_seed(0)
    policy = build_policy(model, toy_hocbf, 2, hidden=(8, 8), heads=heads)
    x, z, u = toy_split.x[:12], toy_split.z[:12], toy_split.u[:12]
    copies = z.unsqueeze(0).expand(policy.input_copies, -1, -1).contiguous()
    torch.testing.assert_close(policy.loss(x, copies, u), policy.loss(x, z, u))


def test_loss_reads_each_member_its_own_copy(toy_hocbf, toy_split):
    torch.manual_seed(0)
    policy = build_policy("abnet", toy_hocbf, 2, hidden=(8, 8), heads=2)
    x, z, u = toy_split.x[:12], toy_split.z[:12], toy_split.u[:12]
    copies = z.unsqueeze(0).repeat(policy.input_copies, 1, 1)
    copies[1] += 0.5  # the second head's input only
    assert not torch.allclose(policy.loss(x, copies, u), policy.loss(x, z, u))
    copies.requires_grad_(True)
    policy.loss(x, copies, u).backward()
    # every head's copy reaches the loss (its reference and penalties read it)
    assert all(float(copies.grad[k].abs().sum()) > 0 for k in range(policy.heads))


def test_fit_on_noisy_inputs_resumes_bit_for_bit(toy_hocbf, toy_split, tmp_path):
    data, _ = _noisy(toy_split, InputNoise(0.1, "uniform"), copies=3)

    def policy():
        torch.manual_seed(1)
        return build_policy("abnet", toy_hocbf, 2, hidden=(8, 8), heads=2)

    cfg = TrainConfig(epochs=2, batch_size=16, progress=False)
    whole = policy()
    fit(whole, data, toy_split, config=cfg, logs=False)
    part = policy()

    def kill(record):
        raise KeyboardInterrupt  # the run dies after its first epoch's checkpoint

    with pytest.raises(KeyboardInterrupt):
        fit(part, data, toy_split, config=cfg, out=tmp_path, on_epoch=kill, logs=False)
    resumed = policy()
    fit(resumed, data, toy_split, config=cfg, out=tmp_path, resume=True, logs=False)
    for a, b in zip(whole.state_dict().values(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    clean = policy()
    fit(clean, toy_split, toy_split, config=cfg, logs=False)
    assert any(not torch.equal(a, b) for a, b in zip(clean.state_dict().values(),
                                                      whole.state_dict().values(), strict=True))


def test_train_records_the_noise_and_refuses_bad_settings(robot_data):
    trained = train("robot2d", "abnet", heads=2, data=robot_data, epochs=1, progress=False,
                    train_noise=InputNoise(0.1, "gaussian", shared=True))
    assert trained.metadata["train_noise"] == {"noise": 0.1, "noise_mode": "gaussian",
                                               "shared_noise": True}
    with pytest.raises(TypeError, match="train_noise must be an InputNoise"):
        train("robot2d", "bnet", data=robot_data, epochs=1, progress=False, train_noise=0.1)
    with pytest.raises(ValueError, match="train_noise is not supported with dagger"):
        train("robot2d", "bnet", data=robot_data, epochs=1, progress=False, dagger=1,
              train_noise=InputNoise())


@pytest.fixture(scope="module")
def robot_data():
    from abnet.envs import Robot2D
    from abnet.experts import generate_dataset

    return generate_dataset(Robot2D(), n_trajectories=4, steps=50, seed=0)

