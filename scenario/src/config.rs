//! TOML parsing with errors that name the file, the line and the field.
//!
//! Used for scenario files and, by the launcher, for pipeline files: a bad file stops start-up
//! with `path:line:column: field: what is wrong`.

use core::fmt;

use serde::de::DeserializeOwned;

/// A configuration error located in its file.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// File name, or `<built-in>` / `<command line>`.
    pub file: String,
    /// 1-based line and column, when known.
    pub line: Option<usize>,
    pub column: Option<usize>,
    /// Dotted path of the field at fault (`gnss.window[1].to_s`), when known.
    pub field: Option<String>,
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file)?;
        if let Some(l) = self.line {
            write!(f, ":{l}")?;
            if let Some(c) = self.column {
                write!(f, ":{c}")?;
            }
        }
        write!(f, ": ")?;
        if let Some(k) = &self.field {
            write!(f, "{k}: ")?;
        }
        write!(f, "{}", self.message)
    }
}

impl std::error::Error for ConfigError {}

/// Reads a configuration file; the error names the file.
pub fn read_config_file(path: &std::path::Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|e| ConfigError {
        file: path.display().to_string(),
        line: None,
        column: None,
        field: None,
        message: format!("cannot read: {e}"),
    })
}

/// The table at a dotted `section` (`fusion`, `sensors.gnss`) of a document, if there is one.
pub fn section<'a>(doc: &'a toml::Table, section: &str) -> Option<&'a toml::Table> {
    section
        .split('.')
        .try_fold(doc, |t, k| t.get(k).and_then(|v| v.as_table()))
}

/// The error at `<section>.<key>` of a section read from `text` (named `origin`; `None`: no
/// file) with `overrides` (command-line `key=value`s) on top: on the command line when an
/// override set the key, else at the key's line in the text, or the section's own line. One
/// rule for every settings loader (fusion, each sensor).
pub fn locate_in_section(
    origin: &str,
    text: Option<&str>,
    section: &str,
    overrides: &toml::Table,
    key: &str,
    message: impl Into<String>,
) -> ConfigError {
    let path = if key.is_empty() {
        section.to_owned()
    } else {
        format!("{section}.{key}")
    };
    let top = key.split(['.', '[']).next().unwrap_or("");
    let from_command_line = text.is_none() || (!top.is_empty() && overrides.contains_key(top));
    ConfigError {
        file: if from_command_line {
            COMMAND_LINE.to_owned()
        } else {
            origin.to_owned()
        },
        line: if from_command_line {
            None
        } else {
            text.and_then(|t| find_key_line(t, &path).or_else(|| find_key_line(t, section)))
        },
        column: None,
        field: Some(path),
        message: message.into(),
    }
}

/// 1-based (line, column) of a byte offset.
pub fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let col = before.rfind('\n').map(|i| offset - i).unwrap_or(offset + 1);
    (line, col)
}

/// Parses `text` (from `file`) into `T`; syntax and type errors carry line, column and, where
/// the line shows it, the key.
pub fn parse_toml<T: DeserializeOwned>(file: &str, text: &str) -> Result<T, ConfigError> {
    // NaN and infinities are valid TOML but never a valid setting: refused for every key of
    // every file (scenario, pipeline, fusion, sensor settings) before anything reads them.
    if let Ok(table) = text.parse::<toml::Table>()
        && let Some(path) = first_non_finite(&table, "")
    {
        return Err(invalid(
            file,
            Some(text),
            &path,
            "NaN or infinite value: every number must be finite",
        ));
    }
    toml::from_str::<T>(text).map_err(|e| {
        let (line, column) = match e.span() {
            Some(span) => {
                let (l, c) = line_col(text, span.start);
                (Some(l), Some(c))
            }
            None => (None, None),
        };
        let field = line.and_then(|l| field_on_line(text, l));
        ConfigError {
            file: file.to_owned(),
            line,
            column,
            field,
            message: e.message().trim().to_owned(),
        }
    })
}

/// The dotted key defined on `line` (1-based), prefixed by its `[table]` header.
fn field_on_line(text: &str, line: usize) -> Option<String> {
    let mut table = String::new();
    for (i, raw) in text.lines().enumerate() {
        let l = raw.trim();
        if let Some(h) = l.strip_prefix("[[").and_then(|r| r.split("]]").next()) {
            table = h.trim().to_owned();
        } else if let Some(h) = l.strip_prefix('[').and_then(|r| r.split(']').next()) {
            table = h.trim().to_owned();
        }
        if i + 1 == line {
            let key = l.split('=').next()?.trim();
            if key.is_empty() || key.starts_with('[') || !l.contains('=') {
                return (!table.is_empty()).then_some(table);
            }
            return Some(if table.is_empty() {
                key.to_owned()
            } else {
                format!("{table}.{key}")
            });
        }
    }
    None
}

/// Finds the line defining `path` (e.g. `gnss.rate_hz`, `gnss.window[1].to_s`), for errors found
/// after parsing (validation). Array-of-table indices count `[[…]]` headers.
pub fn find_key_line(text: &str, path: &str) -> Option<usize> {
    // The path may name a table itself (`[sensors.lidar]`).
    for (i, raw) in text.lines().enumerate() {
        let l = raw.trim();
        if l == format!("[{path}]") || l == format!("[[{path}]]") {
            return Some(i + 1);
        }
    }
    // Split "a.b[2].c" into table part "a.b", index 2, key "c".
    let (table_part, key) = match path.rfind('.') {
        Some(i) => (&path[..i], &path[i + 1..]),
        None => ("", path),
    };
    let (table, index) = match table_part.rfind('[') {
        Some(i) if table_part.ends_with(']') => (
            &table_part[..i],
            table_part[i + 1..table_part.len() - 1]
                .parse::<usize>()
                .ok(),
        ),
        _ => (table_part, None),
    };
    let mut current = String::new();
    let mut seen_index: Option<usize> = None;
    for (i, raw) in text.lines().enumerate() {
        let l = raw.trim();
        if let Some(h) = l.strip_prefix("[[").and_then(|r| r.split("]]").next()) {
            current = h.trim().to_owned();
            if current == table {
                seen_index = Some(seen_index.map_or(0, |n| n + 1));
            }
            continue;
        }
        if let Some(h) = l.strip_prefix('[').and_then(|r| r.split(']').next()) {
            current = h.trim().to_owned();
            continue;
        }
        let in_table = current == table && (index.is_none() || seen_index == index);
        if in_table
            && let Some(k) = l.split('=').next()
            && l.contains('=')
            && k.trim() == key
        {
            return Some(i + 1);
        }
    }
    // Fall back to the table header, then to nothing.
    if !table.is_empty() {
        for (i, raw) in text.lines().enumerate() {
            let l = raw.trim();
            if l == format!("[{table}]") || l == format!("[[{table}]]") {
                return Some(i + 1);
            }
        }
    }
    None
}

/// The dotted path of the first NaN or infinite float anywhere in `table` (inside arrays too:
/// the path is then the array's key).
pub fn first_non_finite(table: &toml::Table, prefix: &str) -> Option<String> {
    fn bad(v: &toml::Value, path: &str) -> Option<String> {
        match v {
            toml::Value::Float(f) if !f.is_finite() => Some(path.to_owned()),
            toml::Value::Table(t) => first_non_finite(t, path),
            toml::Value::Array(a) => a.iter().enumerate().find_map(|(i, x)| match x {
                // An array of tables: `a.b[2].c` (what find_key_line understands).
                toml::Value::Table(t) => first_non_finite(t, &format!("{path}[{i}]")),
                x => bad(x, path),
            }),
            _ => None,
        }
    }
    table.iter().find_map(|(k, v)| {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        bad(v, &path)
    })
}

/// `v` is finite and within `lo..=hi`; else the message states the bounds.
pub fn check_range(v: f64, lo: f64, hi: f64) -> Result<(), String> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(format!("{v} is outside {lo}..={hi}"))
    }
}

/// Every value of `vs` is finite.
pub fn check_finite(vs: &[f64]) -> Result<(), String> {
    match vs.iter().find(|v| !v.is_finite()) {
        Some(v) => Err(format!("{v}: every number must be finite")),
        None => Ok(()),
    }
}

/// A validation error for `field`, located by searching `text`.
pub fn invalid(
    file: &str,
    text: Option<&str>,
    field: &str,
    message: impl Into<String>,
) -> ConfigError {
    let line = text.and_then(|t| find_key_line(t, field));
    ConfigError {
        file: file.to_owned(),
        line,
        column: None,
        field: Some(field.to_owned()),
        message: message.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[test]
    fn nan_and_inf_are_refused_in_every_key_with_their_line() {
        #[derive(Debug, Deserialize)]
        #[allow(dead_code)]
        struct F {
            a: Option<toml::Table>,
            x: Option<f64>,
        }
        let e = parse_toml::<F>("f.toml", "x = 1.0\n[a]\nb = 2\nc = [0.0, nan]\n").unwrap_err();
        assert_eq!(
            e.to_string(),
            "f.toml:4: a.c: NaN or infinite value: every number must be finite"
        );
        let e = parse_toml::<F>("f.toml", "x = -inf\n").unwrap_err();
        assert_eq!(e.line, Some(1), "{e}");
        let e = parse_toml::<F>("f.toml", "[[a.w]]\nq = 1\n[[a.w]]\nq = inf\n").unwrap_err();
        assert_eq!(
            (e.line, e.field.as_deref()),
            (Some(4), Some("a.w[1].q")),
            "{e}"
        );
        assert!(parse_toml::<F>("f.toml", "x = 1e300\n").is_ok());
        assert_eq!(check_range(0.5, 0.0, 1.0), Ok(()));
        assert!(check_range(f64::NAN, 0.0, 1.0).is_err());
        assert!(check_range(1.5, 0.0, 1.0).unwrap_err().contains("0..=1"));
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct T {
        a: A,
    }
    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct A {
        rate_hz: f64,
    }

    #[test]
    fn unknown_field_names_line_and_key() {
        let text = "# comment\n[a]\nrate_hz = 5.0\nrate_hzz = 3\n";
        let e = parse_toml::<T>("x.toml", text).unwrap_err();
        assert_eq!(e.line, Some(4), "{e}");
        assert_eq!(e.field.as_deref(), Some("a.rate_hzz"));
        assert!(e.to_string().starts_with("x.toml:4:"), "{e}");
        assert!(e.message.contains("unknown field"), "{e}");
    }

    #[test]
    fn wrong_type_names_line() {
        let e = parse_toml::<T>("y.toml", "[a]\nrate_hz = \"fast\"\n").unwrap_err();
        assert_eq!(e.line, Some(2), "{e}");
        assert_eq!(e.field.as_deref(), Some("a.rate_hz"));
    }

    #[test]
    fn validation_errors_find_array_of_table_entries() {
        let text = "[gnss]\nrate_hz = 5\n[[gnss.window]]\nto_s = 1\n[[gnss.window]]\nfrom_s = 3\nto_s = 2\n";
        assert_eq!(find_key_line(text, "gnss.rate_hz"), Some(2));
        assert_eq!(find_key_line(text, "gnss.window[0].to_s"), Some(4));
        assert_eq!(find_key_line(text, "gnss.window[1].to_s"), Some(7));
        assert_eq!(
            find_key_line(text, "gnss"),
            Some(1),
            "a path naming a table finds its header"
        );
        let e = invalid(
            "s.toml",
            Some(text),
            "gnss.window[1].to_s",
            "must be after from_s",
        );
        assert_eq!(
            e.to_string(),
            "s.toml:7: gnss.window[1].to_s: must be after from_s"
        );
    }

    #[test]
    fn line_col_counts_from_one() {
        assert_eq!(line_col("ab\ncd", 0), (1, 1));
        assert_eq!(line_col("ab\ncd", 4), (2, 2));
    }
}

// ---------------------------------------------------------------------------------------------
// key=value settings
// ---------------------------------------------------------------------------------------------
//
// A process is configured by a serde settings struct (`deny_unknown_fields`), for example
// `backend=hw device="/dev/ttyACM0" baud=115200`. The same pairs come from the command line, from
// `agriloc swap`, or from a pipeline file's table, which the launcher renders back into pairs with
// [`table_to_pairs`]. Each value is a TOML value (`42`, `0x42`, `true`, `[1.0, 2.0]`, `"x"`);
// anything that is not valid TOML is taken as a bare string (`device=/dev/ttyACM0`).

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
        let valid = |part: &str| {
            !part.is_empty() && part.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        };
        if !k.split('.').all(valid) {
            return Err(ConfigError {
                file: COMMAND_LINE.into(),
                line: None,
                column: Some(i + 1),
                field: Some(k.to_owned()),
                message:
                    "a key is letters, digits and '_', with '.' into a table (mag.declination_deg)"
                        .into(),
            });
        }
        // `a.b.c=v` → {a = {b = {c = v}}}, merged into what earlier pairs built.
        let mut one = toml::Table::new();
        let mut parts: Vec<&str> = k.split('.').collect();
        let last = parts.pop().unwrap_or(k);
        one.insert(last.to_owned(), parse_value(v.trim()));
        for part in parts.into_iter().rev() {
            let mut outer = toml::Table::new();
            outer.insert(part.to_owned(), toml::Value::Table(one));
            one = outer;
        }
        merge(&mut table, one);
    }
    Ok(table)
}

/// Merges `over` into `base`: tables merge key by key (recursively), anything else replaces.
pub fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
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
    parse_toml::<T>(origin, &text).map_err(|mut e| {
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
mod settings_tests {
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
    fn dotted_keys_build_tables_that_merge() {
        let t = parse_pairs(&[
            "mag.declination_deg=3.5".into(),
            "mag.decimation=15".into(),
            "horizon_ms=250".into(),
        ])
        .unwrap();
        assert_eq!(t["mag"]["declination_deg"].as_float(), Some(3.5));
        assert_eq!(t["mag"]["decimation"].as_integer(), Some(15));
        let mut base: toml::Table = "horizon_ms = 200\n[mag]\ngate_sd = 3.0\n".parse().unwrap();
        merge(&mut base, t);
        assert_eq!(
            base["mag"]["gate_sd"].as_float(),
            Some(3.0),
            "merged, not replaced"
        );
        assert_eq!(base["mag"]["declination_deg"].as_float(), Some(3.5));
        assert_eq!(base["horizon_ms"].as_integer(), Some(250));
        assert!(parse_pairs(&["mag..x=1".into()]).is_err());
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
