//! GNSS capture and replay input.
//!
//! Capture format (`capture=FILE`), the style of the shared `agriloc-capture v1` text format:
//!
//! ```text
//! # agriloc-capture v1 gnss backend=hw baud=115200 device=/dev/ttyACM0
//! 1234567890123 b5620107...            <t_ns> <the bytes of one read, lowercase hex>
//! ```
//!
//! * one line per read, exactly the bytes the read returned (nothing framed or dropped), with
//!   the host CLOCK_MONOTONIC time taken when the read returned;
//! * blank lines and further `#` lines are comments.
//!
//! Replay input is either such a capture, or a plain byte stream: a u-center `.ubx` file, or a
//! gpsd test log with its leading `#` comment block. A plain stream has no host times, so it is
//! cut at frame boundaries and each piece is timed by the iTOW of the NAV message it ends with
//! (recorded spacing = receiver epoch spacing).

use std::fmt::Write as _;
use std::io::{BufWriter, Write};
use std::path::Path;

use crate::decoder::skip_comment_header;
use crate::framer::{Frame, Framer, FramerEvent};
use crate::nav;

pub const CAPTURE_MAGIC: &str = "# agriloc-capture v1 gnss";

/// Writes a capture file.
pub struct CaptureFile {
    out: BufWriter<std::fs::File>,
    line: String,
    path: String,
    pub bytes: u64,
    pub reads: u64,
}

impl CaptureFile {
    /// Creates the file and writes its header (`keys` as `key=value`).
    pub fn create(path: &Path, keys: &[(&str, String)]) -> Result<Self, String> {
        let p = path.display().to_string();
        let f = std::fs::File::create(path).map_err(|e| format!("capture {p}: {e}"))?;
        let mut w = Self {
            out: BufWriter::new(f),
            line: String::with_capacity(8192),
            path: p,
            bytes: 0,
            reads: 0,
        };
        let mut h = CAPTURE_MAGIC.to_owned();
        for (k, v) in keys {
            let _ = write!(h, " {k}={v}");
        }
        writeln!(w.out, "{h}").map_err(|e| format!("capture {}: {e}", w.path))?;
        w.out
            .flush()
            .map_err(|e| format!("capture {}: {e}", w.path))?;
        Ok(w)
    }

    /// Records one read.
    pub fn record(&mut self, t_ns: u64, bytes: &[u8]) -> Result<(), String> {
        if bytes.is_empty() {
            return Ok(());
        }
        self.line.clear();
        let _ = write!(self.line, "{t_ns} ");
        for b in bytes {
            let _ = write!(self.line, "{b:02x}");
        }
        self.line.push('\n');
        self.bytes += bytes.len() as u64;
        self.reads += 1;
        self.out
            .write_all(self.line.as_bytes())
            .map_err(|e| format!("capture {}: {e}", self.path))?;
        // Flushed every few reads so a crash loses little (SIGTERM exits cleanly and flushes).
        if self.reads.is_multiple_of(16) {
            self.out
                .flush()
                .map_err(|e| format!("capture {}: {e}", self.path))?;
        }
        Ok(())
    }

    pub fn flush(&mut self) -> Result<(), String> {
        self.out
            .flush()
            .map_err(|e| format!("capture {}: {e}", self.path))
    }
}

impl Drop for CaptureFile {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

/// One piece of a replay: bytes and their time relative to the first piece.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplayRecord {
    pub t_rel_ns: u64,
    pub bytes: Vec<u8>,
}

/// What kind of file a replay plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplayKind {
    Capture,
    RawStream,
}

/// Loads a replay file (capture or plain stream).
pub fn load_replay(path: &Path) -> Result<(ReplayKind, Vec<ReplayRecord>), String> {
    let name = path.display().to_string();
    let data = std::fs::read(path).map_err(|e| format!("replay {name}: {e}"))?;
    if data.starts_with(CAPTURE_MAGIC.as_bytes()) {
        let text =
            std::str::from_utf8(&data).map_err(|_| format!("{name}: capture is not UTF-8 text"))?;
        Ok((ReplayKind::Capture, parse_capture(&name, text)?))
    } else {
        Ok((
            ReplayKind::RawStream,
            split_raw_stream(skip_comment_header(&data)),
        ))
    }
}

/// Parses capture text; errors name `file:line`.
pub fn parse_capture(file: &str, text: &str) -> Result<Vec<ReplayRecord>, String> {
    let mut out = Vec::new();
    let mut t_first = None;
    let mut t_prev = 0u64;
    for (i, line) in text.lines().enumerate().skip(1) {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let n = i + 1;
        let (t, hex) = l
            .split_once(' ')
            .ok_or_else(|| format!("{file}:{n}: expected `<t_ns> <hex bytes>`"))?;
        let t: u64 = t
            .parse()
            .map_err(|_| format!("{file}:{n}: timestamp {t:?} is not an integer number of ns"))?;
        let bytes = agriloc_producer_runtime::capture::decode_hex(hex.trim())
            .map_err(|m| format!("{file}:{n}: {m}"))?;
        if t < t_prev {
            return Err(format!(
                "{file}:{n}: timestamp goes backwards ({t} < {t_prev})"
            ));
        }
        t_prev = t;
        let t0 = *t_first.get_or_insert(t);
        out.push(ReplayRecord {
            t_rel_ns: t - t0,
            bytes,
        });
    }
    Ok(out)
}

/// Cuts a plain stream after each frame; a piece's time is the iTOW of the last NAV message
/// seen (relative to the first), so real-speed playback follows the receiver's epoch rate.
pub fn split_raw_stream(data: &[u8]) -> Vec<ReplayRecord> {
    let mut cuts: Vec<(usize, Option<u32>)> = Vec::new();
    let mut fr = Framer::new();
    fr.push(0, data, &mut |ev, info| {
        if let FramerEvent::Frame(f) = ev {
            let (len, itow) = match f {
                Frame::Ubx(u) => (
                    u.bytes.len(),
                    nav::decode(u.class, u.id, u.payload)
                        .ok()
                        .and_then(|m| m.itow_ms()),
                ),
                Frame::Rtcm3(r) => (r.bytes.len(), None),
                Frame::Nmea(n) => (n.sentence.len(), None),
            };
            // NMEA line endings are not in `sentence`: cut at the next frame instead.
            cuts.push((info.offset as usize + len, itow));
        }
    });
    let mut out = Vec::new();
    let mut start = 0usize;
    let (mut itow0, mut t_rel) = (None::<u32>, 0u64);
    for (end, itow) in cuts {
        if let Some(it) = itow {
            let first = *itow0.get_or_insert(it);
            // Week rollover or a reset receiver: keep time monotonic.
            let t = (it.wrapping_sub(first) as u64) * 1_000_000;
            if t >= t_rel && t - t_rel < 3_600_000_000_000 {
                t_rel = t;
            }
        }
        if end > start && end <= data.len() {
            out.push(ReplayRecord {
                t_rel_ns: t_rel,
                bytes: data[start..end].to_vec(),
            });
            start = end;
        }
    }
    if start < data.len() {
        out.push(ReplayRecord {
            t_rel_ns: t_rel,
            bytes: data[start..].to_vec(),
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capture_round_trips_exactly() {
        let dir = std::env::temp_dir().join(format!("agriloc-gnss-cap-{}", std::process::id()));
        let mut w =
            CaptureFile::create(&dir, &[("backend", "hw".into()), ("baud", "115200".into())])
                .unwrap();
        w.record(1000, &[0xB5, 0x62, 0x00]).unwrap();
        w.record(1500, &[]).unwrap();
        w.record(2500, &[0xff; 5]).unwrap();
        drop(w);
        let text = std::fs::read_to_string(&dir).unwrap();
        assert_eq!(
            text,
            "# agriloc-capture v1 gnss backend=hw baud=115200\n1000 b56200\n2500 ffffffffff\n"
        );
        let (kind, recs) = load_replay(&dir).unwrap();
        assert_eq!(kind, ReplayKind::Capture);
        assert_eq!(
            recs,
            vec![
                ReplayRecord {
                    t_rel_ns: 0,
                    bytes: vec![0xB5, 0x62, 0x00]
                },
                ReplayRecord {
                    t_rel_ns: 1500,
                    bytes: vec![0xff; 5]
                },
            ]
        );
        std::fs::remove_file(&dir).unwrap();
        let e = parse_capture("c", "# agriloc-capture v1 gnss\n5 00\n4 00\n").unwrap_err();
        assert!(e.starts_with("c:3: timestamp goes backwards"), "{e}");
        let e = parse_capture("c", "# agriloc-capture v1 gnss\n5 0g\n").unwrap_err();
        assert!(e.contains("c:2:") && e.contains("hex"), "{e}");
    }

    #[test]
    fn raw_streams_are_split_at_frames_and_timed_by_itow() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../../shared/data/ubx/gpsd/ublox-neo-m8p.log"
        );
        let (kind, recs) = load_replay(Path::new(path)).unwrap();
        assert_eq!(kind, ReplayKind::RawStream);
        let data = std::fs::read(path).unwrap();
        let body = skip_comment_header(&data);
        let joined: Vec<u8> = recs.iter().flat_map(|r| r.bytes.iter().copied()).collect();
        assert_eq!(joined, body, "every byte is replayed, in order");
        assert!(recs.windows(2).all(|w| w[0].t_rel_ns <= w[1].t_rel_ns));
        assert_eq!(
            recs.last().unwrap().t_rel_ns,
            58 * 250_000_000,
            "59 epochs at 4 Hz"
        );
    }
}
