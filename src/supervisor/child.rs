//! Child processes of the supervisor: spawn, forward output, stop, reap.
//!
//! Every child is reaped: an unreaped (zombie) child keeps its pid and its iceoryx2 node lock,
//! so it would never be detected dead and its service slot never freed.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use shm_types::clock::monotonic_ns;

/// How a child's output reaches the terminal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// Lines on stderr, prefixed with `[name]`.
    Prefixed,
    /// The child writes straight to our stderr (the live status view).
    Inherit,
}

/// A running (or exited) child.
pub struct Child {
    process: std::process::Child,
    /// Last line the child wrote on stderr (its one-line error, if it failed).
    last_line: Arc<Mutex<String>>,
    /// The threads forwarding stdout and stderr; they end at EOF, after the child exited.
    forwarders: Vec<std::thread::JoinHandle<()>>,
    exit: Option<ExitStatus>,
}

impl Child {
    /// Starts `exe args…` in its own process group (so a Ctrl-C reaches only the supervisor,
    /// which then stops the children in order), dying with the supervisor (PR_SET_PDEATHSIG).
    pub fn spawn(exe: &Path, name: &str, args: &[String], output: Output) -> std::io::Result<Self> {
        let mut cmd = Command::new(exe);
        cmd.args(args).stdin(Stdio::null()).process_group(0);
        match output {
            Output::Prefixed => {
                cmd.stdout(Stdio::piped()).stderr(Stdio::piped());
            }
            Output::Inherit => {
                cmd.stdout(Stdio::from(dup_stderr()?))
                    .stderr(Stdio::inherit());
            }
        }
        // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let mut process = cmd.spawn()?;
        let last_line = Arc::new(Mutex::new(String::new()));
        let mut forwarders = Vec::new();
        if output == Output::Prefixed {
            if let Some(out) = process.stdout.take() {
                forwarders.push(forward(name, out, last_line.clone()));
            }
            if let Some(err) = process.stderr.take() {
                forwarders.push(forward(name, err, last_line.clone()));
            }
        }
        Ok(Self {
            process,
            last_line,
            forwarders,
            exit: None,
        })
    }

    pub fn pid(&self) -> u32 {
        self.process.id()
    }

    /// The last line the child printed (its error message when it failed). After the child
    /// exited, waits (up to 1 s) until its output has been read to the end, so the line is its
    /// real last one.
    pub fn last_line(&self) -> String {
        if self.exit.is_some() {
            let deadline = monotonic_ns() + 1_000_000_000;
            while self.forwarders.iter().any(|t| !t.is_finished()) && monotonic_ns() < deadline {
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        self.last_line.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Reaps the child if it exited; returns its status.
    pub fn poll_exit(&mut self) -> Option<ExitStatus> {
        if self.exit.is_none()
            && let Ok(Some(st)) = self.process.try_wait()
        {
            self.exit = Some(st);
        }
        self.exit
    }

    /// SIGTERM, then wait up to `grace`; SIGKILL if it is still alive. Always reaps.
    pub fn stop(&mut self, grace: Duration) -> ExitStatus {
        if let Some(st) = self.poll_exit() {
            return st;
        }
        self.signal(libc::SIGTERM);
        let deadline = monotonic_ns() + grace.as_nanos() as u64;
        while monotonic_ns() < deadline {
            if let Some(st) = self.poll_exit() {
                return st;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let _ = self.process.kill();
        match self.process.wait() {
            Ok(st) => {
                self.exit = Some(st);
                st
            }
            // wait() only fails if the child was already reaped, which poll_exit records.
            Err(_) => self.exit.unwrap_or_else(|| ExitStatus::from_raw_status(0)),
        }
    }

    pub fn signal(&self, sig: libc::c_int) {
        // SAFETY: plain kill(2) on our own child's pid.
        unsafe {
            libc::kill(self.process.id() as libc::pid_t, sig);
        }
    }
}

trait FromRaw {
    fn from_raw_status(raw: i32) -> Self;
}
impl FromRaw for ExitStatus {
    fn from_raw_status(raw: i32) -> Self {
        std::os::unix::process::ExitStatusExt::from_raw(raw)
    }
}

/// "exit 1", "signal 9 (SIGKILL)".
pub fn describe(st: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (st.code(), st.signal()) {
        (Some(c), _) => format!("exit {c}"),
        (None, Some(9)) => "signal 9 (SIGKILL)".into(),
        (None, Some(15)) => "signal 15 (SIGTERM)".into(),
        (None, Some(s)) => format!("signal {s}"),
        _ => "unknown status".into(),
    }
}

fn dup_stderr() -> std::io::Result<std::os::fd::OwnedFd> {
    use std::os::fd::AsFd;
    std::io::stderr().as_fd().try_clone_to_owned()
}

fn forward(
    name: &str,
    stream: impl std::io::Read + Send + 'static,
    last: Arc<Mutex<String>>,
) -> std::thread::JoinHandle<()> {
    let prefix = format!("[{name}] ");
    std::thread::spawn(move || {
        let reader = BufReader::new(stream);
        for line in reader.lines() {
            let Ok(line) = line else { break };
            let mut err = std::io::stderr().lock();
            let _ = writeln!(err, "{prefix}{line}");
            if let Ok(mut l) = last.lock() {
                *l = line;
            }
        }
    })
}
