"""The cell's geometry: cameras, back-projection, the tool, and clean-up."""
import os

import numpy as np
import pybullet as p
import pytest
from PIL import Image

import sim
from conftest import run_script


@pytest.fixture(scope='module')
def cell():
    rng = np.random.default_rng(0)
    tex = [rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(3)]
    c = sim.Cell(tex, image_size=96, wrist_size=32)
    yield c
    c.close()


def test_back_projection_lands_on_box_surfaces_and_image_axes(cell):
    rng = np.random.default_rng(1)
    cell.reset()
    cell.drop_objects(sim.random_drop_specs(rng, 3), rng)
    view = cell.render_bin('grasp', rng)
    ys, xs = np.nonzero(view.seg >= 0)
    pts = cell.cams['grasp'].back_project(np.stack([xs, ys], 1), view.depth[ys, xs])
    dist = []
    for x, y, pt in zip(xs, ys, pts):
        pos, orn = cell.pose(int(view.seg[y, x]))
        R = sim.rotation_matrix(orn)
        local = np.abs(R.T @ (pt - pos))
        half = np.array(cell.specs[int(view.seg[y, x])].dims) / 2
        dist.append(np.min(np.abs(local - half)) if np.all(local <= half + 0.005) else 1.0)
    assert np.median(dist) < 0.001 and np.percentile(dist, 95) < 0.005      # metres
    xy, d = cell.cams['grasp'].project(pts)                                  # inverts back_project exactly
    assert np.allclose(xy, np.stack([xs, ys], 1), atol=1e-6) and np.allclose(d, view.depth[ys, xs], atol=1e-5)
    # image x runs along world +x, image y along world -y; the bin centre is seen at the image centre
    cell.reset()
    cx, cy = sim.BIN_CENTRES['place']
    cam = cell.cams['place']
    ((x0, y0), (x1, _), (_, y1)), _ = cam.project(np.array([[cx, cy, 0], [cx + 0.1, cy, 0],
                                                            [cx, cy + 0.1, 0]]))
    assert abs(x0 - (cam.W - 1) / 2) < 1e-4 and abs(y0 - (cam.H - 1) / 2) < 1e-4 and x1 > x0 and y1 < y0
    oid = cell.add_object(sim.ObjectSpec((0.05, 0.05, 0.03), 0.1, 0), [cx + 0.08, cy + 0.05, 0.015])
    view = cell.render_bin('place', np.random.default_rng(0))
    (px, py), _ = cam.project(np.array([cx + 0.08, cy + 0.05, 0.03]))
    assert view.seg[int(round(py)), int(round(px))] == oid
    assert (view.seg == -1).mean() > 0.8


def test_grasp_holds_face_up_the_wrist_centre_is_the_point_and_place_lands_it(cell):
    rng = np.random.default_rng(2)
    cell.reset()
    q = p.getQuaternionFromEuler([0, -np.pi / 2, 0])             # a box on its side: its +x face looks up
    cx, cy = sim.BIN_CENTRES['grasp']
    oid = cell.add_object(sim.ObjectSpec((0.04, 0.08, 0.06), 0.1, 1), [cx, cy, 0.021], q)
    cell.settle()
    view = cell.render_bin('grasp', rng)
    ys, xs = np.nonzero(view.seg == oid)
    k = len(xs) // 3
    held = cell.grasp(oid, cell.pixel_to_world('grasp', view, (xs[k], ys[k])))
    assert np.allclose(sim.rotation_matrix(held.orn) @ [1, 0, 0], [0, 0, 1], atol=1e-6)   # +x face up
    wrist = cell.render_wrist(held, rng)
    assert np.allclose(cell.to_world(oid, held.local_point), sim.WRIST_STAGING, atol=1e-9)
    (wx, wy), _ = cell.wrist_cam.project(np.array(sim.WRIST_STAGING))
    assert np.allclose([wx, wy], cell.wrist_px, atol=1e-4)           # the optical axis hits pixel (w/2, h/2)
    assert wrist.seg[cell.wrist_px[1], cell.wrist_px[0]] == oid
    target = (sim.BIN_CENTRES['place'][0] + 0.05, 0.04)
    cell.place(held, target)
    got = cell.to_world(oid, held.local_point)
    assert np.allclose(got[:2], target, atol=0.005) and abs(got[2] - 0.04) < 0.005     # on its 4 cm top
    stray = cell.add_object(sim.ObjectSpec((0.05, 0.05, 0.05), 0.1, 0), [0.0, 0.5, 0.3])   # beside the bins
    cell.settle()
    assert cell.remove_escaped() == [stray] and stray not in cell.objects and oid in cell.objects


def test_a_cells_texture_files_hold_its_pixels_and_go_with_it():
    """One PNG of its exact pixels per texture, in the process's temp folder; close() and exit remove it."""
    a, b = np.zeros((8, 8, 3), np.uint8), np.ones((8, 8, 3), np.uint8)
    c = sim.Cell([a, b, a], 32, 16)
    files = c._tex_files
    assert len(set(files)) == 3 and {os.path.dirname(f) for f in files} == {sim._texture_folder}
    for f, img in zip(files, (a, b, a)):
        with Image.open(f) as im:
            assert np.array_equal(np.asarray(im), img)
    c.close()
    assert not any(os.path.exists(f) for f in files) and os.path.isdir(sim._texture_folder)
    code = 'import numpy as np, sim; print(sim.texture_file(np.zeros((4, 4, 3), np.uint8)))'
    out = run_script(['-c', code])
    assert out.returncode == 0 and out.stdout.strip().endswith('.png'), out.stderr
    assert not os.path.exists(os.path.dirname(out.stdout.strip()))
