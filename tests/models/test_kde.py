import numpy as np
import pytest
import torch
from scipy.stats import gaussian_kde

from abnet.models import kde_density, kde_mode, scott_bandwidth


def test_density_matches_scipy():
    gen = torch.Generator().manual_seed(0)
    samples = torch.randn(12, 3, generator=gen, dtype=torch.float64)
    points = torch.linspace(-3, 3, 50, dtype=torch.float64).unsqueeze(1).expand(50, 3)
    dens = kde_density(samples, points.contiguous())
    for j in range(3):
        ref = gaussian_kde(samples[:, j].numpy(), bw_method="scott")
        np.testing.assert_allclose(dens[:, j].numpy(), ref(points[:, j].numpy()), rtol=1e-10)
        assert scott_bandwidth(samples)[j].item() == pytest.approx(
            float(np.sqrt(ref.covariance[0, 0])), rel=1e-12)


def test_mode_is_scipy_argmax_over_candidates():
    gen = torch.Generator().manual_seed(1)
    # bimodal samples: 7 near -1, 3 near +2, for a (B=4, q=2) batch
    samples = torch.cat([torch.randn(7, 4, 2, generator=gen) * 0.2 - 1.0,
                         torch.randn(3, 4, 2, generator=gen) * 0.2 + 2.0]).double()
    mode = kde_mode(samples, grid=64)
    for b in range(4):
        for j in range(2):
            s = samples[:, b, j].numpy()
            ref = gaussian_kde(s, bw_method="scott")
            cand = np.concatenate([s, np.linspace(s.min(), s.max(), 64)])
            expected = cand[np.argmax(ref(cand))]
            assert mode[b, j].item() == pytest.approx(expected, abs=1e-12)
            # a fine grid cannot find a much higher density than the returned mode
            fine = np.linspace(s.min(), s.max(), 4001)
            assert ref(mode[b, j].item())[0] >= ref(fine).max() * 0.99
            assert mode[b, j].item() < 0  # the heavier cluster wins


def test_mode_degenerate_and_errors():
    samples = torch.full((5, 2), 0.3)
    torch.testing.assert_close(kde_mode(samples), torch.full((2,), 0.3))
    with pytest.raises(ValueError, match="at least 2 samples"):
        kde_mode(torch.zeros(1, 3))
    with pytest.raises(ValueError, match="grid must be >= 0"):
        kde_mode(torch.zeros(3, 3), grid=-1)
