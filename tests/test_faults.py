"""Faults and hostile input end in one line naming the input, exit 1, no traceback; a signal ends a script with
its children; what is finished is kept; readers check what they were handed."""
import contextlib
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
import sim
import table1
import textures
import train
import util
from conftest import ROOT, TINY, alive, children, descendants, finish, kill_group, one_line, shards, start, \
    wait_for, within

TRAIN = '--data {w}/train --out {o} --preset smoke --batch-size 2 --K 8 --precision fp32 --threads 1 --quiet'
COLS = '--train {w}/train --val-train {w}/val_train --val-seen {w}/val_seen --val-unseen {w}/val_unseen'
BASE = {'train.py': TRAIN, 'offline_eval.py': '--run {o} --no-figures ' + COLS,
        'collect.py': '--out {o} --split train --workers 1 ' + ' '.join(TINY), 'sim.py': '--out {o}/cell.png',
        'reproduce.py': '--preset smoke --root {o} --gpus', 'table1.py': '--runs {o} --out {o}', 'bench.py': '',
        'kitting_demo.py': '--out {o} --episodes 1 --methods random',
        'textures.py': '--sheet {o}/s.png'}


def argv(script, args, w='', o=''):
    """SCRIPT's flags: BASE's, then `args` (a later flag wins), {w} and {o} filled in."""
    return shlex.split(f'{BASE[script]} {args}'.format(w=w, o=o))


def collect_tiny(out, split='train', seed=0, grasps=6, extra=()):
    """A dataset of `grasps` samples at 32 x 24 px (wrist 16 px), 3 per shard, collected in this process."""
    collect.main(argv('collect.py', f'--split {split} --seed {seed} --grasps {grasps}', o=out) + list(extra))
    return str(out)


def train_tiny(w, out, *extra):
    """A 4-step run of the tiny model on w/train, a checkpoint every 2 steps."""
    train.main(argv('train.py', '--steps 4 --log-every 1 --ckpt-every 2', w, out) + [str(a) for a in extra])


def main_of(script, args, monkeypatch):
    """`python SCRIPT ARGS` in this process (its __main__ block: util.run_main), under a timeout -> exit code."""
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
    assert isinstance(code, str) and one_line(code).startswith(script), f'exit status {code!r}'
    return code


def edit_ckpt(run, edit):
    ckpt = torch.load(run / 'ckpt.pt', weights_only=True)
    edit(ckpt)
    torch.save(ckpt, run / 'ckpt.pt')


@pytest.fixture(scope='module')
def w(tmp_path_factory):
    """Tiny inputs, good and bad: datasets of every split, a 4-step run, broken checkpoints, files, texture dirs."""
    d = tmp_path_factory.mktemp('faults')
    for name, seed, extra in (('train', 0, []), ('val_train', 1, []), ('val_train50', 3, ['--textures', '50']),
                              ('val_seen', 4, []), ('val_unseen', 5, []), ('val_unseen64', 5, ['--image-size', '64'])):
        collect_tiny(d / name, name.replace('50', '').replace('64', ''), seed, extra=extra)
    train_tiny(d, d / 'run')
    for dst, src in (('old_format', 'train'), ('misfit', 'run'), ('listrun', 'run')):
        shutil.copytree(d / src, d / dst)
    edit_ckpt(d / 'misfit', lambda c: c['model_config'].update(D=5))
    edit_ckpt(d / 'listrun', lambda c: c['config'].update(data=str(d / 'listconf')))
    good, cfg = (d / 'run' / 'ckpt.pt').read_bytes(), json.loads((d / 'train' / 'config.json').read_text())
    for name, content in (('garbage/ckpt.pt', np.random.default_rng(0).bytes(4000)), ('a_file', b'not a folder'),
                          ('truncated/ckpt.pt', good[:len(good) // 2]), ('listconf/config.json', b'[1, 2]'),
                          ('garbage/config.json', b'{"split": '), ('truncated/config.json', b'{"split": '),
                          ('runs/r0/offline_eval.json', b'{"run": '),
                          ('old_format/config.json', json.dumps({**cfg, 'format_version': 0}).encode())):
        (d / name).parent.mkdir(parents=True, exist_ok=True)
        (d / name).write_bytes(content)
    (d / 'foreign').mkdir()
    torch.save({'weights': torch.zeros(3)}, d / 'foreign' / 'ckpt.pt')
    for cls in textures.TRAIN_CLASSES + textures.HELDOUT_CLASSES:   # enough for collect.py, not kitting_demo.py
        (d / 'dtd' / 'images' / cls).mkdir(parents=True)
        for k in range(2 + textures.N_VAL_PER_CLASS):
            Image.new('RGB', (8, 8), (k, 90, 200)).save(d / 'dtd' / 'images' / cls / f'{k:02d}.jpg')
    shutil.copytree(d / 'dtd', d / 'bad_dtd')
    (d / 'bad_dtd' / 'images' / 'banded' / '00.jpg').write_bytes(b'not a jpeg')
    return d


# script | flags after BASE's | the parts of its one line, ' ... ' between them
BAD = """
train.py | --batch-size 0 | argument --batch-size: must be an integer >= 1
train.py | --batch-size 4 --max-samples 3 | --max-samples 3 is fewer than one batch of 4
train.py | --max-samples -1 | argument --max-samples: must be an integer >= 0
train.py | --max-samples 999999 | --max-samples 999999: {w}/train holds only 6 samples
train.py | --log-every 0 | argument --log-every: must be an integer >= 1
train.py | --ckpt-every 0 | argument --ckpt-every: must be an integer >= 1
train.py | --threads -2 | argument --threads: must be an integer >= 0
train.py | --threads 100000 | argument --threads: must be an integer >= 0 and <= {cpus}
train.py | --lr nan | argument --lr: must be a finite number > 0 and <= 1, got 'nan'
train.py | --lr 1e38 | argument --lr: must be a finite number > 0 and <= 1, got '1e38'
train.py | --K 0 --negatives gamma | argument --K: must be an integer >= 1, got '0'
train.py | --K 1e8 | argument --K: must be an integer >= 1, got '1e8'
train.py | --K 100000000 | --K 100000000: more Gamma negatives than the 48 cells
train.py | --D 0 | argument --D: must be an integer >= 1 and <= 4096
train.py | --data {w}/missing | {w}/missing: not a dataset folder (no config.json). Make one with collect.py
train.py | --data {w}/val_seen | {w}/val_seen: a val_seen dataset; train on one ... --split train
train.py | --out {w}/garbage --resume | {w}/garbage/ckpt.pt: not a readable checkpoint
train.py | --val {w}/val_unseen64 | {w}/val_unseen64: model config does not fit the data
train.py | --crop 30 32 | --crop 30 32: pass multiples of the model's output stride 4
train.py | --data {w}/old_format | {w}/old_format: dataset format version 0 ... Collect it again
train.py | --val {w}/val_unseen {w}/val_unseen/ | would both be named
offline_eval.py | --max-samples 0 | argument --max-samples: must be an integer >= 1
offline_eval.py | --batch-size 0 | argument --batch-size: must be an integer >= 1
offline_eval.py | --figure-samples 0 | argument --figure-samples: must be an integer >= 1
offline_eval.py | --threads 100000 | argument --threads: must be an integer >= 0 and <= {cpus}
offline_eval.py | --run {w}/missing | {w}/missing has no checkpoint (ckpt.pt); train it first
offline_eval.py | --run {w}/garbage | {w}/garbage/ckpt.pt: not a readable checkpoint (UnpicklingError)
offline_eval.py | --run {w}/foreign | {w}/foreign/ckpt.pt: not a train.py checkpoint (no 'model')
offline_eval.py | --run {w}/misfit | {w}/misfit/ckpt.pt ... weights do not match its model config
offline_eval.py | --run {w}/run --val-train {w}/train | {w}/train: a train dataset given for the Val Train column
offline_eval.py | --run {w}/run --val-unseen {w}/val_unseen64 | cannot be evaluated on {w}/val_unseen64 (Val Unseen)
offline_eval.py | --run {w}/run --val-train {w}/val_train50 | {w}/val_train50: a Val Train set of 50 textures ... on 10
collect.py | --workers 0 | argument --workers: must be an integer >= 1
collect.py | --shard-size 0 | argument --shard-size: must be an integer >= 1 and <= 1000
collect.py | --seed -1 | argument --seed: must be an integer >= 0 and <= 999999
collect.py | --image-size -64 | argument --image-size: must be an integer >= 8 and <= 4096
collect.py | --grasps 0 | argument --grasps: must be an integer >= 1
collect.py | --train-classes banded,banded,braided,dotted,paisley | --train-classes names 'banded' twice
collect.py | --heldout-classes grid,grid,marbled,woven,zigzagged | --heldout-classes names 'grid' twice
collect.py | --train-classes banded,grid,braided,dotted,paisley | --train-classes and --heldout-classes both name grid
collect.py | --grasps 1000000 --shard-size 1 | more than 100000 shards. Pass --shard-size 10 or more (up to 1000)
collect.py | --grasps 1000000000 --shard-size 1 | more than 100000 shards ... pass --grasps 100000000 or fewer
collect.py | --grasps 1000000 --shard-size 10 --out {w}/a_file | {w}/a_file: a file is in the way
collect.py | --grasps 100000000 --shard-size 1000 --out {w}/a_file | {w}/a_file: a file is in the way
collect.py | --grasps 10000000 --shard-size 100 --out {w}/a_file | {w}/a_file: a file is in the way
collect.py | --texture-dir {w}/no_dtd | {w}/no_dtd/images/banded is missing ... --texture-dir
collect.py | --out {w}/garbage | {w}/garbage/config.json: unreadable ... Use another --out
collect.py | --out {w}/listconf | {w}/listconf/config.json: not a collect.py config (a JSON list)
reproduce.py | --jobs -1 | argument --jobs: must be an integer >= 1
reproduce.py | --seeds 99999999999 | argument --seeds: must be an integer >= 1 and <= 100
reproduce.py | --full-seeds 99999999999 | argument --full-seeds: must be an integer >= 1 and <= 100
reproduce.py | --seeds 3 --full-seeds 1 | --full-seeds 1 is fewer than the 3 seeds
reproduce.py | --train-grasps 10000001 | argument --train-grasps: must be an integer >= 1 and <= 10000000
reproduce.py | --val-grasps 10000001 | argument --val-grasps: must be an integer >= 1 and <= 10000000
reproduce.py | --train-grasps 10000000 --root {w}/a_file | {w}/a_file: a file is in the way
reproduce.py | --episodes 100001 | --episodes: the kitting stage would ... --episodes: must be ... <= 100000 ... nothing
reproduce.py | --jobs 65 --print-commands | --jobs: the kitting stage would ... --workers: must be ... <= 64 ... nothing
kitting_demo.py | --seed 100000000000000000000000 | argument --seed: must be an integer >= 0 and <= 1000000000
kitting_demo.py | --threads 1000 | argument --threads: must be an integer >= 0 and <= {cpus}
kitting_demo.py | --run {w}/missing | {w}/missing: missing. Pass a train.py run folder
kitting_demo.py | --run {w}/truncated | {w}/truncated/ckpt.pt: not a readable checkpoint
kitting_demo.py | --run {w}/foreign | {w}/foreign/ckpt.pt: not a train.py checkpoint (no 'model')
kitting_demo.py | --run {w}/listrun | {w}/listconf/config.json: not a collect.py config (a JSON list)
kitting_demo.py | --texture-dir {w}/dtd | --texture-dir {w}/dtd: texture class 'banded' ... needs at least 30
kitting_demo.py | --splits train --state-splits train --textures 5 --K 5 --M 1 | --goal-boxes/--distractors: ... 5 text
table1.py | --seeds 0 | argument --seeds: must be an integer >= 1
table1.py | --runs {w}/missing | {w}/missing: no such folder
table1.py | --runs {w}/runs | {w}/runs/r0/offline_eval.json: not an offline_eval.py result ... --run {w}/runs/r0
table1.py | --name ../../x | --name ../../x: a file stem, not a path
table1.py | --name .. | --name ..: a file stem, not a path
textures.py | --size 0 | argument --size: must be an integer >= 8 and <= 2048
textures.py | --texture-dir {w}/no_dtd | {w}/no_dtd/images/banded is missing ... --texture-dir
textures.py | --sheet {w}/a_file/sheet.png | {w}/a_file: a file is in the way
sim.py | --image-size 0 | argument --image-size: must be an integer >= 8 and <= 4096
sim.py | --image-size 32 --out {w}/a_file/cell.png | {w}/a_file: a file is in the way
bench.py | collect --grasps 0 | bench.py collect: argument --grasps: must be an integer >= 1, got '0'
bench.py | train --models nosuch | bench.py train: argument --models: invalid choice: 'nosuch'
bench.py | nosuch | invalid choice: 'nosuch'
train.py |  | {o}: in use by the first (pid {pid})
collect.py |  | {o}: in use by the first (pid {pid})
reproduce.py |  | {o}: in use by the first (pid {pid})
"""


@pytest.mark.parametrize('script, args, want', [r.split(' | ') for r in BAD.strip().splitlines()])
def test_bad_input_ends_in_one_line_naming_it(w, tmp_path, monkeypatch, script, args, want):
    """One line naming the input, nothing written; a held folder names its holder and keeps its shard in flight."""
    o, tmp, first = tmp_path / 'o', '.shard_00000.npz.abc.npz', 'in use by' in want
    if first:
        o.mkdir()
        (o / tmp).write_bytes(b'in flight')
    with util.hold_lock(str(o), 'the first') if first else contextlib.nullcontext():
        line = fails(script, argv(script, args, w, o), monkeypatch)
    assert all(p.format(w=w, o=o, cpus=os.cpu_count(), pid=os.getpid()) in line for p in want.split(' ... ')), line
    assert set(os.listdir(o) if o.exists() else []) <= {util.LOCK_NAME, tmp}     # nothing written but the lock
    assert not first or (o / tmp).exists()


def test_bench_help_exits_0(monkeypatch, capsys):
    assert main_of('bench.py', ['--help'], monkeypatch) == 0 and 'python bench.py train' in capsys.readouterr().out


STOPPED = '{}: stopped by {}; rerun the same command to resume.'
TWO = lambda p, o: len(children(p.pid)) >= 2 and shards(o)      # two collection workers, a shard written
SIGNALS = [   # (script and flags, what runs when the signal comes, the signal, to a worker, the one line)
    ('collect.py --grasps 600 --shard-size 10 --workers 2', TWO, signal.SIGTERM, False, STOPPED),
    ('collect.py --grasps 600 --shard-size 10 --workers 2', TWO, signal.SIGKILL, False, None),   # workers die too
    ('collect.py --grasps 600 --shard-size 10 --workers 2', TWO, signal.SIGKILL, True,     # OOM: it waited forever
     'collect.py: a collection worker died (killed by SIGKILL ... rerun the same command: it resumes'),
    ('collect.py --grasps 600', lambda p, o: shards(o), signal.SIGINT, False, STOPPED),
    ('train.py --steps 100000 --ckpt-every 1', lambda p, o: (o / 'ckpt.pt').exists(), signal.SIGINT, False, STOPPED),
    ('kitting_demo.py --workers 2 --methods random oracle --episodes 50 --image-size 64 --wrist-size 16 --texture-size '
     '8 --quiet', lambda p, o: len(descendants(p.pid)) >= 3, signal.SIGTERM, False, STOPPED),  # + resource tracker
    ('reproduce.py --jobs 2', lambda p, o: len(children(p.pid)) >= 2, signal.SIGTERM, False, STOPPED),   # two jobs
]


@pytest.mark.parametrize('cmd, ready, sig, to_worker, want', SIGNALS,
                         ids=[f'{c.split()[0]}-{s.name}{"-worker" * k}' for c, _, s, k, _ in SIGNALS])
def test_a_signal_ends_a_script_with_its_children_in_one_line(w, tmp_path, cmd, ready, sig, to_worker, want):
    """One line (a 20-line traceback once) within 60 s; the children ended, shards kept, the folder free and idle."""
    script, o = cmd.split()[0], tmp_path / 'o'
    proc, kids = start([sys.executable, script, *argv(script, cmd.split(' ', 1)[1], w, o)]), []
    try:
        assert wait_for(lambda: proc.poll() is not None or ready(proc, o))
        time.sleep(1)
        kids, done = descendants(proc.pid), shards(o)
        os.kill(kids[0] if to_worker else proc.pid, sig)
        err = proc.communicate(timeout=60)[1]
        wait_for(lambda: not any(alive(k) for k in kids), timeout=10)     # their own exits, slow on a loaded host
        left = [k for k in kids if alive(k)]
    finally:
        kill_group(proc)
        for k in kids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(k, signal.SIGKILL)
    if want:
        assert proc.returncode == (1 if to_worker else 128 + sig) and 'Traceback' not in err, err
        line = err.strip().splitlines()[-1]
        assert all(part in line for part in want.format(script, sig.name).split(' ... ')), line
    assert not left and set(done) <= set(shards(o))
    with util.hold_lock(str(o), 'test'):         # a rerun is not refused
        n = sum(len(f) for _, _, f in os.walk(o))
        time.sleep(1)
        assert sum(len(f) for _, _, f in os.walk(o)) == n


FULL = '{o}/d: no space left on its device (writing ... Free some space and rerun the same command: what is finished'
ENDS = [   # (python code run before the script, or MNT a tmpfs of these options, its flags, the parts of its line)
    ('tempfile.tempdir = "{w}/a_file"', 'collect.py --workers 2', 'cannot write a texture file for PyBullet ({w}/a_fi'),
    ('', 'collect.py --workers 2 --texture-dir {w}/bad_dtd', '{w}/bad_dtd/images/banded/00.jpg: not a readable image'),
    ('sim.Cell = None', 'collect.py --workers 2', 'a collection worker died (TypeError: '),  # any failure of its set-up
    ('MNT size=40k', 'collect.py --out {o}/d --grasps 30', FULL),
    ('MNT size=64k', 'train.py --out {o}/d --steps 4', FULL),                       # the checkpoint does not fit
    ('MNT ro', 'collect.py --out {o} --grasps 3', '{o}: cannot write into this folder (read-only file system)'),
    ('MNT ro', 'textures.py --sheet {o}/m3.png --size 8', '{o}/m3.png: read-only file system'),   # not its temp file
]


@pytest.mark.parametrize('wrap, cmd, want', ENDS, ids=[f'{c.split()[0]}-{x[:12]}' for x, c, _ in ENDS])
def test_a_fault_ends_a_script_within_60_s_in_one_line_naming_the_users_path(w, tmp_path, wrap, cmd, want):
    """A worker failing to start was respawned forever; ENOSPC was a traceback; a read-only folder a temp file."""
    script, o, left = cmd.split()[0], tmp_path / 'o', tmp_path / 'left'
    args = [sys.executable, script, *argv(script, cmd.split(' ', 1)[1], w, o)]
    if wrap.startswith('MNT'):
        if subprocess.run(['unshare', '-rm', 'true'], capture_output=True).returncode:
            pytest.skip('no user and mount namespaces here (unshare -rm) for a small tmpfs')
        o.mkdir()
        sh = f'mount -t tmpfs -o {wrap[4:]} none {o} || exit 99; "$@"; rc=$?; cp -r {o} {left}; exit $rc'
        args = ['unshare', '-rm', 'sh', '-c', sh, 'sh', *args]
    elif wrap:
        code = f'import runpy, sys, tempfile, sim\n{wrap}\nsys.argv = sys.argv[1:]\n' \
            'runpy.run_path(sys.argv[0], run_name="__main__")'
        args[1:1] = ['-c', code.format(w=w)]
    proc = start(args)
    line = one_line(finish(proc))
    assert proc.returncode == 1 and all(p.format(w=w, o=o) in line for p in want.split(' ... ')), line
    assert not [f for _, _, fs in os.walk(left) for f in fs if f.startswith('.') and f != util.LOCK_NAME]
    assert 'died' in want or not (o / 'config.json').exists()
    if 'size=40k' in wrap:
        assert 0 < len(shards(left / 'd')) < 10
        for k in range(len(shards(left / 'd'))):
            assert len(dataset.read_npz(dataset.shard_path(str(left / 'd'), k))['grasp_rgb']) == 3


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


@pytest.mark.parametrize('at, says', [(4, 'The last good checkpoint ({}, step 2) is kept'), (1, 'No checkpoint was')])
def test_non_finite_weights_are_never_saved(w, tmp_path, monkeypatch, at, says):
    """Weights gone to NaN were saved as a finished run; only the loss was checked."""
    adam_fault(monkeypatch, at)
    ckpt = tmp_path / 'r' / 'ckpt.pt'
    with pytest.raises(SystemExit, match=f'non-finite weights after step {at}') as e:
        train_tiny(w, tmp_path / 'r', '--steps', at)
    assert says.format(ckpt) in str(e.value) and ckpt.exists() == (at == 4)
    saved = torch.load(ckpt, weights_only=True) if at == 4 else {'step': 2, 'model': {}}
    assert saved['step'] == 2 and all(v.isfinite().all() for v in saved['model'].values() if v.is_floating_point())


@pytest.mark.parametrize('tail', [b'{"step": 3, "loss": 1.2', b'{"step": 3, "loss": "\xff\xfe'])
def test_a_killed_run_resumes_past_a_torn_metrics_line_and_keeps_its_steps(w, tmp_path, monkeypatch, capsys, tail):
    """A run killed mid-metrics line could not resume; --resume refused X/ for X, reset the lr with --steps N."""
    run, val = tmp_path / 'r', [tmp_path / n / 'val_unseen' for n in 'AB']     # two val sets of one folder name
    for v in val:
        shutil.copytree(w / 'val_unseen', v)
    adam_fault(monkeypatch, 3, KeyboardInterrupt)       # killed in step 3, after the checkpoint of step 2
    with pytest.raises(KeyboardInterrupt):
        train_tiny(w, run, '--val', *val)
    monkeypatch.undo()
    with open(run / 'metrics.jsonl', 'ab') as f:
        f.write(tail)
    train_tiny(w, f'{run}/', '--data', f'{w}/train/', '--resume', '--val', *val)
    out = capsys.readouterr()
    assert f'{run}/metrics.jsonl: its last line is cut short' in out.err
    assert {'val/A-val_unseen/mean', 'val/B-val_unseen/mean'} <= set(json.loads(out.out.splitlines()[-1]))  # both kept
    steps = [json.loads(line)['step'] for line in open(run / 'metrics.jsonl')]
    assert steps[:4] == [1, 2, 3, 4] and set(steps) == {1, 2, 3, 4}       # + the validation row of step 4
    before = (run / 'ckpt.pt').read_bytes()
    with pytest.raises(util.InputError, match="steps: saved 4 != given 8. A run's --steps sets its learning-rate sched"):
        train_tiny(w, run, '--resume', '--steps', 8, '--val', *val)
    assert (run / 'ckpt.pt').read_bytes() == before


ONE = ("its only shard, differ in ... seed (the shard's {}, the file's {}) ... one shard cannot tell which, so do not "
       "delete anything until you know")
CHANGED = [   # (grasps, what changed, {None: dataset.GraspDataset's message, seed: collect.py --seed SEED's})
    (6, 'config', {None: '{d}/config.json: changed after its 2 shard(s) were written ... The shards are fine; do not',
                   0: "{d}/config.json was changed after its shards were written ... in seed (the shards' 0, the "
                      "file's 5). Restore those keys"}),
    (6, 'shard', dict.fromkeys([None, 0], "shard_00001.npz: a shard of another dataset (split 'val_unseen' where this "
                                          "dataset has 'train' ... image_size 64 where this dataset has 32")),
    (3, 'config', dict.fromkeys([None, 0, 5], ONE.format(0, 5))),     # the file's seed and the shard's
    (3, 'shard', dict.fromkeys([None, 0, 5], ONE.format(5, 0))),
]


@pytest.mark.parametrize('grasps, changed, says', CHANGED)
def test_a_changed_dataset_is_blamed_on_what_changed_and_nothing_is_deleted(w, tmp_path, grasps, changed, says):
    """An edited config.json blamed the shards; a foreign shard was read; one shard cannot tell: both are named."""
    d, k = tmp_path / 'd', grasps // 3 - 1
    collect_tiny(d, grasps=grasps)
    if changed == 'config':
        cfg = json.loads((d / 'config.json').read_text())
        (d / 'config.json').write_text(json.dumps({**cfg, 'seed': 5}))
    else:             # a shard of another split and image size, or (one shard) of seed 5
        other = str(w / 'val_unseen64') if k else collect_tiny(tmp_path / 'other', seed=5, grasps=3)
        shutil.copyfile(dataset.shard_path(other, k), dataset.shard_path(str(d), k))
    for seed, want in says.items():
        with pytest.raises(util.InputError) as e:
            dataset.GraspDataset(str(d)) if seed is None else collect_tiny(d, seed=seed, grasps=grasps)
        assert all(part.format(d=d) in str(e.value) for part in want.split(' ... ')), str(e.value)
        assert 'Delete it' not in str(e.value) or (grasps, changed) == (6, 'shard')
    assert len(shards(d)) == grasps // 3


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


def test_readers_check_the_run_and_the_sets_they_were_handed(w, tmp_path, monkeypatch):
    """A moved training set was refused; table1.py took an unfinished, moved-on, replaced or copied run's score."""
    runs, moved = tmp_path / 'runs', tmp_path / 'moved'
    run = runs / 'r'
    shutil.copytree(w / 'run', run)
    shutil.copytree(w / 'train', moved)
    edit_ckpt(run, lambda c: c['config'].update(data=str(tmp_path / 'gone'), steps=8))    # moved away; unfinished
    evaluate = lambda: offline_eval.main(argv('offline_eval.py', f'--no-floors --train {moved}', w, run))
    table = lambda: fails('table1.py', ['--runs', runs, '--out', tmp_path / 't'], monkeypatch)
    evaluate()
    assert json.loads((run / 'offline_eval.json').read_text())['data']['train'] == str(moved)
    assert f'{run}/offline_eval.json: scored at step 4 of a 8-step run' in table()
    edit_ckpt(run, lambda c: c['config'].update(steps=4))
    evaluate()
    table1.main(['--runs', str(runs), '--out', str(tmp_path / 't')])              # finished: taken
    edit_ckpt(run, lambda c: c.update(step=8))
    assert f'{run}/offline_eval.json: scored at step 4, but {run}/ckpt.pt is at step 8' in table()
    edit_ckpt(run, lambda c: c.update(step=4) or next(v for v in c['model'].values() if v.is_floating_point()).add_(1))
    line = table()
    assert f'scored another checkpoint than {run}/ckpt.pt' in line and f'Rerun offline_eval.py --run {run}' in line
    evaluate()
    shutil.copytree(run, runs / 'r_copy')
    line = table()
    assert f'{run} and {run}_copy: both hold an evaluation of the run of 10 textures' in line and 'twice' in line


def test_kitting_conditions_of_two_runs_have_two_names(w, tmp_path):
    """--run A/ckpt.pt B/ckpt.pt named both conditions '-ckpt.pt'; one overwrote the other."""
    for name in ('A', 'B', 'x/r', 'y/r'):
        shutil.copytree(w / 'run', tmp_path / name)
    assert list(KD.load_runs([str(tmp_path / 'A' / 'ckpt.pt'), str(tmp_path / 'B' / 'ckpt.pt')])[0]) == ['-A', '-B']
    assert list(KD.load_runs([str(tmp_path / 'x' / 'r'), str(tmp_path / 'y' / 'r' / 'ckpt.pt')])[0]) == ['-x-r', '-y-r']
    with pytest.raises(util.InputError, match="would both be named '.*-A'"):
        KD.load_runs([str(tmp_path / 'A'), str(tmp_path / 'A' / 'ckpt.pt')])
