"""Sec. II of Devin et al., "Self-Supervised Goal-Conditioned Pick and Place": the pixel-wise embeddings,
their loss L and its negatives. Sec. III is kitting.py; the offline metric of Sec. IV-A, offline_eval.py.

Symbols (paper -> code):
  Phi_B, Phi_W          bin and wrist encoders              PixelEmbedder.phi_B / .phi_W
  phi_grasp^{(x,y)}     Phi_B(I_grasp) at cell (x, y)       map phi_grasp (B, D, h, w); g (B, D) at the grasp
  phi_place^{(x,y)}     Phi_B(I_place) at cell (x, y)       map phi_place (B, D, h, w); p (B, D) at the place
  phi_w                 Phi_W(I_wrist) at the end effector  w (B, D), read off the map phi_wrist
  v_{g,1:K}, v_{p,1:K}  negative embeddings                 v_g, v_p: cells of phi_grasp, phi_place
  alpha, beta           Gamma shape and scale (Sec. II-B)   GAMMA_ALPHA, beta = w / GAMMA_BETA_DIV
Pixels: (x, y) = (column, row); `_px` names are image px, `_cell` names cells of a map of output stride s,
px_to_cell / cell_to_px the one conversion. `# Note:` marks a choice the paper leaves open
(docs/choices.md too).
"""
import math
from dataclasses import dataclass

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
    stem_pool: bool = False         # ResNet stem (7x7/2 conv + 3x3/2 max-pool) instead of one conv
    stem_norm: bool = True          # BatchNorm + ReLU after the stem conv (False: a linear patch embedding)
    stem_stride: int = 2            # without the pool: 2 (a 3x3 conv) or 4 (a 4x4 patchify conv, 'quick')
    widths: tuple = (64, 128)       # channels of each trunk stage
    blocks: tuple = (1, 1)          # basic blocks per stage
    strides: tuple = (2, 2)         # stride of each stage's first block
    out_stride: int = 8             # s: image px per embedding cell (the paper's 8)
    D: int = 64                     # Note: embedding size, the paper gives none (docs/choices.md)

    def __post_init__(self):  # JSON / checkpoints give lists back
        for f in ('image_size', 'wrist_size', 'widths', 'blocks', 'strides'):
            setattr(self, f, tuple(getattr(self, f)))

    @property
    def stage_strides(self):
        """Cumulative stride (image px per cell) at the output of each stage."""
        s = 4 if self.stem_pool else self.stem_stride
        return [s * math.prod(self.strides[:i + 1]) for i in range(len(self.strides))]


def model_config(preset='quick', **overrides):
    """ModelConfig of a named architecture (presets.MODELS), with overrides."""
    if preset not in MODELS:
        raise ValueError(f'unknown model preset {preset!r}; choose from {sorted(MODELS)}')
    return ModelConfig(**{**MODELS[preset], **overrides})


def check_fits(cfg, image_size, wrist_size, data=None):
    """Raise InputError (a ValueError) unless a model built for `cfg` fits images of these (W, H) sizes;
    `data` names the dataset they come from in the message."""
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
    """Embedding cell (x, y) -> the image px at its centre; for even s the lower-right of the two central
    px, so that px_to_cell(cell_to_px(c)) == c."""
    return xy_cell * stride + stride // 2


def cell_to_flat(xy_cell, w):
    """Cell (x, y) (..., 2) -> its row-major index y * w + x (...) in a map w cells wide."""
    return xy_cell[..., 1] * w + xy_cell[..., 0]


def flat_to_cell(i, w):
    """Row-major index i (...) tensor -> cell (x, y) = (i % w, i // w) (..., 2) in a map w cells wide."""
    return torch.stack([i % w, i // w], -1)


# ----------------------------------------------------------------------------- encoders Phi_B, Phi_W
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
    """Fully convolutional ResNet, (B, 3, H, W) normalised images (encode) -> (B, D, H/s, W/s): trunk stages
    down to stride max(stage_strides), a top-down path (FPN-style: 2x nearest up + 1x1 lateral + 3x3 conv)
    back to s = out_stride, a 1x1 head to D with no norm or ReLU, so embeddings take any sign and size."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.stem_pool:
            self.stem = nn.Sequential(nn.Conv2d(3, cfg.stem, 7, 2, 3, bias=False), nn.BatchNorm2d(cfg.stem),
                                      nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
        else:
            k, pad = (3, 1) if cfg.stem_stride == 2 else (cfg.stem_stride, 0)   # 3x3/2 pad 1, or kxk/k pad 0
            conv = nn.Conv2d(3, cfg.stem, k, cfg.stem_stride, pad, bias=not cfg.stem_norm)
            norm = [nn.BatchNorm2d(cfg.stem), nn.ReLU(inplace=True)] if cfg.stem_norm else []
            self.stem = nn.Sequential(conv, *norm)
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
        # Its memory format: channels_last (training 10-30 % faster than NCHW on the CPUs measured) unless a
        # strided 1x1 conv has < 8 input channels (test sizes): there oneDNN's AVX2 weight-gradient kernel
        # writes past its buffer in channels_last (docs/benchmarks.md).
        narrow = any(isinstance(m, nn.Conv2d) and m.kernel_size == (1, 1) and m.stride != (1, 1)
                     and m.in_channels < 8 for m in self.modules())
        self.memory_format = torch.contiguous_format if narrow else torch.channels_last

    def forward(self, x):
        x = self.stem(x)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)                             # (B, C_l, H/s_l, W/s_l)
        y = self.top(feats[-1])
        for lateral, smooth, f in zip(self.laterals, self.smooth, reversed(feats[self.out_level:-1])):
            y = smooth(F.interpolate(y, size=f.shape[-2:], mode='nearest') + lateral(f))
        return self.head(y)                             # (B, D, H/s, W/s)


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
        """uint8 images (B, H, W, 3) x 2, (B, H_w, W_w, 3) -> fp32 maps phi_grasp, phi_place (B, D, h, w) and
        phi_wrist = Phi_W(I_wrist) (B, D, h_w, w_w); Phi_B sees both bin images in one pass."""
        B = len(grasp_rgb)
        bins = torch.cat([torch.as_tensor(grasp_rgb), torch.as_tensor(place_rgb)])   # (2B, H, W, 3)
        bins = encode(self.phi_B, bins, autocast)
        phi_grasp, phi_place = bins.split(B)            # (B, D, h, w) each; split's backward is one cat
        return phi_grasp, phi_place, encode(self.phi_W, wrist_rgb, autocast)


def encode(encoder, rgb, autocast=False):
    """The one encode step (training, evaluation, kitting, figures): uint8 images (N, H, W, 3), numpy or
    torch, on any device -> the encoder's fp32 maps (N, D, H/s, W/s) on its device, under bf16 autocast when
    `autocast` (util.use_bf16). The input (x / 255 - mean) / std takes one pass: each row's W * 3 interleaved
    values get the scale and shift repeated W times (a broadcast over a last dim of 3 runs slower)."""
    dev = next(encoder.parameters()).device
    rgb = torch.as_tensor(rgb).to(dev, non_blocking=True)
    N, H, W, _ = rgb.shape
    std, mean = torch.tensor(IMAGENET_STD), torch.tensor(IMAGENET_MEAN)
    scale = (1 / (255 * std)).repeat(W).to(dev)                                # (W * 3,)
    shift = (-mean / std).repeat(W).to(dev)
    x = rgb.reshape(N, H, W * 3).float()
    x = torch.addcmul(shift, x, scale, out=x).view(N, H, W, 3).permute(0, 3, 1, 2)  # (N, 3, H, W) in NHWC
    x = x.contiguous(memory_format=encoder.memory_format)                        # a copy for an NCHW encoder
    with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=autocast):
        return encoder(x).float()


def gather_cells(phi_map, xy_cell):
    """phi^{(x,y)}: (B, D, h, w) map at (B, 2) cells (x, y) -> (B, D) embeddings."""
    B, D, h, w = phi_map.shape
    idx = cell_to_flat(xy_cell, w).long()                          # (B,) flat cell index
    return phi_map.flatten(2).gather(2, idx.view(B, 1, 1).expand(B, D, 1))[..., 0]


def phi_w_at(phi_wrist, wrist_px, stride):
    """phi_w: Phi_W(I_wrist) maps (B, D, h_w, w_w) at the cell of the suction px wrist_px (B, 2) -> (B, D)."""
    return gather_cells(phi_wrist, px_to_cell(torch.as_tensor(wrist_px).long().to(phi_wrist.device), stride))


# ----------------------------------------------------------------------------- negatives (Sec. II-B)
def negative_cells(xy_cell, map_wh, mode, K, generator=None):
    """The negatives v of positives xy_cell (B, 2) in a map of map_wh = (w, h) cells (Sec. II-B): flat cell
    indices (B, N) and a mask (B, N) of those that count. 'full': every cell of the map, masked to exclude the
    positive ("all other pixels"). 'gamma': K cells at Gamma(alpha, beta)-distributed distances in uniform
    directions, inside the map and never the positive (those are drawn again). 'both': the two lists.
    Note: the paper writes gamma(x; alpha, beta) with beta as a rate, but beta = w/8 as a rate puts every
    negative within a cell of the positive, against its stated aim of keeping negatives off the selected
    object. We read beta as the scale: mean distance alpha * w/8 = w/2, in cells of the map.
    Note: as a set, full ∪ gamma = full; we take the union as a list, so cells drawn by Gamma count twice
    (weighting negatives near the positive up)."""
    if mode not in ('full', 'gamma', 'both'):
        raise ValueError(f"negatives must be 'full', 'gamma' or 'both', not {mode!r}")
    (w, h), B, dev = map_wh, xy_cell.shape[0], xy_cell.device
    xy_cell = xy_cell.cpu()                                        # sampled on the CPU generator
    idx = torch.arange(w * h).expand(B, w * h)                     # (B, w*h) every cell
    parts = [] if mode == 'gamma' else [(idx, idx != cell_to_flat(xy_cell, w).long()[:, None])]
    if mode != 'full':
        out = torch.empty(B, K, 2, dtype=torch.long)               # (B, K, 2) cells (x, y)
        todo = torch.ones(B, K, dtype=torch.bool)
        pos = xy_cell.view(B, 1, 2).expand(B, K, 2)
        for _ in range(1000):
            n = int(todo.sum())
            if n == 0:
                break
            # Gamma(alpha, scale) for integer alpha: a sum of alpha Exp(1) draws, times the scale; exact, and
            # it takes our generator (torch's Gamma sampler does not).
            u = torch.rand(n, int(GAMMA_ALPHA), generator=generator)
            d = -torch.log1p(-u).sum(1) * (w / GAMMA_BETA_DIV)            # (n,) distances, cells
            theta = torch.rand(n, generator=generator) * (2 * math.pi)
            step = torch.stack([d * torch.cos(theta), d * torch.sin(theta)], 1)   # (n, 2)
            cand = (pos[todo].float() + step).round().long()
            ok = ((cand[:, 0] >= 0) & (cand[:, 0] < w) & (cand[:, 1] >= 0) & (cand[:, 1] < h)
                  & (cand != pos[todo]).any(1))
            done = todo.nonzero()[ok]                              # (n_ok, 2) (sample, k)
            out[done[:, 0], done[:, 1]] = cand[ok]
            todo[done[:, 0], done[:, 1]] = False
        else:
            raise RuntimeError('gamma negative sampling did not converge (map too small?)')
        parts.append((cell_to_flat(out, w), torch.ones(B, K, dtype=torch.bool)))
    return torch.cat([p[0] for p in parts], 1).to(dev), torch.cat([p[1] for p in parts], 1).to(dev)


# ----------------------------------------------------------------------------- the loss L (Sec. II-A)
def L_con(a, p, v, scores):
    """L_con(a, p, n) = -log(e^{a.p} / (e^{a.p} + sum_k e^{a.n_k})) (Sec. II-A), mean over B, via logsumexp.
    a, p (B, D); the n_k are cells of one map, v = (idx, mask): flat cells (B, N) and the (B, N) bool of those
    that count; scores (B, h*w): the anchor's (a's, or p's for anchor='query') dot product with every cell."""
    pos = (a * p).sum(-1)                                          # (B,) a . p
    neg = scores.gather(1, v[0]).masked_fill(~v[1], float('-inf'))   # (B, N) a . n_k
    return (torch.logsumexp(torch.cat([pos[:, None], neg], 1), 1) - pos).mean()


def L_reg(v, dim=-1):
    """L_reg(v) = ||v||_2 if ||v||_2 > 1 else 0 (Sec. II-A). v (..., D) -> (...), or D along `dim`."""
    n = torch.linalg.vector_norm(v, dim=dim)
    return torch.where(n > 1, n, torch.zeros_like(n))


def pick_place_loss(phi_grasp, phi_place, phi_wrist, grasp_cell, place_cell, wrist_cell, *, negatives='both',
                    K=128, grasp_place=True, reg='mean', reg_weight=1.0, anchor='query', generator=None):
    """The total loss L of Sec. II-A for maps (B, D, h, w) and cells (x, y) (B, 2). Returns (L, terms):

        L = L_con(g, w, v_g) + L_con(g, p, v_g) + L_con(p, w, v_p) + L_con(p, g, v_p)
            + reg_weight * sum of L_reg(v) for v in [g, p, w, v_g,1:K, v_p,1:K]
    Grasp:Place off (grasp_place=False) drops the g<->p terms. K: Gamma negatives per map (ours: 128)."""
    if anchor not in ('map', 'query') or reg not in ('sum', 'mean'):
        raise ValueError(f"anchor must be 'map' or 'query' and reg 'sum' or 'mean', not {anchor!r}, {reg!r}")
    g = gather_cells(phi_grasp, grasp_cell)                        # (B, D)
    p = gather_cells(phi_place, place_cell)                        # (B, D)
    w = gather_cells(phi_wrist, wrist_cell)                        # (B, D) phi_w
    map_wh = (phi_grasp.shape[3], phi_grasp.shape[2])
    v_g = negative_cells(grasp_cell, map_wh, negatives, K, generator)    # cells of phi_grasp (B, N), mask
    v_p = negative_cells(place_cell, map_wh, negatives, K, generator)    # cells of phi_place

    # Note: anchor='map' is L_con as printed: a term scores its map's own embedding (g or p) against the
    # negatives; then phi_w appears only in positives and a large |phi_w| alone drives the wrist terms to 0.
    # Ours, 'query', scores the term's other view (w, p or g): a softmax over the map's cells for that view,
    # the "classification over the image" of Sec. II-B and the offline metric (docs/choices.md).
    def scores(phi, own, others):  # each term's anchor . phi^{(x,y)} at every cell: [(B, h*w)], one bmm
        if anchor == 'map':
            return torch.bmm(own[:, None], phi.flatten(2)).unbind(1) * len(others)   # (B, 1, D) @ (B, D, h*w)
        return torch.bmm(torch.stack(others, 1), phi.flatten(2)).unbind(1)        # (B, n, D) @ (B, D, h*w)

    # The grasp map's terms, then the place map's: the order in which the reported runs summed gradients.
    s_g = scores(phi_grasp, g, [w, p] if grasp_place else [w])
    terms = {'con_gw': L_con(g, w, v_g, s_g[0])}
    if grasp_place:
        terms['con_gp'] = L_con(g, p, v_g, s_g[1])
    s_p = scores(phi_place, p, [w, g] if grasp_place else [w])
    terms['con_pw'] = L_con(p, w, v_p, s_p[0])
    if grasp_place:
        terms['con_pg'] = L_con(p, g, v_p, s_p[1])

    # sum of L_reg(v) for v in [g, p, w, v_g,1:K, v_p,1:K]: the negatives' read off every cell's L_reg
    (idx_g, mask_g), (idx_p, mask_p) = v_g, v_p
    reg_g = L_reg(phi_grasp, dim=1).flatten(1)                     # (B, h*w)
    reg_p = L_reg(phi_place, dim=1).flatten(1)
    r = (L_reg(torch.stack([g, p, w], 1)).sum(1)                   # (B,)
         + (reg_g.gather(1, idx_g) * mask_g).sum(1) + (reg_p.gather(1, idx_p) * mask_p).sum(1))
    # Note: 'sum' is the paper as written; over ~1800 negatives (quick scale) it pins the maps to norm <= 1
    # and the contrastive terms stall. Ours, 'mean', averages over the same list (docs/choices.md).
    terms['reg'] = (r / (3 + mask_g.sum(1) + mask_p.sum(1)) if reg == 'mean' else r).mean()
    return sum(v for k, v in terms.items() if k != 'reg') + reg_weight * terms['reg'], terms
