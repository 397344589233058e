//! A real receiver log without NAV-EOE, replayed as the only sensor with `origin = "first"`
//! and the default configuration: its epochs close on the learned message set, the horizon is
//! chosen from the receiver's worst delay (and recorded), and fusion fuses every fix.

mod common;

use std::time::Duration;

use common::{Running, TempDir, heavy, last_json, unique_ns};

#[test]
fn a_no_eoe_log_replays_into_a_fused_valid_pose_with_the_default_configuration() {
    let _g = heavy();
    let dir = TempDir::new("no-eoe");
    let cap = dir.path("f9p-no-eoe.cap");
    let log = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/ubx/gpsd/ublox-zed-f9p-rtk.log");
    let r = Running::spawn(&[
        "gnss",
        "pace",
        log.to_str().unwrap(),
        "--strip-eoe",
        "--out",
        cap.to_str().unwrap(),
    ]);
    let (st, out, err) = r.finish(Duration::from_secs(30));
    assert!(st.success(), "{err}");
    assert!(out.contains("after closing: 10 epochs"), "{out}");
    let ns = unique_ns("no-eoe");
    let pipe = dir.path("pipe.toml");
    let run_log = dir.path("run.mcap");
    std::fs::write(
        &pipe,
        format!(
            "[pipeline]\nnamespace = \"{ns}\"\nlog = \"{}\"\nstatus = false\n\n[sensors.gnss]\nbackend = \"replay\"\nfile = \"{}\"\norigin = \"first\"\n",
            run_log.display(),
            cap.display()
        ),
    )
    .unwrap();
    let r = Running::spawn(&["up", pipe.to_str().unwrap(), "--duration", "13", "--json"]);
    let (st, out, err) = r.finish(Duration::from_secs(120));
    assert!(st.success(), "{err}");
    let j = last_json(&out);
    let c = &j["processes"]["fusion"]["counters"];
    let n = |k: &str| c[k].as_i64().unwrap_or_else(|| panic!("{k} missing: {c}"));
    assert_eq!(n("gnss_received"), 10, "{c}");
    assert_eq!(n("gnss_refused"), 0, "no fix is late: {c}");
    assert!(c.get("gnss_late").is_none(), "{c}");
    // The first fix initialises; every later one is fused.
    assert!(n("gnss_pos_fused") >= 9, "{c}");
    let g = &j["processes"]["guidance"]["counters"];
    let poses = g["poses"].as_i64().unwrap();
    let invalid = g["invalid_poses"].as_i64().unwrap();
    assert!(poses - invalid > 0, "no valid pose: {g}");
    // The horizon the run chose from the receiver's worst delay, in the recorded configuration.
    let cfg = std::fs::read_to_string(dir.path("run.fusion.toml")).unwrap();
    assert!(cfg.contains("horizon_ms = 210"), "{cfg}");
    eprintln!(
        "no-EOE F9P replay: {} of 10 fused, {} of {poses} poses valid, gnss meas->pub {}",
        n("gnss_pos_fused"),
        poses - invalid,
        j["latency_us"]["gnss.meas_to_pub"]
    );
}
