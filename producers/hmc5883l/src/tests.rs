//! Tests of the assembled backends: sources, settings, the calibration workflow.

use std::path::PathBuf;

use agriloc_producer_runtime::settings::from_pairs;
use agriloc_producer_runtime::{SensorSource, SimContext, VirtualClock};
use agriloc_scenario::Scenario;
use shm_types::{Health, MagSample, Message};

use super::*;
use crate::calibration::MatrixRoot;
use crate::cli::{RootArg, calibrate, check, self_test_sim, simulate_capture_file};

struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!("agriloc-mag-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        Self(p)
    }
    fn path(&self, f: &str) -> PathBuf {
        self.0.join(f)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Polls a source at its due times until `until_ns` (as the producer loop and the benchmark do).
fn drive<S: SensorSource>(src: &mut S, until_ns: u64) -> Vec<S::Sample> {
    let mut out = Vec::new();
    while let Some(due) = src.next_due_ns() {
        if due > until_ns || src.finished() {
            break;
        }
        let _ = src.poll(due, &mut |s| out.push(s));
    }
    out
}

fn demo_ctx(seed: u64) -> SimContext {
    SimContext::new(Scenario::default(), Some(seed), 10_000_000_000)
}

fn heading_err_deg(s: &MagSample, ctx: &SimContext, declination_deg: f64) -> f64 {
    let truth = ctx.truth_at_ns(s.header.t_meas_ns);
    let true_compass = (90.0 - truth.heading_rad.to_degrees()).rem_euclid(360.0);
    let h = (s.heading_mag_rad.to_degrees() + declination_deg).rem_euclid(360.0);
    (h - true_compass + 540.0).rem_euclid(360.0) - 180.0
}

#[test]
fn the_sim_pipeline_path_is_calibrated_and_meets_the_heading_target() {
    let dir = TempDir::new("pipeline");
    let ctx = demo_ctx(1);
    let cal = dir.path("sim-cal.toml");
    let report = calibrate_sim(&ctx, &cal).unwrap();
    assert!(
        report.check.heading_err_after_deg < 1.0,
        "{:?}",
        report.check
    );
    assert!(
        report.check.heading_err_before_deg > 5.0,
        "{:?}",
        report.check
    );

    let settings = MagSettings {
        calibration: Some(cal.clone()),
        ..MagSettings::default()
    };
    let mut src = sim_source(&ctx, &settings).unwrap();
    assert_eq!(
        src.next_due_ns(),
        Some(ctx.t0_ns),
        "first read on scenario time 0"
    );
    let end = ctx.end_ns();
    let samples = drive(&mut src, end);
    let period = DataRate::Hz75.period_ns();
    assert_eq!(samples.len() as u64, (end - ctx.t0_ns) / period + 1);
    for w in samples.windows(2) {
        assert_eq!(w[1].header.t_meas_ns - w[0].header.t_meas_ns, period);
    }
    let decl = ctx.scenario.mag.declination_deg;
    let errs: Vec<f64> = samples
        .iter()
        .map(|s| {
            assert!(s.has(MagSample::FLAG_CALIBRATED));
            assert!(!s.has(MagSample::FLAG_OVERFLOW));
            assert!((s.field_norm - 1.0).abs() < 0.02, "|w| = {}", s.field_norm);
            assert_eq!(s.gain_lsb_per_gauss, 1090);
            heading_err_deg(s, &ctx, decl)
        })
        .collect();
    let mean_abs = errs.iter().map(|e| e.abs()).sum::<f64>() / errs.len() as f64;
    let max_abs = errs.iter().fold(0.0f64, |a, e| a.max(e.abs()));
    // No offset removed here: this is the absolute heading error of the published samples
    // over the whole demo run, turns included (the chip's measurement lags the read by up to
    // one 13 ms period).
    assert!(
        mean_abs < 1.0,
        "mean |heading error| {mean_abs:.3}° (max {max_abs:.3}°)"
    );
    let mut h = Health::zeroed();
    src.report(&mut h);
    assert_eq!(h.counter("samples"), Some(samples.len() as i64));
    assert_eq!(h.counter("i2c_failures"), Some(0));
    assert!(h.message().contains("calibrated"), "{}", h.message());

    // Without the calibration the same run is off by degrees (hard iron).
    let mut raw = sim_source(&ctx, &MagSettings::default()).unwrap();
    let raw_samples = drive(&mut raw, end);
    let raw_mean = raw_samples
        .iter()
        .map(|s| heading_err_deg(s, &ctx, decl).abs())
        .sum::<f64>()
        / raw_samples.len() as f64;
    assert!(raw_mean > 5.0, "{raw_mean}");
    assert!(
        raw_samples
            .iter()
            .all(|s| !s.has(MagSample::FLAG_CALIBRATED))
    );
}

#[test]
fn sim_runs_are_deterministic() {
    let run = |seed| {
        let ctx = demo_ctx(seed);
        let mut src = sim_source(&ctx, &MagSettings::default()).unwrap();
        drive(&mut src, ctx.t0_ns + 3_000_000_000)
            .iter()
            .map(|s| s.as_bytes().to_vec())
            .collect::<Vec<_>>()
    };
    assert_eq!(run(3), run(3));
    assert_ne!(run(3), run(4));
}

#[test]
fn capture_then_replay_gives_identical_samples() {
    let dir = TempDir::new("roundtrip");
    let ctx = demo_ctx(2);
    let cap = dir.path("run.cap");
    let r = MagSettings::default()
        .resolve(Some(&ctx.scenario.mag))
        .unwrap();
    let clock = VirtualClock::new(ctx.t0_ns - 1_000_000_000);
    let world = MagWorld::new(ctx.clone(), SimMotion::Scenario, r.remap);
    let mut driver = Hmc5883l::new(SimHmc5883l::new(clock.clone(), world.clone(), ctx.seed));
    driver.init(r.config).unwrap();
    let writer = CaptureWriter::create(
        &cap,
        &capture::header(&r.config, 0x1e, "sim").with("declination_deg", r.declination_deg),
    )
    .unwrap();
    let inner = I2cMagSource::new(driver, r.decoder(1090), ctx.t0_ns)
        .with_capture(writer)
        .with_reference(world);
    let mut live = VirtualSimSource::new(clock, inner);
    let until = ctx.t0_ns + 20_000_000_000;
    let live_samples = drive(&mut live, until);
    drop(live); // flushes the capture

    let settings = MagSettings {
        backend: BackendKind::Replay,
        file: Some(cap.clone()),
        ..MagSettings::default()
    };
    let mut replay = replay_source(&settings, Some(ctx.t0_ns)).unwrap();
    let replayed = drive(&mut replay, u64::MAX);
    assert!(replay.finished());
    assert_eq!(live_samples.len(), replayed.len());
    for (a, b) in live_samples.iter().zip(&replayed) {
        assert_eq!(a.as_bytes(), b.as_bytes());
    }
    // The capture carries the true heading (from the simulated world) on every line.
    let c = crate::capture::read_mag_capture(&cap).unwrap();
    assert!(c.records.iter().all(|r| r.reference_deg.is_some()));
    assert_eq!(c.gain_lsb_per_gauss, 1090);

    // Re-stamped (the default) onto a later live clock: same spacing, every time shifted.
    let later = ctx.t0_ns + 3_600_000_000_000;
    let mut replay = replay_source(&settings, Some(later)).unwrap();
    let shifted = drive(&mut replay, u64::MAX);
    assert_eq!(shifted.len(), live_samples.len());
    for (a, b) in live_samples.iter().zip(&shifted) {
        assert_eq!(b.header.t_meas_ns - a.header.t_meas_ns, later - ctx.t0_ns);
        assert_eq!(a.field_calibrated, b.field_calibrated);
    }
    // restamp = false keeps the recorded times whatever the live clock says.
    let kept = MagSettings {
        restamp: false,
        ..settings.clone()
    };
    let mut replay = replay_source(&kept, Some(later)).unwrap();
    let recorded = drive(&mut replay, u64::MAX);
    assert_eq!(recorded.len(), live_samples.len());
    for ((a, b), r) in live_samples.iter().zip(&recorded).zip(&c.records) {
        assert_eq!(a.as_bytes(), b.as_bytes());
        assert_eq!(b.header.t_meas_ns, r.t_ns);
    }
    // As a producer setting.
    let s: MagSettings = from_pairs(&["backend=replay".into(), "restamp=false".into()]).unwrap();
    assert!(!s.restamp);
    assert!(MagSettings::default().restamp);
}

#[test]
fn a_brown_out_is_noticed_and_the_configuration_restored() {
    let ctx = demo_ctx(5);
    let r = MagSettings::default()
        .resolve(Some(&ctx.scenario.mag))
        .unwrap();
    let clock = VirtualClock::new(ctx.t0_ns - 1_000_000_000);
    let world = MagWorld::new(ctx.clone(), SimMotion::Scenario, r.remap);
    let mut driver = Hmc5883l::new(SimHmc5883l::new(clock.clone(), world, ctx.seed));
    driver.init(r.config).unwrap();
    let inner = I2cMagSource::new(driver, r.decoder(1090), ctx.t0_ns).with_config_check_every(75);
    let mut src = VirtualSimSource::new(clock, inner);
    let before = drive(&mut src, ctx.t0_ns + 500_000_000);
    src.inner_mut().driver_mut().bus_mut().power_cycle();
    let after = drive(&mut src, ctx.t0_ns + 3_000_000_000);
    assert_eq!(src.inner_mut().counters().reconfigured, 1);
    // After the restore, readings are at the configured gain again: |m| ≈ the distorted field.
    let last = after.last().unwrap();
    let n = decode::norm(last.field_body_gauss);
    assert!((0.35..0.65).contains(&n), "{n}");
    assert!(!before.is_empty());
}

#[test]
fn a_flaky_bus_is_retried_and_counted_never_fatal() {
    let mut sc = Scenario::default();
    sc.mag.nack_probability = 0.2;
    let ctx = SimContext::new(sc, Some(1), 10_000_000_000);
    let mut src = sim_source(&ctx, &MagSettings::default()).unwrap();
    let mut errors = 0;
    let mut n = 0;
    let until = ctx.t0_ns + 20_000_000_000;
    while let Some(due) = src.next_due_ns() {
        if due > until {
            break;
        }
        match src.poll(due, &mut |_| n += 1) {
            Ok(()) => {}
            Err(e) => {
                assert!(!e.fatal);
                assert!(e.message.contains("HMC5883L"), "{e}");
                errors += 1;
            }
        }
    }
    let mut h = Health::zeroed();
    src.report(&mut h);
    let retries = h.counter("i2c_retries").unwrap();
    let failures = h.counter("i2c_failures").unwrap();
    // 1500 reads: ≈ 0.2/0.8 retries per read; all four attempts fail with p = 0.2⁴.
    assert!(retries > 250, "{retries}");
    assert_eq!(failures, errors);
    // Every failed attempt is counted once, by kind (the sim's faults are NACKs).
    let nack = h.counter("i2c_errors_nack").unwrap();
    assert_eq!(nack, retries + failures);
    assert_eq!(h.counter("i2c_errors_other"), Some(0));
    assert!(errors < 10, "{errors}");
    assert_eq!(n + errors as u64, 1501);
}

#[test]
fn settings_errors_name_the_key() {
    let s: MagSettings = from_pairs(&["backend=hw".into(), "bus=1".into()]).unwrap();
    assert_eq!(s.backend, BackendKind::Hw);
    assert_eq!(s.bus.path(), PathBuf::from("/dev/i2c-1"));
    // The same bus names as the PX4Flow's `bus=` (one shared parser).
    let s: MagSettings = from_pairs(&["bus=i2c-2".into()]).unwrap();
    assert_eq!(s.bus.path(), PathBuf::from("/dev/i2c-2"));
    let s: MagSettings = from_pairs(&[
        "bus=/dev/i2c-3".into(),
        "axis_remap=[\"x\", \"-y\", \"-z\"]".into(),
        "rate_hz=15".into(),
        "gain_lsb_per_gauss=390".into(),
    ])
    .unwrap();
    assert_eq!(s.bus.path(), PathBuf::from("/dev/i2c-3"));
    let r = s.resolve(None).unwrap();
    assert_eq!(r.config.rate, DataRate::Hz15);
    assert_eq!(r.config.gain, Gain::Ga4_7);
    assert_eq!(r.remap.names(), ["x", "-y", "-z"]);
    // A pipeline file's [sensors.mag] table, as the launcher validates it.
    let table: toml::Table = "backend = \"hw\"\nbus = 1\naddress = 0x1e\nrate_hz = 75.0\n\
                              calibration = \"mag-cal.toml\"\naxis_remap = [\"x\", \"-y\", \"-z\"]\n"
        .parse()
        .unwrap();
    let s: MagSettings =
        agriloc_producer_runtime::settings::from_table(table, "pipeline.toml").unwrap();
    assert_eq!(s.bus, BusSpec::Number(1));
    assert_eq!(s.calibration, Some(PathBuf::from("mag-cal.toml")));
    let e = from_pairs::<MagSettings>(&["baud=9600".into()]).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("baud"));
    for (pair, key) in [
        ("rate_hz=100", "rate_hz"),
        ("gain_lsb_per_gauss=1000", "gain_lsb_per_gauss"),
        ("averaging=3", "averaging"),
        ("axis_remap=[\"x\", \"y\", \"-z\"]", "axis_remap"),
        ("calibration=/nonexistent/cal.toml", "calibration"),
        ("address=0x9e", "address"),
    ] {
        let s: MagSettings = from_pairs(&[pair.into()]).unwrap();
        let e = s.resolve(None).unwrap_err();
        assert!(e.contains(key), "{pair}: {e}");
    }
    let e = replay_source(&MagSettings::default(), None).err().unwrap();
    assert!(e.contains("file="), "{e}");
    // The sim defaults come from the scenario.
    let r = MagSettings::default()
        .resolve(Some(&Scenario::default().mag))
        .unwrap();
    assert_eq!(r.config.rate, DataRate::Hz75);
    assert_eq!(r.declination_deg, 3.5);
}

#[test]
fn the_robot_pipeline_declares_the_component_side_up_mounting() {
    // config/pipelines/robot.toml: the board lies component side up with the chip's X forward,
    // so the chip's Y points left and Z up: body forward/right/down = X, -Y, -Z.
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/pipelines/robot.toml"
    );
    let doc: toml::Table = std::fs::read_to_string(path).unwrap().parse().unwrap();
    let mag = doc["sensors"]["mag"].as_table().unwrap().clone();
    let s: MagSettings = agriloc_producer_runtime::settings::from_table(mag, "robot.toml").unwrap();
    assert_eq!(s.axis_remap, ["x", "-y", "-z"]);
    let remap = AxisRemap::parse(["x", "-y", "-z"]).unwrap();
    // Package top up, X north: the field's downward part reads negative on the chip's Z (up)
    // and lands positive on body z (down).
    assert_eq!(remap.to_body([0.2, 0.0, -0.4]), [0.2, 0.0, 0.4]);
    // North along the chip's +Y (to the left): the robot faces east, heading 90°.
    let w = remap.to_body([0.0, 0.2, -0.4]);
    assert_eq!(w, [0.0, -0.2, 0.4]);
    assert!((crate::decode::heading_level_rad(w).to_degrees() - 90.0).abs() < 1e-9);
}

#[test]
fn hw_backend_without_a_bus_fails_with_one_clear_line() {
    let args = ProducerArgs {
        ns: Some(format!("t-mag-hw-{}", std::process::id())),
        settings: vec!["backend=hw".into(), "bus=/nonexistent/i2c-4".into()],
        ..ProducerArgs::default()
    };
    let e = run(&args).unwrap_err();
    assert!(
        e.contains("/nonexistent/i2c-4") && e.contains("does not exist"),
        "{e}"
    );
}

#[test]
fn grid_alignment() {
    assert_eq!(grid_after(100, 10, 50), 100);
    assert_eq!(grid_after(100, 10, 100), 100);
    assert_eq!(grid_after(100, 10, 101), 110);
    assert_eq!(grid_after(100, 10, 120), 120);
}

#[test]
fn the_command_line_workflow_reaches_the_target() {
    let dir = TempDir::new("cli");
    let rot = dir.path("rot.cap");
    let turn = dir.path("turn.cap");
    let cal = dir.path("cal.toml");
    let (n, written) = simulate_capture_file(
        "demo",
        Some(1),
        SimCaptureKind::Rotations { duration_s: 60.0 },
        None,
        None,
        &rot,
    )
    .unwrap();
    assert_eq!((n, written.as_path()), (4500, rot.as_path()));
    simulate_capture_file(
        "demo",
        Some(2),
        SimCaptureKind::LevelTurn {
            turns: 1.0,
            rate_dps: 10.0,
            pitch_deg: 0.0,
            roll_deg: 0.0,
        },
        None,
        None,
        &turn,
    )
    .unwrap();
    let text = calibrate(&rot, Some(&cal), RootArg::Symmetric, false).unwrap();
    assert!(text.contains("hard iron"), "{text}");
    let f = CalibrationFile::load(&cal).unwrap();
    assert_eq!(f.root, MatrixRoot::Symmetric);
    // The scenario's hard iron is recovered (quantisation 0.92 mG, noise 0.5 mG).
    let hi = Scenario::default().mag.hard_iron_gauss;
    for (c, h) in f.centre_gauss.iter().zip(hi) {
        assert!((c - h).abs() < 1e-3, "{:?}", f.centre_gauss);
    }
    let json = calibrate(&rot, None, RootArg::Symmetric, true).unwrap();
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["readings"], 4500);
    let r = check(&turn, &cal, None, None).unwrap();
    assert!(r.heading_err_before_deg > 5.0, "{r:?}");
    assert!(r.heading_err_after_deg < 1.0, "{r:?}");
    assert_eq!(r.declination_deg, 3.5, "taken from the capture header");
    // A level turn cannot calibrate in 3-D.
    let e = calibrate(&turn, None, RootArg::Symmetric, false).unwrap_err();
    assert!(e.contains("planar"), "{e}");
    // A rotation capture has no reference headings to check against.
    let e = check(&rot, &cal, None, None).unwrap_err();
    assert!(e.contains("reference"), "{e}");
    // The sim chip passes its self-test.
    assert!(self_test_sim("demo", Some(1)).unwrap().passed());

    // A turn with the board component side up (chip Y left, Z up: remap x,-y,-z, as on the
    // robot). The hard and soft iron live in sensor axes, so the same calibration applies; the
    // header records the mounting and `check` takes it from there.
    let ctx = demo_ctx(2);
    let up = AxisRemap::parse(["x", "-y", "-z"]).unwrap();
    let kind = SimCaptureKind::LevelTurn {
        turns: 1.0,
        rate_dps: 10.0,
        pitch_deg: 0.0,
        roll_deg: 0.0,
    };
    let cap = simulate_capture(&ctx, kind, scenario_config(&ctx).unwrap(), up).unwrap();
    assert_eq!(cap.axis_remap().unwrap(), Some(up));
    let up_turn = dir.path("turn-up.cap");
    capture::write_mag_capture(&up_turn, &cap).unwrap();
    let r = check(&up_turn, &cal, None, None).unwrap();
    assert!(r.heading_err_after_deg < 1.0, "{r:?}");
    // Read with the wrong mounting, the turn runs backwards: tens of degrees.
    let wrong = check(&up_turn, &cal, None, Some("x,y,z")).unwrap();
    assert!(wrong.heading_err_after_deg > 20.0, "{wrong:?}");
    let e = check(&up_turn, &cal, None, Some("x,y")).unwrap_err();
    assert!(e.contains("--axis-remap") && e.contains("x,-y,-z"), "{e}");
}

#[test]
fn the_producer_publishes_replayed_samples_on_sensor_mag() {
    let dir = TempDir::new("publish");
    let ctx = demo_ctx(7);
    let cfg = scenario_config(&ctx).unwrap();
    let cap = simulate_capture(
        &ctx,
        SimCaptureKind::LevelTurn {
            turns: 2.0 / 36.0, // 2 s
            rate_dps: 10.0,
            pitch_deg: 0.0,
            roll_deg: 0.0,
        },
        cfg,
        AxisRemap::IDENTITY,
    )
    .unwrap();
    let file = dir.path("short.cap");
    capture::write_mag_capture(&file, &cap).unwrap();
    let cal = dir.path("cal.toml");
    calibrate_sim(&ctx, &cal).unwrap();

    let ns = format!("t-mag-publish-{}", std::process::id());
    let ipc = shm_types::Ipc::open(&shm_types::Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let sub = ipc.subscriber(&shm_types::service::MAG, 256).unwrap();
    let args = ProducerArgs {
        ns: Some(ns.clone()),
        settings: vec![
            "backend=replay".into(),
            format!("file={}", file.display()),
            format!("calibration={}", cal.display()),
        ],
        ..ProducerArgs::default()
    };
    let producer = std::thread::spawn(move || run(&args));
    let mut got = Vec::new();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    loop {
        while let Some(s) = sub.receive().unwrap() {
            got.push(*s);
        }
        if producer.is_finished() || std::time::Instant::now() > deadline {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    while let Some(s) = sub.receive().unwrap() {
        got.push(*s);
    }
    producer.join().unwrap().unwrap();
    assert_eq!(got.len(), cap.records.len());
    let dec = MagSettings {
        calibration: Some(cal),
        ..MagSettings::default()
    }
    .resolve(None)
    .unwrap()
    .decoder(1090);
    for (k, (s, r)) in got.iter().zip(&cap.records).enumerate() {
        assert_eq!(s.header.seq, k as u64);
        assert_eq!(s.header.backend(), Backend::Replay);
        assert!(s.has(MagSample::FLAG_CALIBRATED));
        let d = dec.decode(&r.bytes).unwrap();
        assert_eq!(s.raw_counts, d.counts.as_array());
        assert_eq!(s.field_calibrated, d.field_calibrated);
        // Re-stamped onto the live clock with the recorded spacing.
        if k > 0 {
            assert_eq!(
                s.header.t_meas_ns - got[k - 1].header.t_meas_ns,
                r.t_ns - cap.records[k - 1].t_ns
            );
        }
    }
}

#[test]
fn replay_skips_corrupt_and_out_of_order_lines_and_counts_them() {
    let dir = TempDir::new("replay-bad");
    let file = dir.path("bad.cap");
    std::fs::write(
        &file,
        "# agriloc-capture v1 hmc5883l gain_lsb_per_gauss=1090\n\
         1000 00d9000000db\n\
         2000 7fff00000000\n\
         3000 00d9f00000db\n\
         2500 00d9000000db\n\
         4000 0000\n\
         5000 00d9000000db\n",
    )
    .unwrap();
    let settings = MagSettings {
        backend: BackendKind::Replay,
        file: Some(file),
        ..MagSettings::default()
    };
    let mut src = replay_source(&settings, Some(10_000)).unwrap();
    let got = drive(&mut src, u64::MAX);
    let c = src.counters();
    assert_eq!(got.len(), 3, "1000, 3000 (overflow, flagged) and 5000");
    assert_eq!((c.decode_errors, c.out_of_order, c.bad_records), (1, 1, 1));
    assert_eq!(c.overflows, 1);
    assert!(got[1].has(MagSample::FLAG_OVERFLOW));
    assert_eq!(got[1].heading_mag_rad, 0.0);
    let t: Vec<u64> = got.iter().map(|s| s.header.t_meas_ns).collect();
    assert_eq!(t, [10_000, 12_000, 14_000]);
}

#[test]
fn annotating_a_turn_from_its_20_degree_marks_checks_like_the_true_reference() {
    let dir = TempDir::new("annotate");
    let ctx = demo_ctx(4);
    let cal = dir.path("cal.toml");
    calibrate_sim(&ctx, &cal).unwrap();
    // One turn at 10°/s, 75 Hz: the simulator's own reference is on every line.
    let truth = simulate_capture(
        &ctx,
        SimCaptureKind::LevelTurn {
            turns: 1.0,
            rate_dps: 10.0,
            pitch_deg: 0.0,
            roll_deg: 0.0,
        },
        scenario_config(&ctx).unwrap(),
        AxisRemap::IDENTITY,
    )
    .unwrap();
    // What a real capture looks like: no references. The bench notes the time at each 20°
    // mark (every 150th line); the first mark comes 1 s in, so the lines before it stay bare.
    let mut bare = truth.clone();
    for r in &mut bare.records {
        r.reference_deg = None;
    }
    let cap = dir.path("hw.cap");
    capture::write_mag_capture(&cap, &bare).unwrap();
    let mut marks = String::from("# t_ns heading_deg, noted at the 20° marks\n");
    for r in truth.records.iter().skip(75).step_by(150) {
        let h = r.reference_deg.unwrap();
        // Noted to the nearest degree, as a person reading the dial would.
        marks.push_str(&format!("{} {}\n", r.t_ns, h.round()));
    }
    let marks_file = dir.path("marks.txt");
    std::fs::write(&marks_file, &marks).unwrap();
    let out = dir.path("annotated.cap");
    let summary = crate::cli::annotate_file(&cap, &marks_file, Some(&out)).unwrap();
    assert!(
        summary.contains("lines annotated from 18 marks"),
        "{summary}"
    );

    let annotated = read_mag_capture(&out).unwrap();
    let mut n_ref = 0;
    for (a, t) in annotated.records.iter().zip(&truth.records) {
        assert_eq!((a.t_ns, a.bytes), (t.t_ns, t.bytes));
        if let Some(r) = a.reference_deg {
            n_ref += 1;
            let d = (r - t.reference_deg.unwrap() + 540.0).rem_euclid(360.0) - 180.0;
            assert!(d.abs() < 0.6, "{r} vs {:?}", t.reference_deg);
        }
    }
    // 18 marks span 17 × 150 lines, both ends included.
    assert_eq!(n_ref, 17 * 150 + 1);
    assert!(
        annotated.records[..75]
            .iter()
            .all(|r| r.reference_deg.is_none())
    );

    let from_marks = check(&out, &cal, None, None).unwrap();
    let from_truth = {
        let p = dir.path("truth.cap");
        capture::write_mag_capture(&p, &truth).unwrap();
        check(&p, &cal, None, None).unwrap()
    };
    assert!(from_marks.heading_err_after_deg < 1.0, "{from_marks:?}");
    assert!(
        (from_marks.heading_err_after_deg - from_truth.heading_err_after_deg).abs() < 0.3,
        "{from_marks:?} vs {from_truth:?}"
    );
    // Marks that miss the capture entirely are an error, not an empty reference set.
    std::fs::write(&marks_file, "1 0\n2 20\n").unwrap();
    let e = crate::cli::annotate_file(&cap, &marks_file, Some(&out)).unwrap_err();
    assert!(
        e.contains("no line") && e.contains("CLOCK_MONOTONIC"),
        "{e}"
    );
}

#[test]
fn an_existing_calibration_file_is_never_overwritten() {
    let dir = TempDir::new("no-overwrite");
    let cal = dir.path("cal.toml");
    std::fs::write(&cal, "# fitted on the robot\n").unwrap();
    let e = calibrate_sim(&demo_ctx(1), &cal).unwrap_err();
    assert!(e.contains("already exists"), "{e}");
    assert_eq!(
        std::fs::read_to_string(&cal).unwrap(),
        "# fitted on the robot\n"
    );
}
