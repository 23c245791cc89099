"""Train Phi_B and Phi_W on random grasps with the contrastive loss of Sec. II-A.

    python train.py --data data/train50 --out runs/full_gamma_gp --negatives both --grasp-place
    python train.py ... --resume          # continue a killed run (same flags)

A run folder holds config.json (resolved config), metrics.jsonl (one JSON line
per log interval and per validation, each on disk before the next step), loss.png,
and ckpt.pt, a dict {model, optimizer, step, model_config, config, rng} written
atomically every --ckpt-every steps and at the end, only when every weight is
finite. The training set is loaded once into numpy arrays (in RAM, or memory-mapped
over --ram-gb); batches and negatives are drawn from generators seeded by (seed, step),
so a resumed run equals an uninterrupted one. One train.py at a time writes a run
folder (its .lock).

Choices the paper leaves open are marked `# Note:` here and listed in docs/choices.md.
"""
import argparse
import dataclasses
import hashlib
import io
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

import model as M
import presets
from util import (DISK_FULL, InputError, Progress, arg, atomic_write_bytes, atomic_writer, config_parser,
                  disk_full, float_in, hold_lock, image_wh, int_in, nonneg_int, positive_int, pyplot,
                  run_main, save_figure, thread_count, unique_names, use_bf16, write_json)

TRAIN_KEYS = ('grasp_rgb', 'place_rgb', 'wrist_rgb', 'grasp_px', 'place_px', 'wrist_px')
VAL_KEYS = TRAIN_KEYS + ('grasp_seg', 'place_seg', 'object_id')
# Flags that may differ between a run and its --resume (they do not change the result). Not --steps:
# it sets the learning-rate schedule.
RESUME_FREE = ('resume', 'log_every', 'ckpt_every', 'threads', 'quiet', 'ram_gb')
PATH_FIELDS = ('data', 'out', 'val')     # compared as absolute paths on --resume: X/ is X

# Per-preset defaults of the flags marked "from --preset" below: presets.PRESETS[preset]['train'].
PRESETS = {name: p['train'] for name, p in presets.PRESETS.items()}


@dataclass
class TrainConfig:
    """Resolved training config; stored in RUN/config.json and in every checkpoint."""
    data: str = arg(None, 'training dataset folder (collect.py --split train)', required=True)
    out: str = arg(None, 'run folder to create (or continue with --resume)', required=True)
    preset: str = arg('quick', 'quick (laptop), paper (Sec. IV scale, for a GPU) or smoke (tiny, for tests)',
                      choices=lambda: sorted(PRESETS))
    model: str = arg(None, 'architecture: a presets.MODELS name (model.model_config)',
                     choices=lambda: list(presets.MODELS))
    D: int = arg(None, 'embedding size D; unset: the architecture\'s (presets.MODELS: 64 for quick and '
                       'paper)', bound=int_in(1, 4096))
    width_div: int = arg(1, 'divide the stem\'s and every stage\'s channels by N: a test-only size override '
                            '(the paper preset end to end at a fraction of its cost); 1: the architecture as '
                            'named', bound=positive_int)
    steps: int = arg(None, 'optimiser steps', bound=positive_int)
    batch_size: int = arg(None, 'samples per step; each is 2 bin images + 1 wrist image', bound=positive_int)
    # Adam's step is about lr in weight units: above 1 every weight leaves its scale in a step (and near
    # 1e38, lr / (1 - beta1) overflows fp32)
    lr: float = arg(None, 'Adam learning rate, in (0, 1]', bound=float_in(0, 1, lo_open=True))
    # Note: the paper gives no schedule; a cosine decay to 0 over --steps is our choice.
    schedule: str = arg('cosine', 'learning-rate schedule: cosine (decay to 0 over --steps) or constant',
                        choices=['cosine', 'constant'])
    max_samples: int = arg(0, 'train on the first N samples of --data only (0: all); for data-size sweeps',
                           bound=nonneg_int)
    seed: int = arg(0, 'seed of the weights, batches and negatives', bound=int_in(0, 10**9))
    negatives: str = arg('both', 'negatives of Sec. II-B: full (every other cell of the map), '
                                 'gamma (K cells at Gamma distances), both (the two lists)',
                         choices=['full', 'gamma', 'both'])
    # Note: the paper does not give K.
    K: int = arg(128, 'number of Gamma negatives per map, at most its cells', bound=positive_int)
    grasp_place: bool = arg(True, 'Grasp:Place: also contrast g<->p and p<->g (off: only the two wrist '
                                  'terms)')
    # Note: the paper writes L_con(phi_g, phi_w, v_g), anchor = the map's embedding ('map'). We swap anchor
    # and positive ('query'), better on Val Train: docs/choices.md; docs/results.md has both
    # tables.
    anchor: str = arg('query', 'anchor of each L_con: map (as written: g or p, the map\'s own embedding) or '
                               'query (swapped: w or the other bin\'s embedding, a softmax over the map\'s '
                               'cells)', choices=['map', 'query'])
    # Note: the paper sums L_reg over g, p, w and all negatives (~1800 at the quick scale; 'sum'); we average
    # ('mean').
    reg: str = arg('mean', 'L_reg reduction over [g, p, w, negatives]: sum (the paper, literal) or mean',
                   choices=['sum', 'mean'])
    reg_weight: float = arg(1.0, 'weight of the L_reg term', bound=float_in(0))
    precision: str = arg('auto', 'bf16 autocast (the loss stays fp32), fp32, or auto: bf16 on CUDA and on '
                                 'CPUs with AMX/AVX512-BF16, else fp32 (bf16 is emulated, ~7x slower, on '
                                 'AVX2 CPUs)', choices=['auto', 'bf16', 'fp32'])
    val: list = arg(None, 'validation dataset folders for offline accuracy (Sec. IV-A)', factory=list,
                    nargs='*', metavar='DIR')
    val_every: int = arg(0, 'validate every N steps (0: only at the end)', bound=nonneg_int)
    val_max: int = arg(500, 'samples of each validation set used', bound=positive_int)
    log_every: int = arg(20, 'steps per metrics line', bound=positive_int)
    ckpt_every: int = arg(100, 'steps per checkpoint', bound=positive_int)
    threads: int = arg(0, f"torch CPU threads, at most the host's {os.cpu_count()} cores (0: torch's "
                          "default)", bound=thread_count)
    ram_gb: float = arg(8.0, 'hold the training set in RAM when it is smaller than this (GB), else in memory-'
                             'mapped scratch files in --out, paged from disk by the OS', bound=float_in(0))
    resume: bool = arg(False, 'continue the run in --out from its checkpoint')
    quiet: bool = arg(False, 'no progress bar')

    def resolve(self):
        """Fill the preset fields left unset; check every bounded field (of a config built in code too)."""
        if self.preset not in PRESETS:
            raise ValueError(f'unknown preset {self.preset!r}')
        for k, v in PRESETS[self.preset].items():
            if getattr(self, k) is None:
                setattr(self, k, v)
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.metadata['bound'] and value is not None:
                try:
                    f.metadata['bound'](str(value))
                except argparse.ArgumentTypeError as e:
                    raise InputError(f'argument --{f.name.replace("_", "-")}: {e}') from None
        return self

    @property
    def bf16(self):
        """Use bf16 autocast? util.use_bf16 of --precision."""
        return use_bf16(self.precision)


def build_parser():
    """argparse flags from TrainConfig (util.config_parser), the preset fields' defaults listed per preset."""
    return config_parser(TrainConfig, PRESETS, description=__doc__.split('\n')[0])


# ----------------------------------------------------------------------------- data

def load_split(path, keys, limit=None, ram_gb=math.inf, scratch=None):
    """The first `limit` samples (None: all) of a dataset folder as a dict of (N, ...) numpy arrays.

    Filled shard by shard into preallocated arrays: loading peaks at the result plus one decompressed shard.
    A set over `ram_gb` (the paper preset's 40 000 samples take 49 GB of TRAIN_KEYS) goes into memory-mapped
    files `scratch`.KEY instead: the OS keeps in RAM what fits and pages the rest from disk.
    """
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
    """A writable np.memmap of a new file at `path`, its blocks allocated up front (a full disk is then an
    InputError here, not a SIGBUS at a later write) and the file unlinked once open: its space lasts as long
    as the run, and a killed run leaves no file behind."""
    with open(path, 'wb+') as f:
        os.unlink(path)
        try:
            os.posix_fallocate(f.fileno(), 0, math.prod(shape) * np.dtype(dtype).itemsize)
        except OSError as e:
            if e.errno in DISK_FULL:
                raise disk_full(os.path.dirname(os.path.abspath(path)), path) from None
            raise
        return np.memmap(f, dtype, 'r+', shape=shape)


def image_sizes(arrays):
    """(W, H) of bin images and (W_w, H_w) of wrist images of a sample or a dict of (N, H, W, 3) arrays."""
    return image_wh(arrays['grasp_rgb']), image_wh(arrays['wrist_rgb'])


class BatchOrder:
    """Batch indices of step t: an epoch-wise permutation seeded by (seed, epoch), drop-last."""

    def __init__(self, n, batch_size, seed):
        if n < batch_size:
            raise ValueError(f'dataset of {n} samples is smaller than one batch of {batch_size}')
        self.n, self.B, self.seed = n, batch_size, seed
        self.per_epoch = n // batch_size
        self._epoch, self._perm = None, None

    def __call__(self, step):
        epoch, k = divmod(step, self.per_epoch)
        if epoch != self._epoch:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            self._epoch, self._perm = epoch, torch.randperm(self.n, generator=g)
        return self._perm[k * self.B:(k + 1) * self.B]


# ----------------------------------------------------------------------------- one step

def lr_at(cfg, step):
    """Learning rate of step t: cosine from --lr to 0 over --steps, or constant."""
    if cfg.schedule == 'constant':
        return cfg.lr
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))


def step_loss(model, batch, cfg, step, device):
    """Forward both encoders on a batch and return the total loss of Sec. II-A and its terms."""
    s = model.cfg.out_stride
    phi_grasp, phi_place, phi_wrist = model(batch['grasp_rgb'], batch['place_rgb'], batch['wrist_rgb'],
                                            cfg.bf16)
    cells = {k: M.px_to_cell(batch[k + '_px'].long(), s).to(device) for k in ('grasp', 'place', 'wrist')}
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + 500_009 + step)   # negatives of this step
    # the loss math in fp32 (the maps are)
    return M.pick_place_loss(phi_grasp, phi_place, phi_wrist,
                             cells['grasp'], cells['place'], cells['wrist'],
                             negatives=cfg.negatives, K=cfg.K, grasp_place=cfg.grasp_place,
                             reg=cfg.reg, reg_weight=cfg.reg_weight, anchor=cfg.anchor, generator=g)


def random_batch(B, bin_wh, wrist_wh, generator):
    """A batch of B random uint8 images and pixels in the training set's layout (for timing a step:
    bench.py train); the wrist pixel is the image centre, as collected."""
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


# ----------------------------------------------------------------------------- checkpoint

CKPT_KEYS = ('model', 'optimizer', 'step', 'model_config', 'config', 'rng')
REDO_CHECKPOINT = ('Pass a checkpoint written by train.py; if this is one from a killed or broken run, '
                   'delete it (or its run folder) and rerun the train.py command that made it.')


class CheckpointError(InputError):
    """A checkpoint file that is missing, unreadable, or not one of train.py's; the message names it."""


def save_checkpoint(path, model, opt, step, cfg):
    """Write the run's checkpoint, a dict of CKPT_KEYS, to `path` atomically."""
    ckpt = {'model': model.state_dict(), 'optimizer': opt.state_dict(), 'step': step,
            'model_config': asdict(model.cfg), 'config': asdict(cfg), 'rng': {'torch': torch.get_rng_state()}}
    buf = io.BytesIO()      # serialised first: a full disk is then an OSError of the write (util.disk_full)
    torch.save(ckpt, buf)
    atomic_write_bytes(path, buf.getvalue())


def read_checkpoint(path, keys=('model', 'model_config'), mmap=False):
    """The dict of a train.py checkpoint, read with weights_only (no arbitrary pickle); a missing, truncated
    or foreign file, or one without `keys`, raises CheckpointError. mmap: map the file instead of reading it
    (for a look at 'step' of a 521 MB paper checkpoint)."""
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
    """SHA-256 of a checkpoint file: offline_eval.py records it and table1.py compares it, so no evaluation is
    reported for a checkpoint that replaced the one it scored (at the same step)."""
    with open(path, 'rb') as f:
        return hashlib.file_digest(f, 'sha256').hexdigest()


# ----------------------------------------------------------------------------- run folder

def nonfinite(model, opt):
    """Names of the model's weights and buffers and of the optimiser's state tensors that hold a NaN
    or an inf, and how many tensors were checked."""
    tensors = dict(model.state_dict())
    for i, state in opt.state_dict()['state'].items():
        tensors.update({f'optimizer.{i}.{k}': v for k, v in state.items()})
    floats = {k: v for k, v in tensors.items() if torch.is_tensor(v) and v.is_floating_point()}
    return [k for k, v in floats.items() if not torch.isfinite(v).all()], len(floats)


def read_metrics(path, max_step=None):
    """The rows of a metrics.jsonl (up to max_step). A torn last line, of a run killed while writing it,
    is left out and said so on stderr; a bad line before it is an InputError naming it."""
    if not os.path.exists(path):
        return []
    with open(path, 'rb') as f:           # bytes: a torn tail may be cut inside a UTF-8 character
        lines = f.read().splitlines()
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except ValueError:                # UnicodeDecodeError is one too
            if i < len(lines) - 1:
                raise InputError(f'{path}: line {i + 1} is not a JSON record. Delete that line, or '
                                 f'train into another --out.') from None
            print(f'{path}: its last line is cut short (a run killed while writing it); dropped.',
                  file=sys.stderr, flush=True)
    return [r for r in rows if max_step is None or r['step'] <= max_step]


def write_metrics(path, rows):
    """Rewrite metrics.jsonl with `rows`, atomically (a crash leaves the old file or the new one)."""
    def write(tmp):
        with open(tmp, 'w') as f:
            f.writelines(json.dumps(r) + '\n' for r in rows)
    atomic_writer(path, write)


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
    plt = pyplot()
    tr = [r for r in rows if 'loss' in r]
    va = [r for r in rows if any(k.startswith('val/') for k in r)]
    fig, ax = plt.subplots(figsize=(7, 4))
    if tr:
        ax.plot([r['step'] for r in tr], [r['loss'] for r in tr], 'k', label='L (total)')
        for k in ('con_gw', 'con_pw', 'con_gp', 'con_pg', 'reg'):
            pts = [(r['step'], r[k]) for r in tr if k in r]     # rows may differ in their terms
            if pts:
                ax.plot(*zip(*pts), lw=0.8, label=k)
    ax.set_xlabel('step'), ax.set_ylabel('loss'), ax.set_yscale('log')
    ax.legend(loc='upper left', fontsize=7)
    if va:
        ax2 = ax.twinx()
        for k in sorted({k for r in va for k in r if k.endswith('/mean')}):
            pts = [(r['step'], r[k]) for r in va if k in r]
            ax2.plot(*zip(*pts), 'o--', label=k.replace('val/', '').replace('/mean', ''))
        ax2.set_ylabel('offline accuracy'), ax2.set_ylim(0, 1), ax2.legend(loc='upper right', fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


# ----------------------------------------------------------------------------- main

@dataclass
class Run:
    """A run set up by open_run, ready for the loop; saved_step: its last checkpoint's (None: none yet)."""
    device: torch.device
    model: M.PixelEmbedder
    opt: torch.optim.Optimizer
    start: int
    val_sets: dict
    ckpt_path: str
    metrics_path: str
    saved_step: int = None


def _abs(v):
    """A path, or a list of paths, made absolute (anything else as it is)."""
    return [_abs(x) for x in v] if isinstance(v, list) else os.path.abspath(v) if isinstance(v, str) else v


def same_setting(key, saved, given):
    """Does a run's saved config value equal the one given to --resume? Paths compare as absolute paths."""
    return _abs(saved) == _abs(given) if key in PATH_FIELDS else saved == given


def read_resume(cfg, ckpt_path):
    """(model, checkpoint) to resume from ((None, None): a new run). Refuses a finished run folder without
    --resume and a --resume with other flags than the run's (RESUME_FREE aside)."""
    if not os.path.exists(ckpt_path):
        return None, None
    if not cfg.resume:
        raise SystemExit(f'{cfg.out} already holds a run ({ckpt_path}); pass --resume to continue it, '
                         f'or choose another --out.')
    model, ckpt = load_checkpoint(ckpt_path, CKPT_KEYS)
    diff = {k: (v, getattr(cfg, k)) for k, v in ckpt['config'].items()
            if k not in RESUME_FREE and not same_setting(k, v, getattr(cfg, k, None))}
    if diff:
        raise SystemExit(f'--resume with a different config than the run in {cfg.out}: '
                         + ', '.join(f'{k}: saved {a!r} != given {b!r}' for k, (a, b) in diff.items())
                         + ('. A run\'s --steps sets its learning-rate schedule' if 'steps' in diff else '')
                         + '. Pass the run\'s own flags to continue it, or train into another --out.')
    return model, ckpt


def open_training_set(cfg):
    """Check the training set (a train split, at least one batch in the samples used) -> its image_sizes."""
    from dataset import GraspDataset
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
    return image_sizes(ds[0])


def check_K(cfg, mcfg):
    """Refuse more Gamma negatives than the embedding map has cells (InputError)."""
    w, h = (n // mcfg.out_stride for n in mcfg.image_size)
    if cfg.negatives in ('gamma', 'both') and cfg.K > w * h:
        raise InputError(f'--K {cfg.K}: more Gamma negatives than the {w * h} cells of the model\'s {w}x{h} '
                         f'embedding map. Pass --K {w * h} or fewer.')


def open_run(cfg):
    """Set up the run in cfg.out (whose lock the caller holds), or continue it with --resume: check the
    data, build the model and the optimiser (weights, optimiser and RNG state from the checkpoint on
    --resume), write config.json, cut metrics.jsonl back to the checkpoint's step, load the validation
    sets. Returns a Run, or None when the checkpoint already has cfg.steps steps."""
    device = torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    if device.type == 'cuda':
        torch.backends.cudnn.benchmark = True      # fixed input sizes: let cuDNN pick the fastest kernels
    ckpt_path, metrics_path = os.path.join(cfg.out, 'ckpt.pt'), os.path.join(cfg.out, 'metrics.jsonl')
    val_names = unique_names(cfg.val)            # the metrics' keys, val/<name>/...: one per folder
    model, ckpt = read_resume(cfg, ckpt_path)
    if ckpt is not None and ckpt['step'] >= cfg.steps:
        print(f'{cfg.out}: already finished ({ckpt["step"]} steps); nothing to do.', file=sys.stderr)
        return None
    bin_wh, wrist_wh = open_training_set(cfg)
    torch.manual_seed(cfg.seed)
    if ckpt is None:
        model = make_model(cfg, bin_wh, wrist_wh)
    else:   # the checkpoint's own architecture, whatever the preset's is now
        try:
            M.check_fits(model.cfg, bin_wh, wrist_wh, data=cfg.data)
        except ValueError as e:   # e.g. the data folder was re-collected at another preset's sizes
            raise SystemExit(f'--resume: the checkpoint in {cfg.out} ({ckpt["config"]["preset"]} preset) '
                             f'does not fit the data in {cfg.data}: {e}')
    check_K(cfg, model.cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    start = 0 if ckpt is None else ckpt['step']
    if ckpt is not None:
        opt.load_state_dict(ckpt['optimizer'])
        torch.set_rng_state(ckpt['rng']['torch'])
    M.to_device(model, device).train()
    write_json(os.path.join(cfg.out, 'config.json'), {'config': asdict(cfg),
                                                       'model_config': asdict(model.cfg)})
    rows = read_metrics(metrics_path, max_step=start)      # drop lines logged after the last checkpoint
    write_metrics(metrics_path, rows)
    val_sets = {}
    for name, p in zip(val_names, cfg.val):
        val_sets[name] = arrays = load_split(p, VAL_KEYS, cfg.val_max)
        M.check_fits(model.cfg, *image_sizes(arrays), data=p)
    return Run(device=device, model=model, opt=opt, start=start, val_sets=val_sets, ckpt_path=ckpt_path,
               metrics_path=metrics_path, saved_step=None if ckpt is None else start)


def stop(run, why):
    """End a run that went non-finite: exit 1 with `why` and what is kept."""
    kept = (f'The last good checkpoint ({run.ckpt_path}, step {run.saved_step}) is kept'
            if run.saved_step is not None else 'No checkpoint was written')
    raise SystemExit(f'train.py: {why}; stopping. {kept}. Lower --lr, or check the data, and train again.')


def train(cfg: TrainConfig):
    """Train and return the final metrics row, holding the run folder's lock. Raises SystemExit on a
    refused run folder or a non-finite loss or weights."""
    cfg.resolve()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    with hold_lock(cfg.out, 'train.py'):
        run = open_run(cfg)
        if run is None:
            rows = read_metrics(os.path.join(cfg.out, 'metrics.jsonl'))
            return rows[-1] if rows else {}
        return run_steps(cfg, run)


def run_steps(cfg, run):
    """The training loop of an open run, from run.start to cfg.steps; returns the last metrics row."""
    import offline_eval as OE      # the validation's metric; a local import: offline_eval imports train
    model, opt, device = run.model, run.opt, run.device
    acc = {}                   # sums over the log window of the loss and every term it returns
    n_acc, t_data, t_win, last = 0, 0.0, time.time(), {}
    bar = None if cfg.quiet else Progress(cfg.steps, desc=os.path.basename(os.path.normpath(cfg.out)),
                                          unit='step', start=run.start)
    t0 = time.time()
    data = load_split(cfg.data, TRAIN_KEYS, cfg.max_samples or None, cfg.ram_gb,
                      os.path.join(cfg.out, 'train_arrays'))
    order = BatchOrder(len(data['grasp_rgb']), cfg.batch_size, cfg.seed)
    gb, where = sum(v.nbytes for v in data.values()) / 2 ** 30, 'in RAM'
    if isinstance(data['grasp_rgb'], np.memmap):
        where = f'memory-mapped (over --ram-gb {cfg.ram_gb:g})'
    on = f'cuda ({torch.cuda.get_device_name(device)})' if device.type == 'cuda' else 'cpu'
    print(f'{cfg.out}: {cfg.steps - run.start} steps on {on}, {"bf16" if cfg.bf16 else "fp32"}, '
          f'batch {cfg.batch_size}, training set {gb:.2f} GB {where}', flush=True)
    for step in range(run.start, cfg.steps):
        # ---- the method: one step of the loss of Sec. II-A
        td = time.time()
        idx = order(step).numpy()
        batch = {k: torch.from_numpy(v[idx]) for k, v in data.items()}
        if device.type == 'cuda':      # pinned: step_loss's copy to the GPU is then asynchronous
            batch = {k: v.pin_memory() for k, v in batch.items()}
        t_data += time.time() - td
        for group in opt.param_groups:
            group['lr'] = lr_at(cfg, step)
        loss, terms = step_loss(model, batch, cfg, step, device)
        if not torch.isfinite(loss):
            stop(run, f'non-finite loss {loss.item()} at step {step} '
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
            append_metrics(run.metrics_path, last)
            if cfg.quiet:
                print(f'step {done}/{cfg.steps}: loss {last["loss"]:.4f}, {last["samples_per_s"]:.1f} '
                      f'samples/s, waiting for data {last["data_frac"]:.1%} of the time', flush=True)
            acc = {}
            n_acc, t_data, t_win = 0, 0.0, time.time()
        if run.val_sets and ((cfg.val_every and done % cfg.val_every == 0) or done == cfg.steps):
            v = {f'val/{name}/{k}': a for name, arrays in run.val_sets.items()       # Sec. IV-A
                 for k, a in OE.offline_accuracy(model, arrays, autocast=cfg.bf16).items()}
            append_metrics(run.metrics_path, {'step': done, **v})
            last.update(v)
        if done % cfg.ckpt_every == 0 or done == cfg.steps:
            bad, n = nonfinite(model, opt)
            if bad:
                stop(run, f'non-finite weights after step {done} ({len(bad)} of {n} tensors, first: '
                          f'{bad[0]})')
            save_checkpoint(run.ckpt_path, model, opt, done, cfg)
            run.saved_step = done
            plot_losses(read_metrics(run.metrics_path), os.path.join(cfg.out, 'loss.png'))
        if bar:
            bar.update(1, loss=loss.item(), **({'samples/s': round(last['samples_per_s'], 1),
                                                'data': f"{last['data_frac']:.0%}"} if last else {}))
    if bar:
        bar.close()
    return last


def main(argv=None):
    args = build_parser().parse_args(argv)
    cfg = TrainConfig(**vars(args))
    last = train(cfg)
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in last.items()}))


if __name__ == '__main__':
    run_main(main)
