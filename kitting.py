"""Goal-conditioned pick and place with frozen pixel embeddings (Devin et al., Sec. III).

One step: phi = Phi_B of I_parts, I_kit, I_goal (frozen); grasp at the argmax of Eq. 1 (grasp_map);
phi_w = Phi_W(I_wrist) at the suction px; place at the argmax of Eq. 2 (place_map), the box keeping its
yaw. Iterated, it kits several boxes until the policy says the kit is done (its grasp is None) or the
step limit. Ours, after them: the pose step (place_pose_map), the depth readings (Reading, with
kitting_geometry), the place through I_goal's depth (place_point). docs/kitting.md has the details.
"""
import math
from dataclasses import dataclass, field, replace
from typing import Optional, Protocol

import numpy as np
import torch
import torch.nn.functional as F

import kitting_geometry as KG
import model as M
import sim
from kitting_scenes import POLICY_WORD, SceneId, kit_scores, light_rng, restore, step_scores


# ----------------------------------------------------------------------------- Eq. 1, Eq. 2 (the paper)

def grasp_map(phi_parts, phi_kit, phi_goal, chunk=256):
    """Eq. 1: S[y, x] = max_(i,j) (phi_parts^{x,y} - phi_kit^{i,j}) . phi_goal^{i,j}.

    phi_parts (D, h, w); phi_kit, phi_goal (D, h', w') -> S (h, w). One matmul per chunk of rows:
    S = max_c [P^T G - b][xy, c] with b_c = kit_c . goal_c."""
    D, h, w = phi_parts.shape
    P = phi_parts.reshape(D, h * w).t()                            # (hw, D)
    G = phi_goal.reshape(D, -1)                                    # (D, h'w')
    b = (phi_kit.reshape(D, -1) * G).sum(0)                        # (h'w',)
    S = torch.cat([torch.addmm(-b, P[i:i + chunk], G).amax(1) for i in range(0, h * w, chunk)])  # (hw,)
    return S.view(h, w)


def place_map(phi_w, phi_goal, phi_kit):
    """Eq. 2: S[y, x] = phi_w . (phi_goal^{x,y} - phi_kit^{x,y}). phi_w (D,); maps (D, h, w) -> (h, w)."""
    return torch.einsum('d,dhw->hw', phi_w, phi_goal - phi_kit)


def argmax_px(S, stride):
    """Image px (x, y) at the centre of the argmax cell of a score map S (h, w)."""
    return tuple(int(v) for v in M.cell_to_px(M.flat_to_cell(torch.argmax(S), S.shape[1]), stride))


def encoder_embedders(net):
    """The frozen Phi_B / Phi_W of a PixelEmbedder as (embed_bin, embed_wrist) for EmbeddingPolicy."""
    net.eval()
    s = net.cfg.out_stride

    @torch.no_grad()
    def embed_bin(rgb):
        return M.encode(net.phi_B, np.ascontiguousarray(rgb)).contiguous()        # (N, D, h, w)

    @torch.no_grad()
    def embed_wrist(rgb, wrist_px):
        phi_wm = M.encode(net.phi_W, np.ascontiguousarray(rgb[None]))[0].contiguous()   # (D, h_w, w_w)
        return phi_wm, M.phi_w_at(phi_wm[None], np.asarray(wrist_px)[None], s)[0]     # and phi_w (D,)

    return embed_bin, embed_wrist


# ----------------------------------------------------------------------------- the policy interface

@dataclass
class Privileged:
    """Simulator state, read by the oracle only; held: None before the grasp."""
    cell: sim.Cell
    goal: list
    goal_of: dict                           # {object id: goal index}
    held: Optional[sim.Held] = None


@dataclass
class Grasp:
    """px: the I_parts px (x, y) to grasp at; S: its Eq. 1 scores (h, w); phi_kit (D, h, w) and covered
    (n_faces,) bool: what place reads of I_kit; undo: px is in I_kit, undo the I_parts px to put it at."""
    px: tuple
    S: Optional[torch.Tensor] = None
    phi_kit: Optional[torch.Tensor] = None
    covered: Optional[np.ndarray] = None
    undo: Optional[tuple] = None


@dataclass
class Place:
    """px: the I_goal px the grasp point goes over; yaw: the tool's turn first (radians, counter-clockwise
    from above); S: its scores over map cells ((h, w) or (n_theta, h, w)), stride image px per cell."""
    px: tuple
    yaw: float = 0.0
    S: Optional[torch.Tensor] = None
    stride: Optional[int] = None


class Policy(Protocol):
    """A kitting method: read the goal once per episode, then per step a grasp (None: the kit is done)
    and a place. priv (Privileged) is read by the oracle only."""

    def read_goal(self, I_goal: sim.View) -> object: ...

    def grasp(self, goal, I_parts: sim.View, I_kit: sim.View, rng, priv: Privileged) -> Optional[Grasp]: ...

    def place(self, goal, grasp: Grasp, I_wrist: sim.View, wrist_px, rng, priv: Privileged) -> Place: ...


# ----------------------------------------------------------------------------- ours: the pose step

N_THETA = 36                     # yaw bins of the pose step (ravens' Transporter uses 36)
# Note: the pose step's template is the mean wrist embedding over the held object's cells at every point
# of its footprint (the encoders were trained on the suction cell only), the footprint read at
# FOOTPRINT_SUB x FOOTPRINT_SUB points per wrist cell; chosen on --seed 1 --splits train (docs/kitting.md).
FOOTPRINT_SUB = 4
# Note: a wrist cell is the held object's when at least half its px are nearer than the wrist camera's far
# plane (sim.WRIST_FAR lies short of the floor and bins: the rest is sky); no simulator segmentation.
WRIST_COVER = 0.5


def place_pose_map(phi_wm, mask_cell, wrist_cell, phi_goal, phi_kit, scale, n_theta=N_THETA):
    """Note: ours (the paper places by Eq. 2, position only). With O the object's wrist cells, u_w the
    suction cell:

        S(theta, x, y) = 1/|O| sum_{u in O} phi_w^u . (phi_goal - phi_kit)^{(x, y) + rho R(theta) (u - u_w)},

    bilinear between cells, zero off the map; rho = scale (bin cells per wrist cell); O = {u_w} gives
    Eq. 2 at every theta. Image y is world -y in every camera, so R(theta) = [[cos, sin], [-sin, cos]].
    phi_wm (D, h_w, w_w); mask_cell (h_w, w_w) bool; wrist_cell (x, y); phi_goal, phi_kit (D, h, w).
    -> S (n_theta, h, w), theta (n_theta,) radians. One conv2d with a splatted kernel per angle."""
    D = phi_goal.shape[0]
    dt = phi_goal.dtype
    ys, xs = torch.nonzero(mask_cell, as_tuple=True)                       # (N,) template cells
    N = len(xs)
    if N == 0:
        raise ValueError('place_pose_map: the wrist mask holds no cell')
    T = phi_wm[:, ys, xs].t()                                              # (N, D)
    theta = torch.arange(n_theta, dtype=dt) * (2 * math.pi / n_theta)
    c, s = torch.cos(theta)[:, None], torch.sin(theta)[:, None]           # (n_theta, 1)
    du = (xs - wrist_cell[0]).to(dt)[None] * scale                         # (1, N) bin cells
    dv = (ys - wrist_cell[1]).to(dt)[None] * scale
    ox, oy = c * du + s * dv, -s * du + c * dv                             # (n_theta, N) offsets, bin cells
    r = int(math.ceil(max(float(ox.abs().max()), float(oy.abs().max())))) + 1
    k = 2 * r + 1                                                          # kernel side, centre r = offset 0
    x0, y0 = torch.floor(ox), torch.floor(oy)
    fx, fy = ox - x0, oy - y0
    kx = torch.stack([x0, x0 + 1, x0, x0 + 1], -1).long() + r               # (n_theta, N, 4) bilinear corners
    ky = torch.stack([y0, y0, y0 + 1, y0 + 1], -1).long() + r
    wt = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)   # bilinear weights
    u = torch.arange(N)[None, :, None].expand_as(kx)
    splat = torch.zeros(n_theta, k * k * N, dtype=dt)
    splat.scatter_add_(1, ((ky * k + kx) * N + u).reshape(n_theta, -1), wt.reshape(n_theta, -1))
    K = (splat.view(n_theta, k * k, N) @ T).view(n_theta, k, k, D).permute(0, 3, 1, 2)  # (n_theta, D, k, k)
    S = F.conv2d((phi_goal - phi_kit)[None], K.contiguous(), padding=r)[0] / N          # (n_theta, h, w)
    return S, theta


def argmax_pose(S):
    """(theta index, x, y) cell of the largest score of S (n_theta, h, w)."""
    n, h, w = S.shape
    i = int(torch.argmax(S))
    x, y = (int(v) for v in M.flat_to_cell(torch.tensor(i % (h * w)), w))
    return i // (h * w), x, y


@dataclass
class PoseStep:
    """The pose step's cameras (the place bin's, the wrist's) and yaw bins."""
    bin_cam: sim.Camera
    wrist_cam: sim.Camera
    n_theta: int = N_THETA


def wrist_to_bin_scale(pose, d_wrist, d_bin):
    """Bin px per wrist px for a face at depth d_wrist (metres) from the wrist camera and d_bin from the
    bin camera (pinholes: f / d px per metre)."""
    return pose.bin_cam.px_per_m(d_bin) / pose.wrist_cam.px_per_m(d_wrist)


def pose_place(pose, phi_wm, I_wrist, wrist_px, I_goal, phi_goal, phi_kit, px2, stride):
    """The Place of the pose step: argmax over (x, y, theta) of place_pose_map with the mean template
    phi_w-bar . (phi_goal - phi_kit) over the footprint; px2 is Eq. 2's argmax px.

    Note: ours. rho from the suction px's wrist depth and I_goal's depth at px2 (the goal's top face,
    which the grasped face becomes)."""
    u_w = tuple(int(v) for v in M.px_to_cell(np.asarray(wrist_px), stride))
    mask = KG.wrist_object_cells(I_wrist, pose.wrist_cam.far, stride, WRIST_COVER)
    mask[u_w[1], u_w[0]] = True
    rho = wrist_to_bin_scale(pose, float(I_wrist.depth[wrist_px[1], wrist_px[0]]),
                             float(I_goal.depth[px2[1], px2[0]]))   # bin px per wrist px = cells per cell
    f = max(1, stride // FOOTPRINT_SUB)                                   # footprint every f wrist px
    foot = KG.wrist_object_cells(I_wrist, pose.wrist_cam.far, f, WRIST_COVER)      # (h/f, w/f)
    u_f = tuple(int(v) for v in M.px_to_cell(np.asarray(wrist_px), f))
    foot[u_f[1], u_f[0]] = True
    A = torch.einsum('d,dhw->hw', phi_wm[:, mask].mean(1), phi_goal - phi_kit)[None]      # (1, h, w)
    S, theta = place_pose_map(torch.ones(1, *foot.shape), foot, u_f, A, torch.zeros_like(A),
                              rho * f / stride, pose.n_theta)
    k, x, y = argmax_pose(S)                                              # (theta bin, x, y) cells
    px = tuple(int(v) for v in M.cell_to_px(torch.tensor([x, y]), stride))
    return Place(px, float(theta[k]), S, stride)


# ----------------------------------------------------------------------------- ours: the depth readings

# Note: the stop rule's tau: stop when the best parts face's Eq. 1 score is under STOP_TAU times the score
# a copy of a goal box gets against the empty kit (KG.stop_scale); the undo threshold on KG.place_match.
# Both chosen on --seed 1 --splits train (docs/kitting.md); --stop-tau, --undo-tau override.
STOP_TAU = 0.45
UNDO_TAU = 0.65


@dataclass
class Reading:
    """The depth readings an EmbeddingPolicy adds to Eq. 1 / Eq. 2 (docs/kitting.md): outline (the pose from
    the outline of the goal face Eq. 2 chose), level (Eq. 1 on level faces), shape (goal faces that fit the
    held box), objects (Eq. 1 / Eq. 2 per face), stop (needs objects), cover (needs outline), undo (cover)."""
    parts_cam: sim.Camera
    goal_cam: sim.Camera
    wrist_cam: sim.Camera
    outline: bool = True
    level: bool = False
    objects: bool = False
    shape: bool = False
    stop: bool = False
    cover: bool = False
    undo: bool = False
    tau: float = STOP_TAU
    undo_tau: float = UNDO_TAU

    def __post_init__(self):
        if (self.stop and not self.objects) or (self.cover and not self.outline) or self.undo > self.cover:
            raise ValueError('Reading: stop reads the objects\' faces, cover the outline\'s, undo cover\'s')


@dataclass
class GoalMaps:
    """What an EmbeddingPolicy reads of I_goal: Phi_B(I_goal) as map (Eq. 2) and query (Eq. 1) side;
    with a Reading its level faces (KG.faces labels (H, W)) and the stop scale; with undo, the last place
    (I_kit px, goal face, phi_w) and the phi_w (D,) of the boxes put back."""
    view: sim.View
    phi_map: torch.Tensor
    phi_query: torch.Tensor
    faces: Optional[np.ndarray] = None
    scale: Optional[float] = None
    placed: Optional[tuple] = None
    undone: list = field(default_factory=list)


def grasp_reading(r, goal, I_parts, S, stride, phi_parts=None):
    """Eq. 1's scores S (h, w) read through the Reading r: the px to grasp at, or None (stop).

    Note: ours. level: the argmax over cells centred on a level face; objects: the level face of the
    largest mean score, at its centre, passing over the face that best matches a box put back (undo);
    stop: no level face in view, or the best face's score under r.tau * goal.scale."""
    if not (r.level or r.objects):
        return argmax_px(S, stride)
    level = KG.level_px(r.parts_cam, I_parts, 'grasp')
    if not level.any():
        return None if r.stop else argmax_px(S, stride)
    if r.objects:
        labels = KG.faces(level)
        scores = KG.face_scores(labels, S, stride)                           # (n_faces,)
        for phi_w in goal.undone if r.undo else ():     # the face a box put back matches best
            match = KG.face_scores(labels, torch.einsum('d,dhw->hw', phi_w, phi_parts), stride)   # (n_faces,)
            scores[np.argmax(match)] = -math.inf
        k = int(np.argmax(scores))
        if r.stop and goal.scale is not None and scores[k] < r.tau * goal.scale:
            return None
        return KG.face_centre_px(labels, k)
    h, w = S.shape
    centres = M.cell_to_px(M.flat_to_cell(torch.arange(h * w), w), stride).numpy()    # (h*w, 2) px (x, y)
    on = torch.from_numpy(level[np.minimum(centres[:, 1], level.shape[0] - 1),
                                np.minimum(centres[:, 0], level.shape[1] - 1)]).view(h, w)
    if not on.any():
        return argmax_px(S, stride)
    return argmax_px(torch.where(on, S, torch.tensor(-math.inf)), stride)


def goal_face(r, goal, grasp, S2, px2, foot, stride):
    """The goal face that Eq. 2's scores S2 (h, w), argmax px2, choose for the held box of footprint foot.

    Note: ours. Candidates: the faces I_kit does not cover (cover), of them those that fit the held box
    (shape; each rule dropped when it leaves none). The argmax px's face when a candidate, else (and
    always with objects) the candidate of the largest mean score."""
    ok = np.ones(int(goal.faces.max()) + 1, bool)
    if r.cover and grasp.covered is not None and not grasp.covered.all():
        ok = ~grasp.covered
    if r.shape:
        fits = ok & KG.fitting_faces(r.goal_cam, goal.view, goal.faces, foot)
        ok = fits if fits.any() else ok
    k = KG.face_at(goal.faces, px2)
    if r.objects or not ok[k]:
        k = int(np.argmax(np.where(ok, KG.face_scores(goal.faces, S2, stride), -np.inf)))
    return k


# ----------------------------------------------------------------------------- the method: EmbeddingPolicy

class EmbeddingPolicy:
    """Eq. 1 and Eq. 2 (or the pose step, or the readings) on the maps of two embedders.

    embed_bin: (N, H, W, 3) uint8 -> (N, D, H/s, W/s); embed_goal (default embed_bin): I_goal's query side
    in Eq. 1; embed_wrist: (rgb, suction px) -> (phi_wm (D, h_w, w_w), phi_w (D,)); pose: a PoseStep or
    None (Eq. 2); reading: a Reading or None."""

    def __init__(self, embed_bin, embed_wrist, stride, embed_goal=None, pose=None, reading=None):
        self.embed_bin, self.embed_wrist, self.stride = embed_bin, embed_wrist, stride
        self.embed_goal, self.pose, self.reading = embed_goal or embed_bin, pose, reading

    def read_goal(self, I_goal):
        phi = self.embed_bin(I_goal.rgb[None])[0]                          # (D, h, w)
        q = phi if self.embed_goal is self.embed_bin else self.embed_goal(I_goal.rgb[None])[0]
        r = self.reading
        faces = None if r is None else KG.faces(KG.level_px(r.goal_cam, I_goal, 'place'))
        scale = None if r is None or not r.stop else \
            KG.stop_scale(faces, KG.floor_px(r.goal_cam, I_goal, 'place'), phi, q, self.stride)
        return GoalMaps(view=I_goal, phi_map=phi, phi_query=q, faces=faces, scale=scale)

    def undo_grasp(self, goal, I_parts, I_kit):
        """Note: ours (undo). When the goal face of the last place matches the goal under undo_tau in I_kit
        (KG.place_match): the Grasp at the centre of I_kit's level face under the place px, to be put on
        the parts bin's free floor (KG.free_floor_px); its phi_w joins goal.undone. Else None."""
        r, (px, k, phi_w), goal.placed = self.reading, goal.placed, None
        phi_kit = self.embed_bin(I_kit.rgb[None])[0]                       # (D, h, w)
        back = KG.free_floor_px(r.parts_cam, I_parts, 'grasp')
        floor = KG.floor_px(r.goal_cam, goal.view, 'place')
        match = KG.place_match(goal.faces, k, phi_kit, goal.phi_map, floor, self.stride)
        if back is None or match >= r.undo_tau:
            return None
        labels = KG.faces(KG.level_px(r.goal_cam, I_kit, 'place'))
        j = KG.face_at(labels, px)
        goal.undone.append(phi_w)
        return Grasp(px if j < 0 else KG.face_centre_px(labels, j), None, phi_kit, None, back)

    def grasp(self, goal, I_parts, I_kit, rng, priv):
        if goal.placed is not None and (undo := self.undo_grasp(goal, I_parts, I_kit)) is not None:
            return undo
        r = self.reading
        covered = KG.covered_faces(r.goal_cam, goal.view, goal.faces, I_kit) if r and r.cover else None
        if covered is not None and len(covered) and covered.all():
            return None                     # Note: ours (cover). I_kit covers every goal face: done.
        phi = self.embed_bin(np.stack([I_parts.rgb, I_kit.rgb]))           # (2, D, h, w) phi_parts, phi_kit
        S = grasp_map(phi[0], phi[1], goal.phi_query)                      # (h, w) Eq. 1
        px = argmax_px(S, self.stride) if r is None else \
            grasp_reading(r, goal, I_parts, S, self.stride, phi[0])
        return None if px is None else Grasp(px, S, phi[1], covered)

    def place(self, goal, grasp, I_wrist, wrist_px, rng, priv):
        phi_wm, phi_w = self.embed_wrist(I_wrist.rgb, wrist_px)            # (D, h_w, w_w), (D,)
        S2 = place_map(phi_w, goal.phi_map, grasp.phi_kit)                 # (h, w) Eq. 2
        px2 = argmax_px(S2, self.stride)
        r = self.reading
        if r is not None and r.outline and (goal.faces >= 0).any():
            # Note: ours. The goal face Eq. 2 chose through the readings, the pose from its outline.
            foot = KG.wrist_footprint(r.wrist_cam, I_wrist, wrist_px)
            k = goal_face(r, goal, grasp, S2, px2, foot, self.stride)
            px, yaw = KG.outline_place(r.goal_cam, goal.view, goal.faces, k, foot)
            goal.placed = (px, k, phi_w) if r.undo else None
            return Place(px, yaw, S2, self.stride)
        if self.pose is None:
            return Place(px2, 0.0, S2, self.stride)
        return pose_place(self.pose, phi_wm, I_wrist, wrist_px, goal.view, goal.phi_map, grasp.phi_kit, px2,
                          self.stride)


# ----------------------------------------------------------------------------- one step, one episode

def place_point(cell, I_goal, px):
    """The world point (3,) a place px goes to.

    Note: the paper does not say how. Through I_goal's depth, so a px on a goal box sees its top face;
    through the kit's depth (the floor) it would land r h / (H - h) further out (docs/kitting.md)."""
    return cell.pixel_to_world('place', I_goal, px)


@dataclass
class StepRecord:
    """One grasp and place and its tests (kitting.json's steps); px are image px (x, y)."""
    grasp_px: list                          # in I_parts
    picked: int = -1                        # object id under it in the parts bin, -1: none
    picked_goal: int = -1                   # its goal index, -1: a distractor or none
    pick_ok: bool = False                   # a goal box not yet in the kit
    top_grasp: bool = False                 # on the box's top face (its up face stays up)
    place_px: Optional[list] = None         # in I_goal
    place_xy: Optional[list] = None         # world (x, y), metres
    yaw: Optional[float] = None             # the tool's turn, radians
    place_err_m: Optional[float] = None     # centre to goal centre (goal boxes only)
    place_ok: bool = False                  # err <= tol
    face_ok: bool = False                   # the goal's face up, tilted at most TILT_TOL
    yaw_err_deg: Optional[float] = None     # modulo the footprint's symmetry, on the right face
    pose_ok: bool = False                   # all three
    kitted: bool = False                    # and resting at its goal height
    undo: bool = False                      # the box taken from the kit (grasp_px in I_kit) to the parts bin


@dataclass
class StepViews:
    """The images of one step, for Fig. 2 (None when not rendered)."""
    kit: sim.View
    parts: sim.View
    S_grasp: Optional[torch.Tensor] = None
    wrist: Optional[sim.View] = None
    after: Optional[sim.View] = None


def kitting_step(cell, policy, priv, goal_read, I_goal, I_parts, I_kit, rng, wrist_light):
    """One grasp and place (or an undo). -> (StepRecord without its place tests, StepViews), or
    (None, None) when the policy says the kit is done."""
    grasp = policy.grasp(goal_read, I_parts, I_kit, rng, priv)
    if grasp is None:
        return None, None
    undo = grasp.undo is not None           # Note: ours (undo). From the kit back to the parts bin's floor
    src, seen = ('place', I_kit) if undo else ('grasp', I_parts)
    oid = int(seen.seg[grasp.px[1], grasp.px[0]])
    in_bin = oid >= 0 and cell.in_bin(oid, src)
    g = priv.goal_of.get(oid, -1) if in_bin else -1
    rec = StepRecord(grasp_px=list(grasp.px), picked=oid if in_bin else -1, picked_goal=g,
                     pick_ok=g >= 0 and not undo, undo=undo)
    views = StepViews(kit=I_kit, parts=I_parts, S_grasp=grasp.S)
    if not in_bin:                          # suction on the floor or a wall: nothing moves
        return rec, views
    up = sim.box_up(cell.pose(oid)[1])[0]
    held = cell.grasp(oid, cell.pixel_to_world(src, seen, grasp.px), seen_from=src)   # depth back-projection
    if undo:
        xy = cell.pixel_to_world('grasp', I_parts, grasp.undo)[:2]
        cell.place(held, (float(xy[0]), float(xy[1])))
        cell.remove_escaped()
        rec.place_px, rec.place_xy = list(grasp.undo), [float(xy[0]), float(xy[1])]
        return rec, views
    views.wrist = cell.render_wrist(held, wrist_light)
    choice = policy.place(goal_read, grasp, views.wrist, cell.wrist_px, rng, replace(priv, held=held))
    cam = cell.cams['place']
    px = (min(max(choice.px[0], 0), cam.W - 1), min(max(choice.px[1], 0), cam.H - 1))
    xy = place_point(cell, I_goal, px)[:2]
    cell.place(held, (float(xy[0]), float(xy[1])), yaw=choice.yaw)
    cell.remove_escaped()
    rec.top_grasp = sim.box_up(held.orn)[0] == up
    rec.place_px, rec.place_xy, rec.yaw = list(px), [float(xy[0]), float(xy[1])], choice.yaw
    return rec, views


@dataclass
class EpisodeRecord(SceneId):
    """One method on one goal scene (kitting.json's episodes): its steps and the final tests of the goal
    boxes that started in the parts bin (kitting_scenes.kit_scores)."""
    scene_tries: int
    goal: list                              # [{dims, texture, pos, orn}]
    steps: list = field(default_factory=list)
    stopped: bool = False                   # the policy said the kit is done (else: the step limit)
    final_err_m: list = field(default_factory=list)   # None: not in the place bin
    final_pose_ok: list = field(default_factory=list)
    final_kitted: list = field(default_factory=list)
    objects_ok: int = 0                     # by position
    objects_pose_ok: int = 0
    objects_kitted: int = 0                 # by pose and height
    objects: int = 0
    strays: int = 0                         # other boxes in the place bin at the end
    kit_done: bool = False                  # every goal box kitted, no stray
    kit_done_strict: bool = False           # the same within STRICT_TOL


def run_episode(cell, policy, scene, settings, figure=False):
    """A policy on one goal scene: one step ('single'), or steps until the policy's grasp is None or
    K + 2 steps ('multi'). The kit after a step is rendered when a step follows, or for the figure.
    -> (EpisodeRecord, first StepViews or None)."""
    restore(cell, scene)
    priv = Privileged(cell=cell, goal=scene.goal, goal_of=scene.goal_of)
    rng = np.random.default_rng(scene.seed + [POLICY_WORD])            # the random baseline's draws
    goal_read = policy.read_goal(scene.I_goal)
    I_parts, I_kit, steps, first, stopped = scene.I_parts, scene.I_kit, [], None, False
    n_steps = 1 if scene.protocol == 'single' else settings.n_goal_boxes + 2
    for t in range(n_steps):
        step, views = kitting_step(cell, policy, priv, goal_read, scene.I_goal, I_parts, I_kit, rng,
                                   light_rng(scene.seed, t, 'wrist'))
        if step is None:                    # the policy says the kit is done
            stopped = True
            break
        if step.picked_goal >= 0 and not step.undo:         # a goal box, picked and placed
            step = replace(step, **step_scores(cell, step.picked, scene.goal[step.picked_goal], settings.tol))
        steps.append(step)
        if t == 0:
            first = views
        more = t + 1 < n_steps
        if more or (figure and t == 0):
            I_kit = views.after = cell.render_bin('place', light_rng(scene.seed, t, 'after'))
        if not more:
            break
        I_parts = cell.render_bin('grasp', light_rng(scene.seed, t + 1, 'parts'))
    goal = [dict(dims=list(o.spec.dims), texture=o.spec.texture, pos=list(o.pos), orn=list(o.orn))
            for o in scene.goal]
    rec = EpisodeRecord(episode=scene.episode, protocol=scene.protocol, seed=scene.seed,
                        texture_seed=scene.texture_seed, n_pre=scene.n_pre, pre_kitted=scene.pre_kitted,
                        scene_tries=scene.tries, goal=goal, steps=steps, stopped=stopped,
                        **kit_scores(cell, scene, settings.tol))
    return rec, first
