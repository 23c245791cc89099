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


def rectangle(long, short, yaw, n=40):
    """Filled grid of points (n * n, 2) over a long x short rectangle turned by yaw."""
    u, v = np.meshgrid(np.linspace(-long / 2, long / 2, n), np.linspace(-short / 2, short / 2, n))
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([c * u.ravel() - s * v.ravel(), s * u.ravel() + c * v.ravel()], 1)


def yaw_diff(a, b, period=math.pi):
    return abs((a - b + period / 2) % period - period / 2)


@pytest.mark.parametrize('long, short', [(0.11, 0.04), (0.06, 0.05), (0.05, 0.05), (0.052, 0.048)])
def test_long_edge_yaw_of_rectangles_and_near_squares(long, short):
    period = math.pi / 2 if long - short <= sim.SQUARE_TOL * long else math.pi   # the success test's symmetry
    for yaw in np.radians([0, 17, 44, 91, 133, 179]):
        got = KG.long_edge_yaw(rectangle(long, short, yaw))
        assert 0 <= got < math.pi
        assert yaw_diff(got, yaw, period) < math.radians(1), (long, short, math.degrees(yaw))


def flood_fill(m):
    """Reference labels: an 8-neighbour flood fill from seeds in row-major order."""
    ref, n = np.full(m.shape, -1), 0
    for seed in zip(*np.nonzero(m)):
        if ref[seed] >= 0:
            continue
        stack, ref[seed] = [seed], n
        while stack:
            y, x = stack.pop()
            for v, u in [(y + dy, x + dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]:
                if 0 <= v < m.shape[0] and 0 <= u < m.shape[1] and m[v, u] and ref[v, u] < 0:
                    ref[v, u] = n
                    stack.append((v, u))
        n += 1
    return ref


def test_faces_match_a_flood_fill_and_are_scored_and_found_by_px():
    rows = ['.....##', '.......', '##.....', '##.....', '..#....', '......#']   # faces 0, 1 (+ a diagonal), 2
    m = np.array([list(r) for r in rows]) == '#'
    rng = np.random.default_rng(0)
    for mask in [m] + [rng.random((20, 30)) < 0.45 for _ in range(5)]:
        assert (KG.faces(mask) == flood_fill(mask)).all()
    lab = KG.faces(m)
    assert lab.max() == 2 and lab[4, 2] == 1
    S = torch.tensor([[1.0, 3.0], [5.0, 7.0]])                  # 2 x 2 cells of stride 4 over the 6 x 7 px
    assert KG.face_scores(lab, S, 4).tolist() == pytest.approx([3.0, 1.8, 7.0])      # means over px
    assert KG.face_at(lab, (6, 1)) == 0 and KG.face_at(lab, (1, 2)) == 1
    assert KG.face_centre_px(lab, 1) in {(0, 2), (1, 2), (0, 3), (1, 3)}


@pytest.fixture(scope='module')
def cell():
    pool = textures.texture_pool('val_seen', 50)
    c = sim.Cell([textures.load_texture(r, 64) for r in pool], 256, 64)
    yield c
    c.close()


@pytest.fixture
def side_box(cell):
    """A box off the optical axis, a side face in view -> (its id, I_parts, px heights, its top centre)."""
    cell.rebuild([0])
    top = np.array(sim.BIN_CENTRES['grasp'][:2]) + [0.13, 0.09]
    spec = sim.ObjectSpec((0.08, 0.05, 0.04), 0.1, 0)
    oid = cell.add_object(spec, (*top, 0.02), sim.turn((0, 0, 0, 1), 0.4))
    view = cell.render_bin('grasp', np.random.default_rng(0))
    return oid, view, KG.surface(cell.cams['grasp'], view)[..., 2], np.array([*top, 0.04])


def test_level_px_keep_top_faces_and_drop_side_faces_walls_and_floor(cell, side_box):
    oid, view, z, _ = side_box
    level = KG.level_px(cell.cams['grasp'], view, 'grasp')
    top, side = (view.seg == oid) & (np.abs(z - 0.04) < 0.002), (view.seg == oid) & (z < 0.035)
    assert side.sum() > 30 and top.sum() > 300                     # the camera sees both
    assert (level <= top).all() and level.sum() > 0.6 * top.sum()    # the top face only, less its inset


def test_a_level_reading_grasps_a_top_face_where_eq1_prefers_a_side_face(cell, side_box):
    oid, view, z, top = side_box
    cam, s = cell.cams['grasp'], 8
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
    centre, _ = cam.project(top)
    assert np.hypot(x - centre[0], y - centre[1]) < 4            # as objects: the face's centre, within 4 px


def test_outline_place_lays_the_held_box_on_its_goal_pose(cell):
    """Oracle grasp, outline place: yaw and px within 2 deg / 2 px of the oracle's; the shape reading fits."""
    pool = list(range(len(textures.texture_pool('val_seen', 50))))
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
