//! A pseudo-terminal whose slave side plays a receiver's serial port (the machines have no
//! UART; the producer opens the slave path with `serialport` exactly as it opens /dev/ttyAMA0).

pub struct Pty {
    pub master: libc::c_int,
    pub slave_path: String,
}

impl Pty {
    pub fn open() -> Self {
        // SAFETY: plain libc calls on descriptors this test owns; results are checked.
        unsafe {
            let m = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY | libc::O_NONBLOCK);
            assert!(m >= 0, "posix_openpt failed");
            // Not inherited by the producer: closing it here must hang the line up.
            assert_eq!(libc::fcntl(m, libc::F_SETFD, libc::FD_CLOEXEC), 0);
            assert_eq!(libc::grantpt(m), 0);
            assert_eq!(libc::unlockpt(m), 0);
            let mut name = [0 as libc::c_char; 128];
            assert_eq!(libc::ptsname_r(m, name.as_mut_ptr(), name.len()), 0);
            let path = std::ffi::CStr::from_ptr(name.as_ptr())
                .to_string_lossy()
                .into_owned();
            // Raw mode before the producer opens it, so bytes written early are not cooked.
            let cpath = std::ffi::CString::new(path.clone()).unwrap();
            let s = libc::open(cpath.as_ptr(), libc::O_RDWR | libc::O_NOCTTY);
            assert!(s >= 0, "cannot open {path}");
            let mut t: libc::termios = std::mem::zeroed();
            assert_eq!(libc::tcgetattr(s, &mut t), 0);
            libc::cfmakeraw(&mut t);
            assert_eq!(libc::tcsetattr(s, libc::TCSANOW, &t), 0);
            libc::close(s);
            Self {
                master: m,
                slave_path: path,
            }
        }
    }

    /// Non-blocking write; a full buffer (nobody reading yet) drops the rest, like a UART.
    pub fn write(&self, data: &[u8]) {
        // SAFETY: valid fd and buffer.
        unsafe {
            libc::write(self.master, data.as_ptr().cast(), data.len());
        }
    }

    /// Reads (and discards) whatever the producer wrote (nothing is expected).
    pub fn drain(&self) {
        let mut buf = [0u8; 256];
        // SAFETY: valid fd and buffer; non-blocking.
        unsafe { while libc::read(self.master, buf.as_mut_ptr().cast(), buf.len()) > 0 {} }
    }

    pub fn close(&mut self) {
        if self.master >= 0 {
            // SAFETY: closing our own fd once.
            unsafe { libc::close(self.master) };
            self.master = -1;
        }
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        self.close();
    }
}
