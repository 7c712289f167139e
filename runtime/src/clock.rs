//! The shared monotonic clock. Every process on one host reads the same `CLOCK_MONOTONIC`, so a
//! timestamp taken in one process can be compared with one taken in another.

use std::time::Duration;

/// Nanoseconds of `CLOCK_MONOTONIC`.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec into the pointer we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until `deadline_ns` on the monotonic clock (absolute, so sleeps never accumulate drift).
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    // EINTR (a signal) ends the sleep early; callers re-check their stop flag and deadline.
    // SAFETY: clock_nanosleep reads the timespec we own; no remaining-time pointer is needed
    // for TIMER_ABSTIME.
    unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut()) };
}

/// Converts a duration to nanoseconds, saturating.
pub fn duration_ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_and_sleep_until_does_not_return_early() {
        let a = now_ns();
        let deadline = a + 2_000_000;
        sleep_until_ns(deadline);
        let b = now_ns();
        assert!(b >= deadline, "woke {} ns early", deadline - b);
    }
}
