//! `agriloc bench faults --quick`: the CI-sized fault suite against the real pipeline (every
//! role its own process, the logger on). What the supervisor side guarantees is asserted here:
//! every injected fault is detected, a hung producer within 2 × its health period + the
//! watchdog timeout, fusion keeps publishing valid poses through every producer kill, a killed
//! fusion is back with a valid pose within 2.5 s, no valid pose is misleading, and the log holds
//! every record seen live across every fault (a killed logger's successor takes the history it
//! missed; a refused second logger disturbs nothing).

mod common;

use std::time::Duration;

use common::{Running, TempDir, heavy, last_json, unique_ns};

#[test]
fn the_quick_fault_suite_detects_every_fault_and_no_pose_misleads() {
    let _g = heavy();
    let dir = TempDir::new("faults");
    let out = dir.path("run");
    let ns = unique_ns("faults");
    let r = Running::spawn(&[
        "bench",
        "faults",
        "--quick",
        "--json",
        "--seed",
        "3",
        "--ns",
        &ns,
        "--out",
        out.to_str().unwrap(),
    ]);
    let (st, stdout, stderr) = r.finish(Duration::from_secs(240));
    assert!(st.success(), "{stderr}");
    let j = last_json(&stdout);
    let rows = j["faults"].as_array().expect("faults").clone();
    assert!(rows.len() >= 12, "{j}");
    let supervisor_log = std::fs::read_to_string(out.join("supervisor.stderr")).unwrap();
    assert!(!supervisor_log.contains("panicked"), "{supervisor_log}");
    for r in &rows {
        let fault = r["fault"].as_str().unwrap();
        if fault != "kill supervisor" {
            assert_eq!(r["detected"], true, "{fault} not detected: {r}");
        }
        assert_eq!(r["misleading_poses"], 0, "{fault}: {r}");
        assert_eq!(
            r["lost_records"], 0,
            "{fault}: records missing from the log: {r}"
        );
        let outage = r["pose_outage_ms"].as_f64().unwrap();
        let recovery = r["recovery_ms"].as_f64();
        match fault {
            // Fusion runs on without the producer: no pause anywhere near a restart's length
            // (the backoff alone is 250 ms); what remains is the loaded machine's jitter.
            "kill gnss" | "kill flow" | "kill mag" | "kill odom" | "kill truth" => {
                assert!(outage < 150.0, "{fault}: pose outage {outage} ms: {r}");
                assert!(recovery.is_some_and(|t| t < 5_000.0), "{fault}: {r}");
            }
            // The producer is replaced by 0.4 s of NaN, inf, 1e300, 1e18 ns ahead and 10 s back
            // samples: refused and counted; fusion goes on with the other sources.
            "bad samples flow" | "bad samples gnss" => {
                assert!(outage < 1_000.0, "{fault}: pose outage {outage} ms: {r}");
            }
            "kill fusion" => {
                assert!(recovery.is_some_and(|t| t <= 2_500.0), "{fault}: {r}");
            }
            "stop/cont mag" => {
                // Detected by the watchdog within 2 × 0.5 s + 1 s of the SIGSTOP.
                let d = r["detect_ms"].as_f64().unwrap();
                assert!(d <= 2_000.0, "hang detected after {d} ms: {r}");
                assert!(outage < 150.0, "{fault}: {r}");
            }
            "kill supervisor" => {
                assert!(recovery.is_some(), "no valid pose after the restart: {r}");
            }
            _ => {}
        }
    }
    assert_eq!(j["totals"]["misleading_poses"], 0, "{j}");
    assert_eq!(j["totals"]["records_missing_from_log"], 0, "{j}");
    // Every fusion generation (cold, warm after the fusion kill, the new supervisor's) replays
    // bit for bit, bad samples stamped 1e18 ns ahead and 10 s back included.
    assert_eq!(j["totals"]["replay_verdict"], "bit-identical", "{j}");
    assert_eq!(
        j["totals"]["replay_identical"], j["totals"]["replay_poses"],
        "{j}"
    );
    assert!(
        j["totals"]["records_seen_live"].as_u64().unwrap() > 20_000,
        "{j}"
    );
    assert!(
        j["totals"]["valid_poses_evaluated"].as_u64().unwrap() > 5_000,
        "{j}"
    );
}
