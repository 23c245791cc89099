"""claims.py: each claim of the paper's Table I text called on constructed runs of known differences."""
import math

import numpy as np

import claims
import table1

FULL = table1.FULL_METHOD
EPISODES = np.repeat(np.arange(30), 4)          # 30 episodes of 4 samples


def run(T, variant, seed, hit_rate):
    """A run's record: on every split the first `hit_rate` of each episode's samples hit, the rest miss."""
    k = round(4 * hit_rate)
    vals = np.tile(np.r_[np.ones(k), np.zeros(4 - k)], 30)
    return {'textures': T, 'variant': variant, 'seed': seed, 'acc': {s: hit_rate for s in table1.SPLITS},
            'samples': {s: {'episode': EPISODES, 'learned': vals} for s in table1.SPLITS}}


def claim_of(text_start, records):
    c = next(c for c in claims.paper_claims() if c.text.startswith(text_start))
    return claims.call(c, records)


def test_a_difference_is_called_only_with_two_seeds_per_arm_and_no_harder_within_its_margin():
    best = '10 textures: Gamma + Full + Grasp:Place is best (against Gamma)'
    recs = [run(10, FULL, 0, 1.0), run(10, FULL, 1, 0.75), run(10, 'gamma', 0, 0.25)]
    r = claim_of(best, recs)
    assert r['call'] == 'not resolved (1 seed)' and r['seeds'] == (2, 1)
    assert r['diff'] == 87.5 - 25.0 and r['lo'] > 0
    recs.append(run(10, 'gamma', 1, 0.25))
    assert claim_of(best, recs)['call'] == 'confirmed'
    flipped = [run(10, v, s, 0.25 if v == FULL else 1.0) for v in (FULL, 'gamma') for s in (0, 1)]
    assert claim_of(best, flipped)['call'] == 'contradicted'
    r = claim_of('new textures are no harder', [run(50, FULL, s, 0.75) for s in (0, 1)])   # no drop at all
    assert r['call'] == 'confirmed' and r['diff'] == 0.0


def test_claims_md_has_a_row_per_claim(tmp_path):
    recs = [run(T, v, s, 0.5 + 0.25 * (v == FULL)) for T in table1.TEXTURES for v in table1.VARIANTS
            for s in ((0, 1) if v == FULL else (0,))]
    text = claims.to_markdown(recs)
    rows = [l for l in text.splitlines() if l.startswith('| ') and not l.startswith(('| claim', '|---'))]
    assert len(rows) == len(claims.paper_claims()) == 16
    assert rows[0].split(' | ')[3] == '+25.0 [+25.0, +25.0]' and 'not resolved (1 seed)' in rows[0]


def test_seeds_needed_counts_the_test_samples_share_that_seeds_do_not_shrink():
    """2 (1.96 sd / gap)^2 from the seeds alone; more with the samples' share; inf where it fills the gap."""
    recs = [run(10, FULL, 0, 0.75), run(10, FULL, 1, 0.5), run(10, 'gamma', 0, 0.6), run(10, 'gamma', 1, 0.6)]
    for r in recs:
        r['acc']['val_unseen'] = {0: 0.7, 1: 0.6}.get(r['seed']) if r['variant'] == FULL else 0.625
    c = next(c for c in claims.paper_claims() if c.text.endswith('(against Gamma)') and c.a[0] == 10)
    seeds_var = 2 * np.std([70, 60], ddof=1) ** 2
    assert claims.seeds_needed(recs, c, 2.5) == int(np.ceil(seeds_var / (2.5 / 1.96) ** 2))
    se = np.sqrt(seeds_var / 2 + 1.0)                               # 1 point^2 of the samples' share, 2 seeds
    more = claims.seeds_needed(recs, c, 2.5, se, 2)
    assert more == int(np.ceil(seeds_var / ((2.5 / 1.96) ** 2 - 1.0))) > claims.seeds_needed(recs, c, 2.5)
    assert claims.seeds_needed(recs, c, 2.5, np.sqrt(seeds_var / 2 + 2.0), 2) == math.inf   # 1.96^2 2 > 2.5^2
    assert claims.seeds_needed(recs, c, 50.0, se, 3) == 4        # never fewer than the seeds that failed
