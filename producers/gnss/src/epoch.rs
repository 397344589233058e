//! Epoch assembly: the NAV messages of one navigation epoch (same iTOW) → one `GnssFix`.
//!
//! An epoch opens with its first NAV message and closes, in order of preference:
//! 1. on NAV-EOE of the same iTOW (when the receiver sends it; once it has, it is waited for);
//! 2. without EOE, as soon as every message of the receiver's *learned message set* has
//!    arrived (the NAV messages present in each of the last two epochs: a message sent at a
//!    lower rate, e.g. NAV-SAT every fifth epoch, drops out of it);
//! 3. without EOE, when the line goes idle after NAV-PVT: no byte for `idle_gap_ns` (a few
//!    dozen character times at the configured baud; an epoch is sent back to back);
//! 4. on the first NAV message of a new iTOW, else after a timeout (a receiver that stopped).
//!
//! A NAV message of an epoch already closed (a lower-rate message after a set close) is
//! counted and dropped — never reopens the epoch — and joins the learned set. An epoch
//! without NAV-PVT yields no fix (counted).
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
    /// Without EOE: an epoch with its NAV-PVT closes after the line was idle this long
    /// (0: never by idle).
    pub idle_gap_ns: u64,
    /// Without EOE: close once the learned message set is complete.
    pub learn_message_set: bool,
}

/// Default idle gap in character times (10 bits each: 8N1).
pub const IDLE_GAP_CHARS: u32 = 32;
/// The idle gap is never shorter than this: the host's own read scheduling (tty work queue,
/// a loaded CPU) must not split an epoch sent back to back.
pub const IDLE_GAP_MIN_NS: u64 = 2_000_000;

/// The idle gap for `chars` character times at `baud` (8N1), at least [`IDLE_GAP_MIN_NS`].
pub fn idle_gap_ns(baud: u32, chars: u32) -> u64 {
    (10_000_000_000 * u64::from(chars) / u64::from(baud.max(1))).max(IDLE_GAP_MIN_NS)
}

impl Default for EpochConfig {
    fn default() -> Self {
        Self {
            receiver_latency_ns: 100_000_000,
            timeout_ns: 500_000_000,
            idle_gap_ns: idle_gap_ns(115_200, IDLE_GAP_CHARS),
            learn_message_set: true,
        }
    }
}

impl EpochConfig {
    /// The old behaviour (EOE, next iTOW or timeout only), for before/after measurements.
    pub fn without_early_close(self) -> Self {
        Self {
            idle_gap_ns: 0,
            learn_message_set: false,
            ..self
        }
    }
}

/// How an epoch was closed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloseReason {
    Eoe,
    NewItow,
    /// The learned message set was complete.
    MessageSet,
    /// The line went idle after NAV-PVT.
    Idle,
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
    pub closed_by_message_set: u64,
    pub closed_by_idle: u64,
    /// NAV messages of an epoch already closed (dropped; they join the learned set).
    pub after_close: u64,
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
    /// NAV ids seen in this epoch (bit = id, ids < 128).
    seen: u128,
}

fn nav_bit(msg: &UbxMessage<'_>) -> u128 {
    let id = match msg {
        UbxMessage::NavPvt(_) => crate::nav::ID_NAV_PVT,
        UbxMessage::NavHpPosLlh(_) => crate::nav::ID_NAV_HPPOSLLH,
        UbxMessage::NavRelPosNed(_) => crate::nav::ID_NAV_RELPOSNED,
        UbxMessage::NavSat(_) => crate::nav::ID_NAV_SAT,
        UbxMessage::NavSvin(_) => crate::nav::ID_NAV_SVIN,
        UbxMessage::Other { id, .. } => *id,
        _ => return 0,
    };
    if id < 128 { 1u128 << id } else { 0 }
}

const PVT_BIT: u128 = 1u128 << crate::nav::ID_NAV_PVT;

/// Groups NAV messages into epochs.
#[derive(Debug, Clone)]
pub struct EpochAssembler {
    config: EpochConfig,
    enu: EnuResolver,
    open: Option<Open>,
    stats: EpochStats,
    /// Host time of the newest bytes on the line (any kind: RTCM3 keeps it busy too).
    t_last_bytes_ns: u64,
    /// Message sets of the last two closed epochs (late arrivals included), newest first.
    sets: [u128; 2],
    /// iTOW of the newest closed epoch.
    closed_itow_ms: Option<u32>,
    /// The receiver sends NAV-EOE (the newest epoch was closed by it): wait for it.
    eoe_mode: bool,
}

impl EpochAssembler {
    pub fn new(config: EpochConfig, enu: EnuResolver) -> Self {
        Self {
            config,
            enu,
            open: None,
            stats: EpochStats::default(),
            t_last_bytes_ns: 0,
            sets: [0; 2],
            closed_itow_ms: None,
            eoe_mode: false,
        }
    }

    /// The learned message set, once it is usable: the NAV messages present in each of the
    /// last two epochs, NAV-PVT among them; none while the receiver sends EOE.
    pub fn learned_set(&self) -> Option<u128> {
        let set = self.sets[0] & self.sets[1];
        (self.config.learn_message_set && !self.eoe_mode && set & PVT_BIT != 0).then_some(set)
    }

    fn idle_deadline_ns(&self) -> Option<u64> {
        let open = self.open.as_ref()?;
        (self.config.idle_gap_ns > 0 && !self.eoe_mode && open.pvt.is_some())
            .then(|| self.t_last_bytes_ns.saturating_add(self.config.idle_gap_ns))
    }

    /// Bytes arrived at `t_ns` (before they are framed): an idle gap that ended before them
    /// closes the open epoch first.
    pub fn bytes_arrived(&mut self, t_ns: u64, emit: &mut dyn FnMut(&Epoch)) {
        self.poll(t_ns, emit);
        self.t_last_bytes_ns = self.t_last_bytes_ns.max(t_ns);
    }

    pub fn stats(&self) -> &EpochStats {
        &self.stats
    }

    pub fn enu(&self) -> &EnuResolver {
        &self.enu
    }

    /// When the open epoch closes without more input (idle gap or timeout), if one is open.
    pub fn deadline_ns(&self) -> Option<u64> {
        let timeout = self
            .open
            .map(|o| o.t_first_byte_ns.saturating_add(self.config.timeout_ns))?;
        Some(self.idle_deadline_ns().map_or(timeout, |i| i.min(timeout)))
    }

    /// Takes one decoded message whose frame's first byte arrived at `t_ns`.
    pub fn push(&mut self, msg: &UbxMessage<'_>, t_ns: u64, emit: &mut dyn FnMut(&Epoch)) {
        let Some(itow) = msg.itow_ms() else { return };
        if let UbxMessage::NavEoe { .. } = msg {
            if self.open.is_some_and(|o| o.itow_ms == itow) {
                self.close(CloseReason::Eoe, emit);
            } else if self.closed_itow_ms == Some(itow) {
                // Its epoch closed just before (set, idle): this receiver sends EOE after all.
                self.eoe_mode = true;
            }
            // An EOE for an epoch we did not see open (e.g. only its EOE survived): nothing.
            return;
        }
        if self.open.is_none_or(|o| o.itow_ms != itow) && self.closed_itow_ms == Some(itow) {
            // Its epoch has been closed already (by the message set, idle or EOE).
            self.stats.after_close += 1;
            self.sets[0] |= nav_bit(msg);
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
            seen: 0,
        });
        open.seen |= nav_bit(msg);
        match msg {
            UbxMessage::NavPvt(p) => open.pvt = Some(*p),
            UbxMessage::NavHpPosLlh(h) => open.hppos = Some(*h),
            UbxMessage::NavRelPosNed(r) => open.relpos = Some(*r),
            _ => {}
        }
        let seen = open.seen;
        if self.learned_set().is_some_and(|set| seen & set == set) {
            self.close(CloseReason::MessageSet, emit);
        }
    }

    /// Closes the open epoch if its idle gap or timeout has passed at `now_ns`.
    pub fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(&Epoch)) {
        if self.idle_deadline_ns().is_some_and(|d| now_ns >= d) {
            self.close(CloseReason::Idle, emit);
        } else if self.deadline_ns().is_some_and(|d| now_ns >= d) {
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
            CloseReason::MessageSet => self.stats.closed_by_message_set += 1,
            CloseReason::Idle => self.stats.closed_by_idle += 1,
            CloseReason::Timeout | CloseReason::Flush => self.stats.closed_by_timeout += 1,
        }
        self.eoe_mode = why == CloseReason::Eoe;
        self.sets = [open.seen, self.sets[0]];
        self.closed_itow_ms = Some(open.itow_ms);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::framer::write_ubx;
    use crate::geodesy::OriginMode;
    use crate::nav::{self, CLASS_NAV, ID_NAV_PVT};

    const CHAR_NS: u64 = 86_806; // 10 bits at 115 200 Bd

    fn frame(id: u8, payload: &[u8]) -> Vec<u8> {
        let mut f = vec![0u8; payload.len() + 8];
        let n = write_ubx(&mut f, CLASS_NAV, id, payload).unwrap();
        f.truncate(n);
        f
    }

    /// One epoch as a receiver without EOE sends it: NAV-PVT, NAV-TIMEGPS, and NAV-SAT when
    /// `with_sat` (a lower-rate message).
    fn epoch_frames(itow: u32, with_sat: bool) -> Vec<Vec<u8>> {
        let pvt = nav::NavPvt {
            itow_ms: itow,
            fix_type: 3,
            flags: 0x01,
            lat_e7: 484_000_000,
            lon_e7: 117_000_000,
            h_acc_mm: 1000,
            ..Default::default()
        };
        let mut timegps = [0u8; 16];
        timegps[..4].copy_from_slice(&itow.to_le_bytes());
        let mut out = vec![frame(ID_NAV_PVT, &pvt.to_payload()), frame(0x20, &timegps)];
        if with_sat {
            let mut sat = [0u8; 8];
            sat[..4].copy_from_slice(&itow.to_le_bytes());
            out.push(frame(nav::ID_NAV_SAT, &sat));
        }
        out
    }

    /// Plays frames byte-serialised at 115 200 Bd from `t0`; returns (close time, reason) of
    /// every epoch and the time the last byte of each epoch arrived.
    fn play(
        config: EpochConfig,
        epochs: &[(u64, Vec<Vec<u8>>)],
    ) -> (Vec<(u32, u64, CloseReason)>, Vec<u64>, EpochStats) {
        let mut d =
            crate::decoder::GnssDecoder::new(config, EnuResolver::new(OriginMode::FirstFix));
        let mut closed = Vec::new();
        let mut last_bytes = Vec::new();
        for (t0, frames) in epochs {
            let mut t = *t0;
            for f in frames {
                // Whole frames per read, stamped when their last byte is in.
                t += f.len() as u64 * CHAR_NS;
                // Deadlines due before this read fire first (what the sources do).
                while let Some(dl) = d.deadline_ns().filter(|&dl| dl <= t) {
                    d.poll(dl, &mut |e| closed.push((e.fix.itow_ms, dl, e.closed_by)));
                }
                d.feed(
                    t,
                    f,
                    &mut |e| closed.push((e.fix.itow_ms, t, e.closed_by)),
                    &mut |_| {},
                );
            }
            last_bytes.push(t);
        }
        while let Some(dl) = d.deadline_ns() {
            d.poll(dl, &mut |e| closed.push((e.fix.itow_ms, dl, e.closed_by)));
        }
        (closed, last_bytes, *d.epoch_stats())
    }

    /// Without EOE: the first two epochs close when the line goes idle (the gap after their
    /// last byte), every later one at its last message (the learned set); a NAV-SAT sent
    /// every third epoch is not in the set, arrives after its epoch closed, is counted and
    /// dropped — and never opens an epoch of its own.
    #[test]
    fn without_eoe_epochs_close_at_the_idle_gap_then_at_the_learned_set() {
        let cfg = EpochConfig::default();
        let gap = cfg.idle_gap_ns;
        assert_eq!(gap, 2_777_777, "32 character times at 115 200 Bd");
        let epochs: Vec<(u64, Vec<Vec<u8>>)> = (0..9u32)
            .map(|k| {
                let t0 = 1_000_000_000 + u64::from(k) * 200_000_000;
                (t0, epoch_frames(1000 + 200 * k, k % 3 == 2))
            })
            .collect();
        let (closed, last, stats) = play(cfg, &epochs);
        assert_eq!(closed.len(), 9, "{closed:?}");
        for (k, (itow, t_close, why)) in closed.iter().enumerate() {
            assert_eq!(*itow, 1000 + 200 * k as u32);
            let after_last = t_close - last[k].min(*t_close);
            if k < 2 {
                assert_eq!(*why, CloseReason::Idle, "epoch {k}");
                assert_eq!(*t_close, last[k] + gap, "epoch {k}");
            } else if k % 3 == 2 {
                // The set {PVT, TIMEGPS} completes before NAV-SAT: closed 1 frame early.
                assert_eq!(*why, CloseReason::MessageSet, "epoch {k}");
            } else {
                assert_eq!(*why, CloseReason::MessageSet, "epoch {k}");
                assert_eq!(after_last, 0, "epoch {k}: closed by its last message");
            }
            assert!(
                after_last <= gap,
                "epoch {k}: {after_last} ns after its last byte"
            );
        }
        // NAV-SAT (epochs 2, 5, 8) is never in two epochs running: each came after the set
        // closed its epoch.
        assert_eq!(stats.after_close, 3, "{stats:?}");
        assert_eq!(stats.without_pvt, 0);
        assert_eq!(stats.closed_by_idle, 2);
        assert_eq!(stats.closed_by_message_set, 7);
    }

    /// With early closing off, the same stream closes each epoch only when the next one
    /// starts (the last on the timeout): a whole epoch period late.
    #[test]
    fn without_early_close_a_no_eoe_epoch_waits_for_the_next() {
        let cfg = EpochConfig::default().without_early_close();
        let epochs: Vec<(u64, Vec<Vec<u8>>)> = (0..4u32)
            .map(|k| {
                (
                    u64::from(k) * 200_000_000,
                    epoch_frames(1000 + 200 * k, false),
                )
            })
            .collect();
        let (closed, last, _) = play(cfg, &epochs);
        let why: Vec<CloseReason> = closed.iter().map(|c| c.2).collect();
        use CloseReason::*;
        assert_eq!(why, [NewItow, NewItow, NewItow, Timeout]);
        assert!(closed[0].1 - last[0] > 190_000_000);
    }

    /// A receiver that sends EOE is waited for: the learned set never closes its epochs.
    #[test]
    fn with_eoe_the_eoe_is_waited_for() {
        let cfg = EpochConfig::default();
        let epochs: Vec<(u64, Vec<Vec<u8>>)> = (0..5u32)
            .map(|k| {
                let itow = 1000 + 200 * k;
                let mut f = epoch_frames(itow, false);
                f.push(frame(nav::ID_NAV_EOE, &itow.to_le_bytes()));
                (u64::from(k) * 200_000_000, f)
            })
            .collect();
        let (closed, _, stats) = play(cfg, &epochs);
        let why: Vec<CloseReason> = closed.iter().map(|c| c.2).collect();
        assert!(why.iter().all(|w| *w == CloseReason::Eoe), "{why:?}");
        assert_eq!(stats.without_pvt, 0);
    }
}
