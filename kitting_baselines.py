"""Baselines of the kitting evaluation (kitting.Policy): random; colour, Table 1's colour match through the
method's own equations; oracle, from simulator state (a check that every goal is reachable).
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
    """A random visible box px of the parts bin, a random px over the place bin's floor, a random yaw."""

    def __init__(self, cell):
        cx, cy = sim.BIN_CENTRES['place']
        corners = np.array([[cx + sx * sim.BIN_INNER[0] / 2, cy + sy * sim.BIN_INNER[1] / 2, 0.0]
                            for sx in (-1, 1) for sy in (-1, 1)])
        xy, _ = cell.cams['place'].project(corners)
        self.box = np.ceil(xy.min(0)).astype(int), np.floor(xy.max(0)).astype(int)

    def read_goal(self, I_goal):
        return None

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
    """'[SPACE:]PWxPB' -> (space, wrist patch px, bin patch px); SPACE 'rgb' or of offline_eval.NORMALISED."""
    space, _, pair = name.rpartition(':')
    pw, pb = (int(v) for v in pair.split('x'))
    return space or 'rgb', pw, pb


def val_train_floor(ckpt_path):
    """The colour match chosen on Val Train for the run of `ckpt_path`, '<space>:<pw>x<pb>': of the colour
    floors of RUN/offline_eval.json, each at its Val Train patch pair, the best (as Table 1); or None."""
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
    """Table 1's colour match as (embed_bin, embed_goal, embed_wrist) for EmbeddingPolicy: c the mean colour
    of the pb x pb box at each cell's centre px (of the pw x pw box at the suction px of I_wrist), in the
    floor's colour space, embedded as m(c) = [c, -|c|^2 / 2, 1] (map side) and q(c) = [c, 1, -|c|^2 / 2]
    (query side: I_wrist, I_goal in Eq. 1), so q(a) . m(b) = -|a - b|^2 / 2: Eq. 1, Eq. 2 and the pose
    step rank by colour distance, and Eq. 2's argmax is offline_eval.colour_match_px's cell."""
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
        c[0, :, y, x] = norm(OE.box_mean(rgb[None], pw, np.asarray(wrist_px)[None]), rgb[None])[0, 0]
        phi_wm = embed(c, 'query')                                                   # (1, C + 2, h_w, w_w)
        return phi_wm[0], model.phi_w_at(phi_wm, np.asarray(wrist_px)[None], stride)[0]

    return ((lambda rgb: embed(cells(rgb, pb), 'map')), (lambda rgb: embed(cells(rgb, pb), 'query')),
            embed_wrist)


def colour_policy(stride, floor, pose=None, reading=None):
    """EmbeddingPolicy on colour_embedders."""
    embed_bin, embed_goal, embed_wrist = colour_embedders(stride, floor)
    return KT.EmbeddingPolicy(embed_bin, embed_wrist, stride, embed_goal=embed_goal, pose=pose,
                              reading=reading)


# ----------------------------------------------------------------------------- oracle

TOP_FACE_TOL = 0.002            # metres: a px is on the top face within this of its plane ...
TOP_FACE_INSET = 0.004          # ... and this far inside its edges (an edge px may resolve to a side face)


def top_face_px(cell, I_parts, oid):
    """The I_parts px (x, y) on box oid's top face nearest its centre (depth back-projection), or None."""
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
    """The top face of the highest goal box in the parts bin ((0, 0) when none shows it); None (the
    oracle's stop) when no goal box is left there."""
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
    """The I_goal px the grasp point goes over so that, turned by `yaw`, the box lands on its goal centre."""
    held = priv.cell.turned(priv.held, yaw)
    g = priv.goal[priv.goal_of[held.oid]]
    xy, _ = priv.cell.cams['place'].project(np.asarray(g.pos)
                                            + sim.rotation_matrix(held.orn) @ held.local_point)
    return int(round(xy[0])), int(round(xy[1]))


def oracle_turn(priv):
    """The yaw that turns the held box's footprint onto its goal's (0 on another face)."""
    dims = priv.cell.specs[priv.held.oid].dims
    up, yaw = sim.box_up_yaw(priv.held.orn, dims)
    up_g, yaw_g = sim.box_up_yaw(priv.goal[priv.goal_of[priv.held.oid]].orn, dims)
    return yaw_g - yaw if sim.same_face(dims, up, up_g) else 0.0


class OraclePolicy:
    """Upper bound from privileged state: oracle_grasp (and its stop), oracle_turn, oracle_place_px."""

    def read_goal(self, I_goal):
        return None

    def grasp(self, goal, I_parts, I_kit, rng, priv):
        return oracle_grasp(priv, I_parts)

    def place(self, goal, grasp, I_wrist, wrist_px, rng, priv):
        turn = oracle_turn(priv)
        return KT.Place(oracle_place_px(priv, turn), turn)
