//! The production bus: linux-embedded-hal 0.5 `I2cdev` on `/dev/i2c-N` (shared with the
//! PX4Flow through the producer runtime).

pub(crate) use agriloc_producer_runtime::i2c::{bus_path, open_bus};
