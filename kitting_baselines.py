"""Baselines of the kitting evaluation (kitting.Policy): random, colour match, oracle, yawcheck.

random    a random visible box pixel of the parts bin, a random pixel over the place bin's
          floor, a random yaw;
colour    Table 1's colour match (offline_eval.colour_match_px) through the method's own
          equations: mean colours for embeddings, in the form that makes every dot product of
          Eq. 1, Eq. 2 and the pose step rank by L2 colour distance;
oracle    a check that every goal is reachable, from simulator state: the top face of a goal box,
          the exact yaw, the centre on the goal centre; it stops when no goal box is left in the
          parts bin (the only policy whose stop reads the simulator);
yawcheck  the oracle's grasp and centre position with another policy's yaw (its pose step's, or
          its readings'): what the yaw alone gets right.

Choices the paper leaves open are marked `# Note:` here and listed in the README (the paper and ours).
"""
import math
import os

import numpy as np
import torch

import kitting as KT
import model
import offline_eval as OE
import sim
from table1 import val_train_choice
from util import read_json

# Note: the colour match where the run has no Val Train choice (no offline_eval.json with floors): the
# grey-world chromaticity match with 1 x 1 px patches, Table 1's strongest floor for the quick preset,
# chosen on Val Train (docs/results.md); kitting.json records which floor was used and where it came from.
COLOUR_PATCH = 'greyworld_chroma:1x1'
# The floors of offline_eval.json that the colour match can be (a mean colour in some colour space).
COLOUR_FLOORS = ('colour',) + OE.NORMALISED


class RandomPolicy:
    """A uniformly random visible box pixel of the parts bin, a uniformly random pixel over the place
    bin's inner floor, and a uniformly random yaw."""

    def __init__(self, cell):
        cx, cy = sim.BIN_CENTRES['place']
        corners = np.array([[cx + sx * sim.BIN_INNER[0] / 2, cy + sy * sim.BIN_INNER[1] / 2, 0.0]
                            for sx in (-1, 1) for sy in (-1, 1)])
        xy, _ = cell.cams['place'].project(corners)
        self.box = np.ceil(xy.min(0)).astype(int), np.floor(xy.max(0)).astype(int)

    def read_goal(self, I_goal):
        return None

    def grasp_at(self, goal, px, I_parts, I_kit):
        return KT.Grasp(px)

    def grasp(self, goal, I_parts, I_kit, rng, priv):
        ys, xs = np.nonzero(I_parts.seg >= 0)
        if len(xs) == 0:
            return KT.Grasp((0, 0))
        k = rng.integers(len(xs))
        return KT.Grasp((int(xs[k]), int(ys[k])))

    def place(self, goal, grasp, I_wrist, wrist_px, rng, priv):
        lo, hi = self.box
        px = (int(rng.integers(lo[0], hi[0] + 1)), int(rng.integers(lo[1], hi[1] + 1)))
        return KT.Place(px, float(rng.uniform(0, 2 * math.pi)))


# ----------------------------------------------------------------------------- colour match

def colour_floor(name):
    """'[SPACE:]PWxPB' -> (space, wrist patch px, bin patch px); SPACE 'rgb' (when left out) or one of
    offline_eval.NORMALISED (the illumination-normalised colour matches of Table 1)."""
    space, _, pair = name.rpartition(':')
    pw, pb = (int(v) for v in pair.split('x'))
    return space or 'rgb', pw, pb


def val_train_floor(ckpt_path):
    """The colour match chosen on Val Train for the run of `ckpt_path`, '<space>:<pw>x<pb>': each colour floor
    of RUN/offline_eval.json (COLOUR_FLOORS) at its Val Train patch pair (table1.val_train_choice), then the
    floor of the best Val Train accuracy, as table1.strongest_floor chooses. None without them."""
    path = os.path.join(os.path.dirname(os.path.abspath(ckpt_path)), 'offline_eval.json')
    try:
        f = read_json(path)['splits']['val_train']['floors']
        acc = {k: {c: v['mean'] for c, v in f[k].items()} for k in COLOUR_FLOORS if f.get(k)}
        patch = {k: val_train_choice([a]) for k, a in acc.items()}
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not patch:
        return None
    floor = max(patch, key=lambda k: (acc[k][patch[k]], k))
    return f"{'rgb' if floor == 'colour' else floor}:{patch[floor]}"


def colour_embedders(stride, floor):
    """Table 1's colour match as embedders (embed_bin, embed_goal, embed_wrist) for EmbeddingPolicy.

    c = the mean colour of the pb x pb box at each cell's centre px of a bin image
    (offline_eval.cell_box_mean), or of the pw x pw box at the exact suction px of I_wrist
    (offline_eval.box_mean; each other wrist cell: its centre px), in [0, 1] RGB or normalised by its
    image as Table 1's floors are (offline_eval.normalise_colour; floor = '[SPACE:]PWxPB'); embedded
    (D = dim c + 2) as

        map side    m(c) = [c, -|c|^2 / 2, 1]      (I_parts, I_kit, and I_goal in Eq. 2)
        query side  q(c) = [c, 1, -|c|^2 / 2]      (I_wrist, and I_goal in Eq. 1)
        q(a) . m(b) = a.b - |b|^2 / 2 - |a|^2 / 2 = -|a - b|^2 / 2.

    So argmax_cell(phi_w, m(I)) is offline_eval.colour_match_px's cell, Eq. 2 scores
    -|c_w - c_goal|^2 / 2 + |c_w - c_kit|^2 / 2 and Eq. 1 max_(i,j) [-|c_parts - c_goal^ij|^2 / 2
    + |c_kit^ij - c_goal^ij|^2 / 2]: the learned method's equations with colours for embeddings.
    """
    space, pw, pb = colour_floor(floor)

    def norm(c, rgb):                        # (N, n, 3) in [0, 1] -> (N, n, C) in the floor's colour space
        mean = torch.as_tensor(rgb).float().mean((1, 2))[:, None].div(255)           # (N, 1, 3) grey-world
        return c if space == 'rgb' else OE.normalise_colour(c, space, mean)

    def cells(rgb, p):                       # (N, H, W, 3) uint8 -> (N, C, H/s, W/s) cell colours
        N, H, W, _ = rgb.shape
        c = norm(OE.cell_box_mean(rgb, p, stride), rgb)
        return c.transpose(1, 2).reshape(N, c.shape[-1], H // stride, W // stride)

    def embed(c, side):                      # (N, C, h, w) -> (N, C + 2, h, w)
        half_sq, one = -0.5 * (c * c).sum(1, keepdim=True), torch.ones_like(c[:, :1])
        return torch.cat([c, half_sq, one] if side == 'map' else [c, one, half_sq], 1).contiguous()

    def embed_wrist(rgb, wrist_px):
        c = cells(rgb[None], pw)                                                     # (1, C, h_w, w_w)
        x, y = (int(v) for v in model.px_to_cell(np.asarray(wrist_px), stride))
        # suction px
        c[0, :, y, x] = norm(OE.box_mean(rgb[None], pw, np.asarray(wrist_px)[None]), rgb[None])[0, 0]
        phi_wm = embed(c, 'query')                                                   # (1, C + 2, h_w, w_w)
        return phi_wm[0], model.phi_w_at(phi_wm, np.asarray(wrist_px)[None], stride)[0]

    return ((lambda rgb: embed(cells(rgb, pb), 'map')), (lambda rgb: embed(cells(rgb, pb), 'query')),
            embed_wrist)


def colour_policy(stride, floor, pose=None, reading=None):
    """EmbeddingPolicy on colour_embedders: the map side for the bins, the query side for I_goal in
    Eq. 1 and for the wrist."""
    embed_bin, embed_goal, embed_wrist = colour_embedders(stride, floor)
    return KT.EmbeddingPolicy(embed_bin, embed_wrist, stride, embed_goal=embed_goal, pose=pose,
                              reading=reading)


# ----------------------------------------------------------------------------- oracle

TOP_FACE_TOL = 0.002            # metres: a px is on the top face within this of its plane ...
TOP_FACE_INSET = 0.004          # ... and this far inside its edges (an edge px may resolve to a side face)


def top_face_px(cell, I_parts, oid):
    """The I_parts px (x, y) on box oid's top face (its up face, sim.box_up) nearest that face's
    centre, from the depth back-projection; None when no px of that face is visible."""
    ys, xs = np.nonzero(I_parts.seg == oid)
    if len(xs) == 0:
        return None
    pts = cell.cams['grasp'].back_project(np.stack([xs, ys], 1), I_parts.depth[ys, xs])     # (n, 3) world
    pos, orn = cell.pose(oid)
    R = sim.rotation_matrix(orn)
    up, sign = sim.box_up(orn)
    half = np.array(cell.specs[oid].dims) / 2
    local = (pts - pos) @ R                                                # (n, 3) box frame
    others = [a for a in range(3) if a != up]
    on = (np.abs(sign * local[:, up] - half[up]) < TOP_FACE_TOL) \
        & (np.abs(local[:, others]) <= half[others] - TOP_FACE_INSET).all(1)
    if not on.any():
        return None
    (cx, cy), _ = cell.cams['grasp'].project(pos + sign * half[up] * R[:, up])
    k = np.flatnonzero(on)[np.argmin((xs[on] - cx) ** 2 + (ys[on] - cy) ** 2)]
    return int(xs[k]), int(ys[k])


def oracle_grasp(priv, I_parts):
    """The top face of the goal box in the parts bin whose top is highest (so no box lies on it),
    nearest its centre; (0, 0) when no goal box shows its top face; None (the oracle's stop) when no goal
    box is left in the parts bin."""
    cell, best = priv.cell, None
    left = [oid for oid in sorted(priv.goal_of) if oid in cell.objects and cell.in_bin(oid, 'grasp')]
    if not left:
        return None
    for oid in left:
        px = top_face_px(cell, I_parts, oid)
        pos, orn = cell.pose(oid)
        up = sim.box_up(orn)[0]
        top = pos[2] + abs(sim.rotation_matrix(orn)[2, up]) * cell.specs[oid].dims[up] / 2
        if px is not None and (best is None or top > best[0]):
            best = (top, px)
    return KT.Grasp((0, 0) if best is None else best[1])


def oracle_place_px(priv, yaw):
    """I_goal px over which the grasp point must go so that, turned by `yaw`, the held box's centre
    lands on its goal centre: the grasp point's place at the goal pose, projected (state)."""
    held = priv.cell.turned(priv.held, yaw)
    g = priv.goal[priv.goal_of[held.oid]]
    xy, _ = priv.cell.cams['place'].project(np.asarray(g.pos)
                                            + sim.rotation_matrix(held.orn) @ held.local_point)
    return int(round(xy[0])), int(round(xy[1]))


def oracle_turn(priv):
    """The yaw that turns the held box's footprint onto its goal's (0 on another face: the tool
    cannot change the face)."""
    dims = priv.cell.specs[priv.held.oid].dims
    up, yaw = sim.box_up_yaw(priv.held.orn, dims)
    up_g, yaw_g = sim.box_up_yaw(priv.goal[priv.goal_of[priv.held.oid]].orn, dims)
    return yaw_g - yaw if sim.same_face(dims, up, up_g) else 0.0


class OraclePolicy:
    """Upper bound from privileged state: oracle_grasp (and its stop), oracle_turn, oracle_place_px for
    that turn."""

    def read_goal(self, I_goal):
        return None

    def grasp_at(self, goal, px, I_parts, I_kit):
        return KT.Grasp(px)

    def grasp(self, goal, I_parts, I_kit, rng, priv):
        return oracle_grasp(priv, I_parts)

    def place(self, goal, grasp, I_wrist, wrist_px, rng, priv):
        turn = oracle_turn(priv)
        return KT.Place(oracle_place_px(priv, turn), turn)


class YawCheckPolicy:
    """The oracle's grasp and centre position with the yaw of another policy: of its pose step, the theta
    whose pose score S(theta) is largest at its own oracle cell (for each yaw bin the oracle gives the px
    where the grasp point must go for the centre to land on the goal centre); of any other place rule,
    the yaw it chose; it stops where the oracle does. `inner`: any kitting.Policy; its grasp_at carries the
    oracle's grasp, its Place the stride of its scores."""

    def __init__(self, inner):
        self.inner = inner

    def read_goal(self, I_goal):
        return self.inner.read_goal(I_goal)

    def grasp(self, goal, I_parts, I_kit, rng, priv):
        g = oracle_grasp(priv, I_parts)                                     # None: the oracle's stop
        return None if g is None else self.inner.grasp_at(goal, g.px, I_parts, I_kit)

    def place(self, goal, grasp, I_wrist, wrist_px, rng, priv):
        choice = self.inner.place(goal, grasp, I_wrist, wrist_px, rng, priv)
        if choice.S is None or choice.S.dim() != 3:                        # not the pose step: its own yaw
            return KT.Place(oracle_place_px(priv, choice.yaw), choice.yaw)
        S = choice.S                                                        # (n_theta, h, w)
        n, h, w = S.shape
        theta = 2 * math.pi * np.arange(n) / n
        pxs = [oracle_place_px(priv, t) for t in theta]                   # the oracle's px for each yaw bin
        cells = [model.px_to_cell(np.asarray(px), choice.stride) for px in pxs]
        score = [float(S[k, min(max(y, 0), h - 1), min(max(x, 0), w - 1)]) for k, (x, y) in enumerate(cells)]
        k = int(np.argmax(score))
        return KT.Place(pxs[k], float(theta[k]))
