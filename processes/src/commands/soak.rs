//! `gatelight soak`: the stack with the learner on a looped recording for a long time,
//! each process's resident memory, open descriptors and threads and the domain's
//! shared-memory files sampled at a fixed interval; then, per process, whether any of
//! them grew after the warm-up, as a table, a plot and JSON. A leak shows as a level that
//! keeps rising; a buffer filling up shows in the warm-up and then holds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, anyhow};
use clap::Args;
use plotters::prelude::*;
use serde::Serialize;

use crate::cli::parse_duration;
use crate::common::plots::{HEIGHT, WIDTH, legend, write_png};
use crate::common::render_cache::cache_dir_or;
use crate::supervisor::resources::{HEADER, Sampling};
use crate::supervisor::{self, Pipeline, RunSpec, RunSummary};

const SOAK_PIPELINE: &str = include_str!("../../../config/pipeline-soak.toml");

#[derive(Debug, Args)]
pub struct SoakArgs {
    /// How long the stack runs (seconds, or 90s, 10m, 1h).
    #[arg(long, value_parser = parse_duration, default_value = "1h")]
    pub duration: Duration,
    /// The samples before this are the warm-up, left out of the verdict: the learner's
    /// window and memory filling, the allocator's arenas [default: a fifth of the
    /// duration, at most 5 min].
    #[arg(long, value_parser = parse_duration)]
    pub warmup: Option<Duration>,
    /// Time between samples.
    #[arg(long, value_parser = parse_duration, default_value = "1s")]
    pub interval: Duration,
    /// How far a process's resident memory may end above where it stood after the
    /// warm-up (MiB; the lowest sample of the last quarter against that of the first).
    #[arg(long, default_value_t = 4.0)]
    pub rss_tolerance_mib: f64,
    /// The pipeline [default: the built-in config/pipeline-soak.toml: the shipped one,
    /// the camera looping, the DER++ learner checkpointing into OUT/state].
    #[arg(long)]
    pub pipeline: Option<PathBuf>,
    /// The recording to loop [default: `gatelight run`'s synthetic one].
    #[arg(long)]
    pub recording: Option<PathBuf>,
    /// Frames of the default recording.
    #[arg(long, default_value_t = 150)]
    pub frames: usize,
    /// PencilNet weights [default: the shipped ones].
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Where the default recording and weights are cached.
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// The iceoryx2 domain [default: one of its own].
    #[arg(long)]
    pub domain: Option<String>,
    /// Where resources.csv, resources.png, soak.json and the learner's state go.
    #[arg(long, default_value = "soak")]
    pub out: PathBuf,
}

/// One row of the resources CSV.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub t_s: f64,
    pub process: String,
    pub pid: u32,
    pub rss_kib: u64,
    pub fds: u64,
    pub threads: u64,
    pub domain_files: u64,
}

/// Reads the CSV the supervisor wrote, naming the line that does not parse.
pub fn read_samples(path: &Path) -> anyhow::Result<Vec<Sample>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h == HEADER => {}
        _ => anyhow::bail!("{}: the first line is not `{HEADER}`", path.display()),
    }
    lines
        .map(|(i, line)| {
            parse_sample(line).ok_or_else(|| anyhow!("{} line {}: `{line}`", path.display(), i + 1))
        })
        .collect()
}

fn parse_sample(line: &str) -> Option<Sample> {
    let f: Vec<&str> = line.split(',').collect();
    let [t, process, pid, rss, fds, threads, files] = f.as_slice() else {
        return None;
    };
    Some(Sample {
        t_s: t.parse().ok().filter(|t: &f64| t.is_finite())?,
        process: process.to_string(),
        pid: pid.parse().ok()?,
        rss_kib: rss.parse().ok()?,
        fds: fds.parse().ok()?,
        threads: threads.parse().ok()?,
        domain_files: files.parse().ok()?,
    })
}

/// One quantity of one process after the warm-up.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Trend {
    /// The floors (lowest samples) of the first and the last quarter after the warm-up:
    /// a buffer held for a moment (a checkpoint being written, a file open) raises the
    /// peaks, a leak raises the floor.
    pub start: f64,
    pub end: f64,
    pub min: f64,
    pub max: f64,
    /// Least-squares slope over the samples after the warm-up, per hour.
    pub slope_per_hour: f64,
}

impl Trend {
    fn of(points: &[(f64, f64)]) -> Option<Self> {
        if points.len() < 4 {
            return None;
        }
        let quarter = points.len() / 4;
        let floor = |p: &[(f64, f64)]| p.iter().map(|q| q.1).fold(f64::INFINITY, f64::min);
        let n = points.len() as f64;
        let (mt, mv) = points
            .iter()
            .fold((0.0, 0.0), |(a, b), (t, v)| (a + t / n, b + v / n));
        let (cov, var) = points.iter().fold((0.0, 0.0), |(c, s), (t, v)| {
            (c + (t - mt) * (v - mv), s + (t - mt) * (t - mt))
        });
        Some(Self {
            start: floor(&points[..quarter]),
            end: floor(&points[points.len() - quarter..]),
            min: floor(points),
            max: points.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max),
            slope_per_hour: if var > 0.0 { cov / var * 3600.0 } else { 0.0 },
        })
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ProcessTrend {
    pub process: String,
    /// More than one: the process was restarted.
    pub pids: Vec<u32>,
    pub samples: usize,
    pub rss_kib: Trend,
    pub fds: Trend,
    pub threads: Trend,
}

#[derive(Debug, Clone, Serialize)]
pub struct Trends {
    pub warmup_s: f64,
    pub end_s: f64,
    pub processes: Vec<ProcessTrend>,
    pub domain_files: Trend,
}

/// Each process's trends after `warmup_s` (processes in the order they first appear).
pub fn trends(samples: &[Sample], warmup_s: f64) -> anyhow::Result<Trends> {
    let after: Vec<&Sample> = samples.iter().filter(|s| s.t_s >= warmup_s).collect();
    let mut order: Vec<&str> = Vec::new();
    let mut by: BTreeMap<&str, Vec<&Sample>> = BTreeMap::new();
    for s in &after {
        if !by.contains_key(s.process.as_str()) {
            order.push(&s.process);
        }
        by.entry(&s.process).or_default().push(s);
    }
    let too_few = || anyhow!("fewer than 4 samples after the warm-up of {warmup_s:.0} s");
    let mut processes = Vec::new();
    for name in order {
        let rows = &by[name];
        let series = |f: fn(&Sample) -> u64| -> Vec<(f64, f64)> {
            rows.iter().map(|s| (s.t_s, f(s) as f64)).collect()
        };
        let mut pids: Vec<u32> = Vec::new();
        for s in rows {
            if pids.last() != Some(&s.pid) {
                pids.push(s.pid);
            }
        }
        let (Some(rss_kib), Some(fds), Some(threads)) = (
            Trend::of(&series(|s| s.rss_kib)),
            Trend::of(&series(|s| s.fds)),
            Trend::of(&series(|s| s.threads)),
        ) else {
            // A process that came late or left early (a stage given up) is judged by
            // the run's restarts, not by a trend of a few points.
            continue;
        };
        processes.push(ProcessTrend {
            process: name.to_string(),
            pids,
            samples: rows.len(),
            rss_kib,
            fds,
            threads,
        });
    }
    // The domain's files once per sample time: the supervisor's rows carry them.
    let files: Vec<(f64, f64)> = after
        .iter()
        .filter(|s| s.process == "supervisor")
        .map(|s| (s.t_s, s.domain_files as f64))
        .collect();
    Ok(Trends {
        warmup_s,
        end_s: samples.last().map_or(0.0, |s| s.t_s),
        domain_files: Trend::of(&files).ok_or_else(too_few)?,
        processes,
    })
}

/// What grew after the warm-up, one line each: a count (descriptors, threads, files)
/// whose floor ended above where it started, resident memory whose floor ended more than
/// the tolerance above, a restarted process.
pub fn growth(t: &Trends, rss_tolerance_kib: f64) -> Vec<String> {
    let mut out = Vec::new();
    for p in &t.processes {
        if p.pids.len() > 1 {
            out.push(format!("{}: restarted (pids {:?})", p.process, p.pids));
        }
        let r = p.rss_kib;
        if r.end - r.start > rss_tolerance_kib {
            out.push(format!(
                "{}: resident memory {:.1} -> {:.1} MiB ({:+.1} MiB/h)",
                p.process,
                r.start / 1024.0,
                r.end / 1024.0,
                r.slope_per_hour / 1024.0
            ));
        }
        for (what, c) in [("open descriptors", p.fds), ("threads", p.threads)] {
            if c.end > c.start {
                out.push(format!("{}: {what} {} -> {}", p.process, c.start, c.end));
            }
        }
    }
    let f = t.domain_files;
    if f.end > f.start {
        out.push(format!("the domain's files {} -> {}", f.start, f.end));
    }
    out
}

#[derive(Debug, Serialize)]
pub struct SoakReport {
    pub duration_s: f64,
    pub interval_s: f64,
    pub rss_tolerance_mib: f64,
    pub trends: Trends,
    pub grew: Vec<String>,
    pub passed: bool,
    pub resources_csv: PathBuf,
    pub plot: PathBuf,
    pub stack: RunSummary,
}

pub fn run(args: &SoakArgs) -> anyhow::Result<ExitCode> {
    let pipeline = match &args.pipeline {
        Some(p) => Pipeline::load(p)?,
        None => Pipeline::parse(SOAK_PIPELINE, Path::new("config/pipeline-soak.toml"))?,
    };
    let warmup = args
        .warmup
        .unwrap_or_else(|| (args.duration / 5).min(Duration::from_secs(300)));
    anyhow::ensure!(
        warmup < args.duration && args.interval * 8 < args.duration - warmup,
        "the warm-up ({:.0} s) leaves too few samples of {:.1} s in a soak of {:.0} s",
        warmup.as_secs_f64(),
        args.interval.as_secs_f64(),
        args.duration.as_secs_f64()
    );
    let (recording, weights) = super::run::flight_inputs(
        &pipeline,
        &cache_dir_or(args.cache.as_deref()),
        args.recording.as_deref(),
        args.weights.as_deref(),
        args.frames,
    )?;
    let state = args.out.join("state");
    std::fs::create_dir_all(&state).with_context(|| format!("creating {}", state.display()))?;
    let csv = args.out.join("resources.csv");
    let spec = RunSpec {
        domain: args
            .domain
            .clone()
            .unwrap_or_else(|| format!("soak-{}", std::process::id())),
        recording,
        weights,
        state,
        duration: Some(args.duration),
        resources: Some(Sampling {
            path: csv.clone(),
            every: args.interval,
        }),
    };
    tracing::info!(
        "soak: {:.0} s, warm-up {:.0} s, a sample every {:.1} s into {}",
        args.duration.as_secs_f64(),
        warmup.as_secs_f64(),
        args.interval.as_secs_f64(),
        csv.display()
    );
    let stack = supervisor::run(&pipeline, &spec)?;
    let samples = read_samples(&csv)?;
    let trends = trends(&samples, warmup.as_secs_f64())?;
    let mut grew = growth(&trends, args.rss_tolerance_mib * 1024.0);
    for name in &stack.given_up {
        grew.push(format!("{name}: given up"));
    }
    let plot = args.out.join("resources.png");
    write_plot(&samples, warmup.as_secs_f64(), &plot)?;
    let report = SoakReport {
        duration_s: args.duration.as_secs_f64(),
        interval_s: args.interval.as_secs_f64(),
        rss_tolerance_mib: args.rss_tolerance_mib,
        passed: grew.is_empty(),
        trends,
        grew,
        resources_csv: csv,
        plot,
        stack,
    };
    let json = args.out.join("soak.json");
    gatelight_dataset::sequence::write_atomic(
        &json,
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )
    .with_context(|| format!("writing {}", json.display()))?;
    print_report(&report);
    Ok(if report.passed {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn print_report(r: &SoakReport) {
    let t = &r.trends;
    println!(
        "soak of {:.0} s, after a warm-up of {:.0} s (start and end: the lowest sample of the \
         first and of the last quarter)",
        r.duration_s, t.warmup_s
    );
    println!(
        "{:<10} {:>5} {:>12} {:>12} {:>9} {:>9} {:>9}",
        "process", "pids", "RSS MiB", "MiB/h", "fds", "threads", "samples"
    );
    for p in &t.processes {
        println!(
            "{:<10} {:>5} {:>5.1}->{:<6.1} {:>+12.2} {:>4}->{:<4} {:>4}->{:<4} {:>9}",
            p.process,
            p.pids.len(),
            p.rss_kib.start / 1024.0,
            p.rss_kib.end / 1024.0,
            p.rss_kib.slope_per_hour / 1024.0,
            p.fds.start,
            p.fds.end,
            p.threads.start,
            p.threads.end,
            p.samples
        );
    }
    println!(
        "domain files {} -> {} (max {})",
        t.domain_files.start, t.domain_files.end, t.domain_files.max
    );
    println!(
        "frames captured {}, weights published {} and swapped {}; {} and {}",
        r.stack.frames_captured,
        r.stack.weights.published,
        r.stack.weights.swapped,
        r.resources_csv.display(),
        r.plot.display()
    );
    if r.passed {
        println!("nothing grew after the warm-up");
    } else {
        for g in &r.grew {
            println!("grew: {g}");
        }
    }
}

/// Four panels over time: resident memory, descriptors and threads per process, the
/// domain's files; the warm-up's end marked.
fn write_plot(samples: &[Sample], warmup_s: f64, path: &Path) -> anyhow::Result<()> {
    let mut names: Vec<&str> = Vec::new();
    for s in samples {
        if !names.contains(&s.process.as_str()) {
            names.push(&s.process);
        }
    }
    let end = samples.last().map_or(1.0, |s| s.t_s).max(1.0);
    // Minutes on the axis beyond ten of them.
    let (scale, unit) = if end > 600.0 {
        (60.0, "min")
    } else {
        (1.0, "s")
    };
    type Pick = fn(&Sample) -> f64;
    let panels: [(&str, Pick, bool); 4] = [
        ("resident memory (MiB)", |s| s.rss_kib as f64 / 1024.0, true),
        ("open file descriptors", |s| s.fds as f64, true),
        ("threads", |s| s.threads as f64, true),
        (
            "the domain's shared-memory files",
            |s| s.domain_files as f64,
            false,
        ),
    ];
    write_png(path, (WIDTH * 2, HEIGHT * 2), |root| {
        for (area, (desc, pick, per_process)) in root.split_evenly((2, 2)).iter().zip(panels) {
            let shown: Vec<&str> = if per_process {
                names.clone()
            } else {
                vec!["supervisor"]
            };
            let hi = samples
                .iter()
                .filter(|s| shown.contains(&s.process.as_str()))
                .map(pick)
                .fold(1.0, f64::max)
                * 1.1;
            let mut chart = ChartBuilder::on(area)
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .build_cartesian_2d(0f64..end / scale, 0f64..hi)
                .map_err(|e| anyhow!("{e}"))?;
            chart
                .configure_mesh()
                .x_desc(format!("time ({unit})"))
                .y_desc(desc)
                .draw()
                .map_err(|e| anyhow!("{e}"))?;
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(warmup_s / scale, 0.0), (warmup_s / scale, hi)],
                    RGBColor(90, 90, 90).stroke_width(2),
                )))
                .map_err(|e| anyhow!("{e}"))?;
            for (i, name) in shown.iter().enumerate() {
                let c = Palette99::pick(i).to_rgba();
                let points: Vec<(f64, f64)> = samples
                    .iter()
                    .filter(|s| s.process == *name)
                    .map(|s| (s.t_s / scale, pick(s)))
                    .collect();
                let label = if per_process { *name } else { "files" };
                chart
                    .draw_series(LineSeries::new(points, c.stroke_width(2)))
                    .map_err(|e| anyhow!("{e}"))?
                    .label(label)
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                    });
            }
            legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(process: &str, rss: impl Fn(f64) -> u64, fds: impl Fn(f64) -> u64) -> Vec<Sample> {
        (0..100)
            .map(|i| {
                let t = i as f64;
                Sample {
                    t_s: t,
                    process: process.into(),
                    pid: 7,
                    rss_kib: rss(t),
                    fds: fds(t),
                    threads: 4,
                    domain_files: 20,
                }
            })
            .collect()
    }

    #[test]
    fn a_buffer_that_fills_in_the_warmup_and_holds_is_no_growth() {
        let mut s = rows(
            "supervisor",
            |t| 50_000 + (t.min(20.0) * 1000.0) as u64,
            |_| 9,
        );
        // A file opened now and then is a spike, not a level.
        s[60].fds = 10;
        s[61].rss_kib += 3000;
        let t = trends(&s, 25.0).unwrap();
        assert_eq!(growth(&t, 1024.0), Vec::<String>::new(), "{t:?}");
        assert_eq!(t.processes[0].rss_kib.start, 70_000.0);
    }

    #[test]
    fn a_leak_a_descriptor_a_minute_and_a_restart_are_each_growth() {
        let mut s = rows(
            "learner",
            |t| 50_000 + (t * 100.0) as u64,
            |t| 9 + (t / 60.0) as u64,
        );
        for r in &mut s[80..] {
            r.pid = 8;
        }
        // The supervisor's rows carry the domain's files.
        s.extend(rows("supervisor", |_| 1, |_| 1));
        let t = trends(&s, 20.0).unwrap();
        let g = growth(&t, 1024.0);
        assert_eq!(g.len(), 3, "{g:?}");
        assert!(g[0].contains("restarted (pids [7, 8])"), "{g:?}");
        assert!(g[1].starts_with("learner: resident memory"), "{g:?}");
        assert!(g[2].contains("open descriptors 9 -> 10"), "{g:?}");
        // 100 KiB a second is 351.6 MiB an hour.
        let slope = t.processes[0].rss_kib.slope_per_hour / 1024.0;
        assert!((slope - 351.6).abs() < 0.1, "{slope}");
    }

    #[test]
    fn shared_memory_files_that_pile_up_are_growth() {
        let mut s = rows("supervisor", |_| 1, |_| 1);
        for r in &mut s {
            r.domain_files = 20 + (r.t_s / 30.0) as u64;
        }
        let g = growth(&trends(&s, 10.0).unwrap(), 1024.0);
        assert_eq!(g, vec!["the domain's files 20 -> 22".to_string()]);
    }

    #[test]
    fn the_csv_reads_back_and_a_bad_line_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.csv");
        std::fs::write(&path, format!("{HEADER}\n1.000,infer,12,300,9,4,20\n")).unwrap();
        let s = read_samples(&path).unwrap();
        assert_eq!(
            (s[0].process.as_str(), s[0].rss_kib, s[0].domain_files),
            ("infer", 300, 20)
        );
        std::fs::write(
            &path,
            format!("{HEADER}\n1.000,infer,12,300,9,4,20\n2,infer,x,1,1,1,1\n"),
        )
        .unwrap();
        let e = read_samples(&path).unwrap_err().to_string();
        assert!(e.contains("r.csv line 3: `2,infer,x,1,1,1,1`"), "{e}");
        std::fs::write(&path, "t,process\n").unwrap();
        assert!(
            read_samples(&path)
                .unwrap_err()
                .to_string()
                .contains("first line")
        );
    }

    #[test]
    fn too_short_a_soak_is_an_error() {
        let s = rows("supervisor", |_| 1, |_| 1);
        assert!(trends(&s, 98.0).is_err());
    }
}
