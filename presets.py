"""Every setting that changes with the scale of a run, and the data splits: one home for each.

A preset names a scale of the whole pipeline: smoke (tiny, for the end-to-end tests), quick (the laptop
reproduction, `make reproduce`), paper (Sec. IV: 40 000 grasps, 512 px bins, ResNet encoders, for a GPU).
Each script reads its own part of PRESETS[preset] (collect.py 'collect', train.py 'train', kitting_demo.py
'kitting', reproduce.py 'reproduce' and every part it passes on) and builds its --help texts from here.
Choices the paper leaves open are marked `# Note:` here and listed in docs/choices.md.
"""

# The columns of Table I (Sec. IV-A). A split fixes the texture pool (textures.texture_pool) and, through its
# code, the seed space of its episodes: codes never change, so seeds of different splits never collide.
SPLITS = ('train', 'val_train', 'val_seen', 'val_unseen')
SPLIT_TITLES = {'train': 'Train', 'val_train': 'Val Train', 'val_seen': 'Val Seen',
                'val_unseen': 'Val Unseen'}
SPLIT_CODES = {s: i + 1 for i, s in enumerate(SPLITS)}
REPORTED_SPLITS = ('val_seen', 'val_unseen')    # the test columns: no default here is sized on them

# Architectures: overrides of model.ModelConfig's defaults.
MODELS = {
    # Slim ResNet at the paper's stride 8: a 4x4/4 patchify stem (conv + BatchNorm + ReLU), one basic block
    # at each of strides 8 and 16, a top-down level back to 8 (a 32x24 map of a 256x192 image).
    # Note: not the paper's stem (7x7/2 + max-pool): on a CPU the patchify stem sees 256 px images in
    # 0.54 GFLOP a sample (docs/training.md).
    'quick_bn2': dict(stem_stride=4),
    # Note: "ResNet35" is not a standard depth. We take ResNet-34 (basic blocks [3, 4, 6, 3], 7x7 stem +
    # max-pool) with a top-down decoder from stride 32 back to the paper's stride 8 and a 1x1 head.
    'paper': dict(image_size=(512, 384), wrist_size=(128, 128), stem=64, stem_pool=True,
                  widths=(64, 128, 256, 512), blocks=(3, 4, 6, 3), strides=(1, 2, 2, 2), out_stride=8, D=64),
    'tiny': dict(image_size=(32, 24), wrist_size=(16, 16), stem=8, widths=(8, 16), stem_stride=2,
                 blocks=(1, 1), strides=(2, 2), out_stride=4, D=8),
    # the alternatives the quick preset was chosen against (docs/training.md)
    'quick': dict(stem_stride=4, stem_norm=False, widths=(64, 128, 256), blocks=(1, 1, 1), strides=(2, 2, 2)),
    'quick_bn3': dict(stem_stride=4, widths=(64, 128, 256), blocks=(1, 1, 1), strides=(2, 2, 2)),
    'quick_bn2b': dict(stem_stride=4, blocks=(1, 2)),
    'quick_lin2': dict(stem_stride=4, stem_norm=False),
    'quick_wide': dict(stem_stride=4, stem_norm=False, widths=(64, 192, 384), blocks=(1, 1, 1),
                       strides=(2, 2, 2)),
}

# collect:   grasps of a training / validation set; bin image long edge, wrist image and texture px.
# train:     train.py's defaults of the flags "from --preset".
# reproduce: steps per run (None: train's), seeds of every row of Table 1 and of the full method's rows,
#            offline_eval.py's figures ('seed0' of every row, 'full': the full method's seed 0, 'none') and
#            samples per heatmap figure.
# kitting:   goal scenes per condition (kitting_demo.py --episodes).
PRESETS = {
    'smoke': dict(
        collect=dict(train_grasps=200, val_grasps=60, image_size=64, wrist_size=32, texture_size=128),
        train=dict(model='tiny', steps=60, batch_size=8, lr=3e-3),
        reproduce=dict(steps=8, seeds=1, full_seeds=2, figures='full', fig_samples=2),
        kitting=dict(episodes=1)),
    'quick': dict(
        # Note: 10 000 training grasps at 256 px (the paper: 40 000 at 512 px): on Val Train 10 000 beat
        # 5 000 and 20 000 did not beat 10 000 at this budget (docs/training.md). 1000 grasps a validation
        # set (the paper: 500), so a 95 % interval of one row is ~±2 points.
        collect=dict(train_grasps=10000, val_grasps=1000, image_size=256, wrist_size=64, texture_size=128),
        # Note: the paper gives no steps, batch or learning rate. The laptop budget buys 550 steps of
        # quick_bn2 on whole images, which beat 400 of `quick` (their equal cost) on Val Train; or, ours, 948
        # steps on 192 x 144 windows (--crop) for the same FLOPs, which beat both (docs/training.md).
        train=dict(model='quick_bn2', steps=948, batch_size=24, lr=3e-3, crop=[192, 144]),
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
    """'smoke 200, quick 10000, paper 40000' for ('collect', 'train_grasps'): a --help text."""
    return ', '.join(f'{name} {p[part][key]}' for name, p in PRESETS.items())
