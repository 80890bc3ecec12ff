//! What every plot shares (the font, the size, the legend, colours, writing the PNG) and
//! the paper's figure: the average error `AE_i` after each task, one line per method.

use std::path::Path;

use anyhow::{Context, anyhow};
use gatelight_learning::study::OrderResults;
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

/// A subset of DejaVu Sans (printable ASCII and a few symbols; licence in
/// processes/assets/DejaVu-LICENSE), so that plots have text on any machine.
const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans-ascii.ttf");

pub(crate) const WIDTH: u32 = 720;
pub(crate) const HEIGHT: u32 = 480;

pub(crate) fn register_font() -> anyhow::Result<()> {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(anyhow!("the plot font in processes/assets does not load"))
    }
}

/// A `w` x `h` PNG at `path` (its folder made): a white canvas that `draw` draws on.
pub(crate) fn write_png(
    path: &Path,
    (w, h): (u32, u32),
    draw: impl for<'b> FnOnce(&DrawingArea<BitMapBackend<'b>, Shift>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    register_font()?;
    let mut pixels = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
        draw(&root)?;
        root.present().map_err(|e| anyhow!("{e}"))?;
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    image::save_buffer(path, &pixels, w, h, image::ExtendedColorType::Rgb8)
        .with_context(|| format!("writing {}", path.display()))
}

/// The series' legend, boxed, at `position`.
pub(crate) fn legend<'a, 'b: 'a>(
    chart: &mut ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    position: SeriesLabelPosition,
) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(position)
        .draw()
        .map_err(|e| anyhow!("{e}"))
}

/// Colours after the paper's figures.
pub(crate) fn colour(method: &str) -> RGBColor {
    match method {
        "offline" => RGBColor(0, 0, 0),
        "naive" => RGBColor(214, 39, 40),
        "predkd" => RGBColor(31, 119, 180),
        "featkd" => RGBColor(44, 160, 44),
        "er" => RGBColor(255, 127, 14),
        "der" => RGBColor(148, 103, 189),
        _ => RGBColor(23, 190, 207),
    }
}

/// Writes the AE evolution of figure `key` in one order as a PNG.
pub fn average_error(
    order: &OrderResults,
    key: &str,
    title: &str,
    path: &Path,
) -> anyhow::Result<()> {
    let tasks = order.levels.len().max(1);
    let series: Vec<(&str, &str, &Vec<f64>)> = order
        .methods
        .iter()
        .filter_map(|m| m.ae.get(key).map(|v| (m.method.key(), m.label.as_str(), v)))
        .filter(|(_, _, v)| !v.is_empty())
        .collect();
    let values = series.iter().flat_map(|(_, _, v)| v.iter().copied());
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let (lo, hi) = if lo.is_finite() && hi > lo {
        let pad = (hi - lo) * 0.08;
        ((lo - pad).max(0.0), hi + pad)
    } else if lo.is_finite() {
        ((lo * 0.9).max(0.0), lo * 1.1 + 1e-3)
    } else {
        (0.0, 1.0)
    };
    write_png(path, (WIDTH, HEIGHT), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.8f64..tasks as f64 + 0.2, lo..hi)
            .map_err(|e| anyhow!("{e}"))?;
        let levels = order.levels.clone();
        chart
            .configure_mesh()
            .x_labels(tasks)
            .x_label_formatter(&|x| {
                let i = x.round() as usize;
                levels
                    .get(i.wrapping_sub(1))
                    .map(|l| format!("task {i} ({l} %)"))
                    .unwrap_or_default()
            })
            .y_desc(format!("average error AE_i ({key})"))
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        for (method, label, v) in &series {
            let c = colour(method);
            let points: Vec<(f64, f64)> = v
                .iter()
                .enumerate()
                .map(|(i, y)| (i as f64 + 1.0, *y))
                .collect();
            chart
                .draw_series(LineSeries::new(points.clone(), c.stroke_width(2)))
                .map_err(|e| anyhow!("{e}"))?
                .label(*label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                });
            chart
                .draw_series(points.iter().map(|p| {
                    Rectangle::new(
                        [
                            (p.0 - 0.03, p.1 - (hi - lo) * 0.006),
                            (p.0 + 0.03, p.1 + (hi - lo) * 0.006),
                        ],
                        c.filled(),
                    )
                }))
                .map_err(|e| anyhow!("{e}"))?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperLeft)
    })
}
