//! Reading a configuration's text into [`RawConfig`]: a bounded read of a regular file,
//! TOML syntax errors with their position (a duplicate key named with its table), every
//! numeric key's range ([`super::ranges`]) and the optimizers' tables
//! ([`super::mpc`]), then serde's errors at the key they concern.

use std::path::Path;

use super::raw::RawConfig;
use super::source::{ConfigError, Source};
use super::{ranges, MAX_CONFIG_BYTES};

pub(super) fn read_bounded(path: &Path) -> Result<String, ConfigError> {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    let io = |source| ConfigError::Io {
        path: path.display().to_string(),
        source,
    };
    let unreadable = |reason: String| ConfigError::Unreadable {
        path: path.display().to_string(),
        reason,
    };
    // O_NONBLOCK: opening a FIFO for reading would otherwise wait for a writer.
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)
        .map_err(io)?;
    let meta = file.metadata().map_err(io)?;
    if !meta.is_file() {
        return Err(unreadable(
            "not a regular file (a device, FIFO or directory)".into(),
        ));
    }
    let mut bytes = Vec::new();
    file.take(MAX_CONFIG_BYTES + 1)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() as u64 > MAX_CONFIG_BYTES {
        return Err(unreadable(format!(
            "larger than {} KiB; a configuration is a few KiB",
            MAX_CONFIG_BYTES / 1024
        )));
    }
    String::from_utf8(bytes).map_err(|e| {
        unreadable(format!(
            "not UTF-8 text (invalid byte at offset {})",
            e.utf8_error().valid_up_to()
        ))
    })
}

/// toml's "duplicate key" with the key it means, dotted from the table it is in: the
/// one at `at`, under the nearest table header above it.
fn duplicate_key(text: &str, at: usize) -> String {
    let at = at.min(text.len());
    let key: String = text[at..]
        .chars()
        .take_while(|c| !matches!(c, '=' | '\n' | ']'))
        .collect::<String>()
        .trim()
        .trim_start_matches('[')
        .trim()
        .to_string();
    let table = text[..at]
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .map(|l| l.trim_matches(|c| c == '[' || c == ']').trim().to_string());
    match table {
        Some(t) if !key.starts_with(&t) => {
            format!("duplicate key `{t}.{key}`: [{t}] gives it twice")
        }
        _ => format!("duplicate key `{key}`: the file gives it twice"),
    }
}

pub(super) fn parse_raw(src: &Source<'_>) -> Result<RawConfig, ConfigError> {
    let mut doc = toml::de::DeTable::parse(src.text).map_err(|e| {
        let message = match (e.message(), e.span()) {
            ("duplicate key", Some(span)) => duplicate_key(src.text, span.start),
            (m, _) => m.to_string(),
        };
        src.syntax(e.span(), &message)
    })?;
    ranges::check(src)?;
    // The optimizers' own tables are theirs to read (`mpc::optimizer`), not the schema's.
    super::mpc::take_tables(src, doc.get_mut())?;
    let de = toml::Deserializer::from(doc);
    serde_path_to_error::deserialize(de).map_err(|e| {
        // `Spanned` wraps values in a private field that would otherwise show in the path.
        let path = e
            .path()
            .to_string()
            .replace(".$__serde_spanned_private_value", "")
            .replace("$__serde_spanned_private_value", "");
        let inner = e.into_inner();
        let message = inner.message().to_string();
        // serde reports a missing key against its parent table: name the key itself.
        let key = match message.strip_prefix("missing field `") {
            Some(rest) => {
                let field = rest.split('`').next().unwrap_or(rest);
                if path == "." || path.is_empty() {
                    field.to_string()
                } else {
                    format!("{path}.{field}")
                }
            }
            None => path,
        };
        // A value that fails its own check (a range-checked newtype inside a table) comes
        // back with the table's span from toml: point at the key itself when the file has it.
        let span = if src.has(&key) {
            src.span_of(&key)
        } else {
            inner.span()
        };
        src.error(span, &key, message)
    })
}
