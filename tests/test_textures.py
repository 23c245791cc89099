"""textures.py: deterministic procedural textures, pools that cannot leak, real-DTD loading, the sheet CLI."""
import argparse
import hashlib
import itertools

import numpy as np
import pytest
from PIL import Image

import textures as T
from conftest import assert_figure, run_script

ALL_CLASSES = T.TRAIN_CLASSES + T.HELDOUT_CLASSES
DIGEST = 'import hashlib, textures as T; print(hashlib.sha256(b"".join(T.make_texture(c, 4, 32).tobytes() ' \
         'for c in T.GENERATORS)).hexdigest())'


def test_same_bytes_for_the_same_call_and_in_another_process():
    for cls, size in itertools.product(ALL_CLASSES, (1, 37)):
        a = T.make_texture(cls, 3, size)
        assert a.shape == (size, size, 3) and a.dtype == np.uint8
        assert a.tobytes() == T.make_texture(cls, 3, size).tobytes()
    # seeding does not depend on Python's per-process str hash (this process's is random)
    here = hashlib.sha256(b''.join(T.make_texture(c, 4, 32).tobytes() for c in T.GENERATORS)).hexdigest()
    assert run_script(['-c', DIGEST], env={'PYTHONHASHSEED': '1'}).stdout == here + '\n'


@pytest.mark.parametrize('cls', ALL_CLASSES)
def test_a_class_gives_distinct_textures_unlike_other_classes_that_fill_the_image(cls):
    imgs = [T.make_texture(cls, i, 64).astype(float) for i in (0, 1, 2, 3, 4, 5, 1000)]
    others = [T.make_texture(c, 0, 64) for c in ALL_CLASSES if c != cls]
    for a, b in itertools.chain(itertools.combinations(imgs, 2), ((imgs[0], o) for o in others)):
        assert np.abs(a - b).mean() > 10            # more than grain: other colours / layout
    for img in imgs[:6]:                              # every quadrant has pattern, not flat colour plus grain
        grey = img.mean(-1)
        for q in (grey[:32, :32], grey[:32, 32:], grey[32:, :32], grey[32:, 32:]):
            assert q.std() > 6                        # grain alone gives about 2
    big, small = T.make_texture(cls, 2, 128).astype(float), imgs[2]    # size changes resolution, not pattern
    assert np.abs(big.reshape(64, 2, 64, 2, 3).mean((1, 3)) - small).mean() < 12
    first = T.load_texture(T.TextureRef(cls, 0), 64)
    assert first.tobytes() == imgs[0].astype(np.uint8).tobytes()
    first[:] = 0                                      # drawing on its copy does not change the next one
    assert T.load_texture(T.TextureRef(cls, 0), 64).tobytes() == imgs[0].astype(np.uint8).tobytes()


@pytest.mark.parametrize('cls, key', [('stripy', 0), ('banded', -1), ('banded', 1.5), ('banded', True)])
def test_bad_textures_are_refused(cls, key):
    with pytest.raises(ValueError, match=r"'stripy'.*banded.*zigzagged" if cls == 'stripy' else None):
        T.make_texture(cls, key)


def test_pool_sizes_indices_flags_and_no_leak():
    train = T.texture_pool('train', 50)
    for cls in T.TRAIN_CLASSES:
        assert [r.key for r in train if r.cls == cls] == list(range(10))
    assert T.texture_pool('val_train', 50) == train
    seen, unseen = T.texture_pool('val_seen', 50), T.texture_pool('val_unseen', 50)
    assert len(seen) == 5 * T.N_VAL_PER_CLASS == 100 and {r.cls for r in seen} == set(T.TRAIN_CLASSES)
    assert all(r.key >= T.MAX_TRAIN_PER_CLASS for r in seen)
    assert len(unseen) == 100 and {r.cls for r in unseen} == set(T.HELDOUT_CLASSES)
    assert set(T.texture_pool('train', 10)) < set(train) < set(T.texture_pool('train', 5000))
    parser = T.add_texture_args(argparse.ArgumentParser())              # the texture flags
    assert T.pool_from_args(parser.parse_args([]), 'val_unseen', 10) == T.texture_pool('val_unseen', 10)
    args = parser.parse_args(['--train-classes', 'grid, woven', '--heldout-classes', 'banded'])
    assert args.train_classes == ('grid', 'woven') and args.texture_dir is None
    assert {r.cls for r in T.pool_from_args(args, 'train', 4)} == {'grid', 'woven'}
    assert {r.cls for r in T.pool_from_args(args, 'val_unseen', 4)} == {'banded'}
    largest = T.texture_pool('train', 5 * T.MAX_TRAIN_PER_CLASS)
    assert not set(largest) & set(seen) and not set(largest) & set(unseen) and not set(seen) & set(unseen)
    draw = T.pool_from_args(parser.parse_args(['--texture-draw', '1']), 'val_seen', 50)   # a second test set
    assert len(draw) == 100 and not set(draw) & set(seen) and not set(draw) & set(largest)
    assert T.pool_from_args(parser.parse_args(['--texture-draw', '1']), 'train', 50) == train   # kitting's check
    assert T.texture_pool('val_unseen', draw=2)[0].key == 2 * T.N_VAL_PER_CLASS
    # and no identical image either (a seeding bug could give equal bytes under other refs)
    images = lambda refs: {T.load_texture(r, 24).tobytes() for r in refs}  # noqa: E731
    train50 = images(train)
    assert len(train50) == 50 and not train50 & images(seen) and not train50 & images(unseen)


@pytest.mark.parametrize('kw, match', [
    (dict(split='test'), 'val_unseen'), (dict(n_textures=0), 'multiple'), (dict(n_textures=7), 'multiple'),
    (dict(n_textures=12.5), 'multiple'), (dict(n_textures=5005), 'at most 1000'),
    (dict(train_classes=('stripy', 'banded', 'blotchy', 'braided', 'dotted')), "'stripy'"),
    (dict(draw=1), 'another draw exists only of the procedural val_seen')])
def test_bad_pools_are_refused(kw, match):   # twice-named and shared classes: tests/test_faults.py
    with pytest.raises(ValueError, match=match):
        T.texture_pool(**{'split': 'train', 'n_textures': 5, **kw})


@pytest.fixture
def fake_dtd(tmp_path):
    """DTD layout, tmp/images/<class>/<class>_000k.jpg, 4 small random JPEGs per class."""
    rng = np.random.default_rng(0)
    for cls in ALL_CLASSES:
        folder = tmp_path / 'images' / cls
        folder.mkdir(parents=True)
        for k in reversed(range(4)):  # written out of order: the pool must sort
            img = Image.fromarray(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8))
            img.save(folder / f'{cls}_{k:04d}.jpg')
        (folder / 'notes.txt').write_text('not an image')
    return tmp_path


def test_dtd_pools(fake_dtd):
    files = lambda classes, ks: [T.TextureRef(c, f'images/{c}/{c}_{k:04d}.jpg') for c in classes for k in ks]
    train, seen, unseen = (T.texture_pool(s, 5, fake_dtd, n_val_per_class=2)
                           for s in ('train', 'val_seen', 'val_unseen'))
    assert train == files(T.TRAIN_CLASSES, [0])
    assert seen == files(T.TRAIN_CLASSES, (2, 3)) and unseen == files(T.HELDOUT_CLASSES, (0, 1))
    train10 = T.texture_pool('train', 10, fake_dtd, n_val_per_class=2)
    assert set(train) < set(train10) and not set(train10) & set(seen)
    assert all(T.load_texture(ref, 20, fake_dtd).shape == (20, 20, 3) for ref in train + seen + unseen)
    with pytest.raises(ValueError, match=r"'banded'.*has 4 images, needs at least 5"):   # 2 train + 3 val
        T.texture_pool('train', 10, fake_dtd, n_val_per_class=3)
    img = np.zeros((10, 30, 3), np.uint8)  # (H, W, 3): blue sides, red centre square: a centre crop
    img[:, :, 2] = 255
    img[:, 10:20] = (255, 0, 0)
    Image.fromarray(img).save(fake_dtd / 'wide.png')
    out = T.load_texture(T.TextureRef('banded', 'wide.png'), 10, fake_dtd).astype(int)
    assert (out[2:-2, 2:-2, 0] > 200).all() and (out[2:-2, 2:-2, 2] < 50).all()
    with pytest.raises(ValueError, match='texture_dir'):
        T.load_texture(T.TextureRef('banded', 'wide.png'), 10)


@pytest.mark.parametrize('dtd', [False, True])
def test_sheet_cli(tmp_path, fake_dtd, dtd):
    out = tmp_path / 'sheets' / 'fig3.png'
    T.main(['--sheet', str(out), '--size', '24'] + ['--texture-dir', str(fake_dtd)] * dtd)
    assert_figure(out, (5 * 24, 3 * 24))
    assert [p.name for p in out.parent.iterdir()] == ['fig3.png']  # no temp file left behind
