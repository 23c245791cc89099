"""Procedural DTD-style textures for the boxes, and the texture pools of Fig. 4 (Sec. IV; docs/data.md).

The paper textures its boxes with images of the Describable Textures Dataset (DTD), which cannot be downloaded
here: one numpy generator per class (texture_patterns.py) draws textures of the same ten classes, and
`--texture-dir DIR` takes a real DTD folder instead. A pool is a list of `TextureRef`s (texture_pool,
pool_from_args); load_texture gives each image, (H, W, 3) uint8.

    python textures.py --sheet sheet.png [--texture-dir dtd/]    # Fig. 4
"""
import argparse
import functools
from pathlib import Path
from typing import NamedTuple, Union

import numpy as np

from presets import SPLITS
# GENERATORS and make_texture are re-exported for callers
from texture_patterns import (GENERATORS, HELDOUT_CLASSES, TEXTURE_SIZE, TRAIN_CLASSES, _check_class,
                              make_texture)
from util import ArgParser, InputError, int_in, run_main, save_figure

# Note: "val seen" needs other textures of the training classes: training indices are 0..999, its 1000..
MAX_TRAIN_PER_CLASS = 1000
# Note: the paper does not say how many textures "val seen" / "val unseen" use. 20 per class, so that one draw
# of textures moves a floor less than the seeds of a learned row do (docs/results.md).
N_VAL_PER_CLASS = 20
DTD_EXTENSIONS = ('.jpg', '.jpeg', '.png')


class TextureRef(NamedTuple):
    """One texture: `key` is a procedural index (int) or a DTD file path relative to the texture dir (str)."""
    cls: str
    key: Union[int, str]


# ----------------------------------------------------------------------------- texture references and pools
def load_texture(ref: TextureRef, size: int = TEXTURE_SIZE, texture_dir=None) -> np.ndarray:
    """The image of `ref`, (size, size, 3) uint8: procedural, or a DTD file centre-cropped and resized."""
    if isinstance(ref.key, str):
        if texture_dir is None:
            raise ValueError(f'{ref} names a DTD file but no texture_dir was given')
        from PIL import Image
        path = Path(texture_dir) / ref.key
        try:
            with Image.open(path) as im:
                im = im.convert('RGB')
                w, h = im.size
                s = min(w, h)
                im = im.crop(((w - s) // 2, (h - s) // 2, (w - s) // 2 + s, (h - s) // 2 + s))
                return np.asarray(im.resize((size, size), Image.Resampling.LANCZOS), np.uint8).copy()
        except (OSError, ValueError) as e:         # PIL's UnidentifiedImageError is an OSError
            raise InputError(f'{path}: not a readable image ({type(e).__name__}: {e}). Replace it in '
                             f'--texture-dir, or remove it (the pool then takes the next file).') from None
    return _procedural(ref.cls, ref.key, size).copy()


# the pools of one process share textures
@functools.lru_cache(maxsize=256)
def _procedural(cls, index, size):
    return make_texture(cls, index, size)


def _dtd_files(texture_dir, cls, needed, why):
    """Sorted image file names of one DTD class; refuse if fewer than `needed`."""
    folder = Path(texture_dir) / 'images' / cls
    if not folder.is_dir():
        raise InputError(f'texture class folder {folder} is missing (expected DTD layout '
                         f'{Path(texture_dir) / "images" / "<class>" / "*.jpg"}). Pass a DTD folder as '
                         f'--texture-dir, or leave it out for the procedural textures.')
    files = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in DTD_EXTENSIONS)
    if len(files) < needed:
        raise InputError(f'--texture-dir {texture_dir}: texture class {cls!r} in {folder} has {len(files)} '
                         f'images, needs at least {needed} ({why}). Add images to that folder, or pass a '
                         f'--texture-dir with more.')
    return files


def texture_pool(split, n_textures=50, texture_dir=None, train_classes=TRAIN_CLASSES,
                 heldout_classes=HELDOUT_CLASSES, n_val_per_class=N_VAL_PER_CLASS, draw=0):
    """The textures of one split (Fig. 4, Table I), class by class in a fixed order: 'train' / 'val_train',
    n_textures / len(train_classes) per training class (indices 0.., or the first files), so a smaller pool
    is inside a larger one; 'val_seen', n_val_per_class others per training class (indices
    MAX_TRAIN_PER_CLASS.., or the last files); 'val_unseen', n_val_per_class per held-out class. draw k > 0:
    the k-th next n_val_per_class procedural textures of a class, for another val_seen / val_unseen set."""
    # Note: the paper's "val train" is held-out grasps on the training textures, so it has their pool.
    # Note: a real DTD folder's files are taken in sorted order; DTD's own train/val splits are not used.
    if split not in SPLITS:
        raise ValueError(f'unknown split {split!r}; valid splits are: {", ".join(SPLITS)}')
    train_classes, heldout_classes = tuple(train_classes), tuple(heldout_classes)
    for flag, named in (('--train-classes', train_classes), ('--heldout-classes', heldout_classes)):
        twice = next((c for c in named if named.count(c) > 1), None)
        if twice:       # a pool of "10 textures" would hold fewer distinct ones
            raise InputError(f'{flag} names {twice!r} twice. Name each class once.')
    if set(train_classes) & set(heldout_classes):
        both = ', '.join(sorted(set(train_classes) & set(heldout_classes)))
        raise InputError(f'--train-classes and --heldout-classes both name {both}: a held-out class must be '
                         f'unseen in training. Name each class in one of the two.')
    n_cls = len(train_classes)
    if n_textures <= 0 or n_textures % n_cls:
        raise ValueError(f'n_textures must be a positive multiple of the {n_cls} training classes, '
                         f'got {n_textures!r}')
    per_class = n_textures // n_cls
    if per_class > MAX_TRAIN_PER_CLASS:
        raise ValueError(f'at most {MAX_TRAIN_PER_CLASS} training textures per class '
                         f'(n_textures <= {MAX_TRAIN_PER_CLASS * n_cls}), got {per_class}')
    if draw and (texture_dir is not None or split not in ('val_seen', 'val_unseen')):
        raise InputError(f'--texture-draw {draw}: another draw exists only of the procedural val_seen and '
                         f'val_unseen textures. Pass --texture-draw 0 here.')
    refs = []
    for cls in heldout_classes if split == 'val_unseen' else train_classes:
        if texture_dir is None:
            _check_class(cls)
            n = n_val_per_class if split in ('val_seen', 'val_unseen') else per_class
            first = (MAX_TRAIN_PER_CLASS if split == 'val_seen' else 0) + draw * n
            keys = range(first, first + n)
        else:
            if split == 'val_unseen':
                files = _dtd_files(texture_dir, cls, n_val_per_class, f'{n_val_per_class} for val unseen')
                names = files[:n_val_per_class]
            else:
                files = _dtd_files(texture_dir, cls, per_class + n_val_per_class,
                                   f'{per_class} for training + {n_val_per_class} for val seen, disjoint')
                names = files[-n_val_per_class:] if split == 'val_seen' else files[:per_class]
            keys = [f'images/{cls}/{name}' for name in names]
        refs.extend(TextureRef(cls, k) for k in keys)
    return refs


# ----------------------------------------------------------------------------- flags, and the Fig. 4 sheet
def _class_list(text):
    names = tuple(c.strip() for c in text.split(',') if c.strip())
    if not names:
        raise argparse.ArgumentTypeError('expected a comma-separated list of class names')
    return names


def add_texture_args(parser):
    """The texture flags of collect.py, kitting_demo.py and textures.py (plain argparse)."""
    parser.add_argument('--texture-dir', help='real DTD folder (DIR/images/<class>/*.jpg) to use instead of '
                                              'the procedural textures (default: None, procedural)')
    parser.add_argument('--train-classes', type=_class_list, default=TRAIN_CLASSES,
                        help='comma-separated classes of the train / val seen textures (default: '
                             + ','.join(TRAIN_CLASSES) + ')')
    parser.add_argument('--heldout-classes', type=_class_list, default=HELDOUT_CLASSES,
                        help='comma-separated held-out classes of the val unseen textures (default: '
                             + ','.join(HELDOUT_CLASSES) + ')')
    parser.add_argument('--texture-draw', type=int_in(0, 1000), default=0, metavar='K',
                        help='val_seen / val_unseen: the K-th next textures of each class, which no reported '
                             'pool uses, for a second test set (default: 0, the reported ones)')
    return parser


def pool_from_args(args, split, n_textures):
    return texture_pool(split, n_textures, texture_dir=args.texture_dir, train_classes=args.train_classes,
                        heldout_classes=args.heldout_classes,
                        draw=args.texture_draw if split in ('val_seen', 'val_unseen') else 0)


def write_sheet(path, size=TEXTURE_SIZE, texture_dir=None, train_classes=TRAIN_CLASSES,
                heldout_classes=HELDOUT_CLASSES):
    """Fig. 4: rows train, val seen and val unseen, one column per class; written atomically as a PNG."""
    from matplotlib.figure import Figure

    def first_of_each(split):
        pool = texture_pool(split, len(train_classes), texture_dir, train_classes, heldout_classes, 1)
        return [load_texture(ref, size, texture_dir) for ref in pool]

    rows = [('train', train_classes, first_of_each('train')),
            ('val seen', train_classes, first_of_each('val_seen')),
            ('val unseen', heldout_classes, first_of_each('val_unseen'))]
    n_cols = max(len(train_classes), len(heldout_classes))
    cell = max(size, 96) / 100  # inches at dpi 100
    fig = Figure(figsize=(0.9 + n_cols * cell * 1.1, 3 * cell * 1.3))
    axes = fig.subplots(3, n_cols, squeeze=False)
    for r, (label, classes, images) in enumerate(rows):
        for c, ax in enumerate(axes[r]):
            ax.set(xticks=[], yticks=[])
            if c >= len(images):
                ax.set_axis_off()
                continue
            ax.imshow(images[c], interpolation='nearest')
            if r != 1:
                ax.set_title(classes[c], fontsize=9)
            if c == 0:
                ax.set_ylabel(label, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def build_parser():
    p = ArgParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--sheet', required=True, help='write the Fig. 4 texture sheet to this PNG (required)')
    p.add_argument('--size', type=int_in(8, 2048), default=TEXTURE_SIZE,
                   help=f'texture size in pixels, 8 to 2048 (default: {TEXTURE_SIZE})')
    return add_texture_args(p)


def main(argv=None):
    args = build_parser().parse_args(argv)
    write_sheet(args.sheet, args.size, args.texture_dir, args.train_classes, args.heldout_classes)
    print(f'wrote {args.sheet}')


if __name__ == '__main__':
    run_main(main)
