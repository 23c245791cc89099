"""Pixel-wise object embeddings of Devin et al., "Self-Supervised Goal-Conditioned
Pick and Place", Sec. II, and the offline metric that scores them (Sec. IV-A).

Each on one screen: the encoders Phi_B, Phi_W (lines 130–196) and their encode step (lines 201–261);
the loss of Sec. II-A, its terms (lines 266–301) and the total L (lines 371–428); the negatives of
Sec. II-B (lines 306–366); the offline metric of Sec. IV-A (lines 433–491). Eq. 1, Eq. 2 and the pose
step (Sec. III) are in kitting.py; checkpoints in checkpoint.py.

Symbols (paper -> code):
  Phi_B, Phi_W        bin and wrist encoders            PixelEmbedder.phi_B / .phi_W
  phi_grasp^{(x,y)}   Phi_B(I_grasp) at cell (x, y)     phi_grasp (B, D, h, w) map
  phi_place^{(x,y)}   Phi_B(I_place) at cell (x, y)     phi_place (B, D, h, w) map
  phi_w               Phi_W(I_wrist) at the end effector phi_w (B, D)
  v_{g,1:K}, v_{p,1:K} negative embeddings              negatives (B, K, D)
  alpha, beta         Gamma shape and scale (Sec. II-B) GAMMA_ALPHA, beta = w / 8

Pixel conventions: (x, y) = (column, row) everywhere. Names ending in `_px` are
image pixels, `_cell` are cells of an embedding map with output stride s;
px_to_cell / cell_to_px are the only conversion between the two.

Choices the paper leaves open are marked `# Note:` here and listed in the README (the paper and ours).
"""
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from presets import MODELS
from util import InputError

GAMMA_ALPHA = 4.0      # shape alpha of the Gamma distance distribution (Sec. II-B)
GAMMA_BETA_DIV = 8.0   # beta = w / GAMMA_BETA_DIV (Sec. II-B), w the width: W/8 image px = w/8 map cells
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ----------------------------------------------------------------------------- config

@dataclass
class ModelConfig:
    """One encoder architecture (Phi_B and Phi_W share it) and the image sizes it was built for.
    presets.MODELS names the architectures ('quick', 'paper', 'tiny', ...) as overrides of these defaults."""
    image_size: tuple = (256, 192)  # (W, H) of bin images, image px
    wrist_size: tuple = (64, 64)    # (W_w, H_w) of wrist images, image px
    stem: int = 32                  # stem channels
    stem_pool: bool = False         # ResNet stem (7x7/2 conv + 3x3/2 max-pool) instead of one 3x3/2 conv
    stem_norm: bool = True          # BatchNorm + ReLU after the stem conv (False: a linear patch embedding)
    # stride of the stem conv without the pool: 2 (a 3x3 conv) or 4 (a 4x4 patchify conv). The default stays
    # 2, the stem of checkpoints written before this field existed, so that they still load; 'quick' sets 4.
    stem_stride: int = 2
    widths: tuple = (64, 128)       # channels of each trunk stage
    blocks: tuple = (1, 1)          # basic blocks per stage
    strides: tuple = (2, 2)         # stride of each stage's first block
    out_stride: int = 8             # s: image px per embedding cell (the paper's 8)
    D: int = 64                     # Note: embedding size, not given by the paper (README, the paper and ours)

    def __post_init__(self):  # JSON / checkpoints give lists back
        for f in ('image_size', 'wrist_size', 'widths', 'blocks', 'strides'):
            setattr(self, f, tuple(getattr(self, f)))

    @property
    def stage_strides(self):
        """Cumulative stride (image px per cell) at the output of each stage."""
        s, out = (4 if self.stem_pool else self.stem_stride), []
        for st in self.strides:
            s *= st
            out.append(s)
        return out


def model_config(preset='quick', **overrides):
    """ModelConfig of a named architecture (presets.MODELS: 'quick', 'paper', 'tiny', ...), with overrides."""
    if preset not in MODELS:
        raise ValueError(f'unknown model preset {preset!r}; choose from {sorted(MODELS)}')
    return ModelConfig(**{**MODELS[preset], **overrides})


def check_fits(cfg, image_size, wrist_size, data=None):
    """Raise InputError (a ValueError) unless a model built for `cfg` fits images of these
    (W, H) sizes; `data` names the dataset they come from in the message."""
    image_size, wrist_size = tuple(image_size), tuple(wrist_size)
    problems = []
    if image_size != cfg.image_size:
        problems.append(f'bin images are {image_size} (W, H) but the model was built for {cfg.image_size}')
    if wrist_size != cfg.wrist_size:
        problems.append(f'wrist images are {wrist_size} but the model was built for {cfg.wrist_size}')
    s_max = cfg.stage_strides[-1]
    for name, (W, H) in (('bin', image_size), ('wrist', wrist_size)):
        if W % s_max or H % s_max:
            problems.append(f'{name} image size {(W, H)} is not divisible by the trunk stride {s_max}')
    if cfg.out_stride not in cfg.stage_strides:
        problems.append(f'out_stride {cfg.out_stride} is not one of the stage strides {cfg.stage_strides}')
    if problems:
        raise InputError((f'{data}: ' if data else '') + 'model config does not fit the data: '
                         + '; '.join(problems) + '. Use data collected at the model\'s sizes (collect.py '
                         '--image-size, --wrist-size) or a model built for these.')


# ----------------------------------------------------------------------------- pixels <-> cells

def px_to_cell(xy_px, stride):
    """Image px (x, y) -> embedding cell (x, y) = px // stride. Arrays or tensors of shape (..., 2)."""
    return xy_px // stride


def cell_to_px(xy_cell, stride):
    """Embedding cell (x, y) -> the image px at its centre: cell * stride + stride // 2.

    A cell covers px [c*s, c*s + s - 1]; for even s the centre lies between two px
    and we take the lower-right one (s // 2), so px_to_cell(cell_to_px(c)) == c.
    """
    return xy_cell * stride + stride // 2


def cell_to_flat(xy_cell, w):
    """Cell (x, y) (..., 2) -> its row-major index y * w + x (...) in a map w cells wide."""
    return xy_cell[..., 1] * w + xy_cell[..., 0]


def flat_to_cell(i, w):
    """Row-major index i (...) tensor -> cell (x, y) = (i % w, i // w) (..., 2) in a map w cells wide."""
    return torch.stack([i % w, i // w], -1)


# ----------------------------------------------------------------------------- encoders

class BasicBlock(nn.Module):
    """ResNet basic block: relu(bn(conv(relu(bn(conv(x))))) + shortcut(x))."""

    def __init__(self, c_in, c_out, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.shortcut = nn.Identity() if stride == 1 and c_in == c_out else nn.Sequential(
            nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x):
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + self.shortcut(x))


class Encoder(nn.Module):
    """Fully convolutional ResNet: (B, 3, H, W) normalised images (to_input) -> (B, D, H/s, W/s), s = out_stride.

    Trunk stages down to stride max(stage_strides); a top-down path (FPN-style: 2x
    nearest upsampling + 1x1 lateral + 3x3 conv) back up to out_stride; a 1x1 head
    to D channels with no norm or ReLU, so embeddings can take any sign and size.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        if cfg.stem_pool:
            self.stem = nn.Sequential(nn.Conv2d(3, cfg.stem, 7, 2, 3, bias=False), nn.BatchNorm2d(cfg.stem),
                                      nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
        else:
            k, st = (3, 1) if cfg.stem_stride == 2 else (cfg.stem_stride, 0)     # 3x3/2 pad 1, or k x k/k pad 0
            conv = nn.Conv2d(3, cfg.stem, k, cfg.stem_stride, st, bias=not cfg.stem_norm)
            self.stem = nn.Sequential(conv, nn.BatchNorm2d(cfg.stem), nn.ReLU(inplace=True)) if cfg.stem_norm \
                else nn.Sequential(conv)
        stages, c = [], cfg.stem
        for width, n, stride in zip(cfg.widths, cfg.blocks, cfg.strides):
            stages.append(nn.Sequential(*[BasicBlock(c if i == 0 else width, width, stride if i == 0 else 1)
                                          for i in range(n)]))
            c = width
        self.stages = nn.ModuleList(stages)
        self.out_level = cfg.stage_strides.index(cfg.out_stride)
        c_dec = cfg.widths[self.out_level]
        n_up = len(cfg.widths) - 1 - self.out_level
        self.top = nn.Conv2d(cfg.widths[-1], c_dec, 1) if n_up else nn.Identity()
        self.laterals = nn.ModuleList([nn.Conv2d(cfg.widths[lvl], c_dec, 1)
                                       for lvl in range(len(cfg.widths) - 2, self.out_level - 1, -1)])
        self.smooth = nn.ModuleList([nn.Sequential(nn.Conv2d(c_dec, c_dec, 3, 1, 1, bias=False),
                                                   nn.BatchNorm2d(c_dec), nn.ReLU(inplace=True))
                                     for _ in range(n_up)])
        self.head = nn.Conv2d(c_dec, cfg.D, 1)
        self.memory_format = memory_format(self)

    def forward(self, x):
        """(B, 3, H, W) images normalised by to_input -> (B, D, H/s, W/s) embeddings."""
        x = self.stem(x)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)                             # (B, C_l, H/s_l, W/s_l)
        y = self.top(feats[-1])
        for lateral, smooth, f in zip(self.laterals, self.smooth, reversed(feats[self.out_level:-1])):
            y = F.interpolate(y, size=f.shape[-2:], mode='nearest') + lateral(f)
            y = smooth(y)
        return self.head(y)                             # (B, D, H/s, W/s)


# ----------------------------------------------------------------------------- the encode step

def memory_format(encoder):
    """The memory format an Encoder runs in (its input, activations and weights): channels_last, a
    training step 10-30 % faster than NCHW on the CPUs measured (docs/benchmarks.md), unless it has a
    strided 1x1 convolution (a ResNet shortcut) with fewer than 8 input channels, then NCHW.
    Note: oneDNN's AVX2 kernel for the weight gradient of such a convolution in channels_last
    (jit_1x1:avx2, backward_weights) writes past its buffer: a heap-corruption abort, a segfault or a
    hang, on AVX2-only CPUs and wherever oneDNN runs at AVX2 (docs/benchmarks.md has the reproduction).
    Only test sizes (train.py --width-div) build stages that narrow."""
    narrow = any(isinstance(m, nn.Conv2d) and m.kernel_size == (1, 1) and m.stride != (1, 1) and m.in_channels < 8
                 for m in encoder.modules())
    return torch.contiguous_format if narrow else torch.channels_last


def to_device(net, device):
    """`net` (a PixelEmbedder) on `device`, each encoder's weights in the memory format it runs in."""
    for enc in (net.phi_B, net.phi_W):
        enc.to(device, memory_format=enc.memory_format)
    return net


class PixelEmbedder(nn.Module):
    """Phi_B (bin images) and Phi_W (wrist images): same architecture, separate weights (Sec. II)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.phi_B = Encoder(cfg)
        self.phi_W = Encoder(cfg)

    def forward(self, grasp_rgb, place_rgb, wrist_rgb, autocast=False):
        """uint8 images (B, H, W, 3), (B, H, W, 3), (B, H_w, W_w, 3), numpy or torch -> fp32 maps
        phi_grasp, phi_place (B, D, h, w) and Phi_W(I_wrist) (B, D, h_w, w_w). Phi_B sees both bin images
        in one pass; `autocast`: the encoders under bf16 autocast (util.use_bf16)."""
        B = len(grasp_rgb)
        bins = encode(self.phi_B, torch.cat([torch.as_tensor(grasp_rgb), torch.as_tensor(place_rgb)]), autocast)
        phi_grasp, phi_place = bins.split(B)            # (B, D, h, w) each; split's backward is one cat
        return phi_grasp, phi_place, encode(self.phi_W, wrist_rgb, autocast)      # ..., (B, D, h_w, w_w)


def to_input(rgb):
    """(N, H, W, 3) uint8 tensor -> (N, 3, H, W) float, normalised by IMAGENET_MEAN / STD, in channels_last
    memory (the permuted (N, H, W, 3) tensor itself: no copy; encode copies it for an NCHW encoder). One pass over the pixels: each row's W * 3
    interleaved values get the per-channel scale and shift repeated W times (a broadcast over a last
    dimension of 3 runs several times slower)."""
    N, H, W, _ = rgb.shape
    std, mean = torch.tensor(IMAGENET_STD), torch.tensor(IMAGENET_MEAN)
    scale = (1 / (255 * std)).repeat(W).to(rgb.device)                          # (W * 3,)
    shift = (-mean / std).repeat(W).to(rgb.device)
    x = rgb.reshape(N, H, W * 3).float()
    return torch.addcmul(shift, x, scale, out=x).view(N, H, W, 3).permute(0, 3, 1, 2)


def encode(encoder, rgb, autocast=False):
    """The encode step of training, evaluation, kitting and the figures: uint8 images (N, H, W, 3),
    numpy or torch, on any device -> `encoder`'s fp32 maps (N, D, H/s, W/s) on its device (Phi_B or
    Phi_W), under bf16 autocast when `autocast` (the maps, and so every score, stay fp32), in the
    encoder's memory format."""
    dev = next(encoder.parameters()).device
    x = to_input(torch.as_tensor(rgb).to(dev, non_blocking=True)).contiguous(memory_format=encoder.memory_format)
    with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=autocast):
        return encoder(x).float()


# ----------------------------------------------------------------------------- losses (Sec. II-A)

def gather_cells(phi_map, xy_cell):
    """(B, D, h, w) map and (B, 2) cells (x, y) -> (B, D) embeddings."""
    B, D, h, w = phi_map.shape
    idx = cell_to_flat(xy_cell, w).long()                          # (B,) flat cell index
    return phi_map.flatten(2).gather(2, idx.view(B, 1, 1).expand(B, D, 1))[..., 0]


def contrastive_loss(anchor, positive, negatives, neg_mask=None):
    """L_con(a, p, n) = -log(e^{a.p} / (e^{a.p} + sum_k e^{a.n_k})), mean over B (Sec. II-A).

    anchor, positive (B, D); negatives (B, K, D); neg_mask (B, K) bool marks the
    negatives that count (None: all). Plain dot-product logits, via logsumexp.
    """
    pos = (anchor * positive).sum(-1)                              # (B,)
    neg = torch.einsum('bd,bkd->bk', anchor, negatives)            # (B, K)
    if neg_mask is not None:
        neg = neg.masked_fill(~neg_mask, float('-inf'))
    logits = torch.cat([pos[:, None], neg], 1)                     # (B, 1 + K)
    return (torch.logsumexp(logits, 1) - pos).mean()


def contrastive_from_logits(pos, cell_logits, idx, neg_mask=None):
    """L_con from logits: pos (B,) = a . p and cell_logits (B, h*w) = a . phi^{cell} for every cell of
    the negatives' map; the negatives are the cells idx (B, K) (mask neg_mask). Equal to
    contrastive_loss(a, p, gather_flat(phi, idx), neg_mask) without gathering K embeddings."""
    neg = cell_logits.gather(1, idx)                               # (B, K) = a . v_k
    if neg_mask is not None:
        neg = neg.masked_fill(~neg_mask, float('-inf'))
    logits = torch.cat([pos[:, None], neg], 1)                     # (B, 1 + K)
    return (torch.logsumexp(logits, 1) - pos).mean()


def magnitude_reg(v, dim=-1):
    """L_reg(v) = ||v||_2 if ||v||_2 > 1 else 0 (Sec. II-A). v (..., D) -> (...), or D along `dim`."""
    n = torch.linalg.vector_norm(v, dim=dim)
    return torch.where(n > 1, n, torch.zeros_like(n))


# ----------------------------------------------------------------------------- negatives (Sec. II-B)

def gamma_negative_cells(xy_cell, map_wh, K, generator=None):
    """K cells per sample at Gamma(alpha, beta)-distributed distances in uniform directions (Sec. II-B).

    xy_cell (B, 2) positives; map_wh = (w, h) in cells. Returns (B, K, 2) cells
    that are inside the map and never the positive (those are resampled).
    Note: the paper writes gamma(x; alpha, beta) with beta as a rate, but
    beta = w/8 as a rate puts every negative within a cell of the positive,
    against its stated aim of keeping negatives off the selected object. We read
    beta as the scale: mean distance alpha * w/8 = w/2, in cells of the map.
    """
    w, h = map_wh
    B = xy_cell.shape[0]
    scale = w / GAMMA_BETA_DIV
    out = torch.empty(B, K, 2, dtype=torch.long)
    todo = torch.ones(B, K, dtype=torch.bool)
    pos = xy_cell.view(B, 1, 2).expand(B, K, 2).float()
    for _ in range(1000):
        n = int(todo.sum())
        if n == 0:
            return out
        # Gamma(alpha, scale) for integer alpha: a sum of alpha Exp(1) draws, times the
        # scale; exact, and it takes our generator (torch's Gamma sampler does not).
        d = -torch.log1p(-torch.rand(n, int(GAMMA_ALPHA), generator=generator)).sum(1) * scale  # (n,) cells
        theta = torch.rand(n, generator=generator) * (2 * math.pi)
        cand = (pos[todo] + torch.stack([d * torch.cos(theta), d * torch.sin(theta)], 1)).round().long()
        ok = ((cand[:, 0] >= 0) & (cand[:, 0] < w) & (cand[:, 1] >= 0) & (cand[:, 1] < h)
              & (cand != xy_cell.view(B, 1, 2).expand(B, K, 2)[todo]).any(1))
        idx = todo.nonzero()[ok]                                   # (n_ok, 2) (sample, k)
        out[idx[:, 0], idx[:, 1]] = cand[ok]
        todo[idx[:, 0], idx[:, 1]] = False
    raise RuntimeError('gamma negative sampling did not converge (map too small?)')


def negative_cells(xy_cell, map_wh, mode, K, generator=None):
    """Negative cells for positives xy_cell (B, 2): flat indices (B, N) and a mask (B, N) (Sec. II-B).

    'full': every cell of the map, masked to exclude the positive ("all other pixels").
    'gamma': K Gamma-distance cells. 'both': the two lists concatenated.
    Note: as a set, full ∪ gamma = full; we take the union as a list, so cells
    drawn by Gamma count twice (weighting negatives near the positive up).
    """
    w, h = map_wh
    B, dev = xy_cell.shape[0], xy_cell.device
    xy_cell = xy_cell.cpu()                                        # sampled on the CPU generator
    pos_idx = cell_to_flat(xy_cell, w).long()                      # (B,)
    parts = []
    if mode in ('full', 'both'):
        idx = torch.arange(w * h).expand(B, w * h)                 # (B, w*h)
        parts.append((idx, idx != pos_idx[:, None]))
    if mode in ('gamma', 'both'):
        c = gamma_negative_cells(xy_cell, map_wh, K, generator)    # (B, K, 2)
        parts.append((cell_to_flat(c, w), torch.ones(B, K, dtype=torch.bool)))
    if not parts:
        raise ValueError(f"negatives must be 'full', 'gamma' or 'both', not {mode!r}")
    return torch.cat([p[0] for p in parts], 1).to(dev), torch.cat([p[1] for p in parts], 1).to(dev)


def gather_flat(phi_map, idx):
    """(B, D, h, w) map, (B, N) flat cell indices -> (B, N, D)."""
    B, D = phi_map.shape[:2]
    return phi_map.flatten(2).gather(2, idx[:, None, :].expand(B, D, idx.shape[1])).transpose(1, 2)


# ----------------------------------------------------------------------------- the total loss L (Sec. II-A)

def anchor_logits(phi_map, own, others, anchor):
    """The anchor reading of L_con, decided here once: each term's anchor . phi^{cell} for every cell of
    phi_map (B, D, h, w), one (B, h*w) per term on that map. The terms pair the map's own embedding own
    (B, D) with each other view in others [(B, D)]. anchor='map' (the paper as written) anchors every
    term on own (one product, shared); 'query' anchors each on its other view, a softmax over the map's
    cells for that view's embedding: the "classification over the image" of Sec. II-B and the offline
    metric."""
    if anchor == 'map':
        return torch.bmm(own[:, None], phi_map.flatten(2)).unbind(1) * len(others)   # (B, 1, D) @ (B, D, h*w)
    if anchor == 'query':
        return torch.bmm(torch.stack(others, 1), phi_map.flatten(2)).unbind(1)        # (B, n, D) @ (B, D, h*w)
    raise ValueError(f"anchor must be 'map' or 'query', not {anchor!r}")


def pick_place_loss(phi_grasp, phi_place, phi_wrist, grasp_cell, place_cell, wrist_cell, *,
                    negatives='both', K=128, grasp_place=True, reg='sum', reg_weight=1.0,
                    anchor='map', generator=None):
    """The total loss L of Sec. II-A for maps (B, D, h, w) and cells (B, 2). Returns (L, terms).

        L = L_con(g, w, v_g) + L_con(g, p, v_g) + L_con(p, w, v_p) + L_con(p, g, v_p)
            + reg_weight * sum of L_reg(v) for v in [g, p, w, v_g,1:K, v_p,1:K],

    g, p, w = phi_grasp, phi_place, phi_w at the cells, v_g, v_p the negatives (negative_cells, Sec. II-B).
    Grasp:Place off drops the g<->p terms. The defaults are the paper as written (K = 128 is ours, the
    paper gives none); train.py's differ where we measured better on Val Train: anchor='query'
    (anchor_logits) and reg='mean', the mean over the same list (train.TrainConfig, README, the paper and ours).
    Note: with anchor='map', phi_w appears only in positives, so a large |phi_w| alone drives the
    wrist terms to zero; summed literally over ~1800 negatives (quick scale) the regulariser pins the
    maps to norm <= 1 and the contrastive terms stall (README, the paper and ours).
    Each L_con comes from its anchor's products with the whole map (contrastive_from_logits), not from
    gathered negatives: equal to contrastive_loss on gather_flat's (tested). The graph is built grasp map
    first, then place map, so that gradients sum in the order (and to the bits) of the runs reported.
    """
    g = gather_cells(phi_grasp, grasp_cell)                         # (B, D)
    p = gather_cells(phi_place, place_cell)                         # (B, D)
    w = gather_cells(phi_wrist, wrist_cell)                         # (B, D)  phi_w
    map_wh = (phi_grasp.shape[3], phi_grasp.shape[2])
    idx_g, mask_g = negative_cells(grasp_cell, map_wh, negatives, K, generator)   # v_g: (B, N) cells, mask
    idx_p, mask_p = negative_cells(place_cell, map_wh, negatives, K, generator)   # v_p
    on_g = anchor_logits(phi_grasp, g, [w, p] if grasp_place else [w], anchor)    # [(B, h*w)] per term
    terms = {'con_gw': contrastive_from_logits((g * w).sum(-1), on_g[0], idx_g, mask_g)}      # wrist <-> grasp
    if grasp_place:
        terms['con_gp'] = contrastive_from_logits((g * p).sum(-1), on_g[1], idx_g, mask_g)   # grasp <-> place
    on_p = anchor_logits(phi_place, p, [w, g] if grasp_place else [w], anchor)    # [(B, h*w)] per term
    terms['con_pw'] = contrastive_from_logits((p * w).sum(-1), on_p[0], idx_p, mask_p)       # wrist <-> place
    if grasp_place:
        terms['con_pg'] = contrastive_from_logits((p * g).sum(-1), on_p[1], idx_p, mask_p)   # place <-> grasp
    reg_g = magnitude_reg(phi_grasp, dim=1).flatten(1)              # (B, h*w): L_reg of every cell
    reg_p = magnitude_reg(phi_place, dim=1).flatten(1)
    r = (magnitude_reg(torch.stack([g, p, w], 1)).sum(1)            # (B,) L_reg of g, p, w, v_g, v_p
         + (reg_g.gather(1, idx_g) * mask_g).sum(1) + (reg_p.gather(1, idx_p) * mask_p).sum(1))
    if reg == 'mean':
        r = r / (3 + mask_g.sum(1) + mask_p.sum(1))
    elif reg != 'sum':
        raise ValueError(f"reg must be 'sum' or 'mean', not {reg!r}")
    terms['reg'] = r.mean()
    total = sum(v for k, v in terms.items() if k != 'reg') + reg_weight * terms['reg']
    return total, terms


# ----------------------------------------------------------------------------- using the maps

def phi_w_at(phi_wrist, wrist_px, stride):
    """phi_w: Phi_W(I_wrist) maps (B, D, h_w, w_w) read at the cell of the suction px wrist_px (B, 2),
    image px (x, y) -> (B, D)."""
    xy_cell = px_to_cell(torch.as_tensor(wrist_px).long().to(phi_wrist.device), stride)
    return gather_cells(phi_wrist, xy_cell)


def argmax_cell(phi_w, phi_map):
    """Cell (x, y) of phi_map (B, D, h, w) with the largest dot product with phi_w (B, D) -> (B, 2)."""
    w = phi_map.shape[3]
    s = torch.einsum('bd,bdhw->bhw', phi_w, phi_map).flatten(1)   # (B, h*w)
    return flat_to_cell(s.argmax(1), w)


def object_hits(pred_px, seg, object_id):
    """Offline success (Sec. IV-A): is image px pred_px (N, 2) on object_id (N,) in seg (N, H, W)?"""
    n = torch.arange(seg.shape[0])
    return seg[n, pred_px[:, 1], pred_px[:, 0]] == object_id


@torch.no_grad()
def predict_px(model, samples, batch_size=64, autocast=False):
    """Predicted grasp and place px (N, 2) each: the argmax_cell of phi_w over each bin map.

    samples: dict of uint8 arrays/tensors 'grasp_rgb', 'place_rgb', 'wrist_rgb' (N, ., ., 3)
    and 'wrist_px' (N, 2), as from GraspDataset.arrays().
    """
    was_training = model.training
    model.eval()
    s = model.cfg.out_stride
    out_g, out_p = [], []
    N = len(samples['grasp_rgb'])
    for i in range(0, N, batch_size):
        b = {k: samples[k][i:i + batch_size] for k in ('grasp_rgb', 'place_rgb', 'wrist_rgb', 'wrist_px')}
        phi_g, phi_p, phi_wm = model(b['grasp_rgb'], b['place_rgb'], b['wrist_rgb'], autocast)
        phi_w = phi_w_at(phi_wm, b['wrist_px'], s)
        out_g.append(cell_to_px(argmax_cell(phi_w, phi_g), s).cpu())
        out_p.append(cell_to_px(argmax_cell(phi_w, phi_p), s).cpu())
    model.train(was_training)
    return torch.cat(out_g), torch.cat(out_p)


def hit_rates(hit_grasp, hit_place):
    """Offline accuracy of Sec. IV-A from per-sample hits (N,) each, array-likes of bools or of expected
    hits (floats): {'grasp', 'place', 'mean'}, the two hit rates (np.mean, in float32 for float32 hits)
    and their mean (the paper's number)."""
    g, p = float(np.mean(hit_grasp)), float(np.mean(hit_place))
    return {'grasp': g, 'place': p, 'mean': (g + p) / 2}


def offline_accuracy(model, samples, batch_size=64, autocast=False):
    """Offline accuracy of Sec. IV-A: {'grasp', 'place', 'mean'} fractions of hits on the moved object.

    samples also needs 'grasp_seg', 'place_seg' (N, H, W) and 'object_id' (N,).
    """
    pred_g, pred_p = predict_px(model, samples, batch_size, autocast)
    obj = torch.as_tensor(samples['object_id'])
    return hit_rates(object_hits(pred_g, torch.as_tensor(samples['grasp_seg']), obj).float().numpy(),   # fp32
                     object_hits(pred_p, torch.as_tensor(samples['place_seg']), obj).float().numpy())
