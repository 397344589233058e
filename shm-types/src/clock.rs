//! CLOCK_MONOTONIC time, absolute sleeps, a timerfd for WaitSets, and the stop latch.
//!
//! CLOCK_MONOTONIC is system-wide on Linux, so a stamp taken in one process can be compared
//! with one taken in another: that is what makes the cross-process latency hops meaningful.

use core::sync::atomic::{AtomicBool, Ordering};
use core::time::Duration;

use iceoryx2::prelude::{FileDescriptor, FileDescriptorBased, SynchronousMultiplexing};
use iceoryx2_bb_posix::signal::SignalHandler;

/// A source of time in CLOCK_MONOTONIC nanoseconds. Drivers stamp samples through it so that the
/// same code runs on the real clock and on a simulator's virtual clock.
pub trait Clock {
    fn now_ns(&self) -> u64;
}

/// The system's CLOCK_MONOTONIC.
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        monotonic_ns()
    }
}

/// CLOCK_MONOTONIC now, in ns.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn timespec_of(ns: u64) -> libc::timespec {
    libc::timespec {
        tv_sec: (ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (ns % 1_000_000_000) as libc::c_long,
    }
}

/// Sleeps until CLOCK_MONOTONIC reaches `t_ns` (absolute, so periodic loops do not drift).
/// Returns `false` if a stop was requested before the deadline (a signal interrupts the sleep).
pub fn sleep_until_ns(t_ns: u64) -> bool {
    let ts = timespec_of(t_ns);
    loop {
        if stop_requested() {
            return false;
        }
        // SAFETY: valid timespec, no remainder pointer needed for TIMER_ABSTIME.
        let r = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                core::ptr::null_mut(),
            )
        };
        match r {
            0 => return !stop_requested(),
            libc::EINTR => continue,
            _ => return !stop_requested(), // EINVAL cannot happen with a normalised timespec
        }
    }
}

static STOP: AtomicBool = AtomicBool::new(false);

/// True once SIGINT or SIGTERM arrived (or [`request_stop`] was called).
///
/// iceoryx2's signal handler resets its "last signal" when read, so this latches it: every part of
/// a process sees the request, whichever part looked first.
pub fn stop_requested() -> bool {
    if STOP.load(Ordering::Relaxed) {
        return true;
    }
    if SignalHandler::termination_requested() {
        STOP.store(true, Ordering::Relaxed);
        return true;
    }
    false
}

/// Latches a stop request (e.g. when a WaitSet reported a termination signal).
pub fn request_stop() {
    STOP.store(true, Ordering::Relaxed);
}

/// A CLOCK_MONOTONIC timerfd that a WaitSet can wait on (`attach_notification`): sub-ms accurate,
/// unlike `attach_interval`, whose epoll timeout is rounded up to whole milliseconds.
#[derive(Debug)]
pub struct TimerFd {
    fd: FileDescriptor,
}

impl TimerFd {
    /// A disarmed timer.
    pub fn new() -> std::io::Result<Self> {
        // SAFETY: plain syscall; the result is checked.
        let raw = unsafe {
            libc::timerfd_create(
                libc::CLOCK_MONOTONIC,
                libc::TFD_NONBLOCK | libc::TFD_CLOEXEC,
            )
        };
        if raw < 0 {
            return Err(std::io::Error::last_os_error());
        }
        let fd = FileDescriptor::new(raw).ok_or_else(|| {
            std::io::Error::other("timerfd_create returned a descriptor iceoryx2 cannot own")
        })?;
        Ok(Self { fd })
    }

    /// A timer firing every `period`, first after one period.
    pub fn periodic(period: Duration) -> std::io::Result<Self> {
        let t = Self::new()?;
        t.arm_at(monotonic_ns() + period.as_nanos() as u64, period)?;
        Ok(t)
    }

    /// Fires at absolute CLOCK_MONOTONIC time `first_ns`, then every `period` (0 = once).
    pub fn arm_at(&self, first_ns: u64, period: Duration) -> std::io::Result<()> {
        let spec = libc::itimerspec {
            it_interval: timespec_of(period.as_nanos() as u64),
            it_value: timespec_of(first_ns.max(1)),
        };
        // SAFETY: valid fd and itimerspec.
        let r = unsafe {
            libc::timerfd_settime(
                self.fd.native_handle(),
                libc::TFD_TIMER_ABSTIME,
                &spec,
                core::ptr::null_mut(),
            )
        };
        if r < 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(())
    }

    /// Must be called on every wake-up. Returns the number of expirations since the last call
    /// (more than 1 means ticks were missed).
    pub fn consume(&self) -> u64 {
        let mut n: u64 = 0;
        // SAFETY: reads 8 bytes into a u64; non-blocking fd.
        let r = unsafe {
            libc::read(
                self.fd.native_handle(),
                (&mut n as *mut u64).cast::<libc::c_void>(),
                8,
            )
        };
        if r == 8 { n } else { 0 }
    }
}

impl FileDescriptorBased for TimerFd {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for TimerFd {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sleep_until_reaches_the_deadline() {
        let t0 = monotonic_ns();
        assert!(sleep_until_ns(t0 + 2_000_000));
        assert!(monotonic_ns() >= t0 + 2_000_000);
        // A deadline in the past returns at once.
        assert!(sleep_until_ns(t0));
    }

    #[test]
    fn timerfd_counts_expirations() {
        let t = TimerFd::new().unwrap();
        assert_eq!(t.consume(), 0, "a disarmed timer has not expired");
        t.arm_at(monotonic_ns() + 1_000_000, Duration::from_millis(1))
            .unwrap();
        // Wait on the fd itself with poll(), not a sleep: a 3-period wait must see >= 1 expiry.
        let mut pfd = libc::pollfd {
            // SAFETY: the fd stays owned by `t`, which outlives the poll.
            fd: unsafe { t.file_descriptor().native_handle() },
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd.
        let r = unsafe { libc::poll(&mut pfd, 1, 5_000) };
        assert_eq!(r, 1);
        assert!(t.consume() >= 1);
    }
}
