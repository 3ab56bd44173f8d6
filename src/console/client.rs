//! The console's client side, for `evompc status` and `evompc tune`: one HTTP/1.1
//! request per connection, over TCP or the Unix socket the console may listen on.
//!
//! The requests are fixed and small (`GET /stats`, `GET /config`, `POST /tune`) and the
//! server always closes after one response, so this reads the response to the end; an
//! HTTP client crate would add a TCP-only transport and nothing these need.

use std::io::{Read, Write};
use std::time::Duration;

use super::Listen;

/// A response: its status code and body.
#[derive(Debug)]
pub struct Response {
    /// HTTP status.
    pub status: u16,
    /// Body text.
    pub body: String,
}

/// The address `--connect` names: `host:port`, `http://host:port`, or a socket path.
pub fn parse_address(s: &str) -> Result<Listen, String> {
    use std::net::ToSocketAddrs;
    let s = s.trim();
    let bare = s.strip_prefix("http://").unwrap_or(s).trim_end_matches('/');
    if bare.starts_with('/') || bare.starts_with('.') {
        return Ok(Listen::Unix(bare.into()));
    }
    bare.to_socket_addrs()
        .ok()
        .and_then(|mut a| a.next())
        .map(Listen::Tcp)
        .ok_or_else(|| format!("`{s}`: expected host:port or a Unix socket path"))
}

/// Sends one request with a text body and reads the whole response (at most 16 MiB,
/// within 10 s).
pub fn request(
    to: &Listen,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: &str,
) -> Result<Response, String> {
    // A GET is asked again once if the connection was cut before an answer: the server
    // sheds a connection now and then when it is busy with many streams.
    match request_typed(to, method, path, token, ("text/plain", body)) {
        Err(e) if method == "GET" && e.contains("reset by peer") => {
            std::thread::sleep(Duration::from_millis(50));
            request_typed(to, method, path, token, ("text/plain", body))
        }
        r => r,
    }
}

/// [`request`] with the body's content type (`application/json` for a WebDriver).
pub fn request_typed(
    to: &Listen,
    method: &str,
    path: &str,
    token: Option<&str>,
    (content_type, body): (&str, &str),
) -> Result<Response, String> {
    let timeout = Some(Duration::from_secs(10));
    let auth = token
        .map(|t| format!("Authorization: Bearer {t}\r\n"))
        .unwrap_or_default();
    // The address itself as Host: servers that guard against DNS rebinding (a
    // WebDriver does) accept only that or localhost.
    let host = match to {
        Listen::Tcp(a) => a.to_string(),
        Listen::Unix(_) => "localhost".into(),
    };
    let head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n{auth}\
         Content-Type: {content_type}\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    let fail = |e: std::io::Error| format!("{to}: {e}");
    let raw = match to {
        Listen::Tcp(a) => {
            let mut s =
                std::net::TcpStream::connect_timeout(a, Duration::from_secs(5)).map_err(fail)?;
            s.set_read_timeout(timeout).map_err(fail)?;
            s.write_all(head.as_bytes())
                .and_then(|()| s.write_all(body.as_bytes()))
                .map_err(fail)?;
            read_response(&mut s).map_err(fail)?
        }
        Listen::Unix(p) => {
            let mut s = std::os::unix::net::UnixStream::connect(p).map_err(fail)?;
            s.set_read_timeout(timeout).map_err(fail)?;
            s.write_all(head.as_bytes())
                .and_then(|()| s.write_all(body.as_bytes()))
                .map_err(fail)?;
            read_response(&mut s).map_err(fail)?
        }
    };
    let end = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .ok_or_else(|| format!("{to}: not an HTTP response"))?;
    let head = String::from_utf8_lossy(&raw[..end]).into_owned();
    let body = &raw[end + 4..];
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| format!("{to}: not an HTTP response"))?;
    let chunked = head.lines().any(|l| {
        l.to_ascii_lowercase()
            .starts_with("transfer-encoding: chunked")
    });
    let body = if chunked {
        dechunk(body)
    } else {
        body.to_vec()
    };
    Ok(Response {
        status,
        body: String::from_utf8_lossy(&body).into_owned(),
    })
}

/// The response's bytes: up to its Content-Length when it gives one (a server may keep
/// the connection open regardless of `Connection: close`), else to the end.
fn read_response(s: &mut impl Read) -> std::io::Result<Vec<u8>> {
    let mut raw = Vec::new();
    let mut buf = [0u8; 8192];
    loop {
        let n = s.read(&mut buf)?;
        if n == 0 {
            return Ok(raw);
        }
        raw.extend_from_slice(&buf[..n]);
        if raw.len() > 16 << 20 {
            return Ok(raw);
        }
        let Some(end) = raw.windows(4).position(|w| w == b"\r\n\r\n") else {
            continue;
        };
        let head = String::from_utf8_lossy(&raw[..end]).to_ascii_lowercase();
        let length = head
            .lines()
            .find_map(|l| l.strip_prefix("content-length:"))
            .and_then(|v| v.trim().parse::<usize>().ok());
        if let Some(len) = length {
            if raw.len() >= end + 4 + len {
                raw.truncate(end + 4 + len);
                return Ok(raw);
            }
        }
    }
}

/// A chunked body's data.
fn dechunk(mut s: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    while let Some(eol) = s.windows(2).position(|w| w == b"\r\n") {
        let size = String::from_utf8_lossy(&s[..eol]);
        let Ok(n) = usize::from_str_radix(size.trim(), 16) else {
            break;
        };
        let rest = &s[eol + 2..];
        if n == 0 || rest.len() < n {
            break;
        }
        out.extend_from_slice(&rest[..n]);
        s = rest[n..].strip_prefix(b"\r\n").unwrap_or(&rest[n..]);
    }
    out
}
