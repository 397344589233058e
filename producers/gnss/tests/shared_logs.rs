//! The shared real-receiver logs (`../shared/data/ubx`): exact frame counts, epoch assembly,
//! corrupt-stream handling, RTCM3 framing, and gpsd's own decoding (`.chk`) as an oracle.

use agriloc_gnss::decoder::{Diagnostic, GnssDecoder, skip_comment_header};
use agriloc_gnss::epoch::{CloseReason, Epoch, EpochConfig};
use agriloc_gnss::framer::{Frame, Framer, FramerEvent, FramerStats};
use agriloc_gnss::geodesy::{EnuResolver, OriginMode};
use agriloc_gnss::nav::{self, UbxMessage};
use shm_types::GnssFix;

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data/ubx/");

fn read(name: &str) -> Vec<u8> {
    let data = std::fs::read(format!("{ROOT}{name}")).unwrap_or_else(|e| panic!("{name}: {e}"));
    skip_comment_header(&data).to_vec()
}

/// Everything a decode produces, for comparisons across chunkings.
#[derive(Debug, PartialEq)]
struct Run {
    frames: Vec<(char, u16, usize)>,
    diags: Vec<Diagnostic>,
    stats: FramerStats,
    pending: usize,
}

fn frame_run(data: &[u8], chunk: usize) -> Run {
    let mut fr = Framer::new();
    let mut frames = Vec::new();
    let mut diags = Vec::new();
    for c in data.chunks(chunk) {
        fr.push(0, c, &mut |ev, info| match ev {
            FramerEvent::Frame(Frame::Ubx(u)) => {
                frames.push(('U', (u.class as u16) << 8 | u.id as u16, u.payload.len()))
            }
            FramerEvent::Frame(Frame::Rtcm3(r)) => frames.push(('R', r.msg_type, r.payload.len())),
            FramerEvent::Frame(Frame::Nmea(n)) => frames.push(('N', 0, n.sentence.len())),
            FramerEvent::Corrupt(what) => diags.push(Diagnostic::Corrupt {
                offset: info.offset,
                what,
            }),
        });
    }
    Run {
        frames,
        diags,
        stats: *fr.stats(),
        pending: fr.pending(),
    }
}

fn decode(data: &[u8], chunk: usize) -> (Vec<Epoch>, GnssDecoder, Vec<Diagnostic>) {
    let mut d = GnssDecoder::new(
        EpochConfig::default(),
        EnuResolver::new(OriginMode::FirstFix),
    );
    let mut epochs = Vec::new();
    let mut diags = Vec::new();
    for c in data.chunks(chunk) {
        d.feed(0, c, &mut |e| epochs.push(*e), &mut |g| diags.push(g));
    }
    d.flush(&mut |e| epochs.push(*e));
    (epochs, d, diags)
}

fn count(run: &Run, kind: char, class: u8, id: u8) -> usize {
    let key = (class as u16) << 8 | id as u16;
    run.frames
        .iter()
        .filter(|f| f.0 == kind && f.1 == key)
        .count()
}

const ALL: [&str; 17] = [
    "gpsd/ublox-neo-m8p.log",
    "gpsd/ublox-neo-m8n.log",
    "gpsd/ublox-zed-f9p-rtk.log",
    "gpsd/ublox-zed-f9p-hp.log",
    "gpsd/ublox-f9p-rtcm.log",
    "pyubx2/pygpsdata-BADCK2.log",
    "pyubx2/pygpsdata-BADHDR.log",
    "pyubx2/pygpsdata-BADEOF1.log",
    "pyubx2/pygpsdata-BADEOF2.log",
    "pyubx2/pygpsdata-BADEOF3.log",
    "pyubx2/pygpsdata-MIXED3BADCK.log",
    "pyubx2/pygpsdata-MIXED-RTCM3.log",
    "pyubx2/pygpsdata-MIXED-RTCM3BADCRC.log",
    "pyubx2/pygpsdata-MIXED.log",
    "pyubx2/pygpsdata-NAV-ZED-X20P.log",
    "pyubx2/pygpsdata-NAV.log",
    "pyubx2/pygpsdata-NAVHPPOS.log",
];

#[test]
fn every_log_gives_the_same_output_for_any_chunking() {
    for name in ALL {
        let data = read(name);
        let whole = frame_run(&data, data.len().max(1));
        for chunk in [1, 2, 7, 37, 256] {
            assert_eq!(
                frame_run(&data, chunk),
                whole,
                "{name}: framing differs for {chunk}-byte chunks"
            );
        }
        let (e_whole, _, d_whole) = decode(&data, data.len().max(1));
        for chunk in [1, 37] {
            let (e, _, d) = decode(&data, chunk);
            assert_eq!(e, e_whole, "{name}: epochs differ for {chunk}-byte chunks");
            assert_eq!(
                d, d_whole,
                "{name}: diagnostics differ for {chunk}-byte chunks"
            );
        }
    }
}

#[test]
fn neo_m8p_log_frames_and_epochs() {
    let data = read("gpsd/ublox-neo-m8p.log");
    let run = frame_run(&data, 37);
    // README §2.1: 59 × (PVT, SAT, POSECEF, DOP, VELECEF, TIMEGPS, RELPOSNED, EOE) + 12 RXM-RTCM.
    for id in [0x07, 0x35, 0x01, 0x04, 0x11, 0x20, 0x3C, 0x61] {
        assert_eq!(count(&run, 'U', 0x01, id), 59, "NAV {id:02X}");
    }
    assert_eq!(count(&run, 'U', 0x02, 0x32), 12);
    assert_eq!(run.stats.ubx_frames, 59 * 8 + 12);
    assert_eq!(run.stats.corrupt(), 0);
    assert_eq!(
        run.stats.junk_bytes, 598,
        "the gpsd JSON block before the first B5 62"
    );
    assert_eq!(
        run.pending, 17,
        "the cut-off final NAV-PVT is held, not emitted"
    );

    let (epochs, d, diags) = decode(&data, 37);
    assert!(diags.is_empty(), "{diags:?}");
    assert_eq!(epochs.len(), 59);
    assert_eq!(d.epoch_stats().closed_by_eoe, 59);
    assert_eq!(d.stats().rxm_rtcm, 12);
    for w in epochs.windows(2) {
        assert_eq!(w[1].fix.itow_ms - w[0].fix.itow_ms, 250, "4 Hz");
    }
    for e in &epochs {
        assert_eq!(e.closed_by, CloseReason::Eoe);
        let f = &e.fix;
        assert!(f.has(GnssFix::FLAG_CLOSED_BY_EOE) && f.has(GnssFix::FLAG_GNSS_FIX_OK));
        assert!(
            f.has(GnssFix::FLAG_HAS_RELPOS),
            "every epoch has a RELPOSNED v0"
        );
        assert!(
            !f.has(GnssFix::FLAG_RELPOS_VALID),
            "relPosValid = 0: no base link"
        );
        assert_eq!((f.fix_type, f.carr_soln, f.num_sv), (3, 0, 9));
        assert!((2.42..=2.52).contains(&f.h_acc_m), "{}", f.h_acc_m);
        assert!((f.p_dop - 2.48).abs() < 0.05, "pDOP {}", f.p_dop);
        assert!(
            !f.has(GnssFix::FLAG_HIGH_PRECISION),
            "no HPPOSLLH in this log"
        );
    }
    let sat = d.sat().unwrap();
    assert_eq!(
        (sat.num_svs, sat.used, sat.cno_ge40, sat.used_cno_ge40),
        (21, 9, 0, 0)
    );
}

/// The last NAV-SAT of each gpsd log, summarised: (listed, svUsed, C/N0 >= 40 dB-Hz, both).
/// The expected values were computed independently of this crate, by a 30-line Python scan of
/// the raw files (Fletcher check, then per satellite: cno = byte 2 of each 12-byte block,
/// svUsed = bit 3 of its flags word at byte 8) over the last valid NAV-SAT frame, and agree
/// with the audit's counts for m8p, m8n and zed-f9p-rtk.
#[test]
fn nav_sat_summaries_match_an_independent_count() {
    for (name, want, rtk_ready) in [
        ("gpsd/ublox-neo-m8p.log", (21, 9, 0, 0), 0),
        ("gpsd/ublox-neo-m8n.log", (28, 14, 4, 4), 0),
        ("gpsd/ublox-zed-f9p-rtk.log", (54, 19, 1, 0), 0),
        ("gpsd/ublox-zed-f9p-hp.log", (45, 16, 0, 0), 0),
        ("gpsd/ublox-f9p-rtcm.log", (45, 30, 27, 25), 1),
    ] {
        let (_, d, _) = decode(&read(name), 37);
        let s = d.sat().unwrap();
        assert_eq!(
            (s.num_svs, s.used, s.cno_ge40, s.used_cno_ge40),
            want,
            "{name}"
        );
        // The study's RTK condition: at least five used satellites above 40 dB-Hz.
        let mut h = <shm_types::Health as shm_types::Message>::zeroed();
        d.report(&mut h);
        assert_eq!(h.counter("rtk_ready"), Some(rtk_ready), "{name}");
        assert_eq!(
            h.counter("sats_used_ge40dbhz"),
            Some(want.3 as i64),
            "{name}"
        );
    }
}

#[test]
fn other_gpsd_logs_frame_exactly() {
    let m8n = frame_run(&read("gpsd/ublox-neo-m8n.log"), 37);
    assert_eq!(count(&m8n, 'U', 0x01, 0x07), 24);
    assert_eq!(
        count(&m8n, 'U', 0x01, 0x20),
        23,
        "+1 truncated NAV-TIMEGPS held"
    );
    assert_eq!(count(&m8n, 'U', 0x01, 0x35), 5);
    assert_eq!(
        (m8n.stats.junk_bytes, m8n.pending),
        (3, 23),
        "0A E0 00 before the first frame"
    );
    let rtk = frame_run(&read("gpsd/ublox-zed-f9p-rtk.log"), 37);
    assert_eq!(rtk.stats.ubx_frames, 70);
    let hp = frame_run(&read("gpsd/ublox-zed-f9p-hp.log"), 37);
    assert_eq!(count(&hp, 'U', 0x01, 0x14), 29);
    assert_eq!(hp.stats.ubx_frames, 29 * 10 + 3);
    for r in [&rtk, &hp] {
        assert_eq!(r.stats.junk_bytes, 1, "the final newline");
        assert_eq!(r.stats.corrupt(), 0);
    }
}

#[test]
fn rtcm3_frames_are_crc_checked_in_order_and_no_ubx_frame_is_lost() {
    let types = |r: &Run| {
        r.frames
            .iter()
            .filter(|f| f.0 == 'R')
            .map(|f| f.1)
            .collect::<Vec<_>>()
    };
    let mixed = frame_run(&read("pyubx2/pygpsdata-MIXED-RTCM3.log"), 1);
    assert_eq!(types(&mixed), [1005, 4072, 1077, 1087, 1097, 1127, 1230]);
    assert_eq!((mixed.stats.ubx_frames, mixed.stats.nmea_frames), (1, 2));
    assert_eq!(mixed.stats.frames(), 10);

    let bad = frame_run(&read("pyubx2/pygpsdata-MIXED-RTCM3BADCRC.log"), 1);
    assert_eq!(
        types(&bad),
        [4072, 1077, 1087, 1097, 1127, 1230],
        "the corrupted 1005 is rejected"
    );
    assert_eq!(bad.stats.rtcm3_bad_crc, 1);
    assert_eq!((bad.stats.ubx_frames, bad.stats.nmea_frames), (1, 2));
    assert_eq!(
        bad.stats.junk_bytes,
        19 + 6,
        "the rejected 1005 frame's bytes"
    );

    let name = "gpsd/ublox-f9p-rtcm.log";
    let run = frame_run(&read(name), 37);
    let got = types(&run);
    assert_eq!(got.len(), 15);
    // gpsd's RTCM3 reports in order (it reports the final 1012 twice).
    let chk = std::fs::read_to_string(format!("{ROOT}{name}.chk")).unwrap();
    let mut oracle: Vec<u16> = chk
        .lines()
        .filter(|l| l.starts_with('{'))
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["class"] == "RTCM3")
        .map(|v| v["type"].as_u64().unwrap() as u16)
        .collect();
    assert_eq!(oracle.len(), 16);
    oracle.dedup();
    assert_eq!(got, oracle);
    // Every UBX frame of both epochs survives (the ublox crate loses one epoch here).
    for id in [0x07, 0x35, 0x43, 0x01, 0x04, 0x11, 0x20, 0x61] {
        assert_eq!(count(&run, 'U', 0x01, id), 2, "NAV {id:02X}");
    }
    assert_eq!(run.stats.ubx_frames, 16);
    assert_eq!(run.stats.corrupt(), 0);
}

#[test]
fn corrupt_pyubx2_streams_lose_only_the_corrupt_frames() {
    // (file, valid UBX, NMEA, bad UBX checksums, junk bytes, bytes held at EOF)
    for (name, ubx, nmea, bad, junk, pending) in [
        // NAV-SAT (524 B payload) corrupt + a false B5 62 inside it; its 532 bytes rescanned.
        ("pyubx2/pygpsdata-BADCK2.log", 25, 0, 2, 524 + 8, 0),
        // The NAV-PVT with sync 2 = 0x77 is skipped (100 bytes), nothing else lost.
        ("pyubx2/pygpsdata-BADHDR.log", 2, 0, 0, 100, 0),
        ("pyubx2/pygpsdata-BADEOF1.log", 3, 0, 0, 0, 5),
        ("pyubx2/pygpsdata-BADEOF2.log", 2, 0, 0, 0, 9),
        ("pyubx2/pygpsdata-BADEOF3.log", 2, 0, 0, 0, 1),
        // One bad NAV-PVT (100 B) and 10 trailing bytes.
        ("pyubx2/pygpsdata-MIXED3BADCK.log", 1, 3, 1, 100 + 10, 0),
        ("pyubx2/pygpsdata-MIXED.log", 300, 8, 0, 0, 0),
        ("pyubx2/pygpsdata-NAV.log", 28, 0, 0, 0, 0),
    ] {
        let r = frame_run(&read(name), 1);
        assert_eq!(
            (
                r.stats.ubx_frames,
                r.stats.nmea_frames,
                r.stats.ubx_bad_checksum,
                r.stats.junk_bytes,
                r.pending
            ),
            (ubx, nmea, bad, junk, pending),
            "{name}"
        );
        assert_eq!(
            r.diags.len() as u64,
            bad,
            "{name}: one diagnostic per rejected frame"
        );
    }
    // BADCK2's diagnostics point at the corrupt NAV-SAT (file offset 758).
    let r = frame_run(&read("pyubx2/pygpsdata-BADCK2.log"), 1);
    assert!(
        matches!(r.diags[0], Diagnostic::Corrupt { offset: 758, .. }),
        "{:?}",
        r.diags
    );
    // The MIXED stream decodes into its 39 epochs of 1 Hz.
    let (epochs, _, diags) = decode(&read("pyubx2/pygpsdata-MIXED.log"), 37);
    assert_eq!(epochs.len(), 39);
    assert!(diags.is_empty());
    assert!(
        epochs
            .windows(2)
            .all(|w| w[1].fix.itow_ms - w[0].fix.itow_ms == 1000)
    );
}

/// The ZED-X20P log's NAV-RELPOSNED are version 1 (64 bytes): decoded with the v1 layout,
/// never refused or read as v0. The receiver had no base (flags 0x1: gnssFixOK only, a zero
/// vector, no heading): every field is checked against that, and the length against the norm
/// of (N, E, D), as the interface description defines it.
#[test]
fn relposned_v1_is_decoded_with_its_own_layout() {
    let data = read("pyubx2/pygpsdata-NAV-ZED-X20P.log");
    let mut v1 = Vec::new();
    let mut fr = Framer::new();
    fr.push(0, &data, &mut |ev, _| {
        if let FramerEvent::Frame(Frame::Ubx(u)) = ev
            && (u.class, u.id) == (0x01, 0x3C)
        {
            v1.push((u.payload.len(), u.payload.to_vec()));
        }
    });
    assert_eq!(v1.len(), 2);
    for (len, payload) in v1 {
        assert_eq!(len, 64);
        let r = nav::decode(0x01, 0x3C, &payload);
        let Ok(UbxMessage::NavRelPosNed(r)) = r else {
            panic!("{r:?}")
        };
        assert_eq!((r.version, r.flags), (1, 0x1));
        assert!(!r.rel_pos_valid());
        let n = r.rel_pos_ned_m();
        let norm = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        assert!((r.length_m() - norm).abs() <= 2e-4);
        assert_eq!(r.heading_deg(), None);
        assert!(r.itow_ms < nav::WEEK_MS);
    }
    let (epochs, d, diags) = decode(&data, 37);
    assert_eq!(d.framer_stats().ubx_frames, 60);
    assert_eq!(d.stats().unsupported_version, 0);
    assert!(diags.is_empty(), "{diags:?}");
    assert_eq!(epochs.len(), 2);
    assert!(
        epochs
            .iter()
            .all(|e| e.fix.has(GnssFix::FLAG_HIGH_PRECISION))
    );
}

#[test]
fn hpposllh_integer_arithmetic_reproduces_the_check_values() {
    let data = read("pyubx2/pygpsdata-NAVHPPOS.log");
    let mut hp = Vec::new();
    Framer::new().push(0, &data, &mut |ev, _| {
        if let FramerEvent::Frame(Frame::Ubx(u)) = ev
            && let Ok(UbxMessage::NavHpPosLlh(h)) = nav::decode(u.class, u.id, u.payload)
        {
            hp.push(h);
        }
    });
    assert_eq!(hp.len(), 2);
    let h = hp[0];
    assert_eq!(h.lat_e9(), 53_337_816_927);
    assert_eq!(h.lon_e9(), -2_056_673_696);
    assert_eq!(h.height_01mm(), 2_817_858);
    assert_eq!(
        h.hmsl_01mm(),
        2_335_227,
        "233.5227 m, not the crate's 233.223"
    );
    assert_eq!(h.h_acc_01mm, 3350);
    assert!((h.hmsl_m() - 233.5227).abs() < 1e-9);
    assert!((h.lat_deg() - 53.337_816_927).abs() < 1e-12);
}

// ---- gpsd oracle ------------------------------------------------------------------------

/// ms since 1970 of gpsd's `"2021-06-10T18:18:55.750Z"`.
fn parse_iso_ms(s: &str) -> i64 {
    let n = |a: usize, b: usize| s[a..b].parse::<i64>().unwrap();
    let days = agriloc_defs::civil::days_from_civil(n(0, 4), n(5, 7), n(8, 10));
    let frac = s[19..].trim_end_matches('Z');
    let ms = if frac.is_empty() {
        0
    } else {
        (frac[1..].parse::<f64>().unwrap() * 10f64.powi(-(frac.len() as i32 - 1)) * 1000.0).round()
            as i64
    };
    days * 86_400_000 + n(11, 13) * 3_600_000 + n(14, 16) * 60_000 + n(17, 19) * 1000 + ms
}

#[test]
fn iso_times_parse() {
    assert_eq!(parse_iso_ms("1970-01-02T00:00:01.250Z"), 86_401_250);
}

#[test]
fn every_gpsd_log_matches_gpsd_tpv_reports() {
    // (log, TPVs gpsd emitted = epochs matched, HPPOSLLH is the reference)
    for (name, matched, hp) in [
        ("gpsd/ublox-neo-m8p.log", 58, false),
        ("gpsd/ublox-neo-m8n.log", 22, false),
        ("gpsd/ublox-zed-f9p-rtk.log", 9, false),
        ("gpsd/ublox-zed-f9p-hp.log", 28, true),
        ("gpsd/ublox-f9p-rtcm.log", 1, false),
    ] {
        let (epochs, _, diags) = decode(&read(name), 37);
        assert!(diags.is_empty(), "{name}: {diags:?}");
        let chk = std::fs::read_to_string(format!("{ROOT}{name}.chk")).unwrap();
        let tpvs: Vec<serde_json::Value> = chk
            .lines()
            .filter(|l| l.starts_with('{'))
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter(|v| v["class"] == "TPV")
            .collect();
        assert_eq!(tpvs.len(), matched, "{name}: TPV count");
        let mut n = 0;
        for t in &tpvs {
            let ms = parse_iso_ms(t["time"].as_str().unwrap());
            let e = epochs
                .iter()
                .find(|e| e.pvt.utc_unix_ms() == Some(ms))
                .unwrap_or_else(|| panic!("{name}: no epoch at {}", t["time"]));
            let f = &e.fix;
            let num = |k: &str| {
                t[k].as_f64()
                    .unwrap_or_else(|| panic!("{name}: {k} missing"))
            };
            assert!(
                (f.lat_deg - num("lat")).abs() <= 1e-9,
                "{name} lat {} {}",
                f.lat_deg,
                num("lat")
            );
            assert!((f.lon_deg - num("lon")).abs() <= 1e-9, "{name} lon");
            assert!((f.height_m - num("altHAE")).abs() <= 1e-3, "{name} altHAE");
            let msl_tol = if hp { 1e-3 } else { 5e-4 };
            assert!((f.hmsl_m - num("altMSL")).abs() <= msl_tol, "{name} altMSL");
            assert!(
                (e.pvt.h_acc_mm as f64 * 1e-3 - num("eph")).abs() <= 1e-3,
                "{name} eph"
            );
            assert!(
                (f.h_acc_m - num("eph")).abs() <= 1e-3,
                "{name} eph vs fix h_acc"
            );
            assert!(
                (e.pvt.g_speed_mmps as f64 * 1e-3 - num("speed")).abs() <= 1e-3,
                "{name} speed"
            );
            let mode = match f.fix_type {
                2 => 2,
                3 | 4 => 3,
                _ => 1,
            };
            assert_eq!(t["mode"].as_u64(), Some(mode), "{name} mode");
            let status = match (f.carr_soln, f.has(GnssFix::FLAG_DIFF_SOLN)) {
                (2, _) => 3,
                (1, _) => 4,
                (_, true) => 2,
                _ => 1,
            };
            assert_eq!(t["status"].as_u64().unwrap_or(1), status, "{name} status");
            assert_eq!(f.has(GnssFix::FLAG_HIGH_PRECISION), hp, "{name}");
            n += 1;
        }
        assert_eq!(n, matched);
        // gpsd emits no TPV for the first epoch (and none for m8n's last).
        assert!(epochs.len() > matched, "{name}");
    }
}
