//! Point sets through the real cell: the shipped samples run, bad input is
//! refused before anything moves.

use cell_shared::rpc::CellState;
use cell_tests::{repo, Cell, Status};
use std::fmt::Write as _;
use std::path::PathBuf;

fn write(cell: &Cell, name: &str, text: &str) -> PathBuf {
    let p = cell.dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn circle(n: usize, scale: f64, z: f64) -> String {
    let mut s = String::from("x,y,z\n");
    for i in 0..n {
        let a = i as f64 / n as f64 * std::f64::consts::PI;
        writeln!(
            s,
            "{},{},{}",
            scale * 0.008 * a.cos(),
            scale * 0.008 * a.sin(),
            scale * z
        )
        .unwrap();
    }
    s
}

#[test]
fn shipped_point_sets_run_with_cc() {
    let cell = Cell::start("paths");
    for (file, units) in [
        ("helix.csv", "m"),
        ("trefoil.csv", "m"),
        ("rounded_square.csv", "m"),
        ("figure8.txt", "mm"),
    ] {
        let path = repo().join("config/paths").join(file);
        let s = cell.job(&[
            "run",
            "--trajectory",
            path.to_str().unwrap(),
            "--units",
            units,
            "--controller",
            "cc",
            "--wait",
            "--json",
        ]);
        assert_eq!(s.trajectory, file);
        assert_eq!(s.underruns, 0, "{s}");
        assert!(s.samples > 1000, "{s}");
        assert!(s.mean_contour_error_m < 50e-6, "{file}: {s}");
    }
}

/// A refused point set: file name, contents, extra `cellctl run` arguments,
/// and a word the refusal must contain.
type BadCase = (&'static str, String, Vec<&'static str>, &'static str);

fn bad_cases() -> Vec<BadCase> {
    let long_line = format!("0.0,0.0,-0.05{}\n", " ".repeat(5000));
    let mut million = String::with_capacity(30_000_000);
    for i in 0..1_000_001 {
        writeln!(million, "{},0.0,-0.05", i as f64 * 1e-9).unwrap();
    }
    vec![
        ("empty.csv", String::new(), vec![], "empty"),
        ("one.csv", "0.0,0.0,-0.05\n".into(), vec![], "point"),
        (
            "same.csv",
            "0,0,-0.05\n0,0,-0.05\n0,0,-0.05\n".into(),
            vec![],
            "identical",
        ),
        (
            "nan.csv",
            "0,0,-0.05\nNaN,0,-0.05\n0.001,0,-0.05\n".into(),
            vec![],
            "line 2",
        ),
        (
            "inf.csv",
            "0,0,-0.05\n0.001,inf,-0.05\n0.002,0,-0.05\n".into(),
            vec![],
            "line 2",
        ),
        (
            "text.csv",
            "0,0,-0.05\n0.001,zero,-0.05\n".into(),
            vec![],
            "line 2",
        ),
        ("cols.csv", "0,0,-0.05\n0.001,0\n".into(), vec![], "line 2"),
        (
            "long.csv",
            format!("0,0,-0.05\n{long_line}"),
            vec![],
            "line 2",
        ),
        ("million.csv", million, vec![], "1000000"),
        ("mm.csv", circle(50, 1000.0, -0.05), vec![], "--units mm"),
        ("outside.csv", circle(50, 1.0, -0.2), vec![], "reach"),
        (
            "feed0.csv",
            circle(50, 1.0, -0.05),
            vec!["--feed", "0"],
            "feed",
        ),
        (
            "feedneg.csv",
            circle(50, 1.0, -0.05),
            vec!["--feed=-0.1"],
            "feed",
        ),
        (
            "feedhigh.csv",
            circle(50, 1.0, -0.05),
            vec!["--feed", "5"],
            "feed",
        ),
    ]
}

/// Runs one bad case and checks it is refused quickly, with a message naming
/// the problem, and without the cell moving or starting a job.
fn assert_refused(cell: &Cell, before: &Status, (name, text, extra, needle): &BadCase) {
    let path = write(cell, name, text);
    let mut args = vec!["run", "--trajectory", path.to_str().unwrap(), "--wait"];
    args.extend_from_slice(extra);
    let t0 = std::time::Instant::now();
    let out = cell.cellctl(&args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{name} was accepted");
    assert!(
        err.to_lowercase().contains(&needle.to_lowercase()),
        "{name}: message does not say '{needle}': {err}"
    );
    assert!(
        t0.elapsed().as_secs() < 20,
        "{name} took {:?}",
        t0.elapsed()
    );
    let s = cell.status();
    assert_eq!(s.state, CellState::Idle, "{name} moved the cell: {s}");
    assert_eq!(s.job_id, before.job_id, "{name} started a job");
}

/// Consecutive duplicates are dropped and said so; the job runs.
fn assert_duplicates_dropped_with_a_warning(cell: &Cell) {
    let mut dup = circle(40, 1.0, -0.05);
    let last = dup.lines().last().unwrap().to_string();
    dup.push_str(&last);
    dup.push('\n');
    let path = write(cell, "dup.csv", &dup);
    let out = cell.cellctl(&["run", "--trajectory", path.to_str().unwrap(), "--wait"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("duplicate"));
}

#[test]
fn bad_point_sets_are_refused_and_nothing_moves() {
    let cell = Cell::start("badpaths");
    let before = cell.status();
    for case in &bad_cases() {
        assert_refused(&cell, &before, case);
    }
    assert_duplicates_dropped_with_a_warning(&cell);
    let missing = cell.cellctl(&["run", "--trajectory", "/nonexistent/path.csv"]);
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("/nonexistent/path.csv"));
}

#[test]
fn a_job_too_short_for_a_steady_window_says_so() {
    let cell = Cell::start("short");
    // 6 mm: the feed ramps up and down in 4 mm, and holds for 25 ms.
    let path = write(&cell, "short.csv", "x,y,z\n0,0,-0.055\n0.006,0,-0.055\n");
    let out = cell.cellctl(&["run", "--trajectory", path.to_str().unwrap(), "--wait"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("no steady window"), "{text}");
    assert!(!text.contains("NaN"), "{text}");
}
