//! Small fixed-size vector and quaternion helpers (f64, no allocation), shared by the simulated
//! arms and scenes (awm-arm's mock, the daemon's kinematic arm, the water scene).
//!
//! Quaternions are `[x, y, z, w]` like everywhere in awm (`ArmState.orientation`); a tool
//! orientation `q` is `R_base←tool`.

/// A 3-vector.
pub type V3 = [f64; 3];
/// A quaternion `[x, y, z, w]`.
pub type Quat = [f64; 4];

/// The identity rotation.
pub const QUAT_IDENTITY: Quat = [0.0, 0.0, 0.0, 1.0];

/// `a + b`.
pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// `a - b`.
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// `s · a`.
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a · b`.
pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `a × b`.
pub fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// `|a|`.
pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}

/// `a / |a|`, or `a` unchanged when it is (nearly) zero.
pub fn normalize(a: V3) -> V3 {
    let n = norm(a);
    if n > 1e-300 { scale(a, 1.0 / n) } else { a }
}

/// Every component is finite.
pub fn finite(a: &[f64]) -> bool {
    a.iter().all(|v| v.is_finite())
}

/// Hamilton product `a ⊗ b`.
pub fn qmul(a: Quat, b: Quat) -> Quat {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// The conjugate (= inverse of a unit quaternion).
pub fn qconj(q: Quat) -> Quat {
    [-q[0], -q[1], -q[2], q[3]]
}

/// `q / |q|`.
pub fn qnormalize(q: Quat) -> Quat {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if n > 1e-300 {
        [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
    } else {
        QUAT_IDENTITY
    }
}

/// `|q|`.
pub fn qnorm(q: Quat) -> f64 {
    (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt()
}

/// Rotates `v` by the unit quaternion `q`: `R(q) · v`.
pub fn rotate(q: Quat, v: V3) -> V3 {
    let u = [q[0], q[1], q[2]];
    let w = q[3];
    // v' = v + 2w (u × v) + 2 u × (u × v)
    let t = scale(cross(u, v), 2.0);
    add(add(v, scale(t, w)), cross(u, t))
}

/// Rotates `v` by the inverse of `q`: `R(q)ᵀ · v`.
pub fn rotate_inv(q: Quat, v: V3) -> V3 {
    rotate(qconj(q), v)
}

/// The rotation by the rotation vector `r` (axis · angle, rad).
pub fn quat_from_rotvec(r: V3) -> Quat {
    let angle = norm(r);
    if angle < 1e-12 {
        // First order: exact enough below 1e-12 rad.
        return qnormalize([r[0] * 0.5, r[1] * 0.5, r[2] * 0.5, 1.0]);
    }
    let s = (angle * 0.5).sin() / angle;
    [r[0] * s, r[1] * s, r[2] * s, (angle * 0.5).cos()]
}

/// The rotation vector (axis · angle, angle in [0, π]) of the unit quaternion `q`.
pub fn rotvec_from_quat(q: Quat) -> V3 {
    // Take the shorter way round.
    let q = if q[3] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    };
    let s = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
    if s < 1e-12 {
        return [2.0 * q[0], 2.0 * q[1], 2.0 * q[2]];
    }
    let angle = 2.0 * s.atan2(q[3]);
    scale([q[0], q[1], q[2]], angle / s)
}

/// Integrates a constant base-frame angular velocity `w` (rad/s) over `dt` seconds:
/// `q' = exp(w·dt) ⊗ q`.
pub fn integrate_orientation(q: Quat, w: V3, dt: f64) -> Quat {
    qnormalize(qmul(quat_from_rotvec(scale(w, dt)), q))
}

/// Clamps the norm of `v` to `max`.
pub fn clamp_norm(v: V3, max: f64) -> V3 {
    let n = norm(v);
    if n > max && n > 0.0 {
        scale(v, max / n)
    } else {
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
    }

    #[test]
    fn rotation_about_y_maps_z_to_x() {
        let h = std::f64::consts::FRAC_PI_4;
        let q = [0.0, h.sin(), 0.0, h.cos()];
        assert!(close(&rotate(q, [0.0, 0.0, 1.0]), &[1.0, 0.0, 0.0], 1e-12));
        assert!(close(&rotate(q, [1.0, 0.0, 0.0]), &[0.0, 0.0, -1.0], 1e-12));
        assert!(close(
            &rotate_inv(q, [1.0, 0.0, 0.0]),
            &[0.0, 0.0, 1.0],
            1e-12
        ));
    }

    #[test]
    fn rotvec_round_trip_and_integration() {
        let r = [0.3, -0.2, 0.9];
        let q = quat_from_rotvec(r);
        assert!(close(&rotvec_from_quat(q), &r, 1e-12));
        // Integrating w for 1 s in 1000 steps equals one rotation by w.
        let mut p = QUAT_IDENTITY;
        for _ in 0..1000 {
            p = integrate_orientation(p, r, 1e-3);
        }
        assert!(close(&p, &q, 1e-9), "{p:?} vs {q:?}");
    }
}
