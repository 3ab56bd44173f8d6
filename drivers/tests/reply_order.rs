//! A reading comes only from the reply to its own query. A scripted board in memory
//! answers in order, like the real one, with a position unique to each feedback query;
//! it holds back the reply to every fifth query of one axis until the next cycle, so the
//! late reply lands in front of everything asked after it. Every reading the driver
//! returns must then be the answer to the query of its own cycle, or the previous
//! reading when the driver says (by its `held` counter) that it kept the period on it.

use std::collections::VecDeque;
use std::io;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use evompc_drivers::odrive::codec::checksum;
use evompc_drivers::odrive::{ChannelMap, Link, OdriveDriver, OdriveOptions};
use evompc_drivers::{Driver, Measurement};

/// Hold back the reply to every `LATE_EVERY`-th feedback query of axis 1.
const LATE_EVERY: u64 = 5;

/// The board's side.
#[derive(Default)]
struct Board {
    /// The cycle the test is in (a held-back reply is released in the next).
    cycle: u64,
    /// Feedback queries received, per axis.
    asked: [u64; 2],
    /// Replies in the order the board produced them, each with the cycle it may leave
    /// in; the head blocks those behind it, as a board that answers in order does.
    queue: VecDeque<(u64, Vec<u8>)>,
    /// Bytes the driver can read now.
    ready: VecDeque<u8>,
}

impl Board {
    fn release(&mut self) {
        while self.queue.front().is_some_and(|(at, _)| *at <= self.cycle) {
            let (_, bytes) = self.queue.pop_front().expect("a head");
            self.ready.extend(bytes);
        }
    }
}

/// The position (turns) the board answers to axis `axis`'s `j`-th feedback query.
fn turns(axis: usize, j: u64) -> f64 {
    j as f64 * 1e-3 + axis as f64 * 0.5
}

fn reply(body: &str) -> Vec<u8> {
    format!("{body}*{}\n", checksum(body.as_bytes())).into_bytes()
}

struct Scripted(Arc<Mutex<Board>>);

impl Link for Scripted {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        let mut b = self.0.lock().expect("the board");
        for line in bytes.split(|&c| c == b'\n').filter(|l| !l.is_empty()) {
            let text = std::str::from_utf8(line).expect("ASCII requests");
            let body = text.rsplit_once('*').map_or(text, |(body, _)| body);
            let now = b.cycle;
            if let Some(axis) = body.strip_prefix("f ") {
                let a: usize = axis.parse().expect("an axis");
                b.asked[a] += 1;
                let j = b.asked[a];
                let late = a == 1 && j.is_multiple_of(LATE_EVERY);
                let r = reply(&format!("{:.6} 0.000000", turns(a, j)));
                b.queue.push_back((if late { now + 1 } else { now }, r));
            } else if body.ends_with(".error") {
                b.queue.push_back((now, reply("0")));
            } else if body.starts_with("r ") {
                b.queue.push_back((now, reply("invalid property")));
            }
            // Commands (c, u, w, sc) have no reply.
        }
        b.release();
        Ok(())
    }

    fn read_some(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let mut b = self.0.lock().expect("the board");
        let n = buf.len().min(b.ready.len());
        for (slot, byte) in buf.iter_mut().zip(b.ready.drain(..n)) {
            *slot = byte;
        }
        drop(b);
        if n == 0 {
            // A serial port's read waits; so does this one, briefly.
            std::thread::sleep(Duration::from_micros(100));
        }
        Ok(n)
    }

    fn set_timeout(&mut self, _t: Duration) -> io::Result<()> {
        Ok(())
    }

    fn discard_input(&mut self) -> io::Result<()> {
        self.0.lock().expect("the board").ready.clear();
        Ok(())
    }
}

#[test]
fn every_reading_is_the_answer_to_its_own_query_or_a_declared_hold() {
    let board = Arc::new(Mutex::new(Board::default()));
    let opts = OdriveOptions {
        port: "scripted".into(),
        baud: 115_200,
        timeout: Duration::from_millis(2),
        coordinates: vec![ChannelMap::direct(1), ChannelMap::direct(0)],
        motor: ChannelMap::direct(0),
        watchdog_timeout: 0.1,
        error_poll_period: 0.05,
        tolerated_timeouts: 100,
        max_angle: 1e4,
        arm_timeout: Duration::from_secs(1),
    };
    let mut driver = OdriveDriver::with_link(Scripted(board.clone()), opts).expect("a driver");
    let mut previous: Option<Measurement> = None;
    let (mut own, mut holds) = (0, 0);
    for cycle in 1..=300u64 {
        {
            let mut b = board.lock().expect("the board");
            b.cycle = cycle;
            b.release();
        }
        let held_before = driver.counters().held;
        let mut m = Measurement::default();
        driver
            .read(cycle as f64 * 1e-3, &mut m)
            .expect("a reading or a hold");
        if driver.counters().held > held_before {
            let p = previous.expect("a hold keeps an earlier reading");
            assert_eq!(
                m.pos, p.pos,
                "cycle {cycle}: a hold must repeat the last reading"
            );
            holds += 1;
            continue;
        }
        let asked = board.lock().expect("the board").asked;
        for (i, axis) in [1usize, 0].into_iter().enumerate() {
            let want = std::f64::consts::TAU * turns(axis, asked[axis]);
            assert!(
                (m.pos[i] - want).abs() < 1e-9,
                "cycle {cycle}: coordinate {i} (axis {axis}) read {} rad, but its own query \
                 (the {}-th) was answered {want} rad: a reply to another query was taken",
                m.pos[i],
                asked[axis]
            );
        }
        own += 1;
        previous = Some(m);
    }
    let c = driver.counters();
    // Not vacuous: late replies happened, were discarded and cost holds.
    assert!(c.timeouts >= 50 && c.late >= 50, "{c:?}");
    assert!(
        holds >= 50 && own >= 150,
        "{holds} holds, {own} own readings"
    );
}
