//! The `agriloc-capture v1` text format, shared by the PX4Flow, HMC5883L and odometer producers.
//!
//! ```text
//! # agriloc-capture v1 px4flow address=0x42 rate_hz=250
//! 1234567890123 1a00fe0f...            <t_ns> <bytes of one bus read, lowercase hex>
//! # agriloc-capture v1 hmc5883l gain_lsb_per_gauss=1090
//! 1234567890123 00f0ff9c0102 40.0      <t_ns> <6 data bytes X,Z,Y big-endian> [reference]
//! # agriloc-capture v1 odometer magnets_per_turn=4 wheel_circumference_m=1.25
//! 1234567890123 rising                 <t_ns> rising|falling [reference]
//! ```
//!
//! * the first line names the sensor and carries the settings needed to interpret the bytes;
//! * every further line is one bus event: CLOCK_MONOTONIC ns, then the bytes read in that
//!   transaction (or the edge), then optionally one reference value from the bench (for the
//!   magnetometer: the true heading in degrees);
//! * blank lines and further `#` lines are comments.
//!
//! The `capture = FILE` setting (or the producers' `--capture FILE` flag, which overrides it)
//! writes it from whatever feeds the driver — the device (`hw`), the simulated chip (`sim`) or a
//! capture being replayed; the `replay` backend plays it through the same decoder.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

pub use shm_types::segment::{NewSegment, SegmentError};
use shm_types::segment::{create_segment, existing_segments};

/// Sensors that use this format (the GNSS capture holds serial reads in the same line shape).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaptureSensor {
    Px4flow,
    Hmc5883l,
    Odometer,
    Gnss,
}

impl CaptureSensor {
    pub fn name(self) -> &'static str {
        match self {
            Self::Px4flow => "px4flow",
            Self::Hmc5883l => "hmc5883l",
            Self::Odometer => "odometer",
            Self::Gnss => "gnss",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "px4flow" => Some(Self::Px4flow),
            "hmc5883l" => Some(Self::Hmc5883l),
            "odometer" => Some(Self::Odometer),
            "gnss" => Some(Self::Gnss),
            _ => None,
        }
    }
}

/// The header key of the recording pipeline's scenario time 0 (CLOCK_MONOTONIC ns): what every
/// replay maps onto the live pipeline's t0 ([`crate::replay_clock`]).
pub const KEY_T0: &str = "t0_ns";

/// The header line (equal when sensor and keys are: the file it came from is not part of it).
#[derive(Debug, Clone)]
pub struct CaptureHeader {
    pub sensor: CaptureSensor,
    /// `key=value` settings, sorted by key (deterministic output).
    pub keys: BTreeMap<String, String>,
    /// The file it was read from (empty for a header being written); names it in errors.
    pub file: String,
}

impl PartialEq for CaptureHeader {
    fn eq(&self, other: &Self) -> bool {
        self.sensor == other.sensor && self.keys == other.keys
    }
}

impl CaptureHeader {
    pub fn new(sensor: CaptureSensor) -> Self {
        Self {
            sensor,
            keys: BTreeMap::new(),
            file: String::new(),
        }
    }
    pub fn with(mut self, key: &str, value: impl ToString) -> Self {
        self.keys.insert(key.to_owned(), value.to_string());
        self
    }
    /// A header value parsed as `T`; the error names the key.
    pub fn get<T: core::str::FromStr>(&self, key: &str) -> Result<Option<T>, CaptureError> {
        match self.keys.get(key) {
            None => Ok(None),
            Some(v) => v.parse::<T>().map(Some).map_err(|_| CaptureError::BadKey {
                file: self.file.clone(),
                key: key.to_owned(),
                value: v.clone(),
            }),
        }
    }
    /// A value the replay cannot do without: its absence is an error naming the key and why.
    pub fn require<T: core::str::FromStr>(
        &self,
        key: &'static str,
        needed_for: &'static str,
    ) -> Result<T, CaptureError> {
        self.get(key)?.ok_or_else(|| CaptureError::MissingKey {
            file: self.file.clone(),
            key,
            needed_for,
        })
    }
    /// Refuses a capture of another sensor.
    pub fn expect_sensor(&self, sensor: CaptureSensor) -> Result<(), CaptureError> {
        if self.sensor == sensor {
            Ok(())
        } else {
            Err(CaptureError::WrongSensor {
                file: self.file.clone(),
                expected: sensor.name(),
                found: self.sensor.name(),
            })
        }
    }
    /// The recording's t0 (`t0_ns`) and `true`, or — a capture written before captures carried
    /// it — the first record's time and `false`.
    pub fn recorded_t0(&self, first_record_ns: Option<u64>) -> Result<(u64, bool), CaptureError> {
        Ok(match self.get::<u64>(KEY_T0)? {
            Some(t0) => (t0, true),
            None => (first_record_ns.unwrap_or(0), false),
        })
    }
}

/// What one line records.
#[derive(Debug, Clone, PartialEq)]
pub enum CaptureEvent {
    /// Bytes read in one bus transaction.
    Bytes(Vec<u8>),
    /// A GPIO edge.
    Edge { rising: bool },
    /// `# missed <n>`: the kernel dropped `n` edges before the next event (odometer).
    Missed(u32),
}

#[derive(Debug, Clone, PartialEq)]
pub struct CaptureRecord {
    pub t_ns: u64,
    pub event: CaptureEvent,
    /// Optional reference value from the bench.
    pub reference: Option<f64>,
}

/// A whole capture file.
#[derive(Debug, Clone, PartialEq)]
pub struct Capture {
    pub header: CaptureHeader,
    pub records: Vec<CaptureRecord>,
    /// A last line without its newline (the writer was cut off: power loss): skipped, counted
    /// (over every segment).
    pub truncated_lines: u64,
    /// Files it was read from ([`read_capture`]: a restarted producer writes a new segment).
    pub segments: u32,
}

/// A capture could not be read or does not hold what its replay needs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CaptureError {
    /// The file cannot be read.
    Io { file: String, message: String },
    /// Line `line` (1-based) breaks the format.
    Line {
        file: String,
        line: usize,
        message: String,
    },
    /// A capture of another sensor.
    WrongSensor {
        file: String,
        expected: &'static str,
        found: &'static str,
    },
    /// The header lacks a key the replay needs.
    MissingKey {
        file: String,
        key: &'static str,
        needed_for: &'static str,
    },
    /// A header value that does not parse.
    BadKey {
        file: String,
        key: String,
        value: String,
    },
    /// A header value that parses but is not allowed.
    Invalid {
        file: String,
        key: String,
        message: String,
    },
    /// Nothing to play.
    Empty { file: String },
}

impl CaptureError {
    /// The line of a [`CaptureError::Line`], else 0.
    pub fn line(&self) -> usize {
        match self {
            Self::Line { line, .. } => *line,
            _ => 0,
        }
    }
}

impl core::fmt::Display for CaptureError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Io { file, message } => write!(f, "{file}: {message}"),
            Self::Line {
                file,
                line,
                message,
            } => write!(f, "{file}:{line}: {message}"),
            Self::WrongSensor {
                file,
                expected,
                found,
            } => write!(f, "{file}: a {found} capture, not {expected}"),
            Self::MissingKey {
                file,
                key,
                needed_for,
            } => write!(
                f,
                "{file}: the capture header lacks {key}=..., needed {needed_for}; add it to the first line"
            ),
            Self::BadKey { file, key, value } => {
                write!(
                    f,
                    "{file}: capture header: {key}={value} is not a valid value"
                )
            }
            Self::Invalid { file, key, message } => {
                write!(f, "{file}: capture header: {key}: {message}")
            }
            Self::Empty { file } => write!(f, "{file}: the capture holds no records"),
        }
    }
}

impl std::error::Error for CaptureError {}

/// For the producers' one-line start-up errors.
impl From<CaptureError> for String {
    fn from(e: CaptureError) -> Self {
        e.to_string()
    }
}

/// Creates the file a capture is written to: the next free segment of `path`
/// ([`shm_types::segment`]). A file that exists is never opened for writing, so a restarted
/// producer (or a second run with the same `capture = FILE`) writes `FILE`'s next segment,
/// `name.1.ext`, `name.2.ext`, … and the replay reads them all ([`read_capture`]). A segment
/// other than the first is announced on standard error: the capture is not where it was asked.
pub fn create_capture_file(path: &Path) -> Result<NewSegment, SegmentError> {
    let seg = create_segment(path)?;
    if seg.index > 0 {
        eprintln!(
            "capture {} exists (kept untouched): writing segment {} to {}",
            path.display(),
            seg.index,
            seg.path.display()
        );
    }
    Ok(seg)
}

/// Writes a capture. Lines are buffered; [`CaptureWriter::flush`] (or drop) writes them out.
pub struct CaptureWriter {
    out: BufWriter<Box<dyn Write + Send>>,
    line: String,
    /// The segment written ([`CaptureWriter::create`]); none for a stream.
    segment: Option<(PathBuf, u32)>,
}

impl CaptureWriter {
    /// Writes the capture into the next free segment of `path` ([`create_capture_file`]):
    /// an existing file is never truncated. The error names the file.
    pub fn create(path: &Path, header: &CaptureHeader) -> Result<Self, SegmentError> {
        let seg = create_capture_file(path)?;
        let mut w = Self::new(Box::new(seg.file), header)
            .map_err(|e| SegmentError::Io(seg.path.clone(), e))?;
        w.segment = Some((seg.path, seg.index));
        Ok(w)
    }

    pub fn new(out: Box<dyn Write + Send>, header: &CaptureHeader) -> std::io::Result<Self> {
        let mut w = Self {
            out: BufWriter::new(out),
            line: String::with_capacity(128),
            segment: None,
        };
        let mut h = format!("# agriloc-capture v1 {}", header.sensor.name());
        for (k, v) in &header.keys {
            let _ = write!(h, " {k}={v}");
        }
        writeln!(w.out, "{h}")?;
        Ok(w)
    }

    /// The file and segment index written (none for a stream given to [`CaptureWriter::new`]).
    pub fn segment(&self) -> Option<(&Path, u32)> {
        self.segment.as_ref().map(|(p, k)| (p.as_path(), *k))
    }

    /// One bus read.
    pub fn bytes(
        &mut self,
        t_ns: u64,
        bytes: &[u8],
        reference: Option<f64>,
    ) -> std::io::Result<()> {
        self.line.clear();
        let _ = write!(self.line, "{t_ns} ");
        for b in bytes {
            let _ = write!(self.line, "{b:02x}");
        }
        self.finish(reference)
    }

    /// One GPIO edge.
    pub fn edge(&mut self, t_ns: u64, rising: bool, reference: Option<f64>) -> std::io::Result<()> {
        self.line.clear();
        let _ = write!(
            self.line,
            "{t_ns} {}",
            if rising { "rising" } else { "falling" }
        );
        self.finish(reference)
    }

    /// `# missed <n>` before the next event.
    pub fn missed(&mut self, n: u32) -> std::io::Result<()> {
        writeln!(self.out, "{MISSED_PREFIX}{n}")
    }

    fn finish(&mut self, reference: Option<f64>) -> std::io::Result<()> {
        if let Some(r) = reference {
            let _ = write!(self.line, " {r}");
        }
        self.line.push('\n');
        self.out.write_all(self.line.as_bytes())
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

const MISSED_PREFIX: &str = "# missed ";

/// The files of the capture `path` names, in segment order: every existing segment of its base
/// (`flow.cap`, `flow.1.cap`, … — any of them may be given, as for the MCAP log), or `path`
/// itself when none exists (its read then names it).
pub fn capture_segments(path: &Path) -> Vec<PathBuf> {
    let segments = existing_segments(path);
    if segments.is_empty() {
        vec![path.to_path_buf()]
    } else {
        segments.into_iter().map(|(_, p)| p).collect()
    }
}

/// Reads a whole capture: every segment of it ([`capture_segments`]; a restarted producer
/// writes the next segment instead of truncating the file) as one capture, records in segment
/// order. The header is the first segment's; every later one must be of the same sensor and,
/// where both say, of the same recording (`t0_ns`).
pub fn read_capture(path: &Path) -> Result<Capture, CaptureError> {
    let mut merged: Option<Capture> = None;
    for seg in capture_segments(path) {
        let file = seg.display().to_string();
        let data = std::fs::read(&seg).map_err(|e| CaptureError::Io {
            file: file.clone(),
            message: format!("cannot read: {e}"),
        })?;
        let cap = parse_capture(&file, &data)?;
        match &mut merged {
            None => merged = Some(cap),
            Some(m) => m.append_segment(cap)?,
        }
    }
    Ok(merged.expect("capture_segments names at least one file"))
}

impl Capture {
    /// Appends the next segment of the same capture (see [`read_capture`]).
    pub fn append_segment(&mut self, next: Capture) -> Result<(), CaptureError> {
        let h = &next.header;
        if h.sensor != self.header.sensor {
            return Err(CaptureError::WrongSensor {
                file: h.file.clone(),
                expected: self.header.sensor.name(),
                found: h.sensor.name(),
            });
        }
        if let (Some(a), Some(b)) = (self.header.get::<u64>(KEY_T0)?, h.get::<u64>(KEY_T0)?)
            && a != b
        {
            return Err(CaptureError::Invalid {
                file: h.file.clone(),
                key: KEY_T0.into(),
                message: format!(
                    "{b}: a segment of another recording ({} has {KEY_T0}={a})",
                    self.header.file
                ),
            });
        }
        self.records.extend(next.records);
        self.truncated_lines += next.truncated_lines;
        self.segments += 1;
        Ok(())
    }
}

/// Parses a capture (`file` names it in errors). A last line without its newline was cut off
/// while being written (power loss): it is skipped and counted, not an error.
pub fn parse_capture(file: &str, data: &[u8]) -> Result<Capture, CaptureError> {
    let err = |line: usize, message: String| CaptureError::Line {
        file: file.to_owned(),
        line,
        message,
    };
    let mut header: Option<CaptureHeader> = None;
    let mut records = Vec::new();
    let mut truncated_lines = 0;
    let mut lines = data.split(|b| *b == b'\n').peekable();
    let mut n = 0;
    while let Some(raw) = lines.next() {
        n += 1;
        let last = lines.peek().is_none();
        if last && raw.is_empty() {
            break; // the newline that ends the file
        }
        let cut = last && header.is_some();
        let Ok(line) = core::str::from_utf8(raw) else {
            if cut {
                truncated_lines += 1;
                continue;
            }
            return Err(err(n, "not UTF-8 text".into()));
        };
        let l = line.trim();
        if header.is_none() {
            let rest = l
                .strip_prefix("# agriloc-capture v1 ")
                .ok_or_else(|| err(n, "not an agriloc capture: the first line must be `# agriloc-capture v1 <sensor> [key=value ...]`".into()))?;
            let mut parts = rest.split_whitespace();
            let sensor_name = parts.next().unwrap_or("");
            let sensor = CaptureSensor::parse(sensor_name).ok_or_else(|| {
                err(
                    n,
                    format!(
                        "unknown sensor {sensor_name:?} (expected px4flow, hmc5883l, odometer or gnss)"
                    ),
                )
            })?;
            let mut h = CaptureHeader::new(sensor);
            h.file = file.to_owned();
            for kv in parts {
                let (k, v) = kv
                    .split_once('=')
                    .ok_or_else(|| err(n, format!("header item {kv:?} is not key=value")))?;
                h.keys.insert(k.to_owned(), v.to_owned());
            }
            header = Some(h);
            continue;
        }
        if cut {
            truncated_lines += 1;
            continue;
        }
        if let Some(count) = l.strip_prefix(MISSED_PREFIX.trim_end()) {
            let count: u32 = count.trim().parse().map_err(|_| {
                err(
                    n,
                    format!("bad gap comment {l:?} (expected `# missed <n>`)"),
                )
            })?;
            records.push(CaptureRecord {
                t_ns: records.last().map_or(0, |r: &CaptureRecord| r.t_ns),
                event: CaptureEvent::Missed(count),
                reference: None,
            });
            continue;
        }
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        records.push(parse_record(l).map_err(|m| err(n, m))?);
    }
    let header = header.ok_or_else(|| err(1, "empty file: no capture header".into()))?;
    Ok(Capture {
        header,
        records,
        truncated_lines,
        segments: 1,
    })
}

/// `<t_ns> <hex>|rising|falling [reference]`.
fn parse_record(l: &str) -> Result<CaptureRecord, String> {
    let mut parts = l.split_whitespace();
    let t = parts.next().unwrap_or("");
    let t_ns: u64 = t
        .parse()
        .map_err(|_| format!("timestamp {t:?} is not an integer number of ns"))?;
    let payload = parts
        .next()
        .ok_or("missing bytes or edge after the timestamp")?;
    let event = match payload {
        "rising" => CaptureEvent::Edge { rising: true },
        "falling" => CaptureEvent::Edge { rising: false },
        hex => CaptureEvent::Bytes(decode_hex(hex)?),
    };
    let reference = match parts.next() {
        None => None,
        Some(r) => Some(
            r.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| format!("reference value {r:?} is not a finite number"))?,
        ),
    };
    if let Some(extra) = parts.next() {
        return Err(format!("unexpected field {extra:?}"));
    }
    Ok(CaptureRecord {
        t_ns,
        event,
        reference,
    })
}

/// Lowercase or uppercase hex without separators.
///
/// Works on bytes, not on `str` slices: a capture line may hold any UTF-8, and slicing a `str`
/// inside a multi-byte character would panic.
pub fn decode_hex(s: &str) -> Result<Vec<u8>, String> {
    let b = s.as_bytes();
    if !b.len().is_multiple_of(2) {
        return Err(format!(
            "hex field has an odd number of digits ({})",
            b.len()
        ));
    }
    b.chunks_exact(2)
        .map(|pair| match (hex_digit(pair[0]), hex_digit(pair[1])) {
            (Some(hi), Some(lo)) => Ok(hi << 4 | lo),
            _ => Err(format!(
                "{:?} is not a hex byte",
                String::from_utf8_lossy(pair)
            )),
        })
        .collect()
}

fn hex_digit(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        b'A'..=b'F' => Some(c - b'A' + 10),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    #[derive(Clone, Default)]
    struct Shared(Arc<Mutex<Vec<u8>>>);
    impl Write for Shared {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn written_captures_read_back_identically() {
        let buf = Shared::default();
        let h = CaptureHeader::new(CaptureSensor::Hmc5883l).with("gain_lsb_per_gauss", 1090);
        let mut w = CaptureWriter::new(Box::new(buf.clone()), &h).unwrap();
        w.bytes(100, &[0x00, 0xf0, 0xff, 0x9c, 0x01, 0x02], Some(40.0))
            .unwrap();
        w.bytes(200, &[0xab; 6], None).unwrap();
        w.flush().unwrap();
        drop(w);
        let text = String::from_utf8(buf.0.lock().unwrap().clone()).unwrap();
        assert_eq!(
            text,
            "# agriloc-capture v1 hmc5883l gain_lsb_per_gauss=1090\n100 00f0ff9c0102 40\n200 abababababab\n"
        );
        let c = parse_capture("x", text.as_bytes()).unwrap();
        let (h2, recs) = (c.header, c.records);
        assert_eq!(
            (h2.sensor, &h2.keys, h2.file.as_str()),
            (h.sensor, &h.keys, "x")
        );
        assert_eq!(h2.get::<u32>("gain_lsb_per_gauss").unwrap(), Some(1090));
        assert_eq!(recs.len(), 2);
        assert_eq!(
            recs[0].event,
            CaptureEvent::Bytes(vec![0x00, 0xf0, 0xff, 0x9c, 0x01, 0x02])
        );
        assert_eq!(recs[0].reference, Some(40.0));
        assert_eq!(recs[1].reference, None);
    }

    #[test]
    fn a_writer_never_touches_an_existing_capture_and_the_reader_plays_every_segment() {
        let dir = std::env::temp_dir().join(format!("agriloc-capseg-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("odom.cap");
        let h = CaptureHeader::new(CaptureSensor::Odometer).with(KEY_T0, 7);
        let mut w = CaptureWriter::create(&path, &h).unwrap();
        assert_eq!(w.segment(), Some((path.as_path(), 0)));
        w.edge(10, true, None).unwrap();
        w.edge(20, false, None).unwrap();
        drop(w);
        // Killed mid-line: the last line has no newline.
        let mut first = std::fs::read(&path).unwrap();
        first.extend_from_slice(b"25 ris");
        std::fs::write(&path, &first).unwrap();

        // The restarted producer: the first segment keeps every byte, the new one follows.
        let mut w = CaptureWriter::create(&path, &h).unwrap();
        let second = dir.join("odom.1.cap");
        assert_eq!(w.segment(), Some((second.as_path(), 1)));
        w.edge(30, true, None).unwrap();
        drop(w);
        assert_eq!(std::fs::read(&path).unwrap(), first);
        assert_eq!(
            std::fs::read_to_string(&second).unwrap(),
            "# agriloc-capture v1 odometer t0_ns=7\n30 rising\n"
        );
        let c = read_capture(&path).unwrap();
        let times: Vec<u64> = c.records.iter().map(|r| r.t_ns).collect();
        assert_eq!(times, [10, 20, 30]);
        assert_eq!((c.segments, c.truncated_lines), (2, 1));
        assert_eq!(c.header.file, path.display().to_string());
        // Any segment names the whole capture.
        assert_eq!(read_capture(&second).unwrap().records, c.records);

        // A segment of another sensor or another recording is refused, naming it.
        let third = dir.join("odom.2.cap");
        std::fs::write(&third, "# agriloc-capture v1 odometer t0_ns=8\n40 rising\n").unwrap();
        let e = read_capture(&path).unwrap_err().to_string();
        assert!(
            e.starts_with(&third.display().to_string()) && e.contains("t0_ns"),
            "{e}"
        );
        std::fs::write(&third, "# agriloc-capture v1 px4flow t0_ns=7\n40 00\n").unwrap();
        let e = read_capture(&path).unwrap_err();
        assert!(
            matches!(&e, CaptureError::WrongSensor { file, found: "px4flow", .. } if *file == third.display().to_string()),
            "{e}"
        );
        // A file that is not there is named.
        let e = read_capture(&dir.join("none.cap")).unwrap_err().to_string();
        assert!(e.contains("none.cap: cannot read"), "{e}");
        // A directory that cannot be written: a typed error naming the path.
        let e = CaptureWriter::create(&dir.join("no/such.cap"), &h)
            .err()
            .unwrap();
        assert!(
            matches!(e, SegmentError::Io(ref p, _) if p.ends_with("no/such.cap")),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn edges_parse() {
        let text = "# agriloc-capture v1 odometer magnets_per_turn=4 wheel_circumference_m=1.25\n# a comment\n\n5 rising\n9 falling 1.5\n";
        let c = parse_capture("o", text.as_bytes()).unwrap();
        let (h, r) = (c.header, c.records);
        assert_eq!(h.sensor, CaptureSensor::Odometer);
        assert_eq!(h.get::<f64>("wheel_circumference_m").unwrap(), Some(1.25));
        assert_eq!(
            r[0],
            CaptureRecord {
                t_ns: 5,
                event: CaptureEvent::Edge { rising: true },
                reference: None
            }
        );
        assert_eq!(r[1].reference, Some(1.5));
    }

    #[test]
    fn bad_lines_are_located() {
        let e =
            parse_capture("c.txt", "# agriloc-capture v1 px4flow\n1 abc\n".as_bytes()).unwrap_err();
        assert_eq!(e.line(), 2);
        assert!(
            e.to_string()
                .starts_with("c.txt:2: hex field has an odd number"),
            "{e}"
        );
        let e =
            parse_capture("c.txt", "# agriloc-capture v1 px4flow\nx 00\n".as_bytes()).unwrap_err();
        assert!(e.to_string().starts_with("c.txt:2: timestamp"), "{e}");
        let e = parse_capture("c.txt", "hello\n".as_bytes()).unwrap_err();
        assert_eq!(e.line(), 1);
        let e = parse_capture("c.txt", "# agriloc-capture v1 lidar\n".as_bytes()).unwrap_err();
        assert!(e.to_string().contains("unknown sensor"), "{e}");
        let e = parse_capture(
            "c.txt",
            "# agriloc-capture v1 px4flow\n1 00 nan\n".as_bytes(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("finite"), "{e}");
        let e =
            parse_capture("c.txt", "# agriloc-capture v1 px4flow\n1 zz\n".as_bytes()).unwrap_err();
        assert!(e.to_string().contains("not a hex byte"), "{e}");
    }

    #[test]
    fn non_ascii_in_a_hex_field_is_an_error_not_a_panic() {
        // "aé0" has an even byte length (4) but a character boundary inside its first pair.
        let e = parse_capture(
            "c.txt",
            "# agriloc-capture v1 px4flow\n1 a\u{e9}0\n".as_bytes(),
        )
        .unwrap_err();
        assert_eq!(e.line(), 2);
        assert!(e.to_string().contains("not a hex byte"), "{e}");
        assert!(decode_hex("\u{e9}\u{e9}").is_err());
        assert_eq!(decode_hex("00fFa5"), Ok(vec![0x00, 0xff, 0xa5]));
        assert!(
            decode_hex("+1").is_err(),
            "from_str_radix would accept a sign"
        );
    }

    #[test]
    fn a_cut_off_last_line_is_skipped_and_counted() {
        // Power lost while the writer was in the middle of a line.
        let c = parse_capture(
            "c",
            "# agriloc-capture v1 odometer edges=both\n5 rising\n# missed 2\n9 falling\n12 ris"
                .as_bytes(),
        )
        .unwrap();
        assert_eq!(c.truncated_lines, 1);
        let events: Vec<_> = c.records.iter().map(|r| r.event.clone()).collect();
        assert_eq!(
            events,
            [
                CaptureEvent::Edge { rising: true },
                CaptureEvent::Missed(2),
                CaptureEvent::Edge { rising: false }
            ]
        );
        // Even a cut that still parses is not trusted (a shortened reference or byte string).
        let c =
            parse_capture("c", "# agriloc-capture v1 px4flow\n5 00ff\n6 00".as_bytes()).unwrap();
        assert_eq!((c.records.len(), c.truncated_lines), (1, 1));
        // A complete file has none; a bad line inside the file is still an error.
        let c = parse_capture("c", "# agriloc-capture v1 px4flow\n5 00ff\n".as_bytes()).unwrap();
        assert_eq!((c.records.len(), c.truncated_lines), (1, 0));
        let e =
            parse_capture("c", "# agriloc-capture v1 px4flow\n5 0\n6 00".as_bytes()).unwrap_err();
        assert_eq!(e.line(), 2);
        let e = parse_capture(
            "c",
            "# agriloc-capture v1 odometer\n# missed x\n".as_bytes(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("bad gap comment"), "{e}");
    }

    #[test]
    fn a_missing_header_key_is_named() {
        let c = parse_capture(
            "o.cap",
            "# agriloc-capture v1 odometer t0_ns=77\n".as_bytes(),
        )
        .unwrap();
        let e = c
            .header
            .require::<String>("edges", "to count the distance")
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "o.cap: the capture header lacks edges=..., needed to count the distance; add it to the first line"
        );
        assert_eq!(c.header.recorded_t0(Some(5)), Ok((77, true)));
        let old = parse_capture("o.cap", "# agriloc-capture v1 odometer\n".as_bytes()).unwrap();
        assert_eq!(old.header.recorded_t0(Some(5)), Ok((5, false)));
        assert!(matches!(
            old.header.expect_sensor(CaptureSensor::Px4flow),
            Err(CaptureError::WrongSensor {
                found: "odometer",
                ..
            })
        ));
    }
}
