//! Figures 3-5 and the bit-rate plot, as PNG and SVG, drawn with pure-Rust plotters and a bundled
//! DejaVu Sans (no fontconfig).

use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use super::ReportError;

static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

fn register() {
    REGISTER.call_once(|| {
        for style in [FontStyle::Normal, FontStyle::Bold, FontStyle::Italic, FontStyle::Oblique] {
            // The bundled font is valid; a failure here would show as missing text, not a crash.
            let _ = plotters::style::register_font("sans-serif", style, FONT);
        }
    });
}

const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

pub fn color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// One line of a plot.
pub struct Series {
    pub label: Option<String>,
    pub points: Vec<(f64, f64)>,
    pub color: RGBColor,
    pub dashed: bool,
    pub width: u32,
}

/// One panel: title, axis labels, log y or not, series.
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub log_y: bool,
    /// Legend in the lower right instead of the upper right.
    pub legend_low: bool,
    pub series: Vec<Series>,
}

type DrawResult = Result<(), Box<dyn std::error::Error>>;

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, p: &Panel) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let pts = p.series.iter().flat_map(|s| s.points.iter()).filter(|(x, y)| x.is_finite() && y.is_finite() && (!p.log_y || *y > 0.0));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.1, 1.0);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    let mut builder = ChartBuilder::on(area);
    builder.caption(&p.title, ("sans-serif", 20)).margin(12).x_label_area_size(42).y_label_area_size(70);
    let labelled = p.series.iter().any(|s| s.label.is_some());
    if p.log_y {
        let (lo, hi) = (y0.max(1e-300) / 2.0, y1 * 2.0);
        let mut chart = builder.build_cartesian_2d(x0..x1, (lo..hi).log_scale())?;
        chart
            .configure_mesh()
            .x_desc(&p.x_label)
            .y_desc(&p.y_label)
            .label_style(("sans-serif", 14))
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .draw()?;
        for s in &p.series {
            let data = s.points.iter().cloned().filter(|(x, y)| x.is_finite() && *y > 0.0);
            add_series(&mut chart, s, data)?;
        }
        draw_legend(&mut chart, labelled, p.legend_low)
    } else {
        let pad = 0.05 * (y1 - y0).abs().max(1e-9);
        // A legend in the lower right gets room of its own below the data.
        let below = if p.legend_low { 6.0 * pad } else { pad };
        let mut chart = builder.build_cartesian_2d(x0..x1, (y0 - below)..(y1 + pad))?;
        chart.configure_mesh().x_desc(&p.x_label).y_desc(&p.y_label).label_style(("sans-serif", 14)).draw()?;
        for s in &p.series {
            add_series(&mut chart, s, s.points.iter().cloned().filter(|(x, y)| x.is_finite() && y.is_finite()))?;
        }
        draw_legend(&mut chart, labelled, p.legend_low)
    }
}

fn draw_legend<'a, DB, CT>(chart: &mut ChartContext<'a, DB, CT>, labelled: bool, low: bool) -> DrawResult
where
    DB: DrawingBackend + 'a,
    DB::ErrorType: 'static,
    CT: CoordTranslate,
{
    if labelled {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .label_font(("sans-serif", 14))
            .position(if low { SeriesLabelPosition::LowerRight } else { SeriesLabelPosition::UpperRight })
            .draw()?;
    }
    Ok(())
}

fn add_series<'a, DB, CT>(chart: &mut ChartContext<'a, DB, CT>, s: &Series, data: impl Iterator<Item = (f64, f64)>) -> DrawResult
where
    DB: DrawingBackend + 'a,
    DB::ErrorType: 'static,
    CT: CoordTranslate<From = (f64, f64)>,
{
    let style = s.color.stroke_width(s.width);
    let data: Vec<(f64, f64)> = data.collect();
    let anno = if s.dashed {
        chart.draw_series(DashedLineSeries::new(data, 6, 4, style))?
    } else {
        chart.draw_series(LineSeries::new(data, style))?
    };
    if let Some(label) = &s.label {
        let c = s.color;
        anno.label(label.clone()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    Ok(())
}

fn draw_all<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, panels: &[Panel]) -> DrawResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let areas = root.split_evenly((panels.len(), 1));
    for (a, p) in areas.iter().zip(panels) {
        draw_panel(a, p)?;
    }
    root.present()?;
    Ok(())
}

/// Writes `stem.png` and `stem.svg` with the panels stacked vertically.
pub fn write(dir: &Path, stem: &str, panels: &[Panel]) -> Result<(), ReportError> {
    register();
    let h = 360 * panels.len() as u32;
    let png = dir.join(format!("{stem}.png"));
    let svg = dir.join(format!("{stem}.svg"));
    let fail = |path: &Path, e: Box<dyn std::error::Error>| ReportError::Plot { path: path.display().to_string(), msg: e.to_string() };
    draw_all(BitMapBackend::new(&png, (900, h)).into_drawing_area(), panels).map_err(|e| fail(&png, e))?;
    draw_all(SVGBackend::new(&svg, (900, h)).into_drawing_area(), panels).map_err(|e| fail(&svg, e))?;
    Ok(())
}

/// One panel with both axes on a log scale (points with x or y <= 0 are left out).
fn draw_log_log<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, p: &Panel) -> DrawResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    // Below 1e-300 plotters' log axis stops terminating; nothing real lives there.
    let pos = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite() && x > 0.0 && y > 1e-300;
    let pts: Vec<(f64, f64)> = p.series.iter().flat_map(|s| s.points.iter().cloned()).filter(pos).collect();
    let (x0, x1) = pts.iter().fold((f64::INFINITY, 0.0f64), |(a, b), &(x, _)| (a.min(x), b.max(x)));
    let (y0, y1) = pts.iter().fold((f64::INFINITY, 0.0f64), |(a, b), &(_, y)| (a.min(y), b.max(y)));
    let (x0, x1, y0, y1) = if pts.is_empty() { (1.0, 10.0, 0.1, 1.0) } else { (x0 / 1.5, x1 * 1.5, y0 / 3.0, y1 * 3.0) };
    let mut chart = ChartBuilder::on(&root)
        .caption(&p.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(70)
        .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())?;
    chart
        .configure_mesh()
        .x_desc(&p.x_label)
        .y_desc(&p.y_label)
        .label_style(("sans-serif", 14))
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .draw()?;
    for s in &p.series {
        add_series(&mut chart, s, s.points.iter().cloned().filter(pos))?;
    }
    draw_legend(&mut chart, p.series.iter().any(|s| s.label.is_some()), p.legend_low)?;
    root.present()?;
    Ok(())
}

/// Writes `stem.png` and `stem.svg` of one panel with log x and log y (`log_y` is ignored).
pub fn write_log_log(dir: &Path, stem: &str, panel: &Panel) -> Result<(), ReportError> {
    register();
    let png = dir.join(format!("{stem}.png"));
    let svg = dir.join(format!("{stem}.svg"));
    let fail = |path: &Path, e: Box<dyn std::error::Error>| ReportError::Plot { path: path.display().to_string(), msg: e.to_string() };
    draw_log_log(BitMapBackend::new(&png, (900, 540)).into_drawing_area(), panel).map_err(|e| fail(&png, e))?;
    draw_log_log(SVGBackend::new(&svg, (900, 540)).into_drawing_area(), panel).map_err(|e| fail(&svg, e))?;
    Ok(())
}
