//! A receiver log re-timed as it arrives on a UART, and the epoch-closing delay measured on it.
//!
//! Plain logs (gpsd `.log`, u-center `.ubx`) carry no arrival times. [`pace`] gives them the
//! timing a host sees: each epoch starts `output_delay_ms` after its iTOW (the receiver computes
//! and queues it), its frames follow back to back at `baud` (10 bits a byte), and the host reads
//! them in `chunk`-byte pieces, each stamped when its last byte is in (a UART FIFO's view).
//! `strip_eoe` removes NAV-EOE, turning any log into the stream of a receiver without it.
//!
//! [`measure`] plays such records through the production decoder exactly as the sources do
//! (deadlines that fall before a read fire first, at their time) and reports, per epoch, the
//! delay from its first byte to its close and from its last byte to its close.

use crate::capture::ReplayRecord;
use crate::decoder::GnssDecoder;
use crate::epoch::{CloseReason, EpochConfig};
use crate::framer::{Frame, Framer, FramerEvent};
use crate::geodesy::{EnuResolver, OriginMode};
use crate::nav;

/// How a plain log is re-timed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PaceOptions {
    pub baud: u32,
    /// From an epoch's time of validity (its iTOW) to its first byte on the wire.
    pub output_delay_ms: f64,
    /// Bytes per host read (a 16550 UART interrupts at 8 or 14 of its 16 FIFO bytes).
    pub chunk: usize,
    pub strip_eoe: bool,
}

impl Default for PaceOptions {
    fn default() -> Self {
        Self {
            baud: 115_200,
            output_delay_ms: 30.0,
            chunk: 16,
            strip_eoe: false,
        }
    }
}

/// A paced stream: the reads, and per epoch (iTOW, time its last byte arrived).
#[derive(Debug, Clone, Default)]
pub struct Paced {
    pub records: Vec<ReplayRecord>,
    pub last_byte_ns: Vec<(u32, u64)>,
}

/// Re-times the frames of `data` (header already stripped) as they arrive on a UART.
/// Times are relative to the first epoch's time of validity.
pub fn pace(data: &[u8], o: &PaceOptions) -> Paced {
    // (iTOW of the epoch a frame belongs to, its bytes); non-NAV frames join the current epoch.
    let mut frames: Vec<(Option<u32>, Vec<u8>)> = Vec::new();
    let mut fr = Framer::new();
    fr.push(0, data, &mut |ev, _| {
        let FramerEvent::Frame(f) = ev else { return };
        let (itow, bytes, eoe) = match f {
            Frame::Ubx(u) => (
                nav::nav_itow_ms(u.class, u.id, u.payload),
                u.bytes,
                (u.class, u.id) == (nav::CLASS_NAV, nav::ID_NAV_EOE),
            ),
            Frame::Rtcm3(r) => (None, r.bytes, false),
            Frame::Nmea(n) => (None, n.sentence, false),
        };
        if !(eoe && o.strip_eoe) {
            frames.push((itow, bytes.to_vec()));
        }
    });
    let char_ns = 10.0e9 / f64::from(o.baud.max(1));
    let delay_ns = (o.output_delay_ms * 1e6).max(0.0) as u64;
    let mut out = Vec::new();
    let mut last_byte_ns: Vec<(u32, u64)> = Vec::new();
    let mut itow0 = None::<u32>;
    let mut current = None::<u32>;
    let mut t_wire_ns = 0f64; // when the line is free again
    let mut pending: Vec<u8> = Vec::new();
    let flush = |pending: &mut Vec<u8>, t_ns: f64, out: &mut Vec<ReplayRecord>| {
        if !pending.is_empty() {
            out.push(ReplayRecord {
                t_rel_ns: t_ns.round() as u64,
                bytes: std::mem::take(pending),
            });
        }
    };
    for (itow, bytes) in frames {
        if let Some(it) = itow
            && current != Some(it)
        {
            // A new epoch: the line was idle until its output time.
            flush(&mut pending, t_wire_ns, &mut out);
            if let Some(c) = current {
                last_byte_ns.push((c, t_wire_ns.round() as u64));
            }
            current = Some(it);
            let first = *itow0.get_or_insert(it);
            let t_epoch = u64::from(it.wrapping_sub(first)) * 1_000_000 + delay_ns;
            t_wire_ns = t_wire_ns.max(t_epoch as f64);
        }
        for &b in &bytes {
            pending.push(b);
            t_wire_ns += char_ns;
            if pending.len() == o.chunk.max(1) {
                flush(&mut pending, t_wire_ns, &mut out);
            }
        }
    }
    flush(&mut pending, t_wire_ns, &mut out);
    if let Some(c) = current {
        last_byte_ns.push((c, t_wire_ns.round() as u64));
    }
    Paced {
        records: out,
        last_byte_ns,
    }
}

/// One epoch as the decoder closed it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Closed {
    pub itow_ms: u32,
    pub closed_by: CloseReason,
    /// Close − first byte (ns): meas → publish = this + the receiver latency.
    pub after_first_byte_ns: u64,
    /// Close − the epoch's last byte (ns).
    pub after_last_byte_ns: u64,
}

/// Plays a paced stream through the decoder as a source does; per epoch, when it closed.
pub fn measure(paced: &Paced, config: EpochConfig) -> Vec<Closed> {
    let mut d = GnssDecoder::new(config, EnuResolver::new(OriginMode::FirstFix));
    let mut out = Vec::new();
    let mut closed = |e: &crate::epoch::Epoch, t: u64| {
        let t_last = paced
            .last_byte_ns
            .iter()
            .find(|(it, _)| *it == e.fix.itow_ms)
            .map_or(t, |l| l.1);
        out.push(Closed {
            itow_ms: e.fix.itow_ms,
            closed_by: e.closed_by,
            after_first_byte_ns: t.saturating_sub(e.t_first_byte_ns),
            after_last_byte_ns: t.saturating_sub(t_last),
        });
    };
    for r in &paced.records {
        while let Some(dl) = d.deadline_ns().filter(|&dl| dl <= r.t_rel_ns) {
            d.poll(dl, &mut |e| closed(e, dl));
        }
        let t = r.t_rel_ns;
        d.feed(t, &r.bytes, &mut |e| closed(e, t), &mut |_| {});
    }
    while let Some(dl) = d.deadline_ns() {
        d.poll(dl, &mut |e| closed(e, dl));
    }
    out
}

/// (p50, max) of a set of nanosecond delays, in ms.
pub fn p50_max_ms(v: impl Iterator<Item = u64>) -> (f64, f64) {
    let mut v: Vec<u64> = v.collect();
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    v.sort_unstable();
    (v[v.len() / 2] as f64 * 1e-6, v[v.len() - 1] as f64 * 1e-6)
}
