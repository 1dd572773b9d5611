//! The Kaldi fbank of awm against kaldi-native-fbank (knf) in the same process: per 10 ms hop of a
//! warmed-up stream, and per full 128-frame window (57109 samples) from reset state. awm and knf
//! batches alternate so that machine noise hits both. Before timing, knf's features are checked
//! against awm's on the golden chirp and white noise; a mismatched anchor aborts the run.

use std::hint::black_box;

use anyhow::{Context, Result};
use awm_audio::fbank::{Fbank, FbankConfig};
use awm_audio::wav::read_wav;
use awm_bench::{Args, HAVE_KNF, KNF_HINT, Report, golden, time_ns, timer_overhead_ns};

const USAGE: &str = "fbank [--json] [--quick] [--cpu N | --no-pin]\n\
  awm fbank vs kaldi-native-fbank: per 10 ms hop and per 128-frame window";

/// Samples of a full 128-frame window with snip_edges: 1102 + 127 * 441.
const WINDOW_SAMPLES: usize = 57_109;
const WINDOW_FRAMES: usize = 128;
/// Hops per batch before switching sides.
const HOP_BATCH: usize = 100;
/// Windows per batch before switching sides.
const WINDOW_BATCH: usize = 10;

fn main() -> Result<()> {
    if let Some(n) = std::env::var("AWM_BENCH_PROFILE_HOPS")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        return profile_hops(n);
    }
    let args = Args::parse(USAGE);
    let mut rep = Report::new("fbank");
    args.pin(&mut rep);
    rep.note(
        "timer overhead",
        format!("{} ns per timed region (p50)", timer_overhead_ns()),
    );

    let chirp = read_wav(&golden("chirp_200_4000_2s.f32.wav"), 0)
        .context("golden chirp")?
        .samples;
    let noise = read_wav(&golden("white_noise_seed20240601_2s.f32.wav"), 0)
        .context("golden noise")?
        .samples;
    let cfg = FbankConfig::default();
    let (len, shift, n_mels) = (cfg.frame_length, cfg.frame_shift, cfg.n_mels);
    assert_eq!(cfg.frames_for(WINDOW_SAMPLES), WINDOW_FRAMES);

    #[cfg(have_knf)]
    {
        rep.note(
            "anchor",
            format!(
                "kaldi-native-fbank {} (PyPI wheel, {}), via cpp/knf_shim.cc",
                awm_bench::knf::VERSION,
                awm_bench::knf::DIR
            ),
        );
        let check = knf_side::check(&cfg, &chirp, &noise)?;
        rep.note("anchor check", check);
    }
    if !HAVE_KNF {
        rep.note("anchor", format!("MISSING. {KNF_HINT}"));
        eprintln!("fbank: {KNF_HINT}");
    }

    // The signal streamed through both sides: noise then chirp, cycled.
    let signal: Vec<f32> = noise.iter().chain(&chirp).copied().collect();
    let hop_at = |i: usize| {
        let n = signal.len() / shift;
        let s = (i % n) * shift;
        &signal[s..s + shift]
    };

    // ---- per hop ----
    let hops = args.iters(20_000);
    let mut awm = Fbank::new(cfg.clone())?;
    let mut frame = vec![0.0f32; n_mels];
    // Warm-up: fill the first frame, then a few hundred hops.
    awm.push(&signal[..len - shift], |_| {});
    #[cfg(have_knf)]
    let mut knf = knf_side::Hop::new(&cfg, &signal[..len - shift]);
    let warm = 500;
    for i in 0..warm {
        awm.push(hop_at(i), |f| frame.copy_from_slice(f));
        #[cfg(have_knf)]
        knf.hop(hop_at(i));
    }
    let mut t_awm = Vec::with_capacity(hops);
    #[cfg(have_knf)]
    let mut t_knf = Vec::with_capacity(hops);
    let mut i = warm;
    while t_awm.len() < hops {
        let batch = HOP_BATCH.min(hops - t_awm.len());
        for k in 0..batch {
            let x = hop_at(i + k);
            let mut emitted = 0;
            t_awm.push(time_ns(|| {
                awm.push(x, |f| {
                    frame.copy_from_slice(f);
                    emitted += 1;
                })
            }));
            assert_eq!(emitted, 1, "a hop must emit exactly one frame");
            black_box(&frame);
        }
        #[cfg(have_knf)]
        for k in 0..batch {
            t_knf.push(knf.hop(hop_at(i + k)));
        }
        i += batch;
    }
    let bench = format!("fbank hop ({shift} samples -> 1 frame)");
    let s_awm = rep.row(&bench, "awm", &mut t_awm);
    #[cfg(have_knf)]
    {
        let s_knf = rep.row(&bench, "knf", &mut t_knf);
        rep.ratio(&bench, "knf/awm", &s_knf, &s_awm);
    }
    let _ = s_awm;

    // ---- per full window, reset state ----
    let windows = args.iters(1_000);
    let x = &signal[..WINDOW_SAMPLES];
    let mut out = vec![0.0f32; WINDOW_FRAMES * n_mels];
    #[cfg(have_knf)]
    let mut knf_win = knf_side::Window::new(&cfg);
    let mut t_awm = Vec::with_capacity(windows);
    #[cfg(have_knf)]
    let mut t_knf = Vec::with_capacity(windows);
    let mut awm_window = |out: &mut [f32]| {
        let mut k = 0;
        let t = time_ns(|| {
            awm.reset();
            awm.push(x, |f| {
                out[k * n_mels..(k + 1) * n_mels].copy_from_slice(f);
                k += 1;
            });
        });
        assert_eq!(k, WINDOW_FRAMES);
        black_box(&out);
        t
    };
    for _ in 0..WINDOW_BATCH {
        awm_window(&mut out);
        #[cfg(have_knf)]
        knf_win.run(x, &mut out);
    }
    while t_awm.len() < windows {
        let batch = WINDOW_BATCH.min(windows - t_awm.len());
        for _ in 0..batch {
            t_awm.push(awm_window(&mut out));
        }
        #[cfg(have_knf)]
        for _ in 0..batch {
            t_knf.push(knf_win.run(x, &mut out));
        }
    }
    let bench = format!("fbank window ({WINDOW_SAMPLES} samples -> {WINDOW_FRAMES} frames)");
    let s_awm = rep.row(&bench, "awm", &mut t_awm);
    #[cfg(have_knf)]
    {
        let s_knf = rep.row(&bench, "knf", &mut t_knf);
        rep.ratio(&bench, "knf/awm", &s_knf, &s_awm);
    }
    let _ = s_awm;

    // ---- per full window including construction (FFT plan, window, mel banks) ----
    let fresh = args.iters(200);
    let mut t_awm = Vec::with_capacity(fresh);
    #[cfg(have_knf)]
    let mut t_knf = Vec::with_capacity(fresh);
    while t_awm.len() < fresh {
        for _ in 0..WINDOW_BATCH {
            let mut k = 0;
            t_awm.push(time_ns(|| {
                let mut fb = Fbank::new(cfg.clone()).unwrap();
                fb.push(x, |f| {
                    out[k * n_mels..(k + 1) * n_mels].copy_from_slice(f);
                    k += 1;
                });
            }));
            assert_eq!(k, WINDOW_FRAMES);
        }
        #[cfg(have_knf)]
        for _ in 0..WINDOW_BATCH {
            t_knf.push(knf_side::fresh_window(&cfg, x, &mut out));
        }
    }
    let bench = "fbank window incl. construction".to_string();
    let s_awm = rep.row(&bench, "awm", &mut t_awm);
    #[cfg(have_knf)]
    {
        let s_knf = rep.row(&bench, "knf", &mut t_knf);
        rep.ratio(&bench, "knf/awm", &s_knf, &s_awm);
    }
    let _ = s_awm;

    rep.note(
        "goal (issue)",
        "hop <= 5 µs (>= 5x faster than knf), window <= 600 µs",
    );
    rep.print(args.json);
    Ok(())
}

/// Only awm's hops, untimed, for a profiler:
/// `AWM_BENCH_PROFILE_HOPS=200000 perf record -g target/release/fbank`.
fn profile_hops(n: usize) -> Result<()> {
    let cfg = FbankConfig::default();
    let noise = read_wav(&golden("white_noise_seed20240601_2s.f32.wav"), 0)?.samples;
    let mut fb = Fbank::new(cfg.clone())?;
    let mut frame = vec![0.0f32; cfg.n_mels];
    let hops = noise.len() / cfg.frame_shift;
    for i in 0..n {
        let s = (i % hops) * cfg.frame_shift;
        fb.push(&noise[s..s + cfg.frame_shift], |f| frame.copy_from_slice(f));
    }
    black_box(&frame);
    eprintln!("{n} hops, {} frames", fb.frames_emitted());
    Ok(())
}

#[cfg(have_knf)]
mod knf_side {
    use std::hint::black_box;

    use anyhow::{Result, bail};
    use awm_audio::fbank::{Fbank, FbankConfig};
    use awm_bench::knf::{OfflineFbank, OnlineFbank};
    use awm_bench::{max_abs_diff, time_ns};

    /// Checks knf against awm on the goldens (offline and streamed in hops); returns a summary.
    pub fn check(cfg: &FbankConfig, chirp: &[f32], noise: &[f32]) -> Result<String> {
        let rate = cfg.sample_rate as f32;
        let mut off = OfflineFbank::new(rate, cfg.n_mels).expect("knf offline");
        let sizes = off.sizes();
        if sizes != (cfg.frame_length, cfg.frame_shift, cfg.n_fft()) {
            bail!(
                "knf frame sizes {sizes:?} != awm's ({}, {}, {})",
                cfg.frame_length,
                cfg.frame_shift,
                cfg.n_fft()
            );
        }
        let mut msg = Vec::new();
        for (name, x) in [("chirp", chirp), ("noise", noise)] {
            let ours = Fbank::new(cfg.clone())?.compute(x);
            let frames = ours.len() / cfg.n_mels;
            let mut theirs = vec![0.0f32; ours.len() + cfg.n_mels];
            let n = off.compute(x, &mut theirs);
            if n != frames {
                bail!("knf offline gives {n} frames of {name}, awm {frames}");
            }
            theirs.truncate(ours.len());
            let mut online = OnlineFbank::new(rate, cfg.n_mels).expect("knf online");
            let mut streamed = Vec::with_capacity(ours.len());
            let mut buf = vec![0.0f32; cfg.n_mels];
            for hop in x.chunks(cfg.frame_shift) {
                online.accept(hop, &mut buf, |f| streamed.extend_from_slice(f));
            }
            if streamed != theirs {
                bail!("knf online and offline disagree on {name}");
            }
            let (all, above) = max_abs_diff(&ours, &theirs, -8.0);
            // The golden README: float32 ports agree within ~5e-4 above -8 and 1e-2 below.
            if !(all <= 1e-2 && above <= 1e-3) {
                bail!(
                    "knf does not match awm on {name}: max |d| {all:.3e} (all), {above:.3e} \
                     (where >= -8); refusing to use it as the anchor"
                );
            }
            msg.push(format!(
                "{name} {frames} frames max |knf-awm| {all:.1e} ({above:.1e} where >= -8)"
            ));
        }
        Ok(format!(
            "knf matches awm, online == offline; {}",
            msg.join("; ")
        ))
    }

    /// knf's streaming extractor fed one hop at a time.
    pub struct Hop {
        f: OnlineFbank,
        buf: Vec<f32>,
    }

    impl Hop {
        pub fn new(cfg: &FbankConfig, first: &[f32]) -> Self {
            let mut f = OnlineFbank::new(cfg.sample_rate as f32, cfg.n_mels).expect("knf online");
            let mut buf = vec![0.0f32; f.dim()];
            f.accept(first, &mut buf, |_| {});
            Self { f, buf }
        }

        /// `AcceptWaveform` of one hop + fetching the new frame, timed; then pops it (untimed).
        pub fn hop(&mut self, x: &[f32]) -> u64 {
            let mut n = 0;
            let Self { f, buf } = self;
            let t = time_ns(|| n = f.accept(x, buf, |_| {}));
            assert_eq!(n, 1, "a knf hop must give exactly one frame");
            black_box(&self.buf);
            self.f.pop_taken();
            t
        }
    }

    /// knf's frame computer over a whole window.
    pub struct Window {
        f: OfflineFbank,
    }

    impl Window {
        pub fn new(cfg: &FbankConfig) -> Self {
            Self {
                f: OfflineFbank::new(cfg.sample_rate as f32, cfg.n_mels).expect("knf offline"),
            }
        }

        pub fn run(&mut self, x: &[f32], out: &mut [f32]) -> u64 {
            let mut n = 0;
            let t = time_ns(|| n = self.f.compute(x, out));
            assert_eq!(n, super::WINDOW_FRAMES);
            black_box(&out);
            t
        }
    }

    /// A new `OnlineFbank`, the whole window through it, every frame fetched, dropped.
    pub fn fresh_window(cfg: &FbankConfig, x: &[f32], out: &mut [f32]) -> u64 {
        let n_mels = cfg.n_mels;
        let mut k = 0;
        let t = time_ns(|| {
            let mut f = OnlineFbank::new(cfg.sample_rate as f32, n_mels).expect("knf online");
            let mut buf = vec![0.0f32; n_mels];
            f.accept(x, &mut buf, |fr| {
                out[k * n_mels..(k + 1) * n_mels].copy_from_slice(fr);
                k += 1;
            });
        });
        assert_eq!(k, super::WINDOW_FRAMES);
        t
    }
}
