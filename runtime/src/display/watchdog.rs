//! The zero-on-silence watchdog every hop downstream of force synthesis runs: a display must
//! never hold a stale force.
//!
//! Pure: arrivals and `now_ns` are passed in. Only a *new* sequence (greater than the last one)
//! feeds the watchdog; duplicates and late, reordered datagrams are counted but do not, so a
//! stuck sender repeating its last frame still trips it. With the default 3 ms timeout and a
//! 1 kHz caller, outputs are zero within 5 ms of the last command.
//!
//! **The device-side rule** (documented in `docs/display-protocol.md`): a device zeroes its
//! actuators if it has not seen a new sequence for N ms, or the fault bit `WATCHDOG_ZEROED`
//! or `SHUTTING_DOWN` is set in the frame it holds.

use super::display_faults;

/// Default silence after which outputs are forced to zero: 3 ms, so that with a 1 kHz caller
/// (≤ 1 ms to notice) and ≤ 1 ms to send, zero reaches the actuator within 5 ms.
pub const DEFAULT_TIMEOUT_NS: u64 = 3_000_000;

/// A sequence this far *below* the last one is not a late datagram but a restarted sender
/// (its counter began again); it is accepted as new.
pub const RESTART_WINDOW: u64 = 1024;

/// What one arrival was.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arrival {
    /// A new sequence; `missed` sequences were skipped since the previous one.
    New { missed: u64 },
    /// The same sequence as the last one.
    Duplicate,
    /// Older than the last one (arrived late); ignored.
    Reordered,
    /// Far below the last one: the sender restarted; accepted as new.
    Restarted,
    /// New, but its stamp is older than `max_stamp_age_ns`: counted, does not feed the watchdog.
    Stale,
}

/// Counts since the watchdog was created.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WatchdogCounts {
    pub arrivals: u64,
    pub new: u64,
    /// Arrivals that skipped at least one sequence.
    pub gaps: u64,
    /// Sequences skipped in total.
    pub missed: u64,
    pub duplicates: u64,
    pub reorders: u64,
    pub restarts: u64,
    pub stale: u64,
    /// Times the watchdog tripped (became zeroed after having been live).
    pub trips: u64,
}

/// The watchdog state machine.
#[derive(Debug, Clone)]
pub struct Watchdog {
    timeout_ns: u64,
    max_stamp_age_ns: Option<u64>,
    last_seq: Option<u64>,
    last_new_ns: Option<u64>,
    zeroed: bool,
    counts: WatchdogCounts,
}

impl Default for Watchdog {
    fn default() -> Self {
        Self::new(DEFAULT_TIMEOUT_NS)
    }
}

impl Watchdog {
    /// A watchdog that trips after `timeout_ns` without a new sequence. It starts zeroed:
    /// nothing has been seen yet.
    pub fn new(timeout_ns: u64) -> Self {
        Self {
            timeout_ns,
            max_stamp_age_ns: None,
            last_seq: None,
            last_new_ns: None,
            zeroed: true,
            counts: Default::default(),
        }
    }

    /// Also treat a new sequence whose `stamp_ns` is older than `max_age_ns` at arrival as stale
    /// (e.g. a backlog drained after a stall). Only for stamps on the same clock as `now_ns`.
    pub fn with_max_stamp_age(mut self, max_age_ns: u64) -> Self {
        self.max_stamp_age_ns = Some(max_age_ns);
        self
    }

    pub fn timeout_ns(&self) -> u64 {
        self.timeout_ns
    }

    /// Records an arrival of sequence `seq` stamped `stamp_ns` (the command's `published_ns`),
    /// seen at `now_ns`.
    pub fn on_arrival(&mut self, now_ns: u64, seq: u64, stamp_ns: u64) -> Arrival {
        self.counts.arrivals += 1;
        let kind = match self.last_seq {
            None => Arrival::New { missed: 0 },
            Some(last) if seq > last => Arrival::New { missed: seq - last - 1 },
            Some(last) if seq == last => Arrival::Duplicate,
            Some(last) if last - seq > RESTART_WINDOW => Arrival::Restarted,
            Some(_) => Arrival::Reordered,
        };
        let fresh = self.max_stamp_age_ns.is_none_or(|age| now_ns.saturating_sub(stamp_ns) <= age);
        let kind = match kind {
            Arrival::New { .. } | Arrival::Restarted if !fresh => {
                // Its sequence is still the newest known, so later duplicates of it count as such.
                self.last_seq = Some(seq);
                Arrival::Stale
            }
            k => k,
        };
        match kind {
            Arrival::New { missed } => {
                self.counts.new += 1;
                if missed > 0 {
                    self.counts.gaps += 1;
                    self.counts.missed += missed;
                }
                self.accept(now_ns, seq);
            }
            Arrival::Restarted => {
                self.counts.restarts += 1;
                self.accept(now_ns, seq);
            }
            Arrival::Duplicate => self.counts.duplicates += 1,
            Arrival::Reordered => self.counts.reorders += 1,
            Arrival::Stale => self.counts.stale += 1,
        }
        kind
    }

    fn accept(&mut self, now_ns: u64, seq: u64) {
        self.last_seq = Some(seq);
        self.last_new_ns = Some(now_ns);
        // A new sequence is the only thing that clears the latch.
        self.zeroed = false;
    }

    /// Whether outputs must be zero at `now_ns`; latches `zeroed` once the timeout passes. Call it
    /// every cycle, arrivals or not. A clock that steps back counts as no time elapsed.
    pub fn must_zero(&mut self, now_ns: u64) -> bool {
        match self.last_new_ns {
            None => self.zeroed = true,
            Some(t) if !self.zeroed && now_ns.saturating_sub(t) > self.timeout_ns => {
                self.zeroed = true;
                self.counts.trips += 1;
            }
            Some(_) => {}
        }
        self.zeroed
    }

    /// `WATCHDOG_ZEROED` while latched, else 0 (as of the last [`Self::must_zero`]).
    pub fn fault_bits(&self) -> u32 {
        if self.zeroed { display_faults::WATCHDOG_ZEROED } else { 0 }
    }

    pub fn last_seq(&self) -> Option<u64> {
        self.last_seq
    }

    /// Nanoseconds since the last new sequence (None before the first).
    pub fn silence_ns(&self, now_ns: u64) -> Option<u64> {
        self.last_new_ns.map(|t| now_ns.saturating_sub(t))
    }

    pub fn counts(&self) -> WatchdogCounts {
        self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn display_watchdog_starts_zeroed_and_goes_live_on_first_sequence() {
        let mut w = Watchdog::default();
        assert!(w.must_zero(0));
        assert_eq!(w.fault_bits(), display_faults::WATCHDOG_ZEROED);
        assert_eq!(w.on_arrival(MS, 10, MS), Arrival::New { missed: 0 });
        assert!(!w.must_zero(MS));
        assert_eq!(w.fault_bits(), 0);
        // The first arrival is not a gap, and the initial zeroed state is not a trip.
        assert_eq!(w.counts().gaps, 0);
        assert_eq!(w.counts().trips, 0);
    }

    #[test]
    fn display_watchdog_trips_after_timeout_and_zero_within_5_ms() {
        let mut w = Watchdog::default();
        for i in 0..5 {
            w.on_arrival(i * MS, i, i * MS);
            assert!(!w.must_zero(i * MS));
        }
        // Last arrival at 4 ms: still live at exactly 3 ms of silence, zero just after.
        assert!(!w.must_zero(7 * MS));
        assert!(w.must_zero(7 * MS + 1));
        assert!(w.must_zero(9 * MS), "zeroed well within 5 ms of the last command");
        assert_eq!(w.counts().trips, 1);
        assert_eq!(w.silence_ns(9 * MS), Some(5 * MS));
        // Latched: more polling does not count more trips.
        assert!(w.must_zero(100 * MS));
        assert_eq!(w.counts().trips, 1);
    }

    #[test]
    fn display_watchdog_duplicates_and_reorders_do_not_feed_it() {
        let mut w = Watchdog::default();
        w.on_arrival(0, 100, 0);
        assert_eq!(w.on_arrival(2 * MS, 100, 2 * MS), Arrival::Duplicate);
        assert_eq!(w.on_arrival(2 * MS, 99, 2 * MS), Arrival::Reordered);
        // A stuck sender repeating seq 100 does not keep outputs alive.
        assert!(w.must_zero(3 * MS + 1));
        assert_eq!(w.on_arrival(4 * MS, 100, 4 * MS), Arrival::Duplicate);
        assert!(w.must_zero(4 * MS), "a duplicate does not clear the latch");
        let c = w.counts();
        assert_eq!((c.arrivals, c.new, c.duplicates, c.reorders), (4, 1, 2, 1));
    }

    #[test]
    fn display_watchdog_counts_gaps_and_recovers_on_new_sequence() {
        let mut w = Watchdog::default();
        w.on_arrival(0, 1, 0);
        assert_eq!(w.on_arrival(MS, 5, MS), Arrival::New { missed: 3 });
        assert!(w.must_zero(10 * MS));
        assert_eq!(w.on_arrival(11 * MS, 6, 11 * MS), Arrival::New { missed: 0 });
        assert!(!w.must_zero(11 * MS));
        assert_eq!(w.fault_bits(), 0);
        let c = w.counts();
        assert_eq!((c.gaps, c.missed, c.trips), (1, 3, 1));
    }

    #[test]
    fn display_watchdog_sender_restart_and_stale_stamps() {
        let mut w = Watchdog::default().with_max_stamp_age(2 * MS);
        w.on_arrival(0, 50_000, 0);
        assert_eq!(w.on_arrival(MS, 3, MS), Arrival::Restarted);
        assert_eq!(w.last_seq(), Some(3));
        // New sequence, but stamped 5 ms ago: a backlog, not a live sender.
        assert_eq!(w.on_arrival(10 * MS, 4, 5 * MS), Arrival::Stale);
        assert!(w.must_zero(10 * MS));
        assert_eq!(w.on_arrival(10 * MS, 5, 10 * MS - MS), Arrival::New { missed: 0 });
        assert!(!w.must_zero(10 * MS));
        assert_eq!((w.counts().restarts, w.counts().stale), (1, 1));
    }

    #[test]
    fn display_watchdog_clock_stepping_back_is_no_elapsed_time() {
        let mut w = Watchdog::default();
        w.on_arrival(10 * MS, 1, 10 * MS);
        assert!(!w.must_zero(5 * MS));
        assert_eq!(w.silence_ns(5 * MS), Some(0));
        // u64::MAX seq and times do not overflow.
        assert_eq!(w.on_arrival(u64::MAX, u64::MAX, 0), Arrival::New { missed: u64::MAX - 2 });
        assert!(!w.must_zero(u64::MAX));
    }
}
