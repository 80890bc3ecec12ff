//! The recorded-sequence format shared by real and synthetic recordings (docs/DATA.md).
//!
//! ```text
//! DIR/sequence.toml   calibration, extrinsics, light level, gate geometry, rate, provenance
//! DIR/frames/         000000.png, 000001.png, ... (frame i belongs to row i of poses.csv)
//! DIR/poses.csv       t_ns,x,y,z,qw,qx,qy,qz       (drone body -> world)
//! DIR/gates.csv       id,x,y,z,yaw  or  t_ns,id,x,y,z,yaw  (gate sets from t_ns on)
//! DIR/labels.jsonl    {"frame": N, "gates": [{"id", "u", "v", "distance", "orientation"}]}
//! ```
//!
//! Opening a sequence is strict about `sequence.toml` (a bad config stops everything) and
//! lenient about rows: a bad pose or label line marks its frame bad, is reported with file
//! and line, and the rest loads.

use std::collections::BTreeMap;
use std::fmt;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use gatelight_vision::camera::{CalibrationError, Extrinsics, ExtrinsicsFile, KannalaBrandt};
use gatelight_vision::gate_fit::{
    GateShape, GateShapeError, PAPER_INNER_SIZE_M, PAPER_OUTER_SIZE_M,
};
use gatelight_vision::grid::{Detection, GridSpec};
use gatelight_vision::labels::{GateLabel, GatePose, LabelConfig, Pose};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

pub const FORMAT: &str = "gatelight-sequence/1";
pub const META_FILE: &str = "sequence.toml";
pub const FRAMES_DIR: &str = "frames";
pub const POSES_FILE: &str = "poses.csv";
pub const GATES_FILE: &str = "gates.csv";
pub const LABELS_FILE: &str = "labels.jsonl";

/// `sequence.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceMeta {
    /// Always [`FORMAT`].
    pub format: String,
    pub name: String,
    /// Light level of the arena, percent of full (the paper: 100, 50, 40, 20, 10).
    pub light_percent: f64,
    /// Where the light changes during the recording (a scenario such as lights-down):
    /// from `from_s` seconds after the first frame on, the arena is at `percent`.
    /// Empty: `light_percent` throughout.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub light_steps: Vec<LightStep>,
    pub frame_rate_hz: f64,
    pub camera: KannalaBrandt,
    pub extrinsics: ExtrinsicsFile,
    #[serde(default)]
    pub gate: GateGeometry,
    #[serde(default)]
    pub label: LabelConfig,
    pub provenance: Provenance,
}

/// From `from_s` seconds after the first frame on, the light is at `percent`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightStep {
    pub from_s: f64,
    pub percent: f64,
}

/// The light at `t_s` seconds into a recording of `base` percent with `steps` (sorted).
pub fn light_at(base: f64, steps: &[LightStep], t_s: f64) -> f64 {
    steps
        .iter()
        .rev()
        .find(|s| s.from_s <= t_s)
        .map_or(base, |s| s.percent)
}

impl SequenceMeta {
    /// The light at `t_s` seconds after the first frame.
    pub fn light_at(&self, t_s: f64) -> f64 {
        light_at(self.light_percent, &self.light_steps, t_s)
    }
}

/// The square gates of the arena.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GateGeometry {
    pub inner_size_m: f64,
    pub outer_size_m: f64,
}

impl Default for GateGeometry {
    fn default() -> Self {
        Self {
            inner_size_m: PAPER_INNER_SIZE_M,
            outer_size_m: PAPER_OUTER_SIZE_M,
        }
    }
}

impl GateGeometry {
    /// The shape the pose stage's range fit draws (checked when the sequence opens).
    pub fn shape(&self) -> Result<GateShape, GateShapeError> {
        GateShape::from_sizes(self.inner_size_m, self.outer_size_m)
    }
}

/// Where a recording came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// `synthetic`, `recorded` or `imported`.
    pub source: String,
    /// The tool and version that wrote it.
    pub tool: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub notes: Option<String>,
}

/// A drone pose at a capture time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedPose {
    pub t_ns: u64,
    pub pose: Pose,
}

/// The gates of a recording: one static set, or sets that take effect at given times.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GateTrack {
    /// `(from t_ns, gates)`, sorted by time; a static track has one set at t = 0.
    pub sets: Vec<(u64, Vec<GatePose>)>,
}

impl GateTrack {
    /// The gates standing at time `t_ns` (the last set that started at or before it).
    pub fn at(&self, t_ns: u64) -> &[GatePose] {
        let i = self.sets.partition_point(|(t, _)| *t <= t_ns);
        if i == 0 {
            self.sets.first().map(|(_, g)| g.as_slice()).unwrap_or(&[])
        } else {
            &self.sets[i - 1].1
        }
    }

    pub fn is_static(&self) -> bool {
        self.sets.len() <= 1
    }
}

/// The labels of one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameLabels {
    pub frame: usize,
    pub gates: Vec<GateLabel>,
}

/// A problem found in one line of one file; its frame (if known) is skipped.
#[derive(Debug, Clone, PartialEq)]
pub struct Issue {
    pub path: PathBuf,
    pub line: Option<usize>,
    pub frame: Option<usize>,
    pub message: String,
}

impl fmt::Display for Issue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.path.display())?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
        }
        if let Some(frame) = self.frame {
            write!(f, " (frame {frame})")?;
        }
        write!(f, ": {}", self.message)
    }
}

/// What stops a sequence from opening at all.
#[derive(Debug, Error)]
pub enum OpenError {
    #[error("{path}: not a recorded sequence (no {META_FILE})", path = .0.display())]
    NotASequence(PathBuf),
    #[error("reading {path}: {source}", path = path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}", path = path.display())]
    Meta { path: PathBuf, message: String },
    #[error("{path}: {message}", path = path.display())]
    Calibration { path: PathBuf, message: String },
    #[error("{path}:{line}: {message}", path = path.display())]
    Header {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{dir}: has neither {POSES_FILE} nor {LABELS_FILE}: nothing says which frames exist", dir = .0.display())]
    NoFrames(PathBuf),
}

/// A recorded sequence, opened.
#[derive(Debug, Clone)]
pub struct Sequence {
    pub dir: PathBuf,
    pub meta: SequenceMeta,
    pub extrinsics: Extrinsics,
    /// Drone poses, one per frame (absent in imports that only have labels).
    pub poses: Option<Vec<TimedPose>>,
    pub gates: GateTrack,
    /// Labels per frame index (absent until `gatelight label` wrote them).
    pub labels: Option<BTreeMap<usize, Vec<GateLabel>>>,
    /// Number of frames: rows of poses.csv, else the highest labelled frame + 1.
    pub frame_count: usize,
    /// Problems found while opening; their frames are in `bad_frames`.
    pub issues: Vec<Issue>,
    pub bad_frames: std::collections::BTreeSet<usize>,
}

impl Sequence {
    pub fn frame_path(&self, frame: usize) -> PathBuf {
        frame_path(&self.dir, frame)
    }

    /// Opens `dir`, reading every file but the frames.
    pub fn open(dir: &Path) -> Result<Self, OpenError> {
        let meta_path = dir.join(META_FILE);
        if !meta_path.is_file() {
            return Err(OpenError::NotASequence(dir.to_path_buf()));
        }
        let meta = read_meta(&meta_path)?;
        let extrinsics = Extrinsics::from_file(&meta.extrinsics, Some(&meta_path))
            .map_err(|e| calibration_error(&meta_path, e))?;
        let mut issues = Vec::new();

        let poses_path = dir.join(POSES_FILE);
        let poses = if poses_path.is_file() {
            Some(read_poses(&poses_path, &mut issues)?)
        } else {
            None
        };
        let gates_path = dir.join(GATES_FILE);
        let gates = if gates_path.is_file() {
            read_gates(&gates_path, &mut issues)?
        } else {
            GateTrack::default()
        };
        let labels_path = dir.join(LABELS_FILE);
        let labels = if labels_path.is_file() {
            Some(read_labels(&labels_path, &meta.camera, &mut issues)?)
        } else {
            None
        };
        let frame_count = match (&poses, &labels) {
            (Some(p), _) => p.len(),
            (None, Some(l)) => l.keys().next_back().map_or(0, |k| k + 1),
            (None, None) => return Err(OpenError::NoFrames(dir.to_path_buf())),
        };
        if let (Some(_), Some(l)) = (&poses, &labels) {
            for &frame in l.keys().filter(|&&f| f >= frame_count) {
                issues.push(Issue {
                    path: labels_path.clone(),
                    line: None,
                    frame: Some(frame),
                    message: format!("frame {frame} has labels but no pose ({frame_count} poses)"),
                });
            }
        }
        let bad_frames = issues.iter().filter_map(|i| i.frame).collect();
        Ok(Self {
            dir: dir.to_path_buf(),
            meta,
            extrinsics,
            poses,
            gates,
            labels,
            frame_count,
            issues,
            bad_frames,
        })
    }

    /// The labels of a frame: the recorded ones, or an empty list when the frame has none.
    pub fn frame_labels(&self, frame: usize) -> Option<&[GateLabel]> {
        let labels = self.labels.as_ref()?;
        Some(labels.get(&frame).map(Vec::as_slice).unwrap_or(&[]))
    }

    /// The labels of `frame` as a perfect detector's detections in model-input pixels
    /// (at most `max`, nearest first), into `out`.
    pub fn label_detections(
        &self,
        frame: usize,
        spec: &GridSpec,
        max: usize,
        out: &mut Vec<Detection>,
    ) {
        out.clear();
        let (sx, sy) = (
            spec.width as f64 / self.meta.camera.width as f64,
            spec.height as f64 / self.meta.camera.height as f64,
        );
        for l in self.frame_labels(frame).unwrap_or(&[]).iter().take(max) {
            let (u, v) = (l.u * sx, l.v * sy);
            out.push(Detection {
                row: ((v / spec.cell_height()) as usize).min(spec.rows - 1),
                col: ((u / spec.cell_width()) as usize).min(spec.cols - 1),
                confidence: 1.0,
                u: u as f32,
                v: v as f32,
                distance: l.distance as f32,
                orientation: l.orientation as f32,
            });
        }
    }

    /// Checks every frame image (exists, decodes, has the calibrated size), adding an
    /// issue for each bad one.
    pub fn check_frames(&mut self) {
        for frame in 0..self.frame_count {
            if let Err(e) = load_frame(&self.frame_path(frame), &self.meta.camera) {
                self.issues.push(Issue {
                    path: self.frame_path(frame),
                    line: None,
                    frame: Some(frame),
                    message: e.to_string(),
                });
                self.bad_frames.insert(frame);
            }
        }
    }

    /// Labels of every frame from the poses and gates, as the recording's truth.
    pub fn derive_labels(&self) -> Result<Vec<FrameLabels>, DeriveError> {
        let poses = self
            .poses
            .as_ref()
            .ok_or_else(|| DeriveError::NoPoses(self.dir.join(POSES_FILE)))?;
        if self.gates.sets.is_empty() {
            return Err(DeriveError::NoGates(self.dir.join(GATES_FILE)));
        }
        Ok(poses
            .iter()
            .enumerate()
            .map(|(frame, p)| FrameLabels {
                frame,
                gates: gatelight_vision::labels::label_frame(
                    &self.meta.camera,
                    &self.extrinsics,
                    &p.pose,
                    self.gates.at(p.t_ns),
                    &self.meta.label,
                ),
            })
            .collect())
    }
}

#[derive(Debug, Error)]
pub enum DeriveError {
    #[error("{}: needed to derive labels, but missing", .0.display())]
    NoPoses(PathBuf),
    #[error("{}: needed to derive labels, but missing or empty", .0.display())]
    NoGates(PathBuf),
    #[error("writing {path}: {source}", path = path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Why one frame image cannot be used.
#[derive(Debug, Error)]
pub enum FrameError {
    #[error("missing frame image")]
    Missing,
    #[error("cannot decode: {0}")]
    Decode(String),
    #[error("is {got_w}x{got_h}, the calibration says {want_w}x{want_h}")]
    Size {
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
}

pub fn frame_path(dir: &Path, frame: usize) -> PathBuf {
    dir.join(FRAMES_DIR).join(format!("{frame:06}.png"))
}

/// Loads a frame as RGB8 and checks its size against the calibration.
pub fn load_frame(path: &Path, camera: &KannalaBrandt) -> Result<image::RgbImage, FrameError> {
    if !path.is_file() {
        return Err(FrameError::Missing);
    }
    let img = image::open(path)
        .map_err(|e| FrameError::Decode(e.to_string()))?
        .into_rgb8();
    if img.dimensions() != (camera.width, camera.height) {
        return Err(FrameError::Size {
            got_w: img.width(),
            got_h: img.height(),
            want_w: camera.width,
            want_h: camera.height,
        });
    }
    Ok(img)
}

fn calibration_error(path: &Path, e: CalibrationError) -> OpenError {
    OpenError::Calibration {
        path: path.to_path_buf(),
        message: match e {
            CalibrationError::Invalid { key, reason, .. } => format!("key `{key}`: {reason}"),
            other => other.to_string(),
        },
    }
}

fn read_meta(path: &Path) -> Result<SequenceMeta, OpenError> {
    let text = std::fs::read_to_string(path).map_err(|source| OpenError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let meta: SequenceMeta = toml::from_str(&text).map_err(|e| OpenError::Meta {
        path: path.to_path_buf(),
        message: e.to_string().trim_end().to_string(),
    })?;
    let bad = |message: String| OpenError::Meta {
        path: path.to_path_buf(),
        message,
    };
    if meta.format != FORMAT {
        return Err(bad(format!(
            "key `format`: `{}` is not a format this version reads (`{FORMAT}`)",
            meta.format
        )));
    }
    if !(meta.light_percent.is_finite() && meta.light_percent > 0.0 && meta.light_percent <= 100.0)
    {
        return Err(bad(format!(
            "key `light_percent`: {} is not in (0, 100]",
            meta.light_percent
        )));
    }
    for (i, step) in meta.light_steps.iter().enumerate() {
        let ordered = i == 0 || meta.light_steps[i - 1].from_s < step.from_s;
        let percent_ok = step.percent.is_finite() && step.percent > 0.0 && step.percent <= 100.0;
        let time_ok = step.from_s.is_finite() && step.from_s >= 0.0 && ordered;
        if !(percent_ok && time_ok) {
            return Err(bad(format!(
                "key `light_steps`, entry {i}: percent in (0, 100] and from_s >= 0, increasing"
            )));
        }
    }
    if !(meta.frame_rate_hz.is_finite() && meta.frame_rate_hz > 0.0) {
        return Err(bad("key `frame_rate_hz`: must be positive".into()));
    }
    if let Err(e) = meta.gate.shape() {
        return Err(bad(format!("key `gate`: {e}")));
    }
    meta.camera
        .validate(Some(path))
        .map_err(|e| calibration_error(path, e))?;
    Ok(meta)
}

/// Writes `sequence.toml`.
pub fn write_meta(dir: &Path, meta: &SequenceMeta) -> std::io::Result<()> {
    let text = toml::to_string(meta).map_err(std::io::Error::other)?;
    write_atomic(&dir.join(META_FILE), text.as_bytes())
}

/// Writes a file whole or not at all: a crash or a power cut never leaves half a file
/// behind. The bytes go to a temporary file of a name unique to this write in the same
/// directory, which is synced, renamed over `path`, and the directory synced so that the
/// rename itself survives.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = folder_of(path);
    let name = path.file_name().map_or_else(
        || std::ffi::OsString::from("file"),
        std::ffi::OsStr::to_os_string,
    );
    let mut prefix = std::ffi::OsString::from(".");
    prefix.push(&name);
    prefix.push(".");
    // Created as `File::create` creates (0666 less the umask), not tempfile's 0600.
    let mut tmp = tempfile::Builder::new()
        .prefix(&prefix)
        .suffix(".tmp")
        .permissions(std::os::unix::fs::PermissionsExt::from_mode(0o666))
        .tempfile_in(dir)?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    std::fs::File::open(dir)?.sync_all()
}

fn folder_of(path: &Path) -> &Path {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// A name in `path`'s folder for a file that a writer streams into and
/// [`persist_synced`] then renames over `path`: `.NAME.PID.N.tmp`, never the real name,
/// so that a kill mid-write leaves the old file whole.
pub fn temporary_beside(path: &Path) -> std::path::PathBuf {
    static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = WRITES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let name = path
        .file_name()
        .map_or_else(|| "file".into(), |n| n.to_string_lossy());
    folder_of(path).join(format!(".{name}.{}.{n}.tmp", std::process::id()))
}

/// Removes what writes of `path` killed midway left beside it (`.NAME.*.tmp` files and
/// folders, from [`write_atomic`] and [`temporary_beside`]); returns how many. For a
/// writer that owns `path` alone, at its start.
pub fn remove_stale_temporaries(path: &Path) -> std::io::Result<usize> {
    let Some(name) = path.file_name() else {
        return Ok(0);
    };
    let prefix = format!(".{}.", name.to_string_lossy());
    let mut removed = 0;
    for entry in std::fs::read_dir(folder_of(path))? {
        let entry = entry?;
        let file = entry.file_name();
        let file = file.to_string_lossy();
        if !(file.starts_with(&prefix) && file.ends_with(".tmp")) {
            continue;
        }
        if entry.file_type()?.is_dir() {
            std::fs::remove_dir_all(entry.path())?;
        } else {
            std::fs::remove_file(entry.path())?;
        }
        removed += 1;
    }
    Ok(removed)
}

/// [`write_atomic`]'s last steps for a file streamed into `tmp`: synced, renamed over
/// `path`, and the folder synced so that the rename survives a power cut.
pub fn persist_synced(tmp: &Path, path: &Path) -> std::io::Result<()> {
    std::fs::File::open(tmp)?.sync_all()?;
    std::fs::rename(tmp, path)?;
    std::fs::File::open(folder_of(path))?.sync_all()
}

/// The rows of a CSV file: which of the accepted headers it has, each record with its
/// line number, and the lines that could not be read.
struct CsvRows {
    header: usize,
    rows: Vec<(usize, csv::StringRecord)>,
    issues: Vec<Issue>,
}

/// CSV reading with the line of each record; header checked exactly.
fn csv_records(path: &Path, headers: &[&[&str]]) -> Result<CsvRows, OpenError> {
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .trim(csv::Trim::All)
        .flexible(true)
        .from_path(path)
        .map_err(|e| OpenError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::other(e.to_string()),
        })?;
    let header = reader.headers().map_err(|e| OpenError::Header {
        path: path.to_path_buf(),
        line: 1,
        message: e.to_string(),
    })?;
    let names: Vec<&str> = header.iter().collect();
    let which = headers
        .iter()
        .position(|h| *h == names.as_slice())
        .ok_or_else(|| OpenError::Header {
            path: path.to_path_buf(),
            line: 1,
            message: format!(
                "header `{}` is not one of: {}",
                names.join(","),
                headers
                    .iter()
                    .map(|h| format!("`{}`", h.join(",")))
                    .collect::<Vec<_>>()
                    .join(" or ")
            ),
        })?;
    let mut rows = Vec::new();
    let mut issues = Vec::new();
    for (i, rec) in reader.records().enumerate() {
        let line = i + 2;
        match rec {
            Ok(r) => rows.push((line, r)),
            Err(e) => issues.push(Issue {
                path: path.to_path_buf(),
                line: Some(line),
                frame: None,
                message: e.to_string(),
            }),
        }
    }
    Ok(CsvRows {
        header: which,
        rows,
        issues,
    })
}

fn parse_fields<const N: usize>(
    rec: &csv::StringRecord,
    names: &[&str],
) -> Result<[f64; N], String> {
    if rec.len() != N {
        return Err(format!("expected {N} fields, found {}", rec.len()));
    }
    let mut out = [0.0; N];
    for (i, field) in rec.iter().enumerate() {
        let v: f64 = field
            .parse()
            .map_err(|_| format!("`{}` = `{field}` is not a number", names[i]))?;
        if !v.is_finite() {
            return Err(format!("`{}` = `{field}` is not finite", names[i]));
        }
        out[i] = v;
    }
    Ok(out)
}

const POSE_HEADER: [&str; 8] = ["t_ns", "x", "y", "z", "qw", "qx", "qy", "qz"];

fn read_poses(path: &Path, issues: &mut Vec<Issue>) -> Result<Vec<TimedPose>, OpenError> {
    let CsvRows {
        rows,
        issues: mut row_issues,
        ..
    } = csv_records(path, &[&POSE_HEADER])?;
    let mut poses = Vec::with_capacity(rows.len());
    let mut last_t = None;
    for (frame, (line, rec)) in rows.iter().enumerate() {
        let issue = |message: String| Issue {
            path: path.to_path_buf(),
            line: Some(*line),
            frame: Some(frame),
            message,
        };
        // A bad row still holds its frame's place so later frames keep their numbers.
        let parsed = parse_fields::<8>(rec, &POSE_HEADER).and_then(|v| {
            if v[0] < 0.0 || v[0].fract() != 0.0 {
                return Err(format!("`t_ns` = {} is not a non-negative integer", v[0]));
            }
            let q = Quaternion::new(v[4], v[5], v[6], v[7]);
            let norm = q.norm();
            if (norm - 1.0).abs() > 1e-3 {
                return Err(format!(
                    "quaternion (qw, qx, qy, qz) has norm {norm:.6}, not 1"
                ));
            }
            Ok(TimedPose {
                t_ns: v[0] as u64,
                pose: Pose {
                    position: Vector3::new(v[1], v[2], v[3]),
                    orientation: UnitQuaternion::from_quaternion(q),
                },
            })
        });
        match parsed {
            Ok(p) => {
                if let Some(prev) = last_t
                    && p.t_ns <= prev
                {
                    issues.push(issue(format!(
                        "t_ns {} does not increase (previous {prev})",
                        p.t_ns
                    )));
                }
                last_t = Some(p.t_ns);
                poses.push(p);
            }
            Err(message) => {
                issues.push(issue(message));
                poses.push(TimedPose {
                    t_ns: last_t.unwrap_or(0),
                    pose: Pose::identity(),
                });
            }
        }
    }
    issues.append(&mut row_issues);
    Ok(poses)
}

const GATE_HEADER: [&str; 5] = ["id", "x", "y", "z", "yaw"];
const TIMED_GATE_HEADER: [&str; 6] = ["t_ns", "id", "x", "y", "z", "yaw"];

/// A gates.csv read on its own (as `import` and `record` copy one in), with the problems
/// its rows have (each naming the file and line).
pub fn read_gates_file(path: &Path) -> Result<(GateTrack, Vec<Issue>), OpenError> {
    let mut issues = Vec::new();
    let track = read_gates(path, &mut issues)?;
    Ok((track, issues))
}

/// [`read_gates_file`], any problem an error: its first, and how many there are.
pub fn check_gates_file(path: &Path) -> Result<GateTrack, String> {
    let (track, issues) = read_gates_file(path).map_err(|e| e.to_string())?;
    match issues.first() {
        Some(first) => Err(format!(
            "{first} ({} problem(s) in the gates)",
            issues.len()
        )),
        None => Ok(track),
    }
}

fn read_gates(path: &Path, issues: &mut Vec<Issue>) -> Result<GateTrack, OpenError> {
    let CsvRows {
        header: which,
        rows,
        issues: row_issues,
    } = csv_records(path, &[&GATE_HEADER, &TIMED_GATE_HEADER])?;
    issues.extend(row_issues);
    let mut sets: BTreeMap<u64, Vec<GatePose>> = BTreeMap::new();
    for (line, rec) in rows {
        let parsed = if which == 0 {
            parse_fields::<5>(&rec, &GATE_HEADER).map(|v| (0.0, v[0], [v[1], v[2], v[3], v[4]]))
        } else {
            parse_fields::<6>(&rec, &TIMED_GATE_HEADER)
                .map(|v| (v[0], v[1], [v[2], v[3], v[4], v[5]]))
        };
        match parsed {
            Ok((t, id, [x, y, z, yaw])) if id >= 0.0 && id.fract() == 0.0 && t >= 0.0 => {
                sets.entry(t as u64).or_default().push(GatePose {
                    id: id as u32,
                    position: Vector3::new(x, y, z),
                    yaw,
                });
            }
            Ok(_) => issues.push(Issue {
                path: path.to_path_buf(),
                line: Some(line),
                frame: None,
                message: "`id` and `t_ns` must be non-negative integers".into(),
            }),
            Err(message) => issues.push(Issue {
                path: path.to_path_buf(),
                line: Some(line),
                frame: None,
                message,
            }),
        }
    }
    Ok(GateTrack {
        sets: sets.into_iter().collect(),
    })
}

fn read_labels(
    path: &Path,
    camera: &KannalaBrandt,
    issues: &mut Vec<Issue>,
) -> Result<BTreeMap<usize, Vec<GateLabel>>, OpenError> {
    let file = std::fs::File::open(path).map_err(|source| OpenError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut out = BTreeMap::new();
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line_no = i + 1;
        let issue = |frame: Option<usize>, message: String| Issue {
            path: path.to_path_buf(),
            line: Some(line_no),
            frame,
            message,
        };
        let text = match line {
            Ok(t) => t,
            Err(e) => {
                issues.push(issue(None, e.to_string()));
                break;
            }
        };
        if text.trim().is_empty() {
            continue;
        }
        let parsed: FrameLabels = match serde_json::from_str(&text) {
            Ok(p) => p,
            Err(e) => {
                issues.push(issue(None, e.to_string()));
                continue;
            }
        };
        let frame = parsed.frame;
        let problem = parsed.gates.iter().find_map(|g| {
            let values = [g.u, g.v, g.distance, g.orientation];
            if values.iter().any(|v| !v.is_finite()) {
                Some(format!("gate {}: non-finite value", g.id))
            } else if g.u < 0.0
                || g.v < 0.0
                || g.u >= camera.width as f64
                || g.v >= camera.height as f64
            {
                Some(format!(
                    "gate {}: centre ({:.2}, {:.2}) is outside the {}x{} image",
                    g.id, g.u, g.v, camera.width, camera.height
                ))
            } else if g.distance <= 0.0 {
                Some(format!(
                    "gate {}: distance {} is not positive",
                    g.id, g.distance
                ))
            } else {
                None
            }
        });
        if let Some(message) = problem {
            issues.push(issue(Some(frame), message));
        }
        if out.insert(frame, parsed.gates).is_some() {
            issues.push(issue(
                Some(frame),
                format!("frame {frame} is labelled twice"),
            ));
        }
    }
    Ok(out)
}

/// Writes `labels.jsonl` (atomically).
pub fn write_labels(dir: &Path, labels: &[FrameLabels]) -> std::io::Result<()> {
    let mut text = Vec::new();
    for l in labels {
        serde_json::to_writer(&mut text, l).map_err(std::io::Error::other)?;
        text.push(b'\n');
    }
    write_atomic(&dir.join(LABELS_FILE), &text)
}

/// The header line of `poses.csv`.
pub const POSES_HEADER: &str = "t_ns,x,y,z,qw,qx,qy,qz\n";

/// One row of `poses.csv`, with its line end.
pub fn pose_row(p: &TimedPose) -> String {
    let t = p.pose.position;
    let q = p.pose.orientation.quaternion();
    // Display prints the shortest decimal that reads back as the same f64.
    format!(
        "{},{},{},{},{},{},{},{}\n",
        p.t_ns, t.x, t.y, t.z, q.w, q.i, q.j, q.k
    )
}

/// Writes `poses.csv`.
pub fn write_poses(dir: &Path, poses: &[TimedPose]) -> std::io::Result<()> {
    let mut text = String::from(POSES_HEADER);
    for p in poses {
        text.push_str(&pose_row(p));
    }
    write_atomic(&dir.join(POSES_FILE), text.as_bytes())
}

/// Writes `gates.csv`: the static form for one set, the timed form otherwise.
pub fn write_gates(dir: &Path, track: &GateTrack) -> std::io::Result<()> {
    let mut text = String::new();
    let timed = !track.is_static();
    text.push_str(if timed {
        "t_ns,id,x,y,z,yaw\n"
    } else {
        "id,x,y,z,yaw\n"
    });
    for (t, gates) in &track.sets {
        for g in gates {
            if timed {
                text.push_str(&format!("{t},"));
            }
            let p = g.position;
            text.push_str(&format!("{},{},{},{},{}\n", g.id, p.x, p.y, p.z, g.yaw));
        }
    }
    write_atomic(&dir.join(GATES_FILE), text.as_bytes())
}

/// A small valid `sequence.toml` for tests: the lab camera at 32x24.
#[cfg(test)]
pub(crate) fn test_meta() -> SequenceMeta {
    SequenceMeta {
        format: FORMAT.into(),
        name: "flight".into(),
        light_percent: 100.0,
        light_steps: Vec::new(),
        frame_rate_hz: 30.0,
        camera: KannalaBrandt::LAB_1440X1080.scaled(32, 24),
        extrinsics: Extrinsics::lab_default().to_file(),
        gate: GateGeometry::default(),
        label: LabelConfig::default(),
        provenance: Provenance {
            source: "recorded".into(),
            tool: "test".into(),
            seed: None,
            notes: None,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unfinished_writes_of_a_file_are_removed_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("learner.ckpt");
        std::fs::write(dir.path().join(".learner.ckpt.77.0.tmp"), b"half").unwrap();
        std::fs::create_dir(dir.path().join(".learner.ckpt.77.1.tmp")).unwrap();
        std::fs::write(dir.path().join(".learner.ckpt.77.1.tmp/inner"), b"x").unwrap();
        for keep in [".other.ckpt.1.tmp", "learner.ckpt", ".learner.ckpt.bad"] {
            std::fs::write(dir.path().join(keep), b"keep").unwrap();
        }
        assert_eq!(remove_stale_temporaries(&path).unwrap(), 2);
        let mut left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(
            left,
            [".learner.ckpt.bad", ".other.ckpt.1.tmp", "learner.ckpt"]
        );
        // A temporary name is one that this removes.
        let t = temporary_beside(&path);
        std::fs::write(&t, b"x").unwrap();
        assert_eq!(remove_stale_temporaries(&path).unwrap(), 1);
    }

    fn meta() -> SequenceMeta {
        test_meta()
    }

    const POSES: &str = "t_ns,x,y,z,qw,qx,qy,qz\n0,0,0,1,1,0,0,0\n33000000,0.1,0,1,1,0,0,0\n";

    /// A sequence folder with `sequence.toml` and the given files.
    fn fixture(files: &[(&str, &str)]) -> tempfile::TempDir {
        let tmp = tempfile::tempdir().unwrap();
        write_meta(tmp.path(), &meta()).unwrap();
        for (name, text) in files {
            std::fs::write(tmp.path().join(name), text).unwrap();
        }
        tmp
    }

    fn open_error(files: &[(&str, &str)]) -> OpenError {
        Sequence::open(fixture(files).path()).unwrap_err()
    }

    /// The issues of a sequence that opens, as their displayed text.
    /// The sequence of `files`, its issues as text, and the folder it lives in.
    fn opened(files: &[(&str, &str)]) -> (Sequence, Vec<String>, tempfile::TempDir) {
        let tmp = fixture(files);
        let seq = Sequence::open(tmp.path()).unwrap();
        let text = seq.issues.iter().map(ToString::to_string).collect();
        (seq, text, tmp)
    }

    fn issues(files: &[(&str, &str)]) -> Vec<String> {
        opened(files).1
    }

    /// Every `(line, text)` of `file` is among `issues`.
    fn expect_issues(issues: &[String], file: &str, expected: &[(usize, &str)]) {
        for (line, text) in expected {
            assert!(
                issues
                    .iter()
                    .any(|i| i.contains(&format!("{file}:{line}")) && i.contains(text)),
                "{file}:{line} `{text}` not among {issues:?}"
            );
        }
    }

    #[test]
    fn a_good_sequence_opens_with_every_file() {
        let gates = "id,x,y,z,yaw\n0,3,0,1.5,0\n1,6,1,1.5,0.5\n";
        let labels = "{\"frame\":1,\"gates\":[]}\n";
        let tmp = fixture(&[
            (POSES_FILE, POSES),
            (GATES_FILE, gates),
            (LABELS_FILE, labels),
        ]);
        let seq = Sequence::open(tmp.path()).unwrap();
        assert!(seq.issues.is_empty(), "{:?}", seq.issues);
        assert_eq!(seq.frame_count, 2);
        assert_eq!(seq.poses.as_ref().unwrap()[1].t_ns, 33_000_000);
        assert_eq!(seq.gates.at(0).len(), 2);
        assert_eq!(seq.frame_labels(0), Some(&[][..]));
        assert_eq!(seq.meta, meta());
    }

    #[test]
    fn a_folder_without_sequence_toml_is_not_a_sequence() {
        let tmp = tempfile::tempdir().unwrap();
        let e = Sequence::open(tmp.path()).unwrap_err();
        assert!(matches!(e, OpenError::NotASequence(_)), "{e}");
        assert!(e.to_string().contains(META_FILE), "{e}");
    }

    #[test]
    fn sequence_toml_errors_name_the_file_and_key() {
        type Spoil = fn(&mut SequenceMeta);
        let cases: [(&str, Spoil); 5] = [
            ("key `format`", |m| m.format = "other/2".into()),
            ("key `light_percent`", |m| m.light_percent = 0.0),
            ("key `light_steps`, entry 1", |m| {
                m.light_steps = vec![
                    LightStep {
                        from_s: 5.0,
                        percent: 50.0,
                    },
                    LightStep {
                        from_s: 2.0,
                        percent: 20.0,
                    },
                ]
            }),
            ("key `frame_rate_hz`", |m| m.frame_rate_hz = -1.0),
            ("key `gate`", |m| m.gate.outer_size_m = m.gate.inner_size_m),
        ];
        for (key, spoil) in cases {
            let tmp = tempfile::tempdir().unwrap();
            let mut m = meta();
            spoil(&mut m);
            write_meta(tmp.path(), &m).unwrap();
            std::fs::write(tmp.path().join(POSES_FILE), POSES).unwrap();
            let e = Sequence::open(tmp.path()).unwrap_err();
            assert!(matches!(e, OpenError::Meta { .. }), "{key}: {e}");
            let text = e.to_string();
            assert!(text.contains(META_FILE) && text.contains(key), "{text}");
        }
        // An unknown key and text that is not TOML.
        for (text, says) in [("colour = 3\n", "colour"), ("format = \n", META_FILE)] {
            let tmp = tempfile::tempdir().unwrap();
            std::fs::write(tmp.path().join(META_FILE), text).unwrap();
            let e = Sequence::open(tmp.path()).unwrap_err();
            assert!(matches!(e, OpenError::Meta { .. }), "{e}");
            assert!(e.to_string().contains(says), "{e}");
        }
    }

    #[test]
    fn a_bad_calibration_names_its_key() {
        let tmp = tempfile::tempdir().unwrap();
        let mut m = meta();
        m.camera.fx = -1.0;
        write_meta(tmp.path(), &m).unwrap();
        let e = Sequence::open(tmp.path()).unwrap_err();
        assert!(matches!(e, OpenError::Calibration { .. }), "{e}");
        assert!(e.to_string().contains("fx"), "{e}");
    }

    #[test]
    fn without_poses_or_labels_nothing_says_which_frames_exist() {
        let e = open_error(&[(GATES_FILE, "id,x,y,z,yaw\n")]);
        assert!(matches!(e, OpenError::NoFrames(_)), "{e}");
    }

    #[test]
    fn a_wrong_csv_header_stops_the_open_at_line_1() {
        let e = open_error(&[(POSES_FILE, "t,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n")]);
        assert!(matches!(&e, OpenError::Header { line: 1, .. }), "{e}");
        assert!(e.to_string().contains("poses.csv:1"), "{e}");
        let e = open_error(&[(POSES_FILE, POSES), (GATES_FILE, "id,x,y\n")]);
        assert!(e.to_string().contains("gates.csv:1"), "{e}");
    }

    #[test]
    fn bad_pose_rows_are_issues_of_their_frame_and_keep_later_frames_numbered() {
        let poses = "t_ns,x,y,z,qw,qx,qy,qz\n\
                     0,0,0,1,1,0,0,0\n\
                     10,0,0,1,1,0,0\n\
                     20,zero,0,1,1,0,0,0\n\
                     30,0,0,inf,1,0,0,0\n\
                     -40,0,0,1,1,0,0,0\n\
                     50,0,0,1,2,0,0,0\n\
                     60,0,0,1,1,0,0,0\n\
                     55,0,0,1,1,0,0,0\n\
                     70,0,0,1,1,0,0,0\n";
        let (seq, text, _tmp) = opened(&[(POSES_FILE, poses)]);
        expect_issues(
            &text,
            "poses.csv",
            &[
                (3, "expected 8 fields, found 7"),
                (4, "`x` = `zero` is not a number"),
                (5, "`z` = `inf` is not finite"),
                (6, "not a non-negative integer"),
                (7, "norm 2.000000, not 1"),
                (9, "t_ns 55 does not increase (previous 60)"),
            ],
        );
        assert_eq!(seq.frame_count, 9);
        assert_eq!(
            seq.bad_frames.iter().copied().collect::<Vec<_>>(),
            [1, 2, 3, 4, 5, 7]
        );
        // The last frame keeps its own time.
        assert_eq!(seq.poses.as_ref().unwrap()[8].t_ns, 70);
    }

    #[test]
    fn bad_gate_rows_are_issues_and_timed_gates_form_sets() {
        let gates = "t_ns,id,x,y,z,yaw\n\
                     0,0,3,0,1.5,0\n\
                     0,-1,3,0,1.5,0\n\
                     0,1.5,3,0,1.5,0\n\
                     0,2,3,0,nan,0\n\
                     40000000,0,4,0,1.5,0\n";
        let text = issues(&[(POSES_FILE, POSES), (GATES_FILE, gates)]);
        expect_issues(
            &text,
            "gates.csv",
            &[
                (3, "non-negative integers"),
                (4, "non-negative integers"),
                (5, "is not finite"),
            ],
        );
        let tmp = fixture(&[(POSES_FILE, POSES), (GATES_FILE, gates)]);
        let seq = Sequence::open(tmp.path()).unwrap();
        assert_eq!(seq.gates.sets.len(), 2);
        assert!(!seq.gates.is_static());
        assert!((seq.gates.at(50_000_000)[0].position.x - 4.0).abs() < 1e-12);
    }

    #[test]
    fn bad_label_lines_are_issues_of_their_frame() {
        let labels = "{\"frame\":0,\"gates\":[]}\n\
                      not json\n\
                      {\"frame\":0,\"gates\":[]}\n\
                      {\"frame\":1,\"gates\":[{\"id\":0,\"u\":99,\"v\":3,\"distance\":2,\"orientation\":0}]}\n\
                      {\"frame\":1,\"gates\":[{\"id\":0,\"u\":9,\"v\":3,\"distance\":0,\"orientation\":0}]}\n\
                      \n\
                      {\"frame\":5,\"gates\":[]}\n";
        let (seq, text, _tmp) = opened(&[(POSES_FILE, POSES), (LABELS_FILE, labels)]);
        expect_issues(
            &text,
            "labels.jsonl",
            &[
                (2, "expected"),
                (3, "frame 0 is labelled twice"),
                (4, "outside the 32x24 image"),
                (5, "distance 0 is not positive"),
            ],
        );
        assert!(
            text.iter()
                .any(|i| i.contains("frame 5 has labels but no pose (2 poses)")),
            "{text:?}"
        );
        assert!(seq.bad_frames.contains(&1) && seq.bad_frames.contains(&5));
    }

    #[test]
    fn frames_are_checked_for_presence_decoding_and_size() {
        let tmp = fixture(&[(POSES_FILE, POSES)]);
        std::fs::create_dir_all(tmp.path().join(FRAMES_DIR)).unwrap();
        std::fs::write(frame_path(tmp.path(), 0), b"not a png").unwrap();
        let mut seq = Sequence::open(tmp.path()).unwrap();
        seq.check_frames();
        let text: Vec<String> = seq.issues.iter().map(ToString::to_string).collect();
        assert!(
            text[0].contains("000000.png (frame 0): cannot decode"),
            "{text:?}"
        );
        assert!(
            text[1].contains("000001.png (frame 1): missing frame image"),
            "{text:?}"
        );
        image::RgbImage::new(10, 10)
            .save(frame_path(tmp.path(), 1))
            .unwrap();
        let e = load_frame(&frame_path(tmp.path(), 1), &seq.meta.camera).unwrap_err();
        assert_eq!(e.to_string(), "is 10x10, the calibration says 32x24");
    }

    #[test]
    fn labels_are_derived_only_from_poses_and_gates() {
        let tmp = fixture(&[(POSES_FILE, POSES)]);
        let seq = Sequence::open(tmp.path()).unwrap();
        assert!(matches!(seq.derive_labels(), Err(DeriveError::NoGates(_))));
        let tmp = fixture(&[(LABELS_FILE, "{\"frame\":0,\"gates\":[]}\n")]);
        let seq = Sequence::open(tmp.path()).unwrap();
        assert!(matches!(seq.derive_labels(), Err(DeriveError::NoPoses(_))));
    }

    #[test]
    fn written_files_read_back() {
        let tmp = fixture(&[]);
        let poses: Vec<TimedPose> = (0..3)
            .map(|i| TimedPose {
                t_ns: i * 1000,
                pose: Pose::identity(),
            })
            .collect();
        write_poses(tmp.path(), &poses).unwrap();
        let track = GateTrack {
            sets: vec![(
                0,
                vec![GatePose {
                    id: 3,
                    position: Vector3::new(1.0, 2.0, 1.5),
                    yaw: 0.25,
                }],
            )],
        };
        write_gates(tmp.path(), &track).unwrap();
        let seq = Sequence::open(tmp.path()).unwrap();
        assert!(seq.issues.is_empty(), "{:?}", seq.issues);
        assert_eq!(seq.poses.unwrap(), poses);
        assert_eq!(seq.gates, track);
    }

    /// Two targets of one stem (`W.safetensors` and `W.json`) written at once, over and
    /// over: each ends whole with its own bytes, and no temporary file is left.
    #[test]
    fn atomic_writes_of_one_stem_never_mix() {
        let tmp = tempfile::tempdir().unwrap();
        let targets = ["W.safetensors", "W.json"].map(|n| tmp.path().join(n));
        std::thread::scope(|s| {
            for (i, path) in targets.iter().enumerate() {
                s.spawn(move || {
                    for round in 0..200u32 {
                        let bytes = vec![i as u8; 1000 + round as usize];
                        write_atomic(path, &bytes).unwrap();
                    }
                });
            }
        });
        for (i, path) in targets.iter().enumerate() {
            assert_eq!(std::fs::read(path).unwrap(), vec![i as u8; 1199]);
        }
        let names: Vec<_> = std::fs::read_dir(tmp.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
    }
}
