import pytest
import torch

from abnet.envs.driving import (
    Appearance,
    Camera,
    DrivingEnv,
    Obstacle,
    Road,
    render_frames,
    save_gif,
)

CAM = Camera()


def _obstacle(s0, d0=0.0, n=1):
    return Obstacle(
        torch.full((n,), float(s0)),
        torch.full((n,), float(d0)),
        torch.full((n,), 2.0),
        torch.tensor([[4.5, 1.8, 1.45]]).expand(n, 3).clone(),
        torch.tensor([[0.8, 0.1, 0.1]]).expand(n, 3).clone(),
    )


def _pose(s=0.0, d=0.0, mu=0.0, n=1):
    x = torch.zeros(n, 5)
    x[:, 0], x[:, 1], x[:, 2], x[:, 3] = s, d, mu, 8.0
    return x


def test_shape_dtype_range():
    env = DrivingEnv()
    x, _ = env.reset(5, seed=0)
    img = env.render(x)
    assert img.shape == (5, 3, 45, 155) and img.dtype == torch.float32
    assert float(img.min()) >= 0.0 and float(img.max()) <= 1.0
    assert float(img.std()) > 0.05  # not a blank frame
    x64 = x.double()
    sc = env.scenario
    assert render_frames(x64, sc.road, None, None).dtype == torch.float64


def test_determinism_by_seed():
    a, b, c = DrivingEnv(), DrivingEnv(), DrivingEnv()
    xa, _ = a.reset(4, seed=7)
    xb, _ = b.reset(4, seed=7)
    xc, _ = c.reset(4, seed=8)
    assert torch.equal(a.render(xa), b.render(xb))
    assert not torch.equal(a.render(xa), c.render(xc))


def test_obstacle_ahead_visible_behind_absent_and_grows():
    road = Road.straight(1)
    x = _pose()
    empty = render_frames(x, road, None)

    def changed(s0):
        img = render_frames(x, road, _obstacle(s0))
        return int(((img - empty).abs().amax(1) > 0.05).sum())

    far, near = changed(30.0), changed(12.0)
    assert far > 20
    assert near > 3 * far
    assert changed(-10.0) == 0
    # The car is drawn centred for d0 = 0 and occludes the road behind it.
    img = render_frames(x, road, _obstacle(15.0))
    cols = torch.nonzero(((img - empty).abs().amax(1) > 0.05)[0].any(0)).squeeze(1).float()
    assert abs(float(cols.mean()) - (CAM.width - 1) / 2) < 2.0
    row = round(CAM.row_of(16.0))  # ground just behind the car's rear face
    centre = (CAM.width - 1) // 2
    assert torch.allclose(
        img[0, :, row, centre].double(), torch.tensor([0.8, 0.1, 0.1]).double() * 0.85, atol=0.15
    )


def test_lane_markings_at_expected_columns_and_symmetric():
    road = Road.straight(1)
    row = 38
    dist = CAM.ground_distance(row)
    # choose s so that the dashed centre line is painted at that distance (3 m on, 3 m off)
    s = 1.5 - dist
    img = render_frames(_pose(s=s), road, None, Appearance.neutral(1), CAM)
    white = img[0, :, row].amin(0)  # (W,) white markings are bright in every channel
    edge = 0.5 * 8.0 - 0.25
    for lateral in (edge, 0.0, -edge):
        col = CAM.column_of(lateral, dist)
        lo, hi = int(col) - 1, int(col) + 2
        assert float(white[lo : hi + 1].max()) > 0.6, (lateral, col)
    marks = torch.nonzero(white > 0.6).squeeze(1).float()
    centre = (CAM.width - 1) / 2
    # mirror symmetry of the marking columns about the image centre
    left, right = marks[marks < centre - 3], marks[marks > centre + 3]
    assert left.numel() > 0 and right.numel() > 0
    assert abs(float((centre - left).mean() - (right - centre).mean())) < 1.0
    # between the markings is asphalt, not white
    assert float(white[int(CAM.column_of(edge / 2, dist))]) < 0.5


def test_curved_road_bends_in_the_image():
    left = Road.constant(torch.tensor([1 / 60]))
    straight = Road.straight(1)
    row = round(CAM.row_of(30.0))
    dist = CAM.ground_distance(row)
    s = 1.5 - dist
    a = render_frames(_pose(s=s), left, None, Appearance.neutral(1))[0, :, row].amin(0)
    b = render_frames(_pose(s=s), straight, None, Appearance.neutral(1))[0, :, row].amin(0)
    # marking pixels stand out from the row's median (asphalt / grass under haze)
    ca = torch.nonzero(a > a.median() + 0.12).float().mean()
    cb = torch.nonzero(b > b.median() + 0.12).float().mean()
    assert float(ca) < float(cb) - 3  # a left bend moves the far road to the left


def test_render_errors():
    road = Road.straight(2)
    with pytest.raises(ValueError, match=r"x must have shape \(N, 5\)"):
        render_frames(torch.zeros(2, 4), road)
    with pytest.raises(TypeError, match="x must be floating point"):
        render_frames(torch.zeros(2, 5, dtype=torch.long), road)
    with pytest.raises(ValueError, match="road must have 1 or N=3 runs"):
        render_frames(torch.zeros(3, 5), road)
    with pytest.raises(ValueError, match="hfov_deg must be in"):
        Camera(hfov_deg=180.0)


def test_save_gif(tmp_path):
    from PIL import Image

    frames = torch.rand(4, 3, 45, 155)
    path = tmp_path / "run.gif"
    save_gif(frames, path, scale=2)
    with Image.open(path) as im:
        assert im.size == (310, 90)
        assert im.n_frames == 4
    with pytest.raises(ValueError, match=r"frames must have shape \(T, 3, H, W\)"):
        save_gif(torch.rand(3, 45, 155), path)
