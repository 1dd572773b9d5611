//! `awm_camera::Preprocessor::process` (bilinear resize + ImageNet normalisation, NCHW f32, the
//! default policy input) of 640x480 and 1280x720 RGB8 frames to 224x224, anchored in the same run,
//! batch by batch, on a `memcpy` of the same source frame: the cost of moving the frame once, which
//! the latest-frame handoff pays per frame anyway, so the ratio says whether preprocessing or frame
//! transport dominates the camera path.

use std::hint::black_box;

use anyhow::Result;
use awm_bench::{Args, Report, time_ns, timer_overhead_ns};
use awm_camera::{PreprocessConfig, Preprocessor, decode_f32};

const USAGE: &str = "camera [--json] [--quick] [--cpu N | --no-pin]\n\
  camera Preprocessor::process 640x480 / 1280x720 -> 224x224, anchored on memcpy of the frame";

const BATCH: usize = 20;

fn main() -> Result<()> {
    let args = Args::parse(USAGE);
    let mut rep = Report::new("camera");
    args.pin(&mut rep);
    rep.note(
        "timer overhead",
        format!("{} ns per timed region (p50)", timer_overhead_ns()),
    );
    let cfg = PreprocessConfig::default();
    rep.note(
        "config",
        format!(
            "{}x{} {:?} {:?}, whole frame",
            cfg.out_w, cfg.out_h, cfg.layout, cfg.norm
        ),
    );
    let n = args.iters(2_000);
    for (w, h) in [(640u32, 480u32), (1280, 720)] {
        let rgb: Vec<u8> = (0..w as usize * h as usize * 3)
            .map(|i| ((i * 7 + i / 1917) % 251) as u8)
            .collect();
        let mut copy = vec![0u8; rgb.len()];
        let mut p = Preprocessor::new(cfg)?;
        let mut out = vec![0.0f32; p.output_len()];
        for _ in 0..BATCH {
            p.process(&rgb, w, h, &mut out)?;
            copy.copy_from_slice(&rgb);
        }
        let (mut t_p, mut t_c) = (Vec::with_capacity(n), Vec::with_capacity(n));
        while t_p.len() < n {
            for _ in 0..BATCH {
                t_p.push(time_ns(|| {
                    p.process(black_box(&rgb), w, h, &mut out).unwrap()
                }));
                black_box(&out);
            }
            for _ in 0..BATCH {
                t_c.push(time_ns(|| copy.copy_from_slice(black_box(&rgb))));
                black_box(&copy);
            }
        }
        let name = format!("preprocess {w}x{h} -> 224x224");
        let s_p = rep.row(&name, "awm", &mut t_p);
        let s_c = rep.row(&name, "memcpy", &mut t_c);
        rep.ratio(&name, "awm/memcpy", &s_p, &s_c);
    }
    // The loop's side of the handoff: the published 224x224 tensor (602 KB of f32 bytes) into the
    // image encoder's input. Before: decode into a scratch tensor, then copy it into the input
    // (`set_input`); now: `decode_f32` straight into the input (`Pipeline::image_input_mut`).
    let pre = Preprocessor::new(cfg)?;
    let len = pre.output_len();
    let payload: Vec<u8> = (0..len)
        .flat_map(|i| (i as f32 * 1e-3).to_ne_bytes())
        .collect();
    let (mut scratch, mut input) = (vec![0.0f32; len], vec![0.0f32; len]);
    let (mut t_two, mut t_one) = (Vec::with_capacity(n), Vec::with_capacity(n));
    while t_two.len() < n {
        for _ in 0..BATCH {
            t_two.push(time_ns(|| {
                assert!(decode_f32(black_box(&payload), &mut scratch));
                input.copy_from_slice(&scratch);
            }));
            black_box(&input);
        }
        for _ in 0..BATCH {
            t_one.push(time_ns(|| {
                assert!(decode_f32(black_box(&payload), &mut input));
            }));
            black_box(&input);
        }
    }
    let name = "handoff -> image input (224x224 f32)";
    let s_two = rep.row(name, "decode + copy (before)", &mut t_two);
    let s_one = rep.row(name, "decode in place (now)", &mut t_one);
    rep.ratio(name, "before/now", &s_two, &s_one);
    rep.print(args.json);
    Ok(())
}
