//! Samples in, poses out: the fusion core behind the types that cross shared memory.
//!
//! Pure (no clock, no I/O): the live process, the accuracy benchmark and log replay all drive
//! the core through this one type, so a replayed log gives the poses the live run published,
//! bit for bit.

use agriloc_fusion::{Fusion, FusionConfig, Output};
use shm_types::{
    FlowSample, FusedPose, FusionStatus, GnssFix, MagSample, Message, Source, WheelOdom,
};

use crate::convert::{self, GenerationTracker};

/// What caused a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Trigger {
    /// A flow sample (the 250 Hz heartbeat): the pose is computed at its measurement time.
    Flow { t_meas_ns: u64, t_recv_ns: u64 },
    /// The 4 ms fallback timer, while no flow arrives.
    Timer,
}

/// The core with per-stream publisher generations.
pub struct FusionRunner {
    core: Fusion,
    gens: [GenerationTracker; 4],
    /// Inputs the core refused (invalid or late), per sensor (gnss, flow, mag, odom).
    pub refused: [u64; 4],
    /// GNSS fixes without a local position (not measurements).
    pub gnss_without_position: u64,
    /// Input watermark: newest measurement time received per sensor (gnss, flow, mag, odom),
    /// whether the core accepted the sample or not (published on every pose).
    received_ns: [u64; 4],
    /// Samples taken per sensor, refused ones included, from `first_input_ns` on: published on
    /// every pose, they say exactly which inputs the step had (by count, so a sample stamped
    /// out of order cannot blur it), and a replay reproduces the step bit for bit.
    received: [u32; 4],
    /// Measurement time of the first sample received per sensor (0 until one arrived): where
    /// this process's input streams start (published in its state, for replay).
    first_input_ns: [u64; 4],
    /// After a warm start: inputs measured at or before this time were consumed by the
    /// predecessor (the streams' history delivers them again); they are dropped unseen.
    consumed_before_ns: u64,
    /// Inputs dropped so (the history overlap of a warm start).
    pub already_consumed: u64,
}

impl FusionRunner {
    /// Fails with a one-line reason on an invalid configuration.
    pub fn new(config: FusionConfig) -> Result<Self, String> {
        let core = Fusion::new(config).map_err(|e| format!("invalid fusion configuration: {e}"))?;
        Ok(Self::with_core(core))
    }

    /// Resumes from a predecessor's published state (a warm start; see
    /// [`agriloc_fusion::warm`]).
    pub fn warm_start(
        config: FusionConfig,
        state: &agriloc_fusion::WarmState,
    ) -> Result<Self, agriloc_fusion::WarmStartRefused> {
        let mut r = Self::with_core(Fusion::warm_start(config, state)?);
        r.consumed_before_ns = u64::try_from(state.t_consumed_ns).unwrap_or(0);
        Ok(r)
    }

    fn with_core(core: Fusion) -> Self {
        Self {
            core,
            gens: [GenerationTracker::default(); 4],
            refused: [0; 4],
            gnss_without_position: 0,
            received_ns: [0; 4],
            received: [0; 4],
            first_input_ns: [0; 4],
            consumed_before_ns: 0,
            already_consumed: 0,
        }
    }

    /// After a warm start, the time up to which the predecessor consumed inputs (0 otherwise).
    pub fn consumed_before_ns(&self) -> u64 {
        self.consumed_before_ns
    }

    /// A sample the predecessor of a warm start already consumed (dropped, counted).
    fn consumed_already(&mut self, h: &shm_types::SampleHeader) -> bool {
        let old = h.t_meas_ns <= self.consumed_before_ns;
        self.already_consumed += u64::from(old);
        old
    }

    /// The delayed-horizon state to publish (`None` before initialisation).
    pub fn warm_state(&self) -> Option<agriloc_fusion::WarmState> {
        self.core.warm_state()
    }

    /// Per sensor (gnss, flow, mag, odom): the publisher generation of the newest sample — how
    /// many times this process saw the producer change (a restart, a swap).
    pub fn generations(&self) -> [u32; 4] {
        self.gens.map(|g| g.current())
    }

    /// Per sensor: measurement time of the first sample received (0 for none yet).
    pub fn first_input_ns(&self) -> [u64; 4] {
        self.first_input_ns
    }

    /// Per sensor: samples taken so far (what the next pose's `inputs_received` says).
    pub fn inputs_received(&self) -> [u32; 4] {
        self.received
    }

    fn generation(&mut self, s: Source, h: &shm_types::SampleHeader) -> u32 {
        let i = s.sensor_index().unwrap_or(0);
        self.received_ns[i] = self.received_ns[i].max(h.t_meas_ns);
        self.received[i] = self.received[i].wrapping_add(1);
        if self.first_input_ns[i] == 0 {
            self.first_input_ns[i] = h.t_meas_ns.max(1);
        }
        self.gens[i].generation_of(h)
    }

    fn push(&mut self, i: usize, m: &agriloc_fusion::Measurement) -> bool {
        let ok = self.core.push(m).is_ok();
        if !ok {
            self.refused[i] += 1;
        }
        ok
    }

    /// Queues a GNSS fix; false if it was refused (or carried no position).
    pub fn push_gnss(&mut self, s: &GnssFix) -> bool {
        if self.consumed_already(&s.header) {
            return false;
        }
        let g = self.generation(Source::Gnss, &s.header);
        match convert::gnss(s, g) {
            Some(m) => self.push(0, &m),
            None => {
                self.gnss_without_position += 1;
                false
            }
        }
    }

    pub fn push_flow(&mut self, s: &FlowSample) -> bool {
        if self.consumed_already(&s.header) {
            return false;
        }
        let g = self.generation(Source::Flow, &s.header);
        self.push(1, &convert::flow(s, g))
    }

    pub fn push_mag(&mut self, s: &MagSample) -> bool {
        if self.consumed_already(&s.header) {
            return false;
        }
        let g = self.generation(Source::Mag, &s.header);
        self.push(2, &convert::mag(s, g))
    }

    pub fn push_odom(&mut self, s: &WheelOdom) -> bool {
        if self.consumed_already(&s.header) {
            return false;
        }
        let g = self.generation(Source::Odom, &s.header);
        self.push(3, &convert::wheel(s, g))
    }

    /// The per-source fusion records (innovations, test ratios, counts), for health.
    pub fn aid_records(&self) -> agriloc_fusion::AidRecords {
        self.core.aid_records()
    }

    /// Cross-source consistency and adaptive noise, for health.
    pub fn consistency(&self) -> agriloc_fusion::ConsistencyReport {
        self.core.consistency()
    }

    /// Late inputs of one sensor (how many, by how much), for health.
    pub fn lateness(&self, sensor: agriloc_fusion::Sensor) -> Option<agriloc_fusion::Lateness> {
        self.core.lateness(sensor)
    }

    /// Filter restarts (re-initialisations) and inputs waiting on the horizon, for health.
    pub fn restarts_and_buffered(&self) -> (u32, usize) {
        (self.core.restarts(), self.core.buffered())
    }

    /// Steps the core to `t_k_ns` and returns the pose (header seq/t_pub are the publisher's).
    pub fn step(&mut self, t_k_ns: u64, trigger: Trigger) -> FusedPose {
        let cause = match trigger {
            Trigger::Flow { .. } => agriloc_fusion::Trigger::Flow,
            Trigger::Timer => agriloc_fusion::Trigger::Timer,
        };
        let out = self
            .core
            .step(i64::try_from(t_k_ns).unwrap_or(i64::MAX), cause);
        let mut pose = pose_from(&out, trigger);
        pose.watermark_ns = self.received_ns;
        pose.inputs_received = self.received;
        pose
    }
}

fn ns_u64(t: i64) -> u64 {
    u64::try_from(t).unwrap_or(0)
}

/// The core's output as the shared-memory pose.
pub fn pose_from(out: &Output, trigger: Trigger) -> FusedPose {
    let mut p = FusedPose::zeroed();
    p.header.t_meas_ns = ns_u64(out.t_ns);
    p.x_m = out.x_m;
    p.y_m = out.y_m;
    p.heading_rad = out.heading_rad;
    p.speed_mps = out.speed_mps;
    p.yaw_rate_rps = out.yaw_rate_rps;
    p.cov = out.cov;
    p.t_horizon_ns = ns_u64(out.t_horizon_ns);
    if let Trigger::Flow {
        t_meas_ns,
        t_recv_ns,
    } = trigger
    {
        p.t_trigger_meas_ns = t_meas_ns;
        p.t_trigger_recv_ns = t_recv_ns;
    }
    let st = &out.status;
    p.t_last_abs_fix_ns = ns_u64(st.t_last_abs_fix_ns);
    p.hpl_m = out.hpl_m;
    p.integrity_risk = out.integrity_risk;
    p.status = FusionStatus {
        flags: st.flags,
        cov_resets: st.cov_resets,
        source_state: st.source_state,
        rtk_state: st.rtk_state,
        _reserved: [0; 3],
        pos_resets: st.pos_resets,
        steps_clamped: st.steps_clamped,
        rejected: st.rejected,
        invalid: st.invalid,
        late: st.late,
        fused: st.fused,
        last_reset_delta: st.last_reset_delta,
    };
    p
}
