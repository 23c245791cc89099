"""model.py: losses (Sec. II-A), negatives (Sec. II-B), encoders, offline accuracy."""
import math

import numpy as np
import pytest
import torch

import model as M


def test_contrastive_loss_hand_computed():
    a = torch.tensor([[1.0, 0.0]])
    p = torch.tensor([[2.0, 0.0]])                  # a.p = 2
    n = torch.tensor([[[0.0, 1.0], [-1.0, 0.0]]])   # a.n = 0, -1
    want = -math.log(math.exp(2) / (math.exp(2) + math.exp(0) + math.exp(-1)))
    assert M.contrastive_loss(a, p, n).item() == pytest.approx(want, rel=1e-6)
    # a masked negative does not count
    mask = torch.tensor([[True, False]])
    want = -math.log(math.exp(2) / (math.exp(2) + 1))
    assert M.contrastive_loss(a, p, n, mask).item() == pytest.approx(want, rel=1e-6)


def test_contrastive_loss_mean_over_batch_and_large_logits():
    a = torch.tensor([[10.0, 0.0], [10.0, 0.0]])
    p = torch.tensor([[10.0, 0.0], [-10.0, 0.0]])   # logits +100 and -100
    n = torch.tensor([[[-10.0, 0.0]], [[10.0, 0.0]]])
    loss = M.contrastive_loss(a, p, n)
    assert torch.isfinite(loss)
    # sample 0: ~exp(-200) ~ 0; sample 1: pos -100, neg +100 -> ~200
    assert loss.item() == pytest.approx(100.0, abs=1e-3)
    a.requires_grad_(True)
    M.contrastive_loss(a, p, n).backward()
    assert torch.isfinite(a.grad).all()


def test_magnitude_reg():
    v = torch.tensor([[0.3, 0.4], [3.0, 4.0], [0.0, 0.0], [1.0, 0.0]])
    assert M.magnitude_reg(v).tolist() == pytest.approx([0.0, 5.0, 0.0, 0.0])
    v = v.clone().requires_grad_(True)
    M.magnitude_reg(v).sum().backward()
    assert torch.isfinite(v.grad).all() and v.grad[0].abs().sum() == 0


def test_gamma_negatives_inside_never_positive_median():
    g = torch.Generator().manual_seed(0)
    w, h, K = 200, 200, 4000
    pos = torch.tensor([[100, 100], [0, 0], [199, 57]])
    c = M.gamma_negative_cells(pos, (w, h), K, g)               # (3, K, 2)
    assert c.shape == (3, K, 2)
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
    c = M.gamma_negative_cells(torch.tensor([[0, 0]]), (4, 3), 50, g)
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


def test_hit_rates_mean_of_grasp_and_place_in_the_hits_dtype():
    assert M.hit_rates([True, False, True, True], np.array([0.0, 0.5, 0.5, 0.0])) == \
        {'grasp': 0.75, 'place': 0.25, 'mean': 0.5}
    hits = torch.tensor([True, False, False])                                   # 1/3: fp32 and fp64 differ
    assert M.hit_rates(hits.float().numpy(), hits.float().numpy())['grasp'] == hits.float().mean().item() != 1 / 3
    assert M.hit_rates(hits.numpy(), hits.numpy())['grasp'] == 1 / 3


def _maps(B=2, D=4, h=3, w=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(B, D, *hw, generator=g, requires_grad=True) for hw in ((h, w), (h, w), (2, 2))]


def test_total_loss_terms_and_grasp_place_switch():
    phi_g, phi_p, phi_w = _maps()
    gc, pc, wc = torch.tensor([[1, 1], [3, 2]]), torch.tensor([[0, 2], [2, 0]]), torch.tensor([[1, 1], [1, 1]])
    kw = dict(negatives='full', reg='sum', reg_weight=1.0)
    L_on, t_on = M.pick_place_loss(phi_g, phi_p, phi_w, gc, pc, wc, grasp_place=True, **kw)
    L_off, t_off = M.pick_place_loss(phi_g, phi_p, phi_w, gc, pc, wc, grasp_place=False, **kw)
    assert set(t_on) == {'con_gw', 'con_pw', 'con_gp', 'con_pg', 'reg'} and set(t_off) == {'con_gw', 'con_pw', 'reg'}
    # the four terms, recomputed by hand from the maps
    g, p, w = M.gather_cells(phi_g, gc), M.gather_cells(phi_p, pc), M.gather_cells(phi_w, wc)
    assert torch.allclose(g[1], phi_g[1, :, 2, 3]) and torch.allclose(w[0], phi_w[0, :, 1, 1])
    vg, vp = phi_g.flatten(2).transpose(1, 2), phi_p.flatten(2).transpose(1, 2)   # (B, 12, D)
    mg = torch.ones(2, 12, dtype=torch.bool); mg[0, 5] = mg[1, 11] = False
    mp = torch.ones(2, 12, dtype=torch.bool); mp[0, 8] = mp[1, 2] = False
    reg = (M.magnitude_reg(torch.stack([g, p, w], 1)).sum(1) + (M.magnitude_reg(vg) * mg).sum(1)
           + (M.magnitude_reg(vp) * mp).sum(1)).mean()
    want = (M.contrastive_loss(g, w, vg, mg) + M.contrastive_loss(g, p, vg, mg) + M.contrastive_loss(p, w, vp, mp)
            + M.contrastive_loss(p, g, vp, mp) + reg)
    assert L_on.item() == pytest.approx(want.item(), rel=1e-5)
    assert L_off.item() == pytest.approx((want - M.contrastive_loss(g, p, vg, mg)
                                          - M.contrastive_loss(p, g, vp, mp)).item(), rel=1e-5)
    # anchor='query' swaps anchor and positive in every term, negatives unchanged
    _, t_q = M.pick_place_loss(phi_g, phi_p, phi_w, gc, pc, wc, anchor='query', **kw)
    assert t_q['con_gw'].item() == pytest.approx(M.contrastive_loss(w, g, vg, mg).item(), rel=1e-5)
    assert t_q['con_pg'].item() == pytest.approx(M.contrastive_loss(g, p, vp, mp).item(), rel=1e-5)
    assert t_q['con_gw'].item() != pytest.approx(t_on['con_gw'].item(), rel=1e-3)


def test_grasp_place_off_ignores_gp_similarity():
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
                                 reg='sum')[0].item()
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


def test_basic_block_uses_its_convs():
    torch.manual_seed(0)
    blk = M.BasicBlock(4, 4, 1).eval()
    x = torch.randn(2, 4, 5, 5)
    assert not torch.allclose(blk(x), torch.relu(x))              # the residual branch contributes
    torch.nn.init.zeros_(blk.bn2.weight); torch.nn.init.zeros_(blk.bn2.bias)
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


def test_argmax_and_offline_accuracy_hand_built():
    # map 2x3 cells, stride 4 -> 8x12 px; phi_w matches cell (2, 1) best
    phi_map = torch.zeros(1, 2, 2, 3)
    phi_map[0, :, 1, 2] = torch.tensor([1.0, 1.0])
    phi_map[0, :, 0, 0] = torch.tensor([1.0, -1.0])
    phi_w = torch.tensor([[1.0, 0.5]])
    cell = M.argmax_cell(phi_w, phi_map)
    assert cell.tolist() == [[2, 1]]
    px = M.cell_to_px(cell, 4)
    assert px.tolist() == [[10, 6]]
    seg = -torch.ones(2, 8, 12, dtype=torch.int8)
    seg[0, 4:8, 8:12] = 3                 # the cell (2, 1) lies on object 3
    seg[1, 4:6, 8:10] = 3                 # object covers part of the cell but not its centre px (10, 6)
    hits = M.object_hits(px.expand(2, 2), seg, torch.tensor([3, 3], dtype=torch.int8))
    assert hits.tolist() == [True, False]


@pytest.mark.parametrize('negatives', ['full', 'gamma', 'both'])
@pytest.mark.parametrize('anchor', ['map', 'query'])
@pytest.mark.parametrize('grasp_place', [True, False])
@pytest.mark.parametrize('reg', ['sum', 'mean'])
def test_pick_place_loss_equals_the_gathered_form(negatives, anchor, grasp_place, reg):
    """The loss from whole-map logits equals the equation's form: L_con(a, p, v) on gathered negatives
    v = gather_flat(phi, idx), and L_reg on each gathered vector; values and gradients."""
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
    v_g, v_p = M.gather_flat(maps[0], idx_g), M.gather_flat(maps[1], idx_p)
    con = (lambda a, b, v, m: M.contrastive_loss(a, b, v, m)) if anchor == 'map' else \
        (lambda a, b, v, m: M.contrastive_loss(b, a, v, m))
    ref = {'con_gw': con(g, ww, v_g, m_g), 'con_pw': con(p, ww, v_p, m_p)}
    if grasp_place:
        ref.update(con_gp=con(g, p, v_g, m_g), con_pg=con(p, g, v_p, m_p))
    r = (M.magnitude_reg(torch.stack([g, p, ww], 1)).sum(1) + (M.magnitude_reg(v_g) * m_g).sum(1)
         + (M.magnitude_reg(v_p) * m_p).sum(1))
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


def test_to_input_normalises_in_channels_last_and_encode_matches():
    """to_input is (x / 255 - mean) / std per channel, in channels_last memory; encode
    and PixelEmbedder take uint8 images and give fp32 maps equal to the encoder on to_input's output."""
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (2, 6, 10, 3), dtype=torch.uint8, generator=g)
    want = (rgb.permute(0, 3, 1, 2).double() / 255 - torch.tensor(M.IMAGENET_MEAN, dtype=torch.double).view(1, 3, 1, 1)) \
        / torch.tensor(M.IMAGENET_STD, dtype=torch.double).view(1, 3, 1, 1)
    x = M.to_input(rgb)
    assert x.shape == (2, 3, 6, 10) and x.dtype == torch.float32
    assert x.is_contiguous(memory_format=torch.channels_last)
    assert torch.allclose(x.double(), want, atol=1e-6)
    cfg = M.model_config('tiny', image_size=(32, 24), wrist_size=(16, 16))
    torch.manual_seed(0)
    net = M.PixelEmbedder(cfg).eval()
    bins = torch.randint(0, 256, (2, 24, 32, 3), dtype=torch.uint8, generator=g)
    wrist = torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8, generator=g)
    with torch.no_grad():
        phi_g, phi_p, phi_wm = net(bins, bins.flip(0).numpy(), wrist)
        assert torch.allclose(phi_g, net.phi_B(M.to_input(bins)), atol=1e-5)
        assert torch.allclose(phi_p, net.phi_B(M.to_input(bins.flip(0))), atol=1e-5)
        assert torch.allclose(phi_wm, M.encode(net.phi_W, wrist.numpy()), atol=1e-6)
        assert phi_g.dtype == torch.float32 and M.encode(net.phi_W, wrist, autocast=True).dtype == torch.float32
