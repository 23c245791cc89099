"""Random self-supervised pick and place in the cell (Sec. IV, data collection).

One episode: drop 6 random textured boxes into the grasp bin; then, until the
grasp bin is empty, save I_grasp, grasp a uniformly random visible object pixel
(x, y)_g, save I_wrist (suction point = centre pixel (x, y)_w), place the object
so the grasped point lands on a random point of the place bin, let it settle,
save I_place and the projection (x, y)_p of the same physical point. Placed
objects accumulate in the place bin within an episode.

Samples are written in shards; shard k is collected from seeds derived only
from (split, --seed, k), so the bytes do not depend on --workers, and a killed
run resumes where it stopped when the same command is run again. A worker that
dies or cannot start stops the run within seconds, with the shards it was on;
the finished shards stay. One collect.py at a time writes a folder (its .lock).

    python collect.py --out data/train10 --split train --textures 10 --seed 0 --workers 2

Choices the paper leaves open are marked `# Note:` here and listed in docs/choices.md.
"""
import argparse
import concurrent.futures as cf
import dataclasses
import multiprocessing as mp
import os
import signal
import time
from dataclasses import dataclass

import numpy as np

import dataset
import presets
import sim
import textures
from presets import SPLIT_CODES, SPLITS
from util import (InputError, Progress, arg, as_pool_worker, atomic_writer, config_parser, hold_lock, int_in,
                  positive_int, read_json, run_main, write_json)

PRESETS = {name: p['collect'] for name, p in presets.PRESETS.items()}    # sizes per preset
PLACE_TRIES = 3          # places of one object before its sample is discarded (hidden place point)
LANDING_CANDIDATES = 8   # random place points tried for a flat landing spot
FLAT_TOL = 0.012         # metres: max height spread under the footprint for a "flat" landing
# episode_seed's ranges: dataset seeds, shards, and samples per shard (far fewer than its 10**4 episodes)
MAX_SEED, MAX_SHARDS, MAX_SHARD_SIZE = 10**6 - 1, 10**5, 1000


PX = int_in(*sim.IMAGE_PX)      # --image-size, --wrist-size


@dataclass
class CollectConfig(textures.TextureConfig):
    """collect.py's flags (and the texture flags of textures.TextureConfig); resolve_config makes the
    dataset's Config of them."""
    out: str = arg(None, 'dataset folder to create or finish', required=True)
    split: str = arg(None, 'which split: its texture pool and its seed space', required=True, choices=SPLITS)
    textures: int = arg(50, 'training texture pool size N (N/5 per training class); used by train and '
                            'val_train, ignored by val_seen/val_unseen', bound=positive_int)
    grasps: int = arg(None, 'samples to collect', bound=positive_int,
                      shown=lambda: f'the preset\'s; train: {presets.per_preset("collect", "train_grasps")}; '
                                    f'validation splits: {presets.per_preset("collect", "val_grasps")}')
    seed: int = arg(0, f'dataset seed, 0 to {MAX_SEED}', bound=int_in(0, MAX_SEED))
    workers: int = arg(max(1, os.cpu_count() or 1), 'worker processes; the output bytes do not depend on it',
                       bound=positive_int, shown='CPU count')
    shard_size: int = arg(100, f'samples per shard file, 1 to {MAX_SHARD_SIZE}',
                          bound=int_in(1, MAX_SHARD_SIZE))
    image_size: int = arg(None, f'bin image long edge in px, 4:3 aspect, '
                                f'{sim.IMAGE_PX[0]} to {sim.IMAGE_PX[1]}',
                          bound=PX,
                          shown=lambda: f'the preset\'s, {presets.per_preset("collect", "image_size")}')
    wrist_size: int = arg(None, f'wrist image size in px, square, {sim.IMAGE_PX[0]} to {sim.IMAGE_PX[1]}',
                          bound=PX,
                          shown=lambda: f'the preset\'s, {presets.per_preset("collect", "wrist_size")}')
    preset: str = arg('quick', 'sizes of presets.PRESETS: smoke (tests), quick (laptop) or paper (Sec. IV)',
                      choices=lambda: sorted(PRESETS))
    quiet: bool = arg(False, 'no progress bar')


@dataclass
class Config:
    """Resolved collection config; stored in DIR/config.json."""
    split: str
    textures: int
    grasps: int
    seed: int
    shard_size: int
    image_size: int
    wrist_size: int
    texture_size: int
    preset: str
    texture_pool: list
    texture_dir: str = None
    format_version: int = dataset.FORMAT_VERSION


def episode_seed(split, seed, shard, episode):
    """An injective map (split, seed, shard, episode) -> int: seeds never collide
    across splits, datasets seeds or shards."""
    assert 0 <= seed < 10**6 and 0 <= shard < 10**5 and 0 <= episode < 10**4
    return ((SPLIT_CODES[split] * 10**6 + seed) * 10**5 + shard) * 10**4 + episode


# ----------------------------------------------------------------------------- the method's data loop
def collect_episode(cell, ep_seed, n_textures, max_samples, stats):
    """Run one episode from its seed; returns the list of sample dicts (<= max_samples)."""
    rng = np.random.default_rng(ep_seed)
    cell.reset()
    specs = sim.random_drop_specs(rng, n_textures)                  # 6 boxes, 6 distinct textures
    cell.drop_objects(specs, rng, 'grasp')
    stats['escaped_objects'] += sim.OBJECTS_PER_DROP - len(cell.objects)
    samples, step = [], 0
    while len(samples) < max_samples and cell.objects_in('grasp'):
        I_grasp = cell.render_bin('grasp', rng)
        ys, xs = np.nonzero(I_grasp.seg >= 0)                 # visible object pixels
        if len(xs) == 0:
            break
        k = rng.integers(len(xs))
        grasp_px = (int(xs[k]), int(ys[k]))
        oid = int(I_grasp.seg[grasp_px[1], grasp_px[0]])
        grasp_point = cell.pixel_to_world('grasp', I_grasp, grasp_px)   # depth back-projection
        held = cell.grasp(oid, grasp_point)
        I_wrist = cell.render_wrist(held, rng)
        wrist_ok = I_wrist.seg[cell.wrist_px[1], cell.wrist_px[0]] == oid
        visible, tries = False, 0
        while not visible and tries < PLACE_TRIES and oid in cell.objects:
            tries += 1
            # Note: the paper places at "a random point"; we take the first of LANDING_CANDIDATES
            # random points whose footprint is flat (else the flattest) so boxes do not tip over.
            cands = [cell.random_place_xy(rng) for _ in range(LANDING_CANDIDATES)]
            spreads = np.ptp(cell.footprint(held, cands)[0], axis=1)
            flat = [i for i, s in enumerate(spreads) if s < FLAT_TOL]
            xy = cands[flat[0] if flat else int(np.argmin(spreads))]   # first flat spot, else flattest
            cell.place(held, xy)
            stats['escaped_objects'] += len(cell.remove_escaped())
            if oid not in cell.objects or not cell.in_bin(oid, 'place'):
                break
            I_place = cell.render_bin('place', rng)
            place_point = cell.to_world(oid, held.local_point)
            place_px, visible = cell.point_visible('place', I_place, oid, place_point)
        if not wrist_ok:
            stats['rejected_wrist'] += 1
        elif not visible:
            # Note: a place point that stays hidden after PLACE_TRIES places (or an
            # object that fell out of the bin) discards the sample; the object stays.
            stats['rejected_hidden'] += 1
        else:
            samples.append(dict(
                grasp_rgb=I_grasp.rgb, grasp_seg=I_grasp.seg, place_rgb=I_place.rgb, place_seg=I_place.seg,
                wrist_rgb=I_wrist.rgb, wrist_seg=I_wrist.seg,
                grasp_px=np.array(grasp_px, np.int16), place_px=np.array(place_px, np.int16),
                wrist_px=np.array(cell.wrist_px, np.int16), object_id=np.int8(oid),
                episode_seed=np.int64(ep_seed), step=np.int16(step),
                light=np.stack([I_grasp.light, I_wrist.light, I_place.light]),
                grasp_point=np.asarray(grasp_point, np.float32),
                place_point=np.asarray(place_point, np.float32),
                object_dims=np.array(cell.specs[oid].dims, np.float32),
                object_texture=np.int16(cell.specs[oid].texture), place_tries=np.int8(tries)))
        step += 1
    return samples


def collect_shard(cell, cfg, k, size, progress=None):
    """Collect shard k: fresh episodes from seeds (split, seed, k, e) until `size` samples.
    progress: a shared array whose slot k gets the samples collected so far."""
    stats = dict.fromkeys(dataset.SHARD_STATS, 0)
    cell.rebuild()                 # a shard never depends on what its worker ran before
    samples, e = [], 0
    while len(samples) < size:
        samples += collect_episode(cell, episode_seed(cfg.split, cfg.seed, k, e), len(cfg.texture_pool),
                                   size - len(samples), stats)
        e += 1
        if progress is not None:
            progress[k] = len(samples)
    stats['episodes'] = e
    arrays = {key: np.stack([s[key] for s in samples]) for key in dataset.SAMPLE_KEYS}
    arrays.update({key: np.array([v], np.int64) for key, v in stats.items()})
    return arrays


# ----------------------------------------------------------------------------- workers
_worker = {}


def _init_worker(meta, images, progress, cause):
    """Set up a worker process: its own Cell of the pool's `images`. A failure is written into the
    shared `cause` for the parent's message, and the worker exits: the pool sees only a dead worker."""
    # PyBullet prints to fd 1 without newlines; keep it away from the progress bar.
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    # SIGTERM (the parent's, ending the pool) kills it; Ctrl-C and the lock are the parent's
    as_pool_worker()
    try:
        cfg = Config(**meta)
        _worker.update(cfg=cfg, meta=meta, progress=progress,
                       cell=sim.Cell(images, cfg.image_size, cfg.wrist_size))
    except BaseException as e:
        cause.value = f'{type(e).__name__}: {e}'.encode()[:len(cause) - 1]
        os._exit(1)


def _run_shard(job):
    k, size, root = job
    _worker['progress'][k] = 0                     # started
    arrays = collect_shard(_worker['cell'], _worker['cfg'], k, size, _worker['progress'])
    dataset.write_shard(root, k, arrays, _worker['meta'])
    return k


def resolve_config(args):
    """The Config of the parsed flags; refuses those that only fail together (InputError)."""
    preset = PRESETS[args.preset]
    train_like = args.split in ('train', 'val_train')
    n_textures = args.textures
    pool = textures.pool_from_args(args, args.split, n_textures)
    grasps = args.grasps if args.grasps is not None else \
        preset['train_grasps' if args.split == 'train' else 'val_grasps']
    if -(-grasps // args.shard_size) > MAX_SHARDS:          # the shard count, without building their list
        need = -(-grasps // MAX_SHARDS)                      # the smallest --shard-size that would do
        raise InputError(f'--grasps {grasps} with --shard-size {args.shard_size} makes more than '
                         f'{MAX_SHARDS} shards. '
                         + (f'Pass --shard-size {need} or more (up to {MAX_SHARD_SIZE}).'
                            if need <= MAX_SHARD_SIZE else
                            f'A dataset holds at most {MAX_SHARDS * MAX_SHARD_SIZE} grasps '
                            f'({MAX_SHARDS} shards of {MAX_SHARD_SIZE}): pass --grasps '
                            f'{MAX_SHARDS * MAX_SHARD_SIZE} or fewer, with --shard-size '
                            f'{MAX_SHARD_SIZE}.'))
    return Config(split=args.split, textures=n_textures if train_like else len(pool), grasps=grasps,
                  seed=args.seed, shard_size=args.shard_size,
                  image_size=args.image_size or preset['image_size'],
                  wrist_size=args.wrist_size or preset['wrist_size'],
                  texture_size=preset['texture_size'], preset=args.preset,
                  texture_pool=[list(r) for r in pool], texture_dir=args.texture_dir)


def open_dataset_folder(cfg, root):
    """Check or write root/config.json for `cfg` and drop temp files of a killed run; returns the
    config as stored (what the shards' identity is of). The caller holds the folder's lock."""
    cfg_path = os.path.join(root, dataset.CONFIG_NAME)
    want = dataclasses.asdict(cfg)
    if os.path.exists(cfg_path):
        try:
            have = read_json(cfg_path)
        except ValueError as e:             # not JSON, or not text
            raise InputError(f'{cfg_path}: unreadable ({e}). Use another --out, or delete the '
                             f'folder.') from None
        if not isinstance(have, dict):
            raise InputError(f'{cfg_path}: not a collect.py config (a JSON {type(have).__name__}). '
                             f'Restore the config.json collect.py wrote there, or use another --out.')
        diff = sorted(k for k in (set(want) | set(have)) - set(dataset.RECORD_KEYS)
                      if want.get(k) != have.get(k))
        # the shards are of this command's config: the file changed
        if diff and dataset.shards_of(root, want):
            ks = dataset.shard_indices(root)
            if len(ks) == 1:                          # ... or the one shard is another dataset's
                raise InputError(dataset.one_shard_doubt(root, ks[0], ', '.join(
                    f'{k} (the shard\'s {want.get(k)!r}, the file\'s {have.get(k)!r})' for k in diff)))
            raise InputError(f'{cfg_path} was changed after its shards were written: they were collected '
                             f'with this command\'s config, which differs from the file in ' + ', '.join(
                                 f'{k} (the shards\' {want.get(k)!r}, the file\'s {have.get(k)!r})'
                                 for k in diff)
                             + '. Restore those keys in the file and rerun; the shards are fine.')
        if diff:
            raise SystemExit(f'collect.py: {root} already holds a dataset made with another config '
                             f'(differs in: {", ".join(diff)}). Use another --out, or delete the folder.')
    else:
        write_json(cfg_path, want)
    for f in os.listdir(root):                       # temp files of a killed run
        if f.startswith('.') and f.endswith('.npz'):
            os.unlink(os.path.join(root, f))
    return read_json(cfg_path)


def pool_images(cfg, quiet=False):
    """The texture pool's images, made in the parent, first, so that a bad --texture-dir file or a temp
    folder that cannot hold texture files ends the run with its own message before a worker starts or a
    config.json is written; the workers it forks then write theirs into its folder (sim.texture_file).
    A progress bar counts them (a pool of thousands takes minutes), unless quiet."""
    images = []
    with Progress(len(cfg.texture_pool), desc='textures', unit='textures',
                  stream=open(os.devnull, 'w') if quiet else None) as bar:
        for r in cfg.texture_pool:
            images.append(textures.load_texture(textures.TextureRef(*r), cfg.texture_size, cfg.texture_dir))
            bar.update()
    sim.texture_file(images[0])
    return images


def worker_failure(procs, cause, futures, progress, n_shards, n_todo):
    """The one-line InputError of a broken pool (its workers `procs` joined) that had n_todo of the n_shards
    shards to collect and handed out `futures`: the shards in flight, the cause, and what to do."""
    # The pool ends the other workers with SIGTERM: the first other exit code is the cause.
    codes = sorted((proc.exitcode for proc in procs.values() if proc.exitcode),
                   key=lambda c: c == -signal.SIGTERM)
    why = cause.value.decode(errors='replace') or next(
        (f'killed by {signal.Signals(-c).name}: out of memory, or a kill' if c < 0 else f'exit status {c}'
         for c in codes), 'its exit status is unknown')
    lost = sorted(k for f, k in futures.items() if progress[k] >= 0 and not (f.done() and not f.exception()))
    done = sum(f.done() and not f.exception() for f in futures)
    return InputError(f'a collection worker died ({why}); '
                      f'shard(s) in flight: {", ".join(map(str, lost)) or "none"}; '
                      f'{n_shards - n_todo + done} of {n_shards} shards are finished and kept. '
                      f'Fix the cause and rerun the same command: it resumes.')


def run_workers(meta, images, todo, workers, bar, done, n_shards):
    """Collect the shards `todo` [(k, size, root)] of the dataset `meta` in `workers` processes, each with
    a Cell of the pool's `images`; the bar counts samples."""
    ctx = mp.get_context('fork')
    progress = ctx.Array('q', [-1] * n_shards, lock=False)   # per shard: samples so far, -1 not started
    cause = ctx.Array('c', 400, lock=False)                 # why a worker could not start
    ex = cf.ProcessPoolExecutor(min(workers, len(todo)), mp_context=ctx, initializer=_init_worker,
                                initargs=(meta, images, progress, cause))
    futures = {}
    # Note: the workers (and their exit codes) are only in the private ProcessPoolExecutor._processes.
    procs = ex._processes
    try:
        # Note: the workers fork inside the first submit. SIGTERM and SIGINT are blocked across the submits,
        # so a worker never runs this process's handlers (a traceback) before as_pool_worker sets its own: a
        # signal sent meanwhile stays pending until then.
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
        try:
            # a worker can die while the shards are handed out
            for job in todo:
                futures[ex.submit(_run_shard, job)] = job[0]
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        pending = set(futures)
        while pending:
            finished, pending = cf.wait(pending, timeout=0.25, return_when=cf.FIRST_COMPLETED)
            for f in finished:
                f.result()                                   # a worker's exception ends the run here
            bar.n = done + sum(max(progress[k], 0) for k, _, _ in todo)
            bar.update(0)
    except cf.process.BrokenProcessPool:
        ex.shutdown(wait=True)                               # joins every worker: their exit codes are known
        raise worker_failure(procs, cause, futures, progress, n_shards, len(todo)) from None
    except BaseException:
        for proc in list(procs.values()):
            proc.terminate()                                 # an interrupted run: its shards are redone
        raise
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def collect(cfg, root, workers=1, quiet=False):
    """Collect (or finish collecting) the dataset `cfg` into `root`, holding its lock. Returns seconds
    spent."""
    with hold_lock(root, 'collect.py'):
        images = pool_images(cfg, quiet)
        meta = open_dataset_folder(cfg, root)
        sizes = dataset.shard_sizes(cfg.grasps, cfg.shard_size)
        finished = [k for k in range(len(sizes)) if os.path.exists(dataset.shard_path(root, k))]
        blame = dataset.config_changed(root, meta, finished)    # shards that agree with each other only
        if blame:
            raise blame
        for k in finished:                           # of this dataset?
            dataset.check_identity(dataset.shard_path(root, k), k, meta)
        todo = [(k, n, root) for k, n in enumerate(sizes) if not os.path.exists(dataset.shard_path(root, k))]
        done = sum(sizes) - sum(n for _, n, _ in todo)
        t0 = time.time()
        if todo:
            bar = Progress(sum(sizes), desc=f'collect {cfg.split}', unit='samples', start=done,
                           stream=open(os.devnull, 'w') if quiet else None)
            try:
                run_workers(meta, images, todo, workers, bar, done, len(sizes))
                bar.n = sum(sizes)
            finally:
                bar.close()
        secs = time.time() - t0
        if todo or dataset.FINGERPRINT_KEY not in meta:     # the data's hash, once every shard is there
            ds = dataset.GraspDataset(root, max_cached_shards=1)
            write_json(os.path.join(root, dataset.CONFIG_NAME),
                       {**meta, dataset.FINGERPRINT_KEY: dataset.fingerprint(ds)})
        if not os.path.exists(os.path.join(root, 'contact_sheet.png')):
            contact_sheet(dataset.GraspDataset(root), os.path.join(root, 'contact_sheet.png'))
    return secs


def contact_sheet(ds, path, n=4, cell_w=300):
    """A few samples: I_grasp with (x, y)_g, I_wrist with its centre, I_place with (x, y)_p, each px ringed in
    red. Drawn with PIL (a collection's last output, ~50 ms; matplotlib took ~1.5 s)."""
    from PIL import Image, ImageDraw, ImageFont
    font = ImageFont.load_default(size=12)
    n = min(n, len(ds))
    rows = [ds[r * (len(ds) // n)] for r in range(n)]
    img_h = max(round(cell_w * s[k].shape[0] / s[k].shape[1])
                for s in rows for k in ('grasp_rgb', 'wrist_rgb'))
    label_h, pad = 18, 6
    sheet = Image.new('RGB', (3 * (cell_w + pad) + pad, n * (img_h + label_h + pad) + pad), 'white')
    draw = ImageDraw.Draw(sheet)
    for r, s in enumerate(rows):
        for c, (key, px_key, title) in enumerate((('grasp_rgb', 'grasp_px', 'I_grasp, (x,y)_g'),
                                                 ('wrist_rgb', 'wrist_px', 'I_wrist, (x,y)_w'),
                                                 ('place_rgb', 'place_px', 'I_place, (x,y)_p'))):
            img = s[key]
            scale = min(cell_w / img.shape[1], img_h / img.shape[0])
            tile = Image.fromarray(img).resize((round(img.shape[1] * scale), round(img.shape[0] * scale)),
                                               Image.NEAREST)
            x0, y0 = pad + c * (cell_w + pad), pad + r * (img_h + label_h + pad)
            label = f'{title}  ep {s["episode_seed"]} step {s["step"]}' if c == 0 else title
            draw.text((x0, y0), label, fill='black', font=font)
            sheet.paste(tile, (x0, y0 + label_h))
            # px (x, y) = (column, row): its centre at (x + 0.5, y + 0.5) in image px
            u, v = x0 + (s[px_key][0] + 0.5) * scale, y0 + label_h + (s[px_key][1] + 0.5) * scale
            draw.ellipse((u - 7, v - 7, u + 7, v + 7), outline='red', width=2)
            draw.line((u - 4, v, u + 4, v), fill='red', width=1)
            draw.line((u, v - 4, u, v + 4), fill='red', width=1)
    atomic_writer(path, lambda tmp: sheet.save(tmp, format='PNG'))


def build_parser():
    """collect.py's flags from CollectConfig, each checked as it is parsed (one line naming the
    flag, exit 1)."""
    return config_parser(CollectConfig, description=__doc__,
                         formatter_class=argparse.RawDescriptionHelpFormatter)


def main(argv=None):
    args = CollectConfig(**vars(build_parser().parse_args(argv)))
    try:
        cfg = resolve_config(args)
    except ValueError as e:
        raise SystemExit(f'collect.py: {e}')
    secs = collect(cfg, args.out, args.workers, args.quiet)
    ds = dataset.GraspDataset(args.out)
    st = ds.stats()
    print(f'{args.out}: {len(ds)} samples ({cfg.split}, {len(cfg.texture_pool)} textures) in {secs:.1f} s; '
          f'discarded: {st["rejected_hidden"]} hidden place points, {st["rejected_wrist"]} wrist misses; '
          f'{st["episodes"]} episodes; fingerprint {ds.meta[dataset.FINGERPRINT_KEY]}')


if __name__ == '__main__':
    run_main(main)
