//! The websocket server, as openpi's `WebsocketPolicyServer` behaves towards
//! `openpi_client.WebsocketClientPolicy`:
//!
//! 1. `GET /healthz` answers `200 OK` (any other plain HTTP request `400`, `426` for a
//!    non-websocket one); with an API key, an upgrade without `Authorization: Api-Key KEY`
//!    answers `401`. The request head is read by this module (bounded to 16 KiB, 10 s), so
//!    these answers come before any websocket machinery.
//! 2. After the upgrade the server sends the metadata frame (msgpack), then answers each
//!    binary request (an observation, [`crate::spec`]) with a binary reply: `actions`
//!    `[H, D]` float32, `server_timing` (`infer_ms`, `prev_total_ms`), `gate` `[H]` with an
//!    adapter, `value`, `remaining_time_frames` and `remaining_time_s` with a value model.
//! 3. A request that cannot be answered (not msgpack, wrong keys or shapes, a text frame)
//!    gets a text frame naming the problem, which `openpi_client` raises as `RuntimeError`,
//!    and the connection stays open; a message over the size limit gets the text frame and
//!    a close with code 1009; the server itself is never affected.
//!
//! Each connection runs on its own thread (at most `max_connections`; more are answered
//! `503`) and owns its [`Session`]; inference runs on a fixed pool of `workers` threads, each
//! a one-thread rayon pool holding its own [`Engine`], fed through a bounded queue. A
//! [`Shutdown`] handle (SIGINT / SIGTERM in the CLI) stops accepting, closes every connection
//! with code 1001 after its current request, and lets [`Server::run`] return.

use crate::engine::{Engine, Reply, Session};
use crate::msgpack::{decode, encode, Item, NdArray};
use crate::spec::{Message as Req, ServeSpec};
use crate::ServeError;
use std::io::{Read, Write};
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, Role, WebSocketConfig};
use tungstenite::{Message, WebSocket};

/// Largest HTTP request head accepted before the upgrade.
const MAX_HEAD: usize = 16 * 1024;
/// Time a client has to send its request head.
const HEAD_TIMEOUT: Duration = Duration::from_secs(10);
/// How often a blocked read looks at the shutdown flag.
const POLL: Duration = Duration::from_millis(100);

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Address to bind (loopback by default; any other needs `api_key`).
    pub host: IpAddr,
    /// Port (0: any free one, see [`Server::local_addr`]).
    pub port: u16,
    /// The key clients must send as `Authorization: Api-Key KEY`.
    pub api_key: Option<String>,
    /// Largest request, in bytes (a 224x224 RGB image is 150 KB).
    pub max_message_bytes: usize,
    /// Connections served at once.
    pub max_connections: usize,
    /// Inference workers (0: one per core).
    pub workers: usize,
    /// Extra metadata entries (fps, task, versions), sent after the specification's.
    pub metadata: Vec<(String, Item)>,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            host: IpAddr::from([127, 0, 0, 1]),
            port: 8000,
            api_key: None,
            max_message_bytes: 16 << 20,
            max_connections: 64,
            workers: 0,
            metadata: Vec::new(),
        }
    }
}

/// Stops a running [`Server`] (cheap to clone; safe from a signal handler's thread).
#[derive(Debug, Clone, Default)]
pub struct Shutdown(Arc<AtomicBool>);

impl Shutdown {
    /// Asks the server to stop.
    pub fn trigger(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// Whether a stop was asked for.
    pub fn requested(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

struct Job {
    request: crate::spec::Request,
    k: u64,
    live: Option<valuerl_value::live::LiveEpisode>,
    reply: mpsc::Sender<(
        Result<Reply, ServeError>,
        Option<valuerl_value::live::LiveEpisode>,
    )>,
}

struct Shared {
    spec: ServeSpec,
    metadata: Vec<u8>,
    api_key: Option<String>,
    ws: WebSocketConfig,
    proto: Engine,
    jobs: SyncSender<Job>,
    shutdown: Shutdown,
    active: AtomicUsize,
    max_connections: usize,
}

/// A bound server; [`Server::run`] serves until [`Shutdown::trigger`].
pub struct Server {
    listener: TcpListener,
    shared: Arc<Shared>,
    workers: Vec<std::thread::JoinHandle<()>>,
}

impl Server {
    /// Binds `cfg.host:cfg.port` and starts the inference workers, each with a copy of
    /// `engine`. A non-loopback address without an API key is refused.
    pub fn bind(engine: Engine, cfg: ServeConfig) -> Result<Server, ServeError> {
        if !cfg.host.is_loopback() && cfg.api_key.as_deref().is_none_or(str::is_empty) {
            return Err(ServeError::Setup(format!(
                "binding {} exposes the policy beyond this machine: give --api-key (or \
                 VALUERL_API_KEY), or bind 127.0.0.1",
                cfg.host
            )));
        }
        if cfg.max_message_bytes < 1024 || cfg.max_connections == 0 {
            return Err(ServeError::Setup(
                "max_message_bytes must be at least 1024 and max_connections at least 1".into(),
            ));
        }
        let spec = engine.spec()?;
        let mut meta = spec.metadata_entries();
        meta.extend(cfg.metadata.iter().cloned());
        let metadata = encode(&Item::Map(meta));
        let addr = SocketAddr::new(cfg.host, cfg.port);
        let listener = TcpListener::bind(addr).map_err(|e| ServeError::Io {
            what: format!("binding {addr}"),
            source: e,
        })?;
        listener.set_nonblocking(true).map_err(|e| ServeError::Io {
            what: "the listening socket".into(),
            source: e,
        })?;
        let n_workers = if cfg.workers == 0 {
            std::thread::available_parallelism().map_or(1, usize::from)
        } else {
            cfg.workers
        };
        let (tx, rx) = mpsc::sync_channel::<Job>(n_workers * 4);
        let rx = Arc::new(Mutex::new(rx));
        let mut workers = Vec::with_capacity(n_workers);
        for i in 0..n_workers {
            let rx = Arc::clone(&rx);
            let engine = engine.clone();
            let spec = spec.clone();
            let h = std::thread::Builder::new()
                .name(format!("valuerl-serve-worker-{i}"))
                .spawn(move || worker(engine, spec, &rx))
                .map_err(|e| ServeError::Io {
                    what: "starting an inference worker".into(),
                    source: e,
                })?;
            workers.push(h);
        }
        let ws = WebSocketConfig::default()
            .max_message_size(Some(cfg.max_message_bytes))
            .max_frame_size(Some(cfg.max_message_bytes));
        Ok(Server {
            listener,
            shared: Arc::new(Shared {
                spec,
                metadata,
                api_key: cfg.api_key.filter(|k| !k.is_empty()),
                ws,
                proto: engine,
                jobs: tx,
                shutdown: Shutdown::default(),
                active: AtomicUsize::new(0),
                max_connections: cfg.max_connections,
            }),
            workers,
        })
    }

    /// The bound address (with the port picked when 0 was asked for).
    pub fn local_addr(&self) -> Result<SocketAddr, ServeError> {
        self.listener.local_addr().map_err(|e| ServeError::Io {
            what: "the listening socket".into(),
            source: e,
        })
    }

    /// What the server reads and returns.
    pub fn spec(&self) -> &ServeSpec {
        &self.shared.spec
    }

    /// The handle that stops [`Server::run`].
    pub fn shutdown_handle(&self) -> Shutdown {
        self.shared.shutdown.clone()
    }

    /// Serves until shut down; returns once every connection and worker has finished.
    pub fn run(self) -> Result<(), ServeError> {
        let mut conns: Vec<std::thread::JoinHandle<()>> = Vec::new();
        while !self.shared.shutdown.requested() {
            match self.listener.accept() {
                Ok((stream, _peer)) => {
                    conns.retain(|h| !h.is_finished());
                    if self.shared.active.load(Ordering::SeqCst) >= self.shared.max_connections {
                        refuse_busy(stream);
                        continue;
                    }
                    self.shared.active.fetch_add(1, Ordering::SeqCst);
                    let shared = Arc::clone(&self.shared);
                    let spawned = std::thread::Builder::new()
                        .name("valuerl-serve-conn".into())
                        .spawn(move || {
                            connection(stream, &shared);
                            shared.active.fetch_sub(1, Ordering::SeqCst);
                        });
                    match spawned {
                        Ok(h) => conns.push(h),
                        Err(_) => {
                            self.shared.active.fetch_sub(1, Ordering::SeqCst);
                        }
                    }
                }
                // Nothing to accept yet (the listener is non-blocking), or a failed accept
                // (the client gave up): look again shortly.
                Err(_) => std::thread::sleep(Duration::from_millis(5)),
            }
        }
        for h in conns {
            let _ = h.join();
        }
        let Server {
            shared, workers, ..
        } = self;
        // The last sender goes with `shared`: the workers' queue closes and they exit.
        drop(shared);
        for h in workers {
            let _ = h.join();
        }
        Ok(())
    }
}

/// An inference worker: a one-thread rayon pool (the tensor backend runs its ops on the
/// current pool, inline here) taking jobs until the queue closes.
fn worker(mut engine: Engine, spec: ServeSpec, rx: &Mutex<Receiver<Job>>) {
    let run = |engine: &mut Engine| loop {
        let job = match rx.lock() {
            Ok(r) => r.recv(),
            Err(_) => return,
        };
        let Ok(job) = job else { return };
        let out = engine.infer(&job.request, &spec, job.k, job.live.as_ref());
        let _ = job.reply.send((out, job.live));
    };
    match rayon::ThreadPoolBuilder::new().num_threads(1).build() {
        Ok(pool) => pool.install(|| run(&mut engine)),
        Err(_) => run(&mut engine),
    }
}

/// Answers `503` to a connection over the limit. The request is read first (at most 16 KiB,
/// 100 ms, so an overload cannot hold the accept loop), because closing a socket with unread
/// input resets it and the client could lose the answer.
fn refuse_busy(mut s: TcpStream) {
    let _ = s.set_nonblocking(false);
    let _ = s.set_read_timeout(Some(Duration::from_millis(100)));
    let mut buf = vec![0u8; MAX_HEAD];
    let _ = s.read(&mut buf);
    let _ = http_reply(&mut s, "503 Service Unavailable", "too many connections\n");
    let _ = s.shutdown(std::net::Shutdown::Write);
}

fn http_reply(s: &mut TcpStream, status: &str, body: &str) -> std::io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\n\
         Connection: close\r\n\r\n{body}",
        body.len()
    );
    s.write_all(head.as_bytes())?;
    s.flush()
}

/// The request head: its bytes and whatever followed it.
fn read_head(s: &mut TcpStream) -> Option<(Vec<u8>, Vec<u8>)> {
    let deadline = Instant::now() + HEAD_TIMEOUT;
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let rest = buf.split_off(end + 4);
            return Some((buf, rest));
        }
        if buf.len() > MAX_HEAD || Instant::now() > deadline {
            return None;
        }
        match s.read(&mut chunk) {
            Ok(0) => return None,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e) if timed_out(&e) => {}
            Err(_) => return None,
        }
    }
}

/// The upgrade: `Ok(ws)` after `101`, `Err(())` when the request was answered over HTTP.
fn handshake(mut s: TcpStream, shared: &Shared) -> Result<WebSocket<TcpStream>, ()> {
    let Some((head, rest)) = read_head(&mut s) else {
        let _ = http_reply(
            &mut s,
            "400 Bad Request",
            "incomplete or oversized request head\n",
        );
        return Err(());
    };
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut req = httparse::Request::new(&mut headers);
    if !matches!(req.parse(&head), Ok(httparse::Status::Complete(_))) {
        let _ = http_reply(&mut s, "400 Bad Request", "malformed HTTP request\n");
        return Err(());
    }
    let header = |name: &str| {
        req.headers
            .iter()
            .find(|h| h.name.eq_ignore_ascii_case(name))
            .and_then(|h| std::str::from_utf8(h.value).ok())
    };
    let path = req.path.unwrap_or("/");
    if req.method != Some("GET") {
        let _ = http_reply(&mut s, "405 Method Not Allowed", "only GET\n");
        return Err(());
    }
    let upgrade = header("Upgrade").is_some_and(|u| u.eq_ignore_ascii_case("websocket"));
    if !upgrade {
        if path == "/healthz" {
            let _ = http_reply(&mut s, "200 OK", "OK\n");
        } else {
            let _ = http_reply(
                &mut s,
                "426 Upgrade Required",
                "this is a websocket policy server (openpi protocol); GET /healthz for health\n",
            );
        }
        return Err(());
    }
    if let Some(key) = &shared.api_key {
        let given = header("Authorization").and_then(|a| a.strip_prefix("Api-Key "));
        if !given.is_some_and(|g| constant_time_eq(g.as_bytes(), key.as_bytes())) {
            let _ = http_reply(&mut s, "401 Unauthorized", "missing or wrong Api-Key\n");
            return Err(());
        }
    }
    let (Some(ws_key), Some("13")) = (header("Sec-WebSocket-Key"), header("Sec-WebSocket-Version"))
    else {
        let _ = http_reply(
            &mut s,
            "400 Bad Request",
            "a websocket upgrade needs Sec-WebSocket-Key and Sec-WebSocket-Version: 13\n",
        );
        return Err(());
    };
    let accept = tungstenite::handshake::derive_accept_key(ws_key.trim().as_bytes());
    let resp = format!(
        "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Accept: {accept}\r\n\r\n"
    );
    if s.write_all(resp.as_bytes())
        .and_then(|()| s.flush())
        .is_err()
    {
        return Err(());
    }
    Ok(WebSocket::from_partially_read(
        s,
        rest,
        Role::Server,
        Some(shared.ws),
    ))
}

/// A read that ran into the socket's timeout (set so that blocked reads look at the
/// shutdown flag or a deadline), not a failure.
fn timed_out(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
    )
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn close(ws: &mut WebSocket<TcpStream>, code: CloseCode, reason: &str) {
    let _ = ws.close(Some(CloseFrame {
        code,
        reason: reason.into(),
    }));
    // Drain until the peer answers the close (or the socket fails), bounded.
    let deadline = Instant::now() + Duration::from_secs(2);
    while Instant::now() < deadline {
        match ws.read() {
            Ok(_) => {}
            Err(tungstenite::Error::Io(e)) if timed_out(&e) => {}
            Err(_) => break,
        }
    }
}

/// Closes a connection whose input can no longer be parsed (the rest of an oversized
/// message is still arriving): the close frame, then the socket's write side, then the
/// client's remaining bytes read and discarded (bounded by size and time) so that the
/// socket is not closed with unread input, which would reset it and could lose the error
/// frame and the close on the client's side.
fn close_unread(ws: &mut WebSocket<TcpStream>, code: CloseCode, reason: &str, shared: &Shared) {
    let _ = ws.close(Some(CloseFrame {
        code,
        reason: reason.into(),
    }));
    let _ = ws.flush();
    let s = ws.get_mut();
    let _ = s.shutdown(std::net::Shutdown::Write);
    let limit = shared
        .ws
        .max_message_size
        .unwrap_or(16 << 20)
        .saturating_mul(4);
    let deadline = Instant::now() + Duration::from_secs(2);
    let mut buf = vec![0u8; 64 * 1024];
    let mut read = 0usize;
    while read < limit && Instant::now() < deadline {
        match s.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => read += n,
            Err(e) if timed_out(&e) => {}
            Err(_) => break,
        }
    }
}

/// One connection, from the request head to the close.
fn connection(stream: TcpStream, shared: &Shared) {
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_read_timeout(Some(POLL));
    let _ = stream.set_write_timeout(Some(Duration::from_secs(30)));
    let _ = stream.set_nodelay(true);
    let Ok(mut ws) = handshake(stream, shared) else {
        return;
    };
    if ws.send(Message::binary(shared.metadata.clone())).is_err() {
        return;
    }
    let mut session: Session = shared.proto.session();
    let mut prev_total_ms: Option<f64> = None;
    loop {
        if shared.shutdown.requested() {
            close(&mut ws, CloseCode::Away, "server shutting down");
            return;
        }
        let msg = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Io(e)) if timed_out(&e) => continue,
            Err(tungstenite::Error::Capacity(e)) => {
                let _ = ws.send(Message::text(format!(
                    "request refused: {e} (the server's limit is {} bytes)",
                    shared.ws.max_message_size.unwrap_or(0)
                )));
                close_unread(&mut ws, CloseCode::Size, "message too big", shared);
                return;
            }
            Err(_) => return,
        };
        let start = Instant::now();
        let bytes = match msg {
            Message::Binary(b) => b,
            Message::Text(_) => {
                if ws
                    .send(Message::text(
                        "request refused: send the observation as a msgpack binary frame",
                    ))
                    .is_err()
                {
                    return;
                }
                continue;
            }
            Message::Close(_) => {
                let _ = ws.flush();
                return;
            }
            _ => continue,
        };
        let reply = answer(&bytes, shared, &mut session, prev_total_ms);
        let sent = match reply {
            Ok(item) => ws.send(Message::binary(encode(&item))),
            Err(e) => ws.send(Message::text(format!("request refused: {e}"))),
        };
        if sent.is_err() {
            return;
        }
        prev_total_ms = Some(start.elapsed().as_secs_f64() * 1e3);
    }
}

/// Decodes, checks and answers one request.
fn answer(
    bytes: &[u8],
    shared: &Shared,
    session: &mut Session,
    prev_total_ms: Option<f64>,
) -> Result<Item, ServeError> {
    let item = decode(bytes).map_err(|e| ServeError::Request(e.0))?;
    let req = match shared
        .spec
        .parse(&item)
        .map_err(|e| ServeError::Request(e.0))?
    {
        Req::Reset => {
            *session = shared.proto.session();
            return Ok(Item::map([("reset", Item::Bool(true))]));
        }
        Req::Infer(r) => r,
    };
    let mut live = session.live.take();
    let frame = shared.proto.live_frame(&req.obs, &shared.spec);
    if let (Some(l), Some(v), Some(frame)) = (live.as_mut(), shared.proto.value.as_ref(), frame) {
        if let Err(e) = l.push(frame, &v.cfg) {
            session.live = live;
            return Err(e.into());
        }
    }
    let (tx, rx) = mpsc::channel();
    let k = session.requests;
    shared
        .jobs
        .send(Job {
            request: req,
            k,
            live,
            reply: tx,
        })
        .map_err(|_| ServeError::Setup("the inference workers have stopped".into()))?;
    let (out, live) = rx
        .recv()
        .map_err(|_| ServeError::Setup("an inference worker stopped".into()))?;
    session.live = live;
    let reply = out?;
    session.requests += 1;
    Ok(reply_item(&reply, shared, prev_total_ms))
}

fn reply_item(r: &Reply, shared: &Shared, prev_total_ms: Option<f64>) -> Item {
    let (h, d) = (r.actions.len(), r.actions.first().map_or(0, Vec::len));
    let flat: Vec<f32> = r.actions.iter().flatten().copied().collect();
    let mut out = vec![(
        "actions".to_string(),
        Item::Array(NdArray::f32(vec![h, d], &flat)),
    )];
    if let Some(g) = &r.gate {
        out.push(("gate".into(), Item::Array(NdArray::f32(vec![g.len()], g))));
    }
    if let Some(v) = &r.value {
        out.push(("value".into(), Item::Float(v.value)));
        out.push((
            "remaining_time_frames".into(),
            Item::Float(v.remaining_frames),
        ));
        if let Some(m) = &shared.proto.value {
            out.push((
                "remaining_time_s".into(),
                Item::Float(v.remaining_frames / m.fps),
            ));
        }
    }
    let mut timing = vec![("infer_ms".to_string(), Item::Float(r.infer_ms))];
    if let Some(p) = prev_total_ms {
        timing.push(("prev_total_ms".into(), Item::Float(p)));
    }
    out.push(("server_timing".into(), Item::Map(timing)));
    Item::Map(out)
}
