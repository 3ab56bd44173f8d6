//! The ODrive ASCII line codec (shared/spec/odrive-ascii.md): checksummed request lines,
//! reply lines split out of arbitrary read chunks, and reply classification.
//!
//! Invariant: nothing here allocates or panics, whatever bytes arrive (a property test and
//! a fuzz target check the parser); over-long lines are discarded up to the next
//! terminator, exactly as the board does.

use std::io::Write;

/// Longest line either side accepts; longer lines are discarded.
pub const MAX_LINE: usize = 255;

/// The checksum: XOR of every byte of the body.
pub fn checksum(body: &[u8]) -> u8 {
    body.iter().fold(0, |a, b| a ^ b)
}

/// A request line under construction, on the stack.
#[derive(Clone)]
pub struct Line {
    buf: [u8; MAX_LINE + 8],
    len: usize,
}

impl Default for Line {
    fn default() -> Self {
        Line {
            buf: [0; MAX_LINE + 8],
            len: 0,
        }
    }
}

/// The request did not fit in one line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("request longer than {MAX_LINE} bytes")]
pub struct LineTooLong;

impl Line {
    /// Builds `BODY*CKS\n` from formatting arguments, without allocating.
    pub fn request(&mut self, args: std::fmt::Arguments<'_>) -> Result<&[u8], LineTooLong> {
        let mut cur = std::io::Cursor::new(&mut self.buf[..MAX_LINE]);
        cur.write_fmt(args).map_err(|_| LineTooLong)?;
        let body_len = cur.position() as usize;
        let cks = checksum(&self.buf[..body_len]);
        let mut cur = std::io::Cursor::new(&mut self.buf[body_len..]);
        // LF only: the board also ends lines on CR, and CR LF would read as two lines.
        writeln!(cur, "*{cks}").map_err(|_| LineTooLong)?;
        self.len = body_len + cur.position() as usize;
        Ok(&self.buf[..self.len])
    }
}

/// Splits a byte stream into lines at CR, LF (and the board's "!"), keeping at most one
/// partial line between reads.
#[derive(Clone)]
pub struct LineReader {
    buf: [u8; MAX_LINE + 1],
    len: usize,
    overlong: bool,
    /// Lines discarded for being longer than [`MAX_LINE`].
    pub discarded: u64,
}

impl Default for LineReader {
    fn default() -> Self {
        LineReader {
            buf: [0; MAX_LINE + 1],
            len: 0,
            overlong: false,
            discarded: 0,
        }
    }
}

impl LineReader {
    /// Feeds bytes; calls `on_line` for every complete, non-empty line (terminator
    /// excluded). Returns how many bytes were consumed (always all of them).
    pub fn feed(&mut self, bytes: &[u8], mut on_line: impl FnMut(&[u8])) -> usize {
        for &b in bytes {
            if let Some(line) = self.push(b) {
                on_line(line);
            }
        }
        bytes.len()
    }

    /// Feeds one byte; returns the completed line when `b` ends a non-empty one.
    pub fn push(&mut self, b: u8) -> Option<&[u8]> {
        if b == b'\r' || b == b'\n' {
            let done = if self.overlong {
                self.overlong = false;
                self.discarded += 1;
                None
            } else if self.len > 0 {
                Some(self.len)
            } else {
                None
            };
            self.len = 0;
            return done.map(|n| &self.buf[..n]);
        }
        if self.overlong {
            // Discarding up to the next terminator.
        } else if self.len >= MAX_LINE {
            self.overlong = true;
            self.len = 0;
        } else {
            self.buf[self.len] = b;
            self.len += 1;
        }
        None
    }

    /// Forgets any partial line (after a resynchronisation).
    pub fn reset(&mut self) {
        self.len = 0;
        self.overlong = false;
    }
}

/// The error replies of the protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoardError {
    /// `invalid command format`: too few arguments.
    InvalidFormat,
    /// `invalid motor N`.
    InvalidMotor,
    /// `unknown command` (also the answer to an empty line).
    UnknownCommand,
    /// `invalid property`.
    InvalidProperty,
    /// `not implemented`.
    NotImplemented,
}

impl BoardError {
    /// The reply text.
    pub fn text(self) -> &'static str {
        match self {
            BoardError::InvalidFormat => "invalid command format",
            BoardError::InvalidMotor => "invalid motor",
            BoardError::UnknownCommand => "unknown command",
            BoardError::InvalidProperty => "invalid property",
            BoardError::NotImplemented => "not implemented",
        }
    }
}

/// A classified reply line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reply<'a> {
    /// A value line (`POS VEL`, a property value); `checked` if it carried a valid checksum.
    Value {
        /// The payload text.
        text: &'a str,
        /// Whether a valid checksum was present.
        checked: bool,
    },
    /// An error reply.
    Error {
        /// The board's error, as the spec names it.
        error: BoardError,
        /// Whether a valid checksum was present.
        checked: bool,
    },
}

/// A line that is not a reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ReplyError {
    /// The checksum does not match the payload.
    #[error("bad checksum")]
    BadChecksum,
    /// Not text.
    #[error("not ASCII text")]
    NotText,
    /// A `*` without a decimal checksum after it.
    #[error("malformed checksum")]
    MalformedChecksum,
}

/// Splits `PAYLOAD[*CKS]`, verifies the checksum and classifies the payload.
pub fn parse_reply(line: &[u8]) -> Result<Reply<'_>, ReplyError> {
    let (payload, checked) = match line.iter().rposition(|&b| b == b'*') {
        Some(star) => {
            let digits = &line[star + 1..];
            if digits.is_empty() || digits.len() > 3 || !digits.iter().all(u8::is_ascii_digit) {
                return Err(ReplyError::MalformedChecksum);
            }
            let value: u32 = digits.iter().fold(0, |a, d| a * 10 + u32::from(d - b'0'));
            if value != u32::from(checksum(&line[..star])) {
                return Err(ReplyError::BadChecksum);
            }
            (&line[..star], true)
        }
        None => (line, false),
    };
    if !payload
        .iter()
        .all(|b| b.is_ascii() && !b.is_ascii_control())
    {
        return Err(ReplyError::NotText);
    }
    let text = std::str::from_utf8(payload)
        .map_err(|_| ReplyError::NotText)?
        .trim();
    let error = if text == "invalid command format" {
        Some(BoardError::InvalidFormat)
    } else if text.starts_with("invalid motor") {
        Some(BoardError::InvalidMotor)
    } else if text == "unknown command" {
        Some(BoardError::UnknownCommand)
    } else if text == "invalid property" {
        Some(BoardError::InvalidProperty)
    } else if text == "not implemented" {
        Some(BoardError::NotImplemented)
    } else {
        None
    };
    Ok(match error {
        Some(error) => Reply::Error { error, checked },
        None => Reply::Value { text, checked },
    })
}

/// Parses `POS VEL` (two floats).
pub fn parse_feedback(text: &str) -> Option<(f64, f64)> {
    let mut it = text.split_ascii_whitespace();
    let pos = it.next()?.parse().ok()?;
    let vel = it.next()?.parse().ok()?;
    if it.next().is_some() {
        return None;
    }
    Some((pos, vel))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn lines(chunks: &[&[u8]]) -> (Vec<Vec<u8>>, u64) {
        let mut r = LineReader::default();
        let mut out = Vec::new();
        for c in chunks {
            r.feed(c, |l| out.push(l.to_vec()));
        }
        (out, r.discarded)
    }

    #[test]
    fn checksums_of_the_spec_examples() {
        let mut l = Line::default();
        assert_eq!(l.request(format_args!("f 0")).unwrap(), b"f 0*118\n");
        assert_eq!(
            l.request(format_args!("c 0 {:.6}", 0.25)).unwrap(),
            b"c 0 0.250000*74\n"
        );
        assert_eq!(
            l.request(format_args!("w axis0.requested_state 8"))
                .unwrap(),
            b"w axis0.requested_state 8*10\n"
        );
        assert_eq!(checksum(b"0.500000 -1.250000"), 14);
    }

    #[test]
    fn replies_are_verified_and_classified() {
        assert_eq!(
            parse_reply(b"0.500000 -1.250000*14"),
            Ok(Reply::Value {
                text: "0.500000 -1.250000",
                checked: true
            })
        );
        assert_eq!(parse_feedback("0.500000 -1.250000"), Some((0.5, -1.25)));
        assert_eq!(
            parse_reply(b"0.500000 -1.250000*15"),
            Err(ReplyError::BadChecksum)
        );
        assert_eq!(parse_reply(b"0.5*x"), Err(ReplyError::MalformedChecksum));
        for (text, e) in [
            ("invalid command format", BoardError::InvalidFormat),
            ("invalid motor 2", BoardError::InvalidMotor),
            ("unknown command", BoardError::UnknownCommand),
            ("invalid property", BoardError::InvalidProperty),
            ("not implemented", BoardError::NotImplemented),
        ] {
            assert_eq!(
                parse_reply(text.as_bytes()),
                Ok(Reply::Error {
                    error: e,
                    checked: false
                })
            );
            let with = format!("{text}*{}", checksum(text.as_bytes()));
            assert_eq!(
                parse_reply(with.as_bytes()),
                Ok(Reply::Error {
                    error: e,
                    checked: true
                })
            );
        }
        assert_eq!(parse_reply(b"\x01\x02"), Err(ReplyError::NotText));
        assert_eq!(parse_feedback("1.0"), None);
        assert_eq!(parse_feedback("1.0 2.0 3.0"), None);
        assert_eq!(
            parse_feedback("nan nan").map(|(p, _)| p.is_nan()),
            Some(true)
        );
    }

    #[test]
    fn empty_lines_split_and_merged_reads() {
        // CR LF produces no empty line; a reply split over reads is reassembled; two
        // replies in one read come out as two lines.
        let (l, _) = lines(&[b"0.5 1.0", b"*", b"4\r", b"\n\r\n1 2*", b"50\r\n3 4*54\r\n"]);
        assert_eq!(
            l,
            vec![
                b"0.5 1.0*4".to_vec(),
                b"1 2*50".to_vec(),
                b"3 4*54".to_vec()
            ]
        );
    }

    #[test]
    fn lines_over_255_bytes_are_discarded_to_the_terminator() {
        let long = vec![b'7'; 300];
        let (l, discarded) = lines(&[&long, b"\r\nok\r\n"]);
        assert_eq!(l, vec![b"ok".to_vec()]);
        assert_eq!(discarded, 1);
        let exact = vec![b'7'; MAX_LINE];
        let (l, discarded) = lines(&[&exact, b"\n"]);
        assert_eq!((l.len(), discarded), (1, 0));
    }

    #[test]
    fn requests_too_long_are_refused() {
        let mut l = Line::default();
        let long = "x".repeat(300);
        assert_eq!(l.request(format_args!("{long}")), Err(LineTooLong));
    }

    proptest! {
        #[test]
        fn no_byte_sequence_panics_the_reader_or_the_parser(chunks in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..400), 0..8)) {
            let mut r = LineReader::default();
            for c in &chunks {
                r.feed(c, |line| {
                    assert!(line.len() <= MAX_LINE);
                    if let Ok(Reply::Value { text, .. }) = parse_reply(line) {
                        let _ = parse_feedback(text);
                    }
                });
            }
        }
    }
}
