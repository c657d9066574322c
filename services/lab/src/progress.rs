//! Progress of long work on a terminal: a bar on stderr while it runs,
//! cleared when it ends. Without a terminal, or with `--json`, nothing is
//! added to the output.

use std::io::IsTerminal;
use std::time::Duration;

pub struct Steps(Option<indicatif::ProgressBar>);

impl Steps {
    /// `total` steps of `what` (0: a spinner, for work of unknown length);
    /// `quiet` (`--json`) shows nothing.
    pub fn new(what: &str, total: u64, quiet: bool) -> Steps {
        if quiet || !std::io::stderr().is_terminal() {
            return Steps(None);
        }
        let bar = if total == 0 {
            let b = indicatif::ProgressBar::new_spinner();
            b.set_style(
                indicatif::ProgressStyle::with_template("{spinner} {prefix} {msg}  {elapsed}")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
            );
            b.enable_steady_tick(Duration::from_millis(100));
            b
        } else {
            let b = indicatif::ProgressBar::new(total);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{prefix} {msg} [{bar:30}] {percent:>3} % ({pos}/{len})  {elapsed} elapsed, {eta} to go",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                .progress_chars("=> "),
            );
            b
        };
        bar.set_prefix(what.to_string());
        Steps(Some(bar))
    }

    /// What runs now.
    pub fn doing(&self, msg: impl Into<String>) {
        if let Some(b) = &self.0 {
            b.set_message(msg.into());
        }
    }

    /// Where the work is: `pos` of `len`, doing `msg`.
    pub fn at(&self, pos: u64, len: u64, msg: impl Into<String>) {
        if let Some(b) = &self.0 {
            b.set_length(len);
            b.set_position(pos);
            b.set_message(msg.into());
        }
    }

    /// One step done.
    pub fn done_one(&self) {
        if let Some(b) = &self.0 {
            b.inc(1);
        }
    }
}

impl Drop for Steps {
    fn drop(&mut self) {
        if let Some(b) = self.0.take() {
            b.finish_and_clear();
        }
    }
}
