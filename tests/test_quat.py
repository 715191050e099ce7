"""The quaternion conventions every layer shares: Hamilton product, x,y,z,w, BVH Euler order."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mocapstream import quat


def _matrix(axis: str, deg: float) -> np.ndarray:
    t = np.radians(deg)
    c, s = np.cos(t), np.sin(t)
    return {
        "X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


@pytest.mark.parametrize("order", quat.ROTATION_ORDERS)
def test_from_euler_is_the_channel_product(order: str) -> None:
    angles = np.array([25.0, -40.0, 110.0])
    expected = _matrix(order[0], 25.0) @ _matrix(order[1], -40.0) @ _matrix(order[2], 110.0)
    np.testing.assert_allclose(quat.to_matrix(quat.from_euler(angles, order)), expected,
                               atol=1e-12)


angle = st.floats(-179.0, 179.0)
middle = st.one_of(st.floats(-89.999, 89.999),
                   st.sampled_from([90.0, -90.0]),
                   st.floats(89.99, 90.0), st.floats(-90.0, -89.99))


@given(st.sampled_from(quat.ROTATION_ORDERS), angle, middle, angle)
def test_to_euler_recomposes_the_same_rotation_even_near_gimbal_lock(order, a, b, c) -> None:
    q = quat.from_euler(np.array([a, b, c]), order)
    back = quat.from_euler(quat.to_euler(q, order), order)
    np.testing.assert_allclose(quat.canonical(back), quat.canonical(q), atol=1e-8)


def test_rotate_multiply_conjugate_agree() -> None:
    rng = np.random.default_rng(2)
    q = quat.normalize(rng.standard_normal((50, 4)))
    r = quat.normalize(rng.standard_normal((50, 4)))
    v = rng.standard_normal((50, 3))
    np.testing.assert_allclose(quat.rotate(quat.multiply(q, r), v),
                               quat.rotate(q, quat.rotate(r, v)), atol=1e-12)
    np.testing.assert_allclose(quat.rotate(quat.conjugate(q), quat.rotate(q, v)), v, atol=1e-12)


def test_angular_velocity_of_a_constant_spin() -> None:
    axis = np.array([0.0, 0.6, 0.8])
    q0 = quat.from_axis_angle(axis, 0.3)
    q1 = quat.from_axis_angle(axis, 0.3 + 2.0 * 0.01)  # 2 rad/s for 10 ms
    np.testing.assert_allclose(quat.angular_velocity(q0, q1, 0.01), 2.0 * axis, atol=1e-9)
