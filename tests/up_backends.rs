//! `agriloc up` selects the backend of each sensor by configuration: the GNSS receiver on a
//! serial device (a pty here, fed with the simulated M8P's exact bytes), the PX4Flow, HMC5883L
//! and odometer replaying captures of their bus traffic — and a missing device stops start-up
//! with one line naming it.

mod common;

use std::time::{Duration, Instant};

use agriloc_gnss::sim::SimReceiver;
use agriloc_producer_runtime::SimContext;
use agriloc_scenario::Scenario;
use common::pty::Pty;
use common::{Running, TempDir, heavy, last_json, unique_ns};

#[test]
fn up_runs_gnss_on_a_serial_device_and_the_i2c_and_gpio_sensors_from_captures() {
    let _g = heavy();
    let dir = TempDir::new("upbackends");
    // 1. Captures of the three bus sensors, from their simulated devices through the real drivers.
    let caps: Vec<(&str, std::path::PathBuf)> = ["flow", "mag", "odom"]
        .iter()
        .map(|s| (*s, dir.path(&format!("{s}.cap"))))
        .collect();
    let recorders: Vec<Running> = caps
        .iter()
        .map(|(s, p)| {
            Running::spawn(&[
                "producer",
                s,
                "--ns",
                &unique_ns(&format!("cap{s}")),
                "--duration",
                "8",
                "backend=sim",
                &format!("capture={}", p.display()),
            ])
        })
        .collect();
    for r in recorders {
        let (st, _, err) = r.finish(Duration::from_secs(60));
        assert!(st.success(), "capture failed: {err}");
    }
    for (s, p) in &caps {
        let n = std::fs::read_to_string(p).unwrap().lines().count();
        assert!(n > 20, "{s} capture has only {n} lines");
    }

    // 2. The pipeline: GNSS hardware on the pty, the others replaying their captures.
    let pty = Pty::open();
    let pipe = dir.path("bench.toml");
    std::fs::write(
        &pipe,
        format!(
            "[pipeline]\nscenario = \"demo\"\n\n\
             [sensors.gnss]\nbackend = \"hw\"\ndevice = \"{}\"\nread_timeout_ms = 20\n\n\
             [sensors.flow]\nbackend = \"replay\"\nfile = \"{}\"\n\n\
             [sensors.mag]\nbackend = \"replay\"\nfile = \"{}\"\n\n\
             [sensors.odom]\nbackend = \"replay\"\nfile = \"{}\"\n",
            pty.slave_path,
            caps[0].1.display(),
            caps[1].1.display(),
            caps[2].1.display()
        ),
    )
    .unwrap();
    let ns = unique_ns("upbench");
    let sup = Running::spawn(&[
        "up",
        pipe.to_str().unwrap(),
        "--duration",
        "10",
        "--json",
        "--quiet",
        "--ns",
        &ns,
    ]);

    // The fake receiver writes the simulator's exact M8P bytes, one epoch every 200 ms, until
    // the pipeline ends.
    let ctx = SimContext::new(Scenario::default(), Some(3), 1_000_000_000);
    let mut rx = SimReceiver::new(&ctx);
    let mut bytes = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut sup = sup;
    let status = loop {
        if let Some(st) = sup.wait_timeout(Duration::from_millis(200)) {
            break st;
        }
        assert!(
            Instant::now() < deadline,
            "up did not finish:\n{}",
            sup.stderr()
        );
        bytes.clear();
        rx.produce(&mut bytes);
        pty.write(&bytes);
        pty.drain();
    };
    let (out, err) = (sup.stdout(), sup.stderr());
    assert!(status.success(), "up failed: {status}\n{err}");
    let j = last_json(&out);
    let procs = &j["processes"];
    assert_eq!(procs["gnss"]["backend"], "hw", "{j}");
    for s in ["flow", "mag", "odom"] {
        assert_eq!(procs[s]["backend"], "replay", "{s}: {}", procs[s]);
    }
    for svc in ["sensor/gnss", "sensor/flow", "sensor/mag", "sensor/odom"] {
        let n = j["services"][svc]["samples"].as_u64().unwrap_or(0);
        assert!(n >= 10, "{svc}: {n} samples\n{err}");
    }
    // Their samples reached fusion.
    let fc = &procs["fusion"]["counters"];
    for s in ["gnss", "flow", "mag", "odom"] {
        let n = fc[format!("{s}_received")].as_u64().unwrap_or(0);
        assert!(n >= 10, "fusion received {n} {s} samples: {fc}");
    }
    // ... and the GNSS fixes from the serial device were fused, not only received.
    let fused = fc["gnss_pos_fused"].as_u64().unwrap_or(0);
    assert!(fused > 0, "no GNSS position fused: {fc}");
    assert_eq!(fc["gnss_without_position"].as_u64(), Some(0), "{fc}");
    // No ground truth in a pipeline without a simulated sensor.
    assert!(
        j["services"]["sim/truth"]["samples"].as_u64().unwrap_or(0) == 0,
        "{j}"
    );
}

#[test]
fn a_missing_device_stops_start_up_with_one_line_naming_it() {
    let dir = TempDir::new("updevice");
    for (sensor, settings, needle) in [
        ("gnss", "device = \"/dev/ttyAGRILOC9\"", "/dev/ttyAGRILOC9"),
        ("flow", "bus = \"/dev/i2c-97\"", "/dev/i2c-97"),
        ("mag", "bus = 96", "/dev/i2c-96"),
        (
            "odom",
            "chip = \"gpiochip9\"\nline = 5\nmagnets_per_turn = 8\nwheel_circumference_m = 1.25",
            "gpiochip9",
        ),
    ] {
        let pipe = dir.path(&format!("{sensor}.toml"));
        std::fs::write(
            &pipe,
            format!("[sensors.{sensor}]\nbackend = \"hw\"\n{settings}\n"),
        )
        .unwrap();
        let r = Running::spawn(&[
            "up",
            pipe.to_str().unwrap(),
            "--quiet",
            "--ns",
            &unique_ns(&format!("dev{sensor}")),
        ]);
        let (st, out, err) = r.finish(Duration::from_secs(60));
        assert!(!st.success(), "{sensor}: started without its device\n{out}");
        let last = err
            .lines()
            .rev()
            .find(|l| l.starts_with("agriloc:"))
            .unwrap_or("");
        assert!(
            last.contains(needle),
            "{sensor}: the error should name {needle}:\n{err}"
        );
        assert!(!err.contains("panicked"), "{sensor}:\n{err}");
    }
}
