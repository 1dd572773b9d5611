//! awm audio front end.
