use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use gatelight_dataset::sequence::{Sequence, write_labels};

#[derive(Debug, Args)]
pub struct LabelArgs {
    /// A recorded sequence (folder with sequence.toml, poses.csv, gates.csv).
    pub dir: PathBuf,
    /// Compare with the existing labels.jsonl instead of writing it.
    #[arg(long)]
    pub check: bool,
}

pub fn run(args: &LabelArgs) -> anyhow::Result<ExitCode> {
    let seq =
        Sequence::open(&args.dir).with_context(|| format!("opening {}", args.dir.display()))?;
    for issue in &seq.issues {
        tracing::warn!("{issue}");
    }
    let derived = seq.derive_labels()?;
    let gates: usize = derived.iter().map(|f| f.gates.len()).sum();
    if args.check {
        let Some(existing) = &seq.labels else {
            anyhow::bail!("{}: no labels.jsonl to compare with", args.dir.display());
        };
        let mut worst_px: f64 = 0.0;
        let mut mismatched = Vec::new();
        for f in &derived {
            let old = existing.get(&f.frame).map(Vec::as_slice).unwrap_or(&[]);
            let same_ids =
                old.len() == f.gates.len() && old.iter().zip(&f.gates).all(|(a, b)| a.id == b.id);
            if !same_ids {
                mismatched.push(f.frame);
                continue;
            }
            for (a, b) in old.iter().zip(&f.gates) {
                worst_px = worst_px.max((a.u - b.u).abs()).max((a.v - b.v).abs());
            }
        }
        println!(
            "{} frames, {gates} gates; {} frames with other gates; largest centre difference {worst_px:.2e} px",
            derived.len(),
            mismatched.len()
        );
        return Ok(if mismatched.is_empty() && worst_px < 0.01 {
            ExitCode::SUCCESS
        } else {
            ExitCode::FAILURE
        });
    }
    write_labels(&args.dir, &derived)
        .with_context(|| format!("writing labels into {}", args.dir.display()))?;
    println!(
        "{}: labelled {} frames, {gates} visible gates",
        args.dir.join("labels.jsonl").display(),
        derived.len()
    );
    Ok(ExitCode::SUCCESS)
}
