//! # agriloc-fusion — the fusion core
//!
//! A pure library: measurements in ([`input`]), poses out ([`output`]). It never reads a clock,
//! a file or shared memory, never iterates a `HashMap`, and uses fixed-size matrices and `libm`
//! transcendentals, so the same ordered inputs give bit-identical poses live, replayed or
//! shuffled within the delay window.

pub mod input;
pub mod output;

pub use input::{FlowMeas, GnssMeas, MagMeas, Measurement, MeasurementKind, Sensor, WheelMeas};
pub use output::{Output, Status};
