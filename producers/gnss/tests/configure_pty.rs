//! `configure` against fake receivers on a pty: one checks every frame's bytes and answers
//! ACK (or NAK for one step), interleaving NAV output; a silent one makes the step time out.

use std::io::{Read, Write};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use agriloc_gnss::configure::{
    self, Answer, BaseMode, BaseOptions, Port, RoverOptions, Step, run_steps,
};
use agriloc_gnss::framer::{Frame, Framer, FramerEvent, write_ubx};
use agriloc_gnss::serial::SerialLink;
use serialport::{SerialPort, TTYPort};

fn frame(class: u8, id: u8, payload: &[u8]) -> Vec<u8> {
    let mut f = vec![0u8; payload.len() + 8];
    let n = write_ubx(&mut f, class, id, payload).unwrap();
    f.truncate(n);
    f
}

fn mon_ver() -> Vec<u8> {
    let mut p = vec![0u8; 70];
    p[..12].copy_from_slice(b"ROM CORE 3.0");
    p[30..38].copy_from_slice(b"00080000");
    p[40..59].copy_from_slice(b"FWVER=HPG 1.40REF\0\0");
    frame(0x0A, 0x04, &p)
}

/// A fake receiver on the master side: answers each configuration frame (in order) per
/// `answer(i)`: Some(true) ACK, Some(false) NAK, None silence. Returns the frames it received.
fn fake_receiver(
    mut master: TTYPort,
    expected: Vec<Vec<u8>>,
    answer: fn(usize) -> Option<bool>,
) -> mpsc::Receiver<Vec<Vec<u8>>> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let mut got: Vec<Vec<u8>> = Vec::new();
        let mut framer = Framer::new();
        let mut buf = [0u8; 512];
        let deadline = Instant::now() + Duration::from_secs(20);
        let _ = master.set_timeout(Duration::from_millis(20));
        while got.len() < expected.len() && Instant::now() < deadline {
            let n: usize = master.read(&mut buf).unwrap_or_default();
            let mut replies: Vec<Vec<u8>> = Vec::new();
            framer.push(0, &buf[..n], &mut |ev, _| {
                if let FramerEvent::Frame(Frame::Ubx(u)) = ev {
                    let i = got.len();
                    got.push(u.bytes.to_vec());
                    // Periodic NAV output keeps flowing between answers.
                    replies.push(frame(0x01, 0x61, &[1, 2, 3, 4]));
                    match ((u.class, u.id), answer(i)) {
                        ((0x0A, 0x04), Some(_)) => replies.push(mon_ver()),
                        (_, Some(true)) => replies.push(frame(0x05, 0x01, &[u.class, u.id])),
                        (_, Some(false)) => replies.push(frame(0x05, 0x00, &[u.class, u.id])),
                        (_, None) => {}
                    }
                }
            });
            for r in replies {
                // Byte by byte for the first reply: the host must reassemble.
                let _ = master.write_all(&r);
            }
        }
        let _ = tx.send(got);
        // Keep the master open until the host is done reading.
        std::thread::sleep(Duration::from_millis(1500));
    });
    rx
}

fn link() -> (TTYPort, SerialLink) {
    let (master, slave) = TTYPort::pair().expect("pty pair");
    let path = slave.name().unwrap();
    drop(slave);
    let link = SerialLink::open(&path, 115_200, Duration::from_millis(20)).unwrap();
    (master, link)
}

/// Every configuration frame, written out from the u-blox M8 receiver description (UBX-13003221:
/// CFG-PRT 0x06 0x00 UART layout, mode 0x08C0 = 8N1, inProto UBX 0x01 | RTCM3 0x20; CFG-RATE
/// measRate/navRate/timeRef = GPS; CFG-MSG class, id, six port rates [DDC, UART1, UART2, USB,
/// SPI, -]; CFG-TMODE3 40 bytes, mode 1 = survey-in, svinMinDur at 24, svinAccLimit at 28 in
/// 0.1 mm; the RTCM3 output messages F5-05/4D/57/E6; CFG-DGNSS 3 = fixed; CFG-CFG saveMask
/// 0xFFFF, deviceMask 0x17) with checksums computed by a separate Python script, not by
/// this crate.
const ROVER_FRAMES: [(&str, &str); 11] = [
    ("MON-VER poll", "B5 62 0A 04 00 00 0E 34"),
    (
        "CFG-PRT UART1 115200 8N1 in UBX+RTCM3 out UBX",
        "B5 62 06 00 14 00 01 00 00 00 C0 08 00 00 00 C2 01 00 21 00 01 00 00 00 00 00 C8 42",
    ),
    (
        "CFG-RATE 200 ms, navRate 1, GPS time",
        "B5 62 06 08 06 00 C8 00 01 00 01 00 DE 6A",
    ),
    (
        "CFG-MSG NAV-PVT",
        "B5 62 06 01 08 00 01 07 00 01 00 01 00 00 19 E4",
    ),
    (
        "CFG-MSG NAV-HPPOSLLH",
        "B5 62 06 01 08 00 01 14 00 01 00 01 00 00 26 3F",
    ),
    (
        "CFG-MSG NAV-RELPOSNED",
        "B5 62 06 01 08 00 01 3C 00 01 00 01 00 00 4E 57",
    ),
    (
        "CFG-MSG NAV-SAT",
        "B5 62 06 01 08 00 01 35 00 01 00 01 00 00 47 26",
    ),
    (
        "CFG-MSG NAV-EOE",
        "B5 62 06 01 08 00 01 61 00 01 00 01 00 00 73 5A",
    ),
    (
        "CFG-MSG RXM-RTCM",
        "B5 62 06 01 08 00 02 32 00 01 00 01 00 00 45 19",
    ),
    ("CFG-DGNSS mode 3", "B5 62 06 70 04 00 03 00 00 00 7D 64"),
    (
        "CFG-CFG save",
        "B5 62 06 09 0D 00 00 00 00 00 FF FF 00 00 00 00 00 00 17 31 BF",
    ),
];
const BASE_FRAMES: [(&str, &str); 11] = [
    ("MON-VER poll", "B5 62 0A 04 00 00 0E 34"),
    (
        "CFG-PRT UART1 115200 8N1 in UBX out UBX+RTCM3",
        "B5 62 06 00 14 00 01 00 00 00 C0 08 00 00 00 C2 01 00 01 00 21 00 00 00 00 00 C8 02",
    ),
    (
        "CFG-RATE 1000 ms",
        "B5 62 06 08 06 00 E8 03 01 00 01 00 01 39",
    ),
    (
        "CFG-TMODE3 survey-in min 120 s, limit 1 m (10000 x 0.1 mm)",
        "B5 62 06 71 28 00 00 00 01 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 78 00 00 00 10 27 00 00 00 00 00 00 00 00 00 00 4F A6",
    ),
    (
        "CFG-MSG RTCM3 1005 (F5-05)",
        "B5 62 06 01 08 00 F5 05 00 01 00 01 00 00 0B 76",
    ),
    (
        "CFG-MSG RTCM3 1077 (F5-4D)",
        "B5 62 06 01 08 00 F5 4D 00 01 00 01 00 00 53 6E",
    ),
    (
        "CFG-MSG RTCM3 1087 (F5-57)",
        "B5 62 06 01 08 00 F5 57 00 01 00 01 00 00 5D B4",
    ),
    (
        "CFG-MSG RTCM3 1230 (F5-E6)",
        "B5 62 06 01 08 00 F5 E6 00 01 00 01 00 00 EC 9D",
    ),
    (
        "CFG-MSG NAV-SVIN",
        "B5 62 06 01 08 00 01 3B 00 01 00 01 00 00 4D 50",
    ),
    (
        "CFG-MSG NAV-PVT",
        "B5 62 06 01 08 00 01 07 00 01 00 01 00 00 19 E4",
    ),
    (
        "CFG-CFG save",
        "B5 62 06 09 0D 00 00 00 00 00 FF FF 00 00 00 00 00 00 17 31 BF",
    ),
];

/// `--port usb`: CFG-PRT in the USB layout (portID 3, no mode/baudRate), the output messages on
/// USB only (rates [0, 0, 0, 1, 0, 0]); the other frames as on UART1. Checksums from the same
/// separate Python script.
const ROVER_USB_FRAMES: [(&str, &str); 11] = [
    ROVER_FRAMES[0],
    (
        "CFG-PRT USB in UBX+RTCM3 out UBX",
        "B5 62 06 00 14 00 03 00 00 00 00 00 00 00 00 00 00 00 21 00 01 00 00 00 00 00 3F 92",
    ),
    ROVER_FRAMES[2],
    (
        "CFG-MSG NAV-PVT on USB",
        "B5 62 06 01 08 00 01 07 00 00 00 01 00 00 18 DF",
    ),
    (
        "CFG-MSG NAV-HPPOSLLH on USB",
        "B5 62 06 01 08 00 01 14 00 00 00 01 00 00 25 3A",
    ),
    (
        "CFG-MSG NAV-RELPOSNED on USB",
        "B5 62 06 01 08 00 01 3C 00 00 00 01 00 00 4D 52",
    ),
    (
        "CFG-MSG NAV-SAT on USB",
        "B5 62 06 01 08 00 01 35 00 00 00 01 00 00 46 21",
    ),
    (
        "CFG-MSG NAV-EOE on USB",
        "B5 62 06 01 08 00 01 61 00 00 00 01 00 00 72 55",
    ),
    (
        "CFG-MSG RXM-RTCM on USB",
        "B5 62 06 01 08 00 02 32 00 00 00 01 00 00 44 14",
    ),
    ROVER_FRAMES[9],
    ROVER_FRAMES[10],
];

fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).unwrap())
        .collect()
}

/// The receiver saw exactly the spec's frames, in order.
fn assert_frames(got: &[Vec<u8>], want: &[(&str, &str)]) {
    assert_eq!(got.len(), want.len(), "frame count");
    for (i, (g, (name, bytes))) in got.iter().zip(want).enumerate() {
        assert_eq!(*g, hex(bytes), "frame {} ({name})", i + 1);
    }
}

fn frames(steps: &[Step]) -> Vec<Vec<u8>> {
    steps.iter().map(|s| s.frame.clone()).collect()
}

#[test]
fn rover_configuration_sends_the_exact_frames_and_waits_for_each_ack() {
    let steps = configure::rover_steps(&RoverOptions {
        port: Port::Uart1,
        current_baud: 115_200,
        baud: 115_200,
        rate_hz: 5.0,
        save: true,
    })
    .unwrap();
    let (master, mut link) = link();
    let got = fake_receiver(master, frames(&steps), |_| Some(true));
    let mut answers = Vec::new();
    run_steps(&mut link, &steps, Duration::from_secs(3), &mut |i, _, a| {
        answers.push((i, a.clone()))
    })
    .unwrap();
    let got = got.recv_timeout(Duration::from_secs(20)).unwrap();
    assert_frames(&got, &ROVER_FRAMES);
    assert_eq!(answers.len(), steps.len());
    assert_eq!(
        answers[0].1,
        Answer::Version("ROM CORE 3.0 / 00080000 / FWVER=HPG 1.40REF".into())
    );
    assert!(answers[1..].iter().all(|(_, a)| *a == Answer::Ack));
}

#[test]
fn rover_configuration_on_usb_sends_the_usb_frames() {
    let steps = configure::rover_steps(&RoverOptions {
        port: Port::Usb,
        current_baud: 9600,
        baud: 9600,
        rate_hz: 5.0,
        save: true,
    })
    .unwrap();
    assert!(steps.iter().all(|s| s.switch_baud.is_none()));
    let (master, mut link) = link();
    let got = fake_receiver(master, frames(&steps), |_| Some(true));
    let mut answers = 0;
    run_steps(&mut link, &steps, Duration::from_secs(3), &mut |_, _, _| {
        answers += 1
    })
    .unwrap();
    assert_frames(
        &got.recv_timeout(Duration::from_secs(20)).unwrap(),
        &ROVER_USB_FRAMES,
    );
    assert_eq!(answers, steps.len());
}

#[test]
fn base_configuration_sends_the_spec_frames_and_waits_for_each_ack() {
    let steps = configure::base_steps(&BaseOptions {
        port: Port::Uart1,
        current_baud: 115_200,
        baud: 115_200,
        mode: BaseMode::SurveyIn {
            min_duration_s: 120,
            accuracy_limit_m: 1.0,
        },
        save: true,
    })
    .unwrap();
    let (master, mut link) = link();
    let got = fake_receiver(master, frames(&steps), |_| Some(true));
    let mut acks = 0;
    run_steps(&mut link, &steps, Duration::from_secs(3), &mut |_, _, a| {
        acks += usize::from(*a == Answer::Ack)
    })
    .unwrap();
    assert_frames(
        &got.recv_timeout(Duration::from_secs(20)).unwrap(),
        &BASE_FRAMES,
    );
    assert_eq!(acks, steps.len() - 1, "all but MON-VER are acknowledged");
}

#[test]
fn a_nak_stops_the_run_and_names_the_step() {
    let steps = configure::base_steps(&BaseOptions {
        port: Port::Uart1,
        current_baud: 115_200,
        baud: 115_200,
        mode: BaseMode::SurveyIn {
            min_duration_s: 120,
            accuracy_limit_m: 1.0,
        },
        save: true,
    })
    .unwrap();
    let (master, mut link) = link();
    // NAK the 4th frame: CFG-TMODE3 (a rover-only NEO-M8P-0 refuses base mode).
    let _got = fake_receiver(master, frames(&steps)[..4].to_vec(), |i| Some(i != 3));
    let mut acked = 0;
    let e = run_steps(&mut link, &steps, Duration::from_secs(3), &mut |_, _, _| {
        acked += 1
    })
    .unwrap_err();
    assert_eq!(acked, 3);
    assert!(e.starts_with("step 4/"), "{e}");
    assert!(
        e.contains("CFG-TMODE3 survey-in") && e.contains("ACK-NAK"),
        "{e}"
    );
}

#[test]
fn a_silent_receiver_times_out_plainly() {
    let steps = configure::rover_steps(&RoverOptions {
        port: Port::Uart1,
        current_baud: 9600,
        baud: 9600,
        rate_hz: 5.0,
        save: false,
    })
    .unwrap();
    let (master, mut link) = link();
    let got = fake_receiver(master, frames(&steps)[..1].to_vec(), |_| None);
    let t = Instant::now();
    let e = run_steps(
        &mut link,
        &steps,
        Duration::from_millis(400),
        &mut |_, _, _| {},
    )
    .unwrap_err();
    assert!(t.elapsed() >= Duration::from_millis(400));
    assert!(
        e.starts_with("step 1/10 MON-VER poll") && e.contains("no answer within 400 ms"),
        "{e}"
    );
    assert_eq!(
        got.recv_timeout(Duration::from_secs(20)).unwrap(),
        [hex(ROVER_FRAMES[0].1)],
        "the poll was sent"
    );
}

fn svin(itow_ms: u32, dur_s: u32, acc_01mm: u32, valid: bool, active: bool) -> Vec<u8> {
    let sv = agriloc_gnss::nav::NavSvin {
        version: 0,
        itow_ms,
        dur_s,
        mean_ecef_cm: [402_346_512, 92_345_678, 474_123_456],
        mean_ecef_hp_01mm: [3, -4, 5],
        mean_acc_01mm: acc_01mm,
        obs: dur_s,
        valid,
        active,
    };
    frame(0x01, 0x3B, &sv.to_payload())
}

/// A base surveying in: sends `script` one frame every 30 ms (its 1 Hz output, faster) once the
/// host has polled, and answers each NAV-SVIN poll with `on_poll`. Returns how many polls it saw.
fn fake_base(
    mut master: TTYPort,
    script: Vec<Vec<u8>>,
    on_poll: Option<Vec<u8>>,
    run_for: Duration,
) -> mpsc::Receiver<usize> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = master.set_timeout(Duration::from_millis(30));
        let mut framer = Framer::new();
        let mut buf = [0u8; 256];
        let mut polls = 0;
        let mut script = script.into_iter();
        let end = Instant::now() + run_for;
        while Instant::now() < end {
            let n: usize = master.read(&mut buf).unwrap_or_default();
            let mut answers = 0;
            framer.push(0, &buf[..n], &mut |ev, _| {
                if let FramerEvent::Frame(Frame::Ubx(u)) = ev
                    && (u.class, u.id, u.payload.len()) == (0x01, 0x3B, 0)
                {
                    answers += 1;
                }
            });
            polls += answers;
            for _ in 0..answers {
                if let Some(f) = &on_poll {
                    let _ = master.write_all(f);
                }
            }
            // The periodic output starts after the host's first poll, so the poll's answer
            // comes first (as the host is waiting already).
            if polls > 0
                && let Some(f) = script.next()
            {
                let _ = master.write_all(&f);
            }
        }
        let _ = tx.send(polls);
    });
    rx
}

#[test]
fn wait_survey_reports_progress_until_the_survey_is_valid() {
    let (master, mut link) = link();
    let script = vec![
        frame(0x01, 0x61, &[1, 2, 3, 4]), // other output is ignored
        svin(1000, 1, 52_000, false, true),
        svin(2000, 2, 31_000, false, true),
        svin(3000, 3, 12_500, false, true),
        svin(4000, 4, 9_800, true, false),
    ];
    // The poll's answer repeats the first report: it is shown once.
    let polls = fake_base(
        master,
        script,
        Some(svin(1000, 1, 52_000, false, true)),
        Duration::from_secs(3),
    );
    let mut lines = Vec::new();
    let sv = configure::wait_survey(&mut link, Duration::from_secs(20), &mut |sv| {
        lines.push(sv.progress_line())
    })
    .unwrap();
    assert_eq!((sv.dur_s, sv.valid, sv.mean_acc_01mm), (4, true, 9_800));
    assert_eq!(
        lines,
        [
            "survey-in 1 s, mean accuracy 5.200 m, 1 obs, valid 0, active 1",
            "survey-in 2 s, mean accuracy 3.100 m, 2 obs, valid 0, active 1",
            "survey-in 3 s, mean accuracy 1.250 m, 3 obs, valid 0, active 1",
            "survey-in 4 s, mean accuracy 0.980 m, 4 obs, valid 1, active 0",
        ]
    );
    assert!(
        polls.recv_timeout(Duration::from_secs(20)).unwrap() >= 1,
        "polled at once"
    );
}

#[test]
fn wait_survey_times_out_with_the_last_report_and_polls_a_quiet_receiver() {
    let (master, mut link) = link();
    // A base in fixed mode: answers polls with valid = 0, active = 0 and sends nothing else.
    let polls = fake_base(
        master,
        vec![],
        Some(svin(1000, 0, 0, false, false)),
        Duration::from_secs(3),
    );
    let t = Instant::now();
    let mut n = 0;
    let e = configure::wait_survey(&mut link, Duration::from_secs(2), &mut |_| n += 1).unwrap_err();
    assert!(t.elapsed() >= Duration::from_secs(2));
    assert_eq!(n, 1, "the same epoch is reported once");
    assert_eq!(
        e,
        "survey-in not valid after 2 s (last NAV-SVIN: survey-in 0 s, mean accuracy 0.000 m, 0 obs, valid 0, active 0)"
    );
    assert!(
        polls.recv_timeout(Duration::from_secs(20)).unwrap() >= 2,
        "polled again after 1.5 s of silence"
    );
}
