//! # agriloc-odometer — Hall-effect wheel odometer on a GPIO line
//!
//! Side by side, as for every sensor:
//! * [`edges`] — the [`edges::EdgeEventSource`] trait, the `gpiocdev` (GPIO uAPI v2) backend
//!   with kernel timestamps, sequence numbers and debounce, and scripted events (replay, tests);
//! * [`counter`] — the pure decoder: edges → distance, speed, missed edges, heartbeats;
//! * `sim` — a simulated Hall sensor and kernel line driven by the scenario's wheel;
//! * `source` — the producer's `SensorSource`, capture and replay;
//! * [`run`] — the `agriloc producer odom` role.
//!
//! Settings (`key=value`, or `[sensors.odom]` in a pipeline file), see [`OdomSettings`].

#![deny(unreachable_pub)]

pub mod counter;
pub mod edges;
pub(crate) mod sim;
pub(crate) mod source;

use std::path::PathBuf;

use serde::Deserialize;

use agriloc_producer_runtime::capture::{CaptureError, CaptureHeader, CaptureSensor, KEY_T0};
use agriloc_producer_runtime::producer::publish;
use agriloc_producer_runtime::replay_clock::live_t0_ns;
use agriloc_producer_runtime::{ProducerArgs, SimContext};
use shm_types::clock::monotonic_ns;
use shm_types::{Backend, Role};

use crate::counter::{CounterConfig, EdgeCounter};
use crate::edges::{
    BiasSetting, EdgeEventSource, EdgeMode, GpioCdevEdges, GpioConfig, LineSelector, ScriptedEdges,
};
use crate::sim::{SimHall, SimLineConfig};
use crate::source::{EdgeCapture, OdomSource, load_capture, scripted_from};

/// Which backend delivers the edges.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// The Hall sensor's GPIO line (gpiocdev).
    Hw,
    /// The simulated Hall sensor, driven by the scenario.
    #[default]
    Sim,
    /// A capture file.
    Replay,
}

/// Settings of the odometer producer (`agriloc producer odom key=value ...`).
///
/// For `sim`, `magnets_per_turn` and `wheel_circumference_m` default to the scenario's nominal
/// values; for `replay`, to the capture header's; for `hw` they are required.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OdomSettings {
    #[serde(default)]
    pub backend: BackendKind,
    /// GPIO chip (`gpiochip0` or `/dev/gpiochip0`); optional when the line is given by name.
    pub chip: Option<String>,
    /// The line: its name (`line="GPIO17"`) or its offset on the chip (`line=17`).
    #[serde(default, deserialize_with = "line_selector")]
    pub line: Option<LineSelector>,
    /// `rising` (one edge per magnet) or `both` (two; default).
    pub edges: Option<EdgeMode>,
    /// Kernel debounce period (µs); default 500, 0 = off.
    pub debounce_us: Option<u32>,
    /// Software debounce (µs); default: off when the kernel debounces, else `debounce_us`.
    pub sw_debounce_us: Option<u32>,
    /// Kernel event buffer (events); default 64.
    #[serde(default = "default_buffer")]
    pub event_buffer_size: u32,
    /// Line bias: `as_is` (default), `pull_up`, `pull_down`, `disabled`.
    #[serde(default)]
    pub bias: BiasSetting,
    /// Count edges of the inverted signal (open-collector sensors pull low at a magnet).
    #[serde(default)]
    pub active_low: bool,
    pub magnets_per_turn: Option<u32>,
    /// Nominal wheel circumference (m).
    pub wheel_circumference_m: Option<f64>,
    /// A heartbeat sample after this long without an edge (ms); default 100.
    pub heartbeat_ms: Option<u32>,
    /// Write every event to this `agriloc-capture v1` file.
    pub capture: Option<PathBuf>,
    /// Capture to play (`backend=replay`).
    pub file: Option<PathBuf>,
    /// Replay: shift recorded times onto the live clock.
    #[serde(default = "default_true")]
    pub restamp: bool,
}

fn default_buffer() -> u32 {
    64
}
fn default_true() -> bool {
    true
}

/// Default kernel debounce (µs): far below the ≈ 50 ms between edges at 1 m/s.
pub(crate) const DEFAULT_DEBOUNCE_US: u32 = 500;
/// Default heartbeat period (ms).
pub(crate) const DEFAULT_HEARTBEAT_MS: u32 = 100;

fn line_selector<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<LineSelector>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Line {
        Offset(u32),
        Name(String),
    }
    Ok(Some(match Line::deserialize(d)? {
        Line::Offset(o) => LineSelector::Offset(o),
        Line::Name(n) => LineSelector::Name(n),
    }))
}

impl Default for OdomSettings {
    fn default() -> Self {
        Self {
            backend: BackendKind::default(),
            chip: None,
            line: None,
            edges: None,
            debounce_us: None,
            sw_debounce_us: None,
            event_buffer_size: default_buffer(),
            bias: BiasSetting::default(),
            active_low: false,
            magnets_per_turn: None,
            wheel_circumference_m: None,
            heartbeat_ms: None,
            capture: None,
            file: None,
            restamp: true,
        }
    }
}

/// Everything that turns edges into distance, after defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Resolved {
    pub edges: EdgeMode,
    pub magnets_per_turn: u32,
    pub wheel_circumference_m: f64,
    /// What the kernel applies.
    pub kernel_debounce_us: u32,
    pub sw_debounce_us: u32,
    pub heartbeat_ms: u32,
}

impl Resolved {
    fn counter(&self) -> EdgeCounter {
        EdgeCounter::new(CounterConfig {
            edges: self.edges,
            magnets_per_turn: self.magnets_per_turn,
            wheel_circumference_m: self.wheel_circumference_m,
            sw_debounce_ns: self.sw_debounce_us as u64 * 1000,
            timestamp_offset_ns: self.kernel_debounce_us as u64 * 1000,
            heartbeat_ns: self.heartbeat_ms as u64 * 1_000_000,
        })
    }

    fn header(&self, backend: &str, line: &str) -> CaptureHeader {
        CaptureHeader::new(CaptureSensor::Odometer)
            .with("backend", backend)
            .with("line", line)
            .with("magnets_per_turn", self.magnets_per_turn)
            .with("wheel_circumference_m", self.wheel_circumference_m)
            .with("edges", self.edges.name())
            .with("debounce_us", self.kernel_debounce_us)
            .with("sw_debounce_us", self.sw_debounce_us)
            .with("heartbeat_ms", self.heartbeat_ms)
    }
}

impl OdomSettings {
    /// Fills in defaults; `kernel_debounce_us` is what the line really got.
    fn resolve(
        &self,
        magnets: Option<u32>,
        circumference: Option<f64>,
        heartbeat_ms: Option<u32>,
        edges: EdgeMode,
        kernel_debounce_us: u32,
    ) -> Result<Resolved, String> {
        let magnets_per_turn = self
            .magnets_per_turn
            .or(magnets)
            .ok_or("magnets_per_turn is required (magnets around the wheel)")?;
        let wheel_circumference_m = self
            .wheel_circumference_m
            .or(circumference)
            .ok_or("wheel_circumference_m is required (nominal wheel circumference, m)")?;
        if magnets_per_turn == 0 {
            return Err("magnets_per_turn must be at least 1".into());
        }
        if !(wheel_circumference_m.is_finite() && wheel_circumference_m > 0.0) {
            return Err(format!(
                "wheel_circumference_m = {wheel_circumference_m} must be > 0"
            ));
        }
        let heartbeat_ms = self
            .heartbeat_ms
            .or(heartbeat_ms)
            .unwrap_or(DEFAULT_HEARTBEAT_MS);
        if heartbeat_ms == 0 {
            return Err("heartbeat_ms must be at least 1".into());
        }
        let sw_debounce_us = self.sw_debounce_us.unwrap_or(if kernel_debounce_us > 0 {
            0
        } else {
            self.debounce_us.unwrap_or(DEFAULT_DEBOUNCE_US)
        });
        Ok(Resolved {
            edges,
            magnets_per_turn,
            wheel_circumference_m,
            kernel_debounce_us,
            sw_debounce_us,
            heartbeat_ms,
        })
    }

    fn attach_capture<E: EdgeEventSource>(
        &self,
        src: OdomSource<E>,
        r: &Resolved,
        backend: &str,
        line: &str,
        t0_ns: u64,
    ) -> Result<OdomSource<E>, String> {
        match &self.capture {
            None => Ok(src),
            Some(path) => {
                let c = EdgeCapture::create(path, r.header(backend, line).with(KEY_T0, t0_ns))
                    .map_err(|e| format!("capture: {e}"))?;
                Ok(src.with_capture(c))
            }
        }
    }
}

/// The simulated Hall sensor (for the producer and offline tools; its events are a pure
/// function of the scenario, the seed and the poll times).
pub fn sim_source(
    ctx: &SimContext,
    settings: &OdomSettings,
) -> Result<OdomSource<SimHall>, String> {
    let m = &ctx.scenario.odom;
    let edges = settings.edges.unwrap_or_default();
    let debounce = settings.debounce_us.unwrap_or(DEFAULT_DEBOUNCE_US);
    let r = settings.resolve(
        Some(m.magnets_per_turn),
        Some(m.wheel_circumference_m),
        None,
        edges,
        debounce,
    )?;
    let hall = SimHall::new(
        ctx,
        SimLineConfig {
            edges,
            debounce_ns: debounce as u64 * 1000,
            event_buffer_size: settings.event_buffer_size.max(1) as usize,
        },
    )?;
    let src = OdomSource::new(hall, r.counter(), Backend::Sim, debounce, "sim Hall sensor");
    settings.attach_capture(src, &r, "sim", "sim", ctx.t0_ns)
}

/// The Hall sensor on a real GPIO line; a one-line error if the chip or line is absent.
/// `t0_ns` is the pipeline's scenario time 0, recorded in a capture's header.
pub(crate) fn hw_source(
    settings: &OdomSettings,
    t0_ns: u64,
) -> Result<OdomSource<GpioCdevEdges>, String> {
    let line = settings
        .line
        .clone()
        .ok_or("backend=hw needs line=<name> or line=<offset> (and chip=… with an offset)")?;
    let edges = settings.edges.unwrap_or_default();
    // Check the distance settings before touching the hardware.
    settings.resolve(None, None, None, edges, 0)?;
    let gpio = GpioCdevEdges::open(&GpioConfig {
        chip: settings.chip.clone(),
        line,
        edges,
        debounce_us: settings.debounce_us.unwrap_or(DEFAULT_DEBOUNCE_US),
        event_buffer_size: settings.event_buffer_size.max(1),
        bias: settings.bias,
        active_low: settings.active_low,
    })?;
    let r = settings.resolve(None, None, None, edges, gpio.kernel_debounce_us())?;
    let describe = gpio.describe().to_owned();
    let src = OdomSource::new(
        gpio,
        r.counter(),
        Backend::Hw,
        r.kernel_debounce_us,
        describe.clone(),
    );
    settings.attach_capture(src, &r, "hw", &describe, t0_ns)
}

/// A capture played through the same counter, on the shared replay clock (the recording's t0
/// at `pipeline_t0_ns`). The header must say which edges it holds (`edges=`): counting a
/// rising-only capture as both edges would halve the distance.
pub(crate) fn replay_source(
    settings: &OdomSettings,
    pipeline_t0_ns: Option<u64>,
) -> Result<OdomSource<ScriptedEdges>, String> {
    let path = settings
        .file
        .as_ref()
        .ok_or("backend=replay needs file=<capture>")?;
    let cap = load_capture(path)?;
    let h = &cap.header;
    let edges: String = h.require("edges", "to count the distance (rising | both)")?;
    let recorded = EdgeMode::parse(&edges).ok_or_else(|| CaptureError::Invalid {
        file: h.file.clone(),
        key: "edges".into(),
        message: format!("{edges} is not rising or both"),
    })?;
    if let Some(e) = settings.edges
        && e != recorded
    {
        return Err(format!(
            "the capture holds {} edges; it cannot be counted as edges={}",
            recorded.name(),
            e.name()
        ));
    }
    let kernel_debounce_us = h.get::<u32>("debounce_us")?.unwrap_or(0);
    let mut s = settings.clone();
    if s.sw_debounce_us.is_none() {
        s.sw_debounce_us = h.get::<u32>("sw_debounce_us")?;
    }
    let r = s.resolve(
        h.get::<u32>("magnets_per_turn")?,
        h.get::<f64>("wheel_circumference_m")?,
        h.get::<u32>("heartbeat_ms")?,
        recorded,
        kernel_debounce_us,
    )?;
    let edges = scripted_from(&cap, settings.restamp, live_t0_ns(pipeline_t0_ns))?;
    let t0_live = edges.clock().t0_live_ns();
    let describe = format!("replay {}", path.display());
    let src = OdomSource::new(
        edges,
        r.counter(),
        Backend::Replay,
        kernel_debounce_us,
        describe.clone(),
    )
    .with_bad_records(cap.bad_records, cap.truncated_lines);
    settings.attach_capture(src, &r, "replay", &describe, t0_live)
}

/// The `agriloc producer odom` role.
pub fn run(args: &ProducerArgs) -> Result<(), String> {
    let settings: OdomSettings = args.settings("odom").map_err(|e| e.to_string())?;
    let spec = &shm_types::service::ODOM;
    let err = |e: String| format!("odometer: {e}");
    match settings.backend {
        BackendKind::Hw => {
            let t0 = args.t0_ns.unwrap_or_else(monotonic_ns);
            let mut src = hw_source(&settings, t0).map_err(err)?;
            publish(args, Role::Odom, spec, Backend::Hw, &mut src)
        }
        BackendKind::Sim => {
            let ctx = args.sim_context().map_err(|e| e.to_string())?;
            let mut src = sim_source(&ctx, &settings).map_err(err)?;
            publish(args, Role::Odom, spec, Backend::Sim, &mut src)
        }
        BackendKind::Replay => {
            let mut src = replay_source(&settings, args.t0_ns).map_err(err)?;
            publish(args, Role::Odom, spec, Backend::Replay, &mut src)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use agriloc_producer_runtime::{SensorSource, settings};
    use agriloc_scenario::Scenario;
    use shm_types::WheelOdom;

    use crate::edges::{EdgeEvent, EdgeKind};

    const T0: u64 = 20_000_000_000;
    const MS: u64 = 1_000_000;

    fn ctx(seed: u64, f: impl FnOnce(&mut Scenario)) -> SimContext {
        let mut s = Scenario::default();
        s.odom.slips.clear();
        f(&mut s);
        SimContext::new(s, Some(seed), T0)
    }

    fn temp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!(
            "agriloc-odometer-{}-{name}.cap",
            std::process::id()
        ))
    }

    /// Polls a time-driven source at its due times, like the producer loop (from `start_ns`).
    fn drive<S: SensorSource<Sample = WheelOdom>>(
        src: &mut S,
        start_ns: u64,
        until_ns: u64,
    ) -> Vec<WheelOdom> {
        let mut out = Vec::new();
        let mut now = start_ns;
        while let Some(due) = src.next_due_ns() {
            now = now.max(due);
            if now > until_ns || src.finished() {
                break;
            }
            src.poll(now, &mut |s| out.push(s)).unwrap();
        }
        out
    }

    fn edges_only(v: &[WheelOdom]) -> Vec<&WheelOdom> {
        v.iter()
            .filter(|s| s.event != WheelOdom::EVENT_HEARTBEAT)
            .collect()
    }

    #[test]
    fn settings_parse_and_name_what_is_missing() {
        let s: OdomSettings = settings::from_pairs(&[
            "backend=hw".into(),
            "chip=gpiochip0".into(),
            "line=17".into(),
            "edges=rising".into(),
            "magnets_per_turn=8".into(),
            "wheel_circumference_m=1.25".into(),
            "bias=pull_up".into(),
        ])
        .unwrap();
        assert_eq!(s.line, Some(LineSelector::Offset(17)));
        assert_eq!(
            (s.edges, s.bias),
            (Some(EdgeMode::Rising), BiasSetting::PullUp)
        );
        let n: OdomSettings = settings::from_pairs(&["line=GPIO17".into()]).unwrap();
        assert_eq!(n.line, Some(LineSelector::Name("GPIO17".into())));
        assert_eq!(
            settings::from_pairs::<OdomSettings>(&[]).unwrap(),
            OdomSettings::default()
        );
        let e = settings::from_pairs::<OdomSettings>(&["magnets=8".into()]).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("magnets"));

        let Err(e) = hw_source(
            &OdomSettings {
                backend: BackendKind::Hw,
                ..OdomSettings::default()
            },
            0,
        ) else {
            panic!()
        };
        assert!(e.contains("needs line="), "{e}");
        let Err(e) = hw_source(
            &OdomSettings {
                line: Some(LineSelector::Offset(17)),
                ..OdomSettings::default()
            },
            0,
        ) else {
            panic!()
        };
        assert!(e.contains("magnets_per_turn is required"), "{e}");
        // This machine has no GPIO chip: a one-line error naming it.
        let Err(e) = hw_source(&s, 0) else {
            panic!("a GPIO chip answered")
        };
        assert!(
            e.contains("/dev/gpiochip0 not found") && !e.contains('\n'),
            "{e}"
        );
    }

    #[test]
    fn sim_distance_is_truth_times_nominal_over_true_circumference() {
        let c = ctx(3, |_| {});
        let m = &c.scenario.odom;
        let ratio = m.wheel_circumference_m / m.true_circumference_m;
        let mut src = sim_source(&c, &OdomSettings::default()).unwrap();
        let end = c.monotonic_ns(c.trajectory.end_time_s() + 1.0);
        let out = drive(&mut src, T0, end);
        let mpe = out[0].metres_per_edge;
        assert!((mpe - 1.25 / 16.0).abs() < 1e-15);
        let last = out.last().unwrap();
        let expected = c.trajectory.length_m() * ratio;
        assert!(
            (last.distance_m - expected).abs() <= mpe,
            "{} vs {expected}",
            last.distance_m
        );
        // All along, within two edges of the truth (the rim starts at a random phase).
        for s in edges_only(&out) {
            let truth = c.truth_at_ns(s.header.t_meas_ns).distance_m * ratio;
            assert!(
                (s.distance_m - truth).abs() <= 2.0 * mpe,
                "{s:?} vs {truth}"
            );
        }
        // On a row at 0.8 m/s the edge speeds read 0.8 × nominal / true.
        let row = &c.trajectory.segments()[0];
        let cruise: Vec<_> = edges_only(&out)
            .into_iter()
            .filter(|s| {
                let t = c.scenario_time_s(s.header.t_meas_ns);
                t > row.t0 + 2.0 && t < row.t0 + row.duration - 1.0
            })
            .collect();
        assert!(cruise.len() > 200);
        for s in &cruise {
            assert!((s.speed_mps - 0.8 * ratio).abs() < 0.002, "{s:?}");
            assert_eq!(s.flags, 0);
        }
        assert_eq!(out.iter().filter(|s| s.missed_edges > 0).count(), 0);
    }

    #[test]
    fn heartbeats_tell_a_stopped_wheel() {
        let c = ctx(3, |_| {});
        let mut src = sim_source(&c, &OdomSettings::default()).unwrap();
        // Standing still for the first 3 s.
        let out = drive(&mut src, T0, c.monotonic_ns(2.95));
        assert_eq!(out.len(), 29);
        for (k, s) in out.iter().enumerate() {
            assert_eq!(s.event, WheelOdom::EVENT_HEARTBEAT);
            // Stamped on the 100 ms grid (published 0.5 ms later, once the kernel debounce
            // could no longer report an edge before it).
            assert_eq!(s.header.t_meas_ns, T0 + (k as u64 + 1) * 100 * MS);
            assert_eq!(s.flags, WheelOdom::FLAG_SPEED_UPPER_BOUND);
            assert_eq!(s.edges_total, 0);
        }
        // The bound shrinks as the wheel keeps still: one sector (0.156 m) per time waited.
        assert!(
            (out[28].speed_mps - 1.25 / 8.0 / 2.9).abs() < 1e-12,
            "{}",
            out[28].speed_mps
        );
        assert_eq!(out[28].interval_ns, 2_900 * MS);
        assert_eq!(src.counter().stats().heartbeats, 29);
    }

    #[test]
    fn a_wheel_turning_backwards_still_counts_forward() {
        // Left wheel 2 m out, turn radius 1.5 m: in the left turns it rolls backwards at
        // v·(1 − 2/1.5). The Hall sensor cannot tell: the distance grows by |rim distance|.
        let y = 2.0;
        let c = ctx(4, |s| {
            s.odom.wheel_lateral_m = y;
            s.odom.edge_jitter_us = 0.0;
        });
        let (turn, t_a, t_b) = crate::sim::first_turn(&c);
        // |∫(v − ω y) dt| over the turn, on the simulator's own grid.
        let mut abs_rim = 0.0;
        let mut signed_rim = 0.0;
        let mut t = c.monotonic_ns(t_a);
        let mut prev = c.truth_at_ns(t);
        while t < c.monotonic_ns(t_b) {
            t += MS;
            let s = c.truth_at_ns(t);
            let ds = s.distance_m
                - prev.distance_m
                - y * agriloc_scenario::wrap_pi(s.heading_rad - prev.heading_rad);
            abs_rim += ds.abs();
            signed_rim += ds;
            prev = s;
        }
        let mut src = sim_source(&c, &OdomSettings::default()).unwrap();
        let start = c.monotonic_ns(t_a);
        let out = drive(&mut src, start, c.monotonic_ns(t_b));
        let ratio = 1.25 / 1.2475;
        let d = out.last().unwrap().distance_m;
        assert!(
            (d - abs_rim * ratio).abs() < 3.0 * 1.25 / 16.0,
            "{d} vs {}",
            abs_rim * ratio
        );
        // The wheel went backwards over the whole U-turn (−path/3), yet the count went up.
        let path: f64 = turn.iter().map(|s| s.length).sum();
        assert!((signed_rim + path / 3.0).abs() < 1e-3, "{signed_rim}");
        assert!(d > 1.5, "{d}");
    }

    #[test]
    fn same_seed_and_poll_times_give_identical_samples() {
        let run = |seed| {
            let c = ctx(seed, |s| s.odom.bounce_probability = 0.2);
            let mut src = sim_source(&c, &OdomSettings::default()).unwrap();
            drive(&mut src, T0, c.monotonic_ns(20.0))
        };
        let a = run(8);
        assert!(a.len() > 150);
        assert_eq!(a, run(8));
        assert_ne!(a, run(9));
    }

    #[test]
    fn sim_capture_replays_to_identical_samples() {
        let path = temp("sim");
        // Bounces and software debounce only (no kernel debounce): the capture holds the raw
        // events and the replay must drop the same ones.
        let c = ctx(6, |s| s.odom.bounce_probability = 0.3);
        let settings = OdomSettings {
            debounce_us: Some(0),
            sw_debounce_us: Some(300),
            capture: Some(path.clone()),
            ..OdomSettings::default()
        };
        let mut src = sim_source(&c, &settings).unwrap();
        let live = drive(&mut src, T0 + 123, c.monotonic_ns(25.0));
        let debounced = src.counter().stats().debounced;
        assert!(debounced > 20, "{debounced}");
        drop(src);
        let text = std::fs::read_to_string(&path).unwrap();
        let header = text.lines().next().unwrap();
        assert!(
            header.starts_with("# agriloc-capture v1 odometer "),
            "{header}"
        );
        for k in [
            "magnets_per_turn=8",
            "wheel_circumference_m=1.25",
            "edges=both",
            "sw_debounce_us=300",
            "t_start_ns=20000000123",
        ] {
            assert!(header.contains(k), "{k} in {header}");
        }

        for restamp in [false, true] {
            let shift: u64 = if restamp { 1_000_000_000_000 } else { 0 };
            let mut r = replay_source(
                &OdomSettings {
                    backend: BackendKind::Replay,
                    file: Some(path.clone()),
                    restamp,
                    ..OdomSettings::default()
                },
                Some(T0 + shift),
            )
            .unwrap();
            let played = drive(&mut r, T0 + 123 + shift, c.monotonic_ns(25.0) + shift);
            assert_eq!(played.len(), live.len(), "restamp {restamp}");
            for (a, b) in live.iter().zip(&played) {
                let mut b = *b;
                assert_eq!(b.header.backend, Backend::Replay as u8);
                b.header.backend = Backend::Sim as u8;
                b.header.t_meas_ns -= shift;
                assert_eq!(*a, b);
            }
            assert_eq!(r.counter().stats().debounced, debounced);
        }
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn kernel_gaps_survive_capture_and_replay() {
        let path = temp("gaps");
        let ev = |kind, t_ms: u64, n| EdgeEvent {
            kind,
            timestamp_ns: T0 + t_ms * MS,
            line_seqno: n,
            seqno: n,
        };
        use EdgeKind::{Falling as F, Rising as R};
        // Events 3, 4 and 7 were dropped by the kernel.
        let script = ScriptedEdges::new([
            ev(R, 100, 1),
            ev(F, 150, 2),
            ev(F, 400, 5),
            ev(R, 450, 6),
            ev(R, 900, 8),
        ])
        .with_origin(T0);
        let settings = OdomSettings {
            magnets_per_turn: Some(4),
            wheel_circumference_m: Some(1.0),
            capture: Some(path.clone()),
            ..OdomSettings::default()
        };
        let r = settings
            .resolve(None, None, None, EdgeMode::Both, 0)
            .unwrap();
        let mut src = OdomSource::new(script, r.counter(), Backend::Hw, 0, "script")
            .with_capture(EdgeCapture::create(&path, r.header("hw", "script")).unwrap());
        let live = drive(&mut src, T0, T0 + 2_000 * MS);
        drop(src);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text.contains("\n# missed 2\n") && text.contains("\n# missed 1\n"),
            "{text}"
        );
        let e = edges_only(&live);
        assert_eq!(e.len(), 5);
        assert_eq!((e[2].edges_total, e[2].missed_edges), (5, 2));
        assert!(e[2].flags & WheelOdom::FLAG_AFTER_GAP != 0);
        assert_eq!((e[4].edges_total, e[4].line_seqno), (8, 8));
        assert!((e[4].distance_m - 1.0).abs() < 1e-12, "8 edges of 1/8 m");
        // Heartbeats only where 100 ms passed without an edge, in time order with the edges.
        assert!(
            live.windows(2)
                .all(|w| w[1].header.t_meas_ns >= w[0].header.t_meas_ns)
        );
        let hb = live
            .iter()
            .filter(|s| s.event == WheelOdom::EVENT_HEARTBEAT)
            .count();
        // 150 → 250, 350; 450 → 550, 650, 750, 850. (The script ends with its last event.)
        assert_eq!(hb, 2 + 4);

        let mut rs = replay_source(
            &OdomSettings {
                backend: BackendKind::Replay,
                file: Some(path.clone()),
                restamp: false,
                ..OdomSettings::default()
            },
            None,
        )
        .unwrap();
        let played = drive(&mut rs, T0, T0 + 2_000 * MS);
        assert_eq!(played.len(), live.len());
        for (a, b) in live.iter().zip(&played) {
            let mut b = *b;
            b.header.backend = Backend::Hw as u8;
            assert_eq!(*a, b);
        }
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn a_capture_that_does_not_say_which_edges_it_holds_is_refused_naming_the_key() {
        let path = temp("noedges");
        std::fs::write(
            &path,
            "# agriloc-capture v1 odometer magnets_per_turn=4 wheel_circumference_m=1\n5 rising\n9 rising\n",
        )
        .unwrap();
        let s = OdomSettings {
            backend: BackendKind::Replay,
            file: Some(path.clone()),
            ..OdomSettings::default()
        };
        let Err(e) = replay_source(&s, None) else {
            panic!("a capture without edges= was counted")
        };
        assert!(
            e.contains("lacks edges=..., needed to count the distance"),
            "{e}"
        );
        // With the key, and a power-cut last line: played, the cut line counted.
        std::fs::write(
            &path,
            "# agriloc-capture v1 odometer edges=rising magnets_per_turn=4 wheel_circumference_m=1\n5 rising\n9 ris",
        )
        .unwrap();
        let src = replay_source(&s, None).unwrap();
        let mut h = <shm_types::Health as shm_types::Message>::zeroed();
        src.report(&mut h);
        assert_eq!(h.counter("replay_truncated_lines"), Some(1));
        let _ = std::fs::remove_file(&path);
    }
}
