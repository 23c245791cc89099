"""The whole reproduction, one command: `make reproduce` (or PRESET=paper / smoke).

Stages, each resumable (a rerun skips what is finished):
  1. collect the six datasets of Table 1 and the texture sheet  -> ROOT/data/<name>, ROOT/results/textures.png
  2. train the 12 variants of Table 1 (the full method over more seeds) -> ROOT/runs/tex<T>_<variant>_s<seed>
  3. offline evaluation (Sec. IV-A), Table 1 and the claims      -> ROOT/results/table1.*, claims.md
  4. the kitting demo                                           -> ROOT/results/kitting
With --table both, stages 2 and 3 again with the loss as the paper prints it (ROOT/runs_as_written,
results/table1_as_written.*). Each stage is a list of commands, run as subprocesses (--jobs at a time, their
logs in ROOT/logs/); --print-commands prints them, one per line, for a cluster's scheduler: the commands of
a stage are independent of each other. Ctrl-C or a SIGTERM ends the running jobs too; rerun the same command
to resume. One reproduce.py at a time runs in a ROOT (its .lock).
"""
import argparse
import importlib
import os
import re
import shlex
import shutil
import subprocess
import sys
import time

import collect
import presets
import table1
from util import ArgParser, InputError, end_jobs, hold_lock, int_in, positive_int, run_main, write_json

# Datasets of Table 1: name -> (split, training textures, seed). Seeds differ per dataset.
DATASETS = {
    'train10': ('train', 10, 0), 'val_train10': ('val_train', 10, 1),
    'train50': ('train', 50, 2), 'val_train50': ('val_train', 50, 3),
    'val_seen': ('val_seen', 50, 4), 'val_unseen': ('val_unseen', 50, 5),
}
# Table 1 with the loss exactly as the paper prints it (--table both): run folder -> train.py flags.
AS_WRITTEN = ('runs_as_written', ['--anchor', 'map', '--reg', 'sum'])
# Kitting runs on the unseen textures; random and the oracle, blind to textures, on val seen (kitting_demo's
# --state-splits).
KIT_SPLITS = ('val_unseen',)
MAX_SEEDS = 100        # the seeds are planned as a list of runs: --seeds 99999999999 must not fill the memory
# The grasps one dataset holds at collect.py's default --shard-size, which the collect commands keep.
MAX_GRASPS = collect.MAX_SHARDS * collect.SHARD_SIZE
PY = sys.executable
HERE = os.path.dirname(os.path.abspath(__file__))     # the jobs run from any current folder


def build_parser():
    import kitting_demo as KD       # its methods; a late import: it imports torch
    p = ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add = p.add_argument

    def of_preset(part, key):
        return f' (default: {presets.per_preset(part, key)})'
    add('--preset', default='quick', choices=list(presets.PRESETS), help="quick: the laptop reproduction; "
        "paper: the paper's scale (GPU); smoke: a tiny end-to-end check (default: quick)")
    add('--root', help='where data/, runs/ and results/ go (default: runs/<preset>)')
    add('--workers', type=positive_int, default=os.cpu_count() or 1,
        help='collection worker processes (default: CPU count)')
    add('--steps', type=positive_int, help='training steps per run (default: ' + ', '.join(
        f'{n} {q["reproduce"]["steps"] or q["train"]["steps"]}' for n, q in presets.PRESETS.items()) + ')')
    add('--jobs', type=positive_int, help='training / evaluation processes at a time; with N GPUs job i of a '
        'stage sees GPU i mod N (default: one per GPU, else one per CPU core, each with one torch thread)')
    add('--gpus', nargs='*', metavar='ID', help='GPU ids to hand out to the jobs in turn, none for CPU only '
        '(default: CUDA_VISIBLE_DEVICES, else all that torch sees)')
    add('--seeds', type=int_in(1, MAX_SEEDS), help=f'seeds of every row of Table 1, 1 to {MAX_SEEDS}'
        + of_preset('reproduce', 'seeds'))
    add('--full-seeds', type=int_in(1, MAX_SEEDS), help=f"seeds of the full method's rows, at least --seeds, "
        f'at most {MAX_SEEDS}' + of_preset('reproduce', 'full_seeds'))
    add('--train-grasps', type=int_in(1, MAX_GRASPS), help=f'grasps of each training set, 1 to {MAX_GRASPS}'
        + of_preset('collect', 'train_grasps'))
    add('--val-grasps', type=int_in(1, MAX_GRASPS), help=f'grasps of each validation set, 1 to {MAX_GRASPS}'
        + of_preset('collect', 'val_grasps'))
    add('--batch-size', type=positive_int, help='samples a training step' + of_preset('train', 'batch_size'))
    add('--episodes', type=positive_int, help='kitting goal scenes per condition'
        + of_preset('kitting', 'episodes'))
    add('--kit-methods', nargs='+', choices=KD.METHODS, metavar='METHOD', help='kitting_demo.py --methods of '
        "the kitting stage, a test-only override (default: kitting_demo.py's: " + ' '.join(KD.DEFAULT_METHODS)
        + ')')
    add('--width-div', type=positive_int, default=1, help="divide every run's channels by N (train.py "
        "--width-div): a test-only size override (default: 1, the preset's architecture)")
    add('--figures', choices=['seed0', 'full', 'none'], help='offline_eval.py heatmap and PCA figures for '
        'seed 0 of every row (seed0), only of the full method (full), or none'
        + of_preset('reproduce', 'figures'))
    add('--table', default='ours', choices=['ours', 'both'], help='ours: Table 1 with our loss reading; '
        'both: also table1_as_written.*, the 12 variants with the loss as the paper prints it (train.py '
        '--anchor map --reg sum) into ROOT/runs_as_written (default: ours)')
    add('--print-commands', action='store_true', help='print every command of the reproduction, one per '
        "line, in stage order, and exit: for a cluster's scheduler (a Slurm job array, GNU parallel) "
        '(default: off)')
    return p


def visible_gpus():
    """The ids of the N GPUs torch sees, as a child is handed them: CUDA_VISIBLE_DEVICES's, else 0..N-1."""
    import torch
    n = torch.cuda.device_count()
    env = os.environ.get('CUDA_VISIBLE_DEVICES')
    return [g.strip() for g in env.split(',')][:n] if env is not None else [str(i) for i in range(n)]


def planned_runs(preset, seeds=None, full_seeds=None):
    """[(textures, variant, seed)] of Table 1: every row over `seeds`, the full method over `full_seeds`."""
    t = presets.PRESETS[preset]['reproduce']
    seeds = t['seeds'] if seeds is None else seeds
    if full_seeds is not None and full_seeds < seeds:
        raise InputError(f'--full-seeds {full_seeds} is fewer than the {seeds} seeds of every row (--seeds). '
                         f'Pass --full-seeds {seeds} or more, or fewer --seeds.')
    full_seeds = max(seeds, t['full_seeds'] if full_seeds is None else full_seeds)
    return [(T, v, s) for T in table1.TEXTURES for v in table1.VARIANTS
            for s in range(full_seeds if v == table1.FULL_METHOD else seeds)]


def resolve(args):
    """Fill in the flags whose default is the preset's or the host's; train.py's --batch-size and
    --width-div stay unset unless given (train.py takes the preset's)."""
    p = presets.PRESETS[args.preset]
    args.root = args.root or os.path.join('runs', args.preset)
    args.gpus = visible_gpus() if args.gpus is None else args.gpus
    args.jobs = args.jobs or (len(args.gpus) if args.gpus else os.cpu_count() or 1)
    args.steps = args.steps or p['reproduce']['steps'] or p['train']['steps']
    for part, key in (('collect', 'train_grasps'), ('collect', 'val_grasps'), ('kitting', 'episodes'),
                      ('reproduce', 'figures')):
        if getattr(args, key) is None:
            setattr(args, key, p[part][key])
    args.runs = planned_runs(args.preset, args.seeds, args.full_seeds)
    args.threads = max(1, (os.cpu_count() or 1) // args.jobs)      # torch threads of each job
    return args


def ckpt_step(run_dir):
    """Step of a run's checkpoint, or None."""
    path = os.path.join(run_dir, 'ckpt.pt')
    if not os.path.exists(path):
        return None
    import train
    return int(train.read_checkpoint(path, keys=('step',), mmap=True)['step'])   # mmap: reads only 'step'


def of_checkpoint(path, ckpt):
    """True when the output `path` was written from the checkpoint `ckpt` as it is now (not older)."""
    return os.path.exists(path) and os.path.exists(ckpt) and os.path.getmtime(path) >= os.path.getmtime(ckpt)


def job(args, script, name, argv, log):
    """(name, the command of `script` with `argv`, its log path)."""
    return name, [PY, os.path.join(HERE, script), *map(str, argv)], os.path.join(args.root, 'logs', log)


def collect_jobs(args, todo_only):
    """The collect.py commands of the six datasets and textures.py's of the texture sheet (todo_only: those
    whose output is not finished; a collect.py rerun resumes)."""
    jobs = []
    for name, (split, n_tex, seed) in DATASETS.items():
        out = os.path.join(args.root, 'data', name)
        if not (todo_only and os.path.exists(os.path.join(out, 'contact_sheet.png'))):    # its last output
            grasps = args.train_grasps if split == 'train' else args.val_grasps
            jobs.append(job(args, 'collect.py', name, ['--out', out, '--split', split, '--textures', n_tex,
                                                       '--seed', seed, '--grasps', grasps, '--workers',
                                                       args.workers, '--preset', args.preset],
                            f'data/{name}.collect.log'))
    sheet = os.path.join(args.root, 'results', 'textures.png')
    if not (todo_only and os.path.exists(sheet)):       # the paper's texture figure
        jobs.append(job(args, 'textures.py', 'textures', ['--sheet', sheet], 'data/textures.log'))
    return jobs


def train_jobs(args, todo_only, runs_dir='runs', extra=()):
    """The train.py command of every planned run into ROOT/<runs_dir>/ (extra: more flags); todo_only: those
    not trained to the end, with --resume where a checkpoint exists."""
    jobs = []
    for T, v, seed in args.runs:
        name = table1.run_name(T, v, seed)
        out = os.path.join(args.root, runs_dir, name)
        step = ckpt_step(out) if todo_only else None
        if step is not None and step >= args.steps:
            continue
        argv = ['--data', os.path.join(args.root, 'data', f'train{T}'), '--out', out, '--preset', args.preset,
                '--steps', args.steps, '--seed', seed, '--negatives', table1.VARIANTS[v].negatives,
                '--grasp-place' if table1.VARIANTS[v].grasp_place else '--no-grasp-place',
                '--threads', args.threads, '--quiet', *extra]
        if args.batch_size:
            argv += ['--batch-size', args.batch_size]
        if args.width_div > 1:
            argv += ['--width-div', args.width_div]
        if args.preset == 'paper':
            # 40 000 paper-size samples take 49 GB, over train.py's default --ram-gb of 8: each job gets its
            # share of 70 % of the host's memory; a set that does not fit is memory-mapped
            ram_gb = os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2 ** 30
            argv += ['--ram-gb', f'{0.7 * ram_gb / args.jobs:.1f}']
        if step is not None:
            argv.append('--resume')
        jobs.append(job(args, 'train.py', name, argv, f'{runs_dir}/{name}.train.log'))
    return jobs


def eval_jobs(args, todo_only, runs_dir='runs'):
    """The offline_eval.py commands of the planned runs of ROOT/<runs_dir>/ (todo_only: those whose
    evaluation is not of their current checkpoint). The full method's runs also score the floors and their
    untrained encoders. The runs of each set of flags are split over up to --jobs processes."""
    groups = {}            # offline_eval.py flags -> the runs that take them
    for T, v, seed in args.runs:
        out = os.path.join(args.root, runs_dir, table1.run_name(T, v, seed))
        if todo_only and of_checkpoint(os.path.join(out, 'offline_eval.json'), os.path.join(out, 'ckpt.pt')):
            continue
        # figures are diagnostics: seed 0 only (the seeds' plots look alike), with --figures full only the
        # full method's
        figures = not (seed or args.figures == 'none' or (args.figures == 'full' and v != table1.FULL_METHOD)
                       or runs_dir != 'runs')
        flags = (([] if figures else ['--no-figures'])      # the floors depend only on the data
                 + (['--untrained'] if v == table1.FULL_METHOD else ['--no-floors']))
        groups.setdefault(tuple(flags), []).append(out)
    fig_samples = presets.PRESETS[args.preset]['reproduce']['fig_samples']
    jobs = []
    for flags, outs in groups.items():
        for k in range(min(args.jobs, len(outs))):
            chunk = outs[k::args.jobs]
            jobs.append(job(args, 'offline_eval.py', '+'.join(os.path.basename(o) for o in chunk),
                            ['--run', *chunk, '--data', os.path.join(args.root, 'data'), '--threads',
                             args.threads, '--max-samples', args.val_grasps, '--figure-samples', fig_samples,
                             *flags], f'{runs_dir}/{os.path.basename(chunk[0])}.eval.log'))
    return jobs


def table_jobs(args, runs_dir='runs', table='table1', title='Table I, reproduced'):
    """The table1.py command of ROOT/results/<table>.*, and for ROOT/runs claims.py's of claims.md."""
    runs, results = os.path.join(args.root, runs_dir), os.path.join(args.root, 'results')
    jobs = [job(args, 'table1.py', table, ['--runs', runs, '--out', results, '--name', table,
                                           '--title', title], table + '.log')]
    if runs_dir == 'runs':
        jobs.append(job(args, 'claims.py', 'claims', ['--runs', runs, '--out', results], 'claims.log'))
    return jobs


def kitting_jobs(args, todo_only):
    """The kitting_demo.py command on the 50-texture full method's runs (every seed of its row); none with
    todo_only when kitting.json is of their current checkpoints."""
    runs = [os.path.join(args.root, 'runs', table1.run_name(T, v, s)) for T, v, s in args.runs
            if T == 50 and v == table1.FULL_METHOD]
    out = os.path.join(args.root, 'results', 'kitting')
    if todo_only and all(of_checkpoint(os.path.join(out, 'kitting.json'), os.path.join(r, 'ckpt.pt'))
                         for r in runs):
        return []
    return [job(args, 'kitting_demo.py', 'kitting',
                ['--run', *runs, '--out', out, '--quiet', '--workers', args.jobs, '--splits', *KIT_SPLITS,
                 *(['--methods', *args.kit_methods] if args.kit_methods else []),
                 '--episodes', args.episodes],
                'kitting.log')]


def stages(args):
    """[(key, title, jobs(todo_only), jobs at a time)] of the reproduction, in order."""
    r = args.root
    out = [('collect', f'collect the six datasets of Table 1 into {r}/data', lambda t: collect_jobs(args, t),
            1),
           ('train', f'train the 12 variants of Table 1 into {r}/runs', lambda t: train_jobs(args, t),
            args.jobs),
           ('eval', 'offline evaluation of every run', lambda t: eval_jobs(args, t), args.jobs),
           ('tables', f'Table 1 and the claims into {r}/results', lambda t: table_jobs(args), 1),
           ('kitting', f'kitting demo into {r}/results/kitting', lambda t: kitting_jobs(args, t), 1)]
    if args.table == 'both':
        d, flags = AS_WRITTEN
        title = 'Table I with the loss as written (--anchor map --reg sum)'
        out += [('train_as_written', f'train the 12 variants with the loss as written into {r}/{d}',
                 lambda t: train_jobs(args, t, d, flags), args.jobs),
                ('eval_as_written', f'offline evaluation of {r}/{d}', lambda t: eval_jobs(args, t, d),
                 args.jobs),
                ('tables_as_written', f'Table 1 as written into {r}/results',
                 lambda t: table_jobs(args, d, 'table1_as_written', title), 1)]
    return out


# The scripts whose flags come from reproduce.py's, and the reproduce.py flag behind a flag of theirs where
# the two names differ.
PARSED = ('collect.py', 'train.py', 'offline_eval.py', 'kitting_demo.py')
SOURCE_FLAGS = {('collect.py', '--grasps'): '--train-grasps / --val-grasps',
                ('train.py', '--seed'): '--seeds / --full-seeds', ('train.py', '--threads'): '--jobs',
                ('offline_eval.py', '--threads'): '--jobs',
                ('offline_eval.py', '--max-samples'): '--val-grasps',
                ('kitting_demo.py', '--workers'): '--jobs', ('kitting_demo.py', '--methods'): '--kit-methods'}


def check_commands(args):
    """Parse every command of every stage with its script's own parser before the first stage starts: a
    flag a later stage refuses ends reproduce.py at once, in one line naming its own flag."""
    parsers = {}
    for key, _, jobs_of, _ in stages(args):
        for _, argv, _ in jobs_of(False):
            name = os.path.basename(argv[1])
            if name in PARSED:
                parser = parsers.setdefault(name, importlib.import_module(name[:-3]).build_parser())
                try:
                    parser.parse_args(argv[2:])
                except SystemExit as e:     # util.ArgParser's line: 'prog: argument --flag: what is wrong'
                    why = str(e.code).split(': ', 1)[-1]
                    flag = re.match(r'argument (--[\w-]+)', why)
                    if not flag:            # not a value out of range: a command this script built wrong
                        raise
                    ours = SOURCE_FLAGS.get((name, flag[1]), flag[1])
                    raise InputError(f'{ours}: the {key} stage would stop at once, {name} refusing its '
                                     f'command ({why}); nothing was started. Pass {ours} within that '
                                     f'range.') from None


def run_jobs(jobs, parallel, label, gpus=None, console=False):
    """Run jobs [(name, argv, log path)], up to `parallel` at a time, each a subprocess in a session of its
    own, its output in its log (or on this script's with `console`); with a list `gpus`, job i sees only
    gpus[i mod N] ([]: none). A failed job is reported with its log's tail, and the stage stops with an
    error once the others ended. Leaving early (an exception, a SIGTERM or Ctrl-C) ends the running jobs,
    each with its process group (util.end_jobs)."""
    if parallel < 1:
        raise ValueError(f'run_jobs: parallel must be >= 1, got {parallel}')    # else no job ever starts
    todo, running, failed, t0 = list(enumerate(jobs)), {}, [], time.time()
    try:
        while todo or running:
            while todo and len(running) < parallel:
                i, (name, argv, log) = todo.pop(0)
                os.makedirs(os.path.dirname(log), exist_ok=True)
                env = None if gpus is None else dict(os.environ, CUDA_VISIBLE_DEVICES=gpus[i % len(gpus)]
                                                     if gpus else '')
                with open(os.devnull if console else log, 'w') as f:
                    proc = subprocess.Popen(argv, stdout=None if console else f,
                                            stderr=None if console else subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, env=env, start_new_session=True)
                running[name] = (proc, log, time.time())
            time.sleep(0.2)
            for name in [n for n, (proc, *_) in running.items() if proc.poll() is not None]:
                proc, log, ts = running.pop(name)
                ok = proc.returncode == 0
                print(f'   [{label} {len(jobs) - len(todo) - len(running)}/{len(jobs)}] {name} '
                      f'{"done" if ok else "FAILED"} in {time.time() - ts:.0f} s (stage '
                      f'{(time.time() - t0) / 60:.1f} min)', flush=True)
                if not ok:
                    failed.append(name)
                    if not console:
                        print(''.join(open(log).readlines()[-15:]), file=sys.stderr)
    finally:
        end_jobs([proc for proc, *_ in running.values()])
    if failed:
        raise SystemExit(f'{label}: {len(failed)} job(s) failed: {failed} '
                         f'(logs in {os.path.dirname(jobs[0][2])})')


def show_tables(args, table):
    """Print a table and copy the full method's diagnostics beside Table 1."""
    results = os.path.join(args.root, 'results')
    print(open(os.path.join(results, table + '.md')).read(), flush=True)
    for T in table1.TEXTURES if table == 'table1' else ():
        best = os.path.join(args.root, 'runs', table1.run_name(T, table1.FULL_METHOD, 0))
        for src, dst in (('heatmaps_val_unseen.png', f'heatmaps_tex{T}_val_unseen.png'),
                         ('pca.png', f'pca_tex{T}.png')):
            if os.path.exists(os.path.join(best, src)):
                shutil.copyfile(os.path.join(best, src), os.path.join(results, dst))


def run_stages(args):
    """Every stage, into args.root (whose lock the caller holds)."""
    # the runs are independent: one job per GPU, else one 1-thread job per core (OpenMP threads of two jobs
    # on shared cores wait on each other)
    print(f'{args.jobs} job(s) at a time' + (f', handed GPUs {", ".join(args.gpus)} in turn' if args.gpus else
          f' on {os.cpu_count()} CPU cores, {args.threads} torch thread(s) each'), flush=True)
    write_json(os.path.join(args.root, 'reproduce_config.json'),      # the flags, resolved
               {**vars(args), 'runs': [table1.run_name(*r) for r in args.runs], 'argv': sys.argv})
    times, t_all = {}, time.time()
    for key, title, jobs_of, parallel in stages(args):
        t, jobs = time.time(), jobs_of(True)
        print(f'== {title}: {len(jobs)} job(s) to run', flush=True)
        if jobs:
            run_jobs(jobs, parallel, key, None if key == 'collect' else args.gpus, console=key == 'collect')
        if key.startswith('tables'):
            show_tables(args, jobs[0][0])
        times[key] = time.time() - t
    print('stage times: ' + ', '.join(f'{k} {v / 60:.1f} min' for k, v in times.items())
          + f'; total {(time.time() - t_all) / 60:.1f} min')
    print(f'datasets: {args.root}/data/*; runs: {args.root}/runs/tex<T>_<variant>_s<seed>/ (logs in '
          f'{args.root}/logs/); Table 1, the claims and the kitting demo: {args.root}/results/')


def main(argv=None):
    args = resolve(build_parser().parse_args(argv))
    check_commands(args)
    if args.print_commands:
        for _, title, jobs_of, _ in stages(args):
            print(f'# {title}')
            for _, cmd, _ in jobs_of(False):
                print(shlex.join(cmd))
        return
    with hold_lock(args.root, 'reproduce.py'):         # its stages and jobs collide with a second one's
        run_stages(args)


if __name__ == '__main__':
    run_main(main)
