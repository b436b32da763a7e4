"""The index set: which (object, event class, observation time, future time) the guarantee
covers, the scenarios' index sets, and the sigma lookup between its grid times."""

import numpy as np
import pytest

from pss_drake.calibration.index_set import (
    CALIBRATED_OBJECTS,
    CEILING_INDEX,
    EVENT_CLASSES,
    ROUTE_INDEX,
    WORKSPACE_HALF_WIDTH,
    WORKSPACE_MARGIN,
    CalibrationError,
    IndexSet,
    class_key,
    class_keys,
    index_set_config,
    object_index_set,
    row_classes,
    scenario_index_set,
    sigma_lookup,
    workspace,
)
from pss_drake.scenarios import registry


def test_index_sets_of_the_scenarios():
    # The predictor's observation times (1 Hz from 1 s) within the episode.
    ceiling = IndexSet.from_config(index_set_config("ceiling"), ["panel"])
    np.testing.assert_array_equal(ceiling.observation_times, np.arange(1.0, 20.0))
    assert ceiling.future_times.size == 80 and ceiling.future_times[-1] == 8.0
    assert ceiling.shape == (1, 19, 80) and ceiling.horizon == 20.0
    route = IndexSet.from_config(index_set_config("dominoes"), ["a", "b"])
    np.testing.assert_array_equal(route.future_times, [0.5, 1.0, 1.5, 2.0, 2.5])
    np.testing.assert_array_equal(route.observation_times, np.arange(1.0, 14.0))
    # Entries past the episode's end are not in the set.
    mask = route.mask
    assert mask[:11].all() and mask[12].tolist() == [True, True, False, False, False]
    assert ceiling.mask.sum() == sum(min(80, round((20 - t) / 0.1)) for t in range(1, 20))
    assert index_set_config("stack") is ROUTE_INDEX and index_set_config("ceiling") is CEILING_INDEX
    with pytest.raises(ValueError, match="no conformal index set"):
        index_set_config("kitchen")
    with pytest.raises(CalibrationError, match="horizon"):
        IndexSet(("a",), np.array([1.0]), np.array([0.5]), horizon=1.2)
    with pytest.raises(CalibrationError, match="increasing"):
        IndexSet(("a",), np.array([1.0]), np.array([0.5, 0.1]))
    with pytest.raises(CalibrationError, match="distinct"):
        IndexSet(("a", "a"), np.array([1.0]), np.array([0.5]))


def test_every_benchmark_object_is_in_its_scenario_index_set():
    for case in registry.load_cases():
        scene = registry.scenario(case.scenario).build_scene(case)
        ids = {o.object_id for o in scene.objects}
        assert ids <= set(CALIBRATED_OBJECTS[case.scenario]), case.case_id
    # One trajectory's errors have a row per object; the calibrated set, per object and class.
    for scenario, objects in CALIBRATED_OBJECTS.items():
        rows, calibrated = object_index_set(scenario), scenario_index_set(scenario)
        assert rows.object_ids == objects and not rows.class_split
        assert calibrated.object_ids == class_keys(objects) and calibrated.class_split
        assert calibrated.shape == (len(objects) * len(EVENT_CLASSES), *rows.shape[1:])
        np.testing.assert_array_equal(calibrated.mask, rows.mask)
    ceiling = scenario_index_set("ceiling")
    assert ceiling.object_ids[:2] == ("panel@still", "panel@moving") and ceiling.horizon == 20.0
    for index_set in (object_index_set, scenario_index_set):
        with pytest.raises(ValueError, match="'kitchen'"):
            index_set("kitchen")


def test_the_workspace_reaches_past_the_start_and_the_goal():
    case = registry.load_cases()[0]
    x_min, x_max, y_max = workspace(case)
    assert x_min == case.start_x - WORKSPACE_MARGIN
    assert x_max == case.goal[0] + WORKSPACE_MARGIN and y_max == WORKSPACE_HALF_WIDTH


def test_rows_of_a_class_split_index_set_are_objects_in_classes():
    keys = class_keys(("panel", "ball"))
    assert keys == tuple(f"{o}@{c}" for o in ("panel", "ball") for c in EVENT_CLASSES)
    assert class_key("ball", "lost") == "ball@lost"
    # Saved trajectories keep classes as indices into EVENT_CLASSES: a new class is appended.
    assert " ".join(EVENT_CLASSES) == "still moving unseen doubtful grounded lost away unsettled"
    with pytest.raises(CalibrationError, match="unknown event class"):
        class_key("ball", "rolling")
    split = IndexSet(keys, np.array([1.0]), np.array([0.5]))
    assert row_classes(split) == EVENT_CLASSES * 2
    with pytest.raises(CalibrationError, match="not object@class"):
        row_classes(IndexSet(("panel", "ball"), np.array([1.0]), np.array([0.5])))
    with pytest.raises(CalibrationError, match="mixes"):
        IndexSet(("panel@still", "ball"), np.array([1.0]), np.array([0.5]))


def test_sigma_lookup_never_undercuts_a_calibrated_neighbour():
    index = IndexSet(("panel", "ball"), np.array([2.0, 3.0, 4.0]), np.array([0.1, 0.5, 1.0, 2.5]))
    j, o, f = np.meshgrid(*(np.arange(n) for n in index.shape), indexing="ij")
    sigma = 0.05 * (1 + j) * (1 + o) * np.array([1.0, 3.0, 2.0, 1.5])[f]
    s = np.array([0.0, 0.1, 0.3, 0.5, 2.5, 4.0])
    row = sigma_lookup(index, sigma, "ball", 3.0, s)
    expected_row = sigma[1, 1]
    np.testing.assert_allclose(
        row,
        [
            expected_row[0],  # before the first calibrated future time: the first
            expected_row[0],
            max(expected_row[0], expected_row[1]),  # between: the larger
            expected_row[1],
            expected_row[3],
            expected_row.max(),  # beyond the last: the largest
        ],
    )
    between = sigma_lookup(index, sigma, "ball", 3.4, np.array([0.5]))
    assert between[0] == max(sigma[1, 1, 1], sigma[1, 2, 1])
    assert sigma_lookup(index, sigma, "ball", 3.0 + 1e-8, np.array([0.5]))[0] == sigma[1, 1, 1]
    with pytest.raises(CalibrationError, match="outside the calibrated window"):
        sigma_lookup(index, sigma, "ball", 4.5, s)
    with pytest.raises(CalibrationError, match="not in the calibration"):
        sigma_lookup(index, sigma, "crate", 3.0, s)
