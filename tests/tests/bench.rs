//! The hand-off bench runs end to end: the real cell, the HAL/controller pair
//! and the raw ping-pong interleaved with it. Only counts are checked, never
//! times (the figures are for `scripts/bench.sh` to print).

use cell_tests::{bin_dir, repo};
use serde_json::Value;
use std::process::Command;

#[test]
fn handoff_bench_answers_every_tick_and_round_of_its_interleaved_blocks() {
    // cell-bench takes the machine-wide cell lock itself.
    let out = Command::new(bin_dir().join("cell-bench"))
        .args(["handoff", "--quick", "--json", "--bin-dir"])
        .arg(bin_dir())
        .current_dir(repo())
        .output()
        .expect("cell-bench runs");
    assert!(
        out.status.success(),
        "cell-bench handoff failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    let h = &v["handoff"];
    let (runs, blocks, block) = (
        h["runs"].as_u64().unwrap(),
        h["blocks"].as_u64().unwrap(),
        h["block_ticks"].as_u64().unwrap(),
    );
    assert!(runs >= 2 && blocks >= runs, "{h}");
    // Every recorded raw block gives `block` round trips, none lost.
    assert_eq!(h["raw"]["rounds"].as_u64(), Some(blocks * block), "{h}");
    assert_eq!(h["raw"]["lost"].as_u64(), Some(0), "{h}");
    // A pair tick whose sample went out again (the HAL's republish) counts
    // from the last copy, and is left out when an earlier copy was answered:
    // about 1 % of them beside a realtime cell (the README's first command
    // leaves one running), none on a quiet machine.
    let ticks = h["pair"]["ticks"].as_u64().unwrap();
    assert!(
        ticks <= blocks * block && ticks * 100 >= blocks * block * 95,
        "{ticks} of {}",
        blocks * block
    );
    for k in ["ratio", "ratio_median"] {
        let r = h[k].as_f64().unwrap_or(0.0);
        assert!(r.is_finite() && r > 0.0, "{k}: {h}");
    }
    assert_eq!(h["raw_own_processes"]["lost"].as_u64(), Some(0), "{h}");
    assert_eq!(h["cell"]["telemetry_lost"].as_u64(), Some(0), "{h}");
    assert!(h["cell"]["ticks"].as_u64().unwrap() > 70_000, "{h}");
}
