//! End to end over a pseudo-terminal: a fake NEO-M8P writes UBX into the master side; the real
//! `agriloc producer gnss backend=hw device=<slave>` process opens the slave with `serialport`
//! and publishes `GnssFix` samples, which this test receives from shared memory. Then the fake
//! receiver is unplugged (master closed) and the producer's health reports the disconnect.

mod common;

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use agriloc_gnss::sim::SimReceiver;
use agriloc_producer_runtime::SimContext;
use agriloc_scenario::Scenario;
use shm_types::{Backend, GnssFix, Ipc, Namespace, Role, Subscriber};

use common::pty::Pty;

struct Producer(Child);

impl Producer {
    /// SIGTERM, then the exit status (a clean stop flushes the capture file).
    fn stop(mut self) -> std::process::ExitStatus {
        // SAFETY: signalling our own child by pid.
        unsafe { libc::kill(self.0.id() as libc::pid_t, libc::SIGTERM) };
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            if let Some(st) = self.0.try_wait().unwrap() {
                return st;
            }
            assert!(Instant::now() < deadline, "the producer ignores SIGTERM");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Producer {
    fn drop(&mut self) {
        // SAFETY: signalling our own child by pid.
        unsafe { libc::kill(self.0.id() as libc::pid_t, libc::SIGTERM) };
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `agriloc producer gnss backend=hw device=DEVICE` in namespace `ns_name`, plus a status-role
/// handle with subscribers to its fixes and its health.
struct HwProducer {
    producer: Producer,
    sub: Subscriber<GnssFix>,
    health: Subscriber<shm_types::Health>,
    _ipc: Ipc,
}

fn start_hw_producer(ns_name: &str, device: &str, duration_s: u32, extra: &[String]) -> HwProducer {
    let child = Command::new(env!("CARGO_BIN_EXE_agriloc"))
        .args(["producer", "gnss", "--ns", ns_name, "--duration"])
        .arg(duration_s.to_string())
        .arg("backend=hw")
        .arg(format!("device={device}"))
        .args(extra)
        .arg("read_timeout_ms=20")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn agriloc");
    let producer = Producer(child);
    let ns = Namespace::new(ns_name).unwrap();
    let ipc = Ipc::open(&ns, Role::Status).unwrap();
    let sub = ipc.subscriber(&shm_types::service::GNSS, 64).unwrap();
    let health = ipc
        .subscriber(&shm_types::service::health(Role::Gnss), 16)
        .unwrap();
    HwProducer {
        producer,
        sub,
        health,
        _ipc: ipc,
    }
}

#[test]
fn hw_producer_reads_a_pty_and_publishes_fixes() {
    let ns_name = format!("t-gnsspty-{}", std::process::id());
    let mut pty = Pty::open();
    let HwProducer {
        mut producer,
        sub,
        health,
        _ipc,
    } = start_hw_producer(&ns_name, &pty.slave_path, 60, &[]);

    // The fake receiver: the simulator's exact M8P bytes (RTK fixed at the start of the demo
    // scenario), one epoch every 50 ms.
    let ctx = SimContext::new(Scenario::default(), Some(5), 1_000_000_000);
    let mut rx = SimReceiver::new(&ctx);
    let mut bytes = Vec::new();
    let mut fixes: Vec<GnssFix> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    while fixes.len() < 20 {
        assert!(
            Instant::now() < deadline,
            "only {} fixes received",
            fixes.len()
        );
        if let Ok(Some(status)) = producer.0.try_wait() {
            panic!("producer exited early: {status}");
        }
        bytes.clear();
        rx.produce(&mut bytes);
        // Split each epoch over two writes, as a UART delivers it.
        let half = bytes.len() / 2;
        pty.write(&bytes[..half]);
        pty.write(&bytes[half..]);
        pty.drain();
        std::thread::sleep(Duration::from_millis(50));
        sub.update_connections();
        while let Ok(Some(s)) = sub.receive() {
            fixes.push(*s);
        }
    }
    // The first epochs may have been written before the producer opened the port: only
    // their order and content are checked.
    for w in fixes.windows(2) {
        assert!(
            w[1].header.t_meas_ns > w[0].header.t_meas_ns,
            "t_meas increases"
        );
        assert_eq!(w[1].itow_ms, w[0].itow_ms + 200, "5 Hz, no epoch lost");
        assert_eq!(w[1].header.seq, w[0].header.seq + 1);
    }
    let d = ctx.scenario.datum;
    for f in &fixes {
        assert_eq!(f.header.backend(), Backend::Hw);
        assert_eq!((f.fix_type, f.carr_soln), (3, GnssFix::CARR_FIXED));
        assert!(f.has(GnssFix::FLAG_RELPOS_VALID) && f.has(GnssFix::FLAG_HIGH_PRECISION));
        assert!(f.has(GnssFix::FLAG_CLOSED_BY_EOE));
        assert!((f.lat_deg - d.lat_deg).abs() < 1e-3 && (f.lon_deg - d.lon_deg).abs() < 1e-3);
        // Origin at the base: ENU = the RELPOSNED vector. The antenna (0.3 m ahead of the
        // reference point) starts at (5.3, 5.0) and drives east along the first row.
        assert_eq!(f.enu_origin, GnssFix::ENU_BASE);
        assert!(
            (5.25..6.5).contains(&f.enu_m[0]) && (f.enu_m[1] - 5.0).abs() < 0.05,
            "{:?}",
            f.enu_m
        );
    }

    // Unplug: the producer sees EIO/EOF, counts the disconnect and keeps trying to reopen.
    pty.close();
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        assert!(
            Instant::now() < deadline,
            "no disconnect reported in health/gnss"
        );
        health.update_connections();
        let mut seen = false;
        while let Ok(Some(h)) = health.receive() {
            if h.counter("disconnects").unwrap_or(0) >= 1 {
                assert!(h.counter("epochs").unwrap_or(0) >= 20);
                assert_eq!(h.counter("ubx_bad_checksum"), Some(0));
                seen = true;
            }
        }
        if seen {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        producer.0.try_wait().unwrap().is_none(),
        "the producer survives the unplug"
    );
}

/// The fake receiver's side of the test: writes one simulated epoch per call (split over two
/// writes, as a UART delivers it) and collects what the producer published.
struct Bench {
    rx: SimReceiver,
    bytes: Vec<u8>,
    fixes: Vec<GnssFix>,
}

impl Bench {
    fn new(ctx: &SimContext) -> Self {
        Self {
            rx: SimReceiver::new(ctx),
            bytes: Vec::new(),
            fixes: Vec::new(),
        }
    }

    /// One epoch into `pty` every 50 ms (the receiver's pacing, not a synchronisation) until
    /// `done` holds for the fixes received so far.
    fn feed_until(
        &mut self,
        pty: &Pty,
        producer: &mut Producer,
        sub: &Subscriber<GnssFix>,
        what: &str,
        done: impl Fn(&[GnssFix]) -> bool,
    ) {
        let deadline = Instant::now() + Duration::from_secs(30);
        while !done(&self.fixes) {
            assert!(
                Instant::now() < deadline,
                "{what}: only {} fixes received",
                self.fixes.len()
            );
            if let Ok(Some(status)) = producer.0.try_wait() {
                panic!("producer exited early: {status}");
            }
            self.bytes.clear();
            self.rx.produce(&mut self.bytes);
            let half = self.bytes.len() / 2;
            pty.write(&self.bytes[..half]);
            pty.write(&self.bytes[half..]);
            pty.drain();
            std::thread::sleep(Duration::from_millis(50));
            sub.update_connections();
            while let Ok(Some(s)) = sub.receive() {
                self.fixes.push(*s);
            }
        }
    }
}

/// Waits (generously) for a health report of the producer that satisfies `ok`.
fn wait_health(
    health: &Subscriber<shm_types::Health>,
    what: &str,
    ok: impl Fn(&shm_types::Health) -> bool,
) -> shm_types::Health {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        assert!(Instant::now() < deadline, "health/gnss never showed {what}");
        health.update_connections();
        while let Ok(Some(h)) = health.receive() {
            if ok(&h) {
                return *h;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The receiver is unplugged and comes back as another device node (as a USB receiver does,
/// /dev/ttyACM0 → /dev/ttyACM1), behind the stable name the producer was given (a udev-style
/// symlink): the producer reopens the name with backoff and publishes again.
#[test]
fn hw_producer_reopens_a_replugged_receiver_behind_a_symlink() {
    let ns_name = format!("t-gnssreopen-{}", std::process::id());
    let dir = std::env::temp_dir().join(format!("agriloc-gnss-reopen-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let link = dir.join("ttyGNSS");
    let mut first = Pty::open();
    // Opened now, so that it cannot reuse the first one's node number: the symlink really moves.
    let second = Pty::open();
    assert_ne!(first.slave_path, second.slave_path);
    std::os::unix::fs::symlink(&first.slave_path, &link).unwrap();

    let HwProducer {
        mut producer,
        sub,
        health,
        _ipc,
    } = start_hw_producer(&ns_name, link.to_str().unwrap(), 90, &[]);

    let ctx = SimContext::new(Scenario::default(), Some(5), 1_000_000_000);
    let mut bench = Bench::new(&ctx);
    bench.feed_until(&first, &mut producer, &sub, "before the unplug", |f| {
        f.len() >= 5
    });

    // Unplug: the name goes away with the node (removed first, so that a pty another process
    // opens meanwhile, which may reuse the node's number, is never reached through it); the
    // producer's reopen attempts fail until the name points at the new node.
    std::fs::remove_file(&link).unwrap();
    first.close();
    let h = wait_health(&health, "the disconnect", |h| {
        h.counter("disconnects").unwrap_or(0) >= 1
    });
    assert_eq!(h.counter("reopens"), Some(0));
    assert_eq!(
        h.state,
        shm_types::Health::STATE_DEGRADED,
        "{}",
        h.message()
    );
    std::os::unix::fs::symlink(&second.slave_path, &link).unwrap();

    let before = bench.fixes.len();
    let last_itow = bench.fixes[before - 1].itow_ms;
    bench.feed_until(&second, &mut producer, &sub, "after the replug", |f| {
        f.len() >= before + 5
    });
    let h = wait_health(&health, "the reopen", |h| {
        h.counter("reopens").unwrap_or(0) >= 1
            && h.counter("epochs").unwrap_or(0) as usize >= before + 5
    });
    assert_eq!(h.counter("disconnects"), Some(1), "one unplug, one loss");
    // (The producer loop keeps the state DEGRADED for a while after an error; the message is
    // already the fix line again.)
    assert!(h.message().starts_with("RTK fixed"), "{}", h.message());
    let after = &bench.fixes[before..];
    assert!(
        after[0].itow_ms > last_itow,
        "fixes resume with later epochs"
    );
    for w in after.windows(2) {
        assert_eq!(w[1].itow_ms, w[0].itow_ms + 200, "5 Hz, no epoch lost");
        assert_eq!(w[1].header.seq, w[0].header.seq + 1);
    }
    for f in after {
        assert_eq!(f.header.backend(), Backend::Hw);
        assert_eq!((f.fix_type, f.carr_soln), (3, GnssFix::CARR_FIXED));
    }
    assert!(
        producer.0.try_wait().unwrap().is_none(),
        "the producer survives the unplug"
    );
    drop(producer);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `capture=FILE` on the hardware backend, then that file through the replay backend: the same
/// epochs come back (iTOW, position, flags) with the same measurement-time spacing, since a
/// capture keeps each read's host time.
#[test]
fn a_hw_capture_replays_to_the_same_fixes_and_spacing() {
    let pid = std::process::id();
    let capture = std::env::temp_dir().join(format!("agriloc-gnss-capture-{pid}.txt"));
    let ns_name = format!("t-gnsscap-{pid}");
    let pty = Pty::open();
    let HwProducer {
        mut producer,
        sub,
        health: _,
        _ipc,
    } = start_hw_producer(
        &ns_name,
        &pty.slave_path,
        60,
        &[format!("capture={}", capture.display())],
    );
    let ctx = SimContext::new(Scenario::default(), Some(5), 1_000_000_000);
    let mut bench = Bench::new(&ctx);
    bench.feed_until(&pty, &mut producer, &sub, "live", |f| f.len() >= 12);
    let status = producer.stop();
    assert!(status.success(), "hw producer stopped with {status}");
    sub.update_connections();
    while let Ok(Some(s)) = sub.receive() {
        bench.fixes.push(*s);
    }
    let live = bench.fixes;
    let text = std::fs::read_to_string(&capture).unwrap();
    assert!(
        text.starts_with("# agriloc-capture v1 gnss backend=hw"),
        "{}",
        text.lines().next().unwrap_or("")
    );

    let replayed = common::replay_gnss(
        capture.to_str().unwrap(),
        "max",
        "gnsscaprp",
        Duration::from_secs(60),
    );
    // The live producer may have been stopped between an epoch's NAV-PVT and its EOE; the
    // replay then closes that epoch at the end of the file.
    let extra = replayed.len().checked_sub(live.len());
    assert!(
        extra == Some(0)
            || (extra == Some(1) && !replayed.last().unwrap().has(GnssFix::FLAG_CLOSED_BY_EOE)),
        "{} live, {} replayed",
        live.len(),
        replayed.len()
    );
    for (l, r) in live.iter().zip(&replayed) {
        assert_eq!(r.header.backend(), Backend::Replay);
        assert_eq!(
            (l.itow_ms, l.fix_type, l.carr_soln, l.num_sv, l.flags),
            (r.itow_ms, r.fix_type, r.carr_soln, r.num_sv, r.flags)
        );
        assert_eq!(
            (l.lat_deg, l.lon_deg, l.height_m, l.enu_m, l.relpos_ned_m),
            (r.lat_deg, r.lon_deg, r.height_m, r.enu_m, r.relpos_ned_m),
            "iTOW {}: bit-identical positions",
            l.itow_ms
        );
    }
    let spacing = |f: &[GnssFix]| -> Vec<u64> {
        f.windows(2)
            .map(|w| w[1].header.t_meas_ns - w[0].header.t_meas_ns)
            .collect()
    };
    assert_eq!(
        spacing(&live),
        spacing(&replayed[..live.len()]),
        "t_meas spacing kept to the nanosecond"
    );
    let _ = std::fs::remove_file(&capture);
}

/// `agriloc gnss configure base --device PTY --wait-survey` end to end: a fake base on the
/// master side acknowledges every configuration frame, answers the MON-VER poll, then (once
/// polled for NAV-SVIN) reports a survey-in converging to valid; the command prints each step,
/// the progress lines, and exits 0.
#[test]
fn configure_base_wait_survey_prints_progress_until_valid() {
    use agriloc_gnss::framer::{Frame, Framer, FramerEvent, write_ubx};
    use agriloc_gnss::nav::NavSvin;
    let pty = Pty::open();
    let fd = pty.master;
    let slave = pty.slave_path.clone();
    let frame = |class: u8, id: u8, p: &[u8]| {
        let mut f = vec![0u8; p.len() + 8];
        let n = write_ubx(&mut f, class, id, p).unwrap();
        f.truncate(n);
        f
    };
    let svin = |itow_ms: u32, dur_s: u32, acc_01mm: u32, valid: bool| {
        let sv = NavSvin {
            version: 0,
            itow_ms,
            dur_s,
            mean_ecef_cm: [0; 3],
            mean_ecef_hp_01mm: [0; 3],
            mean_acc_01mm: acc_01mm,
            obs: dur_s,
            valid,
            active: !valid,
        };
        frame(0x01, 0x3B, &sv.to_payload())
    };
    let mut script = vec![
        svin(1000, 10, 40_000, false),
        svin(2000, 20, 15_000, false),
        svin(3000, 30, 9_500, true),
    ]
    .into_iter();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop2 = stop.clone();
    let fake = std::thread::spawn(move || {
        let mut framer = Framer::new();
        let mut buf = [0u8; 512];
        let mut surveying = false;
        let mut cfg_frames = 0;
        while !stop2.load(std::sync::atomic::Ordering::Relaxed) {
            // SAFETY: the test's master fd (non-blocking), valid until the Pty is dropped,
            // which happens after this thread is joined.
            let n = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
            let mut replies = Vec::new();
            if n > 0 {
                framer.push(0, &buf[..n as usize], &mut |ev, _| {
                    let FramerEvent::Frame(Frame::Ubx(u)) = ev else {
                        return;
                    };
                    match (u.class, u.id, u.payload.len()) {
                        (0x0A, 0x04, 0) => {
                            let mut p = vec![0u8; 40];
                            p[..12].copy_from_slice(b"ROM CORE 3.0");
                            p[30..38].copy_from_slice(b"00080000");
                            replies.push(frame(0x0A, 0x04, &p));
                        }
                        (0x01, 0x3B, 0) => surveying = true,
                        (0x06, id, _) => {
                            cfg_frames += 1;
                            replies.push(frame(0x05, 0x01, &[0x06, id]));
                        }
                        _ => {}
                    }
                });
            }
            if surveying && let Some(f) = script.next() {
                replies.push(f);
            }
            for r in replies {
                pty.write(&r);
            }
            std::thread::sleep(Duration::from_millis(10)); // the receiver's pace
        }
        (pty, cfg_frames)
    });
    let out = Command::new(env!("CARGO_BIN_EXE_agriloc"))
        .args(["gnss", "configure", "base", "--device", &slave])
        .args(["--survey-min-s", "30", "--wait-survey", "--timeout", "30"])
        .output()
        .unwrap();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let (_pty, cfg_frames) = fake.join().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(cfg_frames, 10, "every CFG frame of the base list: {text}");
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines[0],
        "[1/11] MON-VER poll (is a u-blox receiver answering?): ROM CORE 3.0 / 00080000"
    );
    assert!(lines[1..11].iter().all(|l| l.ends_with(": ACK")), "{text}");
    assert_eq!(
        lines[11..],
        [
            format!("{slave}: configured (11 steps acknowledged)").as_str(),
            "survey-in 10 s, mean accuracy 4.000 m, 10 obs, valid 0, active 1",
            "survey-in 20 s, mean accuracy 1.500 m, 20 obs, valid 0, active 1",
            "survey-in 30 s, mean accuracy 0.950 m, 30 obs, valid 1, active 0",
            format!("{slave}: survey-in done: valid after 30 s, mean accuracy 0.950 m").as_str(),
        ]
    );
}

/// `agriloc gnss configure rover --device PTY --port usb` end to end: a fake receiver on the
/// master side records every frame and acknowledges it; the CFG-PRT is the USB layout (portID 3,
/// no mode/baudRate; checksum from a separate Python script) and the output messages go to USB.
/// `--baud` with `--port usb` is refused before the device is opened.
#[test]
fn configure_rover_port_usb_sends_the_usb_cfg_prt() {
    use agriloc_gnss::framer::{Frame, Framer, FramerEvent, write_ubx};
    let refused = Command::new(env!("CARGO_BIN_EXE_agriloc"))
        .args(["gnss", "configure", "rover", "--device", "/nonexistent"])
        .args(["--port", "usb", "--baud", "115200"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(
        err.contains("--port usb has no baud rate") && err.trim().lines().count() == 1,
        "{err}"
    );
    let pty = Pty::open();
    let fd = pty.master;
    let slave = pty.slave_path.clone();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop2 = stop.clone();
    let fake = std::thread::spawn(move || {
        let frame = |class: u8, id: u8, p: &[u8]| {
            let mut f = vec![0u8; p.len() + 8];
            let n = write_ubx(&mut f, class, id, p).unwrap();
            f.truncate(n);
            f
        };
        let mut framer = Framer::new();
        let mut buf = [0u8; 512];
        let mut got: Vec<Vec<u8>> = Vec::new();
        while !stop2.load(std::sync::atomic::Ordering::Relaxed) {
            // SAFETY: the test's master fd (non-blocking), valid until the Pty is dropped,
            // which happens after this thread is joined.
            let n = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
            let mut replies = Vec::new();
            if n > 0 {
                framer.push(0, &buf[..n as usize], &mut |ev, _| {
                    let FramerEvent::Frame(Frame::Ubx(u)) = ev else {
                        return;
                    };
                    got.push(u.bytes.to_vec());
                    if (u.class, u.id) == (0x0A, 0x04) {
                        let mut p = vec![0u8; 40];
                        p[..12].copy_from_slice(b"ROM CORE 3.0");
                        p[30..38].copy_from_slice(b"00080000");
                        replies.push(frame(0x0A, 0x04, &p));
                    } else {
                        replies.push(frame(0x05, 0x01, &[u.class, u.id]));
                    }
                });
            }
            for r in replies {
                pty.write(&r);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        (pty, got)
    });
    let out = Command::new(env!("CARGO_BIN_EXE_agriloc"))
        .args(["gnss", "configure", "rover", "--device", &slave])
        .args(["--port", "usb", "--no-save"])
        .output()
        .unwrap();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let (_pty, got) = fake.join().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(got.len(), 10, "{text}");
    assert_eq!(
        got[1],
        [
            0xB5, 0x62, 0x06, 0x00, 0x14, 0x00, 0x03, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
            0x00, 0x00, 0x00, 0x00, 0x21, 0x00, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x3F, 0x92
        ],
        "CFG-PRT USB, in UBX+RTCM3, out UBX"
    );
    assert!(
        got[3..9].iter().all(|f| f[8..14] == [0, 0, 0, 1, 0, 0]),
        "CFG-MSG rates on USB only"
    );
    assert_eq!(lines[1], "[2/10] CFG-PRT USB, in UBX+RTCM3, out UBX: ACK");
    assert_eq!(lines[3], "[4/10] CFG-MSG NAV-PVT on USB: ACK");
    assert_eq!(
        lines[10],
        format!("{slave}: configured (10 steps acknowledged)")
    );
}
