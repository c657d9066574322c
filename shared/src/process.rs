//! What every process of the cell does the same way at start and at exit.

use std::process::ExitCode;

/// Logs to stderr, level from `RUST_LOG` (default info).
pub fn init_logging() {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

/// Maps a process's result to its exit code, printing the error chain once.
pub fn exit(name: &str, result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{name}: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The longest duration a command takes on its command line [s]: 10 days.
pub const MAX_SECONDS: f64 = 864_000.0;

/// Parses a command-line duration in seconds: a finite number from 0 to
/// `MAX_SECONDS`, refused with the range otherwise (`nan`, `inf`, `-1`,
/// `1e30`), before anything starts. For clap's `value_parser`.
pub fn parse_seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("'{s}' is not a number of seconds"))?;
    if v.is_finite() && (0.0..=MAX_SECONDS).contains(&v) {
        Ok(v)
    } else {
        Err(format!(
            "{s} s is out of range: give a number of seconds from 0 to {MAX_SECONDS} (10 days)"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_out_of_range_are_refused_with_the_range() {
        assert_eq!(parse_seconds("2.5"), Ok(2.5));
        assert_eq!(parse_seconds("0"), Ok(0.0));
        for bad in ["nan", "inf", "-1", "1e30", "18446744073709551615", "x"] {
            let e = parse_seconds(bad).unwrap_err();
            assert!(e.contains(bad), "{e}");
        }
        assert!(parse_seconds("1e30").unwrap_err().contains("864000"));
    }
}
