//! The piano profile's own per-step work allocates nothing after set-up (counted with
//! `awm_core::alloc_count`): the world model's input blocks (the duet's two parts OR'ed), the
//! duet's part filter, the ground-truth lookahead and the expansion of a prediction onto the
//! control grid. The graph's own run is the engine's (tract allocates inside it; measured in
//! `onnx/tests/no_alloc.rs`).

use std::sync::Arc;

use awm_core::alloc_count::{CountingAlloc, count};
use awm_ipc::PIANO_ROW;
use awm_tasks::piano::{
    FutureSource, GroundTruthFuture, Hand, PartFilter, expand_future_lagged, or_past_blocks,
    past_blocks,
};

mod piano_common;
use piano_common::roll_of as roll;

#[global_allocator]
static A: CountingAlloc = CountingAlloc;

#[test]
fn the_lookahead_and_the_duets_per_step_work_allocate_nothing() {
    let own = Arc::new(roll(&[(48, 0, 4), (52, 4, 4), (55, 8, 4), (48, 12, 8)]));
    let partner = roll(&[(72, 0, 8), (76, 8, 8), (79, 16, 4)]);
    let (past, k, future, h) = (16, 2, 8, 12);
    let mut input = vec![0f32; past * 88];
    let prob: Vec<f32> = (0..future * 88)
        .map(|i| ((i * 7) % 10) as f32 / 10.0)
        .collect();
    let mut rows = vec![0f32; h * PIANO_ROW];
    let mut filter = PartFilter::new(Hand::Left);
    let mut gt = GroundTruthFuture::new(Arc::clone(&own), h);
    // Set-up done; now the steps, as the loop runs them.
    let ((), n) = count(|| {
        for t in 0..40u64 {
            past_blocks(&partner, t, past, k, &mut input);
            or_past_blocks(&*own, t, past, k, &mut input);
            filter.hear(&*own, &partner, t, t.saturating_sub(1));
            expand_future_lagged(&prob, future, k, 1, &mut rows);
            filter.keep_own(&mut rows);
            gt.fill(t, &mut rows).unwrap();
        }
    });
    assert_eq!(n, 0, "allocations in 40 steps");
    // The work was done: the input holds both parts, the filter has counted them.
    past_blocks(&partner, 10, past, k, &mut input);
    or_past_blocks(&*own, 10, past, k, &mut input);
    // Steps 9 and 10: the partner's E5 (key 55) and the robot's G3 (key 34).
    assert!(input[(past - 1) * 88 + 55] == 1.0 && input[(past - 1) * 88 + 34] == 1.0);
    let (o, p) = filter.means();
    assert!(o < 35.0 && p > 50.0, "{o} {p}");
}
