//! `StreamResampler::push` of 10 ms chunks at 48, 96 and 192 kHz → 44.1 kHz, with two anchors in
//! the same run, alternating batch by batch:
//! - `memcpy`: copying the same 10 ms of input samples, the floor of touching the data (and of the
//!   timer), so a p50 near it means "this call only buffered";
//! - `fbank hop`: awm's fbank for one 10 ms hop, the other per-10-ms stage of the same chain, so the
//!   ratio says what the resampler adds to the front end's per-hop budget.
//!
//! The resampler works on fixed input blocks (`StreamResampler::block_len`, 20 ms with awm-audio's
//! current settings), so every other 10 ms call runs a block and the rest only buffer: the
//! distribution is bimodal and its p50 is unstable. Rows: every call (its mean is the amortised
//! cost per 10 ms), the calls that ran a block, the calls that only buffered, and the whole chain
//! (`Frontend::push`, resampler + fbank) per 10 ms.

use std::hint::black_box;

use anyhow::Result;
use awm_audio::fbank::{Fbank, FbankConfig};
use awm_audio::frontend::Frontend;
use awm_audio::resample::StreamResampler;
use awm_bench::{Args, Report, time_ns, timer_overhead_ns};

const USAGE: &str = "resample [--json] [--quick] [--cpu N | --no-pin]\n\
  StreamResampler::push per 10 ms at 48/96/192 kHz, anchored on memcpy and the fbank hop";

const BATCH: usize = 100;

fn signal(rate: u32, n: usize) -> Vec<f32> {
    let mut s = 0x1234_5678u32;
    (0..n)
        .map(|i| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let t = i as f32 / rate as f32;
            0.3 * (2.0 * std::f32::consts::PI * 997.0 * t).sin()
                + 0.05 * ((s >> 8) as f32 / (1u32 << 24) as f32 - 0.5)
        })
        .collect()
}

fn main() -> Result<()> {
    let args = Args::parse(USAGE);
    let mut rep = Report::new("resample");
    args.pin(&mut rep);
    rep.note(
        "timer overhead",
        format!("{} ns per timed region (p50)", timer_overhead_ns()),
    );
    let calls = args.iters(8_000);
    let cfg = FbankConfig::default();

    // The fbank hop anchor runs on 44.1 kHz audio of its own.
    let audio44 = signal(44_100, 441 * 1000);
    let mut fb = Fbank::new(cfg.clone())?;
    fb.push(&audio44[..cfg.frame_length], |_| {});
    let mut hop_i = 0usize;
    let mut frame = vec![0.0f32; cfg.n_mels];

    for rate in [48_000u32, 96_000, 192_000] {
        let chunk = rate as usize / 100;
        let x = signal(rate, chunk * 400);
        let n_chunks = x.len() / chunk;
        let mut r = StreamResampler::new(rate, 44_100)?;
        let mut fe = Frontend::new(rate, cfg.clone(), None, "bench")?;
        let mut copy = vec![0.0f32; chunk];
        let mut out_sum = 0usize;
        for c in x.chunks_exact(chunk).take(100) {
            r.push(c, |o| out_sum += o.len());
            fe.push(c, |_, f| frame.copy_from_slice(f));
        }
        let block_ms = r.block_len() as f64 * 1000.0 / rate as f64;
        let (mut t_all, mut t_block, mut t_buf, mut t_copy, mut t_hop, mut t_fe) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
        let mut i = 0usize;
        while t_all.len() < calls {
            let batch = BATCH.min(calls - t_all.len());
            for k in 0..batch {
                let c = &x[((i + k) % n_chunks) * chunk..][..chunk];
                let mut produced = 0;
                let t = time_ns(|| r.push(c, |o| produced += o.len()));
                t_all.push(t);
                if produced > 0 {
                    t_block.push(t);
                } else {
                    t_buf.push(t);
                }
                out_sum += produced;
            }
            for k in 0..batch {
                let c = &x[((i + k) % n_chunks) * chunk..][..chunk];
                t_copy.push(time_ns(|| copy.copy_from_slice(black_box(c))));
                black_box(&copy);
            }
            for _ in 0..batch {
                let s = (hop_i % (audio44.len() / 441 - 3)) * 441 + cfg.frame_length;
                hop_i += 1;
                let h = &audio44[s..s + 441];
                t_hop.push(time_ns(|| fb.push(h, |f| frame.copy_from_slice(f))));
            }
            for k in 0..batch {
                let c = &x[((i + k) % n_chunks) * chunk..][..chunk];
                t_fe.push(time_ns(|| fe.push(c, |_, f| frame.copy_from_slice(f))));
            }
            i += batch;
        }
        black_box(out_sum);
        let khz = rate / 1000;
        let name = format!("resample {khz}k->44.1k, 10 ms ({chunk} samples)");
        let s_all = rep.row(&name, "awm", &mut t_all);
        let block = format!("  calls that ran a {block_ms} ms block ({khz}k)");
        let s_block = rep.row(&block, "awm", &mut t_block);
        rep.row(
            &format!("  calls that only buffered ({khz}k)"),
            "awm",
            &mut t_buf,
        );
        let s_copy = rep.row(&name, "memcpy", &mut t_copy);
        let s_hop = rep.row(&name, "fbank hop", &mut t_hop);
        let chain = format!("frontend chain {khz}k, 10 ms (resample+fbank)");
        rep.row(&chain, "awm", &mut t_fe);
        rep.ratio(&name, "awm/memcpy", &s_all, &s_copy);
        rep.ratio(&name, "awm/fbank-hop", &s_all, &s_hop);
        rep.ratio(&block, "block/fbank-hop", &s_block, &s_hop);
    }
    rep.note(
        "reading",
        "ratios here are resampler/anchor (how many anchors one resample call costs); the mean \
         column is the amortised cost per 10 ms",
    );
    rep.print(args.json);
    Ok(())
}
