"""Faults, second round (the 17 of the issue "every process ends with its children, every folder has one
writer, no silent wrong table"): a signal ends a script with its children and one line; a reproduce.py
root has one writer; readers check what they were handed; outputs are named uniquely; a full disk, an
overflowing flag or a broken file ends in one line. Every process that could hang runs under a timeout.
Round three (test_r3_*), found by trying the scripts as a hostile new user: a table of replaced checkpoints
or copied runs, repeated texture classes, flags a later stage refuses, advice the command cannot take, a
shard that cannot tell its cause, a temp file named instead of the user's path, a silent texture pool."""
import contextlib
import errno
import importlib
import json
import os
import runpy
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

import collect
import dataset
import kitting_demo as KD
import offline_eval
import reproduce
import sweep
import table1
import textures
import train
import util
from test_faults import HANG_S, TINY, alive, children, collect_tiny, finish, kill_group, killed_run, one_line, \
    shards, start, tiny_cfg, within

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope='module')
def data(tmp_path_factory):
    """Tiny datasets (6 samples at 32 x 24 px): train and val_train of 10 textures, val_train of 50, val_seen,
    val_unseen; and a 4-step run of the tiny model on train."""
    d = tmp_path_factory.mktemp('faults2')
    sets = {'train': collect_tiny(d / 'train'), 'val_train': collect_tiny(d / 'val_train', 'val_train', 1),
            'val_train50': collect_tiny(d / 'val_train50', 'val_train', 3, extra=['--textures', '50']),
            'val_seen': collect_tiny(d / 'val_seen', 'val_seen', 4),
            'val_unseen': collect_tiny(d / 'val_unseen', 'val_unseen', 5)}
    train.train(tiny_cfg(sets, d / 'run'))
    return {**sets, 'run': str(d / 'run'), 'root': d}


def group(pgid):
    """Live processes of the process group `pgid` (zombies count as ended)."""
    out = []
    for stat in os.listdir('/proc'):
        if stat.isdigit():
            with contextlib.suppress(OSError, IndexError):
                fields = open(f'/proc/{stat}/stat').read().rsplit(')', 1)[1].split()
                if int(fields[2]) == pgid and fields[0] != 'Z':
                    out.append(int(stat))
    return out


def wait_for(cond, timeout=600):
    """Poll `cond` until true (a loaded machine starts processes slowly); False on timeout."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False


def stop(proc, sig):
    """Send `sig` to `proc`; -> (its stderr, its process group's processes still alive once it ended)."""
    proc.send_signal(sig)
    try:
        err = proc.communicate(timeout=HANG_S)[1]
        wait_for(lambda: not group(proc.pid), timeout=10)      # the children's own exits (slow on a loaded host)
        return err, group(proc.pid)
    finally:
        kill_group(proc)


def stopped_line(script, sig):
    return f'{script}: stopped by {signal.Signals(sig).name}; rerun the same command to resume.'


# ----------------------------------------------------------------------------- 1, 2, 4: signals

@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGKILL])
def test_1_sigterm_to_collect_ends_its_workers_and_frees_the_folder(tmp_path, sig):
    """Fault 1: the workers went on writing shards, then idled holding the inherited .lock. A parent killed
    with SIGKILL takes its workers along too (util.as_pool_worker), with no line."""
    out = tmp_path / 'd'
    proc = start([sys.executable, 'collect.py', '--out', str(out), '--split', 'train', '--grasps', '600', '--workers',
                  '2', '--textures', '10', '--image-size', '32', '--wrist-size', '16', '--shard-size', '10', '--quiet'])
    assert wait_for(lambda: proc.poll() is not None or (len(children(proc.pid)) >= 2 and shards(out)))
    workers = children(proc.pid)
    err, left = stop(proc, sig)
    if sig == signal.SIGTERM:
        assert proc.returncode == 143 and one_line(err) == stopped_line('collect.py', signal.SIGTERM)
    assert not left and not [w for w in workers if alive(w)]
    with util.hold_lock(str(out), 'test'):        # a rerun is not refused
        pass
    n = len(shards(out))
    time.sleep(1)
    assert len(shards(out)) == n                  # nothing writes there any more


def test_2_sigterm_to_kitting_demo_ends_its_pool_and_resource_tracker(tmp_path):
    """Fault 2: the spawn workers and the resource tracker lived on for minutes. (Through reproduce.py:
    test_faults.py::test_sigterm_to_reproduce_ends_its_jobs ends each job's process group.)"""
    proc = start([sys.executable, 'kitting_demo.py', '--out', str(tmp_path / 'k'), '--workers', '2', '--methods',
                  'random', 'oracle', '--episodes', '50', '--image-size', '64', '--wrist-size', '16',
                  '--texture-size', '8', '--quiet'])
    assert wait_for(lambda: proc.poll() is not None or len(group(proc.pid)) >= 4)     # 2 workers + the tracker
    time.sleep(2)
    err, left = stop(proc, signal.SIGTERM)
    assert proc.returncode == 143 and one_line(err) == stopped_line('kitting_demo.py', signal.SIGTERM)
    assert not left


@pytest.mark.parametrize('script', ['collect.py', 'train.py'])
def test_4_ctrl_c_is_one_line_not_a_traceback(data, tmp_path, script):
    """Fault 4: Ctrl-C printed a 20-line KeyboardInterrupt traceback (the run resumes fine)."""
    out = tmp_path / 'o'
    if script == 'collect.py':
        cmd = ['--out', str(out), '--split', 'train', '--grasps', '600', '--workers', '1'] + TINY
        ready = lambda: shards(out)
    else:
        cmd = ['--data', data['train'], '--out', str(out), '--preset', 'smoke', '--steps', '100000', '--batch-size',
               '2', '--K', '8', '--precision', 'fp32', '--threads', '1', '--quiet', '--ckpt-every', '1']
        ready = lambda: (out / 'ckpt.pt').exists()
    proc = start([sys.executable, script] + cmd)
    assert wait_for(lambda: proc.poll() is not None or ready())
    err, left = stop(proc, signal.SIGINT)
    assert proc.returncode == 130 and one_line(err) == stopped_line(script, signal.SIGINT)
    assert not left


# ----------------------------------------------------------------------------- 3: one reproduce.py per root

def test_3_a_second_reproduce_on_one_root_is_refused(tmp_path):
    """Fault 3: a second reproduce.py on the same --root ran, its jobs colliding with the first's."""
    root = tmp_path / 'root'
    with util.hold_lock(str(root), 'reproduce.py'), within():
        with pytest.raises(util.InputError, match=f'{root}: in use by reproduce.py \\(pid {os.getpid()}\\)'):
            reproduce.main(['--preset', 'smoke', '--root', str(root), '--gpus'])
    assert os.listdir(root) == [util.LOCK_NAME]


# ----------------------------------------------------------------------------- 5-11: silent wrong results

def test_5_offline_eval_checks_the_texture_count_and_takes_the_given_training_set(data, tmp_path):
    """Fault 5: a Val Train set of another texture count was scored; a moved training set was refused even
    with every column given."""
    cols = {s: data[s] for s in ('train', 'val_train', 'val_seen', 'val_unseen')}
    with pytest.raises(util.InputError, match=f'{data["val_train50"]}: a Val Train set of 50 textures, but the '
                                              f'run trained on 10'):
        offline_eval.evaluate_run(data['run'], overrides={**cols, 'val_train': data['val_train50']}, figures=False)
    run, moved = tmp_path / 'run', tmp_path / 'moved_train'
    shutil.copytree(data['run'], run)
    shutil.copytree(data['train'], moved)
    ckpt = torch.load(run / 'ckpt.pt', weights_only=True)     # the run as if its training set had moved away
    ckpt['config']['data'] = str(tmp_path / 'gone')
    torch.save(ckpt, run / 'ckpt.pt')
    out = offline_eval.evaluate_run(str(run), overrides={**cols, 'train': str(moved)}, figures=False)
    assert out['data']['train'] == str(moved) and out['run']['textures'] == 10


def fake_eval(folder, step, steps, ckpt_step=None, seed=0):
    """An offline_eval.json of seed `seed` of a 10-texture full-method run at `step` of `steps`; with
    ckpt_step, a ckpt.pt at that step beside it, the one the evaluation records having scored."""
    folder.mkdir(parents=True, exist_ok=True)
    if ckpt_step is not None:
        torch.save({'step': ckpt_step}, folder / 'ckpt.pt')
    digest = None if ckpt_step is None else train.checkpoint_digest(folder / 'ckpt.pt')
    e = {'run': {'textures': 10, 'negatives': 'both', 'grasp_place': True, 'seed': seed, 'step': step,
                 'steps': steps, 'checkpoint_sha256': digest},
         'splits': {s: {'mean': 0.5, 'chance': {'mean': 0.1}} for s in table1.SPLITS}}
    util.write_json(str(folder / 'offline_eval.json'), e)


def test_6_table1_refuses_an_evaluation_of_an_unfinished_or_moved_on_run(tmp_path):
    """Fault 6: an evaluation at step 100 of a 400-step run was averaged with a finished one, without a word."""
    runs = tmp_path / 'runs'
    fake_eval(runs / 's0', 400, 400, ckpt_step=400)
    fake_eval(runs / 's1', 100, 400, seed=1)
    with pytest.raises(util.InputError, match=f'{runs}/s1/offline_eval.json: scored at step 100 of a 400-step run'):
        table1.build(str(runs), str(tmp_path / 'out'))
    fake_eval(runs / 's1', 400, 400, ckpt_step=800, seed=1)
    with pytest.raises(util.InputError, match=f'offline_eval.json: scored at step 400, but {runs}/s1/ckpt.pt is at '
                                              f'step 800'):
        table1.build(str(runs), str(tmp_path / 'out'))
    fake_eval(runs / 's1', 800, 800, ckpt_step=800, seed=1)
    rows, _ = table1.build(str(runs), str(tmp_path / 'out'))
    assert next(r for r in rows if r['textures'] == 10 and r['variant'] == 'full_gamma_gp')['n'] == 2


def test_7_kitting_conditions_of_two_runs_have_two_names(data, tmp_path):
    """Fault 7: --run A/ckpt.pt B/ckpt.pt named both conditions '-ckpt.pt'; one overwrote the other."""
    for name in ('A', 'B', 'x/r', 'y/r'):
        shutil.copytree(data['run'], tmp_path / name)
    nets, _, _ = KD.load_runs([str(tmp_path / 'A' / 'ckpt.pt'), str(tmp_path / 'B' / 'ckpt.pt')])
    assert list(nets) == ['-A', '-B']
    nets, _, _ = KD.load_runs([str(tmp_path / 'x' / 'r'), str(tmp_path / 'y' / 'r' / 'ckpt.pt')])
    assert list(nets) == ['-x-r', '-y-r']
    with pytest.raises(util.InputError, match="would both be named '.*-A'"):
        KD.load_runs([str(tmp_path / 'A'), str(tmp_path / 'A' / 'ckpt.pt')])


def test_8_val_sets_of_one_folder_name_are_kept_apart(data, tmp_path):
    """Fault 8: train.py --val A/val_unseen B/val_unseen keyed both by the folder name: one result was lost."""
    for name in ('A', 'B'):
        shutil.copytree(data['val_unseen'], tmp_path / name / 'val_unseen')
    last = train.train(tiny_cfg(data, tmp_path / 'r', val=[str(tmp_path / n / 'val_unseen') for n in ('A', 'B')]))
    assert {'val/A-val_unseen/mean', 'val/B-val_unseen/mean'} <= set(last)
    with pytest.raises(util.InputError, match='would both be named'):
        train.train(tiny_cfg(data, tmp_path / 'r2', val=[data['val_unseen'], data['val_unseen'] + '/']))


def test_9_sweep_resumes_a_killed_run_retrains_other_settings_and_labels_from_config(data, tmp_path, capsys):
    """Fault 9: --train-args "--max-samples 40" --sizes 10 was labelled "10 grasps"; a rerun with other --steps
    reused the old runs; a sweep killed mid-run reran with rc 0 and plotted the partial curve."""
    d = tmp_path / 'data'
    for name, src in (('train50', 'train'), ('val_train50', 'val_train'), ('val_unseen', 'val_unseen')):
        shutil.copytree(data[src], d / name)
    tiny = '--preset smoke --batch-size 2 --K 8 --precision fp32 --ckpt-every 40'
    base = ['--data', str(d), '--out', str(tmp_path / 'sweep'), '--sizes', '6', '--jobs', '1']
    with pytest.raises(util.InputError, match="sweep.py sets --max-samples of every run itself"):
        sweep.main(base + ['--steps', '4', '--train-args', tiny + ' --max-samples 40'])
    run = tmp_path / 'sweep' / 'n6'
    cmd = [sys.executable, 'sweep.py'] + base + ['--steps', '120', '--val-every', '60', '--train-args', tiny]
    proc = start(cmd)
    assert wait_for(lambda: proc.poll() is not None or (run / 'ckpt.pt').exists())
    err, left = stop(proc, signal.SIGTERM)
    assert proc.returncode == 143 and err.strip().endswith(stopped_line('sweep.py', signal.SIGTERM)) and not left
    step = lambda: torch.load(run / 'ckpt.pt', weights_only=True)['step']
    assert step() < 120
    with util.hold_lock(str(run), 'test'):        # its train.py ended too
        pass
    with within(600):                             # the same command again
        sweep.main(cmd[2:])
    assert f'sweep: resuming {run}' in capsys.readouterr().out
    assert step() == 120
    sweep.main(base + ['--steps', '4', '--val-every', '2', '--train-args', tiny])
    assert step() == 4
    curves = json.loads((tmp_path / 'sweep' / 'learning_curve.json').read_text())['curves']
    assert list(curves) == ['6'] and [g for g, _ in curves['6']] == [4, 8]      # grasps seen: steps x batch 2


def test_11_conflicting_seeds_and_a_table_name_outside_out_are_refused(tmp_path):
    """Fault 11: --seeds 3 --full-seeds 1 silently ran 3 full seeds; table1.py --name ../../x wrote outside --out."""
    with pytest.raises(util.InputError, match='--full-seeds 1 is fewer than the 3 seeds of every row'):
        reproduce.planned_runs('smoke', 3, 1)
    assert len(reproduce.planned_runs('smoke', 3)) == len(reproduce.planned_runs('smoke', 3, 3))
    runs = tmp_path / 'a' / 'runs'
    fake_eval(runs / 's0', 4, 4)
    for name in ('../../x', '/tmp/x', '..'):
        with pytest.raises(util.InputError, match=f'--name {name}: a file stem, not a path'):
            table1.main(['--runs', str(runs), '--out', str(tmp_path / 'a' / 'out'), '--name', name])
    assert sorted(os.listdir(tmp_path)) == ['a'] and sorted(os.listdir(tmp_path / 'a')) == ['runs']


# ----------------------------------------------------------------------------- 12: advice that loses data

def test_12_an_edited_dataset_config_is_blamed_not_its_shards(data, tmp_path):
    """Fault 12: one edited key of config.json made every shard "a shard of another dataset ... Delete it"."""
    d = tmp_path / 'train'
    shutil.copytree(data['train'], d)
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
    shutil.copyfile(dataset.shard_path(data['val_unseen'], 1), dataset.shard_path(str(d), 1))   # a foreign shard
    (d / 'config.json').write_text(json.dumps(cfg))
    with pytest.raises(dataset.DatasetError, match='shard_00001.npz: a shard of another dataset'):
        dataset.GraspDataset(str(d))


# ----------------------------------------------------------------------------- 13-17: a line, not a crash

def main_of(script, argv, monkeypatch):
    """`python SCRIPT ARGV` in this process (through util.run_main, or the script's __main__ block), under a
    timeout: -> its SystemExit code."""
    monkeypatch.setattr(sys, 'argv', [script] + [str(a) for a in argv])
    with pytest.raises(SystemExit) as e, within():
        if script == 'bench.py':
            runpy.run_path(os.path.join(ROOT, script), run_name='__main__')
        else:
            util.run_main(importlib.import_module(script[:-3]).main)
    return e.value.code


def test_13_threads_are_bounded_by_the_cores(data, tmp_path, monkeypatch):
    """Fault 13: --threads 100000 segfaulted train.py and offline_eval.py; kitting_demo.py's too."""
    want = f"argument --threads: must be an integer >= 0 and <= {os.cpu_count()}, got '100000'"
    for script, args in (('train.py', ['--data', data['train'], '--out', tmp_path / 'r']),
                         ('offline_eval.py', ['--run', data['run']]),
                         ('kitting_demo.py', ['--out', tmp_path / 'k'])):
        assert one_line(main_of(script, args + ['--threads', '100000'], monkeypatch)) == f'{script}: {want}'
    assert not (tmp_path / 'r').exists() and not (tmp_path / 'k').exists()
    with pytest.raises(util.InputError, match="argument --threads: must be an integer >= 0 and <= "):
        train.TrainConfig(data=data['train'], out=str(tmp_path / 'r'), threads=100000).resolve()


def in_full_tmpfs(kb, cmd, keep):
    """Run `cmd` (its first word a script of the repository) with MNT in it replaced by a fresh tmpfs of `kb`
    KiB, in a user and mount namespace of its own; what it left there is copied to `keep`. -> the process."""
    if subprocess.run(['unshare', '-rm', 'true'], capture_output=True).returncode:
        pytest.skip('no user and mount namespaces here (unshare -rm) for a small tmpfs')
    mnt = os.path.join(keep, 'mnt')
    os.makedirs(mnt)
    script = (f'mount -t tmpfs -o size={kb}k none {mnt} || exit 99; "$@"; rc=$?; cp -r {mnt} {keep}/left; '
              f'exit $rc')
    return start(['unshare', '-rm', 'sh', '-c', script, 'sh', sys.executable] + [c.replace('MNT', mnt) for c in cmd])


@pytest.mark.parametrize('script', ['collect.py', 'train.py'])
def test_14_a_full_disk_is_one_line_naming_the_folder(data, tmp_path, script):
    """Fault 14: ENOSPC was a 58-line traceback in collect.py (an OSError without a file name) and a torch.save
    RuntimeError in train.py. Finished shards stay whole; no temp file is left."""
    if script == 'collect.py':
        cmd = ['collect.py', '--out', 'MNT/d', '--split', 'train', '--grasps', '30', '--workers', '1'] + TINY
        kb = 40
    else:
        cmd = ['train.py', '--data', data['train'], '--out', 'MNT/d', '--preset', 'smoke', '--steps', '4',
               '--batch-size', '2', '--K', '8', '--precision', 'fp32', '--threads', '1', '--quiet']
        kb = 64                                  # the config and metrics fit, the 230 KB checkpoint does not
    proc = in_full_tmpfs(kb, cmd, str(tmp_path))
    line = one_line(finish(proc))
    assert proc.returncode == 1, line
    assert line.startswith(f'{script}: {tmp_path}/mnt/d: no space left on its device (writing ')
    assert line.endswith('Free some space and rerun the same command: what is finished is kept.')
    left = tmp_path / 'left'
    assert not [f for f in os.listdir(left / 'd') if f.startswith('.') and f != util.LOCK_NAME]   # no temp files
    if script == 'collect.py':
        done = shards(left / 'd')
        assert 0 < len(done) < 10
        for k in range(len(done)):
            assert len(dataset.read_npz(dataset.shard_path(str(left / 'd'), k))['grasp_rgb']) == 3


def test_15_overflows_and_broken_files_are_one_line(data, tmp_path, capsys):
    """Fault 15: a JSON list as a dataset's config.json (collect.py, kitting_demo.py), non-UTF-8 bytes in a
    torn metrics.jsonl tail, a texture pool smaller than K + M: each a traceback. (--lr 1e38 and --seed 1e23:
    test_faults.py::test_a_bad_flag_ends_in_one_line_naming_it.)"""
    d = tmp_path / 'd'
    d.mkdir()
    (d / 'config.json').write_text('[1, 2]')
    with pytest.raises(util.InputError, match=f'{d}/config.json: not a collect.py config \\(a JSON list\\)'):
        collect_tiny(d)
    with pytest.raises(util.InputError, match=f'{d}/config.json: not a collect.py config \\(a JSON list\\), read for'):
        KD.run_texture_size({'config': {'data': str(d)}})
    run = tmp_path / 'r'
    killed_run(data, run)
    with open(run / 'metrics.jsonl', 'ab') as f:
        f.write(b'{"step": 3, "loss": "\xff\xfe')          # cut inside a multi-byte character
    train.train(tiny_cfg(data, run, resume=True))
    assert f'{run}/metrics.jsonl: its last line is cut short' in capsys.readouterr().err
    with pytest.raises(SystemExit) as e, within():
        KD.main(['--out', str(tmp_path / 'k'), '--splits', 'train', '--state-splits', 'train', '--textures', '5',
                 '--K', '5', '--M', '1', '--methods', 'random', '--episodes', '1'])
    assert one_line(str(e.value.code)) == ('kitting_demo.py: argument --goal-boxes/--distractors: the train texture '
                                           'pool holds 5 textures, fewer than the --goal-boxes 5 + --distractors 1 = 6 '
                                           'boxes of a scene. Pass a smaller --goal-boxes or --distractors, or a '
                                           'larger --textures.')


def test_16_too_many_shards_are_refused_before_their_list_is_built(monkeypatch):
    """Fault 16: --grasps 1000000000 --shard-size 1 built the whole shard list (198 MB at 2 x 10^7) first."""
    def no_list(*a):
        raise AssertionError('the shard list was built')
    monkeypatch.setattr(dataset, 'shard_sizes', no_list)
    args = collect.build_parser().parse_args(['--out', 'x', '--split', 'train', '--grasps', '1000000000',
                                              '--shard-size', '1', '--textures', '10'])
    with within(10), pytest.raises(util.InputError, match='--grasps 1000000000 with --shard-size 1 makes more than '
                                                          '100000 shards'):
        collect.resolve_config(args)


def test_17_bench_help_exits_0_and_an_unknown_model_fails_at_once(monkeypatch, capsys):
    """Fault 17: bench.py --help exited 1; bench.py train --models nosuch ran the matmul ceiling for minutes first."""
    assert main_of('bench.py', ['--help'], monkeypatch) == 0 and 'python bench.py train' in capsys.readouterr().out
    line = one_line(main_of('bench.py', ['train', '--models', 'nosuch'], monkeypatch))
    assert line.startswith("bench.py train: argument --models: invalid choice: 'nosuch'")


# ----------------------------------------------------------------- round three: a hostile new user

def test_r3_1_table1_refuses_a_replaced_checkpoint_and_a_copied_run(data, tmp_path):
    """Round 3, fault 1: an evaluation whose ckpt.pt was replaced by another model at the same step was
    reported; a copied run folder counted as a second seed."""
    runs = tmp_path / 'runs'
    run = runs / 'r'
    shutil.copytree(data['run'], run)
    cols = {s: data[s] for s in ('train', 'val_train', 'val_seen', 'val_unseen')}
    offline_eval.evaluate_run(str(run), overrides=cols, figures=False, with_floors=False)
    assert len(table1.load_evals(str(runs))) == 1             # the checkpoint it scored: taken
    ckpt = torch.load(run / 'ckpt.pt', weights_only=True)     # another model at the same step
    name = next(k for k, v in ckpt['model'].items() if v.is_floating_point())
    ckpt['model'][name] += 1
    torch.save(ckpt, run / 'ckpt.pt')
    with pytest.raises(util.InputError, match=f'{run}/offline_eval.json: scored another checkpoint than '
                                              f'{run}/ckpt.pt .* Rerun offline_eval.py --run {run}\\.$'):
        table1.load_evals(str(runs))
    offline_eval.evaluate_run(str(run), overrides=cols, figures=False, with_floors=False)
    shutil.copytree(run, runs / 'r_copy')
    with pytest.raises(util.InputError, match=f'{run} and {run}_copy: both hold an evaluation of the run '
                                              f'of 10 textures, .*, seed 0, which would count twice'):
        table1.build(str(runs), str(tmp_path / 'out'))


def test_r3_2_repeated_texture_classes_are_refused_and_sweep_titles_its_texture_count(data, tmp_path,
                                                                                      monkeypatch):
    """Round 3, fault 2: --train-classes banded,banded,... made a pool of "10 textures" with 8 distinct ones;
    sweep.py's figure said "50 textures" whatever its data held."""
    base = ['--out', tmp_path / 'd', '--split', 'train', '--textures', '10', '--quiet']
    for flags, want in ((['--train-classes', 'banded,banded,braided,dotted,paisley'],
                         "--train-classes names 'banded' twice. Name each class once."),
                        (['--heldout-classes', 'grid,grid,marbled,woven,zigzagged'],
                         "--heldout-classes names 'grid' twice. Name each class once."),
                        (['--train-classes', 'banded,grid,braided,dotted,paisley'],
                         '--train-classes and --heldout-classes both name grid: a held-out class must be '
                         'unseen in training. Name each class in one of the two.')):
        assert one_line(main_of('collect.py', base + flags, monkeypatch)) == f'collect.py: {want}'
    assert not (tmp_path / 'd').exists()
    d = tmp_path / 'data'                         # a 10-texture training set under sweep.py's name train50
    for name, src in (('train50', 'train'), ('val_train50', 'val_train')):
        shutil.copytree(data[src], d / name)
    titles = []

    def keep_title(fig, path):
        titles.append(fig._suptitle.get_text())
        util.pyplot().close(fig)
    monkeypatch.setattr(sweep, 'save_figure', keep_title)
    with within(600):
        sweep.main(['--data', str(d), '--out', str(tmp_path / 'sweep'), '--sizes', '6', '--jobs', '1',
                    '--steps', '2', '--val-every', '1', '--train-args',
                    '--preset smoke --batch-size 2 --K 8 --precision fp32 --ckpt-every 2'])
    assert len(titles) == 1 and 'Full + Gamma + G:P, 10 textures' in titles[0]


def test_r3_3_reproduce_bounds_its_seeds_and_checks_every_stage_before_the_first(tmp_path, monkeypatch):
    """Round 3, fault 3: --seeds 99999999999 grew memory until an OOM kill; --episodes 100001 ran collection,
    training and evaluation before the kitting stage refused it."""
    for flag in ('--seeds', '--full-seeds'):
        with pytest.raises(SystemExit) as e:              # at parse time: no plan of 10^11 runs is built
            reproduce.build_parser().parse_args([flag, '99999999999'])
        assert f"argument {flag}: must be an integer >= 1 and <= 100, got '99999999999'" in str(e.value.code)

    def no_stage(*a):
        raise AssertionError('a stage started')
    monkeypatch.setattr(reproduce, 'run_stages', no_stage)
    root = tmp_path / 'root'
    base = ['--preset', 'smoke', '--root', root, '--gpus']
    for extra, flag, want in ((['--episodes', '100001'], '--episodes',
                               "argument --episodes: must be an integer >= 1 and <= 100000, got '100001'"),
                              (['--jobs', '65', '--print-commands'], '--jobs',
                               "argument --workers: must be an integer >= 1 and <= 64, got '65'")):
        line = one_line(main_of('reproduce.py', base + extra, monkeypatch))
        assert line == (f'reproduce.py: {flag}: the kitting stage would stop at once, kitting_demo.py '
                        f'refusing its command ({want}); nothing was started. Pass {flag} within that range.')
    assert not root.exists()


def test_r3_4_too_many_grasps_are_refused_with_advice_the_command_can_take():
    """Round 3, fault 4: --grasps 1000000000 --shard-size 1000 advised "a larger --shard-size (up to 1000)";
    through reproduce.py the advice named a flag reproduce.py does not have."""
    def resolve(*flags):
        return collect.resolve_config(collect.build_parser().parse_args(['--out', 'x', '--split', 'train',
                                                                         '--textures', '10', *flags]))
    with pytest.raises(util.InputError, match=r'^--grasps 1000000 with --shard-size 1 makes more than 100000 '
                                              r'shards\. Pass --shard-size 10 or more \(up to 1000\)\.$'):
        resolve('--grasps', '1000000', '--shard-size', '1')
    assert resolve('--grasps', '1000000', '--shard-size', '10').grasps == 1000000      # the advice works
    with pytest.raises(util.InputError, match=r'shards\. A dataset holds at most 100000000 grasps \(100000 '
                                              r'shards of 1000\): pass --grasps 100000000 or fewer, with '
                                              r'--shard-size 1000\.$'):
        resolve('--grasps', '1000000000', '--shard-size', '1000')
    assert resolve('--grasps', '100000000', '--shard-size', '1000').grasps == 100000000
    for flag in ('--train-grasps', '--val-grasps'):       # reproduce.py: its own flags, at collect.py's limit
        with pytest.raises(SystemExit, match=f"argument {flag}: must be an integer >= 1 and <= 10000000, got "
                                             f"'10000001'"):
            reproduce.build_parser().parse_args([flag, '10000001'])
    assert reproduce.build_parser().parse_args(['--train-grasps', '10000000']).train_grasps == 10000000
    assert resolve('--grasps', '10000000').grasps == 10000000       # at collect.py's default --shard-size


def test_r3_5_one_shard_cannot_tell_an_edited_config_from_a_foreign_shard(tmp_path):
    """Round 3, fault 5: with one shard, a foreign shard was blamed on config.json ("the shards are fine; do
    not delete them"), and after an edit of config.json collect.py called the shard another dataset's and
    said to delete it. Both causes are named now, and nothing is to be deleted until the user knows."""
    one, other = collect_tiny(tmp_path / 'one', grasps=3), collect_tiny(tmp_path / 'other', seed=1, grasps=3)

    def doubts(e, shard_seed, file_seed):
        msg = str(e.value)
        assert 'its only shard, differ in' in msg
        assert f"seed (the shard's {shard_seed}, the file's {file_seed})" in msg
        assert ('Either the file was changed after the shard was written, or the shard was copied in from '
                'another dataset; one shard cannot tell which, so do not delete anything until you '
                'know.') in msg
        assert 'Delete it' not in msg and 'The shards are fine' not in msg
    foreign = tmp_path / 'foreign'                # the shard of another dataset
    shutil.copytree(one, foreign)
    shutil.copyfile(dataset.shard_path(other, 0), dataset.shard_path(str(foreign), 0))
    edited = tmp_path / 'edited'                  # config.json edited, seed 0 -> 1
    shutil.copytree(one, edited)
    cfg = json.loads((edited / 'config.json').read_text())
    (edited / 'config.json').write_text(json.dumps({**cfg, 'seed': 1}))
    for d, shard_seed, file_seed in ((foreign, 1, 0), (edited, 0, 1)):
        with pytest.raises(dataset.DatasetError) as e:
            dataset.GraspDataset(str(d))
        doubts(e, shard_seed, file_seed)
        for seed in (0, 1):                       # collect.py with the file's seed, and with the shard's
            with pytest.raises(util.InputError) as e:
                collect_tiny(d, seed=seed, grasps=3)
            doubts(e, shard_seed, file_seed)
        assert len(shards(d)) == 1


def test_r3_6_kitting_names_texture_dir_when_it_holds_too_few_images(tmp_path, monkeypatch):
    """Round 3, fault 6: kitting_demo.py --texture-dir DIR with too few images blamed --textures."""
    from PIL import Image
    dtd = tmp_path / 'dtd'
    for cls in textures.TRAIN_CLASSES + textures.HELDOUT_CLASSES:
        (dtd / 'images' / cls).mkdir(parents=True)
        for k in range(2):
            Image.new('RGB', (8, 8), (40 * k, 90, 200)).save(dtd / 'images' / cls / f'{k}.jpg')
    line = one_line(main_of('kitting_demo.py', ['--out', tmp_path / 'k', '--texture-dir', dtd, '--methods',
                                                'random', '--episodes', '1'], monkeypatch))
    assert line == (f"kitting_demo.py: --texture-dir {dtd}: texture class 'banded' in {dtd}/images/banded "
                    f"has 2 images, needs at least 30 (10 for training + 20 for val seen, disjoint). Add "
                    f"images to that folder, or pass a --texture-dir with more.")
    assert not (tmp_path / 'k').exists()


def test_r3_7_an_unwritable_output_is_named_by_its_path_not_its_temp_file(tmp_path, monkeypatch):
    """Round 3, fault 7: a read-only output folder was reported by the name of util.atomic_writer's temp file
    (.m3.png.e3ce73e0d0bc.png), not by the path the user gave."""
    def write(path, fn):
        util.atomic_writer(str(path), fn)
    monkeypatch.setattr(sys, 'argv', ['x.py'])

    def fails_writing(tmp):
        raise PermissionError(errno.EACCES, 'Permission denied', tmp)
    with pytest.raises(SystemExit) as e:                 # a write into the temp file that fails
        util.run_main(lambda: write(tmp_path / 'm3.png', fails_writing))
    assert one_line(e.value.code) == (f'x.py: {tmp_path}/m3.png: permission denied. Check the path, or pass '
                                      f'another one.')
    assert os.listdir(tmp_path) == []
    if subprocess.run(['unshare', '-rm', 'true'], capture_output=True).returncode:
        pytest.skip('no user and mount namespaces here (unshare -rm) for a read-only folder')
    mnt = tmp_path / 'ro'                                # a read-only folder, read-only even for root
    mnt.mkdir()
    proc = start(['unshare', '-rm', 'sh', '-c', f'mount -t tmpfs -o ro none {mnt} || exit 99; "$@"', 'sh',
                  sys.executable, 'textures.py', '--sheet', str(mnt / 'm3.png'), '--size', '8'])
    line = one_line(finish(proc))
    assert proc.returncode == 1
    assert line == f'textures.py: {mnt}/m3.png: read-only file system. Check the path, or pass another one.'


def test_r3_8_collect_shows_progress_while_it_makes_the_texture_pool(tmp_path, capsys):
    """Round 3, fault 8: --textures 5000 printed nothing for minutes while the pool was made."""
    cfg = collect.resolve_config(collect.build_parser().parse_args(
        ['--out', str(tmp_path / 'd'), '--split', 'train', '--textures', '20', '--image-size', '32']))
    assert len(collect.pool_images(cfg)) == 20
    err = capsys.readouterr().err
    assert err.startswith('textures [') and ' 20/20 ' in err.splitlines()[-1]
    collect.pool_images(cfg, quiet=True)
    assert capsys.readouterr().err == ''
