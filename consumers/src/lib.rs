//! # agriloc-consumers — the reading side of the pipeline
