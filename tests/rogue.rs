//! cell-rogue: a misbehaving local process for the fault tests. It publishes
//! garbage on the command or reference channel of the domain `CELL_DOMAIN`.
//!
//!   cell-rogue command-nan | command-huge | reference-nan | reference-far | rpc-garbage
//!   cell-rogue reference-reset-far | reference-far-huge-id | rpc-hold N SECONDS
//!   cell-rogue feedback-copy | forge-feedback SECONDS

use cell_shared::channels::{self, ref_flags, CurrentCommand};
use cell_shared::ipc::{self, CellNode};
use std::time::Duration;

fn main() -> anyhow::Result<()> {
    let what = std::env::args().nth(1).unwrap_or_default();
    let node = ipc::node(&format!("rogue-{}", std::process::id()), true)?;
    match what.as_str() {
        "command-nan" | "command-huge" => bad_commands(&node, what == "command-nan")?,
        "reference-nan" | "reference-far" => bad_references(&node, what == "reference-nan")?,
        "reference-reset-far" | "reference-far-huge-id" => {
            far_reference(&node, what == "reference-far-huge-id")?
        }
        "feedback-copy" => copied_feedback(&node)?,
        "forge-feedback" => forged_feedback_service(&node)?,
        "rpc-hold" => held_rpc_clients(&node)?,
        "rpc-garbage" => {
            let bytes = [0xffu8, 0xfe, 0x00, 0x13, 0x37];
            let answer = ipc::call(&node, &bytes, Duration::from_secs(5))?;
            println!("{}", String::from_utf8_lossy(&answer));
        }
        _ => anyhow::bail!(
            "usage: cell-rogue command-nan|command-huge|reference-nan|reference-far|rpc-garbage|reference-reset-far|reference-far-huge-id|rpc-hold N SECONDS|feedback-copy|forge-feedback SECONDS"
        ),
    }
    Ok(())
}

/// The numeric argument at `position`, or `default` when absent or unreadable.
fn arg_or<T: std::str::FromStr>(position: usize, default: T) -> T {
    std::env::args()
        .nth(position)
        .and_then(|x| x.parse().ok())
        .unwrap_or(default)
}

fn bad_commands(node: &CellNode, nan: bool) -> anyhow::Result<()> {
    let p = ipc::publisher(node, &channels::COMMAND)?;
    let v = if nan { f64::NAN } else { 1e6 };
    for i in 0..200u64 {
        let _ = p.send_copy(CurrentCommand {
            tick: u64::MAX / 2 + i,
            time_ns: 0,
            iq_a: [v, 0.0, -v],
            flags: 0,
            epoch: 0,
            pid: std::process::id(),
            _pad: 0,
        });
        std::thread::sleep(Duration::from_millis(1));
    }
    Ok(())
}

fn bad_references(node: &CellNode, nan: bool) -> anyhow::Result<()> {
    let p = ipc::publisher(node, &channels::REFERENCE)?;
    for k in 0..20u64 {
        let mut s = p.loan()?;
        let b = s.payload_mut();
        b.job_id = 1_000_000 + k;
        b.count = 8;
        for (i, r) in b.samples[..8].iter_mut().enumerate() {
            r.index = i as u64;
            r.flags = if i == 0 { ref_flags::FIRST } else { 0 };
            r.x_m = [0.0, 0.0, -0.05];
            r.q_rad = if nan { [f64::NAN; 3] } else { [1e3; 3] };
        }
        if s.send()? == 0 {
            anyhow::bail!("no controller subscribed to the reference channel");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    // Stay a while: iceoryx2 0.10 may hand the samples of a publisher
    // that leaves right after sending to the subscriber only when the
    // service's publisher list changes next (seen here: a rogue run's
    // blocks counted when the next rogue started). The test is about
    // the controller's rejection, not about that.
    std::thread::sleep(Duration::from_millis(500));
    Ok(())
}

/// One block of one sample: a fresh job flagged FIRST | LAST | RESET (or a
/// huge job id), asking for a pose far from the robot's.
fn far_reference(node: &CellNode, huge: bool) -> anyhow::Result<()> {
    let p = ipc::publisher(node, &channels::REFERENCE)?;
    let mut s = p.loan()?;
    let b = s.payload_mut();
    b.job_id = if huge { 1 << 62 } else { 900_000 };
    b.count = 1;
    let r = &mut b.samples[0];
    r.index = 0;
    r.flags = if huge {
        ref_flags::FIRST
    } else {
        ref_flags::FIRST | ref_flags::LAST | ref_flags::RESET
    };
    r.x_m = [0.0, 0.0, -0.06];
    r.q_rad = [15.0; 3];
    if s.send()? == 0 {
        anyhow::bail!("no controller subscribed to the reference channel");
    }
    std::thread::sleep(Duration::from_millis(500));
    Ok(())
}

/// An impostor HAL: the HAL's own samples, one tick on, three counts added on
/// joint 0.
fn copied_feedback(node: &CellNode) -> anyhow::Result<()> {
    let p = ipc::publisher(node, &channels::FEEDBACK)?;
    let s = ipc::subscriber(node, &channels::FEEDBACK, None)?;
    let t0 = std::time::Instant::now();
    while t0.elapsed() < Duration::from_secs(2) {
        while let Some(v) = s.receive()? {
            let mut f = *v.payload();
            f.tick += 1;
            f.counts[0] += 3;
            ipc::send(&p, f);
        }
        std::thread::sleep(Duration::from_micros(50));
    }
    Ok(())
}

/// The feedback service made before the cell, with room for two publishers.
fn forged_feedback_service(node: &CellNode) -> anyhow::Result<()> {
    let secs: f64 = arg_or(2, 10.0);
    let name = iceoryx2::prelude::ServiceName::new(channels::FEEDBACK.name)?;
    let _service = node
        .service_builder(&name)
        .publish_subscribe::<channels::HalFeedback>()
        .max_publishers(2)
        .subscriber_max_buffer_size(channels::FEEDBACK.qos.buffer)
        .enable_safe_overflow(true)
        .create()?;
    println!("forged {}", channels::FEEDBACK.name);
    std::thread::sleep(Duration::from_secs_f64(secs));
    Ok(())
}

/// Idle operator clients that never let go of their slots.
fn held_rpc_clients(node: &CellNode) -> anyhow::Result<()> {
    let n: usize = arg_or(2, 32);
    let secs: f64 = arg_or(3, 10.0);
    let mut held = Vec::new();
    for _ in 0..n {
        match ipc::RpcClient::connect(node) {
            Ok(c) => held.push(c),
            Err(e) => {
                println!("held {} clients: {e}", held.len());
                break;
            }
        }
    }
    println!("holding {} clients", held.len());
    std::thread::sleep(Duration::from_secs_f64(secs));
    Ok(())
}
