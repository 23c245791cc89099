"""Table I of the paper from the offline evaluations of the 12 ablation runs.

    python table1.py --runs runs/quick/runs --out runs/quick/results [--seeds N]

Reads every RUNS/*/offline_eval.json (written by offline_eval.py), groups the
runs by (training textures, variant), and writes OUT/table1.md, .csv and .tex
(ours as mean ± std over seeds, the paper's number beside it in parentheses)
and the bar chart OUT/table1.png. Variants (Sec. II-B, IV-A):
    Gamma        negatives at Gamma-distributed distances
    Full         every other cell of the map as a negative
    Grasp:Place  the g<->p and p<->g contrastive terms on top of the two wrist terms
"""
import argparse
import csv
import glob
import io
import os
import sys

import numpy as np

from util import InputError, atomic_write_bytes, atomic_writer, read_json, run_main

SPLITS = ('train', 'val_train', 'val_seen', 'val_unseen')
SPLIT_TITLES = {'train': 'Train', 'val_train': 'Val Train', 'val_seen': 'Val Seen', 'val_unseen': 'Val Unseen'}
TEXTURES = (10, 50)
# The six variants in the order of Table I's 10-texture block: name -> (Gamma, Full, Grasp:Place).
VARIANTS = {
    'gamma': (True, False, False),
    'gamma_gp': (True, False, True),
    'full': (False, True, False),
    'full_gamma': (True, True, False),
    'full_gp': (False, True, True),
    'full_gamma_gp': (True, True, True),
}
VARIANT_TITLES = {'gamma': 'Gamma', 'gamma_gp': 'Gamma + G:P', 'full': 'Full', 'full_gamma': 'Full + Gamma',
                  'full_gp': 'Full + G:P', 'full_gamma_gp': 'Full + Gamma + G:P'}
FULL_METHOD = 'full_gamma_gp'
# Table I of the paper, % accuracy (Train, Val Train, Val Seen, Val Unseen), keyed by the
# check marks (the paper lists the 50-texture block's Full + G:P and Full + Gamma rows
# in the other order than the 10-texture block; we key by columns, not by row position).
PAPER = {
    (10, 'gamma'): (23, 22, 20, 21), (10, 'gamma_gp'): (20, 19, 19, 18), (10, 'full'): (51, 29, 31, 31),
    (10, 'full_gamma'): (82, 31, 32, 34), (10, 'full_gp'): (23, 26, 30, 29), (10, 'full_gamma_gp'): (88, 54, 59, 60),
    (50, 'gamma'): (23, 24, 25, 24), (50, 'gamma_gp'): (25, 27, 27, 27), (50, 'full'): (70, 60, 59, 59),
    (50, 'full_gamma'): (26, 34, 31, 32), (50, 'full_gp'): (45, 29, 29, 28), (50, 'full_gamma_gp'): (83, 69, 70, 71),
}


def negatives_flag(variant):
    """train.py --negatives of a variant: gamma, full, or both."""
    gamma, full, _ = VARIANTS[variant]
    return 'both' if gamma and full else 'gamma' if gamma else 'full'


def variant_of(negatives, grasp_place):
    """Inverse of (negatives_flag, Grasp:Place): the variant name of a run."""
    marks = (negatives in ('gamma', 'both'), negatives in ('full', 'both'), bool(grasp_place))
    return next(v for v, m in VARIANTS.items() if m == marks)


def run_name(textures, variant, seed):
    """The run folder name reproduce.py uses."""
    return f'tex{textures}_{variant}_s{seed}'


# ----------------------------------------------------------------------------- aggregation

def load_evals(runs_dir):
    """Every RUNS/*/offline_eval.json as records {textures, variant, seed, acc {split: mean}, chance {split: mean}}."""
    if not os.path.isdir(runs_dir):
        raise InputError(f'{runs_dir}: no such folder. Pass the folder of run folders (reproduce.py: ROOT/runs).')
    recs = []
    for path in sorted(glob.glob(os.path.join(runs_dir, '*', 'offline_eval.json'))):
        try:
            e = read_json(path)
            r = e['run']
            recs.append({'textures': r['textures'], 'variant': variant_of(r['negatives'], r['grasp_place']),
                         'seed': r['seed'], 'acc': {s: e['splits'][s]['mean'] for s in SPLITS},
                         'chance': {s: e['splits'][s]['chance']['mean'] for s in SPLITS}})
        except (ValueError, KeyError, TypeError, StopIteration) as err:     # JSONDecodeError is a ValueError
            raise InputError(f'{path}: not an offline_eval.py result ({type(err).__name__}: {err}). Rerun '
                             f'offline_eval.py --run {os.path.dirname(path)}.') from None
    if not recs:
        raise InputError(f'{runs_dir}: no run folder holds an offline_eval.json. Run offline_eval.py --run '
                         f'on each run first.')
    return recs


def aggregate(records, seeds=None):
    """The 12 rows of Table I: {textures, variant, n, mean, std, paper} (fractions; std None for n < 2),
    and chance {textures: {split: mean over runs}}. seeds: only seeds < N count (None: all)."""
    recs = [r for r in records if seeds is None or r['seed'] < seeds]
    rows = []
    for T in TEXTURES:
        for v in VARIANTS:
            rs = [r for r in recs if r['textures'] == T and r['variant'] == v]
            vals = {s: np.array([r['acc'][s] for r in rs]) for s in SPLITS}
            rows.append({'textures': T, 'variant': v, 'n': len(rs),
                         'mean': {s: float(vals[s].mean()) if len(rs) else None for s in SPLITS},
                         'std': {s: float(vals[s].std(ddof=1)) if len(rs) > 1 else None for s in SPLITS},
                         'paper': dict(zip(SPLITS, PAPER[(T, v)]))})
    chance = {T: {s: float(np.mean([r['chance'][s] for r in recs if r['textures'] == T]))
                  for s in SPLITS} for T in TEXTURES if any(r['textures'] == T for r in recs)}
    return rows, chance


def fmt(mean, std):
    """'58.5 ± 1.2' in %, '58.5' with one seed, '—' when not run."""
    if mean is None:
        return '—'
    return f'{100 * mean:.1f}' + (f' ± {100 * std:.1f}' if std is not None else '')


def checks(rows):
    """The paper's claims measured on our rows (Val Unseen): the full method against every variant that
    lacks one of its parts, and Val Unseen against Val Seen. Lines of text."""
    by = {(r['textures'], r['variant']): r for r in rows}
    out = []
    for T in TEXTURES:
        best = by[(T, FULL_METHOD)]
        if best['n'] == 0:
            continue
        m = best['mean']['val_unseen']
        parts = []
        for v in ('full_gamma', 'full_gp', 'gamma_gp'):     # lacking G:P, Gamma, Full
            o = by[(T, v)]
            parts.append(f'{VARIANT_TITLES[v]} ' + (f'{100 * (m - o["mean"]["val_unseen"]):+.1f}' if o['n'] else 'not run'))
        gap = 100 * (m - best['mean']['val_seen'])
        out.append(f'- {T} textures: Full + Gamma + G:P on Val Unseen {fmt(m, best["std"]["val_unseen"])}; '
                   f'minus each variant lacking one part (points): {", ".join(parts)}; '
                   f'Val Unseen minus Val Seen: {gap:+.1f} points.')
    return out


# ----------------------------------------------------------------------------- writers

def _marks(v):
    return ['✓' if m else '' for m in VARIANTS[v]]


def to_markdown(rows, chance, title='Table I, reproduced'):
    """A markdown table: one row per (textures, variant), cells 'ours (paper)' in % accuracy."""
    head = ['Textures', 'Gamma', 'Full', 'Grasp:Place', 'Seeds'] + [SPLIT_TITLES[s] for s in SPLITS]
    lines = [f'# {title}', '',
             'Offline accuracy (Sec. IV-A), % (mean of grasp and place): ours as mean ± std over seeds, '
             "(the paper's Table I number).", '',
             '| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for r in rows:
        cells = [str(r['textures'])] + _marks(r['variant']) + [str(r['n'])]
        cells += [f'{fmt(r["mean"][s], r["std"][s])} ({r["paper"][s]})' for s in SPLITS]
        lines.append('| ' + ' | '.join(cells) + ' |')
    for T, c in chance.items():
        lines.append(f'| {T} | chance | | | | ' + ' | '.join(f'{100 * c[s]:.1f}' for s in SPLITS) + ' |')
    lines += ['', 'Chance: the expected accuracy of a uniformly random cell, from the masks.']
    ck = checks(rows)
    if ck:
        lines += ['', 'Checks:'] + ck
    return '\n'.join(lines) + '\n'


def to_csv(rows, chance):
    """One line per row; accuracies in %, the paper's beside ours, and the chance level of each split."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator='\n')
    w.writerow(['textures', 'variant', 'gamma', 'full', 'grasp_place', 'seeds']
               + [f'{s}_{k}' for s in SPLITS for k in ('mean', 'std', 'paper', 'chance')])
    for r in rows:
        c = chance.get(r['textures'])
        line = [r['textures'], r['variant']] + [int(m) for m in VARIANTS[r['variant']]] + [r['n']]
        for s in SPLITS:
            m, sd = r['mean'][s], r['std'][s]
            line += ['' if m is None else f'{100 * m:.2f}', '' if sd is None else f'{100 * sd:.2f}',
                     r['paper'][s], '' if c is None else f'{100 * c[s]:.2f}']
        w.writerow(line)
    return buf.getvalue()


def to_tex(rows, chance):
    """A tabular in the layout of the paper's Table I; cells 'ours$\\pm$std (paper)'. Needs amssymb."""
    lines = ['% Table I reproduced: ours (mean$\\pm$std over seeds) and the paper\'s number in parentheses.',
             '% Needs \\usepackage{amssymb} for \\checkmark.',
             '\\begin{tabular}{|c|c|c|c|c|c|c|c|}', '\\hline',
             'Num Train Textures & Gamma & Full Image & Grasp:Place & Train & Val Train & Val Seen & Val Unseen \\\\',
             '\\hline']
    for i, r in enumerate(rows):
        marks = ['\\checkmark' if m else '' for m in VARIANTS[r['variant']]]
        cells = [fmt(r['mean'][s], r['std'][s]).replace(' ± ', '$\\pm$').replace('—', '--') + f' ({r["paper"][s]})'
                 for s in SPLITS]
        lines.append(' & '.join([str(r['textures'])] + marks + cells) + ' \\\\ \\hline')
        if i + 1 < len(rows) and rows[i + 1]['textures'] != r['textures']:
            lines.append('\\hline')
    for T, c in chance.items():
        lines.append(f'{T} & \\multicolumn{{3}}{{c|}}{{chance}} & '
                     + ' & '.join(f'{100 * c[s]:.1f}' for s in SPLITS) + ' \\\\ \\hline')
    lines.append('\\end{tabular}')
    return '\n'.join(lines) + '\n'


def plot(rows, chance, path):
    """Bar chart: one panel per texture count, a group of four bars (splits) per variant, error bars for
    the seed spread, the paper's numbers as black ticks and chance as dotted lines."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(TEXTURES), figsize=(13, 4.2), sharey=True)
    colours = ['#4c72b0', '#55a868', '#dd8452', '#c44e52']
    width = 0.2
    for ax, T in zip(axes, TEXTURES):
        rs = [r for r in rows if r['textures'] == T]
        x = np.arange(len(rs))
        for j, s in enumerate(SPLITS):
            xs = x + (j - 1.5) * width
            m = [100 * (r['mean'][s] or 0) for r in rs]
            e = [100 * r['std'][s] if r['std'][s] is not None else np.nan for r in rs]   # no bar for 1 seed
            ax.bar(xs, m, width, yerr=e, capsize=2, color=colours[j], label=SPLIT_TITLES[s])
            ax.plot(xs, [r['paper'][s] for r in rs], '_', color='k', ms=9, mew=2,
                    label='paper' if j == 0 else None)
            if T in chance:
                ax.hlines(100 * chance[T][s], xs[0] - width / 2, xs[-1] + width / 2, colors=colours[j],
                          linestyles=':', lw=0.8)
        ax.set_xticks(x, [VARIANT_TITLES[r['variant']] for r in rs], rotation=25, ha='right', fontsize=8)
        ax.set_title(f'{T} training textures', fontsize=10)
        ax.set_ylim(0, 100)
        ax.grid(axis='y', alpha=0.3)
    axes[0].set_ylabel('offline accuracy, %')
    fig.suptitle('Table I: ours (bars, ± std over seeds), the paper (black ticks), chance (dotted)', fontsize=10)
    axes[-1].legend(fontsize=7, loc='upper left')
    fig.tight_layout()
    atomic_writer(path, lambda tmp: fig.savefig(tmp, dpi=110, format='png'))
    plt.close(fig)


def build(runs_dir, out_dir, seeds=None):
    """Write table1.{md,csv,tex,png} into out_dir; returns the rows."""
    rows, chance = aggregate(load_evals(runs_dir), seeds)
    os.makedirs(out_dir, exist_ok=True)
    for ext, text in (('md', to_markdown(rows, chance)), ('csv', to_csv(rows, chance)), ('tex', to_tex(rows, chance))):
        atomic_write_bytes(os.path.join(out_dir, f'table1.{ext}'), text.encode())
    plot(rows, chance, os.path.join(out_dir, 'table1.png'))
    return rows, chance


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--runs', required=True, help='folder of run folders holding offline_eval.json (required)')
    ap.add_argument('--out', required=True, help='where table1.{md,csv,tex,png} go (required)')
    ap.add_argument('--seeds', type=int, default=None, help='use only seeds 0..N-1 (default: every seed found)')
    args = ap.parse_args(argv)
    rows, chance = build(args.runs, args.out, args.seeds)
    sys.stdout.write(to_markdown(rows, chance))
    print(f'-> {args.out}/table1.md, table1.csv, table1.tex, table1.png')


if __name__ == '__main__':
    run_main(main)
