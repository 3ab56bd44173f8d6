//! The board's time measured as the daemon runs: each tick's read and write (its round
//! trip) against the servo period, judged per window of about a second. A board that no
//! longer fits (most of a window's ticks waited on it longer than [`FIT_SHARE`] of the
//! period) makes `[driver] slow_link` act: `"slow-down"` lengthens the servo period to the
//! next that fits and divides T_s, from the next sample boundary (bounded by T_s and the
//! stall bound); `"refuse"`, or a board that no period fits, stops safely with the
//! measured figure; `"run"` goes on.
//!
//! Invariant: [`LinkWatch::observe`] neither allocates nor blocks (it runs in the servo
//! tick); a new period is one that divides T_s, so every sample still opens on a tick.

use evompc_drivers::SlowLink;

/// Share of the servo period a tick may spend waiting on the board and still fit (the
/// rest is the law's and the write's): the rule `evompc_drivers::shortest_period` applies
/// to the round trip measured at start, applied again as the board runs.
pub const FIT_SHARE: f64 = 2.0 / 3.0;

/// What the watch says after a tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// Nothing to do.
    Fits,
    /// Lengthen the period to `stride` servo periods from the next sample boundary.
    SlowDown {
        /// The board's mean time over the window (s).
        board_s: f64,
        /// The new stride, in configured servo periods.
        stride: u64,
    },
    /// Stop safely: the board's mean time over the window (s) fits no period allowed.
    Stop {
        /// The board's mean time over the window (s).
        board_s: f64,
    },
}

/// The watch over one run's board.
#[derive(Debug)]
pub struct LinkWatch {
    policy: SlowLink,
    period_ns: i64,
    /// Servo periods per sample: a stride divides it.
    ratio: u64,
    /// The longest stride allowed (the stall bound's, and T_s's).
    max_stride: u64,
    /// Ticks per window at stride 1.
    window: u64,
    stride: u64,
    seen: u64,
    over: u64,
    sum_ns: i64,
}

impl LinkWatch {
    /// A watch for a servo at `period` s, `ratio` periods per sample, that may stretch to
    /// `max_stride` periods; `policy` off (`Run`) watches nothing.
    pub fn new(policy: SlowLink, period: f64, ratio: u64, max_stride: u64) -> Self {
        LinkWatch {
            policy,
            period_ns: (period * 1e9).round() as i64,
            ratio: ratio.max(1),
            max_stride: max_stride.clamp(1, ratio.max(1)),
            window: ((1.0 / period).round() as u64).max(10),
            stride: 1,
            seen: 0,
            over: 0,
            sum_ns: 0,
        }
    }

    /// The stride in force, in configured servo periods.
    pub fn stride(&self) -> u64 {
        self.stride
    }

    /// Takes a stride decided by [`Verdict::SlowDown`] (at a sample boundary).
    pub fn set_stride(&mut self, stride: u64) {
        self.stride = stride.max(1);
        self.seen = 0;
        self.over = 0;
        self.sum_ns = 0;
    }

    /// One tick's time on the board (read and write, ns).
    pub fn observe(&mut self, board_ns: i64) -> Verdict {
        if self.policy == SlowLink::Run {
            return Verdict::Fits;
        }
        let budget = FIT_SHARE * (self.stride as i64 * self.period_ns) as f64;
        self.seen += 1;
        self.sum_ns += board_ns.max(0);
        if board_ns as f64 > budget {
            self.over += 1;
        }
        if self.seen < (self.window / self.stride).max(10) {
            return Verdict::Fits;
        }
        let (over, seen, mean) = (self.over, self.seen, self.sum_ns as f64 / self.seen as f64);
        self.seen = 0;
        self.over = 0;
        self.sum_ns = 0;
        if 2 * over <= seen {
            return Verdict::Fits;
        }
        let board_s = mean * 1e-9;
        if self.policy == SlowLink::Refuse {
            return Verdict::Stop { board_s };
        }
        // The next stride that divides T_s and fits the board's mean time.
        let fits = (self.stride + 1..=self.max_stride)
            .filter(|s| self.ratio % s == 0)
            .find(|&s| mean <= FIT_SHARE * (s as i64 * self.period_ns) as f64);
        match fits {
            Some(stride) => Verdict::SlowDown { board_s, stride },
            None => Verdict::Stop { board_s },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn second(w: &mut LinkWatch, board_ns: i64) -> Verdict {
        let mut last = Verdict::Fits;
        for _ in 0..1000 / w.stride() {
            let v = w.observe(board_ns);
            if v != Verdict::Fits {
                last = v;
            }
        }
        last
    }

    #[test]
    fn a_board_that_fits_is_left_alone() {
        let mut w = LinkWatch::new(SlowLink::SlowDown, 0.001, 20, 10);
        assert_eq!(second(&mut w, 500_000), Verdict::Fits);
    }

    #[test]
    fn a_slow_board_lengthens_the_period_to_the_next_divisor_of_t_s_that_fits() {
        let mut w = LinkWatch::new(SlowLink::SlowDown, 0.001, 20, 10);
        // 1.9 ms: 3 periods would fit at two thirds, but 3 does not divide 20; 4 does.
        match second(&mut w, 1_900_000) {
            Verdict::SlowDown { board_s, stride } => {
                assert!((board_s - 0.0019).abs() < 1e-12, "{board_s}");
                assert_eq!(stride, 4);
            }
            v => panic!("{v:?}"),
        }
        w.set_stride(4);
        assert_eq!(second(&mut w, 1_900_000), Verdict::Fits);
    }

    #[test]
    fn refuse_or_a_board_no_period_fits_stops_with_the_measured_figure() {
        let mut w = LinkWatch::new(SlowLink::Refuse, 0.001, 20, 10);
        assert_eq!(second(&mut w, 2_000_000), Verdict::Stop { board_s: 0.002 });
        // Past the stall bound's 10 periods: no stride fits 12 ms.
        let mut w = LinkWatch::new(SlowLink::SlowDown, 0.001, 20, 10);
        assert_eq!(second(&mut w, 12_000_000), Verdict::Stop { board_s: 0.012 });
        // "run" asks for nothing of the kind.
        let mut w = LinkWatch::new(SlowLink::Run, 0.001, 20, 10);
        assert_eq!(second(&mut w, 12_000_000), Verdict::Fits);
    }

    #[test]
    fn a_few_slow_ticks_are_not_a_slow_board() {
        let mut w = LinkWatch::new(SlowLink::Refuse, 0.001, 20, 10);
        for i in 0..1000 {
            let v = w.observe(if i % 3 == 0 { 5_000_000 } else { 100_000 });
            assert_eq!(v, Verdict::Fits, "tick {i}");
        }
    }
}
