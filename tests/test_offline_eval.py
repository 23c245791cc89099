"""offline_eval.py: the Sec. IV-A metric, its chance level and floors on hand-built embeddings and masks."""
import numpy as np
import pytest
import torch

import model as M
import offline_eval as E
from conftest import TINY, assert_figure
from dataset import GraspDataset

S = 4   # output stride: 3 x 2 cells <-> 12 x 8 px bins; 2 x 2 cells <-> 8 x 8 px wrist


class HandBuiltModel(torch.nn.Module):
    """A PixelEmbedder's stand-in: fixed maps per sample, the sample's index in px (0, 0) of I_grasp."""

    def __init__(self, *maps):
        super().__init__()
        self.cfg, self.maps = M.ModelConfig(out_stride=S), maps
        self.device_probe = torch.nn.Parameter(torch.zeros(1))   # predict_px reads the model's device

    def forward(self, grasp_rgb, place_rgb, wrist_rgb, autocast=False):
        return tuple(m[torch.as_tensor(grasp_rgb)[:, 0, 0, 0].long()] for m in self.maps)


def hand_built():
    """3 samples: phi_w (1, 0.5) at wrist cell (1, 1), bin maps (1, 1) at the best cell, (1, -1) at (0, 0)."""
    N = 3
    phi_w = torch.zeros(N, 2, 2, 2)
    phi_w[:, :, 1, 1] = torch.tensor([1.0, 0.5])                 # wrist_px (4, 4) -> cell (1, 1)
    phi_g, phi_p = torch.zeros(N, 2, 2, 3), torch.zeros(N, 2, 2, 3)
    phi_g[:, :, 0, 0] = phi_p[:, :, 0, 0] = torch.tensor([1.0, -1.0])
    for i, ((xg, yg), (xp, yp)) in enumerate(zip([(2, 1), (2, 1), (0, 1)], [(0, 0), (1, 0), (2, 0)])):
        phi_g[i, :, yg, xg] = phi_p[i, :, yp, xp] = torch.tensor([1.0, 1.0])
    gseg, pseg = -np.ones((N, 8, 12), np.int8), -np.ones((N, 8, 12), np.int8)
    gseg[0, 4:8, 8:12] = 3       # hit: the object covers cell (2, 1) and its centre px (10, 6)
    gseg[1, 4:6, 8:10] = 3       # miss: the object covers part of cell (2, 1) but not its centre px
    gseg[2, 4:8, :] = 3          # hit
    pseg[0, 0:4, 0:4] = 3        # hit
    pseg[1, 0:4, 4:8] = 5        # miss: the argmax px (6, 2) is on another object
    pseg[1, 4:8, 0:4] = 3
    pseg[2, 0:8, 0:4] = 3        # miss: the argmax px (10, 2) is background
    grasp_rgb = np.zeros((N, 8, 12, 3), np.uint8)
    grasp_rgb[:, 0, 0, 0] = np.arange(N)
    samples = {'grasp_rgb': grasp_rgb, 'place_rgb': np.zeros((N, 8, 12, 3), np.uint8),
               'wrist_rgb': np.zeros((N, 8, 8, 3), np.uint8), 'wrist_px': np.array([[4, 4]] * N, np.int16),
               'grasp_seg': gseg, 'place_seg': pseg, 'object_id': np.array([3, 3, 3], np.int8)}
    return HandBuiltModel(phi_g, phi_p, phi_w), samples


@pytest.mark.parametrize('batch_size', [1, 64])
def test_accuracy_chance_and_random_object_hand_built(batch_size):
    model, samples = hand_built()
    res = E.evaluate_split(model, samples, batch_size=batch_size, autocast=False)
    assert res['pred_px']['grasp'].tolist() == [[10, 6], [10, 6], [2, 6]]
    assert res['pred_px']['place'].tolist() == [[2, 2], [6, 2], [10, 2]]
    assert res['hits']['grasp'].tolist() == [True, False, True]
    assert res['hits']['place'].tolist() == [True, False, False]
    assert (res['n'], res['grasp'], res['place'], res['mean']) == (3, 2 / 3, 1 / 3, 0.5)
    # train.py's validation metric: the same hits, their rates in fp32 (1/3 in fp32 is not 1/3)
    third = float(np.float32(1) / np.float32(3))
    want = {'grasp': 2 * third, 'place': third, 'mean': 1.5 * third}
    assert E.offline_accuracy(model, samples, batch_size) == want
    # chance counts cell centres, not px: grasp 1, 0 (no centre on it), 3 of 6; place 1, 1 (not 5), 2 of 6
    chance = [E.chance_level(samples[f'{n}_seg'], samples['object_id'], S) for n in ('grasp', 'place')]
    assert np.allclose(chance, [[1 / 6, 0, 3 / 6], [1 / 6, 1 / 6, 2 / 6]])
    assert res['chance'] == pytest.approx({'grasp': 2 / 9, 'place': 2 / 9, 'mean': 2 / 9})
    # a random object: objects of 1 and 4 cells 1/2 each; one holding no cell centre counts for nothing
    seg = -np.ones((4, 8, 12), np.int8)
    seg[:3, 0:4, 0:4] = 1                                  # object 1: cell (0, 0)
    seg[:3, 4:8, 0:12] = 4                                 # object 4: cells (0..2, 1)
    seg[:3, 0:4, 4:8] = 4                                  # ... and cell (1, 0)
    seg[2, 0:2, 8:10] = 7                                  # object 7 misses the centre (10, 2) of cell (2, 0)
    seg[3, 0:4, 0:4] = 2
    obj = np.array([1, 4, 7, 2])
    assert E.random_object_level(seg, obj, S).tolist() == pytest.approx([0.5, 0.5, 0.0, 1.0])
    assert E.chance_level(seg, obj, S).tolist() == pytest.approx([1 / 6, 4 / 6, 0.0, 1 / 6])


def test_pca_rgb_shared_basis():
    torch.manual_seed(0)
    maps = torch.randn(2, 8, 4, 5)
    rgb, basis = E.pca_rgb(maps)
    assert rgb.shape == (2, 4, 5, 3) and rgb.min() >= 0 and rgb.max() <= 1
    assert np.allclose(E.pca_rgb(maps[1:], basis)[0][0], rgb[1], atol=1e-6)
    # the first component carries the most variance: a map varying along one direction gets it
    line = torch.randn(8).view(1, 8, 1, 1) * torch.linspace(-1, 1, 20).view(1, 1, 4, 5)
    assert np.ptp(E.pca_rgb(line + 1e-4 * torch.randn(1, 8, 4, 5))[0][..., 0]) > 0.9


@pytest.mark.parametrize('p, stride', [(1, 4), (2, 4), (4, 4), (8, 4), (1, 8), (4, 8), (8, 8), (12, 8),
                                       (16, 8)])
def test_box_means_and_histograms(p, stride):
    """box_mean (the edge repeated at the border) and cell_box_mean, cell_ and point_histograms by it."""
    rgb = np.random.default_rng(p * stride).integers(0, 256, (3, 24, 32, 3)).astype(np.uint8)
    pad = np.pad(rgb, ((0, 0), (p // 2, p), (p // 2, p), (0, 0)), mode='edge')
    got = E.box_mean(rgb, p, np.array([[5, 4], [0, 0]])).numpy()
    for k, (x, y) in enumerate(((5, 4), (0, 0))):       # box px [x - p // 2, x - p // 2 + p) in each axis
        assert got[:, k] == pytest.approx(pad[:, y:y + p, x:x + p].reshape(3, -1, 3).mean(1) / 255, abs=1e-6)
    centres = E.cell_centres((24, 32), stride)
    want = E.box_mean(rgb, p, centres).numpy()
    assert E.cell_box_mean(rgb, p, stride).numpy() == pytest.approx(want, abs=1e-6)
    bins = E.colour_bins(rgb, 'rgb')
    one_hot = np.eye(E.HIST_BINS, dtype=np.uint8)[bins]                         # (3, 24, 32, bins)
    both = E.cell_histograms(bins, [p, 2 * p], stride)
    for q in (p, 2 * p):
        assert both[q] == pytest.approx(255 * E.box_mean(one_hot, q, centres).numpy(), abs=1e-5)
    px = np.array([[0, 0], [31, 23], [13, 7]])
    want = 255 * E.box_mean(one_hot, p, px[:, None]).numpy()[:, 0]
    assert E.point_histograms(bins, p, px) == pytest.approx(want, abs=1e-5)


def bin_sample(cells, wrist, wrist_px):
    """One sample: a 12 x 8 px bin of 3 x 2 uniform cells (row-major), object k on cell k; `wrist`."""
    rgb, seg = np.zeros((1, 8, 12, 3), np.uint8), np.zeros((1, 8, 12), np.int8)
    for k, c in enumerate(cells):
        y, x = divmod(k, 3)
        rgb[0, y * S:(y + 1) * S, x * S:(x + 1) * S] = c
        seg[0, y * S:(y + 1) * S, x * S:(x + 1) * S] = k
    return {'grasp_rgb': rgb, 'place_rgb': rgb, 'grasp_seg': seg, 'place_seg': seg,
            'wrist_rgb': np.asarray(wrist, np.uint8)[None], 'wrist_px': np.array([wrist_px], np.int16)}


def cell(x, y):
    return M.cell_to_px(np.array([[x, y]]), S).tolist()


def test_normalised_colours_are_blind_to_the_light():
    """Chromaticity finds the object at half brightness, RGB a decoy; grey-world undoes a coloured light."""
    wrist = np.full((8, 8, 3), (200, 100, 50))
    s = bin_sample([(200, 110, 40)] + [(128, 128, 128)] * 4 + [(100, 50, 25)], wrist, (4, 4))
    px = lambda smp, space: E.colour_match_px(smp, S, 1, 1, space=space)[0].tolist()
    assert px(s, 'rgb') == cell(0, 0) and px(s, 'chroma') == cell(2, 1)
    assert px(dict(s, grasp_rgb=s['grasp_rgb'] // 2, place_rgb=s['place_rgb'] // 2), 'chroma') == cell(2, 1)
    # six colours in both images (the wrist's the bin's rolled by a cell), the wrist under a red light,
    # the bin under a blue one: the wrist's T equals the bin's B in RGB
    cells = np.array([(240, 60, 30), (60, 60, 120), (100, 200, 100), (200, 200, 200), (20, 20, 20),
                      (120, 60, 60)])
    s = bin_sample((cells * (0.5, 0.5, 1.0)).astype(np.uint8), np.zeros((8, 12, 3)), (6, 6))   # T on (2, 1)
    wrist = np.roll(s['grasp_rgb'][0].astype(float) / (0.5, 0.5, 1.0), -S, axis=1) * (1.0, 0.5, 0.5)
    s['wrist_rgb'] = wrist.round().astype(np.uint8)[None]          # T now on wrist cell (1, 1): px (6, 6)
    assert s['wrist_rgb'][0, 6, 6].tolist() == [120, 30, 30] == s['grasp_rgb'][0, 0, 0].tolist()
    assert px(s, 'rgb') == cell(0, 0)
    assert px(s, 'greyworld') == px(s, 'greyworld_chroma') == cell(2, 1)


def test_histogram_tells_a_checker_from_its_mean_colour_and_the_colour_bins():
    """A red/blue checker (cell 4) against its mean colour (cell 0); every floor's hits and their means."""
    checker = np.zeros((4, 4, 3), np.uint8)
    checker[...] = (250, 10, 10)
    checker[(np.indices((4, 4)).sum(0) % 2) == 1] = (10, 10, 250)
    grey = (128, 128, 128)
    s = bin_sample([(130, 10, 130), grey, (90, 200, 60), grey, checker, grey], np.tile(checker, (2, 2, 1)),
                   (4, 4))
    assert E.colour_match_px(s, S, 4, 4)[0].tolist() == cell(0, 0)
    for space in E.HIST_SPACES:
        assert E.histogram_match_px(s, S, [(4, 4), (2, 4)], space)[(4, 4)][0].tolist() == cell(1, 1)
    s['object_id'] = np.array([4], np.int8)
    hits = E.floor_hits(s, S)
    assert set(hits) == {'random_object', *E.CANDIDATE_FLOORS}
    assert set(hits['histogram']) == {f'{sp}:{pw}x{pb}' for sp in E.HIST_SPACES for pw, pb in E.HIST_PATCHES}
    assert all(len(g) == len(p) == 1 for v in hits.values()
               for g, p in (v.values() if isinstance(v, dict) else [v]))
    fl = E.floors(s, S, hits)
    assert fl['colour']['4x4'] == {'grasp': 0.0, 'place': 0.0, 'mean': 0.0}
    assert fl['random_object']['mean'] == pytest.approx(1 / 6)
    x = np.random.default_rng(0).integers(0, 256, (1, 200, 300, 3))
    x[0, 0, :4] = [[200, 100, 50], [100, 50, 25], [0, 0, 0], [255, 255, 255]]
    b = E.colour_bins(x.astype(np.uint8), 'chroma')
    assert b[0, 0, 0] == b[0, 0, 1] and b[0, 0, 2] == 0 and b[0, 0, 3] == 2 * 8 + 2   # blind to brightness
    total = np.maximum(x.sum(-1), 1)
    assert (b == np.minimum(8 * x[..., 0] // total, 7) * 8 + np.minimum(8 * x[..., 1] // total, 7)).all()
    assert E.colour_bins(x.astype(np.uint8), 'rgb')[0, 0, :2].tolist() == [3 * 16 + 1 * 4, 1 * 16]


def test_evaluate_run_writes_per_sample_hits_and_figures(tmp_path, monkeypatch):
    """offline_eval_samples.npz: each sample's episode and each method's hit, their means the json's."""
    import collect
    import table1
    import textures
    import train
    # plain noise for the procedural textures, patched where load_texture reads it (so no cache keeps it)
    classes = textures.TRAIN_CLASSES + textures.HELDOUT_CLASSES
    monkeypatch.setattr(textures, '_procedural', lambda cls, key, size: np.random.default_rng(
        [classes.index(cls), key]).integers(0, 256, (size, size, 3), dtype=np.uint8))
    monkeypatch.setattr(collect, 'contact_sheet', lambda ds, path: None)
    data, run = tmp_path / 'data', tmp_path / 'run'
    for split in E.SPLITS:
        out = data / (split + '10' if split == 'val_train' else split)
        collect.main(['--out', str(out), '--split', split, '--grasps', '6', '--workers', '1', *TINY])
    train.main(['--data', str(data / 'train'), '--out', str(run), '--preset', 'smoke', '--quiet', '--steps',
                '1', '--batch-size', '2', '--K', '8', '--precision', 'fp32', '--threads', '1'])
    out = E.evaluate_run(str(run), str(data), n_fig=2, untrained=True)
    for f in [f'heatmaps_{s}.png' for s in E.SPLITS] + ['pca.png']:
        assert_figure(run / f)
    per = table1.read_per_sample(str(run / out['per_sample']))
    assert tuple(table1.CANDIDATE_FLOORS) == E.CANDIDATE_FLOORS
    for s in E.SPLITS:
        episodes = GraspDataset(out['data'][s]).arrays(['episode_seed'])['episode_seed']
        assert (per[s]['episode'] == episodes).all()
        res = out['splits'][s]
        assert per[s]['learned'].mean() == pytest.approx(res['mean'])
        assert per[s]['random_cell'].mean() == pytest.approx(res['chance']['mean'])
        assert per[s]['untrained'].mean() == pytest.approx(res['floors']['untrained']['mean'])
        for floor in E.CANDIDATE_FLOORS:
            for cand, acc in res['floors'][floor].items():
                assert per[s][f'{floor}/{cand}'].mean() == pytest.approx(acc['mean'])
