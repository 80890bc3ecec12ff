//! `experiment report`: results.json, report.md with the paper's tables beside ours, and
//! the average-error plots.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use gatelight_learning::methods::MethodKind;
use gatelight_learning::study::{
    MeanStd, MethodResults, Order, OrderResults, Profile, RunFile, StudyResults, aggregate,
    paper_final, paper_le_fm,
};

use crate::common::plots;

/// The plotted figures: the paper's three errors (cell-averaged, its units) and AP.
const PLOTTED: [(&str, &str); 4] = [
    ("E_c_cells", "E_c"),
    ("E_d_cells", "E_d"),
    ("E_theta_cells", "E_theta"),
    ("AP", "AP"),
];

/// Reads every run of the study folder, writes results.json, report.md and plots/.
pub fn write(dir: &Path) -> anyhow::Result<StudyResults> {
    let profile_path = dir.join("profile.toml");
    let text = std::fs::read_to_string(&profile_path).with_context(|| {
        format!(
            "{} is not a study folder (no readable profile.toml)",
            dir.display()
        )
    })?;
    let profile = Profile::parse(&text, &profile_path.display().to_string())?;
    let runs = read_runs(&dir.join("runs"))?;
    let orders = orders_of(&runs)?;
    let results = aggregate(&profile.name, &orders, &runs);
    let json = dir.join("results.json");
    gatelight_dataset::sequence::write_atomic(
        &json,
        serde_json::to_string_pretty(&results)?.as_bytes(),
    )
    .with_context(|| format!("writing {}", json.display()))?;
    let mut plot_files = Vec::new();
    for o in &results.orders {
        for (key, name) in PLOTTED {
            let file = format!("plots/ae-{}-{}.png", o.order, key);
            plots::average_error(
                o,
                key,
                &format!("{}: average error of {name}", o.label),
                &dir.join(&file),
            )?;
            plot_files.push((o.order.clone(), name, file));
        }
    }
    let md = markdown(&profile, &results, &runs, &plot_files);
    let path = dir.join("report.md");
    gatelight_dataset::sequence::write_atomic(&path, md.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(results)
}

fn read_runs(dir: &Path) -> anyhow::Result<Vec<RunFile>> {
    let mut runs = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(runs);
    };
    let mut paths: Vec<_> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    paths.sort();
    for p in paths {
        match RunFile::read(&p) {
            Ok(r) => runs.push(r),
            Err(e) => tracing::warn!("left out of the report: {e}"),
        }
    }
    Ok(runs)
}

/// The orders the runs were made in, b2d and d2b first; Offline alone gives b2d.
fn orders_of(runs: &[RunFile]) -> anyhow::Result<Vec<Order>> {
    let mut names: Vec<String> = runs
        .iter()
        .filter(|r| r.result.method != MethodKind::Offline)
        .map(|r| r.order.clone())
        .collect();
    names.sort_by_key(|n| match n.as_str() {
        "b2d" => (0, n.clone()),
        "d2b" => (1, n.clone()),
        _ => (2, n.clone()),
    });
    names.dedup();
    if names.is_empty() {
        names.push("b2d".into());
    }
    names.iter().map(|n| Ok(n.parse::<Order>()?)).collect()
}

/// A figure of one section of the results: `final`, `LE` or `FM`.
fn figure_of<'a>(m: &'a MethodResults, section: &str, key: &str) -> Option<&'a MeanStd> {
    match section {
        "final" => m.final_figures.get(key),
        "LE" => m.le.get(key),
        _ => m.fm.get(key),
    }
}

fn ms(m: &MethodResults, section: &str, key: &str, digits: usize) -> String {
    match figure_of(m, section, key) {
        Some(s) if m.seeds.len() > 1 => format!("{:.*} ± {:.*}", digits, s.mean, digits, s.std),
        Some(s) => format!("{:.*}", digits, s.mean),
        None => "–".into(),
    }
}

fn mean_of(m: &MethodResults, section: &str, key: &str) -> Option<f64> {
    figure_of(m, section, key).map(|s| s.mean)
}

fn markdown(
    profile: &Profile,
    results: &StudyResults,
    runs: &[RunFile],
    plots: &[(String, &str, String)],
) -> String {
    let mut s = String::new();
    let hours: f64 = runs.iter().map(|r| r.result.seconds).sum::<f64>() / 3600.0;
    let _ = writeln!(
        s,
        "# Continual-learning study: profile `{}`\n",
        profile.name
    );
    let _ = writeln!(
        s,
        "{}.\n\n{} runs, {:.2} h of training and evaluation in all. Written by `gatelight experiment report`.\n",
        profile.description,
        runs.len(),
        hours
    );
    let _ = writeln!(
        s,
        "Our errors are per gate (E_c in pixels of the 160x120 input, E_d in metres, E_theta in radians) and, in the paper's units, averaged over all grid cells (`cells`: x, y in cell units). The paper's figures are on its real data (5 seeds); they are there to compare trends, not values. Mean ± standard deviation over seeds.\n"
    );
    for o in &results.orders {
        let _ = writeln!(
            s,
            "## {} ({})\n",
            o.label,
            o.levels
                .iter()
                .map(|l| format!("{l} %"))
                .collect::<Vec<_>>()
                .join(" → ")
        );
        let _ = writeln!(s, "### Final figures (union of every task's test set)\n");
        let _ = writeln!(
            s,
            "| method | seeds | E_c px | E_d m | E_theta rad | AP | AP_centre | E_c cells | E_d cells | E_theta cells | paper E_c / E_d / E_theta / AP |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|");
        for m in &o.methods {
            let paper = paper_final(&o.order, m.method)
                .map(|p| format!("{} / {} / {} / {}", p[0], p[1], p[2], p[3]))
                .unwrap_or_else(|| "–".into());
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                m.label,
                m.seeds.len(),
                ms(m, "final", "E_c_px", 1),
                ms(m, "final", "E_d_m", 2),
                ms(m, "final", "E_theta_rad", 3),
                ms(m, "final", "AP", 3),
                ms(m, "final", "AP_centre", 3),
                ms(m, "final", "E_c_cells", 4),
                ms(m, "final", "E_d_cells", 4),
                ms(m, "final", "E_theta_cells", 4),
                paper
            );
        }
        let _ = writeln!(
            s,
            "\n### Learning error (LE) and forgetting (FM), cell-averaged as in the paper\n"
        );
        let _ = writeln!(
            s,
            "| method | LE E_c | LE E_d | LE E_theta | FM E_c | FM E_d | FM E_theta | LE AP | FM AP | paper LE | paper FM |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|");
        for m in o.methods.iter().filter(|m| m.method != MethodKind::Offline) {
            let (ple, pfm) = paper_le_fm(&o.order, m.method)
                .map(|(l, f)| {
                    (
                        format!("{} / {} / {}", l[0], l[1], l[2]),
                        format!("{} / {} / {}", f[0], f[1], f[2]),
                    )
                })
                .unwrap_or_else(|| ("–".into(), "–".into()));
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                m.label,
                ms(m, "LE", "E_c_cells", 4),
                ms(m, "LE", "E_d_cells", 4),
                ms(m, "LE", "E_theta_cells", 4),
                ms(m, "FM", "E_c_cells", 4),
                ms(m, "FM", "E_d_cells", 4),
                ms(m, "FM", "E_theta_cells", 4),
                ms(m, "LE", "AP", 3),
                ms(m, "FM", "AP", 3),
                ple,
                pfm
            );
        }
        let _ = writeln!(s, "\n### Average error after each task\n");
        for (order, name, file) in plots.iter().filter(|(ord, _, _)| *ord == o.order) {
            let _ = writeln!(s, "![{order}: AE of {name}]({file})");
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(s, "## The paper's findings on this data\n");
    let _ = writeln!(s, "| finding | holds | evidence |");
    let _ = writeln!(s, "|---|---|---|");
    for (finding, holds, evidence) in findings(results) {
        let mark = match holds {
            Some(true) => "yes",
            Some(false) => "**no**",
            None => "not run",
        };
        let _ = writeln!(s, "| {finding} | {mark} | {evidence} |");
    }
    s
}

fn method(o: &OrderResults, m: MethodKind) -> Option<&MethodResults> {
    o.methods.iter().find(|x| x.method == m)
}

/// The paper's qualitative findings, checked on the final figures.
pub fn findings(results: &StudyResults) -> Vec<(String, Option<bool>, String)> {
    let mut out = Vec::new();
    let order = |name: &str| results.orders.iter().find(|o| o.order == name);
    for o in &results.orders {
        let ap = |m: &MethodResults| mean_of(m, "final", "AP").unwrap_or(f64::NAN);
        let best = o
            .methods
            .iter()
            .max_by(|a, b| ap(a).total_cmp(&ap(b)))
            .map(|m| m.method);
        let offline = method(o, MethodKind::Offline);
        out.push((
            format!("{}: Offline has the best final AP", o.label),
            offline.map(|_| best == Some(MethodKind::Offline)),
            o.methods
                .iter()
                .map(|m| format!("{} {:.3}", m.label, ap(m)))
                .collect::<Vec<_>>()
                .join(", "),
        ));
        let fm = |m: &MethodResults| {
            ["E_c_cells", "E_d_cells", "E_theta_cells"]
                .iter()
                .filter_map(|k| mean_of(m, "FM", k))
                .sum::<f64>()
        };
        let sequential: Vec<&MethodResults> = o
            .methods
            .iter()
            .filter(|m| m.method != MethodKind::Offline)
            .collect();
        let most = sequential
            .iter()
            .max_by(|a, b| fm(a).total_cmp(&fm(b)))
            .map(|m| m.method);
        out.push((
            format!(
                "{}: Naive forgets most (highest FM summed over E_c, E_d, E_theta)",
                o.label
            ),
            method(o, MethodKind::Naive).map(|_| most == Some(MethodKind::Naive)),
            sequential
                .iter()
                .map(|m| format!("{} {:.4}", m.label, fm(m)))
                .collect::<Vec<_>>()
                .join(", "),
        ));
    }
    if let Some(o) = order("b2d") {
        let (naive, derpp) = (method(o, MethodKind::Naive), method(o, MethodKind::DerPp));
        let (holds, evidence) = match (naive, derpp) {
            (Some(n), Some(d)) => {
                let mut all = true;
                let mut ev = Vec::new();
                for (k, higher) in [
                    ("E_c_px", false),
                    ("E_d_m", false),
                    ("E_theta_rad", false),
                    ("AP", true),
                ] {
                    let (a, b) = (
                        mean_of(d, "final", k).unwrap_or(f64::NAN),
                        mean_of(n, "final", k).unwrap_or(f64::NAN),
                    );
                    all &= if higher { a > b } else { a < b };
                    ev.push(format!("{k} {a:.3} vs {b:.3}"));
                }
                (Some(all), ev.join(", "))
            }
            _ => (None, String::new()),
        };
        out.push((
            "Bright-to-Dark: DER++ beats Naive on every final metric".into(),
            holds,
            evidence,
        ));
    }
    if let (Some(b), Some(d)) = (order("b2d"), order("d2b")) {
        let mut better = 0;
        let mut compared = 0;
        let mut ev = Vec::new();
        for m in &b.methods {
            if m.method == MethodKind::Offline {
                continue;
            }
            if let (Some(x), Some(y)) = (
                mean_of(m, "final", "AP"),
                method(d, m.method).and_then(|n| mean_of(n, "final", "AP")),
            ) {
                compared += 1;
                if x > y {
                    better += 1;
                }
                ev.push(format!("{} {x:.3} vs {y:.3}", m.label));
            }
        }
        out.push((
            "Bright-to-Dark ends better than Dark-to-Bright (final AP, most methods)".into(),
            (compared > 0).then_some(better * 2 > compared),
            ev.join(", "),
        ));
    }
    out
}

/// The summary table at the end of a study.
pub fn print_summary(results: &StudyResults) {
    for o in &results.orders {
        println!("\n{} ({})", o.label, o.order);
        println!(
            "{:<8} {:>5} {:>16} {:>16} {:>14} {:>16}",
            "method", "seeds", "AP", "E_c px", "E_d m", "E_theta rad"
        );
        for m in &o.methods {
            println!(
                "{:<8} {:>5} {:>16} {:>16} {:>14} {:>16}",
                m.label,
                m.seeds.len(),
                ms(m, "final", "AP", 3),
                ms(m, "final", "E_c_px", 1),
                ms(m, "final", "E_d_m", 2),
                ms(m, "final", "E_theta_rad", 3)
            );
        }
    }
}
