//! Helpers for the multi-process tests: spawn `agriloc`, collect its output, wait for
//! conditions with deadlines (never a sleep as synchronisation), never leak a process.

#![allow(dead_code)]

pub mod pty;

use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Multi-process tests of one test binary run one at a time: the machines have 2 cores, and
/// two 250 Hz pipelines side by side would measure each other.
static HEAVY: Mutex<()> = Mutex::new(());

pub fn heavy() -> MutexGuard<'static, ()> {
    HEAVY.lock().unwrap_or_else(|p| p.into_inner())
}

pub fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_agriloc")
}

/// A namespace no other test (or a pipeline on this machine) uses.
pub fn unique_ns(tag: &str) -> String {
    format!("t-{tag}-{}", std::process::id())
}

/// A running `agriloc` process whose output is collected; SIGKILLed and reaped on drop.
pub struct Running {
    pub child: Child,
    stdout: Arc<Mutex<String>>,
    stderr: Arc<Mutex<String>>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

fn collect(
    stream: impl Read + Send + 'static,
    into: Arc<Mutex<String>>,
    echo: bool,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let r = BufReader::new(stream);
        for line in r.lines() {
            let Ok(line) = line else { break };
            if echo {
                eprintln!("  | {line}");
            }
            let mut s = into.lock().unwrap();
            s.push_str(&line);
            s.push('\n');
        }
    })
}

impl Running {
    pub fn spawn(args: &[&str]) -> Self {
        let mut child = Command::new(exe())
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn agriloc");
        let stdout = Arc::new(Mutex::new(String::new()));
        let stderr = Arc::new(Mutex::new(String::new()));
        let t1 = collect(child.stdout.take().unwrap(), stdout.clone(), false);
        let t2 = collect(
            child.stderr.take().unwrap(),
            stderr.clone(),
            std::env::var_os("AGRILOC_TEST_ECHO").is_some(),
        );
        Self {
            child,
            stdout,
            stderr,
            threads: vec![t1, t2],
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    pub fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    pub fn stdout(&self) -> String {
        self.stdout.lock().unwrap().clone()
    }

    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(self.child.id() as i32, sig) };
    }

    /// Waits for exit up to `timeout`; returns the status, or None on timeout.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(Some(st)) = self.child.try_wait() {
                // Let the output threads finish reading.
                for t in self.threads.drain(..) {
                    let _ = t.join();
                }
                return Some(st);
            }
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Runs to completion (panics with the output after `timeout`).
    pub fn finish(mut self, timeout: Duration) -> (ExitStatus, String, String) {
        match self.wait_timeout(timeout) {
            Some(st) => (st, self.stdout(), self.stderr()),
            None => {
                self.signal(libc::SIGKILL);
                let _ = self.child.wait();
                panic!(
                    "agriloc did not finish within {timeout:?}\nstderr:\n{}",
                    self.stderr()
                );
            }
        }
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            // A supervisor stops its children in order on SIGINT; give it the chance.
            self.signal(libc::SIGINT);
            if self.wait_timeout(Duration::from_secs(20)).is_none() {
                self.signal(libc::SIGKILL);
                let _ = self.child.wait();
            }
        }
    }
}

/// Polls `f` every 20 ms until it returns Some, or panics with `what` after `timeout`.
pub fn wait_for<T>(timeout: Duration, what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return v;
        }
        if Instant::now() > deadline {
            panic!("timed out after {timeout:?} waiting for {what}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The last line of `stdout` parsed as JSON.
pub fn last_json(stdout: &str) -> serde_json::Value {
    let line = stdout
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("");
    serde_json::from_str(line)
        .unwrap_or_else(|e| panic!("last stdout line is not JSON ({e}): {line:?}"))
}

/// A scratch directory removed on drop.
pub struct TempDir(pub std::path::PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        let p = std::env::temp_dir().join(format!("agriloc-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        Self(p)
    }
    pub fn path(&self, name: &str) -> std::path::PathBuf {
        self.0.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Plays `file` through `agriloc producer gnss backend=replay speed=SPEED` in its own
/// namespace and returns every published fix once the producer has exited cleanly at the end
/// of the file (killed, reaped and a panic naming the file after `timeout`).
pub fn replay_gnss(
    file: &str,
    speed: &str,
    tag: &str,
    timeout: Duration,
) -> Vec<shm_types::GnssFix> {
    use shm_types::{Ipc, Namespace, Role};
    let ns_name = unique_ns(tag);
    let ns = Namespace::new(&ns_name).unwrap();
    let ipc = Ipc::open(&ns, Role::Status).unwrap();
    let sub = ipc.subscriber(&shm_types::service::GNSS, 256).unwrap();
    let mut child = Command::new(exe())
        .args([
            "producer",
            "gnss",
            "--ns",
            &ns_name,
            "--duration",
            "600",
            "backend=replay",
        ])
        .arg(format!("speed={speed}"))
        .arg(format!("file={file}"))
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut fixes = Vec::new();
    let deadline = Instant::now() + timeout;
    let status = loop {
        sub.update_connections();
        while let Ok(Some(s)) = sub.receive() {
            fixes.push(*s);
        }
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{file}: replay did not finish within {timeout:?}");
        }
        // Polling interval, not synchronisation: the exit status ends the loop.
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "{file}: replay exited with {status}");
    while let Ok(Some(s)) = sub.receive() {
        fixes.push(*s);
    }
    fixes
}
