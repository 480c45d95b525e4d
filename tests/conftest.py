import pytest


@pytest.fixture(scope="session")
def driving_episodes(tmp_path_factory):
    """Two 12-step NMPC driving episodes, generated once for every test that trains on them."""
    pytest.importorskip("casadi")
    from abnet.data import generate_driving_dataset

    root = tmp_path_factory.mktemp("driving") / "data"
    generate_driving_dataset(root, episodes=2, steps=12, seed=0, workers=1)
    return root
