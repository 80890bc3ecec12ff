//! The study: a profile (data, schedule, seeds, method parameters), orders of tasks, one
//! result file per (order, method, seed) run, and the figures aggregated over seeds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use gatelight_dataset::collection::SplitFractions;
use gatelight_dataset::synth::{self, PAPER_LEVELS, SynthConfig};
use gatelight_network::spec::PencilNetConfig;
use serde::{Deserialize, Serialize};

use crate::error_matrix::{Better, average_errors, forgetting, learning_error, mean_std};
use crate::methods::{MethodKind, MethodParams};
use crate::metrics::Metrics;
use crate::protocol::SequenceResult;
use crate::train::TrainConfig;

#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    #[error("profile {origin}: {message}")]
    Profile { origin: String, message: String },
    #[error("`{0}` is not an order: b2d, d2b or levels joined by dashes (e.g. 100-50-10)")]
    Order(String),
    #[error("{path}: {message}")]
    RunFile { path: PathBuf, message: String },
    #[error("profile `{0}` is neither ci, lite, paper nor a readable TOML file")]
    UnknownProfile(String),
    #[error("{path}: {source}", path = path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "{dir} was started with profile `{started}`, not `{given}`: use that profile or a new folder",
        dir = dir.display()
    )]
    OtherProfile {
        dir: PathBuf,
        started: String,
        given: String,
    },
    #[error(
        "{dir} holds another rendering than this profile's; remove it or use a new folder",
        dir = .0.display()
    )]
    OtherData(PathBuf),
    #[error("rendering into {dir}: {message}", dir = dir.display())]
    Render { dir: PathBuf, message: String },
}

/// The profiles shipped in config/experiment/, by name.
pub const SHIPPED_PROFILES: [(&str, &str); 3] = [
    ("ci", include_str!("../../config/experiment/ci.toml")),
    ("lite", include_str!("../../config/experiment/lite.toml")),
    ("paper", include_str!("../../config/experiment/paper.toml")),
];

/// The profile `name` refers to: a shipped one or a TOML file.
pub fn load_profile(name: &str) -> Result<Profile, StudyError> {
    let text = match SHIPPED_PROFILES.iter().find(|(n, _)| *n == name) {
        Some((_, t)) => t.to_string(),
        None => std::fs::read_to_string(name)
            .map_err(|_| StudyError::UnknownProfile(name.to_string()))?,
    };
    Profile::parse(&text, name)
}

/// A study folder: the profile it was started with (`profile.toml`), one result file per
/// run (`runs/`), and the rendered data unless the study was given other data. A
/// re-run finds what is finished; a folder started with another profile is refused.
#[derive(Debug, Clone)]
pub struct StudyFolder {
    pub dir: PathBuf,
    pub profile: Profile,
}

/// The profile a study folder was started with.
pub const PROFILE_FILE: &str = "profile.toml";
/// Beside rendered data: the synthetic-data settings it was rendered with.
pub const DATA_MARKER: &str = "synth-config.json";

impl StudyFolder {
    /// Opens or starts the folder `dir` for `profile` (given as `given`, for the message).
    pub fn open(dir: &Path, profile: Profile, given: &str) -> Result<Self, StudyError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| StudyError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let stored = dir.join(PROFILE_FILE);
        if stored.exists() {
            let text = std::fs::read_to_string(&stored).map_err(io(&stored))?;
            let old = Profile::parse(&text, &stored.display().to_string())?;
            if old != profile {
                return Err(StudyError::OtherProfile {
                    dir: dir.to_path_buf(),
                    started: old.name,
                    given: given.to_string(),
                });
            }
        } else {
            let text = toml::to_string_pretty(&profile).map_err(|e| StudyError::Profile {
                origin: given.to_string(),
                message: e.to_string(),
            })?;
            gatelight_dataset::sequence::write_atomic(&stored, text.as_bytes())
                .map_err(io(&stored))?;
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            profile,
        })
    }

    /// Whether `key`'s run has a readable result file. A damaged one counts as not run
    /// (it is run again), and says so.
    pub fn finished(&self, key: &RunKey) -> bool {
        is_finished(&key.path(&self.dir), RunFile::read)
    }
}

/// Whether `path` holds a result file that `read` accepts; a damaged one counts as not
/// there (the work is done again) and says so.
pub fn is_finished<T>(path: &Path, read: fn(&Path) -> Result<T, StudyError>) -> bool {
    match read(path) {
        Ok(_) => true,
        Err(e) if path.exists() => {
            tracing::warn!("{e}; doing it again");
            false
        }
        Err(_) => false,
    }
}

/// What a study's data folder was rendered with: the renderer's version and settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct DataMarker {
    renderer_version: u32,
    synth: SynthConfig,
}

/// Renders `config`'s dataset into `dir` unless it holds that rendering already
/// (`DATA_MARKER`: the same renderer version and settings); another rendering there is
/// refused. `on_frame` runs per frame.
pub fn render_once(
    config: &SynthConfig,
    dir: &Path,
    on_frame: &(dyn Fn() + Sync),
) -> Result<(), StudyError> {
    let marker = dir.join(DATA_MARKER);
    let io = |source| StudyError::Io {
        path: marker.clone(),
        source,
    };
    let other_renderer = |detail: String| StudyError::RunFile {
        path: marker.clone(),
        message: format!(
            "{detail}: the data was rendered by another gatelight (renderer version {} now); remove the data or use a new study folder",
            synth::RENDERER_VERSION
        ),
    };
    if marker.exists() {
        let text = std::fs::read_to_string(&marker).map_err(io)?;
        let old: DataMarker = serde_json::from_str(&text)
            .map_err(|e| other_renderer(format!("not this renderer's settings ({e})")))?;
        if old.renderer_version != synth::RENDERER_VERSION {
            return Err(other_renderer(format!(
                "renderer version {}",
                old.renderer_version
            )));
        }
        if &old.synth == config {
            return Ok(());
        }
        return Err(StudyError::OtherData(dir.to_path_buf()));
    }
    let render = |message: String| StudyError::Render {
        dir: dir.to_path_buf(),
        message,
    };
    config.validate().map_err(|e| render(e.to_string()))?;
    synth::render_dataset(config, dir, on_frame).map_err(|e| render(e.to_string()))?;
    let written = DataMarker {
        renderer_version: synth::RENDERER_VERSION,
        synth: config.clone(),
    };
    let text = serde_json::to_string_pretty(&written).map_err(|e| render(e.to_string()))?;
    gatelight_dataset::sequence::write_atomic(&marker, text.as_bytes()).map_err(io)?;
    Ok(())
}

/// The rendered synthetic dataset of a profile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataProfile {
    /// Frames over all levels (the paper: 6,760).
    pub samples: usize,
    pub seed: u64,
}

/// Everything a study's runs share.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    pub name: String,
    pub description: String,
    pub seeds: usize,
    pub data: DataProfile,
    pub split_seed: u64,
    pub split: SplitFractions,
    /// Batch-norm momentum in Keras's convention (the authors': 0.997).
    pub bn_momentum: f64,
    pub train: TrainConfig,
    #[serde(default)]
    pub methods: MethodParams,
}

impl Profile {
    /// Parses and checks a profile; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, StudyError> {
        let err = |message: String| StudyError::Profile {
            origin: origin.to_string(),
            message,
        };
        let p: Profile = toml::from_str(text).map_err(|e| err(e.to_string()))?;
        if p.seeds == 0 {
            return Err(err("`seeds` must be at least 1".into()));
        }
        if !(0.0..1.0).contains(&p.bn_momentum) {
            return Err(err(format!(
                "`bn_momentum` {} is outside [0, 1)",
                p.bn_momentum
            )));
        }
        if p.train.batch_size == 0 || p.train.max_epochs == 0 {
            return Err(err(
                "`train.batch_size` and `train.max_epochs` must be positive".into(),
            ));
        }
        if let Some(b) = p.methods.featkd_blocks.iter().find(|&&b| b >= 6) {
            return Err(err(format!(
                "`methods.featkd_blocks` names block {b}; PencilNet has blocks 0 to 5"
            )));
        }
        let levels = PAPER_LEVELS.len();
        if p.data.samples < levels * 4 {
            return Err(err(format!(
                "`data.samples` {} leaves fewer than 4 frames per level",
                p.data.samples
            )));
        }
        Ok(p)
    }

    pub fn synth_config(&self) -> SynthConfig {
        SynthConfig {
            samples: self.data.samples,
            levels: PAPER_LEVELS.to_vec(),
            seed: self.data.seed,
            ..SynthConfig::default()
        }
    }

    pub fn model_config(&self) -> PencilNetConfig {
        PencilNetConfig {
            bn_momentum: 1.0 - self.bn_momentum,
            ..PencilNetConfig::default()
        }
    }
}

/// An order of tasks.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Order {
    pub name: String,
    /// Levels in percent, times 1000 (so that an order is `Eq`).
    milli: Vec<u64>,
}

impl Order {
    pub fn bright_to_dark() -> Self {
        Self::new("b2d", &PAPER_LEVELS)
    }

    pub fn dark_to_bright() -> Self {
        let mut l = PAPER_LEVELS.to_vec();
        l.reverse();
        Self::new("d2b", &l)
    }

    fn new(name: &str, levels: &[f64]) -> Self {
        Self {
            name: name.into(),
            milli: levels.iter().map(|l| (l * 1000.0).round() as u64).collect(),
        }
    }

    pub fn levels(&self) -> Vec<f64> {
        self.milli.iter().map(|&m| m as f64 / 1000.0).collect()
    }

    /// The name Offline's runs go under: the set of levels, not their order.
    pub fn joint_name(&self) -> String {
        let mut m = self.milli.clone();
        m.sort_unstable();
        let mut paper: Vec<u64> = PAPER_LEVELS.iter().map(|l| (l * 1000.0) as u64).collect();
        paper.sort_unstable();
        if m == paper {
            "joint".into()
        } else {
            let names: Vec<String> = m.iter().map(|&v| fmt_level(v as f64 / 1000.0)).collect();
            format!("joint-{}", names.join("-"))
        }
    }

    /// The paper's name of the order.
    pub fn label(&self) -> String {
        match self.name.as_str() {
            "b2d" => "Bright-to-Dark".into(),
            "d2b" => "Dark-to-Bright".into(),
            other => other.into(),
        }
    }
}

fn fmt_level(l: f64) -> String {
    if l.fract() == 0.0 {
        format!("{l:.0}")
    } else {
        format!("{l}")
    }
}

impl std::str::FromStr for Order {
    type Err = StudyError;
    fn from_str(s: &str) -> Result<Self, StudyError> {
        match s {
            "b2d" => Ok(Self::bright_to_dark()),
            "d2b" => Ok(Self::dark_to_bright()),
            _ => {
                let levels: Vec<f64> = s
                    .split('-')
                    .map(|p| p.parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|_| StudyError::Order(s.into()))?;
                let mut sorted = levels.clone();
                sorted.sort_by(f64::total_cmp);
                sorted.dedup();
                if levels.is_empty()
                    || sorted.len() != levels.len()
                    || levels.iter().any(|l| !(*l > 0.0 && *l <= 100.0))
                {
                    return Err(StudyError::Order(s.into()));
                }
                Ok(Self::new(s, &levels))
            }
        }
    }
}

/// One run of the study.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RunKey {
    pub order: Order,
    pub method: MethodKind,
    pub seed: u64,
}

impl RunKey {
    /// The run's file under the study folder. Offline learns the tasks jointly, so its
    /// run does not depend on the order and both orders share it.
    pub fn path(&self, study: &Path) -> PathBuf {
        let order = if self.method == MethodKind::Offline {
            self.order.joint_name()
        } else {
            self.order.name.clone()
        };
        study
            .join("runs")
            .join(format!("{order}-{}-seed{}.json", self.method, self.seed))
    }

    /// Where the unfinished run keeps its state after each task (`partial/`, beside
    /// `runs/`), so that a stopped study goes on from the task after it.
    pub fn checkpoint_path(&self, study: &Path) -> PathBuf {
        let run = self.path(study);
        let stem = run.file_stem().unwrap_or_default().to_string_lossy();
        study.join("partial").join(format!("{stem}.safetensors"))
    }
}

/// What a run file holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunFile {
    pub tool: String,
    pub profile: String,
    pub order: String,
    pub result: SequenceResult,
}

impl RunFile {
    /// Writes it atomically, so that a killed run leaves no half-written result.
    pub fn write(&self, path: &Path) -> Result<(), StudyError> {
        write_json(path, self)
    }

    pub fn read(path: &Path) -> Result<Self, StudyError> {
        read_json(path)
    }
}

/// `value` as pretty JSON at `path`, its folder made, written atomically (a unique
/// temporary file, synced, then renamed).
fn write_json(path: &Path, value: &impl Serialize) -> Result<(), StudyError> {
    let err = |message: String| StudyError::RunFile {
        path: path.to_path_buf(),
        message,
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
    }
    let text = serde_json::to_string_pretty(value).map_err(|e| err(e.to_string()))?;
    gatelight_dataset::sequence::write_atomic(path, text.as_bytes()).map_err(|e| err(e.to_string()))
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, StudyError> {
    let err = |message: String| StudyError::RunFile {
        path: path.to_path_buf(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    serde_json::from_str(&text).map_err(|e| err(e.to_string()))
}

/// One row of the transfer experiment: the detector trained on `level` alone.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TransferKey {
    pub level: f64,
    pub seed: u64,
}

impl TransferKey {
    /// The row's file under the study folder's `rows` folder.
    pub fn path(&self, study: &Path, rows: &str) -> PathBuf {
        study.join(rows).join(format!(
            "train-{:03}-seed{}.json",
            self.level.round() as u32,
            self.seed
        ))
    }
}

/// What a transfer row's file holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransferFile {
    pub tool: String,
    pub profile: String,
    pub row: crate::protocol::TransferRow,
}

impl TransferFile {
    /// Writes it atomically, as a run file.
    pub fn write(&self, path: &Path) -> Result<(), StudyError> {
        write_json(path, self)
    }

    pub fn read(path: &Path) -> Result<Self, StudyError> {
        read_json(path)
    }
}

/// The transfer matrix over seeds: `ap[i][j]` and `e_d_m[i][j]` are the means of the
/// detector trained on `levels[i]`, judged on `levels[j]`'s test set.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TransferMatrix {
    pub profile: String,
    pub levels: Vec<f64>,
    pub seeds: Vec<u64>,
    pub ap: Vec<Vec<MeanStd>>,
    #[serde(rename = "E_d_m")]
    pub e_d_m: Vec<Vec<MeanStd>>,
}

impl TransferMatrix {
    /// The matrix of `rows` over the levels they were trained on (in `levels`' order);
    /// a level with no row, or a row that was not judged on a level, is an error.
    pub fn of(
        profile: &str,
        levels: &[f64],
        rows: &[crate::protocol::TransferRow],
    ) -> Result<Self, String> {
        let mut seeds: Vec<u64> = rows.iter().map(|r| r.seed).collect();
        seeds.sort_unstable();
        seeds.dedup();
        let cell =
            |from: f64, to: f64, pick: &dyn Fn(&Metrics) -> f64| -> Result<MeanStd, String> {
                let values: Vec<f64> = rows
                    .iter()
                    .filter(|r| r.train_level == from)
                    .map(|r| {
                        r.levels
                            .iter()
                            .position(|l| *l == to)
                            .map(|j| pick(&r.metrics[j]))
                            .ok_or_else(|| {
                                format!("the row trained on {from} % was not judged on {to} %")
                            })
                    })
                    .collect::<Result<_, _>>()?;
                summary(&values).ok_or_else(|| format!("no detector trained on {from} %"))
            };
        let table = |pick: &dyn Fn(&Metrics) -> f64| -> Result<Vec<Vec<MeanStd>>, String> {
            levels
                .iter()
                .map(|&from| levels.iter().map(|&to| cell(from, to, pick)).collect())
                .collect()
        };
        Ok(Self {
            profile: profile.to_string(),
            levels: levels.to_vec(),
            seeds,
            ap: table(&|m| m.ap)?,
            e_d_m: table(&|m| m.e_d_m)?,
        })
    }

    /// The share of its own level's AP that the detector trained on `from` keeps on `to`.
    pub fn retention(&self, from: f64, to: f64) -> Option<f64> {
        let i = self.levels.iter().position(|l| *l == from)?;
        let j = self.levels.iter().position(|l| *l == to)?;
        let own = self.ap[i][i].mean;
        (own > 0.0).then(|| self.ap[i][j].mean / own)
    }
}

/// The figures of the study, their keys in results.json and whether lower is better.
pub const FIGURES: [(&str, Better); 8] = [
    ("E_c_px", Better::Lower),
    ("E_d_m", Better::Lower),
    ("E_theta_rad", Better::Lower),
    ("E_c_cells", Better::Lower),
    ("E_d_cells", Better::Lower),
    ("E_theta_cells", Better::Lower),
    ("AP", Better::Higher),
    ("AP_centre", Better::Higher),
];

pub fn figure(m: &Metrics, key: &str) -> f64 {
    match key {
        "E_c_px" => m.e_c_px,
        "E_d_m" => m.e_d_m,
        "E_theta_rad" => m.e_theta_rad,
        "E_c_cells" => m.e_c_cells,
        "E_d_cells" => m.e_d_cells,
        "E_theta_cells" => m.e_theta_cells,
        "AP" => m.ap,
        "AP_centre" => m.ap_centre,
        _ => f64::NAN,
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
}

fn summary(values: &[f64]) -> Option<MeanStd> {
    mean_std(values).map(|(mean, std)| MeanStd { mean, std })
}

/// One seed's matrices, figure by figure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeedMatrices {
    pub seed: u64,
    pub matrices: BTreeMap<String, Vec<Vec<f64>>>,
    #[serde(rename = "final")]
    pub final_metrics: Metrics,
    pub seconds: f64,
}

/// One method in one order, over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodResults {
    pub method: MethodKind,
    pub label: String,
    #[serde(rename = "final")]
    pub final_figures: BTreeMap<String, MeanStd>,
    /// Absent for Offline (no sequence).
    #[serde(rename = "LE")]
    pub le: BTreeMap<String, MeanStd>,
    #[serde(rename = "FM")]
    pub fm: BTreeMap<String, MeanStd>,
    /// Mean over seeds of `AE_i`, task by task. Offline, which learns every task at once,
    /// has its final figure at every step (a flat line, as in the paper's figures).
    #[serde(rename = "AE")]
    pub ae: BTreeMap<String, Vec<f64>>,
    pub seeds: Vec<SeedMatrices>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OrderResults {
    pub order: String,
    pub label: String,
    pub levels: Vec<f64>,
    pub methods: Vec<MethodResults>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudyResults {
    pub profile: String,
    pub orders: Vec<OrderResults>,
}

/// Aggregates finished runs: every order, every method that has runs in it.
pub fn aggregate(profile: &str, orders: &[Order], runs: &[RunFile]) -> StudyResults {
    let mut out = Vec::new();
    for order in orders {
        let levels = order.levels();
        let mut methods = Vec::new();
        for method in MethodKind::ALL {
            let mut mine: Vec<&SequenceResult> = runs
                .iter()
                .filter(|f| f.result.method == method)
                .filter(|f| method == MethodKind::Offline || f.order == order.name)
                .map(|f| &f.result)
                .filter(|r| same_levels(r, &levels, method))
                .collect();
            mine.sort_by_key(|r| r.seed);
            if !mine.is_empty() {
                methods.push(method_results(method, &mine, &levels));
            }
        }
        out.push(OrderResults {
            order: order.name.clone(),
            label: order.label(),
            levels,
            methods,
        });
    }
    StudyResults {
        profile: profile.into(),
        orders: out,
    }
}

fn same_levels(r: &SequenceResult, levels: &[f64], method: MethodKind) -> bool {
    if method == MethodKind::Offline {
        let mut a = r.levels.clone();
        let mut b = levels.to_vec();
        a.sort_by(f64::total_cmp);
        b.sort_by(f64::total_cmp);
        a == b
    } else {
        r.levels == levels
    }
}

fn method_results(method: MethodKind, runs: &[&SequenceResult], levels: &[f64]) -> MethodResults {
    let (mut final_figures, mut le, mut fm, mut ae) = (
        BTreeMap::new(),
        BTreeMap::new(),
        BTreeMap::new(),
        BTreeMap::new(),
    );
    let mut seeds = Vec::new();
    for r in runs {
        let mut matrices = BTreeMap::new();
        for (key, _) in FIGURES {
            // Offline's columns follow its own level order; put them in this order's.
            let cols: Vec<usize> = levels
                .iter()
                .map(|l| r.levels.iter().position(|x| x == l).unwrap_or(0))
                .collect();
            let m: Vec<Vec<f64>> = r
                .matrix
                .iter()
                .map(|row| cols.iter().map(|&c| figure(&row[c], key)).collect())
                .collect();
            matrices.insert(key.to_string(), m);
        }
        seeds.push(SeedMatrices {
            seed: r.seed,
            matrices,
            final_metrics: r.final_metrics,
            seconds: r.seconds,
        });
    }
    for (key, better) in FIGURES {
        let finals: Vec<f64> = runs.iter().map(|r| figure(&r.final_metrics, key)).collect();
        if let Some(s) = summary(&finals) {
            final_figures.insert(key.to_string(), s);
        }
        if method == MethodKind::Offline {
            let mean = final_figures.get(key).map_or(f64::NAN, |s| s.mean);
            ae.insert(key.to_string(), vec![mean; levels.len()]);
            continue;
        }
        let per_seed: Vec<&Vec<Vec<f64>>> = seeds.iter().map(|s| &s.matrices[key]).collect();
        let les: Vec<f64> = per_seed.iter().filter_map(|m| learning_error(m)).collect();
        let fms: Vec<f64> = per_seed
            .iter()
            .filter_map(|m| forgetting(m, better))
            .collect();
        if let Some(s) = summary(&les) {
            le.insert(key.to_string(), s);
        }
        if let Some(s) = summary(&fms) {
            fm.insert(key.to_string(), s);
        }
        let aes: Vec<Vec<f64>> = per_seed.iter().map(|m| average_errors(m)).collect();
        let steps = aes.iter().map(|a| a.len()).min().unwrap_or(0);
        ae.insert(
            key.to_string(),
            (0..steps)
                .map(|i| aes.iter().map(|a| a[i]).sum::<f64>() / aes.len() as f64)
                .collect(),
        );
    }
    MethodResults {
        method,
        label: method.label().into(),
        final_figures,
        le,
        fm,
        ae,
        seeds,
    }
}

/// The paper's figures (its tables, on real data, 5 seeds; docs/STUDY.md): final E_c, E_d, E_theta (the
/// authors' cell-averaged units) and AP.
pub fn paper_final(order: &str, method: MethodKind) -> Option<[f64; 4]> {
    use MethodKind::*;
    let b2d = match method {
        Offline => [0.022, 0.050, 0.025, 0.79],
        Naive => [0.055, 0.184, 0.081, 0.50],
        PredKd => [0.059, 0.180, 0.078, 0.47],
        FeatKd => [0.056, 0.176, 0.076, 0.47],
        Er => [0.041, 0.125, 0.055, 0.62],
        Der => [0.042, 0.121, 0.052, 0.64],
        DerPp => [0.040, 0.119, 0.050, 0.65],
    };
    let d2b = match method {
        Offline => [0.022, 0.050, 0.025, 0.79],
        Naive => [0.061, 0.292, 0.057, 0.47],
        PredKd => [0.052, 0.159, 0.063, 0.50],
        FeatKd => [0.060, 0.287, 0.063, 0.44],
        Er => [0.056, 0.244, 0.060, 0.47],
        Der => [0.047, 0.205, 0.053, 0.53],
        DerPp => [0.050, 0.185, 0.050, 0.56],
    };
    match order {
        "b2d" => Some(b2d),
        "d2b" => Some(d2b),
        _ => None,
    }
}

/// The paper's LE and FM of E_c, E_d, E_theta (its Table of CL metrics; cell-averaged
/// units).
pub fn paper_le_fm(order: &str, method: MethodKind) -> Option<([f64; 3], [f64; 3])> {
    use MethodKind::*;
    let (b2d, d2b) = match method {
        Naive => (
            ([0.023, 0.047, 0.023], [0.061, 0.227, 0.101]),
            ([0.021, 0.048, 0.022], [0.065, 0.343, 0.063]),
        ),
        PredKd => (
            ([0.023, 0.049, 0.023], [0.065, 0.220, 0.096]),
            ([0.042, 0.137, 0.056], [0.042, 0.132, 0.052]),
        ),
        FeatKd => (
            ([0.022, 0.047, 0.023], [0.062, 0.216, 0.094]),
            ([0.022, 0.050, 0.023], [0.063, 0.334, 0.068]),
        ),
        Er => (
            ([0.024, 0.050, 0.026], [0.041, 0.145, 0.062]),
            ([0.023, 0.051, 0.025], [0.057, 0.275, 0.063]),
        ),
        Der => (
            ([0.025, 0.052, 0.026], [0.041, 0.139, 0.056]),
            ([0.024, 0.055, 0.025], [0.046, 0.224, 0.055]),
        ),
        DerPp => (
            ([0.026, 0.056, 0.027], [0.038, 0.133, 0.053]),
            ([0.023, 0.050, 0.024], [0.050, 0.203, 0.053]),
        ),
        Offline => return None,
    };
    match order {
        "b2d" => Some(b2d),
        "d2b" => Some(d2b),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn data_of_another_renderer_is_refused_not_reused() {
        let dir = tempfile::tempdir().unwrap();
        let config = SynthConfig {
            samples: 1,
            levels: vec![100.0],
            ..SynthConfig::default()
        };
        let marker = dir.path().join(DATA_MARKER);
        let older = DataMarker {
            renderer_version: synth::RENDERER_VERSION - 1,
            synth: config.clone(),
        };
        std::fs::write(&marker, serde_json::to_string(&older).unwrap()).unwrap();
        let e = render_once(&config, dir.path(), &|| {})
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("another gatelight") && e.contains(DATA_MARKER),
            "{e}"
        );
        // Renderer version 3's marker: the settings alone.
        std::fs::write(&marker, serde_json::to_string(&config).unwrap()).unwrap();
        let e = render_once(&config, dir.path(), &|| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("another gatelight"), "{e}");
        assert!(
            !dir.path().join("light-100").exists(),
            "nothing rendered over it"
        );
    }

    fn row(train_level: f64, seed: u64, aps: &[f64]) -> crate::protocol::TransferRow {
        crate::protocol::TransferRow {
            train_level,
            seed,
            record: crate::protocol::TaskRecord {
                level: Some(train_level),
                train_samples: 1,
                epochs_run: 1,
                best_epoch: 0,
                best_val_loss: 0.0,
                seconds: 0.0,
            },
            levels: vec![100.0, 10.0],
            metrics: aps
                .iter()
                .map(|&ap| Metrics {
                    ap,
                    e_d_m: 1.0 - ap,
                    ..Metrics::default()
                })
                .collect(),
        }
    }

    #[test]
    fn the_transfer_matrix_averages_seeds_and_reads_retention() {
        let rows = [
            row(100.0, 0, &[0.8, 0.4]),
            row(100.0, 1, &[0.6, 0.2]),
            row(10.0, 0, &[0.5, 0.7]),
        ];
        let m = TransferMatrix::of("lite", &[100.0, 10.0], &rows).unwrap();
        assert_eq!(m.seeds, vec![0, 1]);
        assert!((m.ap[0][0].mean - 0.7).abs() < 1e-12 && (m.ap[0][1].mean - 0.3).abs() < 1e-12);
        assert!((m.e_d_m[1][1].mean - 0.3).abs() < 1e-12);
        assert!((m.retention(100.0, 10.0).unwrap() - 0.3 / 0.7).abs() < 1e-12);
        assert!(m.retention(100.0, 50.0).is_none());
        // A level nobody trained on, or one a row was not judged on, is named.
        let e = TransferMatrix::of("lite", &[100.0, 50.0], &rows).unwrap_err();
        assert!(e.contains("50"), "{e}");
        let e = TransferMatrix::of("lite", &[100.0, 10.0], &rows[..2]).unwrap_err();
        assert!(e.contains("no detector trained on 10"), "{e}");
    }

    #[test]
    fn the_shipped_profiles_parse() {
        for (name, _) in SHIPPED_PROFILES {
            let p = load_profile(name).unwrap();
            assert_eq!(p.name, name);
        }
        let paper = load_profile("paper").unwrap();
        assert_eq!(paper.data.samples, 6760);
        assert_eq!(
            (paper.train.max_epochs, paper.train.patience, paper.seeds),
            (100, 5, 5)
        );
        assert_eq!(paper.methods, MethodParams::default());
    }

    #[test]
    fn a_bad_profile_names_its_origin_and_key() {
        let ci = SHIPPED_PROFILES[0].1;
        let text = ci.replace("seeds = 1", "seeds = 0");
        let e = Profile::parse(&text, "mine.toml").unwrap_err().to_string();
        assert!(e.contains("mine.toml") && e.contains("seeds"), "{e}");
        let text = ci.replace("featkd_blocks = [0, 1, 2, 3, 4, 5]", "featkd_blocks = [6]");
        let e = Profile::parse(&text, "mine.toml").unwrap_err().to_string();
        assert!(e.contains("block 6"), "{e}");
    }

    #[test]
    fn orders_parse_and_offline_shares_its_file() {
        let b: Order = "b2d".parse().unwrap();
        assert_eq!(b.levels(), vec![100.0, 50.0, 40.0, 20.0, 10.0]);
        let d: Order = "d2b".parse().unwrap();
        assert_eq!(d.levels(), vec![10.0, 20.0, 40.0, 50.0, 100.0]);
        let c: Order = "100-12.5-10".parse().unwrap();
        assert_eq!(c.levels(), vec![100.0, 12.5, 10.0]);
        for bad in ["", "b2x", "100-100", "0-10", "10-x"] {
            assert!(bad.parse::<Order>().is_err(), "{bad}");
        }
        let key = |order: &Order, method| RunKey {
            order: order.clone(),
            method,
            seed: 2,
        };
        let dir = Path::new("s");
        assert_eq!(
            key(&b, MethodKind::Offline).path(dir),
            key(&d, MethodKind::Offline).path(dir)
        );
        assert_ne!(
            key(&b, MethodKind::Er).path(dir),
            key(&d, MethodKind::Er).path(dir)
        );
        assert_eq!(
            key(&c, MethodKind::Offline).path(dir),
            dir.join("runs")
                .join("joint-10-12.5-100-offline-seed2.json")
        );
    }

    fn run(order: &Order, method: MethodKind, seed: u64, errors: &[&[f64]], fin: f64) -> RunFile {
        let levels = order.levels();
        let matrix = errors
            .iter()
            .map(|row| {
                row.iter()
                    .map(|&e| Metrics {
                        e_c_px: e,
                        ap: 1.0 - e,
                        ..Metrics::default()
                    })
                    .collect()
            })
            .collect();
        RunFile {
            tool: "test".into(),
            profile: "t".into(),
            order: if method == MethodKind::Offline {
                order.joint_name()
            } else {
                order.name.clone()
            },
            result: SequenceResult {
                method,
                seed,
                levels,
                matrix,
                final_metrics: Metrics {
                    e_c_px: fin,
                    ..Metrics::default()
                },
                tasks: Vec::new(),
                seconds: 1.0,
            },
        }
    }

    #[test]
    fn aggregation_over_seeds_by_hand() {
        let o: Order = "20-10".parse().unwrap();
        let runs = vec![
            run(&o, MethodKind::Naive, 0, &[&[0.2, 0.9], &[0.5, 0.1]], 0.3),
            run(&o, MethodKind::Naive, 1, &[&[0.4, 0.9], &[0.6, 0.3]], 0.5),
            run(&o, MethodKind::Offline, 0, &[&[0.1, 0.3]], 0.2),
        ];
        let r = aggregate("t", std::slice::from_ref(&o), &runs);
        let methods = &r.orders[0].methods;
        assert_eq!(methods.len(), 2);
        let offline = &methods[0];
        assert_eq!(offline.method, MethodKind::Offline);
        assert_eq!(offline.ae["E_c_px"], vec![0.2, 0.2]);
        assert!(offline.le.is_empty());
        let naive = &methods[1];
        let close = |a: f64, b: f64| assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        close(naive.final_figures["E_c_px"].mean, 0.4);
        close(naive.final_figures["E_c_px"].std, 0.02f64.sqrt());
        // LE: seed 0 (0.2 + 0.1) / 2, seed 1 (0.4 + 0.3) / 2.
        close(naive.le["E_c_px"].mean, 0.25);
        // FM: seed 0 0.5 - 0.2, seed 1 0.6 - 0.4.
        close(naive.fm["E_c_px"].mean, 0.25);
        // AP = 1 - E: forgetting of AP is the same drop.
        close(naive.fm["AP"].mean, 0.25);
        // AE: [0.3, mean(0.3, 0.45)].
        close(naive.ae["E_c_px"][0], 0.3);
        close(naive.ae["E_c_px"][1], 0.375);
        assert_eq!(naive.seeds.len(), 2);
        assert_eq!(
            naive.seeds[1].matrices["E_c_px"],
            vec![vec![0.4, 0.9], vec![0.6, 0.3]]
        );
    }

    #[test]
    fn a_study_folder_keeps_its_profile_and_knows_its_finished_runs() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("study");
        let ci = load_profile("ci").unwrap();
        let folder = StudyFolder::open(&dir, ci.clone(), "ci").unwrap();
        assert!(dir.join(PROFILE_FILE).is_file());
        // Reopened with the same profile: fine; with another: refused, naming both.
        StudyFolder::open(&dir, ci.clone(), "ci").unwrap();
        let e = StudyFolder::open(&dir, load_profile("lite").unwrap(), "lite").unwrap_err();
        let text = e.to_string();
        assert!(text.contains("profile `ci`, not `lite`"), "{text}");
        let key = RunKey {
            order: Order::bright_to_dark(),
            method: MethodKind::Naive,
            seed: 0,
        };
        assert!(!folder.finished(&key));
        let path = key.path(&dir);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, "not a run file").unwrap();
        assert!(!folder.finished(&key), "a damaged run file is run again");
        let e = load_profile("no-such-profile.toml").unwrap_err();
        assert!(matches!(e, StudyError::UnknownProfile(_)), "{e}");
    }
}
