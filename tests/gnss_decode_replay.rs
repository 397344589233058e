//! `agriloc gnss decode --json` on a real log, and the `replay` backend publishing a real log
//! through the same decoder into shared memory.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use shm_types::{Backend, GnssFix, Ipc, Namespace, Role};

const M8P: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../shared/data/ubx/gpsd/ublox-neo-m8p.log"
);
const BADCK2: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../shared/data/ubx/pyubx2/pygpsdata-BADCK2.log"
);

#[test]
fn decode_json_prints_one_object_per_epoch_and_counts_errors() {
    let out = Command::new(env!("CARGO_BIN_EXE_agriloc"))
        .args(["gnss", "decode", "--json", M8P])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 59);
    let first = &lines[0];
    for key in [
        "itow_ms",
        "lat_deg",
        "lon_deg",
        "height_m",
        "hmsl_m",
        "fix_type",
        "gnss_fix_ok",
        "carr_soln",
        "num_sv",
        "h_acc_m",
        "v_acc_m",
        "vel_ned_mps",
        "relpos_ned_m",
    ] {
        assert!(first.get(key).is_some(), "missing {key}");
    }
    assert_eq!(first["fix_type"], 3);
    assert_eq!(first["carr_soln"], 0);
    assert_eq!(first["gnss_fix_ok"], true);
    assert_eq!(first["vel_ned_mps"].as_array().unwrap().len(), 3);
    assert_eq!(
        first["relpos_ned_m"],
        serde_json::json!([0.0, 0.0, 0.0]),
        "present (all zero, not valid)"
    );
    assert_eq!(first["utc"], "2021-06-10T18:18:55.500Z");
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("59 epochs; 0 errors"), "{err}");
    assert!(
        err.contains("598 junk bytes") && err.contains("17 bytes of an incomplete frame"),
        "{err}"
    );

    let out = Command::new(env!("CARGO_BIN_EXE_agriloc"))
        .args(["gnss", "decode", BADCK2])
        .output()
        .unwrap();
    assert!(out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        err.contains("offset 758: UBX NAV-SAT (524-byte payload): bad checksum"),
        "{err}"
    );
    assert!(
        err.contains("1 epochs; 2 errors (2 bad UBX checksums"),
        "{err}"
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(text.lines().count(), 1);
}

#[test]
fn replay_backend_publishes_every_epoch_of_a_real_log() {
    let ns_name = format!("t-gnssreplay-{}", std::process::id());
    let ns = Namespace::new(&ns_name).unwrap();
    let ipc = Ipc::open(&ns, Role::Status).unwrap();
    let sub = ipc.subscriber(&shm_types::service::GNSS, 128).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_agriloc"))
        .args([
            "producer",
            "gnss",
            "--ns",
            &ns_name,
            "--duration",
            "60",
            "backend=replay",
            "speed=max",
        ])
        .arg(format!("file={M8P}"))
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut fixes: Vec<GnssFix> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        sub.update_connections();
        while let Ok(Some(s)) = sub.receive() {
            fixes.push(*s);
        }
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < deadline, "replay did not finish");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(
        status.success(),
        "the replay producer exits cleanly at the end of the file"
    );
    while let Ok(Some(s)) = sub.receive() {
        fixes.push(*s);
    }
    assert_eq!(fixes.len(), 59);
    for w in fixes.windows(2) {
        assert_eq!(
            w[1].header.t_meas_ns - w[0].header.t_meas_ns,
            250_000_000,
            "recorded spacing kept"
        );
        assert_eq!(w[1].itow_ms - w[0].itow_ms, 250);
    }
    assert!(
        fixes
            .iter()
            .all(|f| f.header.backend() == Backend::Replay && f.fix_type == 3)
    );
}
