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
from dataclasses import dataclass

import numpy as np

from presets import SPLIT_TITLES, SPLITS          # the columns of Table I
from util import ArgParser, InputError, atomic_write_bytes, best_key, positive_int, pyplot, read_json, run_main, save_figure

TEXTURES = (10, 50)


@dataclass(frozen=True)
class Variant:
    """A row of Table I: its negatives (Sec. II-B: Gamma, Full Image, or both) and whether it has the
    Grasp:Place terms (Sec. IV-A)."""
    name: str
    title: str
    gamma: bool
    full: bool
    grasp_place: bool

    @property
    def marks(self):
        """The check marks of Table I's columns Gamma, Full Image, Grasp:Place."""
        return self.gamma, self.full, self.grasp_place

    @property
    def negatives(self):
        """train.py --negatives: both, gamma or full."""
        return 'both' if self.gamma and self.full else 'gamma' if self.gamma else 'full'


# The six variants in the order of Table I's 10-texture block.
VARIANTS = {v.name: v for v in (
    Variant('gamma', 'Gamma', True, False, False),
    Variant('gamma_gp', 'Gamma + G:P', True, False, True),
    Variant('full', 'Full', False, True, False),
    Variant('full_gamma', 'Full + Gamma', True, True, False),
    Variant('full_gp', 'Full + G:P', False, True, True),
    Variant('full_gamma_gp', 'Full + Gamma + G:P', True, True, True))}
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


def variant_of(negatives, grasp_place):
    """The variant name of a run from its train.py --negatives and Grasp:Place."""
    return next(v.name for v in VARIANTS.values() if (v.negatives, v.grasp_place) == (negatives, bool(grasp_place)))


def run_name(textures, variant, seed):
    """The run folder name reproduce.py uses."""
    return f'tex{textures}_{variant}_s{seed}'


# ----------------------------------------------------------------------------- aggregation

def load_evals(runs_dir):
    """Every RUNS/*/offline_eval.json as records {textures, variant, seed, acc {split: mean},
    chance {split: mean}, floors {split: {random_object, colour {patch: mean}[, untrained]}}}."""
    if not os.path.isdir(runs_dir):
        raise InputError(f'{runs_dir}: no such folder. Pass the folder of run folders (reproduce.py: ROOT/runs).')
    recs = []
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
                    if 'colour' in f:
                        rec['floors'][s]['colour'] = {k: v['mean'] for k, v in f['colour'].items()}
        except (ValueError, KeyError, TypeError, StopIteration) as err:     # JSONDecodeError is a ValueError
            raise InputError(f'{path}: not an offline_eval.py result ({type(err).__name__}: {err}). Rerun '
                             f'offline_eval.py --run {os.path.dirname(path)}.') from None
        check_finished(path, r)
        recs.append(rec)
    if not recs:
        raise InputError(f'{runs_dir}: no run folder holds an offline_eval.json. Run offline_eval.py --run '
                         f'on each run first.')
    return recs


def check_finished(path, run):
    """Refuse an evaluation (at `path`, its 'run' record) of an unfinished run, or of a checkpoint the run
    has since moved on from: averaged with finished runs it would make a row of mixed steps."""
    step, steps = run.get('step'), run.get('steps')
    if step is not None and steps is not None and step < steps:
        raise InputError(f'{path}: scored at step {step} of a {steps}-step run. Finish the run (train.py --resume) '
                         f'and rerun offline_eval.py --run {os.path.dirname(path)}.')
    ckpt = os.path.join(os.path.dirname(path), 'ckpt.pt')
    if step is not None and os.path.exists(ckpt):
        import model
        now = int(model.read_checkpoint(ckpt, keys=('step',), mmap=True)['step'])   # mmap: reads only 'step'
        if now != step:
            raise InputError(f'{path}: scored at step {step}, but {ckpt} is at step {now}. Rerun offline_eval.py '
                             f'--run {os.path.dirname(path)}.')


def colour_patch(records):
    """The colour match's patch sizes: the candidate with the best mean Val Train accuracy over the
    records that have floors (Val Train only: the reported columns never choose it). None if none."""
    fl = [r['floors']['val_train']['colour'] for r in records if 'colour' in r.get('floors', {}).get('val_train', {})]
    if not fl:
        return None
    return best_key({k: np.mean([f[k] for f in fl]) for k in fl[0]})


FLOORS = {'random_cell': 'random cell', 'random_object': 'random object', 'colour': 'colour match',
          'untrained': 'untrained encoders'}


def aggregate(records, seeds=None):
    """The 12 rows of Table I: {textures, variant, n, mean, std, paper} (fractions; std None for n < 2), and
    the floors {textures: {floor: {n, mean, std, title}}} for the floors of FLOORS that were measured: n runs,
    mean and std {split: value} over them (std None unless the floor differs per run: the untrained
    encoders, one per seed), and a title for the table (the colour match names its patch).
    seeds: only seeds < N count (None: all)."""
    recs = [r for r in records if seeds is None or r['seed'] < seeds]
    rows = []
    for T in TEXTURES:
        for v in VARIANTS:
            rs = [r for r in recs if r['textures'] == T and r['variant'] == v]
            rows.append({'textures': T, 'variant': v, 'n': len(rs), **_stats([r['acc'] for r in rs]),
                         'paper': dict(zip(SPLITS, PAPER[(T, v)]))})
    floors = {}
    patch = colour_patch(recs)
    for T in TEXTURES:
        rs = [r for r in recs if r['textures'] == T]
        if not rs:
            continue
        rf = [r for r in rs if 'colour' in r.get('floors', {}).get('train', {})]
        ru = [r for r in rs if r['variant'] == FULL_METHOD and 'untrained' in r.get('floors', {}).get('train', {})]
        per_run = {'random_cell': (rs, lambda r, s: r['chance'][s]),
                   'random_object': (rf, lambda r, s: r['floors'][s]['random_object']),
                   'colour': (rf, lambda r, s: r['floors'][s]['colour'][patch]),
                   'untrained': (ru, lambda r, s: r['floors'][s]['untrained'])}
        floors[T] = {}
        for k, (runs, value) in per_run.items():
            if runs:
                st = _stats([{s: value(r, s) for s in SPLITS} for r in runs])
                title = {'colour': f'colour match ({patch} px)', 'untrained': f'untrained encoders ({len(runs)} seeds)'
                         }.get(k, FLOORS[k])
                floors[T][k] = {'n': len(runs), 'mean': st['mean'], 'title': title,
                                'std': st['std'] if k == 'untrained' else None}   # the rest: the same samples
    return rows, floors


def _stats(accs):
    """{'mean', 'std'} per split of a list of {split: acc} (None where undefined)."""
    vals = {s: np.array([a[s] for a in accs]) for s in SPLITS}
    return {'mean': {s: float(vals[s].mean()) if len(accs) else None for s in SPLITS},
            'std': {s: float(vals[s].std(ddof=1)) if len(accs) > 1 else None for s in SPLITS}}


def floor_rows(floors):
    """[(textures, floor dict with its 'key')] in table order (FLOORS)."""
    return [(T, dict(f[k], key=k)) for T, f in floors.items() for k in FLOORS if k in f]


def _std(floor, split):
    return floor['std'][split] if floor['std'] else None


def margins(rows, floors):
    """{textures: {split: full method minus colour match}} (fractions) where both were measured."""
    by = {(r['textures'], r['variant']): r for r in rows}
    return {T: {s: by[(T, FULL_METHOD)]['mean'][s] - f['colour']['mean'][s] for s in SPLITS}
            for T, f in floors.items() if 'colour' in f and by[(T, FULL_METHOD)]['n']}


def fmt(mean, std):
    """'58.5 ± 1.2' in %, '58.5' with one seed, '—' when not run."""
    if mean is None:
        return '—'
    return f'{100 * mean:.1f}' + (f' ± {100 * std:.1f}' if std is not None else '')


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
            parts.append(f'{VARIANTS[v].title} ' + (f'{100 * (m - o["mean"]["val_unseen"]):+.1f}' if o['n'] else 'not run'))
        gap = 100 * (m - best['mean']['val_seen'])
        out.append(f'- {T} textures: Full + Gamma + G:P on Val Unseen {fmt(m, best["std"]["val_unseen"])}; '
                   f'minus each variant lacking one part (points): {", ".join(parts)}; '
                   f'Val Unseen minus Val Seen: {gap:+.1f} points.')
        if T in marg:
            out.append(f'- {T} textures: Full + Gamma + G:P minus colour match (points): '
                       + ', '.join(f'{SPLIT_TITLES[s]} {100 * marg[T][s]:+.1f}' for s in SPLITS) + '.')
    return out


# ----------------------------------------------------------------------------- writers

def _marks(v):
    return ['✓' if m else '' for m in VARIANTS[v].marks]


def to_markdown(rows, floors, title='Table I, reproduced'):
    """A markdown table: one row per (textures, variant), cells 'ours (paper)' in % accuracy, then the
    floors of each texture count and the full method's margin over the colour match."""
    head = ['Textures', 'Gamma', 'Full', 'Grasp:Place', 'Seeds'] + [SPLIT_TITLES[s] for s in SPLITS]
    lines = [f'# {title}', '',
             'Offline accuracy (Sec. IV-A), % (mean of grasp and place): ours as mean ± std over seeds, '
             "(the paper's Table I number).", '',
             '| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for r in rows:
        cells = [str(r['textures'])] + _marks(r['variant']) + [str(r['n'])]
        cells += [f'{fmt(r["mean"][s], r["std"][s])} ({r["paper"][s]})' for s in SPLITS]
        lines.append('| ' + ' | '.join(cells) + ' |')
    for T, f in floor_rows(floors):
        lines.append(f'| {T} | {f["title"]} | | | | ' + ' | '.join(fmt(f['mean'][s], _std(f, s)) for s in SPLITS) + ' |')
    for T, d in margins(rows, floors).items():
        lines.append(f'| {T} | Full + Gamma + G:P minus colour match | | | | '
                     + ' | '.join(f'{100 * d[s]:+.1f}' for s in SPLITS) + ' |')
    lines += ['', 'Floors, training-free and on the same samples with the same metric: random cell (the '
              'expected accuracy of a uniformly random cell, from the masks); random object (a uniformly '
              'random object of the image, then a random cell of it, in expectation); colour match (the cell '
              'of nearest mean RGB to the wrist pixel\'s, patch sizes wrist x bin chosen on Val Train); '
              'untrained encoders (the full method\'s architecture at its initial weights, same seeds).']
    ck = checks(rows, floors)
    if ck:
        lines += ['', 'Checks:'] + ck
    return '\n'.join(lines) + '\n'


def to_csv(rows, floors):
    """One line per row, then one per floor (variant = the floor's name, no check marks); accuracies in %,
    the paper's beside ours, and the random-cell level of each split."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator='\n')
    w.writerow(['textures', 'variant', 'gamma', 'full', 'grasp_place', 'seeds']
               + [f'{s}_{k}' for s in SPLITS for k in ('mean', 'std', 'paper', 'chance')])
    pct = lambda v: '' if v is None else f'{100 * v:.2f}'
    for r in rows:
        c = floors.get(r['textures'], {}).get('random_cell', {}).get('mean')
        line = [r['textures'], r['variant']] + [int(m) for m in VARIANTS[r['variant']].marks] + [r['n']]
        for s in SPLITS:
            line += [pct(r['mean'][s]), pct(r['std'][s]), r['paper'][s], '' if c is None else pct(c[s])]
        w.writerow(line)
    for T, f in floor_rows(floors):
        chance = floors[T]['random_cell']['mean']
        w.writerow([T, f['key'], '', '', '', f['n'] if f['std'] else '']
                   + [x for s in SPLITS for x in (pct(f['mean'][s]), pct(_std(f, s)), '', pct(chance[s]))])
    return buf.getvalue()


def to_tex(rows, floors):
    """A tabular in the layout of the paper's Table I; cells 'ours$\\pm$std (paper)', then the floors.
    Needs amssymb."""
    lines = ['% Table I reproduced: ours (mean$\\pm$std over seeds) and the paper\'s number in parentheses.',
             '% Needs \\usepackage{amssymb} for \\checkmark.',
             '\\begin{tabular}{|c|c|c|c|c|c|c|c|}', '\\hline',
             'Num Train Textures & Gamma & Full Image & Grasp:Place & Train & Val Train & Val Seen & Val Unseen \\\\',
             '\\hline']
    tex = lambda m, sd: fmt(m, sd).replace(' ± ', '$\\pm$').replace('—', '--')
    for i, r in enumerate(rows):
        marks = ['\\checkmark' if m else '' for m in VARIANTS[r['variant']].marks]
        cells = [tex(r['mean'][s], r['std'][s]) + f' ({r["paper"][s]})' for s in SPLITS]
        lines.append(' & '.join([str(r['textures'])] + marks + cells) + ' \\\\ \\hline')
        if i + 1 < len(rows) and rows[i + 1]['textures'] != r['textures']:
            lines.append('\\hline')
    for T, f in floor_rows(floors):
        lines.append(f'{T} & \\multicolumn{{3}}{{c|}}{{{f["title"]}}} & '
                     + ' & '.join(tex(f['mean'][s], _std(f, s)) for s in SPLITS) + ' \\\\ \\hline')
    lines.append('\\end{tabular}')
    return '\n'.join(lines) + '\n'


# Line styles of the floors: each clearly apart at lw 1.2 (dots, dash-dot, dashes, long dash + two dots).
FLOOR_STYLES = {'random_cell': (0, (1, 1.5)), 'random_object': '-.', 'colour': '--', 'untrained': (0, (6, 1.5, 1, 1.5, 1, 1.5))}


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
            e = [100 * r['std'][s] if r['std'][s] is not None else np.nan for r in rs]   # no bar for 1 seed
            ax.bar(xs, m, width, yerr=e, capsize=2, color=colours[j], label=SPLIT_TITLES[s])
            ax.plot(xs, [r['paper'][s] for r in rs], '_', color='k', ms=9, mew=2,
                    label='paper' if j == 0 else None)
            for k, ls in FLOOR_STYLES.items():
                if k in floors.get(T, {}):
                    v = floors[T][k]['mean'][s]
                    ax.hlines(100 * v, xs[0] - width / 2, xs[-1] + width / 2, colors=colours[j], linestyles=ls,
                              lw=1.2)
        ax.set_xticks(x, [VARIANTS[r['variant']].title for r in rs], rotation=25, ha='right', fontsize=8)
        ax.set_title(f'{T} training textures', fontsize=10)
        ax.set_ylim(0, 100)
        ax.grid(axis='y', alpha=0.3)
    axes[0].set_ylabel('offline accuracy, %')
    fig.suptitle(f'{title}: ours (bars, ± std over seeds), the paper (black ticks), training-free floors (lines, '
                 f'in the colour of their split)', fontsize=10)
    # one legend under the panels, clear of the bars: the splits, the paper's ticks, the floors' styles
    handles, _ = axes[0].get_legend_handles_labels()
    handles += [Line2D([], [], color='grey', ls=ls, lw=1.2, label=FLOORS[k]) for k, ls in FLOOR_STYLES.items()]
    fig.legend(handles=handles, loc='lower center', ncol=len(handles), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    save_figure(fig, path)


def build(runs_dir, out_dir, seeds=None, name='table1', title='Table I, reproduced'):
    """Write NAME.{md,csv,tex,png} into out_dir; returns (rows, floors) of aggregate."""
    rows, floors = aggregate(load_evals(runs_dir), seeds)
    os.makedirs(out_dir, exist_ok=True)
    for ext, text in (('md', to_markdown(rows, floors, title)), ('csv', to_csv(rows, floors)),
                      ('tex', to_tex(rows, floors))):
        atomic_write_bytes(os.path.join(out_dir, f'{name}.{ext}'), text.encode())
    plot(rows, floors, os.path.join(out_dir, f'{name}.png'), title)
    return rows, floors


def main(argv=None):
    ap = ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--runs', required=True, help='folder of run folders holding offline_eval.json (required)')
    ap.add_argument('--out', required=True, help='where table1.{md,csv,tex,png} go (required)')
    ap.add_argument('--seeds', type=positive_int, default=None, help='use only seeds 0..N-1 (default: every seed found)')
    ap.add_argument('--name', default='table1', help='output file stem, e.g. table1_as_written (default: table1)')
    ap.add_argument('--title', default='Table I, reproduced', help='title line (default: Table I, reproduced)')
    args = ap.parse_args(argv)
    if os.path.basename(args.name) != args.name or args.name in ('', '.', '..'):
        raise InputError(f'--name {args.name}: a file stem, not a path (the files go into --out). Pass a name '
                         f'like table1_as_written.')
    rows, floors = build(args.runs, args.out, args.seeds, args.name, args.title)
    sys.stdout.write(to_markdown(rows, floors, args.title))
    print(f'-> {args.out}/{args.name}.md, .csv, .tex, .png')


if __name__ == '__main__':
    run_main(main)
