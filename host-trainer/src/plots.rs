//! Figures as PNG and SVG (plotters): grouped bars with min-max whiskers (Figs. 9, 10, 12,
//! 13) and lines (Fig. 11), the legend in a panel right of the plot; the y axis of a rate
//! stops at 100 %. Text in PNGs needs a TrueType font: the first of
//! [`FONT_PATHS`] found is used; without one, only the SVGs are written (their text is
//! rendered by the viewer) and a warning says so.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;

/// Where a TrueType font is looked for (Debian's fonts-dejavu-core first).
pub const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

fn font_ready() -> bool {
    static READY: OnceLock<bool> = OnceLock::new();
    *READY.get_or_init(|| {
        for p in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        log::warn!("no TrueType font found in {FONT_PATHS:?}: writing SVG figures only");
        false
    })
}

/// One bar: a value and an optional whisker (low, high).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bar {
    /// Height of the bar.
    pub value: f64,
    /// Whisker, e.g. min-max or a confidence interval.
    pub whisker: Option<(f64, f64)>,
}

/// A grouped bar chart: `groups` along x (e.g. task sets), one bar per series in each
/// group (e.g. methods); `bars[series][group]`, `None` where there is nothing to show.
#[derive(Clone, Debug)]
pub struct BarChart {
    /// Title.
    pub title: String,
    /// Label of the y axis.
    pub y_label: String,
    /// Group names.
    pub groups: Vec<String>,
    /// Series names.
    pub series: Vec<String>,
    /// `bars[series][group]`.
    pub bars: Vec<Vec<Option<Bar>>>,
    /// The values are rates in percent: the y axis stops at 100.
    pub rate: bool,
}

/// A line chart: x values and one line per series, `ys[series][i]`; a non-finite value is a
/// point the series does not have (left out of its line).
#[derive(Clone, Debug)]
pub struct LineChart {
    /// Title.
    pub title: String,
    /// Label of the x axis.
    pub x_label: String,
    /// Label of the y axis.
    pub y_label: String,
    /// x values.
    pub xs: Vec<f64>,
    /// Series names.
    pub series: Vec<String>,
    /// `ys[series][i]`, with optional whiskers.
    pub ys: Vec<Vec<Bar>>,
    /// The values are rates in percent: the y axis stops at 100.
    pub rate: bool,
}

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// The top of the y axis: the tallest bar or whisker times `headroom` (1 if all are zero),
/// at most 100 for rates in percent.
fn y_max<'a>(bars: impl Iterator<Item = &'a Bar>, headroom: f64, rate: bool) -> f64 {
    let m = bars
        .map(|b| b.whisker.map_or(b.value, |w| w.1.max(b.value)))
        .fold(0.0f64, f64::max);
    let top = if m > 0.0 { m * headroom } else { 1.0 };
    if rate {
        top.min(100.0)
    } else {
        top
    }
}

/// Width in pixels of the legend's panel, right of the plot.
const LEGEND_WIDTH: u32 = 190;

/// Paints a figure white and splits it into the plot and the legend's panel on its right
/// (legends never cover the data).
fn blank_with_legend<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
) -> Result<(DrawingArea<DB, Shift>, DrawingArea<DB, Shift>)>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let width = root.dim_in_pixel().0;
    Ok(root.split_horizontally(width.saturating_sub(LEGEND_WIDTH)))
}

/// The legend: one row per series, its colour's mark beside its name, in the panel.
fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    series: &[String],
    line: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    for (s, name) in series.iter().enumerate() {
        let color = COLORS[s % COLORS.len()];
        let y = 60 + 24 * s as i32;
        if line {
            area.draw(&PathElement::new(
                vec![(8, y), (26, y)],
                color.stroke_width(2),
            ))
        } else {
            area.draw(&Rectangle::new([(8, y - 6), (22, y + 6)], color.filled()))
        }?;
        area.draw(&Text::new(
            name.clone(),
            (32, y - 8),
            ("sans-serif", 14).into_font(),
        ))?;
    }
    Ok(())
}

fn draw_bars<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, c: &BarChart) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let (plot, legend) = blank_with_legend(root)?;
    let top = y_max(c.bars.iter().flatten().flatten(), 1.1, c.rate);
    let n_groups = c.groups.len().max(1);
    let n_series = c.series.len().max(1);
    let mut chart = ChartBuilder::on(&plot)
        .caption(&c.title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..n_groups as f64, 0.0..top)?;
    let groups = c.groups.clone();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n_groups * 2 + 1)
        .x_label_formatter(&|x| {
            let i = x.floor() as usize;
            if (x - i as f64 - 0.5).abs() < 0.01 {
                groups.get(i).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_desc(&c.y_label)
        .label_style(("sans-serif", 14))
        .draw()?;
    let width = 0.8 / n_series as f64;
    for s in 0..c.series.len() {
        let color = COLORS[s % COLORS.len()];
        let mut rects = Vec::new();
        let mut whiskers = Vec::new();
        for (g, bar) in c.bars.get(s).into_iter().flatten().enumerate() {
            let Some(b) = bar else { continue };
            let x0 = g as f64 + 0.1 + s as f64 * width;
            rects.push(Rectangle::new(
                [(x0, 0.0), (x0 + width * 0.9, b.value)],
                color.filled(),
            ));
            if let Some((lo, hi)) = b.whisker {
                let xm = x0 + width * 0.45;
                whiskers.push(PathElement::new(
                    vec![(xm, lo), (xm, hi)],
                    BLACK.stroke_width(1),
                ));
                for y in [lo, hi] {
                    whiskers.push(PathElement::new(
                        vec![(xm - width * 0.2, y), (xm + width * 0.2, y)],
                        BLACK.stroke_width(1),
                    ));
                }
            }
        }
        chart.draw_series(rects)?;
        chart.draw_series(whiskers)?;
    }
    draw_legend(&legend, &c.series, false)?;
    root.present()?;
    Ok(())
}

fn draw_lines<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, c: &LineChart) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let (plot, legend) = blank_with_legend(root)?;
    let top = y_max(c.ys.iter().flatten(), 1.1, c.rate);
    let (x0, x1) = match (c.xs.first(), c.xs.last()) {
        (Some(&a), Some(&b)) if b > a => (a, b),
        (Some(&a), _) => (a - 1.0, a + 1.0),
        _ => (0.0, 1.0),
    };
    let mut chart = ChartBuilder::on(&plot)
        .caption(&c.title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, 0.0..top)?;
    chart
        .configure_mesh()
        .x_desc(&c.x_label)
        .y_desc(&c.y_label)
        .label_style(("sans-serif", 14))
        .draw()?;
    for s in 0..c.series.len() {
        let color = COLORS[s % COLORS.len()];
        let pts: Vec<(f64, f64)> =
            c.xs.iter()
                .copied()
                .zip(c.ys.get(s).into_iter().flatten().map(|b| b.value))
                .filter(|(_, y)| y.is_finite())
                .collect();
        chart.draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?;
        chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))?;
        let whiskers = c
            .xs
            .iter()
            .zip(c.ys.get(s).into_iter().flatten())
            .filter_map(|(&x, b)| {
                b.whisker
                    .map(|(lo, hi)| PathElement::new(vec![(x, lo), (x, hi)], color.stroke_width(1)))
            });
        chart.draw_series(whiskers)?;
    }
    draw_legend(&legend, &c.series, true)?;
    root.present()?;
    Ok(())
}

const SIZE: (u32, u32) = (900, 540);

/// A chart that draws itself on any plotters backend (the SVG and the PNG alike).
trait Figure {
    /// Draw on `root`.
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static;
}

impl Figure for BarChart {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        draw_bars(root, self)
    }
}

impl Figure for LineChart {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        draw_lines(root, self)
    }
}

/// Write `chart` as `stem.svg` and `stem.png` (the PNG only when a font is available).
/// Returns the files written. Each file is written atomically.
fn write_figure(stem: &Path, chart: &impl Figure) -> Result<Vec<PathBuf>> {
    let font = font_ready();
    let mut written = Vec::new();
    let mut text = String::new();
    chart.draw(&SVGBackend::with_string(&mut text, SIZE).into_drawing_area())?;
    let svg_path = stem.with_extension("svg");
    crate::fsutil::write_atomic(&svg_path, text.as_bytes())?;
    written.push(svg_path);
    if font {
        let png_path = stem.with_extension("png");
        let tmp = stem.with_extension("tmp.png");
        chart.draw(&BitMapBackend::new(&tmp, SIZE).into_drawing_area())?;
        std::fs::rename(&tmp, &png_path)
            .with_context(|| format!("writing {}", png_path.display()))?;
        written.push(png_path);
    }
    Ok(written)
}

/// Write a grouped bar chart as SVG and PNG next to `stem` (no extension).
pub fn bar_chart(stem: &Path, chart: &BarChart) -> Result<Vec<PathBuf>> {
    write_figure(stem, chart)
}

/// Write a line chart as SVG and PNG next to `stem` (no extension).
pub fn line_chart(stem: &Path, chart: &LineChart) -> Result<Vec<PathBuf>> {
    write_figure(stem, chart)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_are_written() {
        let dir = tempfile::tempdir().unwrap();
        let b = |v: f64| {
            Some(Bar {
                value: v,
                whisker: Some((v * 0.8, v * 1.1)),
            })
        };
        let chart = BarChart {
            title: "failure rate".into(),
            y_label: "%".into(),
            groups: vec!["set 1".into(), "set 2".into()],
            series: vec!["Market".into(), "BDQ".into()],
            bars: vec![vec![b(60.0), b(100.0)], vec![b(20.0), None]],
            rate: true,
        };
        let files = bar_chart(&dir.path().join("fig10"), &chart).unwrap();
        assert!(files.iter().any(|f| f.extension().unwrap() == "svg"));
        let svg = std::fs::read_to_string(dir.path().join("fig10.svg")).unwrap();
        assert!(svg.contains("<svg") && svg.contains("Market"));
        let lines = LineChart {
            title: "Fig. 11".into(),
            x_label: "Wh".into(),
            y_label: "%".into(),
            xs: vec![250.0, 275.0, 300.0],
            series: vec!["Market".into()],
            ys: vec![vec![
                Bar {
                    value: 90.0,
                    whisker: None,
                },
                Bar {
                    value: 70.0,
                    whisker: None,
                },
                Bar {
                    value: 40.0,
                    whisker: None,
                },
            ]],
            rate: true,
        };
        line_chart(&dir.path().join("fig11"), &lines).unwrap();
        assert!(dir.path().join("fig11.svg").exists());
        if font_ready() {
            let png = std::fs::read(dir.path().join("fig10.png")).unwrap();
            assert_eq!(&png[1..4], b"PNG");
        }
    }
}
