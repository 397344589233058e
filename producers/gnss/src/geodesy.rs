//! Exact WGS84 geodetic ↔ ECEF ↔ local ENU, and the choice of the local frame's origin.
//!
//! No flat-earth shortcut: a local ENU point is the ECEF difference to the origin rotated into
//! the origin's east/north/up axes. ECEF → geodetic iterates Bowring's formula to convergence
//! (< 1e-12 rad, far below 0.1 mm), so round trips are exact to the numerics of f64.
//!
//! Origin ([`OriginMode`], the `GnssFix::ENU_*` codes):
//! * **base** — the RTK base antenna. With a valid RELPOSNED the position is the base plus the
//!   relative vector (NED → ENU), which keeps the RTK centimetre even when the base's absolute
//!   position is only known to a metre (survey-in). Without one (no RTK), the absolute fix is
//!   expressed around the base's position, configured or learned from the first epoch that had
//!   both (rover ECEF − relative vector).
//! * **datum** — a configured WGS84 point: the absolute fix around it; with a valid RELPOSNED,
//!   base + relative vector expressed around the datum (the base is the datum unless its own
//!   position is configured).
//! * **first** — the first valid fix.

use shm_types::GnssFix;

/// WGS84 semi-major axis (m).
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// First eccentricity squared.
pub const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);
/// Semi-minor axis (m).
pub const WGS84_B: f64 = WGS84_A * (1.0 - WGS84_F);

/// A WGS84 position: latitude and longitude in degrees, ellipsoidal height in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geodetic {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub height_m: f64,
}

impl Geodetic {
    pub const fn new(lat_deg: f64, lon_deg: f64, height_m: f64) -> Self {
        Self {
            lat_deg,
            lon_deg,
            height_m,
        }
    }

    /// Finite and within ±90° / ±180°.
    pub fn is_valid(&self) -> bool {
        self.lat_deg.is_finite()
            && self.lon_deg.is_finite()
            && self.height_m.is_finite()
            && self.lat_deg.abs() <= 90.0
            && self.lon_deg.abs() <= 180.0
    }
}

/// Geodetic → ECEF (m).
pub fn geodetic_to_ecef(g: Geodetic) -> [f64; 3] {
    let (lat, lon) = (g.lat_deg.to_radians(), g.lon_deg.to_radians());
    let (sl, cl) = lat.sin_cos();
    let (so, co) = lon.sin_cos();
    let n = WGS84_A / (1.0 - WGS84_E2 * sl * sl).sqrt();
    [
        (n + g.height_m) * cl * co,
        (n + g.height_m) * cl * so,
        (n * (1.0 - WGS84_E2) + g.height_m) * sl,
    ]
}

/// ECEF (m) → geodetic, by Bowring's iteration (converges in 2–3 steps near the surface).
pub fn ecef_to_geodetic(x: [f64; 3]) -> Geodetic {
    let p = x[0].hypot(x[1]);
    let lon = x[1].atan2(x[0]);
    if p < 1e-9 {
        // On the polar axis.
        let lat = if x[2] >= 0.0 { 90.0 } else { -90.0 };
        return Geodetic::new(lat, lon.to_degrees(), x[2].abs() - WGS84_B);
    }
    let ep2 = WGS84_E2 / (1.0 - WGS84_E2);
    // Initial parametric latitude.
    let mut beta = (x[2] * WGS84_A).atan2(p * WGS84_B);
    let mut lat = 0.0;
    for _ in 0..10 {
        let (sb, cb) = beta.sin_cos();
        let new_lat =
            (x[2] + ep2 * WGS84_B * sb * sb * sb).atan2(p - WGS84_E2 * WGS84_A * cb * cb * cb);
        let done = (new_lat - lat).abs() < 1e-14;
        lat = new_lat;
        beta = ((1.0 - WGS84_F) * lat.sin()).atan2(lat.cos());
        if done {
            break;
        }
    }
    let (sl, cl) = lat.sin_cos();
    let n = WGS84_A / (1.0 - WGS84_E2 * sl * sl).sqrt();
    // The height formula that stays well-conditioned at every latitude.
    let h = p * cl + x[2] * sl - WGS84_A * WGS84_A / n;
    Geodetic::new(lat.to_degrees(), lon.to_degrees(), h)
}

/// A local east-north-up frame at an origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalFrame {
    pub origin: Geodetic,
    pub origin_ecef: [f64; 3],
    /// Rows: the east, north and up unit vectors in ECEF.
    rot: [[f64; 3]; 3],
}

impl LocalFrame {
    pub fn new(origin: Geodetic) -> Self {
        let (sl, cl) = origin.lat_deg.to_radians().sin_cos();
        let (so, co) = origin.lon_deg.to_radians().sin_cos();
        Self {
            origin,
            origin_ecef: geodetic_to_ecef(origin),
            rot: [
                [-so, co, 0.0],
                [-sl * co, -sl * so, cl],
                [cl * co, cl * so, sl],
            ],
        }
    }

    /// Rotates an ECEF vector into local ENU.
    pub fn ecef_vec_to_enu(&self, d: [f64; 3]) -> [f64; 3] {
        self.rot.map(|r| r[0] * d[0] + r[1] * d[1] + r[2] * d[2])
    }

    /// Rotates a local ENU vector into ECEF.
    pub fn enu_vec_to_ecef(&self, v: [f64; 3]) -> [f64; 3] {
        let r = &self.rot;
        [0, 1, 2].map(|j| r[0][j] * v[0] + r[1][j] * v[1] + r[2][j] * v[2])
    }

    pub fn ecef_to_enu(&self, x: [f64; 3]) -> [f64; 3] {
        let o = self.origin_ecef;
        self.ecef_vec_to_enu([x[0] - o[0], x[1] - o[1], x[2] - o[2]])
    }

    pub fn enu_to_ecef(&self, enu: [f64; 3]) -> [f64; 3] {
        let d = self.enu_vec_to_ecef(enu);
        let o = self.origin_ecef;
        [o[0] + d[0], o[1] + d[1], o[2] + d[2]]
    }

    pub fn geodetic_to_enu(&self, g: Geodetic) -> [f64; 3] {
        self.ecef_to_enu(geodetic_to_ecef(g))
    }

    pub fn enu_to_geodetic(&self, enu: [f64; 3]) -> Geodetic {
        ecef_to_geodetic(self.enu_to_ecef(enu))
    }
}

/// NED (north, east, down) → ENU.
pub fn ned_to_enu(ned: [f64; 3]) -> [f64; 3] {
    [ned[1], ned[0], -ned[2]]
}

/// How the local frame's origin is chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OriginMode {
    /// At the RTK base; `base` is its known position, if configured (else learned).
    Base { base: Option<Geodetic> },
    /// At a configured datum; `base` is the RTK base's position (default: the datum).
    Datum {
        datum: Geodetic,
        base: Option<Geodetic>,
    },
    /// At the first valid fix.
    FirstFix,
}

/// Turns each epoch's absolute and relative position into local ENU.
#[derive(Debug, Clone)]
pub struct EnuResolver {
    mode: OriginMode,
    /// The frame positions are expressed in (known once the origin is).
    frame: Option<LocalFrame>,
    /// The base's frame (to rotate a RELPOSNED vector, which is NED at the base).
    base: Option<LocalFrame>,
    base_learned: bool,
    /// Carrier solution of the epoch the base was learned from (a fixed one replaces a float).
    learned_from_carr: u8,
}

impl EnuResolver {
    pub fn new(mode: OriginMode) -> Self {
        let (frame, base) = match mode {
            OriginMode::Base { base } => {
                let b = base.map(LocalFrame::new);
                (b, b)
            }
            OriginMode::Datum { datum, base } => (
                Some(LocalFrame::new(datum)),
                Some(LocalFrame::new(base.unwrap_or(datum))),
            ),
            OriginMode::FirstFix => (None, None),
        };
        Self {
            mode,
            frame,
            base,
            base_learned: false,
            learned_from_carr: 0,
        }
    }

    pub fn mode(&self) -> OriginMode {
        self.mode
    }

    /// The frame's origin, once known.
    pub fn origin(&self) -> Option<Geodetic> {
        self.frame.map(|f| f.origin)
    }

    /// ENU (m) and its `GnssFix::ENU_*` origin code for one epoch. `abs` is the absolute
    /// position when the fix is valid; `relpos` the RELPOSNED vector (NED, m) and its carrier
    /// solution when relPosValid.
    pub fn resolve(
        &mut self,
        abs: Option<Geodetic>,
        relpos: Option<([f64; 3], u8)>,
    ) -> Option<([f64; 3], u8)> {
        let abs = abs.filter(Geodetic::is_valid);
        match self.mode {
            OriginMode::Base { .. } => {
                if let (Some(a), Some((ned, carr))) = (abs, relpos) {
                    self.learn_base(a, ned, carr);
                }
                if let Some((ned, _)) = relpos {
                    return Some((ned_to_enu(ned), GnssFix::ENU_BASE));
                }
                let frame = self.frame?;
                abs.map(|a| (frame.geodetic_to_enu(a), GnssFix::ENU_BASE))
            }
            OriginMode::Datum { .. } => {
                let frame = self.frame?;
                if let (Some((ned, _)), Some(base)) = (relpos, self.base) {
                    let rover = base.enu_to_ecef(ned_to_enu(ned));
                    return Some((frame.ecef_to_enu(rover), GnssFix::ENU_DATUM));
                }
                abs.map(|a| (frame.geodetic_to_enu(a), GnssFix::ENU_DATUM))
            }
            OriginMode::FirstFix => {
                let a = abs?;
                let frame = *self.frame.get_or_insert_with(|| LocalFrame::new(a));
                Some((frame.geodetic_to_enu(a), GnssFix::ENU_FIRST_FIX))
            }
        }
    }

    /// Base = rover − relative vector, when the base's position was not configured. Learned
    /// once, replaced only by an epoch with a better carrier solution (fixed over float).
    fn learn_base(&mut self, rover: Geodetic, ned: [f64; 3], carr: u8) {
        let OriginMode::Base { base: None } = self.mode else {
            return;
        };
        if self.base.is_some() && (!self.base_learned || carr <= self.learned_from_carr) {
            return;
        }
        // The vector is NED at the base; the rover's axes differ by baseline/R (≈ 1.6e-5 rad per
        // 100 m): one refinement with the first estimate's axes removes that.
        let rover_ecef = geodetic_to_ecef(rover);
        let mut axes = LocalFrame::new(rover);
        let mut base_ecef = [0.0; 3];
        for _ in 0..2 {
            let d = axes.enu_vec_to_ecef(ned_to_enu(ned));
            base_ecef = [0, 1, 2].map(|i| rover_ecef[i] - d[i]);
            axes = LocalFrame::new(ecef_to_geodetic(base_ecef));
        }
        let f = LocalFrame::new(ecef_to_geodetic(base_ecef));
        self.frame = Some(f);
        self.base = Some(f);
        self.base_learned = true;
        self.learned_from_carr = carr;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    }

    #[test]
    fn ecef_round_trip_is_below_a_tenth_of_a_millimetre_everywhere() {
        let mut worst: f64 = 0.0;
        for lat in (-90..=90).step_by(5) {
            for lon in (-180..=180).step_by(15) {
                for h in [-100.0, 0.0, 486.0, 9000.0] {
                    let g = Geodetic::new(lat as f64 + 0.123_456_789, lon as f64 * 0.999, h);
                    let g = Geodetic::new(g.lat_deg.clamp(-90.0, 90.0), g.lon_deg, g.height_m);
                    let x = geodetic_to_ecef(g);
                    let back = geodetic_to_ecef(ecef_to_geodetic(x));
                    worst = worst.max(dist(x, back));
                }
            }
        }
        assert!(worst < 1e-4, "worst ECEF round trip {worst} m");
        assert!(
            worst < 1e-6,
            "the iteration should converge far below 0.1 mm: {worst}"
        );
    }

    #[test]
    fn known_ecef_values() {
        // Equator / prime meridian, and the north pole.
        let x = geodetic_to_ecef(Geodetic::new(0.0, 0.0, 0.0));
        assert!(dist(x, [WGS84_A, 0.0, 0.0]) < 1e-9);
        let x = geodetic_to_ecef(Geodetic::new(90.0, 0.0, 0.0));
        assert!(dist(x, [0.0, 0.0, WGS84_B]) < 1e-6);
        // gpsd's m8p TPV: lat 50.135085, lon 14.4299466, altHAE 348.839 ↔ ecef
        // (3967331.89, 1020848.29, 4872701.45) (POSECEF, cm resolution).
        let x = geodetic_to_ecef(Geodetic::new(50.135_085, 14.429_946_6, 348.839));
        assert!(
            dist(x, [3_967_331.89, 1_020_848.29, 4_872_701.45]) < 0.03,
            "{x:?}"
        );
    }

    #[test]
    fn enu_round_trip_and_axes() {
        let f = LocalFrame::new(Geodetic::new(48.402_315, 11.739_812, 486.0));
        for enu in [
            [0.0, 0.0, 0.0],
            [100.0, -250.0, 1.5],
            [-3000.0, 4000.0, -20.0],
        ] {
            let g = f.enu_to_geodetic(enu);
            let back = f.geodetic_to_enu(g);
            assert!(dist(enu, back) < 1e-4, "{enu:?} -> {back:?}");
        }
        // 1e-5 deg of latitude ≈ 1.11 m north, 0 east.
        let n = f.geodetic_to_enu(Geodetic::new(48.402_325, 11.739_812, 486.0));
        assert!(n[0].abs() < 1e-6 && (n[1] - 1.1118).abs() < 1e-3, "{n:?}");
        // Curvature: 1 km east at constant height drops about 78 mm below the tangent plane.
        let g = Geodetic::new(
            48.402_315,
            11.739_812 + 1000.0 / (111_320.0 * 0.6638),
            486.0,
        );
        let e = f.geodetic_to_enu(g);
        assert!(e[2] < -0.07 && e[2] > -0.09, "{e:?}");
    }

    #[test]
    fn base_origin_uses_relpos_then_the_learned_base() {
        let base = Geodetic::new(48.4, 11.7, 500.0);
        let bf = LocalFrame::new(base);
        let rover = bf.enu_to_geodetic([12.0, 34.0, 0.5]);
        // The same offset as the receiver reports it: north, east, down.
        let ned = [34.0, 12.0, -0.5];
        let mut r = EnuResolver::new(OriginMode::Base { base: None });
        assert_eq!(r.resolve(Some(rover), None), None, "no base known yet");
        let (enu, code) = r.resolve(Some(rover), Some((ned, 2))).unwrap();
        assert_eq!(code, GnssFix::ENU_BASE);
        assert!(dist(enu, [12.0, 34.0, 0.5]) < 1e-12);
        let learned = r.origin().unwrap();
        assert!(dist(geodetic_to_ecef(learned), geodetic_to_ecef(base)) < 1e-4);
        // RTK lost: the absolute fix around the learned base lands in the same frame.
        let (enu, _) = r.resolve(Some(rover), None).unwrap();
        assert!(dist(enu, [12.0, 34.0, 0.5]) < 1e-4, "{enu:?}");
    }

    #[test]
    fn datum_origin_and_first_fix() {
        let datum = Geodetic::new(48.4, 11.7, 500.0);
        let base = LocalFrame::new(datum).enu_to_geodetic([-50.0, 20.0, 0.0]);
        let mut r = EnuResolver::new(OriginMode::Datum {
            datum,
            base: Some(base),
        });
        let (enu, code) = r.resolve(None, Some(([1.0, 2.0, 0.0], 2))).unwrap();
        assert_eq!(code, GnssFix::ENU_DATUM);
        // base (−50, 20) + (E 2, N 1), up to the tiny axis rotation over 54 m.
        assert!(dist(enu, [-48.0, 21.0, 0.0]) < 1e-3, "{enu:?}");
        let mut r = EnuResolver::new(OriginMode::FirstFix);
        assert_eq!(r.resolve(None, None), None);
        let (enu, code) = r.resolve(Some(datum), None).unwrap();
        assert_eq!((enu, code), ([0.0, 0.0, 0.0], GnssFix::ENU_FIRST_FIX));
    }
}
