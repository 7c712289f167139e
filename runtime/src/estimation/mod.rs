//! Contact-conditional force estimation (pure: no I/O, no clock reads).
