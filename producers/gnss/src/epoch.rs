//! Epoch assembly: the NAV messages of one navigation epoch (same iTOW) → one `GnssFix`.
//!
//! An epoch opens with its first NAV message and closes on NAV-EOE of the same iTOW (when the
//! receiver sends it), else on the first NAV message of a new iTOW, else after a timeout (the
//! last epoch of a stream without EOE, or a receiver that stopped mid-epoch). An epoch without
//! NAV-PVT yields no fix (counted).
//!
//! Measurement time = host CLOCK_MONOTONIC of the epoch's first byte − the configured receiver
//! latency (the receiver sends an epoch some 10–100 ms after its time of validity).
//!
//! Position: NAV-HPPOSLLH (1e-9 deg, 0.1 mm) whenever it is present in the epoch, else NAV-PVT;
//! the relative vector with its 0.1 mm parts from NAV-RELPOSNED (v0).

use shm_types::{GnssFix, Message};

use crate::geodesy::{EnuResolver, Geodetic};
use crate::nav::{NavHpPosLlh, NavPvt, NavRelPosNed, UbxMessage};

/// Timing of epoch assembly.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpochConfig {
    /// Subtracted from the first byte's time to get `t_meas_ns`.
    pub receiver_latency_ns: u64,
    /// An epoch still open this long after its first byte is closed.
    pub timeout_ns: u64,
}

impl Default for EpochConfig {
    fn default() -> Self {
        Self {
            receiver_latency_ns: 100_000_000,
            timeout_ns: 500_000_000,
        }
    }
}

/// How an epoch was closed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloseReason {
    Eoe,
    NewItow,
    Timeout,
    /// End of input (offline decoding).
    Flush,
}

/// A finished epoch: the fix plus what a `GnssFix` does not carry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Epoch {
    pub fix: GnssFix,
    pub pvt: NavPvt,
    pub hppos: Option<NavHpPosLlh>,
    pub relpos: Option<NavRelPosNed>,
    pub closed_by: CloseReason,
    /// Host time of the epoch's first byte.
    pub t_first_byte_ns: u64,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EpochStats {
    pub epochs: u64,
    pub closed_by_eoe: u64,
    pub closed_by_new_itow: u64,
    pub closed_by_timeout: u64,
    /// Epochs that had no NAV-PVT (no fix emitted).
    pub without_pvt: u64,
    /// NAV-HPPOSLLH flagged invalidLlh (protocol ≥ 27): NAV-PVT's position used instead.
    pub hppos_invalid: u64,
    /// NAV-PVT or RELPOSNED with the reserved carrSoln value 3 (read as none).
    pub carr_soln_reserved: u64,
}

#[derive(Debug, Clone, Copy)]
struct Open {
    itow_ms: u32,
    t_first_byte_ns: u64,
    pvt: Option<NavPvt>,
    hppos: Option<NavHpPosLlh>,
    relpos: Option<NavRelPosNed>,
}

/// Groups NAV messages into epochs.
#[derive(Debug, Clone)]
pub struct EpochAssembler {
    config: EpochConfig,
    enu: EnuResolver,
    open: Option<Open>,
    stats: EpochStats,
}

impl EpochAssembler {
    pub fn new(config: EpochConfig, enu: EnuResolver) -> Self {
        Self {
            config,
            enu,
            open: None,
            stats: EpochStats::default(),
        }
    }

    pub fn stats(&self) -> &EpochStats {
        &self.stats
    }

    pub fn enu(&self) -> &EnuResolver {
        &self.enu
    }

    /// When the open epoch times out, if one is open.
    pub fn deadline_ns(&self) -> Option<u64> {
        self.open
            .map(|o| o.t_first_byte_ns.saturating_add(self.config.timeout_ns))
    }

    /// Takes one decoded message whose frame's first byte arrived at `t_ns`.
    pub fn push(&mut self, msg: &UbxMessage<'_>, t_ns: u64, emit: &mut dyn FnMut(&Epoch)) {
        let Some(itow) = msg.itow_ms() else { return };
        if let UbxMessage::NavEoe { .. } = msg {
            if self.open.is_some_and(|o| o.itow_ms == itow) {
                self.close(CloseReason::Eoe, emit);
            }
            // An EOE for an epoch we did not see open (e.g. only its EOE survived): nothing.
            return;
        }
        if self.open.is_some_and(|o| o.itow_ms != itow) {
            self.close(CloseReason::NewItow, emit);
        }
        let open = self.open.get_or_insert(Open {
            itow_ms: itow,
            t_first_byte_ns: t_ns,
            pvt: None,
            hppos: None,
            relpos: None,
        });
        match msg {
            UbxMessage::NavPvt(p) => open.pvt = Some(*p),
            UbxMessage::NavHpPosLlh(h) => open.hppos = Some(*h),
            UbxMessage::NavRelPosNed(r) => open.relpos = Some(*r),
            _ => {}
        }
    }

    /// Closes the open epoch if its timeout has passed at `now_ns`.
    pub fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(&Epoch)) {
        if self.deadline_ns().is_some_and(|d| now_ns >= d) {
            self.close(CloseReason::Timeout, emit);
        }
    }

    /// Closes the open epoch (end of input).
    pub fn flush(&mut self, emit: &mut dyn FnMut(&Epoch)) {
        if self.open.is_some() {
            self.close(CloseReason::Flush, emit);
        }
    }

    /// Drops the open epoch without emitting it (after a device reopen).
    pub fn discard(&mut self) {
        self.open = None;
    }

    fn close(&mut self, why: CloseReason, emit: &mut dyn FnMut(&Epoch)) {
        let Some(open) = self.open.take() else { return };
        match why {
            CloseReason::Eoe => self.stats.closed_by_eoe += 1,
            CloseReason::NewItow => self.stats.closed_by_new_itow += 1,
            CloseReason::Timeout | CloseReason::Flush => self.stats.closed_by_timeout += 1,
        }
        let Some(pvt) = open.pvt else {
            self.stats.without_pvt += 1;
            return;
        };
        self.stats.epochs += 1;
        let epoch = self.build(&open, pvt, why);
        emit(&epoch);
    }

    fn build(&mut self, open: &Open, pvt: NavPvt, why: CloseReason) -> Epoch {
        let mut f = GnssFix::zeroed();
        f.header.t_meas_ns = open
            .t_first_byte_ns
            .saturating_sub(self.config.receiver_latency_ns);
        f.itow_ms = pvt.itow_ms;
        f.fix_type = pvt.fix_type;
        f.carr_soln = match pvt.carr_soln_raw() {
            c @ 0..=2 => c,
            _ => {
                self.stats.carr_soln_reserved += 1;
                GnssFix::CARR_NONE
            }
        };
        f.num_sv = pvt.num_sv;
        if pvt.gnss_fix_ok() {
            f.flags |= GnssFix::FLAG_GNSS_FIX_OK;
        }
        if pvt.diff_soln() {
            f.flags |= GnssFix::FLAG_DIFF_SOLN;
        }
        f.lat_deg = pvt.lat_deg();
        f.lon_deg = pvt.lon_deg();
        f.height_m = pvt.height_mm as f64 * 1e-3;
        f.hmsl_m = pvt.hmsl_mm as f64 * 1e-3;
        f.h_acc_m = pvt.h_acc_mm as f64 * 1e-3;
        f.v_acc_m = pvt.v_acc_mm as f64 * 1e-3;
        let hppos = open.hppos.filter(|h| h.itow_ms == pvt.itow_ms);
        if let Some(h) = hppos {
            if h.invalid_llh() {
                self.stats.hppos_invalid += 1;
            } else {
                f.lat_deg = h.lat_deg();
                f.lon_deg = h.lon_deg();
                f.height_m = h.height_m();
                f.hmsl_m = h.hmsl_m();
                f.h_acc_m = h.h_acc_m();
                f.v_acc_m = h.v_acc_m();
                f.flags |= GnssFix::FLAG_HIGH_PRECISION;
            }
        }
        // A position and velocity are only meaningful with a 2-D/3-D (or GNSS+DR) fix.
        let fix_valid = pvt.gnss_fix_ok() && matches!(pvt.fix_type, 2..=4);
        f.vel_ned_mps = [pvt.vel_n_mmps, pvt.vel_e_mmps, pvt.vel_d_mmps].map(|v| v as f64 * 1e-3);
        f.s_acc_mps = pvt.s_acc_mmps as f64 * 1e-3;
        if fix_valid {
            f.flags |= GnssFix::FLAG_HAS_VELOCITY;
        }
        f.p_dop = pvt.p_dop_e2 as f64 * 0.01;

        let relpos = open.relpos.filter(|r| r.itow_ms == pvt.itow_ms);
        let mut relpos_for_enu = None;
        if let Some(r) = relpos {
            f.flags |= GnssFix::FLAG_HAS_RELPOS;
            f.relpos_ned_m = r.rel_pos_ned_m();
            f.relpos_acc_ned_m = r.acc_ned_m();
            f.relpos_carr_soln = match r.carr_soln_raw() {
                c @ 0..=2 => c,
                _ => {
                    self.stats.carr_soln_reserved += 1;
                    GnssFix::CARR_NONE
                }
            };
            if r.rel_pos_valid() {
                f.flags |= GnssFix::FLAG_RELPOS_VALID;
                relpos_for_enu = Some((f.relpos_ned_m, f.relpos_carr_soln));
            }
        }
        let abs = fix_valid.then(|| Geodetic::new(f.lat_deg, f.lon_deg, f.height_m));
        if let Some((enu, origin)) = self.enu.resolve(abs, relpos_for_enu) {
            f.enu_m = enu;
            f.enu_origin = origin;
            f.flags |= GnssFix::FLAG_ENU_VALID;
        }
        if why == CloseReason::Eoe {
            f.flags |= GnssFix::FLAG_CLOSED_BY_EOE;
        }
        Epoch {
            fix: f,
            pvt,
            hppos,
            relpos,
            closed_by: why,
            t_first_byte_ns: open.t_first_byte_ns,
        }
    }
}
