//! The bytes → `GnssFix` chain every backend (hw, sim, replay) and `agriloc gnss decode` share:
//! [`Framer`] → [`nav::decode`] → [`EpochAssembler`], plus the receiver diagnostics that go to
//! the health service (frame and error counters, NAV-SAT C/N0 summary, NAV-SVIN progress).

use core::fmt::Write as _;

use shm_types::Health;

use crate::epoch::{Epoch, EpochAssembler, EpochConfig, EpochStats};
use crate::framer::{Corruption, Frame, Framer, FramerEvent, FramerStats};
use crate::geodesy::EnuResolver;
use crate::nav::{self, DecodeError, NavSatSummary, NavSvin, UbxMessage};

/// The study's RTK condition: at least this many satellites used above 40 dB-Hz.
pub const RTK_MIN_SATS_GE40: u8 = 5;

/// The binary stream of a gpsd test log: every leading line that starts with `#` is skipped
/// (name, chipset, submitter, ...). Data without such a block is returned unchanged.
pub fn skip_comment_header(data: &[u8]) -> &[u8] {
    let mut rest = data;
    while rest.first() == Some(&b'#') {
        match rest.iter().position(|&c| c == b'\n') {
            Some(n) => rest = &rest[n + 1..],
            None => return &[],
        }
    }
    rest
}

/// Something wrong in the stream, with its stream offset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Diagnostic {
    Corrupt { offset: u64, what: Corruption },
    Decode { offset: u64, what: DecodeError },
}

impl core::fmt::Display for Diagnostic {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            Self::Corrupt { offset, what } => {
                write!(f, "offset {offset}: ")?;
                match what {
                    Corruption::UbxChecksum { class, id, len } => write!(
                        f,
                        "UBX {} ({len}-byte payload): bad checksum, frame skipped",
                        nav::MsgName(class, id)
                    ),
                    Corruption::UbxLength { class, id, len } => write!(
                        f,
                        "UBX {}: length {len} exceeds {} (false sync), skipped",
                        nav::MsgName(class, id),
                        crate::framer::MAX_UBX_PAYLOAD
                    ),
                    Corruption::Rtcm3Crc { len } => {
                        write!(f, "RTCM3 frame ({len}-byte payload): bad CRC-24Q, skipped")
                    }
                    Corruption::NmeaChecksum => write!(f, "NMEA sentence: bad checksum, skipped"),
                }
            }
            Self::Decode { offset, what } => write!(f, "offset {offset}: {what}"),
        }
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Checksum-valid UBX frames whose payload did not decode (length, version, content).
    pub decode_errors: u64,
    /// Of those: unsupported message versions (e.g. NAV-RELPOSNED v2).
    pub unsupported_version: u64,
    /// Of those: impossible values (latitude, longitude, fix type, iTOW, hAcc 0 with a fix).
    pub out_of_range: u64,
    pub rxm_rtcm: u64,
    pub rxm_rtcm_crc_failed: u64,
    pub ack: u64,
    pub nak: u64,
    pub ubx_other: u64,
}

/// The shared decoding chain.
pub struct GnssDecoder {
    framer: Framer,
    epochs: EpochAssembler,
    stats: DecoderStats,
    sat: Option<NavSatSummary>,
    svin: Option<NavSvin>,
    last: Option<(u8, u8, u8, f64)>,
}

impl GnssDecoder {
    pub fn new(config: EpochConfig, enu: EnuResolver) -> Self {
        Self {
            framer: Framer::new(),
            epochs: EpochAssembler::new(config, enu),
            stats: DecoderStats::default(),
            sat: None,
            svin: None,
            last: None,
        }
    }

    pub fn framer_stats(&self) -> &FramerStats {
        self.framer.stats()
    }
    pub fn epoch_stats(&self) -> &EpochStats {
        self.epochs.stats()
    }
    pub fn stats(&self) -> &DecoderStats {
        &self.stats
    }
    pub fn sat(&self) -> Option<&NavSatSummary> {
        self.sat.as_ref()
    }
    pub fn svin(&self) -> Option<&NavSvin> {
        self.svin.as_ref()
    }
    /// Bytes held for an incomplete frame.
    pub fn pending_bytes(&self) -> usize {
        self.framer.pending()
    }
    /// When the open epoch times out.
    pub fn deadline_ns(&self) -> Option<u64> {
        self.epochs.deadline_ns()
    }

    /// Takes one chunk of bytes received at `t_ns`.
    pub fn feed(
        &mut self,
        t_ns: u64,
        bytes: &[u8],
        on_epoch: &mut dyn FnMut(&Epoch),
        on_diag: &mut dyn FnMut(Diagnostic),
    ) {
        let Self {
            framer,
            epochs,
            stats,
            sat,
            svin,
            last,
        } = self;
        epochs.bytes_arrived(t_ns, &mut |e: &Epoch| {
            *last = Some((e.fix.fix_type, e.fix.carr_soln, e.fix.num_sv, e.fix.h_acc_m));
            on_epoch(e);
        });
        framer.push(t_ns, bytes, &mut |ev, info| match ev {
            FramerEvent::Corrupt(what) => on_diag(Diagnostic::Corrupt {
                offset: info.offset,
                what,
            }),
            FramerEvent::Frame(Frame::Ubx(u)) => match nav::decode(u.class, u.id, u.payload) {
                Ok(msg) => {
                    match msg {
                        UbxMessage::NavSat(s) => *sat = Some(s),
                        UbxMessage::NavSvin(s) => *svin = Some(s),
                        UbxMessage::RxmRtcm(r) => {
                            stats.rxm_rtcm += 1;
                            stats.rxm_rtcm_crc_failed += r.crc_failed as u64;
                        }
                        UbxMessage::AckAck { .. } => stats.ack += 1,
                        UbxMessage::AckNak { .. } => stats.nak += 1,
                        UbxMessage::Other { .. } | UbxMessage::MonVer(_) => stats.ubx_other += 1,
                        _ => {}
                    }
                    epochs.push(&msg, info.t_first_byte_ns, &mut |e: &Epoch| {
                        *last =
                            Some((e.fix.fix_type, e.fix.carr_soln, e.fix.num_sv, e.fix.h_acc_m));
                        on_epoch(e);
                    });
                }
                Err(what) => {
                    stats.decode_errors += 1;
                    match what {
                        DecodeError::UnsupportedVersion { .. } => stats.unsupported_version += 1,
                        DecodeError::OutOfRange { .. } => stats.out_of_range += 1,
                        _ => {}
                    }
                    on_diag(Diagnostic::Decode {
                        offset: info.offset,
                        what,
                    });
                }
            },
            // RTCM3 and NMEA are framed and counted (by the framer); the rover's fix does not
            // depend on them.
            FramerEvent::Frame(_) => {}
        });
    }

    /// Closes a timed-out epoch.
    pub fn poll(&mut self, now_ns: u64, on_epoch: &mut dyn FnMut(&Epoch)) {
        let last = &mut self.last;
        self.epochs.poll(now_ns, &mut |e: &Epoch| {
            *last = Some((e.fix.fix_type, e.fix.carr_soln, e.fix.num_sv, e.fix.h_acc_m));
            on_epoch(e);
        });
    }

    /// Closes the open epoch at the end of the input (the status line then shows it too).
    pub fn flush(&mut self, on_epoch: &mut dyn FnMut(&Epoch)) {
        let last = &mut self.last;
        self.epochs.flush(&mut |e: &Epoch| {
            *last = Some((e.fix.fix_type, e.fix.carr_soln, e.fix.num_sv, e.fix.h_acc_m));
            on_epoch(e);
        });
    }

    /// After a device reopen: a partial frame or epoch from before cannot continue.
    pub fn reset_stream(&mut self) {
        self.framer.reset();
        self.epochs.discard();
    }

    /// Writes the counters into a health report.
    pub fn report(&self, h: &mut Health) {
        let fs = self.framer.stats();
        let es = self.epochs.stats();
        let s = &self.stats;
        for (name, v) in [
            ("ubx_frames", fs.ubx_frames),
            ("rtcm3_frames", fs.rtcm3_frames),
            ("nmea_frames", fs.nmea_frames),
            ("ubx_bad_checksum", fs.ubx_bad_checksum),
            ("ubx_bad_length", fs.ubx_bad_length),
            ("rtcm3_bad_crc", fs.rtcm3_bad_crc),
            ("nmea_bad_checksum", fs.nmea_bad_checksum),
            ("junk_bytes", fs.junk_bytes),
            ("bytes_in", fs.bytes_in),
            ("decode_errors", s.decode_errors),
            ("unsupported_version", s.unsupported_version),
            ("out_of_range", s.out_of_range),
            ("rxm_rtcm", s.rxm_rtcm),
            ("rxm_rtcm_crc_failed", s.rxm_rtcm_crc_failed),
            ("epochs", es.epochs),
            ("epochs_closed_eoe", es.closed_by_eoe),
            ("epochs_closed_new_itow", es.closed_by_new_itow),
            ("epochs_closed_timeout", es.closed_by_timeout),
            ("epochs_closed_set", es.closed_by_message_set),
            ("epochs_closed_idle", es.closed_by_idle),
            ("nav_after_close", es.after_close),
            ("epochs_without_pvt", es.without_pvt),
            ("hppos_invalid", es.hppos_invalid),
            ("carr_soln_reserved", es.carr_soln_reserved),
        ] {
            h.set_counter(name, v as i64);
        }
        if let Some((fix, carr, nsv, hacc)) = self.last {
            h.set_counter("fix_type", fix as i64);
            h.set_counter("carr_soln", carr as i64);
            h.set_counter("num_sv", nsv as i64);
            h.set_counter("h_acc_mm", (hacc * 1e3).round() as i64);
        }
        if let Some(sat) = &self.sat {
            h.set_counter("sats_tracked", sat.num_svs as i64);
            h.set_counter("sats_used", sat.used as i64);
            h.set_counter("sats_ge40dbhz", sat.cno_ge40 as i64);
            h.set_counter("sats_used_ge40dbhz", sat.used_cno_ge40 as i64);
            // The study's RTK condition (on the rover's side: the base must see them too).
            h.set_counter(
                "rtk_ready",
                i64::from(sat.used_cno_ge40 >= RTK_MIN_SATS_GE40),
            );
        }
        if let Some(sv) = &self.svin {
            h.set_counter("svin_dur_s", sv.dur_s as i64);
            h.set_counter("svin_acc_mm", (sv.mean_acc_01mm as i64 + 5) / 10);
            h.set_counter("svin_obs", sv.obs as i64);
            h.set_counter("svin_valid", sv.valid as i64);
            h.set_counter("svin_active", sv.active as i64);
        }
    }

    /// A one-line status: survey-in progress while a survey runs (`active`), else the fix
    /// state. A base in fixed mode, or a rover, sends valid = 0 and active = 0: no survey then.
    pub fn status_line(&self) -> String {
        let mut s = String::new();
        if let Some(sv) = self.svin.filter(|sv| sv.active) {
            s.push_str(&sv.progress_line());
            return s;
        }
        match self.last {
            None => s.push_str("waiting for the first epoch"),
            Some((fix, carr, nsv, hacc)) => {
                let state = match (fix, carr) {
                    (0, _) | (5, _) => "no fix",
                    (_, 2) => "RTK fixed",
                    (_, 1) => "RTK float",
                    (2, _) => "2-D fix",
                    _ => "3-D fix",
                };
                let _ = write!(s, "{state}, {nsv} SV, hAcc {hacc:.3} m");
            }
        }
        if let Some(sat) = &self.sat {
            let _ = write!(s, ", {} of {} SV >= 40 dB-Hz", sat.cno_ge40, sat.num_svs);
        }
        if let Some(sv) = self.svin.filter(|sv| sv.valid) {
            let _ = write!(
                s,
                ", survey-in done (valid, {:.3} m after {} s)",
                sv.mean_acc_m(),
                sv.dur_s
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::framer::write_ubx;
    use crate::geodesy::OriginMode;
    use crate::nav::{CLASS_NAV, ID_NAV_PVT, NavPvt};
    use shm_types::{GnssFix, Message};

    fn pvt_frame(itow_ms: u32, flags: u8) -> Vec<u8> {
        let pvt = NavPvt {
            itow_ms,
            fix_type: 3,
            flags,
            lat_e7: 484_000_000,
            lon_e7: 117_000_000,
            h_acc_mm: 1500,
            ..Default::default()
        };
        let mut f = [0u8; 100];
        let n = write_ubx(&mut f, CLASS_NAV, ID_NAV_PVT, &pvt.to_payload()).unwrap();
        f[..n].to_vec()
    }

    fn svin_frame(dur_s: u32, acc_01mm: u32, valid: bool, active: bool) -> Vec<u8> {
        use crate::nav::{ID_NAV_SVIN, NavSvin};
        let sv = NavSvin {
            version: 0,
            itow_ms: 1000,
            dur_s,
            mean_ecef_cm: [0; 3],
            mean_ecef_hp_01mm: [0; 3],
            mean_acc_01mm: acc_01mm,
            obs: dur_s,
            valid,
            active,
        };
        let mut f = [0u8; 48];
        let n = write_ubx(&mut f, CLASS_NAV, ID_NAV_SVIN, &sv.to_payload()).unwrap();
        f[..n].to_vec()
    }

    fn status_after(frames: &[Vec<u8>]) -> String {
        let mut d = GnssDecoder::new(
            EpochConfig::default(),
            EnuResolver::new(OriginMode::FirstFix),
        );
        for f in frames {
            d.feed(0, f, &mut |_| {}, &mut |_| {});
        }
        d.flush(&mut |_| {});
        d.status_line()
    }

    /// Survey progress only while the survey runs; "done" once valid; nothing about a survey
    /// from a base in fixed mode (valid = 0, active = 0).
    #[test]
    fn status_line_shows_the_survey_only_while_it_runs() {
        assert_eq!(
            status_after(&[pvt_frame(1000, 0x01), svin_frame(125, 13_250, false, true)]),
            "survey-in 125 s, mean accuracy 1.325 m, 125 obs, valid 0, active 1"
        );
        assert_eq!(
            status_after(&[pvt_frame(1000, 0x01), svin_frame(312, 9_870, true, false)]),
            "3-D fix, 0 SV, hAcc 1.500 m, survey-in done (valid, 0.987 m after 312 s)"
        );
        assert_eq!(
            status_after(&[pvt_frame(1000, 0x01), svin_frame(0, 0, false, false)]),
            "3-D fix, 0 SV, hAcc 1.500 m",
            "fixed-mode base: no survey"
        );
        assert_eq!(
            status_after(&[svin_frame(0, 0, false, false)]),
            "waiting for the first epoch"
        );
    }

    fn nav_frame(id: u8, payload: &[u8]) -> Vec<u8> {
        let mut f = vec![0u8; payload.len() + 8];
        let n = write_ubx(&mut f, CLASS_NAV, id, payload).unwrap();
        f.truncate(n);
        f
    }

    /// An epoch's measurement time is the first byte of its first NAV message, also when that
    /// message is one we do not decode (NAV-DOP, NAV-POSECEF before NAV-PVT, as an M8 sends
    /// them when so configured); a NAV message of unknown layout neither opens nor splits one.
    #[test]
    fn an_undecoded_nav_message_before_nav_pvt_marks_the_epoch_start() {
        let itow = 345_600_200u32;
        let mut dop = [0u8; 18];
        dop[..4].copy_from_slice(&itow.to_le_bytes());
        let mut posecef = [0u8; 20];
        posecef[..4].copy_from_slice(&itow.to_le_bytes());
        let mut hpposecef = [0u8; 28];
        hpposecef[4..8].copy_from_slice(&itow.to_le_bytes());
        // NAV-PL (01-62): its iTOW is not at offset 0; the garbage there must be ignored.
        let pl = [0xEEu8; 52];
        let eoe = nav_frame(crate::nav::ID_NAV_EOE, &itow.to_le_bytes());
        let run = |frames: &[(u64, Vec<u8>)]| {
            let mut d = GnssDecoder::new(
                EpochConfig::default(),
                EnuResolver::new(OriginMode::FirstFix),
            );
            let mut fixes = Vec::new();
            for (t, f) in frames {
                d.feed(*t, f, &mut |e| fixes.push(e.fix), &mut |_| {});
            }
            d.flush(&mut |e| fixes.push(e.fix));
            fixes
        };
        let fixes = run(&[
            (1_000_000_000, nav_frame(0x04, &dop)),
            (1_001_000_000, nav_frame(0x62, &pl)),
            (1_002_000_000, nav_frame(0x01, &posecef)),
            (1_003_000_000, nav_frame(0x13, &hpposecef)),
            (1_005_000_000, pvt_frame(itow, 0x01)),
            (1_006_000_000, eoe.clone()),
        ]);
        assert_eq!(fixes.len(), 1, "one epoch, not split by NAV-PL");
        assert_eq!(fixes[0].itow_ms, itow);
        assert!(fixes[0].has(GnssFix::FLAG_CLOSED_BY_EOE));
        // 100 ms receiver latency before the NAV-DOP's first byte.
        assert_eq!(fixes[0].header.t_meas_ns, 900_000_000);
        // Without them the epoch starts at NAV-PVT.
        let fixes = run(&[(1_005_000_000, pvt_frame(itow, 0x01)), (1_006_000_000, eoe)]);
        assert_eq!(fixes[0].header.t_meas_ns, 905_000_000);
        assert_eq!(crate::nav::nav_itow_ms(CLASS_NAV, 0x62, &pl), None);
        assert_eq!(
            crate::nav::nav_itow_ms(0x02, 0x32, &dop),
            None,
            "not NAV class"
        );
        assert_eq!(
            crate::nav::nav_itow_ms(CLASS_NAV, 0x04, &dop[..3]),
            None,
            "too short"
        );
    }

    /// Every epoch counter reaches the health report, not only some of them.
    #[test]
    fn every_epoch_counter_is_reported() {
        let mut d = GnssDecoder::new(
            EpochConfig::default().without_early_close(),
            EnuResolver::new(OriginMode::FirstFix),
        );
        let mut fixes = Vec::new();
        // carrSoln = 3 (reserved) with a valid checksum; the next iTOW closes the epoch.
        for (itow, flags) in [(1000, 0xC1), (1200, 0x01), (1400, 0x01)] {
            d.feed(
                0,
                &pvt_frame(itow, flags),
                &mut |e| fixes.push(e.fix),
                &mut |_| {},
            );
        }
        assert_eq!(fixes.len(), 2);
        assert_eq!(fixes[0].carr_soln, GnssFix::CARR_NONE);
        let mut h = Health::zeroed();
        d.report(&mut h);
        assert_eq!(h.counter("carr_soln_reserved"), Some(1));
        assert_eq!(h.counter("epochs_closed_new_itow"), Some(2));
        assert_eq!(h.counter("hppos_invalid"), Some(0));
        assert_eq!(h.counter("epochs"), Some(2));
        for name in ["epochs_closed_set", "epochs_closed_idle", "nav_after_close"] {
            assert_eq!(h.counter(name), Some(0), "{name}");
        }
    }
}
