//! The real `overlapd serve` binary on ephemeral loopback ports, for the integration tests and
//! the service benchmark (which includes this file by path).
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Instant;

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
        let t = Instant::now();
        let mut child = Command::new(env!("CARGO_BIN_EXE_overlapd"))
            .args(["serve", "--grpc-listen", "127.0.0.1:0", "--http-listen", "127.0.0.1:0", "--data-dir"])
            .arg(data)
            .args(extra)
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
