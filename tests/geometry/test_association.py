import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoexplore.errors import GeometryError
from geoexplore.geometry import associate_greedy, associate_keyframes, associate_nearest


def stamps(rng, n, rate):
    return np.cumsum(rng.uniform(0.5, 1.5, size=n) / rate) + rng.uniform(0, 10)


def brute_nearest(a, b, max_diff, offset):
    """evo's loop, written out: walk the shorter sequence, argmin over the other."""
    ia, ib = [], []
    if len(b) > len(a):
        bs = b + offset
        for i, t in enumerate(a):
            d = np.abs(bs - t)
            j = int(np.argmin(d))
            if d[j] <= max_diff:
                ia.append(i)
                ib.append(j)
    else:
        as_ = a - offset
        for j, t in enumerate(b):
            d = np.abs(as_ - t)
            i = int(np.argmin(d))
            if d[i] <= max_diff:
                ia.append(i)
                ib.append(j)
    return np.array(ia, dtype=int), np.array(ib, dtype=int)


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 80), st.integers(1, 80), st.floats(0.0, 0.05),
       st.floats(-0.05, 0.05))
def test_nearest_matches_evo_loop(seed, na, nb, max_diff, offset):
    rng = np.random.default_rng(seed)
    a, b = stamps(rng, na, 20.0), stamps(rng, nb, 30.0)
    b = b - b[0] + a[0] + rng.uniform(-0.1, 0.1)
    assoc = associate_nearest(a, b, max_diff, offset)
    ia, ib = brute_nearest(a, b, max_diff, offset)
    order = np.argsort(ia, kind="stable")
    assert np.array_equal(assoc.index_a, ia[order]) and np.array_equal(assoc.index_b, ib[order])
    assert np.all(assoc.gaps <= max_diff)


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 60), st.integers(1, 60), st.floats(0.001, 0.1))
def test_greedy_is_one_to_one_and_within_bound(seed, na, nb, max_diff):
    rng = np.random.default_rng(seed)
    a, b = stamps(rng, na, 20.0), stamps(rng, nb, 20.0)
    b = b - b[0] + a[0]
    assoc = associate_greedy(a, b, max_diff)
    assert len(np.unique(assoc.index_a)) == len(assoc) == len(np.unique(assoc.index_b))
    assert np.all(np.abs(b[assoc.index_b] - a[assoc.index_a]) <= max_diff)
    # maximality: no unmatched pair within max_diff is left over
    free_a = np.setdiff1d(np.arange(na), assoc.index_a)
    free_b = np.setdiff1d(np.arange(nb), assoc.index_b)
    if free_a.size and free_b.size:
        assert np.min(np.abs(a[free_a][:, None] - b[free_b][None, :])) > max_diff


def test_keyframes_walk_keyframes_with_bound():
    gt = np.arange(0.0, 10.0, 0.005)
    kf = np.array([0.0012, 1.0, 5.0031, 20.0])
    assoc = associate_keyframes(kf, gt, max_diff=0.01)
    assert assoc.index_a.tolist() == [0, 1, 2]
    assert np.allclose(gt[assoc.index_b], [0.0, 1.0, 5.005])


def test_unsorted_stamps_raise():
    with pytest.raises(GeometryError, match="strictly increasing"):
        associate_nearest([0.0, 2.0, 1.0], [0.0, 1.0])
