//! Reading a config file and merging its `base` chain.

use super::ConfigError;
use std::path::{Path, PathBuf};

/// A config file is at most this long [bytes]: the shipped ones are 10 kB.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Reads a config file: a regular file of at most `MAX_CONFIG_BYTES`, so
/// that `/dev/zero` or a FIFO is refused by name instead of read for ever.
pub fn read_capped(path: &Path) -> std::io::Result<String> {
    use std::io::Read;
    let file = std::fs::File::open(path)?;
    let meta = file.metadata()?;
    if !meta.is_file() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a regular file",
        ));
    }
    let mut text = String::new();
    file.take(MAX_CONFIG_BYTES + 1).read_to_string(&mut text)?;
    if text.len() as u64 > MAX_CONFIG_BYTES {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("longer than {MAX_CONFIG_BYTES} bytes"),
        ));
    }
    Ok(text)
}

/// `doc` (read from `path`) with its `base` chain merged under it: the base's
/// tables first, then this file's keys over them, table by table and key by
/// key. `seen` holds the files already on the chain, to refuse a loop.
pub(super) fn resolve(
    mut doc: toml::Table,
    path: &Path,
    seen: &mut Vec<PathBuf>,
) -> Result<toml::Table, ConfigError> {
    let here = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_owned());
    seen.push(here);
    let Some(base) = doc.remove("base") else {
        return Ok(doc);
    };
    let fail = |base: &str, problem: String| ConfigError::Base {
        path: path.to_owned(),
        base: base.to_owned(),
        problem,
    };
    let name = match base {
        toml::Value::String(s) => s,
        other => {
            return Err(fail(
                &other.to_string(),
                "must be a file name (a string)".into(),
            ))
        }
    };
    let base_path = path.parent().unwrap_or(Path::new("")).join(&name);
    let canonical = std::fs::canonicalize(&base_path)
        .map_err(|e| fail(&name, format!("cannot read {}: {e}", base_path.display())))?;
    if seen.contains(&canonical) {
        return Err(fail(
            &name,
            format!(
                "{} is already on this file's base chain (a loop)",
                base_path.display()
            ),
        ));
    }
    let text = read_capped(&canonical)
        .map_err(|e| fail(&name, format!("cannot read {}: {e}", base_path.display())))?;
    let base_doc: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            path: base_path.clone(),
            message: e.to_string().trim_end().replace('\n', " | "),
        })?;
    let mut merged = resolve(base_doc, &base_path, seen)?;
    for (key, value) in doc {
        match (merged.get_mut(&key), value) {
            (Some(toml::Value::Table(under)), toml::Value::Table(over)) => {
                for (k, v) in over {
                    under.insert(k, v);
                }
            }
            (_, value) => {
                merged.insert(key, value);
            }
        }
    }
    Ok(merged)
}
