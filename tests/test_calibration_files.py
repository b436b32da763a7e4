"""Calibrations as values and files: calibrate_set's sigma per part and one joint q_hat, the
versioned file and its refusals, labels, and the cached load."""

import json
import math
import os

import numpy as np
import pytest

from pss_drake.calibration.classes import split_by_class
from pss_drake.calibration.conformal import q_hat, scores, sigma_table
from pss_drake.calibration.files import (
    CALIBRATION_VERSION,
    SHIPPED,
    Calibration,
    CalibrationSet,
    calibrate_set,
    calibration_file,
    calibration_label,
    calibration_to_dict,
    load_calibration,
    same_calibration,
    save_calibration,
)
from pss_drake.calibration.index_set import (
    EVENT_CLASSES,
    CalibrationError,
    IndexSet,
    class_keys,
    row_classes,
)


def _rayleigh(rng, scale, n):
    """Planar Gaussian error norms, per index scale (…): (n, *scale.shape)."""
    return scale * np.linalg.norm(rng.normal(size=(n, *scale.shape, 2)), axis=-1)


def _class_split(rng, objects, observation_times, future_times, n, scale, horizon=None):
    """A class-split index set of ``objects`` and ``n`` trajectories' errors on it: Rayleigh
    errors of ``scale`` per object, each answer filed under a random class."""
    index = IndexSet(class_keys(objects), observation_times, future_times, horizon)
    errors = _rayleigh(rng, np.full((len(objects), *index.shape[1:]), scale), n)
    classes = rng.integers(0, len(EVENT_CLASSES), size=errors.shape[:3])
    return index, split_by_class(errors, classes)


def _small_set():
    """A one-part set (``ceiling``, rows panel@…): q_hat = 2 (δ = 0.5, scores 1, 2, 3)."""
    index = IndexSet(class_keys(("panel",)), np.array([2.0, 3.0]), np.array([0.1, 0.5, 1.0]))
    sigma = 0.1 * (1 + np.arange(index.size)).reshape(index.shape)
    return CalibrationSet(
        index_sets={"ceiling": index},
        sigma={"ceiling": sigma},
        scores={"ceiling": np.array([1.0, 2.0, 3.0])},
        q_hat=2.0,
        delta=0.5,
        n_train={"ceiling": 10},
    )


def test_calibrate_and_file_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    obs, fut = np.array([1.0, 1.05]), np.array([0.1, 0.2, 0.3])
    index, train = _class_split(rng, ("panel",), obs, fut, 50, 0.1)
    cal_errors = _class_split(rng, ("panel",), obs, fut, 40, 0.1)[1]
    cal_errors[5, 0] = np.inf  # a missing prediction scores +inf
    made = calibrate_set(
        {"ceiling": train},
        {"ceiling": cal_errors},
        {"ceiling": index},
        delta=0.1,
        settings={"predictor": "x"},
    )
    cal = made.part("ceiling")
    assert cal.n_train == 50 and cal.n_cal == 40 and cal.scores[5] == np.inf
    sigma = sigma_table(train, index.mask, row_classes(index))
    np.testing.assert_array_equal(cal.sigma, sigma)
    assert cal.q_hat == made.q_hat == q_hat(scores(cal_errors, sigma, index.mask), 0.1)
    path = save_calibration(tmp_path / "cal" / "ceiling.json", made)
    loaded = load_calibration(path).part("ceiling")
    np.testing.assert_array_equal(loaded.sigma, cal.sigma)
    np.testing.assert_array_equal(loaded.scores, cal.scores)
    np.testing.assert_array_equal(loaded.index_set.observation_times, [1.0, 1.05])
    assert loaded.index_set.object_ids == index.object_ids
    assert loaded.q_hat == cal.q_hat and loaded.delta == 0.1 and loaded.n_train == 50
    assert loaded.settings["predictor"] == "x" and "utc" in loaded.created
    raw = json.loads(path.read_text())
    assert raw["version"] == CALIBRATION_VERSION and raw["quantile"] == "joint"
    # q_hat = ∞ round-trips too.
    small = calibrate_set({"ceiling": train}, {"ceiling": cal_errors[:5]}, {"ceiling": index})
    assert small.q_hat == math.inf
    assert load_calibration(save_calibration(tmp_path / "small.json", small)).q_hat == math.inf


def test_calibration_set_has_one_joint_q_hat_over_its_parts(tmp_path):
    rng = np.random.default_rng(5)
    ceiling, train_c = _class_split(
        rng, ("panel",), np.array([1.0, 2.0]), np.array([0.5, 1.0]), 30, 0.3, horizon=2.5
    )
    route, train_r = _class_split(
        rng, ("ball", "slab0"), np.array([1.0]), np.array([0.5, 1.0, 1.5]), 30, 0.1
    )
    train = {"ceiling": train_c, "route": train_r}
    cal_errors = {
        "ceiling": _class_split(
            rng, ("panel",), ceiling.observation_times, ceiling.future_times, 25, 0.3
        )[1],
        "route": _class_split(
            rng, ("ball", "slab0"), route.observation_times, route.future_times, 15, 0.1
        )[1],
    }
    parts = {"ceiling": ceiling, "route": route}
    cal = calibrate_set(train, cal_errors, parts, delta=0.1, settings={"predictor": "x"})
    assert cal.parts == ("ceiling", "route") and cal.n_cal == 40
    sigma = {k: sigma_table(train[k], parts[k].mask, row_classes(parts[k])) for k in parts}
    joint = np.concatenate([scores(cal_errors[k], sigma[k], parts[k].mask) for k in parts])
    assert cal.q_hat == q_hat(joint, 0.1)
    np.testing.assert_array_equal(cal.all_scores(), joint)
    part = cal.part("route")
    assert isinstance(part, Calibration) and part.q_hat == cal.q_hat and part.n_cal == 40
    np.testing.assert_array_equal(part.sigma, sigma["route"])
    assert part.settings["part"] == "route" and part.settings["predictor"] == "x"
    with pytest.raises(CalibrationError, match="no calibrated part"):
        cal.part("kitchen")
    loaded = load_calibration(save_calibration(tmp_path / "set.json", cal))
    assert isinstance(loaded, CalibrationSet) and loaded.parts == cal.parts
    assert loaded.index_sets["ceiling"].horizon == 2.5
    for k in parts:
        np.testing.assert_array_equal(loaded.sigma[k], cal.sigma[k])
        np.testing.assert_array_equal(loaded.scores[k], cal.scores[k])
    assert loaded.q_hat == cal.q_hat and loaded.n_train == {"ceiling": 30, "route": 30}


def test_a_part_without_calibration_trajectories_has_sigma_and_no_scores():
    rng = np.random.default_rng(5)
    obs, fut = np.array([1.0]), np.array([0.5, 1.0])
    ceiling, train_c = _class_split(rng, ("panel",), obs, fut, 30, 0.3)
    route, train_r = _class_split(rng, ("ball",), obs, fut, 30, 0.1)
    cal_c = _class_split(rng, ("panel",), obs, fut, 25, 0.3)[1]
    parts = {"ceiling": ceiling, "route": route}
    train = {"ceiling": train_c, "route": train_r}
    cal = calibrate_set(train, {"ceiling": cal_c, "route": np.zeros(0)}, parts, delta=0.1)
    assert cal.scores["route"].size == 0 and cal.n_cal == 25
    assert cal.q_hat == q_hat(cal.scores["ceiling"], 0.1)
    np.testing.assert_array_equal(
        cal.part("route").sigma, sigma_table(train_r, route.mask, row_classes(route))
    )


def test_calibrate_set_fills_an_empty_row_from_its_class_and_needs_class_rows():
    # Every training answer of the ball is moving, of the panel still or moving: ball@still
    # takes panel@still's sigma (0.2), not the largest row's (the ball moving, 1.0).
    index = IndexSet(class_keys(("panel", "ball")), np.array([1.0]), np.array([0.5, 1.0]))
    still, moving = EVENT_CLASSES.index("still"), EVENT_CLASSES.index("moving")
    errors = np.broadcast_to(np.array([0.2, 1.0])[:, None, None], (4, 2, 1, 2)).copy()
    classes = np.array([[[still], [moving]], [[moving], [moving]]] * 2)
    errors[1::2, 0] = 0.5  # the panel's moving answers
    train = split_by_class(errors, classes)
    cal = calibrate_set({"p": train}, {"p": train}, {"p": index}, delta=0.5)
    rows = {key: k for k, key in enumerate(index.object_ids)}
    sigma = cal.sigma["p"]
    np.testing.assert_allclose(sigma[rows["panel@still"]], 0.2)
    np.testing.assert_allclose(sigma[rows["panel@moving"]], 0.5)
    np.testing.assert_allclose(sigma[rows["ball@moving"]], 1.0)
    np.testing.assert_allclose(sigma[rows["ball@still"]], 0.2)
    # A class no row of any object had: the largest of all rows.
    np.testing.assert_allclose(sigma[rows["ball@lost"]], 1.0)
    plain = IndexSet(("panel", "ball"), np.array([1.0]), np.array([0.5, 1.0]))
    with pytest.raises(CalibrationError, match="not object@class"):
        calibrate_set({"p": errors}, {"p": errors}, {"p": plain})
    with pytest.raises(CalibrationError, match="no training or calibration errors"):
        calibrate_set({"p": train}, {}, {"p": index})
    with pytest.raises(CalibrationError, match="shape"):
        calibrate_set({"p": train[:, :3]}, {"p": train}, {"p": index})


def _corrupt(tmp_path, edit, name="bad.json"):
    raw = calibration_to_dict(_small_set())
    edit(raw)
    path = tmp_path / name
    path.write_text(json.dumps(raw))
    return path


def _part(raw):
    return raw["parts"]["ceiling"]


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda r: r.update(version=CALIBRATION_VERSION + 1), "version"),
        (lambda r: r.update(schema="something-else"), "not a calibration file"),
        (
            lambda r: r.update(quantile="part"),
            "quantile 'part'; this code reads per_scenario and joint",
        ),
        (lambda r: _part(r)["sigma"].pop(), "shape"),
        (lambda r: _part(r)["sigma"][0][0].__setitem__(0, None), "non-finite"),
        (lambda r: _part(r)["sigma"][0][0].__setitem__(0, 0.01), "sigma must be finite and >="),
        (lambda r: r.update(q_hat=1.5), "does not match"),
        (lambda r: r.update(n_cal=7), "n_cal"),
        (lambda r: _part(r).update(n_train=2.5), "n_train must be an integer"),
        (lambda r: _part(r)["scores"].__setitem__(0, "nan"), "scores"),
        (lambda r: _part(r).pop("scores"), "missing fields"),
        (lambda r: r.pop("parts"), "missing fields"),
        (lambda r: r.pop("quantile"), "missing fields"),
        (lambda r: r.update(parts={}), "non-empty"),
        (lambda r: _part(r)["index_set"].update(future_times=[0.5, 0.1, 1.0]), "increasing"),
    ],
)
def test_load_refuses_bad_files(tmp_path, edit, message):
    with pytest.raises(CalibrationError, match=message):
        load_calibration(_corrupt(tmp_path, edit))


def test_the_unchanged_file_loads(tmp_path):
    loaded = load_calibration(_corrupt(tmp_path, lambda r: None))
    assert loaded.parts == ("ceiling",) and loaded.q_hat == 2.0
    np.testing.assert_array_equal(loaded.sigma["ceiling"], _small_set().sigma["ceiling"])


def test_load_refuses_nan_non_json_and_missing_files(tmp_path):
    raw = calibration_to_dict(_small_set())
    _part(raw)["sigma"][0][0][0] = float("nan")
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(raw))  # writes a bare NaN
    with pytest.raises(CalibrationError, match="non-finite"):
        load_calibration(path)
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_calibration(tmp_path / "junk.json")
    with pytest.raises(CalibrationError, match="no calibration file"):
        load_calibration(tmp_path / "none.json")
    with pytest.raises(CalibrationError, match="no calibration file"):
        calibration_file(tmp_path / "none.json")


def test_calibration_refuses_bad_sigma():
    index = IndexSet(("a",), np.array([1.0]), np.array([0.5]))
    with pytest.raises(CalibrationError, match="finite"):
        Calibration(index, np.array([[[np.inf]]]), np.array([1.0]), math.inf, 0.05, 1)
    with pytest.raises(CalibrationError, match="shape"):
        Calibration(index, np.ones((1, 2, 1)), np.array([1.0]), math.inf, 0.05, 1)


def test_a_calibration_set_refuses_parts_that_do_not_match():
    good = _small_set()
    fields = {
        "index_sets": good.index_sets,
        "sigma": good.sigma,
        "scores": good.scores,
        "q_hat": good.q_hat,
        "delta": good.delta,
        "n_train": good.n_train,
    }
    with pytest.raises(CalibrationError, match="at least one part"):
        CalibrationSet(**{**fields, "index_sets": {}})
    with pytest.raises(CalibrationError, match="sigma has parts"):
        CalibrationSet(**{**fields, "sigma": {"stack": good.sigma["ceiling"]}})
    with pytest.raises(CalibrationError, match="n_train has parts"):
        CalibrationSet(**{**fields, "n_train": {}})
    with pytest.raises(CalibrationError, match="does not match"):
        CalibrationSet(**{**fields, "q_hat": 3.0})


def test_labels_name_the_contents_of_a_calibration_file(tmp_path):
    path = save_calibration(tmp_path / "a.json", _small_set())
    label = calibration_label(path)
    assert label.startswith(f"{path}@") and len(label.rsplit("@", 1)[1]) == 12
    # The same contents under another path are the same calibration; changed, another.
    copy = tmp_path / "b.json"
    copy.write_bytes(path.read_bytes())
    assert calibration_label(copy) != label and same_calibration(calibration_label(copy), label)
    raw = json.loads(path.read_text())
    raw["created"]["utc"] = "another run"
    copy.write_text(json.dumps(raw))
    assert not same_calibration(calibration_label(copy), label)
    assert same_calibration(None, None) and not same_calibration(None, label)
    assert calibration_label(None).startswith(f"{SHIPPED}@")


def test_a_calibration_file_is_read_once_while_it_is_unchanged(tmp_path):
    path = save_calibration(tmp_path / "a.json", _small_set())
    first = calibration_file(path)
    assert calibration_file(path) is first and first.q_hat == 2.0
    # Rewritten (a newer modification time): read again.
    raw = json.loads(path.read_text())
    raw["settings"]["note"] = "rewritten"
    path.write_text(json.dumps(raw))
    stat = path.stat()
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))
    again = calibration_file(path)
    assert again is not first and again.settings["note"] == "rewritten"
