//! `gatelight run --scenario NAME|FILE`: flies a scenario's recording through the whole
//! stack once per run it names (the learner off, naive online fine-tuning, DER++ online,
//! ...), then scores each window of each run on the live frames (infer's trace) and on a
//! held-out set (the model in use at the window's end), and draws the curves.

pub mod config;
mod plot;
pub mod score;

use std::path::{Path, PathBuf};

use anyhow::Context;
use gatelight_dataset::collection::Dataset;
use gatelight_dataset::sequence::Sequence;
use gatelight_learning::data::SampleSet;
use serde::Serialize;

pub use config::{Scenario, Variant};
use score::{Remembered, Window};

use crate::common::render_cache::cached_render;
use crate::common::trace::read_trace;
use crate::supervisor::{self, Pipeline, Restart, RunSpec, RunSummary, StageConfig};
use gatelight_learning::config::write_loss_weights;

/// The starting weights of the built-in scenarios: the Offline recipe at 100 % light only.
const WEIGHTS_100: &[u8] =
    include_bytes!("../../../../models/pencilnet-synth-night-100.safetensors");

#[derive(Debug, Clone, Serialize)]
pub struct VariantResult {
    pub variant: Variant,
    pub windows: Vec<Window>,
    /// The last window's figures: where each run ends.
    pub final_live_ap: Option<f64>,
    pub final_remembered_ap: Option<f64>,
    /// Mean over the windows with gates.
    pub mean_live_ap: Option<f64>,
    /// Frames infer skipped, and those next to a swap.
    pub infer_skipped: score::Skipped,
    pub stack: RunSummary,
}

#[derive(Debug, Clone, Serialize)]
pub struct ScenarioSummary {
    pub scenario: Scenario,
    pub recording: PathBuf,
    pub held_out: PathBuf,
    pub held_out_samples: usize,
    pub memory: PathBuf,
    pub runs: Vec<VariantResult>,
    pub plot: PathBuf,
}

/// Renders (once, then cached by their settings) the recording, the held-out set and
/// the memory set.
fn recordings(s: &Scenario, cache: &Path) -> anyhow::Result<[PathBuf; 3]> {
    Ok([
        cached_render(cache, "scenario", &s.live_synth())?,
        cached_render(cache, "held-out", &s.set_synth(&s.held_out))?,
        cached_render(cache, "memory", &s.set_synth(&s.memory))?,
    ])
}

/// The shipped pipeline, with infer tracing each frame and (unless frozen) the learner.
pub fn pipeline_for(
    variant: Variant,
    scenario: &Scenario,
    trace: &Path,
    published: &Path,
    memory: &Path,
    loss_file: Option<&Path>,
) -> Pipeline {
    let mut p = Pipeline::shipped();
    for st in &mut p.stages {
        if st.name == "infer" {
            st.args
                .extend(["--trace".into(), trace.display().to_string()]);
        }
        if st.name == "camera" && variant.drifts() {
            st.args.extend(scenario.vio_drift.camera_args());
        }
    }
    let method = match variant {
        Variant::Frozen => return p,
        Variant::Naive => "naive",
        Variant::Er => "er",
        Variant::Derpp | Variant::DerppMap | Variant::DerppSurvey => "derpp",
    };
    let mut args: Vec<String> = [
        "--recording",
        "{recording}",
        "--weights",
        "{weights}",
        "--method",
        method,
        "--keep-published",
    ]
    .map(String::from)
    .to_vec();
    args.push(published.display().to_string());
    args.extend(["--memory-from".into(), memory.display().to_string()]);
    if variant == Variant::DerppMap {
        args.extend(["--labels".into(), "map".into()]);
    }
    args.extend(scenario.learner.args.iter().cloned());
    if let Some(f) = loss_file {
        args.extend(["--loss-from".into(), f.display().to_string()]);
    }
    let learner = StageConfig {
        name: "learner".into(),
        args,
        restart: Restart::OnFailure,
        max_restarts: 3,
        window_s: 60,
        backoff_ms: 100,
        backoff_max_ms: 5000,
        cpus: Vec::new(),
        realtime_priority: None,
        nice: scenario.learner.nice,
        sched_idle: false,
        // Training steps are long pieces of work (the soak pipeline's reason).
        heartbeat_timeout_ms: Some(10_000),
    };
    // Before the camera, so that its first frame finds the learner subscribed.
    let at = p
        .stages
        .iter()
        .position(|s| s.name == "camera")
        .unwrap_or(p.stages.len());
    p.stages.insert(at, learner);
    p
}

pub struct ScenarioRun<'a> {
    pub scenario: &'a Scenario,
    /// Where relative paths of the scenario file start.
    pub base: Option<&'a Path>,
    pub cache: &'a Path,
    pub out: &'a Path,
    pub domain_prefix: &'a str,
}

impl ScenarioRun<'_> {
    pub fn run(&self) -> anyhow::Result<ScenarioSummary> {
        let s = self.scenario;
        std::fs::create_dir_all(self.out)
            .with_context(|| format!("creating {}", self.out.display()))?;
        let weights = match &s.weights {
            Some(w) => self.base.map_or_else(|| w.clone(), |b| b.join(w)),
            None => {
                let w = self.out.join("start-weights.safetensors");
                gatelight_dataset::sequence::write_atomic(&w, WEIGHTS_100)
                    .with_context(|| format!("writing {}", w.display()))?;
                w
            }
        };
        let [live, held, memory] = recordings(s, self.cache)?;
        let live_seq =
            Sequence::open(&live).with_context(|| format!("opening {}", live.display()))?;
        let held_set = load_all(&held)?;
        let held_samples = held_set.len();
        let spec = gatelight_network::spec::PencilNetConfig::default().grid;
        let mut results = Vec::new();
        for &variant in &s.runs {
            let dir = self.out.join(variant.key());
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let trace = dir.join("trace.csv");
            let published = dir.join("published");
            let loss_file = match &s.learner.loss {
                Some(loss) => {
                    let path = dir.join("learner-loss.toml");
                    write_loss_weights(&path, loss)?;
                    Some(path)
                }
                None => None,
            };
            let pipeline = pipeline_for(
                variant,
                s,
                &trace,
                &published,
                &memory,
                loss_file.as_deref(),
            );
            tracing::info!(
                "scenario {}: run {} ({} s)",
                s.name,
                variant.key(),
                s.recording.duration_s
            );
            let stack = supervisor::run(
                &pipeline,
                &RunSpec {
                    domain: format!("{}-{}", self.domain_prefix, variant.key()),
                    recording: live.clone(),
                    weights: weights.clone(),
                    state: dir.clone(),
                    duration: None,
                    resources: None,
                },
            )?;
            if crate::common::signals::terminated() {
                anyhow::bail!("interrupted");
            }
            let rows = read_trace(&trace)?;
            let mut windows =
                score::live_windows(&rows, &live_seq, &spec, s.window_s, s.recording.duration_s)?;
            let published = (variant != Variant::Frozen).then_some(published.as_path());
            let mut remembered = Remembered::new(held_set.clone(), &weights, published);
            for w in &mut windows {
                w.remembered_ap = Some(remembered.ap(w.model_version)?);
            }
            let with_gates: Vec<f64> = windows.iter().filter_map(|w| w.live_ap).collect();
            let result = VariantResult {
                variant,
                final_live_ap: windows.last().and_then(|w| w.live_ap),
                final_remembered_ap: windows.last().and_then(|w| w.remembered_ap),
                mean_live_ap: (!with_gates.is_empty())
                    .then(|| with_gates.iter().sum::<f64>() / with_gates.len() as f64),
                infer_skipped: score::skipped(&rows),
                windows,
                stack,
            };
            write_json(&dir.join("summary.json"), &result)?;
            results.push(result);
        }
        let plot = self.out.join(format!("{}.png", s.name));
        let steps: Vec<(f64, f64)> = s
            .recording
            .light_steps
            .iter()
            .map(|l| (l.from_s, l.percent))
            .collect();
        plot::write(
            &results,
            &steps,
            s.recording.duration_s,
            &format!("{}: light {}", s.name, light_story(&steps)),
            &plot,
        )?;
        let summary = ScenarioSummary {
            scenario: s.clone(),
            recording: live,
            held_out: held,
            held_out_samples: held_samples,
            memory,
            runs: results,
            plot,
        };
        write_json(&self.out.join("scenario.json"), &summary)?;
        Ok(summary)
    }
}

fn light_story(steps: &[(f64, f64)]) -> String {
    steps
        .iter()
        .map(|(_, p)| format!("{p:.0}"))
        .collect::<Vec<_>>()
        .join(" -> ")
        + " %"
}

fn load_all(dir: &Path) -> anyhow::Result<SampleSet> {
    let ds = Dataset::open(dir).with_context(|| format!("opening {}", dir.display()))?;
    let refs = ds.all_frames();
    let mut skipped = Vec::new();
    let set = SampleSet::load(
        &ds,
        &refs,
        gatelight_network::spec::PencilNetConfig::default().grid,
        &mut skipped,
    );
    for issue in &skipped {
        tracing::warn!("held-out set: skipped {issue}");
    }
    Ok(set)
}

pub fn write_json(path: &Path, value: &impl Serialize) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    gatelight_dataset::sequence::write_atomic(path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// The table printed at the end: one row per window, live / remembered AP of each run.
pub fn print_table(s: &ScenarioSummary) {
    print!("{:>9} {:>7}", "window s", "light");
    for r in &s.runs {
        print!(" {:>17}", format!("{} live/held", r.variant.key()));
    }
    println!();
    let n = s.runs.first().map_or(0, |r| r.windows.len());
    let f = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.3}"));
    for i in 0..n {
        let w = &s.runs[0].windows[i];
        print!(
            "{:>9} {:>6.0}%",
            format!("{:.0}-{:.0}", w.start_s, w.end_s),
            w.light_percent
        );
        for r in &s.runs {
            let w = &r.windows[i];
            print!(
                " {:>17}",
                format!("{} / {}", f(w.live_ap), f(w.remembered_ap))
            );
        }
        println!();
    }
    for r in &s.runs {
        let st = &r.stack;
        println!(
            "{:<7} final live AP {}, remembered AP {}, mean live AP {}; weights {} published, {} swapped, {} rejected; infer p99 {:.0} µs steady, {:.0} µs during swaps ({} frames); {} frames captured, {} skipped by infer ({} next to a swap)",
            r.variant.key(),
            f(r.final_live_ap),
            f(r.final_remembered_ap),
            f(r.mean_live_ap),
            st.weights.published,
            st.weights.swapped,
            st.weights.rejected,
            st.infer_latency_us.steady.p99,
            st.infer_latency_us.during_swap.p99,
            st.infer_latency_us.swap_frames,
            st.frames_captured,
            r.infer_skipped.total,
            r.infer_skipped.at_swaps,
        );
    }
    println!("plot: {}", s.plot.display());
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args_of<'p>(p: &'p Pipeline, stage: &str) -> &'p [String] {
        p.stages
            .iter()
            .find(|s| s.name == stage)
            .map_or(&[][..], |s| &s.args[..])
    }

    #[test]
    fn the_runs_without_motion_capture_drift_and_label_as_named() {
        let (s, _) = Scenario::load("lights-down").unwrap();
        let (t, p, m) = (Path::new("t"), Path::new("p"), Path::new("m"));
        let has = |args: &[String], pair: [&str; 2]| args.windows(2).any(|w| w == pair);
        for v in [Variant::Frozen, Variant::Naive, Variant::Derpp] {
            let pl = pipeline_for(v, &s, t, p, m, None);
            assert!(
                !args_of(&pl, "camera")
                    .iter()
                    .any(|a| a.starts_with("--vio")),
                "{v:?}"
            );
            assert!(!has(args_of(&pl, "learner"), ["--labels", "map"]), "{v:?}");
        }
        let map = pipeline_for(Variant::DerppMap, &s, t, p, m, None);
        let survey = pipeline_for(Variant::DerppSurvey, &s, t, p, m, None);
        for pl in [&map, &survey] {
            assert!(has(args_of(pl, "camera"), ["--vio-drift-seed", "24"]));
            assert!(has(args_of(pl, "learner"), ["--method", "derpp"]));
        }
        assert!(has(args_of(&map, "learner"), ["--labels", "map"]));
        assert!(!has(args_of(&survey, "learner"), ["--labels", "map"]));
        // The learner runs below the chain, at the scenario's niceness.
        let learner = map.stages.iter().find(|st| st.name == "learner").unwrap();
        assert_eq!(learner.nice, Some(10));
        // The camera stage takes the arguments the scenario gives it.
        #[derive(clap::Parser)]
        struct Camera {
            #[command(flatten)]
            args: crate::stages::camera::CameraArgs,
        }
        let mut argv = vec!["camera".to_string(), "--recording".into(), "r".into()];
        argv.extend(s.vio_drift.camera_args());
        let drift = <Camera as clap::Parser>::try_parse_from(argv).map(|c| c.args.drift);
        assert!(
            matches!(drift.as_ref().map(|d| d.vio_drift_seed), Ok(Some(24))),
            "{drift:?}"
        );
    }
}
