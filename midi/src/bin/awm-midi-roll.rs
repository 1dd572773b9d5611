//! Dumps the piano roll, goal states and fingering vectors of a MIDI file to `.npy`, so that
//! Python can compare them with RoboPianist's (`midi/python/tests/`).
//!
//! ```text
//! awm-midi-roll SONG.mid [--fingering SONG.fingering.csv] [--dt 0.05] [--lookahead 1 --lookahead 10]
//!               [--initial-buffer-time 0] [--drop-out-of-range] --out DIR
//! ```
//!
//! Writes into DIR (n = number of control steps):
//! * `keys.npy`      u8  (n, 88): 1 where the key is in the step's note list;
//! * `velocity.npy`  u8  (n, 88): its velocity (0 elsewhere);
//! * `fingers.npy`   f32 (n, 88): its finger 0..=9 (-1 elsewhere);
//! * `sustain.npy`   u8  (n,);
//! * `goal_L{L}.npy` f32 (n, (L + 1) * 89) for each `--lookahead L`, the goal state at each step;
//! * `fingering.npy` f32 (n, 10), the fingering vector at each step;
//! * `notes.csv`: the notes in NoteSequence order (`pitch,velocity,start,end,start_tick,end_tick,finger`,
//!   times in seconds written as the shortest decimal that reads back to the same f64);
//! * `sustain_events.csv`: the CC 64 events in NoteSequence order (`time,value`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use awm_audio::npy::{write_npy_f32, write_npy_u8};
use awm_midi::{FINGERING_LEN, LoadOptions, NUM_KEYS, OutOfRange, PianoRoll, RollConfig, Song};
use clap::Parser;

#[derive(Debug, Parser)]
#[command(about = "Dump a MIDI file's RoboPianist piano roll, goal states and fingering to .npy")]
struct Args {
    /// The Standard MIDI File.
    midi: PathBuf,
    /// Fingering side-car (CSV: start_tick,pitch,finger); without one every note has finger 0.
    #[arg(long)]
    fingering: Option<PathBuf>,
    /// Control timestep, seconds.
    #[arg(long, default_value_t = awm_midi::DEFAULT_DT)]
    dt: f64,
    /// Lookahead steps of a goal state to write (repeatable).
    #[arg(long, default_values_t = [1_usize])]
    lookahead: Vec<usize>,
    /// Silence prepended, seconds.
    #[arg(long, default_value_t = 0.0)]
    initial_buffer_time: f64,
    /// Drop notes outside the 88 keys (as RoboPianist's music.load) instead of refusing the file.
    #[arg(long)]
    drop_out_of_range: bool,
    /// Output folder (created).
    #[arg(long)]
    out: PathBuf,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let options = LoadOptions {
        out_of_range: if args.drop_out_of_range {
            OutOfRange::Drop
        } else {
            OutOfRange::Error
        },
    };
    let mut song = Song::from_file(&args.midi, &options)?;
    if let Some(path) = &args.fingering {
        let rows = awm_midi::fingering::read(path)?;
        awm_midi::fingering::apply(&mut song, &path.display().to_string(), &rows)?;
    }
    let roll = PianoRoll::build(
        &song,
        &RollConfig {
            dt: args.dt,
            initial_buffer_time: args.initial_buffer_time,
        },
    )?;
    let n = roll.n_steps();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let out = |name: &str| args.out.join(name);

    let mut keys = Vec::with_capacity(n * NUM_KEYS);
    let mut velocity = Vec::with_capacity(n * NUM_KEYS);
    let mut fingers = Vec::with_capacity(n * NUM_KEYS);
    let mut sustain = Vec::with_capacity(n);
    for t in 0..n {
        for (&v, &f) in roll.velocities(t).iter().zip(roll.fingers(t)) {
            keys.push(u8::from(v > 0));
            velocity.push(v);
            fingers.push(if v > 0 { f32::from(f) } else { -1.0 });
        }
        sustain.push(roll.sustain(t));
    }
    write_npy_u8(&out("keys.npy"), &[n, NUM_KEYS], &keys)?;
    write_npy_u8(&out("velocity.npy"), &[n, NUM_KEYS], &velocity)?;
    write_npy_f32(&out("fingers.npy"), &[n, NUM_KEYS], &fingers)?;
    write_npy_u8(&out("sustain.npy"), &[n], &sustain)?;

    for &l in &args.lookahead {
        let len = PianoRoll::goal_len(l);
        let mut all = vec![0.0_f32; n * len];
        for (t, row) in all.chunks_exact_mut(len).enumerate() {
            roll.fill_goal(t, l, row)?;
        }
        write_npy_f32(&out(&format!("goal_L{l}.npy")), &[n, len], &all)?;
    }
    let mut all = vec![0.0_f32; n * FINGERING_LEN];
    for (t, row) in all.chunks_exact_mut(FINGERING_LEN).enumerate() {
        roll.fill_fingering(t, row)?;
    }
    write_npy_f32(&out("fingering.npy"), &[n, FINGERING_LEN], &all)?;

    let mut notes = String::from("pitch,velocity,start,end,start_tick,end_tick,finger\n");
    for n in &song.notes {
        notes.push_str(&format!(
            "{},{},{:?},{:?},{},{},{}\n",
            n.pitch, n.velocity, n.start, n.end, n.start_tick, n.end_tick, n.finger
        ));
    }
    std::fs::write(out("notes.csv"), notes).context("writing notes.csv")?;
    let mut events = String::from("time,value\n");
    for e in &song.sustain {
        events.push_str(&format!("{:?},{}\n", e.time, e.value));
    }
    std::fs::write(out("sustain_events.csv"), events).context("writing sustain_events.csv")?;

    println!(
        "{}: {} notes, {} sustain events, {} tempo segments, {:.3} s -> {} steps of {} s (fingering: {}){}",
        song.name,
        song.notes.len(),
        song.sustain.len(),
        song.tempo_segments,
        song.total_time,
        n,
        roll.dt(),
        if song.has_fingering() { "yes" } else { "no" },
        if song.dropped_notes > 0 {
            format!(", {} notes outside the 88 keys dropped", song.dropped_notes)
        } else {
            String::new()
        }
    );
    Ok(())
}
