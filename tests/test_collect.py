"""The cell and its data: invariants of collected samples, determinism across
worker counts, resume after SIGKILL, and clear errors on bad files."""
import hashlib
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from PIL import Image

import collect
import dataset
from conftest import run_script
from dataset import DatasetError, GraspDataset

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = ['--image-size', '64', '--wrist-size', '32', '--shard-size', '10', '--quiet']


def run_collect(out, split, grasps, seed=0, workers=1, extra=()):
    args = ['--out', str(out), '--split', split, '--textures', '10', '--grasps', str(grasps),
            '--seed', str(seed), '--workers', str(workers)] + SMALL + list(extra)
    collect.main(args)
    return GraspDataset(str(out))


def digest(folder):
    names = sorted(f for f in os.listdir(folder) if f.startswith('shard_'))
    return {n: hashlib.sha256(open(os.path.join(folder, n), 'rb').read()).hexdigest() for n in names}


@pytest.fixture(scope='module')
def splits(tmp_path_factory):
    base = tmp_path_factory.mktemp('splits')
    return {s: run_collect(base / s, s, 24, seed=3) for s in collect.SPLITS}


@pytest.mark.parametrize('split', collect.SPLITS)
def test_pixels_land_on_the_moved_object(splits, split):
    ds = splits[split]
    assert len(ds) == 24
    H, W = ds[0]['grasp_seg'].shape
    for i in range(len(ds)):
        s = ds[i]
        oid = int(s['object_id'])
        (gx, gy), (px, py), (wx, wy) = s['grasp_px'], s['place_px'], s['wrist_px']
        assert s['grasp_seg'][gy, gx] == oid
        assert s['place_seg'][py, px] == oid
        assert s['wrist_seg'][wy, wx] == oid
        h, w = s['wrist_seg'].shape
        assert (wx, wy) == (w // 2, h // 2)
        assert s['grasp_rgb'].shape == (H, W, 3) and s['grasp_rgb'].dtype == np.uint8
        assert s['wrist_rgb'].shape == (32, 32, 3)
        assert (s['grasp_seg'] == -1).any() and s['light'].shape == (3, 9)
    assert ds.meta['split'] == split and ds.meta['image_size'] == 64


def test_samples_move_objects_between_bins(splits):
    """The moved object is gone from the next I_grasp of its episode, and placed
    objects accumulate in the place bin within an episode."""
    ds = splits['train']
    pairs = [(ds[i], ds[i + 1]) for i in range(len(ds) - 1)
             if ds[i]['episode_seed'] == ds[i + 1]['episode_seed'] and ds[i + 1]['step'] == ds[i]['step'] + 1]
    assert len(pairs) >= 5
    for a, b in pairs:
        assert not (b['grasp_seg'] == a['object_id']).any()
    crowded = [len(set(np.unique(b['place_seg'])) - {-1}) >= 2 for _, b in pairs]
    assert np.mean(crowded) > 0.8


def test_texture_pools_per_split(splits):
    train, seen, unseen = (splits[s].meta['texture_pool'] for s in ('train', 'val_seen', 'val_unseen'))
    assert splits['val_train'].meta['texture_pool'] == train
    assert not {tuple(r) for r in train} & {tuple(r) for r in seen + unseen}
    import textures
    assert {r[0] for r in unseen} <= set(textures.HELDOUT_CLASSES)
    assert {r[0] for r in seen} <= set(textures.TRAIN_CLASSES)


def test_episode_seeds_never_collide_across_splits(splits):
    seeds = {s: set(splits[s].arrays(['episode_seed'])['episode_seed'].tolist()) for s in collect.SPLITS}
    for a in collect.SPLITS:
        for b in collect.SPLITS:
            if a < b:
                assert not seeds[a] & seeds[b]
    # the encoding itself is injective over its documented ranges
    assert len({collect.episode_seed(s, seed, k, e) for s in collect.SPLITS for seed in (0, 1, 999999)
                for k in (0, 1, 99999) for e in (0, 1, 9999)}) == 4 * 3 * 3 * 3


def test_one_and_two_workers_write_identical_bytes(tmp_path):
    run_collect(tmp_path / 'w1', 'train', 30, seed=5, workers=1)
    run_collect(tmp_path / 'w2', 'train', 30, seed=5, workers=2)
    d1, d2 = digest(tmp_path / 'w1'), digest(tmp_path / 'w2')
    assert len(d1) == 3 and d1 == d2


def test_fingerprint_is_the_same_for_one_and_two_workers(tmp_path, capsys, monkeypatch):
    """config.json's fingerprint is a hash of the samples: the same for 1 and 2 workers, printed, kept by a
    rerun, and another for another seed."""
    monkeypatch.setattr(collect, 'contact_sheet', lambda ds, path: None)       # most of the time, and no data
    tiny = ['--split', 'val_train', '--textures', '10', '--grasps', '8', '--image-size', '32', '--wrist-size', '16',
            '--shard-size', '4', '--quiet']
    fps = {}
    for name, extra in (('w1', ['--workers', '1']), ('w2', ['--workers', '2']),
                        ('s1', ['--workers', '2', '--seed', '1'])):
        collect.main(['--out', str(tmp_path / name)] + tiny + extra)
        ds = GraspDataset(str(tmp_path / name))
        fps[name] = ds.meta['fingerprint']
        assert f'fingerprint {fps[name]}' in capsys.readouterr().out
        assert len(ds.sizes) == 2 and dataset.fingerprint(ds) == fps[name] and len(fps[name]) == 64
    assert fps['w1'] == fps['w2'] != fps['s1']
    collect.main(['--out', str(tmp_path / 'w1')] + tiny + ['--workers', '1'])     # a rerun of a finished one
    assert GraspDataset(str(tmp_path / 'w1')).meta['fingerprint'] == fps['w1']


def test_fingerprint_does_not_depend_on_numpys_simd_level(tmp_path):
    """The same collection with numpy's AVX-512 and AVX2 code paths both switched off (NPY_DISABLE_CPU_FEATURES,
    read when numpy is imported: a fresh process each) has the same fingerprint: the textures, the renders and
    the physics do not depend on the SIMD level numpy's own loops pick on this CPU. (They do depend on the
    kernel OpenBLAS picks per CPU, which this does not switch: docs/data.md.)"""
    tiny = ['--split', 'val_unseen', '--grasps', '4', '--image-size', '32', '--wrist-size', '16', '--workers', '1',
            '--quiet']
    fps = []
    for off in ('', 'X86_V4 X86_V3'):
        out = tmp_path / (off.replace(' ', '_') or 'all')
        env = {**os.environ, 'NPY_DISABLE_CPU_FEATURES': off}
        p = subprocess.run([sys.executable, 'collect.py', '--out', str(out)] + tiny, cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
        fps.append(GraspDataset(str(out)).meta['fingerprint'])
    assert fps[0] == fps[1]


def test_sigkill_then_rerun_equals_uninterrupted(tmp_path):
    cmd = ['collect.py', '--split', 'val_seen', '--grasps', '60', '--seed', '9', '--workers', '1'] + SMALL
    ref = tmp_path / 'ref'
    assert run_script(cmd + ['--out', ref]).returncode == 0
    out = tmp_path / 'killed'
    env = {**os.environ, 'TMPDIR': str(tmp_path)}         # a killed process leaves its texture files behind
    job = subprocess.Popen([sys.executable, *cmd, '--out', str(out)], cwd=ROOT, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / 'shard_00001.npz').exists():
        time.sleep(0.02)
    os.killpg(job.pid, signal.SIGKILL)                   # the worker too
    job.wait()
    n_before = len([f for f in os.listdir(out) if f.startswith('shard_')])
    assert 2 <= n_before < 6, 'the kill should land mid-run'
    assert run_script(cmd + ['--out', out]).returncode == 0
    assert digest(out) == digest(ref)
    assert not [f for f in os.listdir(out) if f.startswith('.') and f != '.lock'], 'temp files left behind'
    assert len(GraspDataset(str(out))) == 60


def test_rerun_with_another_config_is_refused(tmp_path):
    run_collect(tmp_path / 'd', 'train', 10, seed=1)
    with pytest.raises(SystemExit, match='another config.*seed'):
        run_collect(tmp_path / 'd', 'train', 10, seed=2)


def test_truncated_file_is_reported_by_name(tmp_path):
    run_collect(tmp_path / 'd', 'train', 20, seed=1)
    path = dataset.shard_path(str(tmp_path / 'd'), 1)
    data = open(path, 'rb').read()
    open(path, 'wb').write(data[:len(data) // 2])
    with pytest.raises(DatasetError, match='shard_00001.npz: truncated or corrupt'):
        GraspDataset(str(tmp_path / 'd'))              # found on opening: each shard's identity is read
    os.unlink(path)
    with pytest.raises(DatasetError, match='incomplete.*shard_00001.npz'):
        GraspDataset(str(tmp_path / 'd'))


def test_format_reads_without_pickle_and_works_with_a_dataloader(splits):
    ds = splits['val_unseen']
    with np.load(dataset.shard_path(ds.root, 0), allow_pickle=False) as z:
        assert set(dataset.SAMPLE_KEYS) <= set(z.files)
    import torch
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch['grasp_rgb'].shape == (4, 48, 64, 3)


def test_texture_dir_collects_with_a_fake_dtd(tmp_path):
    from PIL import Image
    import textures
    rng = np.random.default_rng(0)
    for cls in textures.TRAIN_CLASSES + textures.HELDOUT_CLASSES:
        d = tmp_path / 'dtd' / 'images' / cls
        d.mkdir(parents=True)
        for k in range(2 + textures.N_VAL_PER_CLASS):      # 2 training + the val seen images of a class
            Image.fromarray(rng.integers(0, 255, (40, 50, 3), dtype=np.uint8)).save(d / f'{cls}_{k:04d}.jpg')
    ds = run_collect(tmp_path / 'd', 'train', 10, extra=['--texture-dir', str(tmp_path / 'dtd')])
    assert all(r[0] in textures.TRAIN_CLASSES and str(r[1]).endswith('.jpg') for r in ds.meta['texture_pool'])
    assert len(ds) == 10


@pytest.mark.parametrize('split', ['train', 'val_unseen'])
def test_a_drops_boxes_wear_distinct_textures(splits, split):
    """The boxes of one drop wear pairwise distinct textures (the pools hold >= 6): every object moved in an
    episode, grouped by episode_seed, has its own texture. The 10-texture train pool would give two boxes
    of a drop one texture in 85 % of drops if they were drawn with replacement."""
    a = splits[split].arrays(['episode_seed', 'object_id', 'object_texture'])
    episodes = {}
    for e, o, t in zip(a['episode_seed'], a['object_id'], a['object_texture']):
        tex = episodes.setdefault(int(e), {})
        assert tex.setdefault(int(o), int(t)) == int(t)           # one object, one texture
    assert sum(len(t) >= 3 for t in episodes.values()) >= 3          # enough objects per drop to matter
    for tex in episodes.values():
        assert len(set(tex.values())) == len(tex), tex


def test_contact_sheet_rings_each_px_in_red(splits):
    """contact_sheet.png: a 4 x 3 grid of the samples, each px ringed in red where the sample says it is."""
    ds = splits['train']
    with Image.open(os.path.join(ds.root, 'contact_sheet.png')) as im:
        sheet = np.asarray(im.convert('RGB')).astype(int)
    assert sheet.shape[1] == 3 * (300 + 6) + 6 and sheet.shape[0] > 4 * 300
    red = (sheet[..., 0] > 200) & (sheet[..., 1] < 60) & (sheet[..., 2] < 60)
    s = ds[0]                                          # row 0, column 0: I_grasp (64 x 48) at scale 300 / 64
    scale = 300 / s['grasp_rgb'].shape[1]
    u, v = 6 + (s['grasp_px'][0] + 0.5) * scale, 6 + 18 + (s['grasp_px'][1] + 0.5) * scale
    ring = red[int(v) - 9:int(v) + 10, int(u) - 9:int(u) + 10]
    assert ring.sum() > 20, 'no red ring at (x, y)_g'
    assert red.sum() < 0.02 * red.size and sheet.std() > 20            # rings, not a red or blank sheet
