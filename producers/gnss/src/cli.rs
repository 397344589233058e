//! `agriloc gnss ...`: offline decoding and receiver configuration.

use std::io::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use serde_json::json;

use crate::capture::{self, CAPTURE_MAGIC};
use crate::configure::{self, Answer, BaseMode, BaseOptions, Port, RoverOptions};
use crate::decoder::{GnssDecoder, skip_comment_header};
use crate::epoch::{CloseReason, Epoch, EpochConfig};
use crate::geodesy::{EnuResolver, Geodetic, OriginMode};
use crate::serial::SerialLink;
use shm_types::GnssFix;

/// Offline and receiver-configuration tools.
#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Decode a UBX stream (u-center .ubx, gpsd log with its `#` header, or an agriloc capture):
    /// one line per epoch, errors on stderr with a count at the end.
    Decode {
        file: PathBuf,
        /// One JSON object per epoch.
        #[arg(long)]
        json: bool,
    },
    /// Re-time a plain log as a UART delivers it (optionally without NAV-EOE), print when its
    /// epochs close with and without early closing (learned message set, idle line), and
    /// optionally write it as a capture (`backend=replay file=...`).
    Pace {
        file: PathBuf,
        /// Remove every NAV-EOE (a receiver that does not send it).
        #[arg(long)]
        strip_eoe: bool,
        #[arg(long, default_value_t = 115_200)]
        baud: u32,
        /// From an epoch's iTOW to its first byte on the wire.
        #[arg(long, default_value_t = 30.0)]
        output_delay_ms: f64,
        /// Receiver latency of the meas → publish figure (the producer's receiver_latency_ms).
        #[arg(long, default_value_t = 100.0)]
        receiver_latency_ms: f64,
        /// Write the paced stream as an agriloc capture (a new file: never overwritten).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print a JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// NTRIP caster tools: its source table, or a mountpoint's corrections (CRC-checked) for a
    /// while, with the client's counters.
    Ntrip {
        #[command(subcommand)]
        action: NtripAction,
    },
    /// Write a base's RTCM3 stream (1005 every 10 s + GPS MSM7 1077 each second, exact CRCs)
    /// to a new file, e.g. for `str2str -in file://FILE -out ntripc://...`.
    Rtcm3Sample {
        out: PathBuf,
        #[arg(long, default_value_t = 60)]
        seconds: u32,
        #[arg(long, default_value_t = 42)]
        station_id: u16,
    },
    /// Configure a NEO-M8P over its serial or USB port (every step waits for ACK-ACK).
    Configure {
        #[command(subcommand)]
        target: ConfigureTarget,
    },
}

#[derive(Debug, clap::Args)]
pub struct CasterArgs {
    /// Caster host name or address.
    #[arg(long)]
    pub caster: String,
    #[arg(long, default_value_t = 2101)]
    pub port: u16,
    #[arg(long)]
    pub user: Option<String>,
    /// File whose first line is the password.
    #[arg(long)]
    pub password_file: Option<PathBuf>,
    /// NTRIP version of the request (1: ICY, 2: HTTP/1.1 chunked).
    #[arg(long, default_value_t = 2)]
    pub ntrip_version: u8,
    /// Give up on a silent caster after this many seconds.
    #[arg(long, default_value_t = 10.0)]
    pub timeout_s: f64,
}

impl CasterArgs {
    fn settings(
        &self,
        mountpoint: &str,
        gga_interval_s: f64,
    ) -> Result<crate::ntrip::NtripSettings, String> {
        let s = crate::ntrip::NtripSettings {
            caster: self.caster.clone(),
            port: self.port,
            mountpoint: mountpoint.to_owned(),
            user: self.user.clone(),
            password_file: self.password_file.clone(),
            gga_interval_s,
            version: self.ntrip_version,
            timeout_s: self.timeout_s,
            corrections_device: None,
            corrections_baud: None,
        };
        s.validate()?;
        Ok(s)
    }
}

#[derive(Debug, clap::Subcommand)]
pub enum NtripAction {
    /// Print the caster's source table (one line per mountpoint).
    Sourcetable {
        #[command(flatten)]
        caster: CasterArgs,
        #[arg(long)]
        json: bool,
    },
    /// Receive a mountpoint for --seconds (reconnecting as the producer does), write the
    /// CRC-checked RTCM3 frames to --out (a new file) and print the counters as JSON.
    Stream {
        #[command(flatten)]
        caster: CasterArgs,
        #[arg(long)]
        mountpoint: String,
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        #[arg(long)]
        out: Option<PathBuf>,
        /// Send this position as GGA (lat_deg,lon_deg,height_m), as a VRS caster needs.
        #[arg(long, value_delimiter = ',', num_args = 3)]
        gga: Option<Vec<f64>>,
        #[arg(long, default_value_t = 10.0)]
        gga_interval_s: f64,
    },
}

#[derive(Debug, clap::Args)]
pub struct PortArgs {
    /// Serial device, e.g. /dev/ttyACM0.
    #[arg(long)]
    pub device: String,
    /// The receiver port the host is connected to: it is configured (CFG-PRT) and gets the
    /// output messages (as does USB).
    #[arg(long, value_enum, default_value_t = Port::Uart1)]
    pub port: Port,
    /// Baud rate the receiver's UART runs at now [default: 9600] (not with --port usb).
    #[arg(long)]
    pub baud: Option<u32>,
    /// Baud rate to set on the UART (default: keep --baud; not with --port usb).
    #[arg(long)]
    pub set_baud: Option<u32>,
    /// Wait this long for each acknowledgement.
    #[arg(long, default_value_t = 1500)]
    pub timeout_ms: u64,
    /// Do not save the configuration to flash (CFG-CFG).
    #[arg(long)]
    pub no_save: bool,
}

impl PortArgs {
    /// (rate now, rate to set); USB has none, so --baud / --set-baud with it are refused.
    fn bauds(&self) -> Result<(u32, u32), String> {
        if !self.port.has_baud() && (self.baud.is_some() || self.set_baud.is_some()) {
            return Err(
                "--port usb has no baud rate: drop --baud/--set-baud (they apply to uart1/uart2)"
                    .into(),
            );
        }
        let baud = self.baud.unwrap_or(9600);
        Ok((baud, self.set_baud.unwrap_or(baud)))
    }
}

#[derive(Debug, clap::Subcommand)]
pub enum ConfigureTarget {
    /// Rover: UBX + RTCM3 in, NAV-PVT/HPPOSLLH/RELPOSNED/SAT/EOE out at --rate-hz, RTK fixed.
    Rover {
        #[command(flatten)]
        port: PortArgs,
        /// Navigation rate (5 Hz: the M8P's RTK maximum with two constellations).
        #[arg(long, default_value_t = 5.0)]
        rate_hz: f64,
    },
    /// Base: survey-in (or --fixed LAT,LON,HEIGHT), RTCM3 1005/1077/1087/1230 out at 1 Hz.
    Base {
        #[command(flatten)]
        port: PortArgs,
        /// Survey-in minimum duration (s).
        #[arg(long, default_value_t = 300)]
        survey_min_s: u32,
        /// Survey-in 3-D accuracy limit (m); the study used 1 m.
        #[arg(long, default_value_t = 1.0)]
        survey_acc_m: f64,
        /// A known antenna position instead of a survey-in: lat_deg,lon_deg,height_m (WGS84).
        #[arg(long, value_delimiter = ',', num_args = 3)]
        fixed: Option<Vec<f64>>,
        /// 3-D accuracy of --fixed (m).
        #[arg(long, default_value_t = 0.02)]
        fixed_acc_m: f64,
        /// After configuring, show the survey-in progress (NAV-SVIN) until it is valid.
        #[arg(long)]
        wait_survey: bool,
        /// Give up --wait-survey after this many seconds.
        #[arg(long, default_value_t = 1800)]
        timeout: u64,
    },
}

pub fn run(cmd: Command) -> Result<(), String> {
    match cmd {
        Command::Decode { file, json } => decode(&file, json),
        Command::Configure { target } => configure(target),
        Command::Ntrip { action } => ntrip(action),
        Command::Rtcm3Sample {
            out,
            seconds,
            station_id,
        } => rtcm3_sample(&out, seconds, station_id),
        Command::Pace {
            file,
            strip_eoe,
            baud,
            output_delay_ms,
            receiver_latency_ms,
            out,
            json,
        } => pace(
            &file,
            &crate::paced::PaceOptions {
                baud,
                output_delay_ms,
                strip_eoe,
                ..Default::default()
            },
            receiver_latency_ms,
            out.as_deref(),
            json,
        ),
    }
}

fn rtcm3_sample(out: &std::path::Path, seconds: u32, station_id: u16) -> Result<(), String> {
    let base = crate::geodesy::geodetic_to_ecef(Geodetic::new(48.8566, 2.3522, 80.0));
    let mut data = Vec::new();
    for s in 0..seconds {
        data.extend(crate::rtcm3::base_epoch(
            station_id,
            base,
            345_600_000 + s * 1000,
            10,
        ));
    }
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(out)
        .map_err(|e| format!("{}: {e} (never overwritten)", out.display()))?;
    f.write_all(&data)
        .map_err(|e| format!("{}: {e}", out.display()))?;
    println!(
        "{}: {} bytes, {seconds} s of RTCM3 1005/1077",
        out.display(),
        data.len()
    );
    Ok(())
}

/// Writes checked frames to a file.
struct FileSink(Option<std::io::BufWriter<std::fs::File>>, u64);

impl crate::ntrip::CorrectionSink for FileSink {
    fn send_frame(&mut self, frame: &[u8]) -> bool {
        self.1 += frame.len() as u64;
        match &mut self.0 {
            Some(w) => w.write_all(frame).is_ok(),
            None => true,
        }
    }
}

fn ntrip(action: NtripAction) -> Result<(), String> {
    match action {
        NtripAction::Sourcetable { caster, json } => {
            // A mountpoint is not needed for the table; any valid name passes validation.
            let s = caster.settings("sourcetable", 0.0)?;
            let table = crate::ntrip::fetch_sourcetable(&s).map_err(|e| e.to_string())?;
            if json {
                let rows: Vec<_> = table
                    .iter()
                    .map(|e| {
                        json!({"mountpoint": e.mountpoint, "identifier": e.identifier,
                               "format": e.format, "format_details": e.format_details,
                               "nmea_required": e.nmea_required})
                    })
                    .collect();
                println!(
                    "{}",
                    json!({ "caster": format!("{}:{}", s.caster, s.port), "streams": rows })
                );
            } else {
                for e in &table {
                    println!(
                        "{}\t{}\t{}\t{}{}",
                        e.mountpoint,
                        e.identifier,
                        e.format,
                        e.format_details,
                        if e.nmea_required { "\t(needs GGA)" } else { "" }
                    );
                }
                eprintln!("{}:{}: {} mountpoints", s.caster, s.port, table.len());
            }
            Ok(())
        }
        NtripAction::Stream {
            caster,
            mountpoint,
            seconds,
            out,
            gga,
            gga_interval_s,
        } => {
            if !(seconds.is_finite() && seconds > 0.0) {
                return Err("--seconds: must be > 0".into());
            }
            let s = caster.settings(
                &mountpoint,
                if gga.is_some() { gga_interval_s } else { 0.0 },
            )?;
            s.credentials().map_err(|e| e.to_string())?;
            let file = match &out {
                Some(p) => Some(std::io::BufWriter::new(
                    std::fs::OpenOptions::new()
                        .write(true)
                        .create_new(true)
                        .open(p)
                        .map_err(|e| format!("{}: {e} (never overwritten)", p.display()))?,
                )),
                None => None,
            };
            let shared = std::sync::Arc::new(crate::ntrip::NtripShared::default());
            if let Some([lat, lon, h]) = gga.as_deref() {
                let g = Geodetic::new(*lat, *lon, *h);
                if !g.is_valid() {
                    return Err("--gga: lat_deg,lon_deg,height_m out of range".into());
                }
                *shared.fix.lock().map_err(|_| "ntrip: poisoned lock")? =
                    Some(crate::ntrip::GgaFix {
                        itow_ms: 0,
                        lat_deg: *lat,
                        lon_deg: *lon,
                        hmsl_m: *h,
                        height_m: *h,
                        quality: 1,
                        num_sv: 10,
                        hdop: 1.0,
                    });
            }
            let sh = shared.clone();
            let th = std::thread::spawn(move || {
                let mut sink = FileSink(file, 0);
                crate::ntrip::run_client(&s, &sh, &mut sink);
                sink
            });
            let end = std::time::Instant::now() + Duration::from_secs_f64(seconds);
            while std::time::Instant::now() < end {
                std::thread::sleep(Duration::from_millis(20));
            }
            shared
                .stop
                .store(true, std::sync::atomic::Ordering::Relaxed);
            let sink = th.join().map_err(|_| "ntrip thread failed")?;
            if let Some(mut w) = sink.0 {
                w.flush().map_err(|e| format!("--out: {e}"))?;
            }
            let st = shared.snapshot();
            println!(
                "{}",
                json!({
                    "connects": st.connects,
                    "connect_failures": st.connect_failures,
                    "disconnects": st.disconnects,
                    "auth_failures": st.auth_failures,
                    "bytes_in": st.bytes_in,
                    "frames_ok": st.frames_ok,
                    "frames_bad_crc": st.frames_bad_crc,
                    "junk_bytes": st.junk_bytes,
                    "gga_sent": st.gga_sent,
                    "bytes_written": sink.1,
                    "last_msg_type": st.last_msg_type,
                    "last_error": st.last_error,
                })
            );
            Ok(())
        }
    }
}

/// `agriloc gnss pace FILE ...`.
fn pace(
    file: &std::path::Path,
    o: &crate::paced::PaceOptions,
    receiver_latency_ms: f64,
    out: Option<&std::path::Path>,
    as_json: bool,
) -> Result<(), String> {
    use crate::paced::{measure, p50_max_ms};
    let name = file.display().to_string();
    if !(receiver_latency_ms.is_finite() && (0.0..=2000.0).contains(&receiver_latency_ms)) {
        return Err("--receiver-latency-ms: must be within 0..2000".into());
    }
    if o.baud == 0 {
        return Err("--baud: must be > 0".into());
    }
    let data = std::fs::read(file).map_err(|e| format!("{name}: {e}"))?;
    let paced = crate::paced::pace(skip_comment_header(&data), o);
    let config = EpochConfig {
        receiver_latency_ns: (receiver_latency_ms * 1e6) as u64,
        idle_gap_ns: crate::epoch::idle_gap_ns(o.baud, crate::epoch::IDLE_GAP_CHARS),
        ..EpochConfig::default()
    };
    let mut rows = Vec::new();
    for (label, cfg) in [("before", config.without_early_close()), ("after", config)] {
        let closed = measure(&paced, cfg);
        let (p50, max) = p50_max_ms(
            closed
                .iter()
                .map(|c| c.after_first_byte_ns + cfg.receiver_latency_ns),
        );
        let (last_p50, last_max) = p50_max_ms(closed.iter().map(|c| c.after_last_byte_ns));
        let mut by: std::collections::BTreeMap<&str, u64> = Default::default();
        for c in &closed {
            *by.entry(close_name(c.closed_by)).or_default() += 1;
        }
        rows.push(json!({
            "early_close": label,
            "epochs": closed.len(),
            "meas_to_publish_p50_ms": p50,
            "meas_to_publish_max_ms": max,
            "close_after_last_byte_p50_ms": last_p50,
            "close_after_last_byte_max_ms": last_max,
            "closed_by": by,
        }));
    }
    if let Some(path) = out {
        if path.exists() {
            return Err(format!("{}: exists; not overwritten", path.display()));
        }
        let mut cap = capture::CaptureFile::create(
            path,
            &[
                ("backend", "paced".to_owned()),
                ("baud", o.baud.to_string()),
                ("source", name.clone()),
                ("strip_eoe", o.strip_eoe.to_string()),
            ],
        )?;
        for r in &paced.records {
            cap.record(r.t_ns, &r.bytes)?;
        }
    }
    if as_json {
        println!(
            "{}",
            json!({ "file": name, "baud": o.baud, "strip_eoe": o.strip_eoe, "runs": rows })
        );
    } else {
        for r in &rows {
            println!(
                "{name}{}: {} closing: {} epochs, meas -> publish p50 {:.1} ms max {:.1} ms, close after last byte p50 {:.2} ms max {:.2} ms, closed by {}",
                if o.strip_eoe { " (EOE stripped)" } else { "" },
                r["early_close"].as_str().unwrap_or(""),
                r["epochs"],
                r["meas_to_publish_p50_ms"].as_f64().unwrap_or(f64::NAN),
                r["meas_to_publish_max_ms"].as_f64().unwrap_or(f64::NAN),
                r["close_after_last_byte_p50_ms"]
                    .as_f64()
                    .unwrap_or(f64::NAN),
                r["close_after_last_byte_max_ms"]
                    .as_f64()
                    .unwrap_or(f64::NAN),
                r["closed_by"]
            );
        }
    }
    Ok(())
}

fn close_name(why: CloseReason) -> &'static str {
    match why {
        CloseReason::Eoe => "eoe",
        CloseReason::NewItow => "new_itow",
        CloseReason::MessageSet => "message_set",
        CloseReason::Idle => "idle",
        CloseReason::Timeout => "timeout",
        CloseReason::Flush => "end_of_input",
    }
}

fn epoch_json(e: &Epoch) -> serde_json::Value {
    let f = &e.fix;
    let utc = e.pvt.utc_unix_ms().map(|ms| {
        let (y, mo, d) = agriloc_defs::civil::civil_from_days(ms.div_euclid(86_400_000));
        let t = ms.rem_euclid(86_400_000);
        format!(
            "{y:04}-{mo:02}-{d:02}T{:02}:{:02}:{:02}.{:03}Z",
            t / 3_600_000,
            t / 60_000 % 60,
            t / 1000 % 60,
            t % 1000
        )
    });
    json!({
        "itow_ms": f.itow_ms,
        "utc": utc,
        "lat_deg": f.lat_deg,
        "lon_deg": f.lon_deg,
        "height_m": f.height_m,
        "hmsl_m": f.hmsl_m,
        "fix_type": f.fix_type,
        "gnss_fix_ok": f.has(GnssFix::FLAG_GNSS_FIX_OK),
        "diff_soln": f.has(GnssFix::FLAG_DIFF_SOLN),
        "carr_soln": f.carr_soln,
        "num_sv": f.num_sv,
        "h_acc_m": f.h_acc_m,
        "v_acc_m": f.v_acc_m,
        "vel_ned_mps": f.vel_ned_mps,
        "s_acc_mps": f.s_acc_mps,
        "g_speed_mps": e.pvt.g_speed_mmps as f64 * 1e-3,
        "p_dop": f.p_dop,
        "high_precision": f.has(GnssFix::FLAG_HIGH_PRECISION),
        "relpos_ned_m": f.has(GnssFix::FLAG_HAS_RELPOS).then_some(f.relpos_ned_m),
        "relpos_acc_ned_m": f.has(GnssFix::FLAG_HAS_RELPOS).then_some(f.relpos_acc_ned_m),
        "relpos_valid": f.has(GnssFix::FLAG_RELPOS_VALID),
        "relpos_carr_soln": f.relpos_carr_soln,
        "enu_first_fix_m": f.has(GnssFix::FLAG_ENU_VALID).then_some(f.enu_m),
        "closed_by": close_name(e.closed_by),
    })
}

/// `agriloc gnss decode FILE [--json]`.
pub fn decode(file: &std::path::Path, as_json: bool) -> Result<(), String> {
    let name = file.display().to_string();
    let data = std::fs::read(file).map_err(|e| format!("{name}: {e}"))?;
    // A capture is replayed with its read times; a plain stream is fed at once.
    let pieces: Vec<(u64, Vec<u8>)> = if data.starts_with(CAPTURE_MAGIC.as_bytes()) {
        let recs = capture::load_replay(file)?.records;
        recs.into_iter().map(|r| (r.t_ns, r.bytes)).collect()
    } else {
        vec![(0, skip_comment_header(&data).to_vec())]
    };
    let mut dec = GnssDecoder::new(
        EpochConfig::default(),
        EnuResolver::new(OriginMode::FirstFix),
    );
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let stderr = std::io::stderr();
    let mut errors = 0u64;
    let mut epochs = 0u64;
    let mut write_err = None;
    {
        let mut on_epoch = |e: &Epoch| {
            epochs += 1;
            let line = if as_json {
                epoch_json(e).to_string()
            } else {
                let f = &e.fix;
                format!(
                    "iTOW {} fix {} carr {} sv {:2} lat {:.9} lon {:.9} h {:.4} m hAcc {:.4} m{}",
                    f.itow_ms,
                    f.fix_type,
                    f.carr_soln,
                    f.num_sv,
                    f.lat_deg,
                    f.lon_deg,
                    f.height_m,
                    f.h_acc_m,
                    if f.has(GnssFix::FLAG_RELPOS_VALID) {
                        format!(
                            " relpos N {:.4} E {:.4} D {:.4} m",
                            f.relpos_ned_m[0], f.relpos_ned_m[1], f.relpos_ned_m[2]
                        )
                    } else {
                        String::new()
                    }
                )
            };
            if let Err(e) = writeln!(out, "{line}") {
                write_err.get_or_insert(e);
            }
        };
        for (t, bytes) in &pieces {
            dec.feed(*t, bytes, &mut on_epoch, &mut |d| {
                errors += 1;
                let _ = writeln!(stderr.lock(), "{name}: {d}");
            });
        }
        dec.flush(&mut on_epoch);
    }
    out.flush().map_err(|e| format!("stdout: {e}"))?;
    if let Some(e) = write_err {
        return Err(format!("stdout: {e}"));
    }
    let fs = dec.framer_stats();
    let _ = writeln!(
        stderr.lock(),
        "{name}: {epochs} epochs; {errors} errors ({} bad UBX checksums, {} bad UBX lengths, {} bad RTCM3 CRCs, {} bad NMEA checksums, {} undecodable UBX); frames: {} UBX, {} RTCM3, {} NMEA; {} junk bytes; {} bytes of an incomplete frame at the end",
        fs.ubx_bad_checksum,
        fs.ubx_bad_length,
        fs.rtcm3_bad_crc,
        fs.nmea_bad_checksum,
        dec.stats().decode_errors,
        fs.ubx_frames,
        fs.rtcm3_frames,
        fs.nmea_frames,
        fs.junk_bytes,
        dec.pending_bytes()
    );
    Ok(())
}

fn configure(target: ConfigureTarget) -> Result<(), String> {
    let mut survey_timeout = None;
    let (port, steps) = match target {
        ConfigureTarget::Rover { port, rate_hz } => {
            let (current_baud, baud) = port.bauds()?;
            let steps = configure::rover_steps(&RoverOptions {
                port: port.port,
                current_baud,
                baud,
                rate_hz,
                save: !port.no_save,
            })?;
            (port, steps)
        }
        ConfigureTarget::Base {
            port,
            survey_min_s,
            survey_acc_m,
            fixed,
            fixed_acc_m,
            wait_survey,
            timeout,
        } => {
            if wait_survey {
                if fixed.is_some() {
                    return Err("--wait-survey needs a survey-in base, not --fixed".into());
                }
                survey_timeout = Some(Duration::from_secs(timeout));
            }
            let mode = match fixed.as_deref() {
                Some([lat, lon, h]) => BaseMode::Fixed {
                    position: Geodetic::new(*lat, *lon, *h),
                    accuracy_m: fixed_acc_m,
                },
                Some(_) => return Err("--fixed takes lat_deg,lon_deg,height_m".into()),
                None => BaseMode::SurveyIn {
                    min_duration_s: survey_min_s,
                    accuracy_limit_m: survey_acc_m,
                },
            };
            let (current_baud, baud) = port.bauds()?;
            let steps = configure::base_steps(&BaseOptions {
                port: port.port,
                current_baud,
                baud,
                mode,
                save: !port.no_save,
            })?;
            (port, steps)
        }
    };
    // A USB (CDC ACM) device ignores the host's line rate.
    let (open_baud, _) = port.bauds()?;
    let mut link = SerialLink::open(&port.device, open_baud, Duration::from_millis(50))?;
    let n = steps.len();
    configure::run_steps(
        &mut link,
        &steps,
        Duration::from_millis(port.timeout_ms),
        &mut |i, step, answer| match answer {
            Answer::Ack => println!("[{}/{n}] {}: ACK", i + 1, step.name),
            Answer::Version(v) | Answer::Verified(v) => {
                println!("[{}/{n}] {}: {v}", i + 1, step.name)
            }
        },
    )?;
    println!("{}: configured ({n} steps acknowledged)", port.device);
    if let Some(timeout) = survey_timeout {
        let sv = configure::wait_survey(&mut link, timeout, &mut |sv| {
            println!("{}", sv.progress_line());
        })?;
        println!(
            "{}: survey-in done: valid after {} s, mean accuracy {:.3} m",
            port.device,
            sv.dur_s,
            sv.mean_acc_m()
        );
    }
    Ok(())
}
