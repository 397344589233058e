//! # agriloc-producer-runtime — what every sensor producer shares
//!
//! A producer process is: a [`SensorSource`] (driver + decoder over one backend: `hw` bus,
//! `sim` device model, or `replay` capture file) driven by [`run_producer`], which paces it,
//! publishes each sample through the one service helper, records measurement → publish latency
//! and reports health. Backends differ only in where the bytes come from.
//!
//! * [`settings`]: `key=value` settings (and pipeline-file sections) into a typed struct, with
//!   errors that name the key;
//! * [`capture`]: the `agriloc-capture v1` text format shared by the I2C and GPIO sensors;
//! * [`replay_clock`]: the one mapping of recorded times onto the live clock (through the
//!   pipeline's shared t0) that every replay backend uses;
//! * [`i2c`]: the production I2C bus (`/dev/i2c-N`) of the PX4Flow and the HMC5883L;
//! * [`sim`]: the shared simulation context (scenario, seed, start time `t0`) and a virtual
//!   clock for offline runs;
//! * [`truth`]: the ground-truth publisher of simulated runs.

pub mod capture;
pub mod i2c;
pub mod producer;
pub mod replay_clock;
pub mod settings;
pub mod sim;
pub mod source;
pub mod truth;

pub use producer::{ProducerArgs, RunSummary, run_producer};
pub use replay_clock::{Due, ReplayClock, ReplayRecords};
pub use sim::{SimContext, VirtualClock};
pub use source::{SensorSource, SourceError};
