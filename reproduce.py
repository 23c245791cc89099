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
Training, evaluation and kitting run as subprocesses (--jobs at a time, their logs in
ROOT/logs/), forked from jobserver.py, which imports torch and the scripts once; a killed run is continued with train.py --resume. A SIGTERM or
Ctrl-C ends the running jobs too, each with what it started; rerun the same
command to resume. One reproduce.py at a time runs in a ROOT (its .lock).

Choices the paper leaves open are marked `# Note:` here and listed in the README (the paper and ours).
"""
import argparse
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass

import claims
import collect
import cost_model
import jobserver
import presets
import table1
import textures
from util import (InputError, arg, config_parser, end_jobs as end_groups, hold_lock, positive_int, read_json,
                  run_main, write_json)

# Datasets of Table 1: name -> (split, training textures, seed). Seeds differ per dataset.
DATASETS = {
    'train10': ('train', 10, 0), 'val_train10': ('val_train', 10, 1),
    'train50': ('train', 50, 2), 'val_train50': ('val_train', 50, 3),
    'val_seen': ('val_seen', 50, 4), 'val_unseen': ('val_unseen', 50, 5),
}


def preset_part(preset, part):
    """The one way this script reads a preset: presets.PRESETS[preset][part] ('collect', 'train',
    'reproduce' (the plan of the runs) or 'kitting'; presets.py explains each entry)."""
    return presets.PRESETS[preset][part]


PY = sys.executable
HERE = os.path.dirname(os.path.abspath(__file__))


def script(name):
    """The path of this folder's script `name`: the jobs run from any current folder."""
    return os.path.join(HERE, name)


def stage_collect(args, root):
    n_train, n_val = grasps_of(args)
    for name, (split, n_tex, seed) in DATASETS.items():
        out = os.path.join(root, 'data', name)
        collect.main(['--out', out, '--split', split, '--textures', str(n_tex), '--seed', str(seed),
                      '--grasps', str(n_train if split == 'train' else n_val), '--workers', str(args.workers),
                      '--preset', args.preset])
    sheet = os.path.join(root, 'results', 'textures.png')
    if not os.path.exists(sheet):       # the paper's texture figure (Fig. 4 of its source)
        textures.write_sheet(sheet)


# ----------------------------------------------------------------------------- subprocess jobs

def visible_gpus():
    """GPU ids that jobs can be given: CUDA_VISIBLE_DEVICES's list when it is set, else 0..N-1 for the N
    GPUs torch sees ([] without CUDA)."""
    env = os.environ.get('CUDA_VISIBLE_DEVICES')
    if env is not None:
        return [g.strip() for g in env.split(',') if g.strip() and g.strip() != '-1']
    import torch
    return [str(i) for i in range(torch.cuda.device_count())]


def check_gpus(gpus):
    """The GPU ids of --gpus (None: every visible one), refused unless torch sees a GPU and each id is visible,
    so that gpus.json never says a GPU ran a job that ran on the CPU."""
    import torch
    have = visible_gpus() if torch.cuda.device_count() else []
    if gpus is None:
        return have
    bad = [g for g in gpus if g not in have]
    if bad:
        raise InputError(f'--gpus {" ".join(gpus)}: ' + (f'no GPU {", ".join(bad)} among the visible ones '
                         f'({", ".join(have)})' if have else 'torch sees no GPU on this host') +
                         '. Pass visible GPU ids, or --gpus with none to run on the CPU.')
    return gpus


def pick_gpu(gpus, busy):
    """The GPU for the next job: a free one (no running job) first, else the least loaded; ties go to
    the earliest in `gpus`, so N jobs on N GPUs get one GPU each and more jobs go round-robin.
    busy: the GPUs of the running jobs (with repeats). None when there is no GPU."""
    if not gpus:
        return None
    return min(gpus, key=lambda g: (busy.count(g), gpus.index(g)))


def run_jobs(jobs, parallel, label, gpus=(), record=None):
    """Run jobs [(name, argv, log path)] with up to `parallel` at a time; one progress line per job.

    Each job is a forked child of jobserver.shared() (torch and the scripts imported once, not per job).
    With `gpus`, each job sees one GPU (CUDA_VISIBLE_DEVICES, chosen by pick_gpu); the GPU of every
    job is printed and, with `record` (a JSON path), stored there as {job: {stage, gpu, seconds, ok}}.
    Every job runs to its end; a failed one is reported with its log's tail and
    the stage stops with an error after the others finished. Leaving early (an exception, a SIGTERM
    or Ctrl-C: util.Stopped) ends the running jobs first, each in its own process group (end_jobs).
    """
    if parallel < 1:
        raise ValueError(f'run_jobs: parallel must be >= 1, got {parallel}')    # else no job ever starts
    gpus = list(gpus)
    todo, running, failed, done, t0 = list(jobs), {}, [], 0, time.time()
    server = jobserver.shared()
    try:
        while todo or running:
            while todo and len(running) < parallel:
                name, argv, log = todo.pop(0)
                os.makedirs(os.path.dirname(log), exist_ok=True)
                gpu = pick_gpu(gpus, [r[3] for r in running.values()])
                env = {} if gpu is None else {'CUDA_VISIBLE_DEVICES': gpu}
                running[name] = (server.start(argv, log, env), log, time.time(), gpu)
            server.pump(0.2)
            for name in [n for n, (job, *_) in running.items() if job.returncode is not None]:
                job, log, ts, gpu = running.pop(name)
                done += 1
                ok = job.returncode == 0
                on = '' if gpu is None else f' on GPU {gpu}'
                print(f'   [{label} {done}/{len(jobs)}] {name} {"done" if ok else "FAILED"}{on} in '
                      f'{time.time() - ts:.0f} s (stage {(time.time() - t0) / 60:.1f} min)', flush=True)
                if record and gpus:
                    rec = read_json(record) if os.path.exists(record) else {}
                    rec[f'{name}.{label}'] = {'stage': label, 'gpu': gpu, 'seconds': round(time.time() - ts, 1),
                                              'ok': ok}
                    write_json(record, rec)
                if not ok:
                    failed.append(name)
                    print(''.join(open(log).readlines()[-15:]), file=sys.stderr)
    finally:
        end_jobs(running)
    if failed:
        raise SystemExit(f'{label}: {len(failed)} job(s) failed: {failed} (logs in {os.path.dirname(jobs[0][2])})')


def job_threads(args):
    """torch threads of each training / evaluation job: the cores shared out over --jobs."""
    return max(1, (os.cpu_count() or 1) // args.jobs)


def end_jobs(running, grace_s=10):
    """Stop the jobs still in `running` {name: (Job, ...)} with their process groups (util.end_jobs:
    SIGTERM, then SIGKILL after grace_s). A train.py job keeps its last checkpoint, so a rerun resumes it."""
    end_groups([job for job, *_ in running.values()], grace_s)


def host_ram_gb():
    return os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2 ** 30


def gpu_record(root):
    """Where run_jobs records which GPU ran which job (only when there are GPUs)."""
    return os.path.join(root, 'runs', 'gpus.json')


def ckpt_step(run_dir):
    """Step of a run's checkpoint, or None when it has none."""
    path = os.path.join(run_dir, 'ckpt.pt')
    if not os.path.exists(path):
        return None
    import checkpoint
    return int(checkpoint.read_checkpoint(path, keys=('step',), mmap=True)['step'])   # mmap: reads only 'step'


def planned_runs(preset, seeds=None, full_seeds=None):
    """[(textures, variant, seed)] of Table 1: every row over `seeds`, the full method over `full_seeds`."""
    t = preset_part(preset, 'reproduce')
    seeds = t['seeds'] if seeds is None else seeds
    if full_seeds is not None and full_seeds < seeds:
        raise InputError(f'--full-seeds {full_seeds} is fewer than the {seeds} seeds of every row (--seeds). Pass '
                         f'--full-seeds {seeds} or more, or fewer --seeds.')
    full_seeds = max(seeds, t['full_seeds'] if full_seeds is None else full_seeds)
    return [(T, v, s) for T in table1.TEXTURES for v in table1.VARIANTS
            for s in range(full_seeds if v == table1.FULL_METHOD else seeds)]


def grasps_of(args):
    """(grasps of each training set, of each validation set): --train-grasps / --val-grasps, else the preset's."""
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


def stage_train(args, root, runs, runs_dir='runs', extra=()):
    """Train every planned run into ROOT/<runs_dir>/ (extra: train.py flags of every run)."""
    steps = train_steps(args)
    threads = job_threads(args)
    jobs, n_done = [], 0
    for T, v, seed in runs:
        name = table1.run_name(T, v, seed)
        out = os.path.join(root, runs_dir, name)
        step = ckpt_step(out)
        if step is not None and step >= steps:
            n_done += 1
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
            # in RAM); a set that does not fit streams from disk with the job's share of the cores.
            argv += ['--ram-gb', f'{0.7 * host_ram_gb() / args.jobs:.1f}', '--workers', str(threads)]
        if step is not None:
            argv.append('--resume')
        jobs.append((name, argv, os.path.join(root, 'logs', runs_dir, name + '.train.log')))
    print(f'   {len(runs)} runs of {steps} steps: {n_done} finished, {len(jobs)} to train, {args.jobs} at a time',
          flush=True)
    if jobs:
        run_jobs(jobs, args.jobs, 'train', args.gpus, gpu_record(root))


def of_checkpoint(path, ckpt):
    """True when the output `path` was written from the checkpoint `ckpt` as it is now (both exist, path
    not older)."""
    return os.path.exists(path) and os.path.exists(ckpt) and os.path.getmtime(path) >= os.path.getmtime(ckpt)


def eval_current(run_dir):
    """True when the run's offline_eval.json is of its current checkpoint."""
    return of_checkpoint(os.path.join(run_dir, 'offline_eval.json'), os.path.join(run_dir, 'ckpt.pt'))


def stage_eval(args, root, runs, runs_dir='runs', table='table1', title='Table I, reproduced'):
    """Evaluate every run of ROOT/<runs_dir>/ and build ROOT/results/<table>.*; the full method's
    runs also score their untrained encoders (a floor of the table)."""
    t = preset_part(args.preset, 'reproduce')
    n_val = grasps_of(args)[1]                  # every sample of each validation set
    data = os.path.join(root, 'data')
    results = os.path.join(root, 'results')
    groups, n_done = {}, 0            # offline_eval.py flags -> the runs that take them
    which = figures_of(args)
    for T, v, seed in runs:
        out = os.path.join(root, runs_dir, table1.run_name(T, v, seed))
        if eval_current(out):
            n_done += 1
            continue
        # figures are diagnostics: seed 0 only (the seeds' plots look alike), and with --figures full
        # only the full method's, to keep it within its time
        figures = not (seed or which == 'none' or (which == 'full' and v != table1.FULL_METHOD) or runs_dir != 'runs')
        # the floors depend only on the data: computed by the full method's runs, which also
        # score their untrained encoders
        flags = ([] if figures else ['--no-figures']) + (['--untrained'] if v == table1.FULL_METHOD else ['--no-floors'])
        groups.setdefault(tuple(flags), []).append(out)
    jobs = []
    for flags, outs in groups.items():   # each group in up to --jobs processes, each loading its datasets once
        for k in range(min(args.jobs, len(outs))):
            chunk = outs[k::args.jobs]
            name = '+'.join(os.path.basename(o) for o in chunk)
            argv = [PY, script('offline_eval.py'), '--run', *chunk, '--data', data, '--threads', str(job_threads(args)),
                    '--max-samples', str(n_val), '--figure-samples', str(t['fig_samples']), *flags]
            jobs.append((name, argv, os.path.join(root, 'logs', runs_dir, os.path.basename(chunk[0]) + '.eval.log')))
    print(f'   {len(runs)} runs: {n_done} evaluated, {len(runs) - n_done} to evaluate in {len(jobs)} processes',
          flush=True)
    if jobs:
        run_jobs(jobs, args.jobs, 'eval', args.gpus, gpu_record(root))
    records = table1.load_evals(os.path.join(root, runs_dir))       # read once, for the table and the claims
    rows, floors = table1.build(os.path.join(root, runs_dir), results, name=table, title=title, records=records)
    print(table1.to_markdown(rows, floors, title), flush=True)
    if runs_dir != 'runs':
        return
    print(claims.build(os.path.join(root, runs_dir), results, records), flush=True)     # results/claims.md
    for T in table1.TEXTURES:   # the full method's diagnostics, next to the table
        best = os.path.join(root, 'runs', table1.run_name(T, table1.FULL_METHOD, 0))
        for src, dst in ((f'heatmaps_val_unseen.png', f'heatmaps_tex{T}_val_unseen.png'), ('pca.png', f'pca_tex{T}.png')):
            if os.path.exists(os.path.join(best, src)):
                shutil.copyfile(os.path.join(best, src), os.path.join(results, dst))


# Kitting runs on the unseen textures (the kitting goals are called there); random and the oracle, blind
# to textures, on val seen (kitting_demo's --state-splits).
KIT_SPLITS = ('val_unseen',)


def kitting_runs(args, root):
    """(the runs kitting uses: the 50-texture full method, every seed of its row; the output folder)."""
    return ([os.path.join(root, 'runs', table1.run_name(T, v, s))
             for T, v, s in planned_runs(args.preset, args.seeds, args.full_seeds) if T == 50 and v == table1.FULL_METHOD],
            os.path.join(root, 'results', 'kitting'))


def kitting_current(args, root):
    """True when results/kitting/kitting.json is of the current checkpoints of kitting's runs."""
    runs, out = kitting_runs(args, root)
    return all(of_checkpoint(os.path.join(out, 'kitting.json'), os.path.join(r, 'ckpt.pt')) for r in runs)


def stage_kitting(args, root):
    runs, out = kitting_runs(args, root)
    if kitting_current(args, root):
        print(f'   {os.path.join(out, "kitting.json")} is up to date; skipped', flush=True)
        return
    argv = [PY, script('kitting_demo.py'), '--run', *runs, '--out', out, '--quiet', '--workers', str(args.jobs),
            '--splits', *KIT_SPLITS] + (['--methods', *args.kit_methods] if args.kit_methods else [])
    argv += ['--episodes', str(args.episodes or preset_part(args.preset, 'kitting')['episodes'])]
    run_jobs([('kitting', argv, os.path.join(root, 'logs', 'kitting.log'))], 1, 'kitting', args.gpus,
             gpu_record(root))


# ----------------------------------------------------------------------------- the plan and its time

def plan(args, root, runs):
    """What is left to do (cost_model.Work) and its expected seconds per stage: {stage: (what, seconds)}, from
    one measured training step and one collected episode on this host (cost_model.py)."""
    sizes = preset_part(args.preset, 'collect')
    n_train, n_val = grasps_of(args)
    todo = {name: n_train if split == 'train' else n_val for name, (split, _, _) in DATASETS.items()
            if not os.path.exists(os.path.join(root, 'data', name, 'contact_sheet.png'))}
    steps = train_steps(args)

    def left(runs_dir):       # the runs of ROOT/<runs_dir> still to train, and those still to evaluate
        dirs = [os.path.join(root, runs_dir, table1.run_name(*r)) for r in runs]
        return (sum((ckpt_step(d) or 0) < steps for d in dirs),
                sum(not eval_current(d) for d in dirs))
    import kitting_demo as KD                                   # its default conditions: the state methods
    n_runs = len(kitting_runs(args, root)[0])                   # on val seen, the rest on KIT_SPLITS, learned per run
    n_cond = sum(1 if m in KD.STATE_METHODS else len(KIT_SPLITS) * (n_runs if m in KD.LEARNED else 1)
                 for m in args.kit_methods or KD.DEFAULT_METHODS)
    n_train_left, n_eval_left = left('runs')
    work = cost_model.Work(runs=len(runs), datasets=len(todo), grasps=sum(todo.values()), train_runs=n_train_left,
                           eval_runs=n_eval_left, steps=steps,
                           batch=args.batch_size or preset_part(args.preset, 'train')['batch_size'],
                           n_train=n_train, n_val=n_val, kit_conditions=0 if kitting_current(args, root) else n_cond,
                           episodes=args.episodes or preset_part(args.preset, 'kitting')['episodes'],
                           as_written=left(AS_WRITTEN[0]) if args.table == 'both' else None,
                           figures=figures_of(args) != 'none')
    parallel = min(args.workers, os.cpu_count() or 1)
    step_s = cost_model.measure_step_s(args.preset, args.batch_size, job_threads(args), args.width_div)
    sample_s, load_s = cost_model.measure_sample_s(args.preset)
    return cost_model.stage_seconds(work, step_s, sample_s, load_s, args.jobs, parallel,
                                    shared=not args.gpus and max(parallel, args.jobs) > 1,
                                    image_size=sizes['image_size'])


def print_plan(args, root, runs):
    """Print the plan and its expected time before the first stage."""
    p = plan(args, root, runs)
    print('plan, measured on this host (one training step, one collected episode):', flush=True)
    for stage, (what, s) in p.items():
        print(f'   {stage:10s} ~{s / 60:5.1f} min   {what}', flush=True)
    print(f'   {"total":10s} ~{sum(s for _, s in p.values()) / 60:5.1f} min', flush=True)


# ----------------------------------------------------------------------------- main

def kitting_methods():
    """kitting_demo.py's (METHODS, DEFAULT_METHODS), imported only when needed: it imports torch."""
    import kitting_demo as KD
    return KD.METHODS, KD.DEFAULT_METHODS


def preset_arg(what, part, key):
    """A ReproduceConfig field whose default is the preset's presets.PRESETS[.][part][key] (None until resolved)."""
    return arg(None, what, bound=positive_int, shown=lambda: presets.per_preset(part, key))


@dataclass
class ReproduceConfig:
    """reproduce.py's flags; ROOT/reproduce_config.json holds them resolved (resolved_config)."""
    preset: str = arg('quick', 'quick: the laptop reproduction; paper: the paper\'s scale (GPU); smoke: a tiny '
                               'end-to-end check', choices=lambda: list(presets.PRESETS))
    root: str = arg(None, 'where data/, runs/ and results/ go', shown='runs/<preset>')
    workers: int = arg(os.cpu_count() or 1, 'collection worker processes', bound=positive_int, shown='CPU count')
    steps: int = arg(None, 'training steps per run', bound=positive_int,
                     shown=lambda: ', '.join(f'{n} {p["reproduce"]["steps"] or p["train"]["steps"]}'
                                             for n, p in presets.PRESETS.items()))
    jobs: int = arg(None, 'training / evaluation processes at a time; with GPUs each job gets its own '
                          '(CUDA_VISIBLE_DEVICES), round-robin when there are more jobs than GPUs', bound=positive_int,
                    shown='one per GPU when there are GPUs, else one per CPU core, each with one torch thread')
    gpus: list = arg(None, 'GPU ids to spread the jobs over, none for CPU only', nargs='*', metavar='ID',
                     shown='every visible GPU: CUDA_VISIBLE_DEVICES, else all that torch sees')
    seeds: int = preset_arg('seeds of every row of Table 1', 'reproduce', 'seeds')
    full_seeds: int = preset_arg('seeds of the full method\'s rows, at least --seeds', 'reproduce', 'full_seeds')
    train_grasps: int = preset_arg('grasps of each training set', 'collect', 'train_grasps')
    val_grasps: int = preset_arg('grasps of each validation set', 'collect', 'val_grasps')
    batch_size: int = preset_arg('samples per training step', 'train', 'batch_size')
    episodes: int = preset_arg('kitting goal scenes per condition', 'kitting', 'episodes')
    kit_methods: list = arg(None, 'kitting_demo.py --methods of the kitting stage: a test-only override, like '
                                  '--width-div', nargs='+', choices=lambda: kitting_methods()[0], metavar='METHOD',
                            shown=lambda: 'kitting_demo.py\'s: ' + ' '.join(kitting_methods()[1]))
    width_div: int = arg(1, 'divide every run\'s channels by N (train.py --width-div): a test-only size override '
                            'that keeps the architecture\'s depth and strides', bound=positive_int,
                         shown='1, the preset\'s architecture')
    figures: str = arg(None, 'offline_eval.py heatmap and PCA figures for seed 0 of every row (seed0), only of the '
                             'full method (full), or none (the numbers only)', choices=['seed0', 'full', 'none'],
                       shown=lambda: presets.per_preset('reproduce', 'figures'))
    table: str = arg('ours', 'ours: Table 1 with our loss reading (query anchor, averaged L_reg); both: also '
                             'table1_as_written.*, the 12 variants with the loss as the paper prints it (train.py '
                             '--anchor map --reg sum), into ROOT/runs_as_written', choices=['ours', 'both'])


def build_parser():
    """reproduce.py's flags from ReproduceConfig (util.config_parser)."""
    return config_parser(ReproduceConfig, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)


def main(argv=None):
    args = ReproduceConfig(**vars(build_parser().parse_args(argv)))
    args.gpus = check_gpus(args.gpus)
    root = args.root or os.path.join('runs', args.preset)
    runs = planned_runs(args.preset, args.seeds, args.full_seeds)
    with hold_lock(root, 'reproduce.py'):         # its stages and jobs collide with a second one's
        run_stages(args, root, runs)


def resolved_config(args, root, runs):
    """ROOT/reproduce_config.json: every flag with the value the stages use (a preset's default filled in),
    and the runs of Table 1."""
    train_p = preset_part(args.preset, 'train')
    n_train, n_val = grasps_of(args)
    return {**asdict(args), 'root': root, 'steps': train_steps(args), 'train_grasps': n_train, 'val_grasps': n_val,
            'batch_size': args.batch_size or train_p['batch_size'],
            'episodes': args.episodes or preset_part(args.preset, 'kitting')['episodes'],
            'figures': figures_of(args),
            'seeds': args.seeds or preset_part(args.preset, 'reproduce')['seeds'],
            'full_seeds': max(r[2] for r in runs) + 1,
            'kit_methods': args.kit_methods or list(kitting_methods()[1]), 'kit_splits': list(KIT_SPLITS),
            'threads_per_job': job_threads(args),
            'runs': [table1.run_name(*r) for r in runs], 'argv': sys.argv}


def run_stages(args, root, runs):
    """The plan, then every stage, into `root` (whose lock the caller holds)."""
    # Note: the runs are independent, so the jobs are one per GPU, else one 1-thread job per core: on 2
    # shared cores a 2-thread step of the tiny model measured 25x slower than a 1-thread one (OpenMP
    # threads waiting on each other).
    args.jobs = args.jobs or (len(args.gpus) if args.gpus else os.cpu_count() or 1)
    if args.gpus:
        print(f'GPUs {", ".join(args.gpus)}, {args.jobs} job(s) at a time, each on its own GPU while there are '
              f'enough; which GPU ran what: {gpu_record(root)}', flush=True)
    else:
        print(f'{args.jobs} job(s) at a time on {os.cpu_count()} CPU cores, {job_threads(args)} torch thread(s) each; '
              f'collection with {args.workers} worker(s)', flush=True)
    write_json(os.path.join(root, 'reproduce_config.json'), resolved_config(args, root, runs))
    print_plan(args, root, runs)
    times, t_all = {}, time.time()

    def stage(key, title, fn):
        t = time.time()
        print(f'== {title}', flush=True)
        fn()
        times[key] = time.time() - t
        print(f'== {key}: {times[key] / 60:.1f} min', flush=True)

    stage('collect', f'1/4 collect the six datasets of Table 1 into {root}/data', lambda: stage_collect(args, root))
    stage('train', f'2/4 train the 12 variants of Table 1 into {root}/runs', lambda: stage_train(args, root, runs))
    stage('eval', f'3/4 offline evaluation and Table 1 into {root}/results', lambda: stage_eval(args, root, runs))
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
    print(f'runs:      {root}/runs/tex<T>_<variant>_s<seed>/  (config.json, metrics.jsonl, loss.png, ckpt.pt, '
          f'offline_eval.json, heatmaps_<split>.png, pca.png); logs in {root}/logs/')
    print(f'Table 1:   {root}/results/table1.md, table1.csv, table1.tex, table1.png; '
          f'heatmaps_tex<T>_val_unseen.png, pca_tex<T>.png; the paper\'s claims called: claims.md')
    print(f'kitting:   {root}/results/kitting/  (kitting.json, kitting.md, fig2_*.png, kitting_failures.png)')
    if args.table == 'both':
        print(f'as written: {root}/results/table1_as_written.md, .csv, .tex, .png (runs in {root}/runs_as_written/)')


if __name__ == '__main__':
    run_main(main)
