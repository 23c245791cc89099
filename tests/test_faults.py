"""Faults and hostile input. Bad flags and files end in one line naming the input, exit status 1, no
traceback and nothing written; a signal ends a script with its children; a dead worker, a second writer, a
full or read-only disk, a torn record, a foreign shard, non-finite weights end in one line and keep what is
finished; readers check what they were handed. Each process that could hang runs under a timeout."""
import contextlib
import hashlib
import importlib
import json
import os
import runpy
import shlex
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from PIL import Image

import collect
import dataset
import kitting_demo as KD
import offline_eval
import reproduce
import sim
import sweep
import table1
import textures
import train
import util
from conftest import ROOT, TINY, alive, children, descendants, finish, kill_group, one_line, shards, start, \
    wait_for, within

T = ' '.join(TINY)
TRAIN = '--preset smoke --batch-size 2 --K 8 --precision fp32 --threads 1 --quiet'
COLS = '--train {w}/train --val-train {w}/val_train --val-seen {w}/val_seen --val-unseen {w}/val_unseen'
BASE = {'train.py': '--data {w}/train --out {o} ' + TRAIN, 'offline_eval.py': '--run {o} --no-figures ' + COLS,
        'collect.py': '--out {o} --split train --workers 1 ' + T, 'reproduce.py': '--preset smoke --root {o} --gpus',
        'kitting_demo.py': '--out {o} --episodes 1 --methods random', 'table1.py': '--runs {o} --out {o}',
        'sweep.py': '--data {o} --out {o}', 'textures.py': '--sheet {o}/sheet.png', 'sim.py': '--out {o}/cell.png',
        'bench.py': ''}


def argv(script, args, w='', o=''):
    return shlex.split(f'{BASE[script]} {args}'.format(w=w, o=o))


def collect_tiny(out, split='train', seed=0, grasps=6, extra=()):
    """A dataset of `grasps` samples at 32 x 24 px (wrist 16 px), 3 per shard, collected in this process."""
    collect.main(['--out', str(out), '--split', split, '--seed', str(seed), '--grasps', str(grasps),
                  '--workers', '1', *TINY, *extra])
    return str(out)


def train_tiny(data, out, *extra):
    """A 4-step run of the tiny model on `data`, a checkpoint every 2 steps."""
    train.main(['--data', str(data), '--out', str(out), *TRAIN.split(), '--steps', '4', '--log-every', '1',
                '--ckpt-every', '2', *map(str, extra)])


def main_of(script, args, monkeypatch):
    """`python SCRIPT ARGS` in this process (its __main__ block: util.run_main), under a timeout -> its exit code."""
    monkeypatch.setattr(sys, 'argv', [script, *map(str, args)])
    with pytest.raises(SystemExit) as e, within():
        if script == 'bench.py':
            runpy.run_path(os.path.join(ROOT, script), run_name='__main__')
        else:
            util.run_main(importlib.import_module(script[:-3]).main)
    return e.value.code


def fails(script, args, monkeypatch):
    """Exit status 1 with one line that starts with the script's name -> that line."""
    code = main_of(script, args, monkeypatch)
    assert isinstance(code, str), f'exit status {code!r}, not 1 with a message'
    assert one_line(code).startswith(script), code
    return code


def edit_ckpt(run, edit):
    ckpt = torch.load(run / 'ckpt.pt', weights_only=True)
    edit(ckpt)
    torch.save(ckpt, run / 'ckpt.pt')


@pytest.fixture(scope='module')
def w(tmp_path_factory):
    """Tiny inputs, good and bad: 6-sample datasets of every split at 32 px (val_train of 10 and of 50 textures),
    Val Unseen at 64 px, one of an old format version, a 4-step run, broken checkpoints and files."""
    d = tmp_path_factory.mktemp('faults')
    for name, seed, extra in (('train', 0, []), ('val_train', 1, []), ('val_train50', 3, ['--textures', '50']),
                              ('val_seen', 4, []), ('val_unseen', 5, []), ('val_unseen64', 5, ['--image-size', '64'])):
        collect_tiny(d / name, name.replace('50', '').replace('64', ''), seed, extra=extra)
    train_tiny(d / 'train', d / 'run')
    good = (d / 'run' / 'ckpt.pt').read_bytes()
    for name, content in (('garbage', np.random.default_rng(0).bytes(4000)), ('truncated', good[:len(good) // 2])):
        (d / name).mkdir()
        (d / name / 'ckpt.pt').write_bytes(content)
        (d / name / 'config.json').write_text('{"split": ')          # cut short
    shutil.copytree(d / 'train', d / 'old_format')
    cfg = json.loads((d / 'train' / 'config.json').read_text())
    (d / 'old_format' / 'config.json').write_text(json.dumps({**cfg, 'format_version': 0}))
    (d / 'foreign').mkdir()
    torch.save({'weights': torch.zeros(3)}, d / 'foreign' / 'ckpt.pt')
    for name, edit in (('misfit', lambda c: c['model_config'].update(D=5)),
                       ('listrun', lambda c: c['config'].update(data=str(d / 'listconf')))):
        shutil.copytree(d / 'run', d / name)
        edit_ckpt(d / name, edit)
    (d / 'listconf').mkdir()
    (d / 'listconf' / 'config.json').write_text('[1, 2]')
    (d / 'a_file').write_text('not a folder')
    (d / 'runs' / 'r0').mkdir(parents=True)
    (d / 'runs' / 'r0' / 'offline_eval.json').write_text('{"run": ')
    for name, src in (('train50', 'train'), ('val_train50', 'val_train'), ('val_unseen', 'val_unseen')):
        shutil.copytree(d / src, d / 'sweepdata' / name)       # sweep.py's names, 10 textures
    for cls in textures.TRAIN_CLASSES + textures.HELDOUT_CLASSES:
        (d / 'dtd' / 'images' / cls).mkdir(parents=True)
        for k in range(2):                                      # too few images
            Image.new('RGB', (8, 8), (40 * k, 90, 200)).save(d / 'dtd' / 'images' / cls / f'{k}.jpg')
    return d


CPUS = os.cpu_count()
BAD = [   # (script, flags after BASE's, the parts of the one line, ' ... ' between them)
    ('train.py', '--batch-size 0', 'argument --batch-size: must be an integer >= 1'),
    ('train.py', '--batch-size 4 --max-samples 3', '--max-samples 3 is fewer than one batch of 4'),
    ('train.py', '--max-samples -1', 'argument --max-samples: must be an integer >= 0'),
    ('train.py', '--max-samples 999999', '--max-samples 999999: {w}/train holds only 6 samples'),
    ('train.py', '--log-every 0', 'argument --log-every: must be an integer >= 1'),
    ('train.py', '--ckpt-every 0', 'argument --ckpt-every: must be an integer >= 1'),
    ('train.py', '--threads -2', 'argument --threads: must be an integer >= 0'),
    ('train.py', '--threads 100000', f'argument --threads: must be an integer >= 0 and <= {CPUS}'),
    ('train.py', '--lr nan', "argument --lr: must be a finite number > 0 and <= 1, got 'nan'"),
    ('train.py', '--lr inf', "argument --lr: must be a finite number > 0 and <= 1, got 'inf'"),
    ('train.py', '--lr 1e38', "argument --lr: must be a finite number > 0 and <= 1, got '1e38'"),  # Adam overflowed
    ('train.py', '--K 0 --negatives gamma', "argument --K: must be an integer >= 1, got '0'"),
    ('train.py', '--K 1e8', "argument --K: must be an integer >= 1, got '1e8'"),
    ('train.py', '--K 100000000', '--K 100000000: more Gamma negatives than the 48 cells'),
    ('train.py', '--D 0', 'argument --D: must be an integer >= 1 and <= 4096'),
    ('train.py', '--data {w}/missing', '{w}/missing: not a dataset folder (no config.json). Make one with collect.py'),
    ('train.py', '--data {w}/val_seen', '{w}/val_seen: a val_seen dataset; train on one collected with collect.py '
                                        '--split train'),
    ('train.py', '--out {w}/garbage --resume', '{w}/garbage/ckpt.pt: not a readable checkpoint'),
    ('train.py', '--val {w}/val_unseen64 --out {o}_run', '{w}/val_unseen64: model config does not fit the data: '
                                                         'bin images are (64, 48)'),   # after the run's config
    ('train.py', '--data {w}/old_format', '{w}/old_format: dataset format version 0 ... Collect it again'),
    ('train.py', '--val {w}/val_unseen {w}/val_unseen/', 'would both be named'),
    ('offline_eval.py', '--max-samples 0', 'argument --max-samples: must be an integer >= 1'),
    ('offline_eval.py', '--batch-size 0', 'argument --batch-size: must be an integer >= 1'),
    ('offline_eval.py', '--figure-samples 0', 'argument --figure-samples: must be an integer >= 1'),
    ('offline_eval.py', '--threads 100000', f'argument --threads: must be an integer >= 0 and <= {CPUS}'),
    ('offline_eval.py', '--run {w}/missing', '{w}/missing has no checkpoint (ckpt.pt); train it first'),
    ('offline_eval.py', '--run {w}/garbage', '{w}/garbage/ckpt.pt: not a readable checkpoint (UnpicklingError)'),
    ('offline_eval.py', '--run {w}/foreign', "{w}/foreign/ckpt.pt: not a train.py checkpoint (no 'model')"),
    ('offline_eval.py', '--run {w}/misfit', '{w}/misfit/ckpt.pt ... weights do not match its model config'),
    ('offline_eval.py', '--run {w}/run --val-train {w}/train',
     '{w}/train: a train dataset given for the Val Train column; pass one collected with collect.py --split val_train'),
    ('offline_eval.py', '--run {w}/run --val-unseen {w}/val_unseen64', 'cannot be evaluated on {w}/val_unseen64 (Val '
                                                                       'Unseen) ... bin images are (64, 48)'),
    ('offline_eval.py', '--run {w}/run --val-train {w}/val_train50',
     '{w}/val_train50: a Val Train set of 50 textures, but the run trained on 10'),
    ('collect.py', '--workers 0', 'argument --workers: must be an integer >= 1'),
    ('collect.py', '--shard-size 0', 'argument --shard-size: must be an integer >= 1 and <= 1000'),
    ('collect.py', '--seed -1', 'argument --seed: must be an integer >= 0 and <= 999999'),
    ('collect.py', '--image-size -64', 'argument --image-size: must be an integer >= 8 and <= 4096'),
    ('collect.py', '--grasps 0', 'argument --grasps: must be an integer >= 1'),
    ('collect.py', '--train-classes banded,banded,braided,dotted,paisley', "--train-classes names 'banded' twice"),
    ('collect.py', '--heldout-classes grid,grid,marbled,woven,zigzagged', "--heldout-classes names 'grid' twice"),
    ('collect.py', '--train-classes banded,grid,braided,dotted,paisley',
     '--train-classes and --heldout-classes both name grid'),
    ('collect.py', '--grasps 1000000000 --shard-size 1', '--grasps 1000000000 with --shard-size 1 makes more than '
                                                         '100000 shards'),   # before their list is built
    ('collect.py', '--grasps 1000000 --shard-size 1', 'more than 100000 shards. Pass --shard-size 10 or more (up to '
                                                      '1000)'),
    ('collect.py', '--grasps 1000000000 --shard-size 1000', 'pass --grasps 100000000 or fewer, with --shard-size 1000'),
    ('collect.py', '--grasps 1000000 --shard-size 10 --out {w}/a_file', '{w}/a_file: a file is in the way'),  # advice
    ('collect.py', '--grasps 100000000 --shard-size 1000 --out {w}/a_file', '{w}/a_file: a file is in the way'),
    ('collect.py', '--grasps 10000000 --shard-size 100 --out {w}/a_file', '{w}/a_file: a file is in the way'),
    ('collect.py', '--texture-dir {w}/no_dtd', '{w}/no_dtd/images/banded is missing ... --texture-dir'),
    ('collect.py', '--out {w}/garbage', '{w}/garbage/config.json: unreadable ... Use another --out'),
    ('collect.py', '--out {w}/listconf', '{w}/listconf/config.json: not a collect.py config (a JSON list)'),
    ('reproduce.py', '--jobs -1', 'argument --jobs: must be an integer >= 1'),      # it looped forever
    ('reproduce.py', '--seeds 99999999999', 'argument --seeds: must be an integer >= 1 and <= 100'),
    ('reproduce.py', '--full-seeds 99999999999', 'argument --full-seeds: must be an integer >= 1 and <= 100'),
    ('reproduce.py', '--seeds 3 --full-seeds 1', '--full-seeds 1 is fewer than the 3 seeds'),
    ('reproduce.py', '--train-grasps 10000001', 'argument --train-grasps: must be an integer >= 1 and <= 10000000'),
    ('reproduce.py', '--val-grasps 10000001', 'argument --val-grasps: must be an integer >= 1 and <= 10000000'),
    ('reproduce.py', '--train-grasps 10000000 --root {w}/a_file', '{w}/a_file: a file is in the way'),
    ('reproduce.py', '--episodes 100001', '--episodes: the kitting stage would stop at once ... --episodes: must be '
                                          'an integer >= 1 and <= 100000 ... nothing was started'),
    ('reproduce.py', '--jobs 65 --print-commands', '--jobs: the kitting stage would stop at once ... --workers: must '
                                                   'be an integer >= 1 and <= 64 ... nothing was started'),
    ('kitting_demo.py', f'--seed {10 ** 23}', 'argument --seed: must be an integer >= 0 and <= 1000000000'),
    ('kitting_demo.py', '--threads 1000', f'argument --threads: must be an integer >= 0 and <= {CPUS}'),
    ('kitting_demo.py', '--run {w}/missing', '{w}/missing: missing. Pass a train.py run folder'),
    ('kitting_demo.py', '--run {w}/truncated', '{w}/truncated/ckpt.pt: not a readable checkpoint'),
    ('kitting_demo.py', '--run {w}/foreign', "{w}/foreign/ckpt.pt: not a train.py checkpoint (no 'model')"),
    ('kitting_demo.py', '--run {w}/listrun', '{w}/listconf/config.json: not a collect.py config (a JSON list)'),
    ('kitting_demo.py', '--texture-dir {w}/dtd', "--texture-dir {w}/dtd: texture class 'banded' in "
                                                 "{w}/dtd/images/banded has 2 images, needs at least 30"),
    ('kitting_demo.py', '--splits train --state-splits train --textures 5 --K 5 --M 1',
     '--goal-boxes/--distractors: the train texture pool holds 5 textures, fewer than ... --textures'),
    ('table1.py', '--seeds 0', 'argument --seeds: must be an integer >= 1'),
    ('table1.py', '--runs {w}/missing', '{w}/missing: no such folder'),
    ('table1.py', '--runs {w}/runs', '{w}/runs/r0/offline_eval.json: not an offline_eval.py result ... Rerun '
                                     'offline_eval.py --run {w}/runs/r0'),
    ('table1.py', '--name ../../x', '--name ../../x: a file stem, not a path'),
    ('table1.py', '--name /tmp/x', '--name /tmp/x: a file stem, not a path'),
    ('table1.py', '--name ..', '--name ..: a file stem, not a path'),
    ('sweep.py', '--sizes 0', 'argument --sizes: must be an integer >= 1'),
    ('sweep.py', '--data {w}/missing', '{w}/missing lacks ... collect them with collect.py first'),
    ('sweep.py', '--data {w}/sweepdata --sizes 6 999999', '--sizes 999999: {w}/sweepdata/train50 holds only 6 samples'),
    ('sweep.py', '--data {w}/sweepdata --sizes 6 --steps 4 --train-args "--preset smoke --max-samples 40"',
     'sweep.py sets --max-samples of every run itself'),
    ('textures.py', '--size 0', 'argument --size: must be an integer >= 8 and <= 2048'),
    ('textures.py', '--texture-dir {w}/no_dtd', '{w}/no_dtd/images/banded is missing ... --texture-dir'),
    ('textures.py', '--sheet {w}/a_file/sheet.png', '{w}/a_file: a file is in the way'),
    ('sim.py', '--image-size 0', 'argument --image-size: must be an integer >= 8 and <= 4096'),
    ('sim.py', '--image-size 32 --out {w}/a_file/cell.png', '{w}/a_file: a file is in the way'),
    ('bench.py', 'collect --grasps 0', "bench.py collect: argument --grasps: must be an integer >= 1, got '0'"),
    ('bench.py', 'train --models nosuch', "bench.py train: argument --models: invalid choice: 'nosuch'"),
    ('bench.py', 'nosuch', "invalid choice: 'nosuch'"),
]


@pytest.mark.parametrize('script, args, want', BAD, ids=[f'{s[:-3]} {a}'[:70] for s, a, _ in BAD])
def test_bad_input_ends_in_one_line_naming_it(w, tmp_path, monkeypatch, script, args, want):
    o = tmp_path / 'o'
    line = fails(script, argv(script, args, w, o), monkeypatch)
    assert all(part.format(w=w) in line for part in want.split(' ... ')), line
    assert not o.exists() or os.listdir(o) == [util.LOCK_NAME]          # nothing written but the lock


def test_bench_help_exits_0(monkeypatch, capsys):
    assert main_of('bench.py', ['--help'], monkeypatch) == 0 and 'python bench.py train' in capsys.readouterr().out


# ----------------------------------------------------------------------------- workers, signals, disks

COLLECT = [sys.executable, 'collect.py', '--split', 'train', '--workers', '2', *TINY]


def test_a_dead_worker_stops_collect_within_60_s_and_keeps_its_shards(tmp_path):
    """A worker killed mid-run (OOM, kill -9) used to leave the parent waiting forever."""
    out = tmp_path / 'd'
    proc = start([*COLLECT, '--out', out, '--grasps', '600', '--shard-size', '10'])
    assert wait_for(lambda: proc.poll() is not None or (len(children(proc.pid)) >= 2 and shards(out)))
    before = set(shards(out))
    os.kill(children(proc.pid)[0], signal.SIGKILL)
    line = one_line(finish(proc))
    assert proc.returncode == 1, line
    assert 'collect.py: a collection worker died (killed by SIGKILL' in line and 'shard(s) in flight: ' in line
    assert 'rerun the same command: it resumes' in line
    assert before <= set(shards(out)) and len(shards(out)) < 60           # finished shards stay


RUNPY = 'import runpy, sys, tempfile, sim\n{}\nsys.argv = sys.argv[1:]\nrunpy.run_path("collect.py", run_name="__main__")'


@pytest.mark.parametrize('fault', ['tmp_is_a_file', 'corrupt_texture_file', 'worker_cannot_start'])
def test_an_unstartable_worker_stops_collect_within_60_s_naming_the_cause(tmp_path, fault):
    """A worker that failed in its initializer used to be respawned forever."""
    cmd = [*COLLECT, '--out', tmp_path / 'd', '--grasps', '6']
    if fault == 'tmp_is_a_file':                        # unwritable even for root, unlike a chmod 555 folder
        (tmp_path / 'a_file').write_text('in the way')   # set in tempfile: TMPDIR would fall back to /tmp
        cmd[1:1] = ['-c', RUNPY.format(f'tempfile.tempdir = {str(tmp_path / "a_file")!r}')]
        want = f'cannot write a texture file for PyBullet ({tmp_path}/a_file/cell_textures_'
    elif fault == 'corrupt_texture_file':
        rng = np.random.default_rng(0)
        for cls in textures.TRAIN_CLASSES:               # 2 training + the val seen images of a class
            (tmp_path / 'dtd' / 'images' / cls).mkdir(parents=True)
            for k in range(2 + textures.N_VAL_PER_CLASS):
                Image.fromarray(rng.integers(0, 255, (20, 20, 3), dtype=np.uint8)).save(
                    tmp_path / 'dtd' / 'images' / cls / f'{k:02d}.jpg')
        (tmp_path / 'dtd' / 'images' / 'banded' / '00.jpg').write_bytes(b'not a jpeg')
        cmd += ['--texture-dir', tmp_path / 'dtd']
        want = f'{tmp_path}/dtd/images/banded/00.jpg: not a readable image'
    else:                                                 # any other failure of a worker's set-up
        cmd[1:1] = ['-c', RUNPY.format('def no_cell(*a, **k):\n    raise RuntimeError("no OpenGL context")\n'
                                       'sim.Cell = no_cell')]
        want = 'a collection worker died (RuntimeError: no OpenGL context); shard(s) in flight'
    proc = start(cmd)
    line = one_line(finish(proc))
    assert proc.returncode == 1 and want in line, line
    if fault != 'worker_cannot_start':                   # found before a config.json could block a corrected rerun
        assert not (tmp_path / 'd' / 'config.json').exists()


SIGNALS = [   # (script and flags, what is running when the signal comes, the signal)
    ('collect.py --grasps 600 --shard-size 10 --workers 2', lambda p, o: len(children(p.pid)) >= 2 and shards(o),
     signal.SIGTERM),
    ('collect.py --grasps 600 --shard-size 10 --workers 2', lambda p, o: len(children(p.pid)) >= 2 and shards(o),
     signal.SIGKILL),          # the workers die with their parent (util.as_pool_worker)
    ('collect.py --grasps 600', lambda p, o: shards(o), signal.SIGINT),
    ('train.py --steps 100000 --ckpt-every 1', lambda p, o: (o / 'ckpt.pt').exists(), signal.SIGINT),
    ('kitting_demo.py --workers 2 --methods random oracle --episodes 50 --image-size 64 --wrist-size 16 '
     '--texture-size 8 --quiet', lambda p, o: len(descendants(p.pid)) >= 3, signal.SIGTERM),  # + resource tracker
    ('reproduce.py --jobs 2', lambda p, o: len(children(p.pid)) >= 2, signal.SIGTERM),   # two jobs
]


@pytest.mark.parametrize('cmd, ready, sig', SIGNALS, ids=[f'{c.split()[0]}-{s.name}' for c, _, s in SIGNALS])
def test_a_signal_ends_a_script_with_its_children_in_one_line(w, tmp_path, cmd, ready, sig):
    """SIGTERM or Ctrl-C: one line (not a 20-line traceback), exit 128 + the signal, every process it started
    ended, its folder free for the rerun and nothing writing there any more."""
    script, o = cmd.split()[0], tmp_path / 'o'
    proc = start([sys.executable, script, *argv(script, cmd.split(' ', 1)[1], w, o)])
    assert wait_for(lambda: proc.poll() is not None or ready(proc, o))
    time.sleep(1)
    kids = descendants(proc.pid)
    proc.send_signal(sig)
    try:
        err = proc.communicate(timeout=60)[1]
        wait_for(lambda: not any(alive(k) for k in kids), timeout=10)     # their own exits, slow on a loaded host
        left = [k for k in kids if alive(k)]
    finally:
        kill_group(proc)
        for k in kids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(k, signal.SIGKILL)
    if sig != signal.SIGKILL:
        assert proc.returncode == 128 + sig and 'Traceback' not in err, err
        assert err.strip().splitlines()[-1] == f'{script}: stopped by {sig.name}; rerun the same command to resume.'
    assert not left
    with util.hold_lock(str(o), 'test'):         # a rerun is not refused
        n = sum(len(f) for _, _, f in os.walk(o))
        time.sleep(1)
        assert sum(len(f) for _, _, f in os.walk(o)) == n


DISK = [   # (script and flags, MNT a tmpfs of these options, the parts of the one line)
    (f'collect.py --out MNT/d --grasps 30 {T}', 'size=40k', 'MNT/d: no space left on its device (writing '),
    (f'train.py --out MNT/d --steps 4', 'size=64k', 'MNT/d: no space left on its device (writing '),  # the checkpoint
    (f'collect.py --out MNT --grasps 3', 'ro', 'MNT: cannot write into this folder (read-only file system)'),
    (f'textures.py --sheet MNT/m3.png --size 8', 'ro', 'MNT/m3.png: read-only file system'),   # not its temp file
]


@pytest.mark.parametrize('cmd, opts, want', DISK, ids=[f'{c.split()[0]}-{o}' for c, o, _ in DISK])
def test_a_full_or_read_only_disk_is_one_line_naming_the_users_path(w, tmp_path, cmd, opts, want):
    """ENOSPC was a 58-line traceback; a read-only folder was named by util.atomic_writer's temp file. Finished
    shards stay whole; no temp file is left."""
    if subprocess.run(['unshare', '-rm', 'true'], capture_output=True).returncode:
        pytest.skip('no user and mount namespaces here (unshare -rm) for a small tmpfs')
    script, mnt = cmd.split()[0], tmp_path / 'mnt'
    mnt.mkdir()
    sh = f'mount -t tmpfs -o {opts} none {mnt} || exit 99; "$@"; rc=$?; cp -r {mnt} {tmp_path}/left; exit $rc'
    proc = start(['unshare', '-rm', 'sh', '-c', sh, 'sh', sys.executable, script,
                  *argv(script, cmd.split(' ', 1)[1].replace('MNT', str(mnt)), w, tmp_path / 'o')])
    line = one_line(finish(proc))
    assert proc.returncode == 1 and line.startswith(f'{script}: {want.replace("MNT", str(mnt))}'), line
    if opts != 'ro':
        assert line.endswith('Free some space and rerun the same command: what is finished is kept.')
    left = tmp_path / 'left'
    assert not [f for _, _, fs in os.walk(left) for f in fs if f.startswith('.') and f != util.LOCK_NAME]
    if script == 'collect.py' and opts != 'ro':
        assert 0 < len(shards(left / 'd')) < 10
        for k in range(len(shards(left / 'd'))):
            assert len(dataset.read_npz(dataset.shard_path(str(left / 'd'), k))['grasp_rgb']) == 3


@pytest.mark.parametrize('script', ['train.py', 'collect.py', 'reproduce.py'])
def test_a_second_writer_is_refused_naming_the_holder(w, tmp_path, monkeypatch, script):
    """Two train.py, collect.py or reproduce.py on one folder both ran; the second collect deleted the first
    one's shard in flight."""
    o = tmp_path / 'o'
    o.mkdir()
    (o / '.shard_00000.npz.abc.npz').write_bytes(b'in flight')          # the holder's temp file
    with util.hold_lock(str(o), 'the first'):
        line = fails(script, argv(script, '', w, o), monkeypatch)
    assert f'{o}: in use by the first (pid {os.getpid()})' in line
    assert sorted(os.listdir(o)) == ['.lock', '.shard_00000.npz.abc.npz']


# ----------------------------------------------------------------------------- training, datasets

def adam_fault(monkeypatch, at, fault=None):
    """The `at`-th Adam step raises `fault` (a kill mid-run), or without one writes a NaN into a weight."""
    real, calls = torch.optim.Adam.step, [0]

    def step(self, *a, **kw):
        calls[0] += 1
        if calls[0] == at and fault:
            raise fault
        out = real(self, *a, **kw)
        if calls[0] == at:
            with torch.no_grad():
                self.param_groups[0]['params'][0].fill_(float('nan'))
        return out
    monkeypatch.setattr(torch.optim.Adam, 'step', step)


@pytest.mark.parametrize('poison_step, kept', [(4, 2), (1, None)])
def test_non_finite_weights_are_never_saved(w, tmp_path, monkeypatch, poison_step, kept):
    """Weights gone to NaN were saved as a finished run; only the loss was checked."""
    adam_fault(monkeypatch, poison_step)
    with pytest.raises(SystemExit) as e:
        train_tiny(w / 'train', tmp_path / 'r', '--steps', poison_step)
    ckpt = tmp_path / 'r' / 'ckpt.pt'
    assert f'non-finite weights after step {poison_step}' in str(e.value)
    if kept is None:
        assert 'No checkpoint was written' in str(e.value) and not ckpt.exists()
    else:
        assert f'The last good checkpoint ({ckpt}, step {kept}) is kept' in str(e.value)
        saved = torch.load(ckpt, weights_only=True)
        assert saved['step'] == kept and all(v.isfinite().all() for v in saved['model'].values() if v.is_floating_point())


@pytest.mark.parametrize('tail', [b'{"step": 3, "loss": 1.2', b'{"step": 3, "loss": "\xff\xfe'])
def test_a_killed_run_resumes_past_a_torn_metrics_line_and_keeps_its_steps(w, tmp_path, monkeypatch, capsys, tail):
    """A run killed while writing metrics.jsonl (here mid-character) could not be resumed; --resume refused X/
    for a run made with X; --resume --steps N on a finished run trained on and reset its learning rate."""
    run = tmp_path / 'r'
    adam_fault(monkeypatch, 3, KeyboardInterrupt)       # killed in step 3, after the checkpoint of step 2
    with pytest.raises(KeyboardInterrupt):
        train_tiny(w / 'train', run)
    monkeypatch.undo()
    with open(run / 'metrics.jsonl', 'ab') as f:
        f.write(tail)
    train_tiny(f'{w}/train/', f'{run}/', '--resume')
    assert f'{run}/metrics.jsonl: its last line is cut short' in capsys.readouterr().err
    assert [json.loads(line)['step'] for line in open(run / 'metrics.jsonl')] == [1, 2, 3, 4]
    before = (run / 'ckpt.pt').read_bytes()
    with pytest.raises(SystemExit, match="steps: saved 4 != given 8. A run's --steps sets its learning-rate sched"):
        train_tiny(w / 'train', run, '--resume', '--steps', 8)
    assert (run / 'ckpt.pt').read_bytes() == before


def test_val_sets_of_one_folder_name_are_kept_apart(w, tmp_path, capsys):
    """train.py --val A/val_unseen B/val_unseen keyed both by the folder name: one result was lost."""
    for name in 'AB':
        shutil.copytree(w / 'val_unseen', tmp_path / name / 'val_unseen')
    train_tiny(w / 'train', tmp_path / 'r', '--val', tmp_path / 'A' / 'val_unseen', tmp_path / 'B' / 'val_unseen')
    assert {'val/A-val_unseen/mean', 'val/B-val_unseen/mean'} <= set(json.loads(capsys.readouterr().out.splitlines()[-1]))


def test_an_edited_config_is_blamed_not_its_shards_and_a_foreign_shard_by_name(w, tmp_path):
    """One edited key of config.json made every shard "a shard of another dataset ... Delete it"; a shard
    copied in from another split or image size was read as if it belonged."""
    d = tmp_path / 'train'
    shutil.copytree(w / 'train', d)
    cfg = json.loads((d / 'config.json').read_text())
    (d / 'config.json').write_text(json.dumps({**cfg, 'seed': 9}))
    with pytest.raises(dataset.DatasetError) as e:
        dataset.GraspDataset(str(d))
    assert f'{d}/config.json: changed after its 2 shard(s) were written' in str(e.value)
    assert 'The shards are fine; do not delete them.' in str(e.value) and 'Delete it' not in str(e.value)
    with pytest.raises(util.InputError, match=f"{d}/config.json was changed after its shards were written.*in seed "
                                              f"\\(the shards' 0, the file's 9\\). Restore those keys"):
        collect_tiny(d)
    assert len(shards(d)) == 2
    (d / 'config.json').write_text(json.dumps(cfg))
    shutil.copyfile(dataset.shard_path(str(w / 'val_unseen64'), 1), dataset.shard_path(str(d), 1))
    for read in (dataset.GraspDataset, collect_tiny):
        with pytest.raises(dataset.DatasetError, match='shard_00001.npz: a shard of another dataset') as e:
            read(str(d))
        assert "split 'val_unseen' where this dataset has 'train'" in str(e.value)
        assert 'image_size 64 where this dataset has 32' in str(e.value)


def test_one_shard_cannot_tell_an_edited_config_from_a_foreign_shard(tmp_path):
    """With one shard, a foreign shard was blamed on config.json, and an edited config.json on the shard (delete
    it). Both causes are named now, and nothing is to be deleted until the user knows."""
    one, other = collect_tiny(tmp_path / 'one', grasps=3), collect_tiny(tmp_path / 'other', seed=1, grasps=3)
    foreign, edited = tmp_path / 'foreign', tmp_path / 'edited'
    for d in (foreign, edited):
        shutil.copytree(one, d)
    shutil.copyfile(dataset.shard_path(other, 0), dataset.shard_path(str(foreign), 0))
    cfg = json.loads((edited / 'config.json').read_text())
    (edited / 'config.json').write_text(json.dumps({**cfg, 'seed': 1}))
    for d, shard_seed, file_seed in ((foreign, 1, 0), (edited, 0, 1)):
        for read in (dataset.GraspDataset, lambda d: collect_tiny(d, grasps=3), lambda d: collect_tiny(d, seed=1, grasps=3)):
            with pytest.raises(util.InputError) as e:   # the reader; collect.py with the file's seed and the shard's
                read(str(d))
            msg = str(e.value)
            assert 'its only shard, differ in' in msg and f"seed (the shard's {shard_seed}, the file's {file_seed})" in msg
            assert 'one shard cannot tell which, so do not delete anything until you know' in msg
            assert 'Delete it' not in msg and 'The shards are fine' not in msg
        assert len(shards(d)) == 1


def test_a_texture_pybullet_does_not_load_is_named(monkeypatch):
    """A texture PyBullet did not load gave untextured boxes; now it is a line naming the file."""
    path = sim.texture_file(np.zeros((4, 4, 3), np.uint8))
    monkeypatch.setattr(sim.p, 'loadTexture', lambda path: -1)
    with pytest.raises(util.InputError, match=f'{path}: PyBullet could not load this texture'):
        sim.load_texture_file(path)


@pytest.mark.parametrize('quiet', [[], ['--quiet']])
def test_collect_shows_progress_while_it_makes_the_texture_pool(tmp_path, capsys, quiet):
    """--textures 5000 printed nothing for minutes while the pool was made."""
    collect.main(['--out', str(tmp_path / 'd'), '--split', 'train', '--textures', '20', '--image-size', '32',
                  '--wrist-size', '16', '--grasps', '1', '--workers', '1', *quiet])
    err = capsys.readouterr().err
    assert (err == '') if quiet else (err.startswith('textures [') and ' 20/20 ' in err), err


# ----------------------------------------------------------------------------- readers of runs

def fake_eval(folder, step, steps, ckpt_step=None, seed=0):
    """An offline_eval.json of seed `seed` of a 10-texture full-method run at `step` of `steps`; with
    ckpt_step, a ckpt.pt at that step beside it, the one the evaluation records having scored."""
    folder.mkdir(parents=True, exist_ok=True)
    if ckpt_step is not None:
        torch.save({'step': ckpt_step}, folder / 'ckpt.pt')
    digest = ckpt_step and hashlib.sha256((folder / 'ckpt.pt').read_bytes()).hexdigest()
    util.write_json(str(folder / 'offline_eval.json'), {
        'run': {'textures': 10, 'negatives': 'both', 'grasp_place': True, 'seed': seed, 'step': step, 'steps': steps,
                'checkpoint_sha256': digest},
        'splits': {s: {'mean': 0.5, 'chance': {'mean': 0.1}} for s in ('train', 'val_train', 'val_seen', 'val_unseen')}})


def test_table1_refuses_an_evaluation_of_an_unfinished_or_moved_on_run(tmp_path, monkeypatch):
    """An evaluation at step 100 of a 400-step run was averaged with a finished one, without a word."""
    runs, out = tmp_path / 'runs', ['--runs', tmp_path / 'runs', '--out', tmp_path / 'out']
    fake_eval(runs / 's0', 400, 400, ckpt_step=400)
    fake_eval(runs / 's1', 100, 400, seed=1)
    assert f'{runs}/s1/offline_eval.json: scored at step 100 of a 400-step run' in fails('table1.py', out, monkeypatch)
    fake_eval(runs / 's1', 400, 400, ckpt_step=800, seed=1)
    assert f'scored at step 400, but {runs}/s1/ckpt.pt is at step 800' in fails('table1.py', out, monkeypatch)
    fake_eval(runs / 's1', 800, 800, ckpt_step=800, seed=1)
    table1.main([str(a) for a in out])
    assert '| 2 |' in (tmp_path / 'out' / 'table1.md').read_text()


def test_readers_check_the_checkpoint_and_the_sets_they_were_handed(w, tmp_path, monkeypatch):
    """offline_eval.py refused a moved training set even with every column given; table1.py reported an
    evaluation whose ckpt.pt was replaced by another model at the same step, and counted a copied run folder
    as a second seed."""
    runs, moved = tmp_path / 'runs', tmp_path / 'moved'
    run = runs / 'r'
    shutil.copytree(w / 'run', run)
    shutil.copytree(w / 'train', moved)
    edit_ckpt(run, lambda c: c['config'].update(data=str(tmp_path / 'gone')))     # its training set moved away
    evaluate = lambda: offline_eval.main(argv('offline_eval.py', f'--no-floors --train {moved}', w, run))
    evaluate()
    e = json.loads((run / 'offline_eval.json').read_text())
    assert e['data']['train'] == str(moved) and e['run']['textures'] == 10
    edit_ckpt(run, lambda c: next(v for v in c['model'].values() if v.is_floating_point()).add_(1))
    line = fails('table1.py', ['--runs', runs, '--out', tmp_path / 't'], monkeypatch)
    assert f'{run}/offline_eval.json: scored another checkpoint than {run}/ckpt.pt' in line
    assert f'Rerun offline_eval.py --run {run}' in line
    evaluate()
    shutil.copytree(run, runs / 'r_copy')
    line = fails('table1.py', ['--runs', runs, '--out', tmp_path / 't'], monkeypatch)
    assert f'{run} and {run}_copy: both hold an evaluation of the run of 10 textures' in line and 'twice' in line


def test_kitting_conditions_of_two_runs_have_two_names(w, tmp_path):
    """--run A/ckpt.pt B/ckpt.pt named both conditions '-ckpt.pt'; one overwrote the other."""
    for name in ('A', 'B', 'x/r', 'y/r'):
        shutil.copytree(w / 'run', tmp_path / name)
    assert list(KD.load_runs([str(tmp_path / 'A' / 'ckpt.pt'), str(tmp_path / 'B' / 'ckpt.pt')])[0]) == ['-A', '-B']
    assert list(KD.load_runs([str(tmp_path / 'x' / 'r'), str(tmp_path / 'y' / 'r' / 'ckpt.pt')])[0]) == ['-x-r', '-y-r']
    with pytest.raises(util.InputError, match="would both be named '.*-A'"):
        KD.load_runs([str(tmp_path / 'A'), str(tmp_path / 'A' / 'ckpt.pt')])


def test_sweep_resumes_a_killed_run_retrains_other_settings_and_labels_from_its_data(w, tmp_path, monkeypatch, capsys):
    """A sweep killed mid-run reran with rc 0 and plotted the partial curve; a rerun with other --steps reused the
    old runs; the figure said "50 textures" whatever its data held."""
    out, tiny = tmp_path / 'sweep', '--preset smoke --batch-size 2 --K 8 --precision fp32 --ckpt-every 40'
    cmd = ['--data', str(w / 'sweepdata'), '--out', str(out), '--sizes', '6', '--jobs', '1', '--train-args', tiny]
    proc = start([sys.executable, 'sweep.py', *cmd, '--steps', '120', '--val-every', '60'])
    assert wait_for(lambda: proc.poll() is not None or (out / 'n6' / 'ckpt.pt').exists())
    proc.send_signal(signal.SIGTERM)
    err = finish(proc)
    assert proc.returncode == 143 and err.strip().endswith('sweep.py: stopped by SIGTERM; rerun the same command to '
                                                           'resume.'), err
    step = lambda: torch.load(out / 'n6' / 'ckpt.pt', weights_only=True)['step']
    assert step() < 120
    with util.hold_lock(str(out / 'n6'), 'test'):        # its train.py ended too
        pass
    titles = []
    monkeypatch.setattr(sweep, 'save_figure', lambda fig, path: titles.append(fig._suptitle.get_text()))
    with within(600):                                    # the same command again
        sweep.main(cmd + ['--steps', '120', '--val-every', '60'])
    assert f'sweep: resuming {out}/n6' in capsys.readouterr().out and step() == 120
    sweep.main(cmd + ['--steps', '4', '--val-every', '2'])
    assert step() == 4 and 'Full + Gamma + G:P, 10 textures' in titles[-1]
    curves = json.loads((out / 'learning_curve.json').read_text())['curves']
    assert list(curves) == ['6'] and [g for g, _ in curves['6']] == [4, 8]      # grasps seen: steps x batch 2
