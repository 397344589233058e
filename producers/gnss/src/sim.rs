//! Simulated NEO-M8P rover: ground truth → the exact UBX bytes the receiver sends.
//!
//! Per epoch (on the scenario time grid at `gnss.rate_hz`, k = 0, 1, ...): NAV-PVT, NAV-SAT,
//! NAV-HPPOSLLH, NAV-RELPOSNED v0 (rover relative to the base = `scenario.datum`), optionally an
//! NMEA GGA, then NAV-EOE. The bytes of epoch k become available at its time of validity +
//! `gnss.latency_ms`, the receiver's output delay.
//!
//! * Antenna truth = `truth.point_enu(lever_arm)`, at the base antenna's height (flat field).
//! * RTK state per scenario window: fixed (flags 0x83, carrSoln 2), float (0x43), 3-D (0x01, no
//!   valid RELPOSNED), none (fixType 0, gnssFixOK 0).
//! * Real error: a first-order Gauss–Markov process per state and axis with the model's sigma
//!   and correlation time (vertical: twice the horizontal sigma). All processes advance every
//!   epoch, so a state change switches to an already-running process (deterministic, no jump
//!   artefact of re-seeding).
//! * From float to fixed the float error decays into the fixed solution (`gnss.fix_decay_s`):
//!   the first fixed epochs still carry it, reported with the fixed hAcc.
//! * A false fix (`gnss.false_fix` windows): reported fixed, flags and hAcc as for a true fix,
//!   with the solution off by the window's offset (a wrong integer ambiguity).
//! * *Reported* accuracy per state from the model: hAcc 3 mm when fixed is optimistic against a
//!   7 mm real error, as on the real receiver; vAcc = 2 × hAcc.
//! * hMSL = height − 47.0 m (constant geoid separation; the geoid is not modelled).
//! * UTC starts at 2024-05-14T06:00:00Z at scenario time 0 (GPS − UTC = 18 s).
//!
//! Deterministic: one noise stream (`Rng::stream(seed, streams::GNSS)`), drawn in epoch order,
//! so the bytes depend only on the scenario, the seed and which epochs were produced.

use agriloc_producer_runtime::SimContext;
use agriloc_scenario::rng::streams;
use agriloc_scenario::{GaussMarkov, GnssModel, Rng, RtkState};

use crate::framer::write_ubx;
use crate::geodesy::{Geodetic, LocalFrame};
use crate::nav::{self, NavHpPosLlh, NavPvt, NavRelPosNed};
use agriloc_defs::civil::civil_from_days;

/// Constant geoid separation used for hMSL (m).
pub const SIM_GEOID_SEPARATION_M: f64 = 47.0;
/// UTC at scenario time 0, ms since 1970: 2024-05-14T06:00:00Z (a Tuesday).
const SIM_EPOCH_UNIX_MS: i64 = (19_857 * 86_400 + 6 * 3600) * 1000;
/// GPS − UTC (s).
const LEAP_S: i64 = 18;
/// GPS week 0 began 1980-01-06.
const GPS_EPOCH_UNIX_MS: i64 = 315_964_800_000;
const WEEK_MS: i64 = 604_800_000;

/// The simulated receiver.
#[derive(Debug, Clone)]
pub struct SimReceiver {
    ctx: SimContext,
    model: GnssModel,
    datum: LocalFrame,
    period_ns: u64,
    latency_ns: u64,
    /// Next epoch to produce.
    k: u64,
    rng: Rng,
    /// Error processes [fixed, float, 3-D] × [east, north, up].
    err: [[GaussMarkov; 3]; 3],
    /// State reported in the previous epoch, and the float error it carried.
    prev: Option<(RtkState, [f64; 3])>,
    /// The float error that decays into a new fix, and the fix's first epoch time (s).
    decaying: Option<([f64; 3], f64)>,
    frame: [u8; 3200],
}

fn state_index(s: RtkState) -> usize {
    match s {
        RtkState::Fixed => 0,
        RtkState::Float => 1,
        RtkState::Gnss3d | RtkState::NoFix => 2,
    }
}

impl SimReceiver {
    pub fn new(ctx: &SimContext) -> Self {
        let model = ctx.scenario.gnss.clone();
        let d = ctx.scenario.datum;
        let mut rng = Rng::stream(ctx.seed, streams::GNSS);
        let mk = |tau: f64, sigma: f64, rng: &mut Rng| {
            [
                GaussMarkov::new(tau, sigma, rng),
                GaussMarkov::new(tau, sigma, rng),
                GaussMarkov::new(tau, 2.0 * sigma, rng),
            ]
        };
        let err = [
            mk(model.fixed_tau_s, model.fixed_sigma_m, &mut rng),
            mk(model.float_tau_s, model.float_sigma_m, &mut rng),
            mk(model.gnss3d_tau_s, model.gnss3d_sigma_m, &mut rng),
        ];
        let period_ns = (1e9 / model.rate_hz).round().max(1.0) as u64;
        let latency_ns = (model.latency_ms * 1e6).round().max(0.0) as u64;
        Self {
            ctx: ctx.clone(),
            datum: LocalFrame::new(Geodetic::new(d.lat_deg, d.lon_deg, d.height_m)),
            model,
            period_ns,
            latency_ns,
            k: 0,
            rng,
            err,
            prev: None,
            decaying: None,
            frame: [0; 3200],
        }
    }

    /// The base station / ENU origin (= the scenario datum).
    pub fn base(&self) -> Geodetic {
        self.datum.origin
    }

    /// Time of validity of epoch `k` (CLOCK_MONOTONIC ns).
    pub fn epoch_time_ns(&self, k: u64) -> u64 {
        self.ctx.t0_ns + k * self.period_ns
    }

    /// When the next epoch's bytes are available.
    pub fn next_available_ns(&self) -> u64 {
        self.epoch_time_ns(self.k) + self.latency_ns
    }

    /// Produces and drops every epoch whose bytes were available before `now_ns` (a restart):
    /// the noise processes advance exactly as in an uninterrupted run, so the next epoch is the
    /// one the receiver would have sent anyway. Returns how many epochs were skipped.
    pub fn skip_until(&mut self, now_ns: u64) -> u64 {
        let mut scratch = Vec::with_capacity(4096);
        let mut skipped = 0;
        while self.next_available_ns() < now_ns {
            scratch.clear();
            self.produce(&mut scratch);
            skipped += 1;
        }
        skipped
    }

    /// Epochs produced so far.
    pub fn epochs(&self) -> u64 {
        self.k
    }

    /// Appends the bytes of the next epoch to `out`; returns (availability time, RTK state).
    pub fn produce(&mut self, out: &mut Vec<u8>) -> (u64, RtkState) {
        let k = self.k;
        self.k += 1;
        let t_ns = self.epoch_time_ns(k);
        let t_s = self.ctx.scenario_time_s(t_ns);
        let false_fix = self.model.false_fix_at(t_s);
        // A false fix is reported as fixed whatever the sky allows.
        let state = if false_fix.is_some() {
            RtkState::Fixed
        } else {
            self.model.state_at(t_s)
        };
        let dt = self.period_ns as f64 * 1e-9;
        if k > 0 {
            for axes in &mut self.err {
                for gm in axes.iter_mut() {
                    gm.step(dt, &mut self.rng);
                }
            }
        }
        let mut e = self.err[state_index(state)].map(|g| g.value);
        let float_now = self.err[state_index(RtkState::Float)].map(|g| g.value);
        if state == RtkState::Fixed {
            if let Some((RtkState::Float, float_err)) = self.prev
                && self.model.fix_decay_s > 0.0
            {
                self.decaying = Some((float_err, t_s));
            }
            if let Some((b, t_fix)) = self.decaying {
                let k = (-(t_s - t_fix) / self.model.fix_decay_s).exp();
                for (ei, bi) in e.iter_mut().zip(b) {
                    *ei += k * bi;
                }
            }
        } else {
            self.decaying = None;
        }
        if let Some([de, dn]) = false_fix {
            e[0] += de;
            e[1] += dn;
        }
        self.prev = Some((state, float_now));
        let truth = self.ctx.truth_at_ns(t_ns);
        let lever = self.model.lever_arm_m;
        let p = truth.point_enu(lever);
        let v = truth.point_velocity_enu(lever);
        let meas_enu = [p[0] + e[0], p[1] + e[1], e[2]];
        let vs = self.model.vel_sigma_mps;
        let vel_ned = [
            v[1] + self.rng.normal(vs),
            v[0] + self.rng.normal(vs),
            self.rng.normal(vs),
        ];

        // Time: iTOW (GPS) and UTC date fields.
        let t_ms = (t_s * 1000.0).round() as i64;
        let utc_ms = SIM_EPOCH_UNIX_MS + t_ms;
        let itow_ms = (utc_ms + LEAP_S * 1000 - GPS_EPOCH_UNIX_MS).rem_euclid(WEEK_MS) as u32;
        let day = utc_ms.div_euclid(86_400_000);
        let ms_of_day = utc_ms.rem_euclid(86_400_000);
        let (year, month, dom) = civil_from_days(day);

        let (fix_type, flags, num_sv, h_acc_m) = match state {
            RtkState::Fixed => (3, 0x83, self.model.num_sv, self.model.fixed_h_acc_m),
            RtkState::Float => (3, 0x43, self.model.num_sv, self.model.float_h_acc_m),
            RtkState::Gnss3d => (3, 0x01, self.model.num_sv, self.model.gnss3d_h_acc_m),
            RtkState::NoFix => (
                0,
                0x00,
                self.model.num_sv.min(3),
                20.0 * self.model.gnss3d_h_acc_m,
            ),
        };
        let v_acc_m = 2.0 * h_acc_m;

        let g = self.datum.enu_to_geodetic(meas_enu);
        let lat_e9 = (g.lat_deg * 1e9).round() as i64;
        let lon_e9 = (g.lon_deg * 1e9).round() as i64;
        let h_01mm = (g.height_m * 1e4).round() as i64;
        let hmsl_01mm = ((g.height_m - SIM_GEOID_SEPARATION_M) * 1e4).round() as i64;
        let mut hp = NavHpPosLlh::from_exact(itow_ms, lat_e9, lon_e9, h_01mm, hmsl_01mm);
        hp.h_acc_01mm = (h_acc_m * 1e4).round() as u32;
        hp.v_acc_01mm = (v_acc_m * 1e4).round() as u32;

        let mm = |x: f64| (x * 1e3).round() as i32;
        let g_speed = vel_ned[0].hypot(vel_ned[1]);
        let head = vel_ned[1].atan2(vel_ned[0]).to_degrees().rem_euclid(360.0);
        let pvt = NavPvt {
            itow_ms,
            year: year as u16,
            month,
            day: dom,
            hour: (ms_of_day / 3_600_000) as u8,
            min: (ms_of_day / 60_000 % 60) as u8,
            sec: (ms_of_day / 1000 % 60) as u8,
            valid: 0x07,
            t_acc_ns: 20,
            nano_ns: (ms_of_day % 1000) as i32 * 1_000_000,
            fix_type,
            flags,
            flags2: 0xE0,
            num_sv,
            lon_e7: hp.lon_e7,
            lat_e7: hp.lat_e7,
            height_mm: hp.height_mm,
            hmsl_mm: hp.hmsl_mm,
            h_acc_mm: (h_acc_m * 1e3).round() as u32,
            v_acc_mm: (v_acc_m * 1e3).round() as u32,
            vel_n_mmps: mm(vel_ned[0]),
            vel_e_mmps: mm(vel_ned[1]),
            vel_d_mmps: mm(vel_ned[2]),
            g_speed_mmps: mm(g_speed),
            head_mot_e5: (head * 1e5).round() as i32,
            s_acc_mmps: (self.model.s_acc_mps * 1e3).round() as u32,
            head_acc_e5: if g_speed > 0.1 { 50_000 } else { 18_000_000 },
            p_dop_e2: if state == RtkState::NoFix { 9999 } else { 130 },
        };
        self.put(out, nav::CLASS_NAV, nav::ID_NAV_PVT, &pvt.to_payload());
        if self.model.nav_sat {
            self.put_nav_sat(out, itow_ms, state, num_sv);
        }
        if self.model.hppos {
            self.put(out, nav::CLASS_NAV, nav::ID_NAV_HPPOSLLH, &hp.to_payload());
        }
        if self.model.relposned {
            let mut r = NavRelPosNed {
                itow_ms,
                ..Default::default()
            };
            match state {
                RtkState::Fixed | RtkState::Float => {
                    let carr = if state == RtkState::Fixed { 2 } else { 1 };
                    r.flags = NavRelPosNed::FLAG_GNSS_FIX_OK
                        | NavRelPosNed::FLAG_DIFF_SOLN
                        | NavRelPosNed::FLAG_REL_POS_VALID
                        | (carr << 3);
                    let ned = [meas_enu[1], meas_enu[0], -meas_enu[2]];
                    r.set_rel_pos_01mm(ned.map(|x| (x * 1e4).round() as i64));
                    let a = (h_acc_m * 1e4).round() as u32;
                    r.acc_01mm = [a, a, (v_acc_m * 1e4).round() as u32];
                }
                RtkState::Gnss3d => r.flags = NavRelPosNed::FLAG_GNSS_FIX_OK,
                RtkState::NoFix => {}
            }
            self.put(out, nav::CLASS_NAV, nav::ID_NAV_RELPOSNED, &r.to_payload());
        }
        if self.model.nmea_gga {
            put_gga(out, ms_of_day, &pvt, lat_e9, lon_e9);
        }
        if self.model.eoe {
            self.put(out, nav::CLASS_NAV, nav::ID_NAV_EOE, &itow_ms.to_le_bytes());
        }
        (t_ns + self.latency_ns, state)
    }

    fn put(&mut self, out: &mut Vec<u8>, class: u8, id: u8, payload: &[u8]) {
        if let Some(n) = write_ubx(&mut self.frame, class, id, payload) {
            out.extend_from_slice(&self.frame[..n]);
        }
    }

    fn put_nav_sat(&mut self, out: &mut Vec<u8>, itow_ms: u32, state: RtkState, used: u8) {
        // `used` satellites in the solution plus 4 tracked but unused; half GPS, half GLONASS.
        let n = (used as usize + 4).min(60);
        let mut p = [0u8; 8 + 12 * 60];
        p[0..4].copy_from_slice(&itow_ms.to_le_bytes());
        p[4] = 1;
        p[5] = n as u8;
        for i in 0..n {
            let o = 8 + 12 * i;
            let is_used = i < used as usize;
            let (lo, span) = match state {
                RtkState::NoFix => (18.0, 14.0),
                _ if is_used => (34.0, 16.0),
                _ => (20.0, 14.0),
            };
            let cno = (lo + span * self.rng.uniform()).round() as u8;
            p[o] = if i % 2 == 0 { 0 } else { 6 };
            p[o + 1] = (i / 2 + 1) as u8;
            p[o + 2] = cno;
            p[o + 3] = (15 + (i * 7) % 70) as u8;
            p[o + 4..o + 6].copy_from_slice(&(((i * 47) % 360) as i16).to_le_bytes());
            let quality = if cno >= 28 { 7u32 } else { 4 };
            let flags = quality | if is_used { 0x08 } else { 0 } | (1 << 4) | (1 << 11);
            p[o + 8..o + 12].copy_from_slice(&flags.to_le_bytes());
        }
        self.put(out, nav::CLASS_NAV, nav::ID_NAV_SAT, &p[..8 + 12 * n]);
    }
}

/// `$GNGGA` for the epoch (quality 4 fixed, 5 float, 1 GNSS, 0 none).
fn put_gga(out: &mut Vec<u8>, ms_of_day: i64, pvt: &NavPvt, lat_e9: i64, lon_e9: i64) {
    use core::fmt::Write as _;
    let dm = |v: i64| {
        let a = v.unsigned_abs() as f64 * 1e-9;
        let d = a.trunc();
        (d as u32, (a - d) * 60.0)
    };
    let (la_d, la_m) = dm(lat_e9);
    let (lo_d, lo_m) = dm(lon_e9);
    let q = match (pvt.fix_type, pvt.carr_soln_raw()) {
        (0, _) => 0,
        (_, 2) => 4,
        (_, 1) => 5,
        _ => 1,
    };
    let mut body = String::with_capacity(96);
    let _ = write!(
        body,
        "GNGGA,{:02}{:02}{:02}.{:02},{la_d:02}{la_m:08.5},{},{lo_d:03}{lo_m:08.5},{},{q},{:02},1.0,{:.1},M,{:.1},M,1.0,0000",
        ms_of_day / 3_600_000,
        ms_of_day / 60_000 % 60,
        ms_of_day / 1000 % 60,
        ms_of_day % 1000 / 10,
        if lat_e9 >= 0 { 'N' } else { 'S' },
        if lon_e9 >= 0 { 'E' } else { 'W' },
        pvt.num_sv,
        pvt.hmsl_mm as f64 * 1e-3,
        SIM_GEOID_SEPARATION_M,
    );
    let sum = body.bytes().fold(0u8, |a, c| a ^ c);
    out.push(b'$');
    out.extend_from_slice(body.as_bytes());
    out.extend_from_slice(format!("*{sum:02X}\r\n").as_bytes());
}

/// A simulated base in survey-in mode (`agriloc gnss configure base` on the real one): once a
/// second it sends NAV-SVIN with the running mean of its position, whose error and reported
/// accuracy shrink as 1/√duration; once the survey is valid (at least `min_dur_s` and the
/// accuracy below `acc_limit_m`) it stops surveying and sends RTCM3 1005 + 1077 each second.
#[derive(Debug, Clone)]
pub struct SimBase {
    ecef_m: [f64; 3],
    /// 1-s position noise (m, 1σ per axis): the mean's error is this / √dur.
    sigma_1s_m: f64,
    min_dur_s: u32,
    acc_limit_m: f64,
    /// Seconds surveyed so far.
    dur_s: u32,
    rng: Rng,
    sum_err_m: [f64; 3],
    station_id: u16,
}

impl SimBase {
    /// A base at `position`; `seed` drives its noise.
    pub fn new(position: Geodetic, min_dur_s: u32, acc_limit_m: f64, seed: u64) -> Self {
        Self {
            ecef_m: crate::geodesy::geodetic_to_ecef(position),
            sigma_1s_m: 1.5,
            min_dur_s,
            acc_limit_m,
            dur_s: 0,
            rng: Rng::stream(seed, streams::GNSS ^ 0x5B),
            sum_err_m: [0.0; 3],
            station_id: 42,
        }
    }

    /// The survey is done (the receiver switched to fixed mode with the mean).
    pub fn valid(&self) -> bool {
        self.dur_s >= self.min_dur_s && self.mean_acc_m() <= self.acc_limit_m
    }

    /// Reported 3-D accuracy of the mean (m).
    pub fn mean_acc_m(&self) -> f64 {
        if self.dur_s == 0 {
            return 100.0;
        }
        self.sigma_1s_m * 3f64.sqrt() / f64::from(self.dur_s).sqrt()
    }

    /// The bytes of the next second (iTOW `itow_ms`): NAV-SVIN, and RTCM3 once valid.
    pub fn produce(&mut self, itow_ms: u32, out: &mut Vec<u8>) {
        let surveying = !self.valid();
        if surveying {
            self.dur_s += 1;
            for e in &mut self.sum_err_m {
                *e += self.rng.normal(self.sigma_1s_m);
            }
        }
        let n = f64::from(self.dur_s.max(1));
        let mean: [f64; 3] = core::array::from_fn(|i| self.ecef_m[i] + self.sum_err_m[i] / n);
        let mut p = [0u8; 40];
        p[4..8].copy_from_slice(&itow_ms.to_le_bytes());
        p[8..12].copy_from_slice(&self.dur_s.to_le_bytes());
        for (i, m) in mean.iter().enumerate() {
            let tenth_mm = (m * 1e4).round() as i64;
            let cm = tenth_mm.div_euclid(100) as i32;
            let hp = tenth_mm.rem_euclid(100);
            // HP part in -99..99 with the same sign as the sum: a rest above 49 rounds up.
            let (cm, hp) = if hp > 49 {
                (cm + 1, hp - 100)
            } else {
                (cm, hp)
            };
            p[12 + 4 * i..16 + 4 * i].copy_from_slice(&cm.to_le_bytes());
            p[24 + i] = hp as i8 as u8;
        }
        let acc = (self.mean_acc_m() * 1e4).round().min(u32::MAX as f64) as u32;
        p[28..32].copy_from_slice(&acc.to_le_bytes());
        p[32..36].copy_from_slice(&self.dur_s.to_le_bytes());
        p[36] = u8::from(self.valid());
        p[37] = u8::from(!self.valid());
        let mut frame = [0u8; 48];
        if let Some(len) = write_ubx(&mut frame, nav::CLASS_NAV, nav::ID_NAV_SVIN, &p) {
            out.extend_from_slice(&frame[..len]);
        }
        if self.valid() {
            out.extend(crate::rtcm3::base_epoch(self.station_id, mean, itow_ms, 10));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use agriloc_defs::civil::days_from_civil;
    use agriloc_scenario::Scenario;

    #[test]
    fn a_surveying_base_reports_nav_svin_until_valid_then_sends_rtcm3() {
        use crate::framer::{Frame, Framer, FramerEvent};
        let pos = Geodetic::new(45.0, 4.0, 200.0);
        let mut base = SimBase::new(pos, 60, 0.3, 3);
        let mut fr = Framer::new();
        let mut svins = Vec::new();
        let mut rtcm_after = Vec::new();
        for s in 0..120u32 {
            let mut out = Vec::new();
            base.produce(100_000_000 + s * 1000, &mut out);
            fr.push(0, &out, &mut |ev, _| match ev {
                FramerEvent::Frame(Frame::Ubx(u)) => {
                    if let Ok(nav::UbxMessage::NavSvin(sv)) = nav::decode(u.class, u.id, u.payload)
                    {
                        svins.push(sv);
                    }
                }
                FramerEvent::Frame(Frame::Rtcm3(r)) => rtcm_after.push((s, r.msg_type)),
                _ => {}
            });
        }
        assert_eq!(svins.len(), 120);
        assert_eq!(fr.stats().ubx_bad_checksum + fr.stats().rtcm3_bad_crc, 0);
        // 1.5 m·√3/√dur ≤ 0.3 m from 75 s on.
        let first_valid = svins.iter().position(|s| s.valid).unwrap();
        assert_eq!(svins[first_valid].dur_s, 75);
        assert!(svins[..first_valid].iter().all(|s| s.active && !s.valid));
        assert!(
            svins[first_valid..]
                .iter()
                .all(|s| !s.active && s.dur_s == 75)
        );
        assert!((svins[first_valid].mean_acc_m() - 0.3).abs() < 0.001);
        // The mean is within a few σ of the antenna.
        let truth = crate::geodesy::geodetic_to_ecef(pos);
        let m = svins[first_valid].mean_ecef_m();
        let err = (0..3)
            .map(|i| (m[i] - truth[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(err < 1.0, "{err} m");
        // RTCM3 only once valid, 1005 among it.
        assert!(rtcm_after.iter().all(|&(s, _)| s as usize >= first_valid));
        assert!(rtcm_after.iter().any(|&(_, t)| t == 1005));
        assert!(rtcm_after.iter().any(|&(_, t)| t == 1077));
    }

    #[test]
    fn sim_epoch_is_2024_05_14() {
        assert_eq!(days_from_civil(2024, 5, 14), 19_857);
        assert_eq!(SIM_EPOCH_UNIX_MS % 86_400_000, 6 * 3_600_000);
    }

    #[test]
    fn a_restarted_receiver_resumes_with_the_epoch_it_would_have_sent() {
        let ctx = SimContext::new(Scenario::default(), Some(7), 1_000_000_000);
        let mut uninterrupted = SimReceiver::new(&ctx);
        let mut restarted = SimReceiver::new(&ctx);
        // Restarted 30.05 s into the run: the epochs available before then are stale.
        let now = 1_000_000_000 + 30_050_000_000;
        let skipped = restarted.skip_until(now);
        assert!(restarted.next_available_ns() >= now);
        assert!(restarted.next_available_ns() < now + restarted.period_ns);
        let mut expected = Vec::new();
        for _ in 0..skipped {
            expected.clear();
            uninterrupted.produce(&mut expected);
        }
        assert!(skipped >= 149, "{skipped}");
        let (mut a, mut b) = (Vec::new(), Vec::new());
        assert_eq!(uninterrupted.produce(&mut a), restarted.produce(&mut b));
        assert_eq!(
            a, b,
            "the resumed epoch is bit-identical to the uninterrupted one"
        );
        // Before t0 nothing is skipped.
        assert_eq!(SimReceiver::new(&ctx).skip_until(500_000_000), 0);
    }

    #[test]
    fn same_seed_same_bytes() {
        let ctx = SimContext::new(Scenario::default(), Some(7), 1_000_000_000);
        let (mut a, mut b) = (SimReceiver::new(&ctx), SimReceiver::new(&ctx));
        let (mut ba, mut bb) = (Vec::new(), Vec::new());
        for _ in 0..50 {
            a.produce(&mut ba);
            b.produce(&mut bb);
        }
        assert_eq!(ba, bb);
        let ctx2 = SimContext::new(Scenario::default(), Some(8), 1_000_000_000);
        let mut c = SimReceiver::new(&ctx2);
        let mut bc = Vec::new();
        for _ in 0..50 {
            c.produce(&mut bc);
        }
        assert_ne!(ba, bc, "another seed, other noise");
    }
}
