"""The simulated pick-and-place cell of Sec. II / Fig. 1, in PyBullet (frames and pixels: docs/data.md).

Two bins side by side (grasp bin on -x, place bin on +x), a fixed overhead camera above each, and a suction
tool with a wrist camera looking along the suction axis. A grasp attaches the object rigidly to the tool at
the grasp point (Sec. IV: "all surfaces of the objects are considered graspable"); there is no arm model.
Headless by default; `python sim.py --gui` opens a window and plays a few random grasps. Choices the paper
leaves open are marked `# Note:` and listed in docs/choices.md.
"""
import atexit
import contextlib
import itertools
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass

import numpy as np
from PIL import Image

import presets
from util import ArgParser, InputError, atomic_writer, int_in, nonneg_int, run_main

# pybullet prints its build time on stderr at import: mute fd 2 so a script's one-line error stays first.
_saved_fd, _null_fd = os.dup(2), os.open(os.devnull, os.O_WRONLY)
os.dup2(_null_fd, 2)
try:
    import pybullet as p
finally:
    os.dup2(_saved_fd, 2)
    os.close(_saved_fd)
    os.close(_null_fd)

# ----------------------------------------------------------------------------- constants
BIN_INNER = (0.40, 0.30)           # metres, inner floor size (x, y); 4:3 like the images
BIN_WALL_H, BIN_WALL_T = 0.08, 0.01   # metres: wall height, thickness
BIN_CENTRES = {'grasp': (-0.30, 0.0), 'place': (0.30, 0.0)}   # metres, world (x, y)
BIN_COLOUR = (0.55, 0.55, 0.58, 1.0)

CAM_HEIGHT = 0.75                  # metres above the bin floor
CAM_VIEW = (0.44, 0.33)            # metres seen at the floor (x, y): bin plus a 2 cm rim
CAM_NEAR, CAM_FAR = 0.3, 1.0       # metres

IMAGE_PX = (8, 4096)               # image px: the bin and wrist image sizes the flags accept

WRIST_STAGING = (0.0, 0.60, 0.60)  # metres: where the held object is shown to the wrist camera
WRIST_DIST = 0.20                  # metres from the camera to the suction point
WRIST_FOV = 45.0                   # degrees
WRIST_NEAR, WRIST_FAR = 0.05, WRIST_DIST + 0.15   # far plane cuts off the floor: sky behind

# Note: the paper gives no object sizes; these are box edge lengths in metres.
OBJ_DIMS_RANGE = ((0.04, 0.11), (0.04, 0.11), (0.02, 0.06))
OBJ_MASS_RANGE = (0.05, 0.3)       # kg
OBJ_FRICTION = 0.8
OBJECTS_PER_DROP = 6               # Sec. IV

SIM_DT = 1.0 / 120                 # seconds per physics step
SOLVER_ITERATIONS = 10
SETTLE_MAX_STEPS = 200             # steps of SIM_DT
SETTLE_MIN_STEPS, SETTLE_CHECK_EVERY = 3, 3   # steps: at rest no sooner than this, checked this often
REST_LIN, REST_ANG = 0.02, 0.3     # m/s, rad/s: "at rest" thresholds
WORLD_REBUILD_EVERY = 50           # episodes between full rebuilds of the PyBullet world
PLACE_CLEARANCE = 0.004            # metres between the object's bottom and the landing surface
VISIBLE_DEPTH_TOL = 0.004          # metres of *linear* depth for the occlusion test


@dataclass(frozen=True)
class ObjectSpec:
    dims: tuple                    # metres, edge lengths along the box axes
    mass: float                    # kg
    texture: int                   # index into the pool


def random_object_spec(rng, texture):
    dims = tuple(float(rng.uniform(lo, hi)) for lo, hi in OBJ_DIMS_RANGE)
    return ObjectSpec(dims, float(rng.uniform(*OBJ_MASS_RANGE)), int(texture))


def drop_textures(rng, n_textures, n=OBJECTS_PER_DROP, exclude=()):
    """Pool texture indices of the n boxes of one drop, none of them in `exclude`."""
    # Note: the paper does not say how a drop's textures are drawn. Without replacement whenever the pool
    # holds at least n: the box to find is then the only one with its look.
    pool = [t for t in range(n_textures) if t not in set(exclude)]
    if not pool:
        raise ValueError(f'no texture left to draw: a pool of {n_textures} less {len(set(exclude))} excluded')
    idx = rng.permutation(len(pool))[:n] if len(pool) >= n else rng.integers(len(pool), size=n)
    return [pool[int(i)] for i in idx]


def random_drop_specs(rng, n_textures, n=OBJECTS_PER_DROP):
    return [random_object_spec(rng, t) for t in drop_textures(rng, n_textures, n)]


def random_light(rng):
    """Light randomised for every image (Sec. IV): (9,) direction (3, unit, towards the light), colour (3),
    ambient, diffuse, specular coefficients."""
    # Note: the paper gives no ranges; these are ours.
    az = rng.uniform(0, 2 * math.pi)
    el = rng.uniform(math.radians(35), math.radians(90))
    d = [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
    colour = rng.uniform(0.5, 1.0, size=3)
    amb, dif, spec = rng.uniform(0.35, 0.65), rng.uniform(0.25, 0.6), rng.uniform(0.0, 0.2)
    return np.array(d + list(colour) + [amb, dif, spec], np.float32)


@dataclass
class View:
    rgb: np.ndarray                # (H, W, 3) uint8
    seg: np.ndarray                # (H, W) object id, -1 elsewhere
    depth: np.ndarray              # (H, W) float32, metres of linear depth along the optical axis
    light: np.ndarray              # (9,) float32, random_light


@dataclass
class Held:
    oid: int
    local_point: np.ndarray        # metres, the grasp point in the object frame
    orn: tuple                     # the orientation it is held in: grasped face up


def rotation_matrix(orn):
    """(3, 3) rotation matrix of a quaternion (x, y, z, w): its columns are the body axes in world."""
    return np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)


def _quat_from_two_vectors(a, b):
    """Smallest rotation (x, y, z, w) taking unit vector a onto unit vector b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = np.cross(a, b)
    d = float(np.dot(a, b))
    if d < -1 + 1e-9:                        # opposite: rotate pi about any perpendicular axis
        axis = np.cross(a, [1, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1, 0])
        axis /= np.linalg.norm(axis)
        return (axis[0], axis[1], axis[2], 0.0)
    q = np.array([c[0], c[1], c[2], 1 + d])
    return tuple(q / np.linalg.norm(q))


# ----------------------------------------------------------------------------- box geometry
# Note: a footprint (the two box edges that are not up) counts as square, so symmetric under a quarter turn,
# where its edges differ by at most SQUARE_TOL; two faces of one box count as the same face where their
# footprints match edge for edge within it (its look from above is then no more telling than the texture).
SQUARE_TOL = 0.10


def box_up(orn):
    """(axis, sign): the box axis (0, 1, 2) closest to world z, and the sign of its end that looks up."""
    R = rotation_matrix(orn)
    up = int(np.argmax(np.abs(R[2])))
    return up, (1 if R[2, up] > 0 else -1)


def footprint_edges(dims, up):
    """(long edge, short edge, long edge's box axis) of a box's footprint with edges `dims`, `up` vertical."""
    a, b = (i for i in range(3) if i != up)
    return (dims[a], dims[b], a) if dims[a] >= dims[b] else (dims[b], dims[a], b)


def box_up_yaw(orn, dims):
    """(box_up's axis, world angle of the footprint's long edge: radians, counter-clockwise from +x)."""
    R = rotation_matrix(orn)
    up = box_up(orn)[0]
    a = footprint_edges(dims, up)[2]
    return up, math.atan2(R[1, a], R[0, a])


def yaw_period(dims, up):
    """Symmetry period (radians) of the footprint about z: pi, or pi / 2 where it is square (SQUARE_TOL)."""
    long, short, _ = footprint_edges(dims, up)
    return math.pi / 2 if long - short <= SQUARE_TOL * long else math.pi


def same_face(dims, up_a, up_b):
    """Does a box show the same face from above with axis up_a or up_b up?"""
    (la, sa, _), (lb, sb, _) = footprint_edges(dims, up_a), footprint_edges(dims, up_b)
    return up_a == up_b or (abs(la - lb) <= SQUARE_TOL * max(la, lb)
                            and abs(sa - sb) <= SQUARE_TOL * max(sa, sb))


def level(orn):
    """`orn` turned by the smallest rotation that puts its up axis (box_up) exactly vertical."""
    up, sign = box_up(orn)
    align = _quat_from_two_vectors(sign * rotation_matrix(orn)[:, up], [0, 0, 1])
    return tuple(p.multiplyTransforms([0, 0, 0], align, [0, 0, 0], orn)[1])


def turn(orn, yaw):
    """`orn` turned by `yaw` radians about world z (counter-clockwise seen from above)."""
    return tuple(p.multiplyTransforms([0, 0, 0], p.getQuaternionFromEuler([0, 0, yaw]), [0, 0, 0], orn)[1])


_BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)  # (8, 3)
_FOOTPRINT_GRID = np.array([[u, v] for v in (0, 0.5, 1) for u in (0, 0.5, 1)])                # (9, 2)


class Camera:
    """A pinhole camera: PyBullet's (column-major) matrices and exact pixel <-> world conversions."""

    def __init__(self, eye, target, up, fov_y, width, height, near, far, centre_on_pixel=False):
        self.W, self.H, self.near, self.far = width, height, near, far
        self.eye = np.asarray(eye, float)
        self.focal_px = height / 2 / math.tan(math.radians(fov_y) / 2)   # px per unit of tan(angle)
        self.view = p.computeViewMatrix(eye, target, up)
        proj = np.array(p.computeProjectionMatrixFOV(fov_y, width / height, near, far)).reshape(4, 4).T
        if centre_on_pixel:   # half a pixel: the optical axis through the centre of px (W // 2, H // 2)
            proj[0, 2] = -1.0 / width if width % 2 == 0 else 0.0
            proj[1, 2] = 1.0 / height if height % 2 == 0 else 0.0
        self.proj = tuple(proj.T.reshape(-1))
        self.PV = proj @ np.array(self.view).reshape(4, 4).T          # (4, 4) world -> clip
        self.PV_inv = np.linalg.inv(self.PV)

    def project(self, pts):
        """World points (..., 3) -> pixel coords (..., 2) float (x, y) and linear depth (...)."""
        pts = np.asarray(pts, float)
        h = np.concatenate([pts, np.ones(pts.shape[:-1] + (1,))], -1) @ self.PV.T   # (..., 4)
        ndc = h[..., :3] / h[..., 3:4]
        x = (ndc[..., 0] + 1) / 2 * self.W - 0.5
        y = (1 - ndc[..., 1]) / 2 * self.H - 0.5
        return np.stack([x, y], -1), h[..., 3]          # clip w = linear depth for a perspective camera

    def px_per_m(self, depth):
        """Image px per metre of a plane facing the camera at linear depth `depth` (metres)."""
        return self.focal_px / depth

    def back_project(self, xy, depth):
        """Pixel (x, y) (..., 2) with linear depth (...) in metres -> world points (..., 3)."""
        xy, depth = np.asarray(xy, float), np.asarray(depth, float)
        zbuf = (self.far - self.far * self.near / depth) / (self.far - self.near)
        ndc = np.stack([2 * (xy[..., 0] + 0.5) / self.W - 1, 1 - 2 * (xy[..., 1] + 0.5) / self.H,
                        2 * zbuf - 1, np.ones_like(depth)], -1)
        w = ndc @ self.PV_inv.T
        return w[..., :3] / w[..., 3:4]


# p.loadTexture reads files: one temp folder per process, removed at exit; forked workers (which end by
# os._exit) write into their parent's, so names carry the pid.
_texture_folder = None
_texture_count = itertools.count()


def _remove_texture_folder(folder, pid):
    if os.getpid() == pid:          # not in a forked child that exits normally: the folder is its parent's
        shutil.rmtree(folder, ignore_errors=True)


def texture_file(img):
    """Write the (S, S, 3) uint8 texture `img` as a new PNG in this process's temp folder; -> its path."""
    global _texture_folder
    try:
        if _texture_folder is None:
            _texture_folder = tempfile.mkdtemp(prefix='cell_textures_')
            atexit.register(_remove_texture_folder, _texture_folder, os.getpid())
        path = os.path.join(_texture_folder, f'{os.getpid()}_{next(_texture_count)}.png')
        Image.fromarray(np.ascontiguousarray(img, np.uint8)).save(path, format='PNG')
    except OSError as e:                # e.filename: the folder or file; none when no temp folder is usable
        why = (e.strerror or type(e).__name__).lower()
        raise InputError(f'cannot write a texture file for PyBullet ({e.filename or "temp folder"}: {why}). '
                         f'Set TMPDIR to a writable folder.') from None
    return path


def load_texture_file(path):
    try:
        tid = p.loadTexture(path)
    except p.error as e:
        tid, why = -1, str(e)
    else:
        why = f'loadTexture returned {tid}'
    if tid < 0:
        raise InputError(f'{path}: PyBullet could not load this texture ({why}). Rerun (each process writes '
                         f'its own), or set TMPDIR to a folder on another disk.')
    return tid


def bin_image_shape(image_size):
    """(W, H) of a bin image whose long edge is image_size px."""
    # Note: the paper gives only the long edge (512 px); our bins and images are 4:3.
    return image_size, int(round(image_size * CAM_VIEW[1] / CAM_VIEW[0]))


def bin_camera(which, image_size):
    """The overhead camera of bin `which`: straight down from CAM_HEIGHT, seeing CAM_VIEW at the floor."""
    W, H = bin_image_shape(image_size)
    fov_y = math.degrees(2 * math.atan(CAM_VIEW[1] / 2 / CAM_HEIGHT))
    cx, cy = BIN_CENTRES[which]
    return Camera((cx, cy, CAM_HEIGHT), (cx, cy, 0.0), (0, 1, 0), fov_y, W, H, CAM_NEAR, CAM_FAR)


def wrist_camera(wrist_size):
    """WRIST_DIST above the suction point at WRIST_STAGING; the optical axis hits the centre px (x, y)_w."""
    sx, sy, sz = WRIST_STAGING
    return Camera((sx, sy, sz + WRIST_DIST), (sx, sy, sz), (0, 1, 0), WRIST_FOV, wrist_size, wrist_size,
                  WRIST_NEAR, WRIST_FAR, centre_on_pixel=True)


def held_position(held, world_point):
    """Object position that puts the held grasp point at `world_point`."""
    return np.asarray(world_point, float) - rotation_matrix(held.orn) @ held.local_point


# ----------------------------------------------------------------------------- the cell

class Cell:
    """The cell of Fig. 1: bins, an overhead camera per bin (`cams`: I_grasp, I_place), the wrist camera
    (`wrist_cam`: I_wrist, suction px `wrist_px`), the suction tool, and the episode's objects (object id ->
    PyBullet uid in `objects`, -> ObjectSpec in `specs`). `textures`: the pool, (S, S, 3) uint8 images."""

    def __init__(self, textures, image_size=128, wrist_size=64, gui=False):
        self.cams = {name: bin_camera(name, image_size) for name in BIN_CENTRES}
        self.wrist_cam = wrist_camera(wrist_size)
        self.wrist_px = (wrist_size // 2, wrist_size // 2)     # the suction point (x, y)_w
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        self._tex_files = [texture_file(img) for img in textures]
        self.rebuild()

    def rebuild(self, texture_ids=None):
        """A fresh world: floor, bins, and the pool's textures, or only `texture_ids`."""
        p.resetSimulation(physicsClientId=self.client)
        p.setGravity(0, 0, -9.81)
        p.setPhysicsEngineParameter(fixedTimeStep=SIM_DT, numSolverIterations=SOLVER_ITERATIONS)
        # no floor visual: each bin's slab fills its camera's view, which saves a render pass
        self.static_uids = [p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE), -1, [0, 0, -0.03])]
        bx, by = BIN_INNER[0] / 2, BIN_INNER[1] / 2
        t, h = BIN_WALL_T, BIN_WALL_H
        sx, sy = CAM_VIEW[0] / 2 + 0.03, CAM_VIEW[1] / 2 + 0.03
        for cx, cy in BIN_CENTRES.values():
            parts = [((sx, sy, 0.015), (0, 0, -0.015)),                          # floor slab, top at z = 0
                     ((t / 2, by + t, h / 2), (-bx - t / 2, 0, h / 2)),          # walls
                     ((t / 2, by + t, h / 2), (bx + t / 2, 0, h / 2)),
                     ((bx, t / 2, h / 2), (0, -by - t / 2, h / 2)),
                     ((bx, t / 2, h / 2), (0, by + t / 2, h / 2))]
            for half, off in parts:
                c = p.createCollisionShape(p.GEOM_BOX, halfExtents=half)
                v = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=BIN_COLOUR)
                uid = p.createMultiBody(0, c, v, [cx + off[0], cy + off[1], off[2]])
                p.changeDynamics(uid, -1, lateralFriction=OBJ_FRICTION)
                self.static_uids.append(uid)
        keep = range(len(self._tex_files)) if texture_ids is None else set(texture_ids)
        self._tex_ids = [load_texture_file(f) if i in keep else None for i, f in enumerate(self._tex_files)]
        self.objects, self.specs, self._episodes = {}, {}, 0

    def reset(self):
        """Start an episode: empty bins, object ids from 0; a rebuild every WORLD_REBUILD_EVERY resets (what
        PyBullet keeps of removed bodies piles up)."""
        for oid in list(self.objects):
            self.remove_object(oid)
        self.specs = {}
        self._episodes += 1
        if self._episodes > WORLD_REBUILD_EVERY:
            self.rebuild()
            self._episodes = 1

    def settle(self, max_steps=SETTLE_MAX_STEPS):
        """Step physics until every object is at rest (REST_LIN, REST_ANG) or max_steps; -> steps taken."""
        uids = list(self.objects.values())
        for step in range(1, max_steps + 1):
            p.stepSimulation()
            if step >= SETTLE_MIN_STEPS and step % SETTLE_CHECK_EVERY == 0:
                if all(math.hypot(*lin) < REST_LIN and math.hypot(*ang) < REST_ANG
                       for lin, ang in (p.getBaseVelocity(u) for u in uids)):
                    return step
        return max_steps

    def close(self):
        if p.isConnected(self.client):
            p.disconnect(self.client)
        for f in self._tex_files:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(f)

    # ------------------------------------------------------------------ the episode's objects
    def add_object(self, spec, pos, orn=(0, 0, 0, 1)):
        """Spawn a textured box; returns its per-episode object id."""
        if self._tex_ids[spec.texture] is None:
            raise ValueError(f'texture {spec.texture} was not loaded by the last rebuild(texture_ids)')
        half = [d / 2 for d in spec.dims]
        c = p.createCollisionShape(p.GEOM_BOX, halfExtents=half)
        v = p.createVisualShape(p.GEOM_BOX, halfExtents=half)
        uid = p.createMultiBody(spec.mass, c, v, pos, orn)
        p.changeDynamics(uid, -1, lateralFriction=OBJ_FRICTION)
        p.changeVisualShape(uid, -1, textureUniqueId=self._tex_ids[spec.texture], rgbaColor=[1, 1, 1, 1])
        oid = len(self.specs)
        self.objects[oid], self.specs[oid] = uid, spec
        return oid

    def remove_object(self, oid):
        p.removeBody(self.objects.pop(oid))

    def pose(self, oid):
        pos, orn = p.getBasePositionAndOrientation(self.objects[oid])
        return np.array(pos), orn

    def set_pose(self, oid, pos, orn):
        uid = self.objects[oid]
        p.resetBasePositionAndOrientation(uid, list(pos), list(orn))
        p.resetBaseVelocity(uid, [0, 0, 0], [0, 0, 0])

    def to_world(self, oid, local_point):
        pos, orn = self.pose(oid)
        return pos + rotation_matrix(orn) @ np.asarray(local_point)

    def in_bin(self, oid, which):
        """Is the object's centre over the inner floor of `which` bin?"""
        pos, _ = self.pose(oid)
        cx, cy = BIN_CENTRES[which]
        return (abs(pos[0] - cx) < BIN_INNER[0] / 2 and abs(pos[1] - cy) < BIN_INNER[1] / 2
                and -0.01 < pos[2] < 0.5)

    def objects_in(self, which):
        return [oid for oid in self.objects if self.in_bin(oid, which)]

    def remove_escaped(self):
        """Remove the objects that fell out of both bins (physics would grow without bound); -> their ids."""
        gone = [oid for oid in self.objects if not (self.in_bin(oid, 'grasp') or self.in_bin(oid, 'place'))]
        for oid in gone:
            self.remove_object(oid)
        return gone

    def drop_objects(self, specs, rng, which='grasp'):
        """Drop boxes at random poses into a bin and let them settle (Sec. IV)."""
        cx, cy = BIN_CENTRES[which]
        ids = []
        for i, spec in enumerate(specs):
            pos = [cx + rng.uniform(-0.13, 0.13), cy + rng.uniform(-0.08, 0.08), 0.07 + 0.09 * i]
            q = rng.normal(size=4)
            ids.append(self.add_object(spec, pos, tuple(q / np.linalg.norm(q))))
        steps = self.settle()
        self.remove_escaped()
        return [i for i in ids if i in self.objects], steps

    # ------------------------------------------------------------------ cameras
    def _render(self, cam, rng):
        light = random_light(rng)
        _, _, rgba, zbuf, seg = p.getCameraImage(
            cam.W, cam.H, cam.view, cam.proj, renderer=p.ER_TINY_RENDERER, shadow=0,
            lightDirection=light[0:3].tolist(), lightColor=light[3:6].tolist(),
            lightAmbientCoeff=float(light[6]), lightDiffuseCoeff=float(light[7]),
            lightSpecularCoeff=float(light[8]))
        rgb = np.asarray(rgba, np.uint8).reshape(cam.H, cam.W, 4)[..., :3].copy()
        zbuf = np.asarray(zbuf, np.float32).reshape(cam.H, cam.W)
        depth = cam.far * cam.near / (cam.far - (cam.far - cam.near) * zbuf)   # metres, linear
        seg = np.asarray(seg, np.int64).reshape(cam.H, cam.W)
        lut = np.full(max([0] + list(self.objects.values()) + self.static_uids) + 2, -1, np.int64)   # uid->id
        for oid, uid in self.objects.items():
            lut[uid] = oid
        ids = np.full(seg.shape, -1, np.int8)
        ok = (seg >= 0) & (seg < len(lut))
        ids[ok] = lut[seg[ok]]
        return View(rgb=rgb, seg=ids, depth=depth.astype(np.float32), light=light)

    def render_bin(self, which, rng):
        """Overhead image of a bin: I_grasp or I_place."""
        return self._render(self.cams[which], rng)

    def pixel_to_world(self, which, view, xy):
        """The 3D surface point seen at integer pixel (x, y) of a bin view."""
        x, y = int(xy[0]), int(xy[1])
        return self.cams[which].back_project(np.array([x, y], float), view.depth[y, x])

    def point_visible(self, which, view, oid, world_point):
        """(pixel (x, y), visible) of a world point in a bin view: in the image, on `oid`, not occluded."""
        cam = self.cams[which]
        xy, d = cam.project(world_point)
        px = (int(round(xy[0])), int(round(xy[1])))
        if not (0 <= px[0] < cam.W and 0 <= px[1] < cam.H):
            return px, False
        ok = view.seg[px[1], px[0]] == oid and abs(view.depth[px[1], px[0]] - d) < VISIBLE_DEPTH_TOL
        return px, bool(ok)

    # ------------------------------------------------------------------ the suction tool
    def grasp(self, oid, world_point, seen_from='grasp'):
        """Suction on object oid at a surface point seen from bin `seen_from`'s camera -> Held: the box is
        held with the point's face up (among the faces towards the camera, for points on an edge)."""
        # Note: the paper does not say how the tool approaches; along the face normal is our choice.
        pos, orn = self.pose(oid)
        R = rotation_matrix(orn)
        local = R.T @ (np.asarray(world_point) - pos)
        half = np.array(self.specs[oid].dims) / 2
        to_eye = R.T @ (self.cams[seen_from].eye - np.asarray(world_point))    # object frame
        faces = np.concatenate([np.eye(3), -np.eye(3)])            # (6, 3) outward normals
        score = faces @ (local / half) - 10.0 * (faces @ to_eye <= 0)  # on the face, and facing the eye
        n_local = faces[int(np.argmax(score))]
        align = _quat_from_two_vectors(R @ n_local, [0, 0, 1])
        _, held_orn = p.multiplyTransforms([0, 0, 0], align, [0, 0, 0], orn)
        return Held(oid, local, tuple(held_orn))

    def render_wrist(self, held, rng):
        """Move the held object clear of the bins and take I_wrist; the suction point is px (x, y)_w."""
        self.set_pose(held.oid, held_position(held, WRIST_STAGING), held.orn)
        return self._render(self.wrist_cam, rng)

    def footprint(self, held, xys):
        """Surface heights (C, 9) (metres, 3x3 rays) under the held box with its grasp point above each world
        (x, y) of `xys` (C, 2); and the height of its lowest corner relative to the grasp point."""
        R = rotation_matrix(held.orn)
        dims = self.specs[held.oid].dims
        rel = (_BOX_CORNERS * (np.array(dims) / 2) - held.local_point) @ R.T   # (8, 3) from the grasp point
        lo, hi = rel[:, :2].min(0) * 0.85, rel[:, :2].max(0) * 0.85
        grid = lo + _FOOTPRINT_GRID * (hi - lo)                 # (9, 2) metres, relative
        pts = (np.asarray(xys, float)[:, None, :] + grid).reshape(-1, 2)    # (C * 9, 2)
        top, bottom = 0.6, -0.02
        hits = p.rayTestBatch(np.c_[pts, np.full(len(pts), top)].tolist(),
                              np.c_[pts, np.full(len(pts), bottom)].tolist())
        frac = np.array([h[2] if h[0] >= 0 else 1.0 for h in hits])
        heights = np.maximum(top - (top - bottom) * frac, 0.0)  # no hit: the floor level
        return heights.reshape(len(xys), 9), rel[:, 2].min()

    def turned(self, held, yaw):
        """The held object turned by `yaw` radians about the suction axis (counter-clockwise from above)."""
        return Held(held.oid, held.local_point, turn(held.orn, yaw))

    def place(self, held, xy, yaw=0.0):
        """Turn the held object by `yaw`, lower it over world (x, y) until just clear of what is below,
        release, and settle."""
        held = self.turned(held, yaw) if yaw else held
        heights, bottom = self.footprint(held, [xy])
        z = heights.max() + PLACE_CLEARANCE - bottom
        self.set_pose(held.oid, held_position(held, [xy[0], xy[1], z]), held.orn)
        return self.settle()

    def random_place_xy(self, rng, which='place', margin=0.03):
        cx, cy = BIN_CENTRES[which]
        return (cx + rng.uniform(-BIN_INNER[0] / 2 + margin, BIN_INNER[0] / 2 - margin),
                cy + rng.uniform(-BIN_INNER[1] / 2 + margin, BIN_INNER[1] / 2 - margin))


def main(argv=None):
    ap = ArgParser(description='Watch the cell: drop boxes and move them with random grasps.')
    ap.add_argument('--gui', action='store_true', help='open a PyBullet window (default: headless, p.DIRECT)')
    ap.add_argument('--seed', type=nonneg_int, default=0, help='episode seed (default: 0)')
    quick = presets.PRESETS['quick']['collect']
    ap.add_argument('--image-size', type=int_in(*IMAGE_PX), default=quick['image_size'],
                    help=f'bin image long edge in px, {IMAGE_PX[0]} to {IMAGE_PX[1]} '
                         f'(default: {quick["image_size"]}, the quick preset\'s)')
    ap.add_argument('--out', default='cell.png', help='headless: write the views here (default: cell.png)')
    args = ap.parse_args(argv)
    import textures
    pool = textures.texture_pool('train', 10)
    cell = Cell([textures.load_texture(r) for r in pool], args.image_size, 128, gui=args.gui)
    rng = np.random.default_rng(args.seed)
    cell.drop_objects(random_drop_specs(rng, len(pool)), rng)
    views = [cell.render_bin('grasp', rng).rgb]
    for oid in list(cell.objects_in('grasp'))[:3]:
        pos, _ = cell.pose(oid)
        held = cell.grasp(oid, pos)
        views.append(cell.render_wrist(held, rng).rgb)
        cell.place(held, cell.random_place_xy(rng))
        if args.gui:
            time.sleep(1.0)
    views.append(cell.render_bin('place', rng).rgb)
    if not args.gui:
        h = max(v.shape[0] for v in views)
        sheet = np.concatenate([np.pad(v, ((0, h - v.shape[0]), (0, 4), (0, 0))) for v in views], 1)
        atomic_writer(args.out, lambda tmp: Image.fromarray(sheet).save(tmp, format='PNG'))
        print(f'wrote {args.out}')
    cell.close()


if __name__ == '__main__':
    run_main(main)
