//! Ground-truth trajectory: crop rows joined by headland turns, driven with finite acceleration.
//!
//! The path is a chain of lines and circular arcs; the speed profile ramps linearly (constant
//! acceleration) from one segment's speed to the next at the start of each segment, and brakes to
//! a stop at the end of the last. Everything is closed-form, so `state_at` is exact at any time
//! and costs a binary search.

use core::f64::consts::{FRAC_PI_2, PI};

use crate::model::{TrajectorySpec, TurnSide};

/// What the robot is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SegmentKind {
    /// Driving crop row `n`.
    Row(u32),
    /// Headland turn after row `n`.
    Turn(u32),
    /// Standing still (before the start or after the end).
    Stopped,
}

impl SegmentKind {
    pub fn row_index(self) -> i32 {
        match self {
            Self::Row(n) => n as i32,
            _ => -1,
        }
    }
    /// 0 row, 1 turn, 2 stopped (the `GroundTruth::segment` encoding).
    pub fn code(self) -> u32 {
        match self {
            Self::Row(_) => 0,
            Self::Turn(_) => 1,
            Self::Stopped => 2,
        }
    }
}

/// The true state at one instant. Heading is ENU, counter-clockwise from east.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthState {
    pub t_s: f64,
    pub x_m: f64,
    pub y_m: f64,
    pub heading_rad: f64,
    pub speed_mps: f64,
    pub yaw_rate_rps: f64,
    /// Longitudinal acceleration (m/s²).
    pub accel_mps2: f64,
    /// Path length travelled since the start (m).
    pub distance_m: f64,
    pub kind: SegmentKind,
}

impl TruthState {
    /// Position of a body-frame (FLU) point `r` = (forward, left) in ENU.
    pub fn point_enu(&self, r: [f64; 2]) -> [f64; 2] {
        let (s, c) = (libm::sin(self.heading_rad), libm::cos(self.heading_rad));
        [
            self.x_m + c * r[0] - s * r[1],
            self.y_m + s * r[0] + c * r[1],
        ]
    }

    /// Ground velocity (ENU, m/s) of a body-frame point `r`: v·e_fwd + ω × r.
    pub fn point_velocity_enu(&self, r: [f64; 2]) -> [f64; 2] {
        let b = self.point_velocity_body(r);
        let (s, c) = (libm::sin(self.heading_rad), libm::cos(self.heading_rad));
        [c * b[0] - s * b[1], s * b[0] + c * b[1]]
    }

    /// Ground velocity of a body-frame point `r` in the body frame (forward, left).
    pub fn point_velocity_body(&self, r: [f64; 2]) -> [f64; 2] {
        [
            self.speed_mps - self.yaw_rate_rps * r[1],
            self.yaw_rate_rps * r[0],
        ]
    }
}

/// One geometric element with its speed profile.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    pub kind: SegmentKind,
    pub start: [f64; 2],
    pub heading0: f64,
    pub length: f64,
    /// Signed curvature (1/m): 0 for a line, + for a left (counter-clockwise) turn.
    pub curvature: f64,
    /// Start time (s) and distance (m) of the segment on the whole trajectory.
    pub t0: f64,
    pub s0: f64,
    v_in: f64,
    v_cruise: f64,
    accel: f64,
    t_ramp: f64,
    s_ramp: f64,
    t_cruise: f64,
    /// Deceleration magnitude when the segment ends in a stop, else 0.
    brake: f64,
    t_brake: f64,
    pub duration: f64,
}

impl Segment {
    /// Pose at arc length `s` along this segment.
    fn pose_at(&self, s: f64) -> (f64, f64, f64) {
        let h0 = self.heading0;
        if self.curvature == 0.0 {
            (
                self.start[0] + s * libm::cos(h0),
                self.start[1] + s * libm::sin(h0),
                h0,
            )
        } else {
            let k = self.curvature;
            let h = h0 + k * s;
            (
                self.start[0] + (libm::sin(h) - libm::sin(h0)) / k,
                self.start[1] - (libm::cos(h) - libm::cos(h0)) / k,
                h,
            )
        }
    }

    /// (distance along the segment, speed, acceleration) at local time `tau`.
    fn motion_at(&self, tau: f64) -> (f64, f64, f64) {
        let tau = tau.clamp(0.0, self.duration);
        if tau < self.t_ramp {
            let a = self.accel;
            (
                self.v_in * tau + 0.5 * a * tau * tau,
                self.v_in + a * tau,
                a,
            )
        } else if tau < self.t_ramp + self.t_cruise || self.brake == 0.0 {
            (
                self.s_ramp + self.v_cruise * (tau - self.t_ramp),
                self.v_cruise,
                0.0,
            )
        } else {
            let tb = (tau - self.t_ramp - self.t_cruise).min(self.t_brake);
            let s_c = self.v_cruise * self.t_cruise;
            (
                self.s_ramp + s_c + self.v_cruise * tb - 0.5 * self.brake * tb * tb,
                (self.v_cruise - self.brake * tb).max(0.0),
                -self.brake,
            )
        }
    }
}

/// A crop row as a line, for guidance and for evaluating cross-track error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowLine {
    pub index: u32,
    pub start: [f64; 2],
    pub end: [f64; 2],
    /// Driving direction (ENU, CCW from east).
    pub heading_rad: f64,
}

/// Where a pose is relative to the nearest aligned row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowRelation {
    pub row: u32,
    /// Signed distance to the row line, positive when the pose is left of the driving direction.
    pub cross_track_m: f64,
    /// Distance along the row from its start.
    pub along_m: f64,
    /// Pose heading minus row heading, wrapped to (−π, π].
    pub heading_error_rad: f64,
}

/// Wraps an angle to (−π, π].
pub fn wrap_pi(a: f64) -> f64 {
    let mut x = libm::fmod(a + PI, 2.0 * PI);
    if x <= 0.0 {
        x += 2.0 * PI;
    }
    x - PI
}

impl RowLine {
    pub fn length_m(&self) -> f64 {
        libm::hypot(self.end[0] - self.start[0], self.end[1] - self.start[1])
    }

    pub fn relate(&self, x: f64, y: f64, heading: f64) -> RowRelation {
        let (s, c) = (libm::sin(self.heading_rad), libm::cos(self.heading_rad));
        let dx = x - self.start[0];
        let dy = y - self.start[1];
        RowRelation {
            row: self.index,
            cross_track_m: -s * dx + c * dy,
            along_m: c * dx + s * dy,
            heading_error_rad: wrap_pi(heading - self.heading_rad),
        }
    }
}

/// Trajectory construction failed; `field` names the scenario key at fault.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryError {
    pub field: &'static str,
    pub message: String,
}

/// The whole ground-truth path.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    segments: Vec<Segment>,
    rows: Vec<RowLine>,
    start_wait_s: f64,
    start_pose: (f64, f64, f64),
    end_pose: (f64, f64, f64),
    length_m: f64,
    end_time_s: f64,
}

impl Trajectory {
    pub fn new(spec: &TrajectorySpec) -> Result<Self, TrajectoryError> {
        let err = |field: &'static str, message: String| TrajectoryError { field, message };
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if spec.rows == 0 {
            return Err(err("trajectory.rows", "must be at least 1".into()));
        }
        if !pos(spec.row_length_m) {
            return Err(err("trajectory.row_length_m", "must be > 0".into()));
        }
        if !pos(spec.row_speed_mps) {
            return Err(err("trajectory.row_speed_mps", "must be > 0".into()));
        }
        if !pos(spec.accel_mps2) {
            return Err(err("trajectory.accel_mps2", "must be > 0".into()));
        }
        if !(spec.start_wait_s.is_finite() && spec.start_wait_s >= 0.0) {
            return Err(err("trajectory.start_wait_s", "must be >= 0".into()));
        }
        if spec.rows > 1 {
            if !pos(spec.row_spacing_m) {
                return Err(err("trajectory.row_spacing_m", "must be > 0".into()));
            }
            if !pos(spec.turn_radius_m) || spec.turn_radius_m > spec.row_spacing_m / 2.0 + 1e-9 {
                return Err(err(
                    "trajectory.turn_radius_m",
                    format!(
                        "must be > 0 and at most half the row spacing ({} m)",
                        spec.row_spacing_m / 2.0
                    ),
                ));
            }
            if !pos(spec.turn_speed_mps) {
                return Err(err("trajectory.turn_speed_mps", "must be > 0".into()));
            }
        }

        let h0 = spec.heading_deg.to_radians();
        let side = match spec.turn_side {
            TurnSide::Left => 1.0,
            TurnSide::Right => -1.0,
        };
        // Geometry first: (kind, start, heading, length, curvature, speed).
        let mut geo: Vec<(SegmentKind, [f64; 2], f64, f64, f64, f64)> = Vec::new();
        let mut rows = Vec::new();
        let (n_x, n_y) = (-libm::sin(h0) * side, libm::cos(h0) * side); // towards the next row
        let dir = (libm::cos(h0), libm::sin(h0));
        for i in 0..spec.rows {
            let off = i as f64 * spec.row_spacing_m;
            let base = [spec.start_m[0] + n_x * off, spec.start_m[1] + n_y * off];
            let far = [
                base[0] + dir.0 * spec.row_length_m,
                base[1] + dir.1 * spec.row_length_m,
            ];
            let (start, end, heading) = if i % 2 == 0 {
                (base, far, h0)
            } else {
                (far, base, h0 + PI)
            };
            let heading = wrap_pi(heading);
            rows.push(RowLine {
                index: i,
                start,
                end,
                heading_rad: heading,
            });
            geo.push((
                SegmentKind::Row(i),
                start,
                heading,
                spec.row_length_m,
                0.0,
                spec.row_speed_mps,
            ));
            if i + 1 < spec.rows {
                // Turn towards the next row: left-side fields turn CCW after even rows.
                let turn_sign = if i % 2 == 0 { side } else { -side };
                let r = spec.turn_radius_m;
                let k = turn_sign / r;
                let quarter = FRAC_PI_2 * r;
                let straight = spec.row_spacing_m - 2.0 * r;
                geo.push((
                    SegmentKind::Turn(i),
                    end,
                    heading,
                    quarter,
                    k,
                    spec.turn_speed_mps,
                ));
                if straight > 1e-9 {
                    geo.push((
                        SegmentKind::Turn(i),
                        [0.0; 2],
                        0.0,
                        straight,
                        0.0,
                        spec.turn_speed_mps,
                    ));
                }
                geo.push((
                    SegmentKind::Turn(i),
                    [0.0; 2],
                    0.0,
                    quarter,
                    k,
                    spec.turn_speed_mps,
                ));
            }
        }

        // Chain the segments (each starts where the previous ended) and lay out the speed profile.
        let mut segments: Vec<Segment> = Vec::with_capacity(geo.len());
        let mut t = spec.start_wait_s;
        let mut s_total = 0.0;
        let mut v_in = 0.0;
        let n = geo.len();
        for (idx, (kind, start, heading, length, curvature, v)) in geo.into_iter().enumerate() {
            let (start, heading) = match (idx, segments.last()) {
                (0, _) | (_, None) => (start, heading),
                (_, Some(prev)) if matches!(kind, SegmentKind::Row(_)) => {
                    let (x, y, h) = prev.pose_at(prev.length);
                    // Rows are placed exactly; the chained end of a turn must coincide.
                    debug_assert!(libm::hypot(x - start[0], y - start[1]) < 1e-6);
                    let _ = (x, y, h);
                    (start, heading)
                }
                (_, Some(prev)) => {
                    let (x, y, h) = prev.pose_at(prev.length);
                    ([x, y], wrap_pi(h))
                }
            };
            let a = spec.accel_mps2;
            let t_ramp = (v - v_in).abs() / a;
            let s_ramp = 0.5 * (v + v_in) * t_ramp;
            let last = idx + 1 == n;
            let (brake, t_brake, s_brake) = if last {
                (a, v / a, v * v / (2.0 * a))
            } else {
                (0.0, 0.0, 0.0)
            };
            if s_ramp + s_brake > length + 1e-9 {
                return Err(err(
                    "trajectory.accel_mps2",
                    format!(
                        "too low: changing speed needs {:.2} m but the segment is {:.2} m long",
                        s_ramp + s_brake,
                        length
                    ),
                ));
            }
            let t_cruise = (length - s_ramp - s_brake) / v;
            let accel = if v >= v_in { a } else { -a };
            let duration = t_ramp + t_cruise + t_brake;
            segments.push(Segment {
                kind,
                start,
                heading0: heading,
                length,
                curvature,
                t0: t,
                s0: s_total,
                v_in,
                v_cruise: v,
                accel,
                t_ramp,
                s_ramp,
                t_cruise,
                brake,
                t_brake,
                duration,
            });
            t += duration;
            s_total += length;
            v_in = if last { 0.0 } else { v };
        }
        let first = &segments[0];
        let last = &segments[segments.len() - 1];
        let end_pose = last.pose_at(last.length);
        Ok(Self {
            start_pose: (first.start[0], first.start[1], first.heading0),
            end_pose: (end_pose.0, end_pose.1, wrap_pi(end_pose.2)),
            segments,
            rows,
            start_wait_s: spec.start_wait_s,
            length_m: s_total,
            end_time_s: t,
        })
    }

    /// Total path length (m).
    pub fn length_m(&self) -> f64 {
        self.length_m
    }
    /// Time at which the robot comes to rest at the end (s).
    pub fn end_time_s(&self) -> f64 {
        self.end_time_s
    }
    pub fn start_wait_s(&self) -> f64 {
        self.start_wait_s
    }
    pub fn rows(&self) -> &[RowLine] {
        &self.rows
    }
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// True state at scenario time `t_s` (before the start and after the end the robot stands).
    pub fn state_at(&self, t_s: f64) -> TruthState {
        let stopped = |(x, y, h): (f64, f64, f64), d: f64| TruthState {
            t_s,
            x_m: x,
            y_m: y,
            heading_rad: h,
            speed_mps: 0.0,
            yaw_rate_rps: 0.0,
            accel_mps2: 0.0,
            distance_m: d,
            kind: SegmentKind::Stopped,
        };
        // Also true for a NaN time: the robot stands at the start.
        if t_s.is_nan() || t_s < self.start_wait_s {
            return stopped(self.start_pose, 0.0);
        }
        if t_s >= self.end_time_s {
            return stopped(self.end_pose, self.length_m);
        }
        // Last segment starting at or before t.
        let i = self
            .segments
            .partition_point(|s| s.t0 <= t_s)
            .saturating_sub(1);
        let seg = &self.segments[i];
        let (s, v, a) = seg.motion_at(t_s - seg.t0);
        let (x, y, h) = seg.pose_at(s);
        TruthState {
            t_s,
            x_m: x,
            y_m: y,
            heading_rad: wrap_pi(h),
            speed_mps: v,
            yaw_rate_rps: seg.curvature * v,
            accel_mps2: a,
            distance_m: seg.s0 + s,
            kind: seg.kind,
        }
    }

    /// The row a pose is driving, if any: the nearest row whose direction is within 60° of the
    /// heading and whose span (±1 m) contains the pose's projection.
    pub fn locate_row(&self, x: f64, y: f64, heading: f64) -> Option<RowRelation> {
        self.rows
            .iter()
            .map(|r| (r, r.relate(x, y, heading)))
            .filter(|(r, rel)| {
                rel.heading_error_rad.abs() < 60f64.to_radians()
                    && rel.along_m > -1.0
                    && rel.along_m < r.length_m() + 1.0
            })
            .min_by(|a, b| a.1.cross_track_m.abs().total_cmp(&b.1.cross_track_m.abs()))
            .map(|(_, rel)| rel)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::TrajectorySpec;

    fn serpentine() -> TrajectorySpec {
        TrajectorySpec {
            rows: 3,
            row_length_m: 20.0,
            row_spacing_m: 3.0,
            turn_radius_m: 1.0,
            row_speed_mps: 0.8,
            turn_speed_mps: 0.5,
            accel_mps2: 0.5,
            start_wait_s: 2.0,
            heading_deg: 0.0,
            start_m: [1.0, 2.0],
            turn_side: TurnSide::Left,
        }
    }

    #[test]
    fn path_is_continuous_in_position_and_heading() {
        let tr = Trajectory::new(&serpentine()).unwrap();
        let mut prev = tr.state_at(0.0);
        let mut t = 0.0;
        while t < tr.end_time_s() + 1.0 {
            t += 0.004;
            let s = tr.state_at(t);
            let step = libm::hypot(s.x_m - prev.x_m, s.y_m - prev.y_m);
            assert!(step <= 0.8 * 0.004 + 1e-9, "jump of {step} m at t={t}");
            // Turns are entered at row speed and slow down inside the arc: ω ≤ 0.8 / r.
            assert!(wrap_pi(s.heading_rad - prev.heading_rad).abs() <= 0.8 / 1.0 * 0.004 + 1e-9);
            assert!(s.distance_m >= prev.distance_m - 1e-12);
            prev = s;
        }
        // 3 rows of 20 m + 2 turns of (2 quarter arcs of r=1 + 1 m straight).
        let expected = 60.0 + 2.0 * (PI * 1.0 + 1.0);
        assert!((tr.length_m() - expected).abs() < 1e-9);
        assert!((prev.distance_m - expected).abs() < 1e-9);
    }

    #[test]
    fn rows_alternate_direction_and_sit_one_spacing_apart() {
        let tr = Trajectory::new(&serpentine()).unwrap();
        let r = tr.rows();
        assert_eq!(r.len(), 3);
        assert!((r[0].heading_rad - 0.0).abs() < 1e-12);
        assert!((wrap_pi(r[1].heading_rad - PI)).abs() < 1e-12);
        assert!((r[1].start[1] - r[0].start[1] - 3.0).abs() < 1e-12);
        assert!((r[1].start[0] - 21.0).abs() < 1e-12);
        // The end of the first turn is exactly the start of row 1.
        let t_row1 = tr
            .segments()
            .iter()
            .find(|s| s.kind == SegmentKind::Row(1))
            .unwrap()
            .t0;
        let s = tr.state_at(t_row1);
        assert!(libm::hypot(s.x_m - 21.0, s.y_m - 5.0) < 1e-9, "{s:?}");
        assert!(wrap_pi(s.heading_rad - PI).abs() < 1e-9);
    }

    #[test]
    fn speed_ramps_with_the_configured_acceleration_and_ends_at_rest() {
        let tr = Trajectory::new(&serpentine()).unwrap();
        let s = tr.state_at(2.0 + 0.5); // 0.5 s after starting at 0.5 m/s²
        assert!((s.speed_mps - 0.25).abs() < 1e-12);
        assert!((s.accel_mps2 - 0.5).abs() < 1e-12);
        let end = tr.state_at(tr.end_time_s() - 1e-6);
        assert!(end.speed_mps < 1e-5);
        let after = tr.state_at(tr.end_time_s() + 10.0);
        assert_eq!(after.kind, SegmentKind::Stopped);
        assert!((after.distance_m - tr.length_m()).abs() < 1e-12);
        // In a turn, yaw rate = v / r.
        let turn = tr
            .segments()
            .iter()
            .find(|s| s.kind == SegmentKind::Turn(0))
            .unwrap();
        let st = tr.state_at(turn.t0 + turn.duration * 0.9);
        assert!((st.yaw_rate_rps - st.speed_mps / 1.0).abs() < 1e-12);
    }

    #[test]
    fn straight_run_covers_exactly_its_length() {
        let spec = TrajectorySpec {
            rows: 1,
            row_length_m: 4.27,
            row_speed_mps: 0.2,
            ..serpentine()
        };
        let tr = Trajectory::new(&spec).unwrap();
        let end = tr.state_at(1e9);
        assert!((end.x_m - 1.0 - 4.27).abs() < 1e-12);
        assert!((end.distance_m - 4.27).abs() < 1e-12);
    }

    #[test]
    fn bad_specs_name_their_field() {
        let e = Trajectory::new(&TrajectorySpec {
            turn_radius_m: 2.0,
            ..serpentine()
        })
        .unwrap_err();
        assert_eq!(e.field, "trajectory.turn_radius_m");
        let e = Trajectory::new(&TrajectorySpec {
            row_speed_mps: f64::NAN,
            ..serpentine()
        })
        .unwrap_err();
        assert_eq!(e.field, "trajectory.row_speed_mps");
        let e = Trajectory::new(&TrajectorySpec {
            accel_mps2: 0.001,
            ..serpentine()
        })
        .unwrap_err();
        assert_eq!(e.field, "trajectory.accel_mps2");
    }

    #[test]
    fn locate_row_gives_signed_cross_track_error() {
        let tr = Trajectory::new(&serpentine()).unwrap();
        // 5 cm left of row 0 (heading east, left = north).
        let rel = tr.locate_row(10.0, 2.05, 0.01).unwrap();
        assert_eq!(rel.row, 0);
        assert!((rel.cross_track_m - 0.05).abs() < 1e-12);
        assert!((rel.along_m - 9.0).abs() < 1e-12);
        // Row 1 is driven west: a point north of it is to its right (negative).
        let rel = tr.locate_row(10.0, 5.05, PI).unwrap();
        assert_eq!(rel.row, 1);
        assert!((rel.cross_track_m + 0.05).abs() < 1e-12);
        // In the headland, beyond the row ends, no row.
        assert!(tr.locate_row(22.5, 3.5, FRAC_PI_2).is_none());
    }

    #[test]
    fn wrap_pi_maps_into_half_open_interval() {
        assert!((wrap_pi(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(-PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(0.1) - 0.1).abs() < 1e-15);
        assert!((wrap_pi(-0.1 - 2.0 * PI) + 0.1).abs() < 1e-12);
    }
}
