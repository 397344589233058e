//! The NTRIP client against a real caster on the loopback: RTKLIB's `str2str` (Debian package
//! `rtklib`; `.ci/run` installs it) serving a base's RTCM3 stream as an NTRIP 1.0 caster, and a
//! small in-test NTRIP 2.0 caster for the chunked transfer coding (str2str answers every
//! request with `ICY 200 OK`). The RTCM3 is built by `agriloc_gnss::rtcm3` (1005 + 1077 with
//! exact CRCs); some frames are corrupted on purpose and must never reach the receiver.
//!
//! Last, a live pipeline: `agriloc producer gnss backend=hw device=<pty> ntrip={...}` gets
//! corrections from str2str and writes them to the pty, where a fake receiver checks them and
//! answers each with UBX-RXM-RTCM, which the producer counts.

mod common;

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use agriloc_gnss::framer::{Frame, Framer, FramerEvent, write_ubx};
use agriloc_gnss::ntrip::{
    self, CorrectionSink, NtripError, NtripSettings, NtripShared, StreamEntry,
};
use agriloc_gnss::rtcm3;
use common::{TempDir, wait_for};

const BASE_ECEF: [f64; 3] = [4_201_575.260_6, 177_946.681_3, 4_779_209.116_2];

/// A free loopback port (bound and released; the caster binds it next).
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// 100 ms of a base's stream; every `corrupt_every`-th epoch has one payload byte flipped in
/// its 1077 (its CRC no longer matches). Returns (bytes, valid frames in them).
fn epoch_bytes(i: u64, corrupt_every: u64) -> (Vec<u8>, u64) {
    let tow = 345_600_000 + (i as u32) * 100;
    let m1005 = if i.is_multiple_of(10) {
        rtcm3::msg1005(42, BASE_ECEF)
    } else {
        Vec::new()
    };
    let mut m1077 = rtcm3::msg1077(42, tow, &[2, 5, 12, 13, 15, 18, 21, 25, 29]);
    let mut valid = u64::from(!m1005.is_empty()) + 1;
    if corrupt_every > 0 && i % corrupt_every == corrupt_every - 1 {
        m1077[20] ^= 0x5A;
        valid -= 1;
    }
    let mut out = m1005;
    out.extend(m1077);
    (out, valid)
}

/// Counters of what a feeder sent.
#[derive(Default)]
struct Fed {
    epochs: AtomicU64,
    corrupt: AtomicU64,
}

/// Writes epochs into `w` every 100 ms until it fails (the caster was killed) or `stop`.
fn feed(mut w: impl Write + Send + 'static, corrupt_every: u64, stop: Arc<AtomicBool>) -> Arc<Fed> {
    let fed = Arc::new(Fed::default());
    let f = fed.clone();
    std::thread::spawn(move || {
        let mut i = 0u64;
        while !stop.load(Ordering::Relaxed) {
            let (bytes, _) = epoch_bytes(i, corrupt_every);
            if w.write_all(&bytes).and_then(|()| w.flush()).is_err() {
                return;
            }
            f.epochs.fetch_add(1, Ordering::Relaxed);
            if corrupt_every > 0 && i % corrupt_every == corrupt_every - 1 {
                f.corrupt.fetch_add(1, Ordering::Relaxed);
            }
            i += 1;
            std::thread::sleep(Duration::from_millis(100));
        }
    });
    fed
}

/// `str2str -out ntripc://user:pass@:PORT/MNT`, its input (stdin) fed with a base's stream.
struct Str2str {
    child: Child,
    stop: Arc<AtomicBool>,
    fed: Arc<Fed>,
}

impl Str2str {
    fn start(port: u16, corrupt_every: u64) -> Self {
        let mut child = Command::new("str2str")
            .args(["-out", &format!("ntripc://user:secret@:{port}/MNT")])
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| {
                panic!("cannot run str2str ({e}): install RTKLIB (apt-get install -y rtklib)")
            });
        let stdin: ChildStdin = child.stdin.take().unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let fed = feed(stdin, corrupt_every, stop.clone());
        wait_for(Duration::from_secs(20), "str2str listening", || {
            TcpStream::connect(("127.0.0.1", port)).ok()
        });
        Self { child, stop, fed }
    }

    fn kill(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Str2str {
    fn drop(&mut self) {
        self.kill();
    }
}

fn settings(port: u16, version: u8, password_file: &std::path::Path) -> NtripSettings {
    NtripSettings {
        caster: "127.0.0.1".into(),
        port,
        mountpoint: "MNT".into(),
        user: Some("user".into()),
        password_file: Some(password_file.to_owned()),
        gga_interval_s: 1.0,
        version,
        timeout_s: 5.0,
        corrections_device: None,
        corrections_baud: None,
    }
}

/// Collects what would go to the receiver.
#[derive(Clone, Default)]
struct VecSink(Arc<Mutex<Vec<u8>>>);

impl CorrectionSink for VecSink {
    fn send_frame(&mut self, frame: &[u8]) -> bool {
        self.0.lock().unwrap().extend_from_slice(frame);
        true
    }
}

/// (valid RTCM3 frames, bad CRCs) in `bytes`, re-framed from scratch.
fn reframe(bytes: &[u8]) -> (u64, u64, Vec<u16>) {
    let mut fr = Framer::new();
    let mut types = Vec::new();
    fr.push(0, bytes, &mut |ev, _| {
        if let FramerEvent::Frame(Frame::Rtcm3(f)) = ev {
            types.push(f.msg_type);
        }
    });
    (fr.stats().rtcm3_frames, fr.stats().rtcm3_bad_crc, types)
}

fn password(dir: &TempDir, name: &str, pw: &str) -> std::path::PathBuf {
    let p = dir.path(name);
    std::fs::write(&p, format!("{pw}\n")).unwrap();
    p
}

/// A client thread over `s`; stopped and joined on drop.
struct Client {
    shared: Arc<NtripShared>,
    sink: VecSink,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Client {
    fn start(s: NtripSettings) -> Self {
        let shared = Arc::new(NtripShared::default());
        let sink = VecSink::default();
        let (sh, mut sk) = (shared.clone(), sink.clone());
        let thread = std::thread::spawn(move || ntrip::run_client(&s, &sh, &mut sk));
        Self {
            shared,
            sink,
            thread: Some(thread),
        }
    }
}

impl Drop for Client {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[test]
fn str2str_source_table_and_refused_credentials() {
    let _g = common::heavy();
    let dir = TempDir::new("ntrip-table");
    let port = free_port();
    let _caster = Str2str::start(port, 0);
    let good = password(&dir, "pw", "secret");
    let bad = password(&dir, "bad", "wrong");

    for version in [1, 2] {
        let table: Vec<StreamEntry> =
            ntrip::fetch_sourcetable(&settings(port, version, &good)).unwrap();
        let names: Vec<&str> = table.iter().map(|e| e.mountpoint.as_str()).collect();
        assert_eq!(names, ["MNT"], "NTRIP {version}");
    }

    let shared = NtripShared::default();
    let s = settings(port, 1, &bad);
    let creds = s.credentials().unwrap();
    let e = ntrip::run_session(&s, creds.as_ref(), &shared, &mut VecSink::default()).unwrap_err();
    assert!(matches!(e, NtripError::Unauthorized { .. }), "{e:?}");
    assert_eq!(
        e.to_string(),
        format!(
            "ntrip caster 127.0.0.1:{port}: 401 Unauthorized for /MNT as user \"user\": check ntrip.user and the password in ntrip.password_file"
        )
    );
    // An unknown mountpoint: str2str answers with its table, which the error lists.
    let mut s = settings(port, 1, &good);
    s.mountpoint = "NOPE".into();
    let creds = s.credentials().unwrap();
    let e = ntrip::run_session(&s, creds.as_ref(), &shared, &mut VecSink::default()).unwrap_err();
    assert_eq!(
        e.to_string(),
        format!("ntrip caster 127.0.0.1:{port}: no mountpoint /NOPE (its source table lists: MNT)")
    );
    // Nothing reached the receiver.
    assert_eq!(shared.snapshot().frames_ok, 0);

    // The command line says the same.
    let out = Command::new(common::exe())
        .args([
            "gnss",
            "ntrip",
            "sourcetable",
            "--caster",
            "127.0.0.1",
            "--port",
        ])
        .arg(port.to_string())
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j = common::last_json(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(j["streams"][0]["mountpoint"], "MNT");
}

#[test]
fn str2str_stream_is_crc_checked_and_survives_a_caster_restart() {
    let _g = common::heavy();
    let dir = TempDir::new("ntrip-stream");
    let port = free_port();
    let mut caster = Str2str::start(port, 5);
    let client = Client::start(settings(port, 1, &password(&dir, "pw", "secret")));

    let st = wait_for(Duration::from_secs(60), "20 frames and 2 bad CRCs", || {
        let st = client.shared.snapshot();
        (st.frames_ok >= 20 && st.frames_bad_crc >= 2).then_some(st)
    });
    assert!(st.connected);
    assert_eq!(st.connects, 1);
    assert!(st.last_frame_ns.is_some());
    assert!(matches!(st.last_msg_type, 1005 | 1077));
    // Everything handed on re-frames without a single bad CRC: corrupt frames were dropped.
    let got = client.sink.0.lock().unwrap().clone();
    let (frames, bad, types) = reframe(&got);
    assert_eq!(bad, 0);
    assert!(frames >= st.frames_ok && frames > 0);
    assert!(types.contains(&1005) && types.contains(&1077), "{types:?}");
    // str2str relays bytes as they come: at 10 epochs/s of ~290 bytes the rate is well above
    // 1 kB/s once a full second was measured.
    let rate = wait_for(Duration::from_secs(30), "a bytes/s figure", || {
        let r = client.shared.snapshot().bytes_per_s;
        (r > 0.0).then_some(r)
    });
    assert!((1000.0..20_000.0).contains(&rate), "{rate} B/s");
    assert!(caster.fed.corrupt.load(Ordering::Relaxed) >= 2);

    // The caster dies: the client notices, says why, and retries with backoff.
    caster.kill();
    let st = wait_for(Duration::from_secs(30), "the disconnect", || {
        let st = client.shared.snapshot();
        (!st.connected && st.disconnects >= 1).then_some(st)
    });
    assert!(
        st.last_error
            .as_deref()
            .unwrap_or("")
            .contains(&format!("127.0.0.1:{port}")),
        "{:?}",
        st.last_error
    );
    wait_for(Duration::from_secs(30), "failed reconnects", || {
        (client.shared.snapshot().connect_failures >= 2).then_some(())
    });
    let before = client.shared.snapshot().frames_ok;
    // Restarted on the same port: the client is back within its backoff (≤ 30 s).
    let _caster = Str2str::start(port, 0);
    let st = wait_for(Duration::from_secs(60), "frames after the restart", || {
        let st = client.shared.snapshot();
        (st.connects >= 2 && st.frames_ok >= before + 10).then_some(st)
    });
    assert!(st.connected);
    assert!(st.last_error.is_none());
    let (_, bad, _) = reframe(&client.sink.0.lock().unwrap());
    assert_eq!(bad, 0);
}

/// What the in-test NTRIP 2.0 caster saw.
#[derive(Default)]
struct Seen {
    request: String,
    gga: Vec<String>,
}

/// One connection of an NTRIP 2.0 caster: checks the request, answers `HTTP/1.1 200 OK` with
/// the stream in odd-sized chunks (frames split across chunk boundaries), records the GGA
/// sentences the client sends; the last chunk is `0` (the caster ends the stream).
fn chunked_caster(listener: TcpListener, epochs: u64, seen: Arc<Mutex<Seen>>) -> u64 {
    let (mut c, _) = listener.accept().unwrap();
    c.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let mut req = Vec::new();
    let mut buf = [0u8; 1024];
    while !req.windows(4).any(|w| w == b"\r\n\r\n") {
        match c.read(&mut buf) {
            Ok(0) => panic!("client closed before its request"),
            Ok(n) => req.extend_from_slice(&buf[..n]),
            Err(_) => {}
        }
    }
    let request = String::from_utf8_lossy(&req).into_owned();
    let authorized = request.contains(&format!(
        "Authorization: Basic {}",
        ntrip::base64(b"user:secret")
    ));
    seen.lock().unwrap().request = request;
    if !authorized {
        let _ = c.write_all(b"HTTP/1.1 401 Unauthorized\r\nContent-Length: 0\r\n\r\n");
        return 0;
    }
    c.write_all(
        b"HTTP/1.1 200 OK\r\nNtrip-Version: Ntrip/2.0\r\nContent-Type: gnss/data\r\nTransfer-Encoding: chunked\r\n\r\n",
    )
    .unwrap();
    let mut valid = 0;
    let mut stream = Vec::new();
    for i in 0..epochs {
        let (b, v) = epoch_bytes(i, 4);
        stream.extend(b);
        valid += v;
    }
    let mut line = Vec::new();
    for (k, piece) in stream.chunks(97).enumerate() {
        c.write_all(format!("{:x}\r\n", piece.len()).as_bytes())
            .unwrap();
        c.write_all(piece).unwrap();
        c.write_all(b"\r\n").unwrap();
        if k % 3 == 0 {
            std::thread::sleep(Duration::from_millis(30));
        }
        // GGA arrives in-band.
        while let Ok(n) = c.read(&mut buf) {
            if n == 0 {
                break;
            }
            line.extend_from_slice(&buf[..n]);
        }
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    while !line.ends_with(b"\r\n") || line.is_empty() {
        if Instant::now() > deadline {
            break;
        }
        if let Ok(n) = c.read(&mut buf) {
            line.extend_from_slice(&buf[..n]);
        }
    }
    c.write_all(b"0\r\n\r\n").unwrap();
    seen.lock().unwrap().gga = String::from_utf8_lossy(&line)
        .lines()
        .map(str::to_owned)
        .collect();
    valid
}

#[test]
fn ntrip2_chunked_stream_with_gga_upload() {
    let dir = TempDir::new("ntrip-v2");
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let seen2 = seen.clone();
    let caster = std::thread::spawn(move || chunked_caster(listener, 60, seen2));

    let s = settings(port, 2, &password(&dir, "pw", "secret"));
    let creds = s.credentials().unwrap();
    let shared = NtripShared::default();
    // The rover's fix, as the producer sets it: the GGA the caster gets carries it.
    let mut fix = <shm_types::GnssFix as shm_types::Message>::zeroed();
    fix.fix_type = 3;
    fix.flags = shm_types::GnssFix::FLAG_GNSS_FIX_OK;
    fix.carr_soln = 2;
    fix.lat_deg = 45.5;
    fix.lon_deg = 4.25;
    fix.hmsl_m = 200.0;
    fix.height_m = 250.0;
    fix.num_sv = 17;
    shared.set_fix(&fix);
    let mut sink = VecSink::default();
    let e = ntrip::run_session(&s, creds.as_ref(), &shared, &mut sink).unwrap_err();
    assert_eq!(
        e.to_string(),
        format!("ntrip caster 127.0.0.1:{port}: the caster ended the chunked stream")
    );
    let valid = caster.join().unwrap();
    let st = shared.snapshot();
    assert_eq!(st.frames_ok, valid);
    assert_eq!(
        st.frames_bad_crc, 15,
        "every 4th of 60 epochs was corrupted"
    );
    // The chunk framing is removed exactly: the only bytes outside valid frames are the
    // corrupt frames' own.
    let len_1077 = rtcm3::msg1077(42, 0, &[2, 5, 12, 13, 15, 18, 21, 25, 29]).len() as u64;
    assert_eq!(st.junk_bytes, 15 * len_1077);
    let (frames, bad, _) = reframe(&sink.0.lock().unwrap());
    assert_eq!((frames, bad), (valid, 0));

    let seen = seen.lock().unwrap();
    assert!(
        seen.request.starts_with("GET /MNT HTTP/1.1\r\n"),
        "{}",
        seen.request
    );
    assert!(seen.request.contains("Ntrip-Version: Ntrip/2.0\r\n"));
    assert!(
        seen.request
            .contains(&format!("Host: 127.0.0.1:{port}\r\n"))
    );
    assert!(st.gga_sent >= 1);
    let gga = seen.gga.first().expect("a GGA sentence reached the caster");
    assert!(
        gga.starts_with("$GPGGA,") && gga.contains(",4530.00000,N,00415.00000,E,4,17,"),
        "{gga}"
    );
    let mut fr = Framer::new();
    fr.push(0, format!("{gga}\r\n").as_bytes(), &mut |_, _| {});
    assert_eq!(fr.stats().nmea_frames, 1, "GGA checksum valid: {gga}");
}

/// UBX-RXM-RTCM as the M8P sends it for a received message: version 2, flags, subType,
/// refStation, msgType.
fn rxm_rtcm(msg_type: u16) -> Vec<u8> {
    let mut p = [0u8; 8];
    p[0] = 2;
    p[4..6].copy_from_slice(&42u16.to_le_bytes());
    p[6..8].copy_from_slice(&msg_type.to_le_bytes());
    let mut out = vec![0u8; 16];
    let n = write_ubx(&mut out, 0x02, 0x32, &p).unwrap();
    out.truncate(n);
    out
}

#[test]
fn live_producer_writes_caster_corrections_to_the_receiver_port() {
    use shm_types::{Ipc, Namespace, Role};
    let _g = common::heavy();
    let dir = TempDir::new("ntrip-live");
    let port = free_port();
    let _caster = Str2str::start(port, 6);
    let pw = password(&dir, "pw", "secret");
    let pty = common::pty::Pty::open();
    let ns_name = common::unique_ns("ntrip-live");
    let ntrip_setting = format!(
        "ntrip={{caster=\"127.0.0.1\", port={port}, mountpoint=\"MNT\", user=\"user\", password_file=\"{}\", gga_interval_s=1, version=1}}",
        pw.display()
    );
    let running = common::Running::spawn(&[
        "producer",
        "gnss",
        "--ns",
        &ns_name,
        "--duration",
        "120",
        "backend=hw",
        &format!("device={}", pty.slave_path),
        "read_timeout_ms=20",
        &ntrip_setting,
    ]);
    let ns = Namespace::new(&ns_name).unwrap();
    let ipc = Ipc::open(&ns, Role::Status).unwrap();
    let health = ipc
        .subscriber(&shm_types::service::health(Role::Gnss), 16)
        .unwrap();

    // The fake receiver: reads the pty, checks each RTCM3 frame and answers it with RXM-RTCM;
    // sends the simulator's epochs so that the producer has a fix for GGA.
    let ctx = agriloc_producer_runtime::SimContext::new(
        agriloc_scenario::Scenario::default(),
        Some(5),
        1_000_000_000,
    );
    let mut rx = agriloc_gnss::sim::SimReceiver::new(&ctx);
    let mut fr = Framer::new();
    let mut received = 0u64;
    let mut ubx = Vec::new();
    let mut last_health = None;
    let deadline = Instant::now() + Duration::from_secs(90);
    loop {
        assert!(
            Instant::now() < deadline,
            "received {received} frames; health {:?}; producer stderr:\n{}",
            last_health.map(|h: shm_types::Health| h
                .counters()
                .iter()
                .map(|c| format!("{}={}", c.name.as_str(), c.value))
                .collect::<Vec<_>>()),
            running.stderr()
        );
        ubx.clear();
        rx.produce(&mut ubx);
        pty.write(&ubx);
        let mut buf = [0u8; 4096];
        let mut answers = Vec::new();
        loop {
            // SAFETY: valid fd and buffer; the master is non-blocking.
            let n = unsafe { libc::read(pty.master, buf.as_mut_ptr().cast(), buf.len()) };
            if n <= 0 {
                break;
            }
            fr.push(0, &buf[..n as usize], &mut |ev, _| {
                if let FramerEvent::Frame(Frame::Rtcm3(f)) = ev {
                    answers.push(f.msg_type);
                }
            });
        }
        received += answers.len() as u64;
        for t in answers {
            pty.write(&rxm_rtcm(t));
        }
        std::thread::sleep(Duration::from_millis(50));
        health.update_connections();
        while let Ok(Some(h)) = health.receive() {
            last_health = Some(*h);
        }
        if let Some(h) = &last_health {
            let c = |n: &str| h.counter(n).unwrap_or(-1);
            if received >= 30
                && c("ntrip_bad_crc") >= 2
                && c("rxm_rtcm") >= 20
                && c("ntrip_gga_sent") >= 1
                && c("ntrip_bytes_per_s") > 0
            {
                assert_eq!(c("ntrip_connected"), 1);
                assert!(
                    (0..5000).contains(&c("ntrip_age_ms")),
                    "{}",
                    c("ntrip_age_ms")
                );
                assert_eq!(c("rxm_rtcm_crc_failed"), 0);
                assert!(c("ntrip_written_bytes") > 0);
                assert_eq!(c("ntrip_write_errors"), 0);
                break;
            }
        }
    }
    // Only valid frames reached the receiver, none corrupt.
    assert_eq!(fr.stats().rtcm3_bad_crc, 0);
    assert!(fr.stats().rtcm3_frames >= 30);
    drop(running);
}
