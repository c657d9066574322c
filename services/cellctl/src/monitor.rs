//! `cellctl monitor`: the operator's live screen of one cell, refreshed at
//! 10 Hz, with keys to switch the law, abort, disable and enable.
//!
//! It reads what `cellctl status` reads (the supervisor's RPC) and the
//! telemetry a reader may subscribe to, so it costs the loops what a logger
//! does. The screen is drawn from a `View` that the data sources fill; the
//! drawing has no I/O of its own.

use anyhow::{bail, Result};
use cell_readers::taps::Tap;
use cell_shared::channels::lateness;
use cell_shared::channels::{tm_flags, TelemetryBlock};
use cell_shared::config::Law;
use cell_shared::rpc::{CellState, CellStatus, JobReport, Request, Response};
use cell_shared::stopline::Stop;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind};
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Gauge, Paragraph, Row, Sparkline, Table};
use ratatui::Frame;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// The screen's refresh period.
const REFRESH: Duration = Duration::from_millis(100);
/// Contour error kept for the sparkline [s of cell time].
const HISTORY_S: f64 = 5.0;
/// Events (faults, answers to keys) kept on screen.
const EVENTS: usize = 6;

/// A command a key stands for; those that move or stop the robot wait for
/// a confirmation key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    Abort,
    Disable,
    Enable,
}

impl Action {
    fn name(self) -> &'static str {
        match self {
            Action::Abort => "abort the job",
            Action::Disable => "switch the drives off",
            Action::Enable => "switch the drives on",
        }
    }
}

/// Where the monitor's data and commands go: the local cell or a bridge.
pub struct Sources<'a> {
    /// "domain cell" or "cell X through ENDPOINT".
    pub title: String,
    pub call: &'a dyn Fn(&Request) -> Result<Response>,
    /// Abort and disable (locally over the stop line).
    pub stop: &'a dyn Fn(Stop) -> Result<String>,
    pub telemetry: Option<Box<dyn Tap>>,
    /// Readers attached: (channel, subscribers beyond the cell's own).
    pub readers: &'a dyn Fn() -> Vec<(String, usize)>,
    /// The drives' peak and continuous current [A], when the config is known.
    pub limits_a: Option<(f64, f64)>,
}

/// One contour-error point of the sparkline.
#[derive(Clone, Copy)]
struct Point {
    t_s: f64,
    e_m: f64,
    true_e_m: f64,
}

/// What the screen shows, filled by `refresh`.
#[derive(Default)]
struct View {
    status: Option<CellStatus>,
    error: Option<String>,
    job: Option<JobReport>,
    /// The status a second ago, for the per-second figures.
    second_ago: Option<(Instant, CellStatus)>,
    per_second: Option<PerSecond>,
    contour: VecDeque<Point>,
    /// On the contour of the current job: (mean sum, count, max) of the
    /// measured and the true error.
    job_stats: Option<(u64, JobErrors)>,
    events: VecDeque<String>,
    last_state: Option<CellState>,
    readers: Vec<(String, usize)>,
    /// Ticks by the controller's lateness since the monitor opened
    /// (`channels::lateness`).
    lateness: [u64; lateness::COUNT],
    /// The HAL's tick-lateness counts when the monitor opened.
    hal_lateness_at_open: Option<[u64; lateness::COUNT]>,
    confirm: Option<Action>,
    help: bool,
}

#[derive(Default, Clone, Copy)]
struct JobErrors {
    sum_m: f64,
    true_sum_m: f64,
    n: u64,
    max_m: f64,
    true_max_m: f64,
}

/// Loop figures over the last second.
#[derive(Clone, Copy)]
struct PerSecond {
    ticks: f64,
    missed: f64,
    late: f64,
    slipped: f64,
    overruns: f64,
}

impl View {
    fn event(&mut self, text: String) {
        let tick = self.status.as_ref().map_or(0, |s| s.tick);
        self.events.push_front(format!("tick {tick}: {text}"));
        self.events.truncate(EVENTS);
    }

    fn take_status(&mut self, s: CellStatus) {
        if self.last_state != Some(s.state) {
            if s.state == CellState::Fault {
                self.event(format!("fault: {}", s.reason));
            }
            self.last_state = Some(s.state);
        }
        self.hal_lateness_at_open.get_or_insert(s.hal.lateness_hist);
        let now = Instant::now();
        match &self.second_ago {
            Some((t, old)) if now.duration_since(*t) >= Duration::from_secs(1) => {
                let dt = now.duration_since(*t).as_secs_f64();
                let d = |a: u64, b: u64| a.saturating_sub(b) as f64 / dt;
                self.per_second = Some(PerSecond {
                    ticks: d(s.tick, old.tick),
                    missed: d(s.hal.missed_commands, old.hal.missed_commands),
                    late: d(s.hal.late_ticks, old.hal.late_ticks),
                    slipped: d(s.hal.slipped_ticks, old.hal.slipped_ticks),
                    overruns: d(s.loop_total.overruns, old.loop_total.overruns),
                });
                self.second_ago = Some((now, s.clone()));
            }
            Some(_) => {}
            None => self.second_ago = Some((now, s.clone())),
        }
        self.status = Some(s);
    }

    fn take_telemetry(&mut self, b: &TelemetryBlock) {
        let n = (b.count as usize).min(b.samples.len());
        let job = self.status.as_ref().map_or(0, |s| s.job_id);
        for s in &b.samples[..n] {
            self.lateness[lateness::bucket(u64::from(s.lateness_ns))] += 1;
            if s.flags & tm_flags::CONTOUR != 0 && job != 0 {
                let entry = self.job_stats.get_or_insert((job, JobErrors::default()));
                if entry.0 != job {
                    *entry = (job, JobErrors::default());
                }
                let e = &mut entry.1;
                e.sum_m += s.contour_error_m;
                e.true_sum_m += s.true_contour_error_m;
                e.n += 1;
                e.max_m = e.max_m.max(s.contour_error_m);
                e.true_max_m = e.true_max_m.max(s.true_contour_error_m);
            }
        }
        // One point per block: 1 kHz of cell time is plenty for a sparkline.
        if let Some(s) = b.samples[..n].last() {
            self.contour.push_back(Point {
                t_s: s.time_ns as f64 * 1e-9,
                e_m: s.contour_error_m,
                true_e_m: s.true_contour_error_m,
            });
            while self
                .contour
                .front()
                .is_some_and(|p| s.time_ns as f64 * 1e-9 - p.t_s > HISTORY_S)
            {
                self.contour.pop_front();
            }
        }
    }
}

/// Runs the screen until `q`. Refuses without a terminal.
pub fn run(mut src: Sources) -> Result<()> {
    use std::io::IsTerminal;
    if !std::io::stdout().is_terminal() || !std::io::stdin().is_terminal() {
        bail!("cellctl monitor needs a terminal; for scripts and pipes, `cellctl status --json` gives the same figures");
    }
    let mut terminal = ratatui::try_init()?;
    let result = screen(&mut terminal, &mut src);
    ratatui::restore();
    result
}

fn screen(terminal: &mut ratatui::DefaultTerminal, src: &mut Sources) -> Result<()> {
    let mut view = View::default();
    let mut last_readers = Instant::now() - Duration::from_secs(10);
    loop {
        refresh(&mut view, src);
        if last_readers.elapsed() > Duration::from_secs(1) {
            view.readers = (src.readers)();
            last_readers = Instant::now();
        }
        terminal.draw(|f| draw(f, &view, src))?;
        let until = Instant::now() + REFRESH;
        while let Some(left) = until.checked_duration_since(Instant::now()) {
            if !event::poll(left)? {
                break;
            }
            let Event::Key(k) = event::read()? else {
                continue;
            };
            if k.kind != KeyEventKind::Press {
                continue;
            }
            if !key(&mut view, src, k.code) {
                return Ok(());
            }
        }
    }
}

/// Reads the status, the job and the telemetry that came in.
fn refresh(view: &mut View, src: &mut Sources) {
    match (src.call)(&Request::Status) {
        Ok(Response::Status(s)) => {
            view.error = None;
            view.take_status(s);
        }
        Ok(other) => view.error = Some(format!("unexpected answer {other:?}")),
        Err(e) => view.error = Some(format!("{e:#}")),
    }
    let job = view.status.as_ref().map_or(0, |s| s.job_id);
    view.job = None;
    if job != 0 {
        if let Ok(Response::Job(r)) = (src.call)(&Request::Job { job_id: job }) {
            view.job = Some(r);
        }
    }
    if let Some(t) = src.telemetry.as_mut() {
        let mut blocks = Vec::new();
        let _ = t.drain(&mut |bytes| {
            if let Some(b) = cell_readers::ctypes::payload::<TelemetryBlock>(bytes) {
                blocks.push(b);
            }
        });
        for b in &blocks {
            view.take_telemetry(b);
        }
    }
}

/// Handles one key; `false` ends the monitor.
fn key(view: &mut View, src: &Sources, code: KeyCode) -> bool {
    if let Some(action) = view.confirm.take() {
        if code == KeyCode::Char('y') {
            let answer = match action {
                Action::Abort => (src.stop)(Stop::Abort),
                Action::Disable => (src.stop)(Stop::Disable),
                Action::Enable => answer_text((src.call)(&Request::Enable)),
            };
            view.event(match answer {
                Ok(t) => t,
                Err(e) => format!("refused: {e:#}"),
            });
        } else {
            view.event(format!("not done: {} (no confirmation)", action.name()));
        }
        return true;
    }
    match code {
        KeyCode::Char('q') | KeyCode::Esc => return false,
        KeyCode::Char('?') => view.help = !view.help,
        KeyCode::Char('s') => {
            let now = view.status.as_ref().and_then(|s| s.controller);
            // The next law in the list, round.
            let at = now.and_then(|l| Law::ALL.iter().position(|x| *x == l));
            let next = Law::ALL[at.map_or(0, |i| (i + 1) % Law::ALL.len())];
            let r = (src.call)(&Request::Switch {
                controller: next.name().to_string(),
            });
            view.event(match r {
                Ok(Response::Switched { controller, tick }) => {
                    format!("switched to {controller} at tick {tick}")
                }
                Ok(Response::Error(e)) => format!("switch refused: {e}"),
                Ok(other) => format!("switch: unexpected answer {other:?}"),
                Err(e) => format!("switch failed: {e:#}"),
            });
        }
        KeyCode::Char('a') => view.confirm = Some(Action::Abort),
        KeyCode::Char('d') => view.confirm = Some(Action::Disable),
        KeyCode::Char('e') => view.confirm = Some(Action::Enable),
        _ => {}
    }
    true
}

/// An RPC's answer as the text shown among the answers; a refusal is `Err`.
pub fn answer_text(r: Result<Response>) -> Result<String> {
    match r? {
        Response::Done(t) => Ok(t),
        Response::Error(e) => bail!("{e}"),
        other => Ok(format!("{other:?}")),
    }
}

fn draw(f: &mut Frame, view: &View, src: &Sources) {
    let [head, job, loops, drives, bottom, keys] = Layout::vertical([
        Constraint::Length(5),
        Constraint::Length(6),
        Constraint::Length(8),
        Constraint::Length(6),
        Constraint::Min(4),
        Constraint::Length(1),
    ])
    .areas(f.area());
    draw_cell(f, head, view, src);
    draw_job(f, job, view);
    draw_loops(f, loops, view);
    draw_drives(f, drives, view, src);
    let [readers, events] =
        Layout::horizontal([Constraint::Percentage(40), Constraint::Percentage(60)]).areas(bottom);
    draw_readers(f, readers, view);
    draw_events(f, events, view);
    let prompt = match view.confirm {
        Some(a) => format!(" {}? y to confirm, any other key to cancel", a.name()),
        None => " s switch law   a abort   d disable   e enable   ? help   q quit".into(),
    };
    f.render_widget(
        Paragraph::new(prompt).style(Style::default().add_modifier(Modifier::REVERSED)),
        keys,
    );
    if view.help {
        draw_help(f, f.area());
    }
}

fn boxed(title: &str) -> Block<'_> {
    Block::default().borders(Borders::ALL).title(title)
}

fn draw_cell(f: &mut Frame, area: Rect, view: &View, src: &Sources) {
    let mut lines = Vec::new();
    match &view.status {
        Some(s) => {
            let color = match s.state {
                CellState::Fault => Color::Red,
                CellState::Run | CellState::Approach => Color::Green,
                _ => Color::Reset,
            };
            let up = |b: bool, n: &'static str| {
                if b {
                    n.to_string()
                } else {
                    format!("{n} DOWN")
                }
            };
            lines.push(Line::from(vec![
                Span::styled(
                    format!("state {}", s.state.name()),
                    Style::default().fg(color).add_modifier(Modifier::BOLD),
                ),
                Span::raw(format!(
                    "   clock {}   law {}   tick {}   drives {}   processes {} {} {}",
                    s.clock_name(),
                    s.law_name(),
                    s.tick,
                    if s.hal.drives_enabled { "on" } else { "off" },
                    up(s.processes.hal, "hal"),
                    up(s.processes.controller, "controller"),
                    up(s.processes.supervisor, "supervisor"),
                )),
            ]));
            let reason = if s.reason.is_empty() {
                format!("HAL fault: {}", s.hal.fault_text)
            } else {
                format!("reason: {}", s.reason)
            };
            lines.push(Line::from(reason));
        }
        None => lines.push(Line::from("no status yet")),
    }
    if let Some(e) = &view.error {
        lines.push(Line::styled(e.clone(), Style::default().fg(Color::Red)));
    } else if let Some(s) = &view.status {
        lines.push(Line::from(format!("config {}", s.config)));
    }
    f.render_widget(Paragraph::new(lines).block(boxed(&src.title)), area);
}

fn draw_job(f: &mut Frame, area: Rect, view: &View) {
    let block = boxed("job");
    let inner = block.inner(area);
    f.render_widget(block, area);
    let [gauge, text, spark] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(2),
        Constraint::Min(1),
    ])
    .areas(inner);
    let period_s = 1.0 / 20_000.0;
    match &view.job {
        Some(j) if j.total > 0 => {
            let ratio = (j.progress as f64 / j.total as f64).clamp(0.0, 1.0);
            let feed = j
                .summary
                .as_ref()
                .map_or(String::new(), |s| format!("  feed {:.3} m/s", s.feed_m_s));
            let label = format!(
                "job {} {}  {:.0} %  elapsed {:.2} s  remaining {:.2} s{feed}",
                j.job_id,
                j.state.name(),
                ratio * 100.0,
                j.progress as f64 * period_s,
                j.total.saturating_sub(j.progress) as f64 * period_s,
            );
            f.render_widget(Gauge::default().ratio(ratio).label(label), gauge);
        }
        _ => f.render_widget(Paragraph::new("no job"), gauge),
    }
    let um = |m: f64| m * 1e6;
    let now = view.contour.back();
    let mut t = vec![Line::from(match now {
        Some(p) => format!(
            "contour error now {:.2} um (true {:.2} um)",
            um(p.e_m),
            um(p.true_e_m)
        ),
        None => "contour error: no telemetry".into(),
    })];
    if let Some((job, e)) = view.job_stats.filter(|(_, e)| e.n > 0) {
        t.push(Line::from(format!(
            "job {job} on the contour: mean {:.2} um, max {:.2} um (true {:.2} / {:.2} um)",
            um(e.sum_m / e.n as f64),
            um(e.max_m),
            um(e.true_sum_m / e.n as f64),
            um(e.true_max_m)
        )));
    }
    f.render_widget(Paragraph::new(t), text);
    let data: Vec<u64> = view
        .contour
        .iter()
        .map(|p| (p.e_m * 1e7).clamp(0.0, u64::MAX as f64) as u64)
        .collect();
    let width = spark.width as usize;
    let tail = &data[data.len().saturating_sub(width)..];
    f.render_widget(Sparkline::default().data(tail), spark);
}

fn draw_loops(f: &mut Frame, area: Rect, view: &View) {
    let Some(s) = &view.status else {
        f.render_widget(Paragraph::new("").block(boxed("loops")), area);
        return;
    };
    let ps = view.per_second;
    let per = |v: Option<f64>| v.map_or("-".into(), |x| format!("{x:.0}"));
    let runs: Vec<String> = cell_shared::channels::miss_runs::BUCKETS
        .iter()
        .zip(s.hal.miss_runs)
        .map(|((_, label), n)| format!("{label}: {n}"))
        .collect();
    let at_open = view.hal_lateness_at_open.unwrap_or(s.hal.lateness_hist);
    let hal_lateness: [u64; lateness::COUNT] =
        std::array::from_fn(|i| s.hal.lateness_hist[i].saturating_sub(at_open[i]));
    let lines = vec![
        Line::from(format!(
            "per second: ticks {}  missed {}  late {}  slipped {}  overruns {}",
            per(ps.map(|p| p.ticks)),
            per(ps.map(|p| p.missed)),
            per(ps.map(|p| p.late)),
            per(ps.map(|p| p.slipped)),
            per(ps.map(|p| p.overruns)),
        )),
        Line::from(format!(
            "in all: missed {}  late {}  slipped {}  lateness max {:.1} us",
            s.hal.missed_commands,
            s.hal.late_ticks,
            s.hal.slipped_ticks,
            s.loop_total.lateness_max_ns * 1e-3
        )),
        Line::from(format!(
            "miss runs by length [ticks] {}; longest {} ticks",
            runs.join("  "),
            s.hal.longest_miss_run_ticks,
        )),
        Line::from(format!(
            "HAL tick lateness since opened [us] {}",
            lateness_text(&hal_lateness)
        )),
        Line::from(format!(
            "controller lateness since opened [us] {}",
            lateness_text(&view.lateness)
        )),
        Line::from(format!("loop: {}", s.loop_sched)),
    ];
    f.render_widget(Paragraph::new(lines).block(boxed("loops")), area);
}

/// "<1: n  <2: n ... >=1000: n".
fn lateness_text(hist: &[u64; lateness::COUNT]) -> String {
    let parts: Vec<String> = hist
        .iter()
        .enumerate()
        .map(|(i, n)| format!("{}: {n}", lateness::label(i)))
        .collect();
    parts.join("  ")
}

fn draw_drives(f: &mut Frame, area: Rect, view: &View, src: &Sources) {
    let Some(s) = &view.status else {
        f.render_widget(Paragraph::new("").block(boxed("drives")), area);
        return;
    };
    let limits = src
        .limits_a
        .map_or("limits: config not found".into(), |(p, c)| {
            format!("peak {p:.2} A, continuous {c:.2} A")
        });
    let rows = (0..3).map(|j| {
        Row::new(vec![
            format!("joint {j}"),
            format!("{:+.3} A", s.hal.current_a[j]),
            format!("{:.1} %", s.hal.i2t_fraction[j] * 100.0),
        ])
    });
    let table = Table::new(
        rows,
        [
            Constraint::Length(10),
            Constraint::Length(12),
            Constraint::Length(18),
        ],
    )
    .block(
        Block::default()
            .borders(Borders::ALL)
            .title(format!("drives ({limits})")),
    )
    .header(Row::new(vec!["", "current", "I2t of its limit"]));
    f.render_widget(table, area);
}

fn draw_readers(f: &mut Frame, area: Rect, view: &View) {
    let mut lines: Vec<Line> = view
        .readers
        .iter()
        .map(|(c, n)| Line::from(format!("{}: {n}", c.trim_start_matches("cell/"))))
        .collect();
    if let Some(s) = &view.status {
        // Two short lines each: the box is a third of the screen wide.
        for r in &s.readers {
            lines.push(Line::from(format!(
                "{} {}: {}/{} channels, lost {} (telemetry {})",
                r.program.trim_start_matches("cell-"),
                r.pid,
                r.attached,
                r.wanted,
                r.lost,
                r.telemetry_lost
            )));
            lines.push(Line::from(format!("  {}", r.name)));
        }
        lines.push(Line::from(format!(
            "telemetry lost by the cell's ring: {}",
            s.telemetry_lost
        )));
    }
    f.render_widget(Paragraph::new(lines).block(boxed("readers attached")), area);
}

fn draw_events(f: &mut Frame, area: Rect, view: &View) {
    let lines: Vec<Line> = view.events.iter().map(|e| Line::from(e.clone())).collect();
    f.render_widget(
        Paragraph::new(lines).block(boxed("faults and answers")),
        area,
    );
}

fn draw_help(f: &mut Frame, area: Rect) {
    let w = 60.min(area.width);
    let h = 11.min(area.height);
    let r = Rect::new(area.x + (area.width - w) / 2, area.y + 2, w, h);
    let text = vec![
        Line::from("s  switch the law (IJC <-> CC), answered with the tick"),
        Line::from("a  abort the job            (asks for y)"),
        Line::from("d  switch the drives off    (asks for y)"),
        Line::from("e  switch the drives on     (asks for y)"),
        Line::from("q  quit    ?  this help"),
        Line::from(""),
        Line::from("Figures: what `cellctl status` reads, 10 times a second;"),
        Line::from("contour error from the live telemetry."),
    ];
    f.render_widget(ratatui::widgets::Clear, r);
    f.render_widget(Paragraph::new(text).block(boxed("help")), r);
}
