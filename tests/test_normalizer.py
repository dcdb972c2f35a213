"""LinearNormalizer: limits/gaussian fit, jaw bits, constant dims, images, numpy/torch, state."""
import numpy as np
import torch

from diffusion_policy.action import binarize_jaws
from diffusion_policy.common.normalizer import LinearNormalizer, SingleFieldLinearNormalizer


def test_limits_gaussian_and_roundtrip():
    rng = np.random.default_rng(0)
    x = rng.uniform([0.3, -0.2, 0.0], [0.9, 0.4, 0.5], size=(500, 3))
    n = SingleFieldLinearNormalizer.fit(x, mode="limits")
    y = n.normalize(x)
    assert np.isclose(y.min(0), -1).all() and np.isclose(y.max(0), 1).all()
    np.testing.assert_allclose(n.unnormalize(y), x, atol=1e-6)
    g = SingleFieldLinearNormalizer.fit(x, mode="gaussian")
    yg = g.normalize(torch.from_numpy(x).float())
    assert torch.allclose(yg.mean(0), torch.zeros(3), atol=1e-4)
    assert torch.allclose(yg.std(0), torch.ones(3), atol=1e-2)


def test_jaw_bits_map_to_minus_one_plus_one_even_if_constant():
    actions = np.zeros((100, 5))
    actions[:, :3] = np.random.default_rng(1).normal(size=(100, 3))
    actions[:, 4] = 1.0  # right jaw always closed, left always open: constant dims
    n = LinearNormalizer().fit({"action": actions, "jaw_state": actions[:, 3:]},
                               fixed_ranges={"action": {3: (0, 1), 4: (0, 1)}},
                               bit_keys=["jaw_state"])
    y = n["action"].normalize(actions)
    assert np.all(np.isfinite(y))
    np.testing.assert_allclose(y[:, 3], -1.0)
    np.testing.assert_allclose(y[:, 4], 1.0)
    # the paper's rule sigmoid(g) > 0.5 is g > 0 in normalized space
    np.testing.assert_array_equal(binarize_jaws(y[:, 3:], "normalized"), actions[:, 3:])
    np.testing.assert_allclose(n["jaw_state"].normalize(np.array([[0.0, 1.0]])), [[-1, 1]])


def test_constant_non_jaw_dimension_does_not_divide_by_zero():
    x = np.ones((10, 2)) * [3.0, 5.0]
    x[:, 1] += np.linspace(0, 1, 10)
    n = SingleFieldLinearNormalizer.fit(x)
    y = n.normalize(x)
    assert np.all(np.isfinite(y)) and np.allclose(y[:, 0], 0.0)
    np.testing.assert_allclose(n.unnormalize(y), x)


def test_images_and_dtypes():
    n = SingleFieldLinearNormalizer.create_image()
    img = torch.rand(2, 3, 3, 8, 8)
    y = n.normalize(img)
    assert y.min() >= -1 and y.max() <= 1 and y.shape == img.shape
    u8 = SingleFieldLinearNormalizer.create_image((0, 255))
    np.testing.assert_allclose(u8.normalize(np.array([0, 255], dtype=np.uint8)), [-1, 1])
    assert n.normalize(np.ones(3, dtype=np.float32)).dtype == np.float32


def test_state_dict_roundtrip_into_fresh_and_nested():
    x = {"action": np.random.default_rng(2).normal(size=(50, 5)),
         "robot_joint_pos": np.random.default_rng(3).normal(size=(50, 6))}
    n = LinearNormalizer().fit(x)
    fresh = LinearNormalizer()
    fresh.load_state_dict(n.state_dict())
    for k in x:
        np.testing.assert_allclose(fresh[k].normalize(x[k]), n[k].normalize(x[k]), rtol=1e-6)

    class Policy(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.normalizer = LinearNormalizer()
            self.net = torch.nn.Linear(2, 2)

    p = Policy()
    p.normalizer.load_state_dict(n.state_dict())
    q = Policy()
    q.load_state_dict(p.state_dict())
    assert set(q.normalizer.keys()) == set(x)
    torch.testing.assert_close(q.normalizer["action"].scale, p.normalizer["action"].scale)
