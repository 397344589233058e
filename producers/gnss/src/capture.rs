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
//! Replay input is either such a capture (read by the shared `agriloc-capture v1` parser:
//! header keys, a cut-off last line skipped and counted), or a plain byte stream: a u-center
//! `.ubx` file, or a gpsd test log with its leading `#` comment block. A plain stream has no host
//! times, so it is cut at frame boundaries and each piece is timed by the iTOW of the NAV message
//! it ends with, relative to the first (recorded spacing = receiver epoch spacing); the replay
//! then delivers each epoch the receiver latency after its measurement time.

use std::fmt::Write as _;
use std::io::{BufWriter, Write};
use std::path::Path;

use agriloc_producer_runtime::capture::{
    CaptureError, CaptureEvent, CaptureHeader, CaptureSensor, create_capture_file, read_capture,
};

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
    /// Creates the file and writes its header (`keys` as `key=value`): the next free segment of
    /// `path` ([`create_capture_file`]), so an existing capture is never touched (a restarted
    /// producer writes `gnss.1.cap`, and the replay reads both). Errors name the file.
    pub fn create(path: &Path, keys: &[(&str, String)]) -> Result<Self, String> {
        let seg = create_capture_file(path).map_err(|e| format!("capture: {e}"))?;
        let mut w = Self {
            out: BufWriter::new(seg.file),
            line: String::with_capacity(8192),
            path: seg.path.display().to_string(),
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

    /// The file written (a later segment of the path asked for when that existed).
    #[cfg(test)]
    fn path(&self) -> &str {
        &self.path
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
}

impl Drop for CaptureFile {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

/// One piece of a replay: bytes and their time — the host CLOCK_MONOTONIC time of the read in
/// a capture, the iTOW-derived time since the first epoch in a plain stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplayRecord {
    pub t_ns: u64,
    pub bytes: Vec<u8>,
}

/// What kind of file a replay plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplayKind {
    Capture,
    RawStream,
}

/// A loaded replay file.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayFile {
    pub kind: ReplayKind,
    /// A capture's header (none for a plain stream).
    pub header: Option<CaptureHeader>,
    pub records: Vec<ReplayRecord>,
    /// A capture's cut-off last line (power loss): skipped.
    pub truncated_lines: u64,
    /// Capture lines that were not bytes (skipped).
    pub bad_records: u64,
    /// Files read (a capture's segments; 1 for a plain stream).
    pub segments: u32,
}

/// Loads a replay file (capture or plain stream). A capture is read with every segment of it
/// (`gnss.cap`, `gnss.1.cap`, …: [`read_capture`]), the reads one after the other: a frame a
/// killed producer left unfinished at the end of a segment fails its checksum and the framer
/// rescans from its next byte, as after any garbled frame, so the next segment's frames are all
/// found.
pub fn load_replay(path: &Path) -> Result<ReplayFile, CaptureError> {
    let name = path.display().to_string();
    let data = std::fs::read(path).map_err(|e| CaptureError::Io {
        file: name.clone(),
        message: format!("cannot read: {e}"),
    })?;
    if data.starts_with(CAPTURE_MAGIC.as_bytes()) {
        let cap = read_capture(path)?;
        cap.header.expect_sensor(CaptureSensor::Gnss)?;
        let mut records = Vec::with_capacity(cap.records.len());
        let mut bad = 0;
        for r in cap.records {
            match r.event {
                CaptureEvent::Bytes(bytes) => records.push(ReplayRecord {
                    t_ns: r.t_ns,
                    bytes,
                }),
                _ => bad += 1,
            }
        }
        Ok(ReplayFile {
            kind: ReplayKind::Capture,
            header: Some(cap.header),
            records,
            truncated_lines: cap.truncated_lines,
            bad_records: bad,
            segments: cap.segments,
        })
    } else {
        Ok(ReplayFile {
            kind: ReplayKind::RawStream,
            header: None,
            records: split_raw_stream(skip_comment_header(&data)),
            truncated_lines: 0,
            bad_records: 0,
            segments: 1,
        })
    }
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
                t_ns: t_rel,
                bytes: data[start..end].to_vec(),
            });
            start = end;
        }
    }
    if start < data.len() {
        out.push(ReplayRecord {
            t_ns: t_rel,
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
        let f = load_replay(&dir).unwrap();
        assert_eq!(f.kind, ReplayKind::Capture);
        assert_eq!(
            f.header.unwrap().keys.get("baud").map(String::as_str),
            Some("115200")
        );
        assert_eq!(
            f.records,
            vec![
                ReplayRecord {
                    t_ns: 1000,
                    bytes: vec![0xB5, 0x62, 0x00]
                },
                ReplayRecord {
                    t_ns: 2500,
                    bytes: vec![0xff; 5]
                },
            ]
        );
        // Power lost mid-line: the cut line is skipped and counted.
        std::fs::write(&dir, format!("{text}3000 b56")).unwrap();
        let f = load_replay(&dir).unwrap();
        assert_eq!((f.records.len(), f.truncated_lines), (2, 1));
        std::fs::write(&dir, "# agriloc-capture v1 gnss\n5 0g\n").unwrap();
        let e = load_replay(&dir).unwrap_err().to_string();
        assert!(e.contains(":2:") && e.contains("hex"), "{e}");
        std::fs::remove_file(&dir).unwrap();
    }

    #[test]
    fn a_restarted_capture_keeps_the_first_file_and_the_replay_reads_both_segments() {
        let dir = std::env::temp_dir().join(format!("agriloc-gnss-seg-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("gnss.cap");
        let keys = [("t0_ns", "5".to_owned())];
        let mut w = CaptureFile::create(&path, &keys).unwrap();
        assert_eq!(w.path(), path.display().to_string());
        w.record(1000, &[0xB5, 0x62]).unwrap();
        drop(w);
        let first = std::fs::read(&path).unwrap();
        let mut w = CaptureFile::create(&path, &keys).unwrap();
        assert_eq!(w.path(), dir.join("gnss.1.cap").display().to_string());
        w.record(3000, &[0x01]).unwrap();
        drop(w);
        assert_eq!(
            std::fs::read(&path).unwrap(),
            first,
            "the first segment is untouched"
        );
        let f = load_replay(&path).unwrap();
        assert_eq!(f.segments, 2);
        let got: Vec<(u64, Vec<u8>)> = f.records.into_iter().map(|r| (r.t_ns, r.bytes)).collect();
        assert_eq!(got, vec![(1000, vec![0xB5, 0x62]), (3000, vec![0x01])]);
        // A path that cannot be created: the error names it.
        let e = CaptureFile::create(&dir.join("no/gnss.cap"), &keys)
            .err()
            .unwrap();
        assert!(e.contains("no/gnss.cap"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn raw_streams_are_split_at_frames_and_timed_by_itow() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../../shared/data/ubx/gpsd/ublox-neo-m8p.log"
        );
        let f = load_replay(Path::new(path)).unwrap();
        assert_eq!(f.kind, ReplayKind::RawStream);
        let recs = f.records;
        let data = std::fs::read(path).unwrap();
        let body = skip_comment_header(&data);
        let joined: Vec<u8> = recs.iter().flat_map(|r| r.bytes.iter().copied()).collect();
        assert_eq!(joined, body, "every byte is replayed, in order");
        assert!(recs.windows(2).all(|w| w[0].t_ns <= w[1].t_ns));
        assert_eq!(
            recs.last().unwrap().t_ns,
            58 * 250_000_000,
            "59 epochs at 4 Hz"
        );
    }
}
