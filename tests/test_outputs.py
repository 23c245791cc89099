"""What the scripts leave and say: whole files of the umask's mode, no temp file, a metrics line for every
term of the loss (exact zeros too) that the loss plot draws; a flag's error as one line (util.ArgParser)."""
import json
import os
import stat

import numpy as np
import pytest
from PIL import Image

import collect
import model as M
import textures
import train
import util


def mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


def test_a_tiny_run_leaves_whole_files_of_the_umasks_mode_and_logs_a_term_that_is_exactly_zero(tmp_path,
                                                                                               monkeypatch):
    """From step 3 on the reg term is exactly 0 (as --reg sum gives when every norm is <= 1): it is still
    logged, and the loss plot, whose first rows had it, still draws; Grasp:Place off logs only its terms."""
    real, calls = M.pick_place_loss, [0]

    def reg_zero_after_2(*a, **kw):
        calls[0] += 1
        L, terms = real(*a, **kw)
        if calls[0] > 2:
            L, terms = L - kw['reg_weight'] * terms['reg'], {**terms, 'reg': terms['reg'] * 0}
        return L, terms
    monkeypatch.setattr(M, 'pick_place_loss', reg_zero_after_2)
    old, (data, run) = os.umask(0o022), (tmp_path / 'data', tmp_path / 'run')
    try:
        collect.main(['--out', str(data), '--split', 'train', '--textures', '10', '--grasps', '6', '--seed',
                      '1', '--image-size', '32', '--wrist-size', '16', '--shard-size', '3', '--quiet',
                      '--workers', '1'])
        train.main(['--data', str(data), '--out', str(run), '--preset', 'smoke', '--quiet', '--steps', '6',
                    '--batch-size', '2', '--log-every', '1', '--ckpt-every', '2', '--K', '8', '--precision',
                    'fp32', '--threads', '1', '--no-grasp-place'])
        textures.write_sheet(str(tmp_path / 'sheet.png'), size=16)
        for f in ('data/shard_00000.npz', 'data/shard_00001.npz', 'data/config.json',
                  'data/contact_sheet.png', 'run/ckpt.pt', 'run/config.json', 'run/loss.png', 'sheet.png'):
            assert mode(tmp_path / f) == 0o644, (f, oct(mode(tmp_path / f)))
        for folder in (data, run):
            assert not [f for f in os.listdir(folder) if f.startswith('.') and f != util.LOCK_NAME]
        os.umask(0o027)                                                   # another umask, another mode
        util.write_json(str(tmp_path / 'a.json'), {'a': 1})
        util.atomic_write_bytes(str(tmp_path / 'new' / 'b.bin'), b'x')
        assert mode(tmp_path / 'a.json') == mode(tmp_path / 'new' / 'b.bin') == 0o640
        util.write_json(str(tmp_path / 'a.json'), {'a': 2})               # a rewrite keeps to the umask too
        assert mode(tmp_path / 'a.json') == 0o640 and util.read_json(tmp_path / 'a.json') == {'a': 2}
    finally:
        os.umask(old)
    rows = [json.loads(line) for line in open(run / 'metrics.jsonl')]
    assert [r['step'] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert [sorted(set(r) & {'loss', 'con_gw', 'con_pw', 'con_gp', 'con_pg', 'reg'}) for r in rows] \
        == [['con_gw', 'con_pw', 'loss', 'reg']] * 6
    assert rows[0]['reg'] > 0 and rows[1]['reg'] > 0 and [r['reg'] for r in rows[2:]] == [0.0] * 4
    px = np.asarray(Image.open(run / 'loss.png').convert('RGB')).astype(int)    # 7 x 4 in at 100 dpi
    assert px.shape == (400, 700, 3) and ((px.max(2) - px.min(2)) > 60).sum() > 100, 'no curve drawn'


def test_a_failed_write_leaves_the_old_file_and_no_temp_file(tmp_path):
    util.write_json(str(tmp_path / 'a.json'), {'a': 1})

    def half_then_fail(tmp):
        with open(tmp, 'w') as f:
            f.write('{"a": ')
        raise RuntimeError('killed mid-write')
    with pytest.raises(RuntimeError):
        util.atomic_writer(str(tmp_path / 'a.json'), half_then_fail)
    assert util.read_json(tmp_path / 'a.json') == {'a': 1} and os.listdir(tmp_path) == ['a.json']


def test_a_bad_flag_is_one_line_naming_it_and_the_allowed_range():
    ap = util.ArgParser(prog='demo.py')
    ap.add_argument('--n', type=util.int_in(1, 5), default=3)
    ap.add_argument('--x', type=util.float_in(0, 1, lo_open=True))
    ap.add_argument('--steps', type=util.positive_int)
    ap.add_argument('--out', required=True)
    o = ['--out', 'o']
    assert vars(ap.parse_args(o + ['--x', '1', '--steps', '4'])) == dict(out='o', n=3, x=1.0, steps=4)
    for argv, want in ((o + ['--n', '7'], "argument --n: must be an integer >= 1 and <= 5, got '7'"),
                       (o + ['--n', '2.5'], "argument --n: must be an integer >= 1 and <= 5, got '2.5'"),
                       (o + ['--x', '0'], "argument --x: must be a finite number > 0 and <= 1, got '0'"),
                       (o + ['--x', 'nan'], "argument --x: must be a finite number > 0 and <= 1, got 'nan'"),
                       (o + ['--steps', '0'], "argument --steps: must be an integer >= 1, got '0'"),
                       ([], 'the following arguments are required: --out')):
        with pytest.raises(SystemExit) as e:
            ap.parse_args(argv)
        assert e.value.code == f'demo.py: {want}'
