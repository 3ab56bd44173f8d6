//! One client connection: the listener and stream kinds, the request read within its
//! caps (head, body, time), and the response written without blocking.

use super::routes::answer;
use super::{
    Arc, AsRawFd, Context, ErrorKind, Instant, RawFd, Read, Receiver, TcpListener, UnixListener,
    Write, MAX_BODY, MAX_HEAD,
};

pub(super) enum Listener {
    Tcp(TcpListener),
    Unix(UnixListener),
}

impl Listener {
    pub(super) fn fd(&self) -> RawFd {
        match self {
            Listener::Tcp(l) => l.as_raw_fd(),
            Listener::Unix(l) => l.as_raw_fd(),
        }
    }

    pub(super) fn accept(&self) -> std::io::Result<Stream> {
        match self {
            Listener::Tcp(l) => l.accept().map(|(s, _)| Stream::Tcp(s)),
            Listener::Unix(l) => l.accept().map(|(s, _)| Stream::Unix(s)),
        }
    }
}

pub(super) enum Stream {
    Tcp(std::net::TcpStream),
    Unix(std::os::unix::net::UnixStream),
}

impl Stream {
    pub(super) fn fd(&self) -> RawFd {
        match self {
            Stream::Tcp(s) => s.as_raw_fd(),
            Stream::Unix(s) => s.as_raw_fd(),
        }
    }
    pub(super) fn set_nonblocking(&self) -> std::io::Result<()> {
        match self {
            Stream::Tcp(s) => s.set_nonblocking(true),
            Stream::Unix(s) => s.set_nonblocking(true),
        }
    }
    pub(super) fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        match self {
            Stream::Tcp(s) => s.read(buf),
            Stream::Unix(s) => s.read(buf),
        }
    }
    pub(super) fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self {
            Stream::Tcp(s) => s.write(buf),
            Stream::Unix(s) => s.write(buf),
        }
    }
    pub(super) fn shutdown_write(&self) {
        let _ = match self {
            Stream::Tcp(s) => s.shutdown(std::net::Shutdown::Write),
            Stream::Unix(s) => s.shutdown(std::net::Shutdown::Write),
        };
    }
}

/// Where a connection is.
pub(super) enum Phase {
    /// Gathering the request.
    Reading,
    /// Sending a response, then closing.
    Writing,
    /// The response is out and our side shut: what the client still sends (the rest of
    /// an oversized request) is read and discarded until it closes, so that closing
    /// with unread data does not reset the connection before the client read the answer.
    Lingering { since: Instant },
    /// An event stream: messages from the hub, batched.
    Streaming {
        rx: Receiver<Arc<str>>,
        batch_from: Option<Instant>,
    },
}

pub(super) struct Conn {
    pub(super) stream: Stream,
    pub(super) phase: Phase,
    pub(super) input: Vec<u8>,
    pub(super) output: Vec<u8>,
    /// A static body sent after `output` (the page, uPlot).
    pub(super) body: &'static [u8],
    pub(super) sent: usize,
    pub(super) opened: Instant,
    /// Last time the client took bytes (or the connection opened).
    pub(super) progress: Instant,
    pub(super) closed: bool,
    /// Who it is, for the tuning's rate limit.
    pub(super) client: super::limit::Client,
}

impl Conn {
    pub(super) fn new(stream: Stream) -> Self {
        let now = Instant::now();
        let client = match &stream {
            Stream::Tcp(s) => s.peer_addr().ok().map(|a| a.ip()),
            Stream::Unix(_) => None,
        };
        Conn {
            client,
            stream,
            phase: Phase::Reading,
            input: Vec::new(),
            output: Vec::new(),
            body: &[],
            sent: 0,
            opened: now,
            progress: now,
            closed: false,
        }
    }

    pub(super) fn pending(&self) -> usize {
        self.output.len() + self.body.len() - self.sent
    }

    pub(super) fn respond(&mut self, code: u16, content_type: &str, body: &[u8]) {
        self.head(code, content_type, body.len(), &[]);
        self.output.extend_from_slice(body);
        self.phase = Phase::Writing;
    }

    pub(super) fn respond_static(&mut self, content_type: &str, body: &'static str) {
        self.head(200, content_type, body.len(), &[]);
        self.body = body.as_bytes();
        self.phase = Phase::Writing;
    }

    pub(super) fn head(&mut self, code: u16, content_type: &str, len: usize, extra: &[&str]) {
        use std::fmt::Write as _;
        let mut h = String::with_capacity(160);
        let _ = write!(
            h,
            "HTTP/1.1 {code} {}\r\nContent-Type: {content_type}\r\nContent-Length: {len}\r\n\
             Cache-Control: no-store\r\nConnection: close\r\n",
            reason(code)
        );
        for e in extra {
            h.push_str(e);
            h.push_str("\r\n");
        }
        h.push_str("\r\n");
        self.output.clear();
        self.sent = 0;
        self.output.extend_from_slice(h.as_bytes());
    }

    pub(super) fn text(&mut self, code: u16, body: &str) {
        self.respond(code, "text/plain; charset=utf-8", body.as_bytes());
    }

    pub(super) fn json(&mut self, code: u16, v: &serde_json::Value) {
        let body = serde_json::to_string_pretty(v).unwrap_or_default();
        self.respond(code, "application/json", body.as_bytes());
    }

    /// Writes what it can without blocking.
    pub(super) fn flush(&mut self) {
        while self.pending() > 0 {
            let chunk = if self.sent < self.output.len() {
                &self.output[self.sent..]
            } else {
                &self.body[self.sent - self.output.len()..]
            };
            match self.stream.write(chunk) {
                Ok(0) => {
                    self.closed = true;
                    return;
                }
                Ok(n) => {
                    self.sent += n;
                    self.progress = Instant::now();
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => return,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(_) => {
                    self.closed = true;
                    return;
                }
            }
        }
        match self.phase {
            Phase::Writing => {
                self.stream.shutdown_write();
                self.input = Vec::new();
                self.phase = Phase::Lingering {
                    since: Instant::now(),
                };
            }
            Phase::Lingering { .. } => {}
            _ => {
                self.output.clear();
                self.body = &[];
                self.sent = 0;
            }
        }
    }
}

pub(super) fn reason(code: u16) -> &'static str {
    match code {
        200 => "OK",
        400 => "Bad Request",
        401 => "Unauthorized",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        409 => "Conflict",
        411 => "Length Required",
        413 => "Content Too Large",
        429 => "Too Many Requests",
        431 => "Request Header Fields Too Large",
        500 => "Internal Server Error",
        501 => "Not Implemented",
        503 => "Service Unavailable",
        _ => "",
    }
}

/// Reads what the socket has without blocking, kept in `c.input` (up to the largest
/// request) if `keep`, else dropped; `false` once the peer closed or failed (the
/// connection is then marked closed).
pub(super) fn read_available(c: &mut Conn, keep: bool) -> bool {
    let mut buf = [0u8; 8192];
    loop {
        match c.stream.read(&mut buf) {
            Ok(0) => {
                c.closed = true;
                return false;
            }
            Ok(n) if keep => {
                c.input.extend_from_slice(&buf[..n]);
                if c.input.len() > MAX_HEAD + MAX_BODY {
                    return true;
                }
            }
            Ok(_) => {}
            Err(e) if e.kind() == ErrorKind::Interrupted => {}
            Err(e) if e.kind() == ErrorKind::WouldBlock => return true,
            Err(_) => {
                c.closed = true;
                return false;
            }
        }
    }
}

/// Reads and drops what a lingering client still sends; closes at its end.
pub(super) fn discard(c: &mut Conn) {
    read_available(c, false);
}

/// Reads what is there; answers once the request is whole (or refuses it).
pub(super) fn read_request(c: &mut Conn, ctx: &mut Context) {
    if !read_available(c, true) {
        return;
    }
    let mut headers = [httparse::EMPTY_HEADER; 32];
    let mut req = httparse::Request::new(&mut headers);
    let head_len = match req.parse(&c.input) {
        Ok(httparse::Status::Complete(n)) => n,
        Ok(httparse::Status::Partial) if c.input.len() <= MAX_HEAD => return,
        Ok(httparse::Status::Partial) | Err(httparse::Error::TooManyHeaders) => {
            c.text(431, "request header fields too large");
            c.flush();
            return;
        }
        Err(_) => {
            c.text(400, "malformed request");
            c.flush();
            return;
        }
    };
    if head_len > MAX_HEAD {
        c.text(431, "request header fields too large");
        c.flush();
        return;
    }
    let header = |name: &str| {
        req.headers
            .iter()
            .find(|h| h.name.eq_ignore_ascii_case(name))
            .map(|h| String::from_utf8_lossy(h.value).trim().to_string())
    };
    if header("Transfer-Encoding").is_some() {
        c.text(501, "chunked bodies are not accepted; send Content-Length");
        c.flush();
        return;
    }
    let length = match header("Content-Length").map(|v| v.parse::<usize>()) {
        None => 0,
        Some(Ok(n)) => n,
        Some(Err(_)) => {
            c.text(400, "Content-Length is not a number");
            c.flush();
            return;
        }
    };
    if length > MAX_BODY {
        c.text(
            413,
            &format!("the body is over {MAX_BODY} bytes and was refused whole"),
        );
        c.flush();
        return;
    }
    if c.input.len() < head_len + length {
        return;
    }
    let method = req.method.unwrap_or("").to_string();
    let path = req
        .path
        .unwrap_or("")
        .split('?')
        .next()
        .unwrap_or("")
        .to_string();
    let auth = header("Authorization");
    let body = c.input[head_len..head_len + length].to_vec();
    c.input = Vec::new();
    answer(c, ctx, &method, &path, auth.as_deref(), &body);
    if c.pending() > 0 {
        c.flush();
    }
}
