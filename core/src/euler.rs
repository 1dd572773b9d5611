//! Kortex's Euler angles ↔ awm's unit quaternion (the one place of this convention: awm-arm's
//! Kortex backend and the Kortex simulator both use it; the quaternion algebra is [`crate::geom`]).
//!
//! Kortex reports the tool orientation as fixed-axis X-Y-Z angles `(θx, θy, θz)` (PROTOCOL.md
//! 8.3, `Base.Pose`, and the same in `BaseCyclic.BaseFeedback`): the rotation matrix is
//! `R = Rz(θz) · Ry(θy) · Rx(θx)` — rotate about the base x axis first, then base y, then base z
//! (equivalently intrinsic z-y'-x''). `R` maps tool-frame vectors into the base frame. awm's
//! `ArmState` carries the same rotation as a unit quaternion `[x, y, z, w]` (scalar last),
//! tool → base.
//!
//! The angles here are in **radians**; degrees exist only on the wire (`awm_kortex::units`).

/// `q = qz(θz) ⊗ qy(θy) ⊗ qx(θx)` for `R = Rz·Ry·Rx`, as `[x, y, z, w]`, normalised, with
/// `w ≥ 0` (the rotation has two quaternions, `q` and `−q`; this picks one deterministically).
/// Any finite angles are valid, including the gimbal-lock case `θy = ±π/2`, where the rotation
/// (and so the quaternion) depends only on `θx − θz` (at `+π/2`) or `θx + θz` (at `−π/2`): the
/// formula needs no special case there.
pub fn euler_xyz_to_quaternion(theta: [f64; 3]) -> [f64; 4] {
    let (sx, cx) = (theta[0] * 0.5).sin_cos();
    let (sy, cy) = (theta[1] * 0.5).sin_cos();
    let (sz, cz) = (theta[2] * 0.5).sin_cos();
    let q = [
        cz * cy * sx - sz * sy * cx,
        cz * sy * cx + sz * cy * sx,
        sz * cy * cx - cz * sy * sx,
        cz * cy * cx + sz * sy * sx,
    ];
    canonical(q)
}

/// The inverse: `(θx, θy, θz)` in rad with `θy ∈ [−π/2, π/2]` and `θx, θz ∈ (−π, π]`, using the
/// same formulas as the simulator. In gimbal lock (`|θy| = π/2`) the split between `θx` and
/// `θz` is not determined by the rotation; this returns `θx = 0` and the whole remaining
/// rotation in `θz`, which reproduces the same rotation.
pub fn quaternion_to_euler_xyz(q: [f64; 4]) -> [f64; 3] {
    matrix_to_euler_xyz(&quaternion_to_matrix(q))
}

/// `(θx, θy, θz)` of a rotation matrix `R = Rz·Ry·Rx` (row-major), as
/// [`quaternion_to_euler_xyz`]: two `atan2`s rather than an `asin` for θy, which keeps full
/// precision up to the gimbal lock (an `asin` loses 4e-11 rad at 1e-6 from it); in the lock
/// itself θx = 0 and the remaining rotation goes into θz.
pub fn matrix_to_euler_xyz(r: &[[f64; 3]; 3]) -> [f64; 3] {
    let ty = (-r[2][0]).atan2((r[0][0] * r[0][0] + r[1][0] * r[1][0]).sqrt());
    if r[0][0].hypot(r[1][0]) < 1e-12 {
        // Gimbal lock: cos θy = 0. Put the whole remaining rotation into θz (θx = 0).
        let tz = (-r[0][1]).atan2(r[1][1]);
        return [0.0, ty, tz];
    }
    let tx = r[2][1].atan2(r[2][2]);
    let tz = r[1][0].atan2(r[0][0]);
    [tx, ty, tz]
}

/// The rotation matrix of a unit quaternion `[x, y, z, w]` (normalised first), row-major.
pub fn quaternion_to_matrix(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = norm(q);
    let [x, y, z, w] = q.map(|v| v / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

use crate::geom::qnorm as norm;

fn canonical(q: [f64; 4]) -> [f64; 4] {
    let n = norm(q);
    let s = if q[3] < 0.0 { -1.0 / n } else { 1.0 / n };
    q.map(|v| v * s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    /// R = Rz·Ry·Rx built from elementary rotations, independent of the code under test.
    fn matrix(t: [f64; 3]) -> [[f64; 3]; 3] {
        let rx = |a: f64| {
            [
                [1.0, 0.0, 0.0],
                [0.0, a.cos(), -a.sin()],
                [0.0, a.sin(), a.cos()],
            ]
        };
        let ry = |a: f64| {
            [
                [a.cos(), 0.0, a.sin()],
                [0.0, 1.0, 0.0],
                [-a.sin(), 0.0, a.cos()],
            ]
        };
        let rz = |a: f64| {
            [
                [a.cos(), -a.sin(), 0.0],
                [a.sin(), a.cos(), 0.0],
                [0.0, 0.0, 1.0],
            ]
        };
        mul(&rz(t[2]), &mul(&ry(t[1]), &rx(t[0])))
    }

    fn mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
        let mut r = [[0.0; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        r
    }

    fn assert_mat_eq(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3], what: &str) {
        for i in 0..3 {
            for j in 0..3 {
                assert!(
                    (a[i][j] - b[i][j]).abs() < 1e-12,
                    "{what}: {a:?} vs {b:?} at [{i}][{j}]"
                );
            }
        }
    }

    fn assert_q_eq(a: [f64; 4], b: [f64; 4]) {
        for i in 0..4 {
            assert!((a[i] - b[i]).abs() < 1e-12, "{a:?} vs {b:?}");
        }
    }

    /// A deterministic spread of angles, including the edges of every range.
    fn angles() -> Vec<[f64; 3]> {
        let vals = [-PI, -2.5, -FRAC_PI_2 + 1e-3, -0.3, 0.0, 0.7, 1.5, 3.0, PI];
        let mut v = Vec::new();
        for &a in &vals {
            for &b in &[-1.2, -0.4, 0.0, 0.9, 1.4] {
                for &c in &vals {
                    v.push([a, b, c]);
                }
            }
        }
        v
    }

    #[test]
    fn known_rotations() {
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert_q_eq(euler_xyz_to_quaternion([0.0; 3]), [0.0, 0.0, 0.0, 1.0]);
        assert_q_eq(
            euler_xyz_to_quaternion([FRAC_PI_2, 0.0, 0.0]),
            [h, 0.0, 0.0, h],
        );
        assert_q_eq(
            euler_xyz_to_quaternion([0.0, FRAC_PI_2, 0.0]),
            [0.0, h, 0.0, h],
        );
        assert_q_eq(
            euler_xyz_to_quaternion([0.0, 0.0, FRAC_PI_2]),
            [0.0, 0.0, h, h],
        );
        // 180° about z: w = 0, sign fixed by z ≥ 0 from the formula.
        let q = euler_xyz_to_quaternion([0.0, 0.0, PI]);
        assert!(
            (q[2].abs() - 1.0).abs() < 1e-12 && q[3].abs() < 1e-12,
            "{q:?}"
        );
        // The simulator's (and the Gen3's "home") orientation θx = 90°, θz = 90°: 120° about
        // (1,1,1)/√3, which takes the tool x axis to base y, tool y to base z, tool z to base x.
        let q = euler_xyz_to_quaternion([FRAC_PI_2, 0.0, FRAC_PI_2]);
        assert_q_eq(q, [0.5, 0.5, 0.5, 0.5]);
        let r = quaternion_to_matrix(q);
        let col = |j: usize| [r[0][j], r[1][j], r[2][j]];
        for (j, want) in [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]
            .iter()
            .enumerate()
        {
            for (got, want) in col(j).iter().zip(want) {
                assert!((got - want).abs() < 1e-12, "tool axis {j}: {:?}", col(j));
            }
        }
    }

    #[test]
    fn order_is_x_then_y_then_z_about_fixed_axes() {
        // 90° about x then 90° about (fixed) z: the tool z axis (0,0,1) → (0,-1,0) → (1,0,0).
        let r = quaternion_to_matrix(euler_xyz_to_quaternion([FRAC_PI_2, 0.0, FRAC_PI_2]));
        assert!((r[0][2] - 1.0).abs() < 1e-12, "{r:?}");
        // The other order (z first, then x) would give (0,0,1) → (0,0,1) → (0,-1,0).
        assert!(r[1][2].abs() < 1e-12);
    }

    #[test]
    fn quaternion_matches_the_matrix_and_is_unit() {
        for t in angles() {
            let q = euler_xyz_to_quaternion(t);
            assert!((norm(q) - 1.0).abs() < 1e-12, "{t:?}");
            assert!(q[3] >= 0.0);
            assert_mat_eq(&quaternion_to_matrix(q), &matrix(t), &format!("{t:?}"));
        }
    }

    #[test]
    fn round_trip_euler_quaternion_euler() {
        for t in angles() {
            let q = euler_xyz_to_quaternion(t);
            let back = quaternion_to_euler_xyz(q);
            // The angles may differ (θ and its equivalent triple), the rotation may not.
            assert_mat_eq(&matrix(back), &matrix(t), &format!("{t:?} -> {back:?}"));
            assert_q_eq(euler_xyz_to_quaternion(back), q);
            // Inside the principal ranges the angles themselves come back.
            if t[1].abs() < FRAC_PI_2 - 1e-6 && t[0].abs() < PI && t[2].abs() < PI {
                for i in 0..3 {
                    assert!((back[i] - t[i]).abs() < 1e-9, "{t:?} -> {back:?}");
                }
            }
        }
    }

    #[test]
    fn gimbal_lock_is_exact_and_consistent() {
        for ty in [FRAC_PI_2, -FRAC_PI_2] {
            for (tx, tz) in [(0.0, 0.0), (0.4, -0.3), (-2.0, 1.0), (PI, PI)] {
                let t = [tx, ty, tz];
                let q = euler_xyz_to_quaternion(t);
                assert!((norm(q) - 1.0).abs() < 1e-12);
                assert_mat_eq(&quaternion_to_matrix(q), &matrix(t), &format!("{t:?}"));
                let back = quaternion_to_euler_xyz(q);
                assert!((back[1] - ty).abs() < 1e-6, "{t:?} -> {back:?}");
                assert_mat_eq(&matrix(back), &matrix(t), &format!("{t:?} -> {back:?}"));
            }
            // At θy = +90° only θx − θz matters; at −90°, θx + θz: different triples, one rotation.
            let (a, b) = if ty > 0.0 {
                ([0.5, ty, 0.2], [0.8, ty, 0.5])
            } else {
                ([0.5, ty, 0.2], [0.8, ty, -0.1])
            };
            assert_q_eq(euler_xyz_to_quaternion(a), euler_xyz_to_quaternion(b));
        }
    }

    #[test]
    fn angles_wrap() {
        let t = [0.3, -0.2, 1.1];
        let w = [0.3 + 2.0 * PI, -0.2 - 2.0 * PI, 1.1 + 4.0 * PI];
        assert_q_eq(euler_xyz_to_quaternion(t), euler_xyz_to_quaternion(w));
    }
}
