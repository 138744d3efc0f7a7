//! The review server's HTTP/1.1 transport, on std's TcpListener: one thread per connection up to
//! a cap, a deadline on reading each request and on writing its reply, and bounds on the head and
//! the body, so that a client that stalls, trickles bytes or announces a huge body holds one
//! connection slot for at most the timeout and delays no other client. Each connection carries
//! one request (`Connection: close`); the page's requests are small and local.

use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpStream};
use std::time::{Duration, Instant};

/// Bounds on what one client may take.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Reading a whole request (head and body), and writing its reply, each within this.
    pub timeout: Duration,
    /// Connections served at once; one more is answered 503 and closed.
    pub max_connections: usize,
    /// Largest request head (request line and headers).
    pub max_head: usize,
    /// Largest request body (a box is a few hundred bytes).
    pub max_body: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            timeout: Duration::from_secs(10),
            max_connections: 32,
            max_head: 16 << 10,
            max_body: 1 << 20,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Method {
    Get,
    Post,
    Patch,
    Put,
    Delete,
    Other(String),
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Method::Get => "GET",
            Method::Post => "POST",
            Method::Patch => "PATCH",
            Method::Put => "PUT",
            Method::Delete => "DELETE",
            Method::Other(m) => m,
        })
    }
}

/// A request, read whole.
#[derive(Debug)]
pub struct Request {
    pub method: Method,
    pub url: String,
    headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Request {
    /// The first header of that name (case-insensitive).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
}

/// A reply: status, body and its type.
pub struct Reply {
    pub status: u16,
    pub body: Vec<u8>,
    pub mime: &'static str,
}

/// Why a request could not be read; each maps to the status sent back, when the client still
/// listens.
#[derive(Debug)]
pub enum ReadError {
    /// The client closed before sending a whole request: nothing to answer.
    Closed,
    Timeout,
    Io(io::Error),
    Status(u16, String),
}

impl std::fmt::Display for ReadError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReadError::Closed => f.write_str("the client closed the connection mid-request"),
            ReadError::Timeout => f.write_str("request not received within the timeout"),
            ReadError::Io(e) => write!(f, "reading the request: {e}"),
            ReadError::Status(s, m) => write!(f, "{s}: {m}"),
        }
    }
}

impl ReadError {
    fn reply(&self) -> Option<(u16, String)> {
        match self {
            ReadError::Closed | ReadError::Io(_) => None,
            ReadError::Timeout => Some((408, self.to_string())),
            ReadError::Status(s, m) => Some((*s, m.clone())),
        }
    }
}

fn bad(status: u16, m: impl Into<String>) -> ReadError {
    ReadError::Status(status, m.into())
}

/// Reads from `s` until `deadline`: each read waits at most what is left, so a client sending one
/// byte just inside every timeout still runs out of time.
struct DeadlineReader<'a> {
    s: &'a TcpStream,
    deadline: Instant,
}

impl Read for DeadlineReader<'_> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let left = self.deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(io::ErrorKind::TimedOut.into());
        }
        self.s.set_read_timeout(Some(left))?;
        self.s.read(buf).map_err(|e| match e.kind() {
            // A read timeout shows as WouldBlock on Unix.
            io::ErrorKind::WouldBlock => io::ErrorKind::TimedOut.into(),
            _ => e,
        })
    }
}

fn io_err(e: io::Error) -> ReadError {
    match e.kind() {
        io::ErrorKind::TimedOut => ReadError::Timeout,
        io::ErrorKind::UnexpectedEof | io::ErrorKind::ConnectionReset => ReadError::Closed,
        _ => ReadError::Io(e),
    }
}

/// Reads one request from `s` within `limits`.
pub fn read_request(s: &TcpStream, limits: &Limits) -> Result<Request, ReadError> {
    let mut r = DeadlineReader {
        s,
        deadline: Instant::now() + limits.timeout,
    };
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 4096];
    let head_end = loop {
        if let Some(p) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break p;
        }
        if buf.len() > limits.max_head {
            return Err(bad(431, format!("request head over {} bytes", limits.max_head)));
        }
        let n = r.read(&mut chunk).map_err(io_err)?;
        if n == 0 {
            return Err(ReadError::Closed);
        }
        buf.extend_from_slice(&chunk[..n]);
    };
    if head_end > limits.max_head {
        return Err(bad(431, format!("request head over {} bytes", limits.max_head)));
    }
    let head = std::str::from_utf8(&buf[..head_end]).map_err(|_| bad(400, "request head is not UTF-8"))?;
    let mut lines = head.split("\r\n");
    let line = lines.next().unwrap_or_default();
    let mut parts = line.split(' ');
    let (Some(m), Some(url), Some(version), None) = (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err(bad(
            400,
            format!("request line {line:?}: expected METHOD PATH HTTP/1.1"),
        ));
    };
    if !version.starts_with("HTTP/1.") {
        return Err(bad(505, format!("{version}: only HTTP/1.x is served")));
    }
    let method = match m {
        "GET" => Method::Get,
        "POST" => Method::Post,
        "PATCH" => Method::Patch,
        "PUT" => Method::Put,
        "DELETE" => Method::Delete,
        o => Method::Other(o.to_string()),
    };
    let mut headers = Vec::new();
    for (i, l) in lines.enumerate() {
        let (k, v) = l
            .split_once(':')
            .ok_or_else(|| bad(400, format!("header line {}: expected NAME: VALUE", i + 2)))?;
        headers.push((k.trim().to_string(), v.trim().to_string()));
    }
    let mut req = Request {
        method,
        url: url.to_string(),
        headers,
        body: Vec::new(),
    };
    if req.header("Transfer-Encoding").is_some() {
        return Err(bad(
            501,
            "Transfer-Encoding is not accepted; send a Content-Length",
        ));
    }
    let mut len: Option<usize> = None;
    for (k, v) in &req.headers {
        if k.eq_ignore_ascii_case("Content-Length") {
            let n: usize = v
                .parse()
                .map_err(|_| bad(400, format!("Content-Length {v:?}: expected a byte count")))?;
            if len.is_some_and(|l| l != n) {
                return Err(bad(400, "two different Content-Length headers"));
            }
            len = Some(n);
        }
    }
    let len = len.unwrap_or(0);
    if len > limits.max_body {
        return Err(bad(
            413,
            format!(
                "request body of {len} bytes; at most {} accepted",
                limits.max_body
            ),
        ));
    }
    if req
        .header("Expect")
        .is_some_and(|e| e.eq_ignore_ascii_case("100-continue"))
    {
        s.set_write_timeout(Some(limits.timeout)).map_err(ReadError::Io)?;
        (&*s)
            .write_all(b"HTTP/1.1 100 Continue\r\n\r\n")
            .map_err(io_err)?;
    }
    // Allocated only now, after the length is known to be within the limit.
    let mut body = buf.split_off(head_end + 4);
    if body.len() > len {
        return Err(bad(
            400,
            "more bytes than the Content-Length (pipelining is not served)",
        ));
    }
    body.reserve_exact(len - body.len());
    let want = (len - body.len()) as u64;
    let got = (&mut r).take(want).read_to_end(&mut body).map_err(io_err)?;
    if (got as u64) < want {
        return Err(ReadError::Closed);
    }
    req.body = body;
    Ok(req)
}

fn reason(status: u16) -> &'static str {
    match status {
        200 => "OK",
        201 => "Created",
        400 => "Bad Request",
        403 => "Forbidden",
        404 => "Not Found",
        408 => "Request Timeout",
        413 => "Content Too Large",
        431 => "Request Header Fields Too Large",
        500 => "Internal Server Error",
        501 => "Not Implemented",
        503 => "Service Unavailable",
        505 => "HTTP Version Not Supported",
        _ => "",
    }
}

/// Writes `reply` and closes the connection; a client that stops reading gets the timeout.
pub fn write_reply(mut s: &TcpStream, reply: &Reply, timeout: Duration) -> io::Result<()> {
    s.set_write_timeout(Some(timeout))?;
    let head = format!(
        "HTTP/1.1 {} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\nCache-Control: no-store\r\n\
         X-Content-Type-Options: nosniff\r\nConnection: close\r\n\r\n",
        reply.status,
        reason(reply.status),
        reply.mime,
        reply.body.len()
    );
    // One deadline over the whole reply: a client reading a byte at a time does not reset it.
    let deadline = Instant::now() + timeout;
    for part in [head.as_bytes(), &reply.body] {
        let mut off = 0;
        while off < part.len() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(io::ErrorKind::TimedOut.into());
            }
            s.set_write_timeout(Some(left))?;
            match s.write(&part[off..]) {
                Ok(0) => return Err(io::ErrorKind::WriteZero.into()),
                Ok(n) => off += n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
    }
    s.flush()?;
    let _ = s.shutdown(Shutdown::Write);
    Ok(())
}

/// Answers a request that could not be read, if the client still listens. Unread input is
/// drained briefly first, or closing the socket would reset the connection before the client
/// reads the reply.
pub fn write_read_error(s: &TcpStream, e: &ReadError, limits: &Limits) {
    let Some((status, msg)) = e.reply() else {
        return;
    };
    let reply = Reply {
        status,
        body: serde_json::to_vec(&serde_json::json!({ "error": msg })).unwrap_or_default(),
        mime: "application/json",
    };
    let short = limits.timeout.min(Duration::from_secs(1));
    if write_reply(s, &reply, short).is_ok() && status != 408 {
        let mut r = DeadlineReader {
            s,
            deadline: Instant::now() + Duration::from_millis(200),
        };
        let _ = io::copy(&mut (&mut r).take(1 << 20), &mut io::sink());
    }
}

/// The address to connect to so that a blocked `accept` on `addr` returns.
pub fn wake_addr(addr: SocketAddr) -> SocketAddr {
    let mut a = addr;
    if a.ip().is_unspecified() {
        a.set_ip(match a {
            SocketAddr::V4(_) => std::net::Ipv4Addr::LOCALHOST.into(),
            SocketAddr::V6(_) => std::net::Ipv6Addr::LOCALHOST.into(),
        });
    }
    a
}
