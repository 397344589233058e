//! A synthetic measurement generator from scenario ground truth, for the core's own tests.
//!
//! It produces decoded measurements directly (no bytes): the accuracy benchmark uses the
//! sensor crates' real sim sources and decoders; this generator exists so the core can be
//! tested on its own, with the scenario's sensor-model parameters (noise, biases, windows).
#![allow(dead_code)]

use agriloc_fusion::{
    FlowMeas, Fusion, GnssMeas, MagMeas, Measurement, MeasurementKind, Output, Trigger, WheelMeas,
};
use agriloc_scenario::{
    FlowWindowKind, GaussMarkov, Rng, RtkState, Scenario, Trajectory, TruthState, rng::streams,
};

/// One measurement with the time it reaches the fusion process.
#[derive(Debug, Clone, Copy)]
pub struct Timed {
    pub t_arrival_ns: i64,
    pub m: Measurement,
}

pub const T0_NS: i64 = 1_000_000_000_000;

pub fn ns(t_s: f64) -> i64 {
    T0_NS + (t_s * 1e9).round() as i64
}

pub fn secs(t_ns: i64) -> f64 {
    (t_ns - T0_NS) as f64 * 1e-9
}

/// All measurements of `scn` for `duration_s` (default: the scenario's), in arrival order.
pub fn generate(scn: &Scenario, duration_s: Option<f64>) -> Vec<Timed> {
    let tr = scn.trajectory();
    let dur = duration_s.unwrap_or_else(|| scn.duration_s());
    let mut out = Vec::new();
    gnss(scn, &tr, dur, &mut out);
    flow(scn, &tr, dur, &mut out);
    mag(scn, &tr, dur, &mut out);
    wheel(scn, &tr, dur, &mut out);
    // Arrival order; ties by sensor so the order is total.
    out.sort_by_key(|x| (x.t_arrival_ns, x.m.sensor(), x.m.seq));
    out
}

fn gnss(scn: &Scenario, tr: &Trajectory, dur: f64, out: &mut Vec<Timed>) {
    let g = &scn.gnss;
    if !g.enabled {
        return;
    }
    let mut rng = Rng::stream(scn.seed, streams::GNSS);
    let mut fixed = [
        GaussMarkov::new(g.fixed_tau_s, g.fixed_sigma_m, &mut rng),
        GaussMarkov::new(g.fixed_tau_s, g.fixed_sigma_m, &mut rng),
    ];
    let mut float = [
        GaussMarkov::new(g.float_tau_s, g.float_sigma_m, &mut rng),
        GaussMarkov::new(g.float_tau_s, g.float_sigma_m, &mut rng),
    ];
    let mut g3 = [
        GaussMarkov::new(g.gnss3d_tau_s, g.gnss3d_sigma_m, &mut rng),
        GaussMarkov::new(g.gnss3d_tau_s, g.gnss3d_sigma_m, &mut rng),
    ];
    let dt = 1.0 / g.rate_hz;
    let n = (dur / dt) as u64;
    for k in 0..n {
        let t = k as f64 * dt;
        let s = tr.state_at(t);
        let e = [
            [fixed[0].step(dt, &mut rng), fixed[1].step(dt, &mut rng)],
            [float[0].step(dt, &mut rng), float[1].step(dt, &mut rng)],
            [g3[0].step(dt, &mut rng), g3[1].step(dt, &mut rng)],
        ];
        let state = g.state_at(t);
        let (fix_type, carr, err, h_acc) = match state {
            RtkState::Fixed => (3, 2, e[0], g.fixed_h_acc_m),
            RtkState::Float => (3, 1, e[1], g.float_h_acc_m),
            RtkState::Gnss3d => (3, 0, e[2], g.gnss3d_h_acc_m),
            RtkState::NoFix => (0, 0, [0.0; 2], 50.0),
        };
        let p = s.point_enu(g.lever_arm_m);
        let v = s.point_velocity_enu(g.lever_arm_m);
        let vel = (fix_type == 3).then(|| {
            [
                v[0] + rng.normal(g.vel_sigma_mps),
                v[1] + rng.normal(g.vel_sigma_mps),
            ]
        });
        let t_meas = ns(t);
        out.push(Timed {
            t_arrival_ns: t_meas + (g.latency_ms * 1e6) as i64 + 8_000_000,
            m: Measurement {
                t_meas_ns: t_meas,
                generation: 0,
                seq: k,
                kind: MeasurementKind::Gnss(GnssMeas {
                    enu_m: [p[0] + err[0], p[1] + err[1], 1.0],
                    h_acc_m: h_acc,
                    v_acc_m: 2.0 * h_acc,
                    fix_type,
                    carr_soln: carr,
                    gnss_fix_ok: fix_type == 3,
                    num_sv: g.num_sv,
                    p_dop: 1.4,
                    vel_en_mps: vel,
                    s_acc_mps: g.s_acc_mps,
                }),
            },
        });
    }
}

fn flow(scn: &Scenario, tr: &Trajectory, dur: f64, out: &mut Vec<Timed>) {
    let f = &scn.flow;
    if !f.enabled {
        return;
    }
    let mut rng = Rng::stream(scn.seed, streams::FLOW);
    let period = 1.0 / f.read_rate_hz;
    let frames = f.frame_rate_hz * period;
    let n = (dur / period) as u64;
    for k in 0..n {
        let t_read = (k + 1) as f64 * period;
        let t_mid = t_read - 0.5 * period;
        let s = tr.state_at(t_mid);
        let window = f.window_at(t_mid);
        let h = f.height_m + rng.normal(f.sonar_noise_m);
        let los_noise = f.flow_noise_px / f.focal_length_px * libm::sqrt(frames) / period;
        let (quality, noise_mult, stale) = match window {
            Some(FlowWindowKind::Dropout) => (0u8, 1.0, true),
            Some(FlowWindowKind::BadLight) => {
                let q = f64::from(f.bad_light_quality) + rng.normal(f.quality_jitter);
                (q.clamp(1.0, 255.0) as u8, f.bad_light_noise_factor, false)
            }
            Some(FlowWindowKind::Shade) => {
                let q = f64::from(f.shade_quality) + rng.normal(f.quality_jitter);
                (q.clamp(1.0, 255.0) as u8, f.shade_noise_factor, false)
            }
            Some(FlowWindowKind::Frozen) | None => {
                let q =
                    f64::from(f.quality_nominal) - f.quality_loss_per_rps * s.yaw_rate_rps.abs();
                (q.clamp(1.0, 255.0) as u8, 1.0, false)
            }
        };
        let vb = s.point_velocity_body(f.position_m);
        // A frozen image reads zero motion with good quality (gyro and sonar keep working).
        let vel = if stale || window == Some(FlowWindowKind::Frozen) {
            [0.0, 0.0]
        } else {
            [
                vb[0] * f.scale_true + rng.normal(los_noise * noise_mult) * h,
                vb[1] * f.scale_true + rng.normal(los_noise * noise_mult) * h,
            ]
        };
        // The integral frame carries rad × 1e4 as an integer truncated toward zero, like the
        // device (i2c.c, float → int16).
        let gyro_rate = s.yaw_rate_rps + f.gyro_bias_rps[2] + rng.normal(f.gyro_noise_rps);
        let gyro = libm::trunc(gyro_rate * period * 1e4) / 1e4 / period;
        out.push(Timed {
            t_arrival_ns: ns(t_read) + 300_000,
            m: Measurement {
                t_meas_ns: ns(t_mid),
                generation: 0,
                seq: k,
                kind: MeasurementKind::Flow(FlowMeas {
                    velocity_body_mps: vel,
                    yaw_rate_rps: gyro,
                    quality,
                    ground_distance_m: h,
                    integration_s: period,
                    stale,
                    sonar_invalid: false,
                    bad_interval: false,
                }),
            },
        });
    }
}

/// Calibrated body field (FRD, |w| ≈ 1) of a level robot at `s`, with a small residual
/// calibration error (1 % cross-axis coupling) and the scenario's disturbances.
pub fn mag_field(scn: &Scenario, s: &TruthState) -> [f64; 3] {
    let m = &scn.mag;
    let inc = m.inclination_deg.to_radians();
    let decl = m.declination_deg.to_radians();
    let mut earth = [
        libm::sin(decl) * libm::cos(inc),
        libm::cos(decl) * libm::cos(inc),
        -libm::sin(inc),
    ]; // E, N, U (unit)
    for d in &m.disturbances {
        let r = libm::hypot(s.x_m - d.center_m[0], s.y_m - d.center_m[1]);
        if r < d.radius_m {
            let k = (1.0 - r / d.radius_m) / m.field_gauss;
            for (e, f) in earth.iter_mut().zip(d.field_gauss) {
                *e += k * f;
            }
        }
    }
    let (sn, cs) = (libm::sin(s.heading_rad), libm::cos(s.heading_rad));
    let fwd = [cs, sn];
    let right = [sn, -cs];
    let w = [
        earth[0] * fwd[0] + earth[1] * fwd[1],
        earth[0] * right[0] + earth[1] * right[1],
        -earth[2],
    ];
    [w[0] + 0.01 * w[1], w[1] + 0.01 * w[0], w[2]]
}

fn mag(scn: &Scenario, tr: &Trajectory, dur: f64, out: &mut Vec<Timed>) {
    let m = &scn.mag;
    if !m.enabled {
        return;
    }
    let mut rng = Rng::stream(scn.seed, streams::MAG);
    let period = 1.0 / m.rate_hz;
    let n = (dur / period) as u64;
    let noise = m.noise_gauss / m.field_gauss;
    for k in 0..n {
        let t = k as f64 * period;
        let s = tr.state_at(t);
        let w = mag_field(scn, &s);
        out.push(Timed {
            t_arrival_ns: ns(t) + 500_000,
            m: Measurement {
                t_meas_ns: ns(t),
                generation: 0,
                seq: k,
                kind: MeasurementKind::Mag(MagMeas {
                    field_body: [
                        w[0] + rng.normal(noise),
                        w[1] + rng.normal(noise),
                        w[2] + rng.normal(noise),
                    ],
                    overflow: false,
                    calibrated: true,
                }),
            },
        });
    }
}

fn wheel(scn: &Scenario, tr: &Trajectory, dur: f64, out: &mut Vec<Timed>) {
    let o = &scn.odom;
    if !o.enabled {
        return;
    }
    let mut rng = Rng::stream(scn.seed, streams::ODOM);
    let edges_per_turn = 2.0 * f64::from(o.magnets_per_turn);
    let true_per_edge = o.true_circumference_m / edges_per_turn;
    let nominal_per_edge = o.wheel_circumference_m / edges_per_turn;
    let dt = 0.0005;
    let (mut dist, mut next_edge) = (0.0, true_per_edge);
    let mut t_last_edge: Option<f64> = None;
    let mut t_last_hb = 0.0;
    let mut seq = 0u64;
    let n = (dur / dt) as u64;
    for k in 0..n {
        let t = k as f64 * dt;
        let s = tr.state_at(t + 0.5 * dt);
        let v_wheel = (s.speed_mps - s.yaw_rate_rps * o.wheel_lateral_m).abs();
        dist += v_wheel * (1.0 + o.slip_at(t)) * dt;
        let mut push = |t_e: f64, speed: f64, interval: f64, ub: bool, seq: &mut u64| {
            out.push(Timed {
                t_arrival_ns: ns(t_e) + 200_000,
                m: Measurement {
                    t_meas_ns: ns(t_e),
                    generation: 0,
                    seq: *seq,
                    kind: MeasurementKind::Wheel(WheelMeas {
                        speed_mps: speed,
                        interval_s: interval,
                        upper_bound: ub,
                        metres_per_edge: nominal_per_edge,
                    }),
                },
            });
            *seq += 1;
        };
        if dist >= next_edge {
            let t_e = t + dt + rng.normal(o.edge_jitter_us * 1e-6);
            let interval = t_last_edge.map_or(0.0, |t0| t_e - t0);
            let speed = if interval > 0.0 {
                nominal_per_edge / interval
            } else {
                0.0
            };
            push(t_e, speed, interval, false, &mut seq);
            t_last_edge = Some(t_e);
            next_edge += true_per_edge;
            t_last_hb = t_e;
        } else if t - t_last_hb >= 0.25 {
            let since = t - t_last_edge.unwrap_or(0.0);
            if since > 0.0 {
                push(t, nominal_per_edge / since, 0.0, true, &mut seq);
            }
            t_last_hb = t;
        }
    }
}

/// Pushes every input in arrival order and steps at every flow arrival with `t_now` = the
/// flow sample's measurement time, as the fusion process does.
pub fn run(fusion: &mut Fusion, inputs: &[Timed]) -> Vec<Output> {
    let mut outs = Vec::new();
    run_each(fusion, inputs.iter().map(|x| x.m), |_, o| outs.push(o));
    outs
}

/// [`run`] over the measurements a test picks or alters, handing every step's output (and
/// the filter after it) to `each`.
pub fn run_each(
    fusion: &mut Fusion,
    inputs: impl IntoIterator<Item = Measurement>,
    mut each: impl FnMut(&Fusion, Output),
) {
    for m in inputs {
        let _ = fusion.push(&m);
        if matches!(m.kind, MeasurementKind::Flow(_)) {
            let o = fusion.step(m.t_meas_ns, Trigger::Flow);
            each(fusion, o);
        }
    }
}

/// FNV-1a over the bits of every output field.
pub fn hash_outputs(outs: &[Output]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut eat = |v: u64| {
        for b in v.to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for o in outs {
        eat(o.t_ns as u64);
        eat(o.t_horizon_ns as u64);
        for v in [o.x_m, o.y_m, o.heading_rad, o.speed_mps, o.yaw_rate_rps] {
            eat(v.to_bits());
        }
        for v in o.cov {
            eat(v.to_bits());
        }
        eat(u64::from(o.status.flags));
        for i in 0..4 {
            eat(u64::from(o.status.fused[i]));
            eat(u64::from(o.status.rejected[i]));
        }
    }
    h
}

/// Position error, heading error of an output against the truth at its time.
pub fn errors(tr: &Trajectory, o: &Output) -> (f64, f64) {
    let s = tr.state_at(secs(o.t_ns));
    (
        libm::hypot(o.x_m - s.x_m, o.y_m - s.y_m),
        agriloc_scenario::wrap_pi(o.heading_rad - s.heading_rad),
    )
}
