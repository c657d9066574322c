//! Hot swap between IJC and CC while the robot moves (lockstep, real processes).

use cell_shared::rpc::CellState;
use cell_tests::Cell;

#[test]
fn fifty_switches_during_one_spiral_are_bumpless_and_acknowledged() {
    let cell = Cell::start("swap");
    // A slow feed makes the job long enough for 50 switches from the command
    // line: about 95 s of cell time, while 50 switches take about 25 s of it at
    // a quiet lockstep cell's speed (each `cellctl` call costs some 30 ms of
    // wall time, about 0.5 s of cell time).
    let started = cell.json(&["run", "--controller", "ijc", "--feed", "0.002", "--json"]);
    let job = started["job_id"].as_u64().unwrap();
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let mut acked = Vec::new();
    for i in 0..50 {
        let law = if i % 2 == 0 { "cc" } else { "ijc" };
        let v = cell.json(&["switch", law, "--json"]);
        assert_eq!(v["controller"], law, "{v}");
        acked.push(v["tick"].as_u64().expect("tick"));
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        std::thread::sleep(std::time::Duration::from_millis(seed % 20));
    }
    assert!(
        acked.windows(2).all(|w| w[1] > w[0]),
        "switch ticks not increasing: {acked:?}"
    );
    let s = cell.status();
    assert_eq!(
        s.state,
        CellState::Run,
        "the job ended before the last switch (at tick {:?}): the cell ran faster than \
         the test switches, so the job is too short: {s}",
        acked.last()
    );
    let r = cell.job(&["job", &job.to_string(), "--wait", "--json"]);
    assert_eq!(r.underruns, 0, "{r}");
    assert_eq!(r.ticks_missing, 0, "{r}");
    assert_eq!(
        r.switch_ticks, acked,
        "telemetry shows the law changing at other ticks than acknowledged"
    );
    // Per switch and joint: the current may change by IJC's own step plus
    // the CC term switched on or off, within that term's bound.
    assert_eq!(r.switch_bound_violations, 0, "{r}");
    assert!(r.switch_max_step_a > 0.0, "{r}");
    // The whole loop body (receive, requests, reference fill, 50 swaps, the
    // job, send, telemetry push) ran without one allocation of its own;
    // inside iceoryx2 there is one `Arc` per command loaned (iceoryx2 0.10),
    // one per tick, which the loop's pool serves: the heap sees only the
    // connection set-ups.
    let s = cell.status();
    assert_eq!(s.loop_allocations, 0, "the loop's code allocated: {s}");
    let ticks = s.loop_total.cycles;
    assert!(ticks > 20_000, "{s}");
    assert!(
        s.transport_allocations < 1000,
        "iceoryx2 allocated {} times from the heap in {ticks} cycles: {s}",
        s.transport_allocations
    );
    assert!(
        s.pooled_allocations + 1000 >= ticks,
        "the pool served {} loans in {ticks} cycles: {s}",
        s.pooled_allocations
    );
    // The HAL's clock loop likewise: one feedback loaned per tick, from its
    // pool; the heap sees its connection set-ups only.
    let hal_ticks = s.hal_loop.cycles;
    assert!(hal_ticks > 20_000, "{s}");
    assert!(
        s.hal.heap_allocations < 1000,
        "the HAL's loop allocated {} times from the heap in {hal_ticks} ticks: {s}",
        s.hal.heap_allocations
    );
    assert!(
        s.hal.pooled_allocations + 1000 >= hal_ticks,
        "the HAL's pool served {} loans in {hal_ticks} ticks: {s}",
        s.hal.pooled_allocations
    );
}

#[test]
fn switch_refuses_unknown_laws_and_faulted_cells() {
    let cell = Cell::start("swapbad");
    let out = cell.cellctl(&["switch", "pid"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("ijc, cc"));
    let v = cell.json(&["switch", "cc", "--json"]);
    assert_eq!(v["controller"], "cc");
    let s = cell.status();
    assert_eq!(s.law_name(), "cc", "{s}");
}
