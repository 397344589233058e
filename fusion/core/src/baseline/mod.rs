//! The source study's own linear Kalman filters, as baselines on the same data.
//!
//! The study fused GNSS RTK and optical flow with a linear filter on a straight line only:
//! state `[position, velocity]` along the line, GNSS position and flow velocity as
//! measurements. [`thesis`] reproduces its three published noise settings so the benchmark can
//! show agriloc's EKF beside them.

pub mod thesis;

pub use thesis::{LineKf, ThesisFilter};
