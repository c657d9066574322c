//! The command line: every command, its flags and their help.

use cell_lab::experiment;
use cell_shared::config::Law;
use clap::{Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(name = "cellctl", version, about = "Operate the microfactory cell")]
pub(crate) struct Cli {
    /// zenoh endpoint of a cell network (a cell-bridge, e.g.
    /// tcp/127.0.0.1:7447): operate a cell on another host.
    #[arg(long, global = true, value_name = "ENDPOINT")]
    pub(crate) remote: Option<String>,
    /// With --remote: the cell to operate (its domain name, as `fleet` lists it).
    #[arg(long, global = true, value_name = "NAME")]
    pub(crate) cell: Option<String>,
    /// With --remote: a zenoh config file for this client (TLS certificates).
    #[arg(long, global = true, value_name = "FILE")]
    pub(crate) zenoh_config: Option<PathBuf>,
    #[command(subcommand)]
    pub(crate) cmd: Cmd,
}

#[derive(Subcommand, Debug)]
pub(crate) enum ShadowCmd {
    /// Start a candidate and wait until it computes as the shadow.
    Start {
        /// Its law (default: the live one's).
        #[arg(long, value_parser = law_parser())]
        law: Option<Law>,
        /// Its binary, e.g. a rebuilt cell-controller (default: the cell's own).
        #[arg(long)]
        binary: Option<PathBuf>,
        /// Its config file, e.g. other gains (default: the cell's).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// End the shadow: the HAL forgets it, its process is stopped.
    Stop {
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand, Debug)]
pub(crate) enum Cmd {
    /// The cells on a zenoh network (with --remote): name, state, clock,
    /// controller, tick and fault of each.
    Fleet {
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// A live screen of the cell at 10 Hz (state, job, contour error, loops,
    /// drives, readers, faults), with keys: s switch, a abort, d disable,
    /// e enable, q quit. Needs a terminal.
    Monitor,
    /// Processes, state, clock, controller, drives and loop timing.
    Status {
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// Start a job: the default spiral, or a point-set file.
    Run(RunArgs),
    /// Progress or summary of a job.
    Job {
        /// The job (default: the current or last one).
        job_id: Option<u64>,
        /// Return when the job is done.
        #[arg(long)]
        wait: bool,
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// Switch the running controller's law; returns when it took effect.
    Switch {
        /// The law to switch to.
        #[arg(value_parser = law_parser())]
        controller: Law,
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// A candidate controller process beside the live one: it takes up the
    /// live state and computes every tick on the same samples, its commands
    /// compared with the applied ones and never applied.
    Shadow {
        #[command(subcommand)]
        cmd: ShadowCmd,
    },
    /// Make the shadow the live controller between two ticks; the former
    /// live one becomes the shadow, a way back always warm.
    Handover {
        /// Hand back to the controller the last hand-over replaced.
        #[arg(long)]
        rollback: bool,
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// Enable the drives (clears a fault once its cause is gone).
    Enable,
    /// Disable the drives (the holding brakes engage).
    Disable,
    /// Stop the running job; the controller holds position.
    Abort,
    /// Run the cell's clock as realtime (20 kHz on the wall clock) or
    /// lockstep (deterministic, as fast as the machine allows); between jobs.
    Clock {
        /// The clock to run.
        #[arg(value_enum)]
        clock: ClockArg,
    },
    /// Experiments on the running cell (lockstep).
    Experiment {
        #[command(subcommand)]
        which: Experiment,
    },
    /// Statistics and plots of a recording made by cell-logger.
    Report {
        /// A recording (.mcap) made by cell-logger.
        file: PathBuf,
        /// Write PNG plots here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// One CSV per channel of a recording, for spreadsheets and pandas.
    Export {
        /// A recording (.mcap) made by cell-logger.
        file: PathBuf,
        /// Write the CSV files into this directory (made if missing).
        #[arg(long, value_name = "DIR")]
        csv: PathBuf,
    },
    /// The cell's live channels.
    Services {
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// Every channel's layout, generated from the payload types.
    Schema {
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// This machine's realtime floor (like LinuxCNC's latency test): a bare
    /// two-process exchange at the cell's rate, with no cell code, and
    /// whether the shipped watchdog fits it. Run it with no cell running.
    Latency {
        /// Seconds per setup measured.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Every way of waiting (busy-poll, sleep-then-poll, yield; FIFO and
        /// not), not only the cell's.
        #[arg(long)]
        all: bool,
        /// Cell config: the rate, the placement and the watchdog (default:
        /// found as every command finds it).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Qualify the machine under load: the cell's setup beside each of
        /// the loads a to e (busy loops at nice 0 and 19, a two-job build,
        /// an I/O and memory churner), each started by this command in a
        /// session of its own and stopped after; a pass or fail verdict.
        #[arg(long)]
        load: bool,
        /// Only these loads, as letters (e.g. "abd"); with --load.
        #[arg(long, requires = "load", value_name = "LETTERS")]
        loads: Option<String>,
        /// Write a lateness histogram PNG per load to this directory.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// A load of `latency --load` (started by it).
    #[command(hide = true)]
    LatencyLoad { what: String, nice: i32 },
    /// Give this process's cgroup real-time time where the kernel's RT group
    /// scheduling gave it none (a systemd unit's `ExecStartPre=+` line, as
    /// root): without it SCHED_FIFO is refused there even to root.
    RtRuntime,
    /// Feed a recording's encoder samples and reference through the
    /// controller offline and compare every command with the recorded one.
    /// Exit status 2 when a command of the recording's own law differs.
    Replay {
        /// A recording (.mcap) made by cell-logger with the telemetry and
        /// the reference in it (its default channels).
        file: PathBuf,
        /// Replay another law than the recording's (open loop).
        #[arg(long, value_parser = law_parser())]
        controller: Option<Law>,
        /// Cell config to replay with (gains, geometry); default: the one
        /// the recording keeps.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// The answering process of `latency` (started by it).
    #[command(hide = true)]
    LatencyAnswer {
        #[arg(long)]
        domain: String,
        #[arg(long)]
        setup: String,
        #[arg(long)]
        period_ns: u64,
    },
}

/// `cellctl run`'s flags.
#[derive(clap::Args, Debug)]
pub(crate) struct RunArgs {
    /// Control law for the job (default: the running one).
    #[arg(long, value_parser = law_parser())]
    pub(crate) controller: Option<Law>,
    /// Tangential feed [m/s].
    #[arg(long)]
    pub(crate) feed: Option<f64>,
    /// Point set: CSV x,y,z or whitespace-separated x y z.
    #[arg(long)]
    pub(crate) trajectory: Option<PathBuf>,
    /// Units of the point-set file.
    #[arg(long, value_enum, default_value_t = Units::M)]
    pub(crate) units: Units,
    /// Start ~1 mm off the path at full feed (convergence experiments).
    #[arg(long)]
    pub(crate) offset_start: bool,
    /// Return when the job is done and print its summary.
    #[arg(long)]
    pub(crate) wait: bool,
    /// With --wait: give up after this many seconds.
    #[arg(long, default_value_t = 900.0, value_parser = cell_shared::process::parse_seconds)]
    pub(crate) timeout: f64,
    /// Print JSON instead of text, for scripts.
    #[arg(long)]
    pub(crate) json: bool,
}

#[derive(Subcommand, Debug)]
pub(crate) enum Experiment {
    /// IJC on the spiral, a hot swap to CC, and the time to settle into CC's band.
    Switch {
        /// Seconds into the contour at which to switch.
        #[arg(long, default_value_t = 1.0)]
        after: f64,
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// The paper's comparison: IJC and CC from 1 mm off the path, at 4, 8 and 16 cm/s.
    Paper {
        /// Write PNG figures and CSV series here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Clock of the runs; `both` runs each on both and compares them.
        /// The cell's clock is switched as needed and put back afterwards.
        #[arg(long, value_enum, default_value_t = experiment::Clocks::Lockstep)]
        clock: experiment::Clocks,
        /// Name of the plant in the output (default: the stem of the
        /// config file the cell runs with, e.g. `robot`).
        #[arg(long)]
        plant_name: Option<String>,
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
    /// The paper's comparison at 8 cm/s on the realistic plant with each of
    /// its imperfections alone, all together and none, each variant in a
    /// private lockstep cell of its own (the running cell is not touched).
    Ablation {
        /// Where the variants' configs, the cells' logs and ablation.json go.
        #[arg(long)]
        out: PathBuf,
        /// The realistic plant to take apart.
        #[arg(long, default_value = "config/robot.toml")]
        plant: PathBuf,
        /// Print JSON instead of text, for scripts.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub(crate) enum ClockArg {
    Realtime,
    Lockstep,
}

impl ClockArg {
    /// The clock's name in a request.
    pub(crate) fn name(self) -> &'static str {
        match self {
            ClockArg::Realtime => "realtime",
            ClockArg::Lockstep => "lockstep",
        }
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub(crate) enum Units {
    M,
    Mm,
}

/// Parses a law by name; `--help` lists the laws.
pub(crate) fn law_parser() -> impl clap::builder::TypedValueParser<Value = Law> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(Law::ALL.iter().map(|l| l.name()))
        .try_map(|s| s.parse::<Law>())
}
