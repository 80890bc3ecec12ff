use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use gatelight_dataset::collection::Dataset;

#[derive(Debug, Args)]
pub struct CheckArgs {
    /// A recorded sequence, or a folder of sequences.
    pub dir: PathBuf,
    /// Skip decoding every frame (faster; checks only the text files).
    #[arg(long)]
    pub no_frames: bool,
}

pub fn run(args: &CheckArgs) -> anyhow::Result<ExitCode> {
    let mut dataset = Dataset::open(&args.dir)?;
    if !args.no_frames {
        for s in &mut dataset.sequences {
            s.check_frames();
        }
    }
    let mut problems = 0;
    for issue in dataset.issues() {
        println!("{issue}");
        problems += 1;
    }
    println!(
        "{:<28} {:>6} {:>7} {:>7} {:>6}",
        "sequence", "light", "frames", "labels", "bad"
    );
    for s in &dataset.sequences {
        let labelled = s.labels.as_ref().map_or(0, |l| l.len());
        println!(
            "{:<28} {:>5}% {:>7} {:>7} {:>6}",
            s.meta.name,
            s.meta.light_percent,
            s.frame_count,
            labelled,
            s.bad_frames.len()
        );
    }
    if problems == 0 {
        println!("ok: no problems found");
        Ok(ExitCode::SUCCESS)
    } else {
        println!("{problems} problems found; loaders skip the frames named above");
        Ok(ExitCode::FAILURE)
    }
}
