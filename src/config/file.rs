//! Reading configuration files: TOML syntax, unknown-key and type errors at their line and
//! column, with the offending line.

use std::path::Path;

use super::problems::ConfigError;

/// The text of the configuration file `path`, with the path as the error's origin.
pub fn read_toml_file(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|e| {
        ConfigError::one(
            &path.display().to_string(),
            format!("cannot read the file: {e}"),
        )
    })
}

/// `text` parsed as a `T`. A syntax error, an unknown key or a wrong type is reported as
/// `origin:LINE:COLUMN: message` followed by the offending line and a caret under it.
pub fn parse_toml<T: serde::de::DeserializeOwned>(
    text: &str,
    origin: &str,
) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| toml_error(text, origin, &e))
}

/// A TOML error at its line and column of `text`.
pub fn toml_error(text: &str, origin: &str, e: &toml::de::Error) -> ConfigError {
    let message = e.message().trim();
    match e.span() {
        Some(span) => toml_error_at(text, origin, message, span),
        None => ConfigError::one(origin, message.to_string()),
    }
}

/// `message` about the bytes `span` of `text` (from `origin`): `line L, column C: message`,
/// then the line and a caret under the span.
pub fn toml_error_at(
    text: &str,
    origin: &str,
    message: &str,
    span: std::ops::Range<usize>,
) -> ConfigError {
    let start = span.start.min(text.len());
    let line_start = text[..start].rfind('\n').map_or(0, |i| i + 1);
    let line_end = text[start..].find('\n').map_or(text.len(), |i| start + i);
    let line_no = text[..start].matches('\n').count() + 1;
    let column = text[line_start..start].chars().count() + 1;
    let source = &text[line_start..line_end];
    let width = text[start..span.end.min(line_end).max(start)]
        .chars()
        .count()
        .max(1);
    let gutter = " ".repeat(line_no.to_string().len());
    ConfigError::one(
        origin,
        format!(
            "line {line_no}, column {column}: {message}\n{line_no} | {source}\n{gutter} | {}{}",
            " ".repeat(column - 1),
            "^".repeat(width)
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn toml_errors_name_line_and_column() {
        #[derive(Debug, serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        #[allow(dead_code)]
        struct T {
            a: f64,
        }
        let text = "a = 1.0\nbee = 2\n";
        let err = parse_toml::<T>(text, "x.toml").unwrap_err();
        let shown = err.to_string();
        assert!(
            shown.starts_with(
                "invalid configuration x.toml:\n  - line 2, column 1: unknown field `bee`"
            ),
            "{shown}"
        );
        assert!(shown.ends_with("    2 | bee = 2\n      | ^^^"), "{shown}");
        let err = parse_toml::<T>("a = [1.0\n", "y.toml").unwrap_err();
        assert!(err.problems[0].starts_with("line 1, column"), "{err}");
    }
}
