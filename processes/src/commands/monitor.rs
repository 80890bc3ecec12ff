//! `gatelight monitor`: a live view of a running stack from its stages' heartbeats: per
//! stage frames per second, latency p50/p99/max, drops, bad input, restarts (a stage
//! seen under a new pid) and the model version. A terminal table (ratatui), or lines
//! with `--plain` for logs and scripts.

use std::collections::BTreeMap;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use gatelight_ipc::messages::StageStats;
use gatelight_ipc::{Domain, Receiver, Stream};
use ratatui::layout::Constraint;
use ratatui::style::{Modifier, Style};
use ratatui::widgets::{Block, Borders, Row, Table};

use crate::common::signals;

#[derive(Debug, Args)]
pub struct MonitorArgs {
    /// The stack's iceoryx2 domain (`gatelight run --domain`).
    #[arg(long, default_value = "gatelight")]
    pub domain: String,
    /// Print a line per stage every second instead of the terminal view.
    #[arg(long)]
    pub plain: bool,
    /// Stop after this many seconds (0: until interrupted, or `q` in the view).
    #[arg(long, default_value_t = 0.0)]
    pub seconds: f64,
}

/// What the monitor knows of one stage.
#[derive(Debug, Clone, Default)]
pub struct StageView {
    pub last: StageStats,
    pub pid: u32,
    pub restarts: u32,
    pub fps: f64,
    frames_at: Option<(Instant, u64)>,
    pub seen: Option<Instant>,
}

/// Every stage by name.
#[derive(Debug, Default)]
pub struct MonitorState {
    pub stages: BTreeMap<String, StageView>,
}

impl MonitorState {
    pub fn update(&mut self, s: &StageStats, now: Instant) {
        let v = self.stages.entry(s.stage_name().to_string()).or_default();
        if v.pid != 0 && v.pid != s.pid {
            v.restarts += 1;
            v.frames_at = None;
        }
        v.pid = s.pid;
        match v.frames_at {
            Some((t, n)) if now.duration_since(t) >= Duration::from_millis(900) => {
                v.fps = s.frames_out.saturating_sub(n) as f64 / now.duration_since(t).as_secs_f64();
                v.frames_at = Some((now, s.frames_out));
            }
            None => v.frames_at = Some((now, s.frames_out)),
            _ => {}
        }
        v.last = *s;
        v.seen = Some(now);
    }

    /// One row per stage: name, fps, p50, p99, max (µs), dropped, bad, frames with no
    /// pose, stalls of a live source, restarts, model, seconds since its last heartbeat.
    pub fn rows(&self, now: Instant) -> Vec<[String; 12]> {
        use crate::supervisor::config::STAGES as ORDER;
        let mut names: Vec<&String> = self.stages.keys().collect();
        names.sort_by_key(|n| {
            (
                ORDER.iter().position(|o| o == n).unwrap_or(99),
                n.to_string(),
            )
        });
        names
            .into_iter()
            .map(|n| {
                let v = &self.stages[n];
                let l = &v.last;
                [
                    n.clone(),
                    format!("{:.1}", v.fps),
                    format!("{:.0}", l.latency_p50_ns as f64 / 1e3),
                    format!("{:.0}", l.latency_p99_ns as f64 / 1e3),
                    format!("{:.0}", l.latency_max_ns as f64 / 1e3),
                    l.dropped.to_string(),
                    l.bad.to_string(),
                    l.no_pose.to_string(),
                    l.stalls.to_string(),
                    v.restarts.to_string(),
                    if n == "infer" {
                        l.model_version.to_string()
                    } else {
                        "-".into()
                    },
                    v.seen
                        .map(|t| format!("{:.1}", now.duration_since(t).as_secs_f64()))
                        .unwrap_or_default(),
                ]
            })
            .collect()
    }
}

pub const HEADER: [&str; 12] = [
    "stage", "fps", "p50 µs", "p99 µs", "max µs", "dropped", "bad", "no pose", "stalls",
    "restarts", "model", "beat s",
];

/// The terminal view of `state`, drawn into any ratatui frame.
pub fn draw(frame: &mut ratatui::Frame, state: &MonitorState, domain: &str, now: Instant) {
    let rows = state.rows(now).into_iter().map(Row::new);
    let widths = [
        Constraint::Length(9),
        Constraint::Length(7),
        Constraint::Length(8),
        Constraint::Length(8),
        Constraint::Length(8),
        Constraint::Length(8),
        Constraint::Length(5),
        Constraint::Length(8),
        Constraint::Length(7),
        Constraint::Length(9),
        Constraint::Length(6),
        Constraint::Length(7),
    ];
    let table = Table::new(rows, widths)
        .header(Row::new(HEADER).style(Style::default().add_modifier(Modifier::BOLD)))
        .block(
            Block::default()
                .borders(Borders::ALL)
                .title(format!(" gatelight stack, domain {domain} (q quits) ")),
        );
    frame.render_widget(table, frame.area());
}

pub fn run(args: &MonitorArgs) -> anyhow::Result<ExitCode> {
    signals::install();
    let domain = Domain::new(&args.domain)?;
    let node = domain.node("monitor")?;
    let rx = Receiver::<StageStats>::open(&node, Stream::Stats)?;
    let mut state = MonitorState::default();
    let started = Instant::now();
    let until = (args.seconds > 0.0).then(|| started + Duration::from_secs_f64(args.seconds));
    let done = |now: Instant| signals::terminated() || until.is_some_and(|u| now >= u);
    if args.plain {
        let mut next = Instant::now() + Duration::from_secs(1);
        loop {
            while let Some(s) = rx.next()? {
                state.update(s.payload(), Instant::now());
            }
            let now = Instant::now();
            if now >= next {
                for r in state.rows(now) {
                    println!(
                        "{} fps={} p50_us={} p99_us={} max_us={} dropped={} bad={} no_pose={} stalls={} restarts={} model={}",
                        r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9], r[10]
                    );
                }
                next = now + Duration::from_secs(1);
            }
            if done(now) {
                return Ok(ExitCode::SUCCESS);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    let mut terminal =
        ratatui::try_init().context("opening the terminal (use --plain without one)")?;
    let result = (|| -> anyhow::Result<()> {
        loop {
            while let Some(s) = rx.next()? {
                state.update(s.payload(), Instant::now());
            }
            let now = Instant::now();
            terminal.draw(|f| draw(f, &state, &args.domain, now))?;
            if crossterm::event::poll(Duration::from_millis(200))?
                && let crossterm::event::Event::Key(k) = crossterm::event::read()?
                && matches!(
                    k.code,
                    crossterm::event::KeyCode::Char('q') | crossterm::event::KeyCode::Esc
                )
            {
                return Ok(());
            }
            if done(now) {
                return Ok(());
            }
        }
    })();
    ratatui::restore();
    result.map(|_| ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::Terminal;
    use ratatui::backend::TestBackend;

    fn stats(name: &str, pid: u32, frames: u64) -> StageStats {
        let mut s = StageStats {
            pid,
            frames_out: frames,
            latency_p50_ns: 1_500_000,
            model_version: 4,
            no_pose: 3,
            ..StageStats::default()
        };
        s.set_stage_name(name);
        s
    }

    #[test]
    fn rates_restarts_and_the_table() {
        let t0 = Instant::now();
        let mut m = MonitorState::default();
        m.update(&stats("infer", 10, 0), t0);
        m.update(&stats("infer", 10, 30), t0 + Duration::from_secs(1));
        m.update(&stats("camera", 11, 30), t0 + Duration::from_secs(1));
        assert!((m.stages["infer"].fps - 30.0).abs() < 1e-9);
        m.update(&stats("infer", 12, 0), t0 + Duration::from_secs(2));
        assert_eq!(m.stages["infer"].restarts, 1, "a new pid is a restart");
        let rows = m.rows(t0 + Duration::from_secs(2));
        assert_eq!(rows[0][0], "camera", "stages in pipeline order");
        assert_eq!(rows[1][2], "1500");
        assert_eq!(rows[1][7], "3");
        assert_eq!(rows[1][10], "4");

        let mut term = Terminal::new(TestBackend::new(120, 8)).unwrap();
        term.draw(|f| draw(f, &m, "demo", t0 + Duration::from_secs(2)))
            .unwrap();
        let text: String = term
            .backend()
            .buffer()
            .content()
            .iter()
            .map(|c| c.symbol())
            .collect();
        for needle in [
            "domain demo",
            "stage",
            "camera",
            "infer",
            "1500",
            "restarts",
            "no pose",
        ] {
            assert!(text.contains(needle), "the view lacks {needle}: {text}");
        }
    }
}
