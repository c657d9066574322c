//! The realistic plant end to end: a cell runs on config/robot.toml, the
//! paper's comparison says which plant it ran on and reports the true and
//! steady-state figures, and the ablation takes the plant apart variant by
//! variant in cells of its own.

use cell_tests::{bin_dir, lock, repo, Cell, Options};
use std::process::Command;

#[test]
fn the_paper_comparison_runs_on_the_realistic_plant_with_true_and_steady_figures() {
    let cell = Cell::start_with(
        "robot",
        Options {
            plant: "robot",
            ..Default::default()
        },
    );
    let v = cell.json(&["experiment", "paper", "--json"]);
    assert_eq!(v["plant"], "robot", "{v}");
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 6, "{v}");
    for r in runs {
        for k in [
            "true_mean_contour_error_m",
            "steady_mean_contour_error_m",
            "steady_max_contour_error_m",
            "true_steady_mean_contour_error_m",
            "true_steady_max_contour_error_m",
        ] {
            let x = r[k].as_f64().unwrap_or(f64::NAN);
            assert!(x > 0.0 && x < 1e-3, "{k}: {r}");
        }
        assert!(
            (r["steady_from_s"].as_f64().unwrap() - 0.3).abs() < 1e-3,
            "{r}"
        );
        // Every CC run starts 1 mm off the path and gets within 50 um.
        if r["controller"] == "cc" {
            assert!(r["convergence_s_at_50um"].as_f64().unwrap() > 0.0, "{r}");
        }
    }
    // Backlash and compliance sit between the encoders and the arms: CC's
    // true error is well above what its encoders report.
    let cc = runs
        .iter()
        .find(|r| r["controller"] == "cc" && r["feed_m_s"] == 0.08)
        .unwrap();
    assert!(
        cc["true_steady_mean_contour_error_m"].as_f64().unwrap()
            > 2.0 * cc["steady_mean_contour_error_m"].as_f64().unwrap(),
        "{cc}"
    );
}

#[test]
fn the_ablation_runs_every_imperfection_alone_all_and_none() {
    // The ablation starts its own cells: it holds the machine's cell lock.
    let _lock = lock();
    let out = std::env::temp_dir().join(format!("cell-test-ablation-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let run = Command::new(bin_dir().join("cellctl"))
        .args(["experiment", "ablation", "--json", "--out"])
        .arg(&out)
        .current_dir(repo())
        .output()
        .expect("cellctl runs");
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&run.stdout).expect("JSON");
    let names: Vec<&str> = v["variants"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["variant"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "none",
            "compliance",
            "backlash",
            "eccentricity",
            "current",
            "cogging",
            "mismatch",
            "all"
        ]
    );
    let variant = |n: &str| {
        v["variants"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["variant"] == n)
            .unwrap()
    };
    // The variant without imperfections is the ideal plant.
    let ideal = variant("none");
    let steady =
        |r: &serde_json::Value, law: &str| r[law]["steady_mean_contour_error_m"].as_f64().unwrap();
    assert!(
        steady(ideal, "cc") < 10e-6 && steady(ideal, "ijc") > 30e-6,
        "{ideal}"
    );
    for r in v["variants"].as_array().unwrap() {
        let x = r["cc_over_ijc_steady_mean"].as_f64().unwrap();
        assert!(x > 0.0 && x < 1.0, "{r}");
    }
    assert!(v["paper"]["cc_over_ijc_mean"].as_f64().unwrap() > 0.2);
    // A plant with nothing to take apart is refused by name.
    let refused = Command::new(bin_dir().join("cellctl"))
        .args([
            "experiment",
            "ablation",
            "--plant",
            "config/cell.toml",
            "--out",
        ])
        .arg(&out)
        .current_dir(repo())
        .output()
        .unwrap();
    assert_eq!(refused.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("no imperfection"));
    let _ = std::fs::remove_dir_all(&out);
}

/// `nominal_inertia_model = "pose"` reaches the running controller: the same
/// job under IJC tracks better with Mn taken at the reference pose (the
/// spiral runs below home, where the true inertia is higher than the
/// constant), and CC's accuracy is kept.
#[test]
fn ijc_with_mn_by_pose_beats_the_home_constant_on_the_same_job() {
    let steady = |model: &str| {
        let cell = Cell::start_with(
            &format!("mn-{model}"),
            Options {
                config_edits: vec![(
                    "nominal_inertia_model = \"constant\"".into(),
                    format!("nominal_inertia_model = \"{model}\""),
                )],
                ..Default::default()
            },
        );
        let mut got = Vec::new();
        for law in ["ijc", "cc"] {
            let done = cell.job(&[
                "run",
                "--controller",
                law,
                "--offset-start",
                "--wait",
                "--json",
            ]);
            assert_eq!(done.controller, law, "{done}");
            got.push(done.steady_mean_contour_error_m);
        }
        got
    };
    let constant = steady("constant");
    let pose = steady("pose");
    println!("steady mean [m], ijc and cc: constant Mn {constant:?}, Mn by pose {pose:?}");
    assert!(
        pose[0] < 0.95 * constant[0],
        "ijc: {pose:?} vs {constant:?}"
    );
    assert!(pose[1] < 1.2 * constant[1], "cc: {pose:?} vs {constant:?}");
}
