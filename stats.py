"""Intervals and paired tests for the numbers we report (Table 1, the claims, kitting). Pure numpy.

Samples of one episode share a scene, its boxes, textures and light, so they are not independent: the
bootstrap resamples whole episodes (`groups`), and where several training seeds were scored (`seeds`) the
seeds too, two levels. A reported number is the mean over seeds of each seed's sample mean.
"""
import math

import numpy as np

N_BOOT = 4000        # bootstrap replicates
CHUNK = 500          # replicates drawn at a time (bounds memory: CHUNK x groups counts)
LEVEL = 0.95


def wilson(k, n, z=1.96):
    """95% Wilson score interval of a binomial proportion k / n -> (p, lo, hi); (None,)*3 for n = 0."""
    if n == 0:
        return None, None, None
    ph = k / n
    d = 1 + z * z / n
    c = (ph + z * z / (2 * n)) / d
    h = z * math.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / d
    return ph, max(0.0, c - h), min(1.0, c + h)


def mcnemar_exact(a, b):
    """Exact two-sided McNemar p-value of two paired boolean arrays (hits of two methods on the same
    samples): the binomial(n, 1/2) test of the n discordant pairs; 1.0 when none is discordant."""
    a, b = np.asarray(a, dtype=bool).reshape(-1), np.asarray(b, dtype=bool).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f'paired hits of different lengths ({len(a)} and {len(b)}); '
                         f'pair them sample by sample')
    n01, n10 = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n = n01 + n10
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(n01, n10) + 1))
    return min(1.0, 2 * tail / 2 ** n)          # exact integers, one rounding


def _labels(x, n, what):
    """Integer codes 0..k-1 of n labels (None: each sample its own group, or one seed)."""
    if x is None:
        return np.arange(n) if what == 'groups' else np.zeros(n, dtype=int)
    x = np.asarray(x).reshape(-1)
    if len(x) != n:
        raise ValueError(f'{what} has {len(x)} labels for {n} values; give one label per value')
    return np.unique(x, return_inverse=True)[1].reshape(-1)


def _tables(values, groups, seeds):
    """Per (seed, group): the sum of the values and the number of samples, (n_seeds, n_groups) each."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if len(v) == 0:
        raise ValueError('bootstrap of no values; give at least one')
    if not np.all(np.isfinite(v)):
        raise ValueError('bootstrap of non-finite values; give finite ones')
    g, s = _labels(groups, len(v), 'groups'), _labels(seeds, len(v), 'seeds')
    S, C = np.zeros((s.max() + 1, g.max() + 1)), np.zeros((s.max() + 1, g.max() + 1))
    np.add.at(S, (s, g), v)
    np.add.at(C, (s, g), 1)
    return S, C


def _counts(rng, n, size):
    """(size, n) multiplicities of n draws with replacement from n items."""
    return rng.multinomial(n, np.full(n, 1.0 / n), size=size)


def _seed_means(S, C, rng, b, W=None):
    """(b, n_seeds) each seed's mean in b replicates; W (b, n_groups): episode draws shared with another
    arm (paired samples), else drawn here."""
    if W is None and np.all(C > 0):
        # Note: every seed was scored on the same episodes (the same test set), so one draw of episodes
        # serves all the seeds of a replicate: the test set's share of the variance is common to them.
        W = _counts(rng, S.shape[1], b)
    if W is not None:
        return (W @ S.T) / (W @ C.T)
    # Note: each seed has its own episodes (e.g. the Train column's subset of its own run): redrawn within
    # it, once per replicate; a seed drawn twice in one replicate reuses that draw.
    M = np.empty((b, S.shape[0]))
    for k in range(S.shape[0]):
        own = np.flatnonzero(C[k] > 0)
        Wk = _counts(rng, len(own), b)
        M[:, k] = (Wk @ S[k, own]) / (Wk @ C[k, own])
    return M


def _seed_draws(rng, n_s, b):
    """(b, n_s) seed multiplicities (all ones for one seed)."""
    return _counts(rng, n_s, b) if n_s > 1 else np.ones((b, 1))


def _replicates(arms, n_boot, rng, same_samples=False, same_seeds=False):
    """(n_boot,) replicates of arm 0's number minus arm 1's (or arm 0's alone); arms: [(S, C)] tables."""
    out = []
    for start in range(0, int(n_boot), CHUNK):
        k = min(CHUNK, int(n_boot) - start)
        W = _counts(rng, arms[0][0].shape[1], k) if same_samples else None
        M = [_seed_means(S, C, rng, k, W) for S, C in arms]
        V = [_seed_draws(rng, arms[0][0].shape[0], k)]
        if len(arms) > 1:
            V.append(V[0] if same_seeds else _seed_draws(rng, arms[1][0].shape[0], k))
        r = [(v * m).sum(1) / S.shape[0] for v, m, (S, _) in zip(V, M, arms)]
        out.append(r[0] - r[1] if len(r) > 1 else r[0])
    return np.concatenate(out)


def _interval(reps):
    lo, hi = np.quantile(reps, [(1 - LEVEL) / 2, (1 + LEVEL) / 2])
    return float(lo), float(hi)


def bootstrap_ci(values, groups=None, seeds=None, n_boot=N_BOOT, rng=0):
    """95 % percentile bootstrap interval of a mean -> (mean, lo, hi). values (N,): one number per sample
    (a hit, a paired difference); groups (N,): each sample's episode (None: its own); seeds (N,): the
    training seed it was scored with (None: one); rng: a seed or Generator (the same seed, the same CI)."""
    S, C = _tables(values, groups, seeds)
    mean = float(np.mean(S.sum(1) / C.sum(1)))
    return (mean, *_interval(_replicates([(S, C)], n_boot, np.random.default_rng(rng))))


def difference_ci(a, b, same_samples=False, same_seeds=False, n_boot=N_BOOT, rng=0):
    """95 % bootstrap interval of mean(A) - mean(B) of two arms -> (difference, lo, hi); a, b: (values,
    groups, seeds) as bootstrap_ci takes them. same_samples: both arms were scored on one test set, one draw
    of episodes serves both (paired); same_seeds: the arms are the same trained models, one draw of seeds."""
    (Sa, Ca), (Sb, Cb) = _tables(*a), _tables(*b)
    if same_samples and not (np.array_equal(np.unique(a[1]), np.unique(b[1]))
                             and np.all(Ca > 0) and np.all(Cb > 0)):
        raise ValueError('same_samples, but the arms were not all scored on the same episodes')
    if same_seeds and Sa.shape[0] != Sb.shape[0]:
        raise ValueError(f'same_seeds, but the arms have {Sa.shape[0]} and {Sb.shape[0]} seeds')
    diff = float(np.mean(Sa.sum(1) / Ca.sum(1)) - np.mean(Sb.sum(1) / Cb.sum(1)))
    reps = _replicates([(Sa, Ca), (Sb, Cb)], n_boot, np.random.default_rng(rng), same_samples, same_seeds)
    return (diff, *_interval(reps))
