//! An allocation-free epoll set over listeners and timers.
//!
//! iceoryx2's WaitSet allocates a vector on every wait; a 250 Hz loop that must not allocate
//! waits on its listeners' file descriptors directly instead.

use iceoryx2::prelude::FileDescriptorBased;

/// Up to `N` ready descriptors are reported per wait.
pub struct Poller<const N: usize> {
    epfd: libc::c_int,
    events: [libc::epoll_event; N],
}

impl<const N: usize> Poller<N> {
    pub fn new() -> std::io::Result<Self> {
        // SAFETY: plain syscall; checked.
        let epfd = unsafe { libc::epoll_create1(libc::EPOLL_CLOEXEC) };
        if epfd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(Self {
            epfd,
            events: [libc::epoll_event { events: 0, u64: 0 }; N],
        })
    }

    /// Watches `source` for readability; `token` identifies it in [`Poller::wait`]'s results.
    pub fn add(&self, source: &impl FileDescriptorBased, token: u64) -> std::io::Result<()> {
        // SAFETY: the descriptor is owned by `source`, which the caller keeps alive while it is
        // registered (a closed fd is removed from the epoll set by the kernel).
        let fd = unsafe { source.file_descriptor().native_handle() };
        let mut ev = libc::epoll_event {
            events: libc::EPOLLIN as u32,
            u64: token,
        };
        // SAFETY: valid epoll fd, valid event pointer.
        if unsafe { libc::epoll_ctl(self.epfd, libc::EPOLL_CTL_ADD, fd, &mut ev) } < 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(())
    }

    /// Waits up to `timeout_ms` and returns the tokens of the ready sources (empty on timeout
    /// or when a signal interrupted the wait).
    pub fn wait(&mut self, timeout_ms: i32) -> impl Iterator<Item = u64> + '_ {
        // SAFETY: the buffer holds N events.
        let n = unsafe {
            libc::epoll_wait(
                self.epfd,
                self.events.as_mut_ptr(),
                N as libc::c_int,
                timeout_ms,
            )
        };
        let n = if n < 0 { 0 } else { n as usize };
        self.events[..n].iter().map(|e| e.u64)
    }
}

impl<const N: usize> Drop for Poller<N> {
    fn drop(&mut self) {
        // SAFETY: we own the epoll fd.
        unsafe { libc::close(self.epfd) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::{TimerFd, monotonic_ns};
    use core::time::Duration;

    #[test]
    fn reports_the_ready_timer_by_token() {
        let mut p = Poller::<4>::new().unwrap();
        let t = TimerFd::new().unwrap();
        p.add(&t, 7).unwrap();
        assert_eq!(p.wait(0).count(), 0, "disarmed timer is not ready");
        t.arm_at(monotonic_ns() + 1_000_000, Duration::ZERO)
            .unwrap();
        let ready: Vec<u64> = p.wait(5_000).collect();
        assert_eq!(ready, vec![7]);
        assert_eq!(t.consume(), 1);
    }
}
