"""The depth readings of kitting (kitting_geometry, kitting.Reading): level faces, faces as objects,
the goal outline's yaw and centre, each on constructed points or scenes with a known answer."""
import math

import numpy as np
import pytest
import torch

import kitting as KT
import kitting_baselines as KB
import kitting_geometry as KG
import kitting_scenes as KS
import sim
import textures


def rectangle(long, short, yaw, n=40, centre=(0.0, 0.0)):
    """Filled grid of points (n * n, 2) over a long x short rectangle turned by yaw about `centre`."""
    u, v = np.meshgrid(np.linspace(-long / 2, long / 2, n), np.linspace(-short / 2, short / 2, n))
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([c * u.ravel() - s * v.ravel(), s * u.ravel() + c * v.ravel()], 1) + centre


def yaw_diff(a, b, period=math.pi):
    return abs((a - b + period / 2) % period - period / 2)


@pytest.mark.parametrize('long, short', [(0.11, 0.04), (0.06, 0.05), (0.05, 0.05), (0.052, 0.048)])
def test_long_edge_yaw_of_rectangles_and_near_squares(long, short):
    period = math.pi / 2 if long - short <= sim.SQUARE_TOL * long else math.pi     # the success test's symmetry
    for yaw in np.radians([0, 17, 44, 91, 133, 179]):
        got = KG.long_edge_yaw(rectangle(long, short, yaw))
        assert 0 <= got < math.pi
        assert yaw_diff(got, yaw, period) < math.radians(1), (long, short, math.degrees(yaw), math.degrees(got))


def test_faces_labels_connected_components_in_row_major_order():
    m = np.zeros((6, 7), bool)
    m[0, 5:] = True                       # face 0: first px in row 0
    m[2:4, 0:2] = True                    # face 1
    m[4, 2] = True                        # touches face 1 diagonally: the same face
    m[5, 6] = True                        # face 2, alone
    lab = KG.faces(m)
    assert (lab[~m] == -1).all()
    assert set(lab[0, 5:]) == {0} and set(lab[2:4, 0:2].ravel()) == {1} and lab[4, 2] == 1 and lab[5, 6] == 2
    S = torch.tensor([[1.0, 3.0], [5.0, 7.0]])                  # 2 x 2 cells of stride 4 over the 6 x 7 px
    scores = KG.face_scores(lab, S, 4)
    assert scores.shape == (3,) and scores[2] == 7.0 and scores[0] == 3.0
    assert KG.face_at(lab, (6, 1)) == 0 and KG.face_at(lab, (1, 2)) == 1
    assert KG.face_centre_px(lab, 1) in {(0, 2), (1, 2), (0, 3), (1, 3)}


def test_faces_match_a_flood_fill_on_random_masks():
    rng = np.random.default_rng(0)
    for _ in range(5):
        m = rng.random((20, 30)) < 0.45
        lab = KG.faces(m)
        ref, n = np.full(m.shape, -1), 0                       # flood fill, row-major seeds
        for y0, x0 in zip(*np.nonzero(m)):
            if ref[y0, x0] >= 0:
                continue
            stack, ref[y0, x0] = [(y0, x0)], n
            while stack:
                y, x = stack.pop()
                for dy in (-1, 0, 1):
                    for dx in (-1, 0, 1):
                        v, u = y + dy, x + dx
                        if 0 <= v < 20 and 0 <= u < 30 and m[v, u] and ref[v, u] < 0:
                            ref[v, u] = n
                            stack.append((v, u))
            n += 1
        assert (lab == ref).all()


@pytest.fixture(scope='module')
def cell():
    pool = textures.texture_pool('val_seen', 50)
    c = sim.Cell([textures.load_texture(r, 64) for r in pool], 256, 64)
    yield c
    c.close()


def test_level_px_keep_top_faces_and_drop_side_faces_walls_and_floor(cell):
    """A box far from the optical axis, so that a side face shows too: level px lie on its top face only."""
    cell.rebuild([0])
    spec = sim.ObjectSpec((0.08, 0.05, 0.04), 0.1, 0)
    cx, cy = sim.BIN_CENTRES['grasp']
    oid = cell.add_object(spec, (cx + 0.13, cy + 0.09, 0.02), sim.turn((0, 0, 0, 1), 0.4))
    view = cell.render_bin('grasp', np.random.default_rng(0))
    cam = cell.cams['grasp']
    level = KG.level_px(cam, view, 'grasp')
    z = KG.surface(cam, view)[..., 2]
    box = view.seg == oid
    top, side = box & (np.abs(z - 0.04) < 0.002), box & (z < 0.035)
    assert side.sum() > 30 and top.sum() > 300                     # the camera sees both
    assert level.any() and (level <= top).all()                    # level px: on the top face only
    assert not (level & side).any()
    assert level.sum() > 0.6 * top.sum()                           # most of it: only the inset is lost


def test_a_level_reading_grasps_a_top_face_where_eq1_prefers_a_side_face(cell):
    """Eq. 1's scores rigged to peak on a side face of a box whose top face is in view: the level
    reading grasps the top face; with faces as objects, at the top face's centre."""
    cell.rebuild([0])
    spec = sim.ObjectSpec((0.08, 0.05, 0.04), 0.1, 0)
    cx, cy = sim.BIN_CENTRES['grasp']
    oid = cell.add_object(spec, (cx + 0.13, cy + 0.09, 0.02), sim.turn((0, 0, 0, 1), 0.4))
    view = cell.render_bin('grasp', np.random.default_rng(0))
    cam, s = cell.cams['grasp'], 8
    z = KG.surface(cam, view)[..., 2]
    ys, xs = np.nonzero((view.seg == oid) & (z < 0.03))
    side_cell = (xs[0] // s, ys[0] // s)
    h, w = view.depth.shape[0] // s, view.depth.shape[1] // s

    def embed_bin(rgb):                   # Eq. 1 = max_c (parts - kit) . goal: one-hot at the side cell
        maps = torch.zeros(len(rgb), 1, h, w)
        maps[0, 0, side_cell[1], side_cell[0]] = 1.0 if len(rgb) == 2 else 0.0
        if len(rgb) == 2:
            maps[0, 0] += 0.01 * torch.from_numpy(view.seg[s // 2::s, s // 2::s] == oid).float()
        return maps
    goal = KT.GoalMaps(view=view, phi_map=torch.ones(1, h, w), phi_query=torch.ones(1, h, w))
    plain = KT.EmbeddingPolicy(embed_bin, None, s).grasp(goal, view, view, None, None)
    assert plain.px == (side_cell[0] * s + s // 2, side_cell[1] * s + s // 2)
    outline = KT.Reading(parts_cam=cam, goal_cam=cell.cams['place'], wrist_cam=cell.wrist_cam)
    assert KT.EmbeddingPolicy(embed_bin, None, s, reading=outline).grasp(goal, view, view, None, None).px == plain.px
    for objects in (False, True):
        r = KT.Reading(parts_cam=cam, goal_cam=cell.cams['place'], wrist_cam=cell.wrist_cam, level=True,
                       objects=objects)
        g = KT.EmbeddingPolicy(embed_bin, None, s, reading=r).grasp(goal, view, view, None, None)
        assert view.seg[g.px[1], g.px[0]] == oid and abs(z[g.px[1], g.px[0]] - 0.04) < 0.002, objects
    centre, _ = cam.project(np.array([cx + 0.13, cy + 0.09, 0.04]))
    assert np.hypot(*(np.array(g.px) - centre)) < 4                # the face's centre, within 4 px


def test_outline_place_lays_the_held_box_on_its_goal_pose(cell):
    """On built scenes, the oracle's grasp and the outline place on its goal face: the yaw within 2 deg of
    the oracle's turn, the suction px within 2 px of the oracle's; the shape reading drops other sizes."""
    pool = textures.texture_pool('val_seen', 50)
    cell.rebuild(list(range(len(pool))))
    dropped = 0
    for episode in range(4):
        scene = KS.build_scene(cell, 'val_seen', list(range(len(pool))), KS.KitSettings(), episode, 'single')
        priv = KT.Privileged(cell=cell, goal=scene.goal, goal_of=scene.goal_of)
        g = KB.oracle_grasp(priv, scene.I_parts)
        oid = int(scene.I_parts.seg[g.px[1], g.px[0]])
        priv.held = held = cell.grasp(oid, cell.pixel_to_world('grasp', scene.I_parts, g.px))
        wrist = cell.render_wrist(held, np.random.default_rng(0))
        labels = KG.faces(KG.level_px(cell.cams['place'], scene.I_goal, 'place'))
        assert labels.max() + 1 == 3                                # one face per goal box
        goal_px, _ = cell.cams['place'].project(np.asarray(scene.goal[scene.goal_of[oid]].pos))
        k = KG.face_at(labels, (int(goal_px[0]), int(goal_px[1])))
        px, yaw = KG.outline_place(cell.cams['place'], scene.I_goal, labels, k,
                                   KG.wrist_footprint(cell.wrist_cam, wrist, cell.wrist_px))
        turn = KB.oracle_turn(priv)
        P = sim.yaw_period(cell.specs[oid].dims, sim.box_up(held.orn)[0])
        assert yaw_diff(yaw, turn, P) < math.radians(2), episode
        assert np.hypot(*(np.array(px) - KB.oracle_place_px(priv, yaw))) <= 2, episode
        # the shape reading: the held box's own goal face fits it; a goal face 2 cm longer or shorter on an edge does not
        fits = KG.fitting_faces(cell.cams['place'], scene.I_goal, labels, KG.wrist_footprint(cell.wrist_cam, wrist,
                                                                                               cell.wrist_px))
        assert fits[k], episode
        long, short, _ = sim.footprint_edges(cell.specs[oid].dims, sim.box_up(held.orn)[0])
        for obj in scene.goal:
            l, s_, _ = sim.footprint_edges(obj.spec.dims, sim.box_up(obj.orn)[0])
            if max(abs(l - long), abs(s_ - short)) > 0.02:
                c, _ = cell.cams['place'].project(np.asarray(obj.pos))
                assert not fits[KG.face_at(labels, (int(c[0]), int(c[1])))], episode
                dropped += 1
    assert dropped > 0                                              # the scenes hold such faces
