"""The memory format of the encoders (model.Encoder.memory_format) and the oneDNN abort it steers around.

oneDNN's AVX2 kernel for the weight gradient of a strided 1x1 convolution with fewer than 8 input channels
in channels_last memory corrupts the heap (docs/benchmarks.md). The shapes that aborted train here in a
subprocess with oneDNN capped at AVX2 (ONEDNN_MAX_CPU_ISA; a no-op on an AVX2-only CPU), so that an abort
or a hang fails the test on every CPU instead of killing pytest.
"""
import os
import subprocess
import sys

import pytest
import torch

import model as M
import train

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# (model preset, --width-div) of every narrow build that aborted: the smoke preset's tiny model at 1/2 and 1/4
# (at 1/2 the reproduction of docs/benchmarks.md: stem 4, stages of 4 and 8), the quick and paper models at 1/16.
NARROW = [('tiny', 2), ('tiny', 4), ('quick', 16), ('paper', 16)]
BIN, WRIST = (64, 64), (32, 32)        # (W, H) px: divisible by every trunk stride

# Three training steps (train.step_loss, Adam) of each NARROW model, on `threads` threads.
STEPS = f'''
import sys, torch, model as M, train
torch.set_num_threads(int(sys.argv[1]))
for name, div in {NARROW!r}:
    print(name, div, flush=True)
    cfg = train.TrainConfig(data='d', out='o', preset='smoke', model=name, width_div=div, K=8).resolve()
    net = M.to_device(train.make_model(cfg, {BIN!r}, {WRIST!r}), torch.device('cpu')).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    batch = train.random_batch(4, {BIN!r}, {WRIST!r}, torch.Generator().manual_seed(0))
    for i in range(3):
        loss, _ = train.step_loss(net, batch, cfg, i, torch.device('cpu'))
        opt.zero_grad(); loss.backward(); opt.step()
    assert torch.isfinite(loss), (name, div)
print('done')
'''


def narrow_model(name, div):
    cfg = train.TrainConfig(data='d', out='o', preset='smoke', model=name, width_div=div).resolve()
    return train.make_model(cfg, BIN, WRIST)


def test_narrow_strided_shortcuts_run_in_nchw_and_every_preset_model_in_channels_last():
    for name, div in NARROW:
        net = narrow_model(name, div)
        assert net.phi_B.memory_format == net.phi_W.memory_format == torch.contiguous_format, (name, div)
        M.to_device(net, torch.device('cpu'))
        assert all(p.is_contiguous() for p in net.parameters())
    for name in ('tiny', 'quick', 'paper'):
        net = M.PixelEmbedder(M.model_config(name))
        assert net.phi_B.memory_format == torch.channels_last, name
        M.to_device(net, torch.device('cpu'))
        conv = net.phi_B.stages[0][0].conv1.weight
        assert conv.is_contiguous(memory_format=torch.channels_last), name


def test_encode_gives_the_same_maps_in_either_format():
    net = narrow_model('tiny', 2).eval()
    rgb = torch.randint(0, 256, (2, BIN[1], BIN[0], 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        nchw = M.encode(net.phi_B, rgb)
        net.phi_B.memory_format = torch.channels_last
        M.to_device(net, torch.device('cpu'))
        cl = M.encode(net.phi_B, rgb)
    assert torch.allclose(nchw, cl, atol=1e-5)


@pytest.mark.parametrize('threads', [1, 2])
def test_the_builds_that_aborted_train_on_avx2_kernels(threads):
    env = {**os.environ, 'ONEDNN_MAX_CPU_ISA': 'AVX2'}
    try:
        p = subprocess.run([sys.executable, '-c', STEPS, str(threads)], cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=150)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f'hung after: {e.stdout.decode().split()[-2:] if e.stdout else "start"}')
    assert p.returncode == 0 and p.stdout.split()[-1] == 'done', \
        f'exit {p.returncode} after {p.stdout.split()[-2:]}: {p.stderr[-500:]}'
