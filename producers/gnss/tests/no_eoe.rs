//! Receivers without NAV-EOE: the shared logs re-timed as a UART delivers them (the m8n log
//! has no EOE; the M8P and F9P logs with their EOE frames stripped), closed by the learned
//! message set or the idle line. Before/after figures are printed (`--nocapture`).

use agriloc_gnss::decoder::skip_comment_header;
use agriloc_gnss::epoch::{CloseReason, EpochConfig};
use agriloc_gnss::paced::{PaceOptions, Paced, measure, p50_max_ms, pace};

const ROOT: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../../shared/data/ubx/gpsd/"
);
/// 10 bits at 115 200 Bd.
const CHAR_NS: u64 = 86_806;

fn paced(name: &str, strip_eoe: bool) -> Paced {
    let data = std::fs::read(format!("{ROOT}{name}")).unwrap_or_else(|e| panic!("{name}: {e}"));
    pace(
        skip_comment_header(&data),
        &PaceOptions {
            strip_eoe,
            ..Default::default()
        },
    )
}

/// Every epoch of every no-EOE stream closes within the idle gap (32 character times) of its
/// last byte — at its last byte once the message set is learned — where without early closing
/// it waited for the next epoch (a whole period).
#[test]
fn no_eoe_epochs_close_within_a_few_character_times_of_their_last_byte() {
    let cfg = EpochConfig::default();
    let latency = cfg.receiver_latency_ns;
    for (name, strip, epochs) in [
        ("ublox-neo-m8n.log", false, 24),
        ("ublox-neo-m8p.log", true, 59),
        ("ublox-zed-f9p-rtk.log", true, 10),
        ("ublox-zed-f9p-hp.log", true, 29),
    ] {
        let p = paced(name, strip);
        let before = measure(&p, cfg.without_early_close());
        let after = measure(&p, cfg);
        assert_eq!(after.len(), before.len(), "{name}");
        assert!(after.len() >= epochs - 1, "{name}: {} epochs", after.len());
        let (b50, bmax) = p50_max_ms(before.iter().map(|c| c.after_first_byte_ns + latency));
        let (a50, amax) = p50_max_ms(after.iter().map(|c| c.after_first_byte_ns + latency));
        let (l50, lmax) = p50_max_ms(after.iter().map(|c| c.after_last_byte_ns));
        let set = after
            .iter()
            .filter(|c| c.closed_by == CloseReason::MessageSet)
            .count();
        eprintln!(
            "{name}{}: meas -> publish before p50 {b50:.1} ms max {bmax:.1} ms; after p50 {a50:.1} ms max {amax:.1} ms; close after last byte p50 {l50:.3} ms max {lmax:.3} ms; {set} of {} by the message set",
            if strip { " (EOE stripped)" } else { "" },
            after.len()
        );
        // No epoch in the middle of the stream closes later than the gap after its last byte;
        // the last one of a file may end on a cut frame (m8n) and is closed by the flush.
        for c in &after[..after.len() - 1] {
            assert!(
                c.after_last_byte_ns <= 32 * CHAR_NS + 1000,
                "{name} iTOW {}: {:?} {} ns after its last byte",
                c.itow_ms,
                c.closed_by,
                c.after_last_byte_ns
            );
            assert_ne!(c.closed_by, CloseReason::NewItow, "{name}");
        }
        assert!(
            set + 3 >= after.len(),
            "{name}: the learned set closes the epochs"
        );
        // Before: each waited for the next epoch's first message (or, at 1 Hz, the 500 ms
        // timeout came first).
        assert!(
            before
                .iter()
                .all(|c| matches!(c.closed_by, CloseReason::NewItow | CloseReason::Timeout)),
            "{name}"
        );
        assert!(bmax > amax + 100.0 && b50 > a50 + 100.0, "{name}");
    }
}

/// With their EOE kept, the same streams still close on EOE: it stays the first choice.
#[test]
fn with_eoe_the_logs_still_close_on_eoe() {
    for name in [
        "ublox-neo-m8p.log",
        "ublox-zed-f9p-rtk.log",
        "ublox-zed-f9p-hp.log",
    ] {
        let after = measure(&paced(name, false), EpochConfig::default());
        assert!(
            after.iter().all(|c| c.closed_by == CloseReason::Eoe),
            "{name}: {:?}",
            after.iter().map(|c| c.closed_by).collect::<Vec<_>>()
        );
    }
}
