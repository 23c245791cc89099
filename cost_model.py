"""The cost model of reproduce.py's plan: the seconds each stage is expected to take on this host, priced
from one training step and one collected episode measured here before the first stage (reproduce.py
counts what is left to do: `Work`)."""
import os
import time
from dataclasses import dataclass

import numpy as np

import collect
import presets
import textures

# The cost model of the plan, in units measured on this host (one training step, one collected sample,
# one sample read back from a shard) and these fixed costs, in seconds of the 2-core Intel Xeon (AMX):
# a job's start (a fork of jobserver.py, which paid for Python, torch, the optimiser's first use and
# matplotlib once, ~7 s); the figures of a run that draws
# them. A kitting scene costs about KIT_SCENE_SAMPLES collected samples of rendering and physics, and each
# condition's episode (both protocols) KIT_EPISODE_SAMPLES of them plus KIT_EPISODE_FORWARDS forward passes.
# Jobs that share the cores run slower than one alone (memory bandwidth, shared caches): SHARED_SLOWDOWN,
# calibrated on `make reproduce` (2 jobs, 2 workers): its stages took 1.15-1.25x the plan of a job alone.
JOB_START_S, FIGURES_S = 0.5, 8.0
KIT_SCENE_SAMPLES, KIT_EPISODE_SAMPLES, KIT_EPISODE_FORWARDS = 9.0, 4.0, 22.0
SHARED_SLOWDOWN = 1.2
WARMUP_STEPS, TIMED_STEPS = 2, 5        # measure_step_s: steps run untimed first, then timed (their median)


def measure_step_s(preset, batch_size, threads, width_div=1):
    """Seconds of one training step of the preset's model and batch on this host, as a job runs it (bf16 where
    fast, `threads` torch threads, the GPU if there is one): the median of TIMED_STEPS steps after
    WARMUP_STEPS untimed ones, on random images. A batch over 24 on a CPU (the paper preset's, meant for a
    GPU) is timed at 2 samples and scaled linearly.

    Two warm-ups, because a process's first steps are its slowest: on the 2-core AMD EPYC 0.93, 0.73, 0.76 s,
    then 0.61-0.70 s for quick_bn2, so 3 steps after one read ~15 % high (docs/results.md#time)."""
    import torch
    import model as M
    import train
    torch.set_num_threads(threads)
    cfg = train.TrainConfig(preset=preset, width_div=width_div).resolve()
    mcfg = M.model_config(cfg.model)
    net = train.make_model(cfg, mcfg.image_size, mcfg.wrist_size)
    dev = torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    B = batch_size or cfg.batch_size
    B = B if dev.type == 'cuda' or B <= 24 else 2
    batch = train.random_batch(B, mcfg.image_size, mcfg.wrist_size, torch.Generator().manual_seed(0))
    net = M.to_device(net, dev).train()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    ts = []
    for i in range(WARMUP_STEPS + TIMED_STEPS):
        t = time.perf_counter()
        loss, _ = train.step_loss(net, batch, cfg, i, dev)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if dev.type == 'cuda':
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts[WARMUP_STEPS:])) * (batch_size or cfg.batch_size) / B


def measure_sample_s(preset):
    """Seconds of one collected sample at the preset's image sizes on this host, in one process (one
    episode of a 6-texture pool, its world built first, as each shard's is), and of reading one back
    from a shard (its decompression, as train.py and offline_eval.py load them)."""
    import tempfile
    import dataset
    import sim
    sizes = presets.PRESETS[preset]['collect']
    images = [textures.load_texture(r, sizes['texture_size']) for r in textures.texture_pool('train', 10)[:6]]
    cell = sim.Cell(images, sizes['image_size'], sizes['wrist_size'])
    stats = dict.fromkeys(dataset.SHARD_STATS, 0)
    t = time.perf_counter()
    samples = collect.collect_episode(cell, collect.episode_seed('train', 999_999, 0, 0), 6, 6, stats)
    sample_s = (time.perf_counter() - t) / max(len(samples), 1)
    cell.close()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, 'shard.npz')
        dataset.write_npz(path, {k: np.stack([s[k] for s in samples]) for k in dataset.SAMPLE_KEYS})
        t = time.perf_counter()
        dataset.read_npz(path)
        load_s = (time.perf_counter() - t) / max(len(samples), 1)
    return sample_s, load_s



@dataclass
class Work:
    """What is left to do, as reproduce.py counts it (finished datasets, runs, evaluations not included)."""
    runs: int               # the runs of Table 1
    datasets: int           # datasets still to collect
    grasps: int             # their grasps in all
    train_runs: int         # runs still to train, and to evaluate
    eval_runs: int
    steps: int              # steps of a run, of batch `batch`
    batch: int
    n_train: int            # grasps of a training set, of a validation set
    n_val: int
    kit_conditions: int     # kitting conditions, 0 when kitting is up to date
    episodes: int
    as_written: tuple = None    # (runs to train, runs to evaluate) of --table both, else None
    figures: bool = True        # the evaluation draws its figures (reproduce.py --figures other than none)


def stage_seconds(work, step_s, sample_s, load_s, jobs, parallel, shared, image_size):
    """{stage: (what, seconds)} of `work`: a job alone costs its measured units plus the fixed costs above;
    jobs that share the cores (`shared`) run SHARED_SLOWDOWN slower."""
    k = SHARED_SLOWDOWN if shared else 1.0
    fwd_s = step_s / (3 * work.batch)                               # one sample's forward: ~1/3 of its training step
    run_s = k * (work.steps * step_s + work.n_train * load_s) + JOB_START_S          # one run, in its job

    def eval_s(n_eval, figures=True):                                 # stage_eval's groups: ~6 processes
        n_proc = min(6, n_eval)
        return (n_proc * (JOB_START_S + k * (2 * work.n_train + 4 * work.n_val) * load_s)
                + k * n_eval * 4 * work.n_val * fwd_s + 2 * FIGURES_S * figures * (n_eval > 0)) / jobs
    kit_s = k * work.episodes * (KIT_SCENE_SAMPLES * sample_s + work.kit_conditions * (
        KIT_EPISODE_SAMPLES * sample_s + KIT_EPISODE_FORWARDS * fwd_s)) / jobs if work.kit_conditions else 0.0
    out = {'collect': (f'{work.datasets} datasets, {work.grasps} grasps at {image_size} px, '
                       f'{sample_s * 1000:.0f} ms a sample alone', k * work.grasps * sample_s / parallel),
           'train': (f'{work.train_runs} of {work.runs} runs x {work.steps} steps of batch {work.batch}, {step_s:.2f} s a step alone'
                     + (f', x{k} with the cores shared' if k > 1 else ''), work.train_runs * run_s / jobs),
           'eval': (f'{work.eval_runs} of {work.runs} runs', eval_s(work.eval_runs, work.figures)),
           'kitting': (f'{work.episodes} scenes x {work.kit_conditions} conditions' if kit_s else 'up to date', kit_s)}
    if work.as_written is not None:
        n_train_aw, n_eval_aw = work.as_written
        out['as written'] = (f'{n_train_aw} of {work.runs} runs with the loss as written, {n_eval_aw} evaluations',
                             n_train_aw * run_s / jobs + eval_s(n_eval_aw, figures=False))
    return out
