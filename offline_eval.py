"""Offline evaluation of a trained run (Sec. IV-A, the numbers of Table I).

    python offline_eval.py --run runs/quick/runs/tex50_full_gamma_gp_s0 --data runs/quick/data

The grasp prediction is the cell of Phi_B(I_grasp) with the largest dot product with phi_w (Phi_W(I_wrist)
at the wrist centre), at its centre px; a success if that px lies on the moved object in grasp_seg; the same
for I_place. We report grasp and place accuracy and their mean (the paper's number) on the four columns of
Table I, beside training-free floors and, with --untrained, the untrained encoders. Writes
RUN/offline_eval.json, RUN/offline_eval_samples.npz (per-sample hits and episodes, for table1.py's
intervals), RUN/heatmaps_<split>.png and RUN/pca.png, and prints a summary.
"""
import math
import os
import sys
import time
from argparse import RawDescriptionHelpFormatter

import numpy as np
import torch
import torch.nn.functional as F

import model as M
from dataset import GraspDataset, write_npz
from presets import PRESETS, SPLIT_TITLES, SPLITS        # the columns of Table I
from table1 import val_train_choice
from train import checkpoint_digest, load_checkpoint
from util import (ArgParser, InputError, image_wh, memo, positive_int, pyplot, run_main, save_figure,
                  thread_count, use_bf16, write_json)

EVAL_KEYS = ('grasp_rgb', 'place_rgb', 'wrist_rgb', 'grasp_seg', 'place_seg', 'grasp_px', 'place_px',
             'wrist_px', 'object_id', 'episode_seed')
SUBSET_SEED = 0    # which samples of the training set form the Train column
MAX_SAMPLES = PRESETS['quick']['collect']['val_grasps']    # samples per split: the quick preset's val sets
PER_SAMPLE_NAME = 'offline_eval_samples.npz'    # beside offline_eval.json: per-sample hits and episodes


# ----------------------------------------------------------------------------- data

def load_samples(path, max_n=MAX_SAMPLES, seed=SUBSET_SEED, cache=None):
    """Up to max_n samples of a dataset as {key: (N, ...) array}; a larger set gives a seeded subset (sorted
    indices), the same for every run of that set. cache: see util.memo."""
    def load():
        ds = GraspDataset(path, max_cached_shards=2)    # sorted indices visit each shard once
        if len(ds) <= max_n:
            return ds.arrays(EVAL_KEYS)
        idx = np.sort(np.random.default_rng(seed).choice(len(ds), max_n, replace=False))
        items = [ds[int(i)] for i in idx]
        return {k: np.stack([s[k] for s in items]) for k in EVAL_KEYS}
    return memo(cache, (os.path.realpath(path), max_n, seed), load)


def split_paths(run_cfg, data_root, overrides):
    """{split: dataset folder} for a run (its own training set and the three validation sets), and the
    training set's texture count; each checked to be of its column's split."""
    recorded = run_cfg['data']
    if data_root and not os.path.isdir(recorded):   # a run made from another working directory
        recorded = os.path.join(data_root, os.path.basename(os.path.normpath(recorded)))
    train = overrides.get('train') or recorded
    textures = GraspDataset(train).meta['textures']
    if train != recorded and os.path.isdir(recorded) and GraspDataset(recorded).meta['textures'] != textures:
        raise InputError(f'{train}: a {textures}-texture training set, but the run trained on '
                         f'{GraspDataset(recorded).meta["textures"]} textures ({recorded}). '
                         f'Pass the run\'s own training set as --train.')
    paths = {'train': train}
    if data_root:
        paths.update(val_train=os.path.join(data_root, f'val_train{textures}'),
                     **{s: os.path.join(data_root, s) for s in ('val_seen', 'val_unseen')})
    paths.update({k: v for k, v in overrides.items() if v})
    missing = [s for s in SPLITS if s not in paths]
    if missing:
        raise SystemExit(f'offline_eval.py: no dataset for {missing}; pass --data ROOT/data or '
                         f'--{missing[0].replace("_", "-")}')
    for s in SPLITS:      # a column fed another split would score the wrong (or the training) samples
        meta = GraspDataset(paths[s]).meta
        got = meta.get('split', s)
        if got != s:
            raise InputError(f'{paths[s]}: a {got} dataset given for the {SPLIT_TITLES[s]} column; pass one '
                             f'collected with collect.py --split {s}.')
        if s == 'val_train' and meta.get('textures') != textures:   # Val Train is the training pool's
            raise InputError(f'{paths[s]}: a Val Train set of {meta.get("textures")} textures, but the run '
                             f'trained on {textures} ({train}). Pass val_train{textures}, collected with '
                             f'collect.py --split val_train --textures {textures}.')
    return paths, textures


# ----------------------------------------------------------------------------- the metric (Sec. IV-A)

def argmax_cell(phi_w, phi_map):
    """Cell (x, y) of phi_map (B, D, h, w) with the largest dot product with phi_w (B, D) -> (B, 2)."""
    s = torch.einsum('bd,bdhw->bhw', phi_w, phi_map).flatten(1)   # (B, h*w)
    return M.flat_to_cell(s.argmax(1), phi_map.shape[3])


def object_hits(pred_px, seg, object_id):
    """Offline success (Sec. IV-A): is image px pred_px (N, 2) on object_id (N,) in seg (N, H, W)?"""
    return seg[torch.arange(seg.shape[0]), pred_px[:, 1], pred_px[:, 0]] == object_id


def sample_hits(samples, pred_g, pred_p):
    """object_hits of grasp and place px (N, 2) on the samples' masks -> two (N,) bool arrays."""
    obj = torch.as_tensor(samples['object_id'])
    return tuple(object_hits(px, torch.as_tensor(samples[f'{n}_seg']), obj).numpy()
                 for n, px in (('grasp', pred_g), ('place', pred_p)))


@torch.no_grad()
def embed(model, samples, autocast=True):
    """phi_grasp, phi_place (n, D, h, w), the phi_wrist map and phi_w (n, D) of n samples, on the device."""
    phi_g, phi_p, phi_wm = model(samples['grasp_rgb'], samples['place_rgb'], samples['wrist_rgb'], autocast)
    return phi_g, phi_p, phi_wm, M.phi_w_at(phi_wm, samples['wrist_px'], model.cfg.out_stride)


@torch.no_grad()
def predict_px(model, samples, batch_size=64, autocast=False):
    """Predicted grasp and place px (N, 2) each: the argmax_cell of phi_w over each bin map."""
    was_training, s = model.training, model.cfg.out_stride
    model.eval()
    out_g, out_p = [], []
    for i in range(0, len(samples['grasp_rgb']), batch_size):
        b = {k: samples[k][i:i + batch_size] for k in ('grasp_rgb', 'place_rgb', 'wrist_rgb', 'wrist_px')}
        phi_g, phi_p, _, phi_w = embed(model, b, autocast)
        out_g.append(M.cell_to_px(argmax_cell(phi_w, phi_g), s).cpu())
        out_p.append(M.cell_to_px(argmax_cell(phi_w, phi_p), s).cpu())
    model.train(was_training)
    return torch.cat(out_g), torch.cat(out_p)


def hit_rates(hit_grasp, hit_place):
    """{'grasp', 'place', 'mean'}: the hit rates (np.mean: fp32 for fp32 hits) and their mean (Table I's)."""
    g, p = float(np.mean(hit_grasp)), float(np.mean(hit_place))
    return {'grasp': g, 'place': p, 'mean': (g + p) / 2}


def offline_accuracy(model, samples, batch_size=64, autocast=False):
    """Offline accuracy of Sec. IV-A (train.py's validation): hit_rates of the fp32 hits."""
    hits = sample_hits(samples, *predict_px(model, samples, batch_size, autocast))
    return hit_rates(*(h.astype(np.float32) for h in hits))


def evaluate_split(model, samples, batch_size=64, autocast=True):
    """Sec. IV-A on one split: grasp, place and mean accuracy, per-sample hits, and the chance levels."""
    pred_g, pred_p = predict_px(model, samples, batch_size, autocast)              # (N, 2) image px
    hit_g, hit_p = sample_hits(samples, pred_g, pred_p)
    chance = tuple(chance_level(samples[f'{n}_seg'], samples['object_id'], model.cfg.out_stride)
                   for n in ('grasp', 'place'))                                      # (N,) each
    return {'n': int(len(hit_g)), **hit_rates(hit_g, hit_p), 'chance': hit_rates(*chance),
            'chance_per_sample': chance, 'hits': {'grasp': hit_g, 'place': hit_p},
            'pred_px': {'grasp': pred_g.numpy(), 'place': pred_p.numpy()}}


# ----------------------------------------------------------------------------- the floors

def cell_centres(seg_hw, stride):
    """Centre px (h*w, 2) of every cell of a map over (H, W) images, row-major, by model.cell_to_px."""
    h, w = seg_hw[0] // stride, seg_hw[1] // stride
    return M.cell_to_px(M.flat_to_cell(torch.arange(h * w), w).numpy(), stride)


def _ids_at_centres(seg, stride):
    """The object id (N, h*w) of seg (N, H, W) at every cell's centre px."""
    px = cell_centres(seg.shape[1:], stride)
    return seg[:, px[:, 1], px[:, 0]]


def chance_level(seg, object_id, stride):
    """Expected accuracy (N,) of a uniformly random cell: the fraction of cell centres on the object."""
    return (_ids_at_centres(seg, stride) == np.asarray(object_id).reshape(len(seg), 1)).mean(1)


def random_object_level(seg, object_id, stride):
    """Expected accuracy (N,) of a uniformly random object of the image (one holding a cell centre), then a
    random cell of it: 1 / (number of such objects) if the moved object is one, else 0."""
    out = np.zeros(len(seg))
    for i, (ids, obj) in enumerate(zip(_ids_at_centres(seg, stride), np.asarray(object_id).reshape(-1))):
        present = np.unique(ids[ids >= 0])
        out[i] = (1.0 / len(present)) if obj in present else 0.0
    return out


# Note: our floors, not the paper's. Nearest mean colour, over candidate patch sizes (px), wrist patch x
# bin patch; table1.py reports the pair that is best on Val Train.
COLOUR_PATCHES = ((1, 1), (4, 4), (8, 4), (8, 8), (16, 4), (16, 8))
# Note: illumination-normalised colour (sim.random_light draws the light's colour and brightness per image).
# 'chroma': the chromaticity (r, g) = (R, G) / (R + G + B) of a patch's mean colour, blind to a brightness
# scale; 'greyworld': each channel divided by the image's mean of that channel, blind to a per-channel gain
# where the two images hold the same mix of colours; 'greyworld_chroma': both. Patches chosen as above.
NORMALISED = ('chroma', 'greyworld', 'greyworld_chroma')
# Note: a colour histogram over the patch (Swain and Ballard's colour indexing): 4 x 4 x 4 RGB bins ('rgb')
# or 8 x 8 chromaticity bins ('chroma'), matched by histogram intersection; space x patches as above.
HIST_SPACES = ('rgb', 'chroma')
HIST_PATCHES = ((8, 8), (16, 8), (16, 24), (24, 24))     # bin boxes of 8 and 24 px share one grid at stride 8
HIST_BINS = 64
# The floors with a candidate per key (each chosen on Val Train), those table1.py may call the strongest.
CANDIDATE_FLOORS = ('colour',) + NORMALISED + ('histogram',)


def box_mean(rgb, p, px):
    """Mean colour (N, n, 3) of the p x p boxes of rgb (N, H, W, 3) whose top-left is px - p // 2 (n, 2)
    or (N, n, 2); boxes are clipped at the image border (edge px repeated). By an integral image."""
    x = torch.as_tensor(rgb).permute(0, 3, 1, 2).contiguous()                        # (N, 3, H, W) uint8
    x = F.pad(x.float(), (p // 2, p - 1 - p // 2, p // 2, p - 1 - p // 2), mode='replicate').double()
    S = F.pad(x.cumsum(2).cumsum(3), (1, 0, 1, 0))                                   # (N, 3, H+p, W+p) sums
    px = torch.as_tensor(px).long()
    px = px.expand(len(rgb), *px.shape[-2:]) if px.dim() == 2 else px
    n = torch.arange(len(rgb))[:, None]
    X, Y = px[..., 0], px[..., 1]                                     # box = padded [Y, Y+p) x [X, X+p)
    at = lambda yy, xx: S[n, :, yy, xx]                                               # (N, n, 3)
    return ((at(Y + p, X + p) - at(Y, X + p) - at(Y + p, X) + at(Y, X)) / (255 * p * p)).float()


def cell_box_mean(rgb, p, stride):
    """box_mean(rgb, p, cell_centres(..)) of every cell: (N, h*w, 3). For p <= stride the boxes never
    cross the border and one average pool at the cell stride gives them; else the integral image."""
    H, W = rgb.shape[1:3]
    if p > stride:
        return box_mean(rgb, p, cell_centres((H, W), stride))
    off = stride // 2 - p // 2                                  # box of cell c: px [c*s + off, c*s + off + p)
    x = torch.as_tensor(rgb).permute(0, 3, 1, 2)[:, :, off:, off:].float().div(255)   # (N, 3, H-off, W-off)
    m = F.avg_pool2d(x, p, stride=stride)[:, :, :H // stride, :W // stride]         # (N, 3, h, w)
    return m.flatten(2).transpose(1, 2)                         # (N, h*w, 3), row-major as cell_centres


def normalise_colour(c, space, image_mean):
    """Mean colours c (N, n, 3) in a space of NORMALISED (or 'rgb': as they are); image_mean (N, 1, 3)."""
    if space in ('greyworld', 'greyworld_chroma'):
        c = c / image_mean.clamp_min(1e-6)
    if space in ('chroma', 'greyworld_chroma'):
        c = c[..., :2] / c.sum(-1, keepdim=True).clamp_min(1e-6)      # (r, g); black -> (0, 0)
    return c


def colour_match_px(samples, stride, wrist_patch, bin_patch, cache=None, space='rgb'):
    """The colour match: the cell whose mean colour (bin_patch box at its centre px) is nearest (L2) to the
    wrist_patch box's at (x, y)_w -> (grasp px (N, 2), place px (N, 2)). cache: reused on the same samples."""
    cw = memo(cache, ('wrist', wrist_patch),
              lambda: box_mean(samples['wrist_rgb'], wrist_patch, np.asarray(samples['wrist_px'])[:, None]))
    image_mean = lambda name: memo(cache, ('mean', name), lambda: torch.as_tensor(samples[f'{name}_rgb'])
                                   .float().mean((1, 2))[:, None].div(255))          # (N, 1, 3)
    cw = normalise_colour(cw, space, image_mean('wrist') if space != 'rgb' else None)   # (N, 1, 3)
    out = []
    for name in ('grasp', 'place'):
        rgb = samples[f'{name}_rgb']
        px = cell_centres(rgb.shape[1:3], stride)                                     # (h*w, 2)
        cc = memo(cache, (name, bin_patch), lambda: cell_box_mean(rgb, bin_patch, stride))   # (N, h*w, 3)
        cc = normalise_colour(cc, space, image_mean(name) if space != 'rgb' else None)
        out.append(torch.as_tensor(px)[((cc - cw) ** 2).sum(-1).argmin(1)])
    return out


# min(8 v // (R + G + B), 7) at [v, R + G + B] for v in 0..255, R + G + B in 0..765 (0 counts as 1)
_CHROMA_BIN = np.minimum(8 * np.arange(256)[:, None] // np.maximum(np.arange(766), 1), 7).astype(np.uint8)


def colour_bins(rgb, space):
    """The histogram bin (N, H, W) of every px of rgb (N, H, W, 3) uint8 in a space of HIST_SPACES."""
    x = np.asarray(rgb)
    if space == 'rgb':
        q = x >> 6
        return (q[..., 0] << 4) | (q[..., 1] << 2) | q[..., 2]
    R, G, B = (x[..., i].astype(np.int32) for i in range(3))
    total = R + G + B
    return np.take(_CHROMA_BIN, R * 766 + total) * 8 + np.take(_CHROMA_BIN, G * 766 + total)


def cell_histograms(bins, patches, stride):
    """{p: histograms (N, h*w, HIST_BINS) float32 of cell_box_mean's p x p boxes} for each p of `patches`,
    as fractions of the box's px, from colour_bins (N, H, W). One bincount counts a grid of b px blocks (b
    divides the stride and each box's size and start); a box sums its blocks (rows, then columns)."""
    N, H, W = bins.shape
    h, w = H // stride, W // stride
    starts = {p: stride // 2 - p // 2 for p in patches}     # px of cell 0's box; cell c's: + c * stride
    b = math.gcd(stride, *patches, *starts.values())
    lo, hi = min(starts.values()), max(starts[p] + p for p in patches)
    ys = np.clip(np.arange(lo, (h - 1) * stride + hi), 0, H - 1)                # the grid's px, clipped
    xs = np.clip(np.arange(lo, (w - 1) * stride + hi), 0, W - 1)
    ny, nx, sb = len(ys) // b, len(xs) // b, stride // b
    block = ((np.arange(ny * b) // b)[:, None] * nx + (np.arange(nx * b) // b)[None, :]) * HIST_BINS
    idx = bins[:, ys][:, :, xs] + block.astype(np.int32)                             # (N, ny*b, nx*b)
    idx += (np.arange(N, dtype=np.int32) * (ny * nx * HIST_BINS))[:, None, None]
    hb = np.bincount(idx.ravel(), minlength=N * ny * nx * HIST_BINS).reshape(N, ny, nx, -1).astype(np.float32)
    out = {}
    for p in patches:
        f, k = (starts[p] - lo) // b, p // b         # cell c's box: blocks f + c * sb ... + k - 1, per axis
        rows = sum(hb[:, f + d:f + d + (h - 1) * sb + 1:sb] for d in range(k))           # (N, h, nx, bins)
        box = sum(rows[:, :, f + d:f + d + (w - 1) * sb + 1:sb] for d in range(k))       # (N, h, w, bins)
        out[p] = (box / np.float32(p * p)).reshape(N, h * w, HIST_BINS)
    return out


def point_histograms(bins, p, px):
    """Colour histograms (N, HIST_BINS) float32 of the p x p box at px (N, 2) of each image (box_mean's)."""
    N, H, W = bins.shape
    off = np.arange(p) - p // 2
    ys = np.clip(np.asarray(px)[:, 1, None] + off, 0, H - 1)                      # (N, p)
    xs = np.clip(np.asarray(px)[:, 0, None] + off, 0, W - 1)
    g = bins[np.arange(N)[:, None, None], ys[:, :, None], xs[:, None, :]]         # (N, p, p)
    idx = np.arange(N)[:, None, None] * HIST_BINS + g
    return (np.bincount(idx.ravel(), minlength=N * HIST_BINS).reshape(N, -1) / (p * p)).astype(np.float32)


def histogram_match_px(samples, stride, patches, space='rgb', chunk=32):
    """The histogram match: the cell whose box histogram has the largest intersection with the wrist box's,
    for each (pw, pb) of `patches` -> {(pw, pb): (grasp px (N, 2), place px (N, 2))}."""
    best = {pq: ([], []) for pq in patches}
    wrist_patches, bin_patches = {pw for pw, _ in patches}, sorted({pb for _, pb in patches})
    for i in range(0, len(samples['wrist_px']), chunk):
        sl = slice(i, i + chunk)
        wb = colour_bins(samples['wrist_rgb'][sl], space)
        hw = {pw: point_histograms(wb, pw, samples['wrist_px'][sl])[:, None] for pw in wrist_patches}
        for j, name in enumerate(('grasp', 'place')):
            hc = cell_histograms(colour_bins(samples[f'{name}_rgb'][sl], space), bin_patches, stride)
            for pw, pb in patches:                   # (n,) argmax: the first of ties
                best[(pw, pb)][j].append(np.minimum(hc[pb], hw[pw]).sum(-1).argmax(1))
    px = torch.as_tensor(cell_centres(samples['grasp_rgb'].shape[1:3], stride))      # (h*w, 2)
    return {pq: tuple(px[torch.as_tensor(np.concatenate(b))] for b in bs) for pq, bs in best.items()}


def floor_hits(samples, stride):
    """Per-sample hits (grasp (N,), place (N,)) of the floors of one split: {'random_object' (expected hits),
    'colour' and each of NORMALISED: {'<pw>x<pb>': bool hits}, 'histogram': {'<space>:<pw>x<pb>'}}."""
    out = {'random_object': tuple(random_object_level(samples[f'{n}_seg'], samples['object_id'], stride)
                                  for n in ('grasp', 'place'))}
    cache = {}
    for space in ('rgb',) + NORMALISED:
        out['colour' if space == 'rgb' else space] = {
            f'{pw}x{pb}': sample_hits(samples, *colour_match_px(samples, stride, pw, pb, cache, space))
            for pw, pb in COLOUR_PATCHES}
    out['histogram'] = {f'{space}:{pw}x{pb}': sample_hits(samples, *px) for space in HIST_SPACES
                        for (pw, pb), px in histogram_match_px(samples, stride, HIST_PATCHES, space).items()}
    return out


def floors(samples, stride, hits=None):
    """floor_hits (computed unless given) as hit_rates: {'random_object': acc, 'colour': {'1x1': acc}}."""
    hits = hits or floor_hits(samples, stride)
    return {k: hit_rates(*v) if isinstance(v, tuple) else {c: hit_rates(*h) for c, h in v.items()}
            for k, v in hits.items()}


# ----------------------------------------------------------------------------- figures

def heatmap_figure(model, samples, result, title, path, k=4, autocast=True):
    """Rows of k samples: I_wrist, then for grasp and place the bin image with the object's outline and the
    phi_w dot-product heatmap over it with its argmax (green hit, red miss)."""
    plt = pyplot()
    n = len(samples['object_id'])
    idx = np.unique(np.linspace(0, n - 1, min(k, n)).round().astype(int))          # spread evenly over n
    sub = {key: v[idx] for key, v in samples.items()}
    model.eval()
    phi_g, phi_p, _, phi_w = (t.float().cpu() for t in embed(model, sub, autocast))
    fig, axes = plt.subplots(len(idx), 5, figsize=(13, 2.4 * len(idx)), squeeze=False)
    for r, i in enumerate(idx):
        ax = axes[r]
        ax[0].imshow(sub['wrist_rgb'][r])
        ax[0].plot(*sub['wrist_px'][r], 'c+', ms=10, mew=2)
        ax[0].set_title('I_wrist, (x, y)_w' if r == 0 else '', fontsize=8)
        for c, (name, phi) in enumerate((('grasp', phi_g), ('place', phi_p))):
            img, seg = sub[f'{name}_rgb'][r], sub[f'{name}_seg'][r]
            H, W = seg.shape
            a_img, a_heat = ax[1 + 2 * c], ax[2 + 2 * c]
            a_img.imshow(img)
            a_heat.imshow(img)
            # cell c covers px [c*s, c*s + s - 1]: the extent lines the cells up with the image px
            im = a_heat.imshow(torch.einsum('d,dhw->hw', phi_w[r], phi[r]).numpy(), cmap='magma', alpha=0.65,
                               extent=(-0.5, W - 0.5, H - 0.5, -0.5), interpolation='nearest')
            for a in (a_img, a_heat):
                a.contour(np.arange(W), np.arange(H), (seg == sub['object_id'][r]).astype(float), [0.5],
                          colors='cyan', linewidths=1)
            a_img.plot(*sub[f'{name}_px'][r], 'c+', ms=8, mew=1.5)
            a_heat.plot(*result['pred_px'][name][i], 'x', color='lime' if result['hits'][name][i] else 'red',
                        ms=10, mew=2.5)
            fig.colorbar(im, ax=a_heat, fraction=0.035, pad=0.02)
            if r == 0:
                a_img.set_title(f'I_{name}, object outline, true px', fontsize=8)
                a_heat.set_title(f'phi_w . Phi_B(I_{name}), argmax', fontsize=8)
        plt.setp(ax, xticks=[], yticks=[])
    fig.suptitle(f'{title}: grasp {100 * result["grasp"]:.1f}%, place {100 * result["place"]:.1f}% '
                 f'(chance {100 * result["chance"]["mean"]:.1f}%)', fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def pca_rgb(maps, basis=None):
    """(n, D, h, w) maps on their top-3 principal components -> (n, h, w, 3) in [0, 1], and the basis, which
    given again colours another map the same way."""
    n, D, h, w = maps.shape
    X = maps.permute(0, 2, 3, 1).reshape(-1, D).double()                 # (n*h*w, D)
    if basis is None:
        mu = X.mean(0)
        comps = torch.linalg.svd(X - mu, full_matrices=False)[2][:3].T   # (D, 3)
        Y = (X - mu) @ comps
        basis = (mu, comps, torch.quantile(Y, 0.01, dim=0), torch.quantile(Y, 0.99, dim=0))
    mu, comps, lo, hi = basis
    Y = ((X - mu) @ comps - lo) / (hi - lo).clamp_min(1e-9)
    return Y.clamp(0, 1).reshape(n, h, w, 3).float().numpy(), basis


def pca_figure(model, split_samples, path, autocast=True):
    """One row per split: I_grasp, I_wrist, I_place and their embedding maps in one PCA-to-RGB basis (fitted
    on the bin maps of all rows), so the same object should take the same colour in all three."""
    plt = pyplot()
    model.eval()
    subs = {s: {k: v[:1] for k, v in smp.items()} for s, smp in split_samples.items()}
    emb = {s: [t.float().cpu() for t in embed(model, sub, autocast)] for s, sub in subs.items()}
    _, basis = pca_rgb(torch.cat([torch.cat(e[:2]) for e in emb.values()]))     # the bin maps of all rows
    fig, axes = plt.subplots(len(subs), 6, figsize=(13, 2.2 * len(subs)), squeeze=False)
    for r, (s, sub) in enumerate(subs.items()):
        phi_g, phi_p, phi_wm, _ = emb[s]
        cols = [(sub['grasp_rgb'][0], 'I_grasp'), (pca_rgb(phi_g, basis)[0][0], 'Phi_B(I_grasp)'),
                (sub['wrist_rgb'][0], 'I_wrist'), (pca_rgb(phi_wm, basis)[0][0], 'Phi_W(I_wrist)'),
                (sub['place_rgb'][0], 'I_place'), (pca_rgb(phi_p, basis)[0][0], 'Phi_B(I_place)')]
        for c, (img, t) in enumerate(cols):
            axes[r, c].imshow(img, interpolation='nearest')
            axes[r, c].set(xticks=[], yticks=[])
            axes[r, c].set_title(t if r == 0 else '', fontsize=8)
        axes[r, 0].set_ylabel(SPLIT_TITLES[s], fontsize=9)
    fig.suptitle('Embedding maps, top-3 principal components as RGB (one basis for all panels)', fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


# ----------------------------------------------------------------------------- main

def summary(out):
    """The readable stdout table of offline_eval.json's contents."""
    r = out['run']
    lines = [f'{out["run_dir"]}: step {r["step"]}, negatives={r["negatives"]}, '
             f'grasp_place={r["grasp_place"]}, {r["textures"]} training textures, seed {r["seed"]}',
             f'  {"split":11s} {"n":>4s} {"grasp":>6s} {"place":>6s} {"mean":>6s}   {"chance":>6s} '
             f'{"object":>6s} {"colour":>6s} {"untrained":>9s}   (% accuracy; floors: random cell, random '
             f'object, colour match (patch chosen on Val Train), untrained encoders)']
    vt = out['splits']['val_train'].get('floors', {}).get('colour')
    best_patch = vt and val_train_choice([vt])   # the colour match's patch: chosen on Val Train
    pct = lambda d, w: f'{100 * d["mean"]:{w}.1f}' if d else f'{"-":>{w}s}'
    for s in SPLITS:
        v = out['splits'][s]
        fl = v.get('floors', {})
        lines.append(f'  {SPLIT_TITLES[s]:11s} {v["n"]:4d} {100 * v["grasp"]:6.1f} {100 * v["place"]:6.1f} '
                     f'{pct(v, 6)}   {pct(v["chance"], 6)} {pct(fl.get("random_object"), 6)} '
                     f'{pct(fl.get("colour", {}).get(best_patch), 6)} {pct(fl.get("untrained"), 9)}')
    return '\n'.join(lines)


def per_sample_arrays(split, episode, hits):
    """One split's arrays of PER_SAMPLE_NAME: '<split>/episode' (N,) int64 and, from hits {method: (grasp,
    place) or {candidate: (grasp, place)}}, '<split>/<method>[/<candidate>]/grasp' and '/place' (N,)."""
    out = {f'{split}/episode': np.asarray(episode, np.int64)}
    for method, v in hits.items():
        for cand, (g, p) in (v.items() if isinstance(v, dict) else [(None, v)]):
            key = f'{split}/{method}' + (f'/{cand}' if cand else '')
            out[f'{key}/grasp'], out[f'{key}/place'] = np.asarray(g), np.asarray(p)
    return out


def evaluate_run(run_dir, data_root=None, overrides=None, max_n=MAX_SAMPLES, n_fig=4, batch_size=64,
                 figures=True, untrained=False, with_floors=True, cache=None):
    """Evaluate run_dir on the four splits, write offline_eval.json, the per-sample file and the figures;
    returns the json's dict. with_floors: also the training-free floors; untrained: also the run's
    architecture at its initial weights. cache: a dict shared by the runs of one process (util.memo)."""
    t0 = time.time()
    ckpt_path = os.path.join(run_dir, 'ckpt.pt')
    if not os.path.exists(ckpt_path):
        raise SystemExit(f'offline_eval.py: {run_dir} has no checkpoint (ckpt.pt); train it first with '
                         f'train.py')
    digest = checkpoint_digest(ckpt_path)    # before the load: one replaced meanwhile fails table1.py's check
    model, ckpt = load_checkpoint(ckpt_path, keys=('model', 'model_config', 'step', 'config'))
    model.to('cuda' if torch.cuda.is_available() else 'cpu')
    cfg = ckpt['config']
    if ckpt['step'] < cfg['steps']:
        print(f'offline_eval.py: warning: {run_dir} is unfinished ({ckpt["step"]} of {cfg["steps"]} steps)',
              file=sys.stderr)
    autocast = use_bf16(cfg.get('precision', 'fp32'))   # the run's own: bf16 where it trained with it
    paths, textures = split_paths(cfg, data_root, overrides or {})
    out = {'run_dir': run_dir, 'checkpoint': ckpt_path,
           'run': {'step': ckpt['step'], 'steps': cfg['steps'], 'negatives': cfg['negatives'],
                   'grasp_place': cfg['grasp_place'], 'textures': textures, 'seed': cfg['seed'],
                   'preset': cfg['preset'], 'checkpoint_sha256': digest},
           'data': paths, 'max_samples': max_n, 'splits': {}, 'figures': {}, 'per_sample': PER_SAMPLE_NAME}
    samples, per_sample, model0, stride = {}, {}, None, model.cfg.out_stride
    if untrained:   # the same architecture at the run's own initial weights (train.py seeds, then builds)
        torch.manual_seed(cfg['seed'])
        model0 = M.PixelEmbedder(model.cfg).to(next(model.parameters()).device).eval()
    for s in SPLITS:
        samples[s] = load_samples(paths[s], max_n, cache=cache)
        try:
            M.check_fits(model.cfg, image_wh(samples[s]['grasp_rgb']), image_wh(samples[s]['wrist_rgb']),
                         data=paths[s])
        except ValueError as e:   # e.g. a paper-preset checkpoint on quick-size data, or the other way round
            raise SystemExit(f'offline_eval.py: {ckpt_path} ({cfg["preset"]} preset) cannot be evaluated on '
                             f'{paths[s]} ({SPLIT_TITLES[s]}): {e}. Evaluate it on data collected at its own '
                             f'sizes (collect.py --preset {cfg["preset"]}).')
        res = evaluate_split(model, samples[s], batch_size, autocast)
        entry = {k: res[k] for k in ('n', 'grasp', 'place', 'mean', 'chance')}
        hits = {'learned': (res['hits']['grasp'], res['hits']['place']),
                'random_cell': res['chance_per_sample']}
        if with_floors:
            fh = memo(cache, ('floors', os.path.realpath(paths[s]), max_n, stride),
                      lambda: floor_hits(samples[s], stride))
            hits.update(fh)
            entry['floors'] = floors(None, None, fh)
        if model0 is not None:
            r0 = evaluate_split(model0, samples[s], batch_size, autocast)
            entry.setdefault('floors', {})['untrained'] = {k: r0[k] for k in ('grasp', 'place', 'mean')}
            hits['untrained'] = (r0['hits']['grasp'], r0['hits']['place'])
        out['splits'][s] = entry
        per_sample.update(per_sample_arrays(s, samples[s]['episode_seed'], hits))
        if figures:
            out['figures'][s] = os.path.join(run_dir, f'heatmaps_{s}.png')
            heatmap_figure(model, samples[s], res, f'{os.path.basename(os.path.normpath(run_dir))}, '
                           f'{SPLIT_TITLES[s]}', out['figures'][s], n_fig, autocast)
    if figures:
        out['figures']['pca'] = os.path.join(run_dir, 'pca.png')
        pca_figure(model, samples, out['figures']['pca'], autocast)
    write_npz(os.path.join(run_dir, PER_SAMPLE_NAME), per_sample)
    out['time_s'] = time.time() - t0
    write_json(os.path.join(run_dir, 'offline_eval.json'), out)
    return out


def build_parser():
    p = ArgParser(description=__doc__, formatter_class=RawDescriptionHelpFormatter)
    p.add_argument('--run', required=True, nargs='+', metavar='RUN',
                   help='train.py run folder(s) (holding ckpt.pt); several are evaluated in one process, '
                        'which loads each dataset once (required)')
    p.add_argument('--data', help='folder holding val_train<T>, val_seen, val_unseen (reproduce.py: '
                                  'ROOT/data) (default: none)')
    for s in SPLITS:          # the four columns of Table I
        p.add_argument('--' + s.replace('_', '-'), help=f'dataset folder for the {SPLIT_TITLES[s]} column '
                                                        f'(default: from the run config and --data)')
    p.add_argument('--max-samples', type=positive_int, default=MAX_SAMPLES,
                   help=f'samples per split; Train is a seeded subset of the training set (default: '
                        f'{MAX_SAMPLES}, the quick preset\'s validation sets (the paper: 500))')
    p.add_argument('--figure-samples', type=positive_int, default=4,
                   help='samples per heatmap figure (default: 4)')
    p.add_argument('--no-figures', action='store_true', help='numbers only (default: off)')
    p.add_argument('--no-floors', action='store_true', help='skip the training-free floors (random object, '
                   'colour match), e.g. for all but one run of a dataset (default: off)')
    p.add_argument('--untrained', action='store_true', help='also score the untrained encoders: the run\'s '
                   'architecture at its initial weights (same seed) (default: off)')
    p.add_argument('--batch-size', type=positive_int, default=64,
                   help='samples per forward pass (default: 64)')
    p.add_argument('--threads', type=thread_count, default=0, help=f"torch CPU threads, at most the host's "
                   f"{os.cpu_count()} cores (0: torch's default) (default: 0)")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    overrides, cache = {s: getattr(args, s) for s in SPLITS}, {}
    for run in args.run:
        out = evaluate_run(run, args.data, overrides, args.max_samples, args.figure_samples, args.batch_size,
                           figures=not args.no_figures, untrained=args.untrained,
                           with_floors=not args.no_floors, cache=cache)
        print(summary(out))
        figs = ', heatmaps_<split>.png, pca.png' if not args.no_figures else ''
        print(f'  -> {os.path.join(run, "offline_eval.json")}{figs} ({out["time_s"]:.1f} s)', flush=True)


if __name__ == '__main__':
    run_main(main)
