"""Synthetic captures that obey the physics of the record, for tests and the demo without a suit.

What ``generate`` models, and the choices it makes where MocapApi's data description
(docs/RECORD.md) is silent:

- **Skeleton.** An adult of about 1.78 m arm span in a T-pose facing +Z, Y up, right hand towards
  -X (Axis Studio's BVH convention, in metres here). Finger offsets follow Noitom's default hand.
  Forward kinematics runs along ``skeleton.parents`` (MocapApi's table: the shoulders hang from
  Spine1), so every bone length ``|joint_posi[i] - joint_posi[parent[i]]|`` is constant.
- **Motion.** Walking on a circle (radius 3 to 5 m, so positions stay near the origin and float32
  keeps precision) with vertical bob, lateral sway, pelvis rotation, counter-rotating spine, a
  stabilised head, arm swing with elbow flexion, and fists that slowly close and open. Every angle
  is an analytic, smooth function of time. The random seed varies speed, cadence, phase, amplitudes,
  radius, direction and the finger rhythm.
- **Time.** Frame ``k`` is at ``t = (start_frame + k) / rate_hz``, so the motion itself is a
  function of the absolute frame number (Lost bursts are drawn per call); phases are reduced so
  that a start frame near 2**32 keeps the derivatives exact.
- **Bone and joint fields.** ``bone_quat`` is the global segment orientation (identity in the
  T-pose); ``joint_posi`` the joint where the segment meets its parent (Hips: the root);
  ``joint_velo`` its time derivative, by central differences of the analytic motion over
  ``_H = 0.2 ms`` (error far below float32 resolution).
- **Sensors.** The 17 sensors of a Perception Neuron Studio body suit (``BODY_SENSORS``) plus, with
  ``gloves`` (default), one sensor on the proximal segment of each finger and thumb
  (``GLOVE_SENSORS``): 27 in all. Each sensor is strapped with a fixed, seeded mounting rotation
  ``m``: ``sensor_quat = bone_quat * m``. The sensor is modelled *at its segment's joint*, so that
  the record alone checks it: ``sensor_acce = R_s^T (p_ddot - g)`` with ``p`` the joint position,
  ``g = (0, -9.81, 0)`` (a sensor at rest reads +9.81 along world up); ``sensor_gyro`` the angular
  velocity in the sensor frame, ``2 vec(conj(q_s) dq_s/dt)``. No noise, no bias.
  Segments without a sensor carry copies of the nearest ancestor's sensor fields
  (``sensor_sources``), as Axis Studio's export does.
- **Lost.** Seeded bursts (3 frames to 0.5 s, about ``LOST_BURSTS_PER_SECOND`` per second over the
  whole suit, at least one) on sensor-bearing segments, never on the first or last frame. During a
  burst the sensor's own fields are derived: ``sensor_quat`` is the slerp and gyro / acceleration
  the linear interpolation between the last good frame before and the first good frame after it.
  Lost = 1 is set on the sensor's segment and on every segment that copies it, and those copies
  carry the derived values. The skeleton fields (bone, joint) stay the solved motion throughout:
  Axis Studio still solves the pose from the other sensors. Lost = 0 everywhere else.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import quat
from .record import FRAME_DTYPE
from .skeleton import AXIS_STUDIO, Skeleton
from .tpose import bone_offsets, tpose_positions

#: Standard gravity, m/s^2, along -Y (world up is +Y).
GRAVITY = np.array([0.0, -9.81, 0.0])

#: A Perception Neuron Studio body suit's 17 sensors; in real exports the joints without a sensor
#: of their own carry copies of the nearest parent sensor's data.
BODY_SENSORS: tuple[str, ...] = (
    "Hips", "RightUpLeg", "RightLeg", "RightFoot", "LeftUpLeg", "LeftLeg", "LeftFoot",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "Head", "Spine2",
)

#: Glove sensors: one on the proximal segment of each digit (our choice; see the module doc).
GLOVE_SENSORS: tuple[str, ...] = tuple(
    f"{side}Hand{digit}1"
    for side in ("Right", "Left")
    for digit in ("Thumb", "Index", "Middle", "Ring", "Pinky")
)

#: Mean number of Lost bursts per second of capture, over the whole suit.
LOST_BURSTS_PER_SECOND = 0.8
#: Shortest and longest Lost burst.
LOST_MIN_FRAMES = 3
LOST_MAX_SECONDS = 0.5

_H = 2e-4  # s, step of the central differences on the analytic motion
_BLOCK = 4096  # frames evaluated at once (bounds memory for long captures)
_DIGITS = ("Thumb", "Index", "Middle", "Ring", "Pinky")

def sensor_segments(skeleton: Skeleton = AXIS_STUDIO, *, gloves: bool = True) -> np.ndarray:
    """Indices of the segments that carry their own sensor, in index order."""
    names = BODY_SENSORS + (GLOVE_SENSORS if gloves else ())
    return np.array(sorted(skeleton.index(n) for n in names), dtype=np.int64)


def sensor_sources(skeleton: Skeleton = AXIS_STUDIO, *, gloves: bool = True) -> np.ndarray:
    """For each segment, the segment whose sensor it carries: itself or its nearest ancestor."""
    own = set(sensor_segments(skeleton, gloves=gloves).tolist())
    src = np.empty(len(skeleton), dtype=np.int64)
    for i, p in enumerate(skeleton.parents):
        src[i] = i if (i in own or p < 0) else src[p]
    return src


@dataclass(frozen=True)
class _Gait:
    """The seeded variations of one performer's walk."""

    speed: float  # m/s along the path
    cadence: float  # strides per second
    phase: float  # gait phase at t = 0, rad
    radius: float  # m
    direction: float  # +1 counter-clockwise seen from above, -1 clockwise
    theta0: float  # angle on the circle at t = 0, rad
    amp_legs: float
    amp_arms: float
    amp_torso: float
    bob: float  # m, vertical bob amplitude
    sway: float  # m, lateral sway amplitude
    curl_rate: float  # fist cycles per second
    curl_phase_r: float
    curl_phase_l: float
    amp_curl: float

    @classmethod
    def draw(cls, rng: np.random.Generator) -> _Gait:
        u = rng.uniform
        speed = u(1.1, 1.5)
        return cls(
            speed=speed,
            cadence=speed / u(1.35, 1.55),
            phase=u(0, 2 * np.pi),
            radius=u(3.0, 5.0),
            direction=float(rng.choice([-1.0, 1.0])),
            theta0=u(0, 2 * np.pi),
            amp_legs=u(0.85, 1.15),
            amp_arms=u(0.7, 1.3),
            amp_torso=u(0.8, 1.2),
            bob=u(0.018, 0.028),
            sway=u(0.015, 0.03),
            curl_rate=u(0.2, 0.4),
            curl_phase_r=u(0, 2 * np.pi),
            curl_phase_l=u(0, 2 * np.pi),
            amp_curl=u(0.6, 1.0),
        )


def _bump(x: np.ndarray, kappa: float) -> np.ndarray:
    """A smooth periodic bump, 1 at x = 0 (von Mises shape)."""
    return np.exp(kappa * (np.cos(x) - 1.0))


def _pose(
    t0: float, tau: np.ndarray, g: _Gait, skeleton: Skeleton
) -> tuple[np.ndarray, np.ndarray]:
    """Root position (M, 3) and local rotations (59, M, 4), segment-major, at times t0 + tau.

    Every phase is ``(w * t0 + c) mod 2 pi + w * tau``: a large ``t0`` (a high start frame) then
    costs a constant phase offset, not the precision of the differences over ``_H``.
    """
    m = tau.shape[0]

    def angle(w: float, c: float) -> np.ndarray:
        return (w * t0 + c) % (2 * np.pi) + w * tau

    phi = angle(2 * np.pi * g.cadence, g.phase)
    # Arc length with a small forward-speed ripple at the step frequency (integrated exactly).
    ripple = 0.03
    theta = angle(g.direction * g.speed / g.radius, g.theta0) - (
        g.direction * ripple * g.speed / (4 * np.pi * g.cadence * g.radius) * np.cos(2 * phi)
    )
    heading = -theta + (0.0 if g.direction > 0 else np.pi)  # yaw that faces along the path
    right = np.stack((-np.cos(heading), np.zeros(m), np.sin(heading)), -1)
    root = np.stack((g.radius * np.cos(theta), np.zeros(m), g.radius * np.sin(theta)), -1)
    root = root + right * (g.sway * np.sin(phi))[:, None]
    root[:, 1] = 0.925 - g.bob * np.cos(2 * phi)

    euler = np.zeros((len(skeleton), 3, m))  # degrees, YXZ: about Y, then X, then Z
    index = {n: i for i, n in enumerate(skeleton.names)}

    def put(name: str, yaw=0.0, pitch=0.0, roll=0.0) -> None:
        if name in index:
            euler[index[name]] = np.stack(np.broadcast_arrays(yaw, pitch, roll, tau)[:3])

    def put_sides(name: str, fn) -> None:
        """fn(side's gait phase, side) -> right-side (yaw, pitch, roll); the left side is the
        mirror image (x -> -x negates yaw and roll) half a stride later."""
        for side, shift, sign in (("Right", 0.0, 1.0), ("Left", np.pi, -1.0)):
            yaw, pitch, roll = fn(phi + shift, side)
            put(side + name, sign * yaw, pitch, sign * roll)

    al, aa, at = g.amp_legs, g.amp_arms, g.amp_torso
    pelvis_yaw = 5.0 * at * np.cos(phi)
    hips_pitch = 4.0 + 2.0 * np.cos(2 * phi)  # forward tilt
    put("Hips", np.degrees(heading) + pelvis_yaw, hips_pitch, 4.0 * at * np.sin(phi))

    # The thighs undo the pelvis roll (feet stay about hip width apart) and abduct slightly.
    put_sides("UpLeg", lambda p, _: (3 * np.sin(p), -al * (10 + 20 * np.cos(p)),
                                     -1.5 - 4.0 * at * np.sin(p)))
    put_sides("Leg", lambda p, _: (0.0, 5 + al * (12 * _bump(p - 0.9, 4) + 50 * _bump(p - 4.3, 3)),
                                   0.0))
    put_sides("Foot", lambda p, _: (0.0, -al * (8 * np.sin(p - 0.3) - 14 * _bump(p - 3.6, 5)),
                                    0.0))

    spine = [n for n in ("Spine", "Spine1", "Spine2", "Spine3") if n in index]
    for n in spine:
        put(n, -1.5 * pelvis_yaw / len(spine), -4.0 / len(spine),
            -4.0 * at * np.sin(phi) / len(spine))
    neck = [n for n in ("Neck", "Neck1", "Head") if n in index]
    for n in neck:  # the thorax turns by -0.5 * pelvis_yaw; the head keeps looking ahead
        put(n, 0.5 * pelvis_yaw / len(neck), 0.0, 0.0)
    if "Head" in index:
        euler[index["Head"], 1] = 3.0 * np.cos(2 * phi + 0.5)

    swing = lambda p: aa * (5.0 - 20.0 * np.cos(p))  # noqa: E731  arm forward when the leg is back
    put_sides("Shoulder", lambda p, _: (-3.0 * aa * np.cos(p), 0.0, 2.0 + 1.5 * np.cos(2 * p)))
    put_sides("Arm", lambda p, _: (0.0, -swing(p), 81.0))
    put_sides("ForeArm", lambda p, _: (18.0 + 0.4 * swing(p), 0.0, 0.0))
    put_sides("Hand", lambda p, _: (0.0, 4.0 * np.sin(p), 6.0 + 4.0 * np.cos(p)))

    for side, sign, cphase in (("Right", 1.0, g.curl_phase_r), ("Left", -1.0, g.curl_phase_l)):
        for k, digit in enumerate(_DIGITS):
            # Fist closes and opens (0 open .. 1 closed), thumb first, pinky last.
            rhythm = angle(2 * np.pi * g.curl_rate, cphase) - 0.25 * k
            fist = 0.5 * (1 - np.cos(rhythm)) * g.amp_curl
            if digit == "Thumb":
                put(f"{side}HandThumb1", sign * (-15 - 20 * fist), 0.0, sign * (10 + 15 * fist))
                put(f"{side}HandThumb2", 0.0, 0.0, sign * (10 + 25 * fist))
                put(f"{side}HandThumb3", 0.0, 0.0, sign * (10 + 30 * fist))
                continue
            spread = (k - 2.5) * 3.0 * (1 - fist)
            put(f"{side}InHand{digit}", 0.0, 0.0, sign * (2.0 + 3.0 * fist))
            put(f"{side}Hand{digit}1", sign * spread, 0.0, sign * (10 + 60 * fist))
            put(f"{side}Hand{digit}2", 0.0, 0.0, sign * (15 + 70 * fist))
            put(f"{side}Hand{digit}3", 0.0, 0.0, sign * (10 + 45 * fist))

    return root, _euler_yxz(np.radians(euler))


def _euler_yxz(angles: np.ndarray) -> np.ndarray:
    """q_Y(a) * q_X(b) * q_Z(c) in closed form (what ``quat.from_euler(deg, "YXZ")`` gives).

    ``angles`` is (..., 3, M) in radians, components first; the result is (..., M, 4).
    """
    s = np.sin(0.5 * angles)
    c = np.cos(0.5 * angles)
    sy, sx, sz = s[..., 0, :], s[..., 1, :], s[..., 2, :]
    cy, cx, cz = c[..., 0, :], c[..., 1, :], c[..., 2, :]
    return np.stack(
        (
            cy * sx * cz + sy * cx * sz,
            sy * cx * cz - cy * sx * sz,
            cy * cx * sz - sy * sx * cz,
            cy * cx * cz + sy * sx * sz,
        ),
        axis=-1,
    )


def _forward_kinematics(
    root: np.ndarray, local: np.ndarray, parents: np.ndarray, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Global orientations (59, M, 4) and joint positions (59, M, 3), segment-major so that each
    step of the walk down the tree works on contiguous arrays."""
    q = np.empty_like(local)
    p = np.empty((*local.shape[:-1], 3))
    q[0] = local[0]
    p[0] = root
    for i in range(1, local.shape[0]):
        par = parents[i]
        q[i] = quat.multiply(q[par], local[i])
        p[i] = p[par] + quat.rotate(q[par], offsets[i])
    return q, p


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniformly distributed unit quaternions, w >= 0."""
    return quat.canonical(quat.normalize(rng.normal(size=(n, 4))))


def _draw_bursts(
    rng: np.random.Generator, n: int, rate_hz: float, sensors: np.ndarray, per_second: float,
    exact: int | None = None,
) -> list[tuple[int, int, int]]:
    """(segment, first, end) Lost bursts, end exclusive, each with a good frame on both sides.

    ``exact``: that many bursts (drawn again while one would touch another of its sensor, so
    that each stays a run of its own), instead of a Poisson count at ``per_second``.
    """
    longest = max(LOST_MIN_FRAMES, round(LOST_MAX_SECONDS * rate_hz))
    if n < LOST_MIN_FRAMES + 2:
        return []
    count = max(1, int(rng.poisson(per_second * n / rate_hz))) if exact is None else exact
    taken: dict[int, list[tuple[int, int]]] = {}
    out: list[tuple[int, int, int]] = []
    for _ in range(count if exact is None else 100 * exact + 1000):
        if exact is not None and len(out) == exact:
            break
        seg = int(rng.choice(sensors))
        length = round(float(np.exp(rng.uniform(np.log(LOST_MIN_FRAMES), np.log(longest)))))
        length = min(length, n - 2)
        first = int(rng.integers(1, n - length))  # frames 1 .. n-1-length: good frames around
        end = first + length
        if any(first <= e and s <= end for s, e in taken.get(seg, [])):
            continue  # would touch another burst of the same sensor: drop it
        taken.setdefault(seg, []).append((first, end))
        out.append((seg, first, end))
    if exact is not None and len(out) < exact:
        raise BurstsDoNotFit(f"{exact} Lost bursts do not fit in {n} frames of "
                             f"{len(sensors)} sensors: {len(out)} did")
    return sorted(out)


class BurstsDoNotFit(ValueError):
    """More exact Lost bursts than a capture's frames and sensors can hold apart."""


def generate(
    n_frames: int,
    rate_hz: float = 60.0,
    *,
    seed: int | Sequence[int] = 0,
    lost_bursts: bool | int = True,
    avatar: int = 0,
    skeleton: Skeleton = AXIS_STUDIO,
    start_frame: int = 0,
    gloves: bool = True,
    bursts_per_s: float = LOST_BURSTS_PER_SECOND,
) -> np.ndarray:
    """A walking performer as ``n_frames`` records of ``FRAME_DTYPE``; identical for equal seeds.

    Frame numbers are ``start_frame ..``, receive times 0. ``gloves`` puts a sensor on each
    finger (else the fingers copy the hand's); ``bursts_per_s`` is the mean Lost burst rate over
    the whole suit (at least one burst when ``lost_bursts`` is True); an int ``lost_bursts``
    is the exact number of bursts (0: none; fewer only when the capture is too short to hold
    them apart). ``seed`` is anything ``numpy.random.default_rng`` takes (an int, a sequence of
    ints). See the module doc for the model.
    """
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, not {n_frames}")
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, not {rate_hz}")
    rng = np.random.default_rng(seed)
    gait = _Gait.draw(rng)
    mounts = _random_rotations(rng, len(skeleton))
    sensors = sensor_segments(skeleton, gloves=gloves)
    exact = None if isinstance(lost_bursts, bool) else int(lost_bursts)
    if exact is not None and exact < 0:
        raise ValueError(f"lost_bursts must be >= 0, not {exact}")
    bursts = (_draw_bursts(rng, n_frames, rate_hz, sensors, bursts_per_s, exact)
              if lost_bursts else [])

    parents = skeleton.parent_array()
    offsets = bone_offsets(skeleton)
    out = np.zeros(n_frames, dtype=FRAME_DTYPE)
    out["frame"] = start_frame + np.arange(n_frames, dtype=np.int64)
    out["avatar"] = avatar

    n_seg = len(skeleton)
    s_quat = np.empty((n_frames, n_seg, 4))
    s_gyro = np.empty((n_frames, n_seg, 3))
    s_acce = np.empty((n_frames, n_seg, 3))
    for lo in range(0, n_frames, _BLOCK):
        hi = min(n_frames, lo + _BLOCK)
        tau = np.arange(lo, hi, dtype=np.float64) / rate_hz
        m = hi - lo
        tau3 = np.concatenate((tau - _H, tau, tau + _H))
        root, local = _pose(start_frame / rate_hz, tau3, gait, skeleton)
        q, p = _forward_kinematics(root, local, parents, offsets)
        q_now = q[:, m : 2 * m]
        p_prev, p_now, p_next = p[:, :m], p[:, m : 2 * m], p[:, 2 * m :]
        out["bone_quat"][lo:hi] = q_now.transpose(1, 0, 2)
        out["joint_posi"][lo:hi] = p_now.transpose(1, 0, 2)
        out["joint_velo"][lo:hi] = ((p_next - p_prev) / (2 * _H)).transpose(1, 0, 2)

        # Sensors (only the segments that have one): orientation, body rate, specific force.
        sq = quat.multiply(q[sensors], mounts[sensors][:, None, :])
        sq_prev, sq_now, sq_next = sq[:, :m], sq[:, m : 2 * m], sq[:, 2 * m :]
        inv = quat.conjugate(sq_now)
        gyro = 2.0 * quat.multiply(inv, (sq_next - sq_prev) / (2 * _H))[..., :3]
        p_ddot = (p_next[sensors] - 2 * p_now[sensors] + p_prev[sensors]) / (_H * _H)
        s_quat[lo:hi, sensors] = sq_now.transpose(1, 0, 2)
        s_gyro[lo:hi, sensors] = gyro.transpose(1, 0, 2)
        s_acce[lo:hi, sensors] = quat.rotate(inv, p_ddot - GRAVITY).transpose(1, 0, 2)

    lost = np.zeros((n_frames, n_seg), dtype=np.uint8)
    for seg, first, end in bursts:
        a, b = first - 1, end
        u = (np.arange(first, end) - a) / (b - a)
        s_quat[first:end, seg] = quat.slerp(s_quat[a, seg], s_quat[b, seg], u)
        for arr in (s_gyro, s_acce):
            arr[first:end, seg] = arr[a, seg] + u[:, None] * (arr[b, seg] - arr[a, seg])
        lost[first:end, seg] = 1

    src = sensor_sources(skeleton, gloves=gloves)
    out["sensor_quat"] = s_quat[:, src]
    out["sensor_gyro"] = s_gyro[:, src]
    out["sensor_acce"] = s_acce[:, src]
    out["lost"] = lost[:, src]
    return out


__all__ = [
    "BODY_SENSORS",
    "GLOVE_SENSORS",
    "GRAVITY",
    "LOST_BURSTS_PER_SECOND",
    "bone_offsets",
    "generate",
    "sensor_segments",
    "sensor_sources",
    "tpose_positions",
]
