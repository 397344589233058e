//! Receiver configuration (`agriloc gnss configure rover|base`): what the study did by hand in
//! u-center, as a list of UBX frames, each sent and acknowledged before the next.
//!
//! Frames come from the `ublox` crate's builders where they exist and are right (CFG-PRT,
//! CFG-RATE, CFG-MSG for NAV messages, the MON-VER poll); the rest is hand-framed with the
//! Fletcher checksum: CFG-MSG for NAV-SVIN and RTCM3 output, CFG-DGNSS, CFG-CFG, and CFG-TMODE3
//! — the crate's `CfgTmode3RcvrMode` has DISABLED=1, SURVEY_IN=2, FIXED=4 where the protocol
//! says 0, 1, 2 (its SURVEY_IN would select fixed mode), and it scales latitude by 1e-2 where
//! the protocol has 1e-7 deg.
//!
//! Every step waits for the receiver's ACK-ACK for that class/id; an ACK-NAK or no answer
//! within the timeout stops the run with a plain message naming the step.

use std::time::Duration;

use ublox::UbxPacketRequest;
use ublox::cfg_msg::CfgMsgAllPortsBuilder;
use ublox::cfg_prt::{
    CfgPrtUartBuilder, DataBits, InProtoMask, OutProtoMask, Parity, StopBits, UartMode, UartPortId,
};
use ublox::cfg_rate::{AlignmentToReferenceTime, CfgRateBuilder};
use ublox::mon_ver::MonVer;
use ublox::nav_hp_pos_llh::NavHpPosLlh;
use ublox::nav_other::NavEoe;
use ublox::nav_pvt::proto23::NavPvt;
use ublox::nav_rel_pos_ned::proto23::NavRelPosNed;
use ublox::nav_sat::NavSat;
use ublox::rxm_rtcm::RxmRtcm;

use shm_types::clock::monotonic_ns;

use crate::framer::{Frame, Framer, FramerEvent, write_ubx};
use crate::geodesy::Geodetic;
use crate::nav::{self, MsgName, UbxMessage};
use crate::serial::{ByteLink, ReadOutcome};

/// Output rates per port: DDC (I2C), UART1, UART2, USB, SPI, reserved. On UART1 and USB, so the
/// receiver talks on whichever connects it to the computer (the default, `--port uart1`).
pub const PORT_RATES: [u8; 6] = [0, 1, 0, 1, 0, 0];

/// The receiver port the host is connected to, which `configure` sets up (CFG-PRT portID).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Port {
    #[default]
    Uart1,
    Uart2,
    Usb,
}

impl Port {
    /// CFG-PRT portID: 1 = UART1, 2 = UART2, 3 = USB.
    pub fn id(self) -> u8 {
        match self {
            Port::Uart1 => 1,
            Port::Uart2 => 2,
            Port::Usb => 3,
        }
    }

    /// Index in CFG-MSG's six rates [DDC, UART1, UART2, USB, SPI, reserved] (equal to the
    /// portID for these three ports).
    pub fn rate_index(self) -> usize {
        match self {
            Port::Uart1 => 1,
            Port::Uart2 => 2,
            Port::Usb => 3,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Port::Uart1 => "UART1",
            Port::Uart2 => "UART2",
            Port::Usb => "USB",
        }
    }

    /// USB has no baud rate (CFG-PRT's USB layout has no mode/baudRate).
    pub fn has_baud(self) -> bool {
        self != Port::Usb
    }
}

/// CFG-MSG rates for messages enabled by `configure`: on the configured port and on USB, as
/// [`PORT_RATES`] does for UART1 (so `--port usb` is USB only, `--port uart2` UART2 + USB).
pub fn port_rates(port: Port) -> [u8; 6] {
    let mut r = [0u8; 6];
    r[port.rate_index()] = 1;
    r[Port::Usb.rate_index()] = 1;
    r
}

/// "UART1+USB", "UART2+USB" or "USB": where [`port_rates`] sends the output.
fn rates_name(port: Port) -> String {
    if port == Port::Usb {
        "USB".into()
    } else {
        format!("{}+USB", port.name())
    }
}

/// What a step waits for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Expect {
    /// ACK-ACK for this class/id (ACK-NAK = refused).
    Ack { class: u8, id: u8 },
    /// A MON-VER answer.
    MonVer,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Step {
    pub name: String,
    pub frame: Vec<u8>,
    pub expect: Expect,
    /// Switch the host port to this baud rate after sending (CFG-PRT changing the rate of this
    /// UART, the one the host is on).
    pub switch_baud: Option<(Port, u32)>,
}

impl Step {
    fn ack(name: impl Into<String>, frame: &[u8]) -> Self {
        let (class, id) = (frame[2], frame[3]);
        Self {
            name: name.into(),
            frame: frame.to_vec(),
            expect: Expect::Ack { class, id },
            switch_baud: None,
        }
    }
}

fn hand_framed(class: u8, id: u8, payload: &[u8]) -> Vec<u8> {
    let mut out = vec![0u8; payload.len() + 8];
    let n = write_ubx(&mut out, class, id, payload).unwrap_or(0);
    out.truncate(n);
    out
}

/// CFG-PRT for UART1: 8N1 at `baud`, with the given protocol masks.
pub fn cfg_prt_uart1(baud: u32, in_proto: InProtoMask, out_proto: OutProtoMask) -> Vec<u8> {
    cfg_prt(Port::Uart1, baud, in_proto, out_proto)
}

/// CFG-PRT for `port` with the given protocol masks: a UART at 8N1 and `baud`; USB in its own
/// layout (no mode/baudRate: `baud` is not used), hand-framed as the crate has only the UART one.
pub fn cfg_prt(port: Port, baud: u32, in_proto: InProtoMask, out_proto: OutProtoMask) -> Vec<u8> {
    let portid = match port {
        Port::Uart1 => UartPortId::Uart1,
        Port::Uart2 => UartPortId::Uart2,
        Port::Usb => return cfg_prt_usb(in_proto, out_proto),
    };
    CfgPrtUartBuilder {
        portid,
        reserved0: 0,
        tx_ready: 0,
        mode: UartMode::new(DataBits::Eight, Parity::None, StopBits::One),
        baud_rate: baud,
        in_proto_mask: in_proto,
        out_proto_mask: out_proto,
        flags: 0,
        reserved5: 0,
    }
    .into_packet_bytes()
    .to_vec()
}

/// CFG-PRT for USB (portID 3): portID, reserved1, txReady u16, reserved2 u32, reserved3 u32,
/// inProtoMask u16, outProtoMask u16, reserved4 u16, reserved5 u16 (20 bytes).
pub fn cfg_prt_usb(in_proto: InProtoMask, out_proto: OutProtoMask) -> Vec<u8> {
    let mut p = [0u8; 20];
    p[0] = Port::Usb.id();
    p[12..14].copy_from_slice(&in_proto.bits().to_le_bytes());
    p[14..16].copy_from_slice(&out_proto.bits().to_le_bytes());
    hand_framed(0x06, 0x00, &p)
}

/// CFG-RATE: measurement period, one solution per measurement, aligned to GPS time.
pub fn cfg_rate(period_ms: u16) -> Vec<u8> {
    CfgRateBuilder {
        measure_rate_ms: period_ms,
        nav_rate: 1,
        time_ref: AlignmentToReferenceTime::Gps,
    }
    .into_packet_bytes()
    .to_vec()
}

/// CFG-MSG (all ports) for any class/id, hand-framed.
pub fn cfg_msg(class: u8, id: u8, rates: [u8; 6]) -> Vec<u8> {
    let mut p = [0u8; 8];
    p[0] = class;
    p[1] = id;
    p[2..].copy_from_slice(&rates);
    hand_framed(0x06, 0x01, &p)
}

/// CFG-DGNSS: 2 = RTK float only, 3 = RTK fixed allowed.
pub fn cfg_dgnss(mode: u8) -> Vec<u8> {
    hand_framed(0x06, 0x70, &[mode, 0, 0, 0])
}

/// CFG-CFG: save the whole current configuration to BBR, flash, EEPROM and SPI flash.
pub fn cfg_save() -> Vec<u8> {
    let mut p = [0u8; 13];
    p[4..8].copy_from_slice(&0x0000_FFFFu32.to_le_bytes());
    p[12] = 0x17;
    hand_framed(0x06, 0x09, &p)
}

/// How the base station knows its position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BaseMode {
    /// Survey-in: at least `min_duration_s`, until the mean position's 3-D accuracy is below
    /// `accuracy_limit_m` (the study used 1 m).
    SurveyIn {
        min_duration_s: u32,
        accuracy_limit_m: f64,
    },
    /// A known antenna position with its 3-D accuracy.
    Fixed { position: Geodetic, accuracy_m: f64 },
}

/// CFG-TMODE3 (40 bytes), hand-framed (see the module notes for the crate's defects).
pub fn cfg_tmode3(mode: BaseMode) -> Vec<u8> {
    let mut p = [0u8; 40];
    let put_i32 =
        |p: &mut [u8; 40], o: usize, v: i32| p[o..o + 4].copy_from_slice(&v.to_le_bytes());
    let put_u32 =
        |p: &mut [u8; 40], o: usize, v: u32| p[o..o + 4].copy_from_slice(&v.to_le_bytes());
    let to_01mm = |m: f64| (m * 1e4).round().clamp(0.0, u32::MAX as f64) as u32;
    match mode {
        BaseMode::SurveyIn {
            min_duration_s,
            accuracy_limit_m,
        } => {
            p[2..4].copy_from_slice(&1u16.to_le_bytes()); // mode 1 = survey-in
            put_u32(&mut p, 24, min_duration_s);
            put_u32(&mut p, 28, to_01mm(accuracy_limit_m));
        }
        BaseMode::Fixed {
            position,
            accuracy_m,
        } => {
            p[2..4].copy_from_slice(&(2u16 | 1 << 8).to_le_bytes()); // mode 2 = fixed, LLA
            let split = |v: i64, k: i64| {
                let (q, r) = (v.div_euclid(k), v.rem_euclid(k));
                if 2 * r >= k { (q + 1, r - k) } else { (q, r) }
            };
            let (lat, lat_hp) = split((position.lat_deg * 1e9).round() as i64, 100);
            let (lon, lon_hp) = split((position.lon_deg * 1e9).round() as i64, 100);
            let (alt, alt_hp) = split((position.height_m * 1e4).round() as i64, 100);
            put_i32(&mut p, 4, lat as i32);
            put_i32(&mut p, 8, lon as i32);
            put_i32(&mut p, 12, alt as i32);
            p[16] = lat_hp as i8 as u8;
            p[17] = lon_hp as i8 as u8;
            p[18] = alt_hp as i8 as u8;
            put_u32(&mut p, 20, to_01mm(accuracy_m));
        }
    }
    hand_framed(0x06, 0x71, &p)
}

fn mon_ver_step() -> Step {
    Step {
        name: "MON-VER poll (is a u-blox receiver answering?)".into(),
        frame: UbxPacketRequest::request_for::<MonVer>()
            .into_packet_bytes()
            .to_vec(),
        expect: Expect::MonVer,
        switch_baud: None,
    }
}

/// CFG-PRT for `port`; `protocols` names the masks ("in UBX, out UBX+RTCM3"). A UART whose rate
/// changes switches the host too; USB has no rate (asking to change it is an error).
fn prt_step(
    port: Port,
    protocols: &str,
    current_baud: u32,
    baud: u32,
    in_proto: InProtoMask,
    out_proto: OutProtoMask,
) -> Result<Step, String> {
    if !port.has_baud() {
        if baud != current_baud {
            return Err("USB has no baud rate: a rate change applies to UART1 or UART2".into());
        }
        return Ok(Step::ack(
            format!("CFG-PRT USB, {protocols}"),
            &cfg_prt_usb(in_proto, out_proto),
        ));
    }
    let mut s = Step::ack(
        format!("CFG-PRT {} {baud} Bd, {protocols}", port.name()),
        &cfg_prt(port, baud, in_proto, out_proto),
    );
    if baud != current_baud {
        s.switch_baud = Some((port, baud));
    }
    Ok(s)
}

/// Rover options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoverOptions {
    /// The receiver port the host is on, which is configured (and gets the output).
    pub port: Port,
    /// The rate the port runs at now (a UART's; ignored for USB, which must keep it = `baud`).
    pub current_baud: u32,
    /// The rate to set (CFG-PRT).
    pub baud: u32,
    /// Navigation rate: 5 Hz is the M8P's RTK maximum with two constellations (8 GPS-only).
    pub rate_hz: f64,
    pub save: bool,
}

/// Rover: the port (UART1 by default) UBX + RTCM3 in, UBX out; NAV-PVT + HPPOSLLH + RELPOSNED + SAT + EOE and
/// RXM-RTCM; RTK fixed allowed; nav rate; save.
pub fn rover_steps(o: &RoverOptions) -> Result<Vec<Step>, String> {
    if !(o.rate_hz.is_finite() && o.rate_hz > 0.0 && o.rate_hz <= 8.0) {
        return Err(format!(
            "rate {} Hz: the NEO-M8P rover runs at most 8 Hz (5 Hz with two constellations)",
            o.rate_hz
        ));
    }
    let period_ms = (1000.0 / o.rate_hz).round() as u16;
    let rates = port_rates(o.port);
    let on = rates_name(o.port);
    let rate = |name: &str, frame: [u8; 16]| Step::ack(format!("CFG-MSG {name} on {on}"), &frame);
    let mut steps = vec![
        mon_ver_step(),
        prt_step(
            o.port,
            "in UBX+RTCM3, out UBX",
            o.current_baud,
            o.baud,
            InProtoMask::UBLOX | InProtoMask::RTCM3,
            OutProtoMask::UBLOX,
        )?,
        Step::ack(
            format!("CFG-RATE {period_ms} ms ({} Hz)", o.rate_hz),
            &cfg_rate(period_ms),
        ),
        rate(
            "NAV-PVT",
            CfgMsgAllPortsBuilder::set_rate_for::<NavPvt>(rates).into_packet_bytes(),
        ),
        rate(
            "NAV-HPPOSLLH",
            CfgMsgAllPortsBuilder::set_rate_for::<NavHpPosLlh>(rates).into_packet_bytes(),
        ),
        rate(
            "NAV-RELPOSNED",
            CfgMsgAllPortsBuilder::set_rate_for::<NavRelPosNed>(rates).into_packet_bytes(),
        ),
        rate(
            "NAV-SAT",
            CfgMsgAllPortsBuilder::set_rate_for::<NavSat>(rates).into_packet_bytes(),
        ),
        rate(
            "NAV-EOE",
            CfgMsgAllPortsBuilder::set_rate_for::<NavEoe>(rates).into_packet_bytes(),
        ),
        rate(
            "RXM-RTCM",
            CfgMsgAllPortsBuilder::set_rate_for::<RxmRtcm>(rates).into_packet_bytes(),
        ),
        Step::ack("CFG-DGNSS RTK fixed allowed (mode 3)", &cfg_dgnss(3)),
    ];
    if o.save {
        steps.push(Step::ack("CFG-CFG save to flash", &cfg_save()));
    }
    Ok(steps)
}

/// Base options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaseOptions {
    /// As in [`RoverOptions`].
    pub port: Port,
    pub current_baud: u32,
    pub baud: u32,
    pub mode: BaseMode,
    pub save: bool,
}

/// RTCM3 messages of a static base: ARP, GPS MSM7, GLONASS MSM7, GLONASS biases (1 Hz).
pub const BASE_RTCM3: [(u16, u8); 4] = [(1005, 0x05), (1077, 0x4D), (1087, 0x57), (1230, 0xE6)];

/// Base: the port (UART1 by default) UBX in, UBX + RTCM3 out; 1 Hz; survey-in or fixed position; RTCM3
/// 1005/1077/1087/1230 and NAV-SVIN (progress) + NAV-PVT out; save.
pub fn base_steps(o: &BaseOptions) -> Result<Vec<Step>, String> {
    match o.mode {
        BaseMode::SurveyIn {
            min_duration_s,
            accuracy_limit_m,
        } => {
            if min_duration_s == 0 || !(accuracy_limit_m.is_finite() && accuracy_limit_m > 0.0) {
                return Err(
                    "survey-in needs a minimum duration > 0 s and an accuracy limit > 0 m".into(),
                );
            }
        }
        BaseMode::Fixed {
            position,
            accuracy_m,
        } => {
            if !(position.is_valid() && accuracy_m.is_finite() && accuracy_m > 0.0) {
                return Err(
                    "fixed base position: lat/lon/height must be valid and the accuracy > 0 m"
                        .into(),
                );
            }
        }
    }
    let mode_name = match o.mode {
        BaseMode::SurveyIn {
            min_duration_s,
            accuracy_limit_m,
        } => {
            format!("CFG-TMODE3 survey-in (min {min_duration_s} s, limit {accuracy_limit_m} m)")
        }
        BaseMode::Fixed {
            position,
            accuracy_m,
        } => format!(
            "CFG-TMODE3 fixed {:.9}, {:.9}, {:.4} m (accuracy {accuracy_m} m)",
            position.lat_deg, position.lon_deg, position.height_m
        ),
    };
    let (rates, on) = (port_rates(o.port), rates_name(o.port));
    let mut steps = vec![
        mon_ver_step(),
        prt_step(
            o.port,
            "in UBX, out UBX+RTCM3",
            o.current_baud,
            o.baud,
            InProtoMask::UBLOX,
            OutProtoMask::UBLOX | OutProtoMask::RTCM3,
        )?,
        Step::ack("CFG-RATE 1000 ms (1 Hz)", &cfg_rate(1000)),
        Step::ack(mode_name, &cfg_tmode3(o.mode)),
    ];
    for (number, id) in BASE_RTCM3 {
        steps.push(Step::ack(
            format!("CFG-MSG RTCM3 {number} on {on}"),
            &cfg_msg(0xF5, id, rates),
        ));
    }
    steps.push(Step::ack(
        format!("CFG-MSG NAV-SVIN on {on}"),
        &cfg_msg(nav::CLASS_NAV, nav::ID_NAV_SVIN, rates),
    ));
    steps.push(Step::ack(
        format!("CFG-MSG NAV-PVT on {on}"),
        &CfgMsgAllPortsBuilder::set_rate_for::<NavPvt>(rates).into_packet_bytes(),
    ));
    if o.save {
        steps.push(Step::ack("CFG-CFG save to flash", &cfg_save()));
    }
    Ok(steps)
}

/// What the receiver answered.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Answer {
    Ack,
    /// MON-VER: software, hardware, extensions.
    Version(String),
    /// A baud-rate change whose ACK was lost in the switch, confirmed by polling CFG-PRT at the
    /// new rate (what the receiver now reports).
    Verified(String),
}

/// CFG-PRT poll for UART1 (the receiver answers with that port's configuration).
pub fn cfg_prt_poll_uart1() -> Vec<u8> {
    cfg_prt_poll(Port::Uart1)
}

/// CFG-PRT poll for `port` (the receiver answers with that port's configuration).
pub fn cfg_prt_poll(port: Port) -> Vec<u8> {
    hand_framed(0x06, 0x00, &[port.id()])
}

/// Recognises a frame (class, id, payload) as a step's answer or its refusal.
type Matcher<'a> = dyn FnMut(u8, u8, &[u8]) -> Option<Result<Answer, String>> + 'a;

/// Reads until `matcher` recognises a frame (its answer or refusal) or `timeout` passes
/// (`Ok(None)`); a lost link is an error.
fn wait_answer(
    link: &mut dyn ByteLink,
    framer: &mut Framer,
    timeout: Duration,
    label: &str,
    matcher: &mut Matcher<'_>,
) -> Result<Option<Answer>, String> {
    let mut buf = [0u8; 1024];
    let timeout_ns = u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX);
    let deadline = monotonic_ns().saturating_add(timeout_ns);
    loop {
        if monotonic_ns() > deadline {
            return Ok(None);
        }
        match link.read_chunk(&mut buf) {
            ReadOutcome::Data(n) => {
                let mut answer = None;
                framer.push(0, &buf[..n.min(buf.len())], &mut |ev, _| {
                    let FramerEvent::Frame(Frame::Ubx(u)) = ev else {
                        return;
                    };
                    if answer.is_none() {
                        answer = matcher(u.class, u.id, u.payload);
                    }
                });
                if let Some(a) = answer {
                    return a.map(Some);
                }
            }
            ReadOutcome::Idle | ReadOutcome::Reopened => {}
            ReadOutcome::Lost(m) => return Err(format!("{label}: {m}")),
        }
    }
}

/// Sends each step and waits up to `timeout` for its answer; `progress` is told each result.
/// Stops at the first NAK, timeout or I/O error with a message naming the step.
///
/// A step that changes the baud rate switches the host side right after its frame is written;
/// its ACK may then be lost or garbled (the receiver changes rate around it), so a missing ACK
/// on that one step is checked instead by polling CFG-PRT at the new rate.
pub fn run_steps(
    link: &mut dyn ByteLink,
    steps: &[Step],
    timeout: Duration,
    progress: &mut dyn FnMut(usize, &Step, &Answer),
) -> Result<(), String> {
    let mut framer = Framer::new();
    for (i, step) in steps.iter().enumerate() {
        let label = format!("step {}/{} {}", i + 1, steps.len(), step.name);
        link.write_all(&step.frame)
            .map_err(|e| format!("{label}: {e}"))?;
        if let Some((_, b)) = step.switch_baud {
            link.set_baud(b).map_err(|e| format!("{label}: {e}"))?;
        }
        let expect = step.expect;
        let answer = wait_answer(
            link,
            &mut framer,
            timeout,
            &label,
            &mut |class, id, payload| match (nav::decode(class, id, payload), expect) {
                (Ok(UbxMessage::AckAck { class, id }), Expect::Ack { class: c, id: d })
                    if (class, id) == (c, d) =>
                {
                    Some(Ok(Answer::Ack))
                }
                (Ok(UbxMessage::AckNak { class, id }), Expect::Ack { class: c, id: d })
                    if (class, id) == (c, d) =>
                {
                    Some(Err(format!(
                        "{label}: the receiver answered ACK-NAK: it refused {} (unsupported on this firmware, or a NEO-M8P-0 that cannot be a base?)",
                        MsgName(class, id)
                    )))
                }
                (Ok(UbxMessage::MonVer(v)), Expect::MonVer) => {
                    let mut s = format!("{} / {}", v.software, v.hardware);
                    for e in v.extensions() {
                        s.push_str(" / ");
                        s.push_str(e);
                    }
                    Some(Ok(Answer::Version(s)))
                }
                _ => None,
            },
        )?;
        let answer = match (answer, step.switch_baud) {
            (Some(a), _) => a,
            (None, Some((port, baud))) => {
                // What arrived around the switch is garbage that may hold a false frame start
                // (a long false length would swallow the next answers): drop it.
                framer = Framer::new();
                verify_baud(link, port, baud, timeout, &label)?
            }
            (None, None) => {
                return Err(format!(
                    "{label}: no answer within {} ms (receiver not connected, wrong baud rate, or not a u-blox receiver)",
                    timeout.as_millis()
                ));
            }
        };
        progress(i, step, &answer);
    }
    Ok(())
}

/// After a rate change without its ACK: poll CFG-PRT at the new rate; the receiver must answer
/// there, reporting that rate.
fn verify_baud(
    link: &mut dyn ByteLink,
    port: Port,
    baud: u32,
    timeout: Duration,
    label: &str,
) -> Result<Answer, String> {
    // Bytes garbled by the switch may hold a false frame start: begin afresh.
    let mut framer = Framer::new();
    link.write_all(&cfg_prt_poll(port))
        .map_err(|e| format!("{label}: CFG-PRT poll: {e}"))?;
    let got = wait_answer(link, &mut framer, timeout, label, &mut |class, id, p| {
        // The answer is the port's 20-byte UART configuration: baudRate at offset 8.
        ((class, id) == (0x06, 0x00) && p.len() == 20 && p[0] == port.id()).then(|| {
            Ok(Answer::Verified(
                u32::from_le_bytes([p[8], p[9], p[10], p[11]]).to_string(),
            ))
        })
    })?;
    let name = port.name();
    match got {
        Some(Answer::Verified(b)) if b == baud.to_string() => Ok(Answer::Verified(format!(
            "no ACK across the rate change; a CFG-PRT poll at {baud} Bd confirms {name} runs at {baud} Bd"
        ))),
        Some(Answer::Verified(b)) => Err(format!(
            "{label}: after the rate change the receiver reports {name} at {b} Bd, not {baud} Bd"
        )),
        _ => Err(format!(
            "{label}: no ACK, and no answer at {baud} Bd to a CFG-PRT poll within {} ms (the receiver did not switch, or the host is not on its {name})",
            timeout.as_millis()
        )),
    }
}

/// Wait this long without a NAV-SVIN before polling for one.
const SVIN_POLL_AFTER_NS: u64 = 1_500_000_000;

/// After a survey-in base is configured: reads NAV-SVIN (the base steps enable it at 1 Hz; it
/// is also polled at the start and whenever none came for 1.5 s) and reports each one to
/// `progress`, until the survey is valid (returned) or `timeout` passes (an error quoting the
/// last report). Convergence to the study's 1 m takes minutes, hence a live view.
pub fn wait_survey(
    link: &mut dyn ByteLink,
    timeout: Duration,
    progress: &mut dyn FnMut(&nav::NavSvin),
) -> Result<nav::NavSvin, String> {
    let poll = hand_framed(nav::CLASS_NAV, nav::ID_NAV_SVIN, &[]);
    let mut framer = Framer::new();
    let mut buf = [0u8; 1024];
    let start = monotonic_ns();
    let deadline = start.saturating_add(u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX));
    let mut last: Option<nav::NavSvin> = None;
    let mut last_heard_ns = 0u64;
    let mut polled_ns: Option<u64> = None;
    loop {
        let now = monotonic_ns();
        if now > deadline {
            return Err(match last {
                Some(sv) => format!(
                    "survey-in not valid after {} s (last NAV-SVIN: {})",
                    timeout.as_secs(),
                    sv.progress_line()
                ),
                None => format!(
                    "no NAV-SVIN within {} s (is this receiver a base configured for survey-in?)",
                    timeout.as_secs()
                ),
            });
        }
        let quiet_since = polled_ns.map_or(0, |p| p.max(last_heard_ns));
        if polled_ns.is_none() || now.saturating_sub(quiet_since) > SVIN_POLL_AFTER_NS {
            link.write_all(&poll)
                .map_err(|e| format!("NAV-SVIN poll: {e}"))?;
            polled_ns = Some(now);
        }
        match link.read_chunk(&mut buf) {
            ReadOutcome::Data(n) => {
                let mut done = None;
                framer.push(0, &buf[..n.min(buf.len())], &mut |ev, _| {
                    let FramerEvent::Frame(Frame::Ubx(u)) = ev else {
                        return;
                    };
                    if let Ok(UbxMessage::NavSvin(sv)) = nav::decode(u.class, u.id, u.payload) {
                        // A poll's answer and the periodic output can carry the same epoch.
                        if last.is_none_or(|l| l.itow_ms != sv.itow_ms) {
                            progress(&sv);
                        }
                        last = Some(sv);
                        if sv.valid && done.is_none() {
                            done = Some(sv);
                        }
                    }
                });
                if last.is_some() {
                    last_heard_ns = monotonic_ns();
                }
                if let Some(sv) = done {
                    return Ok(sv);
                }
            }
            ReadOutcome::Idle | ReadOutcome::Reopened => {}
            ReadOutcome::Lost(m) => return Err(format!("waiting for the survey-in: {m}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::framer::ubx_checksum;

    fn hex(s: &str) -> Vec<u8> {
        s.split_whitespace()
            .map(|b| u8::from_str_radix(b, 16).unwrap())
            .collect()
    }

    #[test]
    fn frames_match_the_verified_bytes() {
        assert_eq!(
            cfg_rate(200),
            hex("B5 62 06 08 06 00 C8 00 01 00 01 00 DE 6A")
        );
        assert_eq!(
            cfg_rate(125),
            hex("B5 62 06 08 06 00 7D 00 01 00 01 00 93 A8")
        );
        assert_eq!(
            CfgMsgAllPortsBuilder::set_rate_for::<NavPvt>(PORT_RATES)
                .into_packet_bytes()
                .to_vec(),
            hex("B5 62 06 01 08 00 01 07 00 01 00 01 00 00 19 E4")
        );
        assert_eq!(
            cfg_msg(0x01, 0x14, [0, 1, 0, 0, 0, 0]),
            hex("B5 62 06 01 08 00 01 14 00 01 00 00 00 00 25 3C")
        );
        assert_eq!(
            cfg_msg(0x01, 0x61, [0, 1, 0, 0, 0, 0]),
            hex("B5 62 06 01 08 00 01 61 00 01 00 00 00 00 72 57")
        );
        assert_eq!(
            cfg_prt_uart1(
                115_200,
                InProtoMask::UBLOX | InProtoMask::RTCM,
                OutProtoMask::UBLOX
            ),
            hex(
                "B5 62 06 00 14 00 01 00 00 00 C0 08 00 00 00 C2 01 00 05 00 01 00 00 00 00 00 AC 62"
            )
        );
        assert_eq!(
            cfg_save(),
            hex("B5 62 06 09 0D 00 00 00 00 00 FF FF 00 00 00 00 00 00 17 31 BF")
        );
        assert_eq!(cfg_dgnss(3), hex("B5 62 06 70 04 00 03 00 00 00 7D 64"));
        assert_eq!(cfg_prt_poll_uart1(), hex("B5 62 06 00 01 00 01 08 22"));
        assert_eq!(
            UbxPacketRequest::request_for::<MonVer>()
                .into_packet_bytes()
                .to_vec(),
            hex("B5 62 0A 04 00 00 0E 34")
        );
    }

    /// The other ports' frames, from the M8 receiver description's CFG-PRT layouts (UART:
    /// portID, reserved, txReady, mode 0x08C0 = 8N1, baudRate, inProtoMask, outProtoMask, flags,
    /// reserved; USB portID 3: portID, reserved, txReady, two reserved u32, inProtoMask,
    /// outProtoMask, two reserved u16) and CFG-MSG's rates [DDC, UART1, UART2, USB, SPI, -], with
    /// checksums computed by a separate Python script (Fletcher-8 over class..payload), not by
    /// this crate.
    #[test]
    fn uart2_and_usb_frames_match_the_spec_bytes() {
        let rtcm_in = InProtoMask::UBLOX | InProtoMask::RTCM3;
        assert_eq!(
            cfg_prt(Port::Usb, 115_200, rtcm_in, OutProtoMask::UBLOX),
            hex(
                "B5 62 06 00 14 00 03 00 00 00 00 00 00 00 00 00 00 00 21 00 01 00 00 00 00 00 3F 92"
            ),
            "USB: no mode, no baud rate"
        );
        assert_eq!(
            cfg_prt_usb(
                InProtoMask::UBLOX,
                OutProtoMask::UBLOX | OutProtoMask::RTCM3
            ),
            hex(
                "B5 62 06 00 14 00 03 00 00 00 00 00 00 00 00 00 00 00 01 00 21 00 00 00 00 00 3F 52"
            )
        );
        assert_eq!(
            cfg_prt(Port::Uart2, 115_200, rtcm_in, OutProtoMask::UBLOX),
            hex(
                "B5 62 06 00 14 00 02 00 00 00 C0 08 00 00 00 C2 01 00 21 00 01 00 00 00 00 00 C9 56"
            )
        );
        assert_eq!(cfg_prt_poll(Port::Uart2), hex("B5 62 06 00 01 00 02 09 23"));
        assert_eq!(cfg_prt_poll(Port::Usb), hex("B5 62 06 00 01 00 03 0A 24"));
        assert_eq!(port_rates(Port::Uart1), PORT_RATES);
        assert_eq!(port_rates(Port::Uart2), [0, 0, 1, 1, 0, 0]);
        assert_eq!(port_rates(Port::Usb), [0, 0, 0, 1, 0, 0]);
        assert_eq!(
            CfgMsgAllPortsBuilder::set_rate_for::<NavPvt>(port_rates(Port::Usb))
                .into_packet_bytes()
                .to_vec(),
            hex("B5 62 06 01 08 00 01 07 00 00 00 01 00 00 18 DF"),
            "NAV-PVT on USB only"
        );
        assert_eq!(
            cfg_msg(0x01, 0x07, port_rates(Port::Uart2)),
            hex("B5 62 06 01 08 00 01 07 00 00 01 01 00 00 19 E3"),
            "NAV-PVT on UART2 + USB"
        );
        assert_eq!(
            cfg_msg(0xF5, 0x05, port_rates(Port::Uart2)),
            hex("B5 62 06 01 08 00 F5 05 00 00 01 01 00 00 0B 75"),
            "RTCM3 1005 on UART2 + USB"
        );
    }

    #[test]
    fn usb_steps_have_no_baud_switch_and_refuse_a_rate_change() {
        let usb = |current_baud, baud| RoverOptions {
            port: Port::Usb,
            current_baud,
            baud,
            rate_hz: 5.0,
            save: false,
        };
        let r = rover_steps(&usb(9600, 9600)).unwrap();
        assert_eq!(r[1].name, "CFG-PRT USB, in UBX+RTCM3, out UBX");
        assert_eq!(r[1].switch_baud, None);
        assert_eq!(
            r[1].frame,
            cfg_prt_usb(InProtoMask::UBLOX | InProtoMask::RTCM3, OutProtoMask::UBLOX)
        );
        assert_eq!(r[3].name, "CFG-MSG NAV-PVT on USB");
        assert_eq!(r[3].frame[6..14], [0x01, 0x07, 0, 0, 0, 1, 0, 0]);
        let e = rover_steps(&usb(9600, 115_200)).unwrap_err();
        assert!(e.starts_with("USB has no baud rate"), "{e}");
        let b = base_steps(&BaseOptions {
            port: Port::Uart2,
            current_baud: 9600,
            baud: 9600,
            mode: BaseMode::SurveyIn {
                min_duration_s: 60,
                accuracy_limit_m: 1.0,
            },
            save: false,
        })
        .unwrap();
        assert_eq!(b[1].name, "CFG-PRT UART2 9600 Bd, in UBX, out UBX+RTCM3");
        assert_eq!(b[1].frame[6], 2, "portID 2");
        assert_eq!(b[4].name, "CFG-MSG RTCM3 1005 on UART2+USB");
        assert_eq!(b[4].frame, cfg_msg(0xF5, 0x05, [0, 0, 1, 1, 0, 0]));
    }

    /// The crate's CFG-TMODE3 mode values are wrong (its SURVEY_IN = 2 = fixed mode): ours
    /// writes the protocol's 1 (survey-in) and 2 (fixed, with the LLA flag) in the X2 field.
    #[test]
    fn defect_tmode3_mode_values_are_hand_framed_correctly() {
        use ublox::cfg_tmode3::CfgTmode3RcvrMode;
        assert_eq!(
            CfgTmode3RcvrMode::SURVEY_IN.bits(),
            2,
            "crate defect still present"
        );
        let f = cfg_tmode3(BaseMode::SurveyIn {
            min_duration_s: 300,
            accuracy_limit_m: 1.0,
        });
        assert_eq!(f.len(), 48);
        let p = &f[6..46];
        assert_eq!(u16::from_le_bytes([p[2], p[3]]), 1, "survey-in");
        assert_eq!(u32::from_le_bytes(p[24..28].try_into().unwrap()), 300);
        assert_eq!(
            u32::from_le_bytes(p[28..32].try_into().unwrap()),
            10_000,
            "1 m in 0.1 mm"
        );
        assert_eq!(ubx_checksum(&f[2..46]), (f[46], f[47]));
        let f = cfg_tmode3(BaseMode::Fixed {
            position: Geodetic::new(48.402_315_123, -11.739_812_987, 486.123_45),
            accuracy_m: 0.02,
        });
        let p = &f[6..46];
        assert_eq!(u16::from_le_bytes([p[2], p[3]]), 0x0102, "fixed + LLA");
        let lat = i32::from_le_bytes(p[4..8].try_into().unwrap()) as i64 * 100 + p[16] as i8 as i64;
        let lon =
            i32::from_le_bytes(p[8..12].try_into().unwrap()) as i64 * 100 + p[17] as i8 as i64;
        let alt =
            i32::from_le_bytes(p[12..16].try_into().unwrap()) as i64 * 100 + p[18] as i8 as i64;
        assert_eq!(
            (lat, lon, alt),
            (48_402_315_123, -11_739_812_987, 4_861_235)
        );
        assert_eq!(u32::from_le_bytes(p[20..24].try_into().unwrap()), 200);
    }

    #[test]
    fn step_lists() {
        let r = rover_steps(&RoverOptions {
            port: Port::Uart1,
            current_baud: 9600,
            baud: 115_200,
            rate_hz: 5.0,
            save: true,
        })
        .unwrap();
        assert_eq!(r.len(), 11);
        assert_eq!(r[1].switch_baud, Some((Port::Uart1, 115_200)));
        assert_eq!(r[2].frame, cfg_rate(200));
        assert!(
            rover_steps(&RoverOptions {
                port: Port::Uart1,
                current_baud: 9600,
                baud: 9600,
                rate_hz: 10.0,
                save: true
            })
            .is_err()
        );
        let b = base_steps(&BaseOptions {
            port: Port::Uart1,
            current_baud: 115_200,
            baud: 115_200,
            mode: BaseMode::SurveyIn {
                min_duration_s: 60,
                accuracy_limit_m: 1.0,
            },
            save: false,
        })
        .unwrap();
        assert_eq!(b.len(), 10);
        assert_eq!(b[4].frame, cfg_msg(0xF5, 0x05, PORT_RATES));
    }

    /// A receiver behind a UART whose two ends must agree on the rate: bytes sent at a rate
    /// the other end does not use arrive garbled. It ACKs CFG-PRT at the old rate, then
    /// switches (if `switches`), so the host, already at the new rate, sees garbage.
    struct UartReceiver {
        host_baud: u32,
        rx_baud: u32,
        switches: bool,
        ack_after_switch: bool,
        pending: std::collections::VecDeque<(u32, Vec<u8>)>,
        log: Vec<String>,
    }

    impl UartReceiver {
        fn new(baud: u32, switches: bool) -> Self {
            Self {
                host_baud: baud,
                rx_baud: baud,
                switches,
                ack_after_switch: false,
                pending: Default::default(),
                log: Vec::new(),
            }
        }
    }

    impl ByteLink for UartReceiver {
        fn read_chunk(&mut self, buf: &mut [u8]) -> ReadOutcome {
            let Some((baud, mut bytes)) = self.pending.pop_front() else {
                std::thread::sleep(Duration::from_millis(1));
                return ReadOutcome::Idle;
            };
            if baud != self.host_baud {
                // A rate mismatch: framing errors and wrong bits, not the frame.
                bytes = bytes.iter().map(|b| b.rotate_left(3) ^ 0x5A).collect();
                bytes.splice(0..0, [0xB5, 0x62, 0x06, 0x00, 0xFF, 0x07]); // a false header
            }
            buf[..bytes.len()].copy_from_slice(&bytes);
            ReadOutcome::Data(bytes.len())
        }
        fn write_all(&mut self, f: &[u8]) -> Result<(), String> {
            let (class, id, len) = (f[2], f[3], u16::from_le_bytes([f[4], f[5]]));
            self.log
                .push(format!("write {class:02X}-{id:02X} at {}", self.host_baud));
            if self.host_baud != self.rx_baud {
                return Ok(()); // the receiver cannot read it
            }
            let mut out = [0u8; 64];
            match (class, id, len) {
                (0x06, 0x00, 20) => {
                    let n = write_ubx(&mut out, 0x05, 0x01, &[class, id]).unwrap();
                    let new_baud = u32::from_le_bytes(f[14..18].try_into().unwrap());
                    if self.ack_after_switch {
                        self.rx_baud = new_baud;
                    }
                    self.pending.push_back((self.rx_baud, out[..n].to_vec()));
                    if self.switches {
                        self.rx_baud = new_baud;
                    }
                }
                (0x06, 0x00, 1) => {
                    let port = [Port::Uart1, Port::Uart2, Port::Usb][usize::from(f[6]) - 1];
                    let prt = cfg_prt(port, self.rx_baud, InProtoMask::UBLOX, OutProtoMask::UBLOX);
                    self.pending.push_back((self.rx_baud, prt));
                }
                (0x0A, 0x04, 0) => {
                    let mut p = [0u8; 40];
                    p[..8].copy_from_slice(b"ROM CORE");
                    let n = write_ubx(&mut out, 0x0A, 0x04, &p).unwrap();
                    self.pending.push_back((self.rx_baud, out[..n].to_vec()));
                }
                _ => {
                    let n = write_ubx(&mut out, 0x05, 0x01, &[class, id]).unwrap();
                    self.pending.push_back((self.rx_baud, out[..n].to_vec()));
                }
            }
            Ok(())
        }
        fn set_baud(&mut self, baud: u32) -> Result<(), String> {
            self.log.push(format!("host to {baud}"));
            self.host_baud = baud;
            Ok(())
        }
    }

    fn rover_9600_to_115200() -> Vec<Step> {
        rover_steps(&RoverOptions {
            port: Port::Uart1,
            current_baud: 9600,
            baud: 115_200,
            rate_hz: 5.0,
            save: false,
        })
        .unwrap()
    }

    #[test]
    fn a_garbled_ack_at_the_baud_switch_is_verified_by_a_poll_at_the_new_rate() {
        let steps = rover_9600_to_115200();
        let mut rx = UartReceiver::new(9600, true);
        let mut answers = Vec::new();
        run_steps(
            &mut rx,
            &steps,
            Duration::from_millis(300),
            &mut |i, _, a| answers.push((i, a.clone())),
        )
        .unwrap();
        assert_eq!(answers.len(), steps.len());
        assert_eq!(
            answers[1].1,
            Answer::Verified(
                "no ACK across the rate change; a CFG-PRT poll at 115200 Bd confirms UART1 runs at 115200 Bd"
                    .into()
            )
        );
        assert!(answers[2..].iter().all(|(_, a)| *a == Answer::Ack));
        assert_eq!(
            rx.log[..5],
            [
                "write 0A-04 at 9600",
                "write 06-00 at 9600",
                "host to 115200",
                "write 06-00 at 115200", // the poll
                "write 06-08 at 115200",
            ]
        );
        assert_eq!(rx.rx_baud, 115_200);
    }

    /// On UART2 the poll asks for UART2 (portID 2) and the answer must be UART2's.
    #[test]
    fn a_uart2_baud_switch_is_verified_by_polling_uart2() {
        let steps = rover_steps(&RoverOptions {
            port: Port::Uart2,
            current_baud: 9600,
            baud: 115_200,
            rate_hz: 5.0,
            save: false,
        })
        .unwrap();
        assert_eq!(steps[1].switch_baud, Some((Port::Uart2, 115_200)));
        let mut rx = UartReceiver::new(9600, true);
        let mut answers = Vec::new();
        run_steps(
            &mut rx,
            &steps,
            Duration::from_millis(300),
            &mut |_, _, a| answers.push(a.clone()),
        )
        .unwrap();
        assert_eq!(
            answers[1],
            Answer::Verified(
                "no ACK across the rate change; a CFG-PRT poll at 115200 Bd confirms UART2 runs at 115200 Bd"
                    .into()
            )
        );
        // The answer to a poll for another port (p[0] != 2) would not have been taken.
        let prt_writes = rx.log.iter().filter(|l| l.starts_with("write 06-00"));
        assert_eq!(prt_writes.count(), 2, "CFG-PRT and its poll: {:?}", rx.log);
    }

    #[test]
    fn a_receiver_that_did_not_switch_fails_the_baud_step_plainly() {
        let steps = rover_9600_to_115200();
        let mut rx = UartReceiver::new(9600, false);
        let e = run_steps(
            &mut rx,
            &steps,
            Duration::from_millis(200),
            &mut |_, _, _| {},
        )
        .unwrap_err();
        assert!(
            e.starts_with("step 2/10 CFG-PRT UART1 115200 Bd")
                && e.contains("no ACK, and no answer at 115200 Bd to a CFG-PRT poll within 200 ms"),
            "{e}"
        );
    }

    /// The ACK does arrive at the new rate (the receiver switched before answering): no poll.
    #[test]
    fn an_ack_at_the_new_rate_needs_no_poll() {
        let steps = rover_9600_to_115200();
        let mut rx = UartReceiver::new(9600, true);
        rx.ack_after_switch = true;
        let mut answers = Vec::new();
        run_steps(
            &mut rx,
            &steps,
            Duration::from_millis(300),
            &mut |_, _, a| answers.push(a.clone()),
        )
        .unwrap();
        assert!(
            answers[1..].iter().all(|a| *a == Answer::Ack),
            "{answers:?}"
        );
        assert_eq!(
            rx.log[3], "write 06-08 at 115200",
            "no CFG-PRT poll: {:?}",
            rx.log
        );
    }
}
