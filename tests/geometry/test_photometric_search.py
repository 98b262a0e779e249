"""The photometric search of a pair's forward motion (``egomotion.geometry.photometric_search``), the sparse
guide's last resort, on the synthetic street with a truck ahead at the rig's speed (exact poses). Bounds come
from measurements noted inline."""
from __future__ import annotations

import numpy as np
import pytest

from egomotion.data.synthetic import make_following_scene, render_sequence
from egomotion.images import to_gray
from egomotion.geometry.photometric_search import photometric_agreement, search_forward_motion


@pytest.fixture(scope="module")
def fast_pair():
    """Frames 0 and 2 of the following scene (seed 0, ~1.8 m between them): KLT + PnP find no pose on this pair
    (10 corners tracked) and unguided DIS takes the truck's standstill for the rig's."""
    frames = render_sequence(3, 448, 128, seed=0, scene=make_following_scene(0))
    first, third = frames[0], frames[2]
    truth = first.pose @ frames[1].pose
    disparity = np.where(first.disparity_valid, first.disparity, 0.0).astype(np.float32)
    return to_gray(first.left), to_gray(third.left), disparity, first.disparity_valid, first.camera, truth


def _forward(metres: float) -> np.ndarray:
    pose = np.eye(4)
    pose[2, 3] = metres
    return pose


def test_the_true_motion_agrees_with_more_of_the_image_than_the_trucks_standstill(fast_pair):
    grey, following, disparity, valid, camera, truth = fast_pair
    scores = photometric_agreement(grey, following, disparity, valid, camera, np.stack([truth, np.eye(4)]))
    # measured 0.81 against 0.42: only the truck (a third of the image) and far points agree with standing still
    assert scores[0] > 0.6 and scores[1] < 0.45


def test_a_pose_that_moves_the_scored_pixels_out_of_view_is_not_scored(fast_pair):
    grey, following, disparity, valid, camera, _ = fast_pair
    sideways = np.eye(4)
    sideways[0, 3] = 50.0
    assert np.isnan(photometric_agreement(grey, following, disparity, valid, camera, sideways[None]))[0]


def test_the_search_finds_the_forward_motion_the_corners_could_not(fast_pair):
    grey, following, disparity, valid, camera, truth = fast_pair
    found = search_forward_motion(grey, following, disparity, valid, camera, [np.eye(3)])
    assert found.pose is not None
    # measured 1.85 m against the true 1.76 m forward (the grid's 5 cm, the sideways 0.13 m not searched)
    assert abs(found.pose[2, 3] - truth[2, 3]) < 0.15
    # a wrong whole pose offered beside the grid (a previous motion taken from the truck) does not win
    offered = search_forward_motion(grey, following, disparity, valid, camera, [np.eye(3)], [_forward(0.3)])
    assert abs(offered.pose[2, 3] - truth[2, 3]) < 0.15


def test_nothing_is_found_where_nothing_agrees(fast_pair):
    grey, _, disparity, valid, camera, _ = fast_pair
    noise = np.random.default_rng(0).integers(0, 256, grey.shape, dtype=np.uint8)
    found = search_forward_motion(grey, noise, disparity, valid, camera, [np.eye(3)])
    assert found.pose is None and found.agreement < 0.2


def test_a_best_candidate_at_the_grids_end_is_no_guide(fast_pair):
    """A motion beyond the searched range (here: a range of 1 m for a 1.8 m pair) is no guess to warp by."""
    from egomotion.geometry.photometric_search import ForwardSearchConfig

    grey, following, disparity, valid, camera, _ = fast_pair
    found = search_forward_motion(grey, following, disparity, valid, camera, [np.eye(3)],
                                  config=ForwardSearchConfig(max_forward_m=1.0))
    assert found.pose is None


def test_the_corners_pose_is_replaced_only_by_a_clearly_better_different_motion(fast_pair):
    """The sparse guide's check (``sparse_guide.checked_pose``): corners on the truck give its standstill, which
    the images refute; a right pose is kept as it is, not moved to the search's coarser grid."""
    from egomotion.frontends.classical.sparse_guide import checked_pose

    grey, following, disparity, valid, camera, truth = fast_pair
    corrected = checked_pose(np.eye(4), grey, following, disparity, valid, camera)
    assert abs(corrected[2, 3] - truth[2, 3]) < 0.15  # measured 1.85 m against 1.76 m (the search's grid)
    kept = checked_pose(truth, grey, following, disparity, valid, camera)
    np.testing.assert_array_equal(kept, truth)
