//! Stream framer for a u-blox serial line: UBX, RTCM3 and NMEA interleaved on one byte stream.
//!
//! * **UBX**: `B5 62 class id len(LE16) payload CK_A CK_B`, 8-bit Fletcher over class..payload.
//! * **RTCM3**: `D3`, 6 reserved zero bits + 10-bit length, payload, CRC-24Q (poly 0x1864CFB)
//!   over header + payload. Checked here (the `ublox` crate 0.10 neither includes nor checks the
//!   CRC, and rescans the CRC bytes as stream data: a `D3` inside a CRC then swallows frames).
//! * **NMEA**: `$` printable ASCII `*HH` CR LF, XOR checksum.
//!
//! Every candidate is checked completely before it is accepted, and a complete valid frame is
//! consumed whole, so bytes inside an RTCM3 payload or an NMEA sentence are never rescanned as a
//! UBX header. On a failed candidate only its first byte is dropped and scanning resumes at the
//! next byte: a real frame hidden inside a corrupt one is still found. Bytes that belong to no
//! frame are counted as junk. A partial frame at the end of the input is held until more bytes
//! arrive (never emitted), so the output is identical for any chunking of the same stream.
//!
//! No allocation, no `std`: a fixed buffer holds at most one maximal frame.

/// Largest UBX payload accepted. The M8P's largest enabled message is NAV-SAT
/// (8 + 12·numSvs ≤ 8 + 12·255 = 3068 bytes); a longer length field is a false sync.
pub const MAX_UBX_PAYLOAD: usize = 3072;
/// RTCM3 payloads are at most 1023 bytes (10-bit length).
pub const MAX_RTCM3_PAYLOAD: usize = 1023;
/// NMEA 0183 allows 82 characters; u-blox PUBX and long GSV/TXT lines stay below this.
pub const MAX_NMEA_LEN: usize = 128;

const BUF_LEN: usize = MAX_UBX_PAYLOAD + 8;
/// Chunk boundaries remembered for time stamps (see [`Framer::push`]).
const MAX_MARKS: usize = 64;

/// Which protocol a frame belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameKind {
    Ubx,
    Rtcm3,
    Nmea,
}

impl FrameKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Ubx => "UBX",
            Self::Rtcm3 => "RTCM3",
            Self::Nmea => "NMEA",
        }
    }
}

/// A checked UBX frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UbxFrame<'a> {
    pub class: u8,
    pub id: u8,
    pub payload: &'a [u8],
    /// The whole frame, sync to checksum.
    pub bytes: &'a [u8],
}

/// A CRC-checked RTCM3 frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rtcm3Frame<'a> {
    /// Message number: the first 12 bits of the payload (0 if the payload is shorter).
    pub msg_type: u16,
    pub payload: &'a [u8],
    /// The whole frame, preamble to CRC.
    pub bytes: &'a [u8],
}

/// A checksum-valid NMEA sentence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NmeaFrame<'a> {
    /// `$...*HH` without the line ending.
    pub sentence: &'a [u8],
}

impl NmeaFrame<'_> {
    /// The talker + sentence id, e.g. `GNGGA`.
    pub fn address(&self) -> &[u8] {
        let s = self.sentence.get(1..).unwrap_or(&[]);
        let end = s.iter().position(|&c| c == b',' || c == b'*');
        &s[..end.unwrap_or(s.len())]
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame<'a> {
    Ubx(UbxFrame<'a>),
    Rtcm3(Rtcm3Frame<'a>),
    Nmea(NmeaFrame<'a>),
}

/// Why a candidate frame was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Corruption {
    /// UBX Fletcher checksum mismatch (class, id and length as read).
    UbxChecksum { class: u8, id: u8, len: usize },
    /// UBX length field above [`MAX_UBX_PAYLOAD`].
    UbxLength { class: u8, id: u8, len: usize },
    /// RTCM3 CRC-24Q mismatch.
    Rtcm3Crc { len: usize },
    /// NMEA XOR checksum mismatch.
    NmeaChecksum,
}

/// What the framer reports for each piece of the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FramerEvent<'a> {
    Frame(Frame<'a>),
    Corrupt(Corruption),
}

/// Where and when an event starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EventInfo {
    /// Offset of the event's first byte in the whole stream.
    pub offset: u64,
    /// Time stamp of the chunk that carried the event's first byte.
    pub t_first_byte_ns: u64,
}

/// Running counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FramerStats {
    pub ubx_frames: u64,
    pub rtcm3_frames: u64,
    pub nmea_frames: u64,
    pub ubx_bad_checksum: u64,
    pub ubx_bad_length: u64,
    pub rtcm3_bad_crc: u64,
    pub nmea_bad_checksum: u64,
    /// Bytes that belong to no valid frame (including the bytes of rejected candidates that
    /// were rescanned and matched nothing).
    pub junk_bytes: u64,
    /// Bytes taken in.
    pub bytes_in: u64,
}

impl FramerStats {
    pub fn frames(&self) -> u64 {
        self.ubx_frames + self.rtcm3_frames + self.nmea_frames
    }
    pub fn corrupt(&self) -> u64 {
        self.ubx_bad_checksum + self.ubx_bad_length + self.rtcm3_bad_crc + self.nmea_bad_checksum
    }
}

/// The 8-bit Fletcher checksum of UBX over `data` (class .. payload).
pub fn ubx_checksum(data: &[u8]) -> (u8, u8) {
    let (mut a, mut b) = (0u8, 0u8);
    for &x in data {
        a = a.wrapping_add(x);
        b = b.wrapping_add(a);
    }
    (a, b)
}

const CRC24Q_POLY: u32 = 0x0186_4CFB;

const fn crc24q_table() -> [u32; 256] {
    let mut t = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u32) << 16;
        let mut k = 0;
        while k < 8 {
            crc <<= 1;
            if crc & 0x0100_0000 != 0 {
                crc ^= CRC24Q_POLY;
            }
            k += 1;
        }
        t[i] = crc & 0x00FF_FFFF;
        i += 1;
    }
    t
}

static CRC24Q: [u32; 256] = crc24q_table();

/// CRC-24Q (Qualcomm), as used by RTCM3, over `data`.
pub fn crc24q(data: &[u8]) -> u32 {
    let mut crc = 0u32;
    for &b in data {
        crc = ((crc << 8) & 0x00FF_FFFF) ^ CRC24Q[(((crc >> 16) as u8) ^ b) as usize];
    }
    crc
}

/// Builds a complete UBX frame into `out` (≥ 8 + payload bytes); returns its length.
/// `None` if `out` is too small or the payload too long.
pub fn write_ubx(out: &mut [u8], class: u8, id: u8, payload: &[u8]) -> Option<usize> {
    let n = payload.len();
    if n > u16::MAX as usize || out.len() < n + 8 {
        return None;
    }
    out[0] = 0xB5;
    out[1] = 0x62;
    out[2] = class;
    out[3] = id;
    out[4..6].copy_from_slice(&(n as u16).to_le_bytes());
    out[6..6 + n].copy_from_slice(payload);
    let (a, b) = ubx_checksum(&out[2..6 + n]);
    out[6 + n] = a;
    out[7 + n] = b;
    Some(n + 8)
}

/// Builds a complete RTCM3 frame (header + payload + CRC-24Q) into `out`; returns its length.
pub fn write_rtcm3(out: &mut [u8], payload: &[u8]) -> Option<usize> {
    let n = payload.len();
    if n > MAX_RTCM3_PAYLOAD || out.len() < n + 6 {
        return None;
    }
    out[0] = 0xD3;
    out[1] = (n >> 8) as u8 & 0x03;
    out[2] = n as u8;
    out[3..3 + n].copy_from_slice(payload);
    let crc = crc24q(&out[..3 + n]);
    out[3 + n] = (crc >> 16) as u8;
    out[4 + n] = (crc >> 8) as u8;
    out[5 + n] = crc as u8;
    Some(n + 6)
}

fn hex_val(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'A'..=b'F' => Some(c - b'A' + 10),
        b'a'..=b'f' => Some(c - b'a' + 10),
        _ => None,
    }
}

/// Result of looking at the candidate at the start of the buffer.
enum Scan {
    /// Not enough bytes to decide.
    Incomplete,
    /// A valid frame of this many bytes.
    Frame(usize),
    /// A rejected candidate: drop its first byte and rescan.
    Reject(Option<Corruption>),
}

/// The framer. Feed it with [`Framer::push`]; it calls back once per frame or corruption.
pub struct Framer {
    buf: [u8; BUF_LEN],
    len: usize,
    /// (offset in `buf`, time stamp) of the chunks whose bytes are in `buf`, oldest first.
    marks: [(usize, u64); MAX_MARKS],
    n_marks: usize,
    /// Stream offset of `buf[0]`.
    offset: u64,
    stats: FramerStats,
}

impl Default for Framer {
    fn default() -> Self {
        Self::new()
    }
}

impl Framer {
    pub const fn new() -> Self {
        Self {
            buf: [0; BUF_LEN],
            len: 0,
            marks: [(0, 0); MAX_MARKS],
            n_marks: 0,
            offset: 0,
            stats: FramerStats {
                ubx_frames: 0,
                rtcm3_frames: 0,
                nmea_frames: 0,
                ubx_bad_checksum: 0,
                ubx_bad_length: 0,
                rtcm3_bad_crc: 0,
                nmea_bad_checksum: 0,
                junk_bytes: 0,
                bytes_in: 0,
            },
        }
    }

    pub fn stats(&self) -> &FramerStats {
        &self.stats
    }

    /// Bytes held for an incomplete frame.
    pub fn pending(&self) -> usize {
        self.len
    }

    /// Forgets held bytes (e.g. after the device was reopened: a partial frame from before
    /// cannot continue). They are counted as junk.
    pub fn reset(&mut self) {
        self.stats.junk_bytes += self.len as u64;
        self.offset += self.len as u64;
        self.len = 0;
        self.n_marks = 0;
    }

    /// Takes in one chunk of bytes, all received at `t_ns`, and reports every frame and
    /// corruption that completes, in stream order.
    ///
    /// Time stamps: each event carries the stamp of the chunk that held its first byte. Up to
    /// 64 chunk boundaries are remembered inside the held bytes; beyond that, newer chunks are
    /// attributed to the newest remembered stamp (only possible while a long false candidate
    /// holds the buffer).
    pub fn push(
        &mut self,
        t_ns: u64,
        mut data: &[u8],
        sink: &mut dyn FnMut(FramerEvent<'_>, EventInfo),
    ) {
        self.stats.bytes_in += data.len() as u64;
        while !data.is_empty() {
            let room = BUF_LEN - self.len;
            let n = room.min(data.len());
            if n > 0 {
                if self.n_marks < MAX_MARKS {
                    self.marks[self.n_marks] = (self.len, t_ns);
                    self.n_marks += 1;
                }
                self.buf[self.len..self.len + n].copy_from_slice(&data[..n]);
                self.len += n;
                data = &data[n..];
            }
            self.scan(sink);
        }
    }

    fn t_at(&self, pos: usize) -> u64 {
        let mut t = self.marks.first().map_or(0, |m| m.1);
        for &(o, tm) in &self.marks[..self.n_marks] {
            if o <= pos {
                t = tm;
            } else {
                break;
            }
        }
        t
    }

    /// Drops the first `n` bytes of the buffer.
    fn consume(&mut self, n: usize) {
        let n = n.min(self.len);
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
        self.offset += n as u64;
        // Shift the marks; the last mark at or before `n` becomes the mark of byte 0.
        let mut keep_from = 0;
        for i in 0..self.n_marks {
            if self.marks[i].0 <= n {
                keep_from = i;
            }
        }
        let mut j = 0;
        for i in keep_from..self.n_marks {
            let (o, t) = self.marks[i];
            self.marks[j] = (o.saturating_sub(n), t);
            j += 1;
        }
        self.n_marks = if self.len == 0 { 0 } else { j };
    }

    fn scan(&mut self, sink: &mut dyn FnMut(FramerEvent<'_>, EventInfo)) {
        loop {
            // Skip to the next possible start byte.
            let start = self.buf[..self.len]
                .iter()
                .position(|&b| b == 0xB5 || b == 0xD3 || b == b'$');
            match start {
                None => {
                    self.stats.junk_bytes += self.len as u64;
                    self.consume(self.len);
                    return;
                }
                Some(0) => {}
                Some(k) => {
                    self.stats.junk_bytes += k as u64;
                    self.consume(k);
                }
            }
            let info = EventInfo {
                offset: self.offset,
                t_first_byte_ns: self.t_at(0),
            };
            let scan = match self.buf[0] {
                0xB5 => self.scan_ubx(),
                0xD3 => self.scan_rtcm3(),
                _ => self.scan_nmea(),
            };
            match scan {
                Scan::Incomplete => return,
                Scan::Reject(c) => {
                    if let Some(c) = c {
                        match c {
                            Corruption::UbxChecksum { .. } => self.stats.ubx_bad_checksum += 1,
                            Corruption::UbxLength { .. } => self.stats.ubx_bad_length += 1,
                            Corruption::Rtcm3Crc { .. } => self.stats.rtcm3_bad_crc += 1,
                            Corruption::NmeaChecksum => self.stats.nmea_bad_checksum += 1,
                        }
                        sink(FramerEvent::Corrupt(c), info);
                    }
                    self.stats.junk_bytes += 1;
                    self.consume(1);
                }
                Scan::Frame(n) => {
                    let bytes = &self.buf[..n];
                    let frame = match bytes[0] {
                        0xB5 => {
                            self.stats.ubx_frames += 1;
                            Frame::Ubx(UbxFrame {
                                class: bytes[2],
                                id: bytes[3],
                                payload: &bytes[6..n - 2],
                                bytes,
                            })
                        }
                        0xD3 => {
                            self.stats.rtcm3_frames += 1;
                            let payload = &bytes[3..n - 3];
                            let msg_type = match payload {
                                [a, b, ..] => ((*a as u16) << 4) | ((*b as u16) >> 4),
                                _ => 0,
                            };
                            Frame::Rtcm3(Rtcm3Frame {
                                msg_type,
                                payload,
                                bytes,
                            })
                        }
                        _ => {
                            self.stats.nmea_frames += 1;
                            let end = bytes
                                .iter()
                                .rposition(|&c| c != b'\r' && c != b'\n')
                                .map_or(0, |p| p + 1);
                            Frame::Nmea(NmeaFrame {
                                sentence: &bytes[..end],
                            })
                        }
                    };
                    sink(FramerEvent::Frame(frame), info);
                    self.consume(n);
                }
            }
        }
    }

    fn scan_ubx(&self) -> Scan {
        let b = &self.buf[..self.len];
        if b.len() < 2 {
            return Scan::Incomplete;
        }
        if b[1] != 0x62 {
            return Scan::Reject(None);
        }
        if b.len() < 6 {
            return Scan::Incomplete;
        }
        let (class, id) = (b[2], b[3]);
        let len = u16::from_le_bytes([b[4], b[5]]) as usize;
        if len > MAX_UBX_PAYLOAD {
            return Scan::Reject(Some(Corruption::UbxLength { class, id, len }));
        }
        if b.len() < len + 8 {
            return Scan::Incomplete;
        }
        let (ca, cb) = ubx_checksum(&b[2..6 + len]);
        if ca == b[6 + len] && cb == b[7 + len] {
            Scan::Frame(len + 8)
        } else {
            Scan::Reject(Some(Corruption::UbxChecksum { class, id, len }))
        }
    }

    fn scan_rtcm3(&self) -> Scan {
        let b = &self.buf[..self.len];
        if b.len() < 3 {
            return Scan::Incomplete;
        }
        if b[1] & 0xFC != 0 {
            return Scan::Reject(None);
        }
        let len = (((b[1] & 0x03) as usize) << 8) | b[2] as usize;
        if b.len() < len + 6 {
            return Scan::Incomplete;
        }
        let crc = crc24q(&b[..3 + len]);
        let got = ((b[3 + len] as u32) << 16) | ((b[4 + len] as u32) << 8) | b[5 + len] as u32;
        if crc == got {
            Scan::Frame(len + 6)
        } else {
            Scan::Reject(Some(Corruption::Rtcm3Crc { len }))
        }
    }

    fn scan_nmea(&self) -> Scan {
        let b = &self.buf[..self.len];
        // `$`, printable body, `*HH`, `\r\n` or `\n`.
        let mut star = None;
        for (i, &c) in b.iter().enumerate().skip(1) {
            if i >= MAX_NMEA_LEN {
                return Scan::Reject(None);
            }
            if c == b'*' {
                star = Some(i);
                break;
            }
            if !(0x20..0x7F).contains(&c) || c == b'$' {
                return Scan::Reject(None);
            }
        }
        let Some(star) = star else {
            return if b.len() >= MAX_NMEA_LEN {
                Scan::Reject(None)
            } else {
                Scan::Incomplete
            };
        };
        if b.len() < star + 4 {
            return Scan::Incomplete;
        }
        let (Some(h), Some(l)) = (hex_val(b[star + 1]), hex_val(b[star + 2])) else {
            return Scan::Reject(None);
        };
        let end = match b[star + 3] {
            b'\n' => star + 4,
            b'\r' => {
                if b.len() < star + 5 {
                    return Scan::Incomplete;
                }
                if b[star + 4] != b'\n' {
                    return Scan::Reject(None);
                }
                star + 5
            }
            _ => return Scan::Reject(None),
        };
        let sum = b[1..star].iter().fold(0u8, |a, &c| a ^ c);
        if sum == (h << 4) | l {
            Scan::Frame(end)
        } else {
            Scan::Reject(Some(Corruption::NmeaChecksum))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn collect(fr: &mut Framer, data: &[u8], chunk: usize) -> Vec<(char, u16, usize)> {
        let mut out = Vec::new();
        for c in data.chunks(chunk.max(1)) {
            fr.push(0, c, &mut |ev, _| match ev {
                FramerEvent::Frame(Frame::Ubx(u)) => {
                    out.push(('U', (u.class as u16) << 8 | u.id as u16, u.payload.len()))
                }
                FramerEvent::Frame(Frame::Rtcm3(r)) => out.push(('R', r.msg_type, r.payload.len())),
                FramerEvent::Frame(Frame::Nmea(n)) => out.push(('N', 0, n.sentence.len())),
                FramerEvent::Corrupt(_) => out.push(('X', 0, 0)),
            });
        }
        out
    }

    #[test]
    fn checksums_match_known_frames() {
        // MON-VER poll, verified on a receiver (sensors.md §1.1).
        let mut f = [0u8; 8];
        assert_eq!(write_ubx(&mut f, 0x0A, 0x04, &[]), Some(8));
        assert_eq!(f, [0xB5, 0x62, 0x0A, 0x04, 0x00, 0x00, 0x0E, 0x34]);
        // CRC-24Q check value of "123456789".
        assert_eq!(crc24q(b"123456789"), 0x00CD_E703);
    }

    #[test]
    fn interleaved_protocols_are_separated_and_false_syncs_skipped() {
        let mut s = Vec::new();
        s.extend_from_slice(b"xx");
        let mut f = [0u8; 64];
        // An RTCM3 frame whose payload contains a UBX sync pair and a '$'.
        let n = write_rtcm3(&mut f, &[0x3E, 0xD0, 0xB5, 0x62, 0x01, 0x07, b'$']).unwrap();
        s.extend_from_slice(&f[..n]);
        let body = b"GPGGA,1,2";
        let sum = body.iter().fold(0u8, |a, &c| a ^ c);
        s.push(b'$');
        s.extend_from_slice(body);
        s.extend_from_slice(format!("*{sum:02X}\r\n").as_bytes());
        s.extend_from_slice(b"$GPGGA,1*00\r\n"); // wrong checksum
        let n = write_ubx(&mut f, 0x01, 0x61, &[1, 2, 3, 4]).unwrap();
        s.extend_from_slice(&f[..n]);
        for chunk in [1, 2, 37, s.len()] {
            let mut fr = Framer::new();
            let got = collect(&mut fr, &s, chunk);
            assert_eq!(
                got,
                vec![('R', 1005, 7), ('N', 0, 13), ('X', 0, 0), ('U', 0x0161, 4)],
                "chunk {chunk}"
            );
            assert_eq!(
                fr.stats().junk_bytes,
                2 + 13,
                "\"xx\" + the rejected 13-byte sentence"
            );
            assert_eq!(fr.stats().nmea_bad_checksum, 1);
        }
    }

    #[test]
    fn partial_frames_are_held_not_emitted() {
        let mut f = [0u8; 16];
        let n = write_ubx(&mut f, 0x01, 0x61, &[9, 9, 9, 9]).unwrap();
        let mut fr = Framer::new();
        assert!(collect(&mut fr, &f[..n - 1], 3).is_empty());
        assert_eq!(fr.pending(), n - 1);
        let got = collect(&mut fr, &f[n - 1..n], 1);
        assert_eq!(got, vec![('U', 0x0161, 4)]);
        assert_eq!(fr.pending(), 0);
    }

    #[test]
    fn corrupt_frame_is_counted_and_a_frame_inside_it_is_found() {
        let mut inner = [0u8; 16];
        let n_in = write_ubx(&mut inner, 0x05, 0x01, &[0x06, 0x08]).unwrap();
        let mut outer = [0u8; 64];
        let n = write_ubx(&mut outer, 0x01, 0x35, &inner[..n_in]).unwrap();
        outer[n - 1] ^= 0xFF; // break the outer checksum
        let mut fr = Framer::new();
        let got = collect(&mut fr, &outer[..n], 5);
        assert_eq!(got, vec![('X', 0, 0), ('U', 0x0501, 2)]);
        assert_eq!(fr.stats().ubx_bad_checksum, 1);
        // outer header (6) + the 2 trailing checksum bytes are junk.
        assert_eq!(fr.stats().junk_bytes, 8);
    }

    #[test]
    fn time_stamps_follow_the_first_byte() {
        let mut f = [0u8; 16];
        let n = write_ubx(&mut f, 0x01, 0x61, &[1, 2, 3, 4]).unwrap();
        let mut fr = Framer::new();
        let mut stamps = Vec::new();
        fr.push(100, &f[..3], &mut |_, i| stamps.push(i.t_first_byte_ns));
        fr.push(200, &f[3..n], &mut |_, i| stamps.push(i.t_first_byte_ns));
        fr.push(300, &f[..n], &mut |_, i| stamps.push(i.t_first_byte_ns));
        assert_eq!(stamps, vec![100, 300]);
    }
}
