//! Model benchmarks of awm-onnx: the Rust side of `scripts/bench-models`.
//!
//! One engine per process (ort's API table is process-global), so the script runs this binary once
//! per engine / thread setting as a long-lived *worker* and alternates rounds between the workers
//! and the Python workers (`bench/python/models_worker.py`), so that machine noise hits all sides.
//!
//!     models serve --engine tract|onnxruntime [--intra N] [--spin] [--pin-cpu N]
//!                  [--world-steps 4] [--policy-steps 8] [--no-decode] [--models DIR]
//!         reads commands from stdin, one per line, answers one JSON line each:
//!           tick N     N × Pipeline::tick_with_noise (the fixture inputs) → {"tick":[µs..]}
//!           split N    N instrumented ticks (same composition, each graph run timed)
//!                      → {"total":[µs..], "runs":[µs..], "<graph>":[µs per tick]..}
//!           graphs N   N runs of each graph alone (inputs left by the last tick)
//!                      → {"<graph>":[µs..]..}
//!           quit
//!     models converge [--engine tract|onnxruntime] [--json PATH]
//!         Euler vs Heun vs midpoint error against a fine reference, per evaluation count.
//!
//! The ONNX Runtime library comes from `ORT_DYLIB_PATH`. Inputs of every tick are the PyTorch
//! whole-tick fixture (`<models>/parity/tick.*.in.npy`), the same the Python workers use.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use awm_onnx::{
    EngineConfig, EngineKind, FlowScratch, GraphId, Integrator, Pipeline, PipelineConfig,
    TickError, TickInput, TickOutput, integrate,
};

#[derive(Debug, Clone)]
struct Opts {
    cmd: String,
    engine: EngineKind,
    intra: usize,
    spin: bool,
    pin_cpu: Option<usize>,
    world_steps: u32,
    policy_steps: u32,
    decode: bool,
    models: PathBuf,
    json: Option<PathBuf>,
}

fn parse() -> Result<Opts> {
    let mut a = std::env::args().skip(1);
    let mut o = Opts {
        cmd: a.next().unwrap_or_else(|| "serve".into()),
        engine: EngineKind::Tract,
        intra: 1,
        spin: false,
        pin_cpu: None,
        world_steps: 4,
        policy_steps: 8,
        decode: true,
        models: "onnx/models/realtime".into(),
        json: None,
    };
    while let Some(k) = a.next() {
        let mut v = || a.next().with_context(|| format!("{k} needs a value"));
        match k.as_str() {
            "--engine" => {
                o.engine = match v()?.as_str() {
                    "tract" => EngineKind::Tract,
                    "onnxruntime" | "ort" => EngineKind::OnnxRuntime,
                    e => bail!("unknown engine {e:?} (tract | onnxruntime)"),
                }
            }
            "--intra" => o.intra = v()?.parse()?,
            "--spin" => o.spin = true,
            "--pin-cpu" => o.pin_cpu = Some(v()?.parse()?),
            "--world-steps" => o.world_steps = v()?.parse()?,
            "--policy-steps" => o.policy_steps = v()?.parse()?,
            "--no-decode" => o.decode = false,
            "--models" => o.models = v()?.into(),
            "--json" => o.json = Some(v()?.into()),
            "-h" | "--help" => {
                println!("see the header of bench/src/bin/models.rs");
                std::process::exit(0);
            }
            _ => bail!("unknown argument {k:?}"),
        }
    }
    Ok(o)
}

fn load(o: &Opts) -> Result<Pipeline> {
    Pipeline::load(&PipelineConfig {
        engine: EngineConfig {
            engine: o.engine,
            intra_op_threads: o.intra,
            allow_spinning: o.spin,
            warmup_runs: 10,
            ..EngineConfig::default()
        },
        model_dir: o.models.clone(),
        world_steps: Some(o.world_steps),
        policy_steps: Some(o.policy_steps),
        decode_prediction: o.decode,
        ..PipelineConfig::default()
    })
    .with_context(|| format!("loading the graphs of {}", o.models.display()))
}

fn npy(dir: &Path, name: &str) -> Result<Vec<f32>> {
    let p = dir.join("parity").join(name);
    let a = awm_audio::npy::read_npy(&p).with_context(|| p.display().to_string())?;
    Ok(a.data.iter().map(|&v| v as f32).collect())
}

/// The fixture inputs of one tick.
struct Fixture {
    spec: Vec<f32>,
    image: Vec<f32>,
    frame_cond: Vec<f32>,
    noise_wm: Vec<f32>,
    noise_policy: Vec<f32>,
}

impl Fixture {
    fn load(dir: &Path) -> Result<Self> {
        Ok(Self {
            spec: npy(dir, "tick.spec.in.npy")?,
            image: npy(dir, "tick.image.in.npy")?,
            frame_cond: npy(dir, "tick.frame_cond.in.npy")?,
            noise_wm: npy(dir, "tick.noise_wm.in.npy")?,
            noise_policy: npy(dir, "tick.noise_policy.in.npy")?,
        })
    }

    fn input(&self) -> TickInput<'_> {
        TickInput {
            spec: &self.spec,
            image: &self.image,
            frame_cond: &self.frame_cond,
        }
    }
}

fn us(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e6
}

fn json_list(v: &[f64]) -> String {
    let items: Vec<String> = v.iter().map(|x| format!("{x:.2}")).collect();
    format!("[{}]", items.join(","))
}

/// Scratch of the instrumented tick, allocated once.
struct Split {
    cur: Vec<f32>,
    fut: Vec<f32>,
    act: Vec<f32>,
    ws: FlowScratch,
    ps: FlowScratch,
}

/// The tick of `Pipeline::tick_inner` (encoder → WM Euler → decoder → image encoder → policy_obs →
/// policy Euler; the decoder only when the pipeline decodes), through the public session API,
/// with every graph run timed into `per` (µs, indexed by `GraphId as usize`). Returns the total
/// µs.
fn split_tick(
    p: &mut Pipeline,
    f: &Fixture,
    s: &mut Split,
    per: &mut [f64; 6],
) -> Result<f64, TickError> {
    let (ws, ps) = (p.world_steps(), p.policy_steps());
    *per = [0.0; 6];
    let t0 = Instant::now();
    s.fut.copy_from_slice(&f.noise_wm);
    s.act.copy_from_slice(&f.noise_policy);
    {
        let e = p.session_mut(GraphId::AudioEncoder);
        e.set_input(0, &f.spec)?;
        let t = Instant::now();
        e.run()?;
        per[0] += us(t);
        s.cur.copy_from_slice(e.output(0));
    }
    {
        let w = p.session_mut(GraphId::WorldModelField);
        w.set_input(2, &s.cur)?;
        w.set_input(3, &f.frame_cond)?;
        let acc = &mut per[1];
        integrate(
            Integrator::Euler,
            ws,
            &mut s.fut,
            &mut s.ws,
            |t, x, v, k| {
                w.set_input(0, x)?;
                w.input_mut(1).fill(t);
                let t = Instant::now();
                w.run_step(k)?;
                *acc += us(t);
                v.copy_from_slice(w.output(0));
                Ok(())
            },
        )?;
    }
    if p.decodes_prediction() {
        let d = p.session_mut(GraphId::AudioDecoder);
        d.set_input(0, &s.fut)?;
        let t = Instant::now();
        d.run()?;
        per[2] += us(t);
    }
    let mut feats = [0.0_f32; 256];
    let nf;
    {
        let i = p.session_mut(GraphId::ImageEncoder);
        i.set_input(0, &f.image)?;
        let t = Instant::now();
        i.run()?;
        per[3] += us(t);
        nf = i.output(0).len().min(feats.len());
        feats[..nf].copy_from_slice(&i.output(0)[..nf]);
    }
    let mut obs_v = [0.0_f32; 256];
    let no;
    {
        let o = p.session_mut(GraphId::PolicyObs);
        o.set_input(0, &s.cur)?;
        o.set_input(1, &s.fut)?;
        o.set_input(2, &feats[..nf])?;
        let t = Instant::now();
        o.run()?;
        per[4] += us(t);
        no = o.output(0).len().min(obs_v.len());
        obs_v[..no].copy_from_slice(&o.output(0)[..no]);
    }
    {
        let pf = p.session_mut(GraphId::PolicyField);
        pf.set_input(0, &obs_v[..no])?;
        let acc = &mut per[5];
        integrate(
            Integrator::Euler,
            ps,
            &mut s.act,
            &mut s.ps,
            |t, x, v, k| {
                pf.set_input(1, x)?;
                pf.input_mut(2).fill(t);
                let t = Instant::now();
                pf.run_step(k)?;
                *acc += us(t);
                v.copy_from_slice(pf.output(0));
                Ok(())
            },
        )?;
    }
    Ok(us(t0))
}

fn serve(o: &Opts) -> Result<()> {
    let mut p = load(o)?;
    if let Some(cpu) = o.pin_cpu {
        // After load: ORT's pool threads (intra > 1) were created with the process's mask; only the
        // calling ("control") thread is pinned.
        awm_bench::pin_thread(Some(cpu)).map_err(anyhow::Error::msg)?;
    }
    let f = Fixture::load(&o.models)?;
    let mut out: TickOutput = p.new_output();
    let d = p.dims();
    let mut sp = Split {
        cur: vec![0.0; d.l_in * d.c],
        fut: vec![0.0; d.l_out * d.c],
        act: vec![0.0; d.h * d.a],
        ws: FlowScratch::new(d.l_out * d.c),
        ps: FlowScratch::new(d.h * d.a),
    };
    for _ in 0..10 {
        p.tick_with_noise(&f.input(), &f.noise_wm, &f.noise_policy, &mut out)?;
    }
    let version = awm_onnx::Runtime::current().map_or("?", |r| r.version());
    let stdout = std::io::stdout();
    let mut w = stdout.lock();
    writeln!(
        w,
        "{{\"ready\":true,\"engine\":\"{}\",\"version\":\"{}\",\"intra\":{},\"spin\":{},\"world_steps\":{},\"policy_steps\":{},\"decode\":{}}}",
        o.engine.name(),
        version.replace('"', "'"),
        o.intra,
        o.spin,
        p.world_steps(),
        p.policy_steps(),
        p.decodes_prediction()
    )?;
    w.flush()?;
    let stdin = std::io::stdin();
    let mut ticks = Vec::new();
    for line in stdin.lock().lines() {
        let line = line?;
        let mut it = line.split_whitespace();
        let cmd = it.next().unwrap_or("");
        let n: usize = it.next().map_or(Ok(1), str::parse)?;
        match cmd {
            "tick" => {
                ticks.clear();
                for _ in 0..n {
                    let t = Instant::now();
                    p.tick_with_noise(&f.input(), &f.noise_wm, &f.noise_policy, &mut out)?;
                    ticks.push(us(t));
                }
                writeln!(w, "{{\"tick\":{}}}", json_list(&ticks))?;
            }
            "split" => {
                let mut total = Vec::with_capacity(n);
                let mut runs = Vec::with_capacity(n);
                let mut per_g: Vec<Vec<f64>> = (0..6).map(|_| Vec::with_capacity(n)).collect();
                let mut per = [0.0; 6];
                for _ in 0..n {
                    total.push(split_tick(&mut p, &f, &mut sp, &mut per)?);
                    runs.push(per.iter().sum());
                    for (g, v) in per_g.iter_mut().enumerate() {
                        v.push(per[g]);
                    }
                }
                let mut s = format!(
                    "{{\"total\":{},\"runs\":{}",
                    json_list(&total),
                    json_list(&runs)
                );
                for g in GraphId::ALL {
                    s += &format!(",\"{}\":{}", g.name(), json_list(&per_g[g as usize]));
                }
                writeln!(w, "{s}}}")?;
            }
            "graphs" => {
                p.tick_with_noise(&f.input(), &f.noise_wm, &f.noise_policy, &mut out)?;
                let mut parts = Vec::new();
                for g in GraphId::ALL {
                    let s = p.session_mut(g);
                    let mut v = Vec::with_capacity(n);
                    for _ in 0..n {
                        let t = Instant::now();
                        s.run()?;
                        v.push(us(t));
                    }
                    parts.push(format!("\"{}\":{}", g.name(), json_list(&v)));
                }
                writeln!(w, "{{{}}}", parts.join(","))?;
            }
            "quit" | "" => break,
            c => writeln!(w, "{{\"error\":\"unknown command {c}\"}}")?,
        }
        w.flush()?;
    }
    Ok(())
}

/// ‖a − b‖₂ / ‖b‖₂ and max |a − b|.
fn err(a: &[f32], b: &[f32]) -> (f64, f64) {
    let (mut num, mut den, mut mx) = (0.0_f64, 0.0_f64, 0.0_f64);
    for (&x, &y) in a.iter().zip(b) {
        let d = f64::from(x) - f64::from(y);
        num += d * d;
        den += f64::from(y) * f64::from(y);
        mx = mx.max(d.abs());
    }
    ((num / den.max(1e-300)).sqrt(), mx)
}

fn converge(o: &Opts) -> Result<()> {
    let mut p = load(o)?;
    let f = Fixture::load(&o.models)?;
    let mut out = p.new_output();
    // Conditioning from the fixture tick: context = encoder latents, obs = policy_obs output.
    p.tick_with_noise(&f.input(), &f.noise_wm, &f.noise_policy, &mut out)?;
    let evals = [1u32, 2, 4, 8, 16, 32];
    let schemes = [Integrator::Euler, Integrator::Heun, Integrator::Midpoint];
    let (ref_scheme, ref_steps) = (Integrator::Heun, 256u32);
    let seeds = 4u64;
    let mut rows: Vec<String> = Vec::new();
    println!(
        "Convergence of the flow integration ({} engine, bundled random-weight graphs, {seeds} noise draws)",
        o.engine.name()
    );
    println!(
        "reference: {ref_scheme:?} with {ref_steps} steps ({} evals); also checked against Euler 1024",
        ref_steps * 2
    );
    for (field, g, x_in, t_in, n) in [
        (
            "world_model",
            GraphId::WorldModelField,
            0usize,
            1usize,
            out.future_latents.len(),
        ),
        ("policy", GraphId::PolicyField, 1, 2, out.actions.len()),
    ] {
        let s = p.session_mut(g);
        if g == GraphId::WorldModelField {
            s.set_input(2, &out.current_latents)?;
            s.set_input(3, &f.frame_cond)?;
        } else {
            s.set_input(0, &out.obs_cond)?;
        }
        let mut scratch = FlowScratch::new(n);
        let mut solve = |scheme: Integrator, steps: u32, x0: &[f32]| -> Result<Vec<f32>> {
            let mut x = x0.to_vec();
            integrate(scheme, steps, &mut x, &mut scratch, |t, x, v, k| {
                s.set_input(x_in, x)?;
                s.input_mut(t_in).fill(t);
                s.run_step(k)?;
                v.copy_from_slice(s.output(0));
                Ok::<(), TickError>(())
            })?;
            Ok(x)
        };
        println!(
            "\n{field}_field  (relative L2 error vs reference, mean over draws; max |err| in brackets)"
        );
        println!(
            "{:>6} | {:>22} | {:>22} | {:>22}",
            "evals", "euler", "heun", "midpoint"
        );
        let mut x0s = Vec::new();
        let mut refs = Vec::new();
        let mut ref_check = 0.0_f64;
        for seed in 0..seeds {
            let mut x0 = vec![0.0; n];
            awm_onnx::Noise::new(100 + seed).fill_normal(&mut x0);
            let r = solve(ref_scheme, ref_steps, &x0)?;
            let e1024 = solve(Integrator::Euler, 1024, &x0)?;
            ref_check = ref_check.max(err(&e1024, &r).0);
            x0s.push(x0);
            refs.push(r);
        }
        println!("(Euler-1024 vs reference: rel L2 {ref_check:.2e})");
        for &e in &evals {
            let mut cells = Vec::new();
            for sch in schemes {
                let per = sch.evals_per_step();
                if e % per != 0 {
                    cells.push(format!("{:>22}", "-"));
                    continue;
                }
                let steps = e / per;
                let (mut rel, mut mx) = (0.0, 0.0_f64);
                for (x0, r) in x0s.iter().zip(&refs) {
                    let x = solve(sch, steps, x0)?;
                    let (a, b) = err(&x, r);
                    rel += a / seeds as f64;
                    mx = mx.max(b);
                }
                cells.push(format!("{rel:>11.3e} [{mx:>8.2e}]"));
                rows.push(format!(
                    "{{\"field\":\"{field}\",\"scheme\":\"{sch:?}\",\"evals\":{e},\"steps\":{steps},\"rel_l2\":{rel:.6e},\"max_abs\":{mx:.6e}}}"
                ));
            }
            println!("{e:>6} | {}", cells.join(" | "));
        }
    }
    if let Some(path) = &o.json {
        std::fs::write(path, format!("[{}]\n", rows.join(",\n")))?;
    }
    Ok(())
}

fn main() -> Result<()> {
    let o = parse()?;
    match o.cmd.as_str() {
        "serve" => serve(&o),
        "converge" => converge(&o),
        c => bail!("unknown command {c:?} (serve | converge)"),
    }
}
