"""SequenceSampler windows, edge padding, key_first_k, masks; checked against a brute-force loop."""
import numpy as np
import pytest

from diffusion_policy.common.replay_buffer import ReplayBuffer
from diffusion_policy.common.sampler import (SequenceSampler, create_indices, downsample_mask,
                                             get_val_mask)


def brute_force_windows(lengths, T, pad_before, pad_after):
    """Reference: for each episode and each start offset, the list of source step indices."""
    out, start = [], 0
    for L in lengths:
        for off in range(-pad_before, L - T + pad_after + 1):
            out.append([start + min(max(off + t, 0), L - 1) for t in range(T)])
        start += L
    return out


def make_buffer(lengths):
    rb = ReplayBuffer.create_empty_numpy()
    s = 0
    for L in lengths:
        steps = np.arange(s, s + L)
        rb.add_episode({"step": steps.astype(np.int64),
                        "img": np.repeat(steps[:, None, None, None], 4, 1).repeat(4, 2)
                        .repeat(3, 3).astype(np.uint8)})
        s += L
    return rb


@pytest.mark.parametrize("T,pb,pa", [(16, 1, 7), (4, 0, 0), (5, 4, 4), (1, 0, 0), (10, 9, 9)])
def test_windows_match_brute_force(T, pb, pa):
    lengths = [3, 12, 1, 20, 7]
    rb = make_buffer(lengths)
    sampler = SequenceSampler(rb, T, pad_before=pb, pad_after=pa, keys=["step"])
    ref = brute_force_windows(lengths, T, pb, pa)
    assert len(sampler) == len(ref)
    for i, want in enumerate(ref):
        np.testing.assert_array_equal(sampler.sample_sequence(i)["step"], want)


def test_key_first_k_reads_only_obs_frames_and_pads_edges():
    lengths = [6, 9]
    rb = make_buffer(lengths)
    T, k = 8, 2
    s = SequenceSampler(rb, T, pad_before=k - 1, pad_after=T - k, keys=["step", "img"],
                        key_first_k={"img": k})
    ref = brute_force_windows(lengths, T, k - 1, T - k)
    assert len(s) == len(ref)
    for i, want in enumerate(ref):
        out = s.sample_sequence(i)
        assert out["step"].shape == (T,)
        assert out["img"].shape == (k, 4, 4, 3) and out["img"].dtype == np.uint8
        np.testing.assert_array_equal(out["img"][:, 0, 0, 0], np.asarray(want[:k]) % 256)


def test_episode_mask_and_never_crossing_episodes():
    lengths = [5, 5, 5]
    rb = make_buffer(lengths)
    mask = np.array([True, False, True])
    s = SequenceSampler(rb, 3, keys=["step"], episode_mask=mask)
    assert len(s) == 2 * 3
    for i in range(len(s)):
        steps = s.sample_sequence(i)["step"]
        assert len({int(x) // 5 for x in steps}) == 1  # one episode per window
        assert int(steps[0]) // 5 != 1
    assert len(create_indices(rb.episode_ends, 6)) == 0  # windows longer than every episode


def test_val_and_downsample_masks():
    m = get_val_mask(50, 0.1, seed=3)
    assert m.sum() == 5 and (m == get_val_mask(50, 0.1, seed=3)).all()
    assert not (m == get_val_mask(50, 0.1, seed=4)).all()
    assert get_val_mask(1, 0.5).sum() == 0  # keep the only episode for training
    assert get_val_mask(2, 0.9).sum() == 1
    train = ~m
    d = downsample_mask(train, 10, seed=0)
    assert d.sum() == 10 and not (d & m).any()
    first = downsample_mask(train, 10, first=True)
    assert (np.flatnonzero(first) == np.flatnonzero(train)[:10]).all()
    assert (downsample_mask(train, None) == train).all()


def test_unknown_key_is_clear():
    with pytest.raises(KeyError, match="no key"):
        SequenceSampler(make_buffer([4]), 2, keys=["nope"])
