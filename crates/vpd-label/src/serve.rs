//! `vpd label serve`: the review page and its JSON API, on 127.0.0.1 unless told otherwise.
//!
//! Each connection is read on its own thread (up to [`Limits::max_connections`], each request
//! and reply within [`Limits::timeout`]; see [`crate::http`]), so a client that stalls delays no
//! other. Requests then take turns on one store connection; every edit the page makes is one
//! committed transaction before the reply, so a killed server loses nothing the page was told
//! was saved. Images are read from the logs (or files) the store's images name and from nowhere
//! else: a request for any other path is refused.

pub use crate::http::Limits;
use crate::http::{self, Method, ReadError, Reply, Request};
use crate::logs::ImageSource;
use crate::store::{BoxPatch, ImageFilter, NewBox, Store};
use crate::{Error, Result};
use serde_json::{json, Value};
use std::collections::HashSet;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

/// The page: one self-contained file, no build step, nothing fetched from the network.
pub const PAGE: &str = include_str!("page.html");

pub struct Server {
    listener: TcpListener,
    api: Mutex<Api>,
    addr: SocketAddr,
    limits: Limits,
    stop: Arc<AtomicBool>,
}

/// What answers a request once it is read: the store and the image readers.
struct Api {
    store: Store,
    images: ImageSource,
    addr: SocketAddr,
    /// Canonical paths of every log and image file the store's images come from.
    allowed: HashSet<String>,
}

/// Stops a running [`Server`] from another thread; requests in flight are finished first.
#[derive(Clone)]
pub struct StopHandle {
    stop: Arc<AtomicBool>,
    addr: SocketAddr,
}

impl StopHandle {
    pub fn stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
        // Wakes the blocked accept.
        let _ = TcpStream::connect_timeout(&http::wake_addr(self.addr), Duration::from_secs(1));
    }
}

fn json_reply(status: u16, v: Value) -> Reply {
    Reply {
        status,
        body: serde_json::to_vec(&v).expect("json"),
        mime: "application/json",
    }
}

fn err_reply(status: u16, msg: impl Into<String>) -> Reply {
    json_reply(status, json!({"error": msg.into()}))
}

/// Decodes %XX and + in a query component.
fn pct_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'+' => out.push(b' '),
            b'%' if i + 2 < b.len() => {
                match u8::from_str_radix(std::str::from_utf8(&b[i + 1..i + 3]).unwrap_or("zz"), 16) {
                    Ok(v) => {
                        out.push(v);
                        i += 2;
                    }
                    Err(_) => out.push(b'%'),
                }
            }
            c => out.push(c),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn query(q: &str, key: &str) -> Option<String> {
    q.split('&')
        .filter_map(|kv| kv.split_once('='))
        .find(|(k, _)| pct_decode(k) == key)
        .map(|(_, v)| pct_decode(v))
}

impl Server {
    /// Binds `addr` (port 0 picks a free one) and opens the store, with the default [`Limits`].
    pub fn bind(store_path: &Path, addr: &str) -> Result<Server> {
        Self::bind_with(store_path, addr, Limits::default())
    }

    pub fn bind_with(store_path: &Path, addr: &str, limits: Limits) -> Result<Server> {
        let store = Store::open(store_path, false)?;
        let listener =
            TcpListener::bind(addr).map_err(|e| Error::Usage(format!("cannot listen on {addr}: {e}")))?;
        let addr = listener
            .local_addr()
            .map_err(|e| Error::Usage(format!("cannot listen on {addr}: {e}")))?;
        let mut allowed = HashSet::new();
        for s in store.sources()? {
            allowed.insert(
                std::fs::canonicalize(&s)
                    .map(|p| p.to_string_lossy().into_owned())
                    .unwrap_or(s),
            );
        }
        Ok(Server {
            listener,
            api: Mutex::new(Api {
                store,
                images: ImageSource::new(),
                addr,
                allowed,
            }),
            addr,
            limits: Limits {
                max_connections: limits.max_connections.max(1),
                ..limits
            },
            stop: Arc::new(AtomicBool::new(false)),
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn stop_handle(&self) -> StopHandle {
        StopHandle {
            stop: self.stop.clone(),
            addr: self.addr,
        }
    }

    /// Answers requests until stopped, then waits for those in flight (at most the timeout).
    pub fn run(self) -> Result<()> {
        let active = AtomicUsize::new(0);
        std::thread::scope(|sc| {
            for conn in self.listener.incoming() {
                if self.stop.load(Ordering::SeqCst) {
                    break;
                }
                let s = match conn {
                    Ok(s) => s,
                    Err(e) => {
                        // Out of file descriptors, say: wait for connections to close.
                        tracing::warn!("accepting a connection: {e}");
                        std::thread::sleep(Duration::from_millis(50));
                        continue;
                    }
                };
                if active.fetch_add(1, Ordering::SeqCst) >= self.limits.max_connections {
                    active.fetch_sub(1, Ordering::SeqCst);
                    let busy = err_reply(
                        503,
                        format!("{} connections already open; retry", self.limits.max_connections),
                    );
                    let _ = http::write_reply(&s, &busy, Duration::from_millis(200));
                    continue;
                }
                let active = &active;
                let this = &self;
                let spawned = std::thread::Builder::new()
                    .name("vpd-label-conn".into())
                    .spawn_scoped(sc, move || {
                        this.connection(s);
                        active.fetch_sub(1, Ordering::SeqCst);
                    });
                if let Err(e) = spawned {
                    active.fetch_sub(1, Ordering::SeqCst);
                    tracing::warn!("no thread for a connection: {e}");
                }
            }
        });
        Ok(())
    }

    /// One connection: one request read within the limits, answered, closed.
    fn connection(&self, s: TcpStream) {
        let _ = s.set_nodelay(true);
        let req = match http::read_request(&s, &self.limits) {
            Ok(r) => r,
            Err(e) => {
                if !matches!(e, ReadError::Closed) {
                    tracing::debug!("bad request: {e}");
                }
                http::write_read_error(&s, &e, &self.limits);
                return;
            }
        };
        // A bug in one request's handling answers 500 and leaves the server running.
        let reply = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            self.api
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .handle(&req)
        }))
        .unwrap_or_else(|_| err_reply(500, "internal error"));
        if let Err(e) = http::write_reply(&s, &reply, self.limits.timeout) {
            tracing::debug!("client went away: {e}");
        }
    }
}

impl Api {
    fn handle(&mut self, req: &Request) -> Reply {
        // A page from another site must not drive the API through the browser (DNS rebinding).
        if let Some(h) = req.header("Host") {
            let port = self.addr.port();
            let ok = [
                format!("127.0.0.1:{port}"),
                format!("localhost:{port}"),
                format!("[::1]:{port}"),
                self.addr.to_string(),
            ];
            if !ok.iter().any(|o| o == h) {
                return err_reply(403, format!("host {h} refused"));
            }
        }
        // Another site's page may POST here (a simple cross-origin request needs no preflight):
        // browsers name the page's origin, and only the page's own is let through.
        if let Some(o) = req.header("Origin") {
            let port = self.addr.port();
            let ok = [
                format!("http://127.0.0.1:{port}"),
                format!("http://localhost:{port}"),
                format!("http://[::1]:{port}"),
                format!("http://{}", self.addr),
            ];
            if !ok.iter().any(|x| x == o) {
                return err_reply(403, format!("origin {o} refused"));
            }
        }
        let url = req.url.as_str();
        let (path, q) = url.split_once('?').unwrap_or((url, ""));
        let method = &req.method;
        let parts: Vec<&str> = path.trim_start_matches('/').split('/').collect();
        let r = self.route(method, &parts, q, &req.body);
        match r {
            Ok(reply) => reply,
            Err(Error::NotFound(m)) => err_reply(404, m),
            Err(Error::Usage(m)) => err_reply(400, m),
            Err(Error::Invalid {
                position, message, ..
            }) => err_reply(400, format!("{position}: {message}")),
            Err(e) => {
                tracing::error!("{method} {path}: {e}");
                err_reply(500, e.to_string())
            }
        }
    }

    fn parse<T: serde::de::DeserializeOwned>(body: &[u8]) -> Result<T> {
        serde_json::from_slice(body).map_err(|e| Error::Usage(format!("request body: {e}")))
    }

    fn id(s: &str) -> Result<i64> {
        s.parse()
            .map_err(|_| Error::NotFound(format!("{s:?} is not an id")))
    }

    fn image_json(&self, id: i64) -> Result<Value> {
        Ok(json!({"image": self.store.image(id)?, "boxes": self.store.boxes(id)?}))
    }

    fn route(&mut self, m: &Method, p: &[&str], q: &str, body: &[u8]) -> Result<Reply> {
        let actor = "page";
        Ok(match (m, p) {
            (Method::Get, [""]) | (Method::Get, ["index.html"]) => Reply {
                status: 200,
                body: PAGE.as_bytes().to_vec(),
                mime: "text/html; charset=utf-8",
            },
            (Method::Get, ["api", "stats"]) => {
                let classes: Vec<Value> = self
                    .store
                    .classes()?
                    .into_iter()
                    .map(|(i, n)| json!({"id": i, "name": n}))
                    .collect();
                json_reply(
                    200,
                    json!({"progress": self.store.progress()?, "classes": classes, "store": self.store.path()}),
                )
            }
            (Method::Get, ["api", "images"]) => {
                let f = query(q, "filter").unwrap_or_default();
                let filter = ImageFilter::parse(&f).ok_or_else(|| {
                    Error::Usage(format!(
                        "filter {f:?}: expected all, unreviewed, low-score or disagree"
                    ))
                })?;
                let low: f64 = query(q, "low").and_then(|v| v.parse().ok()).unwrap_or(0.5);
                let list: Vec<Value> = self
                    .store
                    .filtered_images(filter, low)?
                    .into_iter()
                    .map(|i| json!({"id": i.id, "log_time": i.log_time, "reviewed": i.reviewed, "width": i.width, "height": i.height}))
                    .collect();
                json_reply(200, Value::Array(list))
            }
            (Method::Get, ["api", "images", id]) => json_reply(200, self.image_json(Self::id(id)?)?),
            (Method::Get, ["api", "images", id, "data"]) => {
                let img = self.store.image(Self::id(id)?)?;
                let (data, mime) = self.images.bytes(&img)?;
                Reply {
                    status: 200,
                    body: data,
                    mime,
                }
            }
            (Method::Get, ["api", "frame"]) => {
                // Frames by log path and time, only from the logs this store's images come from.
                let log = query(q, "log").unwrap_or_default();
                let canon = std::fs::canonicalize(&log).map(|p| p.to_string_lossy().into_owned());
                let canon = match canon {
                    Ok(c) if self.allowed.contains(&c) => c,
                    _ => return Ok(err_reply(403, format!("{log}: not a log this store serves"))),
                };
                let t: u64 = query(q, "t")
                    .and_then(|v| v.parse().ok())
                    .ok_or_else(|| Error::Usage("t: expected a log time in ns".into()))?;
                let img = self.store.images()?.into_iter().find(|i| {
                    std::fs::canonicalize(&i.log)
                        .map(|p| p.to_string_lossy() == canon.as_str())
                        .unwrap_or(false)
                        && i.log_time == t
                });
                let img = img.ok_or_else(|| Error::NotFound(format!("no frame at log_time {t} in {log}")))?;
                let (data, mime) = self.images.bytes(&img)?;
                Reply {
                    status: 200,
                    body: data,
                    mime,
                }
            }
            (Method::Post, ["api", "images", id, "boxes"]) => {
                let nb: NewBox = Self::parse(body)?;
                let mut nb = nb;
                // Boxes drawn in the page are a person's, reviewed by drawing them.
                nb.source = crate::Source::Person;
                nb.reviewed = true;
                nb.origin = String::new();
                nb.score = 1.0;
                let b = self.store.add_box(Self::id(id)?, &nb, actor)?;
                json_reply(201, json!(b))
            }
            (Method::Post, ["api", "images", id, "accept"]) => {
                let id = Self::id(id)?;
                self.store.accept_image(id, actor)?;
                json_reply(200, self.image_json(id)?)
            }
            (Method::Patch | Method::Post, ["api", "boxes", id]) => {
                let patch: BoxPatch = Self::parse(body)?;
                json_reply(200, json!(self.store.update_box(Self::id(id)?, &patch, actor)?))
            }
            (Method::Delete, ["api", "boxes", id]) => {
                self.store.delete_box(Self::id(id)?, actor)?;
                json_reply(200, json!({"deleted": id}))
            }
            (Method::Post, ["api", "boxes", id, "accept"]) => {
                json_reply(200, json!(self.store.accept_box(Self::id(id)?, actor)?))
            }
            (Method::Post, ["api", "undo"]) => {
                let v: Value = if body.is_empty() {
                    json!({})
                } else {
                    Self::parse(body)?
                };
                let image = v.get("image_id").and_then(Value::as_i64);
                json_reply(200, json!({"undone": self.store.undo(image, actor)?}))
            }
            (Method::Post, ["api", "redo"]) => {
                let v: Value = if body.is_empty() {
                    json!({})
                } else {
                    Self::parse(body)?
                };
                let image = v.get("image_id").and_then(Value::as_i64);
                json_reply(200, json!({"redone": self.store.redo(image, actor)?}))
            }
            (Method::Post, ["api", "boxes", id, "interpolate"]) => {
                json_reply(200, json!(self.store.interpolate(Self::id(id)?, actor)?))
            }
            (Method::Post, ["api", "boxes", id, "propagate"]) => {
                json_reply(201, json!(self.store.propagate(Self::id(id)?, actor)?))
            }
            (Method::Get, ["api", "history"]) => {
                let image = query(q, "image").and_then(|v| v.parse().ok());
                json_reply(200, json!(self.store.history(image)?))
            }
            _ => err_reply(404, format!("{m} /{}: no such page", p.join("/"))),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::logs::{import_log, write_demo_log, DemoOptions, ImportFrom};
    use std::io::{Read, Write};
    use std::net::TcpStream;

    /// A minimal HTTP/1.1 client: status and body.
    pub(crate) fn http(addr: SocketAddr, method: &str, path: &str, body: Option<&str>) -> (u16, Vec<u8>) {
        http_with(addr, method, path, body, "")
    }

    fn http_with(
        addr: SocketAddr,
        method: &str,
        path: &str,
        body: Option<&str>,
        extra: &str,
    ) -> (u16, Vec<u8>) {
        let mut s = TcpStream::connect(addr).unwrap();
        // A server that stops answering fails the test instead of hanging it.
        s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
        let b = body.unwrap_or("");
        write!(s, "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n{extra}Content-Type: application/json\r\nContent-Length: {}\r\n\r\n{b}", b.len()).unwrap();
        let mut out = Vec::new();
        s.read_to_end(&mut out).unwrap();
        let split = out.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
        let head = String::from_utf8_lossy(&out[..split]).to_string();
        let status = head.split_whitespace().nth(1).unwrap().parse().unwrap();
        (status, out[split + 4..].to_vec())
    }

    fn js(v: &[u8]) -> Value {
        serde_json::from_slice(v).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(v)))
    }

    #[test]
    fn api_edits_are_stored_and_paths_outside_the_logs_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("demo.mcap");
        write_demo_log(
            &log,
            &DemoOptions {
                frames: 3,
                ..Default::default()
            },
        )
        .unwrap();
        let db = dir.path().join("s.db");
        let mut s = Store::open(&db, true).unwrap();
        import_log(
            &mut s,
            &log,
            ImportFrom::GroundTruth,
            vpd_msgs::topics::CAMERA_FRONT,
        )
        .unwrap();
        drop(s);
        let server = Server::bind(&db, "127.0.0.1:0").unwrap();
        let addr = server.addr();
        assert!(addr.ip().is_loopback());
        let stop = server.stop_handle();
        let th = std::thread::spawn(move || server.run().unwrap());

        let (st, page) = http(addr, "GET", "/", None);
        assert_eq!(st, 200);
        assert!(String::from_utf8_lossy(&page).contains("<canvas"));
        let (_, list) = http(addr, "GET", "/api/images?filter=unreviewed", None);
        let list = js(&list);
        let id = list[0]["id"].as_i64().unwrap();
        let (st, png) = http(addr, "GET", &format!("/api/images/{id}/data"), None);
        assert_eq!(st, 200);
        assert_eq!(&png[1..4], b"PNG");
        let (st, b) = http(
            addr,
            "POST",
            &format!("/api/images/{id}/boxes"),
            Some(r#"{"x":5,"y":6,"w":20,"h":10,"class_name":"car"}"#),
        );
        assert_eq!(st, 201, "{}", String::from_utf8_lossy(&b));
        let bid = js(&b)["id"].as_i64().unwrap();
        let (st, _) = http(addr, "PATCH", &format!("/api/boxes/{bid}"), Some(r#"{"x":7.5}"#));
        assert_eq!(st, 200);
        let (st, e) = http(addr, "PATCH", &format!("/api/boxes/{bid}"), Some(r#"{"w":-3}"#));
        assert_eq!(st, 400, "{}", String::from_utf8_lossy(&e));
        // Attributes, undo and redo, propagate and interpolate over HTTP.
        let (st, _) = http(
            addr,
            "PATCH",
            &format!("/api/boxes/{bid}"),
            Some(r#"{"occluded":true}"#),
        );
        assert_eq!(st, 200);
        let (st, u) = http(
            addr,
            "POST",
            "/api/undo",
            Some(&format!(r#"{{"image_id":{id}}}"#)),
        );
        assert_eq!((st, js(&u)["undone"].as_i64()), (200, Some(id)));
        let (st, r) = http(
            addr,
            "POST",
            "/api/redo",
            Some(&format!(r#"{{"image_id":{id}}}"#)),
        );
        assert_eq!((st, js(&r)["redone"].as_i64()), (200, Some(id)));
        let (st, p1) = http(addr, "POST", &format!("/api/boxes/{bid}/propagate"), None);
        assert_eq!(st, 201, "{}", String::from_utf8_lossy(&p1));
        let p1 = js(&p1);
        assert_eq!(
            (p1["occluded"].as_bool(), p1["reviewed"].as_bool()),
            (Some(true), Some(false))
        );
        let (_, p2) = http(addr, "POST", &format!("/api/boxes/{}/propagate", p1["id"]), None);
        let p2 = js(&p2)["id"].as_i64().unwrap();
        let (st, _) = http(addr, "PATCH", &format!("/api/boxes/{p2}"), Some(r#"{"x":27.5}"#));
        assert_eq!(st, 200);
        let (st, placed) = http(addr, "POST", &format!("/api/boxes/{p2}/interpolate"), None);
        assert_eq!(st, 200, "{}", String::from_utf8_lossy(&placed));
        let placed = js(&placed);
        assert_eq!(placed.as_array().unwrap().len(), 1);
        assert!((placed[0]["x"].as_f64().unwrap() - 17.5).abs() < 1e-9, "{placed}");
        let (st, _) = http(addr, "POST", "/api/boxes/999999/propagate", None);
        assert_eq!(st, 404);
        let (st, _) = http(addr, "POST", &format!("/api/images/{id}/accept"), None);
        assert_eq!(st, 200);

        // Stored: another connection sees the edit while the server runs.
        let s = Store::open(&db, false).unwrap();
        let b = s.get_box(bid).unwrap();
        assert_eq!((b.x, b.w, b.reviewed), (7.5, 20.0, true));
        assert!(s.image(id).unwrap().reviewed);

        let real = crate::logs::canonical(&log).unwrap();
        let t = s.image(id).unwrap().log_time;
        let enc = |p: &str| p.replace('/', "%2F");
        let (st, _) = http(addr, "GET", &format!("/api/frame?log={}&t={t}", enc(&real)), None);
        assert_eq!(st, 200);
        for bad in [
            "/etc/passwd".to_string(),
            format!("{real}/../../../../etc/passwd"),
            db.display().to_string(),
        ] {
            let (st, _) = http(addr, "GET", &format!("/api/frame?log={}&t=0", enc(&bad)), None);
            assert_eq!(st, 403, "{bad}");
        }
        // Another site's page, or a rebound DNS name, gets nothing.
        let (st, _) = http_with(
            addr,
            "POST",
            &format!("/api/images/{id}/accept"),
            None,
            "Origin: http://evil.example\r\n",
        );
        assert_eq!(st, 403);
        let (st, _) = http_with(
            addr,
            "POST",
            &format!("/api/images/{id}/accept"),
            None,
            &format!("Origin: http://{addr}\r\n"),
        );
        assert_eq!(st, 200);
        let mut raw = TcpStream::connect(addr).unwrap();
        write!(
            raw,
            "GET /api/stats HTTP/1.1\r\nHost: evil.example:{}\r\nConnection: close\r\n\r\n",
            addr.port()
        )
        .unwrap();
        let mut out = String::new();
        raw.read_to_string(&mut out).unwrap();
        assert!(out.starts_with("HTTP/1.1 403"), "{out}");
        let (st, _) = http(addr, "GET", "/../../etc/passwd", None);
        assert_eq!(st, 404);
        let (st, _) = http(addr, "GET", "/api/images/1/../../../etc/passwd", None);
        assert_eq!(st, 404);
        stop.stop();
        th.join().unwrap();
    }

    /// A store with a 3-frame demo log imported, and a server on it running on its own thread.
    struct Running {
        _dir: tempfile::TempDir,
        addr: SocketAddr,
        stop: StopHandle,
        th: Option<std::thread::JoinHandle<()>>,
    }

    impl Drop for Running {
        fn drop(&mut self) {
            self.stop.stop();
            if let Some(t) = self.th.take() {
                let _ = t.join();
            }
        }
    }

    fn running(limits: Limits) -> Running {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("demo.mcap");
        write_demo_log(
            &log,
            &DemoOptions {
                frames: 3,
                ..Default::default()
            },
        )
        .unwrap();
        let db = dir.path().join("s.db");
        let mut s = Store::open(&db, true).unwrap();
        import_log(
            &mut s,
            &log,
            ImportFrom::GroundTruth,
            vpd_msgs::topics::CAMERA_FRONT,
        )
        .unwrap();
        drop(s);
        let server = Server::bind_with(&db, "127.0.0.1:0", limits).unwrap();
        let addr = server.addr();
        let stop = server.stop_handle();
        let th = std::thread::spawn(move || server.run().unwrap());
        Running {
            _dir: dir,
            addr,
            stop,
            th: Some(th),
        }
    }

    /// Sends `raw` as is and reads the whole reply (the client gives up after 20 s).
    fn raw(addr: SocketAddr, raw: &[u8]) -> String {
        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        // A server that refuses (503) may close before it has read the request: the write can
        // then fail with a broken pipe, and what was answered is still read below.
        let _ = s.write_all(raw);
        let mut out = Vec::new();
        let _ = s.read_to_end(&mut out);
        String::from_utf8_lossy(&out).into_owned()
    }

    #[test]
    fn a_stalled_client_delays_no_other() {
        let limits = Limits {
            timeout: Duration::from_secs(3),
            ..Limits::default()
        };
        let srv = running(limits);
        let addr = srv.addr;
        // One announces a body and sends a byte of it; one trickles half a head; one sends nothing.
        let mut body_stall = TcpStream::connect(addr).unwrap();
        write!(
            body_stall,
            "POST /api/images/1/boxes HTTP/1.1\r\nHost: {addr}\r\nContent-Length: 100\r\n\r\n{{"
        )
        .unwrap();
        let mut head_stall = TcpStream::connect(addr).unwrap();
        head_stall.write_all(b"GET /api/stats HTTP/1.1\r\nHo").unwrap();
        let silent = TcpStream::connect(addr).unwrap();
        // Another client is answered while all three are still held open.
        for _ in 0..3 {
            let (st, b) = http(addr, "GET", "/api/stats", None);
            assert_eq!(st, 200, "{}", String::from_utf8_lossy(&b));
            let (st, _) = http(addr, "GET", "/api/images", None);
            assert_eq!(st, 200);
        }
        let mut peek = [0u8; 1];
        for s in [&body_stall, &head_stall, &silent] {
            s.set_nonblocking(true).unwrap();
            let r = s.peek(&mut peek);
            assert!(
                matches!(&r, Err(e) if e.kind() == std::io::ErrorKind::WouldBlock),
                "the stalled connection was answered before the others: {r:?}"
            );
            s.set_nonblocking(false).unwrap();
        }
        // Each stalled one is then answered 408 (or closed) once the timeout passes.
        for mut s in [body_stall, head_stall] {
            s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
            let mut out = String::new();
            s.read_to_string(&mut out).unwrap();
            assert!(out.starts_with("HTTP/1.1 408"), "{out}");
        }
        let mut silent = silent;
        silent.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        let mut out = Vec::new();
        silent.read_to_end(&mut out).unwrap();
        let (st, _) = http(addr, "GET", "/api/stats", None);
        assert_eq!(st, 200);
    }

    #[test]
    fn connections_over_the_cap_are_refused_until_one_closes() {
        let limits = Limits {
            timeout: Duration::from_secs(3),
            max_connections: 3,
            ..Limits::default()
        };
        let srv = running(limits);
        let addr = srv.addr;
        let idle: Vec<TcpStream> = (0..3).map(|_| TcpStream::connect(addr).unwrap()).collect();
        // The server may take a moment to accept them; each probe is answered, 200 or 503.
        let t0 = std::time::Instant::now();
        let mut seen = Vec::new();
        loop {
            let r = raw(
                addr,
                format!("GET /api/stats HTTP/1.1\r\nHost: {addr}\r\n\r\n").as_bytes(),
            );
            let st = r.split_whitespace().nth(1).unwrap_or("none").to_string();
            seen.push(st.clone());
            if st == "503" {
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(3), "never refused: {seen:?}");
        }
        // Every refused client reads its 503, even though the refusal closes without reading
        // the request (the reset that the unread request causes comes after the reply).
        for i in 0..20 {
            let r = raw(
                addr,
                format!("GET /api/stats HTTP/1.1\r\nHost: {addr}\r\n\r\n").as_bytes(),
            );
            assert!(r.starts_with("HTTP/1.1 503"), "probe {i} read {r:?}");
        }
        // ... also one still sending its body when the refusal closes: the body resets the
        // connection, and the 503 sent before the reset is still read.
        for i in 0..5 {
            let mut s = TcpStream::connect(addr).unwrap();
            s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
            let _ = write!(
                s,
                "POST /api/images/1/boxes HTTP/1.1\r\nHost: {addr}\r\nContent-Length: 40000\r\n\r\n"
            );
            for _ in 0..10 {
                std::thread::sleep(Duration::from_millis(10));
                let _ = s.write_all(&[b' '; 4000]);
            }
            let mut out = Vec::new();
            let _ = s.read_to_end(&mut out);
            let r = String::from_utf8_lossy(&out);
            assert!(r.starts_with("HTTP/1.1 503"), "slow probe {i} read {r:?}");
        }
        drop(idle);
        let t0 = std::time::Instant::now();
        loop {
            // Until the server has seen the idle ones close, a probe is refused, and a refused
            // probe may read a 503 or, when the refusal's close resets it, nothing.
            let r = raw(
                addr,
                format!("GET /api/stats HTTP/1.1\r\nHost: {addr}\r\n\r\n").as_bytes(),
            );
            if r.split_whitespace().nth(1) == Some("200") {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "still refused after the idle ones closed"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    #[test]
    fn oversized_chunked_and_malformed_requests_are_refused() {
        let srv = running(Limits::default());
        let addr = srv.addr;
        let h = format!("Host: {addr}\r\n");
        // A body over the limit is refused from its Content-Length, before any of it is read.
        let r = raw(
            addr,
            format!("POST /api/undo HTTP/1.1\r\n{h}Content-Length: 18446744073709551615\r\n\r\n").as_bytes(),
        );
        assert!(r.starts_with("HTTP/1.1 413"), "{r}");
        let r = raw(
            addr,
            format!("POST /api/undo HTTP/1.1\r\n{h}Content-Length: 2000000\r\n\r\n").as_bytes(),
        );
        assert!(r.starts_with("HTTP/1.1 413"), "{r}");
        let r = raw(
            addr,
            format!("POST /api/undo HTTP/1.1\r\n{h}Transfer-Encoding: chunked\r\n\r\n0\r\n\r\n").as_bytes(),
        );
        assert!(r.starts_with("HTTP/1.1 501"), "{r}");
        let r = raw(
            addr,
            format!("POST /api/undo HTTP/1.1\r\n{h}Content-Length: x\r\n\r\n").as_bytes(),
        );
        assert!(r.starts_with("HTTP/1.1 400"), "{r}");
        let r = raw(addr, b"GARBAGE\r\n\r\n");
        assert!(r.starts_with("HTTP/1.1 400"), "{r}");
        let r = raw(
            addr,
            format!("GET / HTTP/1.1\r\nX: {}\r\n\r\n", "a".repeat(40_000)).as_bytes(),
        );
        assert!(r.starts_with("HTTP/1.1 431"), "{r}");
        // Expect: 100-continue (curl's way with bodies) is honoured.
        let body = r#"{"x":1,"y":1,"w":4,"h":4,"class_name":"car"}"#;
        let r = raw(
            addr,
            format!(
                "POST /api/images/1/boxes HTTP/1.1\r\n{h}Expect: 100-continue\r\nContent-Length: {}\r\n\r\n{body}",
                body.len()
            )
            .as_bytes(),
        );
        assert!(r.starts_with("HTTP/1.1 100 Continue\r\n\r\nHTTP/1.1 201"), "{r}");
        let (st, _) = http(addr, "GET", "/api/stats", None);
        assert_eq!(st, 200);
    }

    #[test]
    fn class_ids_are_validated_and_allocation_never_overflows() {
        let srv = running(Limits::default());
        let addr = srv.addr;
        let post = |b: &str| {
            let (st, r) = http(addr, "POST", "/api/images/1/boxes", Some(b));
            (st, String::from_utf8_lossy(&r).into_owned())
        };
        let (st, r) = post(r#"{"x":1,"y":1,"w":4,"h":4,"class_name":"top","class_id":4294967295}"#);
        assert_eq!(st, 201, "{r}");
        // New classes still get an id: the lowest free one.
        let mut ids = HashSet::new();
        for n in ["new1", "new2", "new3"] {
            let (st, r) = post(&format!(r#"{{"x":1,"y":1,"w":4,"h":4,"class_name":"{n}"}}"#));
            assert_eq!(st, 201, "{r}");
            let id = js(r.as_bytes())["class_id"].as_u64().unwrap();
            assert!(id < 4294967295 && ids.insert(id), "{r}");
        }
        // Out of range, or an id that names another class: 400, naming the id.
        let (st, r) = post(r#"{"x":1,"y":1,"w":4,"h":4,"class_name":"a","class_id":4294967296}"#);
        assert_eq!(st, 400, "{r}");
        let (st, r) = post(r#"{"x":1,"y":1,"w":4,"h":4,"class_name":"a","class_id":-1}"#);
        assert_eq!(st, 400, "{r}");
        let (st, r) = post(r#"{"x":1,"y":1,"w":4,"h":4,"class_name":"other","class_id":4294967295}"#);
        assert_eq!(st, 400, "{r}");
        assert!(r.contains("4294967295") && r.contains("top"), "{r}");
        let (_, list) = http(addr, "GET", "/api/images/1", None);
        let bid = js(&list)["boxes"][0]["id"].as_i64().unwrap();
        let (st, r) = http(
            addr,
            "PATCH",
            &format!("/api/boxes/{bid}"),
            Some(r#"{"class_id":77}"#),
        );
        assert_eq!(st, 400, "{}", String::from_utf8_lossy(&r));
        let (st, r) = http(
            addr,
            "PATCH",
            &format!("/api/boxes/{bid}"),
            Some(r#"{"class_id":4294967295}"#),
        );
        assert_eq!(st, 200, "{}", String::from_utf8_lossy(&r));
        assert_eq!(js(&r)["class_name"], "top");
    }

    #[test]
    fn percent_decoding() {
        assert_eq!(pct_decode("a%2Fb+c%zz%4"), "a/b c%zz%4");
        assert_eq!(query("filter=low-score&low=0.3", "low").as_deref(), Some("0.3"));
    }
}
