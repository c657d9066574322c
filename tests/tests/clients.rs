//! The Python live client of docs/clients.md, run as written against a
//! lockstep cell, in the virtual environment `scripts/pyenv.sh` makes
//! (`CELL_PYTHON`, set by scripts/test.sh and .ci/run).

use cell_tests::{bin_dir, repo, Cell};
use std::process::Command;

/// The first Python block of a Markdown file.
fn python_block(file: &str) -> String {
    let text = std::fs::read_to_string(repo().join(file)).unwrap();
    let start = text.find("```python\n").expect("a python block") + 10;
    let end = start + text[start..].find("```").expect("its end");
    text[start..end].to_string()
}

#[test]
fn the_documented_python_client_reads_a_live_cell() {
    let python = std::env::var("CELL_PYTHON").unwrap_or_else(|_| {
        panic!("CELL_PYTHON is not set: run scripts/test.sh, or set it to the python of scripts/pyenv.sh")
    });
    let cell = Cell::start("pyclient");
    let script = cell.dir.join("live_status.py");
    std::fs::write(&script, python_block("docs/clients.md")).unwrap();
    let out = Command::new(python)
        .arg(&script)
        .env("CELL_DOMAIN", &cell.domain)
        .env("CELLCTL", bin_dir().join("cellctl"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 5, "{text}");
    let ticks: Vec<u64> = lines
        .iter()
        .map(|l| {
            assert!(l.contains("drives_enabled 1"), "{l}");
            assert!(l.ends_with("clock lockstep fault none"), "{l}");
            l.split_whitespace().nth(1).unwrap().parse().unwrap()
        })
        .collect();
    assert!(ticks.windows(2).all(|w| w[1] > w[0]), "{ticks:?}");
    assert!(ticks[0] > 0);
}
