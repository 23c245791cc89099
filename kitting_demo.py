"""Goal-conditioned kitting with frozen pixel embeddings (Devin et al., Sec. III, Sec. IV-B, Fig. 2).

Given a goal image I_goal of K objects laid out in the place bin, the parts
bin I_parts holding the same objects (identical sizes and textures) among M
distractors, and the current kit I_kit (the place bin), one step is:
  1. phi = Phi_B(I_parts), Phi_B(I_kit), Phi_B(I_goal) with the frozen encoders;
  2. grasp at (x, y)_g = argmax Eq. 1 (model.grasp_map), move that object by that point;
  3. render I_wrist, phi_w = Phi_W(I_wrist) at the suction pixel, place at
     (x, y)_p = argmax Eq. 2 (model.place_map), mapped to world (x, y) through
     the kit image's depth back-projection;
  4. let it settle and render the kit.

Two protocols per goal scene (episode):
  single  one step; the kit holds n_pre = episode mod K goal objects at their
          goal poses (n_pre = 0: empty kit, as in the paper's Fig. 2);
  multi   the kit starts empty and steps repeat until no goal object is left
          in the parts bin, the parts bin is empty, or K + 2 steps.
Conditions = method x texture split; every method sees the same scenes (the
scene depends only on --seed, the split and the episode index).

    python kitting_demo.py --run runs/quick/full_gamma_gp --out results/kitting
    python kitting_demo.py --run RUN --out OUT --episodes 1 --first-episode 7   # replay episode 7

Outputs in OUT: kitting.json (config, per-condition summary with 95% CIs and
every episode's record), kitting.md (the table), fig2_<condition>.png.
"""
import argparse
import math
import os
import time
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F

import model as M
import sim
from sim import p     # pybullet, imported by sim without its stderr banner
import textures
from util import Progress, atomic_write_bytes, atomic_writer, read_json, run_main, write_json

# ----------------------------------------------------------------------------- constants
KIT_SEED_TAG = 5_0000_0005       # first word of every kitting seed: disjoint from collect.py's int seeds
SPLIT_CODES = {'train': 1, 'val_seen': 3, 'val_unseen': 4}
PROTOCOL_CODES = {'single': 1, 'multi': 2}
METHODS = ('random', 'raw', 'untrained', 'learned', 'oracle')
# Note: the paper gives no place tolerance (its kitting results are qualitative).
# 3 cm between the object's final centre and its goal centre, in the floor plane:
# under half the mean box edge (7.5 cm; edges are 4-11 cm), so a success covers
# most of the goal footprint, yet ~2 embedding cells (1.4 cm/cell at 128 px,
# stride 4) so that a place one cell off on the right object still counts. A
# random place meets it ~3% of the time (pi 3^2 / (34 x 24) cm^2).
PLACE_TOL = 0.03                 # metres
GOAL_MARGIN = 0.008              # metres: goal footprints keep this far from walls and from each other
GOAL_TRIES = 500                 # position draws per goal layout before new objects are drawn
DROP_TRIES = 5                   # parts-bin drops until every goal object stays in the bin
TOP_FRACTION = 0.10              # Fig. 2: the top 10% of Eq. 1 scores are shown in red


@dataclass
class GoalObject:
    """One object of the goal layout: its spec and its settled pose in the place bin."""
    spec: sim.ObjectSpec
    pos: tuple        # metres, world
    orn: tuple        # quaternion (x, y, z, w)


def kit_seed(split, seed, episode, protocol):
    """The seed words of one episode's scene; SeedSequence entropy, so replayable and disjoint
    from collect.py's integer episode seeds and across splits, seeds, episodes and protocols."""
    return [KIT_SEED_TAG, SPLIT_CODES[split], int(seed), int(episode), PROTOCOL_CODES[protocol]]


def wilson(k, n, z=1.96):
    """95% Wilson score interval of a binomial proportion k / n -> (p, lo, hi); (None,)*3 for n = 0."""
    if n == 0:
        return None, None, None
    ph = k / n
    d = 1 + z * z / n
    c = (ph + z * z / (2 * n)) / d
    h = z * math.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / d
    return ph, max(0.0, c - h), min(1.0, c + h)


# ----------------------------------------------------------------------------- scenes

def flat_orientation(up_axis, yaw):
    """Quaternion that puts box axis `up_axis` (0, 1, 2) along world +z, then turns by yaw about z."""
    base = {0: p.getQuaternionFromEuler([0, math.pi / 2, 0]),
            1: p.getQuaternionFromEuler([math.pi / 2, 0, 0]),
            2: (0, 0, 0, 1)}[up_axis]
    _, q = p.multiplyTransforms([0, 0, 0], p.getQuaternionFromEuler([0, 0, yaw]), [0, 0, 0], base)
    return tuple(q)


def sample_goal_layout(rng, tex_ids, K):
    """K boxes with distinct textures (drawn from tex_ids), lying flat at non-overlapping
    positions in the place bin: list of (spec, pos, orn) before settling."""
    cx, cy = sim.BIN_CENTRES['place']
    bx, by = sim.BIN_INNER[0] / 2, sim.BIN_INNER[1] / 2
    while True:
        tex = rng.choice(tex_ids, size=K, replace=False)
        specs = [replace(sim.random_object_spec(rng, 1), texture=int(t)) for t in tex]
        ups = rng.integers(3, size=K)
        yaws = rng.uniform(0, 2 * math.pi, size=K)
        # Bounding circle of each footprint (the two edges that are not up).
        radii = [0.5 * math.hypot(*[d for a, d in enumerate(s.dims) if a != u]) for s, u in zip(specs, ups)]
        for _ in range(GOAL_TRIES):
            xy = []
            for r in radii:
                lim = (bx - r - GOAL_MARGIN, by - r - GOAL_MARGIN)
                if min(lim) <= 0:
                    break
                xy.append((cx + rng.uniform(-lim[0], lim[0]), cy + rng.uniform(-lim[1], lim[1])))
            if len(xy) == K and all(math.dist(xy[i], xy[j]) > radii[i] + radii[j] + GOAL_MARGIN
                                    for i in range(K) for j in range(i)):
                return [(s, (x, y, s.dims[u] / 2 + 0.001), flat_orientation(int(u), float(w)))
                        for s, (x, y), u, w in zip(specs, xy, ups, yaws)]


def build_goal(cell, layout, light_rng):
    """The goal: the layout's objects at their poses in the place bin, settled, rendered as
    I_goal. Returns (goal objects with their settled poses, I_goal view)."""
    cell.reset()
    ids = [cell.add_object(spec, pos, orn) for spec, pos, orn in layout]
    cell.settle()
    goal = [GoalObject(cell.specs[i], tuple(map(float, cell.pose(i)[0])), tuple(map(float, cell.pose(i)[1])))
            for i in ids]
    return goal, cell.render_bin('place', light_rng)


def build_start(cell, rng, goal, pre_kitted, distractor_specs):
    """The kit holds goal objects `pre_kitted` at their goal poses; the parts bin holds the
    other goal objects (same specs) and the distractors, dropped in a random order.
    Returns ({oid: goal index} for every goal object in the cell, drop tries)."""
    todo = [g for g in range(len(goal)) if g not in pre_kitted]
    for tries in range(1, DROP_TRIES + 1):
        cell.reset()
        goal_of = {cell.add_object(goal[g].spec, goal[g].pos, goal[g].orn): g for g in pre_kitted}
        order = rng.permutation(len(todo) + len(distractor_specs))
        specs = [goal[todo[i]].spec if i < len(todo) else distractor_specs[i - len(todo)] for i in order]
        base = len(cell.specs)                          # ids are handed out in order of `specs`
        cell.drop_objects(specs, rng, 'grasp')
        for k, i in enumerate(order):
            if i < len(todo):
                goal_of[base + k] = todo[i]
        if all(o in cell.objects and cell.in_bin(o, 'grasp') for o, g in goal_of.items() if g in todo):
            break
    goal_of = {o: g for o, g in goal_of.items() if o in cell.objects}
    return goal_of, tries


def place_error(cell, oid, goal_obj):
    """Distance (metres) in the floor plane between the object's centre and its goal centre;
    inf when the object is gone or not in the place bin."""
    if oid not in cell.objects or not cell.in_bin(oid, 'place'):
        return float('inf')
    pos, _ = cell.pose(oid)
    return float(math.hypot(pos[0] - goal_obj.pos[0], pos[1] - goal_obj.pos[1]))


# ----------------------------------------------------------------------------- policies

def argmax_px(S, stride):
    """Image px (x, y) at the centre of the argmax cell of a score map S (h, w)."""
    w = S.shape[1]
    i = int(torch.argmax(S))
    return tuple(int(v) for v in M.cell_to_px(torch.tensor([i % w, i // w]), stride))


class EmbeddingPolicy:
    """Eq. 1 and Eq. 2 on the maps of a bin embedder and a wrist embedder.

    embed_bin: (N, H, W, 3) uint8 -> (N, D, H/s, W/s); embed_wrist: (1, h, w, 3) uint8 ->
    (1, D, h/s, w/s); stride s = image px per cell.
    """

    def __init__(self, embed_bin, embed_wrist, stride):
        self.embed_bin, self.embed_wrist, self.s = embed_bin, embed_wrist, stride

    def set_goal(self, I_goal, ctx):
        self.phi_goal = self.embed_bin(I_goal.rgb[None])[0]                # (D, h, w)

    def grasp(self, I_parts, I_kit, ctx):
        phi = self.embed_bin(np.stack([I_parts.rgb, I_kit.rgb]))           # (2, D, h, w)
        self.phi_kit = phi[1]
        S = M.grasp_map(phi[0], self.phi_kit, self.phi_goal)              # (h, w) Eq. 1
        return argmax_px(S, self.s), S

    def place(self, I_wrist, wrist_px, ctx):
        phi_wm = self.embed_wrist(I_wrist.rgb[None])[0]                    # (D, h, w)
        cx, cy = (int(v) for v in M.px_to_cell(np.asarray(wrist_px), self.s))
        phi_w = phi_wm[:, cy, cx]                                          # (D,)
        S = M.place_map(phi_w, self.phi_goal, self.phi_kit)               # (h, w) Eq. 2
        return argmax_px(S, self.s), S


def encoder_embedders(net):
    """Frozen Phi_B / Phi_W of a PixelEmbedder as embed functions (fp32, eval mode)."""
    net.eval()

    @torch.no_grad()
    def embed(enc, rgb):
        return enc(M.to_input(torch.from_numpy(np.ascontiguousarray(rgb)))).float().contiguous()

    return (lambda rgb: embed(net.phi_B, rgb)), (lambda rgb: embed(net.phi_W, rgb))


def raw_embedder(stride):
    """Raw-pixel baseline: the RGB image, normalised as the encoders' input, averaged over
    each stride x stride cell: D = 3."""
    mean = torch.tensor(M.IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(M.IMAGENET_STD).view(1, 3, 1, 1)

    def embed(rgb):
        x = (M.to_input(torch.from_numpy(np.ascontiguousarray(rgb))) - mean) / std
        return F.avg_pool2d(x, stride).contiguous()                       # (N, 3, H/s, W/s)
    return embed


class RandomPolicy:
    """A uniformly random visible object pixel of the parts bin, and a uniformly random
    pixel over the place bin's inner floor."""

    def __init__(self, cell):
        cam = cell.cams['place']
        cx, cy = sim.BIN_CENTRES['place']
        corners = np.array([[cx + sx * sim.BIN_INNER[0] / 2, cy + sy * sim.BIN_INNER[1] / 2, 0.0]
                            for sx in (-1, 1) for sy in (-1, 1)])
        xy, _ = cam.project(corners)
        self.box = np.ceil(xy.min(0)).astype(int), np.floor(xy.max(0)).astype(int)

    def set_goal(self, I_goal, ctx):
        pass

    def grasp(self, I_parts, I_kit, ctx):
        ys, xs = np.nonzero(I_parts.seg >= 0)
        if len(xs) == 0:
            return (0, 0), None
        k = ctx['rng'].integers(len(xs))
        return (int(xs[k]), int(ys[k])), None

    def place(self, I_wrist, wrist_px, ctx):
        lo, hi = self.box
        return (int(ctx['rng'].integers(lo[0], hi[0] + 1)), int(ctx['rng'].integers(lo[1], hi[1] + 1))), None


class OraclePolicy:
    """Upper bound from privileged state: grasp a goal object still in the parts bin at its most
    central visible pixel; place so that its centre lands on its goal centre (same pixel path)."""

    def set_goal(self, I_goal, ctx):
        pass

    def grasp(self, I_parts, I_kit, ctx):
        for oid, g in sorted(ctx['goal_of'].items(), key=lambda t: t[1]):
            ys, xs = np.nonzero(I_parts.seg == oid)
            if len(xs) and oid in ctx['cell'].objects_in('grasp'):
                d = (xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2
                return (int(xs[np.argmin(d)]), int(ys[np.argmin(d)])), None
        return (0, 0), None

    def place(self, I_wrist, wrist_px, ctx):
        cell, held = ctx['cell'], ctx['held']
        g = ctx['goal'][ctx['goal_of'][held.oid]]
        R = np.array(p.getMatrixFromQuaternion(held.orn)).reshape(3, 3)
        target = np.array([g.pos[0], g.pos[1], 0.0]) + np.r_[(R @ held.local_point)[:2], 0.0]
        xy, _ = cell.cams['place'].project(target)
        return (int(round(xy[0])), int(round(xy[1]))), None


# ----------------------------------------------------------------------------- the method's loop

def kitting_step(cell, policy, ctx, I_parts, I_kit, light_rng):
    """One grasp and place (Sec. III). Returns (record, views for the figure, I_kit after)."""
    goal_of, goal = ctx['goal_of'], ctx['goal']
    grasp_px, S_grasp = policy.grasp(I_parts, I_kit, ctx)
    oid = int(I_parts.seg[grasp_px[1], grasp_px[0]])
    in_parts = oid >= 0 and cell.in_bin(oid, 'grasp')
    g = goal_of.get(oid, -1) if in_parts else -1
    rec = dict(grasp_px=list(grasp_px), picked=oid if in_parts else -1, picked_goal=g, pick_ok=g >= 0,
               place_px=None, place_xy=None, place_err_m=None, place_ok=False)
    views = dict(kit=I_kit, parts=I_parts, S_grasp=S_grasp, wrist=None, after=I_kit)
    if not in_parts:                        # suction on the floor or a wall: nothing moves
        return rec, views, I_kit
    point = cell.pixel_to_world('grasp', I_parts, grasp_px)          # depth back-projection
    held = cell.grasp(oid, point)
    I_wrist = cell.render_wrist(held, light_rng)
    ctx['held'] = held
    place_px, _ = policy.place(I_wrist, cell.wrist_px, ctx)
    cam = cell.cams['place']
    place_px = (min(max(place_px[0], 0), cam.W - 1), min(max(place_px[1], 0), cam.H - 1))
    xy = cell.pixel_to_world('place', I_kit, place_px)[:2]            # world (x, y), metres
    cell.place(held, (float(xy[0]), float(xy[1])))
    cell.remove_escaped()
    I_after = cell.render_bin('place', light_rng)
    rec.update(place_px=list(place_px), place_xy=[float(xy[0]), float(xy[1])])
    if g >= 0:
        err = place_error(cell, oid, goal[g])
        rec.update(place_err_m=err if math.isfinite(err) else None, place_ok=err <= ctx['tol'])
    views.update(wrist=I_wrist, after=I_after, place_px=place_px)
    return rec, views, I_after


def run_episode(cell, policy, split, tex_ids, a, episode, protocol):
    """One goal scene under one protocol ('single' or 'multi'). Returns (record, fig views)."""
    seed = kit_seed(split, a.seed, episode, protocol)
    rng = np.random.default_rng(seed)                      # the scene: the same for every method
    light_rng = np.random.default_rng(seed + [1])          # lights of every image
    pol_rng = np.random.default_rng(seed + [2])            # the random baseline's draws
    layout = sample_goal_layout(rng, tex_ids, a.K)
    distractor_tex = [t for t in tex_ids if t not in {spec.texture for spec, _, _ in layout}]
    # Note: distractors never share a goal object's texture, so "the same object" is well defined.
    distractors = [replace(sim.random_object_spec(rng, 1), texture=int(rng.choice(distractor_tex)))
                   for _ in range(a.M)]
    # A fresh world per episode and protocol: PyBullet's results depend on the bodies it
    # created and removed before, so this is what makes an episode replayable on its own.
    cell.rebuild([spec.texture for spec, _, _ in layout] + [d.texture for d in distractors])
    goal, I_goal = build_goal(cell, layout, light_rng)
    n_pre = episode % a.K if protocol == 'single' else 0
    pre = sorted(int(g) for g in rng.permutation(a.K)[:n_pre])
    goal_of, drop_tries = build_start(cell, rng, goal, pre, distractors)
    ctx = dict(cell=cell, goal=goal, goal_of=goal_of, tol=a.tol, rng=pol_rng)
    policy.set_goal(I_goal, ctx)
    in_parts = lambda: [o for o, g in goal_of.items() if g not in pre and o in cell.objects_in('grasp')]
    rec = dict(episode=episode, protocol=protocol, seed=seed, n_pre=n_pre, pre_kitted=pre, drop_tries=drop_tries,
               goal=[dict(dims=list(o.spec.dims), texture=o.spec.texture, pos=list(o.pos)) for o in goal],
               goal_in_parts=len(in_parts()), steps=[])
    I_kit = cell.render_bin('place', light_rng)
    fig = None
    for t in range(1 if protocol == 'single' else a.K + 2):
        if not in_parts() or not cell.objects_in('grasp'):
            break
        I_parts = cell.render_bin('grasp', light_rng)
        step, views, I_kit = kitting_step(cell, policy, ctx, I_parts, I_kit, light_rng)
        rec['steps'].append(step)
        if t == 0:
            fig = dict(goal=I_goal, **views)
    oid_of = {g: o for o, g in goal_of.items()}           # a goal object lost in the drop counts as failed
    errs = [place_error(cell, oid_of[g], goal[g]) if g in oid_of else float('inf')
            for g in range(a.K) if g not in pre]
    rec['final_err_m'] = [e if math.isfinite(e) else None for e in errs]
    rec['objects_ok'] = int(sum(e <= a.tol for e in errs))
    rec['objects'] = len(errs)
    return rec, fig


# ----------------------------------------------------------------------------- metrics

def summarise(single, multi, tol):
    """Per-condition metrics with 95% Wilson intervals (see README, Kitting)."""
    steps = [r['steps'][0] for r in single if r['steps']]
    n = len(single)
    picks = sum(s['pick_ok'] for s in steps)
    places = sum(s['place_ok'] for s in steps)
    errs = [s['place_err_m'] for s in steps if s['pick_ok'] and s['place_err_m'] is not None]
    # Note: objects of one episode are not independent, so the per-object interval is a
    # little optimistic; the whole-kit interval is per episode and exact in that sense.
    obj_ok, obj_n = sum(r['objects_ok'] for r in multi), sum(r['objects'] for r in multi)
    kits = sum(r['objects_ok'] == r['objects'] for r in multi)
    ci = lambda k, m: dict(zip(('p', 'lo', 'hi'), wilson(k, m)), k=int(k), n=int(m))
    return dict(
        pick=ci(picks, n), place=ci(places, n), place_given_pick=ci(places, picks),
        place_err_median_cm=float(np.median(errs) * 100) if errs else None,
        multi_object=ci(obj_ok, obj_n), multi_kit=ci(kits, len(multi)),
        multi_steps_mean=float(np.mean([len(r['steps']) for r in multi])) if multi else None,
        multi_distractor_picks=int(sum(s['picked'] >= 0 and s['picked_goal'] < 0 for r in multi for s in r['steps'])),
        tol_m=tol)


def markdown_table(results, a):
    fmt = lambda c: '-' if c['p'] is None else f"{100 * c['p']:.0f} [{100 * c['lo']:.0f}, {100 * c['hi']:.0f}]"
    lines = [f'Kitting, K = {a.K} goal objects, M = {a.M} distractors, {a.episodes} episodes per protocol; '
             f'% with 95% Wilson intervals; place tolerance {100 * a.tol:.0f} cm (object centre to goal centre).',
             '',
             '| condition | pick | place | place \\| pick | median err (cm) | multi-step per object | whole kit | steps |',
             '|---|---|---|---|---|---|---|---|']
    for name, r in results.items():
        s = r['summary']
        err = '-' if s['place_err_median_cm'] is None else f"{s['place_err_median_cm']:.1f}"
        lines.append(f"| {name} | {fmt(s['pick'])} | {fmt(s['place'])} | {fmt(s['place_given_pick'])} | {err} | "
                     f"{fmt(s['multi_object'])} | {fmt(s['multi_kit'])} | {s['multi_steps_mean']:.1f} |")
    return '\n'.join(lines) + '\n'


# ----------------------------------------------------------------------------- figure

def overlay_scores(rgb, S, stride, px):
    """Fig. 2 grasp panel: the top TOP_FRACTION of Eq. 1 cells tinted red, the argmax a green square."""
    img = rgb.astype(np.float32).copy()
    if S is not None:
        S = S.numpy()
        top = np.kron(S >= np.quantile(S, 1 - TOP_FRACTION), np.ones((stride, stride), bool))
        top = top[:img.shape[0], :img.shape[1]]
        grey = img.mean(-1, keepdims=True)
        img = np.where(top[..., None], 0.35 * grey + 0.65 * np.array([255, 0, 0]), 0.6 * grey + 0.4 * img)
    img = img.astype(np.uint8)
    r = max(stride // 2 + 1, 3)
    x0, x1 = max(px[0] - r, 0), min(px[0] + r, img.shape[1] - 1)
    y0, y1 = max(px[1] - r, 0), min(px[1] + r, img.shape[0] - 1)
    for t in range(max(1, img.shape[0] // 96)):
        img[y0 + t, x0:x1 + 1] = img[y1 - t, x0:x1 + 1] = (0, 255, 0)
        img[y0:y1 + 1, x0 + t] = img[y0:y1 + 1, x1 - t] = (0, 255, 0)
    return img


def write_figure(path, rows, stride, title):
    """The paper's Fig. 2: place bin before, goal, grasp bin with Eq. 1, wrist cam, place bin after."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    heads = ('place bin before', 'goal', 'grasp bin: top 10% Eq. 1, argmax', 'wrist cam', 'place bin after')
    fig, axes = plt.subplots(len(rows), 5, figsize=(13, 2.3 * len(rows) + 0.4), squeeze=False,
                             gridspec_kw=dict(width_ratios=[4, 4, 4, 3, 4]))
    for r, (rec, v) in enumerate(rows):
        step = rec['steps'][0]
        wrist = v['wrist'].rgb if v['wrist'] is not None else np.full((8, 8, 3), 235, np.uint8)
        panels = (v['kit'].rgb, v['goal'].rgb, overlay_scores(v['parts'].rgb, v['S_grasp'], stride, step['grasp_px']),
                  wrist, v['after'].rgb)
        for c, img in enumerate(panels):
            ax = axes[r, c]
            ax.imshow(img)
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(heads[c], fontsize=8)
        if v['wrist'] is None:
            axes[r, 3].text(3.5, 3.5, 'nothing grasped', ha='center', va='center', fontsize=8)
        if step['place_px'] is not None:
            axes[r, 4].plot(*step['place_px'], 'x', color='yellow', ms=7, mew=2)
        err = '-' if step['place_err_m'] is None else f"{100 * step['place_err_m']:.1f} cm"
        axes[r, 0].set_ylabel(f"ep {rec['episode']}, {rec['n_pre']} in kit\npick {'ok' if step['pick_ok'] else 'x'}, "
                              f"place {'ok' if step['place_ok'] else 'x'} ({err})", fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    atomic_writer(path, lambda tmp: fig.savefig(tmp, dpi=110, format='png'))
    plt.close(fig)


# ----------------------------------------------------------------------------- CLI

def build_parser():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--run', nargs='*', default=[], metavar='RUN',
                    help='train.py run folder(s) (RUN/ckpt.pt) or checkpoint file(s) to evaluate as '
                         '"learned"; the first also fixes the image sizes and the untrained '
                         'architecture (default: none, only the baselines)')
    ap.add_argument('--out', required=True, help='output folder for kitting.json, kitting.md, fig2_*.png (required)')
    ap.add_argument('--episodes', type=int, default=40,
                    help='goal scenes per condition; each is run once per protocol (default: 40)')
    ap.add_argument('--first-episode', type=int, default=0,
                    help='index of the first episode; with --episodes 1 it replays one episode (default: 0)')
    ap.add_argument('--seed', type=int, default=0, help='scene seed (default: 0)')
    ap.add_argument('--K', type=int, default=3, help='goal objects per scene (default: 3)')
    ap.add_argument('--M', type=int, default=3, help='distractors in the parts bin (default: 3; K + M = 6 '
                    'objects as in the training drops)')
    ap.add_argument('--tol', type=float, default=PLACE_TOL,
                    help=f'place tolerance in metres, object centre to goal centre (default: {PLACE_TOL})')
    ap.add_argument('--methods', nargs='+', choices=METHODS, default=None,
                    help='methods to run; learned needs --run; oracle is an upper bound from privileged '
                         'state (default: random raw untrained oracle, and learned with --run)')
    ap.add_argument('--splits', nargs='+', choices=sorted(SPLIT_CODES), default=['val_seen', 'val_unseen'],
                    help='texture pools of the scenes (default: val_seen val_unseen)')
    ap.add_argument('--baseline-splits', nargs='+', choices=sorted(SPLIT_CODES), default=['val_seen'],
                    help='splits on which random / raw / untrained / oracle run (default: val_seen)')
    ap.add_argument('--textures', type=int, default=50,
                    help='training pool size, used only for --splits train (default: 50)')
    ap.add_argument('--image-size', type=int, default=None,
                    help='bin image long edge in px without --run (default: the checkpoint\'s, else 128)')
    ap.add_argument('--wrist-size', type=int, default=None,
                    help='wrist image px without --run (default: the checkpoint\'s, else 64)')
    ap.add_argument('--texture-size', type=int, default=None,
                    help='texture px (default: the run\'s dataset config, else 128)')
    ap.add_argument('--fig-rows', type=int, default=4, help='Fig. 2 rows per condition (default: 4)')
    # Note: one torch thread by default: the embeddings (and so every argmax) do not depend on
    # the core count, and on a shared 2-core CPU one thread ran the encoders ~30x faster than two.
    ap.add_argument('--threads', type=int, default=1, help="torch CPU threads, 0: torch's default (default: 1)")
    ap.add_argument('--quiet', action='store_true', help='no progress bar (default: off)')
    textures.add_texture_args(ap)
    return ap


def checkpoint_path(run):
    return os.path.join(run, 'ckpt.pt') if os.path.isdir(run) else run


def run_texture_size(ckpt):
    """texture_size of the dataset a checkpoint was trained on, if its config.json is readable."""
    data = ckpt.get('config', {}).get('data')
    path = os.path.join(data, 'config.json') if data else None
    return read_json(path).get('texture_size') if path and os.path.exists(path) else None


def main(argv=None):
    a = build_parser().parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.methods is None:
        a.methods = ['random', 'raw', 'untrained'] + (['learned'] if a.run else []) + ['oracle']
    if 'learned' in a.methods and not a.run:
        raise SystemExit('kitting_demo.py: --methods learned needs --run RUN (or drop learned from --methods)')
    if a.episodes < 1 or a.K < 1 or a.M < 0:
        raise SystemExit('kitting_demo.py: need --episodes >= 1, --K >= 1, --M >= 0')
    nets = {}
    for run in a.run:
        net, ckpt = M.load_checkpoint(checkpoint_path(run))
        name = 'learned' if len(a.run) == 1 else 'learned-' + os.path.basename(os.path.normpath(run))
        nets[name] = (net, ckpt)
    first = next(iter(nets.values()), None)
    mcfg = first[0].cfg if first else M.model_config('quick', image_size=(a.image_size or 128,) * 2)
    if first:
        given = {'--image-size': (a.image_size, mcfg.image_size[0]), '--wrist-size': (a.wrist_size, mcfg.wrist_size[0])}
        bad = [f'{flag} {g} but the checkpoint is built for {c}' for flag, (g, c) in given.items() if g and g != c]
        if bad:   # e.g. quick sizes with a paper-preset checkpoint
            raise SystemExit(f'kitting_demo.py: {checkpoint_path(a.run[0])} ({first[1]["config"]["preset"]} '
                             f'preset) does not fit: ' + '; '.join(bad) + '. Leave the sizes out to use the '
                             f'checkpoint\'s.')
        a.image_size, a.wrist_size = mcfg.image_size[0], mcfg.wrist_size[0]
        a.texture_size = a.texture_size or run_texture_size(first[1])
    a.image_size, a.wrist_size = a.image_size or 128, a.wrist_size or 64
    a.texture_size = a.texture_size or textures.TEXTURE_SIZE
    bin_wh = sim.bin_image_shape(a.image_size)
    for name, (net, ckpt) in nets.items():
        try:
            M.check_fits(net.cfg, bin_wh, (a.wrist_size, a.wrist_size))
        except ValueError as e:   # runs of different presets in one call
            raise SystemExit(f'kitting_demo.py: --run {name} ({ckpt["config"]["preset"]} preset) does not fit the '
                             f'first run\'s sizes: {e}')
    if not first:
        mcfg = M.model_config('quick', image_size=bin_wh, wrist_size=(a.wrist_size, a.wrist_size))
    s = mcfg.out_stride

    # One Cell holds the textures of every split; each split draws from its own index range.
    splits = sorted({sp for m in a.methods for sp in (a.splits if m == 'learned' else a.baseline_splits)},
                    key=list(SPLIT_CODES).index)
    pool, tex_ids = [], {}
    for sp in splits:
        refs = textures.pool_from_args(a, sp, a.textures)
        tex_ids[sp] = list(range(len(pool), len(pool) + len(refs)))
        pool += refs
    images = [textures.load_texture(r, a.texture_size, a.texture_dir) for r in pool]
    cell = sim.Cell(images, a.image_size, a.wrist_size)

    torch.manual_seed(a.seed)
    untrained = M.PixelEmbedder(mcfg)          # the same architecture as the first run, at init
    conds = []
    for m in a.methods:
        for sp in (a.splits if m == 'learned' else a.baseline_splits):
            if m == 'learned':
                for name, (net, _) in nets.items():
                    conds.append((f'{name}_{sp}', sp, EmbeddingPolicy(*encoder_embedders(net), net.cfg.out_stride)))
            elif m == 'untrained':
                conds.append((f'untrained_{sp}', sp, EmbeddingPolicy(*encoder_embedders(untrained), s)))
            elif m == 'raw':
                conds.append((f'raw_{sp}', sp, EmbeddingPolicy(raw_embedder(s), raw_embedder(s), s)))
            elif m == 'random':
                conds.append((f'random_{sp}', sp, RandomPolicy(cell)))
            else:
                conds.append((f'oracle_{sp}', sp, OraclePolicy()))

    os.makedirs(a.out, exist_ok=True)
    config = {k: v for k, v in vars(a).items()}
    config.update(conditions=[c[0] for c in conds], texture_pool=[list(r) for r in pool],
                  model_config=asdict(mcfg), runs={n: checkpoint_path(r) for n, r in zip(nets, a.run)})
    write_json(os.path.join(a.out, 'config.json'), config)
    episodes = range(a.first_episode, a.first_episode + a.episodes)
    bar = Progress(len(conds) * a.episodes, desc='kitting', unit='episode',
                   stream=open(os.devnull, 'w') if a.quiet else None)
    results, t0 = {}, time.time()
    for name, sp, policy in conds:
        single, multi, rows = [], [], []
        for e in episodes:
            rec, fig = run_episode(cell, policy, sp, tex_ids[sp], a, e, 'single')
            single.append(rec)
            if fig is not None and len(rows) < a.fig_rows:
                rows.append((rec, fig))
            multi.append(run_episode(cell, policy, sp, tex_ids[sp], a, e, 'multi')[0])
            bar.update(1, cond=name)
        results[name] = dict(summary=summarise(single, multi, a.tol), single=single, multi=multi)
        if rows:
            write_figure(os.path.join(a.out, f'fig2_{name}.png'), rows, s,
                         f'{name}: one step of Sec. III (K = {a.K}, M = {a.M}, tolerance {100 * a.tol:.0f} cm)')
    bar.close()
    cell.close()
    table = markdown_table(results, a)
    atomic_write_bytes(os.path.join(a.out, 'kitting.md'), table.encode())
    # kitting.json last: its presence marks a finished evaluation (reproduce.py checks it).
    write_json(os.path.join(a.out, 'kitting.json'), dict(config=config, results=results,
                                                          seconds=round(time.time() - t0, 1)))
    print(table)
    print(f'wrote {a.out}/kitting.json, kitting.md, fig2_*.png in {time.time() - t0:.0f} s')
    return results


# ----------------------------------------------------------------------------- benchmark

def benchmark(argv):
    """`python bench.py kitting`: Eq. 1 (model.grasp_map) and Eq. 2 (model.place_map) on
    64x64 maps with D = 64, median ms, against the 50 ms target; and one full step's encoders."""
    ap = argparse.ArgumentParser(prog='bench.py kitting', description=benchmark.__doc__)
    ap.add_argument('--size', type=int, default=64, help='map height = width in cells (default: 64)')
    ap.add_argument('--D', type=int, default=64, help='embedding size (default: 64)')
    ap.add_argument('--reps', type=int, default=15, help='timed repetitions, after one warm-up (default: 15)')
    ap.add_argument('--threads', type=int, default=0, help="torch threads (default: 0, torch's default)")
    b = ap.parse_args(argv)
    if b.threads:
        torch.set_num_threads(b.threads)
    g = torch.Generator().manual_seed(0)
    parts, kit, goal = (torch.randn(b.D, b.size, b.size, generator=g) for _ in range(3))
    phi_w = torch.randn(b.D, generator=g)

    def ms(f):
        f()
        ts = []
        for _ in range(b.reps):
            t = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t)
        return 1000 * float(np.median(ts))

    def grasp_map_addmm(chunk=256):
        """A candidate for model.grasp_map: the same Eq. 1 with the bias fused into the matmul
        (torch.addmm) and chunks of rows small enough for the cache."""
        P, G = parts.reshape(b.D, -1).t(), goal.reshape(b.D, -1)              # (HW, D), (D, H'W')
        nb = -(kit.reshape(b.D, -1) * G).sum(0)                                  # (H'W',)
        return torch.cat([torch.addmm(nb, P[i:i + chunk], G).amax(1) for i in range(0, P.shape[0], chunk)])

    same = torch.allclose(grasp_map_addmm().view(b.size, b.size), M.grasp_map(parts, kit, goal), atol=1e-4)
    print(f'torch {torch.__version__}, {torch.get_num_threads()} threads; maps {b.size}x{b.size}, D = {b.D}')
    for name, f in (('Eq. 1 model.grasp_map', lambda: M.grasp_map(parts, kit, goal)),
                    (f'Eq. 1 addmm, chunk 256 ({"equal" if same else "DIFFERS"})', grasp_map_addmm),
                    ('Eq. 2 model.place_map', lambda: M.place_map(phi_w, goal, kit))):
        t = ms(f)
        print(f'  {name:34s} {t:8.2f} ms  {"<=" if t <= 50 else ">"} 50 ms target')
    mcfg = M.model_config('quick')
    net = M.PixelEmbedder(mcfg).eval()
    eb, ew = encoder_embedders(net)
    (W, H), (w, h) = mcfg.image_size, mcfg.wrist_size
    bins = np.zeros((2, H, W, 3), np.uint8)
    wrist = np.zeros((1, h, w, 3), np.uint8)
    t = ms(lambda: (eb(bins), ew(wrist)))
    print(f'  quick encoders, one step (Phi_B on 2 bins {W}x{H}, Phi_W on {w}x{h}): {t:.1f} ms')


if __name__ == '__main__':
    run_main(main)
