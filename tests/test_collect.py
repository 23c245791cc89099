"""collect.py, dataset.py: the samples' invariants, the same bytes with 1 or 2 workers and after a SIGKILL."""
import hashlib
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image

import collect
import dataset
import textures
from conftest import ROOT, shards, wait_for
from dataset import DatasetError, GraspDataset

SMALL = ['--image-size', '64', '--wrist-size', '32', '--shard-size', '10', '--quiet']


def run_collect(out, split, grasps, seed=0, workers=1, extra=()):
    collect.main(['--out', str(out), '--split', split, '--textures', '10', '--grasps', str(grasps),
                  '--seed', str(seed), '--workers', str(workers)] + SMALL + list(extra))
    return GraspDataset(str(out))


def digest(folder):
    return {n: hashlib.sha256(open(os.path.join(folder, n), 'rb').read()).hexdigest() for n in shards(folder)}


@pytest.fixture(scope='module')
def splits(tmp_path_factory):
    base = tmp_path_factory.mktemp('splits')
    return {s: run_collect(base / s, s, 24, seed=3) for s in collect.SPLITS}


@pytest.mark.parametrize('split', collect.SPLITS)
def test_pixels_land_on_the_moved_object_and_a_drop_wears_distinct_textures(splits, split):
    ds = splits[split]
    assert len(ds) == 24 and ds.meta['split'] == split and ds.meta['image_size'] == 64
    episodes = {}
    for i in range(len(ds)):
        s = ds[i]
        oid = int(s['object_id'])
        (gx, gy), (px, py), (wx, wy) = s['grasp_px'], s['place_px'], s['wrist_px']
        assert s['grasp_seg'][gy, gx] == s['place_seg'][py, px] == s['wrist_seg'][wy, wx] == oid
        assert (wx, wy) == (16, 16) and s['wrist_rgb'].shape == (32, 32, 3)
        assert s['grasp_rgb'].shape == (48, 64, 3) and s['grasp_rgb'].dtype == np.uint8
        assert (s['grasp_seg'] == -1).any() and s['light'].shape == (3, 9)
        tex = episodes.setdefault(int(s['episode_seed']), {})
        assert tex.setdefault(oid, int(s['object_texture'])) == int(s['object_texture'])   # one texture each
    # the boxes of one drop wear pairwise distinct textures (the pools hold >= 6)
    assert sum(len(t) >= 3 for t in episodes.values()) >= 3
    assert all(len(set(t.values())) == len(t) for t in episodes.values()), episodes


def test_samples_move_objects_between_bins_with_a_pool_and_seeds_of_their_own(splits):
    """The moved object leaves the next I_grasp, placed ones accumulate; the pools, seeds and format."""
    ds = splits['train']
    pairs = [(ds[i], ds[i + 1]) for i in range(len(ds) - 1)
             if ds[i]['episode_seed'] == ds[i + 1]['episode_seed'] and ds[i + 1]['step'] == ds[i]['step'] + 1]
    assert len(pairs) >= 5 and not any((b['grasp_seg'] == a['object_id']).any() for a, b in pairs)
    assert np.mean([len(set(np.unique(b['place_seg'])) - {-1}) >= 2 for _, b in pairs]) > 0.8
    train, seen, unseen = (splits[s].meta['texture_pool'] for s in ('train', 'val_seen', 'val_unseen'))
    assert splits['val_train'].meta['texture_pool'] == train
    assert not {tuple(r) for r in train} & {tuple(r) for r in seen + unseen}     # the pools: test_textures.py
    seeds = [set(splits[s].arrays(['episode_seed'])['episode_seed'].tolist()) for s in collect.SPLITS]
    assert len(set.union(*seeds)) == sum(map(len, seeds))          # never the same seed in two splits
    ds = splits['val_unseen']               # shards read without pickle, and the reader is a torch Dataset
    with np.load(dataset.shard_path(ds.root, 0), allow_pickle=False) as z:
        assert set(dataset.SAMPLE_KEYS) <= set(z.files)
    assert next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))['grasp_rgb'].shape == (4, 48, 64, 3)
    assert ds.stats()['episodes'] >= 1


def test_the_same_bytes_with_1_or_2_workers_or_after_a_sigkill_and_a_changed_set_refused(tmp_path, capsys):
    """The shards and the fingerprint (printed, kept by a rerun): one per seed, whatever workers or kills."""
    killed = tmp_path / 'killed'
    cmd = ['collect.py', '--out', killed, '--split', 'train', '--textures', '10', '--grasps', '60', '--seed',
           '5', '--workers', '1'] + SMALL
    env = {**os.environ, 'TMPDIR': str(tmp_path)}         # a killed process leaves its texture files behind
    job = subprocess.Popen([sys.executable, *map(str, cmd)], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, start_new_session=True)
    wait_for(lambda: (killed / 'shard_00001.npz').exists(), 120)
    os.killpg(job.pid, signal.SIGKILL)                   # the worker too
    job.wait()
    assert 2 <= len(shards(killed)) < 6, 'the kill should land mid-run'
    fps = {}
    for name, seed, workers in (('w1', 5, 1), ('w2', 5, 2), ('killed', 5, 1), ('s6', 6, 2)):
        ds = run_collect(tmp_path / name, 'train', 60, seed=seed, workers=workers)
        fps[name] = ds.meta['fingerprint']
        assert f'fingerprint {fps[name]}' in capsys.readouterr().out
        assert len(ds.sizes) == 6 and dataset.fingerprint(ds) == fps[name] and len(fps[name]) == 64
    assert digest(tmp_path / 'w1') == digest(tmp_path / 'w2') == digest(killed)
    assert fps['w1'] == fps['w2'] == fps['killed'] != fps['s6']
    assert run_collect(tmp_path / 'w1', 'train', 60, seed=5).meta['fingerprint'] == fps['w1']   # a rerun
    assert not [f for f in os.listdir(killed) if f.startswith('.') and f != '.lock'], 'temp files left behind'
    with pytest.raises(SystemExit, match='another config.*seed'):
        run_collect(killed, 'train', 60, seed=6)
    path = dataset.shard_path(str(killed), 1)
    data = open(path, 'rb').read()
    open(path, 'wb').write(data[:len(data) // 2])
    with pytest.raises(DatasetError, match='shard_00001.npz: truncated or corrupt'):
        GraspDataset(str(killed))              # found on opening: each shard's identity is read
    os.unlink(path)
    with pytest.raises(DatasetError, match='incomplete.*shard_00001.npz'):
        GraspDataset(str(killed))


def test_texture_dir_collects_with_a_fake_dtd(tmp_path):
    rng = np.random.default_rng(0)
    for cls in textures.TRAIN_CLASSES:
        d = tmp_path / 'dtd' / 'images' / cls
        d.mkdir(parents=True)
        for k in range(2 + textures.N_VAL_PER_CLASS):      # 2 training + the val seen images of a class
            Image.fromarray(rng.integers(0, 255, (40, 50, 3), dtype=np.uint8)).save(d / f'{k:04d}.jpg')
    ds = run_collect(tmp_path / 'd', 'train', 10, extra=['--texture-dir', str(tmp_path / 'dtd')])
    assert len(ds) == 10
    assert all(r[0] in textures.TRAIN_CLASSES and str(r[1]).endswith('.jpg') for r in ds.meta['texture_pool'])


def test_contact_sheet_rings_each_px_in_red(splits):
    """contact_sheet.png: a 4 x 3 grid of the samples, each px ringed in red where the sample has it."""
    ds = splits['train']
    with Image.open(os.path.join(ds.root, 'contact_sheet.png')) as im:
        sheet = np.asarray(im.convert('RGB')).astype(int)
    assert sheet.shape[1] == 3 * (300 + 6) + 6 and sheet.shape[0] > 4 * 300
    red = (sheet[..., 0] > 200) & (sheet[..., 1] < 60) & (sheet[..., 2] < 60)
    s = ds[0]                                          # row 0, column 0: I_grasp (64 x 48) at scale 300 / 64
    scale = 300 / s['grasp_rgb'].shape[1]
    u, v = 6 + (s['grasp_px'][0] + 0.5) * scale, 6 + 18 + (s['grasp_px'][1] + 0.5) * scale
    assert red[int(v) - 9:int(v) + 10, int(u) - 9:int(u) + 10].sum() > 20, 'no red ring at (x, y)_g'
    assert red.sum() < 0.02 * red.size and sheet.std() > 20            # rings, not a red or blank sheet
