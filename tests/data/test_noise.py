"""InputNoise: one draw per step for the whole model by default, one per member on request."""

import pytest
import torch

from abnet.data._noise import NOISE_DRAWS, InputNoise, check_noise_draws, noise_process

OBS = torch.tensor([[10.0, -2.0, 4.0], [1.0, 3.0, -5.0]], dtype=torch.float64)  # (N=2, d=3)
MEAN = torch.tensor([1.0, 0.0, -1.0], dtype=torch.float64)
STD = torch.tensor([2.0, 1.0, 4.0], dtype=torch.float64)


def _uniform(draws):
    """The normalised inputs for the given (draws, N, d) uniform samples in [0, 1)."""
    return (OBS * (1.0 + 0.1 * (2.0 * draws - 1.0)) - MEAN) / STD


def test_the_default_is_one_draw_per_step_for_the_whole_model():
    noise = InputNoise(0.1)
    assert noise.shared is True and InputNoise().shared is True
    z = noise.apply(OBS, MEAN, STD, 4, torch.Generator().manual_seed(3))
    assert z.shape == (4, 2, 3)
    # every member sees the one draw, the same generator's first (1, N, d) sample
    one = torch.rand((1, 2, 3), generator=torch.Generator().manual_seed(3), dtype=OBS.dtype)
    torch.testing.assert_close(z, _uniform(one).expand(4, 2, 3), rtol=0, atol=1e-15)
    assert all(torch.equal(z[0], z[k]) for k in range(1, 4))
    assert not torch.equal(z[0, 0], (OBS[0] - MEAN) / STD)  # (and it is noisy)
    assert noise.describe() == {"noise": 0.1, "noise_mode": "uniform", "shared_noise": True}


def test_per_member_draws_differ_between_members():
    noise = InputNoise(0.1, shared=False)
    z = noise.apply(OBS, MEAN, STD, 3, torch.Generator().manual_seed(3))
    draws = torch.rand((3, 2, 3), generator=torch.Generator().manual_seed(3), dtype=OBS.dtype)
    torch.testing.assert_close(z, _uniform(draws), rtol=0, atol=1e-15)
    assert not torch.equal(z[0], z[1]) and not torch.equal(z[1], z[2])
    # Gaussian noise on the normalised input follows the same rule
    g = InputNoise(0.1, "gaussian", shared=False).apply(OBS, MEAN, STD, 3,
                                                        torch.Generator().manual_seed(1))
    assert not torch.equal(g[0], g[1])
    g = InputNoise(0.1, "gaussian").apply(OBS, MEAN, STD, 3, torch.Generator().manual_seed(1))
    assert torch.equal(g[0], g[1]) and torch.equal(g[1], g[2])


def test_noise_draws_names_and_errors():
    assert NOISE_DRAWS == ("shared", "per-member")
    assert check_noise_draws("shared") is True and check_noise_draws("per-member") is False
    for bad in ("per member", "Shared", True, None):
        with pytest.raises(ValueError, match=r"noise_draws must be 'shared' \(one draw per step "
                           r"for the whole model\) or 'per-member'.*got " + repr(bad)):
            check_noise_draws(bad)
    with pytest.raises(ValueError, match="plan.noise_draws must be 'shared'"):
        check_noise_draws("both", "plan.noise_draws")
    assert noise_process(True) == "one draw per step for the whole model"
    assert noise_process(False) == "one draw per member"
    with pytest.raises(TypeError, match="shared must be a bool, got str"):
        InputNoise(0.1, shared="per-member")
