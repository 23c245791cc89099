"""train.py's checkpoint, written and read: one dict {model, optimizer, step, model_config, config, rng},
written atomically, read with weights_only (no arbitrary pickle), and a model rebuilt from its saved config.
A missing, truncated or foreign file raises CheckpointError naming it and what to do."""
import hashlib
import io
import os
from dataclasses import asdict, fields

import torch

from model import ModelConfig, PixelEmbedder
from util import InputError, atomic_write_bytes


class CheckpointError(InputError):
    """A checkpoint file that is missing, unreadable, or not one of train.py's; the message names it."""


REDO_CHECKPOINT = ('Pass a checkpoint written by train.py; if this is one from a killed or broken run, '
                   'delete it (or its run folder) and rerun the train.py command that made it.')


def save_checkpoint(path, model, opt, step, cfg):
    """Write train.py's checkpoint of `model` (a PixelEmbedder), its optimiser `opt`, the step and the
    run's config `cfg` (a dataclass) to `path` atomically."""
    ckpt = {'model': model.state_dict(), 'optimizer': opt.state_dict(), 'step': step,
            'model_config': asdict(model.cfg), 'config': asdict(cfg), 'rng': {'torch': torch.get_rng_state()}}
    buf = io.BytesIO()         # serialised first: a full disk is then an OSError of the write (util.disk_full)
    torch.save(ckpt, buf)
    atomic_write_bytes(path, buf.getvalue())


def read_checkpoint(path, keys=('model', 'model_config'), map_location='cpu', mmap=False):
    """The dict of a train.py checkpoint (weights_only: no arbitrary pickle). A missing, truncated
    or foreign file, or one without `keys`, raises CheckpointError naming it and what to do.
    mmap: map the file instead of reading it (for a look at 'step' of a 521 MB paper checkpoint)."""
    if not os.path.isfile(path):
        raise CheckpointError(f'{path}: missing. Pass a train.py run folder (holding ckpt.pt) or its '
                              f'checkpoint file.')
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as e:      # torch raises several types for a truncated or foreign file
        raise CheckpointError(f'{path}: not a readable checkpoint ({type(e).__name__}): truncated or not '
                              f'written by train.py. {REDO_CHECKPOINT}') from None
    missing = [k for k in keys if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise CheckpointError(f'{path}: not a train.py checkpoint (no {missing[0]!r}). {REDO_CHECKPOINT}')
    return ckpt


def checkpoint_digest(path):
    """SHA-256 of a checkpoint file's bytes: offline_eval.py records it, table1.py compares it, so an
    evaluation is never reported for a checkpoint that replaced the one it scored (at the same step)."""
    with open(path, 'rb') as f:
        return hashlib.file_digest(f, 'sha256').hexdigest()


def load_checkpoint(path, map_location='cpu', keys=('model', 'model_config')):
    """Rebuild a PixelEmbedder from a train.py checkpoint (weights_only: no arbitrary pickle);
    `keys`: what the caller needs in it (read_checkpoint). -> (model in eval mode, the checkpoint dict)."""
    ckpt = read_checkpoint(path, keys, map_location)
    names = {f.name for f in fields(ModelConfig)}
    try:
        cfg = ModelConfig(**{k: v for k, v in ckpt['model_config'].items() if k in names})
        model = PixelEmbedder(cfg)
        model.load_state_dict(ckpt['model'])
    except (AttributeError, TypeError, ValueError, RuntimeError) as e:   # weights that do not fit the config
        raise CheckpointError(f'{path}: its weights do not match its model config ({type(e).__name__}). '
                              + REDO_CHECKPOINT) from None
    return model.eval(), ckpt
