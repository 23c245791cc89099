"""Goal-conditioned kitting with frozen pixel embeddings (Devin et al., Sec. III, Sec. IV-B, Fig. 2).

Given a goal image I_goal of K objects laid out in the place bin, the parts
bin I_parts holding the same objects (identical sizes and textures) among M
distractors, and the current kit I_kit (the place bin), one step is:
  1. phi = Phi_B(I_parts), Phi_B(I_kit), Phi_B(I_goal) with the frozen encoders;
  2. grasp at (x, y)_g = argmax Eq. 1 (model.grasp_map), move that object by that point;
  3. render I_wrist; place by one of
       Eq. 2    (x, y)_p = argmax Eq. 2 (model.place_map) for phi_w at the suction cell,
                the box keeps the yaw it was grasped at (the paper);
       + yaw    (x, y, theta)_p = argmax of the pose score (model.place_pose_map): the
                whole wrist template of the held object, turned by theta and scaled to
                the bin camera, against phi_goal - phi_kit; the tool turns the object by
                theta about the suction axis before it places (# Note: our extension);
     the place pixel is mapped to world (x, y) through the kit image's depth back-projection;
  4. let it settle and render the kit.

Two protocols per goal scene (episode):
  single  one step; the kit holds n_pre = episode mod K goal objects at their goal
          poses (n_pre = 0: empty kit, as in the paper's Fig. 2);
  multi   the kit starts empty and steps repeat until no goal object is left
          in the parts bin, the parts bin is empty, or K + 2 steps.
Conditions = method x texture split. Every method sees the same scenes, and every
split the same layouts: the layout (sizes, poses, lights) depends only on --seed and
the episode index; the textures are drawn from the split's pool by a second seed.

    python kitting_demo.py --run runs/quick/full_gamma_gp --out results/kitting
    python kitting_demo.py --run RUN --out OUT --episodes 1 --first-episode 7   # replay episode 7

Outputs in OUT: kitting.json (config, per-condition summary with 95% CIs and
every episode's record), kitting.md (the table), fig2_<condition>.png,
kitting_failures.png.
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
import presets
import sim
from presets import SPLIT_CODES
from sim import p     # pybullet, imported by sim without its stderr banner
import textures
from util import Progress, atomic_write_bytes, pyplot, read_json, run_main, save_figure, write_json

# ----------------------------------------------------------------------------- constants
KIT_SEED_TAG = 5_0000_0005       # first word of every kitting seed: disjoint from collect.py's int seeds
KIT_SPLITS = ('train', 'val_seen', 'val_unseen')   # texture pools a scene can draw from (val_train's is train's)
PROTOCOL_CODES = {'single': 1, 'multi': 2}
# Child words of an episode's layout seed: lights, the policies' own draws, the textures.
LIGHT_WORD, POLICY_WORD, TEXTURE_WORD = 1, 2, 3
# Methods (the condition of a run is method_split). *_eq2 places by Eq. 2 (position only,
# the paper); *_yaw by the pose score over (x, y, theta) (our extension). colour: the
# per-cell mean colour in the augmented form that makes Eq. 1 / Eq. 2 rank by L2 colour
# distance; untrained: the encoders at initialisation; oracle: simulator state (upper
# bound); yawcheck: the oracle's grasp and position with the learned pose step's yaw
# (a check of the yaw alone).
METHODS = ('random', 'colour_eq2', 'colour_yaw', 'untrained_eq2', 'untrained_yaw',
           'learned_eq2', 'learned_yaw', 'oracle', 'yawcheck')
DEFAULT_METHODS = ('random', 'colour_eq2', 'colour_yaw', 'untrained_yaw', 'learned_eq2', 'learned_yaw', 'oracle')
LEARNED = ('learned_eq2', 'learned_yaw', 'yawcheck')       # need --run
# Note: the paper gives no place tolerance (its kitting results are qualitative).
# 3 cm between the object's final centre and its goal centre, in the floor plane:
# under half the mean box edge (7.5 cm; edges are 4-11 cm), so a success covers
# most of the goal footprint, yet ~2 embedding cells (1.375 cm/cell: the camera's 44 cm over
# 32 cells at 256 px, stride 8) so that a place one cell off on the right object still
# counts. A uniformly random place on the 40 x 30 cm floor meets it ~2.4% of the time
# (pi 3^2 / (40 x 30) cm^2).
PLACE_TOL = 0.03                 # metres
# Note: pose success (ours; the paper scores no pose) also needs the yaw within 15 deg of
# the goal's, modulo the box's symmetry: 1.5 angle bins of the pose step (36 bins of
# 10 deg), so a choice one bin off still counts, and at 15 deg the corners of the largest
# footprint (11 x 11 cm) move at most 2 cm, under PLACE_TOL.
YAW_TOL = math.radians(15)
# Note: a box's footprint is symmetric under 180 deg; we take 90 deg as well where its
# two footprint edges differ by at most 10% (then a quarter turn leaves the footprint
# within ~1 cm of itself, and its look is no more telling than the texture).
SQUARE_TOL = 0.10
N_THETA = 36                     # yaw bins of the pose step (ravens' Transporter uses 36)
# Note: the pose step's template carries the mean wrist embedding over the held object's
# cells at each of them (a footprint of the object's embedding), not each cell's own: the
# encoders were trained on the suction cell of I_wrist only, and each cell's own embedding
# found the yaw worse (README, Kitting: with the oracle's grasp and position, `yawcheck` on 40
# val unseen scenes, 83% against 33% of the right-face single steps within 15 deg).
TEMPLATE = 'mean'
# Note: a wrist cell belongs to the held object's template when at least half its pixels
# see the object. The object's pixels come from the wrist depth buffer: the wrist
# camera's far plane (sim.WRIST_FAR = WRIST_DIST + 15 cm) lies short of the floor and the
# bins, so anything nearer than it is the held object (the background is empty sky at
# the far plane); no simulator segmentation is used.
WRIST_COVER = 0.5
GOAL_MARGIN = 0.008              # metres: goal footprints keep this far from walls and from each other
GOAL_TRIES = 500                 # position draws per goal layout before new objects are drawn
DROP_TRIES = 5                   # parts-bin drops until every goal object stays in the bin
TOP_FRACTION = 0.10              # Fig. 2: the top 10% of Eq. 1 scores are shown in red
EPISODES = presets.PRESETS['quick']['kitting']['episodes']   # goal scenes per condition (each run once per protocol)
FAILURES = ('wrong object', 'right object, wrong place', 'wrong face', 'wrong yaw', 'success')


@dataclass
class GoalObject:
    """One object of the goal layout: its spec and its settled pose in the place bin."""
    spec: sim.ObjectSpec
    pos: tuple        # metres, world
    orn: tuple        # quaternion (x, y, z, w)


def kit_seed(seed, episode, protocol):
    """The seed words of one episode's layout (object sizes, poses, lights, drops): SeedSequence
    entropy, so replayable and disjoint from collect.py's integer episode seeds and across
    seeds, episodes and protocols. Split-free: every texture split gets the same layout."""
    return [KIT_SEED_TAG, int(seed), int(episode), PROTOCOL_CODES[protocol]]


def texture_seed(split, seed, episode, protocol):
    """The seed words of the textures an episode draws from `split`'s pool."""
    return kit_seed(seed, episode, protocol) + [TEXTURE_WORD, SPLIT_CODES[split]]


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


def sample_goal_layout(rng, textures_K):
    """K boxes with the given (distinct) textures, lying flat on their largest face at
    non-overlapping positions in the place bin: list of (spec, pos, orn) before settling. Only `rng` draws, and
    never the textures, so the layout does not depend on the texture pool."""
    cx, cy = sim.BIN_CENTRES['place']
    bx, by = sim.BIN_INNER[0] / 2, sim.BIN_INNER[1] / 2
    K = len(textures_K)
    while True:
        specs = [replace(sim.random_object_spec(rng, 1), texture=int(t)) for t in textures_K]
        # Note: each goal box lies on its largest face (its shortest edge up), the pose a box
        # dropped on a floor most often settles in. The tool holds the grasped face up, so with
        # goals on a uniformly random face 58-65 % of the right objects landed on another face
        # for every method, the oracle's included; with this layout the oracle's share is ~35 %
        # (the boxes grasped on a side face in the parts bin; README, Kitting).
        ups = [int(np.argmin(s.dims)) for s in specs]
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


def scene_textures(tex_rng, tex_ids, K, M):
    """K distinct goal textures and M distractor textures from the pool `tex_ids`.
    Note: distractors never share a goal object's texture, so "the same object" is well defined."""
    goal = [int(t) for t in tex_rng.choice(tex_ids, size=K, replace=False)]
    rest = [t for t in tex_ids if t not in goal]
    return goal, [int(tex_rng.choice(rest)) for _ in range(M)]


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


def box_up_yaw(orn):
    """(up, yaw) of a box at orientation `orn`: up = the box axis (0, 1, 2) closest to world z
    (the two faces on it are congruent and carry the same texture, so they count as one
    face); yaw = world angle (radians) of the lower-numbered other axis, projected on the floor."""
    R = sim.rotation_matrix(orn)          # columns: box axes in world
    up = int(np.argmax(np.abs(R[2])))
    a = min(i for i in range(3) if i != up)
    return up, math.atan2(R[1, a], R[0, a])


def yaw_period(dims, up):
    """Symmetry period (radians) of a box's footprint about z with axis `up` vertical:
    pi, or pi / 2 where the two footprint edges differ by at most SQUARE_TOL."""
    d1, d2 = (dims[i] for i in range(3) if i != up)
    return math.pi / 2 if abs(d1 - d2) <= SQUARE_TOL * max(d1, d2) else math.pi


def pose_check(pos, orn, goal_pos, goal_orn, dims, tol=PLACE_TOL, yaw_tol=YAW_TOL):
    """Place success of one object at (pos, orn) against its goal pose (see README, Kitting).

    err_m: centre to goal centre in the floor plane; pos_ok: err_m <= tol (the position-only
    score, comparable with Eq. 2); face_ok: the same box axis up as the goal's; yaw_err:
    |yaw - yaw_goal| modulo the footprint's symmetry (yaw_period), None on a wrong face;
    pose_ok: pos_ok and face_ok and yaw_err <= yaw_tol."""
    err = float(math.hypot(pos[0] - goal_pos[0], pos[1] - goal_pos[1]))
    up, yaw = box_up_yaw(orn)
    up_g, yaw_g = box_up_yaw(goal_orn)
    face_ok = up == up_g
    yaw_err = None
    if face_ok:
        P = yaw_period(dims, up_g)
        yaw_err = abs((yaw - yaw_g + P / 2) % P - P / 2)
    pos_ok = err <= tol
    return dict(err_m=err, pos_ok=pos_ok, face_ok=face_ok, yaw_err=yaw_err,
                pose_ok=bool(pos_ok and face_ok and yaw_err <= yaw_tol))


def object_pose_check(cell, oid, goal_obj, tol):
    """pose_check of a cell object against its goal; every test fails when it left the place bin."""
    if oid not in cell.objects or not cell.in_bin(oid, 'place'):
        return dict(err_m=None, pos_ok=False, face_ok=False, yaw_err=None, pose_ok=False)
    pos, orn = cell.pose(oid)
    return pose_check(pos, orn, goal_obj.pos, goal_obj.orn, goal_obj.spec.dims, tol)


# ----------------------------------------------------------------------------- policies
# Every policy has  read_goal(I_goal) -> goal  (once per episode: what it reads of the goal),
# grasp(goal, I_parts, I_kit, rng, priv) -> (grasp px, Eq. 1 map or None, kit: what it read of
# I_kit) and  place(goal, kit, I_wrist, wrist_px, rng, priv) -> Place; priv (Privileged) is read
# by the oracle only. Policies keep no state between calls: what place reuses is passed in.

@dataclass
class Place:
    """A place choice: kit image px under which the grasp point goes, the yaw (radians,
    counter-clockwise seen from above) the tool turns the object by about the suction
    axis first, and the score map it came from (Eq. 2 (h, w), pose (n_theta, h, w), or None)."""
    px: tuple
    yaw: float = 0.0
    S: object = None


@dataclass
class Privileged:
    """Simulator state, for the oracle only: the cell, the goal objects, {oid: goal index}
    and the held object (None before the grasp)."""
    cell: object
    goal: list
    goal_of: dict
    held: object = None


def argmax_px(S, stride):
    """Image px (x, y) at the centre of the argmax cell of a score map S (h, w)."""
    w = S.shape[1]
    i = int(torch.argmax(S))
    return tuple(int(v) for v in M.cell_to_px(torch.tensor([i % w, i // w]), stride))


def wrist_object_cells(I_wrist, far, stride, cover=WRIST_COVER):
    """The held object's cells of the wrist map, without segmentation: px nearer than the
    wrist camera's far plane `far` (metres) are the object (the far plane cuts off everything
    else: sky), and a cell counts when at least `cover` of its px do. -> (h/s, w/s) bool."""
    obj = torch.from_numpy(I_wrist.depth < far * (1 - 1e-3)).float()            # (h, w) image px
    return F.avg_pool2d(obj[None, None], stride)[0, 0] >= cover                  # (h/s, w/s)


@dataclass
class PoseStep:
    """Settings of the pose step: the place bin camera and the wrist camera (sim.Camera:
    intrinsics and far plane), the yaw bins, and the template's embeddings: 'mean' (the
    mean wrist embedding over the object's cells at every cell of its footprint) or 'cells'
    (each cell's own wrist embedding)."""
    bin_cam: object
    wrist_cam: object
    n_theta: int = N_THETA
    template: str = TEMPLATE


def wrist_to_bin_scale(cams, d_wrist, d_bin):
    """Bin image px per wrist image px for a face at linear depth d_wrist (metres) from the
    wrist camera that will lie at depth d_bin from the bin camera: pinhole cameras give
    f_bin / d_bin px per metre in the bin image and f_wrist / d_wrist in the wrist image."""
    return cams.bin_cam.px_per_m(d_bin) / cams.wrist_cam.px_per_m(d_wrist)


@dataclass
class GoalMaps:
    """What an EmbeddingPolicy reads of I_goal: the view (its depth, for the pose step's
    scale), Phi_B(I_goal) as the map side (Eq. 2) and as the query side (Eq. 1), (D, h, w)."""
    view: object
    phi_map: torch.Tensor
    phi_query: torch.Tensor


class EmbeddingPolicy:
    """Eq. 1 and Eq. 2 (or the pose step) on the maps of a bin embedder and a wrist embedder.

    embed_bin: (N, H, W, 3) uint8 -> (N, D, H/s, W/s), the maps of I_parts, I_kit and, in
    Eq. 2, I_goal; embed_goal (default embed_bin): I_goal's map in Eq. 1, where it is the
    query side of the dot product; embed_wrist: (1, h, w, 3) uint8 -> (1, D, h/s, w/s);
    stride s = image px per cell (bin and wrist maps alike). pose: None places by Eq. 2,
    PoseStep by model.place_pose_map.
    """

    def __init__(self, embed_bin, embed_wrist, stride, embed_goal=None, pose=None):
        self.embed_bin, self.embed_wrist, self.s = embed_bin, embed_wrist, stride
        self.embed_goal, self.pose = embed_goal or embed_bin, pose

    def read_goal(self, I_goal):
        phi = self.embed_bin(I_goal.rgb[None])[0]                          # (D, h, w)
        q = phi if self.embed_goal is self.embed_bin else self.embed_goal(I_goal.rgb[None])[0]
        return GoalMaps(I_goal, phi, q)

    def grasp(self, goal, I_parts, I_kit, rng, priv):
        phi = self.embed_bin(np.stack([I_parts.rgb, I_kit.rgb]))           # (2, D, h, w)
        S = M.grasp_map(phi[0], phi[1], goal.phi_query)                    # (h, w) Eq. 1
        return argmax_px(S, self.s), S, phi[1]                             # phi_kit, for place

    def place(self, goal, phi_kit, I_wrist, wrist_px, rng, priv):
        phi_goal, I_goal = goal.phi_map, goal.view
        phi_wm = self.embed_wrist(I_wrist.rgb[None])[0]                    # (D, h_w, w_w)
        u_w = tuple(int(v) for v in M.px_to_cell(np.asarray(wrist_px), self.s))
        S2 = M.place_map(phi_wm[:, u_w[1], u_w[0]], phi_goal, phi_kit)    # (h, w) Eq. 2
        px2 = argmax_px(S2, self.s)
        if self.pose is None:
            return Place(px2)
        # Note: the pose step (ours). Template: the held object's wrist cells (depth buffer,
        # wrist_object_cells) and always the suction cell. Scale: the suction point's depth
        # in the wrist image, and the goal image's depth where Eq. 2 puts the object (the
        # goal's top face, which the grasped face becomes), through the two pinhole models.
        mask = wrist_object_cells(I_wrist, self.pose.wrist_cam.far, self.s)
        mask[u_w[1], u_w[0]] = True
        if self.pose.template == 'mean':   # phi_w-bar over the object's cells, at each of them
            phi_wm = phi_wm[:, mask].mean(1)[:, None, None].expand_as(phi_wm)
        rho = wrist_to_bin_scale(self.pose, float(I_wrist.depth[wrist_px[1], wrist_px[0]]),
                                 float(I_goal.depth[px2[1], px2[0]]))      # bin px per wrist px
        # = bin cells per wrist cell: both maps have stride s.
        S, theta = M.place_pose_map(phi_wm, mask, u_w, phi_goal, phi_kit, rho, self.pose.n_theta)
        k, x, y = M.argmax_pose(S)                                        # (theta bin, x, y) cells
        px = tuple(int(v) for v in M.cell_to_px(torch.tensor([x, y]), self.s))
        return Place(px, float(theta[k]), S)


def encoder_embedders(net):
    """Frozen Phi_B / Phi_W of a PixelEmbedder as embed functions (fp32, eval mode)."""
    net.eval()

    @torch.no_grad()
    def embed(enc, rgb):
        return M.encode(enc, np.ascontiguousarray(rgb)).contiguous()

    return (lambda rgb: embed(net.phi_B, rgb)), (lambda rgb: embed(net.phi_W, rgb))


def colour_embedder(stride, side):
    """Colour-match baseline: c = the mean RGB (in [0, 1]) of each stride x stride cell, embedded
    so that a dot product ranks by L2 colour distance (D = 5):

        map side    m(c) = [c, -|c|^2 / 2, 1]      (I_parts, I_kit, and I_goal in Eq. 2)
        query side  q(c) = [c, 1, -|c|^2 / 2]      (I_wrist, and I_goal in Eq. 1)
        q(a) . m(b) = a.b - |b|^2 / 2 - |a|^2 / 2 = -|a - b|^2 / 2.

    So Eq. 2 scores -|c_w - c_goal|^2 / 2 + |c_w - c_kit|^2 / 2 and Eq. 1 scores
    max_(i,j) [-|c_parts - c_goal^ij|^2 / 2 + |c_kit^ij - c_goal^ij|^2 / 2]: the learned
    method's equations with colours for embeddings. side: 'map' or 'query'.
    """
    if side not in ('map', 'query'):
        raise ValueError(f"side must be 'map' or 'query', not {side!r}")

    def embed(rgb):
        c = F.avg_pool2d(torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float() / 255, stride)   # (N, 3, h, w)
        half_sq, one = -0.5 * (c * c).sum(1, keepdim=True), torch.ones_like(c[:, :1])
        return torch.cat([c, half_sq, one] if side == 'map' else [c, one, half_sq], 1).contiguous()  # (N, 5, h, w)
    return embed


def colour_policy(stride, pose=None):
    """EmbeddingPolicy on colour_embedder maps: the map side for bins, the query side for
    I_goal in Eq. 1 and for the wrist."""
    m, q = colour_embedder(stride, 'map'), colour_embedder(stride, 'query')
    return EmbeddingPolicy(m, q, stride, embed_goal=q, pose=pose)


class RandomPolicy:
    """A uniformly random visible object pixel of the parts bin, a uniformly random pixel
    over the place bin's inner floor, and a uniformly random yaw."""

    def __init__(self, cell):
        cam = cell.cams['place']
        cx, cy = sim.BIN_CENTRES['place']
        corners = np.array([[cx + sx * sim.BIN_INNER[0] / 2, cy + sy * sim.BIN_INNER[1] / 2, 0.0]
                            for sx in (-1, 1) for sy in (-1, 1)])
        xy, _ = cam.project(corners)
        self.box = np.ceil(xy.min(0)).astype(int), np.floor(xy.max(0)).astype(int)

    def read_goal(self, I_goal):
        return None

    def grasp(self, goal, I_parts, I_kit, rng, priv):
        ys, xs = np.nonzero(I_parts.seg >= 0)
        if len(xs) == 0:
            return (0, 0), None, None
        k = rng.integers(len(xs))
        return (int(xs[k]), int(ys[k])), None, None

    def place(self, goal, kit, I_wrist, wrist_px, rng, priv):
        lo, hi = self.box
        px = (int(rng.integers(lo[0], hi[0] + 1)), int(rng.integers(lo[1], hi[1] + 1)))
        return Place(px, float(rng.uniform(0, 2 * math.pi)))


def oracle_grasp(priv, I_parts):
    """A goal object still in the parts bin, at its most central visible pixel (state)."""
    for oid, g in sorted(priv.goal_of.items(), key=lambda t: t[1]):
        ys, xs = np.nonzero(I_parts.seg == oid)
        if len(xs) and oid in priv.cell.objects_in('grasp'):
            d = (xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2
            return (int(xs[np.argmin(d)]), int(ys[np.argmin(d)])), None, None
    return (0, 0), None, None


def oracle_place_px(priv, yaw):
    """Kit px for the grasp point so that, turned by `yaw`, the held object's centre lands on
    its goal centre (state)."""
    cell, held = priv.cell, priv.cell.turned(priv.held, yaw)
    g = priv.goal[priv.goal_of[held.oid]]
    R = sim.rotation_matrix(held.orn)
    target = np.array([g.pos[0], g.pos[1], 0.0]) + np.r_[(R @ held.local_point)[:2], 0.0]
    xy, _ = cell.cams['place'].project(target)
    return int(round(xy[0])), int(round(xy[1]))


class OraclePolicy:
    """Upper bound from privileged state: oracle_grasp; the yaw that turns the held box's
    footprint onto its goal's (0 when another face is up: the tool cannot change the face);
    oracle_place_px for that yaw."""

    def read_goal(self, I_goal):
        return None

    def grasp(self, goal, I_parts, I_kit, rng, priv):
        return oracle_grasp(priv, I_parts)

    def place(self, goal, kit, I_wrist, wrist_px, rng, priv):
        up, yaw = box_up_yaw(priv.held.orn)
        up_g, yaw_g = box_up_yaw(priv.goal[priv.goal_of[priv.held.oid]].orn)
        turn = yaw_g - yaw if up == up_g else 0.0
        return Place(oracle_place_px(priv, turn), turn)


class YawCheckPolicy:
    """The oracle's grasp and centre position with the yaw of another policy's pose step:
    what the yaw alone gets right. For each yaw bin theta the oracle gives the cell where
    the grasp point must go for the centre to land on the goal centre; the yaw is the
    theta whose pose score S(theta) is largest at its own oracle cell."""

    def __init__(self, inner):
        self.inner = inner

    def read_goal(self, I_goal):
        return self.inner.read_goal(I_goal)

    def grasp(self, goal, I_parts, I_kit, rng, priv):
        kit = self.inner.embed_bin(I_kit.rgb[None])[0]                      # phi_kit, as the inner policy's place reads it
        return oracle_grasp(priv, I_parts)[:2] + (kit,)

    def place(self, goal, kit, I_wrist, wrist_px, rng, priv):
        S = self.inner.place(goal, kit, I_wrist, wrist_px, rng, priv).S           # (n_theta, h, w)
        n, h, w = S.shape
        theta = 2 * math.pi * np.arange(n) / n
        pxs = [oracle_place_px(priv, t) for t in theta]                  # the oracle's px for each yaw bin
        cells = [M.px_to_cell(np.asarray(px), self.inner.s) for px in pxs]
        score = [float(S[k, min(max(y, 0), h - 1), min(max(x, 0), w - 1)]) for k, (x, y) in enumerate(cells)]
        k = int(np.argmax(score))
        return Place(pxs[k], float(theta[k]))


# ----------------------------------------------------------------------------- the method's loop

def kitting_step(cell, policy, priv, goal_read, I_parts, I_kit, rng, light_rng, tol):
    """One grasp and place (Sec. III); goal_read = policy.read_goal(I_goal).
    Returns (record, views for the figure, I_kit after)."""
    grasp_px, S_grasp, kit_read = policy.grasp(goal_read, I_parts, I_kit, rng, priv)
    oid = int(I_parts.seg[grasp_px[1], grasp_px[0]])
    in_parts = oid >= 0 and cell.in_bin(oid, 'grasp')
    g = priv.goal_of.get(oid, -1) if in_parts else -1
    rec = dict(grasp_px=list(grasp_px), picked=oid if in_parts else -1, picked_goal=g, pick_ok=g >= 0,
               place_px=None, place_xy=None, yaw=None, place_err_m=None, place_ok=False,
               face_ok=False, yaw_err_deg=None, pose_ok=False)
    views = dict(kit=I_kit, parts=I_parts, S_grasp=S_grasp, wrist=None, after=I_kit)
    if not in_parts:                        # suction on the floor or a wall: nothing moves
        return rec, views, I_kit
    point = cell.pixel_to_world('grasp', I_parts, grasp_px)          # depth back-projection
    held = cell.grasp(oid, point)
    I_wrist = cell.render_wrist(held, light_rng)
    choice = policy.place(goal_read, kit_read, I_wrist, cell.wrist_px, rng, replace(priv, held=held))
    cam = cell.cams['place']
    place_px = (min(max(choice.px[0], 0), cam.W - 1), min(max(choice.px[1], 0), cam.H - 1))
    xy = cell.pixel_to_world('place', I_kit, place_px)[:2]            # world (x, y), metres
    cell.place(held, (float(xy[0]), float(xy[1])), yaw=choice.yaw)
    cell.remove_escaped()
    I_after = cell.render_bin('place', light_rng)
    rec.update(place_px=list(place_px), place_xy=[float(xy[0]), float(xy[1])], yaw=choice.yaw)
    if g >= 0:
        c = object_pose_check(cell, oid, priv.goal[g], tol)
        rec.update(place_err_m=c['err_m'], place_ok=c['pos_ok'], face_ok=c['face_ok'], pose_ok=c['pose_ok'],
                   yaw_err_deg=None if c['yaw_err'] is None else math.degrees(c['yaw_err']))
    views.update(wrist=I_wrist, after=I_after, place_px=place_px, yaw=choice.yaw)
    return rec, views, I_after


def run_episode(cell, policy, split, tex_ids, a, episode, protocol):
    """One goal scene under one protocol ('single' or 'multi'). Returns (record, fig views)."""
    seed = kit_seed(a.seed, episode, protocol)
    rng = np.random.default_rng(seed)                                  # the layout: every method and split
    light_rng = np.random.default_rng(seed + [LIGHT_WORD])             # lights of every image
    pol_rng = np.random.default_rng(seed + [POLICY_WORD])              # the random baseline's draws
    tex_seed = texture_seed(split, a.seed, episode, protocol)
    goal_tex, distractor_tex = scene_textures(np.random.default_rng(tex_seed), tex_ids, a.K, a.M)
    layout = sample_goal_layout(rng, goal_tex)
    distractors = [replace(sim.random_object_spec(rng, 1), texture=t) for t in distractor_tex]
    # A fresh world per episode and protocol: PyBullet's results depend on the bodies it
    # created and removed before, so this is what makes an episode replayable on its own.
    cell.rebuild(goal_tex + distractor_tex)
    goal, I_goal = build_goal(cell, layout, light_rng)
    # Note: the paper's kitting starts from an empty place bin (n_pre = 0, every K-th single
    # episode); n_pre > 0 goal objects already at their goal poses is our extension (README, Kitting).
    n_pre = episode % a.K if protocol == 'single' else 0
    pre = sorted(int(g) for g in rng.permutation(a.K)[:n_pre])
    goal_of, drop_tries = build_start(cell, rng, goal, pre, distractors)
    priv = Privileged(cell, goal, goal_of)
    in_parts = lambda: [o for o, g in goal_of.items() if g not in pre and o in cell.objects_in('grasp')]
    rec = dict(episode=episode, protocol=protocol, seed=seed, texture_seed=tex_seed, n_pre=n_pre, pre_kitted=pre,
               drop_tries=drop_tries, goal=[dict(dims=list(o.spec.dims), texture=o.spec.texture, pos=list(o.pos),
                                                  orn=list(o.orn)) for o in goal],
               goal_in_parts=len(in_parts()), steps=[])
    I_kit = cell.render_bin('place', light_rng)
    goal_read = policy.read_goal(I_goal)
    fig = None
    for t in range(1 if protocol == 'single' else a.K + 2):
        if not in_parts() or not cell.objects_in('grasp'):
            break
        I_parts = cell.render_bin('grasp', light_rng)
        step, views, I_kit = kitting_step(cell, policy, priv, goal_read, I_parts, I_kit, pol_rng, light_rng, a.tol)
        rec['steps'].append(step)
        if t == 0:
            fig = dict(goal=I_goal, **views)
    oid_of = {g: o for o, g in goal_of.items()}           # a goal object lost in the drop counts as failed
    checks = [object_pose_check(cell, oid_of[g], goal[g], a.tol) if g in oid_of else
              dict(err_m=None, pos_ok=False, face_ok=False, yaw_err=None, pose_ok=False)
              for g in range(a.K) if g not in pre]
    rec['final_err_m'] = [c['err_m'] for c in checks]
    rec['objects_ok'] = int(sum(c['pos_ok'] for c in checks))
    rec['objects_pose_ok'] = int(sum(c['pose_ok'] for c in checks))
    rec['objects'] = len(checks)
    return rec, fig


# ----------------------------------------------------------------------------- metrics

def failure_mode(step):
    """The first test a single step fails, in FAILURES order, or 'success' (pose success)."""
    if not step['pick_ok']:
        return 'wrong object'
    if not step['place_ok']:
        return 'right object, wrong place'
    if not step['face_ok']:
        return 'wrong face'
    return 'success' if step['pose_ok'] else 'wrong yaw'


def summarise(single, multi, tol):
    """Per-condition metrics with 95% Wilson intervals (see README, Kitting)."""
    steps = [r['steps'][0] for r in single if r['steps']]
    n = len(single)
    picks = sum(s['pick_ok'] for s in steps)
    places = sum(s['place_ok'] for s in steps)
    poses = sum(s['pose_ok'] for s in steps)
    landed = [s for s in steps if s['pick_ok'] and s['place_err_m'] is not None]      # right object, in the bin
    errs = [s['place_err_m'] for s in landed]
    yaw_errs = [s['yaw_err_deg'] for s in landed if s['yaw_err_deg'] is not None]
    # Note: objects of one episode are not independent, so the per-object interval is a
    # little optimistic; the whole-kit interval is per episode and exact in that sense.
    obj_n = sum(r['objects'] for r in multi)
    ci = lambda k, m: dict(zip(('p', 'lo', 'hi'), wilson(k, m)), k=int(k), n=int(m))
    modes = [failure_mode(r['steps'][0]) if r['steps'] else 'wrong object' for r in single]
    return dict(
        pick=ci(picks, n), place=ci(places, n), pose=ci(poses, n), place_given_pick=ci(places, picks),
        wrong_face=ci(sum(not s['face_ok'] for s in landed), len(landed)),
        pose_given_face=ci(sum(s['pose_ok'] for s in landed if s['face_ok']),
                           sum(s['face_ok'] and s['place_ok'] for s in landed)),
        place_err_median_cm=float(np.median(errs) * 100) if errs else None,
        yaw_err_median_deg=float(np.median(yaw_errs)) if yaw_errs else None,
        failures={f: modes.count(f) for f in FAILURES},
        multi_object=ci(sum(r['objects_ok'] for r in multi), obj_n),
        multi_object_pose=ci(sum(r['objects_pose_ok'] for r in multi), obj_n),
        multi_kit=ci(sum(r['objects_ok'] == r['objects'] for r in multi), len(multi)),
        multi_kit_pose=ci(sum(r['objects_pose_ok'] == r['objects'] for r in multi), len(multi)),
        multi_steps_mean=float(np.mean([len(r['steps']) for r in multi])) if multi else None,
        multi_distractor_picks=int(sum(s['picked'] >= 0 and s['picked_goal'] < 0 for r in multi for s in r['steps'])),
        tol_m=tol, yaw_tol_deg=math.degrees(YAW_TOL))


def markdown_table(results, a):
    fmt = lambda c: '-' if c['p'] is None else f"{100 * c['p']:.0f} [{100 * c['lo']:.0f}, {100 * c['hi']:.0f}]"
    num = lambda v, f: '-' if v is None else f.format(v)
    lines = [f'Kitting, K = {a.K} goal objects, M = {a.M} distractors, {a.episodes} episodes per protocol; '
             f'% with 95% Wilson intervals. Place (position): object centre within {100 * a.tol:.0f} cm of its '
             f'goal centre; place (pose): and the same face up, and yaw within {math.degrees(YAW_TOL):.0f} deg '
             f'modulo the footprint\'s symmetry. Wrong face: share of the right objects placed in the bin '
             f'that lie on another face than in the goal (neither Eq. 2 nor the yaw step chooses the face).',
             '',
             '| condition | pick | place (position) | place (pose) | wrong face | pose \\| position, face | '
             'median err (cm) | median yaw err (deg) | multi-step per object (position) | (pose) | '
             'whole kit (position) | whole kit (pose) | steps |',
             '|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    for name, r in results.items():
        s = r['summary']
        lines.append(f"| {name} | {fmt(s['pick'])} | {fmt(s['place'])} | {fmt(s['pose'])} | {fmt(s['wrong_face'])} | "
                     f"{fmt(s['pose_given_face'])} | {num(s['place_err_median_cm'], '{:.1f}')} | "
                     f"{num(s['yaw_err_median_deg'], '{:.0f}')} | {fmt(s['multi_object'])} | "
                     f"{fmt(s['multi_object_pose'])} | {fmt(s['multi_kit'])} | {fmt(s['multi_kit_pose'])} | "
                     f"{s['multi_steps_mean']:.1f} |")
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


def turned_wrist(rgb, yaw):
    """Fig. 2 wrist panel turned by the tool's yaw: counter-clockwise on screen for yaw > 0, as
    the object then looks from above (both cameras: image x along world +x, y along -y)."""
    from PIL import Image
    return np.asarray(Image.fromarray(rgb).rotate(math.degrees(yaw), resample=Image.BILINEAR,
                                                  fillcolor=(255, 255, 255)))    # the sky is white


def write_figure(path, rows, stride, title):
    """The paper's Fig. 2: place bin before, goal, grasp bin with Eq. 1, wrist cam turned by the
    chosen yaw, place bin after (the place px, and an arrow along the yaw from the x axis)."""
    plt = pyplot()
    heads = ('place bin before', 'goal', 'grasp bin: top 10% Eq. 1, argmax', 'wrist cam, turned by the yaw',
             'place bin after')
    fig, axes = plt.subplots(len(rows), 5, figsize=(13, 2.3 * len(rows) + 0.4), squeeze=False,
                             gridspec_kw=dict(width_ratios=[4, 4, 4, 3, 4]))
    for r, (rec, v) in enumerate(rows):
        step = rec['steps'][0]
        yaw = step['yaw'] or 0.0
        wrist = turned_wrist(v['wrist'].rgb, yaw) if v['wrist'] is not None else np.full((8, 8, 3), 235, np.uint8)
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
        else:
            axes[r, 3].set_xlabel(f'yaw {math.degrees(yaw):+.0f} deg', fontsize=7)
        if step['place_px'] is not None:
            x, y = step['place_px']
            L = v['after'].rgb.shape[1] / 10                  # arrow length, image px
            axes[r, 4].annotate('', xy=(x + L * math.cos(yaw), y - L * math.sin(yaw)), xytext=(x, y),
                                arrowprops=dict(arrowstyle='->', color='yellow', lw=1.5))
            axes[r, 4].plot(x, y, 'x', color='yellow', ms=7, mew=2)
        err = '-' if step['place_err_m'] is None else f"{100 * step['place_err_m']:.1f} cm"
        yerr = '' if step['yaw_err_deg'] is None else f", {step['yaw_err_deg']:.0f} deg"
        axes[r, 0].set_ylabel(f"ep {rec['episode']}, {rec['n_pre']} in kit\npick {'ok' if step['pick_ok'] else 'x'}, "
                              f"pose {'ok' if step['pose_ok'] else 'x'}\n({err}{yerr}"
                              f"{'' if step['face_ok'] or step['place_err_m'] is None else ', face'})", fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


def write_failures(path, results):
    """kitting_failures.png: per condition, the single steps by their first failed test
    (failure_mode), as one stacked horizontal bar of shares."""
    plt = pyplot()
    names = list(results)
    colours = ('#b2182b', '#ef8a62', '#fddbc7', '#67a9cf', '#1a9850')
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(names) + 1.4))
    left = np.zeros(len(names))
    for f, col in zip(FAILURES, colours):
        share = np.array([results[n]['summary']['failures'][f] / max(1, sum(results[n]['summary']['failures'].values()))
                          for n in names])
        ax.barh(range(len(names)), 100 * share, left=100 * left, color=col, label=f)
        left += share
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel('% of single-step episodes')
    ax.legend(fontsize=7, ncol=3, loc='lower center', bbox_to_anchor=(0.5, 1.0), frameon=False)
    fig.tight_layout()
    save_figure(fig, path)


# ----------------------------------------------------------------------------- CLI

def build_parser():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--run', nargs='*', default=[], metavar='RUN',
                    help='train.py run folder(s) (RUN/ckpt.pt) or checkpoint file(s) to evaluate as '
                         '"learned"; the first also fixes the image sizes and the untrained '
                         'architecture (default: none, only the baselines)')
    ap.add_argument('--out', required=True, help='output folder for kitting.json, kitting.md, fig2_*.png (required)')
    ap.add_argument('--episodes', type=int, default=EPISODES,
                    help=f'goal scenes per condition; each is run once per protocol (default: {EPISODES}, '
                         f'the quick preset\'s)')
    ap.add_argument('--first-episode', type=int, default=0,
                    help='index of the first episode; with --episodes 1 it replays one episode (default: 0)')
    ap.add_argument('--seed', type=int, default=0, help='scene seed (default: 0)')
    ap.add_argument('--K', type=int, default=3, help='goal objects per scene (default: 3)')
    ap.add_argument('--M', type=int, default=3, help='distractors in the parts bin (default: 3; K + M = 6 '
                    'objects as in the training drops)')
    ap.add_argument('--tol', type=float, default=PLACE_TOL,
                    help=f'place tolerance in metres, object centre to goal centre (default: {PLACE_TOL})')
    ap.add_argument('--methods', nargs='+', choices=METHODS, default=None,
                    help='methods to run (see METHODS); learned_eq2, learned_yaw and yawcheck need --run; '
                         'oracle is an upper bound from privileged state (default: '
                         + ' '.join(DEFAULT_METHODS) + ', the learned ones only with --run)')
    ap.add_argument('--splits', nargs='+', choices=KIT_SPLITS, default=['val_seen', 'val_unseen'],
                    help='texture pools of the scenes; every split has the same layouts (default: val_seen val_unseen)')
    ap.add_argument('--state-splits', nargs='+', choices=KIT_SPLITS, default=['val_seen'],
                    help='splits on which random and oracle run: they do not look at the textures, and the '
                         'layouts are the same on every split (default: val_seen)')
    ap.add_argument('--n-theta', type=int, default=N_THETA,
                    help=f'yaw bins of the pose step over 360 deg (default: {N_THETA})')
    ap.add_argument('--template', choices=('mean', 'cells'), default=TEMPLATE,
                    help='pose step template: the mean wrist embedding over the object\'s cells at each of '
                         f'them, or each cell\'s own (default: {TEMPLATE})')
    ap.add_argument('--textures', type=int, default=50,
                    help='training pool size, used only for --splits train (default: 50)')
    ap.add_argument('--image-size', type=int, default=None,
                    help='bin image long edge in px without --run (default: the checkpoint\'s, else the quick '
                         f'preset\'s {presets.PRESETS["quick"]["collect"]["image_size"]})')
    ap.add_argument('--wrist-size', type=int, default=None,
                    help='wrist image px without --run (default: the checkpoint\'s, else the quick preset\'s '
                         f'{presets.PRESETS["quick"]["collect"]["wrist_size"]})')
    ap.add_argument('--texture-size', type=int, default=None,
                    help='texture px (default: the run\'s dataset config, else the quick preset\'s '
                         f'{presets.PRESETS["quick"]["collect"]["texture_size"]})')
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


def make_policy(method, cell, nets, untrained, s, n_theta, template):
    """{condition name prefix: policy} for one method (one entry per --run for learned ones)."""
    pose = PoseStep(cell.cams['place'], cell.wrist_cam, n_theta, template)
    if method == 'random':
        return {'random': RandomPolicy(cell)}
    if method == 'oracle':
        return {'oracle': OraclePolicy()}
    if method.startswith('colour'):
        return {method: colour_policy(s, pose if method.endswith('_yaw') else None)}
    if method.startswith('untrained'):
        return {method: EmbeddingPolicy(*encoder_embedders(untrained), s,
                                        pose=pose if method.endswith('_yaw') else None)}
    out = {}
    for name, (net, _) in nets.items():                     # learned_eq2, learned_yaw, yawcheck
        inner = EmbeddingPolicy(*encoder_embedders(net), net.cfg.out_stride,
                                pose=None if method == 'learned_eq2' else pose)
        out[method + name] = YawCheckPolicy(inner) if method == 'yawcheck' else inner
    return out


def load_runs(a):
    """The learned nets of --run, {condition suffix: (net, checkpoint)}, and the model config every
    method's maps follow (the first run's; without --run the quick architecture). Sets a.image_size,
    a.wrist_size and a.texture_size: the first checkpoint's, else the flags, else the quick preset's."""
    nets = {}
    for run in a.run:
        net, ckpt = M.load_checkpoint(checkpoint_path(run))
        nets['' if len(a.run) == 1 else '-' + os.path.basename(os.path.normpath(run))] = (net, ckpt)
    if nets:
        net, ckpt = next(iter(nets.values()))
        given = {'--image-size': (a.image_size, net.cfg.image_size[0]), '--wrist-size': (a.wrist_size, net.cfg.wrist_size[0])}
        bad = [f'{flag} {g} but the checkpoint is built for {c}' for flag, (g, c) in given.items() if g and g != c]
        if bad:   # e.g. quick sizes with a paper-preset checkpoint
            raise SystemExit(f'kitting_demo.py: {checkpoint_path(a.run[0])} ({ckpt["config"]["preset"]} '
                             f'preset) does not fit: ' + '; '.join(bad) + '. Leave the sizes out to use the '
                             f'checkpoint\'s.')
        a.image_size, a.wrist_size = net.cfg.image_size[0], net.cfg.wrist_size[0]
        a.texture_size = a.texture_size or run_texture_size(ckpt)
    quick = presets.PRESETS['quick']['collect']
    a.image_size, a.wrist_size = a.image_size or quick['image_size'], a.wrist_size or quick['wrist_size']
    a.texture_size = a.texture_size or quick['texture_size']
    bin_wh, wrist_wh = sim.bin_image_shape(a.image_size), (a.wrist_size, a.wrist_size)
    for name, (net, ckpt) in nets.items():
        try:
            M.check_fits(net.cfg, bin_wh, wrist_wh)
        except ValueError as e:   # runs of different presets in one call
            raise SystemExit(f'kitting_demo.py: --run {name} ({ckpt["config"]["preset"]} preset) does not fit the '
                             f'first run\'s sizes: {e}')
    mcfg = next(iter(nets.values()))[0].cfg if nets else M.model_config('quick', image_size=bin_wh, wrist_size=wrist_wh)
    return nets, mcfg


def build_cell(a, splits):
    """One Cell that holds the textures of every split in `splits`; each split draws from its own
    range of texture indices. -> (cell, {split: texture ids}, the texture pool)."""
    pool, tex_ids = [], {}
    for sp in splits:
        refs = textures.pool_from_args(a, sp, a.textures)
        tex_ids[sp] = list(range(len(pool), len(pool) + len(refs)))
        pool += refs
    images = [textures.load_texture(r, a.texture_size, a.texture_dir) for r in pool]
    return sim.Cell(images, a.image_size, a.wrist_size), tex_ids, pool


def run_condition(cell, policy, split, tex_ids, a, bar):
    """Every episode of one condition (a policy on a split's textures), each under both protocols.
    -> (the condition's result: summary, every episode's record, times; Fig. 2 rows)."""
    single, multi, rows, t0, cpu0 = [], [], [], time.time(), time.process_time()
    for e in range(a.first_episode, a.first_episode + a.episodes):
        rec, fig = run_episode(cell, policy, split, tex_ids, a, e, 'single')
        single.append(rec)
        if fig is not None and len(rows) < a.fig_rows:
            rows.append((rec, fig))
        multi.append(run_episode(cell, policy, split, tex_ids, a, e, 'multi')[0])
        bar.update(1)
    return dict(summary=summarise(single, multi, a.tol), single=single, multi=multi,
                seconds=round(time.time() - t0, 1), cpu_seconds=round(time.process_time() - cpu0, 1)), rows


def main(argv=None):
    a = build_parser().parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.methods is None:
        a.methods = [m for m in DEFAULT_METHODS if a.run or m not in LEARNED]
    if any(m in LEARNED for m in a.methods) and not a.run:
        raise SystemExit('kitting_demo.py: --methods ' + ' / '.join(LEARNED) + ' need --run RUN')
    if a.episodes < 1 or a.K < 1 or a.M < 0 or a.n_theta < 1:
        raise SystemExit('kitting_demo.py: need --episodes >= 1, --K >= 1, --M >= 0, --n-theta >= 1')
    nets, mcfg = load_runs(a)
    s = mcfg.out_stride
    splits_of = lambda m: a.state_splits if m in ('random', 'oracle') else a.splits
    cell, tex_ids, pool = build_cell(a, sorted({sp for m in a.methods for sp in splits_of(m)}, key=KIT_SPLITS.index))
    torch.manual_seed(a.seed)
    untrained = M.PixelEmbedder(mcfg)          # the same architecture as the first run, at init
    conds = [(f'{name}_{sp}', sp, policy) for m in a.methods
             for name, policy in make_policy(m, cell, nets, untrained, s, a.n_theta, a.template).items() for sp in splits_of(m)]

    os.makedirs(a.out, exist_ok=True)
    config = dict(vars(a), conditions=[c[0] for c in conds], texture_pool=[list(r) for r in pool],
                  model_config=asdict(mcfg), runs={n or 'learned': checkpoint_path(r) for n, r in zip(nets, a.run)},
                  yaw_tol_deg=math.degrees(YAW_TOL), square_tol=SQUARE_TOL, wrist_cover=WRIST_COVER)
    write_json(os.path.join(a.out, 'config.json'), config)
    bar = Progress(len(conds) * a.episodes, desc='kitting', unit='episode',
                   stream=open(os.devnull, 'w') if a.quiet else None)
    results, t0 = {}, time.time()
    for name, sp, policy in conds:
        bar.info = f'cond={name}'
        results[name], rows = run_condition(cell, policy, sp, tex_ids[sp], a, bar)
        if rows:
            write_figure(os.path.join(a.out, f'fig2_{name}.png'), rows, s,
                         f'{name}: one step of Sec. III (K = {a.K}, M = {a.M}, tolerance {100 * a.tol:.0f} cm, '
                         f'{math.degrees(YAW_TOL):.0f} deg)')
    bar.close()
    cell.close()
    write_failures(os.path.join(a.out, 'kitting_failures.png'), results)
    table = markdown_table(results, a)
    atomic_write_bytes(os.path.join(a.out, 'kitting.md'), table.encode())
    # kitting.json last: its presence marks a finished evaluation (reproduce.py checks it).
    write_json(os.path.join(a.out, 'kitting.json'), dict(config=config, results=results,
                                                          seconds=round(time.time() - t0, 1)))
    print(table)
    print(f'wrote {a.out}/kitting.json, kitting.md, fig2_*.png, kitting_failures.png in {time.time() - t0:.0f} s')
    return results


if __name__ == '__main__':
    run_main(main)
