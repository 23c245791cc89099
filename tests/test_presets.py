"""presets.py, the one home of the per-scale settings and splits, shown by --help; reproduce.py's plan."""
import shlex

import pytest

import collect
import kitting_scenes
import model as M
import presets
import reproduce
import train


def test_split_codes_are_pinned_every_preset_has_every_part_and_none_sizes_on_a_test_split():
    # every episode and texture seed is built from these codes: changing one changes every dataset
    assert presets.SPLIT_CODES == {'train': 1, 'val_train': 2, 'val_seen': 3, 'val_unseen': 4}
    assert collect.episode_seed('val_seen', 7, 2, 5) == ((3 * 10**6 + 7) * 10**5 + 2) * 10**4 + 5
    assert kitting_scenes.texture_seed('val_unseen', 0, 3, 'single')[-1] == 4
    assert list(presets.SPLIT_TITLES) == list(presets.SPLITS)
    for name, p in presets.PRESETS.items():
        assert set(p) == {'collect', 'train', 'kitting', 'reproduce'}, name
        M.model_config(p['train']['model'])                    # a ModelConfig it can build
    cfg = train.TrainConfig(data='d', out='o', preset='paper').resolve()
    assert (cfg.model, cfg.steps, cfg.batch_size, cfg.lr) == ('paper', 20000, 32, 1e-4)
    assert presets.per_preset('collect', 'image_size') == 'smoke 64, quick 256, paper 512'
    # Val Seen and Val Unseen, the reported columns: no default of presets.py or train.py names one
    assert set(presets.REPORTED_SPLITS) == set(presets.SPLITS) - {'train', 'val_train'}
    defaults = [presets.PRESETS, presets.MODELS, vars(train.TrainConfig())]
    assert not [r for r in presets.REPORTED_SPLITS if r in repr(defaults)]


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
    flags = '--train-grasps --val-grasps --steps --episodes --batch-size --jobs --gpus'
    assert all(f in out for f in flags.split())


def commands(tmp_path, capsys, *flags):
    """{stage heading: [argv]} of reproduce.py --print-commands --preset smoke."""
    reproduce.main(['--preset', 'smoke', '--root', str(tmp_path / 'r'), '--print-commands', *flags])
    out = {}
    for line in capsys.readouterr().out.splitlines():
        if line.startswith('# '):
            out[line[2:]] = heading = []
        else:
            heading.append(shlex.split(line))
    return out


def test_print_commands_lists_every_stage_in_order(tmp_path, capsys):
    """One command a line under its stage's heading, nothing run; --table both: the loss as written again."""
    stages = commands(tmp_path, capsys, '--jobs', '2', '--table', 'both', '--val-grasps', '37')
    scripts = [[a[1].split('/')[-1] for a in s] for s in stages.values()]
    assert scripts == [['collect.py'] * 6 + ['textures.py'], ['train.py'] * 14, ['offline_eval.py'] * 6,
                       ['table1.py', 'claims.py'], ['kitting_demo.py'], ['train.py'] * 14,
                       ['offline_eval.py'] * 4, ['table1.py']]
    assert not (tmp_path / 'r').exists()
    (train, evals), (train_w, evals_w) = (list(stages.values())[i:i + 2] for i in (1, 5))
    names = {reproduce.table1.run_name(*r) for r in reproduce.planned_runs('smoke')}
    assert {a[a.index('--out') + 1].split('/')[-1] for a in train} == names
    for a in train_w:
        assert a[a.index('--out') + 1].split('/')[-2] == 'runs_as_written'
        assert a[-4:] == ['--anchor', 'map', '--reg', 'sum'] and '--anchor' not in train[0]
    assert all(a[a.index('--max-samples') + 1] == '37' for a in evals + evals_w)
    assert '--resume' not in sum(train, [])
