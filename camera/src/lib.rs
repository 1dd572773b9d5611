//! awm camera front end.
