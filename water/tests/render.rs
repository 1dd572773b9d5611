//! The camera image: the level cannot be seen; the tool and the button state can.

use awm_core::Twist;
use awm_water::math;
use awm_water::{Scene, SceneConfig, ToolCommand, ToolPose, WaterError};

fn frame(s: &mut Scene, w: usize, h: usize) -> Vec<u8> {
    let mut rgb = vec![0u8; w * h * 3];
    s.render(&mut rgb, w, h).unwrap();
    rgb
}

fn pose_at(cfg: &SceneConfig, depth: f64) -> ToolCommand {
    ToolCommand::Pose(ToolPose {
        position: math::add(
            cfg.dispenser.button_position_m,
            math::scale(cfg.button_axis_unit(), depth),
        ),
        orientation: cfg.tool.orientation_xyzw,
    })
}

fn differing_pixels(a: &[u8], b: &[u8]) -> usize {
    a.chunks_exact(3)
        .zip(b.chunks_exact(3))
        .filter(|(p, q)| p != q)
        .count()
}

#[test]
fn the_level_is_invisible() {
    let cfg = SceneConfig::default();
    // The same episode at two levels: hold the button still while the bottle fills.
    let mut s = Scene::new(&cfg, 21).unwrap();
    s.step(0.05, pose_at(&cfg, 0.008)).unwrap();
    s.step(0.5, pose_at(&cfg, 0.008)).unwrap();
    assert!(s.flowing());
    let l0 = s.level();
    let f0 = frame(&mut s, 96, 80);
    s.step(1.5, pose_at(&cfg, 0.008)).unwrap();
    assert!(s.level() > l0 + 0.1, "{} → {}", l0, s.level());
    let f1 = frame(&mut s, 96, 80);
    assert_eq!(f0, f1);
    // Two episodes differing only in the start level look identical too.
    let p = cfg.draw(21).unwrap();
    let mut q = p;
    q.start_level = if p.start_level > 0.15 { 0.0 } else { 0.3 };
    let mut a = Scene::with_params(&cfg, p, 1).unwrap();
    let mut b = Scene::with_params(&cfg, q, 1).unwrap();
    assert_eq!(frame(&mut a, 64, 64), frame(&mut b, 64, 64));
}

#[test]
fn the_tool_and_the_button_are_visible() {
    let cfg = SceneConfig::default();
    let mut s = Scene::new(&cfg, 22).unwrap();
    let w = 128;
    let f0 = frame(&mut s, w, w);
    // Move the tool 5 cm along y.
    s.step(
        0.5,
        ToolCommand::Twist(Twist {
            linear: [0.0, 0.1, 0.0],
            angular: [0.0; 3],
        }),
    )
    .unwrap();
    let f1 = frame(&mut s, w, w);
    assert!(
        differing_pixels(&f0, &f1) > 50,
        "{}",
        differing_pixels(&f0, &f1)
    );
    // Tool just in front of the button vs on it (pressed, lit): the button changes.
    s.step(0.1, pose_at(&cfg, -0.004)).unwrap();
    assert!(!s.button_pressed());
    let f2 = frame(&mut s, w, w);
    s.step(0.1, pose_at(&cfg, 0.008)).unwrap();
    assert!(s.button_pressed());
    let f3 = frame(&mut s, w, w);
    let green = |f: &[u8]| {
        f.chunks_exact(3)
            .filter(|p| p[1] > 120 && p[1] > p[0] + 60 && p[1] > p[2] + 60)
            .count()
    };
    assert_eq!(green(&f2), 0);
    assert!(green(&f3) > 5, "lit pixels {}", green(&f3));
    // Rendering is a pure function of the state.
    assert_eq!(frame(&mut s, w, w), f3);
    // The bottle's size is visible.
    let p = cfg.draw(22).unwrap();
    let mut q = p;
    q.bottle_height_m = if p.bottle_height_m > 0.2 { 0.16 } else { 0.24 };
    q.flow_rate_l_per_s *= q.bottle_height_m / p.bottle_height_m;
    let mut a = Scene::with_params(&cfg, p, 1).unwrap();
    let mut b = Scene::with_params(&cfg, q, 1).unwrap();
    assert!(differing_pixels(&frame(&mut a, w, w), &frame(&mut b, w, w)) > 20);
}

#[test]
fn bad_targets_are_errors() {
    let mut s = Scene::new(&SceneConfig::default(), 1).unwrap();
    let mut small = vec![0u8; 10];
    let e = s.render(&mut small, 64, 64).unwrap_err();
    assert!(matches!(e, WaterError::Render { .. }), "{e}");
    assert!(e.to_string().contains("12288"), "{e}");
    let mut empty = vec![];
    assert!(s.render(&mut empty, 0, 0).is_err());
    let mut huge = vec![0u8; 3];
    assert!(s.render(&mut huge, 5000, 1).is_err());
    // Sizes can change between calls.
    let mut a = vec![0u8; 16 * 16 * 3];
    s.render(&mut a, 16, 16).unwrap();
    let mut b = vec![0u8; 32 * 8 * 3];
    s.render(&mut b, 32, 8).unwrap();
}
