"""Attitude math: the one module that defines the project's rotation conventions.

Conventions (docs/conventions.md), defined here and nowhere else in the code:

* Quaternions are Hamilton, scalar first, ``q = [w, x, y, z]``.
* ``q_ib`` rotates body into inertial: ``v_I = q_ib (x) v_B (x) q_ib*``, i.e.
  ``v_I = rotmat(q_ib) @ v_B``. The direction cosine matrix that takes inertial vectors into
  the body is ``dcm_bi(q_ib) = rotmat(q_ib).T``. This is MAVLink's ``ATTITUDE_QUATERNION``
  convention (q1 = w, body to reference frame).
* The filters use a **body-frame multiplicative error**: ``q_true = q_est (x) dq(dtheta)``
  with ``dq(dtheta) ~ [1, dtheta/2]`` and ``dtheta`` (rad) in the body frame. The paper's
  inertial-frame ``psi`` (Titterton & Weston) relates by ``psi = -C_ib dtheta`` to first order;
  PAPER.md allows either as long as F, H and the reset agree, and they are tested against
  finite differences.
* The attitude error reported to people is the rotation angle of ``q_true* (x) q_est``.
* Rerun wants ``[x, y, z, w]``: :func:`to_xyzw` is the one converter, used where Rerun is called.

Every function works on a single ``(3,)``/``(4,)`` array or on stacks ``(..., 3)``/``(..., 4)``
(broadcasting over leading axes), so the same code serves the flight loop and the batched Monte
Carlo studies.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "skew",
    "quat_mul",
    "quat_conj",
    "quat_normalize",
    "quat_canonical",
    "rotmat",
    "dcm_bi",
    "rotate",
    "rotate_inverse",
    "quat_from_rotmat",
    "quat_from_rotvec",
    "rotvec_from_quat",
    "quat_from_small_angle",
    "attitude_error_angle",
    "small_angle_error",
    "triad",
    "davenport_q",
    "to_xyzw",
    "from_xyzw",
    "euler_zyx_from_quat",
    "random_quat",
]


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v x]`` with ``skew(a) @ b == cross(a, b)``; ``(..., 3) -> (..., 3, 3)``."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1] = -z
    out[..., 0, 2] = y
    out[..., 1, 0] = z
    out[..., 1, 2] = -x
    out[..., 2, 0] = -y
    out[..., 2, 1] = x
    return out


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p (x) q`` (scalar first); broadcasts over leading axes."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate ``q*`` (the inverse for a unit quaternion)."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion of the same direction. Raises on a zero or non-finite norm (bad code)."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n == 0.0):
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return q / n


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """Same rotation with ``w >= 0`` (q and -q are one rotation)."""
    q = np.asarray(q, dtype=float)
    sign = np.where(q[..., :1] < 0.0, -1.0, 1.0)
    return q * sign


def rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``R(q)`` with ``rotate(q, v) == R(q) @ v``; for ``q_ib`` this is ``C_ib``.

    ``(..., 4) -> (..., 3, 3)``. The quaternion is assumed unit.
    """
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    out[..., 0, 1] = 2.0 * (x * y - w * z)
    out[..., 0, 2] = 2.0 * (x * z + w * y)
    out[..., 1, 0] = 2.0 * (x * y + w * z)
    out[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    out[..., 1, 2] = 2.0 * (y * z - w * x)
    out[..., 2, 0] = 2.0 * (x * z - w * y)
    out[..., 2, 1] = 2.0 * (y * z + w * x)
    out[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return out


def dcm_bi(q_ib: np.ndarray) -> np.ndarray:
    """``C_bi = R(q_ib)^T``: takes inertial vectors into the body, ``v_B = C_bi @ v_I``."""
    return np.swapaxes(rotmat(q_ib), -1, -2)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``q (x) v (x) q*`` as ``R(q) @ v``; for ``q_ib`` body -> inertial. Broadcasts."""
    return np.einsum("...ij,...j->...i", rotmat(q), np.asarray(v, dtype=float))


def rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``q* (x) v (x) q`` as ``R(q)^T @ v``; for ``q_ib`` inertial -> body. Broadcasts."""
    return np.einsum("...ji,...j->...i", rotmat(q), np.asarray(v, dtype=float))


def quat_from_rotmat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (``w >= 0``) of a rotation matrix, ``R == rotmat(q)``.

    Shepperd's method: of the four candidate pivots the largest is used, so the result is
    accurate for every rotation, including 180 deg. ``(..., 3, 3) -> (..., 4)``.
    """
    R = np.asarray(R, dtype=float)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    diag = np.stack([tr, R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]], axis=-1)
    k = np.argmax(diag, axis=-1)
    # Candidates (unnormalised), one per pivot.
    c0 = np.stack([1.0 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                   R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    c1 = np.stack([R[..., 2, 1] - R[..., 1, 2], 1.0 + 2.0 * R[..., 0, 0] - tr,
                   R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], axis=-1)
    c2 = np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0],
                   1.0 + 2.0 * R[..., 1, 1] - tr, R[..., 1, 2] + R[..., 2, 1]], axis=-1)
    c3 = np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0],
                   R[..., 1, 2] + R[..., 2, 1], 1.0 + 2.0 * R[..., 2, 2] - tr], axis=-1)
    cands = np.stack([c0, c1, c2, c3], axis=-2)
    q = np.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return quat_canonical(q)


def quat_from_rotvec(theta: np.ndarray) -> np.ndarray:
    """Exponential map: rotation vector ``theta`` (rad, axis * angle) -> unit quaternion."""
    theta = np.asarray(theta, dtype=float)
    angle = np.linalg.norm(theta, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(x/2)/x with its Taylor series near zero.
    small = angle < 1e-6
    safe = np.where(small, 1.0, angle)
    k = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / safe)
    return np.concatenate([np.cos(half), k * theta], axis=-1)


def rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    """Logarithmic map: unit quaternion -> rotation vector (rad), angle in ``[0, pi]``."""
    q = quat_canonical(np.asarray(q, dtype=float))
    w = np.clip(q[..., :1], -1.0, 1.0)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-9
    k = np.where(small, 2.0 / np.where(w == 0, 1.0, w), angle / np.where(small, 1.0, s))
    return k * v


def quat_from_small_angle(dtheta: np.ndarray) -> np.ndarray:
    """Error quaternion ``dq(dtheta) = normalise([1, dtheta/2])`` used in the multiplicative reset."""
    dtheta = np.asarray(dtheta, dtype=float)
    q = np.concatenate([np.ones(dtheta.shape[:-1] + (1,)), 0.5 * dtheta], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def attitude_error_angle(q_true: np.ndarray, q_est: np.ndarray) -> np.ndarray:
    """Rotation angle (rad, in ``[0, pi]``) of ``q_true* (x) q_est``: the error reported to people.

    The product is written out (the same arithmetic as ``quat_mul(quat_conj(q_true), q_est)``
    and ``np.linalg.norm``, bit for bit) on contiguous components, without stacking it into a
    new array: the study calls this on every row of every run, with ``q_est`` a strided view."""
    pw, px, py, pz = np.ascontiguousarray(np.moveaxis(np.asarray(q_true, dtype=float), -1, 0))
    qw, qx, qy, qz = np.ascontiguousarray(np.moveaxis(np.asarray(q_est, dtype=float), -1, 0))
    px, py, pz = -px, -py, -pz
    w = np.abs(pw * qw - px * qx - py * qy - pz * qz)
    x = pw * qx + px * qw + py * qz - pz * qy
    y = pw * qy - px * qz + py * qw + pz * qx
    z = pw * qz + px * qy - py * qx + pz * qw
    return 2.0 * np.arctan2(np.sqrt(x * x + y * y + z * z), w)


def small_angle_error(q_true: np.ndarray, q_est: np.ndarray) -> np.ndarray:
    """Body-frame error vector ``dtheta`` (rad) with ``q_true = q_est (x) dq(dtheta)``.

    This is the filters' error-state convention; its covariance is the filter's ``P[ATT, ATT]``.
    """
    return rotvec_from_quat(quat_mul(quat_conj(q_est), q_true))


def triad(b1: np.ndarray, b2: np.ndarray, r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """TRIAD: ``q_ib`` from two body vectors and their inertial references.

    ``b1``/``r1`` is the vector trusted most (the sun, normally); ``b2``/``r2`` fixes the roll
    about it. Inputs need not be unit. Raises ``ValueError`` if either pair is (anti)parallel.
    """
    def frame(a, b):
        a = np.asarray(a, dtype=float)
        b = np.asarray(b, dtype=float)
        t1 = a / np.linalg.norm(a, axis=-1, keepdims=True)
        c = np.cross(a, b)
        n = np.linalg.norm(c, axis=-1, keepdims=True)
        if np.any(n < 1e-9 * np.linalg.norm(a, axis=-1, keepdims=True) * np.linalg.norm(b, axis=-1, keepdims=True)):
            raise ValueError("TRIAD needs two non-parallel vectors")
        t2 = c / n
        t3 = np.cross(t1, t2)
        return np.stack([t1, t2, t3], axis=-1)  # columns

    Mb = frame(b1, b2)
    Mr = frame(r1, r2)
    # C_ib maps body triad onto reference triad: Mr = C_ib Mb.
    C_ib = Mr @ np.swapaxes(Mb, -1, -2)
    return quat_from_rotmat(C_ib)


def davenport_q(b: np.ndarray, r: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Davenport's q-method: the optimal ``q_ib`` of Wahba's problem.

    Minimises ``sum_k w_k |b_k - C_bi r_k|^2``. ``b``, ``r``: ``(n, 3)`` body and inertial
    vectors (unit or not: each is normalised), ``w``: ``(n,)`` weights (default equal).

    With Shuster's quaternion ``(v, s)`` of the attitude matrix ``A = C_bi`` the largest
    eigenvector of Davenport's K matrix is the answer; read as Hamilton ``[s, v]`` it is exactly
    ``q_ib`` (Shuster's ``A(v, s)`` equals Hamilton ``R([s, v])^T``).
    """
    b = np.asarray(b, dtype=float)
    r = np.asarray(r, dtype=float)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    r = r / np.linalg.norm(r, axis=-1, keepdims=True)
    if w is None:
        w = np.ones(b.shape[0])
    w = np.asarray(w, dtype=float)
    B = np.einsum("k,ki,kj->ij", w, b, r)
    S = B + B.T
    z = np.einsum("k,k...->...", w, np.cross(b, r))
    sigma = np.trace(B)
    K = np.zeros((4, 4))
    K[:3, :3] = S - sigma * np.eye(3)
    K[:3, 3] = z
    K[3, :3] = z
    K[3, 3] = sigma
    vals, vecs = np.linalg.eigh(K)
    v = vecs[:, np.argmax(vals)]
    q = np.array([v[3], v[0], v[1], v[2]])
    return quat_canonical(q / np.linalg.norm(q))


def to_xyzw(q: np.ndarray) -> np.ndarray:
    """Scalar-first ``[w, x, y, z]`` -> Rerun's ``[x, y, z, w]``. The only place this happens."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def from_xyzw(q: np.ndarray) -> np.ndarray:
    """Rerun's ``[x, y, z, w]`` -> scalar-first ``[w, x, y, z]``."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def euler_zyx_from_quat(q_ib: np.ndarray) -> np.ndarray:
    """Yaw-pitch-roll (rad) of ``q_ib``, aerospace z-y'-x'' sequence, as ``[roll, pitch, yaw]``.

    For display only (singular at pitch = +-90 deg); the filters never use Euler angles.
    """
    q = np.asarray(q_ib, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def random_quat(rng: np.random.Generator, size: int | tuple | None = None) -> np.ndarray:
    """Uniformly distributed unit quaternions (Shoemake), ``w >= 0``."""
    shape = () if size is None else ((size,) if isinstance(size, int) else tuple(size))
    u1, u2, u3 = rng.random((3,) + shape)
    q = np.stack([
        np.sqrt(u1) * np.cos(2 * np.pi * u3),
        np.sqrt(1 - u1) * np.sin(2 * np.pi * u2),
        np.sqrt(1 - u1) * np.cos(2 * np.pi * u2),
        np.sqrt(u1) * np.sin(2 * np.pi * u3),
    ], axis=-1)
    return quat_canonical(q)
