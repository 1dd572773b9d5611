//! awm benchmarks: shared statistics.
