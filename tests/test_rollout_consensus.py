"""consensus_placement: a rollout's final place against the other
candidates' (rollout_analysis), on hand-made verdicts."""

import math

import pytest

from novaplan_drake.backends.vlm.rollout_analysis import (
    RolloutJudgeConfig,
    RolloutVerdict,
    consensus_placement,
)


def verdict(centroid, metres_per_pixel=0.002):
    return RolloutVerdict(True, 0.825, {}, "", final_centroid_px=centroid,
                          metres_per_pixel=metres_per_pixel)


def test_the_odd_one_out_scores_low_and_the_rest_high():
    # 2 mm a pixel: the tolerance is 10 mm, 5 pixels. The odd one is 15
    # pixels (30 mm, the median of its distances) from the three that agree
    # within a pixel.
    found = consensus_placement([verdict((100.0, 50.0)),
                                 verdict((101.0, 50.0)),
                                 verdict((115.0, 50.0)),
                                 verdict((100.0, 51.0))])
    scores = [score for score, _ in found]
    assert scores[2] == pytest.approx(math.exp(-0.5 * (15.0 / 5) ** 2),
                                      rel=0.05)
    assert scores[2] < 0.05
    assert min(scores[i] for i in (0, 1, 3)) > 0.9
    # The distance in metres, at the object.
    assert found[2][1] == pytest.approx(0.030, abs=0.001)


def test_the_tolerance_is_the_larger_of_metres_and_pixels():
    # Far away (20 mm a pixel) the pixel floor, 2.5 pixels, is the larger.
    far = consensus_placement([verdict((0.0, 0.0), 0.02),
                               verdict((2.5, 0.0), 0.02),
                               verdict((0.0, 0.0), 0.02)])
    assert far[1][0] == pytest.approx(math.exp(-0.5), rel=1e-6)


def test_too_few_candidates_or_an_unseen_object_give_none():
    assert consensus_placement([verdict((0.0, 0.0)),
                                verdict((9.0, 0.0))]) == [None, None]
    found = consensus_placement([verdict((0.0, 0.0)), verdict(None),
                                 verdict((1.0, 0.0)), verdict((0.0, 1.0))])
    assert found[1] is None
    assert all(f is not None for i, f in enumerate(found) if i != 1)
    assert consensus_placement([verdict((0.0, 0.0)), verdict(None),
                                verdict((1.0, 0.0))]) == [None] * 3


@pytest.mark.parametrize("field, value", [
    ("consensus_min_candidates", 2), ("consensus_min_candidates", 3.0),
    ("placement_tolerance", 0.0), ("placement_tolerance_px", -1.0),
    ("consensus_verbs", "hang"), ("consensus_verbs", ("hang", 3))])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        RolloutJudgeConfig(**{field: value})
