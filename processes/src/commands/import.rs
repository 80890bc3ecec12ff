use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use gatelight_dataset::import::import_pencilnet;
use gatelight_dataset::rosbag::{Bag, ImportSetup};
use gatelight_dataset::sequence::{META_FILE, Sequence};
use gatelight_vision::camera::Calibration;

#[derive(Debug, Args)]
pub struct PencilnetArgs {
    /// Folder with images/ and annotations.json.
    pub src: PathBuf,
    /// New recorded sequence to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Light level of the recording, percent.
    #[arg(long)]
    pub light: f64,
    /// Calibration of the images (TOML, Kalibr YAML or OpenCV YAML); default: the lab's
    /// lens scaled to the images' size.
    #[arg(long)]
    pub camera: Option<PathBuf>,
}

pub fn run(args: &PencilnetArgs) -> anyhow::Result<ExitCode> {
    let camera = args
        .camera
        .as_ref()
        .map(|p| Calibration::load(p).map(|c| c.camera))
        .transpose()?;
    let report = import_pencilnet(&args.src, &args.out, args.light, camera)
        .with_context(|| format!("importing {}", args.src.display()))?;
    for issue in &report.skipped {
        eprintln!("skipped: {issue}");
    }
    println!(
        "imported {} images into {}; skipped {}",
        report.imported,
        args.out.display(),
        report.skipped.len()
    );
    Ok(ExitCode::SUCCESS)
}

#[derive(Debug, Args)]
pub struct McapArgs {
    /// The rosbag2 bag (an .mcap file; for a bag folder, the .mcap inside it).
    pub bag: PathBuf,
    /// List the bag's topics with their types and message counts, as `ros2 bag info`
    /// does, and stop.
    #[arg(long)]
    pub list: bool,
    /// With --list: print JSON instead of a table.
    #[arg(long, requires = "list")]
    pub json: bool,
    /// The camera topic: sensor_msgs/msg/Image (mono8, mono16, rgb8, rgb16, bgr8, bgr16,
    /// rgba8, bgra8) or sensor_msgs/msg/CompressedImage (JPEG, PNG).
    #[arg(long, required_unless_present = "list")]
    pub image_topic: Option<String>,
    /// The drone's pose in the gates' world frame: nav_msgs/msg/Odometry,
    /// geometry_msgs/msg/PoseStamped, PoseWithCovarianceStamped or TransformStamped (a
    /// motion-capture subject).
    #[arg(long, required_unless_present = "list")]
    pub pose_topic: Option<String>,
    /// The new recorded sequence.
    #[arg(long, required_unless_present = "list")]
    pub out: Option<PathBuf>,
    /// The camera's calibration (gatelight TOML, Kalibr camchain, OpenCV K/D), scaled to
    /// the stored size, with its extrinsics (or --extrinsics) [default: the lab's lens and
    /// mount].
    #[arg(long, alias = "calibration", conflicts_with = "like")]
    pub camera: Option<PathBuf>,
    /// A calibration file whose `[extrinsics]` apply.
    #[arg(long, requires = "camera")]
    pub extrinsics: Option<PathBuf>,
    /// Or the calibration, extrinsics, gate geometry, labelling range and light of a
    /// recorded sequence.
    #[arg(long)]
    pub like: Option<PathBuf>,
    /// The gates a team measured (gates.csv, docs/DATA.md), copied in for `gatelight
    /// label`.
    #[arg(long)]
    pub gates: Option<PathBuf>,
    /// Store frames at this size (e.g. 320x240) [default: the bag's].
    #[arg(long)]
    pub size: Option<crate::cli::Size>,
    /// The hall's light level, percent of full [default: the --like recording's, else 100].
    #[arg(long, alias = "light")]
    pub light_percent: Option<f64>,
    /// The widest gap between the two poses a frame's pose is interpolated from (ms).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    pub max_gap_ms: u64,
}

pub fn run_mcap(args: &McapArgs) -> anyhow::Result<ExitCode> {
    let bag = Bag::open(&args.bag)?;
    if args.list {
        return list(&bag, args.json);
    }
    let (Some(image_topic), Some(pose_topic), Some(out)) =
        (&args.image_topic, &args.pose_topic, &args.out)
    else {
        anyhow::bail!("--image-topic, --pose-topic and --out are needed to import");
    };
    if out.join(META_FILE).exists() {
        anyhow::bail!(
            "{}: already holds a recording (sequence.toml); import into a new folder",
            out.display()
        );
    }
    if let Some(g) = &args.gates {
        // Checked before anything is written.
        gatelight_dataset::sequence::check_gates_file(g).map_err(anyhow::Error::msg)?;
    }
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "flight".into());
    let mut setup = ImportSetup {
        max_gap_ns: args.max_gap_ms * 1_000_000,
        size: args.size.map(|s| (s.width, s.height)),
        ..ImportSetup::new(image_topic, pose_topic, &name)
    };
    if let Some(like) = &args.like {
        let seq = Sequence::open(like)
            .with_context(|| format!("opening the recording {}", like.display()))?;
        setup.camera = Some(seq.meta.camera);
        setup.extrinsics = seq.extrinsics;
        setup.gate = seq.meta.gate;
        setup.label = seq.meta.label;
        setup.light_percent = seq.meta.light_percent;
    } else if let Some(path) = &args.camera {
        let (camera, extrinsics) =
            Calibration::load_with_extrinsics(path, args.extrinsics.as_deref())?;
        setup.camera = Some(camera);
        setup.extrinsics = extrinsics;
    }
    if let Some(l) = args.light_percent {
        anyhow::ensure!(
            l > 0.0 && l <= 100.0,
            "--light-percent {l} is outside (0, 100]"
        );
        setup.light_percent = l;
    }
    let info = bag.info()?;
    let total = info
        .topics
        .iter()
        .find(|t| &t.topic == image_topic)
        .map_or(0, |t| t.count);
    let bar = crate::progress::bar(total, "import");
    let report =
        gatelight_dataset::rosbag::import(&bag, &info, out, &setup, |n| bar.set_position(n))
            .with_context(|| format!("importing {}", args.bag.display()))?;
    bar.finish_and_clear();
    if report.frames > 0
        && let Some(g) = &args.gates
    {
        let to = out.join(gatelight_dataset::sequence::GATES_FILE);
        std::fs::read(g)
            .and_then(|b| gatelight_dataset::sequence::write_atomic(&to, &b))
            .with_context(|| format!("copying the gates {} to {}", g.display(), to.display()))?;
    }
    for s in &report.skipped {
        eprintln!("skipped: {s}");
    }
    if report.skipped_count > report.skipped.len() {
        eprintln!(
            "skipped: {} more",
            report.skipped_count - report.skipped.len()
        );
    }
    let rows = [
        (
            format!("image messages on {image_topic}"),
            report.image_messages as usize,
        ),
        (format!("poses on {pose_topic}"), report.poses),
        ("frames written".into(), report.frames),
        ("frames without a pose".into(), report.no_pose),
        (
            "frames not after the one before".into(),
            report.out_of_order,
        ),
        ("messages skipped (bad)".into(), report.skipped_count),
    ];
    let width = rows.iter().map(|(k, _)| k.len()).max().unwrap_or(0);
    for (k, v) in rows {
        println!("{k:<width$}  {v:>8}");
    }
    if report.frames == 0 {
        anyhow::bail!(
            "{}: no frame of `{image_topic}` had a pose on `{pose_topic}` within {} ms",
            args.bag.display(),
            args.max_gap_ms
        );
    }
    println!("wrote {}", out.display());
    if let Some(why) = &report.stopped {
        eprintln!("error: the import stopped early, every frame before kept: {why}");
        return Ok(ExitCode::FAILURE);
    }
    if args.gates.is_some() {
        println!("next: gatelight label {}", out.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn list(bag: &Bag, json: bool) -> anyhow::Result<ExitCode> {
    let info = bag.info()?;
    if json {
        println!("{}", serde_json::to_string_pretty(&info)?);
    } else {
        let first = info.topics.iter().map(|t| t.first_ns).min().unwrap_or(0);
        let last = info.topics.iter().map(|t| t.last_ns).max().unwrap_or(0);
        println!("Files:     {}", bag.path().display());
        println!("Duration:  {:.3} s", (last - first) as f64 / 1e9);
        println!("Messages:  {}", info.messages);
        println!(
            "{:<40} {:<44} {:>8} {:>9}",
            "Topic", "Type", "Count", "Rate (Hz)"
        );
        for t in &info.topics {
            let span = (t.last_ns - t.first_ns) as f64 / 1e9;
            let rate = if t.count > 1 && span > 0.0 {
                format!("{:.1}", (t.count - 1) as f64 / span)
            } else {
                "-".into()
            };
            let ty = if t.message_encoding == gatelight_dataset::rosbag::CDR {
                t.type_name.clone()
            } else {
                format!("{} ({})", t.type_name, t.message_encoding)
            };
            println!("{:<40} {:<44} {:>8} {:>9}", t.topic, ty, t.count, rate);
        }
    }
    if let Some(d) = &info.damage {
        eprintln!("error: the bag is damaged; listed up to there: {d}");
        return Ok(ExitCode::FAILURE);
    }
    Ok(ExitCode::SUCCESS)
}
