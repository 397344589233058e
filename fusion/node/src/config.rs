//! The one loader of a fusion configuration, for every reader of one: the fusion process
//! (`--config` and `key=value` settings), the supervisor's up-front check of a pipeline file,
//! `agriloc replay` (a file, or the configuration a log recorded) and the benchmarks.
//!
//! A configuration is the `[fusion]` table of a TOML text, command-line overrides on top, read
//! as the core's own [`FusionConfig`] and range-checked by it. Every error names where it came
//! from: `file:line: fusion.key: what is wrong` (the line of the key in the text, or of its
//! `[fusion]` table), or `<command line>: fusion.key: …` for an override.

use agriloc_fusion::FusionConfig;
use agriloc_scenario::config::{
    COMMAND_LINE, ConfigError, from_table, locate_in_section, read_config_file, section,
};

/// A fusion configuration from `text` (`None`: the defaults) with `overrides` (keys of the
/// `[fusion]` table, e.g. parsed `key=value` pairs) on top. `origin` names the text in errors
/// (a path, "the log's agriloc.run metadata").
pub fn fusion_config(
    origin: &str,
    text: Option<&str>,
    overrides: toml::Table,
) -> Result<FusionConfig, ConfigError> {
    let at = |key: &str, message: String, over: &toml::Table| {
        locate_in_section(origin, text, "fusion", over, key, message)
    };
    let mut table = match text {
        Some(t) => {
            let doc: toml::Table = agriloc_scenario::parse_toml(origin, t)?;
            match (section(&doc, "fusion"), doc.get("fusion")) {
                (Some(f), _) => f.clone(),
                (None, Some(_)) => return Err(at("", "must be a table".into(), &overrides)),
                (None, None) => toml::Table::new(),
            }
        }
        None => toml::Table::new(),
    };
    let overridden = overrides.clone();
    agriloc_scenario::config::merge(&mut table, overrides);
    let cfg: FusionConfig = from_table(table, COMMAND_LINE)
        .map_err(|e| at(e.field.as_deref().unwrap_or(""), e.message, &overridden))?;
    cfg.validate()
        .map_err(|e| at(e.key, e.message.to_owned(), &overridden))?;
    Ok(cfg)
}

/// Reads `path` and loads its `[fusion]` table (the defaults if it has none).
pub fn fusion_config_file(
    path: &std::path::Path,
    overrides: toml::Table,
) -> Result<FusionConfig, ConfigError> {
    let text = read_config_file(path)?;
    fusion_config(&path.display().to_string(), Some(&text), overrides)
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILE: &str = "# robot\n[fusion]\nhorizon_ms = 250\nmax_future_ms = 0\n";

    #[test]
    fn a_bad_value_is_named_with_its_file_line_and_key() {
        let e = fusion_config("robot.toml", Some(FILE), toml::Table::new()).unwrap_err();
        assert_eq!(e.file, "robot.toml");
        assert_eq!(e.line, Some(4));
        assert_eq!(e.field.as_deref(), Some("fusion.max_future_ms"));
        assert!(
            e.to_string()
                .starts_with("robot.toml:4: fusion.max_future_ms: "),
            "{e}"
        );
    }

    #[test]
    fn an_override_wins_and_its_errors_name_the_command_line() {
        let ok = agriloc_scenario::config::parse_pairs(&["max_future_ms=500".into()]).unwrap();
        let cfg = fusion_config("robot.toml", Some(FILE), ok).unwrap();
        assert_eq!((cfg.horizon_ms, cfg.max_future_ms), (250, 500));
        let bad = agriloc_scenario::config::parse_pairs(&["horizon_ms=5000".into()]).unwrap();
        let e = fusion_config("robot.toml", Some(FILE), bad).unwrap_err();
        assert_eq!(e.file, COMMAND_LINE);
        assert_eq!(e.field.as_deref(), Some("fusion.horizon_ms"));
    }

    #[test]
    fn no_text_or_no_fusion_table_is_the_defaults_and_a_misspelt_key_is_refused() {
        let d = FusionConfig::default();
        assert_eq!(fusion_config("x", None, toml::Table::new()).unwrap(), d);
        let other = "[gnss]\nport = \"/dev/ttyACM0\"\n";
        assert_eq!(
            fusion_config("x", Some(other), toml::Table::new()).unwrap(),
            d
        );
        let typo = "[fusion]\nhorizon_msec = 250\n";
        let e = fusion_config("robot.toml", Some(typo), toml::Table::new()).unwrap_err();
        assert_eq!(e.line, Some(2), "{e}");
    }
}
