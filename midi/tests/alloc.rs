//! The per-step goal-state and fingering fill allocate nothing (the roll is built once, at load).

mod common;

use awm_core::alloc_count;
use awm_midi::{FINGERING_LEN, LoadOptions, PianoRoll, RollConfig, Song, fingering};
use common::repeated_c4_over;

#[global_allocator]
static A: alloc_count::CountingAlloc = alloc_count::CountingAlloc;

#[test]
fn filling_goal_states_and_fingering_does_not_allocate() {
    let bytes = repeated_c4_over(67);
    let mut song = Song::from_bytes("a.mid", &bytes, &LoadOptions::default()).unwrap();
    let text = format!("{}\n0,60,0\n480,60,1\n0,67,8\n", fingering::HEADER);
    fingering::apply(
        &mut song,
        "a.csv",
        &fingering::parse("a.csv", &text).unwrap(),
    )
    .unwrap();
    let roll = PianoRoll::build(&song, &RollConfig::default()).unwrap();
    let mut goal = vec![0.0_f32; PianoRoll::goal_len(10)];
    let mut fingers = [0.0_f32; FINGERING_LEN];
    let mut on = 0.0_f32;
    let (_, n) = alloc_count::count(|| {
        for t in 0..roll.n_steps() {
            roll.fill_goal(t, 10, &mut goal).unwrap();
            roll.fill_fingering(t, &mut fingers).unwrap();
            on += goal.iter().sum::<f32>() + fingers.iter().sum::<f32>();
        }
    });
    assert_eq!(n, 0, "{n} allocations while filling");
    assert!(on > 0.0, "the fills wrote something");
    // The counter does see allocations (the check above can fail).
    let (_, m) = alloc_count::count(|| std::hint::black_box(vec![0_u8; 16]));
    assert!(m >= 1);
}

#[test]
fn the_live_path_allocates_nothing_after_set_up() {
    use awm_midi::{LiveRoll, event_channel};
    let (tx, mut rx) = event_channel(64);
    let mut roll = LiveRoll::new(0.05, 128).unwrap();
    let mut heard = 0_u32;
    let (_, n) = alloc_count::count(|| {
        for step in 0..400_u32 {
            let t = f64::from(step) * 0.05;
            let key = 40 + (step % 20) as u8;
            tx.send_raw(t + 0.01, &[0x90, key, 90]);
            tx.send_raw(t + 0.02, &[0xB0, 64, (step % 2 * 127) as u8]);
            tx.send_raw(t + 0.03, &[0xF8]);
            tx.send_raw(t + 0.04, &[0x80, key, 0]);
            let s = roll.finish_step(&mut rx);
            heard += roll
                .velocities(s)
                .unwrap()
                .iter()
                .map(|&v| u32::from(v > 0))
                .sum::<u32>();
        }
    });
    assert_eq!(n, 0, "{n} allocations in 400 live steps");
    assert_eq!(heard, 400, "one key per step");
}
