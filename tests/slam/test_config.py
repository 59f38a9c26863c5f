"""Each SLAM configuration refuses a field out of its range when it is made, naming the field."""

import dataclasses
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from geoexplore.errors import SlamConfigError, SlamError
from geoexplore.slam.config import InitConfig, LoopConfig, MappingConfig, OrbConfig, SlamConfig, TrackingConfig

CONFIGS = [OrbConfig, InitConfig, TrackingConfig, MappingConfig, LoopConfig, SlamConfig]

# (config, field, a value out of range); every field of every stage with a range is here once or more.
BAD = [
    (OrbConfig, "method", "sift"), (OrbConfig, "n_features", 0), (OrbConfig, "n_levels", 2.5),
    (OrbConfig, "scale_factor", 1.0), (OrbConfig, "scale_factor", math.nan), (OrbConfig, "fast_threshold", -1),
    (OrbConfig, "fast_min_threshold", -1), (OrbConfig, "cell_size", 0),
    (InitConfig, "ransac_iterations", 0), (InitConfig, "sigma", 0.0), (InitConfig, "rh_threshold", 1.5),
    (InitConfig, "min_parallax_deg", -1.0), (InitConfig, "max_parallax_deg", 2.0),
    (InitConfig, "max_parallax_deg", math.nan), (InitConfig, "min_triangulated", 0), (InitConfig, "min_matches", 7),
    (InitConfig, "min_median_flow_px", -0.1), (InitConfig, "max_frames_apart", 0), (InitConfig, "min_map_points", -1),
    (TrackingConfig, "motion_search_radius", 0.0), (TrackingConfig, "local_map_search_radius", -4.0),
    (TrackingConfig, "min_motion_matches", -1), (TrackingConfig, "min_inliers", -1),
    (TrackingConfig, "min_inliers_kf", 1.5), (TrackingConfig, "kf_ratio", 1.1), (TrackingConfig, "busy_kf_ratio", -0.1),
    (TrackingConfig, "max_frames_between_kf", 2), (TrackingConfig, "min_frames_between_kf", -1),
    (TrackingConfig, "local_keyframes", 0), (TrackingConfig, "pose_rounds", 0), (TrackingConfig, "chi2", math.nan),
    (TrackingConfig, "motion_pose_rounds", 0), (TrackingConfig, "reset_max_keyframes", -1),
    (MappingConfig, "covisibility_min_shared", 0), (MappingConfig, "triangulation_neighbours", 0),
    (MappingConfig, "min_baseline_depth_ratio", -0.01), (MappingConfig, "min_parallax_deg", 181.0),
    (MappingConfig, "sparse_keyframe_points", -1), (MappingConfig, "sparse_baseline_depth_ratio", math.nan),
    (MappingConfig, "sparse_parallax_deg", -0.5), (MappingConfig, "sparse_triangulation_neighbours", 0),
    (MappingConfig, "min_found_ratio", 2.0), (MappingConfig, "min_point_parallax_deg", -1.0),
    (MappingConfig, "ba_min_parallax_deg", math.nan), (MappingConfig, "ba_window", 0), (MappingConfig, "ba_fixed", -1),
    (MappingConfig, "ba_iterations", -1), (MappingConfig, "kf_cull_redundancy", 1.5), (MappingConfig, "ba_every", 0),
    (MappingConfig, "ba_lag_frames", -1),
    (LoopConfig, "min_keyframes", -1), (LoopConfig, "consistency", 0), (LoopConfig, "min_bow_matches", -1),
    (LoopConfig, "min_sim3_inliers", -1), (LoopConfig, "min_total_matches", -1),
    (LoopConfig, "essential_min_weight", -1),
    (LoopConfig, "pose_graph_iterations", -1), (LoopConfig, "global_ba_iterations", -1),
    (LoopConfig, "global_ba_lag_frames", -1), (LoopConfig, "global_ba_lag_per_kobs", math.nan),
    (LoopConfig, "seed", -1), (SlamConfig, "seed", -1), (SlamConfig, "cv_threads", -1),
    (SlamConfig, "cv_threads", 1.5),
]


@pytest.mark.parametrize("cls", CONFIGS)
def test_the_defaults_are_valid(cls):
    cls()


@pytest.mark.parametrize("cls, name, value", BAD, ids=[f"{c.__name__}.{n}={v!r}" for c, n, v in BAD])
def test_a_field_out_of_range_is_refused_by_name(cls, name, value):
    with pytest.raises(SlamConfigError, match=rf"^{cls.__name__}\.{name} must be .*, got {value!r}$") as info:
        cls(**{name: value})
    # One error class for the CLI's one-line report, and a ValueError for callers who catch that.
    assert isinstance(info.value, SlamError) and isinstance(info.value, ValueError)


def test_every_ranged_field_is_covered():
    """A field added to a stage without a range check (or without a case above) fails here."""
    unchecked = {"orb", "init", "tracking", "mapping", "loop", "local_ba", "loop_closing", "localization_only",
                 "ba_worker", "global_ba"}  # sub-configs and flags
    covered = {(c, n) for c, n, _ in BAD}
    for cls in CONFIGS:
        for f in dataclasses.fields(cls):
            if f.name in unchecked:
                continue
            assert (cls, f.name) in covered, f"{cls.__name__}.{f.name} has no out-of-range case"


@given(low=st.floats(0.0, 90.0), gap=st.floats(-10.0, 10.0))
def test_the_parallax_cap_must_lie_above_the_floor(low, gap):
    high = low + gap
    if high > low:
        assert InitConfig(min_parallax_deg=low, max_parallax_deg=high).max_parallax_deg == high
    else:
        with pytest.raises(SlamConfigError, match="max_parallax_deg"):
            InitConfig(min_parallax_deg=low, max_parallax_deg=high)


def test_no_cap_and_the_replace_path_are_checked_too():
    assert InitConfig(max_parallax_deg=math.inf).max_parallax_deg == math.inf  # no cap at all
    with pytest.raises(SlamConfigError, match="ba_window"):
        dataclasses.replace(MappingConfig(), ba_window=0)  # dataclasses.replace re-runs the check
