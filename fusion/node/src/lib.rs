//! # agriloc-fusion-node — the fusion process
