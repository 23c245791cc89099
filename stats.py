"""Intervals and paired tests for the numbers we report (Table 1, the claims, kitting). Pure numpy.

    wilson(k, n)                                  95 % Wilson interval of a proportion -> (p, lo, hi)
    bootstrap_ci(values, groups, seeds)           percentile bootstrap of a mean over whole groups
                                                  (episodes) and seeds -> (mean, lo, hi)
    paired_bootstrap(a, b, groups, seeds)         the same for mean(a - b) on paired samples
    difference_ci(a, b, same_samples, same_seeds) mean(A) - mean(B) of two arms (runs, splits), their
                                                  episodes and seeds drawn jointly or apart
    mcnemar_exact(a, b)                           exact two-sided McNemar p-value of paired hits

Samples of one episode share a scene, its boxes, textures and light, so they are not independent:
the bootstrap resamples whole episodes (`groups`), and where several training seeds were scored
(`seeds`) the seeds too, two levels.
"""
import math

import numpy as np

N_BOOT = 4000        # bootstrap replicates
CHUNK = 500          # replicates drawn at a time (bounds memory: CHUNK x groups counts)


def wilson(k, n, z=1.96):
    """95% Wilson score interval of a binomial proportion k / n -> (p, lo, hi); (None,)*3 for n = 0."""
    if n == 0:
        return None, None, None
    ph = k / n
    d = 1 + z * z / n
    c = (ph + z * z / (2 * n)) / d
    h = z * math.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / d
    return ph, max(0.0, c - h), min(1.0, c + h)


def _labels(x, n, what):
    """Integer codes 0..k-1 of a label array of length n (None: every sample its own label for groups,
    one label for seeds)."""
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
    shape = (s.max() + 1, g.max() + 1)
    S, C = np.zeros(shape), np.zeros(shape)
    np.add.at(S, (s, g), v)
    np.add.at(C, (s, g), 1)
    return S, C


def _counts(rng, n, size):
    """(size, n) multiplicities of n draws with replacement from n items."""
    return rng.multinomial(n, np.full(n, 1.0 / n), size=size)


def _seed_means(S, C, rng, b, W=None):
    """(b, n_seeds) each seed's mean in b replicates. W (b, n_groups): episode draws to use (another arm's,
    for paired samples); else drawn here."""
    n_s, n_g = S.shape
    if W is None and np.all(C > 0):
        # Note: every seed was scored on the same episodes (the same test set), so one draw of
        # episodes serves all the seeds of a replicate: the test set's share of the variance is
        # common to them, as in the real table.
        W = _counts(rng, n_g, b)                                       # (b, n_g) episode multiplicities
    if W is not None:
        return (W @ S.T) / (W @ C.T)
    # Note: each seed has its own episodes (e.g. the Train column's subset of its own run): its
    # episodes are redrawn within it, once per replicate; a seed drawn twice in one replicate reuses
    # that draw.
    M = np.empty((b, n_s))
    for k in range(n_s):
        own = np.flatnonzero(C[k] > 0)
        Wk = _counts(rng, len(own), b)                                 # (b, n_g of seed k)
        M[:, k] = (Wk @ S[k, own]) / (Wk @ C[k, own])
    return M


def _seed_draws(rng, n_s, b):
    """(b, n_s) seed multiplicities (all ones for one seed)."""
    return _counts(rng, n_s, b) if n_s > 1 else np.ones((b, 1))


def _replicates(S, C, n_boot, rng):
    """(n_boot,) bootstrap replicates of the mean over seeds of each seed's mean, from the tables."""
    out = []
    for start in range(0, n_boot, CHUNK):
        b = min(CHUNK, n_boot - start)
        M = _seed_means(S, C, rng, b)
        out.append((_seed_draws(rng, S.shape[0], b) * M).sum(1) / S.shape[0])
    return np.concatenate(out)


def bootstrap_ci(values, groups=None, seeds=None, n_boot=N_BOOT, rng=0, level=0.95):
    """Percentile bootstrap interval of a mean -> (mean, lo, hi).

    values (N,): one number per sample (a hit 0/1, a difference); groups (N,): the episode of each
    sample (None: every sample its own); seeds (N,): the training seed each value was scored with
    (None: one). The mean is the mean over seeds of each seed's sample mean (the Table 1 number);
    each replicate draws whole groups with replacement and, with several seeds, seeds with
    replacement (two levels). lo, hi: the (1 - level) / 2 and (1 + level) / 2 quantiles of the
    replicates. rng: a seed or a numpy Generator; the same seed gives the same interval.
    """
    S, C = _tables(values, groups, seeds)
    mean = float(np.mean(S.sum(1) / C.sum(1)))
    if not 0 < level < 1:
        raise ValueError(f'level must be in (0, 1), got {level}')
    reps = _replicates(S, C, int(n_boot), np.random.default_rng(rng))
    lo, hi = np.quantile(reps, [(1 - level) / 2, (1 + level) / 2])
    return mean, float(lo), float(hi)


def paired_bootstrap(a, b, groups=None, seeds=None, n_boot=N_BOOT, rng=0, level=0.95):
    """Percentile bootstrap interval of mean(a - b) over paired samples -> (mean, lo, hi).

    a, b (N,): two methods' values on the same samples (e.g. hits of the full method and of a floor,
    the floor repeated for each seed of the method); groups, seeds as in bootstrap_ci. Resampling the
    differences keeps the pairing: both methods see the same episodes in every replicate.
    """
    a, b = np.asarray(a, dtype=np.float64).reshape(-1), np.asarray(b, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f'paired values of different lengths ({len(a)} and {len(b)}); '
                         f'pair them sample by sample')
    return bootstrap_ci(a - b, groups, seeds, n_boot, rng, level)


def difference_ci(a, b, same_samples=False, same_seeds=False, n_boot=N_BOOT, rng=0, level=0.95):
    """Percentile bootstrap interval of mean(A) - mean(B) of two arms -> (difference, lo, hi).

    a, b: (values, groups, seeds) of each arm, as bootstrap_ci takes them (each arm's number is the mean
    over its seeds of each seed's mean). same_samples: every seed of both arms was scored on one test set
    (the same episodes, e.g. two variants on Val Unseen): one draw of episodes serves both, paired; else
    each arm's episodes are drawn on their own. same_seeds: the arms are the same trained models (seed k of
    A is seed k of B, e.g. one model on two splits): one draw of seeds serves both; else each arm's own.
    """
    (Sa, Ca), (Sb, Cb) = _tables(*a), _tables(*b)
    if same_samples and not (np.array_equal(np.unique(a[1]), np.unique(b[1]))
                             and np.all(Ca > 0) and np.all(Cb > 0)):
        raise ValueError('same_samples, but the arms were not all scored on the same episodes')
    if same_seeds and Sa.shape[0] != Sb.shape[0]:
        raise ValueError(f'same_seeds, but the arms have {Sa.shape[0]} and {Sb.shape[0]} seeds')
    if not 0 < level < 1:
        raise ValueError(f'level must be in (0, 1), got {level}')
    rng = np.random.default_rng(rng)
    diff = float(np.mean(Sa.sum(1) / Ca.sum(1)) - np.mean(Sb.sum(1) / Cb.sum(1)))
    out = []
    for start in range(0, int(n_boot), CHUNK):
        k = min(CHUNK, int(n_boot) - start)
        W = _counts(rng, Sa.shape[1], k) if same_samples else None
        Ma, Mb = _seed_means(Sa, Ca, rng, k, W), _seed_means(Sb, Cb, rng, k, W)
        Va = _seed_draws(rng, Sa.shape[0], k)
        Vb = Va if same_seeds else _seed_draws(rng, Sb.shape[0], k)
        out.append((Va * Ma).sum(1) / Sa.shape[0] - (Vb * Mb).sum(1) / Sb.shape[0])
    lo, hi = np.quantile(np.concatenate(out), [(1 - level) / 2, (1 + level) / 2])
    return diff, float(lo), float(hi)


def mcnemar_exact(a, b):
    """Exact two-sided McNemar test of two paired boolean arrays (hits of two methods on the same
    samples) -> p-value: with n01 = #(a and not b), n10 = #(b and not a), n = n01 + n10 discordant
    pairs, p = min(1, 2 * sum_{i <= min(n01, n10)} C(n, i) / 2^n), the binomial(n, 1/2) test;
    1.0 when no pair is discordant."""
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
