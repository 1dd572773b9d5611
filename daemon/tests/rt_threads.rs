//! The real-time guarantee of `awmd`'s threads, counted in the running daemon: after warm-up
//! the control-loop thread (`awm-loop`: sensing, window snapshot, deadline, chunk handoff,
//! telemetry reports) and the streamer thread (`awm-streamer`: chunk handoff, ensembling,
//! ruckig's C++, every iceoryx2 send and receive) make no heap allocation at all — C, C++ and
//! Rust, counted by the `malloc` interposer of `awm_core::c_alloc` for the whole process — while
//! the inference worker (`awm-infer`) allocates inside the engine's runs, which shows the
//! counter sees the daemon's threads. One exception, pinned exactly: iceoryx2 0.10 allocates one
//! 48-byte block per message sent (see the test).
//!
//! The daemon runs in this process (`awm_daemon::run::run`, stopped by SIGTERM to the process),
//! on the bundled default config (WAV microphone, synthetic camera, the realtime models on
//! tract), with its own iceoryx2 root; this test publishes ArmState (the streamer receives it)
//! and reads the telemetry. The one test of this binary: the counters are process-wide.

//!
//! `rt_threads_audio.rs` runs the same with `control.trigger = "audio"`.

mod rt_support;

awm_core::c_alloc_interposer!();

#[test]
fn the_loop_thread_allocates_nothing_and_the_streamer_only_in_iceoryx2_sends() {
    rt_support::loop_allocates_nothing_and_streamer_only_in_sends("rtthreads", str::to_owned);
}
