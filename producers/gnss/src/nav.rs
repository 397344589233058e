//! UBX message decoding: checked frame (class, id, payload) → typed message with integer fields.
//!
//! The `ublox` crate 0.10 (`Proto23::match_packet`) does the field extraction wherever it is
//! correct; every value leaves here as the receiver's integer in its wire unit (the unit is in
//! the field name) plus exact conversions, which avoids the crate's defects:
//!
//! 1. `NavRelPosNedFlags::carr_soln()` panics on the reserved value 3, and its `Debug` calls it:
//!    we read `flags_raw()` bits ourselves and never format the crate's flags.
//! 2. NAV-HPPOSLLH: `height_hp_meters()` / `height_hp_msl()` and `horizontal_accuracy()` /
//!    `vertical_accuracy()` return **mm**, not m, and `PositionLLA::from(&hppos).alt` adds mm to
//!    m (233.223 instead of 233.5227): we combine the `*_raw()` integers (1e-9 deg, 0.1 mm).
//! 3. `PositionLLA` from NAV-PVT carries hMSL in `alt` (not the ellipsoid height that geodesy
//!    needs): we keep `height_mm` (ellipsoid) and `hmsl_mm` apart.
//! 4. proto23 maps NAV-RELPOSNED by length only and has no version 1: we check the version
//!    byte and read v0 (40 bytes) through the crate, v1 (F9, 64 bytes, with the dual-antenna
//!    heading) from its bytes; neither is ever read with the other's layout.
//! 5. NAV-SVIN (0x01 0x3B) is not decoded by the crate under proto23: decoded here from bytes.
//!
//! No allocation, no `std`.

use ublox::UbxProtocol;
use ublox::proto23::{PacketRef, Proto23};

pub const CLASS_NAV: u8 = 0x01;
pub const CLASS_RXM: u8 = 0x02;
pub const CLASS_ACK: u8 = 0x05;
pub const CLASS_CFG: u8 = 0x06;
pub const CLASS_MON: u8 = 0x0A;

pub const ID_NAV_PVT: u8 = 0x07;
pub const ID_NAV_HPPOSLLH: u8 = 0x14;
pub const ID_NAV_SAT: u8 = 0x35;
pub const ID_NAV_SVIN: u8 = 0x3B;
pub const ID_NAV_RELPOSNED: u8 = 0x3C;
pub const ID_NAV_EOE: u8 = 0x61;
pub const ID_RXM_RTCM: u8 = 0x32;
pub const ID_ACK_NAK: u8 = 0x00;
pub const ID_ACK_ACK: u8 = 0x01;
pub const ID_MON_VER: u8 = 0x04;

/// C/N0 threshold of the study's RTK condition (≥ 5 common satellites above it).
pub const CNO_GOOD_DBHZ: u8 = 40;

/// UBX-NAV-PVT (92 bytes), wire units.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NavPvt {
    pub itow_ms: u32,
    pub year: u16,
    pub month: u8,
    pub day: u8,
    pub hour: u8,
    pub min: u8,
    pub sec: u8,
    pub valid: u8,
    pub t_acc_ns: u32,
    pub nano_ns: i32,
    pub fix_type: u8,
    pub flags: u8,
    pub flags2: u8,
    pub num_sv: u8,
    pub lon_e7: i32,
    pub lat_e7: i32,
    pub height_mm: i32,
    pub hmsl_mm: i32,
    pub h_acc_mm: u32,
    pub v_acc_mm: u32,
    pub vel_n_mmps: i32,
    pub vel_e_mmps: i32,
    pub vel_d_mmps: i32,
    pub g_speed_mmps: i32,
    pub head_mot_e5: i32,
    pub s_acc_mmps: u32,
    pub head_acc_e5: u32,
    pub p_dop_e2: u16,
}

impl NavPvt {
    pub const FLAG_GNSS_FIX_OK: u8 = 0x01;
    pub const FLAG_DIFF_SOLN: u8 = 0x02;
    pub const VALID_DATE: u8 = 0x01;
    pub const VALID_TIME: u8 = 0x02;

    pub fn gnss_fix_ok(&self) -> bool {
        self.flags & Self::FLAG_GNSS_FIX_OK != 0
    }
    pub fn diff_soln(&self) -> bool {
        self.flags & Self::FLAG_DIFF_SOLN != 0
    }
    /// flags bits 6–7: 0 none, 1 float, 2 fixed (3 is reserved).
    pub fn carr_soln_raw(&self) -> u8 {
        (self.flags >> 6) & 0x3
    }
    pub fn lat_deg(&self) -> f64 {
        self.lat_e7 as f64 * 1e-7
    }
    pub fn lon_deg(&self) -> f64 {
        self.lon_e7 as f64 * 1e-7
    }
    /// UTC of the epoch in ms since 1970-01-01, rounded to the ms; `None` unless date and time
    /// are flagged valid and in range.
    pub fn utc_unix_ms(&self) -> Option<i64> {
        if self.valid & (Self::VALID_DATE | Self::VALID_TIME)
            != (Self::VALID_DATE | Self::VALID_TIME)
        {
            return None;
        }
        if !(1..=12).contains(&self.month)
            || !(1..=31).contains(&self.day)
            || self.hour > 23
            || self.min > 59
            || self.sec > 60
        {
            return None;
        }
        let days = agriloc_defs::civil::days_from_civil(
            self.year as i64,
            self.month as i64,
            self.day as i64,
        );
        let ms = days * 86_400_000
            + self.hour as i64 * 3_600_000
            + self.min as i64 * 60_000
            + self.sec as i64 * 1000;
        // nano is signed (−1e9..1e9); round half away from zero to the ms, as gpsd prints it.
        let nano = self.nano_ns as i64;
        let nano_ms = if nano >= 0 {
            (nano + 500_000) / 1_000_000
        } else {
            -((-nano + 500_000) / 1_000_000)
        };
        Some(ms + nano_ms)
    }
}

/// UBX-NAV-HPPOSLLH (36 bytes), wire units.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NavHpPosLlh {
    pub version: u8,
    pub flags: u8,
    pub itow_ms: u32,
    pub lon_e7: i32,
    pub lat_e7: i32,
    pub height_mm: i32,
    pub hmsl_mm: i32,
    pub lon_hp_e9: i8,
    pub lat_hp_e9: i8,
    pub height_hp_01mm: i8,
    pub hmsl_hp_01mm: i8,
    pub h_acc_01mm: u32,
    pub v_acc_01mm: u32,
}

impl NavHpPosLlh {
    /// flags bit 0 (protocol ≥ 27; reserved, read 0, on the M8P).
    pub fn invalid_llh(&self) -> bool {
        self.flags & 0x01 != 0
    }
    /// Latitude in 1e-9 deg, exact: lat·100 + latHp.
    pub fn lat_e9(&self) -> i64 {
        self.lat_e7 as i64 * 100 + self.lat_hp_e9 as i64
    }
    pub fn lon_e9(&self) -> i64 {
        self.lon_e7 as i64 * 100 + self.lon_hp_e9 as i64
    }
    /// Ellipsoid height in 0.1 mm, exact: height·10 + heightHp.
    pub fn height_01mm(&self) -> i64 {
        self.height_mm as i64 * 10 + self.height_hp_01mm as i64
    }
    pub fn hmsl_01mm(&self) -> i64 {
        self.hmsl_mm as i64 * 10 + self.hmsl_hp_01mm as i64
    }
    pub fn lat_deg(&self) -> f64 {
        self.lat_e9() as f64 * 1e-9
    }
    pub fn lon_deg(&self) -> f64 {
        self.lon_e9() as f64 * 1e-9
    }
    pub fn height_m(&self) -> f64 {
        self.height_01mm() as f64 * 1e-4
    }
    pub fn hmsl_m(&self) -> f64 {
        self.hmsl_01mm() as f64 * 1e-4
    }
    pub fn h_acc_m(&self) -> f64 {
        self.h_acc_01mm as f64 * 1e-4
    }
    pub fn v_acc_m(&self) -> f64 {
        self.v_acc_01mm as f64 * 1e-4
    }
}

/// UBX-NAV-RELPOSNED, wire units: version 0 (40 bytes, what the NEO-M8P sends) or version 1
/// (64 bytes, F9: adds the vector's length and heading, read when the rover is a moving base's
/// partner — dual-antenna heading — and flagged by `relPosHeadingValid`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NavRelPosNed {
    pub version: u8,
    pub ref_station_id: u16,
    pub itow_ms: u32,
    pub rel_pos_cm: [i32; 3],
    pub rel_pos_hp_01mm: [i8; 3],
    pub acc_01mm: [u32; 3],
    pub flags: u32,
    /// Version 1 only (0 in version 0): relPosLength (cm) + relPosHPLength (0.1 mm).
    pub length_cm: i32,
    pub length_hp_01mm: i8,
    /// Version 1 only: relPosHeading (1e-5 deg), accLength (0.1 mm), accHeading (1e-5 deg).
    pub heading_e5: i32,
    pub acc_length_01mm: u32,
    pub acc_heading_e5: u32,
}

impl NavRelPosNed {
    pub const FLAG_GNSS_FIX_OK: u32 = 1 << 0;
    pub const FLAG_DIFF_SOLN: u32 = 1 << 1;
    pub const FLAG_REL_POS_VALID: u32 = 1 << 2;
    pub const FLAG_IS_MOVING: u32 = 1 << 5;
    pub const FLAG_REF_POS_MISS: u32 = 1 << 6;
    pub const FLAG_REF_OBS_MISS: u32 = 1 << 7;
    /// Version 1: relPosHeading is valid (the rover's base is a moving base on the vehicle).
    pub const FLAG_REL_POS_HEADING_VALID: u32 = 1 << 8;

    /// The dual-antenna heading (deg, clockwise from north, base → rover) and its accuracy,
    /// when the message carries a valid one (version 1, relPosHeadingValid).
    pub fn heading_deg(&self) -> Option<(f64, f64)> {
        (self.version == 1 && self.flags & Self::FLAG_REL_POS_HEADING_VALID != 0).then_some((
            self.heading_e5 as f64 * 1e-5,
            self.acc_heading_e5 as f64 * 1e-5,
        ))
    }
    /// Version 1: the vector's length (m), exact from its cm + 0.1 mm parts.
    pub fn length_m(&self) -> f64 {
        (self.length_cm as i64 * 100 + self.length_hp_01mm as i64) as f64 * 1e-4
    }

    pub fn rel_pos_valid(&self) -> bool {
        self.flags & Self::FLAG_REL_POS_VALID != 0
    }
    /// flags bits 3–4 read directly (the crate's `carr_soln()` panics on 3).
    pub fn carr_soln_raw(&self) -> u8 {
        ((self.flags >> 3) & 0x3) as u8
    }
    /// Relative position N, E, D in 0.1 mm, exact: relPos·100 + relPosHP.
    pub fn rel_pos_01mm(&self) -> [i64; 3] {
        [0, 1, 2].map(|i| self.rel_pos_cm[i] as i64 * 100 + self.rel_pos_hp_01mm[i] as i64)
    }
    pub fn rel_pos_ned_m(&self) -> [f64; 3] {
        self.rel_pos_01mm().map(|v| v as f64 * 1e-4)
    }
    pub fn acc_ned_m(&self) -> [f64; 3] {
        self.acc_01mm.map(|v| v as f64 * 1e-4)
    }
}

/// UBX-NAV-SAT summarised (per-satellite C/N0 and use flags → counts).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NavSatSummary {
    pub itow_ms: u32,
    /// Satellites listed.
    pub num_svs: u8,
    /// Satellites flagged `svUsed`.
    pub used: u8,
    /// Satellites with C/N0 ≥ 40 dB-Hz.
    pub cno_ge40: u8,
    /// Used satellites with C/N0 ≥ 40 dB-Hz.
    pub used_cno_ge40: u8,
    pub max_cno_dbhz: u8,
}

/// UBX-NAV-SVIN (40 bytes): survey-in progress of a base station.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NavSvin {
    pub version: u8,
    pub itow_ms: u32,
    pub dur_s: u32,
    pub mean_ecef_cm: [i32; 3],
    pub mean_ecef_hp_01mm: [i8; 3],
    pub mean_acc_01mm: u32,
    pub obs: u32,
    pub valid: bool,
    pub active: bool,
}

impl NavSvin {
    pub fn mean_acc_m(&self) -> f64 {
        self.mean_acc_01mm as f64 * 1e-4
    }
    /// One progress line: what u-center's survey-in view shows.
    pub fn progress_line(&self) -> String {
        format!(
            "survey-in {} s, mean accuracy {:.3} m, {} obs, valid {}, active {}",
            self.dur_s,
            self.mean_acc_m(),
            self.obs,
            u8::from(self.valid),
            u8::from(self.active)
        )
    }
    /// The 40-byte version-0 payload (the simulator's and the tests' receivers send it).
    pub fn to_payload(&self) -> [u8; 40] {
        let mut p = [0u8; 40];
        p[0] = self.version;
        p[4..8].copy_from_slice(&self.itow_ms.to_le_bytes());
        p[8..12].copy_from_slice(&self.dur_s.to_le_bytes());
        for i in 0..3 {
            p[12 + 4 * i..16 + 4 * i].copy_from_slice(&self.mean_ecef_cm[i].to_le_bytes());
            p[24 + i] = self.mean_ecef_hp_01mm[i] as u8;
        }
        p[28..32].copy_from_slice(&self.mean_acc_01mm.to_le_bytes());
        p[32..36].copy_from_slice(&self.obs.to_le_bytes());
        p[36] = u8::from(self.valid);
        p[37] = u8::from(self.active);
        p
    }
    /// The survey-in mean (m, ECEF); only the simulator's test reads it back.
    #[cfg(test)]
    pub(crate) fn mean_ecef_m(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| {
            (self.mean_ecef_cm[i] as i64 * 100 + self.mean_ecef_hp_01mm[i] as i64) as f64 * 1e-4
        })
    }
}

/// UBX-RXM-RTCM: an RTCM message the receiver took in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RxmRtcm {
    pub version: u8,
    pub crc_failed: bool,
    pub ref_station: u16,
    pub msg_type: u16,
}

/// UBX-MON-VER, borrowed from the frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MonVer<'a> {
    pub software: &'a str,
    pub hardware: &'a str,
    pub extensions: [&'a str; 8],
    pub n_extensions: usize,
}

impl<'a> MonVer<'a> {
    pub fn extensions(&self) -> &[&'a str] {
        &self.extensions[..self.n_extensions.min(8)]
    }
}

/// A decoded UBX message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UbxMessage<'a> {
    NavPvt(NavPvt),
    NavHpPosLlh(NavHpPosLlh),
    NavRelPosNed(NavRelPosNed),
    NavSat(NavSatSummary),
    NavSvin(NavSvin),
    NavEoe {
        itow_ms: u32,
    },
    AckAck {
        class: u8,
        id: u8,
    },
    AckNak {
        class: u8,
        id: u8,
    },
    MonVer(MonVer<'a>),
    RxmRtcm(RxmRtcm),
    /// A valid frame we do not decode (NAV-DOP, NAV-TIMEGPS, ...), with its iTOW when it is
    /// a NAV message whose layout we know (see [`nav_itow_ms`]).
    Other {
        class: u8,
        id: u8,
        itow_ms: Option<u32>,
    },
}

impl UbxMessage<'_> {
    /// The iTOW of a NAV message that belongs to an epoch.
    pub fn itow_ms(&self) -> Option<u32> {
        match self {
            Self::NavPvt(p) => Some(p.itow_ms),
            Self::NavHpPosLlh(h) => Some(h.itow_ms),
            Self::NavRelPosNed(r) => Some(r.itow_ms),
            Self::NavSat(s) => Some(s.itow_ms),
            Self::NavSvin(s) => Some(s.itow_ms),
            Self::NavEoe { itow_ms } => Some(*itow_ms),
            Self::Other { itow_ms, .. } => *itow_ms,
            _ => None,
        }
    }
}

/// The iTOW of a NAV message we do not otherwise decode, so that an epoch opens (and takes its
/// first-byte time) at the first NAV message of the epoch even when NAV-DOP or NAV-POSECEF come
/// before NAV-PVT. Only the layouts of the u-blox M8/F9 descriptions are read: iTOW at offset 0
/// for most, at offset 4 after a version byte for HPPOSECEF, HPPOSLLH, ODO, RELPOSNED and SVIN.
/// Anything else (NAV-PL, NAV-EELL, newer or unknown messages) gives none: a wrong offset would
/// read a false iTOW and split an epoch.
pub fn nav_itow_ms(class: u8, id: u8, payload: &[u8]) -> Option<u32> {
    if class != CLASS_NAV {
        return None;
    }
    let offset = match id {
        // POSECEF, POSLLH, STATUS, DOP, ATT, SOL, PVT, VELECEF, VELNED, TIMEGPS, TIMEUTC, CLOCK,
        // TIMEGLO, TIMEBDS, TIMEGAL, TIMELS, SVINFO, DGPS, SBAS, ORB, SAT, COV, GEOFENCE,
        // SLAS, SIG, AOPSTATUS, EOE.
        0x01 | 0x02 | 0x03 | 0x04 | 0x05 | 0x06 | 0x07 | 0x11 | 0x12 | 0x20 | 0x21 | 0x22
        | 0x23 | 0x24 | 0x25 | 0x26 | 0x30 | 0x31 | 0x32 | 0x34 | 0x35 | 0x36 | 0x39 | 0x42
        | 0x43 | 0x60 | 0x61 => 0,
        // HPPOSECEF, HPPOSLLH, ODO, SVIN, RELPOSNED.
        0x13 | 0x14 | 0x09 | 0x3B | 0x3C => 4,
        _ => return None,
    };
    let b = payload.get(offset..offset + 4)?;
    Some(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

/// A checksum-valid frame whose content is not what its class/id promise.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecodeError {
    /// The payload length does not match the message.
    BadLength {
        class: u8,
        id: u8,
        len: usize,
        expected: usize,
    },
    /// A message version this decoder does not read (e.g. NAV-RELPOSNED v1 from an F9).
    UnsupportedVersion { class: u8, id: u8, version: u8 },
    /// The crate rejected the payload (invalid field content).
    Invalid { class: u8, id: u8 },
    /// A checksum-valid message with an impossible value (latitude beyond ±90°, longitude
    /// beyond ±180°, fix type > 5, iTOW ≥ one week, hAcc 0 with a fix): refused.
    OutOfRange {
        class: u8,
        id: u8,
        field: &'static str,
    },
}

/// One GPS week in ms: every iTOW is below it.
pub const WEEK_MS: u32 = 604_800_000;

/// The range checks of [`DecodeError::OutOfRange`] on a decoded message.
fn check_ranges(class: u8, id: u8, msg: &UbxMessage<'_>) -> Result<(), DecodeError> {
    let bad = |field| Err(DecodeError::OutOfRange { class, id, field });
    let lat_lon_ok = |lat_e9: i64, lon_e9: i64| {
        lat_e9.abs() <= 90_000_000_000 && lon_e9.abs() <= 180_000_000_000
    };
    if msg.itow_ms().is_some_and(|t| t >= WEEK_MS) {
        return bad("iTOW");
    }
    match msg {
        UbxMessage::NavPvt(p) => {
            if p.fix_type > 5 {
                return bad("fixType");
            }
            if (p.lat_e7 as i64).abs() > 900_000_000 {
                return bad("lat");
            }
            if (p.lon_e7 as i64).abs() > 1_800_000_000 {
                return bad("lon");
            }
            if p.gnss_fix_ok() && matches!(p.fix_type, 2..=4) && p.h_acc_mm == 0 {
                return bad("hAcc");
            }
        }
        UbxMessage::NavHpPosLlh(h) if !h.invalid_llh() => {
            if !lat_lon_ok(h.lat_e9(), 0) {
                return bad("lat");
            }
            if !lat_lon_ok(0, h.lon_e9()) {
                return bad("lon");
            }
        }
        _ => {}
    }
    Ok(())
}

impl core::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            Self::BadLength {
                class,
                id,
                len,
                expected,
            } => write!(
                f,
                "{}: payload of {len} bytes, expected {expected}",
                MsgName(class, id)
            ),
            Self::UnsupportedVersion { class, id, version } => write!(
                f,
                "{}: message version {version} is not supported",
                MsgName(class, id)
            ),
            Self::Invalid { class, id } => write!(f, "{}: invalid payload", MsgName(class, id)),
            Self::OutOfRange { class, id, field } => write!(
                f,
                "{}: {field} out of range, message refused",
                MsgName(class, id)
            ),
        }
    }
}

/// Displays a class/id pair by name (`NAV-PVT`) or as hex (`01-3D`).
#[derive(Debug, Clone, Copy)]
pub struct MsgName(pub u8, pub u8);

impl core::fmt::Display for MsgName {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let n = match (self.0, self.1) {
            (CLASS_NAV, ID_NAV_PVT) => "NAV-PVT",
            (CLASS_NAV, ID_NAV_HPPOSLLH) => "NAV-HPPOSLLH",
            (CLASS_NAV, ID_NAV_SAT) => "NAV-SAT",
            (CLASS_NAV, ID_NAV_SVIN) => "NAV-SVIN",
            (CLASS_NAV, ID_NAV_RELPOSNED) => "NAV-RELPOSNED",
            (CLASS_NAV, ID_NAV_EOE) => "NAV-EOE",
            (CLASS_RXM, ID_RXM_RTCM) => "RXM-RTCM",
            (CLASS_ACK, ID_ACK_ACK) => "ACK-ACK",
            (CLASS_ACK, ID_ACK_NAK) => "ACK-NAK",
            (CLASS_MON, ID_MON_VER) => "MON-VER",
            (CLASS_CFG, 0x00) => "CFG-PRT",
            (CLASS_CFG, 0x01) => "CFG-MSG",
            (CLASS_CFG, 0x08) => "CFG-RATE",
            (CLASS_CFG, 0x09) => "CFG-CFG",
            (CLASS_CFG, 0x70) => "CFG-DGNSS",
            (CLASS_CFG, 0x71) => "CFG-TMODE3",
            (c, i) => return write!(f, "{c:02X}-{i:02X}"),
        };
        f.write_str(n)
    }
}

/// A NUL-terminated UTF-8 string field.
fn cstr(b: &[u8]) -> Option<&str> {
    let n = b.iter().position(|&c| c == 0)?;
    core::str::from_utf8(&b[..n]).ok()
}

fn le_u32(p: &[u8], o: usize) -> u32 {
    match p.get(o..o + 4) {
        Some(b) => u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        None => 0,
    }
}

fn le_i32(p: &[u8], o: usize) -> i32 {
    le_u32(p, o) as i32
}

fn expect_len(class: u8, id: u8, payload: &[u8], expected: usize) -> Result<(), DecodeError> {
    if payload.len() == expected {
        Ok(())
    } else {
        Err(DecodeError::BadLength {
            class,
            id,
            len: payload.len(),
            expected,
        })
    }
}

/// Decodes one checked UBX frame's payload; a message with an impossible value is refused.
pub fn decode(class: u8, id: u8, payload: &[u8]) -> Result<UbxMessage<'_>, DecodeError> {
    let msg = decode_fields(class, id, payload)?;
    check_ranges(class, id, &msg)?;
    Ok(msg)
}

fn decode_fields(class: u8, id: u8, payload: &[u8]) -> Result<UbxMessage<'_>, DecodeError> {
    let invalid = DecodeError::Invalid { class, id };
    match (class, id) {
        (CLASS_NAV, ID_NAV_PVT) => {
            expect_len(class, id, payload, 92)?;
            let Ok(PacketRef::NavPvt(p)) = Proto23::match_packet(class, id, payload) else {
                return Err(invalid);
            };
            Ok(UbxMessage::NavPvt(NavPvt {
                itow_ms: p.itow(),
                year: p.year(),
                month: p.month(),
                day: p.day(),
                hour: p.hour(),
                min: p.min(),
                sec: p.sec(),
                valid: p.valid_raw(),
                t_acc_ns: p.time_accuracy(),
                nano_ns: p.nanosec(),
                fix_type: p.fix_type_raw(),
                flags: p.flags_raw(),
                flags2: p.flags2_raw(),
                num_sv: p.num_satellites(),
                lon_e7: p.longitude_raw(),
                lat_e7: p.latitude_raw(),
                height_mm: p.height_above_ellipsoid_raw(),
                hmsl_mm: p.height_msl_raw(),
                h_acc_mm: p.horizontal_accuracy_raw(),
                v_acc_mm: p.vertical_accuracy_raw(),
                vel_n_mmps: p.vel_north_raw(),
                vel_e_mmps: p.vel_east_raw(),
                vel_d_mmps: p.vel_down_raw(),
                g_speed_mmps: p.ground_speed_2d_raw(),
                head_mot_e5: p.heading_motion_raw(),
                s_acc_mmps: p.speed_accuracy_raw(),
                head_acc_e5: p.heading_accuracy_raw(),
                p_dop_e2: p.pdop_raw(),
            }))
        }
        (CLASS_NAV, ID_NAV_HPPOSLLH) => {
            expect_len(class, id, payload, 36)?;
            if payload[0] != 0 {
                return Err(DecodeError::UnsupportedVersion {
                    class,
                    id,
                    version: payload[0],
                });
            }
            let Ok(PacketRef::NavHpPosLlh(h)) = Proto23::match_packet(class, id, payload) else {
                return Err(invalid);
            };
            Ok(UbxMessage::NavHpPosLlh(NavHpPosLlh {
                version: h.version(),
                flags: h.flags_raw(),
                itow_ms: h.itow(),
                lon_e7: h.lon_degrees_raw(),
                lat_e7: h.lat_degrees_raw(),
                height_mm: h.height_meters_raw(),
                hmsl_mm: h.height_msl_raw(),
                lon_hp_e9: h.lon_hp_degrees_raw(),
                lat_hp_e9: h.lat_hp_degrees_raw(),
                height_hp_01mm: h.height_hp_meters_raw(),
                hmsl_hp_01mm: h.height_hp_msl_raw(),
                h_acc_01mm: h.horizontal_accuracy_raw(),
                v_acc_01mm: h.vertical_accuracy_raw(),
            }))
        }
        (CLASS_NAV, ID_NAV_RELPOSNED) => {
            // Version first: each has its own layout, never one read as the other.
            let version = payload.first().copied().unwrap_or(0);
            match version {
                0 => {
                    expect_len(class, id, payload, 40)?;
                    let Ok(PacketRef::NavRelPosNed(r)) = Proto23::match_packet(class, id, payload)
                    else {
                        return Err(invalid);
                    };
                    Ok(UbxMessage::NavRelPosNed(NavRelPosNed {
                        version: 0,
                        ref_station_id: r.ref_station_id(),
                        itow_ms: r.itow(),
                        rel_pos_cm: [
                            r.rel_pos_n_cm_raw(),
                            r.rel_pos_e_cm_raw(),
                            r.rel_pos_d_cm_raw(),
                        ],
                        rel_pos_hp_01mm: [
                            r.rel_pos_hp_n_mm_raw(),
                            r.rel_pos_hp_e_mm_raw(),
                            r.rel_pos_hp_d_mm_raw(),
                        ],
                        acc_01mm: [r.acc_n_mm_raw(), r.acc_e_mm_raw(), r.acc_d_mm_raw()],
                        flags: r.flags_raw(),
                        ..Default::default()
                    }))
                }
                // u-blox F9 interface description: under proto23 the crate has no v1 (it comes
                // back as Unknown), so it is read from bytes here.
                1 => {
                    expect_len(class, id, payload, 64)?;
                    let hp = |o: usize| payload[o] as i8;
                    Ok(UbxMessage::NavRelPosNed(NavRelPosNed {
                        version: 1,
                        ref_station_id: u16::from_le_bytes([payload[2], payload[3]]),
                        itow_ms: le_u32(payload, 4),
                        rel_pos_cm: [le_i32(payload, 8), le_i32(payload, 12), le_i32(payload, 16)],
                        length_cm: le_i32(payload, 20),
                        heading_e5: le_i32(payload, 24),
                        rel_pos_hp_01mm: [hp(32), hp(33), hp(34)],
                        length_hp_01mm: hp(35),
                        acc_01mm: [
                            le_u32(payload, 36),
                            le_u32(payload, 40),
                            le_u32(payload, 44),
                        ],
                        acc_length_01mm: le_u32(payload, 48),
                        acc_heading_e5: le_u32(payload, 52),
                        flags: le_u32(payload, 60),
                    }))
                }
                _ => Err(DecodeError::UnsupportedVersion { class, id, version }),
            }
        }
        (CLASS_NAV, ID_NAV_SAT) => {
            if payload.len() < 8 || !(payload.len() - 8).is_multiple_of(12) {
                return Err(DecodeError::BadLength {
                    class,
                    id,
                    len: payload.len(),
                    expected: 8 + 12 * payload.get(5).copied().unwrap_or(0) as usize,
                });
            }
            let Ok(PacketRef::NavSat(s)) = Proto23::match_packet(class, id, payload) else {
                return Err(invalid);
            };
            let mut sum = NavSatSummary {
                itow_ms: s.itow(),
                ..Default::default()
            };
            for sv in s.svs() {
                let used = sv.flags_raw() & 0x08 != 0;
                let good = sv.cno() >= CNO_GOOD_DBHZ;
                sum.num_svs = sum.num_svs.saturating_add(1);
                sum.used = sum.used.saturating_add(used as u8);
                sum.cno_ge40 = sum.cno_ge40.saturating_add(good as u8);
                sum.used_cno_ge40 = sum.used_cno_ge40.saturating_add((used && good) as u8);
                sum.max_cno_dbhz = sum.max_cno_dbhz.max(sv.cno());
            }
            Ok(UbxMessage::NavSat(sum))
        }
        (CLASS_NAV, ID_NAV_SVIN) => {
            expect_len(class, id, payload, 40)?;
            if payload[0] != 0 {
                return Err(DecodeError::UnsupportedVersion {
                    class,
                    id,
                    version: payload[0],
                });
            }
            let hp = |o: usize| payload[o] as i8;
            Ok(UbxMessage::NavSvin(NavSvin {
                version: payload[0],
                itow_ms: le_u32(payload, 4),
                dur_s: le_u32(payload, 8),
                mean_ecef_cm: [
                    le_i32(payload, 12),
                    le_i32(payload, 16),
                    le_i32(payload, 20),
                ],
                mean_ecef_hp_01mm: [hp(24), hp(25), hp(26)],
                mean_acc_01mm: le_u32(payload, 28),
                obs: le_u32(payload, 32),
                valid: payload[36] != 0,
                active: payload[37] != 0,
            }))
        }
        (CLASS_NAV, ID_NAV_EOE) => {
            expect_len(class, id, payload, 4)?;
            let Ok(PacketRef::NavEoe(e)) = Proto23::match_packet(class, id, payload) else {
                return Err(invalid);
            };
            Ok(UbxMessage::NavEoe { itow_ms: e.itow() })
        }
        (CLASS_ACK, ID_ACK_ACK) | (CLASS_ACK, ID_ACK_NAK) => {
            expect_len(class, id, payload, 2)?;
            match Proto23::match_packet(class, id, payload) {
                Ok(PacketRef::AckAck(a)) => Ok(UbxMessage::AckAck {
                    class: a.class(),
                    id: a.msg_id(),
                }),
                Ok(PacketRef::AckNak(a)) => Ok(UbxMessage::AckNak {
                    class: a.class(),
                    id: a.msg_id(),
                }),
                _ => Err(invalid),
            }
        }
        (CLASS_MON, ID_MON_VER) => {
            if payload.len() < 40 || !(payload.len() - 40).is_multiple_of(30) {
                return Err(DecodeError::BadLength {
                    class,
                    id,
                    len: payload.len(),
                    expected: 40,
                });
            }
            // The crate validates the strings; its accessors borrow the packet, so the strings
            // are cut from the payload here.
            let Ok(PacketRef::MonVer(_)) = Proto23::match_packet(class, id, payload) else {
                return Err(invalid);
            };
            let (Some(software), Some(hardware)) = (cstr(&payload[..30]), cstr(&payload[30..40]))
            else {
                return Err(invalid);
            };
            let mut out = MonVer {
                software,
                hardware,
                extensions: [""; 8],
                n_extensions: 0,
            };
            for chunk in payload[40..].chunks(30) {
                match cstr(chunk) {
                    Some(e) if !e.is_empty() && out.n_extensions < 8 => {
                        out.extensions[out.n_extensions] = e;
                        out.n_extensions += 1;
                    }
                    Some(_) => {}
                    None => break,
                }
            }
            Ok(UbxMessage::MonVer(out))
        }
        (CLASS_RXM, ID_RXM_RTCM) => {
            expect_len(class, id, payload, 8)?;
            let Ok(PacketRef::RxmRtcm(r)) = Proto23::match_packet(class, id, payload) else {
                return Err(invalid);
            };
            Ok(UbxMessage::RxmRtcm(RxmRtcm {
                version: r.version(),
                crc_failed: r.flags() & 0x01 != 0,
                ref_station: r.ref_station(),
                msg_type: r.msg_type(),
            }))
        }
        _ => Ok(UbxMessage::Other {
            class,
            id,
            itow_ms: nav_itow_ms(class, id, payload),
        }),
    }
}

// ---- encoders: the exact payloads a receiver sends (used by the simulator and tests) --------

fn put_u32(p: &mut [u8], o: usize, v: u32) {
    p[o..o + 4].copy_from_slice(&v.to_le_bytes());
}
fn put_i32(p: &mut [u8], o: usize, v: i32) {
    p[o..o + 4].copy_from_slice(&v.to_le_bytes());
}

impl NavPvt {
    /// The 92-byte payload. flags3, reserved and magDec/magAcc are written as 0, as on an M8P;
    /// headVeh carries headMot, which is what the receiver outputs there while headVehValid
    /// (flags bit 5) is clear.
    pub fn to_payload(&self) -> [u8; 92] {
        let mut p = [0u8; 92];
        put_u32(&mut p, 0, self.itow_ms);
        p[4..6].copy_from_slice(&self.year.to_le_bytes());
        p[6] = self.month;
        p[7] = self.day;
        p[8] = self.hour;
        p[9] = self.min;
        p[10] = self.sec;
        p[11] = self.valid;
        put_u32(&mut p, 12, self.t_acc_ns);
        put_i32(&mut p, 16, self.nano_ns);
        p[20] = self.fix_type;
        p[21] = self.flags;
        p[22] = self.flags2;
        p[23] = self.num_sv;
        put_i32(&mut p, 24, self.lon_e7);
        put_i32(&mut p, 28, self.lat_e7);
        put_i32(&mut p, 32, self.height_mm);
        put_i32(&mut p, 36, self.hmsl_mm);
        put_u32(&mut p, 40, self.h_acc_mm);
        put_u32(&mut p, 44, self.v_acc_mm);
        put_i32(&mut p, 48, self.vel_n_mmps);
        put_i32(&mut p, 52, self.vel_e_mmps);
        put_i32(&mut p, 56, self.vel_d_mmps);
        put_i32(&mut p, 60, self.g_speed_mmps);
        put_i32(&mut p, 64, self.head_mot_e5);
        put_u32(&mut p, 68, self.s_acc_mmps);
        put_u32(&mut p, 72, self.head_acc_e5);
        p[76..78].copy_from_slice(&self.p_dop_e2.to_le_bytes());
        put_i32(&mut p, 84, self.head_mot_e5);
        p
    }
}

impl NavHpPosLlh {
    pub fn to_payload(&self) -> [u8; 36] {
        let mut p = [0u8; 36];
        p[0] = self.version;
        p[3] = self.flags;
        put_u32(&mut p, 4, self.itow_ms);
        put_i32(&mut p, 8, self.lon_e7);
        put_i32(&mut p, 12, self.lat_e7);
        put_i32(&mut p, 16, self.height_mm);
        put_i32(&mut p, 20, self.hmsl_mm);
        p[24] = self.lon_hp_e9 as u8;
        p[25] = self.lat_hp_e9 as u8;
        p[26] = self.height_hp_01mm as u8;
        p[27] = self.hmsl_hp_01mm as u8;
        put_u32(&mut p, 28, self.h_acc_01mm);
        put_u32(&mut p, 32, self.v_acc_01mm);
        p
    }

    /// Splits exact values (1e-9 deg, 0.1 mm) into the message's coarse and HP parts the way
    /// a receiver does: coarse part rounded to nearest, HP part within ±50 resp. ±5.
    pub fn from_exact(
        itow_ms: u32,
        lat_e9: i64,
        lon_e9: i64,
        height_01mm: i64,
        hmsl_01mm: i64,
    ) -> Self {
        // Round to the nearest coarse unit: the HP part stays within ±k/2.
        let split = |v: i64, k: i64| {
            let (q, r) = (v.div_euclid(k), v.rem_euclid(k));
            if 2 * r >= k {
                ((q + 1) as i32, (r - k) as i8)
            } else {
                (q as i32, r as i8)
            }
        };
        let (lat_e7, lat_hp_e9) = split(lat_e9, 100);
        let (lon_e7, lon_hp_e9) = split(lon_e9, 100);
        let (height_mm, height_hp_01mm) = split(height_01mm, 10);
        let (hmsl_mm, hmsl_hp_01mm) = split(hmsl_01mm, 10);
        Self {
            version: 0,
            flags: 0,
            itow_ms,
            lon_e7,
            lat_e7,
            height_mm,
            hmsl_mm,
            lon_hp_e9,
            lat_hp_e9,
            height_hp_01mm,
            hmsl_hp_01mm,
            h_acc_01mm: 0,
            v_acc_01mm: 0,
        }
    }
}

impl NavRelPosNed {
    /// The 40-byte version-0 payload.
    pub fn to_payload(&self) -> [u8; 40] {
        let mut p = [0u8; 40];
        p[2..4].copy_from_slice(&self.ref_station_id.to_le_bytes());
        put_u32(&mut p, 4, self.itow_ms);
        for i in 0..3 {
            put_i32(&mut p, 8 + 4 * i, self.rel_pos_cm[i]);
            p[20 + i] = self.rel_pos_hp_01mm[i] as u8;
            put_u32(&mut p, 24 + 4 * i, self.acc_01mm[i]);
        }
        put_u32(&mut p, 36, self.flags);
        p
    }

    /// Splits an exact vector (0.1 mm) into cm + HP parts (rounded, HP within ±50).
    pub fn set_rel_pos_01mm(&mut self, v: [i64; 3]) {
        for (i, x) in v.into_iter().enumerate() {
            let (q, r) = (x.div_euclid(100), x.rem_euclid(100));
            let (q, r) = if r >= 50 { (q + 1, r - 100) } else { (q, r) };
            self.rel_pos_cm[i] = q as i32;
            self.rel_pos_hp_01mm[i] = r as i8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::framer::{Frame, Framer, FramerEvent};

    const NAVHPPOS: &str = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/data/ubx/pyubx2/pygpsdata-NAVHPPOS.log"
    );

    fn first_hppos_payload() -> Vec<u8> {
        let data = std::fs::read(NAVHPPOS).unwrap();
        let mut out = None;
        Framer::new().push(0, &data, &mut |ev, _| {
            if let FramerEvent::Frame(Frame::Ubx(u)) = ev
                && (u.class, u.id) == (CLASS_NAV, ID_NAV_HPPOSLLH)
                && out.is_none()
            {
                out = Some(u.payload.to_vec());
            }
        });
        out.unwrap()
    }

    fn relposned_with_flags(flags: u32) -> [u8; 40] {
        let mut r = NavRelPosNed {
            itow_ms: 1000,
            flags,
            ..Default::default()
        };
        r.set_rel_pos_01mm([123_456, -7_891, 5]);
        r.to_payload()
    }

    /// Defect 1: the crate's `carr_soln()` panics on carrSoln = 3 (and its Debug calls it).
    #[test]
    fn defect_relposned_carr_soln_3_panics_in_the_crate_but_not_here() {
        let payload = relposned_with_flags((3 << 3) | 0x7);
        let crate_result = std::panic::catch_unwind(|| {
            if let Ok(PacketRef::NavRelPosNed(r)) = Proto23::match_packet(0x01, 0x3C, &payload) {
                let _ = r.flags().carr_soln();
            }
        });
        assert!(
            crate_result.is_err(),
            "the crate defect is gone: the workaround can be revisited"
        );
        let Ok(UbxMessage::NavRelPosNed(r)) = decode(0x01, 0x3C, &payload) else {
            panic!()
        };
        assert_eq!(r.carr_soln_raw(), 3);
        assert!(r.rel_pos_valid());
        assert_eq!(r.rel_pos_01mm(), [123_456, -7_891, 5]);
        // Our Debug output of the decoded message is safe.
        assert!(format!("{:?}", UbxMessage::NavRelPosNed(r)).contains("flags: 31"));
    }

    /// Defect 2: HPPOSLLH unit errors (mm where m is documented) and `PositionLLA` altitude.
    #[test]
    fn defect_hpposllh_units_in_the_crate_are_worked_around() {
        let payload = first_hppos_payload();
        let Ok(PacketRef::NavHpPosLlh(h)) = Proto23::match_packet(0x01, 0x14, &payload) else {
            panic!()
        };
        // The crate's "meters" HP accessors return mm, its accuracies mm.
        assert!((h.height_hp_msl() - h.height_hp_msl_raw() as f64 * 0.1).abs() < 1e-12);
        assert!((h.horizontal_accuracy() - 335.0).abs() < 1e-9, "mm, not m");
        let lla = ublox::PositionLLA::from(&h);
        assert!(
            (lla.alt - 233.5227).abs() > 0.2,
            "the crate's altitude adds mm to m: {}",
            lla.alt
        );
        let Ok(UbxMessage::NavHpPosLlh(ours)) = decode(0x01, 0x14, &payload) else {
            panic!()
        };
        assert!((ours.hmsl_m() - 233.5227).abs() < 1e-9);
        assert!((ours.height_m() - 281.7858).abs() < 1e-9);
        assert!((ours.h_acc_m() - 0.3350).abs() < 1e-12);
    }

    /// Defect 3: `PositionLLA` from NAV-PVT puts hMSL (not the ellipsoid height) in `alt`.
    #[test]
    fn defect_position_lla_altitude_is_msl_not_ellipsoidal() {
        let pvt = NavPvt {
            itow_ms: 5,
            lat_e7: 484_023_150,
            lon_e7: 117_398_120,
            height_mm: 486_000,
            hmsl_mm: 438_500,
            ..Default::default()
        };
        let payload = pvt.to_payload();
        let Ok(PacketRef::NavPvt(p)) = Proto23::match_packet(0x01, 0x07, &payload) else {
            panic!()
        };
        assert_eq!(ublox::PositionLLA::from(&p).alt, 438.5, "crate: alt = hMSL");
        let Ok(UbxMessage::NavPvt(ours)) = decode(0x01, 0x07, &payload) else {
            panic!()
        };
        assert_eq!(ours, pvt, "every field round-trips through the wire layout");
        assert_eq!((ours.height_mm, ours.hmsl_mm), (486_000, 438_500));
    }

    /// Defect 4: version guard; v1 RELPOSNED and wrong lengths are named errors.
    #[test]
    fn version_and_length_guards() {
        let mut v2 = [0u8; 64];
        v2[0] = 2;
        assert_eq!(
            decode(0x01, 0x3C, &v2),
            Err(DecodeError::UnsupportedVersion {
                class: 1,
                id: 0x3C,
                version: 2
            })
        );
        let mut v1_short = [0u8; 40];
        v1_short[0] = 1;
        assert!(matches!(
            decode(0x01, 0x3C, &v1_short),
            Err(DecodeError::BadLength { expected: 64, .. })
        ));
        assert!(matches!(
            decode(0x01, 0x07, &[0; 91]),
            Err(DecodeError::BadLength { expected: 92, .. })
        ));
        assert!(matches!(
            decode(0x01, 0x35, &[0; 9]),
            Err(DecodeError::BadLength { .. })
        ));
        assert!(matches!(
            decode(0x0A, 0x04, &[0xFF; 40]),
            Err(DecodeError::Invalid { .. })
        ));
        assert_eq!(
            decode(0x01, 0x04, &[0; 18]),
            Ok(UbxMessage::Other {
                class: 1,
                id: 4,
                itow_ms: Some(0)
            })
        );
    }

    #[test]
    fn hp_split_round_trips_including_negative_values() {
        for (lat, lon, h) in [
            (48_402_315_123i64, 11_739_812_987i64, 4_860_123i64),
            (-33_123_456_789, -70_987_654_321, -12_345),
        ] {
            let hp = NavHpPosLlh::from_exact(7, lat, lon, h, h - 475_000);
            let Ok(UbxMessage::NavHpPosLlh(d)) = decode(0x01, 0x14, &hp.to_payload()) else {
                panic!()
            };
            assert_eq!(
                (d.lat_e9(), d.lon_e9(), d.height_01mm(), d.hmsl_01mm()),
                (lat, lon, h, h - 475_000)
            );
            assert!(d.lat_hp_e9.abs() <= 99 && d.height_hp_01mm.abs() <= 9);
        }
    }

    #[test]
    fn nav_svin_and_utc() {
        let mut p = [0u8; 40];
        p[8..12].copy_from_slice(&125u32.to_le_bytes());
        p[28..32].copy_from_slice(&13_250u32.to_le_bytes());
        p[32..36].copy_from_slice(&125u32.to_le_bytes());
        p[37] = 1;
        let Ok(UbxMessage::NavSvin(s)) = decode(0x01, 0x3B, &p) else {
            panic!()
        };
        assert_eq!((s.dur_s, s.obs, s.valid, s.active), (125, 125, false, true));
        assert_eq!(s.to_payload(), p, "to_payload is decode's inverse");
        assert!((s.mean_acc_m() - 1.325).abs() < 1e-12);
        let pvt = NavPvt {
            year: 2021,
            month: 6,
            day: 10,
            hour: 18,
            min: 18,
            sec: 55,
            nano_ns: 749_999_123,
            valid: 0x07,
            ..Default::default()
        };
        let ms = pvt.utc_unix_ms().unwrap();
        assert_eq!(ms % 86_400_000, ((18 * 60 + 18) * 60 + 55) * 1000 + 750);
        assert_eq!(
            agriloc_defs::civil::civil_from_days(ms.div_euclid(86_400_000)),
            (2021, 6, 10)
        );
        assert_eq!(NavPvt { valid: 0, ..pvt }.utc_unix_ms(), None);
    }
}

#[cfg(test)]
mod v1_and_range_tests {
    use super::*;
    use crate::decoder::GnssDecoder;
    use crate::epoch::EpochConfig;
    use crate::geodesy::{EnuResolver, OriginMode};

    /// Fletcher-8 over class..payload, written out here (not the framer's).
    fn checksum(body: &[u8]) -> [u8; 2] {
        let (mut a, mut b) = (0u8, 0u8);
        for x in body {
            a = a.wrapping_add(*x);
            b = b.wrapping_add(a);
        }
        [a, b]
    }

    /// A NAV-RELPOSNED v1 frame of a rover beside a moving base, byte by byte from the u-blox
    /// F9 interface description (UBX-NAV-RELPOSNED, version 0x01, 64 bytes): base → rover
    /// N 1.2345 m, E −0.5646 m, D 0.0123 m, length 1.3575 m, heading 335.42296° (acc 0.5°),
    /// flags 0x137 = gnssFixOK, diffSoln, relPosValid, carrSoln fixed, isMoving,
    /// relPosHeadingValid.
    #[test]
    fn relposned_v1_from_the_interface_description() {
        #[rustfmt::skip]
        let payload: [u8; 64] = [
            0x01, 0x00, 0x05, 0x00,             // version 1, reserved0, refStationId 5
            0xE8, 0x03, 0x00, 0x00,             // iTOW 1000 ms
            0x7B, 0x00, 0x00, 0x00,             // relPosN 123 cm
            0xC8, 0xFF, 0xFF, 0xFF,             // relPosE −56 cm
            0x01, 0x00, 0x00, 0x00,             // relPosD 1 cm
            0x88, 0x00, 0x00, 0x00,             // relPosLength 136 cm
            0x98, 0xD0, 0xFF, 0x01,             // relPosHeading 33 542 296 × 1e-5 = 335.42296°
            0x00, 0x00, 0x00, 0x00,             // reserved1
            0x2D, 0xD2, 0x17, 0xE7,             // HP N +45, E −46, D +23, length −25 (0.1 mm)
            0x64, 0x00, 0x00, 0x00,             // accN 100 × 0.1 mm
            0x78, 0x00, 0x00, 0x00,             // accE 120
            0xC8, 0x00, 0x00, 0x00,             // accD 200
            0x6E, 0x00, 0x00, 0x00,             // accLength 110
            0x50, 0xC3, 0x00, 0x00,             // accHeading 50 000 × 1e-5 = 0.5°
            0x00, 0x00, 0x00, 0x00,             // reserved2
            0x37, 0x01, 0x00, 0x00,             // flags 0x137
        ];
        let mut frame = vec![0xB5, 0x62, 0x01, 0x3C, 64, 0];
        frame.extend_from_slice(&payload);
        let ck = checksum(&frame[2..]);
        frame.extend_from_slice(&ck);
        // The framer takes it and the decoder reads every field.
        let mut d = GnssDecoder::new(
            EpochConfig::default(),
            EnuResolver::new(OriginMode::FirstFix),
        );
        let mut diags = Vec::new();
        d.feed(0, &frame, &mut |_| {}, &mut |g| diags.push(g));
        assert_eq!(d.framer_stats().ubx_frames, 1);
        assert!(diags.is_empty(), "{diags:?}");
        let Ok(UbxMessage::NavRelPosNed(r)) = decode(0x01, 0x3C, &payload) else {
            panic!("not decoded");
        };
        assert_eq!((r.version, r.ref_station_id, r.itow_ms), (1, 5, 1000));
        assert_eq!(r.rel_pos_01mm(), [12_345, -5_646, 123]);
        assert_eq!(r.length_cm * 100 + r.length_hp_01mm as i32, 13_575);
        assert!((r.length_m() - 1.3575).abs() < 1e-12);
        assert_eq!(r.acc_01mm, [100, 120, 200]);
        assert_eq!(r.acc_length_01mm, 110);
        assert_eq!(r.carr_soln_raw(), 2);
        assert!(r.rel_pos_valid());
        let (h, acc) = r.heading_deg().expect("relPosHeadingValid");
        assert!(
            (h - 335.42296).abs() < 1e-9 && (acc - 0.5).abs() < 1e-9,
            "{h} {acc}"
        );
        // Without relPosHeadingValid the heading is not offered.
        let mut p2 = payload;
        p2[61] = 0;
        let Ok(UbxMessage::NavRelPosNed(r2)) = decode(0x01, 0x3C, &p2) else {
            panic!()
        };
        assert_eq!(r2.heading_deg(), None);
    }

    fn pvt(f: impl FnOnce(&mut NavPvt)) -> [u8; 92] {
        let mut p = NavPvt {
            itow_ms: 345_600_000,
            fix_type: 3,
            flags: 0x01,
            lat_e7: 484_000_000,
            lon_e7: 117_000_000,
            h_acc_mm: 1200,
            ..Default::default()
        };
        f(&mut p);
        p.to_payload()
    }

    /// Checksum-valid frames with impossible values are refused (never an epoch), named and
    /// counted; the limits themselves pass.
    #[test]
    fn impossible_values_are_refused_and_counted() {
        let refused = |payload: [u8; 92], field: &str| {
            assert_eq!(
                decode(0x01, 0x07, &payload),
                Err(DecodeError::OutOfRange {
                    class: 1,
                    id: 7,
                    field: match field {
                        "lat" => "lat",
                        "lon" => "lon",
                        "fixType" => "fixType",
                        "iTOW" => "iTOW",
                        _ => "hAcc",
                    }
                }),
                "{field}"
            );
        };
        refused(pvt(|p| p.lat_e7 = 900_000_001), "lat");
        refused(pvt(|p| p.lat_e7 = -900_000_001), "lat");
        refused(pvt(|p| p.lon_e7 = 1_800_000_001), "lon");
        refused(pvt(|p| p.fix_type = 6), "fixType");
        refused(pvt(|p| p.itow_ms = 604_800_000), "iTOW");
        refused(pvt(|p| p.h_acc_mm = 0), "hAcc");
        // The limits are possible values; hAcc 0 without a fix is what a cold receiver sends.
        for ok in [
            pvt(|p| p.lat_e7 = 900_000_000),
            pvt(|p| p.lon_e7 = -1_800_000_000),
            pvt(|p| p.itow_ms = 604_799_999),
            pvt(|p| p.fix_type = 5),
            pvt(|p| {
                p.fix_type = 0;
                p.flags = 0;
                p.h_acc_mm = 0;
            }),
        ] {
            assert!(decode(0x01, 0x07, &ok).is_ok());
        }
        let eoe_bad = 604_800_001u32.to_le_bytes();
        assert!(matches!(
            decode(0x01, 0x61, &eoe_bad),
            Err(DecodeError::OutOfRange { field: "iTOW", .. })
        ));
        // Through the chain: counted, reported, not published.
        let mut d = GnssDecoder::new(
            EpochConfig::default(),
            EnuResolver::new(OriginMode::FirstFix),
        );
        let mut fixes = 0;
        let mut diags = Vec::new();
        let mut f = [0u8; 100];
        for payload in [pvt(|p| p.lat_e7 = 950_000_000), pvt(|p| p.h_acc_mm = 0)] {
            let n = crate::framer::write_ubx(&mut f, 0x01, 0x07, &payload).unwrap();
            d.feed(0, &f[..n], &mut |_| fixes += 1, &mut |g| {
                diags.push(g.to_string())
            });
        }
        d.flush(&mut |_| fixes += 1);
        assert_eq!(fixes, 0);
        assert_eq!(d.stats().out_of_range, 2);
        assert_eq!(d.stats().decode_errors, 2);
        assert!(
            diags[0].contains("NAV-PVT: lat out of range, message refused"),
            "{diags:?}"
        );
        let mut h = <shm_types::Health as shm_types::Message>::zeroed();
        d.report(&mut h);
        assert_eq!(h.counter("out_of_range"), Some(2));
    }
}
