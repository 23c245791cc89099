"""Goal-conditioned kitting with frozen pixel embeddings (Devin et al., Sec. III, Sec. IV-B, Fig. 2): the CLI.

A condition is a method on one texture split's scenes; every method sees the same scenes, every split the
same layouts. Each scene runs under two protocols: single (one step; the kit holds n_pre = episode mod
--goal-boxes goal boxes) and multi (from an empty kit, until the policy says the kit is done or
--goal-boxes + 2 steps). docs/kitting.md describes the methods, scenes and success tests.

    python kitting_demo.py --run runs/quick/runs/tex50_full_gamma_gp_s0 --out results/kitting
    python kitting_demo.py --run RUN --out OUT --episodes 1 --first-episode 7   # replay episode 7

Outputs in OUT: config.json, kitting.json (config, per-condition summary with 95% CIs, every episode's
record), kitting.md (the table), fig2_<condition>.png, kitting_failures.png.
"""
import argparse
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass
import multiprocessing as mp

import torch

import kitting as KT
import kitting_baselines as KB
import kitting_report as KR
import kitting_scenes as KS
import model
import offline_eval as OE
import presets
import sim
import textures
from train import load_checkpoint
from util import (ArgParser, InputError, Progress, as_pool_worker, atomic_write_bytes, fail,
                  float_in, int_in, nonneg_int, positive_int, read_json, run_main, thread_count, unique_names,
                  write_json)

# Methods (a condition is method_split). *_eq2: Eq. 1 / Eq. 2 (the paper); *_yaw: the pose step (ours);
# each next one adds a depth reading (kitting.Reading, ours) to the one before: *_outline, *_level, *_shape,
# *_objects, *_stop, *_cover, *_undo. colour: Table 1's colour match through the same equations;
# untrained: the encoders at initialisation; random; oracle: simulator state (every goal reachable).
READINGS = {'outline': dict(outline=True), 'level': dict(outline=True, level=True),
            'shape': dict(outline=True, level=True, shape=True),
            'objects': dict(outline=True, level=True, shape=True, objects=True)}
READINGS['stop'] = dict(READINGS['objects'], stop=True)
READINGS['cover'] = dict(READINGS['stop'], cover=True)
READINGS['undo'] = dict(READINGS['cover'], undo=True)
METHODS = ('random', 'colour_eq2', 'colour_objects', 'colour_cover', 'colour_undo', 'untrained_objects',
           'untrained_cover', 'untrained_undo', 'learned_eq2', 'learned_yaw', 'learned_outline',
           'learned_level', 'learned_shape', 'learned_objects', 'learned_stop', 'learned_cover',
           'learned_undo', 'oracle')
DEFAULT_METHODS = METHODS
LEARNED = tuple(m for m in METHODS if m.startswith('learned_'))     # need --run
STATE_METHODS = ('random', 'oracle')                       # blind to textures: --state-splits
EPISODES = presets.PRESETS['quick']['kitting']['episodes']  # goal scenes per condition
COLOUR_PATCHES = tuple(f'{pw}x{pb}' for pw, pb in OE.COLOUR_PATCHES)
COLOUR_CHOICES = ('auto',) + COLOUR_PATCHES + tuple(f'{sp}:{p}' for sp in ('rgb',) + OE.NORMALISED
                                                    for p in COLOUR_PATCHES)
QUICK_SIZES = presets.PRESETS['quick']['collect']            # image sizes without --run (load_runs)


def multiple_of(step, lo, hi):
    """argparse type: an int in [lo, hi] that is a multiple of `step`."""
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            v = None
        if v is None or v % step or not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f'must be a multiple of {step} in [{lo}, {hi}], got {text!r}')
        return v
    return parse


def build_parser():
    p = ArgParser(prog='kitting_demo.py', description=__doc__,
                  formatter_class=argparse.RawDescriptionHelpFormatter)
    add = p.add_argument
    textures.add_texture_args(p)
    add('--run', nargs='*', default=[], metavar='RUN',
        help='train.py run folder(s) (RUN/ckpt.pt) or checkpoint file(s) to evaluate as "learned"; the first '
             'fixes the image sizes, the untrained architecture and the colour match (default: none, only '
             'the baselines)')
    add('--out', required=True, help='output folder for kitting.json, kitting.md, fig2_*.png (required)')
    add('--episodes', type=int_in(1, 100_000), default=EPISODES,
        help=f'goal scenes per condition, each run once per protocol (default: {EPISODES}, quick\'s)')
    add('--first-episode', type=nonneg_int, default=0,
        help='index of the first episode; with --episodes 1 it replays one episode (default: 0)')
    add('--seed', type=int_in(0, 10**9), default=0, help='scene seed; the reported scenes: 0 (default: 0)')
    add('--goal-boxes', '--K', type=int_in(1, KS.MAX_GOAL_BOXES), default=3, metavar='N',
        help=f'goal boxes per scene, 1..{KS.MAX_GOAL_BOXES} (default: 3)')
    add('--distractors', '--M', type=int_in(0, KS.MAX_DISTRACTORS), default=3, metavar='N',
        help=f'distractors in the parts bin, 0..{KS.MAX_DISTRACTORS} (default: 3)')
    add('--tol', type=float_in(0, 0.1, lo_open=True), default=KS.PLACE_TOL,
        help=f'place tolerance in metres, object centre to goal centre (default: {KS.PLACE_TOL})')
    add('--methods', nargs='+', choices=METHODS, metavar='METHOD',
        help='methods to run, of: ' + ' '.join(METHODS) + '; learned_* need --run (default: all, the learned '
             'ones only with --run)')
    add('--splits', nargs='+', choices=KS.KIT_SPLITS, default=['val_seen', 'val_unseen'],
        help='texture pools of the scenes, each with the same layouts (default: val_seen val_unseen)')
    add('--state-splits', nargs='+', choices=KS.KIT_SPLITS, default=['val_seen'],
        help='splits of random and oracle, which do not look at the textures (default: val_seen)')
    add('--n-theta', type=int_in(1, 360), default=KT.N_THETA,
        help=f'yaw bins of the pose step over 360 deg (default: {KT.N_THETA})')
    add('--stop-tau', type=float_in(0, 10), default=KT.STOP_TAU,
        help='*_stop, *_cover: stop when the best parts face\'s Eq. 1 score is under this share of a goal '
             f'box\'s against the empty kit (kitting_geometry.stop_scale) (default: {KT.STOP_TAU})')
    add('--undo-tau', type=float_in(-1, 1), default=KT.UNDO_TAU,
        help='*_undo: undo a place whose goal face in the kit matches the goal under this cosine '
             f'(kitting_geometry.place_match) (default: {KT.UNDO_TAU})')
    add('--colour-patch', choices=COLOUR_CHOICES, default='auto', metavar='SPACE:PWxPB',
        help='the colour match: a colour space (rgb, ' + ', '.join(OE.NORMALISED) + ') and the patch pair, '
             'wrist px x bin px; PWxPB alone is rgb; auto: the first run\'s strongest on Val Train, else '
             f'{KB.COLOUR_PATCH} (default: auto)')
    add('--textures', type=positive_int, default=50, help='training pool size, --splits train (default: 50)')
    for flag, what, step, hi in (('--image-size', 'bin', 64, 1024), ('--wrist-size', 'wrist', 16, 512)):
        add(flag, type=multiple_of(step, step, hi), help=f'{what} image px without --run, a multiple of '
            f"{step} (default: the checkpoint's, else {QUICK_SIZES[flag[2:].replace('-', '_')]})")
    add('--texture-size', type=int_in(8, 1024),
        help=f"texture px (default: the run's dataset's, else {QUICK_SIZES['texture_size']})")
    add('--fig-rows', type=int_in(0, 20), default=4, help='Fig. 2 rows per condition (default: 4)')
    # one torch thread by default: the embeddings (so every argmax) do not depend on the core count.
    add('--threads', type=thread_count, default=1, help="torch threads per process, 0: torch's (default: 1)")
    add('--workers', type=int_in(1, 64), default=1,
        help='processes running the scenes; the same results for any number (default: 1)')
    add('--quiet', action='store_true', help='no progress bar')
    return p


def check_config(ap, a):
    """The checks of flags that only fail together, before any run is loaded; -> the methods to run."""
    methods = a.methods or [m for m in DEFAULT_METHODS if a.run or m not in LEARNED]
    if any(m in LEARNED for m in methods) and not a.run:
        ap.error('argument --methods: ' + ' / '.join(LEARNED) + ' need --run RUN')
    try:
        textures.pool_from_args(a, 'train', a.textures)
    except InputError:
        raise                       # it names its own flag: --texture-dir, --train-classes, --heldout-classes
    except ValueError as e:
        ap.error(f'argument --textures: {e}')
    n_boxes = a.goal_boxes + a.distractors      # each box wears its own texture (sim.drop_textures)
    for sp in sorted({sp for m in methods for sp in (a.state_splits if m in STATE_METHODS else a.splits)}):
        n_pool = len(textures.pool_from_args(a, sp, a.textures))
        if n_pool < n_boxes:
            ap.error(f'argument --goal-boxes/--distractors: the {sp} texture pool holds {n_pool} textures, '
                     f'fewer than the --goal-boxes {a.goal_boxes} + --distractors {a.distractors} = '
                     f'{n_boxes} boxes of a scene. Pass a smaller --goal-boxes or --distractors'
                     + (', or a larger --textures' if sp == 'train' else '') + '.')
    return methods


# ----------------------------------------------------------------------------- runs, cell, policies

def checkpoint_path(run):
    return os.path.join(run, 'ckpt.pt') if os.path.isdir(run) else run


def run_folder(run):
    """The run folder of --run RUN (a folder, RUN/ckpt.pt, or a file by its stem): it names conditions."""
    run = os.path.normpath(run)
    if os.path.isdir(run):
        return run
    return os.path.dirname(run) or '.' if os.path.basename(run) == 'ckpt.pt' else os.path.splitext(run)[0]


def run_texture_size(ckpt):
    """texture_size of the dataset a checkpoint was trained on, if its config.json is readable."""
    data = ckpt.get('config', {}).get('data')
    path = os.path.join(data, 'config.json') if data else None
    meta = read_json(path) if path and os.path.exists(path) else {}
    if not isinstance(meta, dict):
        raise InputError(f'{path}: not a collect.py config (a JSON {type(meta).__name__}), read for the '
                         f'run\'s texture size. Restore it, or pass --texture-size.')
    return meta.get('texture_size')


def load_runs(runs, image_size=None, wrist_size=None, texture_size=None):
    """The nets of --run {condition suffix: net}, the model config of every method's maps (the first
    run's, else quick's) and the sizes (image, wrist, texture px): the checkpoint's, the flags', quick's."""
    nets, first = {}, None
    names = unique_names([run_folder(r) for r in runs])           # one condition, and one fig2_*.png, per run
    for run, name in zip(runs, names):
        net, ckpt = load_checkpoint(checkpoint_path(run))
        nets['' if len(runs) == 1 else '-' + name] = net
        first = first or (net, ckpt)
    if first:
        net, ckpt = first
        given = {'--image-size': (image_size, net.cfg.image_size[0]),
                 '--wrist-size': (wrist_size, net.cfg.wrist_size[0])}
        bad = [f'{flag} {g} but the checkpoint is built for {c}'
               for flag, (g, c) in given.items() if g and g != c]
        if bad:   # e.g. quick sizes with a paper-preset checkpoint
            raise SystemExit(f'kitting_demo.py: {checkpoint_path(runs[0])} ({ckpt["config"]["preset"]} '
                             'preset) does not fit: ' + '; '.join(bad) + '. Leave the sizes out to use the '
                             'checkpoint\'s.')
        image_size, wrist_size = net.cfg.image_size[0], net.cfg.wrist_size[0]
        texture_size = texture_size or run_texture_size(ckpt)
    sizes = (image_size or QUICK_SIZES['image_size'], wrist_size or QUICK_SIZES['wrist_size'],
             texture_size or QUICK_SIZES['texture_size'])
    bin_wh, wrist_wh = sim.bin_image_shape(sizes[0]), (sizes[1], sizes[1])
    for name, net in nets.items():
        try:
            model.check_fits(net.cfg, bin_wh, wrist_wh)
        except ValueError as e:   # runs of different presets in one call
            raise SystemExit(f'kitting_demo.py: --run {name} does not fit the first run\'s sizes: {e}')
    mcfg = first[0].cfg if first else model.model_config('quick', image_size=bin_wh, wrist_size=wrist_wh)
    return nets, mcfg, sizes


@dataclass(frozen=True)
class Job:
    """Everything a process needs to build its cell and policies and run scenes (picklable)."""
    settings: KS.KitSettings
    conditions: tuple          # (condition name, method, --run suffix, split), in report order
    runs: tuple                # (--run suffix, checkpoint path) of every --run
    model_config: dict         # the maps' architecture (the untrained encoders')
    sizes: tuple               # image, wrist, texture px
    splits: tuple              # texture pools the cell holds, in KIT_SPLITS order
    args: argparse.Namespace   # the flags
    colour_patch: str


def build_cell(job):
    """One Cell with the textures of every split of the job. -> (cell, {split: texture ids})."""
    pool, tex_ids, a = [], {}, job.args
    for sp in job.splits:
        refs = textures.pool_from_args(a, sp, a.textures)
        tex_ids[sp] = list(range(len(pool), len(pool) + len(refs)))
        pool += refs
    images = [textures.load_texture(r, job.sizes[2], a.texture_dir) for r in pool]
    return sim.Cell(images, job.sizes[0], job.sizes[1]), tex_ids


def make_policy(method, cell, job, nets, untrained, suffix):
    """The kitting.Policy of one method (for learned ones: the net of --run `suffix`)."""
    s = job.model_config['out_stride']
    rule = method.split('_', 1)[-1]                       # eq2, yaw, or a READINGS key
    pose = KT.PoseStep(cell.cams['place'], cell.wrist_cam, job.args.n_theta) if rule == 'yaw' else None
    cams = dict(parts_cam=cell.cams['grasp'], goal_cam=cell.cams['place'], wrist_cam=cell.wrist_cam)
    reading = KT.Reading(**cams, tau=job.args.stop_tau, undo_tau=job.args.undo_tau, **READINGS[rule]) \
        if rule in READINGS else None
    if method == 'random':
        return KB.RandomPolicy(cell)
    if method == 'oracle':
        return KB.OraclePolicy()
    if method.startswith('colour'):
        return KB.colour_policy(s, job.colour_patch, pose, reading)
    if method.startswith('untrained'):
        return KT.EmbeddingPolicy(*KT.encoder_embedders(untrained), s, pose=pose, reading=reading)
    return KT.EmbeddingPolicy(*KT.encoder_embedders(nets[suffix]), s, pose=pose, reading=reading)


# --------------------------------------------------------------------------- scenes, in one or more processes
_worker = {}


def _init_worker(job, pool=True):
    """Build this process's cell and policies (a pool worker, or the main process with --workers 1);
    a pool worker ends with its parent (util.as_pool_worker)."""
    if pool:               # PyBullet prints to fd 1 without newlines; keep it off the output
        as_pool_worker()
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
    if job.args.threads:
        torch.set_num_threads(job.args.threads)
    cell, tex_ids = build_cell(job)
    nets = {sfx: load_checkpoint(path)[0] for sfx, path in job.runs}
    torch.manual_seed(job.settings.seed)
    untrained = model.PixelEmbedder(model.ModelConfig(**job.model_config))
    policies = {name: make_policy(m, cell, job, nets, untrained, sfx) for name, m, sfx, _ in job.conditions}
    _worker.update(job=job, cell=cell, tex_ids=tex_ids, policies=policies)


def _run_task(task):
    """One scene (split, episode, figure) under both protocols for every condition on its split.
    -> {'scene_cpu_seconds': s, condition: ([single, multi] EpisodeRecord, Fig. 2 row or None, CPU-s)}."""
    split, episode, figure = task
    job, cell = _worker['job'], _worker['cell']
    out, scene_cpu = {}, 0.0
    for protocol in KS.PROTOCOL_CODES:
        c0 = time.process_time()
        scene = KS.build_scene(cell, split, _worker['tex_ids'][split], job.settings, episode, protocol)
        scene_cpu += time.process_time() - c0
        for name, _, _, sp in job.conditions:
            if sp != split:
                continue
            c0 = time.process_time()
            rec, views = KT.run_episode(cell, _worker['policies'][name], scene, job.settings,
                                        figure=figure and protocol == 'single')
            row = (rec, scene.I_goal, views) if figure and protocol == 'single' and rec.steps else None
            prev = out.get(name, ([], None, 0.0))
            out[name] = (prev[0] + [rec], prev[1] or row, prev[2] + time.process_time() - c0)
    out['scene_cpu_seconds'] = scene_cpu
    return out


def run_scenes(job, episodes, first_episode, fig_rows, workers, bar):
    """Every condition on `episodes` scenes from `first_episode`, one task per (split, episode), in
    `workers` processes (the same results for any number: each scene is rebuilt from its seeds)."""
    tasks = [(sp, e, e - first_episode < fig_rows) for sp in job.splits
             for e in range(first_episode, first_episode + episodes)]
    got = {name: dict(single=[], multi=[], cpu_seconds=0.0) for name, *_ in job.conditions}
    rows, scene_cpu = {name: [] for name, *_ in job.conditions}, 0.0

    def collect(outs):
        nonlocal scene_cpu
        for out in outs:
            scene_cpu += out.pop('scene_cpu_seconds')
            for name, ((single, multi), row, cpu) in out.items():
                got[name]['single'].append(single)
                got[name]['multi'].append(multi)
                got[name]['cpu_seconds'] += cpu
                if row is not None:
                    rows[name].append(row)
            bar.update(1)
    if workers == 1:
        _init_worker(job, pool=False)
        try:
            collect(map(_run_task, tasks))
        finally:
            _worker.pop('cell').close()
            _worker.clear()
    else:
        ex = ProcessPoolExecutor(min(workers, len(tasks)), mp.get_context('spawn'), _init_worker, (job,))
        try:
            collect(ex.map(_run_task, tasks))
        except BrokenProcessPool as e:
            fail(f'kitting_demo.py: a worker process died ({e}); kitting.json was not written. Rerun, or use '
                 f'--workers 1.')
        # a SIGTERM, Ctrl-C (util.Stopped) or an error: end the workers, not wait for them
        except BaseException:
            for proc in mp.active_children():       # the pool's workers (this process starts no others)
                proc.terminate()
            raise
        finally:
            ex.shutdown(wait=True, cancel_futures=True)
    return got, rows, scene_cpu


# ----------------------------------------------------------------------------- main

FLOOR_ROWS = ('colour', 'untrained')     # the floors every learned row is paired with


def paper_row(name, conditions, floor=None):
    """The condition `name` is paired with on the same scenes: the *_eq2 condition (the paper's Eq. 1 / Eq. 2)
    of its embedder, --run and split (None for random and oracle); with `floor` ('colour', 'untrained'), that
    floor's condition with the same rule as the learned `name` (learned_objects -> colour_objects)."""
    method, sfx, split = next((m, x, sp) for n, m, x, sp in conditions if n == name)
    embedder, rule = method.split('_', 1) if '_' in method else (method, None)
    if floor is not None and embedder != 'learned' or method in STATE_METHODS:
        return None
    want, sfx = (embedder + '_eq2', sfx) if floor is None else (floor + '_' + rule, None)
    return next((n for n, m, x, sp in conditions if m == want and x == sfx and sp == split), None)


def colour_patch_of(a, methods):
    """The colour match ('SPACE:PWxPB') and its source: --colour-patch, or the first run's Val Train
    choice (RUN/offline_eval.json), else kitting_baselines.COLOUR_PATCH (with a note)."""
    if a.colour_patch != 'auto':
        return ('' if ':' in a.colour_patch else 'rgb:') + a.colour_patch, '--colour-patch'
    chosen = KB.val_train_floor(checkpoint_path(a.run[0])) if a.run else None
    if chosen:
        return chosen, 'Val Train (RUN/offline_eval.json)'
    if any(m.startswith('colour') for m in methods):
        print(f'kitting_demo.py: note: no Val Train colour floors in RUN/offline_eval.json; the colour match '
              f'uses {KB.COLOUR_PATCH} (--colour-patch chooses)', file=sys.stderr)
    return KB.COLOUR_PATCH, 'default'


def conditions_of(a, methods, nets):
    """(condition name, method, --run suffix or None, split) of every condition, in report order."""
    splits_of = lambda m: a.state_splits if m in STATE_METHODS else a.splits
    suffixes = list(nets) if nets else [None]
    return tuple((f'{m}{sfx if m in LEARNED else ""}_{sp}', m, sfx if m in LEARNED else None, sp)
                 for m in methods for sfx in (suffixes if m in LEARNED else [None]) for sp in splits_of(m))


def write_report(out, got, rows, conditions, settings, episodes, stride):
    """Per condition its summary, records, CPU-s and paired rows, Fig. 2, kitting_failures.png and
    kitting.md. -> ({condition: results}, the markdown table)."""
    results = {}
    for name, g in got.items():
        summary = KR.summarise(g['single'], g['multi'], settings.tol)
        results[name] = dict(summary=summary, single=[asdict(r) for r in g['single']],
                             multi=[asdict(r) for r in g['multi']], cpu_seconds=round(g['cpu_seconds'], 1))
        if rows[name]:
            KR.write_figure(os.path.join(out, f'fig2_{name}.png'), rows[name], stride,
                            f'{name}: one step of Sec. III ({settings.n_goal_boxes} goal boxes, '
                            f'{settings.n_distractors} distractors, tolerance {100 * settings.tol:.0f} cm, '
                            f'{math.degrees(KS.YAW_TOL):.0f} deg)')
    summaries = {name: r['summary'] for name, r in results.items()}
    paired = KR.paired_against(got, lambda name: paper_row(name, conditions))
    floors = {f: KR.paired_against(got, lambda name, f=f: paper_row(name, conditions, f)) for f in FLOOR_ROWS}
    for name, row in paired.items():
        results[name]['paired'] = row
    for f, rows_f in floors.items():
        for name, row in rows_f.items():
            results[name].setdefault('paired_floors', {})[f] = row
    KR.write_failures(os.path.join(out, 'kitting_failures.png'), summaries)
    table = (KR.markdown_table(summaries, settings.n_goal_boxes, settings.n_distractors, episodes,
                               settings.tol)
             + KR.budget_table(summaries, paired, floors))
    atomic_write_bytes(os.path.join(out, 'kitting.md'), table.encode())
    return results, table


def main(argv=None):
    ap = build_parser()
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    methods = check_config(ap, a)
    nets, mcfg, (image_size, wrist_size, texture_size) = load_runs(a.run, a.image_size, a.wrist_size,
                                                                   a.texture_size)
    patch, patch_source = colour_patch_of(a, methods)
    conditions = conditions_of(a, methods, nets)
    settings = KS.KitSettings(n_goal_boxes=a.goal_boxes, n_distractors=a.distractors, seed=a.seed, tol=a.tol)
    job = Job(settings=settings, conditions=conditions, runs=tuple(zip(nets, map(checkpoint_path, a.run))),
              model_config=asdict(mcfg), sizes=(image_size, wrist_size, texture_size),
              splits=tuple(sp for sp in KS.KIT_SPLITS if any(c[3] == sp for c in conditions)), args=a,
              colour_patch=patch)
    os.makedirs(a.out, exist_ok=True)
    config = dict(vars(a), methods=methods, image_size=image_size, wrist_size=wrist_size,
                  texture_size=texture_size, conditions=[c[0] for c in conditions], model_config=asdict(mcfg),
                  runs={n or 'learned': checkpoint_path(r) for n, r in zip(nets, a.run)},
                  colour_patch=patch, colour_patch_source=patch_source, yaw_tol_deg=math.degrees(KS.YAW_TOL),
                  square_tol=sim.SQUARE_TOL, wrist_cover=KT.WRIST_COVER)
    write_json(os.path.join(a.out, 'config.json'), config)
    bar = Progress(len(job.splits) * a.episodes, desc='kitting', unit='scene',
                   stream=open(os.devnull, 'w') if a.quiet else None)
    t0, c0 = time.time(), time.process_time()
    got, rows, scene_cpu = run_scenes(job, a.episodes, a.first_episode, a.fig_rows, a.workers, bar)
    bar.close()
    results, table = write_report(a.out, got, rows, conditions, settings, a.episodes, mcfg.out_stride)
    # kitting.json last: its presence marks a finished evaluation (reproduce.py checks it).
    write_json(os.path.join(a.out, 'kitting.json'),
               dict(config=config, results=results, scene_cpu_seconds=round(scene_cpu, 1),
                    seconds=round(time.time() - t0, 1), main_cpu_seconds=round(time.process_time() - c0, 1)))
    print(table)
    print(f'wrote {a.out}/kitting.json, kitting.md, fig2_*.png, kitting_failures.png in '
          f'{time.time() - t0:.0f} s')
    return results


if __name__ == '__main__':
    run_main(main)
