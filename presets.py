"""Every setting that changes with the scale of a run, and the data splits: one home for each.

A preset names a scale of the whole pipeline:
  smoke  tiny sizes for the end-to-end tests (a few minutes on a laptop CPU);
  quick  the laptop reproduction (`make reproduce`; <= 60 min on a 2-core CPU);
  paper  the paper's scale (Sec. IV: 40 000 grasps, 512 px bins, ResNet encoders), for a GPU.

Each script reads its own part of PRESETS[preset]: collect.py 'collect', train.py 'train'
(whose 'model' names an architecture in MODELS, read by model.model_config), kitting_demo.py
'kitting' and reproduce.py 'reproduce' (its plan of the runs, and every part when it drives
the others). Their --help texts are built from here (per_preset), so a value
is written once. Settings that do not change with the scale (the loss, the negatives, the
kitting tolerances) live next to the code that uses them.
"""

# ----------------------------------------------------------------------------- splits (Sec. IV-A)
# The columns of Table I. A split fixes the texture pool (textures.texture_pool) and, through
# its code, the seed space of its episodes (collect.episode_seed, kitting_scenes.texture_seed):
# codes never change, so seeds of different splits never collide.
SPLITS = ('train', 'val_train', 'val_seen', 'val_unseen')
SPLIT_TITLES = {'train': 'Train', 'val_train': 'Val Train', 'val_seen': 'Val Seen', 'val_unseen': 'Val Unseen'}
SPLIT_CODES = {s: i + 1 for i, s in enumerate(SPLITS)}

# ----------------------------------------------------------------------------- architectures
# Overrides of model.ModelConfig's defaults: 'quick' (laptop,
# 256x192 bins), 'paper' (512x384 bins), 'tiny' (tests), and the alternatives the quick preset was
# chosen against (README, "Sizing the quick preset").
_SMALL = dict(image_size=(128, 96), stem_stride=2, out_stride=4)      # the 128 px alternatives
MODELS = {
    # Slim ResNet at the paper's stride 8: a 4x4/4 patchify stem, stages at strides 8 and 16,
    # one top-down level back to 8 (a 32x24 map of a 256x192 image).
    # Note: not the paper's stem (7x7/2 + max-pool): at the same cost per step as a 128 px
    # model, the patchify stem lets the laptop preset see 256 px images (measured, README).
    'quick': dict(stem_stride=4),
    # Note: "ResNet35" is not a standard depth. We take ResNet-34 (basic blocks
    # [3, 4, 6, 3], 7x7 stem + max-pool, 33 conv layers) with a top-down decoder
    # from stride 32 back to the paper's stride 8 (two 3x3 convs) and a 1x1 head.
    'paper': dict(image_size=(512, 384), wrist_size=(128, 128), stem=64, stem_pool=True,
                  widths=(64, 128, 256, 512), blocks=(3, 4, 6, 3), strides=(1, 2, 2, 2),
                  out_stride=8, D=64),
    'tiny': dict(image_size=(32, 24), wrist_size=(16, 16), stem=8, widths=(8, 16), stem_stride=2,
                 blocks=(1, 1), strides=(2, 2), out_stride=4, D=8),
    # the alternatives: 128 px with a 3x3/2 stem at stride 4 (32x24 cells), the same slimmer,
    # and 256 px with the ResNet stem or with a 3x3/2 stem and a third stage
    'quick128': _SMALL,
    'slim128': dict(_SMALL, stem=16, widths=(32, 64)),
    'quick256_pool': dict(stem_pool=True),               # the pool stem ignores stem_stride
    'quick256_deep': dict(stem_stride=2, widths=(64, 128, 128), blocks=(1, 1, 1), strides=(2, 2, 2)),
}

# ----------------------------------------------------------------------------- presets
# collect:   train_grasps / val_grasps: samples of a training / validation set; image_size: bin image
#            long edge in px (4:3 aspect); wrist_size: wrist image px (square); texture_size: texture px.
# train:     train.py's defaults of the flags marked "from --preset": model (a MODELS name), steps,
#            batch_size, lr.
# reproduce: steps (per run, None: train's), seeds (of every row of Table 1), full_seeds (of the full
#            method's rows), jobs (processes at a time), figures (offline_eval.py's figures for 'seed0'
#            of every row or for the 'full' method's seed 0 only), fig_samples (samples per heatmap
#            figure).
# kitting:   episodes: goal scenes per condition (kitting_demo.py --episodes; its default is quick's).
#
# Budget of the quick preset: <= 60 min on the slower 2-core host (AMD EPYC, AVX2, fp32), in CPU
# seconds there: a training step of the 256 px quick model (B = 24, 1 thread) ~1.4 CPU-s (the 128 px
# model's measured 1.30 x its measured cost ratio 1.03-1.08), a run's start-up, data loading and
# checkpoints ~15 CPU-s, an offline evaluation (2000 samples + figures) ~40 CPU-s (more for the
# floors and untrained encoders of a full-method run), collection ~60 CPU-s per 1000 grasps at
# 256 px. 14 runs x 220 steps: 14 x 323 CPU-s / 2 cores = 38 min of training; collection (12 000
# grasps, 2 workers) ~6.5 min, evaluation ~7 min, kitting ~5 min: about 57 min (README, "Results").
PRESETS = {
    'smoke': dict(
        collect=dict(train_grasps=200, val_grasps=60, image_size=64, wrist_size=32, texture_size=128),
        train=dict(model='tiny', steps=60, batch_size=8, lr=3e-3),
        reproduce=dict(steps=8, seeds=1, full_seeds=2, jobs=2, figures='full', fig_samples=2),
        kitting=dict(episodes=1)),
    'quick': dict(
        # Note: 5 000 training grasps at 256 px (the paper: 40 000 at 512 px): at the quick budget of
        # ~5 300 grasps seen per run more data does not help (README, learning_curve.png), and each
        # 5 000 more cost ~3 min of collection at 256 px on the 2-core hosts.
        collect=dict(train_grasps=5000, val_grasps=500, image_size=256, wrist_size=64, texture_size=128),
        # Note: the quick budget above buys 220 steps a run.
        train=dict(model='quick', steps=220, batch_size=24, lr=3e-3),
        # Note: two 1-thread jobs instead of one 2-thread job: on 2 shared cores a 2-thread step of
        # the tiny model measured 25x slower than a 1-thread one (OpenMP threads waiting on each
        # other), and the runs are independent.
        reproduce=dict(steps=None, seeds=1, full_seeds=2, jobs=2, figures='seed0', fig_samples=4),
        # Note: 20 scenes keep `make reproduce`'s kitting stage at a few minutes on a 2-core CPU with
        # its 12 conditions (README, Kitting); the headline numbers take --episodes 100.
        kitting=dict(episodes=20)),
    'paper': dict(
        collect=dict(train_grasps=40000, val_grasps=500, image_size=512, wrist_size=128, texture_size=256),
        # Note: the paper gives neither steps, batch size nor learning rate.
        train=dict(model='paper', steps=20000, batch_size=32, lr=1e-4),
        # jobs: one per GPU when there are GPUs (reproduce.py), else 1
        reproduce=dict(steps=None, seeds=1, full_seeds=2, jobs=1, figures='seed0', fig_samples=4),
        kitting=dict(episodes=20)),
}


def per_preset(part, key):
    """'smoke 200, quick 5000, paper 40000': the value of PRESETS[.][part][key] in each preset,
    for --help texts."""
    return ', '.join(f'{name} {p[part][key]}' for name, p in PRESETS.items())
