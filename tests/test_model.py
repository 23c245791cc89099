"""model.py: losses (Sec. II-A), negatives (Sec. II-B), encoders, pixels <-> cells."""
import math

import numpy as np
import pytest
import torch

import model as M


def L_con_as_printed(a, p, n, mask):
    """L_con(a, p, n) of Sec. II-A on gathered negatives n (B, N, D), those with mask (B, N) counting."""
    neg = torch.einsum('bd,bkd->bk', a, n).masked_fill(~mask, float('-inf'))
    return -torch.cat([(a * p).sum(-1, keepdim=True), neg], 1).log_softmax(1)[:, 0].mean()


def gathered(phi_map, idx):
    """(B, D, h, w) map at (B, N) flat cells -> (B, N, D) embeddings."""
    return phi_map.flatten(2).transpose(1, 2)[torch.arange(len(idx))[:, None], idx]


def test_L_con_hand_computed():
    a = torch.tensor([[1.0, 0.0]])
    p = torch.tensor([[2.0, 0.0]])                  # a.p = 2
    phi = torch.tensor([[0.0, 1.0], [-1.0, 0.0]]).T.reshape(1, 2, 1, 2)   # cells n = (0, 1), (-1, 0)
    scores = torch.einsum('bd,bdhw->bhw', a, phi).flatten(1)             # a.n = 0, -1
    idx, every = torch.tensor([[0, 1]]), torch.tensor([[True, True]])
    want = -math.log(math.exp(2) / (math.exp(2) + math.exp(0) + math.exp(-1)))
    assert M.L_con(a, p, (idx, every), scores).item() == pytest.approx(want, rel=1e-6)
    # a masked negative does not count
    want = -math.log(math.exp(2) / (math.exp(2) + 1))
    assert M.L_con(a, p, (idx, torch.tensor([[True, False]])), scores).item() == pytest.approx(want, rel=1e-6)


def test_L_con_mean_over_batch_and_large_logits():
    a = torch.tensor([[10.0, 0.0], [10.0, 0.0]])
    p = torch.tensor([[10.0, 0.0], [-10.0, 0.0]])   # logits +100 and -100
    n = torch.tensor([[-10.0, 0.0], [10.0, 0.0]]).view(2, 2, 1, 1)   # one negative cell each
    v = (torch.zeros(2, 1, dtype=torch.long), torch.ones(2, 1, dtype=torch.bool))
    L = lambda a: M.L_con(a, p, v, torch.einsum('bd,bdhw->bhw', a, n).flatten(1))
    assert torch.isfinite(L(a))
    # sample 0: ~exp(-200) ~ 0; sample 1: pos -100, neg +100 -> ~200
    assert L(a).item() == pytest.approx(100.0, abs=1e-3)
    a.requires_grad_(True)
    L(a).backward()
    assert torch.isfinite(a.grad).all()


def test_L_reg():
    v = torch.tensor([[0.3, 0.4], [3.0, 4.0], [0.0, 0.0], [1.0, 0.0]])
    assert M.L_reg(v).tolist() == pytest.approx([0.0, 5.0, 0.0, 0.0])
    v = v.clone().requires_grad_(True)
    M.L_reg(v).sum().backward()
    assert torch.isfinite(v.grad).all() and v.grad[0].abs().sum() == 0


def test_gamma_negatives_inside_never_positive_median():
    g = torch.Generator().manual_seed(0)
    w, h, K = 200, 200, 4000
    pos = torch.tensor([[100, 100], [0, 0], [199, 57]])
    idx, mask = M.negative_cells(pos, (w, h), 'gamma', K, g)
    assert idx.shape == mask.shape == (3, K) and mask.all()
    c = M.flat_to_cell(idx, w)                                   # (3, K, 2)
    assert ((c[..., 0] >= 0) & (c[..., 0] < w) & (c[..., 1] >= 0) & (c[..., 1] < h)).all()
    assert not (c == pos[:, None]).all(-1).any()
    d = (c[0] - pos[0]).float().norm(dim=-1)
    # intended: Gamma(alpha=4, scale=w/8) distances (median 3.67 * 25 = 92 cells), truncated by the map
    # edge 100 cells away; reference from numpy's own Gamma sampler with the same rejection
    rng = np.random.default_rng(0)
    r, th = rng.gamma(4.0, w / 8, 400_000), rng.uniform(0, 2 * np.pi, 400_000)
    x, y = np.round(100 + r * np.cos(th)), np.round(100 + r * np.sin(th))
    ok = (x >= 0) & (x < w) & (y >= 0) & (y < h) & ((x != 100) | (y != 100))
    ref = np.median(np.hypot(x[ok] - 100, y[ok] - 100))
    assert d.median().item() == pytest.approx(ref, rel=0.04)
    assert 60 < ref < 80                                         # truncation matters: a real check
    # a small map, positive in a corner: still valid
    c = M.flat_to_cell(M.negative_cells(torch.tensor([[0, 0]]), (4, 3), 'gamma', 50, g)[0], 4)
    assert not (c == 0).all(-1).any() and (c[..., 0] < 4).all() and (c[..., 1] < 3).all()


def test_negative_cells_modes():
    pos = torch.tensor([[2, 1], [0, 0]])
    idx, mask = M.negative_cells(pos, (4, 3), 'full', 5)
    assert idx.shape == (2, 12) and mask.sum(1).tolist() == [11, 11]
    assert not mask[0, 1 * 4 + 2] and not mask[1, 0]             # full excludes the positive
    idx_g, mask_g = M.negative_cells(pos, (4, 3), 'gamma', 5, torch.Generator().manual_seed(1))
    assert idx_g.shape == (2, 5) and mask_g.all()
    assert (idx_g != (pos[:, 1] * 4 + pos[:, 0])[:, None]).all()
    idx_b, mask_b = M.negative_cells(pos, (4, 3), 'both', 5, torch.Generator().manual_seed(1))
    assert torch.equal(idx_b, torch.cat([idx, idx_g], 1)) and torch.equal(mask_b, torch.cat([mask, mask_g], 1))


def test_px_cell_roundtrip():
    px = torch.tensor([[0, 0], [3, 4], [127, 95], [5, 9]])
    assert M.px_to_cell(px, 4).tolist() == [[0, 0], [0, 1], [31, 23], [1, 2]]
    cells = torch.tensor([[0, 0], [31, 23]])
    assert M.cell_to_px(cells, 4).tolist() == [[2, 2], [126, 94]]
    assert torch.equal(M.px_to_cell(M.cell_to_px(cells, 8), 8), cells)
    assert (M.px_to_cell(np.array([[9, 17]]), 8) == [[1, 2]]).all()


def test_flat_index_is_row_major_and_phi_w_at_reads_the_suction_cell():
    w, h = 5, 3
    cells = torch.tensor([[x, y] for y in range(h) for x in range(w)])           # (x, y), row by row
    assert M.cell_to_flat(cells, w).tolist() == list(range(w * h))
    assert torch.equal(M.flat_to_cell(torch.arange(w * h), w), cells)
    phi_wrist = torch.randn(2, 4, h, w)
    wrist_px = np.array([[9, 5], [0, 11]])                                       # stride 4: cells (2, 1), (0, 2)
    assert torch.equal(M.phi_w_at(phi_wrist, wrist_px, 4), torch.stack([phi_wrist[0, :, 1, 2], phi_wrist[1, :, 2, 0]]))


def _maps(B=2, D=4, h=3, w=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(B, D, *hw, generator=g, requires_grad=True) for hw in ((h, w), (h, w), (2, 2))]


def test_total_loss_terms_and_grasp_place_switch():
    phi_g, phi_p, phi_w = _maps()
    gc, pc, wc = torch.tensor([[1, 1], [3, 2]]), torch.tensor([[0, 2], [2, 0]]), torch.tensor([[1, 1], [1, 1]])
    kw = dict(negatives='full', reg='sum', reg_weight=1.0, anchor='map')
    L_on, t_on = M.pick_place_loss(phi_g, phi_p, phi_w, gc, pc, wc, grasp_place=True, **kw)
    L_off, t_off = M.pick_place_loss(phi_g, phi_p, phi_w, gc, pc, wc, grasp_place=False, **kw)
    assert set(t_on) == {'con_gw', 'con_pw', 'con_gp', 'con_pg', 'reg'} and set(t_off) == {'con_gw', 'con_pw', 'reg'}
    # the four terms, recomputed by hand from the maps
    g, p, w = M.gather_cells(phi_g, gc), M.gather_cells(phi_p, pc), M.gather_cells(phi_w, wc)
    assert torch.allclose(g[1], phi_g[1, :, 2, 3]) and torch.allclose(w[0], phi_w[0, :, 1, 1])
    vg, vp = phi_g.flatten(2).transpose(1, 2), phi_p.flatten(2).transpose(1, 2)   # (B, 12, D)
    mg = torch.ones(2, 12, dtype=torch.bool)
    mg[0, 5] = mg[1, 11] = False                                                  # the positives' cells
    mp = torch.ones(2, 12, dtype=torch.bool)
    mp[0, 8] = mp[1, 2] = False
    reg = (M.L_reg(torch.stack([g, p, w], 1)).sum(1) + (M.L_reg(vg) * mg).sum(1)
           + (M.L_reg(vp) * mp).sum(1)).mean()
    con = L_con_as_printed
    want = con(g, w, vg, mg) + con(g, p, vg, mg) + con(p, w, vp, mp) + con(p, g, vp, mp) + reg
    assert L_on.item() == pytest.approx(want.item(), rel=1e-5)
    assert L_off.item() == pytest.approx((want - con(g, p, vg, mg) - con(p, g, vp, mp)).item(), rel=1e-5)
    # anchor='query' (the default) swaps anchor and positive in every term, negatives unchanged
    _, t_q = M.pick_place_loss(phi_g, phi_p, phi_w, gc, pc, wc, **{**kw, 'anchor': 'query'})
    assert t_q['con_gw'].item() == pytest.approx(con(w, g, vg, mg).item(), rel=1e-5)
    assert t_q['con_pg'].item() == pytest.approx(con(g, p, vp, mp).item(), rel=1e-5)
    assert t_q['con_gw'].item() != pytest.approx(t_on['con_gw'].item(), rel=1e-3)


@pytest.mark.parametrize('anchor', ['map', 'query'])
def test_grasp_place_off_ignores_gp_similarity(anchor):
    # g = (1, u, 0), p = (1, u cos t, u sin t), w = (1, 0, 0), other cells (0.5, 0, 0): as t varies only
    # g.p = 1 + u^2 cos t changes; g.w, p.w, every g/p.negative logit and every norm stay fixed
    def loss(t, grasp_place):
        u = 2.0
        phi_g = torch.tensor([0.5, 0.0, 0.0]).view(1, 3, 1, 1).repeat(1, 1, 2, 2)
        phi_p = phi_g.clone()
        phi_g[0, :, 0, 0] = torch.tensor([1.0, u, 0.0])
        phi_p[0, :, 0, 0] = torch.tensor([1.0, u * math.cos(t), u * math.sin(t)])
        phi_w = torch.tensor([1.0, 0.0, 0.0]).view(1, 3, 1, 1)
        z = torch.zeros(1, 2, dtype=torch.long)
        return M.pick_place_loss(phi_g, phi_p, phi_w, z, z, z, negatives='full', grasp_place=grasp_place,
                                 reg='sum', anchor=anchor)[0].item()
    assert loss(0.0, False) == pytest.approx(loss(2.5, False), abs=1e-6)
    assert abs(loss(0.0, True) - loss(2.5, True)) > 1.0


def test_reg_mean_and_weight():
    phi_g, phi_p, phi_w = [m * 10 for m in _maps()]
    c = torch.zeros(2, 2, dtype=torch.long)
    _, t_sum = M.pick_place_loss(phi_g, phi_p, phi_w, c, c, c, negatives='full', reg='sum')
    _, t_mean = M.pick_place_loss(phi_g, phi_p, phi_w, c, c, c, negatives='full', reg='mean')
    assert t_mean['reg'].item() == pytest.approx(t_sum['reg'].item() / (3 + 11 + 11), rel=1e-5)
    L0, t0 = M.pick_place_loss(phi_g, phi_p, phi_w, c, c, c, negatives='full', reg_weight=0.0)
    L1, _ = M.pick_place_loss(phi_g, phi_p, phi_w, c, c, c, negatives='full', reg_weight=0.5)
    assert (L1 - L0).item() == pytest.approx(0.5 * t0['reg'].item(), rel=1e-5)
    L_default, _ = M.pick_place_loss(phi_g, phi_p, phi_w, c, c, c, negatives='full')   # our defaults: mean, query
    L_ours, _ = M.pick_place_loss(phi_g, phi_p, phi_w, c, c, c, negatives='full', reg='mean', anchor='query')
    assert torch.equal(L_default, L_ours)
    for bad in (dict(reg='max'), dict(anchor='wrist')):
        with pytest.raises(ValueError, match='must be'):
            M.pick_place_loss(phi_g, phi_p, phi_w, c, c, c, negatives='full', **bad)


def test_basic_block_uses_its_convs():
    torch.manual_seed(0)
    blk = M.BasicBlock(4, 4, 1).eval()
    x = torch.randn(2, 4, 5, 5)
    assert not torch.allclose(blk(x), torch.relu(x))              # the residual branch contributes
    torch.nn.init.zeros_(blk.bn2.weight)
    torch.nn.init.zeros_(blk.bn2.bias)
    assert torch.allclose(blk(x), torch.relu(x))                  # ... through conv2/bn2 only
    down = M.BasicBlock(4, 8, 2)
    assert down(x).shape == (2, 8, 3, 3)


@pytest.mark.parametrize('preset', ['tiny', 'quick'])
def test_encoder_shapes_and_gradients_reach_both(preset):
    cfg = M.model_config(preset)
    m = M.PixelEmbedder(cfg)
    (W, H), (w, h) = cfg.image_size, cfg.wrist_size
    s = cfg.out_stride
    u8 = lambda hh, ww: torch.randint(0, 256, (2, hh, ww, 3), dtype=torch.uint8)
    out = m(u8(H, W), u8(H, W), u8(h, w))
    assert [o.shape for o in out] == [(2, cfg.D, H // s, W // s)] * 2 + [(2, cfg.D, h // s, w // s)]
    c = torch.tensor([[1, 1], [2, 0]])
    loss, _ = M.pick_place_loss(*out, c, c, c, negatives='both', K=4, generator=torch.Generator().manual_seed(0))
    loss.backward()
    for enc in (m.phi_B, m.phi_W):
        assert enc.stem[0].weight.grad.abs().sum() > 0 and enc.head.weight.grad.abs().sum() > 0
    assert m.phi_B.stem[0].weight.data_ptr() != m.phi_W.stem[0].weight.data_ptr()


def test_paper_config_is_resnet34_stride8():
    cfg = M.model_config('paper')
    assert cfg.blocks == (3, 4, 6, 3) and cfg.out_stride == 8 and cfg.stage_strides == [4, 8, 16, 32]
    enc = M.Encoder(cfg)
    n_conv3 = sum(1 for mod in enc.stages.modules() if isinstance(mod, torch.nn.Conv2d) and mod.kernel_size == (3, 3))
    assert n_conv3 == 32                                            # 16 basic blocks x 2
    assert enc(torch.rand(1, 3, 64, 96)).shape == (1, 64, 8, 12)


def test_check_fits():
    cfg = M.model_config('quick')
    M.check_fits(cfg, (256, 192), (64, 64))
    with pytest.raises(ValueError, match='built for'):
        M.check_fits(cfg, (128, 96), (64, 64))
    with pytest.raises(ValueError, match='divisible'):
        M.check_fits(M.model_config('quick', image_size=(260, 192)), (260, 192), (64, 64))


@pytest.mark.parametrize('negatives', ['full', 'gamma', 'both'])
@pytest.mark.parametrize('anchor', ['map', 'query'])
@pytest.mark.parametrize('grasp_place', [True, False])
@pytest.mark.parametrize('reg', ['sum', 'mean'])
def test_pick_place_loss_equals_the_gathered_form(negatives, anchor, grasp_place, reg):
    """The loss from whole-map logits equals the equation's form: L_con(a, p, v) on gathered negative
    embeddings v, and L_reg on each gathered vector; values and gradients."""
    torch.manual_seed(0)
    B, D, h, w = 3, 5, 4, 6
    maps = [(2 * torch.randn(B, D, h, w)).requires_grad_() for _ in range(2)]
    wmap = (2 * torch.randn(B, D, 3, 3)).requires_grad_()
    gc, pc = torch.tensor([[0, 0], [5, 3], [2, 1]]), torch.tensor([[1, 2], [4, 0], [5, 3]])
    wc = torch.tensor([[1, 1]] * B)
    L, terms = M.pick_place_loss(*maps, wmap, gc, pc, wc, negatives=negatives, K=7, grasp_place=grasp_place,
                                 reg=reg, anchor=anchor, generator=torch.Generator().manual_seed(3))
    gen = torch.Generator().manual_seed(3)               # the same negatives, drawn in the same order
    idx_g, m_g = M.negative_cells(gc, (w, h), negatives, 7, gen)
    idx_p, m_p = M.negative_cells(pc, (w, h), negatives, 7, gen)
    g, p, ww = M.gather_cells(maps[0], gc), M.gather_cells(maps[1], pc), M.gather_cells(wmap, wc)
    v_g, v_p = gathered(maps[0], idx_g), gathered(maps[1], idx_p)
    con = (lambda a, b, v, m: L_con_as_printed(a, b, v, m)) if anchor == 'map' else \
        (lambda a, b, v, m: L_con_as_printed(b, a, v, m))
    ref = {'con_gw': con(g, ww, v_g, m_g), 'con_pw': con(p, ww, v_p, m_p)}
    if grasp_place:
        ref.update(con_gp=con(g, p, v_g, m_g), con_pg=con(p, g, v_p, m_p))
    r = (M.L_reg(torch.stack([g, p, ww], 1)).sum(1) + (M.L_reg(v_g) * m_g).sum(1)
         + (M.L_reg(v_p) * m_p).sum(1))
    if reg == 'mean':
        r = r / (3 + m_g.sum(1) + m_p.sum(1))
    ref['reg'] = r.mean()
    assert set(terms) == set(ref)
    for k in ref:
        assert terms[k].item() == pytest.approx(ref[k].item(), rel=1e-5), k
    L_ref = sum(v for k, v in ref.items() if k != 'reg') + ref['reg']
    grads = torch.autograd.grad(L, maps + [wmap])
    grads_ref = torch.autograd.grad(L_ref, maps + [wmap])
    for a, b in zip(grads, grads_ref):
        assert torch.allclose(a, b, atol=1e-5)


class Inputs(torch.nn.Module):
    """An "encoder" that returns its input: what encode feeds an encoder."""

    def __init__(self, memory_format):
        super().__init__()
        self.memory_format, self.w = memory_format, torch.nn.Parameter(torch.zeros(1))

    def forward(self, x):
        return x


def test_encode_normalises_in_the_encoders_memory_format_and_the_embedder_matches():
    """encode feeds the encoder (x / 255 - mean) / std per channel, (N, 3, H, W), in its memory format;
    PixelEmbedder takes uint8 images and gives fp32 maps equal to encode's for each image set."""
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (2, 6, 10, 3), dtype=torch.uint8, generator=g)
    mean, std = (torch.tensor(c, dtype=torch.double).view(1, 3, 1, 1) for c in (M.IMAGENET_MEAN, M.IMAGENET_STD))
    want = (rgb.permute(0, 3, 1, 2).double() / 255 - mean) / std
    for fmt in (torch.channels_last, torch.contiguous_format):
        x = M.encode(Inputs(fmt), rgb.numpy())
        assert x.shape == (2, 3, 6, 10) and x.dtype == torch.float32
        assert x.is_contiguous(memory_format=fmt)
        assert torch.allclose(x.double(), want, atol=1e-6)
    cfg = M.model_config('tiny', image_size=(32, 24), wrist_size=(16, 16))
    torch.manual_seed(0)
    net = M.PixelEmbedder(cfg).eval()
    bins = torch.randint(0, 256, (2, 24, 32, 3), dtype=torch.uint8, generator=g)
    wrist = torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8, generator=g)
    with torch.no_grad():
        phi_g, phi_p, phi_wm = net(bins, bins.flip(0).numpy(), wrist)
        assert torch.allclose(phi_g, M.encode(net.phi_B, bins), atol=1e-5)
        assert torch.allclose(phi_p, M.encode(net.phi_B, bins.flip(0)), atol=1e-5)
        assert torch.allclose(phi_wm, M.encode(net.phi_W, wrist.numpy()), atol=1e-6)
        assert phi_g.dtype == torch.float32 and M.encode(net.phi_W, wrist, autocast=True).dtype == torch.float32


# L, its 'reg' term and a random projection of dL/d(maps) of pick_place_loss, computed in float64 with the
# model.py of before the rewrite to the paper's form (the loss of the runs reported), for every switch.
BEFORE = {
    ('full', 'map', True, 'sum'): (39.34300131372105, 50.871802118334465, -1.8399552227948877),
    ('full', 'map', True, 'mean'): (14.42620027616947, 1.0382000432313159, -0.36040025751324656),
    ('full', 'map', False, 'sum'): (32.47603159079041, 50.871802118334465, -1.2437527164074387),
    ('full', 'map', False, 'mean'): (7.559230553238838, 1.0382000432313159, 0.23580224887420353),
    ('full', 'query', True, 'sum'): (38.913979142064505, 50.871802118334465, -2.761650563119372),
    ('full', 'query', True, 'mean'): (13.99717810451293, 1.0382000432313159, -1.28209559783773),
    ('full', 'query', False, 'sum'): (32.186071075226224, 50.871802118334465, -1.8643093349172821),
    ('full', 'query', False, 'mean'): (7.269270037674647, 1.0382000432313159, -0.3847543696356401),
    ('gamma', 'map', True, 'sum'): (19.680341800342724, 20.094535586626755, -2.2075120419712526),
    ('gamma', 'map', True, 'mean'): (10.224089759577192, 1.1820315050956915, -1.0111342585514487),
    ('gamma', 'map', False, 'sum'): (14.917640458752956, 20.094535586626755, -1.3471116100579463),
    ('gamma', 'map', False, 'mean'): (5.4613884179874255, 1.1820315050956915, -0.1507338266381429),
    ('gamma', 'query', True, 'sum'): (19.437587459962582, 20.094535586626755, -3.129671812957463),
    ('gamma', 'query', True, 'mean'): (9.98133541919705, 1.1820315050956915, -1.93329402953766),
    ('gamma', 'query', False, 'sum'): (14.645777467943523, 20.094535586626755, -1.4591977764552544),
    ('gamma', 'query', False, 'mean'): (5.189525427177991, 1.1820315050956915, -0.2628199930354509),
    ('both', 'map', True, 'sum'): (48.84529665128783, 67.66572932631918, -3.2047337134894724),
    ('both', 'map', True, 'mean'): (15.549461585956172, 1.0740591956558598, -0.5246189260201729),
    ('both', 'map', False, 'sum'): (41.42943371496787, 67.66572932631918, -2.530534581121614),
    ('both', 'map', False, 'mean'): (8.133598649636207, 1.0740591956558598, 0.1495802063476854),
    ('both', 'query', True, 'sum'): (48.4477166650543, 67.66572932631918, -4.335404518543805),
    ('both', 'query', True, 'mean'): (15.151881599722639, 1.0740591956558598, -1.655289731074506),
    ('both', 'query', False, 'sum'): (41.132554932159024, 67.66572932631918, -3.1023868983094625),
    ('both', 'query', False, 'mean'): (7.836719866827368, 1.0740591956558598, -0.4222721108401617),
}


@pytest.mark.parametrize('switches', sorted(BEFORE))
def test_pick_place_loss_equals_the_loss_of_the_runs_reported(switches):
    """Same negatives (the generator's draws in the same order), same reductions: L, L_reg and the
    gradients equal those of the loss the reported runs trained with, within 1e-6."""
    negatives, anchor, grasp_place, reg = switches
    g = torch.Generator().manual_seed(0)
    B, D, h, w = 3, 5, 4, 6
    maps = [(0.6 * torch.randn(B, D, *hw, generator=g, dtype=torch.float64)).requires_grad_()
            for hw in ((h, w), (h, w), (3, 3))]                    # norms about 1: some cells have L_reg > 0
    R = [torch.randn(m.shape, generator=g, dtype=torch.float64) for m in maps]
    gc, pc = torch.tensor([[0, 0], [5, 3], [2, 1]]), torch.tensor([[1, 2], [4, 0], [5, 3]])
    wc = torch.tensor([[1, 1], [0, 2], [2, 0]])
    L, terms = M.pick_place_loss(*maps, gc, pc, wc, negatives=negatives, K=7, grasp_place=grasp_place, reg=reg,
                                 reg_weight=0.5, anchor=anchor, generator=torch.Generator().manual_seed(3))
    grads = torch.autograd.grad(L, maps)
    got = (L.item(), terms['reg'].item(), sum((a * r).sum() for a, r in zip(grads, R)).item())
    assert got == pytest.approx(BEFORE[switches], abs=1e-6, rel=0)


def test_the_quick_model_has_a_linear_patchify_stem():
    """quick's stem: one 4x4/4 conv, no norm (presets.MODELS)."""
    quick = M.model_config('quick')
    assert quick.stem_stride == 4 and not quick.stem_norm and len(M.Encoder(quick).stem) == 1
