"""Benchmarks: measure and print (docs/benchmarks.md). The tests run only the command line, at a tiny size.

    python bench.py collect    ms per collected sample, with 1 and with 2 workers
    python bench.py train      training samples/s of preset models, per precision and memory format
    python bench.py kitting    Eq. 1 / Eq. 2 / pose step timings

Flags: `python bench.py collect --help`. Timings depend on the host and its load: keep the CPU model beside.
"""
import argparse
import os
import tempfile
import time

import numpy as np
import torch
import torch.nn.functional as F

import collect
import kitting as KT
import model as M
import presets
import sim
import train
from util import ArgParser, fast_bf16, int_in, positive_int, run_main

FORMATS = {'channels_last': torch.channels_last, 'contiguous': torch.contiguous_format}   # train --formats


def median_ms(f, reps, warmups=1):
    """Median wall ms of `reps` calls of f after `warmups` more, each with its GPU work."""
    ts = []
    for _ in range(warmups + reps):
        t = time.perf_counter()
        f()
        if torch.cuda.is_available():
            torch.cuda.synchronize()        # so the next call starts on an idle GPU too
        ts.append(time.perf_counter() - t)
    return 1000 * float(np.median(ts[warmups:]))


def bench_collect(a):
    """ms per sample of collect.collect end to end, with 1 worker and with 2."""
    base = ['--split', 'train', '--textures', '10', '--grasps', str(a.grasps), '--shard-size', '50',
            '--image-size', str(a.image_size), '--wrist-size', str(a.wrist_size), '--seed', '7']
    ms = {}
    for w in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            cfg = collect.resolve_config(collect.build_parser().parse_args(['--out', d] + base))
            ms[w] = 1000 * collect.collect(cfg, d, workers=w, quiet=True) / a.grasps
    print(f'collect, {a.image_size} px bins, {a.wrist_size} px wrist: 1 worker {ms[1]:.1f} ms/sample, '
          f'2 workers {ms[2]:.1f} ms/sample: speed-up {ms[1] / ms[2]:.2f}x on {os.cpu_count()} cores')


def bench_train(a):
    """Training samples/s (train.step_loss, backward, Adam) of preset models per precision and memory format
    of the encoders; `*` marks the format train.py runs (model.Encoder.memory_format)."""
    torch.set_num_threads(a.threads)
    dev = torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    print(f'torch {torch.__version__} on {dev}, {torch.get_num_threads()} threads, fast bf16: {fast_bf16()}')
    print(f'{"model":6s} {"bin + wrist px":>18s} {"prec":>5s} {"format":>15s} {"B":>3s} {"samples/s":>9s}')
    for name in a.models:
        mcfg = M.model_config(name)
        B = a.batch_size or (1 if name == 'paper' else presets.PRESETS['quick']['train']['batch_size'])
        px = '{}x{} + {}x{}'.format(*mcfg.image_size, *mcfg.wrist_size)
        batch = train.random_batch(B, mcfg.image_size, mcfg.wrist_size, torch.Generator().manual_seed(0))
        for prec in a.precisions:
            cfg = train.TrainConfig(preset='quick', model=name, precision=prec).resolve()
            cfg.crop = None                 # whole images; a window's step costs its share of them
            for fmt in a.formats:
                torch.manual_seed(0)
                net = M.PixelEmbedder(mcfg)
                label = fmt + ('*' if net.phi_B.memory_format == FORMATS[fmt] else ' ')
                net.phi_B.memory_format = net.phi_W.memory_format = FORMATS[fmt]
                M.to_device(net, dev).train()
                opt = torch.optim.Adam(net.parameters(), lr=1e-4)

                def step():
                    loss, _ = train.step_loss(net, batch, cfg, 0, dev)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    opt.step()
                ms = median_ms(step, a.steps, 2)
                print(f'{name:6s} {px:>18s} {prec:>5s} {label:>15s} {B:3d} {1000 * B / ms:9.2f}', flush=True)


def bench_kitting(a):
    """Median ms of Eq. 1 (kitting.grasp_map) and Eq. 2 (kitting.place_map) on 64 x 64 maps, D = 64, and of
    the pose step (kitting.place_pose_map) at the quick model's map sizes."""
    torch.set_num_threads(a.threads or torch.get_num_threads())
    g = torch.Generator().manual_seed(0)
    parts, kit, goal = (torch.randn(64, 64, 64, generator=g) for _ in range(3))   # (D, H, W)
    phi_w = torch.randn(64, generator=g)
    print(f'torch {torch.__version__}, {torch.get_num_threads()} threads; maps 64^2, D = 64')
    for name, f in (('Eq. 1 kitting.grasp_map', lambda: KT.grasp_map(parts, kit, goal)),
                    ('Eq. 2 kitting.place_map', lambda: KT.place_map(phi_w, goal, kit))):
        print(f'  {name:34s} {median_ms(f, a.reps):8.2f} ms')
    mcfg = M.model_config('quick')
    (W, H), (Ww, Hw), s = mcfg.image_size, mcfg.wrist_size, mcfg.out_stride
    step = KT.PoseStep(bin_cam=sim.bin_camera('place', W), wrist_cam=sim.wrist_camera(Ww))
    rho = KT.wrist_to_bin_scale(step, sim.WRIST_DIST, sim.CAM_HEIGHT - 0.06)      # for a 6 cm high top face
    half = 0.055 * step.wrist_cam.px_per_m(sim.WRIST_DIST)        # the template: the largest face (11 cm), px
    yy, xx = np.mgrid[0:Hw, 0:Ww] + 0.5 - np.array([Hw, Ww])[:, None, None] / 2   # wrist px from the centre
    z = (xx + 1j * yy) * np.exp(-1j * np.pi / 6)                                   # the face turned by 30 deg
    obj = (np.abs(z.real) <= half) & (np.abs(z.imag) <= half)                      # (Hw, Ww)
    mask = F.avg_pool2d(torch.from_numpy(obj).float()[None, None], s)[0, 0] >= KT.WRIST_COVER   # (Hw/s, Ww/s)
    phi_wm = torch.randn(mcfg.D, Hw // s, Ww // s, generator=g)
    goal_q, kit_q = (torch.randn(mcfg.D, H // s, W // s, generator=g) for _ in range(2))
    u_w = (Ww // 2 // s, Hw // 2 // s)                                             # the wrist centre's cell
    t = median_ms(lambda: KT.place_pose_map(phi_wm, mask, u_w, goal_q, kit_q, rho, KT.N_THETA), a.reps)
    print(f'  pose step kitting.place_pose_map ({W // s}x{H // s} place cells, {int(mask.sum())} template '
          f'cells, {KT.N_THETA} yaws, D = {mcfg.D}, scale {rho:.2f}): {t:.2f} ms')


def build_parser():
    ap = ArgParser(prog='bench.py', description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest='command', metavar='COMMAND', required=True)
    px, threads = int_in(*sim.IMAGE_PX), int_in(1, os.cpu_count())
    c = sub.add_parser('collect', description=bench_collect.__doc__)
    c.add_argument('--grasps', type=positive_int, default=300, help='samples per timing (default: 300)')
    c.add_argument('--image-size', type=px, default=128, help='bin image px (default: 128)')
    c.add_argument('--wrist-size', type=px, default=64, help='wrist image px (default: 64)')
    t = sub.add_parser('train', description=bench_train.__doc__)
    t.add_argument('--models', nargs='+', choices=sorted(presets.MODELS), metavar='MODEL',
                   default=[presets.PRESETS['quick']['train']['model'], 'paper'],
                   help=f'of {", ".join(sorted(presets.MODELS))} (default: those of quick and paper)')
    t.add_argument('--batch-size', type=positive_int, help="samples per step (default: quick's 24; paper 1)")
    t.add_argument('--steps', type=positive_int, default=5, help='timed steps, after 2 warm-ups (default: 5)')
    bf16 = ['bf16'] if fast_bf16() else []        # emulated bf16 takes minutes a step: timed only when asked
    t.add_argument('--precisions', nargs='+', choices=['fp32', 'bf16'], default=['fp32'] + bf16,
                   help='encoder precisions (default: fp32, and bf16 where util.fast_bf16)')
    t.add_argument('--formats', nargs='+', choices=sorted(FORMATS), default=sorted(FORMATS),
                   help='memory formats of the encoders (default: both)')
    t.add_argument('--threads', type=threads, default=1, help='torch threads (default: 1, per core)')
    k = sub.add_parser('kitting', description=bench_kitting.__doc__)
    k.add_argument('--reps', type=positive_int, default=15, help='timed calls, after a warm-up (default: 15)')
    k.add_argument('--threads', type=threads, help="torch threads (default: torch's)")
    return ap


def main(argv=None):
    a = build_parser().parse_args(argv)
    {'collect': bench_collect, 'train': bench_train, 'kitting': bench_kitting}[a.command](a)


if __name__ == '__main__':
    run_main(main)
