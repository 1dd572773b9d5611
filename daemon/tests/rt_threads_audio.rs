//! `rt_threads.rs`'s allocation count with `control.trigger = "audio"`: the loop thread, which
//! then polls the spectrogram window between deadlines and starts ticks early, still makes no
//! heap allocation after warm-up, and the streamer none but iceoryx2's one per send.

mod rt_support;

awm_core::c_alloc_interposer!();

#[test]
fn with_the_audio_trigger_the_loop_thread_still_allocates_nothing() {
    rt_support::loop_allocates_nothing_and_streamer_only_in_sends("rtthreads-audio", |t| {
        let edited = t.replace("period_ms = 50\n", "period_ms = 50\ntrigger = \"audio\"\n");
        assert_ne!(edited, t, "the default config has no `period_ms = 50` line");
        edited
    });
}
