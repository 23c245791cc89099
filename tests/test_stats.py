"""stats.py: the intervals and the paired test against hand computations on small tables."""
import itertools
import math
import os
import sys
from collections import Counter

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..'))
import kitting_report as KR  # noqa: E402
import stats  # noqa: E402


def test_wilson_known_values_and_one_home():
    p, lo, hi = stats.wilson(5, 10)
    assert p == 0.5 and abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    assert stats.wilson(0, 0) == (None, None, None)
    assert KR.wilson is stats.wilson


def test_mcnemar_exact_by_hand():
    # 1 pair where only a hits, 6 where only b hits, 3 concordant: p = 2 * (C(7,0) + C(7,1)) / 2^7 = 0.125
    a = np.array([1, 0, 0, 0, 0, 0, 0, 1, 1, 0], bool)
    b = np.array([0, 1, 1, 1, 1, 1, 1, 1, 1, 0], bool)
    assert stats.mcnemar_exact(a, b) == pytest.approx(0.125, abs=1e-15)
    assert stats.mcnemar_exact(b, a) == pytest.approx(0.125, abs=1e-15)          # two-sided: symmetric
    # 0 and 5 discordant: 2 / 32
    assert stats.mcnemar_exact([0] * 5, [1] * 5) == pytest.approx(2 / 32)
    # balanced discordance caps at 1; no discordant pair: 1
    assert stats.mcnemar_exact([1, 1, 1, 0, 0, 0], [0, 0, 0, 1, 1, 1]) == 1.0
    assert stats.mcnemar_exact([1, 0, 1], [1, 0, 1]) == 1.0
    # a large table stays exact: 0 of 1000 discordant pairs for a -> 2 / 2^1000, not 0 or nan
    assert stats.mcnemar_exact([0] * 1000, [1] * 1000) == 2 / 2 ** 1000
    with pytest.raises(ValueError):
        stats.mcnemar_exact([1, 0], [1])


def test_bootstrap_known_interval_by_enumeration():
    # Four single-sample groups 0, 1, 2, 3: a replicate's mean is the sum of 4 uniform draws over 4.
    # Of the 4^4 = 256 equally likely draws 5 have sum <= 1 (1.95 %) and 15 sum <= 2 (5.9 %), so the
    # 2.5 % quantile is sum 2 (mean 0.5) and by symmetry the 97.5 % quantile sum 10 (mean 2.5).
    mean, lo, hi = stats.bootstrap_ci([0, 1, 2, 3], n_boot=100_000)
    assert (mean, lo, hi) == (1.5, 0.5, 2.5)
    # the same with each group of two equal samples: groups are what is resampled
    mean, lo, hi = stats.bootstrap_ci([0, 0, 1, 1, 2, 2, 3, 3], groups=[0, 0, 1, 1, 2, 2, 3, 3], n_boot=100_000)
    assert (mean, lo, hi) == (1.5, 0.5, 2.5)


def test_bootstrap_unequal_groups_weight_by_samples():
    # group A: four hits, group B: two misses. Mean 4/6; replicates AA 1 (1/4), AB 4/6 (1/2), BB 0 (1/4)
    S, C = stats._tables([1, 1, 1, 1, 0, 0], [7, 7, 7, 7, 9, 9], None)
    reps = stats._replicates(S, C, 40_000, np.random.default_rng(0))
    freq = Counter(np.round(reps, 9))
    assert set(freq) == {0.0, round(4 / 6, 9), 1.0}
    assert freq[0.0] / 40_000 == pytest.approx(0.25, abs=0.01)
    assert freq[round(4 / 6, 9)] / 40_000 == pytest.approx(0.5, abs=0.01)
    mean, lo, hi = stats.bootstrap_ci([1, 1, 1, 1, 0, 0], [7, 7, 7, 7, 9, 9])
    assert mean == pytest.approx(4 / 6) and (lo, hi) == (0.0, 1.0)


def exact_two_level(table):
    """The exact bootstrap distribution {value: probability} of the mean over seeds of each seed's mean,
    table[s][g] = the values of seed s in episode g (every seed on the same episodes), by enumerating
    every draw of seeds and of episodes (shared by the seeds of a draw)."""
    n_s, n_g = len(table), len(table[0])
    dist = Counter()
    for gs in itertools.product(range(n_g), repeat=n_g):
        m = [sum(sum(table[s][g]) for g in gs) / sum(len(table[s][g]) for g in gs) for s in range(n_s)]
        for ss in itertools.product(range(n_s), repeat=n_s):
            dist[round(sum(m[s] for s in ss) / n_s, 9)] += 1 / (n_g ** n_g * n_s ** n_s)
    return dist


def test_two_level_bootstrap_matches_enumeration():
    table = [[[0.0], [1.0, 1.0], [0.0, 1.0]],           # seed 0: three episodes of 1, 2, 2 samples
             [[1.0], [1.0, 1.0], [1.0, 0.0]]]           # seed 1: the same episodes
    values, groups, seeds = [], [], []
    for s, row in enumerate(table):
        for g, vs in enumerate(row):
            values += vs
            groups += [g] * len(vs)
            seeds += [10 + s] * len(vs)
    S, C = stats._tables(values, groups, seeds)
    n = 200_000
    reps = Counter(np.round(stats._replicates(S, C, n, np.random.default_rng(1)), 9))
    exact = exact_two_level(table)
    assert set(reps) <= set(exact)
    for v, p in exact.items():
        assert reps[v] / n == pytest.approx(p, abs=0.005), v
    mean, _, _ = stats.bootstrap_ci(values, groups, seeds)
    assert mean == pytest.approx((3 / 5 + 4 / 5) / 2)                       # the mean of the seeds' means


def test_identical_groups_give_zero_width():
    v = [1, 0, 0] * 6                                       # six episodes, each one hit of three
    mean, lo, hi = stats.bootstrap_ci(v, groups=np.repeat(np.arange(6), 3))
    assert mean == lo == hi == pytest.approx(1 / 3)
    # two seeds with identical results on identical episodes: still no width
    mean, lo, hi = stats.bootstrap_ci(v + v, groups=np.tile(np.repeat(np.arange(6), 3), 2), seeds=[0] * 18 + [1] * 18)
    assert hi - lo == pytest.approx(0, abs=1e-12)


def test_grouped_wider_than_ungrouped_for_correlated_data():
    rng = np.random.default_rng(3)
    ep = rng.random(40) < 0.6                               # 40 episodes, all 10 samples of one alike
    values, groups = np.repeat(ep, 10).astype(float), np.repeat(np.arange(40), 10)
    _, lo_g, hi_g = stats.bootstrap_ci(values, groups)
    _, lo_u, hi_u = stats.bootstrap_ci(values)
    # for 400 independent samples the width is ~ 2 * 1.96 * sqrt(p(1-p)/400); for 40 episodes ~ sqrt(10) wider
    assert hi_g - lo_g > 2.5 * (hi_u - lo_u)
    p = values.mean()
    assert hi_u - lo_u == pytest.approx(2 * 1.96 * math.sqrt(p * (1 - p) / 400), rel=0.15)


def test_seeds_add_their_spread():
    groups = np.tile(np.arange(50), 2)
    same = np.tile(np.arange(50) % 2, 2).astype(float)
    apart = same + np.repeat([0.0, 0.4], 50)                 # seed 1 scores 0.4 more on every sample
    _, lo0, hi0 = stats.bootstrap_ci(same, groups, seeds=np.repeat([0, 1], 50))
    _, lo1, hi1 = stats.bootstrap_ci(apart, groups, seeds=np.repeat([0, 1], 50))
    # a quarter of the replicates draw seed 0 twice, a quarter seed 1 twice: the interval reaches from near
    # seed 0's lower bound to near seed 1's upper one, ~0.4 wider; half that is clear of the quantiles' rounding
    assert hi1 - lo1 > hi0 - lo0 + 0.2


def test_nested_groups_each_seed_its_own_episodes():
    # seed 0 on episodes 0, 1, seed 1 on episodes 2, 3 (no episode shared): resampled within each seed
    mean, lo, hi = stats.bootstrap_ci([1, 1, 0, 0], groups=[0, 1, 2, 3], seeds=[0, 0, 1, 1], n_boot=20_000)
    assert mean == 0.5 and (lo, hi) == (0.0, 1.0)
    mean, lo, hi = stats.bootstrap_ci([1, 0, 1, 0], groups=[0, 1, 2, 3], seeds=[0, 0, 1, 1], n_boot=20_000)
    assert mean == 0.5 and lo == 0.0 and hi == 1.0


def test_paired_bootstrap():
    rng = np.random.default_rng(4)
    b = (rng.random(300) < 0.5).astype(float)
    groups = np.repeat(np.arange(60), 5)
    assert stats.paired_bootstrap(b, b, groups) == (0.0, 0.0, 0.0)
    a = b.copy()
    a[:30] = 1 - a[:30]                                     # a differs from b on the first 6 episodes only
    d, lo, hi = stats.paired_bootstrap(a, b, groups)
    assert d == pytest.approx(a.mean() - b.mean())
    assert lo <= d <= hi
    # pairing: the interval of the difference is far narrower than those of the two means
    _, lo_a, hi_a = stats.bootstrap_ci(a, groups)
    assert hi - lo < 0.5 * (hi_a - lo_a)
    with pytest.raises(ValueError):
        stats.paired_bootstrap(a, b[:-1])


def test_bootstrap_is_seeded_and_checks_its_input():
    v, g = np.random.default_rng(0).random(20), np.arange(20) // 4
    assert stats.bootstrap_ci(v, g, rng=5, n_boot=200) == stats.bootstrap_ci(v, g, rng=5, n_boot=200)
    assert stats.bootstrap_ci(v, g, rng=5, n_boot=200) != stats.bootstrap_ci(v, g, rng=6, n_boot=200)
    with pytest.raises(ValueError):
        stats.bootstrap_ci([], None)
    with pytest.raises(ValueError):
        stats.bootstrap_ci([1, 0], groups=[0])
    with pytest.raises(ValueError):
        stats.bootstrap_ci([1, float('nan')])


def test_difference_ci_by_hand_and_its_pairings():
    rng = np.random.default_rng(0)
    x = rng.random(40)                                   # 40 episodes of one sample, very unlike each other
    ep = np.arange(40)
    # paired samples: A = B + 0.1 on every sample, so every replicate of the difference is exactly 0.1
    d, lo, hi = stats.difference_ci((x + 0.1, ep, None), (x, ep, None), same_samples=True)
    assert d == pytest.approx(0.1) and lo == pytest.approx(0.1) and hi == pytest.approx(0.1)
    # the same arms drawn apart: the episodes' spread enters, the interval is the difference of two means'
    d2, lo2, hi2 = stats.difference_ci((x + 0.1, ep, None), (x, ep, None))
    assert d2 == pytest.approx(0.1) and lo2 < 0.05 and hi2 > 0.15
    # by enumeration: A = [1, 0] on 2 episodes, B = [0, 0]: each replicate's mean of A is 0, 1/2 or 1 with
    # probabilities 1/4, 1/2, 1/4, so the 2.5 % and 97.5 % quantiles of A - B are 0 and 1
    d3, lo3, hi3 = stats.difference_ci((np.array([1., 0.]), [0, 1], None), (np.zeros(2), [0, 1], None),
                                       same_samples=True, n_boot=20000)
    assert (d3, lo3, hi3) == (0.5, 0.0, 1.0)
    # same models: a seed effect common to both arms cancels; seeds drawn apart it does not
    seeds = np.repeat([0, 1, 2], 40)
    effect = np.repeat([0.0, 0.3, 0.6], 40)
    A, B = (np.tile(x, 3) + effect + 0.1, np.tile(ep, 3), seeds), (np.tile(x, 3) + effect, np.tile(ep, 3), seeds)
    assert stats.difference_ci(A, B, True, True)[1:] == pytest.approx((0.1, 0.1))
    _, lo4, hi4 = stats.difference_ci(A, B, True, False)
    assert lo4 < -0.2 and hi4 > 0.4
    with pytest.raises(ValueError, match='arms have 3 and 1 seeds'):
        stats.difference_ci(A, (x, ep, None), True, True)
    with pytest.raises(ValueError, match='not all scored on the same episodes'):
        stats.difference_ci((x, ep, None), (x, ep + 100, None), same_samples=True)
