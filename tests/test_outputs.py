"""What the scripts leave on disk: file modes under the user's umask, and a metrics
line for every term of the loss (exact zeros included) that the loss plot can draw."""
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

SMALL = ['--image-size', '32', '--wrist-size', '16', '--shard-size', '3', '--quiet', '--workers', '1']


@pytest.fixture
def umask():
    """Set a umask for one test and restore the old one after it."""
    old = os.umask(0o022)
    yield lambda m: os.umask(m)
    os.umask(old)


def mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


def assert_loss_plot_drawn(path):
    """train.plot_losses's figure: 7 x 4 in at 100 dpi, not blank, and with coloured curves (the axes,
    ticks and labels are grey levels only)."""
    px = np.asarray(Image.open(path).convert('RGB')).astype(int)     # (H, W, 3)
    assert px.shape == (400, 700, 3)
    assert px.std() > 0
    assert ((px.max(2) - px.min(2)) > 60).sum() > 100, 'no curve drawn'


def tiny_run(tmp_path, **kw):
    """A 6-grasp dataset at 32 x 24 px and a 2-step tiny-model run on it."""
    data = tmp_path / 'data'
    collect.main(['--out', str(data), '--split', 'train', '--textures', '10', '--grasps', '6', '--seed', '1'] + SMALL)
    cfg = dict(data=str(data), out=str(tmp_path / 'run'), preset='smoke', quiet=True, steps=2, batch_size=2,
               log_every=1, ckpt_every=2, K=8, precision='fp32', threads=1)
    train.train(train.TrainConfig(**{**cfg, **kw}))
    return data, tmp_path / 'run'


def test_outputs_get_the_mode_of_the_umask(tmp_path, umask):
    data, run = tiny_run(tmp_path)
    sheet = tmp_path / 'sheet.png'
    textures.write_sheet(str(sheet), size=16)
    for f in (data / 'shard_00000.npz', data / 'shard_00001.npz', data / 'config.json', data / 'contact_sheet.png',
              run / 'ckpt.pt', run / 'config.json', run / 'loss.png', sheet):
        assert mode(f) == 0o644, (f, oct(mode(f)))
    assert not [f for f in os.listdir(run) if f.startswith('.') and f != '.lock']     # no temp file left behind
    umask(0o027)                                                          # another umask, another mode
    util.write_json(str(tmp_path / 'a.json'), {'a': 1})
    util.atomic_write_bytes(str(tmp_path / 'new' / 'b.bin'), b'x')
    assert mode(tmp_path / 'a.json') == mode(tmp_path / 'new' / 'b.bin') == 0o640
    util.write_json(str(tmp_path / 'a.json'), {'a': 2})                   # a rewrite keeps to the umask too
    assert mode(tmp_path / 'a.json') == 0o640 and json.load(open(tmp_path / 'a.json')) == {'a': 2}


def test_a_term_that_is_exactly_zero_is_logged_and_plotted(tmp_path, monkeypatch):
    """From step 3 on the reg term is exactly 0 (as --reg sum gives when every norm is <= 1):
    it is still logged, and the loss plot, whose first row had it, still draws."""
    real, calls = M.pick_place_loss, [0]

    def reg_zero_after_2(*a, **kw):
        calls[0] += 1
        L, terms = real(*a, **kw)
        if calls[0] > 2:
            L, terms = L - kw['reg_weight'] * terms['reg'], {**terms, 'reg': terms['reg'] * 0}
        return L, terms
    monkeypatch.setattr(M, 'pick_place_loss', reg_zero_after_2)
    _, run = tiny_run(tmp_path, steps=6)
    rows = [json.loads(line) for line in open(run / 'metrics.jsonl')]
    assert [r['step'] for r in rows] == [1, 2, 3, 4, 5, 6]
    for r in rows:
        assert {'loss', 'con_gw', 'con_pw', 'con_gp', 'con_pg', 'reg'} <= set(r), r
    assert rows[0]['reg'] > 0 and rows[1]['reg'] > 0
    assert [r['reg'] for r in rows[2:]] == [0.0] * 4
    assert_loss_plot_drawn(run / 'loss.png')


def test_grasp_place_off_logs_only_the_terms_it_has(tmp_path):
    _, run = tiny_run(tmp_path, grasp_place=False)
    rows = [json.loads(line) for line in open(run / 'metrics.jsonl')]
    assert [sorted(k for k in r if k in ('loss', 'con_gw', 'con_pw', 'con_gp', 'con_pg', 'reg')) for r in rows] \
        == [['con_gw', 'con_pw', 'loss', 'reg']] * 2


def test_plot_losses_takes_rows_with_different_terms(tmp_path):
    rows = [{'step': 10, 'loss': 3.0, 'con_gw': 1.0, 'reg': 0.5},
            {'step': 20, 'loss': 2.0, 'con_gw': 0.8},                         # reg missing
            {'step': 20, 'val/v/mean': 0.4},
            {'step': 30, 'loss': 1.5, 'con_gw': 0.7, 'con_gp': 0.2, 'reg': 0.0}]
    train.plot_losses(rows, str(tmp_path / 'loss.png'))
    assert_loss_plot_drawn(tmp_path / 'loss.png')
