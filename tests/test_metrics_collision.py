"""Collision in the grid (faithful) and exact modes: hits that must be found, near misses that must not."""

import numpy as np

from eval.metrics import (
    Grid,
    boxes_overlap,
    collision_rate,
    collisions_exact,
    collisions_grid,
    headings_from_deltas,
)

NUS = (4.084, 1.85)


def _one(box: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """One sample, one agent, one waypoint."""
    return np.array(box, dtype=np.float32).reshape(1, 1, 1, 5), np.ones((1, 1, 1), bool)


def test_exact_mode_finds_a_0_2_m_overlap_and_not_a_0_2_m_gap():
    ego = np.array([[[10.0, 0.0]]])
    yaw = np.zeros((1, 1))
    # ego box (4 x 2) spans x 8..12; agent 4 m long behind/ahead
    for centre, hit in ((13.8, True), (14.2, False), (6.2, True), (5.8, False)):
        boxes, mask = _one([centre, 0.0, 0.0, 4.0, 2.0])
        assert collisions_exact(ego, yaw, (4.0, 2.0), boxes, mask)[0, 0] == hit, centre
    # side by side: ego spans y -1..1, agent 2 m wide
    for lateral, hit in ((1.8, True), (2.2, False)):
        boxes, mask = _one([10.0, lateral, 0.0, 4.0, 2.0])
        assert collisions_exact(ego, yaw, (4.0, 2.0), boxes, mask)[0, 0] == hit, lateral


def test_grid_mode_finds_a_0_2_m_overlap_and_not_a_0_2_m_gap():
    # nuScenes ego box centred 0.5 m ahead of the waypoint: front edge at x0 + 0.5 + 2.042 = 20.3,
    # so a 0.2 m overlap (20.1 .. 20.3) holds the cell centre 20.25 of the 0.5 m grid
    ego = np.array([[[17.758, 0.0]]])
    boxes, mask = _one([20.1 + 2.0, 0.0, 0.0, 4.0, 1.8])
    assert collisions_grid(ego, boxes, mask, Grid(), NUS, 0.5)[0, 0]
    boxes, mask = _one([20.5 + 2.0, 0.0, 0.0, 4.0, 1.8])
    assert not collisions_grid(ego, boxes, mask, Grid(), NUS, 0.5)[0, 0]
    # the box is offset 0.5 m forward: with no offset the same 0.2 m overlap is a 0.3 m gap
    boxes, mask = _one([20.1 + 2.0, 0.0, 0.0, 4.0, 1.8])
    assert not collisions_grid(ego, boxes, mask, Grid(), NUS, 0.0)[0, 0]


def test_grid_mode_ego_box_is_not_rotated():
    # an agent beside the waypoint hits a rotated ego box but not the unrotated one
    ego = np.array([[[0.0, 0.0]]])
    boxes, mask = _one([0.5, 2.6, 0.0, 2.0, 2.0])
    assert not collisions_grid(ego, boxes, mask, Grid(), NUS, 0.5)[0, 0]
    assert collisions_exact(ego, np.full((1, 1), np.pi / 2), NUS, boxes, mask)[0, 0]


def test_exact_mode_rotated_boxes():
    ego = np.array([[[0.0, 0.0]]])
    # a square turned 45 deg near the ego's front-left corner: bounding boxes overlap, boxes do not
    boxes, mask = _one([3.0, 2.0, np.pi / 4, 2.0, 2.0])
    assert not collisions_exact(ego, np.zeros((1, 1)), (4.0, 2.0), boxes, mask)[0, 0]
    # the same square's corner pushed 0.2 m into the ego's front edge
    boxes, mask = _one([2.0 + np.sqrt(2.0) - 0.2, 0.0, np.pi / 4, 2.0, 2.0])
    assert collisions_exact(ego, np.zeros((1, 1)), (4.0, 2.0), boxes, mask)[0, 0]
    boxes, mask = _one([2.0 + np.sqrt(2.0) + 0.2, 0.0, np.pi / 4, 2.0, 2.0])
    assert not collisions_exact(ego, np.zeros((1, 1)), (4.0, 2.0), boxes, mask)[0, 0]
    # ego turned 90 deg spans y -2..2: an agent at y 1.8..3.8 overlaps it, the unturned ego (y -1..1) not
    boxes, mask = _one([0.0, 2.8, 0.0, 4.0, 2.0])
    assert collisions_exact(ego, np.full((1, 1), np.pi / 2), (4.0, 2.0), boxes, mask)[0, 0]
    assert not collisions_exact(ego, np.zeros((1, 1)), (4.0, 2.0), boxes, mask)[0, 0]


def test_boxes_overlap_is_symmetric_and_strict_on_touching_edges():
    a = np.array([[0.0, 0.0, 0.3, 4.0, 2.0], [0.0, 0.0, 0.0, 4.0, 2.0]])
    b = np.array([[3.0, 0.5, -0.7, 4.5, 1.9], [4.0, 0.0, 0.0, 4.0, 2.0]])
    assert boxes_overlap(a, b).tolist() == [True, False]
    assert boxes_overlap(b, a).tolist() == [True, False]


def test_headings_from_deltas_keep_the_previous_heading_for_short_steps():
    xy = np.array([[[0.5, 0.0], [2.0, 0.0], [2.0, 2.0], [2.3, 2.2], [2.3, 0.0]]])
    yaw = headings_from_deltas(xy, min_step=1.0)
    # step 1 is 0.5 m: the anchor heading 0 is kept; step 4 is 0.36 m: keep pi/2
    np.testing.assert_allclose(yaw, [[0.0, 0.0, np.pi / 2, np.pi / 2, -np.pi / 2]])


def test_ground_truth_collision_is_excluded_but_stays_in_the_denominator():
    collide = np.array([[True], [True], [False], [True]])
    gt = np.array([[False], [True], [False], [False]])
    valid = np.array([[True], [True], [True], [False]])
    # sample 0 counts, sample 1 is excluded (the logged ego collides too), sample 3 is invalid
    np.testing.assert_allclose(collision_rate(collide, gt, valid), [100.0 / 3.0])


def test_grid_and_exact_agree_on_axis_aligned_cell_aligned_boxes():
    rng = np.random.default_rng(0)
    n, a = 400, 6
    ego = rng.integers(-20, 60, size=(n, 1, 2)) * 0.5                # centres on the 0.5 m lattice
    ego_size = rng.integers(2, 6, size=(n, 2)).astype(float)         # whole metres: edges on cell borders
    boxes = np.zeros((n, a, 1, 5), dtype=np.float32)
    boxes[..., :2] = ego[:, None] + rng.integers(-10, 11, size=(n, a, 1, 2)) * 0.5
    boxes[..., 3:] = rng.integers(1, 6, size=(n, a, 1, 2))
    mask = np.ones((n, a, 1), bool)
    exact = collisions_exact(ego, np.zeros((n, 1)), ego_size, boxes, mask)
    grid = collisions_grid(ego, boxes, mask, Grid(), ego_size, offset=0.0)
    assert 0.2 < exact.mean() < 0.9  # both outcomes are exercised
    np.testing.assert_array_equal(grid, exact)


def test_invalid_waypoints_and_absent_agents_never_collide():
    ego = np.zeros((1, 2, 2))
    boxes = np.zeros((1, 2, 2, 5), dtype=np.float32)
    boxes[..., 3:] = (4.0, 2.0)                                       # both agents sit on the ego
    mask = np.array([[[True, True], [False, False]]])
    valid = np.array([[True, False]])
    for out in (collisions_exact(ego, np.zeros((1, 2)), NUS, boxes, mask, valid),
                collisions_grid(ego, boxes, mask, Grid(), NUS, 0.5, valid)):
        assert out.tolist() == [[True, False]]
    mask[:] = False
    assert not collisions_exact(ego, np.zeros((1, 2)), NUS, boxes, mask).any()
    assert not collisions_grid(ego, boxes, mask).any()


def test_grid_mode_ignores_boxes_beyond_the_grid_extent():
    ego = np.array([[[250.0, 0.0]]])
    boxes, mask = _one([250.0, 0.0, 0.0, 4.0, 2.0])
    assert collisions_exact(ego, np.zeros((1, 1)), NUS, boxes, mask)[0, 0]
    assert not collisions_grid(ego, boxes, mask, Grid(), NUS, 0.5)[0, 0]
