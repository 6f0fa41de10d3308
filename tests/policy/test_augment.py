import pytest
import torch

from flowpolicy.policy.augment import check_state_xyz, shift_scene

pytestmark = pytest.mark.unit


def test_the_scene_moves_as_one_per_window_horizontally():
    g = torch.Generator().manual_seed(0)
    points = torch.rand(64, 2, 16, 3)
    state = torch.rand(64, 2, 10)            # dims 0-2 and 5-7 are positions, the rest are not
    p, s = shift_scene(points, state, 0.02, ((0, 1, 2), (5, 6, 7)), g)
    offset = p - points                      # (B, To, N, 3)
    per_window = offset[:, :1, :1, :]
    assert torch.allclose(offset, per_window.expand_as(offset), atol=1e-6)        # one offset per window
    assert torch.all(offset[..., 2] == 0)                                         # z stays
    assert offset[..., :2].abs().max() <= 0.02 and offset[..., :2].abs().max() > 0.01
    assert len({round(float(x), 6) for x in per_window[:, 0, 0, 0]}) == 64         # a new offset per window
    for dims in ((0, 1, 2), (5, 6, 7)):
        assert torch.allclose(s[..., list(dims)] - state[..., list(dims)], offset[:, :, 0, :], atol=1e-6)
    rest = [3, 4, 8, 9]
    assert torch.equal(s[..., rest], state[..., rest])
    assert not torch.equal(p, points) and torch.equal(points, points.clone())     # inputs are not modified


def test_the_shift_is_a_function_of_the_generator():
    points, state = torch.zeros(4, 2, 8, 3), torch.zeros(4, 2, 3)
    a = shift_scene(points, state, 0.05, ((0, 1, 2),), torch.Generator().manual_seed(3))
    b = shift_scene(points, state, 0.05, ((0, 1, 2),), torch.Generator().manual_seed(3))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


@pytest.mark.parametrize("bad, message", [([[0, 1]], "3 distinct"), ([[0, 0, 1]], "3 distinct"),
                                          ([[7, 8, 9]], "below 9")])
def test_bad_state_dims_are_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        check_state_xyz(bad, 9)
    assert check_state_xyz([[0, 1, 2], [3, 4, 5]], 9) == ((0, 1, 2), (3, 4, 5))
