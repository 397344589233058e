//! NTRIP client: RTK corrections from a caster (Centipede, a commercial network, RTKLIB's
//! `str2str`) to the receiver.
//!
//! * NTRIP 1.0 (`ICY 200 OK`, then the raw stream) and 2.0 (HTTP/1.1, `Ntrip-Version:
//!   Ntrip/2.0`, the stream usually in `Transfer-Encoding: chunked`): the request is 2.0 unless
//!   `version = 1`, and either answer is understood (a 1.0 caster answers a 2.0 request with ICY).
//! * Source table (`GET /`), basic authentication with the password read from a file (never on
//!   a command line), GGA upload every `gga_interval_s` for network (VRS) casters, which compute
//!   the corrections for the rover's position.
//! * Every RTCM3 frame is checked by CRC-24Q (the [`Framer`]) before it is handed on: a corrupt
//!   frame is counted and dropped, never written to the receiver.
//! * A lost or silent connection is reconnected with exponential backoff (0.5 s → 30 s).
//!
//! Runs in a thread of the GNSS producer (see the README for why not a separate process); the
//! receiver's own verdict on what it got (UBX-RXM-RTCM) is counted by the decoder.

use std::fmt;
use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::Deserialize;
use shm_types::clock::monotonic_ns;
use shm_types::{GnssFix, Health};

use crate::framer::{Frame, Framer, FramerEvent};

/// `[sensors.gnss] ntrip = { ... }` (or `ntrip={caster="...", ...}` on a command line).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NtripSettings {
    /// Host name or address of the caster.
    pub caster: String,
    #[serde(default = "default_port")]
    pub port: u16,
    pub mountpoint: String,
    #[serde(default)]
    pub user: Option<String>,
    /// A file holding the password (its first line); needs `user`.
    #[serde(default)]
    pub password_file: Option<PathBuf>,
    /// Send the rover's position as NMEA GGA this often (network/VRS casters need it); 0: never.
    #[serde(default = "default_gga_interval")]
    pub gga_interval_s: f64,
    /// Protocol of the request: 2 (HTTP/1.1, chunked) or 1 (ICY).
    #[serde(default = "default_version")]
    pub version: u8,
    /// No byte for this long: the connection is dropped and reopened.
    #[serde(default = "default_timeout")]
    pub timeout_s: f64,
    /// Write the corrections to this serial device (e.g. the rover's second UART, wired to a
    /// second host port) instead of the GNSS producer's own `device`.
    #[serde(default)]
    pub corrections_device: Option<String>,
    /// Baud rate of `corrections_device` [default: the producer's `baud`].
    #[serde(default)]
    pub corrections_baud: Option<u32>,
}

fn default_port() -> u16 {
    2101
}
fn default_gga_interval() -> f64 {
    10.0
}
fn default_version() -> u8 {
    2
}
fn default_timeout() -> f64 {
    10.0
}

impl NtripSettings {
    /// Checks ranges; errors name the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.caster.is_empty() || self.caster.contains(['/', ' ']) {
            return Err(
                "gnss setting ntrip.caster: a host name or address (no scheme, no path)".into(),
            );
        }
        if self.port == 0 {
            return Err("gnss setting ntrip.port: must be 1..65535".into());
        }
        if self.mountpoint.is_empty()
            || !self
                .mountpoint
                .bytes()
                .all(|c| c.is_ascii_alphanumeric() || b"-_.".contains(&c))
        {
            return Err(format!(
                "gnss setting ntrip.mountpoint: {:?} is not a mountpoint name (letters, digits, - _ .)",
                self.mountpoint
            ));
        }
        if !(self.gga_interval_s.is_finite() && (0.0..=3600.0).contains(&self.gga_interval_s)) {
            return Err("gnss setting ntrip.gga_interval_s: must be within 0..3600".into());
        }
        if !matches!(self.version, 1 | 2) {
            return Err("gnss setting ntrip.version: 1 or 2".into());
        }
        if !(self.timeout_s.is_finite() && (0.5..=600.0).contains(&self.timeout_s)) {
            return Err("gnss setting ntrip.timeout_s: must be within 0.5..600".into());
        }
        if self.password_file.is_some() && self.user.is_none() {
            return Err("gnss setting ntrip.password_file needs ntrip.user".into());
        }
        if self.corrections_baud == Some(0) {
            return Err("gnss setting ntrip.corrections_baud: must be > 0".into());
        }
        Ok(())
    }

    /// `user:password` for basic authentication, the password read from `password_file`.
    pub fn credentials(&self) -> Result<Option<(String, String)>, NtripError> {
        let Some(user) = &self.user else {
            return Ok(None);
        };
        let password = match &self.password_file {
            None => String::new(),
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| NtripError::PasswordFile {
                    path: p.display().to_string(),
                    reason: e.to_string(),
                })?;
                text.lines().next().unwrap_or("").trim_end().to_owned()
            }
        };
        Ok(Some((user.clone(), password)))
    }
}

/// What went wrong talking to a caster.
#[derive(Debug, Clone, PartialEq)]
pub enum NtripError {
    /// The password file cannot be read.
    PasswordFile { path: String, reason: String },
    /// Name resolution or TCP connect failed.
    Connect { addr: String, reason: String },
    /// The caster refused the credentials (401).
    Unauthorized {
        addr: String,
        mountpoint: String,
        user: Option<String>,
    },
    /// The mountpoint is not served: a 1.0 caster answers with its source table, 2.0 with 404.
    NoMountpoint {
        addr: String,
        mountpoint: String,
        listed: Vec<String>,
    },
    /// Any other status line or a malformed header.
    BadResponse { addr: String, what: String },
    /// The chunked transfer coding is malformed.
    Chunked { what: String },
    /// The connection was closed or failed after the request.
    Io { addr: String, reason: String },
    /// No byte for `timeout_s`.
    Silent { addr: String, timeout_s: f64 },
}

impl fmt::Display for NtripError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::PasswordFile { path, reason } => {
                write!(f, "ntrip password_file {path}: {reason}")
            }
            Self::Connect { addr, reason } => {
                write!(f, "ntrip caster {addr}: cannot connect: {reason}")
            }
            Self::Unauthorized {
                addr,
                mountpoint,
                user,
            } => write!(
                f,
                "ntrip caster {addr}: 401 Unauthorized for /{mountpoint} as {}: check ntrip.user and the password in ntrip.password_file",
                user.as_deref()
                    .map_or("an anonymous user".to_owned(), |u| format!("user {u:?}"))
            ),
            Self::NoMountpoint {
                addr,
                mountpoint,
                listed,
            } => write!(
                f,
                "ntrip caster {addr}: no mountpoint /{mountpoint} (its source table lists: {})",
                if listed.is_empty() {
                    "nothing".to_owned()
                } else {
                    listed.join(", ")
                }
            ),
            Self::BadResponse { addr, what } => write!(f, "ntrip caster {addr}: {what}"),
            Self::Chunked { what } => write!(f, "ntrip: bad chunked transfer coding: {what}"),
            Self::Io { addr, reason } => write!(f, "ntrip caster {addr}: {reason}"),
            Self::Silent { addr, timeout_s } => {
                write!(f, "ntrip caster {addr}: no data for {timeout_s} s")
            }
        }
    }
}

impl std::error::Error for NtripError {}

/// RFC 4648 base64 (for `Authorization: Basic`).
pub fn base64(data: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(data.len().div_ceil(3) * 4);
    for c in data.chunks(3) {
        let b = [c[0], *c.get(1).unwrap_or(&0), *c.get(2).unwrap_or(&0)];
        let v = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for i in 0..4 {
            if i <= c.len() {
                out.push(A[(v >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// The request for `path` ("" for the source table).
pub fn request(s: &NtripSettings, path: &str, creds: Option<&(String, String)>) -> String {
    let mut r = if s.version == 1 {
        format!(
            "GET /{path} HTTP/1.0\r\nUser-Agent: NTRIP agriloc/{}\r\n",
            env!("CARGO_PKG_VERSION")
        )
    } else {
        format!(
            "GET /{path} HTTP/1.1\r\nHost: {}:{}\r\nNtrip-Version: Ntrip/2.0\r\nUser-Agent: NTRIP agriloc/{}\r\nConnection: close\r\n",
            s.caster,
            s.port,
            env!("CARGO_PKG_VERSION")
        )
    };
    if let Some((u, p)) = creds {
        r.push_str("Authorization: Basic ");
        r.push_str(&base64(format!("{u}:{p}").as_bytes()));
        r.push_str("\r\n");
    }
    r.push_str("\r\n");
    r
}

/// The caster's answer, up to the end of its header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ResponseHead {
    /// `ICY`, `SOURCETABLE`, `HTTP/1.0` or `HTTP/1.1`.
    pub protocol: String,
    pub status: u16,
    pub reason: String,
    /// (lower-case name, value).
    pub headers: Vec<(String, String)>,
}

impl ResponseHead {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_str())
    }
    pub fn chunked(&self) -> bool {
        self.header("transfer-encoding")
            .is_some_and(|v| v.to_ascii_lowercase().contains("chunked"))
    }
    pub fn is_sourcetable(&self) -> bool {
        self.protocol == "SOURCETABLE"
            || self
                .header("content-type")
                .is_some_and(|v| v.contains("sourcetable"))
    }
}

/// Largest response head accepted (a caster's headers are a few hundred bytes).
const MAX_HEAD: usize = 8192;

/// Parses a response head from `buf` if complete: `Some((head, body_offset))`.
///
/// `ICY 200 OK` may be followed directly by data (str2str) or by headers and an empty line:
/// the head ends at the first line ending, and a following empty line is skipped.
pub fn parse_head(buf: &[u8]) -> Result<Option<(ResponseHead, usize)>, String> {
    let Some(first_end) = find(buf, b"\r\n") else {
        if buf.len() > MAX_HEAD {
            return Err("response line longer than 8 KiB".into());
        }
        return Ok(None);
    };
    let line =
        std::str::from_utf8(&buf[..first_end]).map_err(|_| "status line is not text".to_owned())?;
    let mut parts = line.splitn(3, ' ');
    let protocol = parts.next().unwrap_or("").to_owned();
    let status_s = parts.next().unwrap_or("");
    let reason = parts.next().unwrap_or("").to_owned();
    if !matches!(
        protocol.as_str(),
        "ICY" | "SOURCETABLE" | "HTTP/1.0" | "HTTP/1.1"
    ) {
        return Err(format!("unexpected status line {:?}", truncate(line, 60)));
    }
    let status: u16 = status_s
        .parse()
        .map_err(|_| format!("bad status code in {:?}", truncate(line, 60)))?;
    let mut pos = first_end + 2;
    let mut headers = Vec::new();
    if protocol == "ICY" {
        // Raw stream at once, or headers then an empty line.
        if buf.len() < pos + 2 {
            return Ok(None);
        }
        if &buf[pos..pos + 2] == b"\r\n" {
            return Ok(Some((head(protocol, status, reason, headers), pos + 2)));
        }
        if buf[pos] == 0xD3 || !buf[pos].is_ascii_alphabetic() {
            return Ok(Some((head(protocol, status, reason, headers), pos)));
        }
    }
    loop {
        let Some(end) = find(&buf[pos..], b"\r\n") else {
            if buf.len() > MAX_HEAD {
                return Err("response header longer than 8 KiB".into());
            }
            return Ok(None);
        };
        let l = &buf[pos..pos + end];
        pos += end + 2;
        if l.is_empty() {
            return Ok(Some((head(protocol, status, reason, headers), pos)));
        }
        let l = std::str::from_utf8(l).map_err(|_| "header line is not text".to_owned())?;
        let Some((n, v)) = l.split_once(':') else {
            return Err(format!("header line without ':': {:?}", truncate(l, 60)));
        };
        headers.push((n.trim().to_ascii_lowercase(), v.trim().to_owned()));
        if headers.len() > 100 {
            return Err("more than 100 header lines".into());
        }
    }
}

fn head(
    protocol: String,
    status: u16,
    reason: String,
    headers: Vec<(String, String)>,
) -> ResponseHead {
    ResponseHead {
        protocol,
        status,
        reason,
        headers,
    }
}

fn truncate(s: &str, n: usize) -> &str {
    match s.char_indices().nth(n) {
        Some((i, _)) => &s[..i],
        None => s,
    }
}

fn find(h: &[u8], n: &[u8]) -> Option<usize> {
    h.windows(n.len()).position(|w| w == n)
}

/// Incremental decoder of the HTTP/1.1 chunked transfer coding (any split of the input gives
/// the same output).
#[derive(Debug, Default, Clone)]
pub struct ChunkedDecoder {
    state: ChunkState,
    size_line: Vec<u8>,
    /// The terminating zero-size chunk was read.
    pub done: bool,
}

#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
enum ChunkState {
    #[default]
    Size,
    Data(usize),
    DataCr,
    DataLf,
    Trailer,
}

impl ChunkedDecoder {
    /// Decodes `input`, appending the payload to `out`.
    pub fn feed(&mut self, mut input: &[u8], out: &mut Vec<u8>) -> Result<(), NtripError> {
        let bad = |what: String| NtripError::Chunked { what };
        while let Some((&c, rest)) = input.split_first() {
            if self.done {
                return Ok(());
            }
            match self.state {
                ChunkState::Size => {
                    input = rest;
                    if c != b'\n' {
                        if self.size_line.len() >= 64 {
                            return Err(bad("chunk-size line longer than 64 bytes".into()));
                        }
                        self.size_line.push(c);
                        continue;
                    }
                    let line = std::mem::take(&mut self.size_line);
                    let line = line.strip_suffix(b"\r").unwrap_or(&line);
                    // Chunk extensions (`;name=value`) are ignored.
                    let hex = line.split(|&b| b == b';').next().unwrap_or(&[]);
                    let hex = std::str::from_utf8(hex).unwrap_or("").trim();
                    let n = usize::from_str_radix(hex, 16)
                        .ok()
                        .filter(|_| !hex.is_empty() && hex.len() <= 8)
                        .ok_or_else(|| {
                            bad(format!(
                                "chunk size {:?} is not hexadecimal",
                                String::from_utf8_lossy(line)
                            ))
                        })?;
                    self.state = if n == 0 {
                        ChunkState::Trailer
                    } else {
                        ChunkState::Data(n)
                    };
                }
                ChunkState::Data(n) => {
                    let k = n.min(input.len());
                    out.extend_from_slice(&input[..k]);
                    input = &input[k..];
                    self.state = if k == n {
                        ChunkState::DataCr
                    } else {
                        ChunkState::Data(n - k)
                    };
                }
                ChunkState::DataCr => {
                    input = rest;
                    self.state = match c {
                        b'\r' => ChunkState::DataLf,
                        b'\n' => ChunkState::Size,
                        _ => {
                            return Err(bad(format!(
                                "byte 0x{c:02X} after a chunk instead of CRLF"
                            )));
                        }
                    };
                }
                ChunkState::DataLf => {
                    input = rest;
                    if c != b'\n' {
                        return Err(bad(format!(
                            "byte 0x{c:02X} after a chunk's CR instead of LF"
                        )));
                    }
                    self.state = ChunkState::Size;
                }
                ChunkState::Trailer => {
                    // Trailer fields are not used; the stream ends here.
                    input = rest;
                    self.done = true;
                }
            }
        }
        Ok(())
    }
}

/// One source-table `STR` line: a mountpoint and what it serves.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamEntry {
    pub mountpoint: String,
    pub identifier: String,
    pub format: String,
    pub format_details: String,
    pub nmea_required: bool,
    pub fields: Vec<String>,
}

/// Parses a source table (`STR;...`, `CAS;...`, `NET;...` lines up to `ENDSOURCETABLE`).
pub fn parse_sourcetable(text: &str) -> Vec<StreamEntry> {
    text.lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.trim_end().split(';').collect();
            (f.first() == Some(&"STR") && f.len() >= 2 && !f[1].is_empty()).then(|| StreamEntry {
                mountpoint: f[1].to_owned(),
                identifier: f.get(2).unwrap_or(&"").to_string(),
                format: f.get(3).unwrap_or(&"").to_string(),
                format_details: f.get(4).unwrap_or(&"").to_string(),
                nmea_required: f.get(11) == Some(&"1"),
                fields: f.iter().map(|s| s.to_string()).collect(),
            })
        })
        .collect()
}

/// The rover position an NMEA GGA sentence is made from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GgaFix {
    pub itow_ms: u32,
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub hmsl_m: f64,
    pub height_m: f64,
    /// GGA quality: 0 none, 1 GNSS, 2 DGNSS, 4 RTK fixed, 5 RTK float.
    pub quality: u8,
    pub num_sv: u8,
    pub hdop: f64,
}

impl GgaFix {
    pub fn from_fix(f: &GnssFix) -> Option<Self> {
        if f.fix_type < 2 || !f.has(GnssFix::FLAG_GNSS_FIX_OK) {
            return None;
        }
        let quality = match f.carr_soln {
            2 => 4,
            1 => 5,
            _ if f.has(GnssFix::FLAG_DIFF_SOLN) => 2,
            _ => 1,
        };
        Some(Self {
            itow_ms: f.itow_ms,
            lat_deg: f.lat_deg,
            lon_deg: f.lon_deg,
            hmsl_m: f.hmsl_m,
            height_m: f.height_m,
            quality,
            num_sv: f.num_sv,
            hdop: f.p_dop,
        })
    }
}

/// GPS − UTC since 2017 (leap seconds); GGA carries UTC.
const GPS_UTC_LEAP_S: i64 = 18;

/// `$GPGGA,...*HH\r\n` for `f` (time of day from its iTOW).
pub fn gga_sentence(f: &GgaFix) -> String {
    let t_ms = (i64::from(f.itow_ms) - GPS_UTC_LEAP_S * 1000).rem_euclid(86_400_000);
    let (h, m, s) = (
        t_ms / 3_600_000,
        t_ms / 60_000 % 60,
        (t_ms % 60_000) as f64 / 1000.0,
    );
    let ll = |v: f64, deg_w: usize, pos: char, neg: char| {
        let a = v.abs();
        let d = a.trunc();
        let mins = (a - d) * 60.0;
        format!(
            "{:0w$}{:08.5},{}",
            d as u32,
            mins,
            if v >= 0.0 { pos } else { neg },
            w = deg_w
        )
    };
    let body = format!(
        "GPGGA,{h:02}{m:02}{s:05.2},{},{},{},{:02},{:.1},{:.3},M,{:.3},M,,",
        ll(f.lat_deg, 2, 'N', 'S'),
        ll(f.lon_deg, 3, 'E', 'W'),
        f.quality,
        f.num_sv.min(99),
        f.hdop.clamp(0.0, 99.9),
        f.hmsl_m,
        f.height_m - f.hmsl_m,
    );
    let ck = body.bytes().fold(0u8, |a, b| a ^ b);
    format!("${body}*{ck:02X}\r\n")
}

/// Where checked RTCM3 frames go.
pub trait CorrectionSink: Send {
    /// Hands on one complete, CRC-checked frame; false if it was dropped (full, port down).
    fn send_frame(&mut self, frame: &[u8]) -> bool;
}

/// A bounded byte queue from the NTRIP thread to the GNSS producer's loop, which writes it to
/// the receiver's port between reads (one port, one writer; the loop does not allocate).
pub struct CorrectionQueue {
    inner: Mutex<Ring>,
}

struct Ring {
    buf: Box<[u8]>,
    head: usize,
    len: usize,
}

/// Bytes the queue holds: several seconds of a typical 1 Hz MSM stream (~1–3 kB/s).
pub const QUEUE_BYTES: usize = 16 * 1024;

impl Default for CorrectionQueue {
    fn default() -> Self {
        Self::new(QUEUE_BYTES)
    }
}

impl CorrectionQueue {
    pub fn new(capacity: usize) -> Self {
        Self {
            inner: Mutex::new(Ring {
                buf: vec![0; capacity.max(1)].into_boxed_slice(),
                head: 0,
                len: 0,
            }),
        }
    }

    /// Appends a whole frame, or nothing if it does not fit (a partial frame would corrupt the
    /// receiver's input).
    pub fn push(&self, data: &[u8]) -> bool {
        let Ok(mut r) = self.inner.lock() else {
            return false;
        };
        let cap = r.buf.len();
        if data.len() > cap - r.len {
            return false;
        }
        for &b in data {
            let i = (r.head + r.len) % cap;
            r.buf[i] = b;
            r.len += 1;
        }
        true
    }

    /// Moves up to `out.len()` bytes out; returns how many.
    pub fn pop(&self, out: &mut [u8]) -> usize {
        let Ok(mut r) = self.inner.lock() else {
            return 0;
        };
        let cap = r.buf.len();
        let n = out.len().min(r.len);
        for o in out.iter_mut().take(n) {
            *o = r.buf[r.head];
            r.head = (r.head + 1) % cap;
        }
        r.len -= n;
        n
    }

    pub fn len(&self) -> usize {
        self.inner.lock().map_or(0, |r| r.len)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl CorrectionSink for Arc<CorrectionQueue> {
    fn send_frame(&mut self, frame: &[u8]) -> bool {
        self.push(frame)
    }
}

/// Writes to a serial device of its own (a second UART), reopening it when it fails.
pub struct PortSink {
    path: String,
    baud: u32,
    port: Option<Box<dyn serialport::SerialPort>>,
    next_open_ns: u64,
}

impl PortSink {
    pub fn open(path: &str, baud: u32) -> Result<Self, String> {
        let port = serialport::new(path, baud)
            .timeout(Duration::from_millis(200))
            .open()
            .map_err(|e| format!("ntrip corrections_device {path} at {baud} Bd: {e}"))?;
        Ok(Self {
            path: path.to_owned(),
            baud,
            port: Some(port),
            next_open_ns: 0,
        })
    }
}

impl CorrectionSink for PortSink {
    fn send_frame(&mut self, frame: &[u8]) -> bool {
        if self.port.is_none() {
            let now = monotonic_ns();
            if now < self.next_open_ns {
                return false;
            }
            self.port = serialport::new(&self.path, self.baud)
                .timeout(Duration::from_millis(200))
                .open()
                .ok();
            if self.port.is_none() {
                self.next_open_ns = now + 1_000_000_000;
                return false;
            }
        }
        let ok = self
            .port
            .as_mut()
            .is_some_and(|p| p.write_all(frame).and_then(|()| p.flush()).is_ok());
        if !ok {
            self.port = None;
        }
        ok
    }
}

/// Counters of the client, shared with the producer's health report.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NtripStats {
    pub connected: bool,
    /// Successful connections (the first one included).
    pub connects: u64,
    pub connect_failures: u64,
    pub disconnects: u64,
    pub auth_failures: u64,
    /// Stream bytes after the response head (chunk framing removed).
    pub bytes_in: u64,
    pub frames_ok: u64,
    pub frames_bad_crc: u64,
    /// Checked frames the sink did not take (queue full, corrections port down).
    pub frames_dropped: u64,
    /// Bytes that belong to no RTCM3 frame.
    pub junk_bytes: u64,
    pub gga_sent: u64,
    /// Monotonic time of the last checked frame.
    pub last_frame_ns: Option<u64>,
    /// Message number of the last checked frame.
    pub last_msg_type: u16,
    /// Stream bytes per second over the last full second.
    pub bytes_per_s: f64,
    pub last_error: Option<String>,
}

/// State shared between the NTRIP thread and the producer.
#[derive(Default)]
pub struct NtripShared {
    pub stats: Mutex<NtripStats>,
    /// The latest rover fix, for GGA.
    pub fix: Mutex<Option<GgaFix>>,
    pub stop: AtomicBool,
}

impl NtripShared {
    /// Called by the producer for each published fix (no allocation: a copy under a lock).
    pub fn set_fix(&self, f: &GnssFix) {
        if let Some(g) = GgaFix::from_fix(f)
            && let Ok(mut slot) = self.fix.lock()
        {
            *slot = Some(g);
        }
    }

    fn with_stats(&self, f: impl FnOnce(&mut NtripStats)) {
        if let Ok(mut s) = self.stats.lock() {
            f(&mut s);
        }
    }

    pub fn snapshot(&self) -> NtripStats {
        self.stats.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Writes the `ntrip_*` counters (age of corrections, bytes/s, ...) into a health report;
    /// returns the last error while disconnected.
    pub fn report(&self, now_ns: u64, h: &mut Health) -> bool {
        let Ok(s) = self.stats.lock() else {
            return false;
        };
        for (name, v) in [
            ("ntrip_connected", i64::from(s.connected)),
            ("ntrip_connects", s.connects as i64),
            ("ntrip_connect_failures", s.connect_failures as i64),
            ("ntrip_disconnects", s.disconnects as i64),
            ("ntrip_auth_failures", s.auth_failures as i64),
            ("ntrip_bytes", s.bytes_in as i64),
            ("ntrip_bytes_per_s", s.bytes_per_s.round() as i64),
            ("ntrip_frames", s.frames_ok as i64),
            ("ntrip_bad_crc", s.frames_bad_crc as i64),
            ("ntrip_dropped", s.frames_dropped as i64),
            ("ntrip_gga_sent", s.gga_sent as i64),
            ("ntrip_last_msg_type", i64::from(s.last_msg_type)),
            // -1 until the first frame.
            (
                "ntrip_age_ms",
                s.last_frame_ns
                    .map_or(-1, |t| (now_ns.saturating_sub(t) / 1_000_000) as i64),
            ),
        ] {
            h.set_counter(name, v);
        }
        if !s.connected
            && let Some(e) = &s.last_error
        {
            h.set_message(e);
            return true;
        }
        false
    }
}

const BACKOFF_MIN_MS: u64 = 500;
const BACKOFF_MAX_MS: u64 = 30_000;

/// Reconnect waits: 0.5 s, doubling to 30 s after each failure; back to 0.5 s after a
/// connection that delivered data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    pub delay_ms: u64,
}

impl Default for Backoff {
    fn default() -> Self {
        Self {
            delay_ms: BACKOFF_MIN_MS,
        }
    }
}

impl Backoff {
    pub fn failed(&mut self) {
        self.delay_ms = (self.delay_ms * 2).min(BACKOFF_MAX_MS);
    }
    pub fn succeeded(&mut self) {
        self.delay_ms = BACKOFF_MIN_MS;
    }
}

fn addr_of(s: &NtripSettings) -> String {
    format!("{}:{}", s.caster, s.port)
}

fn connect(s: &NtripSettings) -> Result<TcpStream, NtripError> {
    let addr = addr_of(s);
    let err = |reason: String| NtripError::Connect {
        addr: addr.clone(),
        reason,
    };
    let addrs: Vec<_> = addr
        .to_socket_addrs()
        .map_err(|e| err(e.to_string()))?
        .collect();
    let mut last = "no address".to_owned();
    for a in addrs {
        match TcpStream::connect_timeout(&a, Duration::from_secs(5)) {
            Ok(t) => {
                // Bounded reads: a stop request and a silent caster are noticed.
                let _ = t.set_read_timeout(Some(Duration::from_millis(200)));
                let _ = t.set_write_timeout(Some(Duration::from_secs(5)));
                let _ = t.set_nodelay(true);
                return Ok(t);
            }
            Err(e) => last = e.to_string(),
        }
    }
    Err(err(last))
}

/// Reads until the response head is complete; returns it and the body bytes read with it.
fn read_head(t: &mut TcpStream, s: &NtripSettings) -> Result<(ResponseHead, Vec<u8>), NtripError> {
    let addr = addr_of(s);
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    let deadline = monotonic_ns() + (s.timeout_s * 1e9) as u64;
    loop {
        match parse_head(&buf) {
            Ok(Some((h, off))) => return Ok((h, buf[off..].to_vec())),
            Ok(None) => {}
            Err(what) => return Err(NtripError::BadResponse { addr, what }),
        }
        match t.read(&mut chunk) {
            Ok(0) => {
                // A 1.0 caster may close right after a short status line without CRLF.
                let text = String::from_utf8_lossy(&buf);
                if let Some(status) = text.lines().next().filter(|l| !l.is_empty()) {
                    if status.contains(" 401") {
                        return Err(NtripError::Unauthorized {
                            addr,
                            mountpoint: s.mountpoint.clone(),
                            user: s.user.clone(),
                        });
                    }
                    return Err(NtripError::BadResponse {
                        addr,
                        what: format!("closed after {:?}", truncate(status, 80)),
                    });
                }
                return Err(NtripError::Io {
                    addr,
                    reason: "closed the connection without an answer".into(),
                });
            }
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e) if is_timeout(&e) => {
                if monotonic_ns() > deadline {
                    return Err(NtripError::Silent {
                        addr,
                        timeout_s: s.timeout_s,
                    });
                }
            }
            Err(e) => {
                return Err(NtripError::Io {
                    addr,
                    reason: e.to_string(),
                });
            }
        }
    }
}

fn is_timeout(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock
            | std::io::ErrorKind::TimedOut
            | std::io::ErrorKind::Interrupted
    )
}

/// Reads the body to its end (source table): chunked, Content-Length or until close.
fn read_body(
    t: &mut TcpStream,
    s: &NtripSettings,
    head: &ResponseHead,
    first: Vec<u8>,
) -> Result<String, NtripError> {
    let addr = addr_of(s);
    let mut raw = first;
    let mut chunk = [0u8; 4096];
    let deadline = monotonic_ns() + (s.timeout_s * 1e9) as u64;
    let len: Option<usize> = head.header("content-length").and_then(|v| v.parse().ok());
    let mut body = Vec::new();
    let mut dec = ChunkedDecoder::default();
    loop {
        let complete = if head.chunked() {
            body.clear();
            dec = ChunkedDecoder::default();
            dec.feed(&raw, &mut body)?;
            dec.done
        } else {
            body.clone_from(&raw);
            len.is_some_and(|n| raw.len() >= n) || find(&raw, b"ENDSOURCETABLE").is_some()
        };
        if complete {
            break;
        }
        match t.read(&mut chunk) {
            Ok(0) => break,
            Ok(n) => raw.extend_from_slice(&chunk[..n]),
            Err(e) if is_timeout(&e) => {
                if monotonic_ns() > deadline {
                    return Err(NtripError::Silent {
                        addr,
                        timeout_s: s.timeout_s,
                    });
                }
            }
            Err(e) => {
                return Err(NtripError::Io {
                    addr,
                    reason: e.to_string(),
                });
            }
        }
        if raw.len() > 4 << 20 {
            return Err(NtripError::BadResponse {
                addr,
                what: "source table larger than 4 MiB".into(),
            });
        }
    }
    let _ = dec;
    Ok(String::from_utf8_lossy(&body).into_owned())
}

/// `GET /`: the caster's source table.
pub fn fetch_sourcetable(s: &NtripSettings) -> Result<Vec<StreamEntry>, NtripError> {
    let creds = s.credentials()?;
    let mut t = connect(s)?;
    let addr = addr_of(s);
    t.write_all(request(s, "", creds.as_ref()).as_bytes())
        .map_err(|e| NtripError::Io {
            addr: addr.clone(),
            reason: e.to_string(),
        })?;
    let (head, first) = read_head(&mut t, s)?;
    check_status(s, &head)?;
    if !head.is_sourcetable() && head.protocol != "HTTP/1.1" && head.protocol != "HTTP/1.0" {
        return Err(NtripError::BadResponse {
            addr,
            what: format!(
                "expected a source table, got {} {} {}",
                head.protocol, head.status, head.reason
            ),
        });
    }
    let text = read_body(&mut t, s, &head, first)?;
    Ok(parse_sourcetable(&text))
}

fn check_status(s: &NtripSettings, head: &ResponseHead) -> Result<(), NtripError> {
    let addr = addr_of(s);
    match head.status {
        200 => Ok(()),
        401 => Err(NtripError::Unauthorized {
            addr,
            mountpoint: s.mountpoint.clone(),
            user: s.user.clone(),
        }),
        404 => Err(NtripError::NoMountpoint {
            addr,
            mountpoint: s.mountpoint.clone(),
            listed: Vec::new(),
        }),
        c => Err(NtripError::BadResponse {
            addr,
            what: format!("answered {} {} {}", head.protocol, c, head.reason),
        }),
    }
}

/// One connection: request the mountpoint, then pass checked frames to `sink` until the
/// connection ends, the caster falls silent, or a stop is requested (`Ok`).
pub fn run_session(
    s: &NtripSettings,
    creds: Option<&(String, String)>,
    shared: &NtripShared,
    sink: &mut dyn CorrectionSink,
) -> Result<(), NtripError> {
    let addr = addr_of(s);
    let io = |e: std::io::Error| NtripError::Io {
        addr: addr.clone(),
        reason: e.to_string(),
    };
    let mut t = connect(s)?;
    t.write_all(request(s, &s.mountpoint, creds).as_bytes())
        .map_err(io)?;
    let (head, first) = read_head(&mut t, s)?;
    if head.is_sourcetable() {
        // A 1.0 caster's answer to an unknown mountpoint.
        let text = read_body(&mut t, s, &head, first).unwrap_or_default();
        return Err(NtripError::NoMountpoint {
            addr,
            mountpoint: s.mountpoint.clone(),
            listed: parse_sourcetable(&text)
                .into_iter()
                .map(|e| e.mountpoint)
                .collect(),
        });
    }
    check_status(s, &head)?;
    let chunked = head.chunked();
    shared.with_stats(|st| {
        st.connected = true;
        st.connects += 1;
        st.last_error = None;
    });
    let mut framer = Framer::new();
    let mut dechunk = ChunkedDecoder::default();
    let mut body = Vec::with_capacity(4096);
    let mut chunk = [0u8; 4096];
    let mut last_rx_ns = monotonic_ns();
    let mut next_gga_ns = 0u64;
    let (mut rate_t0, mut rate_b0) = (monotonic_ns(), 0u64);
    let mut pending = first;
    let timeout_ns = (s.timeout_s * 1e9) as u64;
    loop {
        if shared.stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        let now = monotonic_ns();
        if s.gga_interval_s > 0.0 && now >= next_gga_ns {
            let fix = shared.fix.lock().ok().and_then(|f| *f);
            if let Some(f) = fix {
                t.write_all(gga_sentence(&f).as_bytes()).map_err(io)?;
                shared.with_stats(|st| st.gga_sent += 1);
                next_gga_ns = now + (s.gga_interval_s * 1e9) as u64;
            }
        }
        if pending.is_empty() {
            match t.read(&mut chunk) {
                Ok(0) => {
                    return Err(NtripError::Io {
                        addr,
                        reason: "the caster closed the stream".into(),
                    });
                }
                Ok(n) => pending.extend_from_slice(&chunk[..n]),
                Err(e) if is_timeout(&e) => {}
                Err(e) => return Err(io(e)),
            }
        }
        let now = monotonic_ns();
        if !pending.is_empty() {
            last_rx_ns = now;
            body.clear();
            if chunked {
                dechunk.feed(&pending, &mut body)?;
            } else {
                body.extend_from_slice(&pending);
            }
            pending.clear();
            let mut stats = NtripStats::default();
            framer.push(now, &body, &mut |ev, _| match ev {
                FramerEvent::Frame(Frame::Rtcm3(f)) => {
                    stats.frames_ok += 1;
                    stats.last_msg_type = f.msg_type;
                    if !sink.send_frame(f.bytes) {
                        stats.frames_dropped += 1;
                    }
                }
                FramerEvent::Corrupt(crate::framer::Corruption::Rtcm3Crc { .. }) => {
                    stats.frames_bad_crc += 1;
                }
                // UBX or NMEA in a corrections stream is not for the receiver.
                _ => {}
            });
            let junk = framer.stats().junk_bytes;
            let n = body.len() as u64;
            shared.with_stats(|st| {
                st.bytes_in += n;
                st.frames_ok += stats.frames_ok;
                st.frames_bad_crc += stats.frames_bad_crc;
                st.frames_dropped += stats.frames_dropped;
                st.junk_bytes = junk;
                if stats.frames_ok > 0 {
                    st.last_frame_ns = Some(now);
                    st.last_msg_type = stats.last_msg_type;
                }
            });
            if dechunk.done {
                return Err(NtripError::Io {
                    addr,
                    reason: "the caster ended the chunked stream".into(),
                });
            }
        } else if now.saturating_sub(last_rx_ns) > timeout_ns {
            return Err(NtripError::Silent {
                addr,
                timeout_s: s.timeout_s,
            });
        }
        if now.saturating_sub(rate_t0) >= 1_000_000_000 {
            shared.with_stats(|st| {
                st.bytes_per_s = (st.bytes_in - rate_b0) as f64 * 1e9 / (now - rate_t0) as f64;
                rate_b0 = st.bytes_in;
            });
            rate_t0 = now;
        }
    }
}

/// The client loop: connect, stream, reconnect with backoff, until `shared.stop`.
pub fn run_client(s: &NtripSettings, shared: &NtripShared, sink: &mut dyn CorrectionSink) {
    let mut backoff = Backoff::default();
    while !shared.stop.load(Ordering::Relaxed) {
        let frames_before = shared.snapshot().frames_ok;
        let result = s
            .credentials()
            .and_then(|c| run_session(s, c.as_ref(), shared, sink));
        let was_connected = shared.snapshot().connected;
        let got_data = shared.snapshot().frames_ok > frames_before;
        let stopped = result.is_ok();
        shared.with_stats(|st| {
            st.connected = false;
            st.bytes_per_s = 0.0;
            if stopped {
                // A requested stop is neither a disconnect nor a failure.
            } else if was_connected {
                st.disconnects += 1;
            } else {
                st.connect_failures += 1;
            }
            if let Err(e) = &result {
                if matches!(e, NtripError::Unauthorized { .. }) {
                    st.auth_failures += 1;
                }
                st.last_error = Some(format!(
                    "{e}; retrying in {:.1} s",
                    backoff.delay_ms as f64 / 1e3
                ));
            }
        });
        if result.is_ok() && shared.stop.load(Ordering::Relaxed) {
            return;
        }
        if got_data {
            backoff.succeeded();
        }
        if let Err(e) = &result {
            eprintln!("{e}; retrying in {:.1} s", backoff.delay_ms as f64 / 1e3);
        }
        // Sleep in short steps so a stop is noticed.
        let wake = monotonic_ns() + backoff.delay_ms * 1_000_000;
        while monotonic_ns() < wake && !shared.stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(20));
        }
        if !got_data {
            backoff.failed();
        }
    }
}

/// Starts the client thread.
pub fn spawn(
    s: NtripSettings,
    shared: Arc<NtripShared>,
    mut sink: Box<dyn CorrectionSink>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("ntrip".into())
        .spawn(move || run_client(&s, &shared, sink.as_mut()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::framer::write_rtcm3;

    #[test]
    fn base64_matches_rfc4648_vectors() {
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(i.as_bytes()), o);
        }
        assert_eq!(base64(b"u:p"), "dTpw");
    }

    #[test]
    fn chunked_decoding_is_independent_of_the_split() {
        let wire = b"4\r\nWiki\r\n5;ext=1\r\npedia\r\nE\r\n in\r\n\r\nchunks.\r\n0\r\n\r\n";
        for split in 1..wire.len() {
            let mut d = ChunkedDecoder::default();
            let mut out = Vec::new();
            for piece in wire.chunks(split) {
                d.feed(piece, &mut out).unwrap();
            }
            assert_eq!(out, b"Wikipedia in\r\n\r\nchunks.", "split {split}");
            assert!(d.done);
        }
        let mut d = ChunkedDecoder::default();
        let e = d.feed(b"zz\r\n", &mut Vec::new()).unwrap_err();
        assert!(e.to_string().contains("\"zz\" is not hexadecimal"), "{e}");
        let mut d = ChunkedDecoder::default();
        let e = d.feed(b"2\r\nabX", &mut Vec::new()).unwrap_err();
        assert!(e.to_string().contains("0x58 after a chunk"), "{e}");
    }

    #[test]
    fn response_heads_of_both_versions_parse() {
        let (h, off) = parse_head(b"ICY 200 OK\r\n\xD3\x00\x13").unwrap().unwrap();
        assert_eq!((h.protocol.as_str(), h.status, off), ("ICY", 200, 12));
        let (h, off) = parse_head(b"ICY 200 OK\r\n\r\n\xD3").unwrap().unwrap();
        assert_eq!((h.status, off), (200, 14));
        let wire = b"HTTP/1.1 200 OK\r\nNtrip-Version: Ntrip/2.0\r\nContent-Type: gnss/data\r\nTransfer-Encoding: chunked\r\n\r\n1A\r\n";
        assert!(parse_head(&wire[..40]).unwrap().is_none());
        let (h, off) = parse_head(wire).unwrap().unwrap();
        assert!(h.chunked() && !h.is_sourcetable());
        assert_eq!(&wire[off..], b"1A\r\n");
        let (h, _) = parse_head(b"SOURCETABLE 200 OK\r\nContent-Length: 2\r\n\r\n")
            .unwrap()
            .unwrap();
        assert!(h.is_sourcetable());
        assert!(
            parse_head(b"SSH-2.0-OpenSSH\r\n")
                .unwrap_err()
                .contains("unexpected status line")
        );
        assert!(
            parse_head(b"HTTP/1.1 abc OK\r\n")
                .unwrap_err()
                .contains("bad status code")
        );
    }

    #[test]
    fn sourcetable_lines_are_parsed() {
        let t = "CAS;caster.example;2101;X;;0;FRA;0;0;\r\nSTR;CT;Centipede;RTCM 3.2;1005(10),1077(1);2;GPS+GLO;NET;FRA;45.0;5.0;1;0;RTKBase;none;B;N;0;\r\nSTR;MNT;\r\nENDSOURCETABLE\r\n";
        let e = parse_sourcetable(t);
        assert_eq!(e.len(), 2);
        assert_eq!(
            (
                e[0].mountpoint.as_str(),
                e[0].format.as_str(),
                e[0].nmea_required
            ),
            ("CT", "RTCM 3.2", true)
        );
        assert_eq!(e[1].mountpoint, "MNT");
    }

    #[test]
    fn gga_sentence_is_valid_nmea() {
        let g = GgaFix {
            itow_ms: 18_000 + 12 * 3_600_000 + 35 * 60_000 + 19_500,
            lat_deg: 48.1173,
            lon_deg: -1.5166,
            hmsl_m: 545.4,
            height_m: 592.3,
            quality: 4,
            num_sv: 8,
            hdop: 0.9,
        };
        let s = gga_sentence(&g);
        assert!(
            s.starts_with(
                "$GPGGA,123519.50,4807.03800,N,00130.99600,W,4,08,0.9,545.400,M,46.900,M,,*"
            ),
            "{s}"
        );
        // The framer's NMEA check accepts it.
        let mut fr = Framer::new();
        let mut n = 0;
        fr.push(0, s.as_bytes(), &mut |ev, _| {
            assert!(matches!(ev, FramerEvent::Frame(Frame::Nmea(_))), "{ev:?}");
            n += 1;
        });
        assert_eq!(n, 1);
    }

    #[test]
    fn the_queue_takes_whole_frames_only() {
        let q = CorrectionQueue::new(64);
        let mut f = [0u8; 64];
        let n = write_rtcm3(&mut f, &[0x3E, 0xD0, 1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        assert!(q.push(&f[..n]) && q.push(&f[..n]) && q.push(&f[..n]) && q.push(&f[..n]));
        assert!(
            !q.push(&f[..n]),
            "a fifth 16-byte frame does not fit in 64 bytes"
        );
        let mut out = [0u8; 20];
        assert_eq!(q.pop(&mut out), 20);
        assert_eq!(&out[..n], &f[..n]);
        assert!(q.push(&f[..n]));
        let mut all = [0u8; 128];
        assert_eq!(q.pop(&mut all), 60);
        assert!(q.is_empty());
    }

    proptest::proptest! {
        /// Whatever a caster (or something that is not one) sends, parsing returns a value or
        /// an error; nothing panics, and a chunked body never yields more than was sent.
        #[test]
        fn arbitrary_answers_never_panic(data in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..600), split in 1usize..64) {
            let _ = parse_head(&data);
            let mut with_status = b"HTTP/1.1 200 OK\r\n".to_vec();
            with_status.extend_from_slice(&data);
            let _ = parse_head(&with_status);
            let mut d = ChunkedDecoder::default();
            let mut out = Vec::new();
            for piece in data.chunks(split) {
                if d.feed(piece, &mut out).is_err() {
                    break;
                }
            }
            proptest::prop_assert!(out.len() <= data.len());
            let _ = parse_sourcetable(&String::from_utf8_lossy(&data));
        }
    }

    #[test]
    fn settings_are_checked() {
        let ok = NtripSettings {
            caster: "caster.centipede.fr".into(),
            port: 2101,
            mountpoint: "CT".into(),
            user: Some("centipede".into()),
            password_file: None,
            gga_interval_s: 10.0,
            version: 2,
            timeout_s: 10.0,
            corrections_device: None,
            corrections_baud: None,
        };
        ok.validate().unwrap();
        let bad = |f: &dyn Fn(&mut NtripSettings)| {
            let mut s = ok.clone();
            f(&mut s);
            s.validate().unwrap_err()
        };
        assert!(bad(&|s| s.caster = "http://x".into()).contains("ntrip.caster"));
        assert!(bad(&|s| s.mountpoint = "a b".into()).contains("ntrip.mountpoint"));
        assert!(bad(&|s| s.version = 3).contains("ntrip.version"));
        assert!(bad(&|s| s.gga_interval_s = -1.0).contains("gga_interval_s"));
        assert!(
            bad(&|s| {
                s.user = None;
                s.password_file = Some("/x".into())
            })
            .contains("needs ntrip.user")
        );
        let mut s = ok.clone();
        s.password_file = Some("/nonexistent/agriloc-pw".into());
        let e = s.credentials().unwrap_err();
        assert!(
            e.to_string()
                .starts_with("ntrip password_file /nonexistent/agriloc-pw: "),
            "{e}"
        );
    }
}
