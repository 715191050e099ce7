"""Vectorised quaternion helpers, (x, y, z, w) order, Hamilton product, right-handed.

Shared by the fixture generator, the record-to-BVH conversion, the BVH codecs and the tests so
that one convention holds everywhere: all Euler / quaternion math of the package lives here.
Every function broadcasts over leading axes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])

_AXES = {"X": np.array([1.0, 0.0, 0.0]), "Y": np.array([0.0, 1.0, 0.0]),
         "Z": np.array([0.0, 0.0, 1.0])}

#: The six Euler orders a BVH broadcast can use.
ROTATION_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (apply b first, then a, to a vector)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b), -1, 0)
    return np.stack(
        (
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ),
        axis=-1,
    )


def conjugate(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q)
    return np.concatenate((-q[..., :3], q[..., 3:]), axis=-1)


def normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def canonical(q: np.ndarray) -> np.ndarray:
    """The same rotation with w >= 0, so that q and -q compare equal."""
    q = np.asarray(q)
    return np.where(q[..., 3:4] < 0, -q, q)


def from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = np.asarray(angle, dtype=np.float64)[..., None] / 2.0
    return np.concatenate((axis * np.sin(half), np.cos(half)), axis=-1)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v by unit quaternions q."""
    q = np.asarray(q)
    v = np.asarray(v)
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross's products in its order (the same bits), without its per-call axis handling,
    which costs more than the arithmetic on one frame's 59 segments."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def from_euler(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """q = q_a1(angle1) * q_a2(angle2) * q_a3(angle3) for order "a1a2a3" (BVH channel order)."""
    order = check_order(order)
    angles = np.radians(np.asarray(angles_deg, dtype=np.float64))
    out = None
    for k, axis in enumerate(order):
        qk = from_axis_angle(np.broadcast_to(_AXES[axis], (*angles.shape[:-1], 3)), angles[..., k])
        out = qk if out is None else multiply(out, qk)
    return out


def to_euler(q: np.ndarray, order: str) -> np.ndarray:
    """Inverse of ``from_euler``: angles in degrees, in channel order, via the rotation matrix."""
    order = check_order(order)
    m = to_matrix(normalize(q))
    i, j, k = ("XYZ".index(a) for a in order)
    # R = R_i(a) R_j(b) R_k(c). sign = +1 for cyclic (XYZ, YZX, ZXY) orders.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    # m[i,k] = sign sin b; hypot(m[i,i], m[i,j]) = cos b (b in [-90, 90]): atan2 of the two
    # keeps b exact near +-90 degrees, where arcsin loses half the digits.
    cb = np.hypot(m[..., i, i], m[..., i, j])
    b = np.arctan2(sign * m[..., i, k], cb)
    a = np.arctan2(-sign * m[..., j, k], m[..., k, k])
    c = np.arctan2(-sign * m[..., i, j], m[..., i, i])
    # Gimbal lock only where cos b vanishes to rounding: a and c are then one rotation, put
    # into the first angle (the error of doing so is below 1e-7 degrees at this threshold).
    lock = cb < 1e-9
    if np.any(lock):
        a_lock = np.arctan2(sign * m[..., k, j], m[..., j, j])
        a = np.where(lock, a_lock, a)
        c = np.where(lock, 0.0, c)
    return np.degrees(np.stack((a, b, c), axis=-1))


def to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)), -1),
            np.stack((2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)), -1),
            np.stack((2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)), -1),
        ),
        axis=-2,
    )


def angular_velocity(q0: np.ndarray, q1: np.ndarray, dt: float, *, body: bool = True) -> np.ndarray:
    """Mean angular velocity (rad/s) taking q0 to q1 in dt; in the body frame unless told."""
    d = multiply(conjugate(q0), q1) if body else multiply(q1, conjugate(q0))
    d = canonical(d)
    vec = d[..., :3]
    s = np.linalg.norm(vec, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s[..., 0], d[..., 3])
    with np.errstate(invalid="ignore", divide="ignore"):
        axis = np.where(s > 1e-12, vec / np.maximum(s, 1e-300), 0.0)
    return axis * (angle / dt)[..., None]


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical interpolation from q0 (u = 0) to q1 (u = 1) along the shorter arc."""
    q0 = normalize(q0)
    q1 = normalize(q1)
    u = np.asarray(u, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    near = s < 1e-9
    safe = np.where(near, 1.0, s)
    w0 = np.where(near, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    w1 = np.where(near, u, np.sin(u * theta) / safe)
    return normalize(w0 * q0 + w1 * q1)


def check_order(order: str) -> str:
    """``order`` upper-cased when it is one of ``ROTATION_ORDERS``; ValueError otherwise."""
    upper = order.upper()
    if upper not in ROTATION_ORDERS:
        known = ", ".join(ROTATION_ORDERS)
        raise ValueError(f"rotation order must be one of {known}, not {order!r}")
    return upper


_check_order = check_order  # the name this module used before


# --- Euler angles to quaternions, fast (the BVH hot path) ---------------------------------

_UNIT = {"X": 0, "Y": 1, "Z": 2}


def _basis_product(axes: Sequence[int]) -> np.ndarray:
    """The quaternion product of the imaginary units named by ``axes`` (x, y, z, w)."""
    q = np.array([0.0, 0.0, 0.0, 1.0])
    for a in axes:
        u = np.zeros(4)
        u[a] = 1.0
        q = multiply(q, u)
    return q


def _euler_matrix(order: str) -> np.ndarray:
    """(8, 4): q = sum over (i, j, k) in {c, s}^3 of h1_i h2_j h3_k times this row.

    Each elemental rotation is c_k + s_k u_k (half angles); expanding the product of three gives
    eight monomials, each a signed basis quaternion.
    """
    axes = [_UNIT[a] for a in order]
    rows = []
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                picked = [a for a, on in zip(axes, (i, j, k), strict=True) if on]
                rows.append(_basis_product(picked))
    return np.array(rows)


_EULER_MATRICES = {order: _euler_matrix(order) for order in ROTATION_ORDERS}
_HALF_RADIANS = np.pi / 360.0
_QUARTER_TURN = np.pi / 2.0


def euler_to_quat(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """Same as ``from_euler`` (q_a1 * q_a2 * q_a3, float64), as one matrix product: several
    times faster, which matters for BVH streams (59 joints a frame)."""
    matrix = _EULER_MATRICES.get(order)
    if matrix is None:
        matrix = _EULER_MATRICES[check_order(order)]
    angles = np.asarray(angles_deg)
    lead = angles.shape[:-1]
    flat = angles.reshape(-1, 3).T  # (3, n)
    n = flat.shape[1]
    cs = np.empty((2, 3, n))  # cos, sin of the half angles, float64
    np.multiply(flat, _HALF_RADIANS, out=cs[1], dtype=np.float64)
    np.add(cs[1], _QUARTER_TURN, out=cs[0])
    np.sin(cs, out=cs)
    pair = (cs[:, None, 0] * cs[None, :, 1]).reshape(4, 1, n)
    mono = (pair * cs[None, :, 2]).reshape(8, n)
    return (matrix.T @ mono).T.reshape(*lead, 4)
