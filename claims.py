"""The claims of the paper's Table I text (Sec. IV-B and the table's caption), each called on our runs.

    python claims.py --runs ROOT/runs --out ROOT/results        -> claims.md (reproduce.py writes it too)

Each claim is a difference A - B of two arms in points of offline accuracy with a 95 % interval
(stats.difference_ci), called confirmed or contradicted when the interval lies above or below the line (0, or
-MARGIN for "no worse"), else not resolved; with the seeds per arm that would resolve it (seeds_needed).
docs/evaluation.md gives the test and the call.
"""
import math
import os
from collections import namedtuple

import numpy as np

import stats
import table1
from presets import SPLIT_TITLES
from util import ArgParser, atomic_write_bytes, run_main

# Note: the paper calls its claims from single numbers; the margin of "no more difficult" and the seeds a
# call needs are ours (docs/choices.md).
MARGIN = 2.0          # points: "no more difficult" allows a drop of less than this
MIN_SEEDS = 2         # seeds per independently trained arm before a difference is called
VAL_SPLITS = ('val_train', 'val_seen', 'val_unseen')


# One claim: arm A (textures, variant, split) minus arm B; kind '>' (A better) or '>=' (A no worse by MARGIN).
Claim = namedtuple('Claim', 'text a b kind', defaults=('>',))


def paper_claims():
    """The claims, in the paper's words (abridged), each as differences of our Table 1 cells."""
    full = table1.FULL_METHOD
    out = []
    # "best performance ... Gamma and Full ... together with Grasp:Place"
    for T in table1.TEXTURES:
        for v in table1.VARIANTS:
            if v != full:
                out.append(Claim(f'{T} textures: Gamma + Full + Grasp:Place is best '
                                 f'(against {table1.VARIANTS[v].title})',
                                 (T, full, 'val_unseen'), (T, v, 'val_unseen')))
    # "training on more textures leads to increased performance on all validation sets"
    for s in VAL_SPLITS:
        out.append(Claim('50 textures beat 10 on every validation set', (50, full, s), (10, full, s)))
    # "no drop from the train-textures validation to the unseen textures"
    for s in ('val_seen', 'val_unseen'):
        out.append(Claim('new textures are no harder than held-out grasps (50 textures)', (50, full, s),
                         (50, full, 'val_train'), '>='))
    out.append(Claim('a drop from Train to Val Train (50 textures)', (50, full, 'train'),
                     (50, full, 'val_train')))
    return out


def arm(records, T, variant, split):
    """(values, episodes, seeds) of the learned per-sample values of every seed of (T, variant) on split."""
    recs = sorted((r for r in records if r['textures'] == T and r['variant'] == variant and 'samples' in r),
                  key=lambda r: r['seed'])
    return table1.per_sample(recs, 'learned', split) if recs else None


def seeds_needed(records, claim, gap, se=None, n_now=None):
    """Seeds per arm at which a difference `gap` points from the line would be called: the least n with
    1.96^2 (k sd^2 / n + v) < gap^2, at least MIN_SEEDS and more than n_now. Arms trained apart: k = 2, sd
    the full method's spread over seeds on A's split; one model on two splits: k = 1, sd the spread of its
    per-seed differences. v: what of the variance of se (the measured standard error, points, with n_now
    seeds) the seeds do not explain, the test samples' share. None: unknown; inf: v alone reaches the line."""
    if claim.a[:2] == claim.b[:2]:
        runs = [r for r in records if (r['textures'], r['variant']) == claim.a[:2]]
        vals, k = [100 * (r['acc'][claim.a[2]] - r['acc'][claim.b[2]]) for r in runs], 1
    else:
        vals, k = [100 * r['acc'][claim.a[2]] for r in records
                   if r['textures'] == claim.a[0] and r['variant'] == table1.FULL_METHOD], 2
    sd = float(np.std(vals, ddof=1)) if len(vals) > 1 else None
    if not sd or gap <= 0:
        return None
    seeds_var = k * sd ** 2                           # times 1 / n
    samples_var = max(0.0, se ** 2 - seeds_var / n_now) if se is not None and n_now else 0.0
    room = (gap / 1.96) ** 2 - samples_var
    if room <= 0:
        return math.inf
    return max(MIN_SEEDS, (n_now or 0) + 1, math.ceil(seeds_var / room))


def call(claim, records):
    """{'diff', 'lo', 'hi' (points), 'seeds' (A, B), 'call', 'need'} of one claim, or None without its
    runs."""
    A, B = arm(records, *claim.a), arm(records, *claim.b)
    if A is None or B is None:
        return None
    same_model = claim.a[:2] == claim.b[:2]
    # the same test samples: two variants of one texture count on a column (Val Seen / Unseen for any two)
    same_samples = claim.a[2] == claim.b[2] and (claim.a[0] == claim.b[0]
                                                 or claim.a[2] in ('val_seen', 'val_unseen'))
    d, lo, hi = (100 * x for x in stats.difference_ci(A, B, same_samples, same_model, rng=table1.BOOT_SEED))
    n = (len(np.unique(A[2])), len(np.unique(B[2])))
    line = 0.0 if claim.kind == '>' else -MARGIN
    if not (same_model or min(n) >= MIN_SEEDS):
        verdict = f'not resolved ({min(n)} seed)'
    else:
        verdict = 'confirmed' if lo > line else 'contradicted' if hi < line else 'not resolved'
    need = (seeds_needed(records, claim, abs(d - line), (hi - lo) / (2 * 1.96), min(n))
            if verdict.startswith('not resolved') else None)
    return {'diff': d, 'lo': lo, 'hi': hi, 'seeds': n, 'call': verdict, 'need': need}


def arm_title(a):
    T, v, s = a
    return f'{T} tex {table1.VARIANTS[v].title}, {SPLIT_TITLES[s]}'


def to_markdown(records):
    """claims.md: one row per claim with its difference, interval, seeds and call."""
    lines = ['# The claims of the paper\'s Table I, called on our runs', '',
             f'A - B in points of offline accuracy, 95 % bootstrap interval (episodes and seeds; paired '
             f'where the arms share the test samples or the models). Better: the interval above 0; no '
             f'harder: above -{MARGIN:g}. Arms trained apart are called with >= {MIN_SEEDS} seeds each. '
             f'Seeds to resolve: per arm, from the full method\'s seed spread and the test samples\' '
             f'share of the interval, if the difference stays as measured ("more test samples": that '
             f'share alone reaches the line).', '',
             '| claim | A | B | A - B [95 %] | seeds A / B | call | seeds to resolve |',
             '|---|---|---|---|---|---|---|']
    for c in paper_claims():
        r = call(c, records)
        if r is None:
            continue
        need = ('' if not r['call'].startswith('not resolved')
                else 'more test samples' if r['need'] == math.inf
                else str(r['need'] or 'unknown'))
        lines.append(f'| {c.text} | {arm_title(c.a)} | {arm_title(c.b)} | {r["diff"]:+.1f} [{r["lo"]:+.1f}, '
                     f'{r["hi"]:+.1f}] | {r["seeds"][0]} / {r["seeds"][1]} | {r["call"]} | {need} |')
    return '\n'.join(lines) + '\n'


def build(runs_dir, out_dir):
    """Write OUT/claims.md from the runs' offline_eval.json and per-sample files; returns its text."""
    text = to_markdown(table1.load_evals(runs_dir))
    os.makedirs(out_dir, exist_ok=True)
    atomic_write_bytes(os.path.join(out_dir, 'claims.md'), text.encode())
    return text


def build_parser():
    p = ArgParser(description=__doc__.split('\n')[0])
    p.add_argument('--runs', required=True,
                   help='folder of run folders, each with offline_eval.json (required)')
    p.add_argument('--out', required=True, help='folder to write claims.md into (required)')
    return p


def main(argv=None):
    a = build_parser().parse_args(argv)
    print(build(a.runs, a.out), end='')


if __name__ == '__main__':
    run_main(main)
