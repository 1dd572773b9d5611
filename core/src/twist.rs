//! The twist — a 6-DoF Cartesian velocity, `linear` in m/s and `angular` in rad/s — one
//! definition for every stage: the scene and the simulated arms (`Twist<f64>`), the Kortex
//! client's SI side, the arm driver's set-points ([`FramedTwist`]) and the command streamer's
//! published output (`Twist<f32>`, the precision Kortex takes).
//!
//! Wire messages (the Kortex `Base.Twist` in deg/s, the IPC `TwistCommand`) stay with their
//! protocols; they convert to and from this type at their boundary.
//!
//! The frame a twist is expressed in is not part of it: where the frame travels with the twist,
//! [`FramedTwist`] pairs the two.

use crate::frame::Frame;
use crate::geom::{self, Quat};

mod sealed {
    pub trait Sealed {}
    impl Sealed for f32 {}
    impl Sealed for f64 {}
}

/// A component type of a [`Twist`]: `f32` or `f64`.
pub trait Scalar: Copy + PartialEq + sealed::Sealed {
    /// `0`.
    const ZERO: Self;
    /// Neither NaN nor infinite.
    fn finite(self) -> bool;
}

impl Scalar for f32 {
    const ZERO: Self = 0.0;
    fn finite(self) -> bool {
        self.is_finite()
    }
}

impl Scalar for f64 {
    const ZERO: Self = 0.0;
    fn finite(self) -> bool {
        self.is_finite()
    }
}

/// A Cartesian velocity: `linear` `[vx, vy, vz]` in m/s, `angular` `[wx, wy, wz]` in rad/s.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Twist<T = f64> {
    /// Linear velocity, m/s.
    pub linear: [T; 3],
    /// Angular velocity, rad/s.
    pub angular: [T; 3],
}

impl<T: Scalar> Twist<T> {
    /// The zero twist (stops motion).
    pub const ZERO: Self = Self {
        linear: [T::ZERO; 3],
        angular: [T::ZERO; 3],
    };

    /// From `[vx, vy, vz, wx, wy, wz]`.
    pub fn from_array(a: [T; 6]) -> Self {
        let [a, b, c, d, e, f] = a;
        Self {
            linear: [a, b, c],
            angular: [d, e, f],
        }
    }

    /// `[vx, vy, vz, wx, wy, wz]`.
    pub fn to_array(self) -> [T; 6] {
        let [a, b, c] = self.linear;
        let [d, e, f] = self.angular;
        [a, b, c, d, e, f]
    }

    /// Every component is finite.
    pub fn is_finite(&self) -> bool {
        self.linear.iter().chain(&self.angular).all(|v| v.finite())
    }

    /// Every component is (plus or minus) zero.
    pub fn is_zero(&self) -> bool {
        self.linear
            .iter()
            .chain(&self.angular)
            .all(|v| *v == T::ZERO)
    }
}

impl Twist<f64> {
    /// The norm of the linear part, m/s.
    pub fn linear_norm(&self) -> f64 {
        geom::norm(self.linear)
    }

    /// The norm of the angular part, rad/s.
    pub fn angular_norm(&self) -> f64 {
        geom::norm(self.angular)
    }

    /// The linear part scaled to a norm of at most `max_linear` (m/s) and the angular part to at
    /// most `max_angular` (rad/s), each keeping its direction ([`geom::clamp_norm`]).
    pub fn saturated(&self, max_linear: f64, max_angular: f64) -> Self {
        Self {
            linear: geom::clamp_norm(self.linear, max_linear),
            angular: geom::clamp_norm(self.angular, max_angular),
        }
    }

    /// Both parts rotated by the unit quaternion `q`: `R(q) v`, `R(q) ω`. With `q = R_base←tool`
    /// a tool-frame twist becomes the same twist in the base frame.
    pub fn rotated(&self, q: Quat) -> Self {
        Self {
            linear: geom::rotate(q, self.linear),
            angular: geom::rotate(q, self.angular),
        }
    }

    /// Both parts rotated by the inverse of `q`: `R(q)ᵀ v`, `R(q)ᵀ ω`. With `q = R_base←tool` a
    /// base-frame twist becomes the same twist in the tool frame.
    pub fn rotated_inv(&self, q: Quat) -> Self {
        Self {
            linear: geom::rotate_inv(q, self.linear),
            angular: geom::rotate_inv(q, self.angular),
        }
    }

    /// This twist, expressed in `frame`.
    pub fn in_frame(self, frame: Frame) -> FramedTwist {
        FramedTwist { twist: self, frame }
    }

    /// Every component rounded to the nearest `f32` (`as f32`), e.g. to publish it.
    pub fn to_f32(&self) -> Twist<f32> {
        Twist {
            linear: self.linear.map(|v| v as f32),
            angular: self.angular.map(|v| v as f32),
        }
    }
}

impl Twist<f32> {
    /// Every component widened to `f64` (exact).
    pub fn to_f64(&self) -> Twist<f64> {
        Twist {
            linear: self.linear.map(f64::from),
            angular: self.angular.map(f64::from),
        }
    }
}

impl From<Twist<f32>> for Twist<f64> {
    fn from(t: Twist<f32>) -> Self {
        t.to_f64()
    }
}

/// A twist and the frame its components are expressed in (an arm set-point).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FramedTwist {
    /// The velocity.
    pub twist: Twist,
    /// The frame of both its parts.
    pub frame: Frame,
}

impl FramedTwist {
    /// The zero twist (in the base frame).
    pub const ZERO: Self = Self {
        twist: Twist::ZERO,
        frame: Frame::Base,
    };

    /// Every component is exactly zero, whatever the frame.
    pub fn is_zero(&self) -> bool {
        self.twist.is_zero()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: Twist = Twist {
        linear: [3.0, 4.0, 0.0],
        angular: [0.0, 0.0, -10.0],
    };

    #[test]
    fn array_order_is_linear_then_angular() {
        assert_eq!(T.to_array(), [3.0, 4.0, 0.0, 0.0, 0.0, -10.0]);
        assert_eq!(Twist::from_array(T.to_array()), T);
        assert_eq!(Twist::<f32>::ZERO.to_array(), [0.0f32; 6]);
        assert_eq!(Twist::<f64>::default(), Twist::ZERO);
    }

    #[test]
    fn zero_and_finite() {
        assert!(Twist::<f64>::ZERO.is_zero() && Twist::<f32>::ZERO.is_zero());
        assert!(Twist::from_array([-0.0, 0.0, 0.0, 0.0, -0.0, 0.0]).is_zero());
        assert!(!Twist::from_array([0.0, 0.0, 0.0, 0.0, 0.0, 1e-300]).is_zero());
        assert!(T.is_finite());
        for i in 0..6 {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                let mut a = T.to_array();
                a[i] = bad;
                assert!(!Twist::from_array(a).is_finite(), "{i} {bad}");
            }
        }
        let mut a = [0.0f32; 6];
        a[5] = f32::NAN;
        assert!(!Twist::from_array(a).is_finite());
        assert!(!Twist::from_array(a).is_zero());
    }

    #[test]
    fn norms_and_saturation_keep_direction() {
        assert_eq!((T.linear_norm(), T.angular_norm()), (5.0, 10.0));
        let s = T.saturated(0.5, 1.0);
        assert!((s.linear_norm() - 0.5).abs() < 1e-12);
        assert!((s.linear[0] / s.linear[1] - 0.75).abs() < 1e-12);
        assert!((s.angular[2] + 1.0).abs() < 1e-12);
        // Within the limits (and at them) nothing changes, bit for bit.
        assert_eq!(T.saturated(5.0, 10.0), T);
        assert_eq!(T.saturated(6.0, 1e9), T);
        assert_eq!(Twist::ZERO.saturated(0.0, 0.0), Twist::ZERO);
        // Each part separately.
        let s = T.saturated(1e9, 2.0);
        assert_eq!((s.linear, s.angular), (T.linear, [0.0, 0.0, -2.0]));
    }

    #[test]
    fn rotation_round_trip() {
        // 90° about z: x → y.
        let h = std::f64::consts::FRAC_PI_4;
        let q = [0.0, 0.0, h.sin(), h.cos()];
        let t = Twist {
            linear: [1.0, 0.0, 0.0],
            angular: [0.0, 2.0, 0.0],
        };
        let r = t.rotated(q);
        let want = [0.0, 1.0, 0.0, -2.0, 0.0, 0.0];
        for (a, b) in r.to_array().iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{r:?}");
        }
        let back = r.rotated_inv(q);
        for (a, b) in back.to_array().iter().zip(t.to_array()) {
            assert!((a - b).abs() < 1e-12, "{back:?}");
        }
    }

    #[test]
    fn f32_conversion_rounds_like_as_and_widens_exactly() {
        let t = Twist::from_array([0.1, -1.0 / 3.0, 1e-40, 1e39, f64::NAN, 2.5]);
        let f = t.to_f32();
        let want = t.to_array().map(|v| v as f32);
        assert_eq!(f.to_array().map(f32::to_bits), want.map(f32::to_bits));
        // f32 → f64 → f32 is the identity, bit for bit.
        let wide: Twist = f.into();
        assert_eq!(
            wide.to_f32().to_array().map(f32::to_bits),
            f.to_array().map(f32::to_bits)
        );
        assert_eq!(wide.linear[0], f64::from(0.1f32));
    }

    #[test]
    fn framed_zero_is_zero_in_any_frame() {
        assert!(FramedTwist::ZERO.is_zero());
        assert_eq!(FramedTwist::ZERO.frame, Frame::Base);
        let tool = Twist::ZERO.in_frame(Frame::Tool);
        assert_eq!((tool.twist, tool.frame), (Twist::ZERO, Frame::Tool));
        assert!(tool.is_zero());
        let moving = FramedTwist {
            twist: T,
            frame: Frame::Base,
        };
        assert!(!moving.is_zero());
    }
}
