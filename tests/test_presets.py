"""presets.py is the one home of the per-scale settings and the splits: the scripts read it, and
their --help texts show what it holds."""
import shlex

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


def _strings(x):
    """Every string inside nested dicts, lists and tuples (keys too)."""
    if isinstance(x, str):
        return [x]
    if isinstance(x, dict):
        return [s for k, v in x.items() for s in _strings(k) + _strings(v)]
    if isinstance(x, (list, tuple, set)):
        return [s for v in x for s in _strings(v)]
    return []


def _parser_of(main, monkeypatch, argv):
    """The ArgParser a script's main(argv) builds, caught as it parses (main stops there)."""
    import util

    class Caught(Exception):
        pass
    seen = []

    def catch(self, *a, **k):
        seen.append(self)
        raise Caught
    monkeypatch.setattr(util.ArgParser, 'parse_args', catch)
    with pytest.raises(Caught):
        main(argv)
    return seen[0]


def test_no_reported_split_in_any_sizing_default(monkeypatch, tmp_path):
    """Val Seen and Val Unseen are the reported test columns: no default of presets.py, of train.py's
    flags, or of sweep.py (its flags, its panels, its datasets, the --val of the train.py runs it
    starts) names one, so nothing is sized on them."""
    import sweep
    reported = presets.REPORTED_SPLITS
    assert set(reported) == set(presets.SPLITS) - {'train', 'val_train'}
    bad = lambda x: [s for s in _strings(x) if any(r in s for r in reported)]
    assert not bad(presets.PRESETS) and not bad(presets.MODELS)
    assert not bad([a.default for a in train.build_parser()._actions])
    assert not bad([f.default_factory() if callable(f.default_factory) else f.default
                    for f in train.dataclasses.fields(train.TrainConfig)])
    ap = _parser_of(sweep.main, monkeypatch, [])
    assert not bad([a.default for a in ap._actions])
    assert not bad(sweep.PANELS) and not bad(sweep.DATASETS)
    argv = sweep.train_argv(str(tmp_path / 'data'), str(tmp_path / 'run'), 100, 10, 5)
    val = argv[argv.index('--val') + 1:argv.index('--val-every')]
    assert [p.split('/')[-1] for p in val] == ['train50', 'val_train50'] and not bad(argv)


def test_table_both_trains_and_evaluates_the_runs_again_with_the_loss_as_written(tmp_path, monkeypatch):
    """reproduce.py --table both: stages 5 and 6 are stages 2 and 3 on ROOT/runs_as_written, every train.py
    job with --anchor map --reg sum, the table named table1_as_written (the smoke pipeline runs 1 to 4)."""
    calls, jobs = [], []
    for name in ('stage_collect', 'stage_train', 'stage_eval', 'stage_kitting'):
        monkeypatch.setattr(reproduce, name, lambda *a, name=name: calls.append((name, a[3:])))
    monkeypatch.setattr(reproduce, 'run_jobs', lambda js, *a: jobs.extend(js))
    reproduce.main(['--preset', 'smoke', '--root', str(tmp_path / 'r'), '--table', 'both', '--jobs', '1'])
    assert [c for c, _ in calls] == ['stage_collect', 'stage_train', 'stage_eval', 'stage_kitting',
                                     'stage_train', 'stage_eval']
    assert calls[1][1] == () and calls[4][1] == reproduce.AS_WRITTEN == ('runs_as_written', ['--anchor', 'map',
                                                                                               '--reg', 'sum'])
    assert calls[5][1][:2] == ('runs_as_written', 'table1_as_written')
    monkeypatch.undo()
    monkeypatch.setattr(reproduce, 'run_jobs', lambda js, *a: jobs.extend(js))
    args = reproduce.ReproduceConfig(**vars(reproduce.build_parser().parse_args(['--preset', 'smoke', '--jobs', '1'])))
    reproduce.stage_train(args, str(tmp_path / 'r'), reproduce.planned_runs('smoke'), *reproduce.AS_WRITTEN)
    assert len(jobs) == 14
    for name, argv, log in jobs:
        assert argv[argv.index('--out') + 1] == str(tmp_path / 'r' / 'runs_as_written' / name)
        assert argv[-4:] == ['--anchor', 'map', '--reg', 'sum'] and log.endswith(f'runs_as_written/{name}.train.log')


def test_print_commands_lists_every_stage_in_order(tmp_path, capsys):
    """reproduce.py --print-commands: every command of the reproduction, one per line under its stage's
    heading, in stage order (collect, train, offline_eval, the tables, kitting_demo), whatever is finished;
    nothing is run or written."""
    root = tmp_path / 'r'
    reproduce.main(['--preset', 'smoke', '--root', str(root), '--print-commands', '--jobs', '2'])
    lines = capsys.readouterr().out.splitlines()
    scripts = [shlex.split(line)[1].split('/')[-1] for line in lines if not line.startswith('#')]
    assert scripts == (['collect.py'] * 6 + ['textures.py'] + ['train.py'] * 14 + ['offline_eval.py'] * 6
                       + ['table1.py', 'claims.py', 'kitting_demo.py'])
    assert [line for line in lines if line.startswith('#')][0].startswith('# collect') and not root.exists()
    train = [shlex.split(line) for line in lines if 'train.py' in line]
    assert {a[a.index('--out') + 1].split('/')[-1] for a in train} == \
        {reproduce.table1.run_name(*r) for r in reproduce.planned_runs('smoke')}


def test_the_eval_stage_scores_every_sample_of_each_validation_set(tmp_path):
    """reproduce.py's offline_eval.py jobs take --max-samples of the validation sets' size (--val-grasps, else
    the preset's), so a reported column is every sample collected, not offline_eval.py's default."""
    for flags, want in (([], presets.PRESETS['smoke']['collect']['val_grasps']), (['--val-grasps', '37'], 37)):
        args = reproduce.ReproduceConfig(**vars(reproduce.build_parser().parse_args(['--preset', 'smoke', '--jobs', '1',
                                                                                     *flags])))
        jobs = reproduce.eval_jobs(args, str(tmp_path / 'r'), reproduce.planned_runs('smoke'))
        assert jobs and all(argv[argv.index('--max-samples') + 1] == str(want) for _, argv, _ in jobs)
