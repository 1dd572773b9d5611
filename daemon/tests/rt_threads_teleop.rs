//! `rt_threads.rs`'s allocation count in teleop mode (`control.mode = "teleop"`, a stand-in
//! spacenavd): the streamer thread, which then reads the teleop cell and runs
//! `Streamer::cycle_target` with the puck pushed and released, allocates nothing but
//! iceoryx2's one block per send; the loop thread (sensing only) nothing; no inference worker
//! runs.

mod rt_support;

awm_core::c_alloc_interposer!();

#[test]
fn in_teleop_mode_the_streamer_allocates_only_in_iceoryx2_sends() {
    rt_support::teleop_streamer_allocates_only_in_sends("rtthreads-teleop");
}
