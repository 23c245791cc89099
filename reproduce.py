"""The whole reproduction, one command: `make reproduce` (or PRESET=paper / smoke).

Stages, each resumable (a rerun skips what is finished):
  1. collect the six datasets of Table 1 (train and val_train for 10 and 50
     textures, val_seen, val_unseen)                        -> ROOT/data/<name>
  2. train the 12 variants of Table 1 (the full method over more seeds)
                                                            -> ROOT/runs/tex<T>_<variant>_s<seed>
  3. offline evaluation (Sec. IV-A), Table 1 and its figures -> ROOT/results/table1.*
  4. the kitting demo and its figure                         -> ROOT/results/kitting

With --table both, two more stages train and evaluate the 12 variants with the
loss exactly as the paper prints it (ROOT/runs_as_written, results/table1_as_written.*).
Every stage is a list of commands of the four scripts (and table1.py, claims.py, textures.py), run as
subprocesses (--jobs at a time, their logs in ROOT/logs/); --print-commands prints them all, in order,
one per line, for a cluster's scheduler: the commands of one stage are independent of each other. A
killed run is continued with train.py --resume. A SIGTERM or Ctrl-C ends the running jobs too, each
with what it started; rerun the same command to resume. One reproduce.py at a time runs in a ROOT
(its .lock).

Choices the paper leaves open are marked `# Note:` here and listed in docs/choices.md.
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
from dataclasses import asdict, dataclass

import collect
import presets
import table1
from util import (InputError, arg, config_parser, end_jobs, hold_lock, int_in, positive_int, run_main,
                  write_json)

# Datasets of Table 1: name -> (split, training textures, seed). Seeds differ per dataset.
DATASETS = {
    'train10': ('train', 10, 0), 'val_train10': ('val_train', 10, 1),
    'train50': ('train', 50, 2), 'val_train50': ('val_train', 50, 3),
    'val_seen': ('val_seen', 50, 4), 'val_unseen': ('val_unseen', 50, 5),
}


def preset_part(preset, part):
    """presets.PRESETS[preset][part]: 'collect', 'train', 'reproduce' (the plan of the runs) or 'kitting'."""
    return presets.PRESETS[preset][part]


PY = sys.executable
HERE = os.path.dirname(os.path.abspath(__file__))


def script(name):
    """The path of this folder's script `name`: the jobs run from any current folder."""
    return os.path.join(HERE, name)


def collect_jobs(args, root, todo_only=True):
    """The collect.py commands of the six datasets and the textures.py command of the texture sheet, as jobs
    [(name, argv, log)]; todo_only: only those whose output is not finished (a collect.py rerun resumes)."""
    n_train, n_val = grasps_of(args)
    jobs = []
    for name, (split, n_tex, seed) in DATASETS.items():
        out = os.path.join(root, 'data', name)
        if todo_only and os.path.exists(os.path.join(out, 'contact_sheet.png')):    # its last output
            continue
        jobs.append((name, [PY, script('collect.py'), '--out', out, '--split', split,
                            '--textures', str(n_tex), '--seed', str(seed),
                            '--grasps', str(n_train if split == 'train' else n_val),
                            '--workers', str(args.workers), '--preset', args.preset],
                     os.path.join(root, 'logs', 'data', name + '.collect.log')))
    sheet = os.path.join(root, 'results', 'textures.png')
    if not (todo_only and os.path.exists(sheet)):       # the paper's texture figure (Fig. 4 of its source)
        jobs.append(('textures', [PY, script('textures.py'), '--sheet', sheet],
                     os.path.join(root, 'logs', 'data', 'textures.log')))
    return jobs


# ----------------------------------------------------------------------------- subprocess jobs

def visible_gpus():
    """The GPU ids a job can be given: the first N of CUDA_VISIBLE_DEVICES's list when it is set (the ids a
    child must be handed), else 0..N-1, for the N GPUs torch sees."""
    import torch
    n = torch.cuda.device_count()
    env = os.environ.get('CUDA_VISIBLE_DEVICES')
    return [g.strip() for g in env.split(',')][:n] if env is not None else [str(i) for i in range(n)]


def run_jobs(jobs, parallel, label, gpus=None, console=False):
    """Run jobs [(name, argv, log path)] with up to `parallel` at a time; one progress line per job.

    Each job is a subprocess in a session of its own, its stdout and stderr in its log, or with `console` on
    this script's (a collection's progress bar). With a list `gpus`, job i sees only gpus[i mod N], with []
    none (CUDA_VISIBLE_DEVICES).
    Every job runs to its end; a failed one is reported with its log's tail and the stage stops with an error
    after the others finished. Leaving early (an exception, a SIGTERM or Ctrl-C: util.Stopped) ends the
    running jobs first, each with its process group (util.end_jobs); a train.py job keeps its checkpoint.
    """
    if parallel < 1:
        raise ValueError(f'run_jobs: parallel must be >= 1, got {parallel}')    # else no job ever starts
    todo, running, failed, done, t0 = list(enumerate(jobs)), {}, [], 0, time.time()
    try:
        while todo or running:
            while todo and len(running) < parallel:
                i, (name, argv, log) = todo.pop(0)
                os.makedirs(os.path.dirname(log), exist_ok=True)
                gpu = gpus[i % len(gpus)] if gpus else ''
                env = None if gpus is None else dict(os.environ, CUDA_VISIBLE_DEVICES=gpu)
                with open(os.devnull if console else log, 'w') as f:
                    proc = subprocess.Popen(argv, stdout=None if console else f,
                                            stderr=None if console else subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, env=env, start_new_session=True)
                running[name] = (proc, log, time.time())
            time.sleep(0.2)
            for name in [n for n, (proc, *_) in running.items() if proc.poll() is not None]:
                proc, log, ts = running.pop(name)
                done += 1
                ok = proc.returncode == 0
                print(f'   [{label} {done}/{len(jobs)}] {name} {"done" if ok else "FAILED"} in '
                      f'{time.time() - ts:.0f} s (stage {(time.time() - t0) / 60:.1f} min)', flush=True)
                if not ok:
                    failed.append(name)
                    if not console:
                        print(''.join(open(log).readlines()[-15:]), file=sys.stderr)
    finally:
        end_jobs([proc for proc, *_ in running.values()])
    if failed:
        raise SystemExit(f'{label}: {len(failed)} job(s) failed: {failed} '
                         f'(logs in {os.path.dirname(jobs[0][2])})')


def job_threads(args):
    """torch threads of each training / evaluation job: the cores shared out over --jobs."""
    return max(1, (os.cpu_count() or 1) // args.jobs)


def ckpt_step(run_dir):
    """Step of a run's checkpoint, or None when it has none."""
    path = os.path.join(run_dir, 'ckpt.pt')
    if not os.path.exists(path):
        return None
    import train
    return int(train.read_checkpoint(path, keys=('step',), mmap=True)['step'])   # mmap: reads only 'step'


def planned_runs(preset, seeds=None, full_seeds=None):
    """[(textures, variant, seed)] of Table 1: every row over `seeds`, the full method over `full_seeds`."""
    t = preset_part(preset, 'reproduce')
    seeds = t['seeds'] if seeds is None else seeds
    if full_seeds is not None and full_seeds < seeds:
        raise InputError(f'--full-seeds {full_seeds} is fewer than the {seeds} seeds of every row (--seeds). '
                         f'Pass --full-seeds {seeds} or more, or fewer --seeds.')
    full_seeds = max(seeds, t['full_seeds'] if full_seeds is None else full_seeds)
    return [(T, v, s) for T in table1.TEXTURES for v in table1.VARIANTS
            for s in range(full_seeds if v == table1.FULL_METHOD else seeds)]


def grasps_of(args):
    """(grasps of each training set, of each validation set): the flags, else the preset's."""
    sizes = preset_part(args.preset, 'collect')
    return args.train_grasps or sizes['train_grasps'], args.val_grasps or sizes['val_grasps']


def figures_of(args):
    """--figures, else the preset's: seed0, full or none."""
    return args.figures or preset_part(args.preset, 'reproduce')['figures']


def train_steps(args):
    """Steps each run trains for: --steps, else the preset's plan, else train.py's preset default."""
    if args.steps:
        return args.steps
    return preset_part(args.preset, 'reproduce')['steps'] or preset_part(args.preset, 'train')['steps']


# Table 1 with the loss exactly as the paper prints it (--table both): run folder -> train.py flags.
AS_WRITTEN = ('runs_as_written', ['--anchor', 'map', '--reg', 'sum'])


def stage_collect(args, root):
    """Collect the unfinished datasets and texture sheet, one at a time (each with --workers processes)."""
    jobs = collect_jobs(args, root)
    print(f'   {len(DATASETS) + 1 - len(jobs)} of {len(DATASETS) + 1} (the datasets and the texture sheet) '
          f'finished, {len(jobs)} to make', flush=True)
    if jobs:
        run_jobs(jobs, 1, 'collect', console=True)


def train_jobs(args, root, runs, runs_dir='runs', extra=(), todo_only=True):
    """The train.py command of every planned run into ROOT/<runs_dir>/ (extra: train.py flags of every run),
    as jobs; todo_only: only those not trained to the end (with --resume where a checkpoint exists)."""
    steps = train_steps(args)
    threads = job_threads(args)
    jobs = []
    for T, v, seed in runs:
        name = table1.run_name(T, v, seed)
        out = os.path.join(root, runs_dir, name)
        step = ckpt_step(out) if todo_only else None
        if step is not None and step >= steps:
            continue
        argv = [PY, script('train.py'), '--data', os.path.join(root, 'data', f'train{T}'), '--out', out,
                '--preset', args.preset, '--steps', str(steps), '--seed', str(seed),
                '--negatives', table1.VARIANTS[v].negatives,
                '--grasp-place' if table1.VARIANTS[v].grasp_place else '--no-grasp-place',
                '--threads', str(threads), '--quiet', *extra]
        if args.batch_size:
            argv += ['--batch-size', str(args.batch_size)]
        if args.width_div > 1:
            argv += ['--width-div', str(args.width_div)]
        if args.preset == 'paper':
            # Note: 40 000 paper-size samples take 49 GB in RAM, over train.py's default --ram-gb of 8.
            # Each job gets its share of 70 % of the host's memory (one job on a 128 GB host holds the set
            # in RAM); a set that does not fit is memory-mapped from a scratch file in its run folder.
            ram_gb = os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2 ** 30
            argv += ['--ram-gb', f'{0.7 * ram_gb / args.jobs:.1f}']
        if step is not None:
            argv.append('--resume')
        jobs.append((name, argv, os.path.join(root, 'logs', runs_dir, name + '.train.log')))
    return jobs


def stage_train(args, root, runs, runs_dir='runs', extra=()):
    """Train every planned run into ROOT/<runs_dir>/ that is not trained to the end."""
    jobs = train_jobs(args, root, runs, runs_dir, extra)
    print(f'   {len(runs)} runs of {train_steps(args)} steps: {len(runs) - len(jobs)} finished, '
          f'{len(jobs)} to train, {args.jobs} at a time', flush=True)
    if jobs:
        run_jobs(jobs, args.jobs, 'train', args.gpus)


def of_checkpoint(path, ckpt):
    """True when the output `path` was written from the checkpoint `ckpt` as it is now (not older)."""
    return os.path.exists(path) and os.path.exists(ckpt) and os.path.getmtime(path) >= os.path.getmtime(ckpt)


def eval_jobs(args, root, runs, runs_dir='runs', todo_only=True):
    """The offline_eval.py commands of the planned runs of ROOT/<runs_dir>/ (todo_only: of those whose
    evaluation is not of their current checkpoint); the full method's runs also score the floors and their
    untrained encoders. Each group of runs that takes the same flags is split over up to --jobs processes,
    each loading its datasets once."""
    t = preset_part(args.preset, 'reproduce')
    n_val = grasps_of(args)[1]                  # every sample of each validation set
    data = os.path.join(root, 'data')
    groups = {}            # offline_eval.py flags -> the runs that take them
    which = figures_of(args)
    for T, v, seed in runs:
        out = os.path.join(root, runs_dir, table1.run_name(T, v, seed))
        if todo_only and of_checkpoint(os.path.join(out, 'offline_eval.json'), os.path.join(out, 'ckpt.pt')):
            continue
        # figures are diagnostics: seed 0 only (the seeds' plots look alike), and with --figures full
        # only the full method's, to keep it within its time
        figures = not (seed or which == 'none' or (which == 'full' and v != table1.FULL_METHOD)
                       or runs_dir != 'runs')
        # the floors depend only on the data: computed by the full method's runs, which also
        # score their untrained encoders
        flags = (([] if figures else ['--no-figures'])
                 + (['--untrained'] if v == table1.FULL_METHOD else ['--no-floors']))
        groups.setdefault(tuple(flags), []).append(out)
    jobs = []
    for flags, outs in groups.items():
        for k in range(min(args.jobs, len(outs))):
            chunk = outs[k::args.jobs]
            name = '+'.join(os.path.basename(o) for o in chunk)
            argv = [PY, script('offline_eval.py'), '--run', *chunk, '--data', data,
                    '--threads', str(job_threads(args)),
                    '--max-samples', str(n_val), '--figure-samples', str(t['fig_samples']), *flags]
            jobs.append((name, argv,
                         os.path.join(root, 'logs', runs_dir, os.path.basename(chunk[0]) + '.eval.log')))
    return jobs


def table_jobs(root, runs_dir='runs', table='table1', title='Table I, reproduced'):
    """The table1.py command of ROOT/results/<table>.*, and for ROOT/runs claims.py's of claims.md."""
    runs, results, logs = (os.path.join(root, runs_dir), os.path.join(root, 'results'),
                           os.path.join(root, 'logs'))
    jobs = [(table, [PY, script('table1.py'), '--runs', runs, '--out', results, '--name', table,
                     '--title', title],
             os.path.join(logs, table + '.log'))]
    if runs_dir == 'runs':
        jobs.append(('claims', [PY, script('claims.py'), '--runs', runs, '--out', results],
                     os.path.join(logs, 'claims.log')))
    return jobs


def stage_eval(args, root, runs, runs_dir='runs', table='table1', title='Table I, reproduced'):
    """Evaluate every run of ROOT/<runs_dir>/ and build ROOT/results/<table>.* (and claims.md)."""
    jobs = eval_jobs(args, root, runs, runs_dir)
    todo = sum(j[0].count('+') + 1 for j in jobs)
    print(f'   {len(runs)} runs: {len(runs) - todo} evaluated, {todo} to evaluate in {len(jobs)} processes',
          flush=True)
    if jobs:
        run_jobs(jobs, args.jobs, 'eval', args.gpus)
    run_jobs(table_jobs(root, runs_dir, table, title), 1, 'tables')
    results = os.path.join(root, 'results')
    print(open(os.path.join(results, table + '.md')).read(), flush=True)
    if runs_dir != 'runs':
        return
    print(open(os.path.join(results, 'claims.md')).read(), flush=True)
    for T in table1.TEXTURES:   # the full method's diagnostics, next to the table
        best = os.path.join(root, 'runs', table1.run_name(T, table1.FULL_METHOD, 0))
        for src, dst in ((f'heatmaps_val_unseen.png', f'heatmaps_tex{T}_val_unseen.png'),
                         ('pca.png', f'pca_tex{T}.png')):
            if os.path.exists(os.path.join(best, src)):
                shutil.copyfile(os.path.join(best, src), os.path.join(results, dst))


# Kitting runs on the unseen textures (the kitting goals are called there); random and the oracle, blind
# to textures, on val seen (kitting_demo's --state-splits).
KIT_SPLITS = ('val_unseen',)


def kitting_jobs(args, root, todo_only=True):
    """The kitting_demo.py command of the kitting stage, on the 50-texture full method's runs (every seed of
    its row); none with todo_only when kitting.json is of their current checkpoints."""
    runs = [os.path.join(root, 'runs', table1.run_name(T, v, s))
            for T, v, s in planned_runs(args.preset, args.seeds, args.full_seeds)
            if T == 50 and v == table1.FULL_METHOD]
    out = os.path.join(root, 'results', 'kitting')
    if todo_only and all(of_checkpoint(os.path.join(out, 'kitting.json'), os.path.join(r, 'ckpt.pt'))
                         for r in runs):
        return []
    argv = [PY, script('kitting_demo.py'), '--run', *runs, '--out', out, '--quiet',
            '--workers', str(args.jobs), '--splits', *KIT_SPLITS,
            *(['--methods', *args.kit_methods] if args.kit_methods else []),
            '--episodes', str(args.episodes or preset_part(args.preset, 'kitting')['episodes'])]
    return [('kitting', argv, os.path.join(root, 'logs', 'kitting.log'))]


def stage_kitting(args, root):
    jobs = kitting_jobs(args, root)
    if not jobs:
        print(f'   {os.path.join(root, "results", "kitting", "kitting.json")} is up to date; skipped',
              flush=True)
        return
    run_jobs(jobs, 1, 'kitting', args.gpus)


# ----------------------------------------------------------------------------- main

def kitting_methods():
    """kitting_demo.py's (METHODS, DEFAULT_METHODS), imported only when needed: it imports torch."""
    import kitting_demo as KD
    return KD.METHODS, KD.DEFAULT_METHODS


def preset_arg(what, part, key, bound=positive_int):
    """A ReproduceConfig field whose default is the preset's presets.PRESETS[.][part][key] (None until
    resolved), its value checked by `bound` as it is parsed."""
    return arg(None, what, bound=bound, shown=lambda: presets.per_preset(part, key))


# Seeds are planned as a list of runs: a bound keeps a typo (--seeds 99999999999) from filling the memory.
MAX_SEEDS = 100
# The grasps one collect.py dataset holds at its default --shard-size, which the collect commands here keep.
MAX_GRASPS = collect.MAX_SHARDS * collect.CollectConfig.shard_size


@dataclass
class ReproduceConfig:
    """reproduce.py's flags; ROOT/reproduce_config.json holds them resolved (resolved_config)."""
    preset: str = arg('quick', 'quick: the laptop reproduction; paper: the paper\'s scale (GPU); smoke: a '
                               'tiny end-to-end check', choices=lambda: list(presets.PRESETS))
    root: str = arg(None, 'where data/, runs/ and results/ go', shown='runs/<preset>')
    workers: int = arg(os.cpu_count() or 1, 'collection worker processes', bound=positive_int,
                       shown='CPU count')
    steps: int = arg(None, 'training steps per run', bound=positive_int,
                     shown=lambda: ', '.join(f'{n} {p["reproduce"]["steps"] or p["train"]["steps"]}'
                                             for n, p in presets.PRESETS.items()))
    jobs: int = arg(None, 'training / evaluation processes at a time; with N GPUs job i of a stage sees GPU '
                          'i mod N (CUDA_VISIBLE_DEVICES)', bound=positive_int,
                    shown='one per GPU when there are GPUs, else one per CPU core, each with one torch '
                          'thread')
    gpus: list = arg(None, 'GPU ids to hand out to the jobs in turn, none for CPU only', nargs='*',
                     metavar='ID', shown='every visible GPU: CUDA_VISIBLE_DEVICES, else all that torch sees')
    seeds: int = preset_arg(f'seeds of every row of Table 1, 1 to {MAX_SEEDS}', 'reproduce', 'seeds',
                            int_in(1, MAX_SEEDS))
    full_seeds: int = preset_arg(f'seeds of the full method\'s rows, at least --seeds, at most {MAX_SEEDS}',
                                 'reproduce', 'full_seeds', int_in(1, MAX_SEEDS))
    train_grasps: int = preset_arg(f'grasps of each training set, 1 to {MAX_GRASPS}', 'collect',
                                   'train_grasps', int_in(1, MAX_GRASPS))
    val_grasps: int = preset_arg(f'grasps of each validation set, 1 to {MAX_GRASPS}', 'collect', 'val_grasps',
                                 int_in(1, MAX_GRASPS))
    batch_size: int = preset_arg('samples per training step', 'train', 'batch_size')
    episodes: int = preset_arg('kitting goal scenes per condition', 'kitting', 'episodes')
    kit_methods: list = arg(None, 'kitting_demo.py --methods of the kitting stage: a test-only override, '
                                  'like --width-div', nargs='+', choices=lambda: kitting_methods()[0],
                            metavar='METHOD',
                            shown=lambda: 'kitting_demo.py\'s: ' + ' '.join(kitting_methods()[1]))
    width_div: int = arg(1, 'divide every run\'s channels by N (train.py --width-div): a test-only size '
                            'override that keeps the architecture\'s depth and strides', bound=positive_int,
                         shown='1, the preset\'s architecture')
    figures: str = arg(None, 'offline_eval.py heatmap and PCA figures for seed 0 of every row (seed0), only '
                             'of the full method (full), or none (the numbers only)',
                       choices=['seed0', 'full', 'none'],
                       shown=lambda: presets.per_preset('reproduce', 'figures'))
    table: str = arg('ours', 'ours: Table 1 with our loss reading (query anchor, averaged L_reg); both: also '
                             'table1_as_written.*, the 12 variants with the loss as the paper prints it '
                             '(train.py --anchor map --reg sum), into ROOT/runs_as_written',
                     choices=['ours', 'both'])
    print_commands: bool = arg(False, 'print every command of the reproduction, one per line, in stage '
                                      'order, and exit: a cluster\'s scheduler (a Slurm job array, GNU '
                                      'parallel) runs them, each stage\'s commands independent of each '
                                      'other, one stage after the other')


def build_parser():
    """reproduce.py's flags from ReproduceConfig (util.config_parser)."""
    return config_parser(ReproduceConfig, description=__doc__,
                         formatter_class=argparse.RawDescriptionHelpFormatter)


def main(argv=None):
    args = ReproduceConfig(**vars(build_parser().parse_args(argv)))
    args.gpus = visible_gpus() if args.gpus is None else args.gpus
    root = args.root or os.path.join('runs', args.preset)
    runs = planned_runs(args.preset, args.seeds, args.full_seeds)
    args.jobs = args.jobs or (len(args.gpus) if args.gpus else os.cpu_count() or 1)
    check_commands(args, root, runs)
    if args.print_commands:
        for _, title, jobs_of in stages(args, root, runs):
            print(f'# {title}')
            for _, argv, _ in jobs_of(False):
                print(shlex.join(argv))
        return
    with hold_lock(root, 'reproduce.py'):         # its stages and jobs collide with a second one's
        run_stages(args, root, runs)


# The scripts whose flags come from reproduce.py's, each with its build_parser(); and the reproduce.py flag
# behind a flag of theirs where the two names differ.
PARSED = ('collect.py', 'train.py', 'offline_eval.py', 'kitting_demo.py')
SOURCE_FLAGS = {('collect.py', '--grasps'): '--train-grasps / --val-grasps',
                ('train.py', '--seed'): '--seeds / --full-seeds', ('train.py', '--threads'): '--jobs',
                ('offline_eval.py', '--threads'): '--jobs',
                ('offline_eval.py', '--max-samples'): '--val-grasps',
                ('kitting_demo.py', '--workers'): '--jobs', ('kitting_demo.py', '--methods'): '--kit-methods'}


def check_commands(args, root, runs):
    """Parse every command of every stage with its script's own parser before the first stage starts, so
    that a flag a later stage refuses (--episodes 100001: kitting_demo.py takes at most 100000) ends
    reproduce.py at once, in one line naming its own flag, not after hours of collection and training."""
    parsers = {}
    for key, _, jobs_of in stages(args, root, runs):
        for _, argv, _ in jobs_of(False):
            name = os.path.basename(argv[1])
            if name not in PARSED:
                continue
            if name not in parsers:
                parsers[name] = importlib.import_module(name[:-3]).build_parser()
            try:
                parsers[name].parse_args(argv[2:])
            except SystemExit as e:         # util.ArgParser's line: 'prog: argument --flag: what is wrong'
                why = str(e.code).split(': ', 1)[-1]
                flag = re.match(r'argument (--[\w-]+)', why)
                if not flag:                # not a value out of range: a command this script built wrong
                    raise
                ours = SOURCE_FLAGS.get((name, flag[1]), flag[1])
                raise InputError(f'{ours}: the {key} stage would stop at once, {name} refusing its command '
                                 f'({why}); nothing was started. Pass {ours} within that range.') from None


def stages(args, root, runs):
    """[(key, title, jobs(todo_only))] of the reproduction, in order; each stage's jobs are independent."""
    out = [('collect', f'collect the six datasets of Table 1 into {root}/data',
            lambda t: collect_jobs(args, root, t)),
           ('train', f'train the 12 variants of Table 1 into {root}/runs',
            lambda t: train_jobs(args, root, runs, todo_only=t)),
           ('eval', 'offline evaluation of every run', lambda t: eval_jobs(args, root, runs, todo_only=t)),
           ('tables', f'Table 1 and the claims into {root}/results', lambda t: table_jobs(root)),
           ('kitting', f'kitting demo into {root}/results/kitting', lambda t: kitting_jobs(args, root, t))]
    if args.table == 'both':
        d, flags = AS_WRITTEN
        title = 'Table I with the loss as written (--anchor map --reg sum)'
        out += [('train_as_written', f'train the 12 variants with the loss as written into {root}/{d}',
                 lambda t: train_jobs(args, root, runs, d, flags, t)),
                ('eval_as_written', f'offline evaluation of {root}/{d}',
                 lambda t: eval_jobs(args, root, runs, d, t)),
                ('tables_as_written', f'Table 1 as written into {root}/results',
                 lambda t: table_jobs(root, d, 'table1_as_written', title))]
    return out


def resolved_config(args, root, runs):
    """ROOT/reproduce_config.json: every flag with the value the stages use (a preset's default filled in),
    and the runs of Table 1."""
    train_p = preset_part(args.preset, 'train')
    n_train, n_val = grasps_of(args)
    return {**asdict(args), 'root': root, 'steps': train_steps(args), 'train_grasps': n_train,
            'val_grasps': n_val, 'batch_size': args.batch_size or train_p['batch_size'],
            'episodes': args.episodes or preset_part(args.preset, 'kitting')['episodes'],
            'figures': figures_of(args),
            'seeds': args.seeds or preset_part(args.preset, 'reproduce')['seeds'],
            'full_seeds': max(r[2] for r in runs) + 1,
            'kit_methods': args.kit_methods or list(kitting_methods()[1]), 'kit_splits': list(KIT_SPLITS),
            'threads_per_job': job_threads(args),
            'runs': [table1.run_name(*r) for r in runs], 'argv': sys.argv}


def run_stages(args, root, runs):
    """Every stage, into `root` (whose lock the caller holds)."""
    # Note: the runs are independent, so the jobs are one per GPU, else one 1-thread job per core: on 2
    # shared cores a 2-thread step of the tiny model measured 25x slower than a 1-thread one (OpenMP
    # threads waiting on each other).
    if args.gpus:
        print(f'GPUs {", ".join(args.gpus)}: {args.jobs} job(s) at a time, handed the GPUs in turn',
              flush=True)
    else:
        print(f'{args.jobs} job(s) at a time on {os.cpu_count()} CPU cores, {job_threads(args)} torch '
              f'thread(s) each; collection with {args.workers} worker(s)', flush=True)
    write_json(os.path.join(root, 'reproduce_config.json'), resolved_config(args, root, runs))
    times, t_all = {}, time.time()

    def stage(key, title, fn):
        t = time.time()
        print(f'== {title}', flush=True)
        fn()
        times[key] = time.time() - t
        print(f'== {key}: {times[key] / 60:.1f} min', flush=True)

    stage('collect', f'1/4 collect the six datasets of Table 1 into {root}/data',
          lambda: stage_collect(args, root))
    stage('train', f'2/4 train the 12 variants of Table 1 into {root}/runs',
          lambda: stage_train(args, root, runs))
    stage('eval', f'3/4 offline evaluation and Table 1 into {root}/results',
          lambda: stage_eval(args, root, runs))
    stage('kitting', f'4/4 kitting demo into {root}/results/kitting', lambda: stage_kitting(args, root))
    if args.table == 'both':
        d, flags = AS_WRITTEN
        stage('train_as_written', f'5/6 train the 12 variants with the loss as written into {root}/{d}',
              lambda: stage_train(args, root, runs, d, flags))
        stage('eval_as_written', f'6/6 offline evaluation and Table 1 as written into {root}/results',
              lambda: stage_eval(args, root, runs, d, 'table1_as_written', 'Table I with the loss as written '
                                 '(--anchor map --reg sum)'))
    total = time.time() - t_all
    print('\nstage times: ' + ', '.join(f'{k} {v / 60:.1f} min' for k, v in times.items())
          + f'; total {total / 60:.1f} min')
    print(f'datasets:  {root}/data/*  (contact sheets: {root}/data/*/contact_sheet.png; '
          f'texture sheet: {root}/results/textures.png)')
    print(f'runs:      {root}/runs/tex<T>_<variant>_s<seed>/  (config.json, metrics.jsonl, loss.png, '
          f'ckpt.pt, offline_eval.json, heatmaps_<split>.png, pca.png); logs in {root}/logs/')
    print(f'Table 1:   {root}/results/table1.md, table1.csv, table1.tex, table1.png; '
          f'heatmaps_tex<T>_val_unseen.png, pca_tex<T>.png; the paper\'s claims called: claims.md')
    print(f'kitting:   {root}/results/kitting/  (kitting.json, kitting.md, fig2_*.png, kitting_failures.png)')
    if args.table == 'both':
        print(f'as written: {root}/results/table1_as_written.md, .csv, .tex, .png '
              f'(runs in {root}/runs_as_written/)')


if __name__ == '__main__':
    run_main(main)
