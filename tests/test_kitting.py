"""Goal-conditioned kitting (Sec. III): Eq. 1 / Eq. 2 choices on hand-built embeddings,
the goal scenes, an end-to-end run that writes the figure and the metrics, and replay."""
import json
import os
from dataclasses import asdict

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import kitting_demo as KD
import model as M
import sim
import textures

# ----------------------------------------------------------------------------- Eq. 1 / Eq. 2 on known embeddings

S = 4                                   # stride: image px per cell
H, W = 3, 5                             # map size in cells
FLOOR, A, B, C = torch.eye(4)           # orthogonal embeddings: floor, goal object A, goal object B, distractor C


def fill(cells, bg=FLOOR):
    """(D, H, W) map with `bg` everywhere and {(x, y): embedding} at the given cells."""
    m = bg.view(4, 1, 1).repeat(1, H, W)
    for (x, y), e in cells.items():
        m[:, y, x] = e
    return m


class FakeView:
    def __init__(self, tag, seg=None):
        self.rgb = np.full((H * S, W * S, 3), tag, np.uint8)      # the tag selects the map below
        self.seg = seg


def fake_policy(maps, wrist):
    """EmbeddingPolicy whose 'encoders' return fixed maps, looked up by the image's tag."""
    embed_bin = lambda rgb: torch.stack([maps[int(img[0, 0, 0])] for img in rgb])
    embed_wrist = lambda rgb: wrist.view(1, 4, 1, 1).repeat(1, 1, 2, 2)
    return KD.EmbeddingPolicy(embed_bin, embed_wrist, S)


def test_grasp_lands_on_the_goal_object_and_place_on_its_goal_cell():
    # Goal: A at (1, 2), B at (3, 0). The kit already holds B at its goal cell. The parts
    # bin holds A once, at (4, 1), and the distractor C at (0, 0).
    goal = fill({(1, 2): A, (3, 0): B})
    kit = fill({(3, 0): B})
    parts = fill({(4, 1): A, (0, 0): C})
    policy = fake_policy({0: goal, 1: kit, 2: parts}, wrist=A)
    goal_read = policy.read_goal(FakeView(0))
    grasp_px, S1, phi_kit = policy.grasp(goal_read, FakeView(2), FakeView(1), None, None)
    assert torch.equal(phi_kit, kit)
    assert S1.shape == (H, W)
    assert tuple(M.px_to_cell(np.array(grasp_px), S)) == (4, 1)      # on A, not on C or the floor
    assert grasp_px == (4 * S + S // 2, 1 * S + S // 2)
    place = policy.place(goal_read, phi_kit, FakeView(3), (1, 1), None, None)
    assert tuple(M.px_to_cell(np.array(place.px), S)) == (1, 2)      # A's goal cell, not B's
    assert place.yaw == 0                                             # Eq. 2 keeps the grasped yaw
    # Scores by hand: Eq. 1 at A = (A - floor) . A = 1; at C and the floor, 0.
    assert S1[1, 4] == 1 and S1[0, 0] == 0 and S1[2, 2] == 0


def test_grasp_follows_the_goal_not_the_parts_layout():
    # Swap which object the goal wants: now B is missing from the kit, A is already in.
    goal = fill({(1, 2): A, (3, 0): B})
    kit = fill({(1, 2): A})
    parts = fill({(4, 1): A, (0, 2): B})
    policy = fake_policy({0: goal, 1: kit, 2: parts}, wrist=B)
    goal_read = policy.read_goal(FakeView(0))
    grasp_px, _, phi_kit = policy.grasp(goal_read, FakeView(2), FakeView(1), None, None)
    assert tuple(M.px_to_cell(np.array(grasp_px), S)) == (0, 2)
    place = policy.place(goal_read, phi_kit, FakeView(3), (1, 1), None, None)
    assert tuple(M.px_to_cell(np.array(place.px), S)) == (3, 0)


# ----------------------------------------------------------------------------- the pose step (model.place_pose_map)

def screen_ccw(offsets, deg):
    """Cell offsets (N, 2) (dx, dy), y down, turned counter-clockwise on screen by `deg`."""
    t = np.radians(deg)
    R = np.array([[np.cos(t), np.sin(t)], [-np.sin(t), np.cos(t)]])
    return offsets @ R.T


def test_pose_step_with_a_one_cell_template_is_eq2_at_every_yaw():
    g = torch.Generator().manual_seed(1)
    phi_wm, goal, kit = torch.randn(8, 5, 5, generator=g), torch.randn(8, 6, 7, generator=g), torch.randn(8, 6, 7, generator=g)
    mask = torch.zeros(5, 5, dtype=torch.bool)
    mask[2, 3] = True
    Sp, theta = M.place_pose_map(phi_wm, mask, (3, 2), goal, kit, scale=0.8, n_theta=36)
    S2 = M.place_map(phi_wm[:, 2, 3], goal, kit)
    assert Sp.shape == (36, 6, 7) and theta.shape == (36,)
    assert torch.allclose(Sp, S2.expand(36, 6, 7), atol=1e-5)
    k, x, y = M.argmax_pose(Sp)
    i = int(torch.argmax(S2))
    assert (x, y) == (i % 7, i // 7)


@pytest.mark.parametrize('deg', [40, 130, 250])
def test_pose_step_recovers_a_template_turned_counter_clockwise_on_screen(deg):
    # An asymmetric template of 11 wrist cells with distinct embeddings; the goal holds it
    # turned counter-clockwise on screen by `deg` around cell (9, 8), at scale 1.
    g = torch.Generator().manual_seed(2)
    D, u_w = 24, (6, 6)
    cells = np.array([(0, 0), (1, 0), (2, 0), (3, 0), (4, 0), (5, 0), (0, 1), (0, 2), (0, 3), (-1, 0), (-2, -1)])
    emb = F.normalize(torch.randn(len(cells), D, generator=g), dim=1)
    phi_wm, mask = torch.zeros(D, 13, 13), torch.zeros(13, 13, dtype=torch.bool)
    for (dx, dy), e in zip(cells, emb):
        phi_wm[:, u_w[1] + dy, u_w[0] + dx], mask[u_w[1] + dy, u_w[0] + dx] = e, True
    goal, kit = torch.zeros(D, 18, 20), torch.zeros(D, 18, 20)
    for (dx, dy), e in zip(np.rint(screen_ccw(cells, deg)).astype(int), emb):
        goal[:, 8 + dy, 9 + dx] = e
    Sp, theta = M.place_pose_map(phi_wm, mask, u_w, goal, kit, scale=1.0, n_theta=36)
    k, x, y = M.argmax_pose(Sp)
    assert (x, y) == (9, 8)
    err = (np.degrees(float(theta[k])) - deg + 180) % 360 - 180
    assert abs(err) <= 10                                  # within one angle bin, and not -deg
    # The same template without a turn peaks at theta = 0 (a check of the test itself).
    goal0 = torch.zeros_like(goal)
    for (dx, dy), e in zip(cells, emb):
        goal0[:, 8 + dy, 9 + dx] = e
    assert M.argmax_pose(M.place_pose_map(phi_wm, mask, u_w, goal0, kit, 1.0, 36)[0]) == (0, 9, 8)


def test_pose_step_scale_shrinks_the_template():
    # Template cells 4 apart in the wrist map land 2 apart in the bin map at scale 0.5.
    D = 4
    phi_wm, mask = torch.zeros(D, 9, 9), torch.zeros(9, 9, dtype=torch.bool)
    phi_wm[:, 4, 4], phi_wm[:, 4, 8] = torch.eye(D)[0], torch.eye(D)[1]
    mask[4, 4] = mask[4, 8] = True
    goal, kit = torch.zeros(D, 7, 9), torch.zeros(D, 7, 9)
    goal[:, 3, 3], goal[:, 3, 5] = torch.eye(D)[0], torch.eye(D)[1]
    Sp, _ = M.place_pose_map(phi_wm, mask, (4, 4), goal, kit, scale=0.5, n_theta=4)
    assert M.argmax_pose(Sp) == (0, 3, 3) and abs(float(Sp[0, 3, 3]) - 1) < 1e-6


# ----------------------------------------------------------------------------- pose success

def yaw_orn(yaw, up=2, flip=False):
    """A box with axis `up` vertical (upside down with flip) turned by `yaw` radians."""
    import pybullet as pb
    q = KD.flat_orientation(up, yaw)
    if flip:   # half a turn about the box's own lower-numbered floor axis: the same footprint, upside down
        a = min(i for i in range(3) if i != up)
        _, q = pb.multiplyTransforms([0, 0, 0], q, [0, 0, 0], pb.getQuaternionFromAxisAngle(np.eye(3)[a], np.pi))
    return q


def test_pose_check_thresholds_symmetry_and_face():
    box, square = (0.10, 0.05, 0.03), (0.08, 0.075, 0.03)    # footprint edges 50% apart / within 10%
    g_pos, g_orn = (0.3, 0.0, 0.015), yaw_orn(0.4)
    check = lambda pos, orn, dims=box: KD.pose_check(pos, orn, g_pos, g_orn, dims)
    c = check(g_pos, g_orn)
    assert c['pose_ok'] and c['pos_ok'] and c['face_ok'] and c['yaw_err'] < 1e-6 and c['err_m'] == 0
    assert check((0.325, 0.0, 0.015), g_orn)['pose_ok']                                    # 2.5 cm off
    c = check((0.3, 0.035, 0.015), g_orn)                                                  # 3.5 cm off
    assert not c['pos_ok'] and not c['pose_ok'] and c['face_ok']
    assert check(g_pos, yaw_orn(0.4 + np.radians(12)))['pose_ok']                          # 12 deg
    c = check(g_pos, yaw_orn(0.4 - np.radians(18)))                                        # 18 deg
    assert c['pos_ok'] and not c['pose_ok'] and abs(np.degrees(c['yaw_err']) - 18) < 1e-4
    c = check(g_pos, yaw_orn(0.4 + np.pi + np.radians(5)))                                 # 180 deg symmetry
    assert c['pose_ok'] and abs(np.degrees(c['yaw_err']) - 5) < 1e-4
    assert not check(g_pos, yaw_orn(0.4 + np.pi / 2))['pose_ok']                           # 90 deg: not square
    assert check(g_pos, yaw_orn(0.4 + np.pi / 2), square)['pose_ok']                       # 90 deg: square
    assert check(g_pos, yaw_orn(0.4, flip=True))['pose_ok']                                # the opposite face
    c = check(g_pos, yaw_orn(0.4, up=0))                                                   # another face up
    assert c['pos_ok'] and not c['face_ok'] and not c['pose_ok'] and c['yaw_err'] is None


def test_failure_modes_in_order():
    step = dict(pick_ok=True, place_ok=True, face_ok=True, pose_ok=True)
    assert KD.failure_mode(step) == 'success'
    assert KD.failure_mode({**step, 'pose_ok': False}) == 'wrong yaw'
    assert KD.failure_mode({**step, 'face_ok': False, 'pose_ok': False}) == 'wrong face'
    assert KD.failure_mode({**step, 'place_ok': False, 'face_ok': False, 'pose_ok': False}) == \
        'right object, wrong place'
    assert KD.failure_mode({**step, 'pick_ok': False}) == 'wrong object'


def test_wilson_interval_known_values():
    p, lo, hi = KD.wilson(5, 10)
    assert p == 0.5 and abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    p, lo, hi = KD.wilson(0, 10)
    assert p == 0 and lo == 0 and abs(hi - 0.2775) < 1e-3
    assert KD.wilson(0, 0) == (None, None, None)


def test_colour_match_dot_products_rank_cells_by_l2_colour_distance():
    rng = np.random.default_rng(5)
    bins = rng.integers(0, 256, size=(1, 24, 32, 3), dtype=np.uint8)
    wrist = rng.integers(0, 256, size=(1, 4, 4, 3), dtype=np.uint8)
    m = KD.colour_embedder(4, 'map')(bins)[0]                     # (5, 6, 8)
    q = KD.colour_embedder(4, 'query')(wrist)[0, :, 0, 0]         # (5,), one wrist cell
    assert m.shape == (5, 6, 8)
    c = bins.reshape(6, 4, 8, 4, 3).mean((1, 3)) / 255            # (6, 8, 3) cell mean colours
    cq = wrist[0].mean((0, 1)) / 255
    d2 = ((c - cq) ** 2).sum(-1).ravel()                          # L2 colour distance squared
    dots = torch.einsum('d,dhw->hw', q, m).numpy().ravel()
    assert np.allclose(dots, -0.5 * d2, atol=1e-5)
    assert (np.argsort(-dots, kind='stable') == np.argsort(d2, kind='stable')).all()
    # Eq. 2 with a flat kit colour ranks the goal cells by the same distance.
    kit = np.broadcast_to(bins[:, :1, :1], bins.shape).copy()
    S2 = M.place_map(q, m, KD.colour_embedder(4, 'map')(kit)[0]).numpy().ravel()
    assert (np.argsort(-S2, kind='stable') == np.argsort(d2, kind='stable')).all()


# ----------------------------------------------------------------------------- scenes in the cell

@pytest.fixture
def cell():
    """A Cell closed right after its test: PyBullet calls go to the default client, so two
    open Cells in one process would share one world (sim.py: one Cell per process)."""
    pool = textures.texture_pool('val_seen', 50)
    c = sim.Cell([textures.load_texture(r, 32) for r in pool], 64, 32)
    yield c
    c.close()


def test_goal_scene_parts_bin_and_prefilled_kit(cell):
    rng, light = np.random.default_rng(3), np.random.default_rng(4)
    tex_ids = list(range(50))
    cell.rebuild()
    goal_tex, _ = KD.scene_textures(rng, tex_ids, 3, 0)
    goal, I_goal = KD.build_goal(cell, KD.sample_goal_layout(rng, goal_tex), light)
    assert sorted(np.unique(I_goal.seg[I_goal.seg >= 0]).tolist()) == [0, 1, 2]     # all three visible
    assert len({g.spec.texture for g in goal}) == 3
    for g in goal:                                    # lying flat, inside the place bin
        assert abs(g.pos[2] - min(g.spec.dims)) < 0.07 and g.pos[2] < max(g.spec.dims) / 2 + 0.003
    distractors = [sim.ObjectSpec((0.05, 0.05, 0.03), 0.1, t) for t in (10, 11)]
    goal_of, tries = KD.build_start(cell, rng, goal, [1], distractors)
    assert sorted(goal_of.values()) == [0, 1, 2]
    for oid, gi in goal_of.items():
        assert cell.specs[oid] == goal[gi].spec                                     # identical size and texture
        assert cell.in_bin(oid, 'place' if gi == 1 else 'grasp')
    kit_oid = next(o for o, gi in goal_of.items() if gi == 1)
    c = KD.object_pose_check(cell, kit_oid, goal[1], KD.PLACE_TOL)                  # pre-kitted at its goal pose
    assert c['err_m'] < 0.002 and c['pose_ok'] and c['yaw_err'] < 0.01
    others = [o for o in cell.objects if o not in goal_of]
    assert sorted(cell.specs[o].texture for o in others) == [10, 11]


def test_seen_and_unseen_scenes_share_the_layout_not_the_textures(cell):
    a = KD.build_parser().parse_args(['--out', 'unused', '--K', '2', '--M', '2'])
    recs = {}
    for split, ids in (('val_seen', list(range(0, 25))), ('val_unseen', list(range(25, 50)))):
        recs[split], _ = KD.run_episode(cell, KD.OraclePolicy(), split, ids, a, 3, 'single')
    s, u = recs['val_seen'], recs['val_unseen']
    assert s['seed'] == u['seed'] and s['texture_seed'] != u['texture_seed']
    assert [(g['dims'], g['pos'], g['orn']) for g in s['goal']] == [(g['dims'], g['pos'], g['orn']) for g in u['goal']]
    assert {g['texture'] for g in s['goal']} <= set(range(25)) and {g['texture'] for g in u['goal']} <= set(range(25, 50))
    assert s['final_err_m'] == u['final_err_m']        # the same physics: textures do not touch it


def test_camera_scale_matches_projection(cell):
    for cam, depth in ((cell.cams['place'], 0.70), (cell.wrist_cam, sim.WRIST_DIST)):
        eye, ahead = cam.eye, np.array([0.0, 0.0, -1.0])              # both look straight down
        pts = np.array([eye + depth * ahead, eye + depth * ahead + [0.01, 0, 0]])
        xy, d = cam.project(pts)
        assert abs(d[0] - depth) < 1e-6                                   # float32 matrices
        assert abs(np.linalg.norm(xy[1] - xy[0]) - 0.01 * cam.px_per_m(depth)) < 1e-4


def test_tool_yaw_turns_the_box_as_the_pose_step_reads_it():
    """Physical sign check: a long box placed with the tool's yaw +40 deg is the goal; the
    colour-match pose step, from the box's wrist image before the turn, recovers +40 deg
    (modulo the box's 180 deg symmetry; -40 deg would be 140), where the grasp point lies."""
    pool = textures.texture_pool('val_seen', 50)
    cell = sim.Cell([textures.load_texture(r, 32) for r in pool[:1]], 128, 64)
    try:
        cell.rebuild()
        oid = cell.add_object(sim.ObjectSpec((0.10, 0.04, 0.03), 0.1, 0), (-0.3, 0.0, 0.016), KD.flat_orientation(2, 0.3))
        cell.settle()
        held = cell.grasp(oid, cell.to_world(oid, [0.02, 0.0, 0.015]))          # the top face, off centre
        light = lambda: np.random.default_rng(0)                               # one light for every image
        I_wrist, I_kit = cell.render_wrist(held, light()), cell.render_bin('place', light())
        cell.place(held, (0.31, 0.02), yaw=np.radians(40))
        wrap = lambda deg, period: (deg + period / 2) % period - period / 2
        turned = np.degrees(KD.box_up_yaw(cell.pose(oid)[1])[1] - KD.box_up_yaw(held.orn)[1])
        assert abs(wrap(turned - 40, 360)) < 2                                  # counter-clockwise from above
        I_goal = cell.render_bin('place', light())
        # Each cell's own colour (template 'cells'): the texture pins the turn more sharply than the mean.
        policy = KD.colour_policy(4, KD.PoseStep(cell.cams['place'], cell.wrist_cam, template='cells'))
        phi_kit = KD.colour_embedder(4, 'map')(I_kit.rgb[None])[0]
        choice = policy.place(policy.read_goal(I_goal), phi_kit, I_wrist, cell.wrist_px, None, None)
        assert abs(wrap(np.degrees(choice.yaw) - 40, 180)) <= 10
        grasp_px, _ = cell.cams['place'].project(cell.to_world(oid, held.local_point))
        assert np.abs(np.array(choice.px) - grasp_px).max() <= 6                # within ~1.5 cells
    finally:
        cell.close()


# ----------------------------------------------------------------------------- end to end

def tiny_checkpoint(path):
    torch.manual_seed(0)
    cfg = M.model_config('tiny')           # 32 x 24 bins, 16 x 16 wrist, stride 4, D = 8
    net = M.PixelEmbedder(cfg)
    torch.save({'model': net.state_dict(), 'model_config': asdict(cfg), 'config': {}, 'step': 0}, path)
    return path


def run_demo(tmp_path, name, extra):
    out = tmp_path / name
    KD.main(['--run', str(tmp_path / 'ckpt.pt'), '--out', str(out), '--splits', 'val_seen', '--K', '2', '--M', '2',
             '--texture-size', '32', '--fig-rows', '2', '--quiet'] + extra)
    return out, json.load(open(out / 'kitting.json'))


def test_one_episode_run_writes_figure_and_metrics_and_replays(tmp_path):
    tiny_checkpoint(tmp_path / 'ckpt.pt')
    out, res = run_demo(tmp_path, 'a', ['--episodes', '2', '--methods', 'learned_eq2', 'learned_yaw', 'oracle',
                                        'random', 'colour_yaw'])
    for f in ('kitting.json', 'kitting.md', 'config.json', 'kitting_failures.png', 'fig2_learned_eq2_val_seen.png',
              'fig2_learned_yaw_val_seen.png', 'fig2_oracle_val_seen.png', 'fig2_colour_yaw_val_seen.png'):
        assert (out / f).stat().st_size > 0, f
    assert not [f for f in os.listdir(out) if f.startswith('.')]                 # no temp files left
    r = res['results']
    assert set(r) == {'learned_eq2_val_seen', 'learned_yaw_val_seen', 'oracle_val_seen', 'random_val_seen',
                      'colour_yaw_val_seen'}
    s = r['learned_yaw_val_seen']['summary']
    assert s['pick']['n'] == 2 and s['multi_kit']['n'] == 2 and s['multi_object']['n'] == 4
    assert sum(s['failures'].values()) == 2 and set(s['failures']) == set(KD.FAILURES)
    assert all(st['yaw'] == 0 for e in r['learned_eq2_val_seen']['single'] for st in e['steps']
               if st['place_px'] is not None)                                  # Eq. 2: no turn
    table = (out / 'kitting.md').read_text()
    assert '| learned_yaw_val_seen |' in table and '15 deg' in table
    # The privileged oracle checks the scene, the pixel path, the tool's yaw and the metric together:
    # every right-face placement is a pose success.
    o = r['oracle_val_seen']['summary']
    assert o['pick']['p'] == 1 and o['place']['p'] == 1 and o['multi_kit']['p'] == 1
    assert o['pose_given_face']['n'] == 0 or o['pose_given_face']['p'] == 1
    assert o['pose']['k'] + o['failures']['wrong face'] == 2
    # Same scenes for every method: goals and pre-kitted objects agree.
    for proto in ('single', 'multi'):
        assert [e['goal'] for e in r['learned_yaw_val_seen'][proto]] == [e['goal'] for e in r['random_val_seen'][proto]]
    # Replay: episode 1 alone equals episode 1 run after episode 0, byte for byte in the record.
    _, res1 = run_demo(tmp_path, 'b', ['--episodes', '1', '--first-episode', '1', '--methods', 'learned_yaw'])
    for proto in ('single', 'multi'):
        assert res1['results']['learned_yaw_val_seen'][proto][0] == r['learned_yaw_val_seen'][proto][1]
