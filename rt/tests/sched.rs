//! Real-time settings and the period waker on the real clock.
//!
//! Scheduling policy and affinity are per thread, so each test that changes them does so on a
//! thread of its own. `mlockall` is process-wide, so it runs in a child process (this test binary
//! re-executed). Every test passes whether or not the process is privileged: it asserts that the
//! outcome is reported truthfully (applied ⇒ read back; not permitted ⇒ errno EPERM/EACCES and
//! unchanged), never that the privilege exists.

use std::process::Command;
use std::time::Duration;

use awm_core::alloc_count::{CountingAlloc, count};
use awm_core::{MonotonicClock, Timestamp};
use awm_rt::period::{Periodic, WaitClock};
use awm_rt::sched::{
    Outcome, Policy, RtConfig, apply_rt, current_sched, memory_locked_kib, request_cpu_dma_latency,
    request_cpu_dma_latency_at,
};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

fn on_thread<R: Send + 'static>(f: impl FnOnce() -> R + Send + 'static) -> R {
    std::thread::spawn(f).join().unwrap()
}

fn assert_permission_errno(o: &Outcome) {
    if let Outcome::NotPermitted(e) = o {
        assert!(
            matches!(
                e.errno(),
                Some(libc::EPERM) | Some(libc::EACCES) | Some(libc::ENOMEM)
            ),
            "{e}"
        );
        assert!(!e.to_string().is_empty());
    }
}

#[test]
fn config_parses_from_toml_and_rejects_unknown_fields() {
    let cfg: RtConfig = toml::from_str(
        "sched_fifo_priority = 80\nmlockall = true\ncpu_affinity = [1]\n\
         cpu_dma_latency_us = 0\nspin_before_deadline_us = 200\n",
    )
    .unwrap();
    assert_eq!(
        cfg,
        RtConfig {
            sched_fifo_priority: Some(80),
            mlockall: true,
            cpu_affinity: Some(vec![1]),
            cpu_dma_latency_us: Some(0),
            spin_before_deadline_us: 200,
        }
    );
    let empty: RtConfig = toml::from_str("").unwrap();
    assert_eq!(empty, RtConfig::default());
    let err = toml::from_str::<RtConfig>("sched_fifo_prio = 80\n").unwrap_err();
    assert!(err.to_string().contains("sched_fifo_prio"), "{err}");
    let back: RtConfig = serde_json::from_str(&serde_json::to_string(&cfg).unwrap()).unwrap();
    assert_eq!(back, cfg);
}

#[test]
fn nothing_requested_changes_nothing() {
    on_thread(|| {
        let before = current_sched().unwrap();
        let r = apply_rt(&RtConfig::default());
        for (name, o) in r.settings() {
            assert!(matches!(o, Outcome::NotRequested), "{name}: {o}");
        }
        assert!(r.all_applied());
        assert!(r.dma_latency_guard.is_none());
        assert_eq!(current_sched().unwrap(), before);
        println!("{r}");
    });
}

#[test]
fn sched_fifo_is_applied_or_reported_not_permitted() {
    on_thread(|| {
        let before = current_sched().unwrap();
        let r = apply_rt(&RtConfig {
            sched_fifo_priority: Some(10),
            ..RtConfig::default()
        });
        println!("sched_fifo: {}", r.sched_fifo);
        let now = current_sched().unwrap();
        match &r.sched_fifo {
            Outcome::Applied(_) => {
                assert_eq!(now.policy, Policy::Fifo);
                assert_eq!(now.priority, 10);
            }
            Outcome::NotPermitted(_) => {
                assert_permission_errno(&r.sched_fifo);
                assert_eq!(now, before);
            }
            o => panic!("unexpected outcome {o}"),
        }
        assert!(matches!(r.mlockall, Outcome::NotRequested));
    });
}

#[test]
fn invalid_priority_and_cpu_fail_with_a_reason_not_a_panic() {
    on_thread(|| {
        let before = current_sched().unwrap();
        let r = apply_rt(&RtConfig {
            sched_fifo_priority: Some(0),
            cpu_affinity: Some(vec![100_000]),
            ..RtConfig::default()
        });
        assert!(
            matches!(r.sched_fifo, Outcome::Failed(_)),
            "{}",
            r.sched_fifo
        );
        assert!(
            r.sched_fifo.to_string().contains("outside 1..=99"),
            "{}",
            r.sched_fifo
        );
        assert!(
            matches!(r.cpu_affinity, Outcome::Failed(_)),
            "{}",
            r.cpu_affinity
        );
        assert!(!r.all_applied());
        let empty = apply_rt(&RtConfig {
            cpu_affinity: Some(vec![]),
            ..RtConfig::default()
        });
        assert!(empty.cpu_affinity.to_string().contains("empty list"));
        assert_eq!(current_sched().unwrap(), before);
    });
}

#[test]
fn affinity_is_applied_and_read_back() {
    on_thread(|| {
        let allowed = current_sched().unwrap().affinity;
        let cpu = *allowed.last().unwrap();
        let r = apply_rt(&RtConfig {
            cpu_affinity: Some(vec![cpu]),
            ..RtConfig::default()
        });
        println!("cpu_affinity: {}", r.cpu_affinity);
        match &r.cpu_affinity {
            Outcome::Applied(_) => assert_eq!(current_sched().unwrap().affinity, vec![cpu]),
            o => {
                assert_permission_errno(o);
                assert!(matches!(o, Outcome::NotPermitted(_)), "{o}");
            }
        }
    });
}

#[test]
fn dma_latency_request_is_held_while_the_guard_lives() {
    match request_cpu_dma_latency(0) {
        Ok(g) => {
            assert_eq!(g.value_us(), 0);
            // Reading the device gives the current aggregate request (i32, µs).
            let v = std::fs::read("/dev/cpu_dma_latency").unwrap();
            assert_eq!(i32::from_ne_bytes(v[..4].try_into().unwrap()), 0);
            drop(g);
            let v = std::fs::read("/dev/cpu_dma_latency").unwrap();
            println!(
                "after drop: {} µs (0 only if another process holds a request)",
                i32::from_ne_bytes(v[..4].try_into().unwrap())
            );
        }
        Err(e) => println!("cpu_dma_latency not available here: {e}"),
    }
    // A missing device is an error that names the path, not a panic.
    let e = request_cpu_dma_latency_at(std::path::Path::new("/nonexistent/cpu_dma_latency"), 0)
        .unwrap_err();
    assert!(
        e.to_string().contains("/nonexistent/cpu_dma_latency"),
        "{e}"
    );
    assert!(!e.is_permission());
}

const MLOCK_CHILD: &str = "AWM_RT_TEST_MLOCK_CHILD";

#[test]
fn mlockall_in_a_child_process() {
    if std::env::var_os(MLOCK_CHILD).is_some() {
        let r = apply_rt(&RtConfig {
            mlockall: true,
            ..RtConfig::default()
        });
        let locked = memory_locked_kib().unwrap_or(0);
        println!("CHILD mlockall: {} VmLck={locked} kB", r.mlockall);
        match &r.mlockall {
            Outcome::Applied(_) => assert!(locked > 0),
            o => assert_permission_errno(o),
        }
        return;
    }
    let out = Command::new(std::env::current_exe().unwrap())
        .args(["mlockall_in_a_child_process", "--exact", "--nocapture"])
        .env(MLOCK_CHILD, "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    assert!(out.status.success(), "child failed: {stdout}");
    assert!(stdout.contains("CHILD mlockall:"), "{stdout}");
}

#[test]
fn real_clock_never_wakes_before_the_deadline() {
    for spin_us in [0u64, 300] {
        let mut p = Periodic::new(
            MonotonicClock,
            Duration::from_millis(2),
            Duration::from_micros(spin_us),
        )
        .unwrap();
        let mut prev = Timestamp(0);
        for _ in 0..100 {
            let w = p.wait();
            let now = MonotonicClock::now();
            assert!(now >= w.deadline, "woke {now:?} before {:?}", w.deadline);
            assert!(w.woke >= w.deadline);
            assert!(w.deadline > prev);
            prev = w.deadline;
        }
        // Missed periods are possible on a loaded host; they are counted, not asserted away.
        let s = p.lateness().summary();
        assert_eq!(s.count, 100);
        println!(
            "spin {spin_us} µs: {s}, missed {} (informational)",
            p.missed_total()
        );
    }
}

#[test]
fn waiting_allocates_nothing_after_warm_up() {
    let mut p = Periodic::new(
        MonotonicClock,
        Duration::from_millis(1),
        Duration::from_micros(100),
    )
    .unwrap();
    for _ in 0..5 {
        p.wait();
    }
    let (_, allocs) = count(|| {
        for _ in 0..200 {
            std::hint::black_box(p.wait());
        }
        std::hint::black_box(p.lateness().summary());
    });
    assert_eq!(allocs, 0);
}

#[test]
fn real_clock_wait_until_a_past_deadline_returns_at_once() {
    let c = MonotonicClock;
    let past = Timestamp(WaitClock::now(&c).0 - 1_000_000);
    let t0 = MonotonicClock::now();
    c.wait_until(past);
    assert!(MonotonicClock::now().since(t0) < 1_000_000_000);
}
