//! RTCM3 messages a base sends, built bit by bit (RTCM 10403.3): 1005 (station antenna
//! reference point) and 1077 (GPS MSM7). For test casters, the README's `str2str` example and
//! the simulator; the content is plausible, the framing and CRC are exact.

use crate::framer::{MAX_RTCM3_PAYLOAD, write_rtcm3};

/// MSB-first bit packer.
#[derive(Debug, Default, Clone)]
pub struct BitWriter {
    bytes: Vec<u8>,
    bits: usize,
}

impl BitWriter {
    /// Appends the low `n` bits of `v` (n ≤ 64); signed values in two's complement.
    pub fn put(&mut self, n: usize, v: u64) {
        for i in (0..n).rev() {
            if self.bits.is_multiple_of(8) {
                self.bytes.push(0);
            }
            if (v >> i) & 1 == 1 {
                let last = self.bytes.len() - 1;
                self.bytes[last] |= 0x80 >> (self.bits % 8);
            }
            self.bits += 1;
        }
    }
    pub fn put_i(&mut self, n: usize, v: i64) {
        self.put(n, v as u64);
    }
    pub fn into_bytes(self) -> Vec<u8> {
        self.bytes
    }
}

/// Reads `n` bits MSB-first at bit `pos` (for checks; None past the end).
pub fn get_bits(data: &[u8], pos: usize, n: usize) -> Option<u64> {
    if pos + n > data.len() * 8 || n > 64 {
        return None;
    }
    let mut v = 0u64;
    for i in pos..pos + n {
        v = (v << 1) | u64::from((data[i / 8] >> (7 - i % 8)) & 1);
    }
    Some(v)
}

/// A complete frame (preamble, length, payload, CRC-24Q) around `payload`.
pub fn frame(payload: &[u8]) -> Vec<u8> {
    let mut out = vec![0u8; payload.len().min(MAX_RTCM3_PAYLOAD) + 6];
    let n = write_rtcm3(&mut out, &payload[..payload.len().min(MAX_RTCM3_PAYLOAD)]).unwrap_or(0);
    out.truncate(n);
    out
}

/// 1005: station id and antenna reference point (ECEF, 0.1 mm).
pub fn msg1005(station_id: u16, ecef_m: [f64; 3]) -> Vec<u8> {
    let mut w = BitWriter::default();
    w.put(12, 1005);
    w.put(12, u64::from(station_id & 0xFFF));
    w.put(6, 0); // ITRF realization year
    w.put(1, 1); // GPS
    w.put(1, 0); // GLONASS
    w.put(1, 0); // Galileo
    w.put(1, 0); // reference station indicator
    w.put_i(38, (ecef_m[0] * 1e4).round() as i64);
    w.put(1, 0); // single receiver oscillator
    w.put(1, 0); // reserved
    w.put_i(38, (ecef_m[1] * 1e4).round() as i64);
    w.put(2, 0); // quarter cycle indicator
    w.put_i(38, (ecef_m[2] * 1e4).round() as i64);
    frame(&w.into_bytes())
}

/// 1077: GPS MSM7 for `sats` (PRN 1..=64) on L1 C/A, epoch `tow_ms`; the observables are
/// derived from the PRN and the time so that each epoch differs.
pub fn msg1077(station_id: u16, tow_ms: u32, sats: &[u8]) -> Vec<u8> {
    let sats: Vec<u8> = sats
        .iter()
        .copied()
        .filter(|p| (1..=64).contains(p))
        .collect();
    let mut w = BitWriter::default();
    w.put(12, 1077);
    w.put(12, u64::from(station_id & 0xFFF));
    w.put(30, u64::from(tow_ms % 604_800_000));
    w.put(1, 0); // multiple message bit: last of this epoch
    w.put(3, 0); // IODS
    w.put(7, 0); // reserved
    w.put(2, 0); // clock steering
    w.put(2, 0); // external clock
    w.put(1, 0); // divergence-free smoothing
    w.put(3, 0); // smoothing interval
    let mut sat_mask = 0u64;
    for &p in &sats {
        sat_mask |= 1 << (64 - u32::from(p));
    }
    w.put(64, sat_mask);
    w.put(32, 1 << 30); // signal 2: L1 C/A
    let mut ordered = sats.clone();
    ordered.sort_unstable();
    ordered.dedup();
    for _ in &ordered {
        w.put(1, 1); // cell mask: one signal per satellite
    }
    let t = u64::from(tow_ms / 1000);
    for &p in &ordered {
        w.put(8, 70 + u64::from(p) % 10); // rough range, integer ms
    }
    for _ in &ordered {
        w.put(4, 0); // extended satellite info
    }
    for &p in &ordered {
        w.put(10, (u64::from(p) * 37 + t) % 1024); // rough range modulo 1 ms
    }
    for &p in &ordered {
        w.put_i(14, (i64::from(p) * 13 + t as i64) % 800 - 400); // rough phase range rate, m/s
    }
    for &p in &ordered {
        w.put_i(20, (i64::from(p) * 1009 + t as i64 * 7) % 200_000 - 100_000); // fine pseudorange
    }
    for &p in &ordered {
        w.put_i(
            24,
            (i64::from(p) * 4001 + t as i64 * 11) % 4_000_000 - 2_000_000,
        ); // fine phase range
    }
    for _ in &ordered {
        w.put(10, 700); // lock time indicator
    }
    for _ in &ordered {
        w.put(1, 0); // half-cycle ambiguity
    }
    for &p in &ordered {
        w.put(10, 16 * (40 + u64::from(p) % 10)); // CNR, 1/16 dB-Hz
    }
    for &p in &ordered {
        w.put_i(15, i64::from(p) * 3 - 50); // fine phase range rate, 0.1 mm/s
    }
    frame(&w.into_bytes())
}

/// One second of a base's stream: 1005 every `every_1005` s, then 1077.
pub fn base_epoch(station_id: u16, ecef_m: [f64; 3], tow_ms: u32, every_1005: u32) -> Vec<u8> {
    let mut out = Vec::new();
    if every_1005 > 0 && (tow_ms / 1000).is_multiple_of(every_1005) {
        out.extend(msg1005(station_id, ecef_m));
    }
    out.extend(msg1077(
        station_id,
        tow_ms,
        &[2, 5, 12, 13, 15, 18, 21, 25, 29],
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::framer::{Frame, Framer, FramerEvent, crc24q};

    #[test]
    fn messages_frame_with_a_valid_crc_and_their_fields_read_back() {
        let ecef = [4_201_575.260_6, 177_946.681_3, 4_779_209.116_2];
        let f = msg1005(42, ecef);
        assert_eq!(f[0], 0xD3);
        let n = (usize::from(f[1] & 3) << 8) | usize::from(f[2]);
        assert_eq!(n, 19, "1005 is 152 bits");
        let crc = crc24q(&f[..3 + n]);
        assert_eq!(
            &f[3 + n..],
            &[(crc >> 16) as u8, (crc >> 8) as u8, crc as u8]
        );
        let p = &f[3..3 + n];
        assert_eq!(get_bits(p, 0, 12), Some(1005));
        assert_eq!(get_bits(p, 12, 12), Some(42));
        let x = get_bits(p, 34, 38).unwrap();
        assert_eq!(x, 42_015_752_606);
        let z = (get_bits(p, 114, 38).unwrap() as i64) << 26 >> 26;
        assert_eq!(z, 47_792_091_162);

        let m = msg1077(42, 345_600_000, &[5, 2, 29]);
        let mut fr = Framer::new();
        let mut types = Vec::new();
        let mut both = f.clone();
        both.extend(&m);
        fr.push(0, &both, &mut |ev, _| {
            if let FramerEvent::Frame(Frame::Rtcm3(r)) = ev {
                types.push(r.msg_type);
            }
        });
        assert_eq!(types, [1005, 1077]);
        assert_eq!(fr.stats().rtcm3_bad_crc, 0);
        let p = &m[3..m.len() - 3];
        assert_eq!(get_bits(p, 24, 30), Some(345_600_000));
        // Satellite mask: PRNs 2, 5, 29.
        let mask = get_bits(p, 73, 64).unwrap();
        assert_eq!(mask.count_ones(), 3);
        assert_eq!(mask >> 62 & 1, 1, "PRN 2");
        // Header 169 bits + 3 cells, 36 bits per satellite, 80 per signal.
        assert_eq!(p.len(), (169 + 3 + 3 * 36 + 3 * 80_usize).div_ceil(8));
    }
}
