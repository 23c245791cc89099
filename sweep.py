"""Learning curves of the full method: offline accuracy against grasps seen, one line per training-set size.

    python sweep.py --data runs/sweep/data --out runs/sweep --sizes 5000 10000 --steps 2000 \
        [--train-args "--model quick_bn2"]

DATA holds train50 (at least max(--sizes) samples; the first N samples of a
dataset are exactly the N-sample dataset of the same seed, since shard k depends
only on (split, seed, k)) and val_train50. Every size trains one run of train.py
(Full + Gamma + G:P, 50 textures) on the first N samples with a constant learning
rate (so every point of a curve is a run that could have stopped there),
validated every --val-every steps on the first 500 samples of its training set
(Train) and Val Train. The figure OUT/learning_curve.png draws them with the
colour match of Val Train (its patch chosen there) as a dashed line, and
OUT/learning_curve.json holds every point. Val Seen and Val Unseen, the reported
test columns (presets.REPORTED_SPLITS), are never read: a sweep sizes settings.
A rerun keeps the finished runs of the same settings, resumes the unfinished ones
and trains again those of other settings; each curve is labelled with what its
run's config.json says.
"""
import argparse
import os
import shutil
import subprocess
import sys

import offline_eval as E
import train as T
from dataset import GraspDataset
from train import read_checkpoint, read_metrics
from table1 import val_train_choice
from util import (ArgParser, InputError, end_jobs, positive_int, pyplot, read_json, run_main, save_figure,
                  write_json)

PANELS = (('train', 'Train (500 of its own training set)'), ('val_train50', 'Val Train'))
DATASETS = ('train50', 'val_train50')    # of DATA: the training set and the validation set, no reported split
# set per run here
OWN_FLAGS = ('--data', '--out', '--max-samples', '--steps', '--val', '--val-every', '--resume')
# run from any current folder
TRAIN_PY = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'train.py')


def colour_floors(data, stride):
    """{split: colour-match accuracy} with the patch that is best on Val Train, and that patch."""
    fl = {s: E.floors(E.load_samples(os.path.join(data, s), 500), stride)['colour'] for s in ('val_train50',)}
    patch = val_train_choice([fl['val_train50']])
    return {s: f[patch]['mean'] for s, f in fl.items()}, patch


def curve(run, n_data):
    """(its training-set size, [(grasps seen, {panel: acc})]) of a run, from its config.json (of a training
    set of n_data samples) and its metrics.jsonl validation lines."""
    cfg = read_json(os.path.join(run, 'config.json'))['config']
    B = cfg['batch_size']
    return cfg['max_samples'] or n_data, [
        (r['step'] * B, {p: r[f'val/{"train50" if p == "train" else p}/mean'] for p, _ in PANELS})
        for r in read_metrics(os.path.join(run, 'metrics.jsonl')) if any(k.startswith('val/') for k in r)]


def train_argv(data, run, n, steps, val_every, train_args=''):
    """train.py's flags for one size: the first n samples of DATA/train50, validated on its first 500
    (Train) and on DATA/val_train50 (DATASETS)."""
    train, val = (os.path.join(data, d) for d in DATASETS)
    return ['--data', train, '--out', run, '--max-samples', str(n),
            '--steps', str(steps), '--schedule', 'constant', '--negatives', 'both', '--grasp-place',
            '--val', train, val, '--val-every', str(val_every), '--threads', '1', '--quiet',
            *train_args.split()]


def run_state(run, want):
    """What to do with the run folder `run` for the resolved train.TrainConfig `want`: 'new' (no checkpoint),
    'done', 'resume' (unfinished, same settings) or 'other' (trained with other settings: its config.json
    differs, flags that do not change the result aside), and the settings that differ."""
    if not os.path.exists(os.path.join(run, 'ckpt.pt')):
        return 'new', []
    have = read_json(os.path.join(run, 'config.json'))['config']
    diff = [k for k, v in have.items()
            if k not in T.RESUME_FREE and not T.same_setting(k, v, getattr(want, k, None))]
    if diff:
        return 'other', diff
    step = int(read_checkpoint(os.path.join(run, 'ckpt.pt'), keys=('step',), mmap=True)['step'])
    return ('done' if step >= want.steps else 'resume'), []


def wait_ok(run, proc):
    """Wait for the train.py process of `run`; a failed one ends the sweep (its error is printed above)."""
    if proc.wait() != 0:
        raise SystemExit(f'sweep.py: train.py for {run} failed (exit status {proc.returncode}); see its '
                         f'message above, fix it and rerun the same sweep.py command '
                         f'(finished runs are kept).')


def plot(curves, floors, patch, path, n_textures):
    """learning_curve.png: accuracy against grasps seen, one curve per training-set size and panel per split;
    n_textures: the training set's texture pool (its config.json), named in the title."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(PANELS), figsize=(13, 3.8), sharey=True)
    for ax, (p, title) in zip(axes, PANELS):
        for n, pts in sorted(curves.items()):
            ax.plot([g for g, _ in pts], [100 * a[p] for _, a in pts], 'o-', ms=3, label=f'{n} grasps')
        if p in floors:
            ax.axhline(100 * floors[p], color='k', ls='--', lw=1, label=f'colour match ({patch} px)')
        ax.set_title(title, fontsize=9)
        ax.set_xlabel('grasps seen (steps x batch)')
        ax.grid(alpha=0.3)
    axes[0].set_ylabel('offline accuracy, %')
    axes[1].legend(fontsize=7)
    fig.suptitle(f'Full + Gamma + G:P, {n_textures} textures, constant learning rate: accuracy against '
                 f'grasps seen', fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None):
    ap = ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--data', required=True, help='folder holding train50 and val_train50 (required)')
    ap.add_argument('--out', required=True, help='folder for the runs and the figure (required)')
    ap.add_argument('--sizes', type=positive_int, nargs='+', default=[5000, 10000],
                    help='training-set sizes, grasps (default: 5000 10000)')
    ap.add_argument('--steps', type=positive_int, default=2000, help='steps per run (default: 2000)')
    ap.add_argument('--val-every', type=positive_int, default=250,
                    help='steps between validations (default: 250)')
    ap.add_argument('--jobs', type=positive_int, default=2, help='runs at a time, 1 thread each (default: 2)')
    ap.add_argument('--train-args', default='',
                    help='more train.py flags for every run, one string (default: none)')
    a = ap.parse_args(argv)
    clash = [f for f in a.train_args.split() if f.split('=')[0] in OWN_FLAGS]
    if clash:
        raise InputError(f'--train-args {a.train_args!r}: sweep.py sets {clash[0]} of every run itself '
                         f'(from --data, --out, --sizes, --steps, --val-every). '
                         f'Pass it to sweep.py, or leave it out.')
    train = os.path.join(a.data, 'train50')
    missing = [d for d in DATASETS if not os.path.isdir(os.path.join(a.data, d))]
    if missing:
        raise SystemExit(f'sweep.py: {a.data} lacks {missing}; collect them with collect.py first')
    train_set = GraspDataset(train)
    n_data, n_textures = len(train_set), train_set.meta['textures']
    too_big = [n for n in a.sizes if n > n_data]
    if too_big:
        raise InputError(f'--sizes {" ".join(map(str, too_big))}: {train} holds only {n_data} samples. '
                         f'Pass sizes up to {n_data}, or collect more grasps into it.')
    procs, runs = [], {}
    try:
        for n in a.sizes:
            run = runs[n] = os.path.join(a.out, f'n{n}')
            argv = train_argv(a.data, run, n, a.steps, a.val_every, a.train_args)
            state, diff = run_state(run, T.TrainConfig(**vars(T.build_parser().parse_args(argv))).resolve())
            if state == 'done':
                continue
            if state == 'other':
                print(f'sweep: {run} was trained with other settings ({", ".join(diff)}); training it again',
                      flush=True)
                shutil.rmtree(run)
            if len(procs) >= a.jobs:
                wait_ok(*procs[0])
                procs.pop(0)
            print(f'sweep: {"resuming" if state == "resume" else "training"} {run}', flush=True)
            procs.append((run, subprocess.Popen([sys.executable, TRAIN_PY, *argv]
                                                + (['--resume'] if state == 'resume' else []),
                                                start_new_session=True)))
        while procs:                          # each left in `procs` until it ended, for the `finally`
            wait_ok(*procs[0])
            procs.pop(0)
    finally:                                  # a SIGTERM, Ctrl-C or a failed run: end the runs still training
        end_jobs([proc for _, proc in procs])
    curves = dict(curve(r, n_data) for r in runs.values())
    stride = read_json(os.path.join(runs[a.sizes[0]], 'config.json'))['model_config']['out_stride']
    floors, patch = colour_floors(a.data, stride)
    write_json(os.path.join(a.out, 'learning_curve.json'),
               {'curves': {str(n): c for n, c in curves.items()}, 'colour_match': floors,
                'colour_patch': patch})
    plot(curves, floors, patch, os.path.join(a.out, 'learning_curve.png'), n_textures)
    for n, pts in curves.items():
        best = max(pts, key=lambda t: t[1]['val_train50'])
        print(f'{n:6d} grasps: ' + ', '.join(f'{g}: {100 * v["val_train50"]:.1f}' for g, v in pts)
              + f'  (Val Train by grasps seen; best {100 * best[1]["val_train50"]:.1f} at {best[0]})')
    print(f'colour match ({patch} px): ' + ', '.join(f'{k} {100 * v:.1f}' for k, v in floors.items()))
    print(f'-> {a.out}/learning_curve.png, learning_curve.json')


if __name__ == '__main__':
    run_main(main)
