"""Shape metrics on cases with known answers (defwam.eval.metrics)."""

import numpy as np
import pytest

from defwam.eval import metrics as M


def _grid(n=5, spacing=0.02):
    ax = np.arange(n) * spacing
    return np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)


def test_identical_clouds_are_zero_distance_and_full_iou():
    a = np.random.default_rng(0).uniform(0, 0.1, (200, 3))
    out = M.shape_metrics(a, a.copy(), correspondence=True)
    for k in ("chamfer", "chamfer_sum", "emd", "hausdorff", "hausdorff_sum", "l2"):
        assert out[k] == pytest.approx(0.0, abs=1e-12), k
    assert out["iou"] == 1.0


def test_per_particle_l2_of_a_rigid_shift_is_the_shift_length():
    a = np.random.default_rng(1).normal(size=(64, 3))
    v = np.array([0.03, -0.04, 0.0])  # |v| = 0.05
    assert M.per_particle_l2(a + v, a) == pytest.approx(0.05, abs=1e-12)
    # correspondence matters: a permutation of the same set is far in L2 but zero in Chamfer
    perm = a[::-1]
    assert M.per_particle_l2(perm, a) > 0.1
    assert M.chamfer(perm, a) == pytest.approx(0.0, abs=1e-12)


def test_per_particle_l2_hand_computed_and_shape_check():
    s = np.array([[0.0, 0, 0], [1, 0, 0]])
    g = np.array([[0.0, 3, 4], [1, 0, 1]])  # distances 5 and 1
    assert M.per_particle_l2(s, g) == pytest.approx(3.0)
    with pytest.raises(ValueError):
        M.per_particle_l2(s, g[:1])


def test_chamfer_and_hausdorff_hand_computed():
    a = np.array([[0.0, 0, 0]])
    b = np.array([[1.0, 0, 0], [3.0, 0, 0]])
    # d(a->b) = 1, d(b->a) = (1 + 3) / 2 = 2
    assert M.chamfer(a, b, "sum") == pytest.approx(3.0)
    assert M.chamfer(a, b, "mean") == pytest.approx(1.5)
    assert M.chamfer(b, a, "mean") == pytest.approx(1.5)  # symmetric
    # h(a->b) = 1, h(b->a) = 3
    assert M.hausdorff(a, b, "max") == pytest.approx(3.0)
    assert M.hausdorff(a, b, "sum") == pytest.approx(4.0)


def test_small_shift_of_a_grid():
    a = _grid(5, 0.02)
    v = np.array([0.003, 0.004, 0.0])  # 5 mm < half spacing: every nearest neighbour is the shifted twin
    b = a + v
    assert M.chamfer(a, b, "mean") == pytest.approx(0.005, abs=1e-12)
    assert M.chamfer(a, b, "sum") == pytest.approx(0.010, abs=1e-12)
    assert M.hausdorff(a, b) == pytest.approx(0.005, abs=1e-12)
    assert M.hausdorff(a, b, "sum") == pytest.approx(0.010, abs=1e-12)


def test_emd_of_a_large_shift_is_the_shift_length():
    # W1(mu, mu + v) = |v| for any cloud and any shift; Chamfer is much smaller here (neighbours swap)
    a = np.random.default_rng(2).uniform(0, 0.2, (300, 3))
    v = np.array([0.0, 0.0, 0.12])
    assert M.emd(a, a + v) == pytest.approx(0.12, abs=1e-9)
    assert M.chamfer(a, a + v) < 0.12


def test_emd_matches_by_assignment_not_index_and_handles_unequal_sizes():
    a = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    b = np.array([[1.1, 0, 0], [0.1, 0, 0]])
    assert M.emd(a, b) == pytest.approx(0.1)
    # unequal sizes (POT path): half the mass of b's single point goes to each end, distance 1 each
    a2 = np.array([[0.0, 0, 0], [2.0, 0, 0]])
    b2 = np.array([[1.0, 0, 0]])
    assert M.emd(a2, b2) == pytest.approx(1.0)
    # 3 points vs 1: mean distance of all three to the single point
    a3 = np.array([[0.0, 0, 0], [0.0, 2, 0], [0.0, 0, 3]])
    b3 = np.zeros((1, 3))
    assert M.emd(a3, b3) == pytest.approx(5.0 / 3.0)


def test_emd_subsampling_is_seeded_and_bounded():
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 0.1, (1500, 3))
    b = rng.uniform(0, 0.1, (1400, 3))
    e1 = M.emd(a, b, max_points=200, seed=5)
    e2 = M.emd(a, b, max_points=200, seed=5)
    e3 = M.emd(a, b, max_points=200, seed=6)
    assert e1 == e2
    assert e1 != e3
    assert 0.0 < e1 < 0.1


def test_voxel_iou_of_known_boxes():
    vs = 0.01
    def box(lo, hi):  # points at the centres of voxels lo..hi-1 (integer voxel indices)
        idx = np.stack(np.meshgrid(*[np.arange(l, h) for l, h in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
        pts = (idx + 0.5) * vs
        return np.concatenate([pts, pts + 0.2 * vs])  # two points per voxel: occupancy, not counts
    a = box((0, 0, 0), (4, 4, 4))            # 64 voxels
    b = box((2, 0, 0), (6, 4, 4))            # 64 voxels, 32 shared
    assert M.voxel_iou(a, b, vs) == pytest.approx(32 / 96)
    assert M.voxel_iou(a, box((10, 10, 10), (12, 12, 12)), vs) == 0.0
    # a coarser grid merges them: voxel 0.04 -> a occupies cells x in {0}, b x in {0, 1}
    assert M.voxel_iou(a, b, 0.04) == pytest.approx(0.5)
    assert M.voxel_iou(np.zeros((0, 3)), np.zeros((0, 3)), vs) == 1.0


def test_inputs_are_validated():
    good = np.zeros((4, 3))
    bad = good.copy()
    bad[1, 2] = np.nan
    for fn in (M.chamfer, M.hausdorff, M.emd, M.voxel_iou, M.per_particle_l2):
        with pytest.raises(ValueError):
            fn(bad, good)
    with pytest.raises(ValueError):
        M.chamfer(np.zeros((4, 2)), good)
    with pytest.raises(ValueError):
        M.chamfer(good, good, reduction="median")
    with pytest.raises(ValueError):
        M.voxel_iou(good, good, voxel_size=0.0)
