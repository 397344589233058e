//! # agriloc-gnss — u-blox NEO-M8P RTK receiver (UBX over a serial port)
//!
//! Side by side, one concern per file:
//! * [`framer`] — UBX / RTCM3 / NMEA stream framing with checksums, resync and counters;
//! * [`nav`] — UBX decoding (NAV-PVT, HPPOSLLH, RELPOSNED v0, SAT, SVIN, EOE, ACK, MON-VER,
//!   RXM-RTCM) over the `ublox` crate, with its defects worked around;
//! * [`epoch`] — NAV messages of one iTOW → one `GnssFix`, stamped at the first byte;
//! * [`geodesy`] — exact WGS84 ↔ ECEF ↔ ENU and the local frame's origin;
//! * [`decoder`] — the chain above, shared by every backend and by `agriloc gnss decode`;
//! * [`serial`] — the real link (`serialport`, reopen with backoff) behind a byte-link trait;
//! * [`sim`] — the simulated receiver: ground truth → the UBX bytes the M8P sends;
//! * [`paced`] — a plain log re-timed as a UART delivers it (optionally without NAV-EOE), and
//!   the epoch-closing delay measured on it;
//! * [`ntrip`] — the NTRIP client (1.0/2.0, source table, GGA, CRC-checked RTCM3 to the
//!   receiver, reconnect with backoff), a thread of the hw backend;
//! * [`rtcm3`] — RTCM3 1005 / 1077 messages built bit by bit (test casters, examples);
//! * [`capture`] — raw-byte capture with host time stamps, and replay input;
//! * [`configure`] — `agriloc gnss configure rover|base`, every step acknowledged;
//! * [`source`] — the hw / sim / replay `SensorSource`s;
//! * [`cli`] — `agriloc gnss decode|configure`.

pub(crate) mod capture;
pub mod cli;
pub mod configure;
pub mod decoder;
pub mod epoch;
pub mod framer;
pub mod geodesy;
pub mod nav;
pub mod ntrip;
pub mod paced;
pub mod rtcm3;
pub mod serial;
pub mod sim;
pub(crate) mod source;

use std::path::PathBuf;
use std::time::Duration;

use serde::Deserialize;
use shm_types::clock::monotonic_ns;
use shm_types::{Backend, GnssFix, Role};

use agriloc_producer_runtime::capture::{CaptureError, KEY_T0};
use agriloc_producer_runtime::producer::publish;
use agriloc_producer_runtime::replay_clock::live_t0_ns;
use agriloc_producer_runtime::{ProducerArgs, ReplayClock, SensorSource, SimContext};

use crate::capture::CaptureFile;
use crate::decoder::GnssDecoder;
use crate::epoch::EpochConfig;
use crate::geodesy::{EnuResolver, Geodetic, OriginMode};
use crate::serial::SerialLink;
use crate::source::{HwSource, ReplaySource, SimSource, Speed};

/// The largest epoch [`GnssSettings::worst_delay_ms`] allows for: NAV-PVT, HPPOSLLH,
/// RELPOSNED v1 and a NAV-SAT of 40 satellites (100 + 44 + 72 + 488 bytes) plus NAV-DOP,
/// POSECEF, VELECEF and TIMEGPS (~130 bytes): about 840 bytes; 1000 with margin.
pub const MAX_EPOCH_BYTES: u32 = 1000;

/// Which backend feeds the decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendSetting {
    Hw,
    Sim,
    Replay,
}

/// Origin of the local ENU frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OriginSetting {
    /// The RTK base (from RELPOSNED); `base` if given, else learned from the first RTK epoch.
    Base,
    /// The `datum` point.
    Datum,
    /// The first valid fix.
    First,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SpeedSetting {
    Real,
    Max,
}

/// `agriloc producer gnss key=value ...` settings (or `[sensors.gnss]` of a pipeline file).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GnssSettings {
    pub backend: BackendSetting,
    /// Serial device of the `hw` backend, e.g. `/dev/ttyACM0`.
    pub device: Option<String>,
    pub baud: u32,
    /// A read waits at most this long (a stop request is noticed within it).
    pub read_timeout_ms: u64,
    /// Receiver output delay subtracted from the first byte's time (calibratable).
    pub receiver_latency_ms: f64,
    /// An epoch without NAV-EOE and without a following epoch is closed after this long.
    pub epoch_timeout_ms: f64,
    /// Without NAV-EOE: an epoch closes when the line was idle this many character times
    /// (at `baud`, 8N1; at least 2 ms) after its NAV-PVT. 0: never by idle.
    pub epoch_idle_chars: u32,
    /// Without NAV-EOE: close an epoch once the receiver's learned message set is complete.
    pub epoch_learn_set: bool,
    pub origin: OriginSetting,
    /// `[lat_deg, lon_deg, height_m]` of the datum (`origin = "datum"`).
    pub datum: Option<[f64; 3]>,
    /// `[lat_deg, lon_deg, height_m]` of the RTK base antenna, if surveyed.
    pub base: Option<[f64; 3]>,
    /// Record every read (bytes as read, host time) to this file.
    pub capture: Option<PathBuf>,
    /// Capture or UBX stream for the `replay` backend.
    pub file: Option<PathBuf>,
    pub speed: SpeedSetting,
    /// RTK corrections from an NTRIP caster, written to the receiver (`hw` backend).
    pub ntrip: Option<ntrip::NtripSettings>,
    /// Replay: map the recorded times onto the live clock through the pipeline's t0 (default);
    /// `false` keeps a capture's recorded times (a plain stream has none: refused).
    pub restamp: bool,
}

impl Default for GnssSettings {
    fn default() -> Self {
        Self {
            backend: BackendSetting::Sim,
            device: None,
            baud: 115_200,
            read_timeout_ms: 50,
            receiver_latency_ms: 100.0,
            epoch_timeout_ms: 500.0,
            epoch_idle_chars: epoch::IDLE_GAP_CHARS,
            epoch_learn_set: true,
            origin: OriginSetting::Base,
            datum: None,
            base: None,
            capture: None,
            file: None,
            speed: SpeedSetting::Real,
            ntrip: None,
            restamp: true,
        }
    }
}

fn geodetic(v: [f64; 3], key: &str) -> Result<Geodetic, String> {
    let g = Geodetic::new(v[0], v[1], v[2]);
    if g.is_valid() {
        Ok(g)
    } else {
        Err(format!(
            "gnss setting {key}: [lat_deg, lon_deg, height_m] must be finite, |lat| <= 90, |lon| <= 180"
        ))
    }
}

impl GnssSettings {
    /// Checks ranges; errors name the key.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.receiver_latency_ms.is_finite()
            && (0.0..=2000.0).contains(&self.receiver_latency_ms))
        {
            return Err("gnss setting receiver_latency_ms: must be within 0..2000".into());
        }
        if !(self.epoch_timeout_ms.is_finite()
            && self.epoch_timeout_ms > 0.0
            && self.epoch_timeout_ms <= 10_000.0)
        {
            return Err("gnss setting epoch_timeout_ms: must be within (0, 10000]".into());
        }
        if !(1..=1000).contains(&self.read_timeout_ms) {
            return Err("gnss setting read_timeout_ms: must be within 1..1000".into());
        }
        if self.epoch_idle_chars > 10_000 {
            return Err("gnss setting epoch_idle_chars: must be within 0..10000".into());
        }
        if self.baud == 0 {
            return Err("gnss setting baud: must be > 0".into());
        }
        if self.origin == OriginSetting::Datum && self.datum.is_none() {
            return Err(
                "gnss setting origin=datum needs datum=[lat_deg, lon_deg, height_m]".into(),
            );
        }
        if let Some(d) = self.datum {
            geodetic(d, "datum")?;
        }
        if let Some(b) = self.base {
            geodetic(b, "base")?;
        }
        if let Some(n) = &self.ntrip {
            n.validate()?;
            if self.backend != BackendSetting::Hw {
                return Err(
                    "gnss setting ntrip: corrections go to a real receiver: needs backend=hw"
                        .into(),
                );
            }
        }
        match self.backend {
            BackendSetting::Hw if self.device.is_none() => {
                Err("gnss backend=hw needs device=PATH (e.g. device=/dev/ttyACM0)".into())
            }
            BackendSetting::Replay if self.file.is_none() => {
                Err("gnss backend=replay needs file=PATH (a capture or a .ubx stream)".into())
            }
            _ => Ok(()),
        }
    }

    pub fn epoch_config(&self) -> EpochConfig {
        EpochConfig {
            receiver_latency_ns: (self.receiver_latency_ms * 1e6).round() as u64,
            timeout_ns: (self.epoch_timeout_ms * 1e6).round() as u64,
            idle_gap_ns: match self.epoch_idle_chars {
                0 => 0,
                n => epoch::idle_gap_ns(self.baud, n),
            },
            learn_message_set: self.epoch_learn_set,
        }
    }

    /// The worst delay from a fix's time of validity to its publication that these settings
    /// lead to, in ms: the receiver's latency, plus the sending of an epoch of up to
    /// [`MAX_EPOCH_BYTES`] at `baud`, plus the idle gap that closes it without NAV-EOE (the
    /// learned message set usually closes it sooner). Fusion's delayed horizon must cover it
    /// (`agriloc up` sets `fusion.horizon_ms` from it unless the file does).
    pub fn worst_delay_ms(&self) -> f64 {
        let c = self.epoch_config();
        let send_ns = MAX_EPOCH_BYTES as f64 * 10.0 / f64::from(self.baud.max(1)) * 1e9;
        self.receiver_latency_ms + (send_ns + c.idle_gap_ns as f64) * 1e-6
    }

    /// The origin mode; `sim_base` is the simulator's base (= the scenario datum), used when no
    /// base position is configured.
    pub fn origin_mode(&self, sim_base: Option<Geodetic>) -> Result<OriginMode, String> {
        let base = match self.base {
            Some(b) => Some(geodetic(b, "base")?),
            None => sim_base,
        };
        Ok(match self.origin {
            OriginSetting::Base => OriginMode::Base { base },
            OriginSetting::Datum => {
                let d = self
                    .datum
                    .ok_or("gnss setting origin=datum needs datum=[lat_deg, lon_deg, height_m]")?;
                OriginMode::Datum {
                    datum: geodetic(d, "datum")?,
                    base,
                }
            }
            OriginSetting::First => OriginMode::FirstFix,
        })
    }

    fn decoder(&self, sim_base: Option<Geodetic>) -> Result<GnssDecoder, String> {
        Ok(GnssDecoder::new(
            self.epoch_config(),
            EnuResolver::new(self.origin_mode(sim_base)?),
        ))
    }

    /// The capture of this run: its header carries the pipeline's t0 (what a replay aligns on)
    /// and the base position the decoder was given (so a replay puts the fixes in the same
    /// frame, bit for bit).
    fn capture_file(
        &self,
        backend: &str,
        t0_ns: u64,
        base: Option<[f64; 3]>,
    ) -> Result<Option<CaptureFile>, String> {
        let Some(path) = &self.capture else {
            return Ok(None);
        };
        let mut keys = vec![
            ("backend", backend.to_owned()),
            ("baud", self.baud.to_string()),
            (KEY_T0, t0_ns.to_string()),
            (
                "receiver_latency_ms",
                format!("{:?}", self.receiver_latency_ms),
            ),
        ];
        if let Some(d) = &self.device {
            keys.push(("device", d.clone()));
        }
        if let Some([lat, lon, h]) = self.base.or(base) {
            keys.push(("base", format!("{lat:?},{lon:?},{h:?}")));
        }
        CaptureFile::create(path, &keys).map(Some)
    }
}

/// The simulated receiver through the production decoder, for the producer and for offline
/// tools (the accuracy benchmark drives it with a virtual clock: it reads no clock itself).
/// The base is the scenario datum, so fixes land in the trajectory's ENU frame.
pub fn sim_source(
    ctx: &SimContext,
    settings: &GnssSettings,
) -> Result<impl SensorSource<Sample = GnssFix> + use<>, String> {
    settings.validate()?;
    let d = ctx.scenario.datum;
    let decoder = settings.decoder(Some(Geodetic::new(d.lat_deg, d.lon_deg, d.height_m)))?;
    let capture =
        settings.capture_file("sim", ctx.t0_ns, Some([d.lat_deg, d.lon_deg, d.height_m]))?;
    Ok(SimSource::new(ctx, decoder, capture))
}

/// A capture or plain stream on the shared replay clock: a capture's recorded t0 (`t0_ns`) plays
/// at `pipeline_t0_ns` (standalone: shortly after the parse); a plain stream has no host times,
/// so its first epoch is taken as measured at that t0 and every epoch is delivered the receiver
/// latency after its iTOW. The base position comes from the capture header unless set.
pub(crate) fn replay_source(
    settings: &GnssSettings,
    pipeline_t0_ns: Option<u64>,
) -> Result<ReplaySource, String> {
    settings.validate()?;
    let path = settings.file.clone().unwrap_or_default();
    let file = capture::load_replay(&path)?;
    let name = path.display().to_string();
    let Some(first) = file.records.first().map(|r| r.t_ns) else {
        return Err(CaptureError::Empty { file: name }.into());
    };
    let live_t0 = live_t0_ns(pipeline_t0_ns);
    let (clock, base) = match &file.header {
        Some(h) => {
            let (t0, in_header) = h.recorded_t0(Some(first))?;
            let base = match h.get::<String>("base")? {
                Some(b) => Some(parse_base(&b).ok_or_else(|| CaptureError::Invalid {
                    file: name.clone(),
                    key: "base".into(),
                    message: format!("{b} is not lat_deg,lon_deg,height_m"),
                })?),
                None => None,
            };
            (
                ReplayClock::new(t0, in_header, live_t0, settings.restamp),
                base,
            )
        }
        None if !settings.restamp => {
            return Err(format!(
                "{name}: restamp=false needs the host times of an agriloc capture; a plain stream has none"
            ));
        }
        None => {
            let latency_ns = settings.epoch_config().receiver_latency_ns;
            (ReplayClock::new(0, false, live_t0 + latency_ns, true), None)
        }
    };
    let speed = match settings.speed {
        SpeedSetting::Real => Speed::Real,
        SpeedSetting::Max => Speed::Max,
    };
    let base = base.map(|[lat, lon, h]| Geodetic::new(lat, lon, h));
    Ok(ReplaySource::new(
        file,
        clock,
        speed,
        settings.decoder(base)?,
    ))
}

/// `lat,lon,h` (a capture header's `base`).
fn parse_base(s: &str) -> Option<[f64; 3]> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse().ok())
        .collect::<Option<_>>()?;
    let b: [f64; 3] = v.try_into().ok()?;
    geodetic(b, "base").ok().map(|_| b)
}

/// Starts the NTRIP thread: its frames go to the producer's own port through a queue, or to
/// `corrections_device` directly.
fn start_ntrip(n: &ntrip::NtripSettings, baud: u32) -> Result<source::NtripLink, String> {
    use std::sync::Arc;
    // A password file that cannot be read is a configuration error: said at start, not retried.
    n.credentials().map_err(|e| e.to_string())?;
    let shared = Arc::new(ntrip::NtripShared::default());
    let (queue, sink): (_, Box<dyn ntrip::CorrectionSink>) = match &n.corrections_device {
        Some(dev) => (
            None,
            Box::new(ntrip::PortSink::open(
                dev,
                n.corrections_baud.unwrap_or(baud),
            )?),
        ),
        None => {
            let q = Arc::new(ntrip::CorrectionQueue::default());
            (Some(q.clone()), Box::new(q))
        }
    };
    let thread = ntrip::spawn(n.clone(), shared.clone(), sink)
        .map_err(|e| format!("cannot start the ntrip thread: {e}"))?;
    Ok(source::NtripLink {
        shared,
        queue,
        thread: Some(thread),
    })
}

/// The `agriloc producer gnss` role.
pub fn run(args: &ProducerArgs) -> Result<(), String> {
    let settings: GnssSettings = args.settings("gnss").map_err(|e| e.to_string())?;
    settings.validate()?;
    let spec = &shm_types::service::GNSS;
    match settings.backend {
        BackendSetting::Sim => {
            let ctx = args.sim_context().map_err(|e| e.to_string())?;
            let mut src = sim_source(&ctx, &settings)?;
            publish(args, Role::Gnss, spec, Backend::Sim, &mut src)
        }
        BackendSetting::Hw => {
            let device = settings.device.clone().unwrap_or_default();
            let link = SerialLink::open(
                &device,
                settings.baud,
                Duration::from_millis(settings.read_timeout_ms),
            )?;
            let t0 = args.t0_ns.unwrap_or_else(monotonic_ns);
            let mut src = HwSource::new(
                link,
                |l| *l.stats(),
                settings.decoder(None)?,
                settings.capture_file("hw", t0, None)?,
            );
            if let Some(n) = &settings.ntrip {
                src.set_ntrip(start_ntrip(n, settings.baud)?);
            }
            publish(args, Role::Gnss, spec, Backend::Hw, &mut src)
        }
        BackendSetting::Replay => {
            let mut src = replay_source(&settings, args.t0_ns)?;
            publish(args, Role::Gnss, spec, Backend::Replay, &mut src)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use agriloc_producer_runtime::settings::from_pairs;

    #[test]
    fn settings_parse_and_validate() {
        let s: GnssSettings = from_pairs(&[
            "backend=hw".into(),
            "device=/dev/ttyACM0".into(),
            "receiver_latency_ms=80".into(),
            "origin=datum".into(),
            "datum=[48.4, 11.7, 490.0]".into(),
        ])
        .unwrap();
        assert_eq!(s.backend, BackendSetting::Hw);
        assert_eq!(s.epoch_config().receiver_latency_ns, 80_000_000);
        s.validate().unwrap();
        let e =
            from_pairs::<GnssSettings>(&["backend=hw".into(), "baudrate=9600".into()]).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("baudrate"));
        let e = from_pairs::<GnssSettings>(&["backend=usb".into()]).unwrap_err();
        assert!(e.to_string().contains("backend"), "{e}");
        let s: GnssSettings = from_pairs(&["backend=hw".into()]).unwrap();
        assert!(s.validate().unwrap_err().contains("device=PATH"));
        let s: GnssSettings = from_pairs(&["origin=datum".into()]).unwrap();
        assert!(s.validate().unwrap_err().contains("datum="));
        let s: GnssSettings = from_pairs(&["base=[95.0, 0.0, 0.0]".into()]).unwrap();
        assert!(s.validate().unwrap_err().contains("base"));
    }

    #[test]
    fn an_absent_device_is_a_one_line_error() {
        let e = SerialLink::open(
            "/dev/agriloc-no-such-tty",
            115_200,
            Duration::from_millis(10),
        )
        .err()
        .unwrap();
        assert!(
            e.starts_with("cannot open serial port /dev/agriloc-no-such-tty at 115200 Bd"),
            "{e}"
        );
        assert!(!e.contains('\n'));
    }
}
