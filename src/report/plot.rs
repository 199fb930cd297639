//! PNG plots for demo and reproduction reports (plotters, bitmap backend). The font is
//! embedded (DejaVu Sans, see `assets/fonts/DejaVu-LICENSE`) so plots render the same on any
//! machine, with or without system fonts.

use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

#[derive(Debug, thiserror::Error)]
#[error("plot {path}: {problem}")]
pub struct PlotError {
    pub path: String,
    pub problem: String,
}

fn font() {
    REGISTER.call_once(|| {
        // A failure here shows up as missing text, never as a crash.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

fn err(path: &Path, e: impl std::fmt::Display) -> PlotError {
    PlotError {
        path: path.display().to_string(),
        problem: e.to_string(),
    }
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// The padded range of `values` widened to include `pad_to`; (0, 1) when nothing is finite.
fn span(values: impl Iterator<Item = f64>, pad_to: (f64, f64)) -> (f64, f64) {
    let (mut lo, mut hi) = pad_to;
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    (lo - pad, hi + pad)
}

/// Labels in order of first appearance.
fn unique_labels<'a>(labels: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
    let mut out: Vec<&str> = Vec::new();
    for l in labels {
        if !out.contains(&l) {
            out.push(l);
        }
    }
    out
}

type Chart<'a, 'b> = ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Draws the legend at `position` and writes the PNG.
fn finish<'a, 'b: 'a>(
    mut chart: Chart<'a, 'b>,
    root: &DrawingArea<BitMapBackend<'b>, Shift>,
    position: SeriesLabelPosition,
    path: &Path,
) -> Result<(), PlotError> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(path, e))?;
    root.present().map_err(|e| err(path, e))
}

/// Reward-vs-cost scatter (normalized), one colour per label, the safe region (cost ≤ 1)
/// shaded.
pub fn reward_cost_scatter(path: &Path, title: &str, points: &[(String, f64, f64)]) -> Result<(), PlotError> {
    font();
    let root = BitMapBackend::new(path, (800, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(path, e))?;
    let (x0, x1) = span(points.iter().map(|p| p.1), (0.0, 1.2));
    let (y0, y1) = span(points.iter().map(|p| p.2), (0.0, 1.0));
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(56)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(path, e))?;
    chart
        .configure_mesh()
        .x_desc("normalized cost (≤ 1 is safe)")
        .y_desc("normalized reward")
        .draw()
        .map_err(|e| err(path, e))?;
    chart
        .draw_series(std::iter::once(Rectangle::new(
            [(x0, y0), (1.0f64.min(x1), y1)],
            RGBColor(44, 160, 44).mix(0.12).filled(),
        )))
        .map_err(|e| err(path, e))?;
    for (i, l) in unique_labels(points.iter().map(|p| p.0.as_str()))
        .into_iter()
        .enumerate()
    {
        let c = COLORS[i % COLORS.len()];
        chart
            .draw_series(
                points
                    .iter()
                    .filter(|p| p.0 == l)
                    .map(|p| Circle::new((p.1, p.2), 7, c.filled())),
            )
            .map_err(|e| err(path, e))?
            .label(l)
            .legend(move |(x, y)| Circle::new((x, y), 6, c.filled()));
    }
    finish(chart, &root, SeriesLabelPosition::UpperLeft, path)
}

/// Line plot of named series of (x, y) points.
pub fn curves(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<(), PlotError> {
    font();
    let root = BitMapBackend::new(path, (800, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(path, e))?;
    let all = || series.iter().flat_map(|s| s.1.iter());
    let (x0, x1) = span(all().map(|p| p.0), (f64::INFINITY, f64::NEG_INFINITY));
    let (y0, y1) = span(all().map(|p| p.1), (f64::INFINITY, f64::NEG_INFINITY));
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(40)
        .y_label_area_size(64)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(path, e))?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .draw()
        .map_err(|e| err(path, e))?;
    for (i, (name, pts)) in series.iter().enumerate() {
        let c = COLORS[i % COLORS.len()];
        chart
            .draw_series(LineSeries::new(
                pts.iter().copied().filter(|p| p.1.is_finite()),
                c.stroke_width(2),
            ))
            .map_err(|e| err(path, e))?
            .label(name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
    }
    finish(chart, &root, SeriesLabelPosition::UpperRight, path)
}

/// Labelled points plus labelled reference lines on one chart.
pub fn points_and_lines(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    points: &[(String, f64, f64)],
    lines: &[(String, Vec<(f64, f64)>)],
) -> Result<(), PlotError> {
    font();
    let root = BitMapBackend::new(path, (800, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(path, e))?;
    let xs = points
        .iter()
        .map(|p| p.1)
        .chain(lines.iter().flat_map(|l| l.1.iter().map(|p| p.0)));
    let ys = points
        .iter()
        .map(|p| p.2)
        .chain(lines.iter().flat_map(|l| l.1.iter().map(|p| p.1)));
    let (x0, x1) = span(xs, (f64::INFINITY, f64::NEG_INFINITY));
    let (y0, y1) = span(ys, (0.0, f64::NEG_INFINITY));
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(path, e))?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .draw()
        .map_err(|e| err(path, e))?;
    for (i, l) in unique_labels(points.iter().map(|p| p.0.as_str()))
        .into_iter()
        .enumerate()
    {
        let c = COLORS[i % COLORS.len()];
        chart
            .draw_series(
                points
                    .iter()
                    .filter(|p| p.0 == l)
                    .map(|p| Circle::new((p.1, p.2), 4, c.mix(0.7).filled())),
            )
            .map_err(|e| err(path, e))?
            .label(l)
            .legend(move |(x, y)| Circle::new((x, y), 5, c.filled()));
    }
    for (name, pts) in lines {
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), BLACK.stroke_width(1)))
            .map_err(|e| err(path, e))?
            .label(name.as_str())
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], BLACK));
    }
    finish(chart, &root, SeriesLabelPosition::UpperLeft, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_are_real_pngs() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("scatter.png");
        reward_cost_scatter(
            &a,
            "test",
            &[
                ("SDQC".into(), 0.4, 0.7),
                ("FISOR".into(), 1.3, 0.5),
                ("SDQC".into(), 0.5, 0.6),
            ],
        )
        .unwrap();
        let b = dir.path().join("curves.png");
        curves(
            &b,
            "loss",
            "step",
            "loss",
            &[("q".into(), vec![(0.0, 1.0), (1.0, 0.5), (2.0, 0.25)])],
        )
        .unwrap();
        if let Ok(keep) = std::env::var("WARDEN_KEEP_PLOTS") {
            std::fs::copy(&a, format!("{keep}/scatter.png")).unwrap();
        }
        for p in [a, b] {
            let bytes = std::fs::read(&p).unwrap();
            assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}", p.display());
            assert!(bytes.len() > 5_000, "{} has content", p.display());
        }
    }
}
