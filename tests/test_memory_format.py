"""The encoders' memory format (model.Encoder.memory_format) and the oneDNN abort it steers around: the AVX2
weight-gradient kernel of a strided 1x1 conv with < 8 input channels in channels_last corrupts the heap
(docs/benchmarks.md). The builds that aborted take 3 Adam steps in a subprocess with oneDNN capped at AVX2,
so that an abort or a hang fails the test on every CPU instead of killing pytest."""
import os
import subprocess
import sys

import pytest
import torch

import model as M

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# (model, channels divided by) of every narrow build that aborted
NARROW = [('tiny', 2), ('tiny', 4), ('quick', 16), ('paper', 16)]
BIN, WRIST = (64, 64), (32, 32)        # (W, H) px: divisible by every trunk stride


def narrow_model(name, div):
    """train.py --model NAME --width-div DIV: the stem's and every stage's channels divided by div."""
    base = M.model_config(name)
    return M.PixelEmbedder(M.model_config(name, image_size=BIN, wrist_size=WRIST, stem=base.stem // div,
                                          widths=tuple(c // div for c in base.widths)))


STEPS = '''
import sys, torch, model as M
from tests.test_memory_format import NARROW, BIN, WRIST, narrow_model
torch.set_num_threads(int(sys.argv[1]))
g = torch.Generator().manual_seed(0)
for name, div in NARROW:
    print(name, div, flush=True)
    net = M.to_device(narrow_model(name, div), torch.device('cpu')).train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    img = lambda wh: torch.randint(0, 256, (4, wh[1], wh[0], 3), dtype=torch.uint8, generator=g)
    cell = lambda m: torch.stack([torch.randint(0, n, (4,), generator=g) for n in m.shape[:1:-1]], 1)
    for i in range(3):
        maps = net(img(BIN), img(BIN), img(WRIST))
        loss, _ = M.pick_place_loss(*maps, *map(cell, maps), K=8, generator=g)
        opt.zero_grad(); loss.backward(); opt.step()
    assert torch.isfinite(loss), (name, div)
print('done')
'''


def test_narrow_strided_shortcuts_run_in_nchw_and_every_preset_model_in_channels_last():
    for name, div in NARROW:
        net = M.to_device(narrow_model(name, div), torch.device('cpu'))
        assert net.phi_B.memory_format == net.phi_W.memory_format == torch.contiguous_format, (name, div)
        assert all(p.is_contiguous() for p in net.parameters())
    for name in ('tiny', 'quick', 'paper'):
        net = M.to_device(M.PixelEmbedder(M.model_config(name)), torch.device('cpu'))
        assert net.phi_B.memory_format == torch.channels_last, name
        assert net.phi_B.stages[0][0].conv1.weight.is_contiguous(memory_format=torch.channels_last), name
    net = narrow_model('tiny', 2).eval()                           # either format gives the same maps
    rgb = torch.randint(0, 256, (2, BIN[1], BIN[0], 3), dtype=torch.uint8)
    with torch.no_grad():
        nchw = M.encode(net.phi_B, rgb)
        net.phi_B.memory_format = torch.channels_last
        cl = M.encode(M.to_device(net, torch.device('cpu')).phi_B, rgb)
    assert torch.allclose(nchw, cl, atol=1e-5)


@pytest.mark.parametrize('threads', [1, 2])
def test_the_builds_that_aborted_train_on_avx2_kernels(threads):
    env = {**os.environ, 'ONEDNN_MAX_CPU_ISA': 'AVX2'}
    try:
        p = subprocess.run([sys.executable, '-c', STEPS, str(threads)], cwd=ROOT, env=env, text=True,
                           capture_output=True, timeout=150)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f'hung after: {e.stdout.decode().split()[-2:] if e.stdout else "start"}')
    assert p.returncode == 0 and p.stdout.split()[-1] == 'done', \
        f'exit {p.returncode} after {p.stdout.split()[-2:]}: {p.stderr[-500:]}'
