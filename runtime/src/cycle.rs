//! Absolute-deadline cycles for periodic loops (the 1 kHz force loop, the kinematics publisher).
//!
//! Each period ends at `start + n·period`; the loop sleeps until `spin_ns` before the deadline and
//! then spins on the clock, because a plain sleep overshoots by tens of µs on a busy 2-core machine.
//! A tick that starts after its deadline is *late*; a tick whose work ends after the next
//! deadline is an *overrun*. Missed periods are never skipped silently: they are counted.

use crate::clock;

/// Counters of a [`Cycle`].
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct CycleCounts {
    pub ticks: u64,
    /// Ticks that woke more than the lateness tolerance after their deadline.
    pub late: u64,
    /// Ticks whose work was still running at the next deadline.
    pub overruns: u64,
}

/// One wake-up of a [`Cycle`].
#[derive(Debug, Clone, Copy)]
pub struct Tick {
    pub seq: u64,
    pub deadline_ns: u64,
    /// When the loop actually woke.
    pub woke_ns: u64,
}

impl Tick {
    /// How late the wake-up was against its deadline.
    pub fn lateness_ns(&self) -> u64 {
        self.woke_ns.saturating_sub(self.deadline_ns)
    }
}

/// A periodic schedule on absolute deadlines.
#[derive(Debug)]
pub struct Cycle {
    start_ns: u64,
    period_ns: u64,
    spin_ns: u64,
    late_tolerance_ns: u64,
    next_seq: u64,
    counts: CycleCounts,
}

impl Cycle {
    /// A cycle whose tick 0 is due at `start_ns`. `late_tolerance_ns` is the lateness above which a
    /// tick counts as late.
    pub fn new(start_ns: u64, period_ns: u64, spin_ns: u64, late_tolerance_ns: u64) -> Self {
        Self {
            start_ns,
            period_ns: period_ns.max(1),
            spin_ns: spin_ns.min(period_ns),
            late_tolerance_ns,
            next_seq: 0,
            counts: CycleCounts::default(),
        }
    }

    /// Skips the ticks whose deadlines passed before `now_ns`: a service joining a schedule that
    /// is already running (a restart on the run's epoch) starts at the current period instead of
    /// bursting through the missed ones. They are not counted: this process was not there.
    pub fn joined_at(mut self, now_ns: u64) -> Self {
        if now_ns > self.start_ns {
            self.next_seq = (now_ns - self.start_ns).div_ceil(self.period_ns);
        }
        self
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Deadline of tick `seq`.
    pub fn deadline_ns(&self, seq: u64) -> u64 {
        self.start_ns + seq * self.period_ns
    }

    /// Waits for the next deadline (sleep, then spin) and returns the tick.
    pub fn wait_next(&mut self) -> Tick {
        let seq = self.next_seq;
        let deadline_ns = self.deadline_ns(seq);
        let sleep_to = deadline_ns.saturating_sub(self.spin_ns);
        if clock::now_ns() < sleep_to {
            clock::sleep_until_ns(sleep_to);
        }
        let mut woke_ns = clock::now_ns();
        while woke_ns < deadline_ns {
            std::hint::spin_loop();
            woke_ns = clock::now_ns();
        }
        self.next_seq += 1;
        self.counts.ticks += 1;
        if woke_ns - deadline_ns > self.late_tolerance_ns {
            self.counts.late += 1;
        }
        Tick { seq, deadline_ns, woke_ns }
    }

    /// Marks the end of a tick's work at `done_ns`; counts an overrun when it ran into the next period.
    pub fn finish(&mut self, tick: &Tick, done_ns: u64) {
        if done_ns > tick.deadline_ns + self.period_ns {
            self.counts.overruns += 1;
        }
    }

    pub fn counts(&self) -> CycleCounts {
        self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_follow_absolute_deadlines_and_every_tick_is_counted() {
        let start = clock::now_ns() + 1_000_000;
        let mut cycle = Cycle::new(start, 1_000_000, 50_000, 200_000);
        let mut last_deadline = 0;
        for i in 0..20 {
            let tick = cycle.wait_next();
            assert_eq!(tick.seq, i);
            assert_eq!(tick.deadline_ns, start + i * 1_000_000);
            assert!(tick.woke_ns >= tick.deadline_ns);
            assert!(tick.deadline_ns > last_deadline);
            last_deadline = tick.deadline_ns;
            cycle.finish(&tick, clock::now_ns());
        }
        assert_eq!(cycle.counts().ticks, 20);
    }

    #[test]
    fn a_cycle_joined_late_starts_at_the_current_period_without_counting_the_missed_ones() {
        let start = clock::now_ns().saturating_sub(10_500_000);
        let mut cycle = Cycle::new(start, 1_000_000, 0, 200_000).joined_at(start + 10_500_000);
        let tick = cycle.wait_next();
        assert_eq!(tick.seq, 11);
        assert_eq!(tick.deadline_ns, start + 11_000_000);
        assert_eq!(cycle.counts().ticks, 1);
        let ahead = Cycle::new(start + 5_000_000, 1_000_000, 0, 200_000).joined_at(start);
        assert_eq!(ahead.deadline_ns(ahead.next_seq), start + 5_000_000);
    }

    #[test]
    fn a_tick_whose_work_runs_past_the_next_deadline_is_an_overrun() {
        let start = clock::now_ns();
        let mut cycle = Cycle::new(start, 1_000_000, 0, 200_000);
        let tick = cycle.wait_next();
        cycle.finish(&tick, tick.deadline_ns + 2_500_000);
        assert_eq!(cycle.counts().overruns, 1);
        // The next tick's deadline has passed by > tolerance: it is late, not skipped.
        clock::sleep_until_ns(start + 3_000_000);
        let next = cycle.wait_next();
        assert_eq!(next.seq, 1);
        assert_eq!(cycle.counts().late, 1);
    }
}
