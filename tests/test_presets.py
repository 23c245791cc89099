"""presets.py is the one home of the per-scale settings and the splits: the scripts read it, and
their --help texts show what it holds."""
import pytest

import collect
import kitting_demo
import kitting_scenes
import model as M
import presets
import reproduce
import train


def test_split_codes_are_pinned():
    # every episode and texture seed is built from these codes: changing one changes every dataset
    assert presets.SPLIT_CODES == {'train': 1, 'val_train': 2, 'val_seen': 3, 'val_unseen': 4}
    assert collect.episode_seed('val_seen', 7, 2, 5) == ((3 * 10**6 + 7) * 10**5 + 2) * 10**4 + 5
    assert kitting_scenes.texture_seed('val_unseen', 0, 3, 'single')[-1] == 4
    assert list(presets.SPLIT_TITLES) == list(presets.SPLITS)


def test_every_preset_has_every_part():
    parts = {'collect', 'train', 'kitting', 'reproduce'}
    for name, p in presets.PRESETS.items():
        assert set(p) == parts, name
        assert p['train']['model'] in presets.MODELS, name
        M.model_config(p['train']['model'])                    # a ModelConfig it can build


def test_scripts_read_their_part():
    for name, p in presets.PRESETS.items():
        assert collect.PRESETS[name] is p['collect'] and train.PRESETS[name] is p['train']
        assert all(reproduce.preset_part(name, part) is p[part] for part in p)
    assert kitting_demo.EPISODES == presets.PRESETS['quick']['kitting']['episodes']
    cfg = train.TrainConfig(data='d', out='o', preset='paper').resolve()
    assert (cfg.model, cfg.steps, cfg.batch_size, cfg.lr) == ('paper', 20000, 32, 1e-4)


def test_help_texts_are_built_from_the_presets(monkeypatch, capsys):
    monkeypatch.setitem(presets.PRESETS['quick']['collect'], 'train_grasps', 1234)
    monkeypatch.setitem(presets.PRESETS['paper']['train'], 'batch_size', 77)
    monkeypatch.setitem(presets.PRESETS['smoke']['kitting'], 'episodes', 9)
    assert 'quick 1234' in ' '.join(collect.build_parser().format_help().split())
    assert 'paper: 77' in ' '.join(train.build_parser().format_help().split())
    with pytest.raises(SystemExit):
        reproduce.main(['--help'])
    out = ' '.join(capsys.readouterr().out.split())
    assert 'quick 1234' in out and 'paper 77' in out and 'smoke 9' in out


def test_per_preset():
    assert presets.per_preset('collect', 'image_size') == 'smoke 64, quick 256, paper 512'
