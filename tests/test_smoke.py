"""reproduce.py --preset smoke end to end: it collects, trains the 12 variants, evaluates, builds Table 1
and its figures, runs the kitting demo; a rerun skips everything finished. (`make smoke` adds the table with
the loss as written, --table both, whose plan tests/test_presets.py checks.)"""
import json
import os
import pathlib
import subprocess
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..')
sys.path.insert(0, ROOT)
import table1  # noqa: E402
from conftest import assert_figure  # noqa: E402

TIMEOUT_S = 900   # a hung pipeline fails the test; its speed is measured by `make smoke`, not here
# started in the background right after collection (conftest.py), so it runs beside the unit tests
BACKGROUND = ['reproduce.py', '--preset', 'smoke']


def test_smoke_pipeline(background):
    root, stdout, _ = background.result(TIMEOUT_S)
    root, res = pathlib.Path(root), pathlib.Path(root) / 'results'
    rows, floors = table1.aggregate(table1.load_evals(root / 'runs'))
    assert [(r['textures'], r['variant']) for r in rows] == [(t, v) for t in (10, 50) for v in table1.VARIANTS]
    assert {(t, f) for t, fs in floors.items() for f in fs} == \
        {(t, f) for t in (10, 50) for f in ('random_cell', 'random_object', 'colour', 'strongest', 'untrained')}
    for r in rows + [f for fs in floors.values() for f in fs.values()]:
        assert all(0 <= r['mean'][s] <= 1 for s in table1.SPLITS), r
    for r in rows:
        n = 2 if r['variant'] == table1.FULL_METHOD else 1
        assert r['n'] == n and all((r['std'][s] is not None) == (n > 1) for s in table1.SPLITS), r
        lo, hi = r['ci']['val_unseen']
        assert lo <= r['mean']['val_unseen'] <= hi, r
        assert [r['paper'][s] for s in table1.SPLITS] == list(table1.PAPER[(r['textures'], r['variant'])])
    md = (res / 'table1.md').read_text()
    assert md.count('Full + Gamma + G:P minus colour match') == 4     # two table lines, two check lines
    assert md.count('Full + Gamma + G:P minus the strongest floor') == 2
    assert 'untrained encoders (2 seeds)' in md and '| 50 | ✓ | ✓ | ✓ | 2 |' in md
    for f in ('table1.png', 'heatmaps_tex10_val_unseen.png', 'heatmaps_tex50_val_unseen.png', 'pca_tex10.png',
              'pca_tex50.png'):
        assert_figure(res / f)
    lines = md.splitlines()                              # 12 learned rows and the 10 floors, 10 and 50 textures
    assert len([line for line in lines if line.startswith(('| 10 |', '| 50 |'))]) >= 22
    claims = (res / 'claims.md').read_text().splitlines()             # every claim of the paper's text called
    assert len([c for c in claims if c.startswith('| ') and any(w in c for w in ('confirmed', 'resolved',
                                                                                 'contradicted'))]) == 16
    best = root / 'runs' / table1.run_name(50, table1.FULL_METHOD, 0)
    for f in ('offline_eval.json', 'pca.png', 'loss.png') + tuple(f'heatmaps_{s}.png' for s in table1.SPLITS):
        assert (best / f).exists(), f
    assert (res / 'kitting' / 'kitting.json').exists() and 'stage times:' in stdout
    rc = json.load(open(root / 'reproduce_config.json'))          # the defaults resolved
    assert (rc['preset'], rc['steps'], rc['train_grasps'], rc['val_grasps'], rc['episodes'], rc['table']) == \
        ('smoke', 8, 200, 60, 1, 'ours') and rc['jobs'] >= 1 and len(rc['runs']) == 14

    # Resumable: a rerun trains and evaluates nothing and gives the same table.
    before = (res / 'table1.md').read_text()
    out = subprocess.run([sys.executable, *BACKGROUND, '--root', str(root)], cwd=ROOT, capture_output=True,
                         text=True, timeout=TIMEOUT_S)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert f'{root}/runs: 0 job(s) to run' in out.stdout and 'every run: 0 job(s) to run' in out.stdout, out.stdout
    assert (res / 'table1.md').read_text() == before
