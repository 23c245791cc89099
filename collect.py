"""Random self-supervised pick and place in the cell (Sec. IV, data collection; docs/data.md).

An episode drops 6 random textured boxes into the grasp bin and, until it is empty, grasps a uniformly random
visible object pixel (x, y)_g of I_grasp, shows the object to the wrist camera (I_wrist) and places it so the
grasped point lands on a random point of the place bin: I_place and the projection (x, y)_p of that point.
Shard k is collected from seeds of (split, --seed, k) only, so the bytes do not depend on --workers, and the
same command run again resumes a killed run.

    python collect.py --out data/train10 --split train --textures 10 --seed 0 --workers 2

Choices the paper leaves open are marked `# Note:` here and listed in docs/choices.md.
"""
import argparse
import multiprocessing as mp
import os
import signal
import time

import numpy as np

import dataset
import presets
import sim
import textures
from presets import SPLIT_CODES, SPLITS
from util import (ArgParser, InputError, Progress, as_pool_worker, atomic_writer, hold_lock, int_in,
                  positive_int, read_json, run_main, write_json)

PRESETS = {name: p['collect'] for name, p in presets.PRESETS.items()}    # sizes per preset
PLACE_TRIES = 3          # places of one object before its sample is discarded (hidden place point)
LANDING_CANDIDATES = 8   # random place points tried for a flat landing spot
FLAT_TOL = 0.012         # metres: max height spread under the footprint for a "flat" landing
# episode_seed's ranges: dataset seeds, shards, and samples per shard (far fewer than its 10**4 episodes)
MAX_SEED, MAX_SHARDS, MAX_SHARD_SIZE = 10**6 - 1, 10**5, 1000
SHARD_SIZE = 100         # --shard-size's default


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
def _work(meta, images, jobs, progress, errors):
    """A worker process: a Cell of the pool's `images`, then the shards `jobs` [(k, size, root)] of the
    dataset `meta`. A failure goes to the parent through `errors`, and ends the worker."""
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)    # PyBullet prints to fd 1 without newlines: not on the bar
    as_pool_worker()            # SIGTERM (the parent's, ending the run) kills it; Ctrl-C is the parent's
    try:
        cfg = argparse.Namespace(**meta)
        cell = sim.Cell(images, cfg.image_size, cfg.wrist_size)
        for k, size, root in jobs:
            progress[k] = 0                                     # started
            dataset.write_shard(root, k, collect_shard(cell, cfg, k, size, progress), meta)
    except BaseException as e:
        errors.put(e if isinstance(e, (InputError, OSError)) else f'{type(e).__name__}: {e}')
        os._exit(1)


def worker_failure(code, errors, progress, todo, n_shards):
    """The error of a worker that ended with exit status `code`, with what it sent on `errors`: an InputError
    or OSError as it was; else one line naming the cause, the shards in flight and what to do."""
    cause = None if errors.empty() else errors.get()
    if isinstance(cause, BaseException):
        return cause
    why = cause or (f'killed by {signal.Signals(-code).name}: out of memory, or a kill' if code < 0
                    else f'exit status {code}')
    left = [k for k, _, root in todo if not os.path.exists(dataset.shard_path(root, k))]
    lost = [str(k) for k in left if progress[k] >= 0]
    return InputError(f'a collection worker died ({why}); shard(s) in flight: {", ".join(lost) or "none"}; '
                      f'{n_shards - len(left)} of {n_shards} shards are finished and kept. '
                      f'Fix the cause and rerun the same command: it resumes.')


def run_workers(meta, images, todo, workers, bar, done, n_shards):
    """Collect the shards `todo` [(k, size, root)] of the dataset `meta` in `workers` forked processes, each
    with a Cell of the pool's `images`; the bar counts samples. A worker that dies stops the run."""
    ctx = mp.get_context('fork')
    progress = ctx.Array('q', [-1] * n_shards, lock=False)   # per shard: samples so far, -1 not started
    errors, n = ctx.SimpleQueue(), min(workers, len(todo))
    procs = [ctx.Process(target=_work, args=(meta, images, todo[i::n], progress, errors)) for i in range(n)]
    try:
        # SIGTERM and SIGINT are blocked across the forks, so a worker never runs this process's handlers (a
        # traceback) before as_pool_worker sets its own: a signal sent meanwhile waits until then.
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
        try:
            for proc in procs:
                proc.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        while True:
            codes = [proc.exitcode for proc in procs]
            if any(codes):
                raise worker_failure(next(c for c in codes if c), errors, progress, todo, n_shards)
            if None not in codes:
                return
            bar.n = done + sum(max(progress[k], 0) for k, _, _ in todo)
            bar.update(0)
            time.sleep(0.25)
    finally:
        for proc in procs:
            if proc.is_alive():
                proc.terminate()                 # an interrupted run: its shards in flight are redone
        for proc in procs:
            if proc.pid:
                proc.join()


# ----------------------------------------------------------------------------- the dataset folder
def resolve_config(args):
    """The dataset's config (its config.json) of the parsed flags, the preset's sizes where a flag is not
    given; refuses flags that only fail together (InputError)."""
    preset = PRESETS[args.preset]
    pool = textures.pool_from_args(args, args.split, args.textures)
    grasps = args.grasps or preset['train_grasps' if args.split == 'train' else 'val_grasps']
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
    return argparse.Namespace(
        split=args.split, textures=args.textures if args.split in ('train', 'val_train') else len(pool),
        grasps=grasps, seed=args.seed, shard_size=args.shard_size,
        image_size=args.image_size or preset['image_size'],
        wrist_size=args.wrist_size or preset['wrist_size'],
        texture_size=preset['texture_size'], preset=args.preset, texture_pool=[list(r) for r in pool],
        texture_dir=args.texture_dir, format_version=dataset.FORMAT_VERSION)


def open_dataset_folder(cfg, root):
    """Check or write root/config.json for `cfg`, check its shards against it, and drop temp files of a
    killed run; returns the config as stored. The caller holds the folder's lock."""
    cfg_path = os.path.join(root, dataset.CONFIG_NAME)
    want = vars(cfg)
    if os.path.exists(cfg_path):
        try:
            have = read_json(cfg_path)
        except ValueError as e:             # not JSON, or not text
            raise InputError(f'{cfg_path}: unreadable ({e}). Use another --out, or delete the '
                             f'folder.') from None
        if not isinstance(have, dict):
            raise InputError(f'{cfg_path}: not a collect.py config (a JSON {type(have).__name__}). '
                             f'Restore the config.json collect.py wrote there, or use another --out.')
        blame = dataset.config_changed(root, have, dataset.shard_indices(root), command=want)
        if blame:
            raise blame
        diff = sorted(k for k in (set(want) | set(have)) - set(dataset.RECORD_KEYS)
                      if want.get(k) != have.get(k))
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
    """The texture pool's images, made in the parent first (with a progress bar, unless quiet: a pool of
    thousands takes minutes), so that a bad --texture-dir file ends the run before a config.json is
    written. Its first texture file makes this process's temp folder, before any config.json, where the
    workers it forks write theirs (sim.texture_file)."""
    images = []
    with Progress(len(cfg.texture_pool), desc='textures', unit='textures',
                  stream=open(os.devnull, 'w') if quiet else None) as bar:
        for r in cfg.texture_pool:
            images.append(textures.load_texture(textures.TextureRef(*r), cfg.texture_size, cfg.texture_dir))
            bar.update()
    sim.texture_file(images[0])
    return images


def collect(cfg, root, workers=1, quiet=False):
    """Collect (or finish collecting) the dataset `cfg` (resolve_config) into `root`, holding its lock.
    Returns seconds spent."""
    with hold_lock(root, 'collect.py'):
        images = pool_images(cfg, quiet)
        meta = open_dataset_folder(cfg, root)
        sizes = dataset.shard_sizes(cfg.grasps, cfg.shard_size)
        todo = []
        for k, n in enumerate(sizes):
            if os.path.exists(dataset.shard_path(root, k)):
                dataset.check_identity(dataset.shard_path(root, k), k, meta)     # of this dataset?
            else:
                todo.append((k, n, root))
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
    red (drawn with PIL: fast, as a collection's last output)."""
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
    p = ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    px = int_in(*sim.IMAGE_PX)
    p.add_argument('--out', required=True, help='dataset folder to create or finish (required)')
    p.add_argument('--split', required=True, choices=SPLITS,
                   help='which split: its texture pool and its seed space (required)')
    p.add_argument('--textures', type=positive_int, default=50,
                   help='training texture pool size N (N/5 per training class); used by train and val_train, '
                        'ignored by val_seen/val_unseen (default: 50)')
    p.add_argument('--grasps', type=positive_int,
                   help=f'samples to collect (default: the preset\'s; train: '
                        f'{presets.per_preset("collect", "train_grasps")}; validation splits: '
                        f'{presets.per_preset("collect", "val_grasps")})')
    p.add_argument('--seed', type=int_in(0, MAX_SEED), default=0,
                   help=f'dataset seed, 0 to {MAX_SEED} (default: 0)')
    p.add_argument('--workers', type=positive_int, default=max(1, os.cpu_count() or 1),
                   help='worker processes; the output bytes do not depend on it (default: CPU count)')
    p.add_argument('--shard-size', type=int_in(1, MAX_SHARD_SIZE), default=SHARD_SIZE,
                   help=f'samples per shard file, 1 to {MAX_SHARD_SIZE} (default: {SHARD_SIZE})')
    p.add_argument('--image-size', type=px,
                   help=f'bin image long edge in px, 4:3 aspect, {sim.IMAGE_PX[0]} to {sim.IMAGE_PX[1]} '
                        f'(default: the preset\'s, {presets.per_preset("collect", "image_size")})')
    p.add_argument('--wrist-size', type=px,
                   help=f'wrist image size in px, square, {sim.IMAGE_PX[0]} to {sim.IMAGE_PX[1]} '
                        f'(default: the preset\'s, {presets.per_preset("collect", "wrist_size")})')
    p.add_argument('--preset', default='quick', choices=sorted(PRESETS),
                   help='sizes of presets.PRESETS: smoke (tests), quick (laptop) or paper (Sec. IV) '
                        '(default: quick)')
    p.add_argument('--quiet', action='store_true', help='no progress bar (default: off)')
    return textures.add_texture_args(p)


def main(argv=None):
    args = build_parser().parse_args(argv)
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
