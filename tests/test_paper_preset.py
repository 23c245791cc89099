"""The paper preset at a tiny size: reproduce.py --preset paper end to end on the CPU (512 px bins, 128 px
wrist, ResNet-34 at stride 8, lr 1e-4), the refusal of checkpoints of the other preset's sizes, and the GPU
of each job of reproduce.py --jobs (fake GPU ids)."""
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
from conftest import assert_figure  # noqa: E402

# Only the sizes are overridden: batch 2 (not 32) keeps the batch structure and BatchNorm over a batch at a
# fraction of ResNet-34's CPU cost; --width-div 16 keeps its depth, strides and stem at a 16th of its channels;
# no figures, four kitting methods and one seed of the full method: the smoke pipeline covers the rest.
KIT_METHODS = ['random', 'learned_eq2', 'learned_objects', 'oracle']
TINY = ['--train-grasps', '2', '--val-grasps', '2', '--steps', '1', '--batch-size', '2', '--episodes', '1',
        '--figures', 'none', '--width-div', '16', '--kit-methods', *KIT_METHODS, '--full-seeds', '1']
LIMIT_S = 3600      # a safety net, not a budget (niced on a shared 2-core host it took past 30 min)
# started in the background right after collection (conftest.py), so it runs beside the unit tests
BACKGROUND = ['reproduce.py', '--preset', 'paper', '--jobs', '2'] + TINY


@pytest.fixture(scope='module')
def paper_root(background):
    root, stdout, seconds = background.result(LIMIT_S)
    print(f'\nreproduce.py --preset paper (tiny sizes): {seconds:.0f} s')
    return pathlib.Path(root), stdout


def test_paper_preset_end_to_end(paper_root):
    root, stdout = paper_root
    for name in reproduce.DATASETS:
        cfg = json.load(open(root / 'data' / name / 'config.json'))
        assert (cfg['preset'], cfg['image_size'], cfg['wrist_size'], cfg['texture_size']) == ('paper', 512, 128, 256)
        assert cfg['grasps'] == 2
    # 14 runs planned (the full method over 2 seeds); --full-seeds 1: the 12 rows, ResNet-34 at the paper's lr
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
    # Table 1: 12 rows of one seed (the smoke pipeline checks the table's content)
    res = root / 'results'
    rows, _ = table1.aggregate(table1.load_evals(root / 'runs'))
    assert [(r['textures'], r['variant'], r['n']) for r in rows] == \
        [(t, v, 1) for t in (10, 50) for v in table1.VARIANTS]
    md = (res / 'table1.md').read_text()
    assert 'untrained encoders (1 seed)' in md and '| 50 | ✓ | ✓ | ✓ | 1 |' in md
    for f in ('table1.png', 'textures.png', 'kitting/fig2_learned_objects_val_unseen.png',
              'kitting/fig2_learned_eq2_val_unseen.png', 'kitting/kitting_failures.png'):
        assert_figure(res / f)
    assert not list(root.glob('runs/*/heatmaps_*.png')) and not list(res.glob('heatmaps_*'))     # --figures none
    k = json.load(open(res / 'kitting' / 'kitting.json'))      # one episode a condition, the paper encoders
    kc = k['config']
    assert (kc['episodes'], kc['image_size'], kc['wrist_size'], kc['model_config']['blocks']) == (1, 512, 128,
                                                                                              [3, 4, 6, 3])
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


def test_a_checkpoint_is_refused_on_the_other_presets_data(paper_root, quick_root, tmp_path):
    """offline_eval.py, kitting_demo.py and train.py --resume refuse a paper checkpoint on quick-size data and
    a quick one on paper-size data, naming the sizes."""
    import shutil
    import torch
    root, _ = paper_root
    paper_run = root / 'runs' / table1.run_name(10, table1.FULL_METHOD, 0)
    paper_data = dict(zip(offline_eval.SPLITS, (root / 'data' / n for n in ('train10', 'val_train10', 'val_seen',
                                                                              'val_unseen'))))
    quick_data = {s: quick_root / s for s in offline_eval.SPLITS}
    for run, data, preset, built, other in ((paper_run, quick_data, 'paper', (512, 384), (256, 64)),
                                            (quick_root / 'run', paper_data, 'quick', (256, 192), (512, 128))):
        flags = sum((['--' + s.replace('_', '-'), str(p)] for s, p in data.items()), [])
        with pytest.raises(SystemExit, match=rf'{preset} preset\) cannot be evaluated on .*built for \({built[0]}, '):
            offline_eval.main(['--run', str(run), '--no-figures'] + flags)
        with pytest.raises(SystemExit, match=rf'{preset} preset\) does not fit: --image-size {other[0]} but the '
                                             rf'checkpoint is built for {built[0]}'):
            kitting_demo.main(['--run', str(run), '--out', str(tmp_path / 'kit'), '--image-size', str(other[0]),
                               '--wrist-size', str(other[1]), '--episodes', '1'])
        copy, moved = tmp_path / f'{preset}_run', tmp_path / f'{preset}_data'   # the run's data path, re-collected
        shutil.copytree(run, copy)
        shutil.copytree(data['train'], moved)
        ckpt = torch.load(copy / 'ckpt.pt', weights_only=True)
        cfg = ckpt['config']
        cfg.update(data=str(moved), out=str(copy), steps=ckpt['step'] + 1)         # a run stopped one step short
        torch.save(ckpt, copy / 'ckpt.pt')
        argv = ['--data', str(moved), '--out', str(copy), '--preset', preset, '--steps', str(cfg['steps']),
                '--resume', '--quiet', '--negatives', cfg['negatives'], '--batch-size', str(cfg['batch_size']),
                '--precision', cfg['precision'], '--threads', '1', '--width-div', str(cfg['width_div'])]
        with pytest.raises(train.InputError, match=rf'--resume: the checkpoint in .*\({preset} preset\) does not fit '
                                             rf'the data .*built for \({built[0]}, {built[1]}\)'):
            train.main(argv)
    with pytest.raises(train.InputError, match=r"different config.*preset: saved 'paper' != given 'quick'"):
        train.main(['--data', str(paper_data['train']), '--out', str(paper_run), '--preset', 'quick', '--steps', '2',
                    '--resume', '--quiet'])


# ----------------------------------------------------------------------------- GPUs, round-robin

def test_jobs_are_handed_the_gpus_round_robin(tmp_path, monkeypatch):
    """A job is handed the ids of CUDA_VISIBLE_DEVICES (physical GPUs), not torch's 0..N-1. Five jobs, two at a
    time, on fake GPUs 4 and 6: job i sees GPU i mod 2 alone; with --gpus and no id (gpus=[]) a job sees none,
    and without gpus (the collection) it keeps this process's devices."""
    import torch
    monkeypatch.setattr(torch.cuda, 'device_count', lambda: 2)
    monkeypatch.setenv('CUDA_VISIBLE_DEVICES', '3,5')
    assert reproduce.visible_gpus() == ['3', '5']
    monkeypatch.delenv('CUDA_VISIBLE_DEVICES')
    assert reproduce.visible_gpus() == ['0', '1']
    monkeypatch.setattr(torch.cuda, 'device_count', lambda: 0)
    monkeypatch.setenv('CUDA_VISIBLE_DEVICES', '9')
    assert reproduce.visible_gpus() == []           # no GPU torch can use: the jobs run on the CPU
    show = [sys.executable, '-c', 'import os; print(os.environ.get("CUDA_VISIBLE_DEVICES"))']
    logs = [tmp_path / f'job{i}.log' for i in range(5)]
    reproduce.run_jobs([(f'job{i}', show, str(log)) for i, log in enumerate(logs)], 2, 'train', ['4', '6'])
    assert [log.read_text().strip() for log in logs] == ['4', '6', '4', '6', '4']
    reproduce.run_jobs([('cpu', show, str(logs[0]))], 1, 'train', [])
    reproduce.run_jobs([('inherit', show, str(logs[1]))], 1, 'collect')
    assert [log.read_text().strip() for log in logs[:2]] == ['', '9']
