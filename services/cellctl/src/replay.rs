//! `cellctl replay`: a recording's encoder samples and reference blocks fed
//! through the controller's own `Cycle`, offline, every command compared with
//! the one the cell sent.
//!
//! The telemetry of each tick carries what the controller saw (`q_rad`, the
//! encoder angles the counts are recovered from exactly; `epoch`; the drives'
//! state and the clock in `flags`) and what it did (`iq_a`, `law`). Replay
//! starts where the controller's state is known from the recording alone: a
//! lockstep job's first sample (the plant reset follows it) or a tick with the
//! drives off (the controller re-synchronises every such tick). It follows the
//! recorded ticks, so ticks a realtime controller never ran are never run
//! here either; a tick lost on the way ends the exact comparison there.
//!
//! With the recording's own law (and its hot swaps, taken from `law` at the
//! tick they took effect) every command matches bit for bit. With another law
//! (`--controller`) it shows what that law would have commanded on the same
//! samples: open loop, the plant did not see those commands.

use anyhow::{anyhow, bail, Context, Result};
use cell_controller::cycle::Cycle;
use cell_shared::channels::{
    self, tm_flags, HalFeedback, Law, ReferenceBlock, TelemetryBlock, TelemetrySample,
};
use cell_shared::config::CellConfig;
use serde::Serialize;
use std::path::Path;

/// What `--json` prints.
#[derive(Debug, Serialize)]
pub struct Replay {
    pub ticks: u64,
    pub commands_compared: u64,
    pub mismatches: u64,
    pub first_mismatch_tick: Option<u64>,
    pub max_abs_diff_a: f64,
    /// The law replayed: the recording's own (with its switches), or the one asked for.
    pub controller: String,
    /// True when another law than the recording's was replayed: open loop.
    pub open_loop: bool,
    /// Tick replay started at, and why there.
    pub sync_tick: u64,
    pub sync: &'static str,
    /// Recorded ticks before the start (their controller state is unknown).
    pub ticks_before_sync: u64,
    /// Where the exact comparison ended early, and what was lost there: a
    /// tick's telemetry, or the reference block it took its sample from.
    pub lost_at_tick: Option<u64>,
    pub lost: Option<&'static str>,
    /// Ticks the recorded controller never ran, which replay passed over too.
    pub skipped_ticks: u64,
    pub jobs: Vec<u64>,
}

/// The recording's telemetry samples and reference blocks, in order.
struct Recording {
    samples: Vec<TelemetrySample>,
    blocks: Vec<ReferenceBlock>,
    truncated: Option<String>,
    /// The cell's config as the logger kept it, TOML.
    config: Option<String>,
}

fn decode<T: Copy>(data: &[u8], what: &str) -> Result<T> {
    if data.len() != std::mem::size_of::<T>() {
        bail!(
            "a {what} message has {} bytes, this build's layout {}: the recording is of another version of the cell",
            data.len(),
            std::mem::size_of::<T>()
        );
    }
    // SAFETY: the payloads are plain #[repr(C)] numbers (any bit pattern is a
    // value) and the length matches; read_unaligned copies out.
    Ok(unsafe { std::ptr::read_unaligned(data.as_ptr() as *const T) })
}

fn read(file: &Path) -> Result<Recording> {
    let buf = cell_readers::read::load(file)?;
    let mut rec = Recording {
        samples: Vec::new(),
        blocks: Vec::new(),
        truncated: None,
        config: None,
    };
    let mut seen_telemetry = false;
    let info = cell_readers::read::for_each_message(&buf, |m| {
        let topic = m.channel.topic.as_str();
        if topic == channels::TELEMETRY.name {
            seen_telemetry = true;
            let b: TelemetryBlock = decode(&m.data, "telemetry")?;
            let n = (b.count as usize).min(b.samples.len());
            rec.samples.extend_from_slice(&b.samples[..n]);
        } else if topic == channels::REFERENCE.name {
            rec.blocks.push(decode(&m.data, "reference")?);
        }
        Ok(())
    })
    .with_context(|| format!("{} is not a cell recording", file.display()))?;
    rec.truncated = info.truncated;
    rec.config = info
        .metadata
        .get(cell_readers::CONFIG_RECORD)
        .and_then(|m| m.get("toml"))
        .cloned();
    if !seen_telemetry {
        bail!(
            "{} has no {} channel: replay needs the controller's telemetry (record it with cell-logger, its default channels)",
            file.display(),
            channels::TELEMETRY.name
        );
    }
    Ok(rec)
}

/// Where the controller's state is known from the recording alone.
fn sync_point(samples: &[TelemetrySample]) -> Option<(usize, &'static str)> {
    samples
        .iter()
        .position(|s| {
            s.flags & tm_flags::DRIVES_OFF != 0
                || (s.flags & tm_flags::LOCKSTEP != 0
                    && s.flags & tm_flags::JOB != 0
                    && s.ref_index == 0)
        })
        .map(|i| {
            let why = if samples[i].flags & tm_flags::DRIVES_OFF != 0 {
                "drives off"
            } else {
                "lockstep job start"
            };
            (i, why)
        })
}

/// The config to replay with: `--config`, else the one the recording
/// keeps, else the one every command finds (`cell_shared::locate`).
fn config_for(file: &Path, explicit: Option<&Path>, kept: Option<&str>) -> Result<CellConfig> {
    if let (None, Some(text)) = (explicit, kept) {
        let name = format!("{} (the config it was recorded with)", file.display());
        return Ok(CellConfig::parse(text, Path::new(&name))?);
    }
    let (path, source) = cell_shared::locate::config_file(explicit, false).ok_or_else(|| {
        anyhow!(
            "{} keeps no cell config (recorded by an older logger) and none was found in {}: give --config FILE",
            file.display(),
            cell_shared::locate::places()
        )
    })?;
    CellConfig::load(&path).with_context(|| format!("{} config", source.text()))
}

/// Where replay starts and why there; refuses a recording it cannot replay.
fn start_of(rec: &Recording, file: &Path) -> Result<(usize, &'static str)> {
    let (start, sync) = sync_point(&rec.samples).ok_or_else(|| {
        anyhow!(
            "{} has no tick where the controller's state is known (a lockstep job's start, or drives off): record from before a job starts",
            file.display()
        )
    })?;
    let jobs_after = rec.samples[start..]
        .iter()
        .any(|s| s.flags & tm_flags::JOB != 0);
    if jobs_after && rec.blocks.is_empty() {
        bail!(
            "{} has no {} channel: replay needs the reference blocks of the jobs in it",
            file.display(),
            channels::REFERENCE.name
        );
    }
    Ok((start, sync))
}

/// The recording's reference blocks, fed to the cycle as the recorded
/// controller took them.
struct Feed<'a> {
    blocks: &'a [ReferenceBlock],
    next: usize,
}

impl Feed<'_> {
    /// Ticks the controller never ran moved its reference on (inside a job,
    /// `Cycle::skip_reference`): so does the replay, feeding the ring as it
    /// goes, up to the sample the recorded tick took.
    fn past_skipped(&mut self, cycle: &mut Cycle, s: &TelemetrySample, never_ran: u64) {
        for _ in 0..never_ran {
            if cycle.stream().buffered == 0 {
                if let Some(b) = self.blocks.get(self.next) {
                    if b.job_id == s.job_id && cycle.take_block(b).is_ok() {
                        self.next += 1;
                    }
                }
            }
            if cycle.next_reference_index() == Some(s.ref_index) {
                break;
            }
            cycle.skip_reference(1);
        }
    }

    /// The block the tick's sample starts, into an empty ring; false when
    /// the recording does not have it.
    fn next(&mut self, cycle: &mut Cycle, s: &TelemetrySample) -> bool {
        while let Some(b) = self.blocks.get(self.next) {
            self.next += 1;
            // One the controller refused, it refused here too: the next.
            if b.job_id == s.job_id && b.tick == s.ref_index && cycle.take_block(b).is_ok() {
                return true;
            }
        }
        false
    }
}

impl Replay {
    /// Nothing replayed yet, from `sync_tick` on.
    fn starting(
        controller: String,
        open_loop: bool,
        sync_tick: u64,
        sync: &'static str,
        ticks_before_sync: u64,
    ) -> Replay {
        Replay {
            ticks: 0,
            commands_compared: 0,
            mismatches: 0,
            first_mismatch_tick: None,
            max_abs_diff_a: 0.0,
            controller,
            open_loop,
            sync_tick,
            sync,
            ticks_before_sync,
            lost_at_tick: None,
            lost: None,
            skipped_ticks: 0,
            jobs: Vec::new(),
        }
    }

    /// One replayed command against the recorded one.
    fn compare(&mut self, iq_a: &[f64; 3], s: &TelemetrySample) {
        self.commands_compared += 1;
        let diff = (0..3)
            .map(|i| (iq_a[i] - s.iq_a[i]).abs())
            .fold(0.0, f64::max);
        if !(0..3).all(|i| iq_a[i].to_bits() == s.iq_a[i].to_bits()) {
            self.mismatches += 1;
            self.first_mismatch_tick.get_or_insert(s.tick);
        }
        if diff.is_finite() {
            self.max_abs_diff_a = self.max_abs_diff_a.max(diff);
        }
    }
}

/// The HAL sample the recorded tick answered, from its telemetry.
fn feedback_of(s: &TelemetrySample, rad_per_count: f64) -> HalFeedback {
    HalFeedback {
        tick: s.tick,
        time_ns: s.time_ns,
        counts: s.q_rad.map(|q| (q / rad_per_count).round() as i64),
        current_a: s.iq_meas_a,
        true_x_m: s.true_x_m,
        drives_enabled: u32::from(s.flags & tm_flags::DRIVES_OFF == 0),
        epoch: s.epoch,
        clock: if s.flags & tm_flags::LOCKSTEP != 0 {
            channels::ClockMode::Lockstep.code()
        } else {
            channels::ClockMode::Realtime.code()
        },
        ..Default::default()
    }
}

pub fn run(file: &Path, config: Option<&Path>, controller: Option<Law>) -> Result<Replay> {
    let rec = read(file)?;
    let cfg = config_for(file, config, rec.config.as_deref())?;
    if rec.samples.is_empty() {
        bail!("{} has no telemetry samples", file.display());
    }
    let (start, sync) = start_of(&rec, file)?;
    let first = &rec.samples[start];
    let recorded_law = Law::try_from(first.law).map_err(|c| anyhow!("unknown law code {c}"))?;
    let mut replayer = Replayer {
        cycle: Cycle::new(&cfg, controller.unwrap_or(recorded_law))
            .context("the configured home pose")?,
        feed: Feed {
            blocks: &rec.blocks,
            next: 0,
        },
        controller,
        rad_per_count: std::f64::consts::TAU / cfg.encoder.counts_per_rev as f64
            * cfg.motor.gear_ratio,
        out: Replay::starting(
            controller.unwrap_or(recorded_law).name().into(),
            controller.is_some_and(|c| c != recorded_law),
            first.tick,
            sync,
            start as u64,
        ),
        prev: None,
    };
    for s in &rec.samples[start..] {
        if !replayer.tick(s)? {
            break;
        }
    }
    let out = replayer.out;
    if rec.truncated.is_some() && out.lost_at_tick.is_none() {
        eprintln!("cellctl: note: the recording was cut short (its logger was killed); replayed up to its last complete chunk");
    }
    Ok(out)
}

/// The replay under way, tick by tick.
struct Replayer<'a> {
    cycle: Cycle,
    feed: Feed<'a>,
    /// The law asked for; `None` follows the recording's.
    controller: Option<Law>,
    rad_per_count: f64,
    out: Replay,
    /// The sample of the tick replayed last.
    prev: Option<&'a TelemetrySample>,
}

impl<'a> Replayer<'a> {
    /// Replays one recorded tick; false where the exact comparison ends.
    fn tick(&mut self, s: &'a TelemetrySample) -> Result<bool> {
        let prev = self.prev.replace(s);
        if prev.is_some_and(|p| self.lost_between(p, s)) {
            return Ok(false);
        }
        if s.flags & tm_flags::JOB != 0 && !self.out.jobs.contains(&s.job_id) {
            self.out.jobs.push(s.job_id);
        }
        // The ring holds a sample exactly when the recorded tick took one: a
        // tick outside a job, or one that ran dry, found it empty. So a block
        // goes in when the ring is empty and the tick took a job sample, and
        // the blocks of jobs aborted or done before the start are passed by.
        if let Some(p) = prev.filter(|p| s.flags & p.flags & tm_flags::JOB != 0) {
            self.feed.past_skipped(
                &mut self.cycle,
                s,
                s.skipped_ticks.saturating_sub(p.skipped_ticks),
            );
        }
        if s.flags & tm_flags::JOB != 0
            && self.cycle.stream().buffered == 0
            && !self.feed.next(&mut self.cycle, s)
        {
            self.out.lost_at_tick = Some(s.tick);
            self.out.lost = Some("reference");
            return Ok(false);
        }
        self.follow_law(s)?;
        if s.flags & tm_flags::RESYNCED != 0 {
            // Took the measured pose as its hold: a resync request the
            // recording does not hold otherwise (a new epoch and drives off
            // lead there by themselves).
            self.cycle.resync();
        }
        let command = self.cycle.answer(&feedback_of(s, self.rad_per_count));
        let _ = self.cycle.record();
        self.out.ticks += 1;
        self.out.compare(&command.iq_a, s);
        Ok(true)
    }

    /// Whether telemetry was lost on the way between `p` and `s`: the gap is
    /// not all ticks the controller never ran. Else counts the ticks it
    /// never ran.
    fn lost_between(&mut self, p: &TelemetrySample, s: &TelemetrySample) -> bool {
        let gap = s.tick.saturating_sub(p.tick + 1);
        let never_ran = s.skipped_ticks.saturating_sub(p.skipped_ticks);
        if s.epoch == p.epoch && gap > never_ran {
            self.out.lost_at_tick = Some(p.tick + 1);
            self.out.lost = Some("telemetry");
            return true;
        }
        self.out.skipped_ticks += gap;
        false
    }

    /// A switch takes effect at the tick whose telemetry first shows it.
    fn follow_law(&mut self, s: &TelemetrySample) -> Result<()> {
        if self.controller.is_none() {
            let law = Law::try_from(s.law)
                .map_err(|c| anyhow!("tick {}: unknown law code {c}", s.tick))?;
            if law != self.cycle.law() {
                self.cycle.switch(law);
            }
        }
        Ok(())
    }
}

/// `cellctl replay FILE`: the replay printed; commands that differ from the
/// recording's own law fail it (exit 2), as `diff` does.
pub fn command(
    file: &Path,
    config: Option<&Path>,
    controller: Option<Law>,
    json: bool,
) -> Result<(), crate::Failure> {
    let steps = cell_lab::progress::Steps::new("replay", 0, json);
    steps.doing(format!("{} through the controller", file.display()));
    let r = run(file, config, controller)?;
    drop(steps);
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&r).map_err(anyhow::Error::from)?
        );
    } else {
        print(&r);
    }
    if r.mismatches > 0 && !r.open_loop {
        return Err(crate::Failure {
            code: 2,
            error: anyhow!(
                "{} of {} commands differ from the recording (first at tick {})",
                r.mismatches,
                r.commands_compared,
                r.first_mismatch_tick.unwrap_or(0)
            ),
        });
    }
    Ok(())
}

pub fn print(r: &Replay) {
    println!(
        "replayed {} ticks from tick {} ({}) with {}{}",
        r.ticks,
        r.sync_tick,
        r.sync,
        r.controller,
        if r.open_loop {
            " (open loop: the recording ran another law; the plant never saw these commands, differences are expected)"
        } else {
            ", the recording's own law and switches"
        }
    );
    println!(
        "  commands compared {}   mismatches {}   first mismatch at tick {}   largest difference {:.3e} A",
        r.commands_compared,
        r.mismatches,
        r.first_mismatch_tick
            .map_or("-".to_string(), |t| t.to_string()),
        r.max_abs_diff_a
    );
    if let Some(t) = r.lost_at_tick {
        println!(
            "  stopped at tick {t}: its {} was lost on the way to the recording, the controller's state is unknown after it",
            r.lost.unwrap_or("telemetry")
        );
    }
    if r.ticks_before_sync > 0 {
        println!(
            "  {} recorded ticks before the start were not replayed (the controller's state there is not in the recording)",
            r.ticks_before_sync
        );
    }
}
