"""offline_eval.py: the Sec. IV-A metric and its chance level on hand-built embeddings and masks."""
import os
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..'))
import model as M  # noqa: E402
import offline_eval as E  # noqa: E402
from dataset import GraspDataset  # noqa: E402

S = 4   # output stride: 3 x 2 cells <-> 12 x 8 px bins; 2 x 2 cells <-> 8 x 8 px wrist


class HandBuiltModel(torch.nn.Module):
    """Stands in for a PixelEmbedder: returns fixed maps for each sample; the sample index is
    written into pixel (0, 0) of I_grasp."""

    def __init__(self, phi_grasp, phi_place, phi_wrist):
        super().__init__()
        self.cfg = M.ModelConfig(out_stride=S)
        self.device_probe = torch.nn.Parameter(torch.zeros(1))   # predict_px reads the model's device
        self.maps = (phi_grasp, phi_place, phi_wrist)

    def forward(self, grasp_rgb, place_rgb, wrist_rgb, autocast=False):
        i = torch.as_tensor(grasp_rgb)[:, 0, 0, 0].long()
        return tuple(m[i] for m in self.maps)


def one_hot_map(n_cells_wh, best_cells):
    """(N, 2, h, w) maps: (1, 1) at best_cells[i], a decoy (1, -1) at cell (0, 0) unless that is the
    best one, zeros elsewhere. With phi_w = (1, 0.5): 1.5 at the best cell, 0.5 at the decoy."""
    w, h = n_cells_wh
    m = torch.zeros(len(best_cells), 2, h, w)
    for i, (x, y) in enumerate(best_cells):
        m[i, :, 0, 0] = torch.tensor([1.0, -1.0])
        m[i, :, y, x] = torch.tensor([1.0, 1.0])
    return m


def hand_built():
    N = 3
    phi_w = torch.zeros(N, 2, 2, 2)
    phi_w[:, :, 1, 1] = torch.tensor([1.0, 0.5])                 # wrist_px (4, 4) -> cell (1, 1)
    phi_g = one_hot_map((3, 2), [(2, 1), (2, 1), (0, 1)])       # argmax -> px (10, 6), (10, 6), (2, 6)
    phi_p = one_hot_map((3, 2), [(0, 0), (1, 0), (2, 0)])       # argmax -> px (2, 2), (6, 2), (10, 2)
    gseg = -np.ones((N, 8, 12), np.int8)
    pseg = -np.ones((N, 8, 12), np.int8)
    gseg[0, 4:8, 8:12] = 3       # hit: the object covers cell (2, 1) and its centre px (10, 6)
    gseg[1, 4:6, 8:10] = 3       # miss: the object covers part of cell (2, 1) but not its centre px (10, 6)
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
def test_accuracy_hand_built(batch_size):
    model, samples = hand_built()
    res = E.evaluate_split(model, samples, batch_size=batch_size, autocast=False)
    assert res['pred_px']['grasp'].tolist() == [[10, 6], [10, 6], [2, 6]]
    assert res['pred_px']['place'].tolist() == [[2, 2], [6, 2], [10, 2]]
    assert res['hits']['grasp'].tolist() == [True, False, True]
    assert res['hits']['place'].tolist() == [True, False, False]
    assert res['grasp'] == pytest.approx(2 / 3)
    assert res['place'] == pytest.approx(1 / 3)
    assert res['mean'] == pytest.approx(0.5)
    assert res['n'] == 3


def test_chance_level_counts_cell_centres_not_pixels():
    _, samples = hand_built()
    # grasp: cell centres on object 3: 1 of 6, 0 of 6 (the object misses every centre), 3 of 6
    ch = E.chance_level(samples['grasp_seg'], samples['object_id'], S)
    assert ch.tolist() == pytest.approx([1 / 6, 0.0, 3 / 6])
    # place: 1, 1 (object 5 does not count), 2 of 6
    ch = E.chance_level(samples['place_seg'], samples['object_id'], S)
    assert ch.tolist() == pytest.approx([1 / 6, 1 / 6, 2 / 6])
    model, samples = hand_built()
    res = E.evaluate_split(model, samples, autocast=False)
    assert res['chance']['grasp'] == pytest.approx(2 / 9)
    assert res['chance']['place'] == pytest.approx(2 / 9)
    assert res['chance']['mean'] == pytest.approx(2 / 9)


def test_hit_rates_mean_of_grasp_and_place_in_the_hits_dtype():
    assert E.hit_rates([True, False, True, True], np.array([0.0, 0.5, 0.5, 0.0])) == \
        {'grasp': 0.75, 'place': 0.25, 'mean': 0.5}
    hits = torch.tensor([True, False, False])                                   # 1/3: fp32 and fp64 differ
    assert E.hit_rates(hits.float().numpy(), hits.float().numpy())['grasp'] == hits.float().mean().item() != 1 / 3
    assert E.hit_rates(hits.numpy(), hits.numpy())['grasp'] == 1 / 3


def test_argmax_and_offline_accuracy_hand_built():
    # map 2x3 cells, stride 4 -> 8x12 px; phi_w matches cell (2, 1) best
    phi_map = torch.zeros(1, 2, 2, 3)
    phi_map[0, :, 1, 2] = torch.tensor([1.0, 1.0])
    phi_map[0, :, 0, 0] = torch.tensor([1.0, -1.0])
    phi_w = torch.tensor([[1.0, 0.5]])
    cell = E.argmax_cell(phi_w, phi_map)
    assert cell.tolist() == [[2, 1]]
    px = M.cell_to_px(cell, 4)
    assert px.tolist() == [[10, 6]]
    seg = -torch.ones(2, 8, 12, dtype=torch.int8)
    seg[0, 4:8, 8:12] = 3                 # the cell (2, 1) lies on object 3
    seg[1, 4:6, 8:10] = 3                 # object covers part of the cell but not its centre px (10, 6)
    hits = E.object_hits(px.expand(2, 2), seg, torch.tensor([3, 3], dtype=torch.int8))
    assert hits.tolist() == [True, False]


def test_chance_level_is_the_accuracy_of_a_random_cell():
    """Over all cells, the mean hit rate of always predicting that cell equals the chance level."""
    rng = np.random.default_rng(0)
    seg = rng.integers(-1, 3, size=(5, 8, 12)).astype(np.int8)
    obj = np.array([0, 1, 2, 0, 1], np.int8)
    rates = []
    for cy in range(2):
        for cx in range(3):
            px = M.cell_to_px(torch.tensor([[cx, cy]] * 5), S)
            rates.append(E.object_hits(px, torch.as_tensor(seg), torch.as_tensor(obj)).float().numpy())
    assert E.chance_level(seg, obj, S) == pytest.approx(np.mean(rates, 0))


def test_evaluate_split_matches_offline_accuracy():
    """Our per-split numbers are offline_accuracy's (train.py's validation), on a random tiny network."""
    torch.manual_seed(0)
    cfg = M.model_config('tiny')
    net = M.PixelEmbedder(cfg).eval()
    (W, H), (w, h) = cfg.image_size, cfg.wrist_size
    rng = np.random.default_rng(1)
    N = 10
    samples = {'grasp_rgb': rng.integers(0, 256, (N, H, W, 3), dtype=np.uint8),
               'place_rgb': rng.integers(0, 256, (N, H, W, 3), dtype=np.uint8),
               'wrist_rgb': rng.integers(0, 256, (N, h, w, 3), dtype=np.uint8),
               'wrist_px': np.array([[w // 2, h // 2]] * N, np.int16),
               'grasp_seg': rng.integers(-1, 2, (N, H, W)).astype(np.int8),
               'place_seg': rng.integers(-1, 2, (N, H, W)).astype(np.int8),
               'object_id': rng.integers(0, 2, N).astype(np.int8)}
    ours = E.evaluate_split(net, samples, batch_size=4, autocast=False)
    ref = E.offline_accuracy(net, samples, batch_size=4, autocast=False)
    assert {k: ours[k] for k in ('grasp', 'place', 'mean')} == pytest.approx(ref)


def test_pca_rgb_shared_basis():
    torch.manual_seed(0)
    maps = torch.randn(2, 8, 4, 5)
    rgb, basis = E.pca_rgb(maps)
    assert rgb.shape == (2, 4, 5, 3) and rgb.min() >= 0 and rgb.max() <= 1
    again, _ = E.pca_rgb(maps[1:], basis)
    assert np.allclose(again[0], rgb[1], atol=1e-6)
    # the first component carries the most variance: a map varying along one direction gets it
    d = torch.randn(8)
    line = d.view(1, 8, 1, 1) * torch.linspace(-1, 1, 20).view(1, 1, 4, 5)
    rgb, _ = E.pca_rgb(line + 1e-4 * torch.randn(1, 8, 4, 5))
    assert np.ptp(rgb[..., 0]) > 0.9


# ----------------------------------------------------------------------------- floors

def test_random_object_one_object_is_certain():
    seg = -np.ones((1, 8, 12), np.int8)
    seg[0, 0:4, 0:4] = 2                                   # one object holding the centre of cell (0, 0)
    assert E.random_object_level(seg, np.array([2]), S).tolist() == [1.0]
    # a random cell is far from certain on the same image: 1 of 6 cells
    assert E.chance_level(seg, np.array([2]), S).tolist() == pytest.approx([1 / 6])


def test_random_object_two_objects_of_known_sizes():
    """Two objects, 1 and 4 cells big: the object is drawn uniformly, so 1/2 for either, whatever
    its size (a random cell would give 1/6 and 4/6); an object that holds no cell centre counts for
    neither the draw nor a hit."""
    seg = -np.ones((3, 8, 12), np.int8)
    seg[:, 0:4, 0:4] = 1                                   # object 1: cell (0, 0)
    seg[:, 4:8, 0:12] = 4                                  # object 4: cells (0..2, 1)
    seg[:, 0:4, 4:8] = 4                                   # ... and cell (1, 0)
    seg[2, 0:2, 8:10] = 7                                  # object 7 misses the centre (10, 2) of cell (2, 0)
    obj = np.array([1, 4, 7])
    assert E.random_object_level(seg, obj, S).tolist() == pytest.approx([0.5, 0.5, 0.0])
    assert E.chance_level(seg, obj, S).tolist() == pytest.approx([1 / 6, 4 / 6, 0.0])


def test_colour_match_finds_the_unique_colour():
    """The wrist pixel is red; the only red cell of each bin image is the answer, the rest is noise
    far from red. The prediction is that cell's centre px, a hit on the object there."""
    rng = np.random.default_rng(0)
    N, H, W = 4, 8, 12
    samples = {'wrist_rgb': np.zeros((N, 8, 8, 3), np.uint8), 'wrist_px': np.array([[4, 4]] * N, np.int16),
               'object_id': np.full(N, 3, np.int8)}
    samples['wrist_rgb'][:, :, :, 0] = 250                 # a red wrist view
    answers = {}
    for name in ('grasp', 'place'):
        rgb = rng.integers(0, 100, (N, H, W, 3)).astype(np.uint8)   # dark noise
        seg = -np.ones((N, H, W), np.int8)
        cells = rng.integers(0, [3, 2], (N, 2))
        for i, (cx, cy) in enumerate(cells):
            rgb[i, cy * S:(cy + 1) * S, cx * S:(cx + 1) * S] = (240, 10, 10)
            seg[i, cy * S:(cy + 1) * S, cx * S:(cx + 1) * S] = 3
        samples[f'{name}_rgb'], samples[f'{name}_seg'] = rgb, seg
        answers[name] = M.cell_to_px(cells, S)
    for pw, pb in ((1, 1), (4, 4)):
        pred_g, pred_p = E.colour_match_px(samples, S, pw, pb)
        assert pred_g.tolist() == answers['grasp'].tolist()
        assert pred_p.tolist() == answers['place'].tolist()
    fl = E.floors(samples, S)
    assert fl['colour']['1x1'] == {'grasp': 1.0, 'place': 1.0, 'mean': 1.0}


def test_box_mean_is_the_mean_of_the_box():
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (2, 9, 11, 3)).astype(np.uint8)
    px = np.array([[5, 4], [0, 0]])
    got = E.box_mean(rgb, 4, px).numpy()                   # (2, 2, 3)
    x, y = 5, 4                                            # box px [x - 2, x + 1] x [y - 2, y + 1]
    want = rgb[:, y - 2:y + 2, x - 2:x + 2].reshape(2, -1, 3).mean(1) / 255
    assert got[:, 0] == pytest.approx(want, abs=1e-6)
    # at the border the box is clipped by replicating the edge
    pad = np.pad(rgb, ((0, 0), (2, 1), (2, 1), (0, 0)), mode='edge')
    assert got[:, 1] == pytest.approx(pad[:, 0:4, 0:4].reshape(2, -1, 3).mean(1) / 255, abs=1e-6)


@pytest.mark.parametrize('p, stride', [(1, 4), (4, 4), (2, 4), (8, 4), (1, 8), (4, 8), (8, 8), (16, 8)])
def test_cell_box_mean_equals_box_mean_at_cell_centres(p, stride):
    rng = np.random.default_rng(p + stride)
    rgb = rng.integers(0, 256, (3, 24, 32, 3)).astype(np.uint8)
    want = E.box_mean(rgb, p, E.cell_centres((24, 32), stride)).numpy()
    got = E.cell_box_mean(rgb, p, stride).numpy()
    assert got.shape == (3, (24 // stride) * (32 // stride), 3)
    assert got == pytest.approx(want, abs=1e-6)


# ----------------------------------------------------------------------------- stronger floors

def bin_sample(cells, wrist, wrist_px):
    """One sample: a 12 x 8 px bin image of 3 x 2 uniform cells (cells: 6 colours or (4, 4, 3) patches,
    row-major), object id k on cell k, for grasp and place alike; `wrist` the wrist image."""
    rgb, seg = np.zeros((1, 8, 12, 3), np.uint8), np.zeros((1, 8, 12), np.int8)
    for k, c in enumerate(cells):
        y, x = divmod(k, 3)
        rgb[0, y * S:(y + 1) * S, x * S:(x + 1) * S] = c
        seg[0, y * S:(y + 1) * S, x * S:(x + 1) * S] = k
    return {'grasp_rgb': rgb, 'place_rgb': rgb, 'grasp_seg': seg, 'place_seg': seg,
            'wrist_rgb': np.asarray(wrist, np.uint8)[None], 'wrist_px': np.array([wrist_px], np.int16)}


def test_chromaticity_is_blind_to_brightness_where_rgb_is_not():
    """The wrist sees (200, 100, 50); the object (cell 5) is the same colour at half the brightness, a
    decoy (cell 0) a different hue close in RGB. RGB takes the decoy, chromaticity the object, also with
    the whole bin image dimmed."""
    c = (200, 100, 50)
    cells = [(200, 110, 40), (128, 128, 128), (128, 128, 128), (128, 128, 128), (128, 128, 128), (100, 50, 25)]
    s = bin_sample(cells, np.full((8, 8, 3), c), (4, 4))
    px = lambda smp, space: E.colour_match_px(smp, S, 1, 1, space=space)[0].tolist()
    assert px(s, 'rgb') == M.cell_to_px(np.array([[0, 0]]), S).tolist()
    assert px(s, 'chroma') == M.cell_to_px(np.array([[2, 1]]), S).tolist()
    dim = dict(s, grasp_rgb=s['grasp_rgb'] // 2, place_rgb=s['place_rgb'] // 2)
    assert px(dim, 'chroma') == px(s, 'chroma')


def test_grey_world_is_blind_to_the_light_colour():
    """Six colours in both images (the wrist's the bin's rolled by a cell, the object T at its wrist px),
    the wrist under a red light (gains 1, .5, .5), the bin under a blue one (.5, .5, 1). In RGB the wrist's
    T equals the bin's B exactly; grey-world divides each light out and finds T."""
    T_, A, B, C, D, E_ = (120, 60, 60), (60, 60, 120), (240, 60, 30), (100, 200, 100), (200, 200, 200), (20, 20, 20)
    cells = np.array([B, A, C, D, E_, T_], float)                  # T on cell 5 = (2, 1)
    bin_cells = cells * (0.5, 0.5, 1.0)
    s = bin_sample(bin_cells.astype(np.uint8), np.zeros((8, 12, 3)), (0, 0))
    wrist = np.roll(s['grasp_rgb'][0].astype(float) / (0.5, 0.5, 1.0), -S, axis=1) * (1.0, 0.5, 0.5)
    s['wrist_rgb'] = wrist.round().astype(np.uint8)[None]          # T now on wrist cell (1, 1): px (6, 6)
    s['wrist_px'] = np.array([[6, 6]], np.int16)
    assert s['wrist_rgb'][0, 6, 6].tolist() == [120, 30, 30] == s['grasp_rgb'][0, 0, 0].tolist()
    px = lambda space: E.colour_match_px(s, S, 1, 1, space=space)[0].tolist()
    assert px('rgb') == M.cell_to_px(np.array([[0, 0]]), S).tolist()              # B
    for space in ('greyworld', 'greyworld_chroma'):
        assert px(space) == M.cell_to_px(np.array([[2, 1]]), S).tolist(), space   # T


def test_histogram_tells_a_checker_from_its_mean_colour():
    """The object (cell 4) is a red/blue checker; cell 0 is uniform in the checker's mean colour, so the
    mean-colour match cannot tell them apart (it takes the first, cell 0); the histograms can."""
    checker = np.zeros((4, 4, 3), np.uint8)
    checker[...] = (250, 10, 10)
    checker[(np.indices((4, 4)).sum(0) % 2) == 1] = (10, 10, 250)
    cells = [(130, 10, 130), (128, 128, 128), (90, 200, 60), (128, 128, 128), checker, (128, 128, 128)]
    wrist = np.tile(checker, (2, 2, 1))                            # (8, 8, 3), the same checker
    s = bin_sample(cells, wrist, (4, 4))
    assert E.colour_match_px(s, S, 4, 4)[0].tolist() == M.cell_to_px(np.array([[0, 0]]), S).tolist()
    for space in E.HIST_SPACES:
        pred = E.histogram_match_px(s, S, [(4, 4), (2, 4)], space)
        assert pred[(4, 4)][0].tolist() == M.cell_to_px(np.array([[1, 1]]), S).tolist()
    # every floor and candidate gives per-sample hits of the right length, and floors() their means
    s['object_id'] = np.array([4], np.int8)
    hits = E.floor_hits(s, S)
    assert set(hits) == {'random_object', *E.CANDIDATE_FLOORS}
    assert set(hits['histogram']) == {f'{sp}:{pw}x{pb}' for sp in E.HIST_SPACES for pw, pb in E.HIST_PATCHES}
    assert all(len(g) == len(p) == 1 for v in hits.values() for g, p in (v.values() if isinstance(v, dict) else [v]))
    fl = E.floors(s, S, hits)
    assert fl['colour']['4x4'] == {'grasp': 0.0, 'place': 0.0, 'mean': 0.0}
    assert fl['random_object']['mean'] == pytest.approx(1 / 6)


def test_chroma_bins_are_blind_to_brightness():
    rgb = np.array([[[[200, 100, 50], [100, 50, 25], [0, 0, 0], [255, 255, 255]]]], np.uint8)
    b = E.colour_bins(rgb, 'chroma')[0, 0].tolist()
    assert b[0] == b[1] and b[2] == 0 and b[3] == 2 * 8 + 2        # r, g = 1/3 -> bin (2, 2)
    assert E.colour_bins(rgb, 'rgb')[0, 0].tolist()[:2] == [3 * 16 + 1 * 4 + 0, 1 * 16 + 0 * 4 + 0]
    x = np.random.default_rng(0).integers(0, 256, (1, 200, 300, 3)).astype(np.int64)   # float32 = integer division
    total = np.maximum(x.sum(-1), 1)
    want = np.minimum(8 * x[..., 0] // total, 7) * 8 + np.minimum(8 * x[..., 1] // total, 7)
    assert (E.colour_bins(x.astype(np.uint8), 'chroma') == want).all()


# ----------------------------------------------------------------------------- the per-sample file

def test_evaluate_run_saves_per_sample_hits_and_episodes(tmp_path, monkeypatch):
    """offline_eval_samples.npz holds, per split, each sample's episode and every method's per-sample
    hit; their means are the numbers of offline_eval.json."""
    import collect
    import table1
    import textures
    import train
    # plain noise for the 210 procedural textures of the four pools and no contact sheets: most of the time.
    # Patched where load_texture reads it (textures._procedural), so the process's cache never holds the
    # noise under a real texture's key.
    monkeypatch.setattr(textures, '_procedural', lambda cls, key, size: np.random.default_rng(
        [(textures.TRAIN_CLASSES + textures.HELDOUT_CLASSES).index(cls), key]).integers(0, 256, (size, size, 3),
                                                                                       dtype=np.uint8))
    monkeypatch.setattr(collect, 'contact_sheet', lambda ds, path: None)
    small = ['--textures', '10', '--grasps', '6', '--image-size', '32', '--wrist-size', '16', '--shard-size', '3',
             '--quiet', '--workers', '1']
    for split in E.SPLITS:
        collect.main(['--out', str(tmp_path / 'data' / (split + '10' if split == 'val_train' else split)),
                      '--split', split] + small)
    run = tmp_path / 'run'
    train.train(train.TrainConfig(data=str(tmp_path / 'data' / 'train'), out=str(run), preset='smoke', quiet=True,
                                  steps=1, batch_size=2, K=8, precision='fp32', threads=1))
    out = E.evaluate_run(str(run), str(tmp_path / 'data'), figures=False, untrained=True)
    per = table1.read_per_sample(str(run / out['per_sample']))
    assert tuple(table1.CANDIDATE_FLOORS) == E.CANDIDATE_FLOORS
    for s in E.SPLITS:
        want = GraspDataset(out['data'][s]).arrays(['episode_seed'])['episode_seed']
        assert per[s]['episode'].tolist() == want.tolist()
        res = out['splits'][s]
        assert per[s]['learned'].mean() == pytest.approx(res['mean'])
        assert per[s]['random_cell'].mean() == pytest.approx(res['chance']['mean'])
        assert per[s]['untrained'].mean() == pytest.approx(res['floors']['untrained']['mean'])
        for floor in E.CANDIDATE_FLOORS:
            for cand, acc in res['floors'][floor].items():
                assert per[s][f'{floor}/{cand}'].mean() == pytest.approx(acc['mean'])


@pytest.mark.parametrize('p, stride', [(4, 4), (8, 4), (2, 4), (8, 8), (16, 8), (4, 8), (12, 8)])
def test_histograms_are_box_means_of_one_hot_bins(p, stride):
    """cell_histograms / point_histograms equal box_mean over the one-hot colour bins, border boxes included
    (edge px repeated)."""
    rng = np.random.default_rng(p * stride)
    rgb = rng.integers(0, 256, (3, 24, 32, 3)).astype(np.uint8)
    bins = E.colour_bins(rgb, 'rgb')
    one_hot = np.eye(E.HIST_BINS, dtype=np.uint8)[bins]                         # (3, 24, 32, bins)
    want = 255 * E.box_mean(one_hot, p, E.cell_centres((24, 32), stride)).numpy()
    assert E.cell_histograms(bins, [p], stride)[p] == pytest.approx(want, abs=1e-5)
    both = E.cell_histograms(bins, [p, 2 * p], stride)              # one block grid for two box sizes
    assert both[p] == pytest.approx(want, abs=1e-5)
    want2 = 255 * E.box_mean(one_hot, 2 * p, E.cell_centres((24, 32), stride)).numpy()
    assert both[2 * p] == pytest.approx(want2, abs=1e-5)
    px = np.array([[0, 0], [31, 23], [13, 7]])
    want = 255 * E.box_mean(one_hot, p, px[:, None]).numpy()[:, 0]
    assert E.point_histograms(bins, p, px) == pytest.approx(want, abs=1e-5)
