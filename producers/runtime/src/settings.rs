//! Producer settings as `key=value` pairs.
//!
//! A producer is configured by its sensor's settings struct (serde, `deny_unknown_fields`), for
//! example `backend=hw device="/dev/ttyACM0" baud=115200`. The same pairs come from the command
//! line (`agriloc producer gnss backend=replay file=run.ubx`), from `agriloc swap`, or from a
//! pipeline file's `[sensors.<name>]` section, which the launcher renders back into pairs with
//! [`table_to_pairs`]. Each value is a TOML value (`42`, `0x42`, `true`, `[1.0, 2.0]`, `"x"`);
//! anything that is not valid TOML is taken as a bare string (`device=/dev/ttyACM0`).

use serde::de::DeserializeOwned;

use agriloc_scenario::ConfigError;

/// Where settings came from, for error messages.
pub const COMMAND_LINE: &str = "<command line>";

/// Parses `key=value` pairs into a TOML table. Later pairs override earlier ones.
pub fn parse_pairs(pairs: &[String]) -> Result<toml::Table, ConfigError> {
    let mut table = toml::Table::new();
    for (i, p) in pairs.iter().enumerate() {
        let Some((k, v)) = p.split_once('=') else {
            return Err(ConfigError {
                file: COMMAND_LINE.into(),
                line: None,
                column: Some(i + 1),
                field: None,
                message: format!("setting {p:?} is not of the form key=value"),
            });
        };
        let k = k.trim();
        if k.is_empty() || !k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return Err(ConfigError {
                file: COMMAND_LINE.into(),
                line: None,
                column: Some(i + 1),
                field: Some(k.to_owned()),
                message: "a key is letters, digits and '_'".into(),
            });
        }
        table.insert(k.to_owned(), parse_value(v.trim()));
    }
    Ok(table)
}

/// A TOML value, or the text as a string if it is not one.
pub fn parse_value(v: &str) -> toml::Value {
    let doc = format!("v = {v}");
    match doc.parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(v.to_owned())),
        Err(_) => toml::Value::String(v.to_owned()),
    }
}

/// Renders a table as `key=value` pairs that [`parse_pairs`] reads back identically.
pub fn table_to_pairs(table: &toml::Table) -> Vec<String> {
    table.iter().map(|(k, v)| format!("{k}={v}")).collect()
}

/// Deserializes settings; an error names the key (`origin` is the file or [`COMMAND_LINE`]).
pub fn from_table<T: DeserializeOwned>(table: toml::Table, origin: &str) -> Result<T, ConfigError> {
    // Render to text and parse it back so errors come with the offending key's line, which
    // identifies the key even when the table came from the command line.
    let text = toml::to_string(&table).unwrap_or_default();
    agriloc_scenario::parse_toml::<T>(origin, &text).map_err(|mut e| {
        if origin == COMMAND_LINE {
            e.line = None;
            e.column = None;
        }
        e
    })
}

/// `parse_pairs` followed by `from_table`.
pub fn from_pairs<T: DeserializeOwned>(pairs: &[String]) -> Result<T, ConfigError> {
    from_table(parse_pairs(pairs)?, COMMAND_LINE)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct S {
        backend: String,
        #[serde(default)]
        device: Option<String>,
        #[serde(default)]
        address: Option<u8>,
        #[serde(default)]
        lever_arm_m: Option<[f64; 2]>,
    }

    #[test]
    fn values_are_toml_or_bare_strings() {
        let s: S = from_pairs(&[
            "backend=hw".into(),
            "device=/dev/ttyACM0".into(),
            "address=0x42".into(),
            "lever_arm_m=[0.3, -0.1]".into(),
        ])
        .unwrap();
        assert_eq!(
            s,
            S {
                backend: "hw".into(),
                device: Some("/dev/ttyACM0".into()),
                address: Some(0x42),
                lever_arm_m: Some([0.3, -0.1])
            }
        );
    }

    #[test]
    fn pairs_round_trip_through_a_table() {
        let t = parse_pairs(&[
            "device=/dev/tty USB0".into(),
            "baud=115200".into(),
            "x=[1, 2]".into(),
        ])
        .unwrap();
        let back = parse_pairs(&table_to_pairs(&t)).unwrap();
        assert_eq!(t, back);
    }

    #[test]
    fn errors_name_the_key() {
        let e = from_pairs::<S>(&["backend=hw".into(), "baudrate=9600".into()]).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("baudrate"), "{e}");
        assert!(e.message.contains("unknown field"), "{e}");
        let e = from_pairs::<S>(&["backend=hw".into(), "address=300".into()]).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("address"), "{e}");
        let e = parse_pairs(&["backend".into()]).unwrap_err();
        assert!(e.to_string().contains("not of the form key=value"), "{e}");
    }
}
