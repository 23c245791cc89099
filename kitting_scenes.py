"""Kitting scenes and their scoring (Sec. III, Sec. IV-B): seeds, the parts drop, the goal, the success tests.

A goal scene: K goal boxes and M distractors are dropped into the parts bin together (distinct textures);
in the 'single' protocol n_pre = episode mod K goal boxes are already kitted (they leave the parts bin);
each goal box is laid in the goal with the face up it shows in the parts bin, at a random yaw and position
(so a top grasp can reach every goal pose). Every method starts from the same state and images; the
layout depends only on --seed and the episode, so every texture split gets the same one.
"""
import math
from dataclasses import dataclass

import numpy as np

import sim
from presets import SPLIT_CODES
from util import InputError

KIT_SEED_TAG = 5_0000_0005       # first word of every kitting seed: disjoint from collect.py's int seeds
KIT_SPLITS = ('train', 'val_seen', 'val_unseen')   # texture pools a scene can draw from
PROTOCOL_CODES = {'single': 1, 'multi': 2}
LIGHT_WORD, POLICY_WORD, TEXTURE_WORD = 1, 2, 3     # child words of an episode's seed
IMAGE_CODES = {'goal': 1, 'kit': 2, 'parts': 3, 'wrist': 4, 'after': 5}   # one light per image and step
# Note: the paper gives no place tolerance (its kitting results are qualitative). 3 cm, centre to goal
# centre in the floor plane: under half the mean box edge, yet ~2 embedding cells at the quick preset; a
# random place on the 40 x 30 cm floor meets it ~2.4 % of the time.
PLACE_TOL = 0.03                 # metres
# Note: pose success (ours) also needs the goal's face up (sim.same_face) and the yaw within 15 deg modulo
# the footprint's symmetry (sim.yaw_period): 1.5 of the pose step's 10-deg bins.
YAW_TOL = math.radians(15)
# Note: *kitted* (ours): the pose right, the goal face up within TILT_TOL of vertical, and the centre
# within HEIGHT_TOL of its goal height (not on or leaning on another box); ravens' assembling-kits
# tolerances (1 cm, 15 deg); STRICT_TOL is that benchmark's position tolerance, reported beside PLACE_TOL.
TILT_TOL = math.radians(15)
HEIGHT_TOL = 0.01                # metres
STRICT_TOL = 0.01                # metres
# Note: at most 5 goal boxes and 5 distractors: five footprints fit the place bin in ~90 % of draws, and a
# drop of ten boxes keeps all in the parts bin ~90 % of the time; SCENE_TRIES redraws cover the rest.
MAX_GOAL_BOXES, MAX_DISTRACTORS = 5, 5
GOAL_MARGIN = 0.008              # metres: goal footprints keep this far from the walls and from each other
GOAL_TRIES = 500                 # position and yaw draws per goal layout
SCENE_TRIES = 20                 # drops until every goal box stays in the parts bin and the goal fits


@dataclass(frozen=True)
class KitSettings:
    """The goal boxes (K; 'multi' runs K + 2 steps), the distractors (M), the seed, the place tolerance."""
    n_goal_boxes: int = 3
    n_distractors: int = 3
    seed: int = 0
    tol: float = PLACE_TOL


@dataclass
class GoalObject:
    """One box of the goal: its spec and its pose in the place bin."""
    spec: sim.ObjectSpec
    pos: tuple        # metres, world
    orn: tuple        # quaternion (x, y, z, w)


@dataclass
class SceneId:
    """Which goal scene: episode, protocol, seeds, and the n_pre goal boxes kitted before (their indices)."""
    episode: int
    protocol: str
    seed: list
    texture_seed: list
    n_pre: int
    pre_kitted: list


@dataclass
class Scene(SceneId):
    """One goal scene under one protocol, as every method starts it: start, the objects (spec, pos,
    orn) in object-id order at rest; goal_of {object id: goal index}; textures, the pool indices loaded."""
    tries: int
    goal: list
    start: list
    goal_of: dict
    textures: list
    I_goal: sim.View
    I_kit: sim.View
    I_parts: sim.View


def kit_seed(seed, episode, protocol):
    """The SeedSequence words of an episode's layout: disjoint from collect.py's integer seeds and
    across seeds, episodes and protocols; split-free (every split gets the same layout)."""
    return [KIT_SEED_TAG, int(seed), int(episode), PROTOCOL_CODES[protocol]]


def texture_seed(split, seed, episode, protocol):
    """The seed words of the textures an episode draws from `split`'s pool."""
    return kit_seed(seed, episode, protocol) + [TEXTURE_WORD, SPLIT_CODES[split]]


def light_rng(seed, step, image):
    """The light of one image ('goal', 'kit', 'parts', 'wrist', 'after') at `step`, for every method."""
    return np.random.default_rng(list(seed) + [LIGHT_WORD, int(step), IMAGE_CODES[image]])


def scene_textures(tex_rng, tex_ids, n_goal_boxes, n_distractors):
    """Goal and distractor textures from the pool `tex_ids` (sim.drop_textures): no two boxes
    share one where the pool allows, and a distractor never wears a goal's."""
    goal = sim.drop_textures(tex_rng, len(tex_ids), n_goal_boxes)
    rest = sim.drop_textures(tex_rng, len(tex_ids), n_distractors, exclude=goal) if n_distractors else []
    return [tex_ids[i] for i in goal], [tex_ids[i] for i in rest]


def footprints_meet(a, b, margin):
    """Do floor rectangles a, b = (centre, (long, short) half edges, yaw) come within `margin`
    of each other? The separating-axis test."""
    d = np.subtract(b[0], a[0])
    for phi in (a[2], a[2] + math.pi / 2, b[2], b[2] + math.pi / 2):
        reach = lambda r: r[1][0] * abs(math.cos(r[2] - phi)) + r[1][1] * abs(math.sin(r[2] - phi))
        if abs(d[0] * math.cos(phi) + d[1] * math.sin(phi)) > reach(a) + reach(b) + margin:
            return False
    return True


def goal_layout(rng, specs, orns):
    """Goal poses [(pos, orn)] of boxes `specs` with the up faces of `orns`: random yaw and position
    in the place bin, no two footprints and no wall within GOAL_MARGIN; None after GOAL_TRIES draws."""
    cx, cy = sim.BIN_CENTRES['place']
    bx, by = sim.BIN_INNER[0] / 2 - GOAL_MARGIN, sim.BIN_INNER[1] / 2 - GOAL_MARGIN
    for _ in range(GOAL_TRIES):
        poses, rects = [], []
        for spec, orn in zip(specs, orns):
            q = sim.turn(orn, float(rng.uniform(0, 2 * math.pi)))
            up, yaw = sim.box_up_yaw(q, spec.dims)
            long, short, _ = sim.footprint_edges(spec.dims, up)
            ex = (long * abs(math.cos(yaw)) + short * abs(math.sin(yaw))) / 2      # half extents along x, y
            ey = (long * abs(math.sin(yaw)) + short * abs(math.cos(yaw))) / 2
            x, y = cx + rng.uniform(-1, 1) * (bx - ex), cy + rng.uniform(-1, 1) * (by - ey)
            poses.append(((x, y, spec.dims[up] / 2), q))
            rects.append(((x, y), (long / 2, short / 2), yaw))
        if not any(footprints_meet(rects[i], rects[j], GOAL_MARGIN)
                   for i in range(len(rects)) for j in range(i)):
            return poses
    return None


def restore(cell, scene):
    """Put the cell in the scene's start state: a fresh world (PyBullet's results depend on its
    history) holding the start's objects, ids 0, 1, ... in order.

    Note: at their settled poses with zero velocity, so every method, and a replay, starts from one state."""
    cell.rebuild(scene.textures)
    for spec, pos, orn in scene.start:
        cell.add_object(spec, pos, orn)


def drop_goal_boxes(cell, rng, tex, s, pre, episode, protocol):
    """Drop the goal boxes and distractors (textures `tex`), take the pre-kitted ones `pre` out and
    lay out the goal, redrawing until every goal box stays in the parts bin and the goal fits.
    -> (tries, specs, {box: object id}, the goal poses)."""
    todo = [g for g in range(s.n_goal_boxes) if g not in pre]
    for tries in range(1, SCENE_TRIES + 1):
        specs = [sim.random_object_spec(rng, t) for t in tex]
        order = rng.permutation(len(specs))                        # drop order; goal g is box g of specs
        cell.rebuild(tex)
        cell.drop_objects([specs[i] for i in order], rng, 'grasp')
        oid_of = {int(i): k for k, i in enumerate(order)}          # box -> object id
        in_parts = lambda gs: all(oid_of[g] in cell.objects and cell.in_bin(oid_of[g], 'grasp') for g in gs)
        if not in_parts(range(s.n_goal_boxes)):
            continue
        orns = {g: cell.pose(oid_of[g])[1] for g in pre}
        for g in pre:                                               # kitted before: out of the parts bin
            cell.remove_object(oid_of[g])
        if pre:
            cell.settle()
            cell.remove_escaped()
            if not in_parts(todo):
                continue
        orns.update({g: cell.pose(oid_of[g])[1] for g in todo})
        layout = goal_layout(rng, specs[:s.n_goal_boxes], [sim.level(orns[g]) for g in range(s.n_goal_boxes)])
        if layout is not None:
            return tries, specs, oid_of, layout
    raise InputError(f'no goal scene for episode {episode} ({protocol}): in {SCENE_TRIES} drops of '
                     f'{s.n_goal_boxes} goal boxes + {s.n_distractors} distractors a goal box left the parts '
                     f'bin or the {s.n_goal_boxes} goal footprints did not fit the place bin. Use a smaller '
                     f'--goal-boxes or --distractors.')


def build_scene(cell, split, tex_ids, s, episode, protocol):
    """The goal scene of `episode` under `protocol` on `split`'s textures; the cell is left in its
    start state.

    Note: the paper gives no scene layout. Goals built from the parts drop can all be reached by a top grasp;
    with goal boxes on a fixed face only ~50 % could, which bounded every method, the oracle included."""
    seed = kit_seed(s.seed, episode, protocol)
    rng = np.random.default_rng(seed)                              # every draw but the textures
    tex_seed = texture_seed(split, s.seed, episode, protocol)
    goal_tex, distractor_tex = scene_textures(np.random.default_rng(tex_seed), tex_ids, s.n_goal_boxes,
                                              s.n_distractors)
    # Note: the paper's kit starts empty (n_pre = 0); n_pre > 0 is our extension (docs/kitting.md).
    n_pre = episode % s.n_goal_boxes if protocol == 'single' else 0
    pre = sorted(int(g) for g in rng.permutation(s.n_goal_boxes)[:n_pre])
    tries, specs, oid_of, layout = drop_goal_boxes(cell, rng, goal_tex + distractor_tex, s, pre, episode,
                                                   protocol)
    goal = [GoalObject(spec=specs[g], pos=tuple(map(float, pos)), orn=tuple(map(float, orn)))
            for g, (pos, orn) in enumerate(layout)]
    # I_goal: the goal boxes at their goal poses, laid exactly level (no physics runs); the place
    # camera does not see the parts bin.
    copies = [cell.add_object(o.spec, o.pos, o.orn) for o in goal]
    I_goal = cell.render_bin('place', light_rng(seed, 0, 'goal'))
    for g, oid in enumerate(copies):
        if g not in pre:
            cell.remove_object(oid)
    kept = sorted(cell.objects)
    start = [(cell.specs[o], tuple(map(float, cell.pose(o)[0])), tuple(map(float, cell.pose(o)[1])))
             for o in kept]
    goal_ids = {**{oid_of[g]: g for g in range(s.n_goal_boxes) if g not in pre},
                **{copies[g]: g for g in pre}}
    scene = Scene(episode=episode, protocol=protocol, seed=seed, texture_seed=tex_seed, n_pre=n_pre,
                  pre_kitted=pre, tries=tries, goal=goal, start=start,
                  goal_of={k: goal_ids[o] for k, o in enumerate(kept) if o in goal_ids},
                  textures=goal_tex + distractor_tex, I_goal=I_goal, I_kit=None, I_parts=None)
    restore(cell, scene)
    scene.I_kit = cell.render_bin('place', light_rng(seed, 0, 'kit'))
    scene.I_parts = cell.render_bin('grasp', light_rng(seed, 0, 'parts'))
    return scene


# ----------------------------------------------------------------------------- success tests

def pose_check(pos, orn, goal_pos, goal_orn, dims, tol=PLACE_TOL, yaw_tol=YAW_TOL):
    """Place success of one box at (pos, orn) against its goal pose (docs/kitting.md, "Success"):
    err_m, pos_ok (err_m <= tol), tilt_deg, face_ok (the goal's face up, sim.same_face, tilt <= TILT_TOL),
    yaw_err modulo the footprint's symmetry (None on a wrong face), pose_ok, dz_m (height off its goal
    height), kitted (pose_ok and |dz_m| <= HEIGHT_TOL), kitted_strict (and err_m <= STRICT_TOL)."""
    err = float(math.hypot(pos[0] - goal_pos[0], pos[1] - goal_pos[1]))
    up, yaw = sim.box_up_yaw(orn, dims)
    up_g, yaw_g = sim.box_up_yaw(goal_orn, dims)
    tilt = float(np.degrees(np.arccos(min(1.0, abs(sim.rotation_matrix(orn)[2, up])))))
    face_ok = sim.same_face(dims, up, up_g) and tilt <= math.degrees(TILT_TOL)
    yaw_err = None
    if face_ok:
        P = sim.yaw_period(dims, up_g)
        yaw_err = abs((yaw - yaw_g + P / 2) % P - P / 2)
    pos_ok = err <= tol
    pose_ok = bool(pos_ok and face_ok and yaw_err <= yaw_tol)
    dz = float(pos[2] - (goal_pos[2] - dims[up_g] / 2 + dims[up] / 2))
    kitted = pose_ok and abs(dz) <= HEIGHT_TOL
    return dict(err_m=err, pos_ok=pos_ok, face_ok=bool(face_ok), tilt_deg=tilt, yaw_err=yaw_err,
                pose_ok=pose_ok, dz_m=dz, kitted=bool(kitted),
                kitted_strict=bool(kitted and err <= STRICT_TOL))


FAILED = dict(err_m=None, pos_ok=False, face_ok=False, tilt_deg=None, yaw_err=None, pose_ok=False, dz_m=None,
              kitted=False, kitted_strict=False)                      # a box that left the place bin


def object_pose_check(cell, oid, goal_obj, tol):
    """pose_check of a cell object against its goal; FAILED when it is gone or not in the place bin."""
    if oid not in cell.objects or not cell.in_bin(oid, 'place'):
        return FAILED
    pos, orn = cell.pose(oid)
    return pose_check(pos, orn, goal_obj.pos, goal_obj.orn, goal_obj.spec.dims, tol)


def step_scores(cell, oid, goal_obj, tol):
    """The place tests of a step that moved the goal box `oid` (StepRecord's fields), after its place."""
    c = object_pose_check(cell, oid, goal_obj, tol)
    return dict(place_err_m=c['err_m'], place_ok=c['pos_ok'], face_ok=c['face_ok'], pose_ok=c['pose_ok'],
                kitted=c['kitted'],
                yaw_err_deg=None if c['yaw_err'] is None else float(np.degrees(c['yaw_err'])))


def kit_scores(cell, scene, tol):
    """The final tests of an episode (EpisodeRecord's fields) of the goal boxes that started in the
    parts bin; the kit is done when every goal box is kitted and no other box is in the place bin."""
    oid_of = {g: o for o, g in scene.goal_of.items()}
    every = [object_pose_check(cell, oid_of[g], scene.goal[g], tol) for g in range(len(scene.goal))]
    checks = [c for g, c in enumerate(every) if g not in scene.pre_kitted]
    strays = sum(o not in scene.goal_of for o in cell.objects_in('place'))
    return dict(final_err_m=[c['err_m'] for c in checks], final_pose_ok=[bool(c['pose_ok']) for c in checks],
                final_kitted=[bool(c['kitted']) for c in checks],
                objects_ok=int(sum(c['pos_ok'] for c in checks)),
                objects_pose_ok=int(sum(c['pose_ok'] for c in checks)),
                objects_kitted=int(sum(c['kitted'] for c in checks)), objects=len(checks), strays=int(strays),
                kit_done=bool(strays == 0 and all(c['kitted'] for c in every)),
                kit_done_strict=bool(strays == 0 and all(c['kitted_strict'] for c in every)))
