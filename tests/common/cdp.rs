//! Headless Chromium driven over the DevTools protocol on `--remote-debugging-pipe`: the browser
//! reads commands from its fd 3 and writes answers and events to its fd 4, each a JSON message
//! ended by a NUL byte (what Puppeteer's `pipe: true` does). One page, one command in flight at
//! a time, of the page's events only its load event noted: what the page's test and benchmark
//! need, without a WebSocket client or a generated protocol crate to compile.
#![allow(dead_code)]

use serde_json::{json, Value};
use std::io::{BufRead, BufReader, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

/// How long one command may take before the browser is taken to be stuck.
const COMMAND_TIMEOUT: Duration = Duration::from_secs(60);

/// The page's load event (sent with `Page.enable`).
fn is_load(v: &Value) -> bool {
    v["method"] == "Page.loadEventFired"
}

/// The browser: Debian's `/usr/bin/chromium`, or `OVERLAPD_CHROMIUM`.
pub fn executable() -> PathBuf {
    let p = std::env::var_os("OVERLAPD_CHROMIUM").map(PathBuf::from).unwrap_or_else(|| "/usr/bin/chromium".into());
    assert!(
        p.is_file(),
        "{} is missing: the page tests need Debian's chromium (`apt-get install chromium`; .ci/run installs it) or OVERLAPD_CHROMIUM",
        p.display()
    );
    p
}

fn pipe() -> (OwnedFd, OwnedFd) {
    let mut fds = [0; 2];
    // SAFETY: pipe2 writes two new descriptors into `fds`, which are then owned here.
    let rc = unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) };
    assert_eq!(rc, 0, "pipe2: {}", std::io::Error::last_os_error());
    // SAFETY: both descriptors were just opened and nothing else owns them.
    unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) }
}

pub struct Browser {
    child: Child,
    to: std::fs::File,
    from: Receiver<Value>,
    next_id: u64,
    session: String,
    log: PathBuf,
    /// Whether the page's load event arrived since the last navigation.
    loaded: bool,
}

impl Browser {
    /// Starts headless Chromium with a fresh profile in `profile` (its stderr goes to
    /// `profile/chromium.log`), a 1280 x 800 window and WebGL on SwiftShader, and opens one
    /// blank page to drive.
    pub fn launch(profile: &Path) -> Browser {
        std::fs::create_dir_all(profile).unwrap();
        let log = profile.join("chromium.log");
        let (to_browser_r, to_browser_w) = pipe();
        let (from_browser_r, from_browser_w) = pipe();
        let (r, w) = (to_browser_r.as_raw_fd(), from_browser_w.as_raw_fd());
        let mut cmd = Command::new(executable());
        cmd.args([
            "--headless=new",
            "--no-sandbox",
            "--remote-debugging-pipe",
            "--window-size=1280,800",
            "--disable-gpu",
            "--enable-unsafe-swiftshader",
            "--use-angle=swiftshader",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--no-default-browser-check",
            // what Puppeteer passes too: no throttling of a page nobody looks at, and shared
            // memory in the profile's filesystem when a container's /dev/shm is small
            "--disable-background-timer-throttling",
            "--disable-backgrounding-occluded-windows",
            "--disable-renderer-backgrounding",
            "--disable-dev-shm-usage",
            "--hide-scrollbars",
            "--mute-audio",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg("about:blank")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap());
        // SAFETY: between fork and exec only async-signal-safe calls: the two pipe ends are
        // copied above the standard descriptors first (so neither can be overwritten by the
        // other's dup2), then onto 3 and 4, which dup2 leaves open across exec.
        unsafe {
            cmd.pre_exec(move || {
                let (hr, hw) = (libc::fcntl(r, libc::F_DUPFD_CLOEXEC, 10), libc::fcntl(w, libc::F_DUPFD_CLOEXEC, 10));
                if hr < 0 || hw < 0 || libc::dup2(hr, 3) < 0 || libc::dup2(hw, 4) < 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = cmd.spawn().unwrap_or_else(|e| panic!("{} does not start: {e}", executable().display()));
        drop((to_browser_r, from_browser_w));
        let (tx, from) = mpsc::channel();
        let mut reader = BufReader::new(std::fs::File::from(from_browser_r));
        std::thread::spawn(move || loop {
            let mut buf = Vec::new();
            match reader.read_until(0, &mut buf) {
                Ok(0) | Err(_) => return,
                Ok(_) => {
                    if buf.last() == Some(&0) {
                        buf.pop();
                    }
                    let Ok(v) = serde_json::from_slice::<Value>(&buf) else { return };
                    if tx.send(v).is_err() {
                        return;
                    }
                }
            }
        });
        let mut b = Browser {
            child,
            to: std::fs::File::from(to_browser_w),
            from,
            next_id: 0,
            session: String::new(),
            log,
            loaded: false,
        };
        let target = b.browser_call("Target.createTarget", json!({"url": "about:blank"}));
        let id = target["targetId"].clone();
        let attached = b.browser_call("Target.attachToTarget", json!({"targetId": id, "flatten": true}));
        b.session = attached["sessionId"].as_str().expect("a session id").to_string();
        // the page's lifecycle events, so that a navigation can wait for its load event
        b.call("Page.enable", json!({}));
        b
    }

    fn send(&mut self, method: &str, params: Value, session: bool) -> Result<Value, String> {
        self.next_id += 1;
        let id = self.next_id;
        let mut msg = json!({"id": id, "method": method, "params": params});
        if session {
            msg["sessionId"] = self.session.clone().into();
        }
        let mut bytes = serde_json::to_vec(&msg).unwrap();
        bytes.push(0);
        if let Err(e) = self.to.write_all(&bytes) {
            panic!("{method}: the browser's pipe is closed ({e}); its log:\n{}", self.log_tail());
        }
        let v = self.receive(method, |v| v["id"] == id);
        match v.get("error") {
            Some(e) => Err(format!("{method}: {}", e["message"].as_str().unwrap_or("error"))),
            None => Ok(v["result"].clone()),
        }
    }

    /// The next message from the browser that `wanted` picks, noting a load event before it;
    /// panics, naming `what` and showing the browser's log, after [`COMMAND_TIMEOUT`] or when
    /// the browser closes its pipe.
    fn receive(&mut self, what: &str, wanted: impl Fn(&Value) -> bool) -> Value {
        let deadline = Instant::now() + COMMAND_TIMEOUT;
        loop {
            match self.from.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(v) if wanted(&v) => return v,
                Ok(v) => self.loaded |= is_load(&v),
                Err(RecvTimeoutError::Timeout) => {
                    panic!("{what}: no answer from the browser in {COMMAND_TIMEOUT:?}; its log:\n{}", self.log_tail())
                }
                Err(RecvTimeoutError::Disconnected) => {
                    panic!("{what}: the browser closed its pipe; its log:\n{}", self.log_tail())
                }
            }
        }
    }

    fn log_tail(&self) -> String {
        let s = std::fs::read_to_string(&self.log).unwrap_or_default();
        s.lines().rev().take(20).collect::<Vec<_>>().into_iter().rev().collect::<Vec<_>>().join("\n")
    }

    fn browser_call(&mut self, method: &str, params: Value) -> Value {
        self.send(method, params, false).unwrap_or_else(|e| panic!("{e}"))
    }

    /// A command to the page; the protocol's error as `Err`.
    pub fn try_call(&mut self, method: &str, params: Value) -> Result<Value, String> {
        self.send(method, params, true)
    }

    /// A command to the page that must succeed.
    pub fn call(&mut self, method: &str, params: Value) -> Value {
        self.try_call(method, params).unwrap_or_else(|e| panic!("{e}"))
    }

    /// Loads `url` and waits for its load event.
    pub fn goto(&mut self, url: &str) {
        self.loaded = false;
        let r = self.call("Page.navigate", json!({"url": url}));
        assert!(r.get("errorText").is_none(), "{url}: {}", r["errorText"]);
        if !self.loaded {
            self.receive(&format!("{url}: its load event"), is_load);
        }
    }

    /// Evaluates `js` in the page (promises awaited) and returns its value (`null` for
    /// undefined); a thrown exception as `Err`.
    pub fn try_eval(&mut self, js: &str) -> Result<Value, String> {
        let r =
            self.try_call("Runtime.evaluate", json!({"expression": js, "returnByValue": true, "awaitPromise": true}))?;
        if let Some(e) = r.get("exceptionDetails") {
            return Err(format!("{js}: {}", e["exception"]["description"].as_str().unwrap_or(&e.to_string())));
        }
        Ok(r["result"].get("value").cloned().unwrap_or(Value::Null))
    }

    pub fn eval(&mut self, js: &str) -> Value {
        self.try_eval(js).unwrap_or_else(|e| panic!("{e}"))
    }

    /// Polls `js` until it is truthy, or fails after `secs` naming what it waited for.
    pub fn wait_for(&mut self, js: &str, secs: u64) -> Value {
        let t = Instant::now();
        loop {
            let v = self.eval(js);
            if !(v.is_null() || v == false || v == 0 || v == "") {
                return v;
            }
            assert!(t.elapsed() < Duration::from_secs(secs), "waited {secs} s for {js}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// A mouse event at (x, y) in CSS pixels: `kind` is `mouseMoved`, `mousePressed` or
    /// `mouseReleased`; `button` `none` or `left`.
    pub fn mouse(&mut self, kind: &str, x: f64, y: f64, button: &str) {
        let clicks = if button == "none" { 0 } else { 1 };
        self.call(
            "Input.dispatchMouseEvent",
            json!({"type": kind, "x": x, "y": y, "button": button, "clickCount": clicks}),
        );
    }

    /// A left click at (x, y): the pointer moves there, presses and releases.
    pub fn click(&mut self, x: f64, y: f64) {
        self.mouse("mouseMoved", x, y, "none");
        self.mouse("mousePressed", x, y, "left");
        self.mouse("mouseReleased", x, y, "left");
    }

    /// Gives `path` to the page's file input matching `selector`, as a person choosing it would.
    pub fn set_file(&mut self, selector: &str, path: &Path) {
        let root = self.call("DOM.getDocument", json!({"depth": 0}))["root"]["nodeId"].clone();
        let node = self.call("DOM.querySelector", json!({"nodeId": root, "selector": selector}))["nodeId"].clone();
        assert_ne!(node, 0, "no element {selector} on the page");
        self.call("DOM.setFileInputFiles", json!({"files": [path.display().to_string()], "nodeId": node}));
    }

    /// The page as a PNG file at `path`.
    pub fn screenshot(&mut self, path: &Path) {
        use base64::Engine;
        let r = self.call("Page.captureScreenshot", json!({"format": "png"}));
        let png = base64::engine::general_purpose::STANDARD.decode(r["data"].as_str().unwrap()).unwrap();
        std::fs::write(path, png).unwrap();
    }

    /// Closes the browser and waits (up to 10 s) for it to exit; it may close its pipe before
    /// it answers, so no answer is waited for.
    pub fn close(mut self) {
        self.next_id += 1;
        let mut bytes = serde_json::to_vec(&json!({"id": self.next_id, "method": "Browser.close"})).unwrap();
        bytes.push(0);
        let _ = self.to.write_all(&bytes);
        let t = Instant::now();
        while self.child.try_wait().ok().flatten().is_none() && t.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
