//! `gatelight map --plot`: each confirmed gate's error against the truth and its
//! uncertainty over the flight, so that a user can see a gate converge.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::anyhow;
use plotters::prelude::*;

use super::HistoryRow;
use crate::common::plots::{HEIGHT, WIDTH, legend, write_png};

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// Two panels over time: the error of each confirmed gate (metres to the nearest true
/// gate) and its standard deviation in its worst direction; a gate's line starts when it
/// is confirmed.
pub fn write(history: &[HistoryRow], title: &str, path: &Path) -> anyhow::Result<()> {
    let mut gates: BTreeMap<u32, Vec<&HistoryRow>> = BTreeMap::new();
    for r in history.iter().filter(|r| r.confirmed) {
        gates.entry(r.id).or_default().push(r);
    }
    let end = history.iter().map(|r| r.time_s).fold(1e-3, f64::max);
    let top = |pick: fn(&HistoryRow) -> Option<f64>| {
        gates
            .values()
            .flatten()
            .filter_map(|r| pick(r))
            .fold(0.1, f64::max)
            .min(5.0)
            * 1.05
    };
    write_png(path, (WIDTH * 2, HEIGHT), |root| {
        let root = root
            .titled(title, ("sans-serif", 16))
            .map_err(|e| anyhow!("{e}"))?;
        let panels = root.split_evenly((1, 2));
        type Pick = fn(&HistoryRow) -> Option<f64>;
        let picks: [(&str, Pick); 2] = [
            ("error against the truth (m)", |r| r.error_m),
            ("standard deviation, worst direction (m)", |r| {
                Some(r.sigma_max_m)
            }),
        ];
        for (panel, (desc, pick)) in panels.iter().zip(picks) {
            let mut chart = ChartBuilder::on(panel)
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(50)
                .build_cartesian_2d(0f64..end, 0f64..top(pick))
                .map_err(|e| anyhow!("{e}"))?;
            chart
                .configure_mesh()
                .x_desc("time (s)")
                .y_desc(desc)
                .draw()
                .map_err(|e| anyhow!("{e}"))?;
            for (k, (id, rows)) in gates.iter().enumerate() {
                let c = PALETTE[k % PALETTE.len()];
                let points: Vec<(f64, f64)> = rows
                    .iter()
                    .filter_map(|r| pick(r).map(|v| (r.time_s, v)))
                    .collect();
                chart
                    .draw_series(LineSeries::new(points, c.stroke_width(2)))
                    .map_err(|e| anyhow!("{e}"))?
                    .label(format!("gate {id}"))
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                    });
            }
            if !gates.is_empty() {
                legend(&mut chart, SeriesLabelPosition::UpperRight)?;
            }
        }
        Ok(())
    })
}
