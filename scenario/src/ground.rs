//! The bump profile of uneven ground: roll and pitch as smooth functions of the distance
//! driven, drawn once per seed (stream `GROUND`).
//!
//! Each angle is a sum of sinusoids with wavelengths log-uniform in the model's range and
//! uniform phases, scaled to the RMS tilt: deterministic, and the same for every sensor
//! process of a run whichever order they ask in (a sequential noise stream would not be).

use crate::model::GroundModel;
use crate::rng::{Rng, streams};

/// Sinusoids per angle: enough for an irregular profile, cheap per query.
const COMPONENTS: usize = 8;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Wave {
    amplitude_rad: f64,
    /// rad per metre of travel.
    wavenumber: f64,
    phase_rad: f64,
}

/// Roll and pitch of the body (rad; FRD: roll right side down positive, pitch nose up
/// positive) over the distance driven.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTilt {
    waves: [[Wave; COMPONENTS]; 2],
}

impl GroundTilt {
    pub fn new(model: &GroundModel, seed: u64) -> Self {
        let mut rng = Rng::stream(seed, streams::GROUND);
        let sigma = model.tilt_sigma_deg.to_radians();
        // Σ a·sin has variance N·a²/2.
        let a = sigma * libm::sqrt(2.0 / COMPONENTS as f64);
        let [lo, hi] = model.bump_wavelength_m;
        let (llo, lhi) = (libm::log(lo.max(1e-3)), libm::log(hi.max(lo).max(1e-3)));
        let wave = |rng: &mut Rng| {
            let lambda = libm::exp(rng.range(llo, lhi));
            Wave {
                amplitude_rad: a,
                wavenumber: 2.0 * core::f64::consts::PI / lambda,
                phase_rad: rng.range(0.0, 2.0 * core::f64::consts::PI),
            }
        };
        let mut waves = [[Wave {
            amplitude_rad: 0.0,
            wavenumber: 0.0,
            phase_rad: 0.0,
        }; COMPONENTS]; 2];
        for axis in &mut waves {
            for w in axis.iter_mut() {
                *w = wave(&mut rng);
            }
        }
        Self { waves }
    }

    /// Level ground.
    pub fn level() -> Self {
        Self::new(&GroundModel::default(), 0)
    }

    /// [roll, pitch] (rad) after `distance_m` of travel.
    pub fn tilt_rad(&self, distance_m: f64) -> [f64; 2] {
        self.waves.map(|axis| {
            axis.iter()
                .map(|w| w.amplitude_rad * libm::sin(w.wavenumber * distance_m + w.phase_rad))
                .sum()
        })
    }

    /// [roll rate, pitch rate] (rad/s) at `distance_m` while moving at `speed_mps`.
    pub fn tilt_rate_rps(&self, distance_m: f64, speed_mps: f64) -> [f64; 2] {
        self.waves.map(|axis| {
            axis.iter()
                .map(|w| {
                    w.amplitude_rad
                        * w.wavenumber
                        * libm::cos(w.wavenumber * distance_m + w.phase_rad)
                        * speed_mps
                })
                .sum()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rms_tilt_matches_the_model_and_level_ground_is_level() {
        let m = GroundModel {
            tilt_sigma_deg: 1.5,
            ..Default::default()
        };
        for seed in 1..=5 {
            let g = GroundTilt::new(&m, seed);
            let n = 20_000;
            let mut s2 = [0.0; 2];
            let mut peak: f64 = 0.0;
            for k in 0..n {
                let t = g.tilt_rad(k as f64 * 0.05);
                for i in 0..2 {
                    s2[i] += t[i] * t[i];
                    peak = peak.max(t[i].abs());
                }
            }
            for v in s2 {
                let rms = (v / n as f64).sqrt().to_degrees();
                // 8 sinusoids over 1 km: the sample RMS is within ~10 % of the model's.
                assert!((rms - 1.5).abs() < 0.2, "seed {seed}: {rms}");
            }
            assert!(peak.to_degrees() > 2.5 && peak.to_degrees() < 6.0, "{peak}");
        }
        assert_eq!(GroundTilt::level().tilt_rad(12.3), [0.0, 0.0]);
    }

    #[test]
    fn the_rate_is_the_derivative_of_the_tilt() {
        let g = GroundTilt::new(
            &GroundModel {
                tilt_sigma_deg: 2.0,
                ..Default::default()
            },
            9,
        );
        let (d, v, h) = (17.0, 0.8, 1e-5);
        let r = g.tilt_rate_rps(d, v);
        for (i, r_i) in r.iter().enumerate() {
            let num = (g.tilt_rad(d + h)[i] - g.tilt_rad(d - h)[i]) / (2.0 * h) * v;
            assert!((num - r_i).abs() < 1e-6, "{num} {r_i}");
        }
    }
}
