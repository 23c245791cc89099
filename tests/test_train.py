"""train.py end to end on a tiny synthetic dataset: learning, resume, refusals, NaN stop, loading, ckpt.pt."""
import json
import os

import numpy as np
import pytest
import torch

import dataset
import model as M
import offline_eval as OE
import train
from util import InputError, fast_bf16
from conftest import run_script

COLOURS = np.array([[220, 40, 40], [40, 200, 40], [40, 60, 220], [230, 220, 40], [200, 40, 220],
                    [40, 210, 210]], np.uint8)


def make_dataset(root, n, seed, shard_size):
    """Boxes of 3 of 6 colours in 8 px slots, the wrist image the moved box's colour: learnable by colour."""
    rng = np.random.default_rng(seed)
    a = {k: np.zeros((n, 3, 9) if k == 'light' else (n, 3) if k.endswith(('point', 'dims')) else (n,),
                     np.float32) for k in dataset.SAMPLE_KEYS}
    for view, (h, w), grey in (('grasp', (24, 32), 128), ('place', (24, 32), 100), ('wrist', (16, 16), 60)):
        a[f'{view}_rgb'] = np.full((n, h, w, 3), grey, np.uint8)
        a[f'{view}_seg'] = -np.ones((n, h, w), np.int8)
        a[f'{view}_px'] = np.full((n, 2), 8, np.int16)
    a['object_id'] = rng.integers(0, 3, n).astype(np.int8)
    for i, obj in enumerate(a['object_id']):
        colours, slots = COLOURS[rng.choice(6, 3, replace=False)], rng.choice(12, 4, replace=False)
        x, y = 8 * (slots % 4), 8 * (slots // 4)               # slots 0-2: the boxes, 3: the place
        boxes = [('grasp', x[k], y[k], 7, k) for k in range(3)]
        for view, x0, y0, size, k in boxes + [('place', x[3], y[3], 7, obj), ('wrist', 3, 3, 10, obj)]:
            a[f'{view}_rgb'][i, y0:y0 + size, x0:x0 + size] = colours[k]
            a[f'{view}_seg'][i, y0:y0 + size, x0:x0 + size] = k
        d = rng.integers(0, 7, 2)
        a['grasp_px'][i], a['place_px'][i] = (x[obj], y[obj]) + d, (x[3], y[3]) + d
    os.makedirs(root, exist_ok=True)
    meta = {'grasps': n, 'shard_size': shard_size, 'split': 'train', 'seed': seed,
            'format_version': dataset.FORMAT_VERSION}
    with open(os.path.join(root, 'config.json'), 'w') as f:
        json.dump(meta, f)
    for k, i in enumerate(range(0, n, shard_size)):
        dataset.write_shard(root, k, {key: v[i:i + shard_size] for key, v in a.items()}, meta)
    return root


@pytest.fixture(scope='module')
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp('data')
    return make_dataset(str(d / 'train'), 256, 0, 100), make_dataset(str(d / 'val'), 128, 1, 128)


def cfg_for(data, out, **kw):
    base = dict(data=data[0], out=str(out), preset='smoke', quiet=True, log_every=10, ckpt_every=10,
                negatives='both', K=16, precision='fp32', threads=1)
    return train.TrainConfig(**{**base, **kw})


def state(out):
    return torch.load(os.path.join(out, 'ckpt.pt'), weights_only=True)


def same_weights(a, b):
    return all(torch.equal(a['model'][k], b['model'][k]) for k in a['model'])


def test_training_learns_and_its_checkpoint_loads_weights_only(data, tmp_path):
    last = train.train(cfg_for(data, tmp_path / 'run', steps=150, val=[data[1]], lr=3e-3, ckpt_every=50))
    losses = [r['loss'] for r in map(json.loads, open(tmp_path / 'run' / 'metrics.jsonl')) if 'loss' in r]
    assert losses[-1] < 0.6 * losses[0]
    assert last['val/val/mean'] > 0.4, last            # chance: the box's share of the cells, ~10 %
    m, ck = train.load_checkpoint(tmp_path / 'run' / 'ckpt.pt')
    assert set(ck) == set(train.CKPT_KEYS) and ck['step'] == 150 and not m.training
    assert OE.offline_accuracy(m, train.load_split(data[1], train.VAL_KEYS))['mean'] == last['val/val/mean']
    ck['evil'] = M.ModelConfig()                     # a pickled arbitrary object is refused by weights_only
    torch.save(ck, tmp_path / 'e.pt')
    with pytest.raises(train.CheckpointError, match=r'e\.pt: not a readable checkpoint \(UnpicklingError\)'):
        train.load_checkpoint(tmp_path / 'e.pt')


def test_crop_windows_hold_the_positive_on_the_cell_grid():
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (64, 48, 64, 3), dtype=torch.uint8, generator=g)
    px = torch.stack([torch.randint(0, 64, (64,), generator=g), torch.randint(0, 48, (64,), generator=g)], 1)
    out = train.crop_batch({'grasp_rgb': rgb, 'place_rgb': rgb, 'grasp_px': px, 'place_px': px}, (24, 16), 8, g)
    moved, win = px - out['grasp_px'], out['grasp_rgb']
    assert win.shape == (64, 16, 24, 3) and (moved % 8 == 0).all() and (moved >= 0).all()
    assert ((out['grasp_px'] >= 0) & (out['grasp_px'] < torch.tensor([24, 16]))).all()
    assert all(torch.equal(w, rgb[i, y:y + 16, x:x + 24]) for i, (w, (x, y)) in enumerate(zip(win, moved.tolist())))
    assert len({tuple(m) for m in moved.tolist()}) > 10            # the window moves around its positive


def break_loss(monkeypatch, call, nan=False):
    """M.pick_place_loss whose `call`-th call raises KeyboardInterrupt (a kill) or, with nan, gives NaN."""
    real, calls = M.pick_place_loss, [0]

    def broken(*a, **kw):
        calls[0] += 1
        if calls[0] == call and not nan:
            raise KeyboardInterrupt
        L, t = real(*a, **kw)
        return (L * float('nan') if calls[0] == call else L), t
    monkeypatch.setattr(M, 'pick_place_loss', broken)


def test_resume_equals_uninterrupted_and_a_nan_keeps_the_last_checkpoint(data, tmp_path, monkeypatch):
    a, b, crop = tmp_path / 'a', tmp_path / 'b', [16, 16]        # the windows too are the same on resume
    train.train(cfg_for(data, a, steps=30, crop=crop))
    break_loss(monkeypatch, 26)                      # killed in step 25 (after the checkpoint at 20)
    with pytest.raises(KeyboardInterrupt):
        train.train(cfg_for(data, b, steps=30, crop=crop))
    monkeypatch.undo()
    assert state(b)['step'] == 20
    with pytest.raises(InputError, match='--resume'):      # a run folder is never reused silently
        train.train(cfg_for(data, b, steps=30, crop=crop))
    train.train(cfg_for(data, b, steps=30, resume=True, crop=crop))
    assert state(a)['step'] == state(b)['step'] == 30 and same_weights(state(a), state(b))
    ra, rb = ([json.loads(line) for line in open(r / 'metrics.jsonl')] for r in (a, b))
    assert [(r['step'], r['loss']) for r in rb] == [(r['step'], r['loss']) for r in ra]
    assert [r['step'] for r in ra] == [10, 20, 30]
    before = state(b)
    train.train(cfg_for(data, b, steps=30, resume=True, crop=crop))       # a finished run: nothing to do
    assert same_weights(state(b), before)
    break_loss(monkeypatch, 15, nan=True)
    with pytest.raises(SystemExit, match='non-finite loss .* step 14'):
        train.train(cfg_for(data, tmp_path / 'c', steps=30))
    ck = state(tmp_path / 'c')
    assert ck['step'] == 10
    assert all(torch.isfinite(v).all() for v in ck['model'].values() if v.is_floating_point())


def test_bench_command_lines_at_a_tiny_size():
    """bench.py train (a row per memory format, train.py's marked, bf16 only if fast) and kitting."""
    out = run_script(['bench.py', 'train', '--models', 'tiny', '--batch-size', '2', '--steps', '1'],
                     timeout=120)
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines() if line.startswith('tiny ')]
    fp32 = [r for r in rows if r[4] == 'fp32']
    assert [r[5] for r in fp32] == ['channels_last*', 'contiguous'] and all(float(r[7]) > 0 for r in fp32)
    assert any(r[4] == 'bf16' for r in rows) == fast_bf16()
    out = run_script(['bench.py', 'kitting', '--reps', '1', '--threads', '1'], timeout=120)
    assert out.returncode == 0 and out.stdout.count(' ms') == 3, out.stdout + out.stderr


def test_max_samples_load_split_and_a_memory_mapped_set(data, tmp_path, capsys, monkeypatch):
    """--max-samples N trains on the first N; over --ram-gb the set is memory-mapped: the same weights."""
    seen, real = [], train.step_loss
    spy = lambda m, b, *a: seen.append(b['grasp_rgb'].clone()) or real(m, b, *a)  # noqa: E731
    monkeypatch.setattr(train, 'step_loss', spy)
    train.train(cfg_for(data, tmp_path / 'ram', steps=10, max_samples=16))       # 2 batches of 8 an epoch
    train.train(cfg_for(data, tmp_path / 'disk', steps=10, max_samples=16, ram_gb=0.0))
    out = capsys.readouterr().out
    assert 'GB in RAM' in out and 'GB memory-mapped (over --ram-gb 0)' in out
    assert sorted(os.listdir(tmp_path / 'disk')) == sorted(os.listdir(tmp_path / 'ram'))
    assert same_weights(state(tmp_path / 'ram'), state(tmp_path / 'disk'))
    first16 = train.load_split(data[0], ['grasp_rgb'], 16)['grasp_rgb']
    assert {bytes(im.numpy()) for b in seen for im in b} == {r.tobytes() for r in first16}
    ref = dataset.GraspDataset(data[0]).arrays(train.VAL_KEYS)            # across its shards of 100, 100, 56
    for limit in (None, 7, 100, 130, 999):
        got = train.load_split(data[0], train.VAL_KEYS, limit)
        assert set(got) == set(train.VAL_KEYS) and all(np.array_equal(got[k], ref[k][:limit]) for k in got)
        mapped = train.load_split(data[0], train.VAL_KEYS, limit, ram_gb=0, scratch=str(tmp_path / 'scratch'))
        assert all(isinstance(v, np.memmap) and np.array_equal(v, got[k]) for k, v in mapped.items())
    assert not [f for f in os.listdir(tmp_path) if f.startswith('scratch')]      # unlinked once mapped


def test_flags_batches_schedule_and_width_div():
    out = train.build_parser().format_help()
    flags = '--negatives --no-grasp-place --steps --batch-size --lr --seed --preset --data --out --resume'
    assert all(f in out for f in (flags + ' --reg --reg-weight --K --val --val-every --ram-gb').split())
    assert out.count('default') >= 25
    epoch0 = torch.cat([train.batch_at(10, 3, 0, t) for t in range(3)])
    assert len(set(epoch0.tolist())) == 9
    assert not torch.equal(train.batch_at(10, 3, 0, 0), train.batch_at(10, 3, 1, 0))
    cfg = train.TrainConfig(preset='smoke', lr=0.1, steps=100, width_div=2).resolve()
    assert cfg.schedule == 'cosine' and train.lr_at(cfg, 0) == pytest.approx(0.1)
    assert train.lr_at(cfg, 50) == pytest.approx(0.05)
    cfg.schedule = 'constant'
    assert train.lr_at(cfg, 99) == 0.1
    net = train.make_model(cfg, (32, 24), (16, 16))
    assert (net.cfg.stem, net.cfg.widths, net.cfg.blocks, net.cfg.D) == (4, (4, 8), (1, 1), 8)
    with pytest.raises(ValueError, match='--width-div 3 does not divide'):
        train.make_model(train.TrainConfig(preset='smoke', width_div=3).resolve(), (32, 24), (16, 16))
