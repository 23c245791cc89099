"""Train Phi_B and Phi_W on random grasps with the contrastive loss of Sec. II-A.

    python train.py --data data/train50 --out runs/full_gamma_gp --negatives both --grasp-place
    python train.py ... --resume          # continue a killed run (same flags)

The run folder (config.json, metrics.jsonl, loss.png, ckpt.pt) is described in docs/training.md. Batches and
negatives are drawn from generators seeded by (seed, step), so a resumed run equals an uninterrupted one.
Choices the paper leaves open are marked `# Note:` here and listed in docs/choices.md.
"""
import argparse
import hashlib
import io
import json
import math
import os
import sys
import time
from dataclasses import asdict

import numpy as np
import torch

import model as M
import presets
from util import (DISK_FULL, ArgParser, InputError, Progress, atomic_write_bytes, atomic_writer, disk_full,
                  float_in, hold_lock, image_wh, int_in, nonneg_int, positive_int, pyplot, run_main,
                  save_figure, thread_count, unique_names, use_bf16, write_json)

TRAIN_KEYS = ('grasp_rgb', 'place_rgb', 'wrist_rgb', 'grasp_px', 'place_px', 'wrist_px')
VAL_KEYS = TRAIN_KEYS + ('grasp_seg', 'place_seg', 'object_id')
# Flags that may differ between a run and its --resume (they do not change the result). Not --steps:
# it sets the learning-rate schedule.
RESUME_FREE = ('resume', 'log_every', 'ckpt_every', 'threads', 'quiet', 'ram_gb')
PATH_FIELDS = ('data', 'out', 'val')     # compared as absolute paths on --resume: X/ is X
PRESETS = {name: p['train'] for name, p in presets.PRESETS.items()}     # the flags "from --preset"


def build_parser():
    p = ArgParser(description=__doc__.split('\n')[0])
    add = p.add_argument

    def of_preset(key):
        return ' (default: from --preset; ' + ', '.join(f'{n}: {v[key]}' for n, v in PRESETS.items()) + ')'
    add('--data', required=True, help='training dataset folder (collect.py --split train) (required)')
    add('--out', required=True, help='run folder to create (or continue with --resume) (required)')
    add('--preset', default='quick', choices=sorted(PRESETS),
        help='quick (laptop), paper (Sec. IV scale, for a GPU) or smoke (tiny, for tests) (default: quick)')
    add('--model', choices=list(presets.MODELS), help='a presets.MODELS architecture' + of_preset('model'))
    add('--D', type=int_in(1, 4096), help="embedding size D; unset: the architecture's (64: quick, paper)")
    add('--width-div', type=positive_int, default=1, help="divide the stem's and every stage's channels by "
        'N: a test-only size override; 1: the architecture as named (default: 1)')
    add('--steps', type=positive_int, help='optimiser steps' + of_preset('steps'))
    add('--batch-size', type=positive_int, help='samples per step, each 2 bin images + 1 wrist image'
        + of_preset('batch_size'))
    # Adam's step is about lr in weight units: above 1 every weight leaves its scale in a step
    add('--lr', type=float_in(0, 1, lo_open=True), help='Adam learning rate, in (0, 1]' + of_preset('lr'))
    # Note: the paper gives no schedule; a cosine decay to 0 over --steps is our choice.
    add('--schedule', default='cosine', choices=['cosine', 'constant'],
        help='learning-rate schedule: cosine (decay to 0 over --steps) or constant (default: cosine)')
    # Note: ours; the paper trains on whole images. The encoders are fully convolutional and are evaluated
    # on whole images either way; a window buys more samples per FLOP (docs/training.md).
    add('--crop', type=positive_int, nargs=2, metavar=('W', 'H'),
        help='train on a W x H px window of each bin image that holds its positive px, at a random place '
             'on the cell grid (multiples of the output stride; the image\'s own size: whole images); "full" '
             'negatives are then every other cell of the window (default: from --preset; quick: 192 144, '
             'paper and smoke: whole images)')
    add('--max-samples', type=nonneg_int, default=0,
        help='train on the first N samples of --data only (0: all) (default: 0)')
    add('--seed', type=int_in(0, 10**9), default=0, help='seed of weights, batches, negatives (default: 0)')
    add('--negatives', default='both', choices=['full', 'gamma', 'both'], help='negatives of Sec. II-B: full '
        '(every other cell of the map), gamma (K cells at Gamma distances), both (default: both)')
    # Note: the paper does not give K.
    add('--K', type=positive_int, default=128, help='Gamma negatives a map, at most its cells (default: 128)')
    add('--grasp-place', action=argparse.BooleanOptionalAction, default=True,
        help='Grasp:Place: also contrast g<->p and p<->g (off: only the two wrist terms) (default: on)')
    # Note: the paper writes L_con(phi_g, phi_w, v_g), anchor = the map's embedding ('map'). We swap anchor
    # and positive ('query'), better on Val Train: docs/choices.md; docs/results.md has both tables.
    add('--anchor', default='query', choices=['map', 'query'], help="anchor of each L_con: map (as written: "
        "the map's own embedding) or query (swapped: w or the other bin's embedding) (default: query)")
    # Note: the paper sums L_reg over g, p, w and all negatives ('sum'); we average ('mean').
    add('--reg', default='mean', choices=['sum', 'mean'],
        help='L_reg reduction over [g, p, w, negatives]: sum (the paper, literal) or mean (default: mean)')
    add('--reg-weight', type=float_in(0), default=1.0, help='weight of the L_reg term (default: 1.0)')
    add('--precision', default='auto', choices=['auto', 'bf16', 'fp32'], help='bf16 autocast (the loss stays '
        'fp32), fp32, or auto: bf16 on CUDA and on CPUs with AMX/AVX512-BF16, else fp32 (default: auto)')
    add('--val', nargs='*', default=[], metavar='DIR',
        help='validation dataset folders for offline accuracy (Sec. IV-A) (default: none)')
    add('--val-every', type=nonneg_int, default=0, help='validate every N steps (0: at the end) (default: 0)')
    add('--val-max', type=positive_int, default=500, help='samples of each validation set (default: 500)')
    add('--log-every', type=positive_int, default=20, help='steps per metrics line (default: 20)')
    add('--ckpt-every', type=positive_int, default=100, help='steps per checkpoint (default: 100)')
    add('--threads', type=thread_count, default=0,
        help=f"torch CPU threads, at most the host's {os.cpu_count()} cores (0: torch's) (default: 0)")
    add('--ram-gb', type=float_in(0), default=8.0, help='hold the training set in RAM when smaller than this '
        '(GB), else in memory-mapped scratch files in --out (default: 8.0)')
    add('--resume', action='store_true', help='continue the run in --out from its checkpoint (default: off)')
    add('--quiet', action='store_true', help='no progress bar (default: off)')
    return p


class TrainConfig(argparse.Namespace):
    """train.py's flags for a run started from Python: build_parser()'s defaults, updated by `kw`."""

    def __init__(self, **kw):
        super().__init__(**{**vars(build_parser().parse_args(['--data', '', '--out', ''])), **kw})

    def resolve(self):
        """Check each value as its flag would be checked (InputError), then fill the preset's defaults."""
        argv = [x for k, v in vars(self).items() if v is not None and not isinstance(v, bool)
                for x in ('--' + k.replace('_', '-'), *map(str, v if isinstance(v, list) else [v]))]
        try:
            build_parser().parse_args(argv)
        except SystemExit as e:             # util.ArgParser's line: 'train.py: argument --flag: ...'
            raise InputError(str(e.code).split(': ', 1)[1]) from None
        for k, v in PRESETS[self.preset].items():
            if getattr(self, k) is None:
                setattr(self, k, v)
        return self

    @property
    def bf16(self):
        return use_bf16(self.precision)


def load_split(path, keys, limit=None, ram_gb=math.inf, scratch=None):
    """The first `limit` samples (None: all) of a dataset as {key: (N, ...) array}, filled shard by shard;
    over `ram_gb` (the paper preset's 49 GB) memory-mapped files `scratch`.KEY, paged from disk by the OS."""
    from dataset import GraspDataset
    ds = GraspDataset(path, max_cached_shards=1)
    n = len(ds) if limit is None else min(limit, len(ds))
    first = ds[0]
    shapes = {k: ((n,) + first[k].shape, first[k].dtype) for k in keys}
    in_ram = n * sum(first[k].nbytes for k in keys) <= ram_gb * 2 ** 30
    out = {k: np.empty(*s) if in_ram else scratch_array(f'{scratch}.{k}', *s) for k, s in shapes.items()}
    for k, (a, b) in enumerate(zip(ds.starts[:-1], ds.starts[1:])):
        if a >= n:
            break
        shard, b = ds.shard(k), min(b, n)
        for key in keys:
            out[key][a:b] = shard[key][:b - a]
    return out


def scratch_array(path, shape, dtype):
    """An np.memmap of a new file allocated up front (a full disk fails here, not as a SIGBUS later) and
    unlinked once open: a killed run leaves no file behind."""
    with open(path, 'wb+') as f:
        os.unlink(path)
        try:
            os.posix_fallocate(f.fileno(), 0, math.prod(shape) * np.dtype(dtype).itemsize)
        except OSError as e:
            if e.errno in DISK_FULL:
                raise disk_full(os.path.dirname(os.path.abspath(path)), path) from None
            raise
        return np.memmap(f, dtype, 'r+', shape=shape)


def batch_at(n, batch_size, seed, step):
    """Batch indices of step t: an epoch-wise permutation of n samples seeded by (seed, epoch), drop-last."""
    epoch, k = divmod(step, n // batch_size)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch))
    return perm[k * batch_size:(k + 1) * batch_size]


def lr_at(cfg, step):
    """Learning rate of step t: cosine from --lr to 0 over --steps, or constant."""
    return cfg.lr if cfg.schedule == 'constant' else cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))


def crop_batch(batch, crop_wh, stride, generator):
    """--crop: each bin image (B, H, W, 3) cut to a crop_wh = (W_c, H_c) window at a cell-grid offset drawn
    uniformly among those whose window holds the image's positive px, which moves with it."""
    out, size = dict(batch), torch.tensor(crop_wh)
    for name in ('grasp', 'place'):
        rgb, px = batch[f'{name}_rgb'], batch[f'{name}_px'].long()
        lo = (px // stride - size // stride + 1).clamp_min(0)                   # (B, 2) offsets, in cells
        hi = torch.minimum(px // stride, (torch.tensor(image_wh(rgb)) - size) // stride)
        off = (lo + (torch.rand(len(px), 2, generator=generator) * (hi - lo + 1)).long()) * stride   # px
        out[f'{name}_rgb'] = torch.stack([im[y:y + crop_wh[1], x:x + crop_wh[0]]
                                          for im, (x, y) in zip(rgb, off.tolist())])
        out[f'{name}_px'] = px - off
    return out


def step_loss(model, batch, cfg, step, device):
    """Forward both encoders on a batch and return the total loss of Sec. II-A and its terms."""
    s = model.cfg.out_stride
    if cfg.crop:
        g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + 700_001 + step)    # the windows of this step
        batch = crop_batch(batch, cfg.crop, s, g)
    phi_grasp, phi_place, phi_wrist = model(batch['grasp_rgb'], batch['place_rgb'], batch['wrist_rgb'],
                                            cfg.bf16)
    cells = {k: M.px_to_cell(batch[k + '_px'].long(), s).to(device) for k in ('grasp', 'place', 'wrist')}
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + 500_009 + step)   # negatives of this step
    return M.pick_place_loss(phi_grasp, phi_place, phi_wrist,            # in fp32 (the maps are)
                             cells['grasp'], cells['place'], cells['wrist'],
                             negatives=cfg.negatives, K=cfg.K, grasp_place=cfg.grasp_place,
                             reg=cfg.reg, reg_weight=cfg.reg_weight, anchor=cfg.anchor, generator=g)


def random_batch(B, bin_wh, wrist_wh, generator):
    """B random uint8 images and pixels in the training set's layout (bench.py train); the wrist pixel is
    the image centre, as collected."""
    (W, H), (Ww, Hw) = bin_wh, wrist_wh
    img = lambda h, w: torch.randint(0, 256, (B, h, w, 3), dtype=torch.uint8, generator=generator)
    px = lambda: torch.stack([torch.randint(0, W, (B,), generator=generator),
                              torch.randint(0, H, (B,), generator=generator)], 1)
    return {'grasp_rgb': img(H, W), 'place_rgb': img(H, W), 'wrist_rgb': img(Hw, Ww),
            'grasp_px': px(), 'place_px': px(), 'wrist_px': torch.tensor([[Ww // 2, Hw // 2]] * B)}


def make_model(cfg, bin_wh, wrist_wh):
    """The PixelEmbedder of --model for these image sizes, with --D and --width-div applied."""
    over = dict(image_size=bin_wh, wrist_size=wrist_wh)
    if cfg.D is not None:
        over['D'] = cfg.D
    if cfg.width_div > 1:
        base = M.model_config(cfg.model)
        if any(c % cfg.width_div for c in (base.stem, *base.widths)):
            raise InputError(f'--width-div {cfg.width_div} does not divide the channels of --model '
                             f'{cfg.model} (stem {base.stem}, stages {base.widths})')
        over.update(stem=base.stem // cfg.width_div, widths=tuple(c // cfg.width_div for c in base.widths))
    mcfg = M.model_config(cfg.model, **over)
    M.check_fits(mcfg, bin_wh, wrist_wh, data=cfg.data)
    return M.PixelEmbedder(mcfg)


CKPT_KEYS = ('model', 'optimizer', 'step', 'model_config', 'config', 'rng')
REDO_CHECKPOINT = ('Pass a checkpoint written by train.py; if this is one from a killed or broken run, '
                   'delete it (or its run folder) and rerun the train.py command that made it.')


class CheckpointError(InputError):
    """A checkpoint file that is missing, unreadable, or not one of train.py's; the message names it."""


def save_checkpoint(path, model, opt, step, cfg):
    """Write the run's checkpoint, a dict of CKPT_KEYS, to `path` atomically."""
    ckpt = {'model': model.state_dict(), 'optimizer': opt.state_dict(), 'step': step,
            'model_config': asdict(model.cfg), 'config': vars(cfg), 'rng': {'torch': torch.get_rng_state()}}
    buf = io.BytesIO()      # serialised first: a full disk is then an OSError of the write (util.disk_full)
    torch.save(ckpt, buf)
    atomic_write_bytes(path, buf.getvalue())


def read_checkpoint(path, keys=('model', 'model_config'), mmap=False):
    """The dict of a train.py checkpoint, read with weights_only; a missing, truncated or foreign file, or
    one without `keys`, raises CheckpointError. mmap: map the file (a look at 'step' of a 521 MB one)."""
    if not os.path.isfile(path):
        raise CheckpointError(f'{path}: missing. Pass a train.py run folder (holding ckpt.pt) or its '
                              f'checkpoint file.')
    try:
        ckpt = torch.load(path, map_location='cpu', weights_only=True, mmap=mmap)
    except Exception as e:      # torch raises several types for a truncated or foreign file
        raise CheckpointError(f'{path}: not a readable checkpoint ({type(e).__name__}): truncated or not '
                              f'written by train.py. {REDO_CHECKPOINT}') from None
    missing = [k for k in keys if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise CheckpointError(f'{path}: not a train.py checkpoint (no {missing[0]!r}). {REDO_CHECKPOINT}')
    return ckpt


def load_checkpoint(path, keys=('model', 'model_config')):
    """(PixelEmbedder rebuilt from its saved config, in eval mode; the dict) of a checkpoint with `keys`."""
    ckpt = read_checkpoint(path, keys)
    try:
        model = M.PixelEmbedder(M.ModelConfig(**ckpt['model_config']))
        model.load_state_dict(ckpt['model'])
    except (AttributeError, TypeError, ValueError, RuntimeError) as e:   # weights that do not fit the config
        raise CheckpointError(f'{path}: its weights do not match its model config ({type(e).__name__}). '
                              + REDO_CHECKPOINT) from None
    return model.eval(), ckpt


def checkpoint_digest(path):
    """SHA-256 of a checkpoint file: offline_eval.py records it and table1.py compares it."""
    with open(path, 'rb') as f:
        return hashlib.file_digest(f, 'sha256').hexdigest()


def nonfinite(model, opt):
    """Names of the weights, buffers and optimiser state tensors that hold a NaN or an inf, and the count."""
    tensors = dict(model.state_dict())
    for i, state in opt.state_dict()['state'].items():
        tensors.update({f'optimizer.{i}.{k}': v for k, v in state.items()})
    floats = {k: v for k, v in tensors.items() if torch.is_tensor(v) and v.is_floating_point()}
    return [k for k, v in floats.items() if not torch.isfinite(v).all()], len(floats)


def read_metrics(path, max_step=None):
    """The rows of a metrics.jsonl (up to max_step). A torn last line, of a run killed while writing it,
    is dropped and said so on stderr; a bad line before it is an InputError naming it."""
    lines = open(path, 'rb').read().splitlines() if os.path.exists(path) else []    # a torn tail: bytes
    rows = []
    for i, line in enumerate(lines):
        try:
            rows += [json.loads(line)] if line.strip() else []
        except ValueError:                # UnicodeDecodeError is one too
            if i < len(lines) - 1:
                raise InputError(f'{path}: line {i + 1} is not a JSON record. Delete that line, or '
                                 f'train into another --out.') from None
            print(f'{path}: its last line is cut short (a run killed while writing it); dropped.',
                  file=sys.stderr, flush=True)
    return [r for r in rows if max_step is None or r['step'] <= max_step]


def append_metrics(path, row):
    """Append one row to metrics.jsonl and fsync it: a crash loses at most the line being written."""
    try:
        with open(path, 'a') as f:
            f.write(json.dumps(row) + '\n')
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        if e.errno in DISK_FULL:
            raise disk_full(os.path.dirname(os.path.abspath(path)), path) from None
        raise


def plot_losses(rows, path):
    """loss.png: the total loss and each of its terms over the steps, and the offline accuracies."""
    fig, ax = pyplot().subplots(figsize=(7, 4))
    ax2 = ax.twinx()
    for k in ('loss', 'con_gw', 'con_pw', 'con_gp', 'con_pg', 'reg',
              *sorted({k for r in rows for k in r if k.startswith('val/') and k.endswith('/mean')})):
        pts = [(r['step'], r[k]) for r in rows if k in r]     # rows differ in their terms
        if pts:
            val = k.startswith('val/')
            (ax2 if val else ax).plot(*zip(*pts), 'o--' if val else 'k' if k == 'loss' else '-',
                                      lw=1.5 if val or k == 'loss' else 0.8, label=k[4:-5] if val else k)
    ax.set(xlabel='step', ylabel='loss', yscale='log')
    ax2.set(ylabel='offline accuracy', ylim=(0, 1))
    for axis, where in ((ax, 'upper left'), (ax2, 'upper right')):
        if axis.lines:
            axis.legend(loc=where, fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def same_setting(key, saved, given):
    """Does a saved config value equal the one given to --resume? Paths compare as absolute paths."""
    def absolute(v):
        return [absolute(x) for x in v] if isinstance(v, list) else os.path.abspath(v) if isinstance(v, str) \
            else v
    return absolute(saved) == absolute(given) if key in PATH_FIELDS else saved == given


def open_run(cfg, ckpt_path, metrics_path):
    """(model, optimiser, start step) of a new run, or of the run in cfg.out continued with --resume (its
    weights, optimiser and RNG state); None when it already has cfg.steps steps. Refuses a run folder
    without --resume and a --resume with other flags than the run's (RESUME_FREE aside); checks the data.
    Writes config.json and cuts metrics.jsonl back to the checkpoint's step."""
    from dataset import GraspDataset
    model, ckpt = None, None
    if os.path.exists(ckpt_path):
        if not cfg.resume:
            raise InputError(f'{cfg.out} already holds a run ({ckpt_path}); pass --resume to continue it, '
                             f'or choose another --out.')
        model, ckpt = load_checkpoint(ckpt_path, CKPT_KEYS)
        diff = {k: (v, getattr(cfg, k, None)) for k, v in ckpt['config'].items()
                if k not in RESUME_FREE and not same_setting(k, v, getattr(cfg, k, None))}
        if diff:
            steps = ". A run's --steps sets its learning-rate schedule" if 'steps' in diff else ''
            raise InputError(f'--resume with a different config than the run in {cfg.out}: '
                             + ', '.join(f'{k}: saved {a!r} != given {b!r}' for k, (a, b) in diff.items())
                             + f"{steps}. Pass the run's own flags to continue it, or train into another "
                             f'--out.')
        if ckpt['step'] >= cfg.steps:
            print(f'{cfg.out}: already finished ({ckpt["step"]} steps); nothing to do.', file=sys.stderr)
            return None
    ds = GraspDataset(cfg.data)
    if ds.meta.get('split', 'train') != 'train':
        raise InputError(f'{cfg.data}: a {ds.meta["split"]} dataset; train on one collected with '
                         f'collect.py --split train (validation sets go to --val).')
    if cfg.max_samples > len(ds):
        raise InputError(f'--max-samples {cfg.max_samples}: {cfg.data} holds only {len(ds)} samples. Pass at '
                         f'most {len(ds)} (0: all), or collect more grasps.')
    if cfg.max_samples and cfg.max_samples < cfg.batch_size:
        raise InputError(f'--max-samples {cfg.max_samples} is fewer than one batch of {cfg.batch_size}. Pass '
                         f'a larger --max-samples or a smaller --batch-size.')
    if len(ds) < cfg.batch_size:
        raise InputError(f'{cfg.data}: {len(ds)} samples, fewer than one batch of {cfg.batch_size}. '
                         f'Pass a smaller --batch-size, or collect more grasps.')
    sizes = image_wh(ds[0]['grasp_rgb']), image_wh(ds[0]['wrist_rgb'])
    torch.manual_seed(cfg.seed)
    if ckpt is None:
        model = make_model(cfg, *sizes)
    else:   # the checkpoint's own architecture, whatever the preset's is now
        try:
            M.check_fits(model.cfg, *sizes, data=cfg.data)
        except ValueError as e:   # e.g. the data folder was re-collected at another preset's sizes
            raise InputError(f'--resume: the checkpoint in {cfg.out} ({ckpt["config"]["preset"]} preset) '
                             f'does not fit the data in {cfg.data}: {e}')
    s = model.cfg.out_stride
    if cfg.crop and (any(c % s for c in cfg.crop) or any(c > n for c, n in zip(cfg.crop, sizes[0]))):
        raise InputError(f'--crop {cfg.crop[0]} {cfg.crop[1]}: pass multiples of the model\'s output stride '
                         f'{s} within the {sizes[0][0]} x {sizes[0][1]} px bin images.')
    w, h = (n // s for n in (cfg.crop or model.cfg.image_size))
    if cfg.negatives in ('gamma', 'both') and cfg.K > w * h:
        raise InputError(f'--K {cfg.K}: more Gamma negatives than the {w * h} cells of the model\'s {w}x{h} '
                         f'embedding map. Pass --K {w * h} or fewer.')
    for p in cfg.val:       # before config.json: a refused run leaves its folder as it was
        first = GraspDataset(p)[0]
        M.check_fits(model.cfg, image_wh(first['grasp_rgb']), image_wh(first['wrist_rgb']), data=p)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    if ckpt is not None:
        opt.load_state_dict(ckpt['optimizer'])
        torch.set_rng_state(ckpt['rng']['torch'])
    write_json(os.path.join(cfg.out, 'config.json'), {'config': vars(cfg), 'model_config': asdict(model.cfg)})
    start = 0 if ckpt is None else ckpt['step']
    rows = read_metrics(metrics_path, max_step=start)      # drop lines logged after the last checkpoint
    atomic_writer(metrics_path, lambda tmp: open(tmp, 'w').writelines(json.dumps(r) + '\n' for r in rows))
    return model, opt, start


def train(cfg):
    """Train and return the final metrics row, holding the run folder's lock. Raises SystemExit on a
    refused run folder or a non-finite loss or weights."""
    import offline_eval as OE      # the validation's metric; a local import: offline_eval imports train
    cfg.resolve()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    ckpt_path, metrics_path = os.path.join(cfg.out, 'ckpt.pt'), os.path.join(cfg.out, 'metrics.jsonl')
    val_names = unique_names(cfg.val)          # refused before anything is written
    with hold_lock(cfg.out, 'train.py'):
        opened = open_run(cfg, ckpt_path, metrics_path)
        if opened is None:
            rows = read_metrics(metrics_path)
            return rows[-1] if rows else {}
        model, opt, start = opened
        saved = start or None          # the step of the last good checkpoint
        device = torch.device('cuda' if torch.cuda.is_available() else 'cpu')
        torch.backends.cudnn.benchmark = True      # fixed input sizes: let cuDNN pick its fastest kernels
        M.to_device(model, device).train()
        val_sets = {name: load_split(p, VAL_KEYS, cfg.val_max)      # metrics keys val/<name>/...
                    for name, p in zip(val_names, cfg.val)}
        data = load_split(cfg.data, TRAIN_KEYS, cfg.max_samples or None, cfg.ram_gb,
                          os.path.join(cfg.out, 'train_arrays'))
        where = 'in RAM' if not isinstance(data['grasp_rgb'], np.memmap) else \
            f'memory-mapped (over --ram-gb {cfg.ram_gb:g})'
        on = f'cuda ({torch.cuda.get_device_name(device)})' if device.type == 'cuda' else 'cpu'
        print(f'{cfg.out}: {cfg.steps - start} steps on {on}, {"bf16" if cfg.bf16 else "fp32"}, batch '
              f'{cfg.batch_size}, training set {sum(v.nbytes for v in data.values()) / 2 ** 30:.2f} GB '
              f'{where}', flush=True)

        def stop(why):
            kept = f'The last good checkpoint ({ckpt_path}, step {saved}) is kept' if saved else \
                'No checkpoint was written'
            raise SystemExit(f'train.py: {why}; stopping. {kept}. Lower --lr, or check the data, and train '
                             f'again.')
        bar = None if cfg.quiet else Progress(cfg.steps, desc=os.path.basename(os.path.normpath(cfg.out)),
                                              unit='step', start=start)
        acc, n_acc, t_data, t0, last = {}, 0, 0.0, time.time(), {}
        t_win = t0
        for step in range(start, cfg.steps):
            # ---- the method: one step of the loss of Sec. II-A
            td = time.time()
            idx = batch_at(len(data['grasp_rgb']), cfg.batch_size, cfg.seed, step).numpy()
            batch = {k: torch.from_numpy(v[idx]) for k, v in data.items()}
            if device.type == 'cuda':      # pinned: step_loss's copy to the GPU is then asynchronous
                batch = {k: v.pin_memory() for k, v in batch.items()}
            t_data += time.time() - td
            for group in opt.param_groups:
                group['lr'] = lr_at(cfg, step)
            loss, terms = step_loss(model, batch, cfg, step, device)
            if not torch.isfinite(loss):
                stop(f'non-finite loss {loss.item()} at step {step} '
                     f'({ {k: round(v.item(), 4) for k, v in terms.items()} })')
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            # ---- logging, validation, checkpoints
            for k, v in {'loss': loss, **terms}.items():
                acc[k] = acc.get(k, 0.0) + v.item()
            n_acc += 1
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                dt = time.time() - t_win
                last = {'step': done, **{k: v / n_acc for k, v in acc.items()},
                        'samples_per_s': n_acc * cfg.batch_size / dt, 'data_frac': t_data / dt,
                        'time_s': time.time() - t0}
                append_metrics(metrics_path, last)
                if cfg.quiet:
                    print(f'step {done}/{cfg.steps}: loss {last["loss"]:.4f}, {last["samples_per_s"]:.1f} '
                          f'samples/s, waiting for data {last["data_frac"]:.1%} of the time', flush=True)
                acc, n_acc, t_data, t_win = {}, 0, 0.0, time.time()
            if val_sets and ((cfg.val_every and done % cfg.val_every == 0) or done == cfg.steps):
                v = {f'val/{name}/{k}': a for name, arrays in val_sets.items()       # Sec. IV-A
                     for k, a in OE.offline_accuracy(model, arrays, autocast=cfg.bf16).items()}
                append_metrics(metrics_path, {'step': done, **v})
                last.update(v)
            if done % cfg.ckpt_every == 0 or done == cfg.steps:
                bad, n = nonfinite(model, opt)
                if bad:
                    stop(f'non-finite weights after step {done} ({len(bad)} of {n} tensors, first: {bad[0]})')
                save_checkpoint(ckpt_path, model, opt, done, cfg)
                saved = done
                plot_losses(read_metrics(metrics_path), os.path.join(cfg.out, 'loss.png'))
            if bar:
                bar.update(1, loss=loss.item(), **({'samples/s': round(last['samples_per_s'], 1),
                                                    'data': f"{last['data_frac']:.0%}"} if last else {}))
        if bar:
            bar.close()
        return last


def main(argv=None):
    last = train(TrainConfig(**vars(build_parser().parse_args(argv))))
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in last.items()}))


if __name__ == '__main__':
    run_main(main)
