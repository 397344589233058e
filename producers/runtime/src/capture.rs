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
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::Path;

/// Sensors that use this format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaptureSensor {
    Px4flow,
    Hmc5883l,
    Odometer,
}

impl CaptureSensor {
    pub fn name(self) -> &'static str {
        match self {
            Self::Px4flow => "px4flow",
            Self::Hmc5883l => "hmc5883l",
            Self::Odometer => "odometer",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "px4flow" => Some(Self::Px4flow),
            "hmc5883l" => Some(Self::Hmc5883l),
            "odometer" => Some(Self::Odometer),
            _ => None,
        }
    }
}

/// The header line.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureHeader {
    pub sensor: CaptureSensor,
    /// `key=value` settings, sorted by key (deterministic output).
    pub keys: BTreeMap<String, String>,
}

impl CaptureHeader {
    pub fn new(sensor: CaptureSensor) -> Self {
        Self {
            sensor,
            keys: BTreeMap::new(),
        }
    }
    pub fn with(mut self, key: &str, value: impl ToString) -> Self {
        self.keys.insert(key.to_owned(), value.to_string());
        self
    }
    /// A header value parsed as `T`; the error names the key.
    pub fn get<T: core::str::FromStr>(&self, key: &str) -> Result<Option<T>, String> {
        match self.keys.get(key) {
            None => Ok(None),
            Some(v) => v
                .parse::<T>()
                .map(Some)
                .map_err(|_| format!("capture header: {key}={v} is not a valid value")),
        }
    }
}

/// What one line records.
#[derive(Debug, Clone, PartialEq)]
pub enum CaptureEvent {
    /// Bytes read in one bus transaction.
    Bytes(Vec<u8>),
    /// A GPIO edge.
    Edge { rising: bool },
}

#[derive(Debug, Clone, PartialEq)]
pub struct CaptureRecord {
    pub t_ns: u64,
    pub event: CaptureEvent,
    /// Optional reference value from the bench.
    pub reference: Option<f64>,
}

/// A capture could not be read; `line` is 1-based.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CaptureError {
    pub file: String,
    pub line: usize,
    pub message: String,
}

impl core::fmt::Display for CaptureError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{}:{}: {}", self.file, self.line, self.message)
    }
}

impl std::error::Error for CaptureError {}

/// Writes a capture. Lines are buffered; [`CaptureWriter::flush`] (or drop) writes them out.
pub struct CaptureWriter {
    out: BufWriter<Box<dyn Write + Send>>,
    line: String,
}

impl CaptureWriter {
    pub fn create(path: &Path, header: &CaptureHeader) -> std::io::Result<Self> {
        let f = std::fs::File::create(path)?;
        Self::new(Box::new(f), header)
    }

    pub fn new(out: Box<dyn Write + Send>, header: &CaptureHeader) -> std::io::Result<Self> {
        let mut w = Self {
            out: BufWriter::new(out),
            line: String::with_capacity(128),
        };
        let mut h = format!("# agriloc-capture v1 {}", header.sensor.name());
        for (k, v) in &header.keys {
            let _ = write!(h, " {k}={v}");
        }
        writeln!(w.out, "{h}")?;
        Ok(w)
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

/// Reads a whole capture file.
pub fn read_capture(path: &Path) -> Result<(CaptureHeader, Vec<CaptureRecord>), CaptureError> {
    let file = path.display().to_string();
    let f = std::fs::File::open(path).map_err(|e| CaptureError {
        file: file.clone(),
        line: 0,
        message: format!("cannot open: {e}"),
    })?;
    parse_capture(&file, BufReader::new(f))
}

/// Parses a capture from any reader (`file` names it in errors).
pub fn parse_capture(
    file: &str,
    input: impl BufRead,
) -> Result<(CaptureHeader, Vec<CaptureRecord>), CaptureError> {
    let err = |line: usize, message: String| CaptureError {
        file: file.to_owned(),
        line,
        message,
    };
    let mut header: Option<CaptureHeader> = None;
    let mut records = Vec::new();
    for (i, line) in input.lines().enumerate() {
        let n = i + 1;
        let line = line.map_err(|e| err(n, format!("read error: {e}")))?;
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
                        "unknown sensor {sensor_name:?} (expected px4flow, hmc5883l or odometer)"
                    ),
                )
            })?;
            let mut h = CaptureHeader::new(sensor);
            for kv in parts {
                let (k, v) = kv
                    .split_once('=')
                    .ok_or_else(|| err(n, format!("header item {kv:?} is not key=value")))?;
                h.keys.insert(k.to_owned(), v.to_owned());
            }
            header = Some(h);
            continue;
        }
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let mut parts = l.split_whitespace();
        let t = parts.next().unwrap_or("");
        let t_ns: u64 = t
            .parse()
            .map_err(|_| err(n, format!("timestamp {t:?} is not an integer number of ns")))?;
        let payload = parts
            .next()
            .ok_or_else(|| err(n, "missing bytes or edge after the timestamp".into()))?;
        let event = match payload {
            "rising" => CaptureEvent::Edge { rising: true },
            "falling" => CaptureEvent::Edge { rising: false },
            hex => CaptureEvent::Bytes(decode_hex(hex).map_err(|m| err(n, m))?),
        };
        let reference =
            match parts.next() {
                None => None,
                Some(r) => Some(r.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(
                    || err(n, format!("reference value {r:?} is not a finite number")),
                )?),
            };
        if let Some(extra) = parts.next() {
            return Err(err(n, format!("unexpected field {extra:?}")));
        }
        records.push(CaptureRecord {
            t_ns,
            event,
            reference,
        });
    }
    let header = header.ok_or_else(|| err(1, "empty file: no capture header".into()))?;
    Ok((header, records))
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
        let (h2, recs) = parse_capture("x", text.as_bytes()).unwrap();
        assert_eq!(h2, h);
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
    fn edges_parse() {
        let text = "# agriloc-capture v1 odometer magnets_per_turn=4 wheel_circumference_m=1.25\n# a comment\n\n5 rising\n9 falling 1.5\n";
        let (h, r) = parse_capture("o", text.as_bytes()).unwrap();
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
        assert_eq!((e.line, e.file.as_str()), (2, "c.txt"));
        assert!(e.message.contains("odd number"), "{e}");
        let e =
            parse_capture("c.txt", "# agriloc-capture v1 px4flow\nx 00\n".as_bytes()).unwrap_err();
        assert!(e.to_string().starts_with("c.txt:2: timestamp"), "{e}");
        let e = parse_capture("c.txt", "hello\n".as_bytes()).unwrap_err();
        assert_eq!(e.line, 1);
        let e = parse_capture("c.txt", "# agriloc-capture v1 lidar\n".as_bytes()).unwrap_err();
        assert!(e.message.contains("unknown sensor"), "{e}");
        let e = parse_capture(
            "c.txt",
            "# agriloc-capture v1 px4flow\n1 00 nan\n".as_bytes(),
        )
        .unwrap_err();
        assert!(e.message.contains("finite"), "{e}");
        let e =
            parse_capture("c.txt", "# agriloc-capture v1 px4flow\n1 zz\n".as_bytes()).unwrap_err();
        assert!(e.message.contains("not a hex byte"), "{e}");
    }

    #[test]
    fn non_ascii_in_a_hex_field_is_an_error_not_a_panic() {
        // "aé0" has an even byte length (4) but a character boundary inside its first pair.
        let e = parse_capture(
            "c.txt",
            "# agriloc-capture v1 px4flow\n1 a\u{e9}0\n".as_bytes(),
        )
        .unwrap_err();
        assert_eq!(e.line, 2);
        assert!(e.message.contains("not a hex byte"), "{e}");
        assert!(decode_hex("\u{e9}\u{e9}").is_err());
        assert_eq!(decode_hex("00fFa5"), Ok(vec![0x00, 0xff, 0xa5]));
        assert!(
            decode_hex("+1").is_err(),
            "from_str_radix would accept a sign"
        );
    }
}
