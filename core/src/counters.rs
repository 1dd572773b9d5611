//! Shared counters with a plain snapshot, declared once: [`counters!`](crate::counters).
//!
//! A real-time thread counts what happens to it (chunks taken, frames dropped, errors) in atomics
//! that a supervisor reads; the supervisor wants the values as a plain `Copy` struct it can keep,
//! compare with the previous one and print. The macro writes both structs from one field list:
//!
//! ```
//! awm_core::counters! {
//!     /// What the reader saw (shared with the supervisor).
//!     pub struct ReaderStats {
//!         /// Chunks read.
//!         pub chunks: u64,
//!         /// Chunks refused.
//!         pub refused: u64,
//!         /// Reading now.
//!         pub reading: bool,
//!     }
//!     /// A snapshot of [`ReaderStats`].
//!     pub struct ReaderCounts;
//! }
//!
//! use std::sync::atomic::Ordering;
//! let stats = ReaderStats::default();
//! stats.chunks.fetch_add(2, Ordering::Relaxed);
//! stats.reading.store(true, Ordering::Relaxed);
//! let now: ReaderCounts = stats.counts();
//! assert_eq!((now.chunks, now.refused, now.reading), (2, 0, true));
//! assert_eq!(now.to_string(), "chunks=2 refused=0 reading=true");
//! ```
//!
//! * The shared struct (`#[derive(Debug, Default)]`) has one atomic per field: `u64` fields are
//!   [`AtomicU64`](std::sync::atomic::AtomicU64), `bool` fields
//!   [`AtomicBool`](std::sync::atomic::AtomicBool), with the visibility and documentation given.
//!   Writers use the atomics directly (`fetch_add` / `store`, `Relaxed`): no allocation, no lock.
//! * The snapshot struct (`#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]`) has the same
//!   fields as plain public values, documented alike.
//! * `counts(&self)` on the shared struct loads every field (`Relaxed`: each value is one the
//!   writer stored, the set is not taken at one instant). It allocates nothing either.
//! * `Display` on the snapshot prints `name=value` for every field, in order, space-separated.

/// Declares a struct of shared atomic counters and its plain snapshot; see [the module
/// documentation](crate::counters).
#[macro_export]
macro_rules! counters {
    (
        $(#[$smeta:meta])*
        $svis:vis struct $Stats:ident {
            $(
                $(#[$fmeta:meta])*
                $fvis:vis $field:ident : $ty:ident
            ),* $(,)?
        }
        $(#[$cmeta:meta])*
        $cvis:vis struct $Counts:ident;
    ) => {
        $(#[$smeta])*
        #[derive(Debug, Default)]
        $svis struct $Stats {
            $(
                $(#[$fmeta])*
                $fvis $field: $crate::__counter_atomic!($ty),
            )*
        }

        $(#[$cmeta])*
        #[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
        $cvis struct $Counts {
            $(
                $(#[$fmeta])*
                pub $field: $ty,
            )*
        }

        impl $Stats {
            /// The counters now.
            pub fn counts(&self) -> $Counts {
                $Counts {
                    $(
                        $field: self.$field.load(::core::sync::atomic::Ordering::Relaxed),
                    )*
                }
            }
        }

        impl ::core::fmt::Display for $Counts {
            fn fmt(&self, f: &mut ::core::fmt::Formatter<'_>) -> ::core::fmt::Result {
                let mut first = true;
                $(
                    if !::core::mem::take(&mut first) {
                        f.write_str(" ")?;
                    }
                    write!(f, "{}={}", stringify!($field), self.$field)?;
                )*
                let _ = first;
                Ok(())
            }
        }
    };
}

/// The atomic that holds a counter field of type `u64` or `bool` (for [`counters!`](crate::counters)).
#[doc(hidden)]
#[macro_export]
macro_rules! __counter_atomic {
    (u64) => {
        ::core::sync::atomic::AtomicU64
    };
    (bool) => {
        ::core::sync::atomic::AtomicBool
    };
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::sync::atomic::Ordering;

    crate::counters! {
        /// Test counters.
        struct Stats {
            /// A.
            pub a: u64,
            /// B.
            pub b_count: u64,
            /// On.
            pub on: bool,
        }
        /// Their snapshot.
        struct Counts;
    }

    crate::counters! {
        struct One {
            only: u64
        }
        struct OneCounts;
    }

    #[test]
    fn a_snapshot_holds_what_the_writers_added() {
        let s = Arc::new(Stats::default());
        assert_eq!(s.counts(), Counts::default());
        let writers: Vec<_> = (0..4)
            .map(|_| {
                let s = s.clone();
                std::thread::spawn(move || {
                    for _ in 0..1000 {
                        s.a.fetch_add(1, Ordering::Relaxed);
                    }
                    s.b_count.fetch_add(3, Ordering::Relaxed);
                })
            })
            .collect();
        for w in writers {
            w.join().unwrap();
        }
        s.on.store(true, Ordering::Relaxed);
        let c = s.counts();
        assert_eq!(
            c,
            Counts {
                a: 4000,
                b_count: 12,
                on: true
            }
        );
        // A snapshot is a copy: later writes do not change it.
        s.a.fetch_add(1, Ordering::Relaxed);
        assert_eq!(c.a, 4000);
        assert_eq!(s.counts().a, 4001);
    }

    #[test]
    fn display_names_every_field_in_order() {
        let s = Stats::default();
        s.a.fetch_add(7, Ordering::Relaxed);
        assert_eq!(s.counts().to_string(), "a=7 b_count=0 on=false");
        let one = One::default();
        one.only.fetch_add(1, Ordering::Relaxed);
        assert_eq!(one.counts().to_string(), "only=1");
    }
}
