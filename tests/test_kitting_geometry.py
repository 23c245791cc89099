"""The depth readings of kitting (kitting_geometry, kitting.Reading), on constructed points and scenes."""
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


def yaw_diff(a, b, period=math.pi):
    return abs((a - b + period / 2) % period - period / 2)


@pytest.mark.parametrize('long, short', [(0.11, 0.04), (0.06, 0.05), (0.05, 0.05), (0.052, 0.048)])
def test_long_edge_yaw_of_rectangles_and_near_squares(long, short):
    period = math.pi / 2 if long - short <= sim.SQUARE_TOL * long else math.pi   # the success test's symmetry
    u, v = np.meshgrid(np.linspace(-long / 2, long / 2, 40), np.linspace(-short / 2, short / 2, 40))
    u, v = u.ravel(), v.ravel()
    for yaw in np.radians([0, 17, 44, 91, 133, 179]):
        c, s = math.cos(yaw), math.sin(yaw)                        # a filled rectangle turned by yaw
        got = KG.long_edge_yaw(np.stack([c * u - s * v, s * u + c * v], 1))
        assert 0 <= got < math.pi
        assert yaw_diff(got, yaw, period) < math.radians(1), (long, short, math.degrees(yaw))


def flood_fill(m):
    """Reference labels: an 8-neighbour flood fill from seeds in row-major order."""
    ref = np.full(m.shape, -1)
    for seed in zip(*np.nonzero(m)):
        stack, n = [seed] if ref[seed] < 0 else [], ref.max() + 1
        while stack:
            y, x = stack.pop()
            if 0 <= y < m.shape[0] and 0 <= x < m.shape[1] and m[y, x] and ref[y, x] < 0:
                ref[y, x] = n
                stack += [(y + dy, x + dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
    return ref


def test_faces_match_a_flood_fill_and_are_scored_and_found_by_px():
    rows = ['.....##', '.......', '##.....', '##.....', '..#....', '......#']   # faces 0, 1 (+ a diagonal), 2
    m = np.array([list(r) for r in rows]) == '#'
    for mask in [m] + [np.random.default_rng(k).random((20, 30)) < 0.45 for k in range(5)]:
        assert (KG.faces(mask) == flood_fill(mask)).all()
    lab = KG.faces(m)
    assert lab.max() == 2 and lab[4, 2] == 1
    S = torch.tensor([[1.0, 3.0], [5.0, 7.0]])                  # 2 x 2 cells of stride 4 over the 6 x 7 px
    assert KG.face_scores(lab, S, 4).tolist() == pytest.approx([3.0, 1.8, 7.0])      # means over px
    assert KG.face_at(lab, (6, 1)) == 0 and KG.face_at(lab, (1, 2)) == 1
    assert KG.face_centre_px(lab, 1) in {(0, 2), (1, 2), (0, 3), (1, 3)}


@pytest.fixture(scope='module')
def cell():
    c = sim.Cell([textures.load_texture(r, 64) for r in textures.texture_pool('val_seen', 50)], 256, 64)
    yield c
    c.close()


def test_level_px_and_a_level_reading_take_a_top_face_where_eq1_prefers_a_side_face(cell):
    cell.rebuild([0])                           # a box off the optical axis: a side face shows too
    top = np.array([*sim.BIN_CENTRES['grasp'][:2], 0.0]) + [0.13, 0.09, 0.04]
    oid = cell.add_object(sim.ObjectSpec((0.08, 0.05, 0.04), 0.1, 0), top - [0, 0, 0.02],
                          sim.turn((0, 0, 0, 1), 0.4))
    view = cell.render_bin('grasp', np.random.default_rng(0))
    cam, s = cell.cams['grasp'], 8
    z = KG.surface(cam, view)[..., 2]
    level = KG.level_px(cam, view, 'grasp')
    on_top, side = (view.seg == oid) & (np.abs(z - 0.04) < 0.002), (view.seg == oid) & (z < 0.035)
    assert side.sum() > 30 and on_top.sum() > 300                        # the camera sees both
    assert (level <= on_top).all() and level.sum() > 0.6 * on_top.sum()  # the top face only, less its inset
    ys, xs = np.nonzero((view.seg == oid) & (z < 0.03))
    side_cell = (xs[0] // s, ys[0] // s)
    h, w = view.depth.shape[0] // s, view.depth.shape[1] // s

    def embed_bin(rgb):                   # Eq. 1 = max_c (parts - kit) . goal: one-hot at the side cell
        maps = torch.zeros(len(rgb), 1, h, w)
        if len(rgb) == 2:
            maps[0, 0, side_cell[1], side_cell[0]] = 1.0
            maps[0, 0] += 0.01 * torch.from_numpy(view.seg[s // 2::s, s // 2::s] == oid).float()
        return maps
    goal = KT.GoalMaps(view=view, phi_map=torch.ones(1, h, w), phi_query=torch.ones(1, h, w))

    def grasp_px(**reading):
        r = KT.Reading(parts_cam=cam, goal_cam=cell.cams['place'], wrist_cam=cell.wrist_cam, **reading)
        return KT.EmbeddingPolicy(embed_bin, None, s, reading=r).grasp(goal, view, view, None, None).px
    plain = KT.EmbeddingPolicy(embed_bin, None, s).grasp(goal, view, view, None, None).px
    assert plain == (side_cell[0] * s + s // 2, side_cell[1] * s + s // 2) and grasp_px() == plain
    for objects in (False, True):
        x, y = grasp_px(level=True, objects=objects)
        assert view.seg[y, x] == oid and abs(z[y, x] - 0.04) < 0.002, objects
    assert np.hypot(*(np.array([x, y]) - cam.project(top)[0])) < 4   # as objects: the face's centre, 4 px


def test_outline_place_lays_the_held_box_on_its_goal_pose(cell):
    """Oracle grasp, outline place: yaw and px within 2 deg / 2 px of the oracle's; the shape reading fits."""
    pool = list(range(50))
    cell.rebuild(pool)
    cam, dropped = cell.cams['place'], 0
    for episode in range(4):
        scene = KS.build_scene(cell, 'val_seen', pool, KS.KitSettings(), episode, 'single')
        priv = KT.Privileged(cell=cell, goal=scene.goal, goal_of=scene.goal_of)
        g = KB.oracle_grasp(priv, scene.I_parts)
        oid = int(scene.I_parts.seg[g.px[1], g.px[0]])
        priv.held = held = cell.grasp(oid, cell.pixel_to_world('grasp', scene.I_parts, g.px))
        I_wrist = cell.render_wrist(held, np.random.default_rng(0))
        wrist = KG.wrist_footprint(cell.wrist_cam, I_wrist, cell.wrist_px)
        labels = KG.faces(KG.level_px(cam, scene.I_goal, 'place'))
        assert labels.max() + 1 == 3                                # one face per goal box
        face_of = lambda pos: KG.face_at(labels, tuple(int(c) for c in cam.project(np.asarray(pos))[0]))
        k = face_of(scene.goal[scene.goal_of[oid]].pos)
        px, yaw = KG.outline_place(cam, scene.I_goal, labels, k, wrist)
        P = sim.yaw_period(cell.specs[oid].dims, sim.box_up(held.orn)[0])
        assert yaw_diff(yaw, KB.oracle_turn(priv), P) < math.radians(2), episode
        assert np.hypot(*(np.array(px) - KB.oracle_place_px(priv, yaw))) <= 2, episode
        # the shape reading: its own goal face fits; a face 2 cm longer or shorter on an edge does not
        fits = KG.fitting_faces(cam, scene.I_goal, labels, wrist)
        assert fits[k], episode
        long, short, _ = sim.footprint_edges(cell.specs[oid].dims, sim.box_up(held.orn)[0])
        for obj in scene.goal:
            l, s_, _ = sim.footprint_edges(obj.spec.dims, sim.box_up(obj.orn)[0])
            if max(abs(l - long), abs(s_ - short)) > 0.02:
                assert not fits[face_of(obj.pos)], episode
                dropped += 1
    assert dropped > 0                                              # the scenes hold such faces
