"""Kitting (Sec. III): Eq. 1 / Eq. 2, the pose step, the success tests, scenes, readings, runs and replay."""
import colorsys
import itertools
import json
import math
from dataclasses import asdict, replace
from types import SimpleNamespace

import numpy as np
import pybullet as pb
import pytest
import torch
import torch.nn.functional as F

import kitting as KT
import kitting_baselines as KB
import kitting_demo as KD
import kitting_geometry as KG
import kitting_report as KR
import kitting_scenes as KS
import model as M
import offline_eval as OE
import sim
import textures
from conftest import assert_figure  # noqa: E402


def test_eq1_eq2_and_the_one_cell_pose_step_on_known_embeddings_and_against_brute_force():
    S, H, W = 4, 3, 5                           # stride (image px per cell), map size in cells
    FLOOR, A, B, C = torch.eye(4)               # orthogonal: the floor, goal objects A and B, distractor C
    # Goal: A at (1, 2), B at (3, 0); the kit holds B; the parts bin A at (4, 1), the distractor C at (0, 0)
    maps = [FLOOR.view(4, 1, 1).repeat(1, H, W) for _ in range(3)]
    for m, cells in zip(maps, ({(1, 2): A, (3, 0): B}, {(3, 0): B}, {(4, 1): A, (0, 0): C})):
        for (x, y), e in cells.items():
            m[:, y, x] = e
    view = lambda tag: SimpleNamespace(rgb=np.full((H * S, W * S, 3), tag, np.uint8))   # the tag picks a map
    embed_bin = lambda rgb: torch.stack([maps[int(img[0, 0, 0])] for img in rgb])
    policy = KT.EmbeddingPolicy(embed_bin, lambda rgb, px: (A.view(4, 1, 1).repeat(1, 2, 2), A), S)
    goal = policy.read_goal(view(0))
    grasp = policy.grasp(goal, view(2), view(1), None, None)
    assert torch.equal(grasp.phi_kit, maps[1])                        # what place needs of I_kit
    assert grasp.px == (4 * S + S // 2, 1 * S + S // 2)                # on A, not on C or the floor
    # Eq. 1 by hand: at A (A - floor) . A = 1; at C and the floor, 0
    assert grasp.S.shape == (H, W) and grasp.S[1, 4] == 1 and grasp.S[0, 0] == 0 and grasp.S[2, 2] == 0
    place = policy.place(goal, grasp, view(3), (1, 1), None, None)
    assert tuple(M.px_to_cell(np.array(place.px), S)) == (1, 2)      # A's goal cell, not B's
    assert place.yaw == 0                                             # Eq. 2 keeps the grasped yaw
    g = torch.Generator().manual_seed(0)
    D, H2, W2 = 5, 2, 3
    parts, kit, goal = (torch.randn(D, *hw, generator=g) for hw in ((H, W), (H2, W2), (H2, W2)))
    want = [[max(float((parts[:, y, x] - kit[:, i, j]) @ goal[:, i, j]) for i in range(H2) for j in range(W2))
             for x in range(W)] for y in range(H)]
    assert torch.allclose(KT.grasp_map(parts, kit, goal, chunk=5), torch.tensor(want), atol=1e-5)
    w = torch.randn(D, generator=g)
    goal, kit = torch.randn(D, H, W, generator=g), torch.randn(D, H, W, generator=g)
    want = [[float(w @ (goal[:, y, x] - kit[:, y, x])) for x in range(W)] for y in range(H)]
    assert torch.allclose(KT.place_map(w, goal, kit), torch.tensor(want), atol=1e-5)
    phi_wm = torch.randn(D, 5, 5, generator=g)                    # a one-cell template: Eq. 2 at every yaw
    mask = torch.zeros(5, 5, dtype=torch.bool)
    mask[2, 3] = True
    Sp, theta = KT.place_pose_map(phi_wm, mask, (3, 2), goal, kit, scale=0.8, n_theta=36)
    S2 = KT.place_map(phi_wm[:, 2, 3], goal, kit)
    assert Sp.shape == (36, H, W) and theta.shape == (36,)
    assert torch.allclose(Sp, S2.expand(36, H, W), atol=1e-5)
    _, x, y = KT.argmax_pose(Sp)
    assert y * W + x == int(torch.argmax(S2))


@pytest.mark.parametrize('deg', [40, 130, 250])
def test_pose_step_recovers_a_template_turned_counter_clockwise_on_screen(deg):
    # 11 wrist cells of distinct embeddings, asymmetric; the goal holds them turned by deg about (9, 8)
    g = torch.Generator().manual_seed(2)
    D, u_w = 24, (6, 6)
    cells = np.array([(x, 0) for x in range(-1, 6)] + [(0, 1), (0, 2), (0, 3), (-2, -1)])
    emb = F.normalize(torch.randn(len(cells), D, generator=g), dim=1)
    phi_wm, mask = torch.zeros(D, 13, 13), torch.zeros(13, 13, dtype=torch.bool)
    t = np.radians(deg)                                    # counter-clockwise on screen, y down
    turned = np.rint(cells @ np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])).astype(int)
    goal = torch.zeros(D, 18, 20)
    for (dx, dy), (tx, ty), e in zip(cells, turned, emb):
        phi_wm[:, u_w[1] + dy, u_w[0] + dx], mask[u_w[1] + dy, u_w[0] + dx] = e, True
        goal[:, 8 + ty, 9 + tx] = e
    Sp, theta = KT.place_pose_map(phi_wm, mask, u_w, goal, torch.zeros_like(goal), scale=1.0, n_theta=36)
    k, x, y = KT.argmax_pose(Sp)
    assert (x, y) == (9, 8)
    assert abs((np.degrees(float(theta[k])) - deg + 180) % 360 - 180) <= 10     # one angle bin, not -deg


def flat(up, yaw, flip=False):
    """A box with axis `up` vertical (upside down with flip) turned by `yaw` radians."""
    base = pb.getQuaternionFromEuler([[0, math.pi / 2, 0], [math.pi / 2, 0, 0], [0, 0, 0]][up])
    if flip:   # half a turn about another box axis: the same footprint, upside down
        _, base = pb.multiplyTransforms([0, 0, 0], base, [0, 0, 0],
                                        pb.getQuaternionFromAxisAngle(np.eye(3)[(up + 1) % 3], np.pi))
    return sim.turn(base, yaw)


def tilted(orn, deg):
    """`orn` tilted by `deg` about world x."""
    return tuple(pb.multiplyTransforms([0, 0, 0], pb.getQuaternionFromEuler([np.radians(deg), 0, 0]),
                                       [0, 0, 0], orn)[1])


BOX, SQUARE = (0.10, 0.05, 0.03), (0.08, 0.075, 0.03)      # footprint edges 50% apart / within 10%
NEAR = (0.10, 0.049, 0.05)                  # faces on axes 1, 2 1 mm apart: one face, its yaw the long edge's
G_POS, G_ORN = (0.3, 0.0, 0.015), flat(2, 0.4)   # kitted: the pose, at the goal height (1 cm), tilt <= 15 deg


@pytest.mark.parametrize('pos, orn, dims, want', [
    (G_POS, G_ORN, BOX, dict(pose_ok=True, pos_ok=True, face_ok=True, yaw_err=0, err_m=0, kitted=True,
                             kitted_strict=True, dz_m=0, tilt_deg=0)),
    ((0.3, 0.035, 0.015), G_ORN, BOX, dict(pos_ok=False, pose_ok=False, face_ok=True)),         # 3.5 cm off
    (G_POS, flat(2, 0.4 - np.radians(18)), BOX, dict(pos_ok=True, pose_ok=False, yaw_err=np.radians(18))),
    (G_POS, flat(2, 0.4 + np.pi + np.radians(5)), BOX, dict(pose_ok=True, yaw_err=np.radians(5))),
    (G_POS, flat(2, 0.4 + np.pi / 2), BOX, dict(pose_ok=False)),                # a quarter turn: not square
    (G_POS, flat(2, 0.4 + np.pi / 2), SQUARE, dict(pose_ok=True)),              # a quarter turn: square
    (G_POS, flat(2, 0.4, flip=True), BOX, dict(pose_ok=True)),                  # the opposite face
    (G_POS, flat(0, 0.4), BOX, dict(pos_ok=True, face_ok=False, pose_ok=False, yaw_err=None)),
    (G_POS, flat(1, 0.4 + np.radians(3)), NEAR, dict(face_ok=True, pose_ok=True, yaw_err=np.radians(3))),
    (G_POS, flat(1, 0.4 + np.pi / 2), NEAR, dict(pose_ok=False)),
    ((0.3, 0.0, 0.055), G_ORN, BOX, dict(pose_ok=True, kitted=False, dz_m=0.04)),   # on top of a 4 cm box
    ((0.3, 0.0, 0.023), G_ORN, BOX, dict(kitted=True)),                             # 8 mm high
    (G_POS, tilted(G_ORN, 30), BOX, dict(tilt_deg=30, face_ok=False, pose_ok=False, kitted=False)),
    (G_POS, tilted(G_ORN, 10), BOX, dict(kitted=True)),
    ((0.315, 0.0, 0.015), G_ORN, BOX, dict(kitted=True, kitted_strict=False)),      # 1.5 cm: not ravens' 1 cm
])
def test_pose_check_thresholds_symmetry_face_and_height(pos, orn, dims, want):
    c = KS.pose_check(pos, orn, G_POS, G_ORN, dims)
    assert {k: c[k] for k in want} == pytest.approx(want, abs=1e-5)


def test_one_face_for_footprints_a_millimetre_apart_at_its_own_resting_height():
    assert sim.same_face(NEAR, 1, 2) and not sim.same_face(NEAR, 0, 2) and not sim.same_face(BOX, 1, 2)
    c = KS.pose_check((0.3, 0.0, 0.0245), flat(1, 0.4), (0.3, 0.0, 0.025), flat(2, 0.4), NEAR)
    assert c['kitted'] and abs(c['dz_m']) < 1e-9
    assert sim.box_up(tilted(G_ORN, 30))[0] == 2                # 30 deg of tilt: the goal's axis is still up


STEP = dict(grasp_px=[0, 0], picked=1, picked_goal=0, pick_ok=True, top_grasp=True, place_ok=True,
            face_ok=True, pose_ok=True, kitted=True)


def records(single_ok, kits):
    """One condition's records: single scenes kitted or not; kits as (err m, pose ok, kitted) per goal box."""
    def rec(e, proto, n_pre, **kw):
        return KT.EpisodeRecord(episode=e, protocol=proto, seed=[0, e], texture_seed=[1, e], n_pre=n_pre,
                                pre_kitted=[], scene_tries=1, goal=[], **kw)
    oks = lambda ok: dict.fromkeys(('pick_ok', 'place_ok', 'face_ok', 'pose_ok', 'kitted'), ok)
    single = [rec(e, 'single', e % 3, steps=[KT.StepRecord(**{**STEP, **oks(ok)})])
              for e, ok in enumerate(single_ok)]
    multi = []
    for e, boxes in enumerate(kits):
        err, pose, kitted = (list(col) for col in zip(*boxes))
        picks = [KT.StepRecord(grasp_px=[0, 0], picked=2, picked_goal=-1)]       # one distractor pick
        multi.append(rec(e, 'multi', 0, final_err_m=err, final_pose_ok=pose, final_kitted=kitted,
                         objects=len(boxes), objects_pose_ok=sum(pose), objects_kitted=sum(kitted),
                         kit_done=all(kitted), steps=picks))
    return single, multi


def test_failure_modes_paired_test_against_the_paper_row_and_the_failure_budget_by_hand():
    mode = lambda **kw: KR.failure_mode(KT.StepRecord(**{**STEP, **kw}))
    assert mode() == 'success' and mode(kitted=False) == 'not at its height'
    assert mode(pose_ok=False) == 'wrong yaw'
    assert mode(face_ok=False, pose_ok=False, top_grasp=False) == 'wrong face: side face grasped'
    assert mode(face_ok=False, pose_ok=False) == 'wrong face: top face grasped'
    assert mode(place_ok=False, face_ok=False, pose_ok=False) == 'right object, wrong place'
    assert mode(pick_ok=False) == 'wrong object'
    # 10 scenes: 6 won, 1 lost against the paper's row (McNemar, 7 discordant: p = 2 * 8 / 2^7); the kits tie
    base = [True, True, False, False, False, False, False, False, True, False]
    new = [True, False, True, True, True, True, True, True, True, False]
    ok, bad, gone, high = (0.01, True, True), (0.05, False, False), (None, False, False), (0.01, True, False)
    kits = [[ok, ok, ok], [ok, bad, gone], [ok, high, ok]]
    got = {'learned_objects_val_unseen': dict(zip(('single', 'multi'), records(new, kits))),
           'learned_eq2_val_unseen': dict(zip(('single', 'multi'), records(base, kits)))}
    cond = lambda method, split='val_unseen': (f'{method}_{split}', method, None, split)
    conditions = (cond('learned_objects'), cond('learned_eq2'))
    paired = KR.paired_against(got, lambda n: KD.paper_row(n, conditions))
    assert list(paired) == ['learned_objects_val_unseen']
    row = paired['learned_objects_val_unseen']
    assert row['base'] == 'learned_eq2_val_unseen'
    assert (row['kitted']['better'], row['kitted']['worse']) == (6, 1)
    assert row['kitted']['diff_pp'] == pytest.approx(50.0) and row['kitted']['p'] == pytest.approx(0.125)
    assert row['kit_done']['diff_pp'] == 0 and row['kit_done']['p'] == 1.0
    single, multi = records(new, kits)
    multi[0].steps.append(KT.StepRecord(grasp_px=[0, 0], picked=2, picked_goal=-1, undo=True))   # its undo
    s = KR.summarise(single, multi, tol=0.03)
    assert s['multi_left'] == {'kitted': 6, 'not in the kit': 1, 'in the kit, wrong face or yaw': 0,
                               'in the kit at its pose, not at its height': 1, 'in the kit, wrong place': 1}
    assert s['multi_kit_done']['k'] == 1 and s['multi_kit_pose']['k'] == 2    # a box on a box: a pose, no kit
    assert s['multi_distractor_picks'] == 3 and s['multi_empty_picks'] == 0 and s['multi_undos'] == 1
    # n_pre 0, 1, 2: episodes 0, 3, 6, 9 / 1, 4, 7 / 2, 5, 8
    assert {k: v['kitted']['k'] for k, v in s['by_n_pre'].items()} == {0: 3, 1: 2, 2: 3}
    floors = conditions + (cond('colour_objects'), cond('colour_objects', 'val_seen'))
    assert KD.paper_row('learned_objects_val_unseen', floors, 'colour') == 'colour_objects_val_unseen'
    assert KD.paper_row('colour_objects_val_unseen', floors, 'colour') is None
    assert KD.paper_row('learned_eq2_val_unseen', floors, 'colour') is None
    assert KD.paper_row('learned_objects_val_unseen', floors, 'untrained') is None
    assert KD.paper_row('colour_objects_val_unseen', floors) is None        # no colour_eq2 among them
    table = KR.budget_table({'learned_objects_val_unseen': s}, paired, {'colour': {}})
    assert ('| learned_objects_val_unseen | +50 (p = 0.12) | +0 (p = 1) | - | 6 | 1 | 0 | 1 | 1 | 3 | 0 | 1 '
            '| 75 | 67 | 100 |') in table


@pytest.fixture
def cell(request):
    """A Cell (image px, wrist px: 64, 32 or the test's parameter), closed after its test: one per process."""
    pool = textures.texture_pool('val_seen', 50)
    c = sim.Cell([textures.load_texture(r, 32) for r in pool], *getattr(request, 'param', (64, 32)))
    yield c
    c.close()


TEX = list(range(50))
THREE = KS.KitSettings(n_goal_boxes=3, n_distractors=3)


def test_scenes_show_goal_faces_as_in_the_parts_bin_share_layouts_and_bound_their_retries(cell, monkeypatch):
    for episode in range(3):                                   # n_pre = 0, 1, 2 goal boxes already kitted
        scene = KS.build_scene(cell, 'val_seen', TEX, THREE, episode, 'single')
        assert scene.n_pre == episode and len(scene.pre_kitted) == episode
        assert sorted(scene.goal_of.values()) == [0, 1, 2]
        for oid, g in scene.goal_of.items():
            goal = scene.goal[g]
            up, sign = sim.box_up(goal.orn)
            assert abs(sim.rotation_matrix(goal.orn)[2, up] - sign) < 1e-6            # laid exactly level
            assert abs(goal.pos[2] - goal.spec.dims[up] / 2) < 1e-9 and cell.specs[oid] == goal.spec
            pos, orn = cell.pose(oid)
            if g in scene.pre_kitted:                                                       # at its goal pose
                assert np.allclose(pos, goal.pos)
                assert KS.pose_check(pos, orn, goal.pos, goal.orn, goal.spec.dims)['pose_ok']
            else:                                                           # in the parts bin, the face up
                assert cell.in_bin(oid, 'grasp') and sim.box_up(orn) == (up, sign)
        assert len(np.unique(scene.I_goal.seg[scene.I_goal.seg >= 0])) == 3              # all three in I_goal
        tex = [spec.texture for spec, _, _ in scene.start]
        assert len(set(tex)) == len(tex)                        # distractors share no goal's or each other's
        assert len(scene.start) == len(cell.objects)            # the cell is in the start state
    s = KS.KitSettings(n_goal_boxes=2, n_distractors=2)
    seen = KS.build_scene(cell, 'val_seen', TEX[:25], s, 3, 'single')
    unseen = KS.build_scene(cell, 'val_unseen', TEX[25:], s, 3, 'single')
    assert seen.seed == unseen.seed and seen.texture_seed != unseen.texture_seed
    layout = lambda sc: [(o.spec.dims, o.pos, o.orn) for o in sc.goal]
    assert layout(seen) == layout(unseen)
    assert {o.spec.texture for o in seen.goal} <= set(TEX[:25])
    assert {o.spec.texture for o in unseen.goal} <= set(TEX[25:])
    monkeypatch.setattr(KS, 'GOAL_TRIES', 0)                  # no goal layout ever fits
    monkeypatch.setattr(KS, 'SCENE_TRIES', 2)
    msg = r'no goal scene for episode 0 \(multi\): in 2 drops of 3 goal boxes \+ 3 distractors'
    with pytest.raises(KS.InputError, match=msg + '.*Use a smaller --goal-boxes or --distractors'):
        KS.build_scene(cell, 'val_seen', TEX, THREE, 0, 'multi')


def test_kit_done_fails_on_constructed_failures(cell):
    scene = KS.build_scene(cell, 'val_seen', TEX, THREE, 0, 'multi')
    rec, views = KT.run_episode(cell, KB.OraclePolicy(), scene, THREE)
    assert rec.objects_kitted == 3 and len(rec.steps) == 3 and rec.stopped and rec.strays == 0
    assert rec.kit_done and rec.kit_done_strict and KS.kit_scores(cell, scene, THREE.tol)['kit_done']
    for st in rec.steps:            # the top face, the exact yaw, the centre on the goal centre
        assert st.pick_ok and st.top_grasp and st.kitted and st.place_err_m < 0.006 and st.yaw_err_deg < 2
    assert views.after is not None                   # the kit after a step that another step follows
    done = {o: cell.pose(o) for o in cell.objects}
    goal_box = next(o for o, g in scene.goal_of.items() if g == 0)
    stray = next(o for o in cell.objects if o not in scene.goal_of and cell.in_bin(o, 'grasp'))
    goal, stray_orn = scene.goal[0], sim.level(done[stray][1])
    stray_h = cell.specs[stray].dims[sim.box_up(stray_orn)[0]]
    cx, cy = sim.BIN_CENTRES['place']
    corners = [(cx + sx * 0.15, cy + sy * 0.1) for sx in (-1, 1) for sy in (-1, 1)]
    far = max(corners, key=lambda q: min(math.dist(q, g.pos[:2]) for g in scene.goal))
    failures = [   # (poses set, objects kitted, strays); the tilted box is read at once, before it falls
        ({stray: ((*goal.pos[:2], stray_h / 2), stray_orn),                    # the goal box on a distractor
          goal_box: ((*goal.pos[:2], goal.pos[2] + stray_h), goal.orn)}, 2, 1),
        ({stray: ((*far, stray_h / 2), stray_orn)}, 3, 1),                     # a stray in the kit's corner
        ({goal_box: (goal.pos, tilted(goal.orn, 30))}, 2, 0)]
    for poses, kitted, strays in failures:
        for o, pose in poses.items():
            cell.set_pose(o, *pose)
        got = KS.kit_scores(cell, scene, THREE.tol)
        assert (got['objects_kitted'], got['strays']) == (kitted, strays), poses
        assert not got['kit_done'] and not got['kit_done_strict'], poses
        if len(poses) == 2:                                                    # on the distractor: a pose
            c = KS.object_pose_check(cell, goal_box, goal, THREE.tol)
            assert c['pose_ok'] and abs(c['dz_m'] - stray_h) < 1e-6 and not c['kitted'], c
        for o, (pos, orn) in done.items():
            cell.set_pose(o, pos, orn)
    assert KS.kit_scores(cell, scene, THREE.tol)['kit_done']                 # the kit as the oracle left it


def test_colour_match_picks_table1s_colour_match_cell(cell):
    scene = KS.build_scene(cell, 'val_seen', TEX, THREE, 1, 'multi')
    oid = next(iter(scene.goal_of))
    ys, xs = np.nonzero(scene.I_parts.seg == oid)
    held = cell.grasp(oid, cell.pixel_to_world('grasp', scene.I_parts, (xs[len(xs) // 2], ys[len(xs) // 2])))
    I_wrist = cell.render_wrist(held, np.random.default_rng(0))
    samples = dict(grasp_rgb=scene.I_parts.rgb[None], place_rgb=scene.I_goal.rgb[None],
                   wrist_rgb=I_wrist.rgb[None], wrist_px=np.array([cell.wrist_px]))
    for space in ('rgb',) + OE.NORMALISED:                  # each of Table 1's colour spaces and patch pairs
        for pw, pb_ in OE.COLOUR_PATCHES:
            want = OE.colour_match_px(samples, 4, pw, pb_, space=space)
            embed_bin, embed_goal, embed_wrist = KB.colour_embedders(4, f'{space}:{pw}x{pb_}')
            phi_w = embed_wrist(I_wrist.rgb, cell.wrist_px)[1]
            for img, w in zip((scene.I_parts, scene.I_goal), want):
                got = M.cell_to_px(OE.argmax_cell(phi_w[None], embed_bin(img.rgb[None])), 4)
                assert torch.equal(got, w), (space, pw, pb_)
    q, m = embed_goal(scene.I_goal.rgb[None])[0].flatten(1), embed_bin(scene.I_goal.rgb[None])[0].flatten(1)
    assert torch.allclose((q * m).sum(0), torch.zeros(q.shape[1]), atol=1e-6)  # a colour's distance to itself


def test_place_point_is_on_the_goal_box_top_not_the_floor(cell):
    """The place px goes to the world through I_goal's depth; the floor's would miss by r h / (H - h)."""
    cell.rebuild()
    cx, cy = sim.BIN_CENTRES['place']
    h, top = 0.05, np.array([cx + 0.12, cy + 0.08, 0.05])
    cell.add_object(sim.ObjectSpec((0.08, 0.06, h), 0.1, 0), top - [0, 0, h / 2])
    I_goal = cell.render_bin('place', np.random.default_rng(0))
    px = tuple(int(round(c)) for c in cell.cams['place'].project(top)[0])
    pt = KT.place_point(cell, I_goal, px)
    metres_per_px = sim.CAM_VIEW[0] / cell.cams['place'].W
    assert abs(pt[2] - h) < 1e-3 and np.abs(pt[:2] - top[:2]).max() < metres_per_px
    floor = cell.cams['place'].back_project(np.array(px, float), sim.CAM_HEIGHT)     # the kit's depth there
    r, R = math.hypot(*(top[:2] - [cx, cy])), math.hypot(*(floor[:2] - [cx, cy]))
    assert abs(R - r * sim.CAM_HEIGHT / (sim.CAM_HEIGHT - h)) < metres_per_px


@pytest.mark.parametrize('cell', [(128, 64)], indirect=True)
def test_tool_yaw_turns_the_box_as_the_pose_step_reads_it(cell):
    """A long box placed with the tool's yaw +40 deg: the pose step reads 40 from its wrist image, not 140."""
    cell.rebuild()
    dims = (0.10, 0.04, 0.03)
    oid = cell.add_object(sim.ObjectSpec(dims, 0.1, 0), (-0.3, 0.0, 0.016), flat(2, 0.3))
    cell.settle()
    held = cell.grasp(oid, cell.to_world(oid, [0.02, 0.0, 0.015]))          # the top face, off centre
    light = lambda: np.random.default_rng(0)                               # one light for every image
    I_wrist, I_kit = cell.render_wrist(held, light()), cell.render_bin('place', light())
    cell.place(held, (0.31, 0.02), yaw=np.radians(40))
    wrap = lambda deg, period: (deg + period / 2) % period - period / 2
    turned = np.degrees(sim.box_up_yaw(cell.pose(oid)[1], dims)[1] - sim.box_up_yaw(held.orn, dims)[1])
    assert abs(wrap(turned - 40, 360)) < 2                                  # counter-clockwise from above
    policy = KB.colour_policy(4, '4x4', KT.PoseStep(cell.cams['place'], cell.wrist_cam))
    grasp = KT.Grasp((0, 0), None, policy.embed_bin(I_kit.rgb[None])[0])
    goal = policy.read_goal(cell.render_bin('place', light()))
    choice = policy.place(goal, grasp, I_wrist, cell.wrist_px, None, None)
    assert abs(wrap(np.degrees(choice.yaw) - 40, 180)) <= 10
    grasp_px, _ = cell.cams['place'].project(cell.to_world(oid, held.local_point))
    assert np.abs(np.array(choice.px) - grasp_px).max() <= 6                # within ~1.5 cells


def stop_after(n=None):
    """The oracle that stops after n steps (None: never; then it grasps at px (0, 0), off every box)."""
    def grasp(goal, I_parts, I_kit, rng, priv):
        if n is not None and next(goal) > n:
            return None
        return KB.oracle_grasp(priv, I_parts) or KT.Grasp((0, 0))
    place = KB.OraclePolicy().place
    return SimpleNamespace(read_goal=lambda I_goal: itertools.count(1), grasp=grasp, place=place)


def test_an_episode_ends_by_the_policys_word_or_the_step_limit_only(cell):
    s = KS.KitSettings(n_goal_boxes=3, n_distractors=0)
    scene = KS.build_scene(cell, 'val_seen', TEX, s, 0, 'multi')
    rec, _ = KT.run_episode(cell, stop_after(), scene, s)                       # goal boxes + 2 steps
    assert len(rec.steps) == 5 and not rec.stopped and not cell.objects_in('grasp')
    assert rec.kit_done and [st.picked for st in rec.steps[3:]] == [-1, -1]     # grasps that move nothing
    rec, _ = KT.run_episode(cell, stop_after(2), scene, s)
    assert len(rec.steps) == 2 and rec.stopped and rec.objects_kitted == 2 and not rec.kit_done
    single = KS.build_scene(cell, 'val_seen', TEX, s, 0, 'single')
    rec, first = KT.run_episode(cell, stop_after(0), single, s, figure=True)
    assert rec.steps == [] and rec.stopped and first is None
    assert KR.summarise([rec], [], 0.03)['failures']['stopped'] == 1          # a single scene's failure


@pytest.fixture
def hue_cell():
    """A Cell of 6 flat, saturated textures, one a box: the colour match tells every box apart."""
    tex = [np.full((16, 16, 3), np.array(colorsys.hsv_to_rgb(k / 6, 0.9, 0.9)) * 255, np.uint8)
           for k in range(6)]
    c = sim.Cell(tex, 128, 64)
    yield c
    c.close()


def reading_policy(cell, rule, tau=KT.STOP_TAU):
    """The colour match (grey-world chromaticity, 4 x 4 px, stride 4) with kitting_demo's READINGS[rule]."""
    r = KT.Reading(parts_cam=cell.cams['grasp'], goal_cam=cell.cams['place'], wrist_cam=cell.wrist_cam,
                   tau=tau, **KD.READINGS[rule])
    return KB.colour_policy(4, 'greyworld_chroma:4x4', reading=r)


def bins_now(cell, t):
    """I_parts and I_kit of the cell as it stands, in lights of their own."""
    light = lambda k: np.random.default_rng([t, k])
    return cell.render_bin('grasp', light(0)), cell.render_bin('place', light(1))


def test_the_stop_rule_goes_on_in_a_fresh_scene_and_stops_on_a_done_kit_and_an_empty_parts_bin(hue_cell):
    cell = hue_cell
    stop, objects = reading_policy(cell, 'stop'), reading_policy(cell, 'objects')
    for episode in range(3):
        scene = KS.build_scene(cell, 'val_seen', list(range(6)), KS.KitSettings(), episode, 'multi')
        goal = stop.read_goal(scene.I_goal)
        assert goal.scale > 0
        fresh = scene.I_parts, scene.I_kit
        assert stop.grasp(goal, *fresh, None, None) is not None                # goal boxes to move
        assert reading_policy(cell, 'stop', tau=10).grasp(goal, *fresh, None, None) is None
        assert KT.run_episode(cell, KB.OraclePolicy(), scene, KS.KitSettings())[0].kit_done
        I_parts, I_kit = bins_now(cell, episode)             # the kit as the goal shows it, distractors left
        assert stop.grasp(goal, I_parts, I_kit, None, None) is None, episode
        assert objects.grasp(objects.read_goal(scene.I_goal), I_parts, I_kit, None, None) is not None
    for oid in cell.objects_in('grasp'):
        cell.remove_object(oid)
    I_parts, I_kit = bins_now(cell, 9)
    assert not KG.level_px(cell.cams['grasp'], I_parts, 'grasp').any()     # nothing above the floor
    assert reading_policy(cell, 'stop', tau=0).grasp(goal, I_parts, I_kit, None, None) is None
    assert objects.grasp(goal, I_parts, I_kit, None, None) is not None     # without the stop: Eq. 1's argmax


def test_a_covered_goal_face_is_not_chosen_again(hue_cell):
    """Eq. 2 rigged to peak on the covered goal face: the cover reading takes the next; all covered: stop."""
    cell, s = hue_cell, KS.KitSettings()
    scene = KS.build_scene(cell, 'val_seen', list(range(6)), s, 0, 'multi')
    cover = reading_policy(cell, 'cover')
    goal, cam = cover.read_goal(scene.I_goal), cell.cams['place']
    n = int(goal.faces.max()) + 1
    assert n == 3 and not KG.covered_faces(cam, scene.I_goal, goal.faces, scene.I_kit).any()   # the empty kit
    priv = KT.Privileged(cell=cell, goal=scene.goal, goal_of=scene.goal_of)
    step, _ = KT.kitting_step(cell, KB.OraclePolicy(), priv, None, scene.I_goal, scene.I_parts, scene.I_kit,
                              None, np.random.default_rng(0))
    (x, y), _ = cam.project(np.asarray(scene.goal[step.picked_goal].pos) * [1, 1, 2])   # its goal box's top
    k0 = KG.face_at(goal.faces, (int(x), int(y)))
    covered = cover.grasp(goal, *bins_now(cell, 1), None, None).covered        # what place reads of I_kit
    assert covered.tolist() == [k == k0 for k in range(n)]
    S2 = torch.zeros(goal.phi_map.shape[1:])                                   # (h, w) Eq. 2, rigged
    for k, v in ((k0, 1.0), ((k0 + 1) % n, 0.5)):
        ys, xs = np.nonzero(goal.faces == k)
        S2[ys // 4, xs // 4] = v
    px2 = KT.argmax_px(S2, 4)
    no_shape = replace(cover.reading, shape=False)
    grasp = KT.Grasp(px2, covered=covered)
    assert KT.goal_face(replace(no_shape, cover=False), goal, grasp, S2, px2, None, 4) == k0
    assert KT.goal_face(no_shape, goal, grasp, S2, px2, None, 4) == (k0 + 1) % n
    KT.run_episode(cell, KB.OraclePolicy(), scene, s)
    assert cover.grasp(goal, *bins_now(cell, 2), None, None) is None           # every goal face covered: done
    every = KT.Grasp(px2, covered=np.ones(n, bool))
    assert KT.goal_face(no_shape, goal, every, S2, px2, None, 4) == k0         # then a choice among all faces


def placed_by_undo_policy(cell, episode, goal_box):
    """The undo policy places a goal box or a distractor it was handed; -> (..., its match in I_kit after)."""
    scene = KS.build_scene(cell, 'val_seen', list(range(6)), KS.KitSettings(), episode, 'multi')
    oid = next(o for o in cell.objects_in('grasp') if (o in scene.goal_of) == goal_box)
    undo = reading_policy(cell, 'undo')
    goal = undo.read_goal(scene.I_goal)
    priv = KT.Privileged(cell=cell, goal=scene.goal, goal_of=scene.goal_of)
    grasp_it = lambda goal, I_parts, I_kit, rng, priv: KT.Grasp(KB.top_face_px(cell, I_parts, oid), None,
                                                                undo.embed_bin(I_kit.rgb[None])[0])
    policy = SimpleNamespace(grasp=grasp_it, place=undo.place)
    step, _ = KT.kitting_step(cell, policy, priv, goal, scene.I_goal, scene.I_parts, scene.I_kit, None,
                              np.random.default_rng(0))
    assert step.picked == oid and cell.in_bin(oid, 'place') and goal.placed is not None
    I_parts, I_kit = bins_now(cell, 1)
    floor = KG.floor_px(cell.cams['place'], goal.view, 'place')
    phi_kit = undo.embed_bin(I_kit.rgb[None])[0]
    match = KG.place_match(goal.faces, goal.placed[1], phi_kit, goal.phi_map, floor, 4)
    return scene, oid, undo, goal, priv, I_parts, I_kit, match


def test_the_undo_rule_keeps_a_good_place_and_returns_a_distractor_not_to_pick_it_again(hue_cell):
    cell = hue_cell
    scene, g, undo, goal, _, I_parts, I_kit, match = placed_by_undo_policy(cell, 0, goal_box=True)
    assert KS.object_pose_check(cell, g, scene.goal[scene.goal_of[g]], KS.KitSettings().tol)['kitted']
    assert match > 0.8                                                 # a goal box matches its own face
    grasp = undo.grasp(goal, I_parts, I_kit, None, None)
    assert grasp.undo is None and goal.placed is None and goal.undone == []
    assert I_parts.seg[grasp.px[1], grasp.px[0]] in scene.goal_of      # no undo: a grasp in the parts bin
    scene, d, undo, goal, priv, I_parts, I_kit, match = placed_by_undo_policy(cell, 2, goal_box=False)
    assert match < KT.UNDO_TAU                                         # a distractor matches it weakly
    step, _ = KT.kitting_step(cell, undo, priv, goal, scene.I_goal, I_parts, I_kit, None,
                              np.random.default_rng(1))
    assert step.undo and step.picked == d and not step.pick_ok
    assert I_kit.seg[step.grasp_px[1], step.grasp_px[0]] == d                    # its px in I_kit
    assert KG.floor_px(cell.cams['grasp'], I_parts, 'grasp')[step.place_px[1], step.place_px[0]]
    assert cell.in_bin(d, 'grasp') and not cell.objects_in('place')
    assert goal.placed is None and len(goal.undone) == 1
    # Eq. 1 rigged to peak on its parts faces picks it without the undo's memory, the best other face with it
    I_parts, I_kit = bins_now(cell, 2)
    labels = KG.faces(KG.level_px(cell.cams['grasp'], I_parts, 'grasp'))
    ys, xs = np.nonzero(np.isin(labels, np.unique(labels[(I_parts.seg == d) & (labels >= 0)])))
    S = torch.zeros(goal.phi_map.shape[1:])                                    # (h, w) Eq. 1, rigged
    S[ys // 4, xs // 4] = 1.0
    phi_parts = undo.embed_bin(I_parts.rgb[None])[0]
    r = replace(undo.reading, tau=0)
    x, y = KT.grasp_reading(r, replace(goal, undone=[]), I_parts, S, 4, phi_parts)
    assert I_parts.seg[y, x] == d
    x, y = KT.grasp_reading(r, goal, I_parts, S, 4, phi_parts)
    assert I_parts.seg[y, x] != d and I_parts.seg[y, x] in scene.goal_of
    x, y = undo.grasp(goal, I_parts, I_kit, None, None).px
    assert I_parts.seg[y, x] in scene.goal_of


def test_a_run_writes_figures_and_metrics_replays_and_is_the_same_in_two_processes(tmp_path):
    torch.manual_seed(0)
    cfg = M.model_config('tiny')           # 32 x 24 bins, 16 x 16 wrist, stride 4, D = 8
    ckpt = {'model': M.PixelEmbedder(cfg).state_dict(), 'model_config': asdict(cfg), 'config': {}, 'step': 0}
    torch.save(ckpt, tmp_path / 'ckpt.pt')
    def run(name, *extra):
        KD.main(['--run', str(tmp_path / 'ckpt.pt'), '--out', str(tmp_path / name), '--splits', 'val_seen',
                 '--goal-boxes', '2', '--distractors', '2', '--texture-size', '32', '--quiet', *extra])
        return json.load(open(tmp_path / name / 'kitting.json'))
    methods = ['learned_eq2', 'learned_yaw', 'oracle', 'random', 'colour_eq2']
    out, res = tmp_path / 'a', run('a', '--episodes', '2', '--fig-rows', '1', '--methods', *methods)
    for name in ['kitting_failures'] + [f'fig2_{m}_val_seen' for m in methods if m != 'random']:
        assert_figure(out / f'{name}.png')
    assert not [f for f in out.iterdir() if f.name.startswith('.')]          # no temp files left
    r = res['results']
    assert set(r) == {f'{m}_val_seen' for m in methods}
    assert res['config']['colour_patch'] == KB.COLOUR_PATCH
    assert res['config']['colour_patch_source'] == 'default'
    s = r['learned_yaw_val_seen']['summary']
    assert s['pick']['n'] == 2 and s['multi_kit_done']['n'] == 2 and s['multi_object_kitted']['n'] == 4
    assert sum(s['failures'].values()) == 2 and set(s['failures']) == set(KR.FAILURES)
    assert set(s) >= {'pick', 'place', 'pose', 'kitted', 'multi_kit_done', 'multi_kit_done_strict',
                      'multi_strays_mean'} and set(s['kitted']) >= {'p', 'lo', 'hi'}
    assert all(st['yaw'] == 0 for e in r['learned_eq2_val_seen']['single'] for st in e['steps']
               if st['place_px'] is not None)                                  # Eq. 2: no turn
    table = (out / 'kitting.md').read_text()
    assert '| learned_yaw_val_seen |' in table and '15 deg' in table
    o = r['oracle_val_seen']['summary']                  # the upper bound, on 32 x 24 px images
    assert o['pick']['p'] == 1 and o['kitted']['p'] == 1 and o['multi_kit_done']['p'] == 1
    # Replay: episode 1 alone; 2 workers, other methods, no Fig. 2 (drawn from the records): the same records
    res1 = run('b', '--episodes', '1', '--first-episode', '1', '--fig-rows', '0', '--methods', 'learned_yaw')
    res2 = run('c', '--episodes', '2', '--workers', '2', '--fig-rows', '0', '--methods', 'learned_yaw',
               'oracle')
    for proto in ('single', 'multi'):                    # the same scenes for every method
        goals = lambda cond: [e['goal'] for e in r[cond][proto]]
        assert goals('learned_yaw_val_seen') == goals('random_val_seen')
        assert res1['results']['learned_yaw_val_seen'][proto][0] == r['learned_yaw_val_seen'][proto][1]
        for cond in ('learned_yaw_val_seen', 'oracle_val_seen'):
            assert res2['results'][cond][proto] == r[cond][proto]


def test_val_train_floor_from_the_runs_offline_eval(tmp_path):
    ckpt, path = str(tmp_path / 'ckpt.pt'), tmp_path / 'offline_eval.json'
    assert KB.val_train_floor(ckpt) is None                    # no offline_eval.json
    acc = lambda pairs: {k: {'grasp': 0.0, 'place': 0.0, 'mean': v} for k, v in pairs}
    floors = {'colour': acc((('1x1', 0.70), ('8x4', 0.78), ('16x8', 0.78))),
              'greyworld_chroma': acc((('1x1', 0.80), ('8x4', 0.75))), 'histogram': acc((('rgb:8x8', 0.9),))}
    splits = {'val_train': {'floors': floors}, 'val_unseen': {'floors': {'colour': {}}}}
    path.write_text(json.dumps({'splits': splits}))
    # the strongest colour match on Val Train, at its own patch pair; the histogram match is no colour match
    assert KB.val_train_floor(ckpt) == 'greyworld_chroma:1x1'
    del floors['greyworld_chroma']
    path.write_text(json.dumps({'splits': {'val_train': {'floors': floors}}}))
    assert KB.val_train_floor(ckpt) == 'rgb:8x4'               # util.best_key: a tie goes high
    assert KB.colour_floor('8x4') == ('rgb', 8, 4) and KB.colour_floor('greyworld:1x1') == ('greyworld', 1, 1)


@pytest.mark.parametrize('flag, value, allowed', [
    ('--seed', '-3', 'an integer >= 0 and <= 1000000000'), ('--workers', '0', 'an integer >= 1 and <= 64'),
    ('--first-episode', '-3', 'an integer >= 0'), ('--episodes', '0', 'an integer >= 1 and <= 100000'),
    ('--image-size', '50', 'a multiple of 64 in [64, 1024]'),
    ('--wrist-size', '20', 'a multiple of 16 in [16, 512]'),
    ('--K', '0', 'an integer >= 1 and <= 5'), ('--tol', '-1', 'a finite number > 0 and <= 0.1'),
    ('--stop-tau', '-1', 'a finite number >= 0 and <= 10'), ('--M', '40', 'an integer >= 0 and <= 5')])
def test_bad_flags_name_the_flag_and_the_range(flag, value, allowed, tmp_path):
    with pytest.raises(SystemExit) as e:
        KD.main(['--out', str(tmp_path / 'kit'), flag, value])
    name = {'--K': '--goal-boxes/--K', '--M': '--distractors/--M'}.get(flag, flag)    # the old names
    assert e.value.code == f"kitting_demo.py: argument {name}: must be {allowed}, got '{value}'"
    assert not (tmp_path / 'kit').exists()
