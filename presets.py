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

Choices the paper leaves open are marked `# Note:` here and listed in docs/choices.md.
"""

# ----------------------------------------------------------------------------- splits (Sec. IV-A)
# The columns of Table I. A split fixes the texture pool (textures.texture_pool) and, through
# its code, the seed space of its episodes (collect.episode_seed, kitting_scenes.texture_seed):
# codes never change, so seeds of different splits never collide.
SPLITS = ('train', 'val_train', 'val_seen', 'val_unseen')
SPLIT_TITLES = {'train': 'Train', 'val_train': 'Val Train', 'val_seen': 'Val Seen',
                'val_unseen': 'Val Unseen'}
SPLIT_CODES = {s: i + 1 for i, s in enumerate(SPLITS)}
# The reported test columns: no sizing, sweep or --val default reads them (tests/test_presets.py); settings
# are chosen on Train and Val Train only.
REPORTED_SPLITS = ('val_seen', 'val_unseen')

# ----------------------------------------------------------------------------- architectures
# Overrides of model.ModelConfig's defaults: 'quick_bn2' (the quick preset's, 256x192 bins), 'paper'
# (512x384 bins), 'tiny' (tests), and the alternatives the quick preset was chosen against.
MODELS = {
    # Slim ResNet at the paper's stride 8: a 4x4/4 patchify stem (conv + BatchNorm + ReLU), one basic block
    # at each of strides 8 and 16, a top-down level back to 8 (a 32x24 map of a 256x192 image).
    # Note: not the paper's stem (7x7/2 + max-pool): at the quick preset's budget on a CPU the patchify
    # stem lets it see 256 px images in 0.54 GFLOP a sample (docs/training.md).
    'quick_bn2': dict(stem_stride=4),
    # Note: "ResNet35" is not a standard depth. We take ResNet-34 (basic blocks
    # [3, 4, 6, 3], 7x7 stem + max-pool, 33 conv layers) with a top-down decoder
    # from stride 32 back to the paper's stride 8 (two 3x3 convs) and a 1x1 head.
    'paper': dict(image_size=(512, 384), wrist_size=(128, 128), stem=64, stem_pool=True,
                  widths=(64, 128, 256, 512), blocks=(3, 4, 6, 3), strides=(1, 2, 2, 2),
                  out_stride=8, D=64),
    'tiny': dict(image_size=(32, 24), wrist_size=(16, 16), stem=8, widths=(8, 16), stem_stride=2,
                 blocks=(1, 1), strides=(2, 2), out_stride=4, D=8),
    # the alternatives the quick preset was chosen against (docs/training.md): `quick`, the same with a
    # linear stem (no norm) and a stride-32 stage (best at 1000 steps, not at the budget's 400); the BatchNorm
    # stem with the stride-32 stage, with two blocks at stride 16; the linear stem without it; wider
    'quick': dict(stem_stride=4, stem_norm=False, widths=(64, 128, 256), blocks=(1, 1, 1), strides=(2, 2, 2)),
    'quick_bn3': dict(stem_stride=4, widths=(64, 128, 256), blocks=(1, 1, 1), strides=(2, 2, 2)),
    'quick_bn2b': dict(stem_stride=4, blocks=(1, 2)),
    'quick_lin2': dict(stem_stride=4, stem_norm=False),
    'quick_wide': dict(stem_stride=4, stem_norm=False, widths=(64, 192, 384), blocks=(1, 1, 1),
                       strides=(2, 2, 2)),
}

# ----------------------------------------------------------------------------- presets
# collect:   train_grasps / val_grasps: samples of a training / validation set; image_size: bin image
#            long edge in px (4:3 aspect); wrist_size: wrist image px (square); texture_size: texture px.
# train:     train.py's defaults of the flags marked "from --preset": model (a MODELS name), steps,
#            batch_size, lr.
# reproduce: steps (per run, None: train's), seeds (of every row of Table 1), full_seeds (of the full
#            method's rows), figures (offline_eval.py's figures for 'seed0' of every row, for the 'full'
#            method's seed 0 only, or 'none'), fig_samples (samples per heatmap figure).
# kitting:   episodes: goal scenes per condition (kitting_demo.py --episodes; its default is quick's).
#
# The quick preset is sized to `make reproduce` <= 90 min on an idle 2-core laptop CPU (fp32), by seeded
# runs on Val Train (docs/training.md).
PRESETS = {
    'smoke': dict(
        collect=dict(train_grasps=200, val_grasps=60, image_size=64, wrist_size=32, texture_size=128),
        train=dict(model='tiny', steps=60, batch_size=8, lr=3e-3),
        reproduce=dict(steps=8, seeds=1, full_seeds=2, figures='full', fig_samples=2),
        kitting=dict(episodes=1)),
    'quick': dict(
        # Note: 10 000 training grasps at 256 px (the paper: 40 000 at 512 px): on Val Train 10 000 beat
        # 5 000 and 20 000 did not beat 10 000 at this budget (docs/training.md).
        # Note: 1000 grasps a validation set (the paper: 500), so a 95 % interval of one row is ~±2 points
        # with its episodes resampled; the paper preset keeps the paper's 500.
        collect=dict(train_grasps=10000, val_grasps=1000, image_size=256, wrist_size=64, texture_size=128),
        # Note: the paper gives no steps, batch or learning rate. The budget (make reproduce <= 90 min on
        # the 2-core AVX2 host, fp32) buys 550 steps of quick_bn2, which beat 400 of `quick` (their
        # equal cost there) on Val Train, seeded (docs/training.md).
        train=dict(model='quick_bn2', steps=550, batch_size=24, lr=3e-3),
        reproduce=dict(steps=None, seeds=1, full_seeds=3, figures='full', fig_samples=4),
        kitting=dict(episodes=100)),
    'paper': dict(
        collect=dict(train_grasps=40000, val_grasps=500, image_size=512, wrist_size=128, texture_size=256),
        # Note: the paper gives neither steps, batch size nor learning rate.
        train=dict(model='paper', steps=20000, batch_size=32, lr=1e-4),
        reproduce=dict(steps=None, seeds=1, full_seeds=2, figures='seed0', fig_samples=4),
        kitting=dict(episodes=20)),
}


def per_preset(part, key):
    """'smoke 200, quick 10000, paper 40000' (collect, train_grasps): PRESETS[.][part][key] in each preset,
    for --help texts."""
    return ', '.join(f'{name} {p[part][key]}' for name, p in PRESETS.items())
