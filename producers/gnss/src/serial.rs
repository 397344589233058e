//! The real receiver link: a serial port through `serialport` (no libudev), behind the small
//! [`ByteLink`] trait so that a pty, a test double or the configuration tool plug in the same way.
//!
//! Reads wait at most the configured timeout (default 50 ms) so a stop request is noticed. An
//! unplugged USB receiver shows up as EIO or end-of-file: the port is dropped and reopened with
//! exponential backoff (100 ms → 5 s), each reopen and failed attempt counted.

use std::io::{Read, Write};
use std::time::Duration;

use shm_types::clock::{monotonic_ns, sleep_until_ns};

/// What one read produced.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ReadOutcome {
    /// `n` bytes are in the buffer.
    Data(usize),
    /// Nothing arrived within the timeout (or the link is waiting to reopen).
    Idle,
    /// The device was reopened: bytes before and after do not join up.
    Reopened,
    /// The device went away (EIO, EOF); a reopen is scheduled.
    Lost(String),
}

/// A bidirectional byte link to a receiver.
pub trait ByteLink {
    /// Reads what is available, waiting at most the link's timeout.
    fn read_chunk(&mut self, buf: &mut [u8]) -> ReadOutcome;
    /// Writes all of `data` (configuration frames).
    fn write_all(&mut self, data: &[u8]) -> Result<(), String>;
    /// Waits of the next reads at most this long, never longer than the link's own timeout
    /// (an epoch closing on an idle gap is noticed when the gap ends, not 50 ms later).
    fn limit_read_wait(&mut self, _max_wait: Duration) {}
    /// Changes the host side's baud rate (links without one ignore it).
    fn set_baud(&mut self, _baud: u32) -> Result<(), String> {
        Ok(())
    }
}

/// Counters of a serial link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    pub reopens: u64,
    pub open_failures: u64,
    pub disconnects: u64,
    pub read_errors: u64,
}

const BACKOFF_MIN_NS: u64 = 100_000_000;
const BACKOFF_MAX_NS: u64 = 5_000_000_000;

/// The reopen policy: the wait doubles after each failed open (100 ms → 5 s, so an absent
/// receiver costs a few opens a minute) and is back to 100 ms once an open succeeds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    delay_ns: u64,
}

impl Default for Backoff {
    fn default() -> Self {
        Self {
            delay_ns: BACKOFF_MIN_NS,
        }
    }
}

impl Backoff {
    /// The wait before the next open attempt.
    pub fn delay_ns(&self) -> u64 {
        self.delay_ns
    }
    /// An open failed: wait longer next time.
    pub fn failed(&mut self) {
        self.delay_ns = self.delay_ns.saturating_mul(2).min(BACKOFF_MAX_NS);
    }
    /// An open succeeded: the next loss is retried quickly.
    pub fn succeeded(&mut self) {
        self.delay_ns = BACKOFF_MIN_NS;
    }
}

/// A serial port that reopens itself.
pub struct SerialLink {
    path: String,
    baud: u32,
    timeout: Duration,
    port: Option<Box<dyn serialport::SerialPort>>,
    backoff: Backoff,
    next_open_ns: u64,
    stats: LinkStats,
}

fn open_port(
    path: &str,
    baud: u32,
    timeout: Duration,
) -> Result<Box<dyn serialport::SerialPort>, String> {
    serialport::new(path, baud)
        .timeout(timeout)
        .open()
        .map_err(|e| format!("cannot open serial port {path} at {baud} Bd: {e}"))
}

impl SerialLink {
    /// Opens the port; the error is one line naming the device.
    pub fn open(path: &str, baud: u32, timeout: Duration) -> Result<Self, String> {
        let port = open_port(path, baud, timeout)?;
        Ok(Self {
            path: path.to_owned(),
            baud,
            timeout,
            port: Some(port),
            backoff: Backoff::default(),
            next_open_ns: 0,
            stats: LinkStats::default(),
        })
    }

    pub fn path(&self) -> &str {
        &self.path
    }
    pub fn stats(&self) -> &LinkStats {
        &self.stats
    }
    pub fn is_open(&self) -> bool {
        self.port.is_some()
    }

    fn lose(&mut self, why: String) -> ReadOutcome {
        self.port = None;
        self.stats.disconnects += 1;
        self.next_open_ns = monotonic_ns() + self.backoff.delay_ns();
        ReadOutcome::Lost(format!(
            "{}: {why}; reopening in {} ms",
            self.path,
            self.backoff.delay_ns() / 1_000_000
        ))
    }
}

impl ByteLink for SerialLink {
    fn limit_read_wait(&mut self, max_wait: Duration) {
        let wait = max_wait.clamp(Duration::from_millis(1), self.timeout);
        if let Some(p) = &mut self.port {
            // Stores the value for the next poll(2); no system call.
            let _ = p.set_timeout(wait);
        }
    }

    fn read_chunk(&mut self, buf: &mut [u8]) -> ReadOutcome {
        let Some(port) = &mut self.port else {
            let now = monotonic_ns();
            if now < self.next_open_ns {
                // Wait (bounded by the read timeout) rather than spin.
                let wake = self.next_open_ns.min(now + self.timeout.as_nanos() as u64);
                sleep_until_ns(wake);
                return ReadOutcome::Idle;
            }
            return match open_port(&self.path, self.baud, self.timeout) {
                Ok(p) => {
                    self.port = Some(p);
                    self.stats.reopens += 1;
                    self.backoff.succeeded();
                    ReadOutcome::Reopened
                }
                Err(_) => {
                    self.stats.open_failures += 1;
                    self.backoff.failed();
                    self.next_open_ns = now + self.backoff.delay_ns();
                    ReadOutcome::Idle
                }
            };
        };
        match port.read(buf) {
            Ok(0) => self.lose("end of file (device unplugged?)".into()),
            Ok(n) => ReadOutcome::Data(n),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::Interrupted
                ) =>
            {
                ReadOutcome::Idle
            }
            Err(e) => {
                self.stats.read_errors += 1;
                self.lose(format!("read error: {e}"))
            }
        }
    }

    fn set_baud(&mut self, baud: u32) -> Result<(), String> {
        self.baud = baud;
        match &mut self.port {
            Some(p) => p
                .set_baud_rate(baud)
                .map_err(|e| format!("{}: cannot set {baud} Bd: {e}", self.path)),
            None => Ok(()),
        }
    }

    fn write_all(&mut self, data: &[u8]) -> Result<(), String> {
        let Some(port) = &mut self.port else {
            return Err(format!("{}: device not open", self.path));
        };
        port.write_all(data)
            .and_then(|()| port.flush())
            .map_err(|e| format!("{}: write failed: {e}", self.path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_to_five_seconds_and_resets_on_success() {
        let mut b = Backoff::default();
        let mut waits_ms = vec![b.delay_ns() / 1_000_000];
        for _ in 0..8 {
            b.failed();
            waits_ms.push(b.delay_ns() / 1_000_000);
        }
        assert_eq!(waits_ms, [100, 200, 400, 800, 1600, 3200, 5000, 5000, 5000]);
        b.succeeded();
        assert_eq!(b.delay_ns(), 100_000_000);
    }

    /// A real pty: the link reports the hang-up once, counts a failed reopen while the device
    /// is gone, and the wait before the next attempt has grown.
    #[test]
    fn a_hung_up_pty_is_lost_then_reopen_attempts_back_off() {
        // SAFETY: plain libc calls on descriptors this test owns; results are checked.
        let (master, path) = unsafe {
            let m = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY);
            assert!(m >= 0);
            assert_eq!(libc::grantpt(m), 0);
            assert_eq!(libc::unlockpt(m), 0);
            let mut name = [0 as libc::c_char; 128];
            assert_eq!(libc::ptsname_r(m, name.as_mut_ptr(), name.len()), 0);
            let p = std::ffi::CStr::from_ptr(name.as_ptr())
                .to_string_lossy()
                .into_owned();
            (m, p)
        };
        // Through a name of our own, removed at the unplug: the freed pty number may be taken
        // by another process's pty at once, which the reopen must not find.
        let name = std::env::temp_dir().join(format!("agriloc-serial-{}", std::process::id()));
        let _ = std::fs::remove_file(&name);
        std::os::unix::fs::symlink(&path, &name).unwrap();
        let name_s = name.display().to_string();
        let mut link = SerialLink::open(&name_s, 115_200, Duration::from_millis(20)).unwrap();
        std::fs::remove_file(&name).unwrap();
        // SAFETY: closing our own fd once: the line hangs up.
        unsafe { libc::close(master) };
        let mut buf = [0u8; 64];
        let mut lost = None;
        for _ in 0..100 {
            if let ReadOutcome::Lost(m) = link.read_chunk(&mut buf) {
                lost = Some(m);
                break;
            }
        }
        let lost = lost.expect("the hang-up is reported");
        assert!(
            lost.contains(&name_s) && lost.contains("reopening in 100 ms"),
            "{lost}"
        );
        assert!(!link.is_open());
        assert_eq!(link.stats().disconnects, 1);
        // The pty is gone: reads are idle while the reopen fails and the wait grows.
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while link.stats().open_failures == 0 {
            assert!(std::time::Instant::now() < deadline, "no reopen attempt");
            assert_eq!(link.read_chunk(&mut buf), ReadOutcome::Idle);
        }
        assert_eq!(link.backoff.delay_ns(), 200_000_000);
        assert_eq!(link.stats().reopens, 0);
    }
}
