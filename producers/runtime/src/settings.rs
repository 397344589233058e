//! Producer settings as `key=value` pairs: the parser lives in `agriloc_scenario::config`
//! (fusion and the consumers use it too) and is re-exported here.

pub use agriloc_scenario::config::{
    COMMAND_LINE, from_pairs, from_table, parse_pairs, parse_value, table_to_pairs,
};
