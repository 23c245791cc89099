"""The paper preset at a tiny size: reproduce.py --preset paper end to end on the CPU (512 px bins,
128 px wrist, ResNet-34 at stride 8, lr 1e-4), the refusal of checkpoints of the other preset's
sizes, and the round-robin GPU of each job of reproduce.py --jobs (with fake GPU ids)."""
import csv
import json
import os
import pathlib
import sys

import pytest

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..')
sys.path.insert(0, ROOT)
import collect  # noqa: E402
import kitting_demo  # noqa: E402
import offline_eval  # noqa: E402
import reproduce  # noqa: E402
import table1  # noqa: E402
import train  # noqa: E402
from conftest import assert_figure, run_script  # noqa: E402

# Only the sizes are overridden. Batch 2 instead of the paper's 32: one step of ResNet-34 on
# 32 x (2 bin images at 512 x 384 + 1 wrist image at 128 x 128) costs ~100 CPU-s on the AMD
# hosts (0.33 samples/s, README "Benchmarks"), 14 runs of it would take the test past its
# budget; 2 samples keep the paper's batch structure (B samples, each 2 bin images + 1 wrist
# image, the four L_con terms and L_reg over the batch) and the BatchNorm statistics over a batch.
# --figures none: no heatmaps or PCA figures (~11 s of drawing for each full-method run at 512 px); their code
# does not depend on the image size, and the smoke pipeline draws and checks them.
# --kit-methods: the paper's row and the last of the readings' ladder and the state methods (each kitting
# condition renders 512 px images at every step; the floors' code paths do not depend on the size, and the
# smoke pipeline kits with every default method).
KIT_METHODS = ['random', 'learned_eq2', 'learned_objects', 'oracle']
# --width-div 16: the ResNet-34 at a 16th of its channels (its depth, strides and stem kept), so that the
# runs write checkpoints of a few MB, not 521 MB each.
# --full-seeds 1: the 12 rows once (the preset's second seed of the full method is the same code as the
# first, and the smoke pipeline trains, evaluates and kits two seeds of it).
TINY = ['--train-grasps', '2', '--val-grasps', '2', '--steps', '1', '--batch-size', '2', '--episodes', '1',
        '--figures', 'none', '--width-div', '16', '--kit-methods', *KIT_METHODS, '--full-seeds', '1']
# A safety net, not a budget: the run is ~150 CPU-s on the Intel Xeon, but niced on a 2-core host shared
# with other jobs it got ~15 % of the CPU and was past 30 min.
LIMIT_S = 3600


# started in the background right after collection (conftest.py), so it runs beside the unit tests
BACKGROUND = ['reproduce.py', '--preset', 'paper', '--jobs', '2'] + TINY


@pytest.fixture(scope='module')
def paper_root(background):
    root, stdout, seconds = background.result(LIMIT_S)
    print(f'\nreproduce.py --preset paper (tiny sizes): {seconds:.0f} s')
    return pathlib.Path(root), stdout


def test_paper_preset_end_to_end(paper_root):
    root, stdout = paper_root
    # the data: the paper's image sizes and texture resolution
    for name in reproduce.DATASETS:
        cfg = json.load(open(root / 'data' / name / 'config.json'))
        assert (cfg['preset'], cfg['image_size'], cfg['wrist_size'], cfg['texture_size']) == ('paper', 512, 128, 256)
        assert cfg['grasps'] == 2
    # the preset plans 14 runs (the full method over 2 seeds); --full-seeds 1 trains the 12 rows, each
    # ResNet-34 at stride 8 with the paper's lr
    assert len(reproduce.planned_runs('paper')) == 14
    runs = reproduce.planned_runs('paper', full_seeds=1)
    assert len(runs) == 12 and sorted(os.listdir(root / 'runs')) == sorted(table1.run_name(*r) for r in runs)
    for T, v, seed in runs:
        rc = json.load(open(root / 'runs' / table1.run_name(T, v, seed) / 'config.json'))
        m, c = rc['model_config'], rc['config']
        assert m['image_size'] == [512, 384] and m['wrist_size'] == [128, 128]
        assert m['blocks'] == [3, 4, 6, 3] and m['widths'] == [4, 8, 16, 32] and m['out_stride'] == 8   # / 16
        assert m['stem_pool'] and m['stem'] == 4 and m['strides'] == [1, 2, 2, 2] and m['D'] == 64
        assert c['width_div'] == 16
        assert (c['preset'], c['model'], c['lr'], c['steps'], c['batch_size']) == ('paper', 'paper', 1e-4, 1, 2)
        assert c['negatives'] == table1.VARIANTS[v].negatives and c['grasp_place'] == table1.VARIANTS[v].grasp_place
        log = (root / 'logs' / 'runs' / (table1.run_name(T, v, seed) + '.train.log')).read_text()
        assert 'training set' in log and 'samples/s, waiting for data' in log, log
    # Table 1: 12 rows, every accuracy a percentage, the paper's numbers beside them
    res = root / 'results'
    rows = [r for r in csv.DictReader(open(res / 'table1.csv')) if r['variant'] in table1.VARIANTS]   # then floors
    assert [(int(r['textures']), r['variant']) for r in rows] == [(t, v) for t in (10, 50) for v in table1.VARIANTS]
    for r in rows:
        assert int(r['seeds']) == 1
        for s in table1.SPLITS:
            assert 0 <= float(r[f'{s}_mean']) <= 100 and 0 < float(r[f'{s}_chance']) < 50
    md = (res / 'table1.md').read_text()
    assert sum(line.startswith(('| 10 | ', '| 50 | ')) and '✓' in line for line in md.splitlines()) == 12
    assert 'random object' in md and 'colour match (' in md and 'untrained encoders (1 seed)' in md
    assert '| 50 | ✓ | ✓ | ✓ | 1 |' in md
    # the figures
    for f in ('table1.png', 'textures.png', 'kitting/fig2_learned_objects_val_unseen.png',
              'kitting/fig2_learned_eq2_val_unseen.png', 'kitting/kitting_failures.png'):
        assert_figure(res / f)
    assert not list(root.glob('runs/*/heatmaps_*.png')) and not list(res.glob('heatmaps_*'))     # --figures none
    # one kitting episode per condition, with the trained paper encoders
    k = json.load(open(res / 'kitting' / 'kitting.json'))
    kc = k['config']
    assert kc['episodes'] == 1 and kc['image_size'] == 512 and kc['wrist_size'] == 128
    assert kc['model_config']['blocks'] == [3, 4, 6, 3]
    assert kc['methods'] == KIT_METHODS and kc['splits'] == ['val_unseen']
    assert list(kc['runs'].values()) == [str(root / 'runs' / table1.run_name(50, table1.FULL_METHOD, 0) / 'ckpt.pt')]
    for cond in ('learned_objects_val_unseen', 'learned_eq2_val_unseen', 'random_val_seen', 'oracle_val_seen'):
        assert len(k['results'][cond]['single']) == 1 and len(k['results'][cond]['multi']) == 1, cond
    assert 'stage times:' in stdout


@pytest.fixture(scope='module')
def quick_root(tmp_path_factory):
    """Quick-size data (256 x 192 bins, 64 px wrist) for every split, and a quick run trained on it."""
    root = tmp_path_factory.mktemp('quick')
    for split in collect.SPLITS:
        collect.main(['--out', str(root / split), '--split', split, '--textures', '10', '--grasps', '2',
                      '--seed', '7', '--workers', '1', '--preset', 'quick', '--quiet'])
    train.main(['--data', str(root / 'train'), '--out', str(root / 'run'), '--preset', 'quick', '--steps', '1',
                '--batch-size', '2', '--precision', 'fp32', '--threads', '1', '--quiet'])
    return root


def split_flags(root):
    return sum((['--' + s.replace('_', '-'), str(root / s)] for s in offline_eval.SPLITS), [])


def test_paper_checkpoint_refused_on_quick_data(paper_root, quick_root):
    root, _ = paper_root
    run = root / 'runs' / table1.run_name(10, table1.FULL_METHOD, 0)
    with pytest.raises(SystemExit, match=r'paper preset\) cannot be evaluated on .*built for \(512, 384\)'):
        offline_eval.main(['--run', str(run), '--no-figures'] + split_flags(quick_root))
    with pytest.raises(SystemExit, match=r'paper preset\) does not fit: --image-size 256 but the checkpoint is '
                                         r'built for 512; --wrist-size 64 .* built for 128'):
        kitting_demo.main(['--run', str(run), '--out', str(quick_root / 'kit'), '--image-size', '256',
                           '--wrist-size', '64', '--episodes', '1'])
    # --resume of a paper run with the quick pipeline's flags names what differs
    with pytest.raises(SystemExit, match=r"different config.*preset: saved 'paper' != given 'quick'"):
        train.main(['--data', json.load(open(run / 'config.json'))['config']['data'], '--out', str(run),
                    '--preset', 'quick', '--steps', '2', '--resume', '--quiet'])


def test_resume_refused_when_the_data_changed_size(paper_root, quick_root, tmp_path):
    """A run resumed on a data folder re-collected at the other preset's sizes, both ways round."""
    import shutil
    root, _ = paper_root
    paper_run = root / 'runs' / table1.run_name(10, table1.FULL_METHOD, 0)
    for src_run, other_data, preset, built in ((paper_run, quick_root / 'train', 'paper', r'\(512, 384\)'),
                                              (quick_root / 'run', root / 'data' / 'train10', 'quick', r'\(256, 192\)')):
        run = tmp_path / f'{preset}_run'
        shutil.copytree(src_run, run)
        cfg = json.load(open(run / 'config.json'))['config']
        data = tmp_path / f'{preset}_data'      # the run's data path, now holding the other preset's samples
        shutil.copytree(other_data, data)
        import torch
        ckpt = torch.load(run / 'ckpt.pt', weights_only=True)
        ckpt['config']['data'], ckpt['config']['out'] = str(data), str(run)
        ckpt['config']['steps'] = ckpt['step'] + 1              # a run stopped one step short
        torch.save(ckpt, run / 'ckpt.pt')
        argv = ['--data', str(data), '--out', str(run), '--preset', preset, '--steps', str(ckpt['step'] + 1),
                '--resume', '--quiet',
                '--negatives', cfg['negatives'], '--batch-size', str(cfg['batch_size']),
                '--precision', cfg['precision'], '--threads', '1', '--width-div', str(cfg['width_div'])]
        with pytest.raises(SystemExit, match=rf'--resume: the checkpoint in .*\({preset} preset\) does not fit '
                                             rf'the data .*built for {built}'):
            train.main(argv)


def test_quick_checkpoint_refused_on_paper_data(paper_root, quick_root):
    root, _ = paper_root
    run = quick_root / 'run'
    paper = {s: root / 'data' / n for s, n in (('train', 'train10'), ('val_train', 'val_train10'),
                                               ('val_seen', 'val_seen'), ('val_unseen', 'val_unseen'))}
    flags = sum((['--' + s.replace('_', '-'), str(p)] for s, p in paper.items()), [])
    with pytest.raises(SystemExit, match=r'quick preset\) cannot be evaluated on .*built for \(256, 192\)'):
        offline_eval.main(['--run', str(run), '--no-figures'] + flags)
    with pytest.raises(SystemExit, match=r'quick preset\) does not fit: --image-size 512 but the checkpoint is '
                                         r'built for 256'):
        kitting_demo.main(['--run', str(run), '--out', str(quick_root / 'kit'), '--image-size', '512',
                           '--episodes', '1'])


# ----------------------------------------------------------------------------- GPUs, round-robin

def test_visible_gpus_follow_cuda_visible_devices(monkeypatch):
    """A job must be handed the ids of CUDA_VISIBLE_DEVICES (physical GPUs), not torch's 0..N-1."""
    import torch
    monkeypatch.setattr(torch.cuda, 'device_count', lambda: 2)
    monkeypatch.setenv('CUDA_VISIBLE_DEVICES', '3,5')
    assert reproduce.visible_gpus() == ['3', '5']
    monkeypatch.delenv('CUDA_VISIBLE_DEVICES')
    assert reproduce.visible_gpus() == ['0', '1']
    monkeypatch.setattr(torch.cuda, 'device_count', lambda: 0)
    monkeypatch.setenv('CUDA_VISIBLE_DEVICES', '3,5')
    assert reproduce.visible_gpus() == []           # no GPU torch can use: the jobs run on the CPU


def test_run_jobs_hands_the_gpus_out_round_robin(tmp_path, monkeypatch):
    """Five jobs, two at a time, on fake GPUs 4 and 6: job i sees GPU i mod 2 alone; with --gpus and no id
    (gpus=[]) a job sees none, and without gpus (the collection) it keeps this process's devices."""
    show = [sys.executable, '-c', 'import os; print(os.environ.get("CUDA_VISIBLE_DEVICES"))']
    logs = [tmp_path / f'job{i}.log' for i in range(5)]
    reproduce.run_jobs([(f'job{i}', show, str(log)) for i, log in enumerate(logs)], 2, 'train', ['4', '6'])
    assert [log.read_text().strip() for log in logs] == ['4', '6', '4', '6', '4']
    reproduce.run_jobs([('cpu', show, str(logs[0]))], 1, 'train', [])
    assert logs[0].read_text().strip() == ''
    monkeypatch.setenv('CUDA_VISIBLE_DEVICES', '9')
    reproduce.run_jobs([('inherit', show, str(logs[0]))], 1, 'collect')
    assert logs[0].read_text().strip() == '9'


def test_reproduce_help_lists_the_paper_flags():
    out = run_script(['reproduce.py', '--help']).stdout
    for flag in ('--train-grasps', '--val-grasps', '--steps', '--episodes', '--batch-size', '--jobs', '--gpus'):
        assert flag in out, flag
