//! The real `overlapd serve` binary on ephemeral loopback ports, for the integration tests and
//! the service benchmark (which includes this file by path).
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::Instant;

#[path = "pg.rs"]
pub mod pg;

/// Where a test's servers keep their places: a sled directory, or one PostgreSQL cluster that
/// every server started on this backend shares.
pub enum Backend {
    Sled(tempfile::TempDir),
    Postgres(Arc<pg::Postgres>),
}

impl Backend {
    pub fn sled() -> Backend {
        Backend::Sled(tempfile::tempdir().unwrap())
    }

    pub fn postgres() -> Backend {
        Backend::Postgres(Arc::new(pg::Postgres::start()))
    }

    /// The `serve` flags that select this store.
    pub fn args(&self) -> Vec<String> {
        match self {
            Backend::Sled(d) => vec!["--data-dir".into(), d.path().join("data").display().to_string()],
            Backend::Postgres(p) => vec!["--store".into(), p.url()],
        }
    }

    /// A scratch directory for the test's other files.
    pub fn scratch(&self) -> PathBuf {
        match self {
            Backend::Sled(d) => d.path().to_path_buf(),
            Backend::Postgres(p) => p.dir().to_path_buf(),
        }
    }

    pub fn pg(&self) -> Option<&pg::Postgres> {
        match self {
            Backend::Postgres(p) => Some(p),
            Backend::Sled(_) => None,
        }
    }
}

pub struct Server {
    pub child: Child,
    /// `host:port` of the gRPC listener.
    pub grpc: String,
    /// `host:port` of the REST listener.
    pub http: String,
    /// Seconds from spawning the process to its "listening" line (opening the store and
    /// rebuilding the index included).
    pub started_s: f64,
}

impl Server {
    /// Spawns `overlapd serve` on port 0 with `data` as its data dir and waits for the line
    /// that names the bound addresses.
    pub fn start(data: &Path, extra: &[&str]) -> Server {
        let mut args = vec!["--data-dir".to_string(), data.display().to_string()];
        args.extend(extra.iter().map(|s| s.to_string()));
        Server::with_args(&args)
    }

    /// Spawns `overlapd serve` on `backend`'s store.
    pub fn on(backend: &Backend, extra: &[&str]) -> Server {
        let mut args = backend.args();
        args.extend(extra.iter().map(|s| s.to_string()));
        Server::with_args(&args)
    }

    /// Spawns `overlapd serve` with these flags (the store's among them); without `--weights`
    /// among them, a server of descriptors only (`--weights none`).
    pub fn with_args(args: &[String]) -> Server {
        let mut all = args.to_vec();
        if !args.iter().any(|a| a == "--weights") {
            all.extend(["--weights".to_string(), "none".to_string()]);
        }
        Server::exactly(&all)
    }

    /// Spawns `overlapd serve` with these flags and no others: without `--weights`, the
    /// shipped model, as a user's server.
    pub fn exactly(args: &[String]) -> Server {
        let t = Instant::now();
        // OVERLAPD_SERVER_BIN: another build of the server (a benchmark comparing two builds)
        let bin = std::env::var_os("OVERLAPD_SERVER_BIN").unwrap_or_else(|| env!("CARGO_BIN_EXE_overlapd").into());
        let mut child = Command::new(bin)
            .args(["serve", "--grpc-listen", "127.0.0.1:0", "--http-listen", "127.0.0.1:0"])
            .args(args)
            .env("OVERLAPD_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut err = BufReader::new(child.stderr.take().unwrap());
        let mut line = String::new();
        let (grpc, http) = loop {
            line.clear();
            assert!(err.read_line(&mut line).unwrap() > 0, "server exited before listening");
            if let Some(rest) = line.strip_prefix("overlapd listening ") {
                let mut it = rest.split_whitespace();
                let g = it.next().unwrap().trim_start_matches("grpc=").to_string();
                let h = it.next().unwrap().trim_start_matches("http=").to_string();
                break (g, h);
            }
        };
        let started_s = t.elapsed().as_secs_f64();
        // keep draining stderr so the server never blocks on a full pipe
        std::thread::spawn(move || std::io::copy(&mut err, &mut std::io::sink()));
        Server { child, grpc, http, started_s }
    }

    /// The gRPC endpoint as a tonic client takes it.
    pub fn grpc_url(&self) -> String {
        format!("http://{}", self.grpc)
    }

    /// SIGTERM, then the exit status of a graceful shutdown.
    pub fn stop(mut self) {
        let _ = Command::new("kill").arg("-TERM").arg(self.child.id().to_string()).status();
        let status = self.child.wait().unwrap();
        assert!(status.success(), "graceful shutdown exits 0: {status:?}");
    }

    pub fn kill9(mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }
}

/// A failing test must not leave a server running (it would hold the harness's pipes open).
impl Drop for Server {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Plain HTTP/1.1, as curl speaks it.
impl Server {
    /// A minimal HTTP/1.1 request: (status, body).
    pub fn http(&self, method: &str, path: &str, ctype: &str, body: &[u8]) -> (u16, String) {
        let mut s = TcpStream::connect(&self.http).unwrap();
        write!(s, "{method} {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\n\r\n", body.len()).unwrap();
        // a server refusing an oversize body may answer and close before reading all of it
        let sent = s.write_all(body);
        let mut resp = Vec::new();
        let read = s.read_to_end(&mut resp);
        assert!(!resp.is_empty(), "no response to {method} {path} (write {sent:?}, read {read:?})");
        let split = resp.windows(4).position(|w| w == b"\r\n\r\n").expect("an HTTP response head");
        let head = String::from_utf8_lossy(&resp[..split]).to_ascii_lowercase();
        let status: u16 = head.split_whitespace().nth(1).unwrap().parse().unwrap();
        let mut raw = &resp[split + 4..];
        let body = if head.contains("transfer-encoding: chunked") {
            let mut out = Vec::new();
            loop {
                let eol = raw.windows(2).position(|w| w == b"\r\n").unwrap();
                let size = usize::from_str_radix(std::str::from_utf8(&raw[..eol]).unwrap().trim(), 16).unwrap();
                if size == 0 {
                    break;
                }
                out.extend_from_slice(&raw[eol + 2..eol + 2 + size]);
                raw = &raw[eol + 4 + size..];
            }
            out
        } else {
            let declared = head
                .lines()
                .find_map(|l| l.strip_prefix("content-length:"))
                .map(|v| v.trim().parse::<usize>().unwrap());
            assert!(
                declared.is_none_or(|n| raw.len() >= n),
                "{method} {path}: response cut short ({} of {declared:?} body bytes, read {read:?})",
                raw.len()
            );
            raw.to_vec()
        };
        let body = String::from_utf8(body).unwrap();
        (status, body)
    }

    pub fn json(&self, method: &str, path: &str, body: &serde_json::Value) -> (u16, serde_json::Value) {
        // no body for `null` (a GET or DELETE, as curl sends them): a body the handler never reads can
        // make the server's close a TCP reset that cuts the response short
        let bytes = if body.is_null() { Vec::new() } else { body.to_string().into_bytes() };
        let (st, b) = self.http(method, path, "application/json", &bytes);
        (st, serde_json::from_str(&b).unwrap_or(serde_json::Value::String(b)))
    }
}
