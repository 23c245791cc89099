"""The whole reproduction, one command: `make reproduce` (or PRESET=paper / smoke).

Stages, each resumable (a rerun skips what is finished):
  1. collect the six datasets of Table 1 (train and val_train for 10 and 50
     textures, val_seen, val_unseen)
  2. train the 12 variants of Table 1
  3. offline evaluation, Table 1 and its figures
  4. the kitting demo and its figure

Stages whose scripts have not landed yet are reported as such, never faked.
"""
import argparse
import os
import sys
import time

import collect

# Datasets of Table 1: name -> (split, training textures, seed). Seeds differ per dataset.
DATASETS = {
    'train10': ('train', 10, 0), 'val_train10': ('val_train', 10, 1),
    'train50': ('train', 50, 2), 'val_train50': ('val_train', 50, 3),
    'val_seen': ('val_seen', 50, 4), 'val_unseen': ('val_unseen', 50, 5),
}
# Per-preset collection sizes: (train grasps, val grasps, bin px, wrist px).
SIZES = {
    'smoke': (200, 60, 64, 32),
    'quick': (collect.PRESETS['quick']['train_grasps'], collect.PRESETS['quick']['val_grasps'],
              collect.PRESETS['quick']['image_size'], collect.PRESETS['quick']['wrist_size']),
    'paper': (collect.PRESETS['paper']['train_grasps'], collect.PRESETS['paper']['val_grasps'],
              collect.PRESETS['paper']['image_size'], collect.PRESETS['paper']['wrist_size']),
}


def stage_collect(args, root):
    n_train, n_val, px, wpx = SIZES[args.preset]
    for name, (split, n_tex, seed) in DATASETS.items():
        out = os.path.join(root, 'data', name)
        collect.main(['--out', out, '--split', split, '--textures', str(n_tex), '--seed', str(seed),
                      '--grasps', str(n_train if split == 'train' else n_val), '--workers', str(args.workers),
                      '--image-size', str(px), '--wrist-size', str(wpx),
                      '--preset', 'paper' if args.preset == 'paper' else 'quick'])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--preset', choices=sorted(SIZES), default='quick',
                    help='quick: the laptop reproduction; paper: the paper\'s scale (GPU); smoke: a tiny '
                         'end-to-end check (default: quick)')
    ap.add_argument('--root', default=None, help='where data/, runs/ and results/ go (default: runs/<preset>)')
    ap.add_argument('--workers', type=int, default=os.cpu_count() or 1,
                    help='collection worker processes (default: CPU count)')
    args = ap.parse_args(argv)
    root = args.root or os.path.join('runs', args.preset)
    times = {}
    t0 = time.time()
    print(f'== 1/4 collect the six datasets of Table 1 into {root}/data', flush=True)
    stage_collect(args, root)
    times['collect'] = time.time() - t0
    missing = [s for s in ('train.py', 'offline_eval.py', 'kitting_demo.py') if not os.path.exists(s)]
    for script in missing:
        print(f'== {script}: not built yet; its stage is skipped (no result is produced for it)')
    print('\nstage times: ' + ', '.join(f'{k} {v / 60:.1f} min' for k, v in times.items())
          + f'; total {(time.time() - t0) / 60:.1f} min')
    print(f'datasets: {root}/data/*  (contact sheets: {root}/data/*/contact_sheet.png)')


if __name__ == '__main__':
    sys.exit(main())
