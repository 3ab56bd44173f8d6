//! The line protocol on the link: requests staged and sent in one write, replies heard
//! in order and matched to their queries, the fence that resynchronises after a late
//! reply, and the unasked lines skipped and counted.

use std::time::Instant;

use super::codec::{parse_reply, Reply};
use super::*;

impl<L: Link> OdriveDriver<L> {
    pub(super) fn send(&mut self, args: std::fmt::Arguments<'_>) -> Result<(), DriverError> {
        let bytes = self
            .line
            .request(args)
            .map_err(|_| DriverError::new(ErrorKind::Setup, "request too long"))?;
        self.link
            .write_all(bytes)
            .map_err(|e| lost(e, &self.opts.port))
    }

    /// The next complete line from the board, or `None` at `deadline`.
    pub(super) fn next_line(&mut self, deadline: Instant) -> Result<bool, DriverError> {
        loop {
            while self.rx_start < self.rx_end {
                let b = self.rx[self.rx_start];
                self.rx_start += 1;
                if let Some(l) = self.reader.push(b) {
                    self.reply[..l.len()].copy_from_slice(l);
                    self.reply_len = l.len();
                    return Ok(true);
                }
            }
            let n = self
                .link
                .read_some(&mut self.rx)
                .map_err(|e| lost(e, &self.opts.port))?;
            self.rx_start = 0;
            self.rx_end = n;
            // Past the deadline only after a read that found nothing: what already
            // arrived is always taken.
            if n == 0 && Instant::now() >= deadline {
                return Ok(false);
            }
        }
    }

    /// LF, wait, flush: the board answers the empty line with "unknown command", which
    /// the flush discards along with whatever half line was pending. The watchdog is fed
    /// first (`u`, which has no reply): a query that timed out has already cost one
    /// timeout without a command, and the wait must not add a second.
    pub(super) fn resync(&mut self) -> Result<(), DriverError> {
        self.counters.resyncs += 1;
        self.link
            .write_all(b"\n")
            .map_err(|e| lost(e, &self.opts.port))?;
        if self.armed {
            let m = self.opts.motor.axis;
            self.send(format_args!("u {m}"))?;
        }
        std::thread::sleep(self.opts.timeout);
        self.link
            .discard_input()
            .map_err(|e| lost(e, &self.opts.port))?;
        self.reader.reset();
        self.rx_start = 0;
        self.rx_end = 0;
        // Whatever was owed was flushed with the input.
        self.fences = 0;
        Ok(())
    }

    /// Appends a request to the exchange being built.
    pub(super) fn stage(&mut self, args: std::fmt::Arguments<'_>) -> Result<(), DriverError> {
        let bytes = self
            .line
            .request(args)
            .map_err(|_| DriverError::new(ErrorKind::Setup, "request too long"))?;
        let end = self.tx_len + bytes.len();
        if end > TX_BYTES {
            return Err(DriverError::new(ErrorKind::Setup, "exchange too long"));
        }
        self.tx[self.tx_len..end].copy_from_slice(bytes);
        self.tx_len = end;
        Ok(())
    }

    /// Writes the fence after a timeout: replies still owed to earlier queries arrive
    /// before its `invalid property` and are discarded.
    pub(super) fn fence(&mut self) -> Result<(), DriverError> {
        self.counters.resyncs += 1;
        self.tx_len = 0;
        self.stage(format_args!("{FENCE}"))?;
        self.fences += 1;
        self.link
            .write_all(&self.tx[..self.tx_len])
            .map_err(|e| lost(e, &self.opts.port))?;
        self.tx_len = 0;
        Ok(())
    }

    /// Classifies the line just read, keeping the fence and the counters: the payload's
    /// place in `self.reply` if it is the value reply to an outstanding query.
    pub(super) fn hear(&mut self) -> Result<Option<(usize, usize)>, DriverError> {
        match parse_reply(&self.reply[..self.reply_len]) {
            Ok(Reply::Error {
                error: BoardError::InvalidProperty,
                checked: true,
            }) if self.fences > 0 => self.fences -= 1,
            // Owed to a query from before the fence: late, and for nobody now.
            Ok(Reply::Value { checked: true, .. } | Reply::Error { checked: true, .. })
                if self.fences > 0 =>
            {
                self.counters.late += 1
            }
            Ok(Reply::Value {
                text,
                checked: true,
            }) => {
                let start = text.as_ptr() as usize - self.reply.as_ptr() as usize;
                return Ok(Some((start, text.len())));
            }
            Ok(Reply::Error {
                error,
                checked: true,
            }) => {
                self.counters.error_replies += 1;
                return Err(DriverError::with_detail(
                    ErrorKind::BadData,
                    format!("{}: board replied \"{}\"", self.opts.port, error.text()),
                ));
            }
            // Every request is checksummed, so an unchecksummed line is debug output or
            // the error reply of a garbled command: count it, keep waiting.
            Ok(_) => self.counters.stray += 1,
            Err(_) => self.counters.garbage += 1,
        }
        Ok(None)
    }

    /// Writes the `count` staged queries at once and collects their value replies in
    /// order into `self.replies`. A timeout writes a fence and reports `Timeout`.
    pub(super) fn exchange(&mut self, count: usize) -> Result<(), DriverError> {
        self.counters.queries += count as u64;
        let sent = self.link.write_all(&self.tx[..self.tx_len]);
        self.tx_len = 0;
        sent.map_err(|e| lost(e, &self.opts.port))?;
        let deadline = Instant::now() + self.opts.timeout;
        let mut got = 0;
        while got < count {
            if !self.next_line(deadline)? {
                self.counters.timeouts += 1;
                self.fence()?;
                return Err(DriverError::new(
                    ErrorKind::Timeout,
                    "no reply from the board within the timeout",
                ));
            }
            if let Some((start, n)) = self.hear()? {
                self.replies[got][..n].copy_from_slice(&self.reply[start..start + n]);
                self.reply_lens[got] = n;
                got += 1;
            }
        }
        Ok(())
    }

    /// Consumes what has arrived without waiting: late replies and, if it came, the
    /// fence's. True once no fence is outstanding.
    pub(super) fn drain_to_fence(&mut self) -> Result<bool, DriverError> {
        // Reads that return at once: the cycle must not wait here.
        self.link
            .set_timeout(Duration::ZERO)
            .map_err(|e| lost(e, &self.opts.port))?;
        let drained = self.drain_lines();
        self.link
            .set_timeout(self.opts.timeout)
            .map_err(|e| lost(e, &self.opts.port))?;
        drained
    }

    pub(super) fn drain_lines(&mut self) -> Result<bool, DriverError> {
        // While a fence is out every reply is late: `hear` counts them, never returns one.
        while self.fences > 0 && self.next_line(Instant::now())? {
            self.hear()?;
        }
        Ok(self.fences == 0)
    }

    /// The previous sample, for a cycle whose reply is late; `Lost` once the outage has
    /// lasted (tolerated_timeouts + 2) timeouts: one to detect it, the rest for the late
    /// reply and the fence behind it.
    pub(super) fn hold(&mut self, now: f64, out: &mut Measurement) -> Result<(), DriverError> {
        let window = self.opts.timeout * (self.opts.tolerated_timeouts + 2);
        let since = self.outage_since.get_or_insert_with(Instant::now);
        if !self.have_meas || since.elapsed() > window {
            let c = self.counters;
            return Err(DriverError::with_detail(
                ErrorKind::Lost,
                format!(
                    "board on {} stopped replying: no reply for {:.0} ms (timeout {:.0} ms, {} tolerated; {} timeouts, {} late, {} garbage and {} stray lines, {} resyncs so far)",
                    self.opts.port,
                    since.elapsed().as_secs_f64() * 1e3,
                    self.opts.timeout.as_secs_f64() * 1e3,
                    self.opts.tolerated_timeouts,
                    c.timeouts,
                    c.late,
                    c.garbage,
                    c.stray,
                    c.resyncs
                ),
            ));
        }
        self.counters.held += 1;
        *out = self.last_meas;
        out.t = now;
        Ok(())
    }

    /// One query, outside the servo cycle (arming, probing, the fault path); its reply
    /// is left in `self.reply`.
    pub(super) fn query(&mut self, args: std::fmt::Arguments<'_>) -> Result<(), DriverError> {
        self.tx_len = 0;
        self.stage(args)?;
        let what = String::from_utf8_lossy(&self.tx[..self.tx_len.saturating_sub(1)]).into_owned();
        match self.exchange(1) {
            Ok(()) => {
                let n = self.reply_lens[0];
                self.reply[..n].copy_from_slice(&self.replies[0][..n]);
                self.reply_len = n;
                Ok(())
            }
            Err(e) if e.kind() == ErrorKind::Timeout => Err(DriverError::with_detail(
                ErrorKind::Timeout,
                format!(
                    "no reply from the board on {} to \"{what}\" within {:.0} ms",
                    self.opts.port,
                    self.opts.timeout.as_secs_f64() * 1e3
                ),
            )),
            Err(e) => Err(e),
        }
    }

    /// The text of value reply `i` of the last exchange.
    pub(super) fn reply_at(&self, i: usize) -> &str {
        std::str::from_utf8(&self.replies[i][..self.reply_lens[i]]).unwrap_or("")
    }

    pub(super) fn reply_text(&self) -> &str {
        std::str::from_utf8(&self.reply[..self.reply_len]).unwrap_or("")
    }

    pub(super) fn read_property(
        &mut self,
        args: std::fmt::Arguments<'_>,
    ) -> Result<f64, DriverError> {
        self.query(args)?;
        self.reply_text()
            .trim()
            .parse::<f64>()
            .map_err(|_| DriverError::new(ErrorKind::BadData, "property reply is not a number"))
    }
}
