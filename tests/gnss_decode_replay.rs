//! `agriloc gnss decode --json` on a real log, and the `replay` backend publishing a real log
//! through the same decoder into shared memory.

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

use shm_types::{Backend, GnssFix};

const M8P: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../shared/data/ubx/gpsd/ublox-neo-m8p.log"
);
const UBX_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/ubx");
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
    let fixes = common::replay_gnss(M8P, "max", "gnssreplay", Duration::from_secs(30));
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

/// `agriloc gnss decode --json FILE`: one parsed object per epoch (the process must succeed).
fn decode_json(path: &str) -> Vec<serde_json::Value> {
    let out = Command::new(env!("CARGO_BIN_EXE_agriloc"))
        .args(["gnss", "decode", "--json", path])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{path}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{path}: {e}: {l}")))
        .collect()
}

/// Every receiver log in the shared folder (gpsd's and pyubx2's), sorted.
fn every_log() -> Vec<String> {
    let mut logs = Vec::new();
    for sub in ["gpsd", "pyubx2"] {
        for e in std::fs::read_dir(format!("{UBX_DIR}/{sub}")).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "log") {
                logs.push(p.display().to_string());
            }
        }
    }
    logs.sort();
    assert_eq!(logs.len(), 17, "{logs:?}");
    logs
}

/// The CLI against gpsd's own decoding (the `.chk` TPV reports) on every gpsd log, matched by
/// UTC time, with the library oracle test's tolerances (`producers/gnss/tests/shared_logs.rs`).
#[test]
fn decode_cli_matches_gpsd_tpv_reports_on_every_gpsd_log() {
    let mut checked = 0;
    for log in every_log() {
        let Ok(chk) = std::fs::read_to_string(format!("{log}.chk")) else {
            continue;
        };
        let epochs = decode_json(&log);
        let tpvs: Vec<serde_json::Value> = chk
            .lines()
            .filter(|l| l.starts_with('{'))
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter(|v| v["class"] == "TPV")
            .collect();
        assert!(!tpvs.is_empty(), "{log}: no TPV in the .chk");
        // gpsd reports no TPV for the first epoch of a log (nor for m8n's last).
        assert!(epochs.len() > tpvs.len(), "{log}");
        for t in &tpvs {
            let time = t["time"].as_str().unwrap();
            let e = epochs
                .iter()
                .find(|e| e["utc"] == time)
                .unwrap_or_else(|| panic!("{log}: no decoded epoch at {time}"));
            let num = |v: &serde_json::Value, k: &str| {
                v[k].as_f64()
                    .unwrap_or_else(|| panic!("{log} {time}: {k} missing"))
            };
            for (ours, theirs, tol) in [
                ("lat_deg", "lat", 1e-9),
                ("lon_deg", "lon", 1e-9),
                ("height_m", "altHAE", 1e-3),
                ("h_acc_m", "eph", 1e-3),
            ] {
                let (a, b) = (num(e, ours), num(t, theirs));
                assert!(
                    (a - b).abs() <= tol,
                    "{log} {time}: {ours} {a} vs gpsd {theirs} {b}"
                );
            }
            let mode = match e["fix_type"].as_u64().unwrap() {
                2 => 2,
                3 | 4 => 3,
                _ => 1,
            };
            assert_eq!(t["mode"].as_u64(), Some(mode), "{log} {time}: mode");
            let status = match (e["carr_soln"].as_u64().unwrap(), e["diff_soln"] == true) {
                (2, _) => 3,
                (1, _) => 4,
                (_, true) => 2,
                _ => 1,
            };
            // gpsd leaves `status` out for a plain GNSS fix.
            assert_eq!(
                t["status"].as_u64().unwrap_or(1),
                status,
                "{log} {time}: status"
            );
            checked += 1;
        }
    }
    // m8p 58, m8n 22, zed-f9p-rtk 9, zed-f9p-hp 28, f9p-rtcm 1 (the shared README's counts).
    assert_eq!(checked, 58 + 22 + 9 + 28 + 1);
}

/// The replay backend and the decode CLI run the same decoder: on every shared log the
/// published fixes are the decoded epochs, one for one and in order.
#[test]
fn replay_backend_publishes_exactly_the_decoded_epochs_of_every_log() {
    let mut total = 0;
    for (i, log) in every_log().iter().enumerate() {
        let decoded = decode_json(log);
        let fixes = common::replay_gnss(log, "max", &format!("gnssrp{i}"), Duration::from_secs(60));
        assert_eq!(fixes.len(), decoded.len(), "{log}: epoch count");
        for (f, e) in fixes.iter().zip(&decoded) {
            let at = format!("{log} iTOW {}", f.itow_ms);
            assert_eq!(Some(u64::from(f.itow_ms)), e["itow_ms"].as_u64(), "{at}");
            assert_eq!(Some(u64::from(f.fix_type)), e["fix_type"].as_u64(), "{at}");
            assert_eq!(
                Some(u64::from(f.carr_soln)),
                e["carr_soln"].as_u64(),
                "{at}"
            );
            assert_eq!(Some(u64::from(f.num_sv)), e["num_sv"].as_u64(), "{at}");
            assert_eq!(
                f.has(GnssFix::FLAG_GNSS_FIX_OK),
                e["gnss_fix_ok"] == true,
                "{at}"
            );
            assert_eq!(f.header.backend(), Backend::Replay, "{at}");
            // JSON prints the shortest round-trip form; allow one ulp for its parser.
            for (v, k) in [
                (f.lat_deg, "lat_deg"),
                (f.lon_deg, "lon_deg"),
                (f.height_m, "height_m"),
                (f.hmsl_m, "hmsl_m"),
                (f.h_acc_m, "h_acc_m"),
                (f.v_acc_m, "v_acc_m"),
            ] {
                let j = e[k].as_f64().unwrap();
                assert!(
                    (v - j).abs() <= 1e-12 * j.abs().max(1.0),
                    "{at}: {k} {v} vs {j}"
                );
            }
        }
        total += fixes.len();
    }
    // Non-vacuous: 173 epochs over the 17 logs (the gpsd logs alone hold 124).
    assert_eq!(total, 173);
}

/// `speed=real` plays a log at its recorded pace: m8n's 24 epochs at 5 Hz span 4.6 s of
/// receiver time, and the fixes are published over about that much host time.
#[test]
fn replay_at_real_speed_takes_the_logs_span() {
    let log = format!("{UBX_DIR}/gpsd/ublox-neo-m8n.log");
    let started = Instant::now();
    let fixes = common::replay_gnss(&log, "real", "gnssreal", Duration::from_secs(60));
    let wall = started.elapsed();
    assert_eq!(fixes.len(), 24);
    let (first, last) = (&fixes[0], &fixes[23]);
    let span_ns = last.header.t_meas_ns - first.header.t_meas_ns;
    assert_eq!(span_ns, 4_600_000_000, "recorded spacing: 23 × 200 ms");
    // Host time between the first and the last publication: an epoch closes when the next
    // one's first bytes are played (the last at the end of the file), so the published span is
    // one epoch less than the receiver's; generous bounds for a loaded 2-core machine.
    let pub_span_s = (last.header.t_pub_ns - first.header.t_pub_ns) as f64 * 1e-9;
    eprintln!("m8n at speed=real: published over {pub_span_s:.3} s, whole run {wall:?}");
    assert!(
        (3.9..6.0).contains(&pub_span_s),
        "published over {pub_span_s:.3} s"
    );
    assert!(
        wall >= Duration::from_millis(4_400) && wall < Duration::from_secs(20),
        "the whole replay took {wall:?}"
    );
}
