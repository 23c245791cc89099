"""What the depth images say about the boxes (ours: the paper's method reads only RGB embeddings): the
geometry of kitting.Reading. Level faces (level_px, faces), the bare floor (floor_px, free_floor_px), the
goal faces already covered (covered_faces), the held box's wrist footprint and the place pose from a goal
face's outline (wrist_footprint, outline_place), the goal faces that fit it (fitting_faces), and the
embeddings read over faces (face_scores, stop_scale, place_match). No simulator state is read: only the
cameras' pinhole models and each view's depth. (H, W) image px, (D, h, w) maps, metres, (x, y) = (col, row).
"""
import math

import numpy as np
import torch
import torch.nn.functional as F

import model as M
import sim

# Note: a px belongs to a face a suction cup can take when its surface normal is within LEVEL_TILT of
# vertical (a box's up face, sim.box_up, is within 55 deg; a side face of a box lying flat is at 90),
# when it lies FLOOR_CLEAR above the bin floor (the floor is level too) and inside the bin's inner
# floor (the wall tops are level too), and when every px within FACE_INSET of it passes as well
# (an edge px may resolve to a side face; the oracle keeps the same inset).
LEVEL_TILT = math.radians(40)
FLOOR_CLEAR = 0.008                # metres above the floor (the lowest box is 2 cm high)
FACE_INSET = 0.004                 # metres
# Note: the shape reading. A goal face's level px lie FACE_INSET and about a px more inside its edges,
# so its extents read GOAL_SHRINK short of the box's (measured on built scenes: 0.9-1.1 cm); the held
# box's wrist footprint reads its face's edges within 3 mm. A goal face fits the held box when both
# extents agree within SIZE_TOL.
GOAL_SHRINK = 0.010                # metres
SIZE_TOL = 0.008                   # metres
STEP_TOL = 0.004                   # metres: neighbouring px further apart in height lie on two faces
SQUARE_MOMENTS = 1.3               # long_edge_yaw: second moments closer than this ratio (edges within ~14 %)
YAW_STEPS = 90                     # long_edge_yaw's bounding-rectangle search over [0, pi / 2): 1 deg
# Note: the cover reading (ours). A goal face is covered in I_kit when at least COVER_SHARE of its px stand
# within COVER_TOL below its height in I_goal, or higher: COVER_TOL is HEIGHT_TOL, the height the success
# test lets a kitted box miss by (two faces that are one face, sim.same_face, differ in height by up to
# 10 % of an edge); half the px, so a box a centimetre or two off its goal still covers it.
COVER_TOL = 0.01                   # metres
COVER_SHARE = 0.5


def surface(cam, view):
    """World points (H, W, 3) of every px of a bin view, back-projected through its depth."""
    H, W = view.depth.shape
    ys, xs = np.mgrid[0:H, 0:W]
    return cam.back_project(np.stack([xs, ys], -1), view.depth)


def inside_bin(P, which):
    """(H, W) bool: the points P (H, W, 3) over bin `which`'s inner floor."""
    cx, cy = sim.BIN_CENTRES[which]
    return (np.abs(P[..., 0] - cx) < sim.BIN_INNER[0] / 2) & (np.abs(P[..., 1] - cy) < sim.BIN_INNER[1] / 2)


def level_px(cam, view, which):
    """(H, W) bool: the px on a level face of a box in bin `which`, FACE_INSET inside its edges."""
    P = surface(cam, view)                                                  # (H, W, 3) metres
    dx, dy = np.zeros_like(P), np.zeros_like(P)
    dx[:, 1:-1], dy[1:-1] = P[:, 2:] - P[:, :-2], P[2:] - P[:-2]            # central differences
    n = np.cross(dx, dy)
    n_len = np.linalg.norm(n, axis=-1)
    level = np.abs(n[..., 2]) > math.cos(LEVEL_TILT) * np.maximum(n_len, 1e-12)
    inside = inside_bin(P, which)
    z = P[..., 2]
    step = np.zeros_like(level)                                              # a height step to a 4-neighbour
    step[:, 1:] |= np.abs(z[:, 1:] - z[:, :-1]) > STEP_TOL
    step[:, :-1] |= np.abs(z[:, 1:] - z[:, :-1]) > STEP_TOL
    step[1:] |= np.abs(z[1:] - z[:-1]) > STEP_TOL
    step[:-1] |= np.abs(z[1:] - z[:-1]) > STEP_TOL
    ok = level & inside & (z > FLOOR_CLEAR) & ~step & (n_len > 0)
    r = max(1, round(FACE_INSET * cam.px_per_m(sim.CAM_HEIGHT)))
    bad = torch.from_numpy(~ok).float()[None, None]
    return (F.max_pool2d(bad, 2 * r + 1, 1, r)[0, 0] == 0).numpy()          # erode: every px within r passes


def floor_px(cam, view, which):
    """(H, W) bool: the px of bin `which`'s bare floor (within FLOOR_CLEAR / 2 of its height)."""
    P = surface(cam, view)
    return inside_bin(P, which) & (P[..., 2] < FLOOR_CLEAR / 2)


def covered_faces(cam, I_goal, labels, I_kit):
    """(n_faces,) bool: the goal faces (labels of level_px(I_goal)) that I_kit covers: COVER_SHARE
    of a face's px no lower than COVER_TOL under the face's height in I_goal."""
    n = int(labels.max()) + 1
    if n <= 0:
        return np.zeros(0, bool)
    ys, xs = np.nonzero(labels >= 0)
    z_goal, z_kit = surface(cam, I_goal)[ys, xs, 2], surface(cam, I_kit)[ys, xs, 2]
    up = (z_kit >= z_goal - COVER_TOL).astype(float)
    lab = labels[ys, xs]
    return np.bincount(lab, weights=up, minlength=n) / np.bincount(lab, minlength=n) >= COVER_SHARE


def faces(mask):
    """Connected components (8-neighbours) of an (H, W) bool mask -> (H, W) int64 labels, -1 off the
    mask, 0..n-1 in the order of each face's first px (row-major); max-pooling with pointer jumping."""
    H, W = mask.shape
    m = torch.from_numpy(mask)
    idx = torch.arange(1, H * W + 1, dtype=torch.float64).view(H, W)
    lab = torch.where(m, idx, torch.zeros(()).double())                                   # 0 off the mask
    while True:
        new = torch.where(m, F.max_pool2d(lab[None, None], 3, 1, 1)[0, 0], lab)
        flat = torch.cat([torch.zeros(1).double(), new.reshape(-1)])
        # jump: follow the named px
        for _ in range(4):
            new = torch.where(m, flat[new.long()].view(H, W), new)
            flat = torch.cat([torch.zeros(1).double(), new.reshape(-1)])
        if torch.equal(new, lab):
            break
        lab = new
    out = np.full((H, W), -1, np.int64)
    ids = lab.numpy()[mask]
    if len(ids):
        uniq, first, inv = np.unique(ids, return_index=True, return_inverse=True)
        order = np.argsort(np.argsort(first))                                             # rank by first px
        out[mask] = order[inv]
    return out


def face_scores(labels, S, stride):
    """(n_faces,) mean of the map S (h, w) over each face's px (read at each px's cell)."""
    n = int(labels.max()) + 1
    if n <= 0:
        return np.zeros(0)
    ys, xs = np.nonzero(labels >= 0)
    h, w = S.shape
    cx, cy = M.px_to_cell(np.stack([xs, ys], 1), stride).T                     # (n,) each, map cells
    s = np.asarray(S, float)[np.minimum(cy, h - 1), np.minimum(cx, w - 1)]
    lab = labels[ys, xs]
    return np.bincount(lab, weights=s, minlength=n) / np.bincount(lab, minlength=n)


def face_centre_px(labels, k):
    """The px (x, y) of face k (or of the mask labels, with k True) nearest its centroid."""
    ys, xs = np.nonzero(labels == k)
    i = int(np.argmin((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2))
    return int(xs[i]), int(ys[i])


def face_at(labels, px):
    """The face under px (x, y), else the face of the nearest labelled px; -1 when there is none."""
    x, y = px
    if labels[y, x] >= 0:
        return int(labels[y, x])
    ys, xs = np.nonzero(labels >= 0)
    if len(xs) == 0:
        return -1
    i = int(np.argmin((xs - x) ** 2 + (ys - y) ** 2))
    return int(labels[ys[i], xs[i]])


def wrist_object_cells(I_wrist, far, stride, cover):
    """(h/s, w/s) bool: the wrist cells at least `cover` of whose px are nearer than the far
    plane `far` (the held object; no segmentation)."""
    obj = torch.from_numpy(I_wrist.depth < far * (1 - 1e-3)).float()            # (h, w) image px
    return F.avg_pool2d(obj[None, None], stride)[0, 0] >= cover                  # (h/s, w/s)


def wrist_footprint(wrist_cam, I_wrist, wrist_px):
    """The held box's face seen by the wrist camera (the px nearer than its far plane), as world
    (x, y) offsets (N, 2) from the suction point: the face that will be up once placed."""
    ys, xs = np.nonzero(I_wrist.depth < wrist_cam.far * (1 - 1e-3))
    pts = wrist_cam.back_project(np.stack([xs, ys], 1), I_wrist.depth[ys, xs])             # (N, 3)
    x, y = wrist_px
    suction = wrist_cam.back_project(np.array([x, y], float), I_wrist.depth[y, x])
    return pts[:, :2] - suction[:2]


def long_edge_yaw(pts):
    """World angle in [0, pi) of the long edge of a rectangle seen as points (N, 2): the principal
    axis; for a near-square face (moments within SQUARE_MOMENTS) the smallest bounding rectangle's."""
    d = pts - pts.mean(0)
    lam, vec = np.linalg.eigh(d.T @ d / len(d))                            # ascending
    if lam[1] > SQUARE_MOMENTS * lam[0]:
        return float(np.arctan2(vec[1, 1], vec[0, 1]) % math.pi)

    def sides(theta):                                                      # extents along theta, theta + pi/2
        c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
        u, v = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]        # (T, N)
        return u.max(1) - u.min(1), v.max(1) - v.min(1)
    theta = np.arange(YAW_STEPS) * (math.pi / 2 / YAW_STEPS)
    for step in (math.pi / 2 / YAW_STEPS, math.radians(0.05)):
        a, b = sides(theta)
        t = theta[int(np.argmin(a * b))]
        theta = t + np.arange(-10, 11) * step / 10
    a, b = sides(np.array([t]))
    return float((t if a[0] >= b[0] else t + math.pi / 2) % math.pi)


def extents(pts):
    """(long, short) extents of points (N, 2) along their long edge and across it."""
    yaw = long_edge_yaw(pts)
    c, s = math.cos(yaw), math.sin(yaw)
    d = pts - pts.mean(0)
    return float(np.ptp(c * d[:, 0] + s * d[:, 1])), float(np.ptp(-s * d[:, 0] + c * d[:, 1]))


def face_points(goal_cam, I_goal, labels, k):
    """World points (G, 3) of goal face k, back-projected through I_goal's depth."""
    ys, xs = np.nonzero(labels == k)
    return goal_cam.back_project(np.stack([xs, ys], 1), I_goal.depth[ys, xs])


def fitting_faces(goal_cam, I_goal, labels, foot):
    """(n_faces,) bool: the goal faces whose extents plus GOAL_SHRINK match the footprint `foot`'s
    within SIZE_TOL on both edges."""
    fl, fs = extents(foot)
    out = np.zeros(int(labels.max()) + 1, bool)
    for k in range(len(out)):
        gl, gs = extents(face_points(goal_cam, I_goal, labels, k)[:, :2])
        out[k] = abs(fl - gl - GOAL_SHRINK) <= SIZE_TOL and abs(fs - gs - GOAL_SHRINK) <= SIZE_TOL
    return out


def fit_footprint(foot, goal):
    """The turn theta in (-pi/2, pi/2] (counter-clockwise from above) that lays the long edge of
    footprint foot (N, 2) onto goal face points goal's (G, 2); -> (theta, both centroids (2,))."""
    theta = (long_edge_yaw(goal) - long_edge_yaw(foot) + math.pi / 2) % math.pi - math.pi / 2
    return float(theta), foot.mean(0), goal.mean(0)


def outline_place(goal_cam, I_goal, labels, k, foot):
    """The place of the held box of footprint `foot` on goal face k: fit_footprint's yaw and the
    I_goal px the suction point goes over so that the centroids meet. -> (px (x, y), yaw)."""
    pts = face_points(goal_cam, I_goal, labels, k)                                       # (G, 3) world
    theta, cf, cg = fit_footprint(foot, pts[:, :2])
    c, s = math.cos(theta), math.sin(theta)
    suction = cg - np.array([c * cf[0] - s * cf[1], s * cf[0] + c * cf[1]])    # centroid + R(theta) (0 - cf)
    xy, _ = goal_cam.project(np.array([suction[0], suction[1], float(np.median(pts[:, 2]))]))
    W, H = goal_cam.W, goal_cam.H
    return (min(max(int(round(xy[0])), 0), W - 1), min(max(int(round(xy[1])), 0), H - 1)), theta


def free_floor_px(cam, view, which):
    """The px (x, y) of bin `which`'s bare floor farthest from boxes and walls (the floor px eroded
    until one more erosion leaves none, nearest their centroid); None without a floor px."""
    free = torch.from_numpy(floor_px(cam, view, which))
    if not free.any():
        return None
    while True:
        eroded = F.max_pool2d((~free).float()[None, None], 3, 1, 1)[0, 0] == 0             # (H, W) bool
        if not eroded.any():
            break
        free = eroded
    return face_centre_px(free.numpy(), True)

def stop_scale(labels, floor, phi_map, phi_query, stride):
    """The stop rule's scale from I_goal alone: the mean over its goal faces of (phi_goal -
    phi_floor) . phi_goal, phi_floor the mean map over the bare floor (floor_px); None without both.

    Note: ours. Eq. 1's score is the predicted increase of sim(I_kit, I_goal) (Sec. III); this is the
    increase a goal box brings to the empty kit, so a share tau of it means the same for every embedder."""
    if not floor.any() or labels.max() < 0:
        return None
    phi_floor = mean_over(phi_map, floor, stride)                                          # (D,)
    S = torch.einsum('dhw,dhw->hw', phi_map - phi_floor[:, None, None], phi_query)         # (h, w)
    return float(np.mean(face_scores(labels, S, stride)))


def mean_over(phi, mask, stride):
    """The mean (D,) of a map phi (D, h, w) read at the cell of every px of mask (H, W) bool."""
    h, w = phi.shape[1:]
    ys, xs = np.nonzero(mask)
    cx, cy = (torch.as_tensor(v) for v in M.px_to_cell(np.stack([xs, ys], 1), stride).T)
    return phi[:, cy.clamp(max=h - 1), cx.clamp(max=w - 1)].mean(1)


def place_match(labels, k, phi_kit, phi_goal, floor, stride):
    """How well I_kit shows goal face k: the cosine of the face means of phi_kit and phi_goal, each
    less phi_floor (the mean over I_goal's bare floor).

    Note: ours (undo): sim(I_kit, I_goal) on the face against the empty kit, as a cosine so it reads the
    same for every embedder and light (stop_scale's dot product did not; docs/kitting.md)."""
    f = mean_over(phi_goal, floor, stride)                                                  # (D,)
    a, b = mean_over(phi_kit, labels == k, stride) - f, mean_over(phi_goal, labels == k, stride) - f
    return float(torch.dot(a, b) / (a.norm() * b.norm()).clamp(min=1e-12))
