"""Bad input to every script: one line on stderr that names the input and what to do,
a non-zero exit status, and no traceback. Each case runs the script as a subprocess (conftest.run_script)."""
import json
import os
import shutil

import numpy as np
import pytest
import torch

import collect
import dataset
import reproduce
import train
from conftest import run_script

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = ['--textures', '10', '--wrist-size', '16', '--shard-size', '3', '--quiet', '--workers', '1']


@pytest.fixture(scope='module')
def w(tmp_path_factory):
    """Tiny inputs, good and bad: datasets at 32 px (train, val_train, val_seen) and 64 px (val_unseen), one
    of an old format version, a 2-step run, a checkpoint of random bytes, a truncated one, a torch file
    that is not a checkpoint."""
    d = tmp_path_factory.mktemp('inputs')
    for split, px in (('train', 32), ('val_train', 32), ('val_seen', 32), ('val_unseen', 64)):
        collect.main(['--out', str(d / split), '--split', split, '--grasps', '6', '--image-size', str(px)] + SMALL)
    train.train(train.TrainConfig(data=str(d / 'train'), out=str(d / 'run'), preset='smoke', quiet=True, steps=2,
                                  batch_size=2, K=8, precision='fp32', threads=1))
    good = (d / 'run' / 'ckpt.pt').read_bytes()
    for name, content in (('garbage', np.random.default_rng(0).bytes(4000)), ('truncated', good[:len(good) // 2])):
        (d / name).mkdir()
        (d / name / 'ckpt.pt').write_bytes(content)
        (d / name / 'config.json').write_text('{"split": ')          # cut short
    old = d / 'old_format'                                            # a dataset of another format version
    shutil.copytree(d / 'train', old)
    cfg = json.loads((old / 'config.json').read_text())
    (old / 'config.json').write_text(json.dumps({**cfg, 'format_version': 0}))
    (d / 'foreign').mkdir()
    torch.save({'weights': torch.zeros(3)}, d / 'foreign' / 'ckpt.pt')
    (d / 'a_file').write_text('not a folder')
    (d / 'runs' / 'r0').mkdir(parents=True)
    (d / 'runs' / 'r0' / 'offline_eval.json').write_text('{"run": ')
    return d


def fails_in_one_line(script, *args, prog=None):
    """Run `python script args`; check the exit status, the single stderr line (starting with the
    name of the script, or `prog`) and that there is no traceback. Returns the line."""
    out = run_script([script, *args], timeout=300)
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode != 0, out
    assert 'Traceback' not in out.stdout + out.stderr, out.stderr
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith(f'{prog or script}: '), lines[0]
    return lines[0]


def test_collect(w):
    line = fails_in_one_line('collect.py', '--out', w / 'new', '--split', 'train', '--grasps', '2',
                             '--texture-dir', w / 'no_dtd', *SMALL)
    assert f'{w / "no_dtd"}/images/banded is missing' in line and '--texture-dir' in line
    line = fails_in_one_line('collect.py', '--out', w / 'a_file', '--split', 'train', '--grasps', '2', *SMALL)
    assert f'{w / "a_file"}: a file is in the way of a folder' in line
    line = fails_in_one_line('collect.py', '--out', w / 'garbage', '--split', 'train', '--grasps', '2', *SMALL)
    assert f'{w / "garbage" / "config.json"}: unreadable' in line and 'Use another --out' in line


@pytest.mark.parametrize('case', ['missing_data', 'val_split_as_data', 'garbage_resume', 'val_of_another_size',
                                  'old_format'])
def test_train(w, case):
    base = ['--preset', 'smoke', '--steps', '2', '--batch-size', '2', '--K', '8', '--quiet', '--threads', '1']
    args, want = {
        'missing_data': (['--data', w / 'missing', '--out', w / 't_a'],
                         f'{w / "missing"}: not a dataset folder (no config.json). Make one with collect.py'),
        'val_split_as_data': (['--data', w / 'val_seen', '--out', w / 't_b'],
                              f'{w / "val_seen"}: a val_seen dataset; train on one collected with collect.py '
                              f'--split train'),
        'garbage_resume': (['--data', w / 'train', '--out', w / 'garbage', '--resume'],
                           f'{w / "garbage" / "ckpt.pt"}: not a readable checkpoint'),
        'val_of_another_size': (['--data', w / 'train', '--out', w / 't_c', '--val', w / 'val_unseen'],
                                f'{w / "val_unseen"}: model config does not fit the data: bin images are (64, 48)'),
        'old_format': (['--data', w / 'old_format', '--out', w / 't_d'],
                       f'{w / "old_format"}: dataset format version 0, this code reads version '
                       f'{dataset.FORMAT_VERSION}. Collect it again with this code\'s collect.py'),
    }[case]
    line = fails_in_one_line('train.py', *args, *base)
    assert want in line, line
    assert 'collect.py' in line or 'train.py command' in line        # what to do


@pytest.mark.parametrize('case', ['missing_run', 'garbage', 'foreign', 'split_for_another_column', 'another_size'])
def test_offline_eval(w, case):
    sets = ['--train', w / 'train', '--val-train', w / 'train', '--val-seen', w / 'val_seen',
            '--val-unseen', w / 'val_seen']
    run, want = {
        'missing_run': (w / 'missing', f'{w / "missing"} has no checkpoint (ckpt.pt); train it first with train.py'),
        'garbage': (w / 'garbage', f'{w / "garbage" / "ckpt.pt"}: not a readable checkpoint (UnpicklingError)'),
        'foreign': (w / 'foreign', f'{w / "foreign" / "ckpt.pt"}: not a train.py checkpoint (no \'model\')'),
        'split_for_another_column': (w / 'run', f'{w / "train"}: a train dataset given for the Val Train column; '
                                                f'pass one collected with collect.py --split val_train'),
        'another_size': (w / 'run', f'cannot be evaluated on {w / "val_unseen"} (Val Unseen): {w / "val_unseen"}: '
                                    f'model config does not fit the data: bin images are (64, 48)'),
    }[case]
    if case == 'another_size':          # every column of its own split, Val Unseen at 64 px
        sets = ['--train', w / 'train', '--val-train', w / 'val_train', '--val-seen', w / 'val_seen',
                '--val-unseen', w / 'val_unseen']
    line = fails_in_one_line('offline_eval.py', '--run', run, '--no-figures', *sets)
    assert want in line, line


def test_table1(w):
    line = fails_in_one_line('table1.py', '--runs', w / 'missing', '--out', w / 'table')
    assert f'{w / "missing"}: no such folder' in line
    line = fails_in_one_line('table1.py', '--runs', w / 'runs', '--out', w / 'table')
    assert f'{w / "runs" / "r0" / "offline_eval.json"}: not an offline_eval.py result (JSONDecodeError' in line
    assert f'Rerun offline_eval.py --run {w / "runs" / "r0"}' in line
    assert not (w / 'table').exists()


@pytest.mark.parametrize('run, want', [('missing', '{w}/missing: missing. Pass a train.py run folder'),
                                       ('truncated', '{w}/truncated/ckpt.pt: not a readable checkpoint'),
                                       ('foreign', '{w}/foreign/ckpt.pt: not a train.py checkpoint (no \'model\')')])
def test_kitting_demo(w, run, want):
    line = fails_in_one_line('kitting_demo.py', '--run', w / run, '--out', w / 'kit', '--episodes', '1')
    assert want.format(w=w) in line, line
    assert not (w / 'kit').exists()


def test_reproduce(w):
    line = fails_in_one_line('reproduce.py', '--preset', 'smoke', '--root', w / 'a_file', '--workers', '1')
    assert f'{w / "a_file"}' in line and 'a file is in the way of a folder' in line
    # a garbage checkpoint in a run folder (stage 2 reads every run's step), in process: the same error
    with pytest.raises(train.CheckpointError, match=f'{w / "garbage" / "ckpt.pt"}: not a readable checkpoint'):
        reproduce.ckpt_step(str(w / 'garbage'))
    assert reproduce.ckpt_step(str(w / 'run')) == 2 and reproduce.ckpt_step(str(w / 'missing')) is None


def test_textures(w):
    line = fails_in_one_line('textures.py', '--sheet', w / 'sheet.png', '--texture-dir', w / 'no_dtd')
    assert f'{w / "no_dtd"}/images/banded is missing' in line and '--texture-dir' in line
    line = fails_in_one_line('textures.py', '--sheet', w / 'a_file' / 'sheet.png')
    assert f'{w / "a_file"}: a file is in the way of a folder' in line


def test_sweep(w):
    line = fails_in_one_line('sweep.py', '--data', w / 'missing', '--out', w / 'sweep')
    assert f'{w / "missing"} lacks' in line and 'collect them with collect.py first' in line


def test_sim(w):
    line = fails_in_one_line('sim.py', '--image-size', '32', '--out', w / 'a_file' / 'cell.png')
    assert f'{w / "a_file"}: a file is in the way of a folder' in line


def test_bench(w):
    # bench.py takes no paths; its subcommands' bad flags end the same way
    line = fails_in_one_line('bench.py', 'collect', '--grasps', '0', prog='bench.py collect')
    assert line == "bench.py collect: argument --grasps: must be an integer >= 1, got '0'"


def test_bench_names_an_unknown_subcommand():
    line = fails_in_one_line('bench.py', 'nosuch')
    assert "invalid choice: 'nosuch'" in line and 'collect' in line, line


def test_load_checkpoint_refuses_weights_that_do_not_fit_their_config(w, tmp_path):
    ck = torch.load(w / 'run' / 'ckpt.pt', weights_only=True)
    ck['model_config']['D'] = 5
    torch.save(ck, tmp_path / 'ckpt.pt')
    with pytest.raises(train.CheckpointError, match='weights do not match its model config'):
        train.load_checkpoint(tmp_path / 'ckpt.pt')
