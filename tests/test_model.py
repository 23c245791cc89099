"""model.py: the loss L as printed (Sec. II-A), its negatives (Sec. II-B), the encoders, pixels <-> cells."""
import itertools
import math

import numpy as np
import pytest
import torch

import model as M


def seeded(seed):
    return torch.Generator().manual_seed(seed)


def test_L_con_and_L_reg_computed_by_hand():
    a, p = torch.tensor([[1.0, 0.0]]), torch.tensor([[2.0, 0.0]])           # a.p = 2
    scores = torch.tensor([[0.0, -1.0]])                                     # a.n = 0, -1
    idx, every = torch.tensor([[0, 1]]), torch.tensor([[True, True]])
    want = -math.log(math.exp(2) / (math.exp(2) + math.exp(0) + math.exp(-1)))
    assert M.L_con(a, p, (idx, every), scores).item() == pytest.approx(want, rel=1e-6)
    want = -math.log(math.exp(2) / (math.exp(2) + 1))                    # a masked negative does not count
    assert M.L_con(a, p, (idx, torch.tensor([[True, False]])), scores).item() == pytest.approx(want, rel=1e-6)
    a = torch.tensor([[10.0], [10.0]], requires_grad=True)            # logits +-100: the mean of ~0 and ~200
    L = M.L_con(a, torch.tensor([[10.0], [-10.0]]), (idx[:, :1].repeat(2, 1), every[:, :1].repeat(2, 1)),
                a * torch.tensor([[-10.0], [10.0]]))
    L.backward()
    assert L.item() == pytest.approx(100.0, abs=1e-3) and torch.isfinite(a.grad).all()
    v = torch.tensor([[0.3, 0.4], [3.0, 4.0], [0.0, 0.0], [1.0, 0.0]], requires_grad=True)
    assert M.L_reg(v).tolist() == pytest.approx([0.0, 5.0, 0.0, 0.0])
    M.L_reg(v).sum().backward()
    assert torch.isfinite(v.grad).all() and v.grad[0].abs().sum() == 0


def test_negatives_inside_never_the_positive_gamma_with_the_intended_median():
    w, h, K = 200, 200, 4000
    pos = torch.tensor([[100, 100], [0, 0], [199, 57]])
    idx, mask = M.negative_cells(pos, (w, h), 'gamma', K, seeded(0))
    assert idx.shape == mask.shape == (3, K) and mask.all()
    c = M.flat_to_cell(idx, w)                                   # (3, K, 2)
    assert ((c[..., 0] >= 0) & (c[..., 0] < w) & (c[..., 1] >= 0) & (c[..., 1] < h)).all()
    assert not (c == pos[:, None]).all(-1).any()
    # Gamma(alpha=4, scale=w/8) distances truncated by the map edge 100 cells away, as numpy's sampler gives
    rng = np.random.default_rng(0)
    r, th = rng.gamma(4.0, w / 8, 400_000), rng.uniform(0, 2 * np.pi, 400_000)
    x, y = np.round(100 + r * np.cos(th)), np.round(100 + r * np.sin(th))
    ok = (x >= 0) & (x < w) & (y >= 0) & (y < h) & ((x != 100) | (y != 100))
    ref = np.median(np.hypot(x[ok] - 100, y[ok] - 100))
    assert (c[0] - pos[0]).float().norm(dim=-1).median().item() == pytest.approx(ref, rel=0.04)
    assert 60 < ref < 80                                         # the truncation matters: a real check
    pos = torch.tensor([[2, 1], [0, 0]])                         # a small map, and 'full', 'both'
    idx, mask = M.negative_cells(pos, (4, 3), 'full', 5)
    assert idx.shape == (2, 12) and mask.sum(1).tolist() == [11, 11] and not mask[0, 6] and not mask[1, 0]
    idx_g, mask_g = M.negative_cells(pos, (4, 3), 'gamma', 5, seeded(1))
    assert idx_g.shape == (2, 5) and mask_g.all() and (idx_g != torch.tensor([[6], [0]])).all()
    idx_b, mask_b = M.negative_cells(pos, (4, 3), 'both', 5, seeded(1))
    assert torch.equal(idx_b, torch.cat([idx, idx_g], 1))
    assert torch.equal(mask_b, torch.cat([mask, mask_g], 1))


def test_pixels_cells_and_flat_indices():
    px = torch.tensor([[0, 0], [3, 4], [127, 95], [5, 9]])
    assert M.px_to_cell(px, 4).tolist() == [[0, 0], [0, 1], [31, 23], [1, 2]]
    cells = torch.tensor([[x, y] for y in range(3) for x in range(5)])           # (x, y), row by row
    assert M.cell_to_px(cells, 4)[-1].tolist() == [18, 10]                      # the centre px of cell (4, 2)
    assert torch.equal(M.px_to_cell(M.cell_to_px(cells, 8), 8), cells)
    assert M.cell_to_flat(cells, 5).tolist() == list(range(15))
    assert torch.equal(M.flat_to_cell(torch.arange(15), 5), cells)
    phi_wrist = torch.randn(2, 4, 3, 5)
    want = torch.stack([phi_wrist[0, :, 1, 2], phi_wrist[1, :, 2, 0]])      # stride 4: cells (2, 1), (0, 2)
    assert torch.equal(M.phi_w_at(phi_wrist, np.array([[9, 5], [0, 11]]), 4), want)


# L, its 'reg' term and a random projection of dL/d(maps) of pick_place_loss, computed in float64 with the
# model.py of before the rewrite to the paper's form (the loss of the runs reported); every switch value.
BEFORE = {
    ('full', 'map', True, 'sum'): (39.34300131372105, 50.871802118334465, -1.8399552227948877),
    ('gamma', 'map', False, 'mean'): (5.4613884179874255, 1.1820315050956915, -0.1507338266381429),
    ('gamma', 'query', True, 'sum'): (19.437587459962582, 20.094535586626755, -3.129671812957463),
    ('both', 'query', False, 'sum'): (41.132554932159024, 67.66572932631918, -3.1023868983094625),
}


@pytest.mark.parametrize('negatives, anchor, grasp_place, reg', list(itertools.product(
    ['full', 'gamma', 'both'], ['map', 'query'], [True, False], ['sum', 'mean'])))
def test_pick_place_loss_is_the_loss_as_printed_and_of_the_runs_reported(negatives, anchor, grasp_place, reg):
    """L is Sec. II-A's four L_con plus reg_weight times the L_reg sum, values and gradients; and BEFORE's."""
    g = seeded(0)
    B, D, h, w = 3, 5, 4, 6
    maps = [(0.6 * torch.randn(B, D, *hw, generator=g, dtype=torch.float64)).requires_grad_()
            for hw in ((h, w), (h, w), (3, 3))]                    # norms about 1: some cells have L_reg > 0
    R = [torch.randn(m.shape, generator=g, dtype=torch.float64) for m in maps]
    gc, pc = torch.tensor([[0, 0], [5, 3], [2, 1]]), torch.tensor([[1, 2], [4, 0], [5, 3]])
    wc = torch.tensor([[1, 1], [0, 2], [2, 0]])
    L, terms = M.pick_place_loss(*maps, gc, pc, wc, negatives=negatives, K=7, grasp_place=grasp_place,
                                 reg=reg, reg_weight=0.5, anchor=anchor, generator=seeded(3))
    grads = torch.autograd.grad(L, maps)
    switches = (negatives, anchor, grasp_place, reg)
    if switches == ('both', 'query', True, 'mean'):                                 # one default each: ours
        L_ours, _ = M.pick_place_loss(*maps, gc, pc, wc, K=7, reg_weight=0.5, generator=seeded(3))
        assert torch.equal(L, L_ours)
        for bad in (dict(reg='max'), dict(anchor='wrist'), dict(negatives='some')):
            with pytest.raises(ValueError, match='must be'):
                M.pick_place_loss(*maps, gc, pc, wc, **bad)
    if switches in BEFORE:
        dL = sum((a * r).sum() for a, r in zip(grads, R)).item()
        assert (L.item(), terms['reg'].item(), dL) == pytest.approx(BEFORE[switches], abs=1e-6, rel=0)
    gen = seeded(3)                                                # the same negatives, in the same order
    (idx_g, m_g), (idx_p, m_p) = (M.negative_cells(c, (w, h), negatives, 7, gen) for c in (gc, pc))
    g, p, ww = (M.gather_cells(m, c) for m, c in zip(maps, (gc, pc, wc)))
    assert torch.equal(g[1], maps[0][1, :, 3, 5]) and torch.equal(ww[1], maps[2][1, :, 2, 0])
    v_g, v_p = (m.flatten(2).transpose(1, 2)[torch.arange(B)[:, None], i] for m, i in ((maps[0], idx_g),
                                                                                       (maps[1], idx_p)))

    def con(a, p, n, mask):     # L_con(a, p, n) as printed, on gathered n (B, N, D) where mask (B, N)
        a, p = (a, p) if anchor == 'map' else (p, a)
        neg = torch.einsum('bd,bkd->bk', a, n).masked_fill(~mask, float('-inf'))
        return -torch.cat([(a * p).sum(-1, keepdim=True), neg], 1).log_softmax(1)[:, 0].mean()
    ref = {'con_gw': con(g, ww, v_g, m_g), 'con_pw': con(p, ww, v_p, m_p)}
    if grasp_place:
        ref.update(con_gp=con(g, p, v_g, m_g), con_pg=con(p, g, v_p, m_p))
    r = M.L_reg(torch.stack([g, p, ww], 1)).sum(1) + (M.L_reg(v_g) * m_g).sum(1) + (M.L_reg(v_p) * m_p).sum(1)
    ref['reg'] = (r / (3 + m_g.sum(1) + m_p.sum(1)) if reg == 'mean' else r).mean()
    values = lambda d: {k: v.item() for k, v in d.items()}
    assert values(terms) == pytest.approx(values(ref), rel=1e-9)
    L_ref = sum(v for k, v in ref.items() if k != 'reg') + 0.5 * ref['reg']
    assert L.item() == pytest.approx(L_ref.item(), rel=1e-9)
    for a, b in zip(grads, torch.autograd.grad(L_ref, maps)):
        assert torch.allclose(a, b, rtol=0, atol=1e-9)


def test_paper_and_quick_architectures_and_check_fits():
    cfg = M.model_config('paper')
    assert cfg.blocks == (3, 4, 6, 3) and cfg.out_stride == 8 and cfg.stage_strides == [4, 8, 16, 32]
    enc = M.Encoder(cfg)
    assert sum(isinstance(m, torch.nn.Conv2d) and m.kernel_size == (3, 3) for m in enc.stages.modules()) == 32
    assert enc(torch.rand(1, 3, 64, 96)).shape == (1, 64, 8, 12)           # ResNet-34's 16 blocks, stride 8
    quick = M.model_config('quick')                                        # a linear 4x4/4 patchify stem
    assert quick.stem_stride == 4 and not quick.stem_norm and len(M.Encoder(quick).stem) == 1
    assert M.Encoder(quick)(torch.rand(1, 3, 64, 96)).shape == (1, quick.D, 8, 12)
    M.check_fits(quick, (256, 192), (64, 64))
    with pytest.raises(ValueError, match='built for .* not divisible by the trunk stride 32'):
        M.check_fits(quick, (260, 192), (64, 64))


def test_encode_normalises_in_the_memory_format_and_the_embedder_gives_its_maps_to_both_encoders():
    """encode feeds (x / 255 - mean) / std in the encoder's memory format; the loss reaches both encoders."""
    g = seeded(0)
    rgb = torch.randint(0, 256, (2, 6, 10, 3), dtype=torch.uint8, generator=g)
    mean, std = (torch.tensor(c).double()[:, None, None] for c in (M.IMAGENET_MEAN, M.IMAGENET_STD))
    want = (rgb.permute(0, 3, 1, 2).double() / 255 - mean) / std
    inputs = torch.nn.Conv2d(3, 3, 1, bias=False)              # an "encoder" that returns its input
    torch.nn.init.eye_(inputs.weight[..., 0, 0])
    for inputs.memory_format in (torch.channels_last, torch.contiguous_format):
        with torch.no_grad():
            x = M.encode(inputs, rgb.numpy())
        assert x.dtype == torch.float32 and x.is_contiguous(memory_format=inputs.memory_format)
        assert torch.allclose(x.double(), want, atol=1e-6)
    torch.manual_seed(0)
    cfg = M.model_config('tiny', image_size=(32, 24), wrist_size=(16, 16))
    net = M.PixelEmbedder(cfg).eval()
    bins = torch.randint(0, 256, (2, 24, 32, 3), dtype=torch.uint8, generator=g)
    wrist = torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8, generator=g)
    maps = net(bins, bins.flip(0).numpy(), wrist)
    assert cfg.out_stride == 4 and [m.shape for m in maps] == [(2, cfg.D, 6, 8)] * 2 + [(2, cfg.D, 4, 4)]
    with torch.no_grad():
        for got, enc, x in zip(maps, (net.phi_B, net.phi_B, net.phi_W), (bins, bins.flip(0), wrist.numpy())):
            assert got.dtype == torch.float32 and torch.allclose(got, M.encode(enc, x), atol=1e-5)
        assert M.encode(net.phi_W, wrist, autocast=True).dtype == torch.float32
    c = torch.tensor([[1, 1], [1, 0]])
    M.pick_place_loss(*maps, c, c, c, K=4, generator=seeded(0))[0].backward()      # reaches both encoders
    for enc in (net.phi_B, net.phi_W):
        for conv in (enc.stem[0], enc.stages[0][0].conv2, enc.head):        # conv2: the residual branch
            assert conv.weight.grad.abs().sum() > 0
    assert net.phi_B.stem[0].weight.data_ptr() != net.phi_W.stem[0].weight.data_ptr()
