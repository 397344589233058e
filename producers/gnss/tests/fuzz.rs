//! Property tests of the decoding entry point: random bytes, mutated real streams, and
//! checksum-valid frames with random payloads (which reach the `ublox` crate's field code) must
//! never panic or hang, and framing must not depend on chunking.

use agriloc_gnss::decoder::{GnssDecoder, skip_comment_header};
use agriloc_gnss::epoch::EpochConfig;
use agriloc_gnss::framer::{Framer, write_rtcm3, write_ubx};
use agriloc_gnss::geodesy::{EnuResolver, OriginMode};
use agriloc_gnss::nav;
use proptest::prelude::*;

fn seed_stream() -> Vec<u8> {
    let p = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../../shared/data/ubx/gpsd/ublox-f9p-rtcm.log"
    );
    skip_comment_header(&std::fs::read(p).unwrap())[..3000].to_vec()
}

fn decode_all(data: &[u8], chunk: usize) -> (usize, u64, u64) {
    let mut d = GnssDecoder::new(
        EpochConfig::default(),
        EnuResolver::new(OriginMode::Base { base: None }),
    );
    let mut n = 0;
    for c in data.chunks(chunk.max(1)) {
        d.feed(
            0,
            c,
            &mut |e| {
                assert!(
                    e.fix.lat_deg.is_finite()
                        && e.fix.h_acc_m.is_finite()
                        && e.fix.enu_m.iter().all(|v| v.is_finite())
                );
                n += 1
            },
            &mut |_| {},
        );
        d.poll(u64::MAX / 2, &mut |_| n += 1);
    }
    d.flush(&mut |_| n += 1);
    (n, d.framer_stats().frames(), d.framer_stats().junk_bytes)
}

/// Frame ids the decoder decodes (plus one it does not).
const IDS: [(u8, u8); 11] = [
    (0x01, 0x07),
    (0x01, 0x14),
    (0x01, 0x3C),
    (0x01, 0x35),
    (0x01, 0x3B),
    (0x01, 0x61),
    (0x05, 0x01),
    (0x05, 0x00),
    (0x0A, 0x04),
    (0x02, 0x32),
    (0x01, 0x04),
];

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..4000), chunk in 1usize..300) {
        let a = decode_all(&data, chunk);
        let b = decode_all(&data, data.len().max(1));
        prop_assert_eq!(a, b);
    }

    #[test]
    fn mutated_real_streams_never_panic(flips in proptest::collection::vec((0usize..3000, any::<u8>()), 1..40), chunk in 1usize..200) {
        let mut data = seed_stream();
        for (i, v) in flips {
            data[i] = v;
        }
        let a = decode_all(&data, chunk);
        let b = decode_all(&data, 4096);
        prop_assert_eq!(a, b);
    }

    #[test]
    fn valid_frames_with_random_payloads_never_panic(
        frames in proptest::collection::vec((0usize..IDS.len(), proptest::collection::vec(any::<u8>(), 0..700), any::<bool>()), 1..20),
    ) {
        let mut data = Vec::new();
        let mut buf = vec![0u8; 4096];
        for (k, payload, rtcm) in &frames {
            let (class, id) = IDS[*k];
            // Also the exact lengths, so the crate's field accessors run on random content.
            let exact = match (class, id) { (1, 7) => 92, (1, 0x14) => 36, (1, 0x3C) | (1, 0x3B) => 40, (1, 0x61) => 4, (5, _) => 2, (2, 0x32) => 8, _ => payload.len() };
            let mut p = payload.clone();
            p.resize(exact.max(if *k == 8 { 40 } else { 0 }), 0x5A);
            let n = write_ubx(&mut buf, class, id, &p).unwrap();
            data.extend_from_slice(&buf[..n]);
            let _ = nav::decode(class, id, &p);
            if *rtcm {
                let n = write_rtcm3(&mut buf, &payload[..payload.len().min(1023)]).unwrap();
                data.extend_from_slice(&buf[..n]);
            }
        }
        let (_, n_frames, junk) = decode_all(&data, 13);
        let expected = frames.len() + frames.iter().filter(|f| f.2).count();
        prop_assert_eq!(n_frames as usize, expected, "every valid frame is found");
        prop_assert_eq!(junk, 0);
    }
}

#[test]
fn a_maximal_false_sync_does_not_hang() {
    // B5 62 with the largest accepted length, then a real frame: the framer waits for the
    // whole candidate, rejects it, and finds the real frame inside.
    let mut data = vec![0xB5, 0x62, 0x01, 0x07, 0x00, 0x0C];
    let mut f = [0u8; 64];
    let n = write_ubx(&mut f, 0x01, 0x61, &[1, 2, 3, 4]).unwrap();
    data.extend_from_slice(&f[..n]);
    data.resize(6 + 3072 + 2, 0);
    let mut fr = Framer::new();
    let mut got = 0;
    fr.push(0, &data, &mut |_, _| got += 1);
    assert_eq!(got, 2, "the rejected candidate, then the inner frame");
}
