//! awm calibration.
