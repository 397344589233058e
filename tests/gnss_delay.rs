//! `agriloc gnss delay` on a simulated run with a known receiver delay: the simulator's
//! receiver outputs each epoch 150 ms after its time of validity while the pipeline assumes
//! `receiver_latency_ms = 100`, so the fixes are stamped 50 ms late; the estimate against the
//! wheel speed (lever arm corrected) and against the simulator's truth must find it within
//! ±5 ms, and say so with a σ that covers its error.

mod common;

use std::time::Duration;

use common::{Running, TempDir};

const SCENARIO: &str = r#"
# Short rows driven briskly: many speed changes, what a delay estimate needs.
name = "delay150"
[trajectory]
rows = 12
row_length_m = 4.0
row_spacing_m = 2.0
turn_radius_m = 1.0
row_speed_mps = 1.2
turn_speed_mps = 0.3
accel_mps2 = 1.0
[gnss]
default_state = "fixed"
latency_ms = 150.0
# The lever-arm correction takes the fused yaw rate: read at 250 Hz it follows these 1 m turns
# within 4 ms; at the 25 Hz default its 40 ms windows bias the estimate by ~6 ms.
[flow]
read_rate_hz = 250.0
"#;

fn delay(log: &str, reference: &str) -> serde_json::Value {
    let out = std::process::Command::new(common::exe())
        .args(["gnss", "delay", log, "--lever-arm", "0.3,0", "--json"])
        .args(["--reference", reference])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    common::last_json(&String::from_utf8_lossy(&out.stdout))
}

#[test]
fn a_known_receiver_delay_is_measured_from_a_simulated_run() {
    let _g = common::heavy();
    let dir = TempDir::new("gnss-delay");
    let scenario = dir.path("delay150.toml");
    std::fs::write(&scenario, SCENARIO).unwrap();
    let log = dir.path("run.mcap");
    let ns = common::unique_ns("gnss-delay");
    let run = Running::spawn(&[
        "demo",
        "--duration",
        "100",
        "--quiet",
        "--json",
        "--ns",
        &ns,
        "--scenario",
        scenario.to_str().unwrap(),
        "--log",
        log.to_str().unwrap(),
    ]);
    let (st, _, stderr) = run.finish(Duration::from_secs(400));
    assert!(st.success(), "demo failed:\n{stderr}");
    let log = log.to_str().unwrap();
    for reference in ["wheel", "truth"] {
        let j = delay(log, reference);
        let d = j["delay_ms"].as_f64().unwrap();
        let sigma = j["sigma_ms"].as_f64().unwrap();
        assert!((d - 50.0).abs() <= 5.0, "{reference}: {j}");
        assert!(sigma > 0.2 && sigma < 5.0, "{reference}: {j}");
        assert!((d - 50.0).abs() < 3.0 * sigma + 1.0, "{reference}: {j}");
        assert!(j["epochs"].as_u64().unwrap() >= 300, "{j}");
        assert!(
            j["rms_mps"].as_f64().unwrap() < j["rms_at_zero_mps"].as_f64().unwrap(),
            "{j}"
        );
    }
    // Without the lever arm, the tight turns bias it (the reason for the option).
    let out = std::process::Command::new(common::exe())
        .args(["gnss", "delay", log, "--json"])
        .output()
        .unwrap();
    let j = common::last_json(&String::from_utf8_lossy(&out.stdout));
    assert!(j["delay_ms"].as_f64().unwrap() > 58.0, "{j}");
}
