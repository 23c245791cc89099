"""stats.py: the intervals and the paired test against hand computations on small tables."""
import itertools
from collections import Counter

import numpy as np
import pytest

import kitting_report as KR
import stats


def test_wilson_and_mcnemar_by_hand():
    p, lo, hi = stats.wilson(5, 10)
    assert p == 0.5 and abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    assert stats.wilson(0, 0) == (None, None, None) and KR.wilson is stats.wilson
    # 1 pair where only a hits, 6 where only b hits, 3 concordant: p = 2 * (C(7,0) + C(7,1)) / 2^7 = 0.125
    a = np.array([1, 0, 0, 0, 0, 0, 0, 1, 1, 0], bool)
    b = np.array([0, 1, 1, 1, 1, 1, 1, 1, 1, 0], bool)
    assert stats.mcnemar_exact(a, b) == stats.mcnemar_exact(b, a) == pytest.approx(0.125, abs=1e-15)
    assert stats.mcnemar_exact([1, 1, 1, 0, 0, 0], [0, 0, 0, 1, 1, 1]) == 1.0
    assert stats.mcnemar_exact([1, 0], [1, 0]) == 1.0
    assert stats.mcnemar_exact([0] * 1000, [1] * 1000) == 2 / 2 ** 1000          # exact, not 0 or nan
    with pytest.raises(ValueError):
        stats.mcnemar_exact([1, 0], [1])


def test_bootstrap_known_interval_by_enumeration():
    # Four groups 0, 1, 2, 3: of the 4^4 = 256 equally likely draws 5 have sum <= 1 (1.95 %) and 15 sum <= 2
    # (5.9 %), so the 2.5 % quantile is sum 2 (mean 0.5) and by symmetry the 97.5 % one sum 10 (mean 2.5);
    # the same with groups of two equal samples: groups are what is resampled
    assert stats.bootstrap_ci([0, 1, 2, 3], n_boot=100_000) == (1.5, 0.5, 2.5)
    pairs = [0, 0, 1, 1, 2, 2, 3, 3]
    assert stats.bootstrap_ci(pairs, pairs, n_boot=100_000) == (1.5, 0.5, 2.5)
    # unequal groups weigh by their samples (their replicates: the two-level test below)
    assert stats.bootstrap_ci([1, 1, 1, 1, 0, 0], [7, 7, 7, 7, 9, 9]) == pytest.approx((4 / 6, 0.0, 1.0))


def test_two_level_bootstrap_matches_enumeration():
    """Seeds and episodes (of 1 or 2 samples, shared by a draw's seeds) resampled: the enumerated shares."""
    table = [[[0.0], [1.0, 1.0], [0.0, 1.0]],           # seed 0: three episodes of 1, 2, 2 samples
             [[1.0], [1.0, 1.0], [1.0, 0.0]]]           # seed 1: the same episodes
    values, groups, seeds = (list(t) for t in zip(*[(v, g, 10 + s) for s, row in enumerate(table)
                                                    for g, vs in enumerate(row) for v in vs]))
    exact = Counter()
    for gs in itertools.product(range(3), repeat=3):
        m = [sum(sum(table[s][g]) for g in gs) / sum(len(table[s][g]) for g in gs) for s in range(2)]
        for ss in itertools.product(range(2), repeat=2):
            exact[round(sum(m[s] for s in ss) / 2, 9)] += 1 / (3 ** 3 * 2 ** 2)
    n = 200_000
    reps = stats._replicates([stats._tables(values, groups, seeds)], n, np.random.default_rng(1))
    got = Counter(np.round(reps, 9))
    assert set(got) <= set(exact)
    for v, p in exact.items():
        assert got[v] / n == pytest.approx(p, abs=0.005), v
    assert stats.bootstrap_ci(values, groups, seeds)[0] == pytest.approx((3 / 5 + 4 / 5) / 2)   # seeds' mean


def test_interval_widths_seeding_and_bad_input():
    # identical episodes, with one or two identical seeds: no width
    v = [1, 0, 0] * 6
    assert stats.bootstrap_ci(v, np.repeat(np.arange(6), 3)) == pytest.approx((1 / 3,) * 3)
    _, lo, hi = stats.bootstrap_ci(v + v, np.tile(np.repeat(np.arange(6), 3), 2), [0] * 18 + [1] * 18)
    assert hi - lo == pytest.approx(0, abs=1e-12)
    # each seed its own episodes (none shared): resampled within each seed
    assert stats.bootstrap_ci([1, 1, 0, 0], [0, 1, 2, 3], [0, 0, 1, 1], n_boot=20_000) == (0.5, 0.0, 1.0)
    assert stats.bootstrap_ci([1, 0, 1, 0], [0, 1, 2, 3], [0, 0, 1, 1], n_boot=20_000) == (0.5, 0.0, 1.0)
    # seeded, and its input checked
    v, g = np.random.default_rng(0).random(20), np.arange(20) // 4
    assert stats.bootstrap_ci(v, g, rng=5, n_boot=200) == stats.bootstrap_ci(v, g, rng=5, n_boot=200)
    assert stats.bootstrap_ci(v, g, rng=5, n_boot=200) != stats.bootstrap_ci(v, g, rng=6, n_boot=200)
    for bad in (([], None), ([1, 0], [0]), ([1, float('nan')], None)):
        with pytest.raises(ValueError):
            stats.bootstrap_ci(*bad)


def test_difference_ci_by_hand_and_its_pairings():
    x = np.random.default_rng(0).random(40)              # 40 episodes of one sample, very unlike each other
    ep = np.arange(40)
    # paired samples: A = B + 0.1 on every sample, so every replicate of the difference is exactly 0.1
    assert stats.difference_ci((x + 0.1, ep, None), (x, ep, None), True) == pytest.approx((0.1,) * 3)
    # the same arms drawn apart: the episodes' spread enters
    d, lo, hi = stats.difference_ci((x + 0.1, ep, None), (x, ep, None))
    assert d == pytest.approx(0.1) and lo < 0.05 and hi > 0.15
    # A = [1, 0] on 2 episodes, B = [0, 0]: A's replicate is 0, 1/2 or 1 (1/4, 1/2, 1/4): quantiles 0 and 1
    assert stats.difference_ci(([1., 0.], [0, 1], None), (np.zeros(2), [0, 1], None), True, n_boot=20000) == \
        (0.5, 0.0, 1.0)
    # same models: a seed effect common to both arms cancels; seeds drawn apart it does not
    seeds, effect = np.repeat([0, 1, 2], 40), np.repeat([0.0, 0.3, 0.6], 40)
    B = (np.tile(x, 3) + effect, np.tile(ep, 3), seeds)
    A = (B[0] + 0.1, *B[1:])
    assert stats.difference_ci(A, B, True, True)[1:] == pytest.approx((0.1, 0.1))
    _, lo, hi = stats.difference_ci(A, B, True, False)
    assert lo < -0.2 and hi > 0.4
    with pytest.raises(ValueError, match='arms have 3 and 1 seeds'):
        stats.difference_ci(A, (x, ep, None), True, True)
    with pytest.raises(ValueError, match='not all scored on the same episodes'):
        stats.difference_ci((x, ep, None), (x, ep + 100, None), same_samples=True)
