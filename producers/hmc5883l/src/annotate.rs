//! Reference headings for a real-hardware capture: `agriloc mag annotate`.
//!
//! On the bench the sensor turns on a turntable and someone notes the time at each 20° mark
//! (as in the study). A marks file holds those notes, one per line:
//!
//! ```text
//! # t_ns heading_deg        (comments and blank lines are ignored)
//! 1234000000000 0
//! 1236000000000 20
//! 1238000000000 40
//! ```
//!
//! `t_ns` is CLOCK_MONOTONIC, the clock the capture lines carry; headings are degrees clockwise
//! from true north, any range (350 → 10 is a 20° step). Each capture line inside the marked span
//! gets the heading interpolated linearly in time between the marks around it, with the marks
//! unwrapped first so a turn through north interpolates the short way. Lines before the first or
//! after the last mark get no reference: `mag check` uses only lines that have one.

use crate::capture::{MagCapture, MagRecord};

/// One turntable mark.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Mark {
    pub t_ns: u64,
    /// As noted, degrees clockwise from true north.
    pub heading_deg: f64,
}

/// Parses a marks file. Errors name the line and what is wrong with it.
pub(crate) fn parse_marks(text: &str) -> Result<Vec<Mark>, String> {
    let mut marks: Vec<Mark> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let n = i + 1;
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split_whitespace().collect();
        let [t, h] = fields.as_slice() else {
            return Err(format!(
                "line {n}: expected `<t_ns> <heading_deg>`, found {} field(s): {line:?}",
                fields.len()
            ));
        };
        let t_ns: u64 = t
            .parse()
            .map_err(|_| format!("line {n}: t_ns {t:?} is not a whole number of nanoseconds"))?;
        let heading_deg: f64 = h
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite())
            .ok_or_else(|| format!("line {n}: heading {h:?} is not a finite number of degrees"))?;
        if let Some(prev) = marks.last()
            && t_ns <= prev.t_ns
        {
            return Err(format!(
                "line {n}: t_ns {t_ns} is not after the previous mark's {}: marks must be in time order",
                prev.t_ns
            ));
        }
        marks.push(Mark { t_ns, heading_deg });
    }
    if marks.len() < 2 {
        return Err(format!(
            "{} mark(s): at least two are needed to interpolate between",
            marks.len()
        ));
    }
    Ok(marks)
}

/// The marks' headings unwrapped: each step taken as the short way round, in (−180°, 180°).
/// A step of 180° or more has no short way and is refused.
pub(crate) fn unwrap_marks(marks: &[Mark]) -> Result<Vec<f64>, String> {
    let mut out: Vec<f64> = Vec::with_capacity(marks.len());
    for (k, m) in marks.iter().enumerate() {
        let u = match out.last() {
            None => m.heading_deg,
            Some(&prev) => {
                let step = (m.heading_deg - prev).rem_euclid(360.0);
                let step = if step > 180.0 { step - 360.0 } else { step };
                if step.abs() >= 180.0 - 1e-9 {
                    return Err(format!(
                        "marks {} and {} (t_ns {} and {}) are 180° apart: the direction of turn is ambiguous; note a mark in between",
                        k,
                        k + 1,
                        marks[k - 1].t_ns,
                        m.t_ns
                    ));
                }
                prev + step
            }
        };
        out.push(u);
    }
    Ok(out)
}

/// What [`annotate`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct AnnotateSummary {
    /// Lines given a reference heading.
    pub annotated: usize,
    /// Lines outside the marked span (left without one).
    pub outside: usize,
}

/// The capture with every line's reference replaced by the heading interpolated from the marks
/// (in [0°, 360°), rounded to 1e-4° as a bench log would be), or none outside the marked span.
pub(crate) fn annotate(
    capture: &MagCapture,
    marks: &[Mark],
) -> Result<(MagCapture, AnnotateSummary), String> {
    if marks.len() < 2 {
        return Err("at least two marks are needed".into());
    }
    let unwrapped = unwrap_marks(marks)?;
    let mut summary = AnnotateSummary::default();
    let records = capture
        .records
        .iter()
        .map(|r| {
            let reference_deg = interpolate(marks, &unwrapped, r.t_ns);
            match reference_deg {
                Some(_) => summary.annotated += 1,
                None => summary.outside += 1,
            }
            MagRecord {
                reference_deg,
                ..*r
            }
        })
        .collect();
    let header = capture
        .header
        .clone()
        .with("reference", "turntable-marks")
        .with("reference_marks", marks.len());
    Ok((
        MagCapture {
            header,
            records,
            ..capture.clone()
        },
        summary,
    ))
}

fn interpolate(marks: &[Mark], unwrapped: &[f64], t_ns: u64) -> Option<f64> {
    let first = marks.first()?;
    let last = marks.last()?;
    if t_ns < first.t_ns || t_ns > last.t_ns {
        return None;
    }
    // The last mark at or before t (marks are strictly increasing in time).
    let k = marks.partition_point(|m| m.t_ns <= t_ns).saturating_sub(1);
    let h = if k + 1 >= marks.len() {
        unwrapped[k]
    } else {
        let (t0, t1) = (marks[k].t_ns, marks[k + 1].t_ns);
        let f = (t_ns - t0) as f64 / (t1 - t0) as f64;
        unwrapped[k] + f * (unwrapped[k + 1] - unwrapped[k])
    };
    let wrapped = ((h.rem_euclid(360.0)) * 1e4).round() / 1e4;
    Some(if wrapped >= 360.0 { 0.0 } else { wrapped })
}

#[cfg(test)]
mod tests {
    use super::*;
    use agriloc_producer_runtime::capture::{CaptureHeader, CaptureSensor};

    fn capture(times: &[u64]) -> MagCapture {
        MagCapture {
            header: CaptureHeader::new(CaptureSensor::Hmc5883l).with("gain_lsb_per_gauss", 1090),
            gain_lsb_per_gauss: 1090,
            records: times
                .iter()
                .map(|&t_ns| MagRecord {
                    t_ns,
                    bytes: [0, 1, 0, 2, 0, 3],
                    reference_deg: Some(999.0),
                })
                .collect(),
            bad_records: 0,
            truncated_lines: 0,
        }
    }

    #[test]
    fn lines_are_interpolated_between_marks_and_left_alone_outside() {
        let marks =
            parse_marks("# turntable\n1000 0\n\n2000 20  # second mark\n3000 40\n").unwrap();
        let cap = capture(&[500, 1000, 1500, 2000, 2750, 3000, 3001]);
        let (out, s) = annotate(&cap, &marks).unwrap();
        let refs: Vec<Option<f64>> = out.records.iter().map(|r| r.reference_deg).collect();
        assert_eq!(
            refs,
            [
                None,
                Some(0.0),
                Some(10.0),
                Some(20.0),
                Some(35.0),
                Some(40.0),
                None
            ]
        );
        assert_eq!(
            s,
            AnnotateSummary {
                annotated: 5,
                outside: 2
            }
        );
        // Bytes and times are untouched; the header says where the references came from.
        assert!(
            out.records
                .iter()
                .zip(&cap.records)
                .all(|(a, b)| a.t_ns == b.t_ns && a.bytes == b.bytes)
        );
        assert_eq!(
            out.header.get::<String>("reference").unwrap().as_deref(),
            Some("turntable-marks")
        );
        assert_eq!(
            out.header.get::<u32>("gain_lsb_per_gauss").unwrap(),
            Some(1090)
        );
    }

    #[test]
    fn a_turn_through_north_interpolates_the_short_way_both_directions() {
        // Clockwise through north: 340 → 0 → 20.
        let marks = parse_marks("0 340\n1000 0\n2000 20\n").unwrap();
        assert_eq!(unwrap_marks(&marks).unwrap(), [340.0, 360.0, 380.0]);
        let (out, _) = annotate(&capture(&[500, 1500]), &marks).unwrap();
        assert_eq!(out.records[0].reference_deg, Some(350.0));
        assert_eq!(out.records[1].reference_deg, Some(10.0));
        // Counter-clockwise: 20 → 0 → -20 (written as 340).
        let marks = parse_marks("0 20\n1000 0\n2000 340\n").unwrap();
        let (out, _) = annotate(&capture(&[500, 1500, 2000]), &marks).unwrap();
        let refs: Vec<_> = out.records.iter().map(|r| r.reference_deg).collect();
        assert_eq!(refs, [Some(10.0), Some(350.0), Some(340.0)]);
        // Marks past 360 (a second revolution noted as 380, 400) mean the same.
        let marks = parse_marks("0 360\n1000 380\n").unwrap();
        let (out, _) = annotate(&capture(&[500]), &marks).unwrap();
        assert_eq!(out.records[0].reference_deg, Some(10.0));
    }

    #[test]
    fn bad_marks_are_refused_naming_the_line() {
        let cases = [
            (
                "1000 0\n2000\n",
                "line 2: expected `<t_ns> <heading_deg>`, found 1 field(s)",
            ),
            (
                "1000 0\n-5 20\n",
                "line 2: t_ns \"-5\" is not a whole number",
            ),
            (
                "1000 0\n2000 north\n",
                "line 2: heading \"north\" is not a finite number",
            ),
            ("1000 0\n2000 NaN\n", "line 2: heading \"NaN\""),
            (
                "1000 0\n1000 20\n",
                "line 2: t_ns 1000 is not after the previous mark's 1000",
            ),
            ("# only a comment\n1000 0\n", "1 mark(s): at least two"),
        ];
        for (text, want) in cases {
            let e = parse_marks(text).unwrap_err();
            assert!(e.contains(want), "{text:?}: {e}");
        }
        let marks = parse_marks("1000 0\n2000 180\n").unwrap();
        let e = annotate(&capture(&[1500]), &marks).unwrap_err();
        assert!(
            e.contains("180° apart") && e.contains("t_ns 1000 and 2000"),
            "{e}"
        );
    }
}
