"""Benchmarks: measure and print. The tests run only the command line, at a tiny size
(tests/test_train.py, tests/test_bad_input.py, tests/test_faults2.py); no timing is tested.

    python bench.py collect    ms/sample, share of time in getCameraImage, 2-worker speed-up
    python bench.py train      training samples/s per precision and memory format, time outside the encoders
    python bench.py kitting    Eq. 1 / Eq. 2 / pose step timings
    python bench.py textures   ms per procedural texture, per class, and to read one back from the texture store
    python bench.py fingerprint  a hash of each stage of collection (ufuncs, BLAS, textures, drops, renders,
                               episodes): where two hosts' data part
    python bench.py suite      the test suite's wall time and the CPU-seconds of all its processes, and how
                               much two single-threaded loops gain from the host's two cores
    python bench.py cpu -- CMD the same wall time and CPU-seconds of any command (a pipeline of the tests)

Each subcommand takes its own flags (`python bench.py collect --help`). Timings depend on the
host and its load: write the CPU model (`lscpu`) beside any number you keep.
"""
import math
import os
import sys
import tempfile
import time

import numpy as np
import torch
import torch.nn.functional as F

import presets
from util import ArgParser, InputError, fast_bf16, int_in, nonneg_int, numpy_arithmetic, positive_int, run_main


def bench_collect(argv):
    """`python bench.py collect`: ms per sample, share of time in getCameraImage,
    and the speed-up of 2 workers over 1."""
    import cProfile
    import pstats
    import tempfile

    import collect
    import sim
    import textures
    px = int_in(*sim.IMAGE_PX)
    ap = ArgParser(prog='bench.py collect', description=bench_collect.__doc__)
    ap.add_argument('--grasps', type=positive_int, default=300, help='samples per timing (default: 300)')
    ap.add_argument('--image-size', type=px, default=128, help='bin image px (default: 128)')
    ap.add_argument('--wrist-size', type=px, default=64, help='wrist image px (default: 64)')
    a = ap.parse_args(argv)
    base = ['--split', 'train', '--textures', '10', '--grasps', str(a.grasps), '--shard-size', '50',
            '--image-size', str(a.image_size), '--wrist-size', str(a.wrist_size), '--seed', '7']
    cfg = collect.resolve_config(collect.build_parser().parse_args(['--out', 'x'] + base))
    # In-process profile of one shard: where does the time go?
    images = [textures.load_texture(textures.TextureRef(*r), cfg.texture_size) for r in cfg.texture_pool]
    cell = sim.Cell(images, cfg.image_size, cfg.wrist_size)
    prof = cProfile.Profile()
    t0, c0 = time.perf_counter(), time.process_time()
    prof.enable()
    collect.collect_shard(cell, cfg, 0, a.grasps)
    prof.disable()
    total, cpu = time.perf_counter() - t0, time.process_time() - c0
    cell.close()
    st = pstats.Stats(prof)
    render = sum(v[3] for k, v in st.stats.items() if 'getCameraImage' in k[2])
    step = sum(v[3] for k, v in st.stats.items() if 'stepSimulation' in k[2])
    print(f'collect, {a.image_size} px bins, {a.wrist_size} px wrist, 1 process:')
    print(f'  {1000 * total / a.grasps:.1f} ms/sample ({1000 * cpu / a.grasps:.1f} ms of CPU time: the same on an '
          f'idle machine, lower than the first on a loaded one); getCameraImage {render / total:.2f} of the time, '
          f'stepSimulation {step / total:.2f}, other {1 - (render + step) / total:.2f}')
    times = {}
    for w in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            c = collect.resolve_config(collect.build_parser().parse_args(['--out', d] + base))
            times[w] = collect.collect(c, d, workers=w, quiet=True)
    print(f'  end to end (incl. writing): 1 worker {1000 * times[1] / a.grasps:.1f} ms/sample, '
          f'2 workers {1000 * times[2] / a.grasps:.1f} ms/sample: speed-up {times[1] / times[2]:.2f}x '
          f'on {os.cpu_count()} cores')


FORMATS = {'channels_last': torch.channels_last, 'contiguous': torch.contiguous_format}   # bench.py train --formats


def matmul_gflops(dtype, n=2048, reps=5):
    """The host's ceiling: GFLOP/s of an n x n matmul in `dtype` on torch's current threads (median)."""
    g = torch.Generator().manual_seed(0)
    x, y = (torch.randn(n, n, generator=g).to(dtype) for _ in range(2))
    x @ y
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        x @ y
        ts.append(time.perf_counter() - t)
    return 2 * n ** 3 / float(np.median(ts)) / 1e9


def conv_gflop(model, batch):
    """Forward GFLOP of the convolutions of one sample (two bin images and a wrist image), 2 per multiply-add."""
    flops = []

    def hook(m, inp, out):
        flops.append(2 * out.numel() * m.in_channels // m.groups * m.kernel_size[0] * m.kernel_size[1])
    hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
    with torch.no_grad():
        model(batch['grasp_rgb'][:1], batch['place_rgb'][:1], batch['wrist_rgb'][:1])
    for h in hs:
        h.remove()
    return sum(flops) / 1e9


def train_parser():
    """bench.py train's flags."""
    ap = ArgParser(prog='bench.py train', description=bench_train.__doc__)
    default = [presets.PRESETS['quick']['train']['model'], 'paper']
    ap.add_argument('--models', nargs='+', default=default, choices=sorted(presets.MODELS), metavar='MODEL',
                    help=f'model presets, of {", ".join(sorted(presets.MODELS))} (default: {" ".join(default)}, the '
                         f'quick and paper presets\' models)')
    ap.add_argument('--batch-size', type=positive_int, default=None,
                    help='samples per step (default: the quick preset\'s 24; 1 for paper)')
    ap.add_argument('--steps', type=positive_int, default=5, help='timed steps per setting, after 2 warm-ups (default: 5)')
    ap.add_argument('--precisions', nargs='+', choices=['fp32', 'bf16'], default=None,
                    help='encoder precisions to time (default: fp32, and bf16 where the CPU has AMX or AVX512-BF16 '
                         'or on CUDA: emulated bf16 takes minutes a step and no run uses it)')
    ap.add_argument('--formats', nargs='+', choices=sorted(FORMATS), default=sorted(FORMATS),
                    help='memory formats of the encoders to time; "*" marks the one train.py runs (model.memory_format) '
                         '(default: both)')
    ap.add_argument('--threads', type=positive_int, default=1, help='torch threads: 1 gives samples/s per core (default: 1)')
    ap.add_argument('--ceiling-size', type=int_in(64, 8192), default=2048,
                    help='n of the n x n matmul that measures the ceiling (default: 2048)')
    return ap


def time_steps(model, batch, cfg, n_steps, dev, sync):
    """Median seconds of one Adam training step of `model` on `batch` after 2 warm-ups: {'full': train.step_loss,
    'encoders': a trivial loss on the maps, the encoders' time alone}."""
    import train
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    times = {}
    for mode in ('full', 'encoders'):
        ts = []
        for i in range(n_steps + 2):
            sync(); t = time.perf_counter()
            if mode == 'full':
                loss, _ = train.step_loss(model, batch, cfg, i, dev)
            else:                   # a trivial loss: the encoders' time alone
                maps = model(batch['grasp_rgb'], batch['place_rgb'], batch['wrist_rgb'], cfg.bf16)
                loss = sum(o.mean() for o in maps)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sync(); ts.append(time.perf_counter() - t)
        times[mode] = float(np.median(ts[2:]))
    return times


def bench_train(argv):
    """`python bench.py train`: training samples/s per core of the laptop and paper models (train.step_loss,
    Adam) for each precision and memory format, beside this host's ceiling (an n x n matmul on the same
    threads) and the share of a step outside the encoders (negatives + loss)."""
    import model as M
    import train
    a = train_parser().parse_args(argv)
    precisions = a.precisions or (['fp32', 'bf16'] if fast_bf16() else ['fp32'])
    torch.set_num_threads(a.threads)
    dev = torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    sync = torch.cuda.synchronize if dev.type == 'cuda' else (lambda: None)
    ceiling = {p: matmul_gflops(getattr(torch, {'fp32': 'float32', 'bf16': 'bfloat16'}[p]), a.ceiling_size)
               for p in precisions}
    print(f'torch {torch.__version__} on {dev.type} (CPU capability {torch.backends.cpu.get_cpu_capability()}), '
          f'{torch.get_num_threads()} thread(s), fast bf16: {fast_bf16()}; ceiling ({a.ceiling_size}^2 matmul): '
          + ', '.join(f'{p} {c:.0f} GFLOP/s' for p, c in ceiling.items()))
    print(f'{"model":6s} {"bin + wrist px":>18s} {"prec":>5s} {"format":>15s} {"B":>3s} {"samples/s":>9s} '
          f'{"GFLOP/s":>8s} {"of ceiling":>10s} {"outside enc":>11s}')
    for name in a.models:
        mcfg = M.model_config(name)
        B = a.batch_size or (1 if name == 'paper' else presets.PRESETS['quick']['train']['batch_size'])
        (W, H), (Ww, Hw) = mcfg.image_size, mcfg.wrist_size
        batch = train.random_batch(B, mcfg.image_size, mcfg.wrist_size, torch.Generator().manual_seed(0))
        gflop = conv_gflop(M.PixelEmbedder(mcfg), batch)
        for prec in precisions:
            cfg = train.TrainConfig(preset='quick', model=name, precision=prec).resolve()
            for fmt in a.formats:
                torch.manual_seed(0)
                model = M.PixelEmbedder(mcfg)
                chosen = model.phi_B.memory_format == FORMATS[fmt]
                for enc in (model.phi_B, model.phi_W):
                    enc.memory_format = FORMATS[fmt]
                M.to_device(model, dev).train()
                times = time_steps(model, batch, cfg, a.steps, dev, sync)
                r = B / times['full']
                outside = max(0.0, 1 - times['encoders'] / times['full'])
                achieved = 3 * gflop * r        # forward + backward ~ 3 x the forward
                label = fmt + ('*' if chosen else ' ')
                print(f'{name:6s} {f"{W}x{H} + {Ww}x{Hw}":>18s} {prec:>5s} {label:>15s} {B:3d} {r:9.2f} '
                      f'{achieved:8.1f} {achieved / ceiling[prec]:10.1%} {outside:11.1%}', flush=True)
        print(f'{name:6s} {gflop:.3f} GFLOP per sample forward (convolutions)')


def kitting_parser():
    """bench.py kitting's flags."""
    ap = ArgParser(prog='bench.py kitting', description=bench_kitting.__doc__)
    ap.add_argument('--size', type=positive_int, default=64, help='map height = width in cells (default: 64)')
    ap.add_argument('--D', type=positive_int, default=64, help='embedding size (default: 64)')
    ap.add_argument('--reps', type=positive_int, default=15, help='timed repetitions, after one warm-up (default: 15)')
    ap.add_argument('--threads', type=nonneg_int, default=0, help="torch threads (default: 0, torch's default)")
    return ap


def median_ms(f, reps, cpu):
    """Median wall ms of `reps` calls of f after one warm-up; appends their median CPU ms to the list `cpu`
    (the wall clock counts waits on a shared CPU)."""
    f()
    ts, cs = [], []
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        f()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    cpu.append(1000 * float(np.median(cs)))
    return 1000 * float(np.median(ts))


def pose_step_case(mcfg, g):
    """The pose step's inputs at the maps of `mcfg`: the largest face (11 x 11 cm) as the template, turned by
    30 deg in the wrist image, at the scale of a 6 cm high top face; random maps from the generator g.
    -> (phi_wm, mask, u_w, goal_q, kit_q, rho), the arguments of kitting.place_pose_map."""
    import kitting as KT
    import sim
    (W, H), (Ww, Hw), s = mcfg.image_size, mcfg.wrist_size, mcfg.out_stride
    cell = sim.Cell([np.zeros((8, 8, 3), np.uint8)], W, Ww)
    d_wrist, d_bin = sim.WRIST_DIST, sim.CAM_HEIGHT - 0.06                # metres
    rho = KT.wrist_to_bin_scale(KT.PoseStep(bin_cam=cell.cams['place'], wrist_cam=cell.wrist_cam), d_wrist, d_bin)
    cell.close()
    half = 0.055 * cell.wrist_cam.px_per_m(d_wrist)                        # wrist px
    yy, xx = np.mgrid[0:Hw, 0:Ww] + 0.5 - np.array([Hw, Ww])[:, None, None] / 2
    c30, s30 = math.cos(math.radians(30)), math.sin(math.radians(30))
    obj = (np.abs(c30 * xx + s30 * yy) <= half) & (np.abs(-s30 * xx + c30 * yy) <= half)
    mask = F.avg_pool2d(torch.from_numpy(obj).float()[None, None], s)[0, 0] >= KT.WRIST_COVER
    phi_wm = torch.randn(mcfg.D, Hw // s, Ww // s, generator=g)
    goal_q, kit_q = (torch.randn(mcfg.D, H // s, W // s, generator=g) for _ in range(2))
    return phi_wm, mask, (Ww // 2 // s, Hw // 2 // s), goal_q, kit_q, rho


def bench_kitting(argv):
    """`python bench.py kitting`: Eq. 1 (kitting.grasp_map) and Eq. 2 (kitting.place_map) on
    64x64 maps with D = 64, median ms (wall and CPU), against the 50 ms target; the pose step
    (kitting.place_pose_map) at the quick preset's map sizes; and one full step's encoders."""
    import kitting as KT
    import model as M
    b = kitting_parser().parse_args(argv)
    if b.threads:
        torch.set_num_threads(b.threads)
    g = torch.Generator().manual_seed(0)
    parts, kit, goal = (torch.randn(b.D, b.size, b.size, generator=g) for _ in range(3))
    phi_w = torch.randn(b.D, generator=g)
    cpu = []                      # CPU ms of each timing, in order
    ms = lambda f: median_ms(f, b.reps, cpu)
    print(f'torch {torch.__version__}, {torch.get_num_threads()} threads; maps {b.size}x{b.size}, D = {b.D}')
    for name, f in (('Eq. 1 kitting.grasp_map', lambda: KT.grasp_map(parts, kit, goal)),
                    ('Eq. 2 kitting.place_map', lambda: KT.place_map(phi_w, goal, kit))):
        t = ms(f)
        print(f'  {name:34s} {t:8.2f} ms  {"<=" if t <= 50 else ">"} 50 ms target (CPU {cpu[-1]:.2f} ms)')
    mcfg = M.model_config('quick')
    (W, H), (Ww, Hw), s = mcfg.image_size, mcfg.wrist_size, mcfg.out_stride
    phi_wm, mask, u_w, goal_q, kit_q, rho = pose_step_case(mcfg, g)
    t = ms(lambda: KT.place_pose_map(phi_wm, mask, u_w, goal_q, kit_q, rho, KT.N_THETA))
    print(f'  pose step kitting.place_pose_map ({W // s}x{H // s} place cells, {int(mask.sum())} template cells, '
          f'{KT.N_THETA} yaws, D = {mcfg.D}, scale {rho:.2f}): {t:.2f} ms  {"<=" if t <= 50 else ">"} 50 ms '
          f'target (CPU {cpu[-1]:.2f} ms)')
    net = M.PixelEmbedder(mcfg).eval()
    eb, ew = KT.encoder_embedders(net)
    bins = np.zeros((2, H, W, 3), np.uint8)
    wrist = np.zeros((Hw, Ww, 3), np.uint8)
    t = ms(lambda: (eb(bins), ew(wrist, (Ww // 2, Hw // 2))))
    print(f'  quick encoders, one step (Phi_B on 2 bins {W}x{H}, Phi_W on {Ww}x{Hw}): {t:.1f} ms (CPU {cpu[-1]:.1f} ms)')


def bench_textures(argv):
    """`python bench.py textures`: median ms to make one procedural texture of each class (target:
    well under 20 ms at 128 px, so that a collection worker builds its pool in a second or two), and to
    read one back from textures.TEXTURE_STORE, as every process after the one that made it does."""
    import textures
    ap = ArgParser(prog='bench.py textures', description=bench_textures.__doc__)
    ap.add_argument('--size', type=int_in(8, 2048), default=textures.TEXTURE_SIZE,
                    help=f'texture px (default: {textures.TEXTURE_SIZE})')
    ap.add_argument('--reps', type=positive_int, default=5, help='textures per class, after one warm-up (default: 5)')
    a = ap.parse_args(argv)
    textures.make_texture('banded', 0, a.size)                 # warm-up
    print(f'procedural textures, {a.size} px:')
    for cls in textures.TRAIN_CLASSES + textures.HELDOUT_CLASSES:
        ts = []
        for i in range(a.reps):
            t = time.perf_counter()
            textures.make_texture(cls, i, a.size)
            ts.append(time.perf_counter() - t)
        print(f'  {cls:12s} {1000 * float(np.median(ts)):7.2f} ms')
    with tempfile.TemporaryDirectory() as d:                   # textures.TEXTURE_STORE: one read of a stored texture
        textures.TEXTURE_STORE = d
        keys = [(cls, i) for cls in textures.TRAIN_CLASSES + textures.HELDOUT_CLASSES for i in range(a.reps)]
        for cls, i in keys:
            textures._procedural(cls, i, a.size)
        ts = []
        for cls, i in keys:
            textures._procedural.cache_clear()
            t = time.perf_counter()
            textures._procedural(cls, i, a.size)
            ts.append(time.perf_counter() - t)
    print(f'  read from the texture store (another process made it): {1000 * float(np.median(ts)):.2f} ms')


def _digest(*arrays):
    """The first 16 hex digits of a SHA-256 over arrays, each hashed as dataset.fingerprint hashes one."""
    import hashlib
    import dataset
    h = hashlib.sha256()
    for a in arrays:
        dataset.hash_array(h, a)
    return h.hexdigest()[:16]


def bench_fingerprint(argv):
    """`python bench.py fingerprint`: a hash of each stage that makes collect.py's bytes, on this host, in
    the order they are made: numpy's transcendental ufuncs (which numpy runs with SIMD code chosen per
    CPU), the BLAS calls of sim.py (OpenBLAS picks its kernels per CPU), the procedural textures, the
    poses of dropped boxes after PyBullet settles them, the renders of those scenes, and whole collected
    episodes. Two hosts whose dataset fingerprints differ print the same lines down to the stage where
    the bytes part (docs/data.md holds one host's lines)."""
    import collect
    import dataset
    import sim
    import textures
    ap = ArgParser(prog='bench.py fingerprint', description=bench_fingerprint.__doc__)
    quick = presets.PRESETS['quick']['collect']
    ap.add_argument('--image-size', type=int_in(*sim.IMAGE_PX), default=quick['image_size'],
                    help='bin image px of the renders and episodes (default: the quick preset\'s)')
    ap.add_argument('--episodes', type=positive_int, default=4,
                    help='drops, renders and episodes hashed, one hash each (default: 4)')
    a = ap.parse_args(argv)
    import pybullet
    print(f'{numpy_arithmetic()}; pybullet API {pybullet.getAPIVersion()}')
    x = np.linspace(-20.0, 20.0, 100_001)
    for dt in (np.float64, np.float32):
        v = x.astype(dt)
        h = _digest(np.sin(v), np.cos(v), np.exp(v / 4), np.log1p(np.abs(v)), np.power(np.abs(v), dt(0.6)),
                    np.arctan2(v, dt(1.5)), np.sqrt(np.abs(v)))
        print(f'{"ufuncs " + np.dtype(dt).name:15s}{h}')
    rng = np.random.default_rng(0)
    q, M = rng.normal(size=(1000, 4)), rng.normal(size=(4, 4))      # the shapes of sim.py's norms and products
    h = _digest(np.array([np.linalg.norm(r) for r in q]), q @ M.T, np.linalg.inv(M), q[:, :3] @ M[:3, :3])
    print(f'BLAS           {h}')
    size = quick['texture_size']
    pool = textures.texture_pool('train', 50) + textures.texture_pool('val_unseen', 100)
    images = [textures.make_texture(r.cls, r.key, size) for r in pool]      # made here, not read from the store
    print(f'textures       {_digest(*images)}   ({len(images)} of the train and val_unseen pools at {size} px)')
    cell = sim.Cell(images[:6], a.image_size, quick['wrist_size'])
    drops, renders, episodes = [], [], []
    for e in range(a.episodes):
        # the episode's drop and first render on their own, then collect_episode from the same seed (which
        # drops again): the stages it runs in one go, each hashed where the bytes could part
        seed = collect.episode_seed('train', 0, 0, e)
        r = np.random.default_rng(seed)
        cell.reset()
        cell.drop_objects(sim.random_drop_specs(r, 6), r, 'grasp')
        drops.append(_digest(*(np.concatenate([pos, orn]) for pos, orn in map(cell.pose, sorted(cell.objects)))))
        view = cell.render_bin('grasp', r)
        renders.append(_digest(view.rgb, view.seg, view.depth))
        samples = collect.collect_episode(cell, seed, 6, 6, dict.fromkeys(dataset.SHARD_STATS, 0))
        episodes.append(_digest(*(s[k] for s in samples for k in sorted(dataset.SAMPLE_KEYS))))
    cell.close()
    print(f'drops          {" ".join(drops)}   (box poses after the drop, {a.episodes} episodes)')
    print(f'renders        {" ".join(renders)}   (their grasp-bin image, {a.image_size} px)')
    print(f'episodes       {" ".join(episodes)}   (collect_episode of the same seeds, 6 samples at most)')


SPIN = 'import sys\nx = 0\nfor i in range(int(sys.argv[1])):\n    x += i\n'     # one core's work


def _spin_wall(n, copies):
    """Wall seconds of `copies` fresh Python processes each running a pure-Python loop of n steps at once
    (fresh processes, not forks of this threaded one: a fork can inherit a held lock)."""
    import subprocess
    t = time.time()
    procs = [subprocess.Popen([sys.executable, '-c', SPIN, str(n)]) for _ in range(copies)]
    for p in procs:
        p.wait()
    return time.time() - t


def _kill_children():
    """SIGKILL this process's children (a subreaper's: the orphans it inherited); -> how many."""
    import signal
    me, n = str(os.getpid()), 0
    for pid in filter(str.isdigit, os.listdir('/proc')):
        try:
            if open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()[1] == me:
                os.kill(int(pid), signal.SIGKILL)
                n += 1
        except (OSError, IndexError):
            pass
    return n


def run_reaped(cmd):
    """Run `cmd` as the child of this process made a subreaper, so that every process it starts is reaped
    here however it was detached; descendants still running 30 s after `cmd` ended are killed. Prints and
    returns (exit status, wall s, CPU-s of them all)."""
    import ctypes
    import resource
    import subprocess
    if ctypes.CDLL(None).prctl(36, 1, 0, 0, 0) != 0:            # PR_SET_CHILD_SUBREAPER
        raise InputError('bench.py: prctl(PR_SET_CHILD_SUBREAPER) failed (Linux only)')
    t = time.time()
    proc = subprocess.Popen(cmd)
    rc, t_end, left = None, None, 0
    while True:                                   # reap every descendant, orphans included
        try:
            pid, status = os.waitpid(-1, os.WNOHANG if rc is not None else 0)
        except ChildProcessError:
            break
        if pid == proc.pid:
            rc, t_end = os.waitstatus_to_exitcode(status), time.time()
        elif pid == 0:                            # cmd ended, some descendant not yet: 30 s, then SIGKILL
            if not left and time.time() - t_end > 30:
                left = _kill_children()
            time.sleep(0.2)
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    wall, cpu = time.time() - t, r.ru_utime + r.ru_stime
    if left:
        print(f'bench.py: {left} process(es) still running 30 s after the command ended were killed')
    print(f'{" ".join(cmd)}: exit {rc}, {wall / 60:.1f} min wall, {cpu:.1f} CPU-s (user {r.ru_utime:.1f}, '
          f'sys {r.ru_stime:.1f}) of all its processes')     # tenths: a short command's CPU-s is not 0
    return rc, wall, cpu


def bench_suite(argv):
    """`python bench.py suite`: run pytest over tests/ as `make test` does (or one process, --serial) under
    run_reaped: prints the wall time and the CPU-seconds of every process it starts. First, the host's
    parallel speed-up: one pure-Python loop alone, then two at once (on two idle cores the pair takes as
    long as one)."""
    ap = ArgParser(prog='bench.py suite', description=bench_suite.__doc__)
    ap.add_argument('--serial', action='store_true', help='one pytest process, no xdist (default: -n 2)')
    ap.add_argument('--loop', type=positive_int, default=10_000_000,
                    help='iterations of the pure-Python loop (default: 10000000, ~2 s)')
    ap.add_argument('pytest_args', nargs='*', help='pytest arguments after --, in place of `tests` (default: tests)')
    a = ap.parse_args(argv)
    one, both = _spin_wall(a.loop, 1), _spin_wall(a.loop, 2)
    print(f'one loop alone {one:.2f} s; two at once {both:.2f} s wall: the two cores give {2 * one / both:.2f}x '
          f'one core', flush=True)
    cmd = [sys.executable, '-m', 'pytest', '-q'] + (['-p', 'no:xdist'] if a.serial else ['-n', '2', '--dist', 'loadfile'])
    run_reaped(cmd + (a.pytest_args or ['tests']))


def bench_cpu(argv):
    """`python bench.py cpu -- COMMAND ...`: run any command under run_reaped (e.g. a pipeline of the tests,
    `python bench.py cpu -- python reproduce.py --preset smoke --root /tmp/smoke`): its wall time and the
    CPU-seconds of every process it starts."""
    ap = ArgParser(prog='bench.py cpu', description=bench_cpu.__doc__)
    ap.add_argument('command', nargs='+', help='the command and its arguments, after --')
    run_reaped(ap.parse_args(argv).command)


COMMANDS = {'collect': bench_collect, 'train': bench_train, 'kitting': bench_kitting, 'textures': bench_textures,
            'fingerprint': bench_fingerprint, 'suite': bench_suite, 'cpu': bench_cpu}

def main():
    """`bench.py COMMAND ...`: the usage above for -h, --help or an unknown command, else the command."""
    if sys.argv[1:2] in (['-h'], ['--help']):
        print(__doc__)
        sys.exit(0)
    if len(sys.argv) < 2 or sys.argv[1] not in COMMANDS:
        sys.exit(__doc__)
    COMMANDS[sys.argv[1]](sys.argv[2:])


if __name__ == '__main__':
    run_main(main)
