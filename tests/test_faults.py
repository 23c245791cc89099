"""Faults and hostile input: a dead or unstartable collection worker, a second writer, a torn
metrics line, a foreign shard, non-finite weights, a texture PyBullet refuses, a signal to reproduce.py,
and every bounded flag. A hang counts as a failure: each process that could hang runs under a
timeout and must end, non-zero and with one line, within 60 s of its fault."""
import contextlib
import glob
import importlib
import json
import os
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
import model as M
import sim
import textures
import train
import util

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ['--textures', '10', '--image-size', '32', '--wrist-size', '16', '--shard-size', '3', '--quiet']
HANG_S = 60          # a fault must end its process within this many seconds


def collect_tiny(out, split='train', seed=0, grasps=6, extra=()):
    """A dataset of `grasps` samples at 32 x 24 px (wrist 16 px), 3 per shard, collected in this process."""
    collect.main(['--out', str(out), '--split', split, '--seed', str(seed), '--grasps', str(grasps),
                  '--workers', '1'] + TINY + list(extra))
    return str(out)


@pytest.fixture(scope='module')
def data(tmp_path_factory):
    """Tiny datasets: train (seed 0), val_unseen (seed 5) and train at 64 px (seed 0)."""
    d = tmp_path_factory.mktemp('faults')
    return {'train': collect_tiny(d / 'train'), 'val_unseen': collect_tiny(d / 'val_unseen', 'val_unseen', 5),
            'train64': collect_tiny(d / 'train64', extra=['--image-size', '64'])}


def tiny_cfg(sets, out, **kw):
    """A 4-step run of the tiny model on the tiny train set of `sets`, a checkpoint every 2 steps."""
    base = dict(data=sets['train'], out=str(out), preset='smoke', quiet=True, steps=4, batch_size=2, log_every=1,
                ckpt_every=2, K=8, precision='fp32', threads=1)
    return train.TrainConfig(**{**base, **kw})


def start(cmd, env=None):
    """Popen `cmd` in the repository, in a process group of its own, its stderr piped."""
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True, start_new_session=True)


def kill_group(proc):
    """SIGKILL whatever is left of the process group of `proc`."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def finish(proc):
    """The stderr of `proc` once it ended, at most HANG_S seconds from now (a hang raises TimeoutExpired
    and fails the test); then what is left of its process group is killed."""
    try:
        return proc.communicate(timeout=HANG_S)[1]
    finally:
        kill_group(proc)


@contextlib.contextmanager
def within(seconds=HANG_S):
    """Fail with a TimeoutError when the block runs longer than `seconds`: a hang in this process too."""
    def expire(signum, frame):
        raise TimeoutError(f'still running after {seconds} s: a hang')
    old = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def one_line(text):
    """The single non-empty line of `text` (a stderr or a message), checked to be alone and without a
    traceback."""
    lines = [line for line in text.splitlines() if line.strip()]
    assert 'Traceback' not in text and len(lines) == 1, text
    return lines[0]


def shards(folder):
    return sorted(f for f in os.listdir(folder) if f.startswith('shard_')) if os.path.isdir(folder) else []


def children(pid):
    """Process ids of the children of `pid` (every thread's)."""
    out = []
    for f in glob.glob(f'/proc/{pid}/task/*/children'):
        try:
            with open(f) as fh:
                out += [int(c) for c in fh.read().split()]
        except OSError:             # the thread ended between the listing and the read
            pass
    return out


def alive(pid):
    """True while `pid` runs (a zombie counts as ended)."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except FileNotFoundError:
        return False


# ----------------------------------------------------------------------------- 1, 2: collection workers

def test_a_dead_worker_stops_collect_within_60_s_and_keeps_its_shards(tmp_path):
    """Defect 1: a worker killed mid-run (OOM, kill -9) used to leave the parent waiting forever."""
    out = tmp_path / 'd'
    proc = start([sys.executable, 'collect.py', '--out', str(out), '--split', 'train', '--grasps', '600', '--workers',
                  '2', '--textures', '10', '--image-size', '32', '--wrist-size', '16', '--shard-size', '10', '--quiet'])
    deadline = time.time() + 600                          # a loaded machine starts slowly; the 60 s start at the kill
    while proc.poll() is None and time.time() < deadline and not (len(children(proc.pid)) >= 2 and shards(out)):
        time.sleep(0.05)
    before = set(shards(out))
    os.kill(children(proc.pid)[0], signal.SIGKILL)
    line = one_line(finish(proc))
    assert proc.returncode == 1, line
    assert 'collect.py: a collection worker died (killed by SIGKILL' in line and 'shard(s) in flight: ' in line
    assert 'rerun the same command: it resumes' in line
    assert before <= set(shards(out)) and len(shards(out)) < 60           # finished shards stay


@pytest.mark.parametrize('fault', ['tmp_is_a_file', 'corrupt_texture_file', 'worker_cannot_start'])
def test_an_unstartable_worker_stops_collect_within_60_s_naming_the_cause(tmp_path, fault):
    """Defect 2: a worker that failed in its initializer used to be respawned forever."""
    cmd = [sys.executable, 'collect.py', '--out', str(tmp_path / 'd'), '--split', 'train', '--grasps', '6',
           '--workers', '2'] + TINY
    env = dict(os.environ)
    if fault == 'tmp_is_a_file':                        # unwritable even for root, unlike a chmod 555 folder
        (tmp_path / 'a_file').write_text('in the way')   # set in tempfile: TMPDIR would fall back to /tmp
        code = (f'import runpy, sys, tempfile\ntempfile.tempdir = {str(tmp_path / "a_file")!r}\n'
                'sys.argv = sys.argv[1:]\nrunpy.run_path("collect.py", run_name="__main__")')
        cmd = [sys.executable, '-c', code] + cmd[1:]
        want = f'cannot write a texture file for PyBullet ({tmp_path}/a_file/cell_textures_'
    elif fault == 'corrupt_texture_file':
        rng = np.random.default_rng(0)
        for cls in textures.TRAIN_CLASSES:               # 2 training + the val seen images of a class
            folder = tmp_path / 'dtd' / 'images' / cls
            folder.mkdir(parents=True)
            for k in range(2 + textures.N_VAL_PER_CLASS):
                Image.fromarray(rng.integers(0, 255, (20, 20, 3), dtype=np.uint8)).save(folder / f'{k:02d}.jpg')
        (tmp_path / 'dtd' / 'images' / 'banded' / '00.jpg').write_bytes(b'not a jpeg')
        cmd += ['--texture-dir', str(tmp_path / 'dtd')]
        want = f'{tmp_path}/dtd/images/banded/00.jpg: not a readable image'
    else:                                                 # any other failure of a worker's set-up
        code = ('import runpy, sys, sim\n'
                'def no_cell(*a, **k):\n    raise RuntimeError("no OpenGL context")\n'
                'sim.Cell = no_cell\nsys.argv = sys.argv[1:]\nrunpy.run_path("collect.py", run_name="__main__")')
        cmd = [sys.executable, '-c', code] + cmd[1:]
        want = 'a collection worker died (RuntimeError: no OpenGL context); shard(s) in flight'
    proc = start(cmd, env)
    line = one_line(finish(proc))
    assert proc.returncode == 1 and want in line, line
    if fault != 'worker_cannot_start':                   # found before a config.json could block a corrected rerun
        assert not (tmp_path / 'd' / 'config.json').exists()


# ----------------------------------------------------------------------------- 4, SIGTERM: reproduce's jobs

def test_reproduce_refuses_a_job_count_below_1_instead_of_looping():
    """Defect 4: --jobs -1 started no job and looped forever."""
    proc = start([sys.executable, 'reproduce.py', '--jobs', '-1', '--preset', 'smoke', '--root', os.devnull])
    line = one_line(finish(proc))
    assert proc.returncode == 1 and line == "reproduce.py: argument --jobs: must be an integer >= 1, got '-1'"
    proc = start([sys.executable, '-c', 'import reproduce; reproduce.run_jobs([("a", ["true"], "a.log")], 0, "train")'])
    assert 'ValueError: run_jobs: parallel must be >= 1, got 0' in finish(proc)      # the scheduler itself


def test_sigterm_to_reproduce_ends_its_jobs(tmp_path):
    """A SIGTERM to reproduce.py used to leave its train.py children running, and (second round, fault 2)
    what the jobs started themselves: each job's process group is ended."""
    job = ('import os, subprocess, sys, time; c = subprocess.Popen([sys.executable, "-c", "import time; '
           'time.sleep(300)"]); open(sys.argv[1], "w").write(f"{os.getpid()} {c.pid}"); time.sleep(300)')
    jobs = [(f'j{i}', [sys.executable, '-c', job, str(tmp_path / f'pid{i}')], str(tmp_path / f'j{i}.log'))
            for i in range(2)]
    code = (f'import sys, reproduce, util; sys.argv = ["reproduce.py"]; '
            f'util.run_main(lambda: reproduce.run_jobs({jobs!r}, 2, "train"))')
    proc = start([sys.executable, '-c', code])
    pid_files = [tmp_path / f'pid{i}' for i in range(2)]
    deadline = time.time() + 600
    while proc.poll() is None and time.time() < deadline and not all(f.exists() and f.read_text() for f in pid_files):
        time.sleep(0.05)
    pids = [int(p) for f in pid_files for p in f.read_text().split()]     # the jobs and their children
    proc.send_signal(signal.SIGTERM)
    try:
        err = proc.communicate(timeout=HANG_S)[1]
        left = [pid for pid in pids if alive(pid)]
    finally:
        kill_group(proc)
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    line = one_line(err)
    assert proc.returncode == 143 and line == 'reproduce.py: stopped by SIGTERM; rerun the same command to resume.', line
    assert not left


# ----------------------------------------------------------------------------- 5: non-finite weights

@pytest.mark.parametrize('poison_step, kept', [(4, 2), (1, None)])
def test_non_finite_weights_are_never_saved(data, tmp_path, monkeypatch, poison_step, kept):
    """Defect 5: weights gone to NaN (e.g. --lr inf) were saved as a finished run; only the loss was checked."""
    real, calls = torch.optim.Adam.step, [0]

    def poisoned(self, *a, **kw):              # the update of step `poison_step` writes a NaN into a weight
        out = real(self, *a, **kw)
        calls[0] += 1
        if calls[0] == poison_step:
            with torch.no_grad():
                self.param_groups[0]['params'][0].fill_(float('nan'))
        return out
    monkeypatch.setattr(torch.optim.Adam, 'step', poisoned)
    with pytest.raises(SystemExit) as e:
        train.train(tiny_cfg(data, tmp_path / 'r', steps=poison_step))
    assert f'non-finite weights after step {poison_step}' in str(e.value)
    ckpt = tmp_path / 'r' / 'ckpt.pt'
    if kept is None:
        assert 'No checkpoint was written' in str(e.value) and not ckpt.exists()
    else:
        assert f'The last good checkpoint ({ckpt}, step {kept}) is kept' in str(e.value)
        saved = torch.load(ckpt, weights_only=True)
        assert saved['step'] == kept and all(torch.isfinite(v).all() for v in saved['model'].values()
                                             if v.is_floating_point())


# ----------------------------------------------------------------------------- 6: foreign shards

@pytest.mark.parametrize('source, shows', [('val_unseen', "split 'val_unseen' where this dataset has 'train'"),
                                           ('train64', 'image_size 64 where this dataset has 32')])
def test_a_shard_of_another_dataset_is_refused_by_name(data, tmp_path, source, shows):
    """Defect 6: a shard copied in from another split or image size was read as if it belonged."""
    d = tmp_path / 'train'
    shutil.copytree(data['train'], d)
    shutil.copyfile(dataset.shard_path(data[source], 1), dataset.shard_path(str(d), 1))
    with pytest.raises(dataset.DatasetError, match='shard_00001.npz: a shard of another dataset') as e:
        dataset.GraspDataset(str(d))
    assert shows in str(e.value) and 'config' in str(e.value)
    with pytest.raises(dataset.DatasetError, match='shard_00001.npz: a shard of another dataset'):
        collect_tiny(d)                                    # collect no longer calls it complete


# ----------------------------------------------------------------------------- 7: texture files

def test_a_texture_pybullet_does_not_load_is_named(monkeypatch):
    """Defect 7: a texture PyBullet did not load gave untextured boxes; now it is a line naming the file."""
    path = sim.texture_file(np.zeros((4, 4, 3), np.uint8))
    monkeypatch.setattr(sim.p, 'loadTexture', lambda path: -1)
    with pytest.raises(util.InputError, match=f'{path}: PyBullet could not load this texture'):
        sim.load_texture_file(path)


# ----------------------------------------------------------------------------- 8, paths: resume

def killed_run(data, out, at_step=3):
    """A 4-step run killed during step `at_step` (after its checkpoint at 2)."""
    real, calls = M.pick_place_loss, [0]

    def dying(*a, **kw):
        calls[0] += 1
        if calls[0] == at_step:
            raise KeyboardInterrupt
        return real(*a, **kw)
    M.pick_place_loss = dying
    try:
        with pytest.raises(KeyboardInterrupt):
            train.train(tiny_cfg(data, out))
    finally:
        M.pick_place_loss = real


def test_resume_refuses_other_steps(data, tmp_path):
    """Defect 8: --resume --steps N on a finished run trained on and reset its learning rate."""
    train.train(tiny_cfg(data, tmp_path / 'r'))
    before = (tmp_path / 'r' / 'ckpt.pt').read_bytes()
    with pytest.raises(SystemExit, match="steps: saved 4 != given 8. A run's --steps sets its learning-rate schedule"):
        train.train(tiny_cfg(data, tmp_path / 'r', steps=8, resume=True))
    assert (tmp_path / 'r' / 'ckpt.pt').read_bytes() == before


def test_resume_compares_paths_not_strings(data, tmp_path):
    """--resume refused X/ for a run made with X."""
    killed_run(data, tmp_path / 'r')
    train.train(tiny_cfg(data, str(tmp_path / 'r') + '/', data=data['train'] + '/', resume=True))
    assert torch.load(tmp_path / 'r' / 'ckpt.pt', weights_only=True)['step'] == 4


# ----------------------------------------------------------------------------- 9: sizes larger than the data

def test_sweep_refuses_sizes_larger_than_its_data(data, tmp_path):
    """Defect 9: sweep.py --sizes 999999 trained on all the data and labelled the curve 999999."""
    import sweep
    for name in ('train50', 'val_train50', 'val_unseen'):
        shutil.copytree(data['train'], tmp_path / 'data' / name)
    with pytest.raises(util.InputError, match=f'--sizes 999999: {tmp_path}/data/train50 holds only 6 samples'):
        sweep.main(['--data', str(tmp_path / 'data'), '--out', str(tmp_path / 'sweep'), '--sizes', '6', '999999'])
    assert not (tmp_path / 'sweep').exists()


# ----------------------------------------------------------------------------- 10: a second writer

def test_a_second_writer_is_refused_naming_the_holder(data, tmp_path):
    """Defect 10: two train.py (or collect.py) on one folder both ran; the second collect deleted the
    first one's shard in flight."""
    run, ds = tmp_path / 'run', tmp_path / 'ds'
    ds.mkdir()
    (ds / '.shard_00000.npz.abc.npz').write_bytes(b'in flight')          # the holder's temp file
    for folder, start in ((run, lambda: train.train(tiny_cfg(data, run))), (ds, lambda: collect_tiny(ds))):
        with util.hold_lock(str(folder), 'test_faults'):
            with pytest.raises(util.InputError, match=f'{folder}: in use by test_faults \\(pid {os.getpid()}\\)'):
                start()
    assert (ds / '.shard_00000.npz.abc.npz').exists() and not (ds / 'config.json').exists()
    assert not (run / 'config.json').exists()
    train.train(tiny_cfg(data, run))                      # the lock goes with its holder
    assert (run / 'ckpt.pt').exists()


def test_a_read_only_out_is_named_as_a_folder(tmp_path):
    """A read-only --out was reported by the name of a temp file inside it."""
    ro = tmp_path / 'ro'
    ro.mkdir()
    ro.chmod(0o555)
    cmd = [sys.executable, 'collect.py', '--out', str(ro), '--split', 'train', '--grasps', '3', '--workers', '1'] + TINY
    if os.geteuid() == 0:                                 # root ignores the mode unless it drops these capabilities
        if not shutil.which('setpriv'):
            pytest.skip('running as root without setpriv: file modes are not enforced')
        cmd = ['setpriv', '--bounding-set=-dac_override,-dac_read_search,-fowner'] + cmd
    proc = start(cmd)
    line = one_line(finish(proc))
    assert proc.returncode == 1
    assert line == f'collect.py: {ro}: cannot write into this folder (permission denied). Check its permissions, ' \
                   f'or pass another folder.'


# ----------------------------------------------------------------------------- 11: a torn record

def test_a_torn_metrics_line_is_dropped_on_resume(data, tmp_path, capsys):
    """Defect 11: a run killed while writing metrics.jsonl could not be resumed (JSONDecodeError)."""
    run = tmp_path / 'r'
    killed_run(data, run)
    with open(run / 'metrics.jsonl', 'a') as f:
        f.write('{"step": 3, "loss": 1.2')                 # cut short
    train.train(tiny_cfg(data, run, resume=True))
    assert f'{run}/metrics.jsonl: its last line is cut short' in capsys.readouterr().err
    rows = [json.loads(line) for line in open(run / 'metrics.jsonl')]
    assert [r['step'] for r in rows] == [1, 2, 3, 4]


# ----------------------------------------------------------------------------- flags

FLAGS = [   # (script, flags, what the one line must say)
    ('train.py', ['--batch-size', '0'], "argument --batch-size: must be an integer >= 1, got '0'"),
    ('train.py', ['--batch-size', '-4'], "argument --batch-size: must be an integer >= 1, got '-4'"),
    ('train.py', ['--batch-size', '4', '--max-samples', '3'], '--max-samples 3 is fewer than one batch of 4'),
    ('train.py', ['--max-samples', '-1'], "argument --max-samples: must be an integer >= 0, got '-1'"),
    ('train.py', ['--max-samples', '999999'], '--max-samples 999999: {train} holds only 6 samples'),
    ('train.py', ['--log-every', '0'], "argument --log-every: must be an integer >= 1, got '0'"),
    ('train.py', ['--ckpt-every', '0'], "argument --ckpt-every: must be an integer >= 1, got '0'"),
    ('train.py', ['--threads', '-2'], f"argument --threads: must be an integer >= 0 and <= {os.cpu_count()}, got '-2'"),
    ('train.py', ['--lr', 'nan'], "argument --lr: must be a finite number > 0 and <= 1, got 'nan'"),
    ('train.py', ['--lr', 'inf'], "argument --lr: must be a finite number > 0 and <= 1, got 'inf'"),
    ('train.py', ['--lr', '1e38'], "argument --lr: must be a finite number > 0 and <= 1, got '1e38'"),   # Adam overflowed
    ('train.py', ['--threads', '100000'], f"argument --threads: must be an integer >= 0 and <= {os.cpu_count()}"),
    ('kitting_demo.py', ['--seed', str(10**23)], "argument --seed: must be an integer >= 0 and <= 1000000000"),
    ('kitting_demo.py', ['--threads', '1000'], f"argument --threads: must be an integer >= 0 and <= {os.cpu_count()}"),
    ('train.py', ['--K', '-5'], "argument --K: must be an integer >= 1, got '-5'"),
    ('train.py', ['--K', '0', '--negatives', 'gamma'], "argument --K: must be an integer >= 1, got '0'"),
    ('train.py', ['--K', '1e8'], "argument --K: must be an integer >= 1, got '1e8'"),
    ('train.py', ['--K', '100000000'], '--K 100000000: more Gamma negatives than the 48 cells'),
    ('train.py', ['--D', '0'], "argument --D: must be an integer >= 1 and <= 4096, got '0'"),
    ('offline_eval.py', ['--max-samples', '0'], "argument --max-samples: must be an integer >= 1, got '0'"),
    ('offline_eval.py', ['--batch-size', '0'], "argument --batch-size: must be an integer >= 1, got '0'"),
    ('offline_eval.py', ['--figure-samples', '0'], "argument --figure-samples: must be an integer >= 1, got '0'"),
    ('collect.py', ['--workers', '0'], "argument --workers: must be an integer >= 1, got '0'"),
    ('collect.py', ['--shard-size', '0'], "argument --shard-size: must be an integer >= 1 and <= 1000, got '0'"),
    ('collect.py', ['--seed', '-1'], "argument --seed: must be an integer >= 0 and <= 999999, got '-1'"),
    ('collect.py', ['--image-size', '-64'], "argument --image-size: must be an integer >= 8 and <= 4096, got '-64'"),
    ('collect.py', ['--grasps', '0'], "argument --grasps: must be an integer >= 1, got '0'"),
    ('textures.py', ['--size', '0'], "argument --size: must be an integer >= 8 and <= 2048, got '0'"),
    ('sim.py', ['--image-size', '0'], "argument --image-size: must be an integer >= 8 and <= 4096, got '0'"),
    ('table1.py', ['--seeds', '0'], "argument --seeds: must be an integer >= 1, got '0'"),
    ('sweep.py', ['--sizes', '0'], "argument --sizes: must be an integer >= 1, got '0'"),
]


@pytest.mark.parametrize('script, flags, want', FLAGS, ids=[f'{s[:-3]}{" ".join(f)}' for s, f, _ in FLAGS])
def test_a_bad_flag_ends_in_one_line_naming_it(data, tmp_path, monkeypatch, script, flags, want):
    """Each flag as `python SCRIPT ... FLAGS` would run it (here in-process, through util.run_main): exit
    status 1 (SystemExit with a message), one line starting with the script's name, nothing written."""
    out = tmp_path / 'out'
    base = {'train.py': ['--data', data['train'], '--out', str(out), '--preset', 'smoke', '--batch-size', '2', '--quiet',
                         '--threads', '1'],
            'offline_eval.py': ['--run', str(out)], 'collect.py': ['--out', str(out), '--split', 'train'] + TINY,
            'textures.py': ['--sheet', str(out / 'sheet.png')], 'sim.py': ['--out', str(out / 'cell.png')],
            'table1.py': ['--runs', str(out), '--out', str(out)], 'sweep.py': ['--data', str(out), '--out', str(out)],
            'kitting_demo.py': ['--out', str(out)]}
    monkeypatch.setattr(sys, 'argv', [script] + base[script] + flags)
    with pytest.raises(SystemExit) as e, within():
        util.run_main(importlib.import_module(script[:-3]).main)
    assert isinstance(e.value.code, str), f'exit status {e.value.code!r}, not 1 with a message'
    line = one_line(e.value.code)
    assert line.startswith(f'{script}: ') and want.format(train=data['train']) in line, line
    assert not out.exists() or os.listdir(out) == [util.LOCK_NAME]          # nothing written but the lock
