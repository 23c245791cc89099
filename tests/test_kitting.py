"""Goal-conditioned kitting (Sec. III): Eq. 1 / Eq. 2 choices on hand-built embeddings,
the goal scenes, an end-to-end run that writes the figure and the metrics, and replay."""
import json
import os
from dataclasses import asdict

import numpy as np
import pytest
import torch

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
    policy.set_goal(FakeView(0), {})
    grasp_px, S1 = policy.grasp(FakeView(2), FakeView(1), {})
    assert S1.shape == (H, W)
    assert tuple(M.px_to_cell(np.array(grasp_px), S)) == (4, 1)      # on A, not on C or the floor
    assert grasp_px == (4 * S + S // 2, 1 * S + S // 2)
    place_px, S2 = policy.place(FakeView(3), (1, 1), {})
    assert tuple(M.px_to_cell(np.array(place_px), S)) == (1, 2)      # A's goal cell, not B's
    # Scores by hand: Eq. 1 at A = (A - floor) . A = 1; at C and the floor, 0.
    assert S1[1, 4] == 1 and S1[0, 0] == 0 and S1[2, 2] == 0
    assert S2[2, 1] == 1 and S2[0, 3] == 0


def test_grasp_follows_the_goal_not_the_parts_layout():
    # Swap which object the goal wants: now B is missing from the kit, A is already in.
    goal = fill({(1, 2): A, (3, 0): B})
    kit = fill({(1, 2): A})
    parts = fill({(4, 1): A, (0, 2): B})
    policy = fake_policy({0: goal, 1: kit, 2: parts}, wrist=B)
    policy.set_goal(FakeView(0), {})
    grasp_px, _ = policy.grasp(FakeView(2), FakeView(1), {})
    assert tuple(M.px_to_cell(np.array(grasp_px), S)) == (0, 2)
    place_px, _ = policy.place(FakeView(3), (1, 1), {})
    assert tuple(M.px_to_cell(np.array(place_px), S)) == (3, 0)


def test_wilson_interval_known_values():
    p, lo, hi = KD.wilson(5, 10)
    assert p == 0.5 and abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    p, lo, hi = KD.wilson(0, 10)
    assert p == 0 and lo == 0 and abs(hi - 0.2775) < 1e-3
    assert KD.wilson(0, 0) == (None, None, None)


def test_raw_embedder_is_the_cell_mean_of_normalised_rgb():
    rgb = np.zeros((1, 8, 8, 3), np.uint8)
    rgb[0, :4, :4] = 255
    phi = KD.raw_embedder(4)(rgb)
    assert phi.shape == (1, 3, 2, 2)
    want = (1 - torch.tensor(M.IMAGENET_MEAN)) / torch.tensor(M.IMAGENET_STD)
    assert torch.allclose(phi[0, :, 0, 0], want, atol=1e-5)
    assert torch.allclose(phi[0, :, 1, 1], -torch.tensor(M.IMAGENET_MEAN) / torch.tensor(M.IMAGENET_STD), atol=1e-5)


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
    goal, I_goal = KD.build_goal(cell, KD.sample_goal_layout(rng, tex_ids, 3), light)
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
    assert KD.place_error(cell, kit_oid, goal[1]) < 0.002                          # pre-kitted at its goal pose
    others = [o for o in cell.objects if o not in goal_of]
    assert sorted(cell.specs[o].texture for o in others) == [10, 11]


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
    out, res = run_demo(tmp_path, 'a', ['--episodes', '2', '--methods', 'learned', 'oracle', 'random'])
    for f in ('kitting.json', 'kitting.md', 'config.json', 'fig2_learned_val_seen.png', 'fig2_oracle_val_seen.png'):
        assert (out / f).stat().st_size > 0, f
    assert not [f for f in os.listdir(out) if f.startswith('.')]                 # no temp files left
    r = res['results']
    assert set(r) == {'learned_val_seen', 'oracle_val_seen', 'random_val_seen'}
    s = r['learned_val_seen']['summary']
    assert s['pick']['n'] == 2 and s['multi_kit']['n'] == 2 and s['multi_object']['n'] == 4
    assert '| learned_val_seen |' in (out / 'kitting.md').read_text()
    # The privileged oracle checks the scene, the pixel path and the metric together.
    o = r['oracle_val_seen']['summary']
    assert o['pick']['p'] == 1 and o['place']['p'] == 1 and o['multi_kit']['p'] == 1
    # Same scenes for every method: goals and pre-kitted objects agree.
    for proto in ('single', 'multi'):
        assert [e['goal'] for e in r['learned_val_seen'][proto]] == [e['goal'] for e in r['random_val_seen'][proto]]
    # Replay: episode 1 alone equals episode 1 run after episode 0, byte for byte in the record.
    _, res1 = run_demo(tmp_path, 'b', ['--episodes', '1', '--first-episode', '1', '--methods', 'learned'])
    for proto in ('single', 'multi'):
        assert res1['results']['learned_val_seen'][proto][0] == r['learned_val_seen'][proto][1]
