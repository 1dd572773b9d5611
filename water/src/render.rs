//! The camera image: a fixed pinhole camera, flat-shaded boxes and prisms, a z-buffer.
//!
//! What is drawn (nothing depends on the water level): the table, the dispenser body with the
//! spout and the drip tray, the button (dark red at rest, lit green while engaged, pushed in by
//! the tool), the opaque bottle (its size is visible, its level is not) and the tool (fingertip,
//! gripper, wrist, forearm) from its pose.

use crate::config::SceneConfig;
use crate::error::WaterError;
use crate::math::{self, V3};
use crate::physics::Physics;

const NEAR: f64 = 0.02;
/// Largest accepted image side, pixels.
pub const MAX_SIDE: usize = 4096;
/// Smallest accepted image side, pixels.
pub const MIN_SIDE: usize = 8;

type Rgb = [u8; 3];

const TABLE: Rgb = [140, 115, 90];
const BODY: Rgb = [205, 207, 212];
const BEZEL: Rgb = [70, 72, 80];
const BEZEL_LIT: Rgb = [40, 160, 60];
const BUTTON_IDLE: Rgb = [140, 28, 28];
const BUTTON_LIT: Rgb = [70, 235, 90];
const SPOUT: Rgb = [90, 92, 100];
const TRAY: Rgb = [60, 62, 70];
const BOTTLE: Rgb = [60, 110, 170];
const BOTTLE_MOUTH: Rgb = [25, 35, 55];
const FINGERTIP: Rgb = [235, 140, 30];
const GRIPPER: Rgb = [55, 55, 60];
const WRIST: Rgb = [120, 125, 135];
const FOREARM: Rgb = [155, 160, 170];

/// The z-buffer, kept between frames (reallocated only when the size changes).
#[derive(Debug, Clone, Default)]
pub(crate) struct Renderer {
    inv_depth: Vec<f64>,
}

struct Camera {
    pos: V3,
    right: V3,
    up: V3,
    fwd: V3,
    focal: f64,
    cx: f64,
    cy: f64,
}

impl Camera {
    /// (right, up, forward) coordinates of a base-frame point.
    fn to_camera(&self, p: V3) -> V3 {
        let d = math::sub(p, self.pos);
        [
            math::dot(d, self.right),
            math::dot(d, self.up),
            math::dot(d, self.fwd),
        ]
    }

    /// Pixel coordinates and depth of a camera-space point (`z >= NEAR`).
    fn project_camera(&self, c: V3) -> (f64, f64, f64) {
        (
            self.cx + self.focal * c[0] / c[2],
            self.cy - self.focal * c[1] / c[2],
            c[2],
        )
    }
}

struct Target<'a> {
    rgb: &'a mut [u8],
    inv_depth: &'a mut [f64],
    w: usize,
    h: usize,
    cam: Camera,
    light: V3,
}

impl Target<'_> {
    /// Rasterises one triangle with outward normal `n` (back faces are culled, the part in
    /// front of the near plane is kept).
    fn tri(&mut self, v: [V3; 3], n: V3, color: Rgb) {
        if math::dot(n, math::sub(v[0], self.cam.pos)) >= 0.0 {
            return;
        }
        let shade = 0.35 + 0.65 * math::dot(n, self.light).max(0.0);
        let c = color.map(|x| (f64::from(x) * shade).round().clamp(0.0, 255.0) as u8);
        // Camera space, then clip against z >= NEAR (Sutherland–Hodgman: at most 4 vertices).
        let cs = v.map(|p| self.cam.to_camera(p));
        let mut poly = [[0.0f64; 3]; 4];
        let mut k = 0;
        for i in 0..3 {
            let a = cs[i];
            let b = cs[(i + 1) % 3];
            let (ina, inb) = (a[2] >= NEAR, b[2] >= NEAR);
            if ina {
                poly[k] = a;
                k += 1;
            }
            if ina != inb {
                let t = (NEAR - a[2]) / (b[2] - a[2]);
                poly[k] = math::add(a, math::scale(math::sub(b, a), t));
                k += 1;
            }
        }
        if k < 3 {
            return;
        }
        let p: [(f64, f64, f64); 4] = poly.map(|q| self.cam.project_camera(q));
        for j in 1..k - 1 {
            self.raster([p[0], p[j], p[j + 1]], c);
        }
    }

    fn raster(&mut self, p: [(f64, f64, f64); 3], c: Rgb) {
        let area = (p[1].0 - p[0].0) * (p[2].1 - p[0].1) - (p[1].1 - p[0].1) * (p[2].0 - p[0].0);
        if area.abs() < 1e-12 {
            return;
        }
        let lo = |f: fn(&(f64, f64, f64)) -> f64| p.iter().map(f).fold(f64::INFINITY, f64::min);
        let hi = |f: fn(&(f64, f64, f64)) -> f64| p.iter().map(f).fold(f64::NEG_INFINITY, f64::max);
        let min_x = lo(|q| q.0).floor().max(0.0) as usize;
        let max_x = hi(|q| q.0).ceil().clamp(0.0, self.w as f64) as usize;
        let min_y = lo(|q| q.1).floor().max(0.0) as usize;
        let max_y = hi(|q| q.1).ceil().clamp(0.0, self.h as f64) as usize;
        let inv_area = 1.0 / area;
        let edge = |a: (f64, f64, f64), b: (f64, f64, f64), x: f64, y: f64| {
            (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0)
        };
        for y in min_y..max_y {
            let py = y as f64 + 0.5;
            for x in min_x..max_x {
                let px = x as f64 + 0.5;
                let w0 = edge(p[1], p[2], px, py) * inv_area;
                let w1 = edge(p[2], p[0], px, py) * inv_area;
                let w2 = edge(p[0], p[1], px, py) * inv_area;
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                let inv_z = w0 / p[0].2 + w1 / p[1].2 + w2 / p[2].2;
                let i = y * self.w + x;
                if inv_z > self.inv_depth[i] {
                    self.inv_depth[i] = inv_z;
                    self.rgb[3 * i..3 * i + 3].copy_from_slice(&c);
                }
            }
        }
    }

    fn quad(&mut self, q: [V3; 4], n: V3, color: Rgb) {
        self.tri([q[0], q[1], q[2]], n, color);
        self.tri([q[0], q[2], q[3]], n, color);
    }

    /// A box with orthonormal `axes` and half-extents `half` around `center`.
    fn oriented_box(&mut self, center: V3, axes: [V3; 3], half: [f64; 3], color: Rgb) {
        for i in 0..3 {
            let (j, k) = ((i + 1) % 3, (i + 2) % 3);
            for s in [-1.0, 1.0] {
                let n = math::scale(axes[i], s);
                let fc = math::add(center, math::scale(axes[i], s * half[i]));
                let a = math::scale(axes[j], half[j]);
                let b = math::scale(axes[k], half[k]);
                let q = [
                    math::add(math::add(fc, a), b),
                    math::add(math::sub(fc, a), b),
                    math::sub(math::sub(fc, a), b),
                    math::sub(math::add(fc, a), b),
                ];
                self.quad(q, n, color);
            }
        }
    }

    /// An upright `sides`-gon prism (the bottle): side walls and the top disc.
    fn prism(&mut self, base: V3, radius: f64, height: f64, sides: usize, wall: Rgb, top: Rgb) {
        let tau = std::f64::consts::TAU;
        let at = |i: usize, z: f64| {
            let a = tau * i as f64 / sides as f64;
            [base[0] + radius * a.cos(), base[1] + radius * a.sin(), z]
        };
        let (z0, z1) = (base[2], base[2] + height);
        let top_c = [base[0], base[1], z1];
        for i in 0..sides {
            let mid = tau * (i as f64 + 0.5) / sides as f64;
            let n = [mid.cos(), mid.sin(), 0.0];
            self.quad(
                [at(i, z0), at(i + 1, z0), at(i + 1, z1), at(i, z1)],
                n,
                wall,
            );
            self.tri([top_c, at(i, z1), at(i + 1, z1)], [0.0, 0.0, 1.0], top);
        }
    }
}

impl Target<'_> {
    /// An upright solid of revolution as `sides`-gon frustums through the profile's points,
    /// closed by the top disc.
    fn lathe(
        &mut self,
        base: V3,
        profile: &crate::variants::Profile,
        sides: usize,
        wall: Rgb,
        top: Rgb,
    ) {
        let tau = std::f64::consts::TAU;
        let at = |i: usize, z: f64, r: f64| {
            let a = tau * i as f64 / sides as f64;
            [base[0] + r * a.cos(), base[1] + r * a.sin(), base[2] + z]
        };
        // No allocation per frame: the profile has at most 4 points.
        let mut buf = [(0.0, 0.0); 4];
        let mut len = 0;
        for (slot, p) in buf.iter_mut().zip(profile.points()) {
            *slot = p;
            len += 1;
        }
        let pts = &buf[..len];
        for w in pts.windows(2) {
            let ((z0, r0), (z1, r1)) = (w[0], w[1]);
            if z1 <= z0 {
                continue;
            }
            let slope = (r1 - r0) / (z1 - z0);
            for i in 0..sides {
                let mid = tau * (i as f64 + 0.5) / sides as f64;
                let n = math::normalize([mid.cos(), mid.sin(), -slope]);
                self.quad(
                    [
                        at(i, z0, r0),
                        at(i + 1, z0, r0),
                        at(i + 1, z1, r1),
                        at(i, z1, r1),
                    ],
                    n,
                    wall,
                );
            }
        }
        let (zt, rt) = pts[pts.len() - 1];
        let top_c = [base[0], base[1], base[2] + zt];
        for i in 0..sides {
            self.tri(
                [top_c, at(i, zt, rt), at(i + 1, zt, rt)],
                [0.0, 0.0, 1.0],
                top,
            );
        }
    }
}

fn box_from_ranges(t: &mut Target<'_>, axes: [V3; 3], lo: [f64; 3], hi: [f64; 3], color: Rgb) {
    // Coordinates along `axes` → centre and half-extents in the base frame.
    let mut center = [0.0; 3];
    let mut half = [0.0; 3];
    for i in 0..3 {
        let mid = 0.5 * (lo[i] + hi[i]);
        center = math::add(center, math::scale(axes[i], mid));
        half[i] = 0.5 * (hi[i] - lo[i]).abs();
    }
    t.oriented_box(center, axes, half, color);
}

/// Two unit vectors perpendicular to `a` and to each other, the first horizontal when possible.
fn perpendiculars(a: V3) -> (V3, V3) {
    let mut s = math::cross([0.0, 0.0, 1.0], a);
    if math::norm(s) < 1e-6 {
        s = math::cross([0.0, 1.0, 0.0], a);
    }
    let s = math::normalize(s);
    (s, math::cross(a, s))
}

impl Renderer {
    /// Draws the scene as it is now into `rgb` (RGB8, row-major, `width × height × 3`).
    pub(crate) fn render(
        &mut self,
        cfg: &SceneConfig,
        physics: &Physics,
        rgb: &mut [u8],
        width: usize,
        height: usize,
    ) -> Result<(), WaterError> {
        if !(MIN_SIDE..=MAX_SIDE).contains(&width) || !(MIN_SIDE..=MAX_SIDE).contains(&height) {
            return Err(WaterError::Render {
                why: format!("{width}×{height} is outside [{MIN_SIDE}, {MAX_SIDE}] per side"),
            });
        }
        if rgb.len() != width * height * 3 {
            return Err(WaterError::Render {
                why: format!(
                    "buffer of {} bytes for {width}×{height} RGB8 (needs {})",
                    rgb.len(),
                    width * height * 3
                ),
            });
        }
        let pixels = width * height;
        if self.inv_depth.len() != pixels {
            self.inv_depth = vec![0.0; pixels];
        }
        self.inv_depth.fill(0.0);
        // Background: a wall, lighter at the top.
        for y in 0..height {
            let f = y as f64 / (height - 1) as f64;
            let c = [
                (185.0 - 35.0 * f) as u8,
                (192.0 - 35.0 * f) as u8,
                (205.0 - 35.0 * f) as u8,
            ];
            for px in rgb[3 * y * width..3 * (y + 1) * width].chunks_exact_mut(3) {
                px.copy_from_slice(&c);
            }
        }

        let cc = &cfg.camera;
        let fwd = math::normalize(math::sub(cc.look_at_m, cc.position_m));
        let right = math::normalize(math::cross(fwd, [0.0, 0.0, 1.0]));
        let up = math::cross(right, fwd);
        let focal = 0.5 * height as f64 / (0.5 * cc.vertical_fov_deg.to_radians()).tan();
        let mut t = Target {
            rgb,
            inv_depth: &mut self.inv_depth,
            w: width,
            h: height,
            cam: Camera {
                pos: cc.position_m,
                right,
                up,
                fwd,
                focal,
                cx: 0.5 * width as f64,
                cy: 0.5 * height as f64,
            },
            light: math::normalize([-0.5, -0.45, 0.75]),
        };

        // Table.
        t.quad(
            [
                [0.0, -0.8, 0.0],
                [1.2, -0.8, 0.0],
                [1.2, 0.8, 0.0],
                [0.0, 0.8, 0.0],
            ],
            [0.0, 0.0, 1.0],
            TABLE,
        );

        let d = &cfg.dispenser;
        let params = physics.params();
        let (button_pos, axis) = physics.button_frame();
        // Dispenser frame: a = the button axis made horizontal, s = sideways, z up.
        let mut a = [axis[0], axis[1], 0.0];
        if math::norm(a) < 1e-6 {
            a = [1.0, 0.0, 0.0];
        }
        let a = math::normalize(a);
        let s = math::normalize(math::cross([0.0, 0.0, 1.0], a));
        let z = [0.0, 0.0, 1.0];
        let frame = [a, s, z];
        let coord = |p: V3| [math::dot(p, a), math::dot(p, s), p[2]];
        let face = math::add(button_pos, math::scale(axis, d.button_travel_m));
        let fc = coord(face);
        let bc = coord(d.bottle_base_m);
        let lat_lo = fc[1].min(bc[1]) - 0.09;
        let lat_hi = fc[1].max(bc[1]) + 0.09;
        let top = button_pos[2] + 0.14;
        box_from_ranges(
            &mut t,
            frame,
            [fc[0], lat_lo, 0.0],
            [fc[0] + 0.25, lat_hi, top],
            BODY,
        );
        // Spout above the tallest bottle, from the face to over the bottle's centre.
        let spout_z = d.bottle_base_m[2] + cfg.ranges.bottle_height_m.max + 0.04;
        box_from_ranges(
            &mut t,
            frame,
            [bc[0] - 0.015, bc[1] - 0.015, spout_z],
            [fc[0], bc[1] + 0.015, spout_z + 0.03],
            SPOUT,
        );
        // Drip tray under the bottle.
        box_from_ranges(
            &mut t,
            frame,
            [bc[0] - 0.07, bc[1] - 0.07, 0.0],
            [fc[0], bc[1] + 0.07, d.bottle_base_m[2]],
            TRAY,
        );
        // Button: bezel on the face, cap from its current face to the dispenser.
        let (bs, bu) = perpendiculars(axis);
        let baxes = [axis, bs, bu];
        let r = d.button_radius_m;
        // The bezel lights up with the button (visible around the fingertip).
        let lit = physics.button_pressed();
        t.oriented_box(
            math::sub(face, math::scale(axis, 0.001)),
            baxes,
            [0.001, 1.8 * r, 1.8 * r],
            if lit { BEZEL_LIT } else { BEZEL },
        );
        let disp = physics.button_displacement_m();
        let len = (d.button_travel_m - disp).max(0.001);
        let cap_center = math::add(button_pos, math::scale(axis, disp + 0.5 * len));
        let color = if lit { BUTTON_LIT } else { BUTTON_IDLE };
        t.oriented_box(cap_center, baxes, [0.5 * len, r, r], color);

        // Bottle (opaque; the mouth is a dark disc whatever the level): its outline only.
        if params.shape.is_cylinder() {
            t.prism(
                d.bottle_base_m,
                params.bottle_radius_m,
                params.bottle_height_m,
                20,
                BOTTLE,
                BOTTLE_MOUTH,
            );
        } else {
            let profile = params
                .shape
                .profile(params.bottle_height_m, params.bottle_radius_m);
            t.lathe(d.bottle_base_m, &profile, 20, BOTTLE, BOTTLE_MOUTH);
        }

        // Tool: z_tool points from the wrist to the tip.
        let pose = physics.tool_pose();
        let q = pose.orientation;
        let tx = math::rotate(q, [1.0, 0.0, 0.0]);
        let ty = math::rotate(q, [0.0, 1.0, 0.0]);
        let tz = math::rotate(q, [0.0, 0.0, 1.0]);
        let taxes = [tx, ty, tz];
        let tip = pose.position;
        let back = |m: f64| math::sub(tip, math::scale(tz, m));
        // A pusher finger (3.5 cm) ahead of the gripper, so the button stays in view.
        t.oriented_box(back(0.0175), taxes, [0.006, 0.006, 0.0175], FINGERTIP);
        t.oriented_box(back(0.075), taxes, [0.02, 0.028, 0.04], GRIPPER);
        t.oriented_box(back(0.165), taxes, [0.033, 0.033, 0.05], WRIST);
        t.oriented_box(back(0.325), taxes, [0.028, 0.028, 0.11], FOREARM);
        Ok(())
    }
}
