"""Occupancy values: validation, whole plane, constant geometry, interpolation."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pss_drake.occupancy import Occupancy, constant_occupancy, interpolate, whole_plane


def _occupancy(n_obj=2, times=(0.1, 0.2, 0.4), t_k=0.0, seed=0):
    rng = np.random.default_rng(seed)
    times = np.asarray(times, dtype=float)
    return Occupancy(
        rng.normal(size=(n_obj, times.size, 2)),
        rng.uniform(0.1, 0.5, size=(n_obj, times.size)),
        times,
        t_k,
        object_ids=tuple(f"o{j}" for j in range(n_obj)),
    )


def test_valid_occupancy_holds_read_only_arrays():
    occ = _occupancy()
    assert occ.valid and not occ.is_whole_plane
    assert (occ.n_objects, occ.n_times) == (2, 3)
    with pytest.raises(ValueError):
        occ.centers[0, 0, 0] = 1.0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(centers=np.zeros((2, 3))), "centers must have shape"),
        (dict(radii=np.zeros((2, 4))), "radii must have shape"),
        (dict(times=np.array([0.1, 0.1, 0.2])), "strictly increasing"),
        (dict(radii=-np.ones((2, 3))), "≥ 0"),
        (dict(object_ids=("a",)), "1 names for 2 objects"),
        (dict(classes=("still",)), "classes has 1 entries for 2 objects"),
        (dict(t_k=np.nan), "t_k must be finite"),
    ],
)
def test_invalid_occupancy_raises_with_a_clear_message(kwargs, message):
    base = dict(centers=np.zeros((2, 3, 2)), radii=np.ones((2, 3)), times=[0.1, 0.2, 0.3], t_k=0.0)
    base.update(kwargs)
    with pytest.raises(ValueError, match=message):
        Occupancy(**base)


def test_nan_disks_must_be_whole_plane_instead():
    centers = np.zeros((1, 2, 2))
    centers[0, 1, 0] = np.nan
    with pytest.raises(ValueError, match="whole_plane"):
        Occupancy(centers, np.ones((1, 2)), [0.1, 0.2], 0.0)


def test_whole_plane_is_invalid_and_cannot_be_interpolated():
    occ = whole_plane(3.0, ("panel",))
    assert occ.is_whole_plane and not occ.valid
    assert occ.object_ids == ("panel",) and occ.t_k == 3.0
    with pytest.raises(ValueError, match="whole plane"):
        interpolate(occ, np.array([3.5]))


def test_empty_occupancy_has_no_objects():
    occ = Occupancy.empty(1.0)
    c, r = interpolate(occ, np.array([1.0, 2.0]))
    assert c.shape == (0, 2, 2) and r.shape == (0, 2)


@given(st.floats(-5, 5), st.floats(0.1, 8), st.floats(-1, 20))
@settings(max_examples=30, deadline=None)
def test_constant_occupancy_holds_current_geometry(t_k, horizon, tau):
    centers = np.array([[1.0, 2.0], [-3.0, 0.5]])
    radii = np.array([0.3, 0.7])
    occ = constant_occupancy(centers, radii, t_k, horizon)
    assert occ.times[0] == t_k and occ.times[-1] == pytest.approx(t_k + horizon)
    c, r = interpolate(occ, np.array([t_k + tau]))
    np.testing.assert_allclose(c[:, 0], centers)
    np.testing.assert_allclose(r[:, 0], radii)


def test_constant_occupancy_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="radii must be"):
        constant_occupancy(np.zeros((2, 2)), np.zeros(3), 0.0, 1.0)
    with pytest.raises(ValueError, match="horizon"):
        constant_occupancy(np.zeros((1, 2)), np.zeros(1), 0.0, 0.0)


@given(
    st.lists(st.floats(0.01, 1.0), min_size=2, max_size=8),
    st.lists(st.floats(-0.5, 1.5), min_size=1, max_size=10),
    st.integers(0, 1000),
)
@settings(max_examples=50, deadline=None)
def test_interpolation_is_piecewise_linear_and_clamped(gaps, fractions, seed):
    times = np.cumsum(gaps)
    occ = _occupancy(n_obj=3, times=times, seed=seed)
    tau = times[0] + np.asarray(fractions) * (times[-1] - times[0])
    c, r = interpolate(occ, tau)
    for j in range(3):
        for axis in range(2):
            expected = np.interp(tau, times, occ.centers[j, :, axis])
            np.testing.assert_allclose(c[j, :, axis], expected, atol=1e-12)
        np.testing.assert_allclose(r[j], np.interp(tau, times, occ.radii[j]), atol=1e-12)


def test_interpolation_hits_the_nodes():
    occ = _occupancy(times=(0.5, 1.0, 2.0))
    c, r = interpolate(occ, occ.times)
    np.testing.assert_allclose(c, occ.centers)
    np.testing.assert_allclose(r, occ.radii)
