//! The microphone: the resonance's pitch (FFT), silence without flow, clicks, determinism,
//! chunk-size invariance, no allocation per call.

use std::sync::Arc;

use awm_core::Twist;
use awm_core::alloc_count::{CountingAlloc, count};
use awm_water::math;
use awm_water::{
    EpisodeParams, EventKind, SAMPLE_RATE, Scene, SceneConfig, ToolCommand, ToolPose, WaterError,
    resonance_hz,
};
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

const FS: f64 = SAMPLE_RATE as f64;

fn slow_params(cfg: &SceneConfig) -> EpisodeParams {
    let (h, r) = (0.2, 0.032);
    let volume = std::f64::consts::PI * r * r * h * 1000.0;
    EpisodeParams {
        bottle_height_m: h,
        bottle_radius_m: r,
        flow_rate_l_per_s: volume / 10.0,
        start_level: 0.0,
        valve_delay_s: 0.2,
        release_delay_s: 0.4,
        audio_gain_db: 0.0,
        tool_start_position_m: cfg.tool.start_position_m,
        shape: Default::default(),
        flow: Default::default(),
    }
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

/// Presses at ~50 ms and holds until `until_s`, in 25 ms steps.
fn press_and_hold(scene: &mut Scene, until_s: f64) {
    let cfg = scene.config().clone();
    while scene.time_s() < until_s - 1e-9 {
        scene.step(0.025, pose_at(&cfg, 0.008)).unwrap();
    }
}

fn fft_of(samples: &[f32], fft: &Arc<dyn Fft<f64>>) -> Vec<f64> {
    let n = samples.len();
    let mut buf: Vec<Complex<f64>> = samples
        .iter()
        .enumerate()
        .map(|(i, &x)| {
            let w = 0.5 - 0.5 * (std::f64::consts::TAU * i as f64 / n as f64).cos();
            Complex::new(f64::from(x) * w, 0.0)
        })
        .collect();
    fft.process(&mut buf);
    buf[..n / 2].iter().map(|c| c.norm()).collect()
}

/// The strongest frequency in [lo, hi] Hz, refined by a parabola through the log magnitudes,
/// and the peak's ratio to the median magnitude of that band.
fn dominant(mag: &[f64], n: usize, lo: f64, hi: f64) -> (f64, f64) {
    let bin = FS / n as f64;
    let (a, b) = ((lo / bin) as usize, (hi / bin) as usize);
    let (k, &peak) = mag[a..b]
        .iter()
        .enumerate()
        .max_by(|x, y| x.1.total_cmp(y.1))
        .unwrap();
    let k = k + a;
    let (l, c, r) = (mag[k - 1].ln(), mag[k].ln(), mag[k + 1].ln());
    let delta = 0.5 * (l - r) / (l - 2.0 * c + r);
    let mut band: Vec<f64> = mag[a..b].to_vec();
    band.sort_by(f64::total_cmp);
    ((k as f64 + delta) * bin, peak / band[band.len() / 2])
}

fn window_at(audio: &[f32], center_s: f64, n: usize) -> &[f32] {
    let c = (center_s * FS) as usize;
    &audio[c - n / 2..c + n / 2]
}

#[test]
fn pitch_rises_with_the_level_as_a_quarter_wave_resonator() {
    let cfg = SceneConfig::default();
    let prm = slow_params(&cfg);
    let mut s = Scene::with_params(&cfg, prm, 11).unwrap();
    press_and_hold(&mut s, 7.0);
    let mut audio = vec![0.0f32; s.audio_ready() as usize];
    s.audio(&mut audio).unwrap();
    let start = s
        .events()
        .iter()
        .find(|e| e.kind == EventKind::FlowStart)
        .unwrap()
        .sample as f64
        / FS;
    let k = prm.fill_rate_per_s();
    let n = 8192;
    let fft = FftPlanner::new().plan_fft_forward(n);
    let mut measured = Vec::new();
    for t in [1.25, 6.25] {
        let (f, ratio) = dominant(&fft_of(window_at(&audio, t, n), &fft), n, 100.0, 10_000.0);
        let level = k * (t - start);
        let expected = resonance_hz(&cfg.audio, &prm, level);
        let air = prm.bottle_height_m * (1.0 - level) + 0.6 * prm.bottle_radius_m;
        assert!((expected - 343.0 / (4.0 * air)).abs() < 1e-9);
        assert!(
            (f / expected - 1.0).abs() < 0.03,
            "t {t} s, level {level:.3}: measured {f:.1} Hz, c/(4 L_air) = {expected:.1} Hz"
        );
        assert!(ratio > 50.0, "a clear peak: {ratio}");
        eprintln!(
            "t {t} s level {level:.3}: {f:.1} Hz measured, {expected:.1} Hz expected, peak/median {ratio:.0}"
        );
        measured.push(f);
    }
    assert!(
        measured[1] > 1.5 * measured[0],
        "late {} Hz vs early {} Hz",
        measured[1],
        measured[0]
    );
}

#[test]
fn no_flow_no_resonance_and_flow_noise_only_while_flowing() {
    let cfg = SceneConfig::default();
    let prm = slow_params(&cfg);
    let mut s = Scene::with_params(&cfg, prm, 12).unwrap();
    // 1 s away from the button, then hold it until 3 s.
    s.step(1.0, ToolCommand::Twist(Twist::ZERO)).unwrap();
    press_and_hold(&mut s, 3.0);
    let mut audio = vec![0.0f32; s.audio_ready() as usize];
    s.audio(&mut audio).unwrap();
    let n = 8192;
    let fft = FftPlanner::new().plan_fft_forward(n);
    let (_, quiet) = dominant(&fft_of(window_at(&audio, 0.5, n), &fft), n, 100.0, 10_000.0);
    let (_, loud) = dominant(&fft_of(window_at(&audio, 2.5, n), &fft), n, 100.0, 10_000.0);
    eprintln!("peak/median: {quiet:.1} without flow, {loud:.0} with");
    assert!(quiet < 10.0, "background only: peak/median {quiet}");
    assert!(loud > 50.0, "resonance: peak/median {loud}");
    let rms =
        |x: &[f32]| (x.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>() / x.len() as f64).sqrt();
    let bg = rms(window_at(&audio, 0.5, n));
    let flow = rms(window_at(&audio, 2.5, n));
    assert!(bg < 0.01 && flow > 10.0 * bg, "bg {bg}, flowing {flow}");
}

#[test]
fn press_and_release_click() {
    let cfg = SceneConfig::default();
    let mut s = Scene::with_params(&cfg, slow_params(&cfg), 13).unwrap();
    s.step(0.5, ToolCommand::Twist(Twist::ZERO)).unwrap();
    press_and_hold(&mut s, 1.0);
    s.step(0.05, pose_at(&cfg, -0.01)).unwrap();
    s.step(0.5, pose_at(&cfg, -0.01)).unwrap();
    let mut audio = vec![0.0f32; s.audio_ready() as usize];
    s.audio(&mut audio).unwrap();
    let energy = |a: usize, b: usize| {
        audio[a..b]
            .iter()
            .map(|&v| f64::from(v).powi(2))
            .sum::<f64>()
    };
    // The press is heard over the background, the release over the running water.
    for (kind, ratio) in [(EventKind::Press, 100.0), (EventKind::Release, 2.0)] {
        let m = s.events().iter().find(|e| e.kind == kind).unwrap().sample as usize;
        let after = energy(m, m + 220);
        let before = energy(m - 220, m);
        assert!(after > ratio * before, "{kind:?}: {after} vs {before}");
    }
}

fn driven_scene(seed: u64) -> Scene {
    // Press at 0.5 s, hold, release at 1.5 s, wait: clicks, flow start/stop, resonance.
    let cfg = SceneConfig::default();
    let mut s = Scene::new(&cfg, seed).unwrap();
    s.step(0.5, ToolCommand::Twist(Twist::ZERO)).unwrap();
    press_and_hold(&mut s, 1.5);
    s.step(0.025, pose_at(&cfg, -0.01)).unwrap();
    s.step(1.0, pose_at(&cfg, -0.01)).unwrap();
    s
}

#[test]
fn same_seed_same_samples_other_seed_other_noise() {
    let mut a = driven_scene(5);
    let mut b = driven_scene(5);
    let mut c = driven_scene(6);
    let n = a.audio_ready() as usize;
    assert_eq!(n, b.audio_ready() as usize);
    let (mut xa, mut xb, mut xc) = (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]);
    a.audio(&mut xa).unwrap();
    b.audio(&mut xb).unwrap();
    c.audio(&mut xc[..c.audio_ready() as usize]).unwrap();
    assert!(xa.iter().zip(&xb).all(|(p, q)| p.to_bits() == q.to_bits()));
    assert_ne!(xa, xc);
}

#[test]
fn any_chunking_gives_the_same_samples() {
    let mut whole = driven_scene(8);
    let n = whole.audio_ready() as usize;
    let mut reference = vec![0.0f32; n];
    whole.audio(&mut reference).unwrap();

    // 1000 at once = 10 × 100.
    let mut a = driven_scene(8);
    let mut b = driven_scene(8);
    let mut x = vec![0.0f32; 1000];
    a.audio(&mut x).unwrap();
    let mut y = vec![0.0f32; 1000];
    for c in y.chunks_mut(100) {
        b.audio(c).unwrap();
    }
    assert_eq!(x, y);
    assert_eq!(x[..], reference[..1000]);

    // Irregular chunk sizes across the whole run (clicks, flow start/stop inside chunks).
    let mut c = driven_scene(8);
    let mut z = vec![0.0f32; n];
    let mut at = 0;
    let mut size = 1;
    while at < n {
        let len = size.min(n - at);
        c.audio(&mut z[at..at + len]).unwrap();
        at += len;
        size = (size * 7 + 3) % 5000 + 1;
    }
    assert!(
        reference
            .iter()
            .zip(&z)
            .all(|(p, q)| p.to_bits() == q.to_bits())
    );

    // Interleaving steps and reads (as a driver does) = stepping first, reading after.
    let cfg = SceneConfig::default();
    let mut d = Scene::new(&cfg, 8).unwrap();
    let mut w = Vec::new();
    let read = |d: &mut Scene, w: &mut Vec<f32>| {
        let at = w.len();
        w.resize(at + d.audio_ready() as usize, 0.0);
        d.audio(&mut w[at..]).unwrap();
    };
    d.step(0.5, ToolCommand::Twist(Twist::ZERO)).unwrap();
    read(&mut d, &mut w);
    while d.time_s() < 1.5 - 1e-9 {
        d.step(0.025, pose_at(&cfg, 0.008)).unwrap();
        read(&mut d, &mut w);
    }
    d.step(0.025, pose_at(&cfg, -0.01)).unwrap();
    read(&mut d, &mut w);
    d.step(1.0, pose_at(&cfg, -0.01)).unwrap();
    read(&mut d, &mut w);
    assert_eq!(w.len(), n);
    assert!(
        reference
            .iter()
            .zip(&w)
            .all(|(p, q)| p.to_bits() == q.to_bits())
    );
}

#[test]
fn audio_allocates_nothing_and_cannot_run_ahead() {
    let mut s = driven_scene(9);
    let mut buf = vec![0.0f32; 441];
    s.audio(&mut buf).unwrap(); // warm-up
    let ready = s.audio_ready() as usize;
    let (_, allocs) = count(|| {
        for _ in 0..ready / 441 {
            s.audio(&mut buf).unwrap();
        }
    });
    assert_eq!(allocs, 0);
    let mut more = vec![0.0f32; 1000];
    let e = s.audio(&mut more).unwrap_err();
    assert!(
        matches!(
            e,
            WaterError::AudioAhead {
                requested: 1000,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("step the scene first"));
    // Full scale respected.
    assert!(buf.iter().all(|v| v.abs() <= 1.0 && v.is_finite()));
}
