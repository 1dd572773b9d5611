//! The RT log ring and its logger thread.

use std::io::Write;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use awm_core::Timestamp;
use awm_core::alloc_count::{CountingAlloc, count};
use awm_rt::rtlog::{Logger, Record, RecordKind, channel};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

fn rec(i: u64) -> Record {
    Record::new(
        Timestamp(1_000 + i),
        RecordKind::Wake,
        i,
        i * 3,
        i as f64 * 0.5,
    )
}

#[test]
fn records_are_small_and_copy() {
    fn is_copy<T: Copy>() {}
    is_copy::<Record>();
    assert!(std::mem::size_of::<Record>() <= 40);
    assert_eq!(std::mem::size_of::<RecordKind>(), 2);
}

#[test]
fn records_arrive_in_order_and_exactly_across_threads() {
    const N: u64 = 200_000;
    let (mut tx, mut rx) = channel::<Record>(64);
    let producer = std::thread::spawn(move || {
        let mut dropped = 0;
        for i in 0..N {
            // Retry on full so that every record must arrive; the ring itself never blocks.
            while !tx.push(rec(i)) {
                dropped += 1;
                std::hint::spin_loop();
            }
        }
        (dropped, tx.dropped())
    });
    let mut next = 0u64;
    while next < N {
        if let Some(r) = rx.pop() {
            assert_eq!(r, rec(next), "record {next}");
            next += 1;
        } else {
            std::hint::spin_loop();
        }
    }
    let (retries, dropped) = producer.join().unwrap();
    assert_eq!(retries, dropped, "each failed push is counted once");
    assert_eq!(rx.pop(), None);
    assert_eq!(rx.written(), N);
}

#[test]
fn overflow_drops_and_counts_and_never_blocks() {
    let (mut tx, mut rx) = channel::<Record>(8);
    assert_eq!(tx.capacity(), 8);
    let accepted: Vec<bool> = (0..20).map(|i| tx.push(rec(i))).collect();
    assert_eq!(accepted.iter().filter(|&&a| a).count(), 8);
    assert!(accepted[..8].iter().all(|&a| a));
    assert_eq!(tx.dropped(), 12);
    assert_eq!(rx.dropped(), 12);
    // The oldest eight survive, in order; room frees up as the reader drains.
    for i in 0..8 {
        assert_eq!(rx.pop(), Some(rec(i)));
    }
    assert_eq!(rx.pop(), None);
    assert!(tx.push(rec(99)));
    assert_eq!(rx.pop(), Some(rec(99)));
    // Capacity rounds up to a power of two.
    assert_eq!(channel::<Record>(5).0.capacity(), 8);
}

#[test]
fn the_write_path_allocates_nothing() {
    let (mut tx, mut rx) = channel::<Record>(256);
    tx.push(rec(0));
    rx.pop();
    let (_, allocs) = count(|| {
        for i in 0..1_000 {
            // Beyond capacity too: the drop-and-count path must not allocate either.
            std::hint::black_box(tx.push(rec(i)));
        }
    });
    assert_eq!(allocs, 0);
    assert_eq!(tx.dropped(), 1_000 - 256);
}

#[test]
fn logger_thread_hands_every_record_to_the_sink() {
    let (mut tx, rx) = channel::<Record>(1024);
    let seen = Arc::new(Mutex::new(Vec::new()));
    let seen2 = seen.clone();
    let logger = Logger::spawn_with_sink(rx, Duration::from_millis(2), move |r: &Record| {
        seen2
            .lock()
            .unwrap()
            .push(format!("{} a={} b={} c={}", r.kind.name(), r.a, r.b, r.c))
    })
    .unwrap();
    for i in 0..500 {
        assert!(tx.push(rec(i)));
        if i % 100 == 0 {
            std::thread::sleep(Duration::from_millis(3));
        }
    }
    let stats = logger.stop();
    assert_eq!(stats.emitted, 500);
    assert_eq!(stats.dropped, 0);
    let seen = seen.lock().unwrap();
    assert_eq!(seen.len(), 500);
    assert_eq!(seen[7], "wake a=7 b=21 c=3.5");
    drop(tx);
}

/// A `tracing` writer into a shared buffer.
#[derive(Clone, Default)]
struct Buf(Arc<Mutex<Vec<u8>>>);

impl Write for Buf {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[test]
fn logger_thread_formats_records_through_tracing_and_reports_drops() {
    let buf = Buf::default();
    let w = buf.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_max_level(tracing::Level::DEBUG)
        .with_ansi(false)
        .with_writer(move || w.clone())
        .finish();
    let (mut tx, rx) = channel::<Record>(4);
    tx.push(Record::new(
        Timestamp(2_500_000_000),
        RecordKind::MissedPeriods,
        42,
        3,
        0.0,
    ));
    tx.push(Record::new(
        Timestamp(2_600_000_000),
        RecordKind::Value,
        7,
        0,
        1.25,
    ));
    for i in 0..10 {
        tx.push(rec(i)); // the ring holds 4: eight of these are dropped
    }
    assert_eq!(tx.dropped(), 8);
    // The logger inherits the dispatcher that is the default where it is spawned.
    let logger = tracing::subscriber::with_default(subscriber, || {
        Logger::spawn(rx, Duration::from_millis(1)).unwrap()
    });
    drop(tx);
    let stats = logger.stop();
    assert_eq!(stats.emitted, 4, "{stats:?}");
    assert_eq!(stats.dropped, 8, "{stats:?}");
    let text = String::from_utf8(buf.0.lock().unwrap().clone()).unwrap();
    println!("{text}");
    assert!(text.contains("WARN"), "{text}");
    assert!(text.contains("kind=\"missed_periods\" a=42 b=3"), "{text}");
    assert!(text.contains("ts_s=2.5"), "{text}");
    assert!(text.contains("kind=\"value\" a=7 b=0 c=1.25"), "{text}");
    assert!(
        text.contains("rt log ring full: records dropped new=8 total=8"),
        "{text}"
    );
    assert!(text.contains("awm::rt"), "{text}");
}
