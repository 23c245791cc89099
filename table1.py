"""Table I of the paper from the offline evaluations of its runs: the 12 rows, one run per seed
(`make reproduce` trains 16: every row once, the full method over 3 seeds).

    python table1.py --runs runs/quick/runs --out runs/quick/results [--seeds N]

Reads every RUNS/*/offline_eval.json (written by offline_eval.py), groups the runs by (training textures,
variant), and writes OUT/table1.md (ours as mean [95 % interval] where the runs saved their per-sample hits,
else mean ± std over seeds; the paper's number beside it in parentheses) and the bar chart OUT/table1.png. \
Variants (Sec. II-B, IV-A):
    Gamma        negatives at Gamma-distributed distances
    Full         every other cell of the map as a negative
    Grasp:Place  the g<->p and p<->g contrastive terms on top of the two wrist terms
"""
import argparse
import glob
import os
import sys
from dataclasses import dataclass

import numpy as np

import stats
from dataset import read_npz
from presets import SPLIT_TITLES, SPLITS          # the columns of Table I
from util import (ArgParser, InputError, atomic_write_bytes, best_key, positive_int, pyplot, read_json,
                  run_main, save_figure)

TEXTURES = (10, 50)


@dataclass(frozen=True)
class Variant:
    """A row of Table I: its negatives (Sec. II-B: Gamma, Full Image, or both: train.py --negatives) and
    whether it has the Grasp:Place terms (Sec. IV-A)."""
    name: str
    title: str
    gamma: bool
    full: bool
    grasp_place: bool
    marks = property(lambda v: (v.gamma, v.full, v.grasp_place))       # Table I's check-mark columns
    negatives = property(lambda v: 'both' if v.gamma and v.full else 'gamma' if v.gamma else 'full')


# The six variants in the order of Table I's 10-texture block.
VARIANTS = {v.name: v for v in (
    Variant('gamma', 'Gamma', True, False, False),
    Variant('gamma_gp', 'Gamma + G:P', True, False, True),
    Variant('full', 'Full', False, True, False),
    Variant('full_gamma', 'Full + Gamma', True, True, False),
    Variant('full_gp', 'Full + G:P', False, True, True),
    Variant('full_gamma_gp', 'Full + Gamma + G:P', True, True, True))}
FULL_METHOD = 'full_gamma_gp'
# Table I of the paper, % accuracy (Train, Val Train, Val Seen, Val Unseen), keyed by the check marks (the
# paper lists the 50-texture block's Full + G:P and Full + Gamma rows in the other order than the 10-texture
# block's; we key by columns, not by row position).
PAPER = {
    (10, 'gamma'): (23, 22, 20, 21), (10, 'gamma_gp'): (20, 19, 19, 18),
    (10, 'full'): (51, 29, 31, 31), (10, 'full_gamma'): (82, 31, 32, 34),
    (10, 'full_gp'): (23, 26, 30, 29), (10, 'full_gamma_gp'): (88, 54, 59, 60),
    (50, 'gamma'): (23, 24, 25, 24), (50, 'gamma_gp'): (25, 27, 27, 27),
    (50, 'full'): (70, 60, 59, 59), (50, 'full_gamma'): (26, 34, 31, 32),
    (50, 'full_gp'): (45, 29, 29, 28), (50, 'full_gamma_gp'): (83, 69, 70, 71),
}
# The floors with candidates (offline_eval.CANDIDATE_FLOORS), each candidate chosen on Val Train.
CANDIDATE_FLOORS = {'colour': 'colour match', 'chroma': 'chromaticity match',
                    'greyworld': 'grey-world colour match',
                    'greyworld_chroma': 'grey-world chromaticity match',
                    'histogram': 'colour histogram match'}
FLOORS = {'random_cell': 'random cell', 'random_object': 'random object', 'colour': 'colour match',
          'strongest': 'strongest floor', 'untrained': 'untrained encoders'}
MARGINS = {'colour': 'colour match', 'strongest': 'the strongest floor'}
BOOT_SEED = 0      # the bootstrap's generator seed: the same runs give the same intervals


def variant_of(negatives, grasp_place):
    """The variant name of a run from its train.py --negatives and Grasp:Place."""
    return next(v.name for v in VARIANTS.values()
                if (v.negatives, v.grasp_place) == (negatives, bool(grasp_place)))


def run_name(textures, variant, seed):
    """The run folder name reproduce.py uses."""
    return f'tex{textures}_{variant}_s{seed}'


# ----------------------------------------------------------------------------- reading the evaluations

def load_evals(runs_dir):
    """Every RUNS/*/offline_eval.json as records {textures, variant, seed, acc {split: mean}, chance {split:
    mean}, floors {split: {random_object, untrained, <candidate floor> {candidate: mean}}}, samples}."""
    if not os.path.isdir(runs_dir):
        raise InputError(f'{runs_dir}: no such folder. '
                         f'Pass the folder of run folders (reproduce.py: ROOT/runs).')
    recs, folders = [], {}           # folders: (textures, variant, seed) -> the run folder that has it
    for path in sorted(glob.glob(os.path.join(runs_dir, '*', 'offline_eval.json'))):
        try:
            e = read_json(path)
            r = e['run']
            rec = {'textures': r['textures'], 'variant': variant_of(r['negatives'], r['grasp_place']),
                   'seed': r['seed'], 'acc': {s: e['splits'][s]['mean'] for s in SPLITS},
                   'chance': {s: e['splits'][s]['chance']['mean'] for s in SPLITS}}
            if all('floors' in e['splits'][s] for s in SPLITS):
                rec['floors'] = {}
                for s in SPLITS:
                    f = e['splits'][s]['floors']
                    rec['floors'][s] = {k: f[k]['mean'] for k in ('random_object', 'untrained') if k in f}
                    rec['floors'][s].update({k: {c: v['mean'] for c, v in f[k].items()}
                                             for k in CANDIDATE_FLOORS if k in f})
        except (ValueError, KeyError, TypeError, StopIteration) as err:     # JSONDecodeError is a ValueError
            raise InputError(f'{path}: not an offline_eval.py result ({type(err).__name__}: {err}). Rerun '
                             f'offline_eval.py --run {os.path.dirname(path)}.') from None
        if isinstance(e.get('per_sample'), str):
            rec['samples'] = read_per_sample(os.path.join(os.path.dirname(path), e['per_sample']))
        check_finished(path, r)
        key = (rec['textures'], rec['variant'], rec['seed'])
        if key in folders:          # e.g. a copied run folder: one run would count as two seeds of its row
            raise InputError(f'{folders[key]} and {os.path.dirname(path)}: both hold an evaluation of the '
                             f'run of {key[0]} textures, {key[1]}, seed {key[2]}, which would count twice in '
                             f'its row. Move one of the two folders out of {runs_dir}.')
        folders[key] = os.path.dirname(path)
        recs.append(rec)
    if not recs:
        raise InputError(f'{runs_dir}: no run folder holds an offline_eval.json. Run offline_eval.py --run '
                         f'on each run first.')
    return recs


def check_finished(path, run):
    """Refuse an evaluation (at `path`, its 'run' record) of an unfinished run, or of another checkpoint than
    the run folder's ckpt.pt (its SHA-256, recorded by offline_eval.py): a row would mix steps or models."""
    step, steps = run.get('step'), run.get('steps')
    if step is not None and steps is not None and step < steps:
        raise InputError(f'{path}: scored at step {step} of a {steps}-step run. Finish the run '
                         f'(train.py --resume) and rerun offline_eval.py --run {os.path.dirname(path)}.')
    ckpt = os.path.join(os.path.dirname(path), 'ckpt.pt')
    again = f'Rerun offline_eval.py --run {os.path.dirname(path)}.'
    if not os.path.exists(ckpt):            # evaluations shared without their checkpoints
        return
    import train                            # here: table1.py stays importable without torch
    now = int(train.read_checkpoint(ckpt, keys=('step',), mmap=True)['step'])   # mmap: reads only 'step'
    if step is not None and now != step:
        raise InputError(f'{path}: scored at step {step}, but {ckpt} is at step {now}. {again}')
    if run.get('checkpoint_sha256') is None:
        raise InputError(f'{path}: does not say which checkpoint it scored (no checkpoint_sha256). {again}')
    if run['checkpoint_sha256'] != train.checkpoint_digest(ckpt):
        raise InputError(f'{path}: scored another checkpoint than {ckpt} (their SHA-256 differ: the file was '
                         f'replaced after the evaluation). {again}')


def read_per_sample(path):
    """offline_eval.py's per-sample file (offline_eval.per_sample_arrays) as {split: {'episode': (N,),
    method or 'method/candidate': (N,) the mean of its grasp and place hit per sample}}."""
    try:
        arrays = read_npz(path)
        out = {}
        for key, v in arrays.items():
            split, rest = key.split('/', 1)
            if rest == 'episode':
                out.setdefault(split, {})['episode'] = v
            elif rest.endswith('/grasp'):
                m = rest[:-len('/grasp')]
                out.setdefault(split, {})[m] = (v.astype(np.float64) + arrays[f'{split}/{m}/place']) / 2
    except (InputError, ValueError, KeyError) as err:
        raise InputError(f'{path}: not an offline_eval.py per-sample file ({type(err).__name__}: {err}). '
                         f'Rerun offline_eval.py --run {os.path.dirname(path)}.') from None
    return out


# ----------------------------------------------------------------------------- the floors' choices

def val_train_choice(runs):
    """A candidate floor's candidate (e.g. the colour match's patch sizes '<pw>x<pb>') from each run's Val
    Train accuracies [{candidate: acc}], acc a fraction or offline_eval's {grasp, place, mean}: the best mean
    over the runs, a tie to the largest (util.best_key). offline_eval and kitting choose by it too."""
    mean = lambda acc: acc['mean'] if isinstance(acc, dict) else acc
    return best_key({k: np.mean([mean(r[k]) for r in runs]) for k in runs[0]})


def floor_choice(records, floor='colour'):
    """A candidate floor's candidate, by val_train_choice over the records that have it (Val Train only: the
    reported columns never choose it); None if none."""
    fl = [r['floors']['val_train'][floor] for r in records
          if floor in r.get('floors', {}).get('val_train', {})]
    return val_train_choice(fl) if fl else None


def colour_patch(records):
    """The colour match's patch sizes, chosen on Val Train (floor_choice)."""
    return floor_choice(records, 'colour')


def strongest_floor(records):
    """(floor, candidate) of the strongest candidate floor: each floor at its candidate chosen on Val Train,
    then the floor of the best mean Val Train accuracy; None unless two or more were measured."""
    # Note: the strongest floor is chosen on Val Train, like each floor's patch: chosen on a reported
    # column it would be the best of many on the samples it is scored on, biased upwards.
    chosen = {k: c for k in CANDIDATE_FLOORS if (c := floor_choice(records, k)) is not None}
    if len(chosen) < 2:
        return None
    val_train = lambda k: np.mean([r['floors']['val_train'][k][chosen[k]] for r in records
                                   if k in r.get('floors', {}).get('val_train', {})])
    k = max(chosen, key=lambda k: (val_train(k), k))
    return k, chosen[k]


# ----------------------------------------------------------------------------- aggregation

def per_sample(recs, method, split):
    """Per-sample values, episodes and seeds of `method` on `split`, concatenated over recs (the arrays
    stats.bootstrap_ci and stats.difference_ci take)."""
    got = [r['samples'][split] for r in recs]
    return (np.concatenate([g[method] for g in got]), np.concatenate([g['episode'] for g in got]),
            np.concatenate([np.full(len(g[method]), r['seed']) for r, g in zip(recs, got)]))


def interval(recs, method, split):
    """(lo, hi) 95 % bootstrap interval of `method`'s mean over recs (episodes and seeds resampled), or None
    unless every record saved its per-sample values."""
    if not recs or not all(method in r.get('samples', {}).get(split, {}) for r in recs):
        return None
    return stats.bootstrap_ci(*per_sample(recs, method, split), rng=BOOT_SEED)[1:]


def margin_interval(recs, method, split):
    """(lo, hi) 95 % interval of the full method's records minus `method` (a floor of the same samples), a
    paired bootstrap of the per-sample differences, or None unless every record saved its hits on the same
    episodes and one of them the floor's (which depends on the samples alone)."""
    got = [r.get('samples', {}).get(split, {}) for r in recs]
    floor = next((g for g in got if method in g), None)
    if not recs or floor is None or not all('learned' in g and np.array_equal(g['episode'], floor['episode'])
                                            for g in got):
        return None
    a, eps, seeds = per_sample(recs, 'learned', split)
    return stats.bootstrap_ci(a - np.tile(floor[method], len(recs)), eps, seeds, rng=BOOT_SEED)[1:]


def _stats(accs):
    """{'mean', 'std'} per split of a list of {split: acc} (None where undefined)."""
    vals = {s: np.array([a[s] for a in accs]) for s in SPLITS}
    return {'mean': {s: float(vals[s].mean()) if len(accs) else None for s in SPLITS},
            'std': {s: float(vals[s].std(ddof=1)) if len(accs) > 1 else None for s in SPLITS}}


def aggregate(records, seeds=None):
    """The 12 rows of Table I {textures, variant, n, mean, std, ci, paper} (fractions; std None for n < 2),
    and the floors that were measured, {textures: {floor of FLOORS: {n, mean, std, ci, title, method}}} (std
    None unless the floor differs per run: the untrained encoders, one per seed; the colour match and the
    strongest floor also with 'margin_ci', the full method's margin). seeds: only seeds < N (None: all)."""
    recs = [r for r in records if seeds is None or r['seed'] < seeds]
    rows = []
    for T in TEXTURES:
        for v in VARIANTS:
            rs = [r for r in recs if r['textures'] == T and r['variant'] == v]
            rows.append({'textures': T, 'variant': v, 'n': len(rs), **_stats([r['acc'] for r in rs]),
                         'ci': {s: interval(rs, 'learned', s) for s in SPLITS},
                         'paper': dict(zip(SPLITS, PAPER[(T, v)]))})
    floors, patch, strongest = {}, colour_patch(recs), strongest_floor(recs)
    has = lambda r, k: k in r.get('floors', {}).get('train', {})
    for T in TEXTURES:
        rs = [r for r in recs if r['textures'] == T]
        rf = [r for r in rs if has(r, 'colour')]
        full = [r for r in rs if r['variant'] == FULL_METHOD]
        per_run = {'random_cell': (rs, 'random_cell', lambda r, s: r['chance'][s]),   # runs, method, value
                   'random_object': (rf, 'random_object', lambda r, s: r['floors'][s]['random_object']),
                   'colour': (rf, f'colour/{patch}', lambda r, s: r['floors'][s]['colour'][patch]),
                   'untrained': ([r for r in full if has(r, 'untrained')], 'untrained',
                                 lambda r, s: r['floors'][s]['untrained'])}
        if strongest:
            fk, c = strongest
            per_run['strongest'] = ([r for r in rf if has(r, fk)], f'{fk}/{c}',
                                    lambda r, s: r['floors'][s][fk][c])
        titles = {'colour': f'colour match ({patch} px)',
                  'strongest': strongest and f'strongest floor: {CANDIDATE_FLOORS[strongest[0]]} '
                                             f'({strongest[1]} px)'}
        for k, (runs, method, value) in per_run.items():
            if not runs:
                continue
            st = _stats([{s: value(r, s) for s in SPLITS} for r in runs])
            if k == 'untrained':
                titles[k] = f'untrained encoders ({len(runs)} seed{"s" if len(runs) > 1 else ""})'
            # the floors other than the untrained encoders depend on the samples alone: one run's
            few = runs if k == 'untrained' else runs[:1]
            f = floors.setdefault(T, {})[k] = {
                'n': len(runs), 'mean': st['mean'], 'title': titles.get(k, FLOORS[k]), 'method': method,
                'ci': {s: interval(few, method, s) for s in SPLITS},
                'std': st['std'] if k == 'untrained' else dict.fromkeys(SPLITS)}
            if k in MARGINS:
                f['margin_ci'] = {s: margin_interval(full, method, s) for s in SPLITS}
    return rows, floors


def margins(rows, floors, floor='colour'):
    """{textures: {split: full method minus the floor}} (fractions; floor 'colour' or 'strongest') where both
    were measured."""
    by = {(r['textures'], r['variant']): r for r in rows}
    return {T: {s: by[(T, FULL_METHOD)]['mean'][s] - f[floor]['mean'][s] for s in SPLITS}
            for T, f in floors.items() if floor in f and by[(T, FULL_METHOD)]['n']}


def fmt(mean, std, ci=None, sign=''):
    """'58.5 [55.1, 61.8]' in % with a 95 % interval ci (lo, hi), else '58.5 ± 1.2', '58.5' with one seed,
    '—' when not run; sign '+': signed."""
    if mean is None:
        return '—'
    if ci is not None:
        return f'{100 * mean:{sign}.1f} [{100 * ci[0]:{sign}.1f}, {100 * ci[1]:{sign}.1f}]'
    return f'{100 * mean:{sign}.1f}' + (f' ± {100 * std:.1f}' if std is not None else '')


def checks(rows, floors=None):
    """The paper's claims measured on our rows (Val Unseen): the full method against every variant that
    lacks one of its parts, Val Unseen against Val Seen, and the full method against the colour match
    on every column. Lines of text."""
    by = {(r['textures'], r['variant']): r for r in rows}
    marg = margins(rows, floors or {})
    out = []
    for T in TEXTURES:
        best = by[(T, FULL_METHOD)]
        if best['n'] == 0:
            continue
        m = best['mean']['val_unseen']
        parts = []
        for v in ('full_gamma', 'full_gp', 'gamma_gp'):     # lacking G:P, Gamma, Full
            o = by[(T, v)]
            parts.append(f'{VARIANTS[v].title} '
                         + (f'{100 * (m - o["mean"]["val_unseen"]):+.1f}' if o['n'] else 'not run'))
        gap = 100 * (m - best['mean']['val_seen'])
        out.append(f'- {T} textures: Full + Gamma + G:P on Val Unseen '
                   f'{fmt(m, best["std"]["val_unseen"], best["ci"]["val_unseen"])}; '
                   f'minus each variant lacking one part (points): {", ".join(parts)}; '
                   f'Val Unseen minus Val Seen: {gap:+.1f} points.')
        if T in marg:
            out.append(f'- {T} textures: Full + Gamma + G:P minus colour match (points): '
                       + ', '.join(f'{SPLIT_TITLES[s]} {100 * marg[T][s]:+.1f}' for s in SPLITS) + '.')
    return out



# ----------------------------------------------------------------------------- writers

def to_markdown(rows, floors, title='Table I, reproduced'):
    """A markdown table: one row per (textures, variant), cells 'ours (paper)' in % accuracy, then the
    floors of each texture count and the full method's margin over the colour match."""
    head = ['Textures', 'Gamma', 'Full', 'Grasp:Place', 'Seeds'] + [SPLIT_TITLES[s] for s in SPLITS]
    with_ci = any(r['ci'][s] for r in rows for s in SPLITS)
    ours = ('ours as mean [95 % interval: a bootstrap over episodes and seeds] (mean ± std over seeds for '
            'runs without per-sample results)' if with_ci else 'ours as mean ± std over seeds')
    lines = [f'# {title}', '',
             f'Offline accuracy (Sec. IV-A), % (mean of grasp and place): {ours}, '
             "(the paper's Table I number).", '',
             '| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for r in rows:
        marks = ['✓' if m else '' for m in VARIANTS[r['variant']].marks]
        cells = [str(r['textures'])] + marks + [str(r['n'])]
        cells += [f'{fmt(r["mean"][s], r["std"][s], r["ci"][s])} ({r["paper"][s]})' for s in SPLITS]
        lines.append('| ' + ' | '.join(cells) + ' |')
    for T, f in ((T, f[k]) for T, f in floors.items() for k in FLOORS if k in f):
        lines.append(f'| {T} | {f["title"]} | | | | '
                     + ' | '.join(fmt(f['mean'][s], f['std'][s], f['ci'][s]) for s in SPLITS) + ' |')
    for key, what in MARGINS.items():
        for T, d in margins(rows, floors, key).items():
            ci = floors[T][key]['margin_ci']
            lines.append(f'| {T} | Full + Gamma + G:P minus {what} | | | | '
                         + ' | '.join(fmt(d[s], None, ci.get(s), '+') for s in SPLITS) + ' |')
    lines += ['', 'Floors, training-free and on the same samples with the same metric: random cell (the '
              'expected accuracy of a uniformly random cell, from the masks); random object (a uniformly '
              'random object of the image, then a random cell of it, in expectation); colour match (the cell '
              'of nearest mean RGB to the wrist pixel\'s, patch sizes wrist x bin chosen on Val Train); '
              'untrained encoders (the full method\'s architecture at its initial weights, same seeds).']
    if any('strongest' in f for f in floors.values()):
        lines[-1] += (' The strongest floor: the best on Val Train of the colour match, its '
                      'illumination-normalised forms (chromaticity, grey-world, both) and the '
                      'colour-histogram match, each at its patch chosen on Val Train; the margins\' '
                      'intervals are paired bootstraps over the same episodes.')
    ck = checks(rows, floors)
    if ck:
        lines += ['', 'Checks:'] + ck
    return '\n'.join(lines) + '\n'


# Line styles of the floors: each clearly apart at lw 1.2 (dots, dash-dot, dashes, solid, long dash + two
# dots).
FLOOR_STYLES = {'random_cell': (0, (1, 1.5)), 'random_object': '-.', 'colour': '--', 'strongest': '-',
                'untrained': (0, (6, 1.5, 1, 1.5, 1, 1.5))}


def plot(rows, floors, path, title='Table I'):
    """Bar chart: one panel per texture count, a group of four bars (splits) per variant, error bars for
    the seed spread, the paper's numbers as black ticks and each floor as a line across its split's bars."""
    from matplotlib.lines import Line2D
    plt = pyplot()
    fig, axes = plt.subplots(1, len(TEXTURES), figsize=(13, 5.0), sharey=True)
    colours = ['#4c72b0', '#55a868', '#dd8452', '#c44e52']
    width = 0.2
    for ax, T in zip(axes, TEXTURES):
        rs = [r for r in rows if r['textures'] == T]
        x = np.arange(len(rs))
        for j, s in enumerate(SPLITS):
            xs = x + (j - 1.5) * width
            m = [100 * (r['mean'][s] or 0) for r in rs]
            # the 95 % interval where the runs saved per-sample hits, else the seed spread (none for 1 seed)
            e = np.array([[100 * abs(r['mean'][s] - b) for b in r['ci'][s]] if r['ci'][s] else
                          [100 * r['std'][s]] * 2 if r['std'][s] is not None else [np.nan] * 2 for r in rs]).T
            ax.bar(xs, m, width, yerr=e, capsize=2, color=colours[j], label=SPLIT_TITLES[s])
            ax.plot(xs, [r['paper'][s] for r in rs], '_', color='k', ms=9, mew=2,
                    label='paper' if j == 0 else None)
            for k, ls in FLOOR_STYLES.items():
                if k in floors.get(T, {}):
                    v = floors[T][k]['mean'][s]
                    ax.hlines(100 * v, xs[0] - width / 2, xs[-1] + width / 2, colors=colours[j],
                              linestyles=ls, lw=1.2)
        ax.set_xticks(x, [VARIANTS[r['variant']].title for r in rs], rotation=25, ha='right', fontsize=8)
        ax.set_title(f'{T} training textures', fontsize=10)
        ax.set_ylim(0, 100)
        ax.grid(axis='y', alpha=0.3)
    axes[0].set_ylabel('offline accuracy, %')
    spread = '95 % intervals' if any(r['ci'][s] for r in rows for s in SPLITS) else '± std over seeds'
    fig.suptitle(f'{title}: ours (bars, {spread}), the paper (black ticks), training-free floors (lines, '
                 f'in the colour of their split)', fontsize=10)
    # one legend under the panels, clear of the bars: the splits, the paper's ticks, the floors' styles
    handles, _ = axes[0].get_legend_handles_labels()
    handles += [Line2D([], [], color='grey', ls=ls, lw=1.2, label=FLOORS[k])
                for k, ls in FLOOR_STYLES.items()]
    fig.legend(handles=handles, loc='lower center', ncol=len(handles), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    save_figure(fig, path)


def build(runs_dir, out_dir, seeds=None, name='table1', title='Table I, reproduced'):
    """Write NAME.md and NAME.png into out_dir; returns (rows, floors) of aggregate."""
    rows, floors = aggregate(load_evals(runs_dir), seeds)
    os.makedirs(out_dir, exist_ok=True)
    atomic_write_bytes(os.path.join(out_dir, f'{name}.md'), to_markdown(rows, floors, title).encode())
    plot(rows, floors, os.path.join(out_dir, f'{name}.png'), title)
    return rows, floors


def build_parser():
    p = ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--runs', required=True, help='folder of run folders holding offline_eval.json (required)')
    p.add_argument('--out', required=True, help='where table1.md and table1.png go (required)')
    p.add_argument('--seeds', type=positive_int, default=None,
                   help='use only seeds 0..N-1 (default: every seed found)')
    p.add_argument('--name', default='table1',
                   help='output file stem, e.g. table1_as_written (default: table1)')
    p.add_argument('--title', default='Table I, reproduced', help='title line (default: Table I, reproduced)')
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    if os.path.basename(args.name) != args.name or args.name in ('', '.', '..'):
        raise InputError(f'--name {args.name}: a file stem, not a path (the files go into --out). '
                         f'Pass a name like table1_as_written.')
    rows, floors = build(args.runs, args.out, args.seeds, args.name, args.title)
    sys.stdout.write(to_markdown(rows, floors, args.title))
    print(f'-> {args.out}/{args.name}.md, .png')


if __name__ == '__main__':
    run_main(main)
