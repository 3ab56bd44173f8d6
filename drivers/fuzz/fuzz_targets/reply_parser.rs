//! Fuzzes the ODrive line reader and reply parser: no input may panic them, and every
//! line they hand out is at most 255 bytes.
#![no_main]

use evompc_drivers::odrive::codec::{parse_feedback, parse_reply, LineReader, Reply, MAX_LINE};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut reader = LineReader::default();
    for &b in data {
        if let Some(line) = reader.push(b) {
            assert!(line.len() <= MAX_LINE);
            if let Ok(Reply::Value { text, .. }) = parse_reply(line) {
                let _ = parse_feedback(text);
            }
        }
    }
    let _ = parse_reply(data);
});
