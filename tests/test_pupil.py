"""Pupil mask and low-order modes: geometry and orthonormality."""

import numpy as np
import pytest

from telemetry_tools.errors import TTError
from telemetry_tools.optics.pupil import (
    MODE_NAMES,
    circular_mask,
    mode_basis,
    pixel_coordinates,
    remove_modes,
)


@pytest.mark.parametrize("n, count", [(24, 448), (48, 1804)])
def test_mask_counts(n, count):
    mask = circular_mask(n)
    assert mask.shape == (n, n) and mask.dtype == bool
    assert int(mask.sum()) == count


@pytest.mark.parametrize("n", [7, 24, 31, 48])
@pytest.mark.parametrize("obstruction", [0.0, 0.14, 0.3])
def test_mask_is_the_pixel_centre_annulus(n, obstruction):
    mask = circular_mask(n, obstruction)
    x, y = pixel_coordinates(n)
    r = np.hypot(x, y)
    inside = (r <= n / 2) & (r >= obstruction * n / 2)
    np.testing.assert_array_equal(mask, inside)
    # symmetric under the square's flips and transpose
    np.testing.assert_array_equal(mask, mask[::-1])
    np.testing.assert_array_equal(mask, mask[:, ::-1])
    np.testing.assert_array_equal(mask, mask.T)
    if obstruction > 0:
        assert not mask[n // 2, n // 2]


def test_obstruction_area_fraction():
    n = 200
    full = circular_mask(n).sum()
    obs = circular_mask(n, 0.3).sum()
    assert obs / full == pytest.approx(1 - 0.3**2, abs=0.01)


@pytest.mark.parametrize("modes", [("piston", "tip", "tilt"), MODE_NAMES, ("tilt",)])
def test_mode_basis_orthonormal_and_spans_modes(modes):
    mask = circular_mask(24, 0.2)
    b = mode_basis(mask, modes)
    assert b.shape == (int(mask.sum()), len(modes))
    np.testing.assert_allclose(b.T @ b, np.eye(len(modes)), atol=1e-12)
    x, y = pixel_coordinates(24)
    raw = {"piston": np.ones(mask.sum()), "tip": x[mask], "tilt": y[mask]}
    for name, v in raw.items():
        if name in modes:
            rest = v - b @ (b.T @ v)
            assert np.linalg.norm(rest) < 1e-10 * np.linalg.norm(v)


def test_ptt_basis_is_piston_x_y():
    mask = circular_mask(48)
    b = mode_basis(mask)
    m = mask.sum()
    np.testing.assert_allclose(b[:, 0], 1 / np.sqrt(m), rtol=1e-12)
    x, y = pixel_coordinates(48)
    np.testing.assert_allclose(b[:, 1], x[mask] / np.linalg.norm(x[mask]), atol=1e-12)
    np.testing.assert_allclose(b[:, 2], y[mask] / np.linalg.norm(y[mask]), atol=1e-12)


def test_remove_modes_projects_out_and_keeps_the_rest():
    rng = np.random.default_rng(0)
    mask = circular_mask(24)
    b = mode_basis(mask)
    frames = rng.normal(size=(50, mask.sum())) * 3 + 7.0
    out = remove_modes(frames, b)
    assert np.abs(out @ b).max() < 1e-12 * np.abs(frames).max() * np.sqrt(mask.sum())
    np.testing.assert_allclose(remove_modes(out, b), out, atol=1e-12)
    # content orthogonal to the modes is untouched
    ortho = out.copy()
    np.testing.assert_allclose(remove_modes(ortho + 5 * b[:, 1], b), ortho, atol=1e-10)


def test_remove_modes_keeps_float32_and_does_not_modify_input():
    mask = circular_mask(24)
    b = mode_basis(mask)
    frames = np.random.default_rng(1).normal(size=(4, mask.sum())).astype(np.float32) + 1
    before = frames.copy()
    out = remove_modes(frames, b)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(frames, before)
    assert np.abs(out.astype(np.float64) @ b).max() < 1e-5


@pytest.mark.parametrize("call", [
    lambda: circular_mask(1),
    lambda: circular_mask(24.5),
    lambda: circular_mask(24, 1.0),
    lambda: circular_mask(24, -0.1),
    lambda: mode_basis(circular_mask(24), ("piston", "coma")),
    lambda: mode_basis(circular_mask(24), ("tip", "tip")),
    lambda: remove_modes(np.zeros((3, 10)), mode_basis(circular_mask(24))),
])
def test_bad_input_is_one_line_tterror(call):
    with pytest.raises(TTError) as info:
        call()
    assert "\n" not in str(info.value)
