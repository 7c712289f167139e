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

/// Nanoseconds of `CLOCK_REALTIME` (UNIX time), for wall-clock anchors only: never for intervals.
pub fn realtime_unix_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec into the pointer we own.
    unsafe { libc::clock_gettime(libc::CLOCK_REALTIME, &mut ts) };
    (ts.tv_sec.max(0) as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

/// A moment on both clocks: the monotonic time of a run's start and the UNIX time it
/// corresponds to, so monotonic `*_ns` stamps can be placed on the calendar
/// (`realtime = realtime_unix_ns + (t − monotonic_ns)`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct WallClockAnchor {
    /// CLOCK_MONOTONIC, ns.
    pub monotonic_ns: u64,
    /// CLOCK_REALTIME (UNIX time), ns, of the same moment.
    pub realtime_unix_ns: u64,
}

impl WallClockAnchor {
    /// The anchor of the monotonic time `monotonic_ns` (past or near future), read now.
    pub fn of(monotonic_ns: u64) -> Self {
        let (mono_now, real_now) = (now_ns(), realtime_unix_ns());
        let realtime = i128::from(real_now) + i128::from(monotonic_ns) - i128::from(mono_now);
        Self { monotonic_ns, realtime_unix_ns: u64::try_from(realtime.max(0)).unwrap_or(0) }
    }
}

/// `Tue Dec 15 05:23:37 UTC 2026`: a UNIX time in the format of Java's `Date.toString` in UTC
/// (what HdrHistogram's reference log writer puts after StartTime).
pub fn utc_date_string(unix_ns: u64) -> String {
    const DAYS: [&str; 7] = ["Thu", "Fri", "Sat", "Sun", "Mon", "Tue", "Wed"];
    const MONTHS: [&str; 12] = ["Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec"];
    let secs = unix_ns / 1_000_000_000;
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{} {} {:02} {:02}:{:02}:{:02} UTC {year}",
        DAYS[(days.rem_euclid(7)) as usize],
        MONTHS[(month - 1) as usize],
        day,
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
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

    #[test]
    fn utc_dates_and_anchors() {
        assert_eq!(utc_date_string(0), "Thu Jan 01 00:00:00 UTC 1970");
        assert_eq!(utc_date_string(1_781_501_017_000_000_000), "Mon Jun 15 05:23:37 UTC 2026");
        assert_eq!(utc_date_string(951_782_400_000_000_000), "Tue Feb 29 00:00:00 UTC 2000");
        let a = WallClockAnchor::of(now_ns());
        let real = realtime_unix_ns();
        assert!(real.abs_diff(a.realtime_unix_ns) < 1_000_000_000, "{a:?} vs {real}");
    }
}
