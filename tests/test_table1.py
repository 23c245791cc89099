"""table1.py: the table builder on fixed inputs gives the expected markdown, intervals, margins and figure."""
import os

import numpy as np
import pytest

import dataset
import offline_eval as E
import stats
import table1 as T
from conftest import assert_figure
from util import write_json


def rec(textures, variant, seed, acc, chance, floors=None):
    r = {'textures': textures, 'variant': variant, 'seed': seed, 'acc': dict(zip(T.SPLITS, acc)),
         'chance': dict(zip(T.SPLITS, chance))}
    if floors:
        r['floors'] = {s: {k: (v[i] if not isinstance(v, dict) else {p: q[i] for p, q in v.items()})
                           for k, v in floors.items()} for i, s in enumerate(T.SPLITS)}
    return r


# Floors of the 10-texture runs: the colour match's '1x1' patch is best on Val Train (0.45 > 0.40)
# although '4x4' is better on every other column, so the table must use '1x1' (as EXPECTED_MD does).
FLOORS10 = {'random_object': (0.40, 0.41, 0.42, 0.43),
            'colour': {'1x1': (0.30, 0.45, 0.30, 0.30), '4x4': (0.50, 0.40, 0.50, 0.50)}}


RECORDS = [
    rec(10, 'full_gamma_gp', 0, (0.80, 0.50, 0.55, 0.60), (0.05, 0.06, 0.07, 0.08),
        {**FLOORS10, 'untrained': (0.10, 0.11, 0.12, 0.13)}),
    rec(10, 'full_gamma_gp', 1, (0.90, 0.60, 0.65, 0.50), (0.05, 0.06, 0.07, 0.08),
        {**FLOORS10, 'untrained': (0.20, 0.21, 0.22, 0.23)}),
    rec(10, 'full_gamma_gp', 2, (0.00, 0.00, 0.00, 0.00), (0.05, 0.06, 0.07, 0.08)),   # dropped by seeds=2
    rec(10, 'full_gp', 0, (0.30, 0.31, 0.32, 0.33), (0.05, 0.06, 0.07, 0.08), FLOORS10),
    rec(50, 'gamma', 0, (0.25, 0.24, 0.23, 0.22), (0.04, 0.05, 0.06, 0.07)),
]

EXPECTED_MD = """# Table I, reproduced

Offline accuracy (Sec. IV-A), % (mean of grasp and place): ours as mean ± std over seeds, (the paper's Table \
I number).

| Textures | Gamma | Full | Grasp:Place | Seeds | Train | Val Train | Val Seen | Val Unseen |
|---|---|---|---|---|---|---|---|---|
| 10 | ✓ |  |  | 0 | — (23) | — (22) | — (20) | — (21) |
| 10 | ✓ |  | ✓ | 0 | — (20) | — (19) | — (19) | — (18) |
| 10 |  | ✓ |  | 0 | — (51) | — (29) | — (31) | — (31) |
| 10 | ✓ | ✓ |  | 0 | — (82) | — (31) | — (32) | — (34) |
| 10 |  | ✓ | ✓ | 1 | 30.0 (23) | 31.0 (26) | 32.0 (30) | 33.0 (29) |
| 10 | ✓ | ✓ | ✓ | 2 | 85.0 ± 7.1 (88) | 55.0 ± 7.1 (54) | 60.0 ± 7.1 (59) | 55.0 ± 7.1 (60) |
| 50 | ✓ |  |  | 1 | 25.0 (23) | 24.0 (24) | 23.0 (25) | 22.0 (24) |
| 50 | ✓ |  | ✓ | 0 | — (25) | — (27) | — (27) | — (27) |
| 50 |  | ✓ |  | 0 | — (70) | — (60) | — (59) | — (59) |
| 50 | ✓ | ✓ |  | 0 | — (26) | — (34) | — (31) | — (32) |
| 50 |  | ✓ | ✓ | 0 | — (45) | — (29) | — (29) | — (28) |
| 50 | ✓ | ✓ | ✓ | 0 | — (83) | — (69) | — (70) | — (71) |
| 10 | random cell | | | | 5.0 | 6.0 | 7.0 | 8.0 |
| 10 | random object | | | | 40.0 | 41.0 | 42.0 | 43.0 |
| 10 | colour match (1x1 px) | | | | 30.0 | 45.0 | 30.0 | 30.0 |
| 10 | untrained encoders (2 seeds) | | | | 15.0 ± 7.1 | 16.0 ± 7.1 | 17.0 ± 7.1 | 18.0 ± 7.1 |
| 50 | random cell | | | | 4.0 | 5.0 | 6.0 | 7.0 |
| 10 | Full + Gamma + G:P minus colour match | | | | +55.0 | +10.0 | +30.0 | +25.0 |

Floors, training-free and on the same samples with the same metric: random cell (the expected accuracy of a \
uniformly random cell, from the masks); random object (a uniformly random object of the image, then a random \
cell of it, in expectation); colour match (the cell of nearest mean RGB to the wrist pixel's, patch sizes \
wrist x bin chosen on Val Train); untrained encoders (the full method's architecture at its initial weights, \
same seeds).

Checks:
- 10 textures: Full + Gamma + G:P on Val Unseen 55.0 ± 7.1; minus each variant lacking one part (points): \
Full + Gamma not run, Full + G:P +22.0, Gamma + G:P not run; Val Unseen minus Val Seen: -5.0 points.
- 10 textures: Full + Gamma + G:P minus colour match (points): Train +55.0, Val Train +10.0, Val Seen +30.0, \
Val Unseen +25.0.
"""


def test_markdown_the_seeds_filter_the_variants_and_the_colour_patch():
    assert T.to_markdown(*T.aggregate(RECORDS, seeds=2)) == EXPECTED_MD      # PAPER's numbers in it too
    rows, _ = T.aggregate(RECORDS)                         # seeds=None: all three seeds of the full method
    full = next(r for r in rows if r['textures'] == 10 and r['variant'] == 'full_gamma_gp')
    assert full['n'] == 3 and full['mean']['train'] == pytest.approx(1.7 / 3)
    assert all(v.name == n and T.variant_of(v.negatives, v.grasp_place) == n for n, v in T.VARIANTS.items())
    assert (T.VARIANTS['full_gamma'].negatives, T.VARIANTS['full_gp'].marks) == ('both', (False, True, True))
    flipped = [dict(r, floors={s: dict(f, colour={'1x1': f['colour']['4x4'], '4x4': f['colour']['1x1']})
                               for s, f in r['floors'].items()}) if 'floors' in r else r for r in RECORDS]
    assert T.colour_patch(flipped) == '4x4'                      # the patch best on Val Train, not the first
    assert T.colour_patch([r for r in RECORDS if 'floors' not in r]) is None


def write_run(folder, seed, learned, floor_hits):
    """A 50-texture full-method run as offline_eval.py writes it, from hits on 4 episodes of 2 samples."""
    e = {'run': {'textures': 50, 'negatives': 'both', 'grasp_place': True, 'seed': seed},
         'splits': {}, 'per_sample': E.PER_SAMPLE_NAME}
    arrays = {}
    for k, s in enumerate(T.SPLITS):
        g, p = (np.array(x, bool) for x in learned[s])
        chance = (np.full(8, 0.1), np.full(8, 0.1))
        e['splits'][s] = {'n': 8, 'grasp': g.mean(), 'place': p.mean(), 'mean': (g.mean() + p.mean()) / 2,
                          'chance': {'mean': 0.1}, 'floors': E.floors(None, None, floor_hits[s])}
        arrays.update(E.per_sample_arrays(s, 100 * k + np.repeat(np.arange(4), 2),
                                          {'learned': (g, p), 'random_cell': chance, **floor_hits[s]}))
    folder.mkdir(parents=True)
    write_json(str(folder / 'offline_eval.json'), e)
    dataset.write_npz(str(folder / E.PER_SAMPLE_NAME), arrays)


def test_intervals_over_episodes_and_seeds(tmp_path):
    """Alike episodes: zero-width intervals; the strongest floor is Val Train's best, its margin paired."""
    half = ([1, 0] * 4, [1, 0] * 4)                         # per sample 1, 0: every episode 0.5
    seen = {0: ([1, 1, 0, 0, 1, 1, 1, 1],) * 2, 1: ([1, 1, 1, 1, 0, 0, 1, 1],) * 2}
    zero = ([0] * 8, [0] * 8)
    quarter = ([1, 0] * 4, [0] * 8)                         # per sample .5, 0: every episode 0.25
    # chromaticity is the strongest on Val Train although the histogram is better on every reported column
    floors = {s: {'random_object': (np.full(8, 0.2), np.full(8, 0.2)), 'colour': {'1x1': zero, '4x4': zero},
                  'chroma': {'1x1': quarter},
                  'histogram': {'rgb:8x8': zero if s == 'val_train' else half}} for s in T.SPLITS}
    runs, res = tmp_path / 'runs', tmp_path / 'results'
    for seed in (0, 1):
        write_run(runs / f's{seed}', seed, {**{s: half for s in T.SPLITS}, 'val_seen': seen[seed]}, floors)
    rows, fl = T.build(str(runs), str(res))
    full = next(r for r in rows if r['textures'] == 50 and r['variant'] == T.FULL_METHOD)
    assert full['n'] == 2 and full['ci']['val_unseen'] == (0.5, 0.5)
    # Val Seen: the two-level bootstrap over the 4 shared episodes and the 2 seeds, as stats computes it
    vals = np.concatenate([np.array(seen[k][0], float) for k in (0, 1)])
    want = stats.bootstrap_ci(vals, np.tile(100 * 2 + np.repeat(np.arange(4), 2), 2), np.repeat([0, 1], 8),
                              rng=T.BOOT_SEED)
    assert full['mean']['val_seen'] == pytest.approx(want[0]) and full['ci']['val_seen'] == want[1:]
    assert want[1] < want[0] < want[2] == 1.0
    assert T.strongest_floor(T.load_evals(str(runs))) == ('chroma', '1x1')
    st = fl[50]['strongest']
    assert st['title'] == 'strongest floor: chromaticity match (1x1 px)'
    assert st['ci']['val_unseen'] == st['margin_ci']['val_unseen'] == (0.25, 0.25)
    assert sorted(os.listdir(res)) == ['table1.md', 'table1.png']
    assert_figure(res / 'table1.png')
    md = (res / 'table1.md').read_text()
    assert '| 50 | ✓ | ✓ | ✓ | 2 | 50.0 [50.0, 50.0] (83) | 50.0 [50.0, 50.0] (69) |' in md
    assert '| 50 | strongest floor: chromaticity match (1x1 px) | | | | 25.0 [25.0, 25.0] |' in md
    assert ('| 50 | Full + Gamma + G:P minus the strongest floor | | | | +25.0 [+25.0, +25.0] | '
            '+25.0 [+25.0, +25.0] | ') in md
    assert '| 50 | Full + Gamma + G:P minus colour match | | | | +50.0 [+50.0, +50.0] |' in md
    (runs / 's1' / 'offline_eval_samples.npz').write_bytes(b'PK\x03\x04 torn')      # refused by name
    with pytest.raises(T.InputError, match='^[^ ]*offline_eval_samples.npz: not an offline_eval.py '
                                           'per-sample file .* Rerun offline_eval.py --run'):
        T.load_evals(str(runs))
