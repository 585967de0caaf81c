//! SVG charts for the benchmark reports (`srtf bench accuracy` and the
//! generated benchmark report): scatter and line series on linear or
//! logarithmic axes, optional category labels along x, labelled marks (the
//! default of a parameter sweep) and a reference line.
//!
//! Built on plotters' SVG backend, which writes text as SVG `<text>`
//! elements: no font library is needed, and the viewer's own fonts render
//! the labels.

use plotters::coord::Shift;
use plotters::prelude::*;

/// How a series is drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Style {
    /// Points only.
    Points,
    /// Points joined by lines, in the order given.
    Line,
}

/// One named series of `(x, y)` points.
#[derive(Clone, Debug)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// Points; non-finite ones are skipped (and counted in the chart's note).
    pub points: Vec<(f64, f64)>,
    /// RGB colour.
    pub color: (u8, u8, u8),
    /// Points or a line.
    pub style: Style,
}

/// A labelled point drawn over the series (for example the default setting).
#[derive(Clone, Debug)]
pub struct Mark {
    /// Where.
    pub at: (f64, f64),
    /// The label beside it.
    pub label: String,
}

/// A chart.
#[derive(Clone, Debug, Default)]
pub struct Chart {
    /// Title above the plot.
    pub title: String,
    /// Label of the x axis.
    pub x_label: String,
    /// Label of the y axis.
    pub y_label: String,
    /// Logarithmic x axis (every x must then be positive).
    pub x_log: bool,
    /// Names of categories at x = 0, 1, 2, ... (replacing numeric x labels).
    pub categories: Vec<String>,
    /// The series.
    pub series: Vec<Series>,
    /// Marks drawn over them.
    pub marks: Vec<Mark>,
    /// Horizontal reference lines (e.g. zero error, or a bound).
    pub hlines: Vec<f64>,
    /// Size in pixels (default 800 x 480).
    pub size: Option<(u32, u32)>,
}

/// Why a chart could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Nothing finite to plot, or a logarithmic axis with a non-positive x.
    #[error("chart {0:?}: {1}")]
    Data(String, String),
    /// The backend failed.
    #[error("chart {0:?}: drawing failed: {1}")]
    Draw(String, String),
}

/// Series palette for up to 8 series, then repeating: readable on white.
pub const PALETTE: [(u8, u8, u8); 8] = [
    (214, 39, 40),
    (44, 160, 44),
    (31, 119, 180),
    (255, 127, 14),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
];

/// The red, green and blue channels' colours.
pub const CHANNELS: [(u8, u8, u8); 3] = [(214, 39, 40), (44, 160, 44), (31, 119, 180)];

impl Chart {
    /// The points that are drawn: finite (and with a positive x on a log axis).
    fn usable(&self, p: (f64, f64)) -> bool {
        p.0.is_finite() && p.1.is_finite() && (!self.x_log || p.0 > 0.0)
    }

    /// The data ranges, padded by 5 % (in log space along a log x axis).
    fn ranges(&self) -> Result<((f64, f64), (f64, f64)), PlotError> {
        let pts = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .chain(self.marks.iter().map(|m| m.at))
            .filter(|&p| self.usable(p));
        let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        let mut any = false;
        for (x, y) in pts {
            any = true;
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        if !any {
            return Err(PlotError::Data(self.title.clone(), "no finite point to plot".into()));
        }
        for &h in &self.hlines {
            if h.is_finite() {
                y0 = y0.min(h);
                y1 = y1.max(h);
            }
        }
        if !self.categories.is_empty() {
            x0 = x0.min(0.0);
            x1 = x1.max(self.categories.len() as f64 - 1.0);
        }
        let pad = |a: f64, b: f64| -> (f64, f64) {
            let d = if b > a { 0.05 * (b - a) } else { 0.5 * a.abs().max(1.0) };
            (a - d, b + d)
        };
        let xr = if self.x_log {
            let (a, b) = pad(x0.ln(), x1.ln());
            (a.exp(), b.exp())
        } else if self.categories.is_empty() {
            pad(x0, x1)
        } else {
            (x0 - 0.5, x1 + 0.5)
        };
        Ok((xr, pad(y0, y1)))
    }

    /// The chart as an SVG document.
    pub fn svg(&self) -> Result<String, PlotError> {
        let (xr, yr) = self.ranges()?;
        let size = self.size.unwrap_or((800, 480));
        let mut out = String::new();
        {
            let root = SVGBackend::with_string(&mut out, size).into_drawing_area();
            let err = |e: &dyn std::fmt::Display| PlotError::Draw(self.title.clone(), e.to_string());
            root.fill(&WHITE).map_err(|e| err(&e))?;
            if self.x_log {
                self.draw(&root, (xr.0..xr.1).log_scale(), yr).map_err(|e| err(&e))?;
            } else {
                self.draw(&root, xr.0..xr.1, yr).map_err(|e| err(&e))?;
            }
            root.present().map_err(|e| err(&e))?;
        }
        Ok(out)
    }

    fn draw<X>(
        &self,
        root: &DrawingArea<SVGBackend<'_>, Shift>,
        x: X,
        yr: (f64, f64),
    ) -> Result<(), DrawingAreaErrorKind<<SVGBackend<'static> as DrawingBackend>::ErrorType>>
    where
        X: plotters::coord::ranged1d::AsRangedCoord<Value = f64>,
        X::CoordDescType: plotters::coord::ranged1d::ValueFormatter<f64>,
    {
        let mut chart = ChartBuilder::on(root)
            .caption(&self.title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(if self.categories.is_empty() { 40 } else { 90 })
            .y_label_area_size(60)
            .build_cartesian_2d(x, yr.0..yr.1)?;
        let cats = &self.categories;
        let cat_label = |v: &f64| -> String {
            let i = v.round();
            if (v - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < cats.len() {
                cats[i as usize].clone()
            } else {
                String::new()
            }
        };
        let mut mesh = chart.configure_mesh();
        mesh.x_desc(self.x_label.as_str()).y_desc(self.y_label.as_str()).light_line_style(WHITE.mix(0.0));
        if !cats.is_empty() {
            mesh.x_labels(cats.len() + 1)
                .x_label_formatter(&cat_label)
                .x_label_style(("sans-serif", 11).into_font().transform(FontTransform::Rotate90).color(&BLACK));
        }
        mesh.draw()?;
        for &h in &self.hlines {
            if h.is_finite() {
                let (a, b) = (chart.x_range().start, chart.x_range().end);
                chart.draw_series(LineSeries::new([(a, h), (b, h)], BLACK.mix(0.4).stroke_width(1)))?;
            }
        }
        for s in &self.series {
            let c = RGBColor(s.color.0, s.color.1, s.color.2);
            let pts: Vec<(f64, f64)> = s.points.iter().copied().filter(|&p| self.usable(p)).collect();
            if s.style == Style::Line {
                chart.draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))?;
            }
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))?
                .label(s.name.as_str())
                .legend(move |(x, y)| Circle::new((x + 8, y), 4, c.filled()));
        }
        for m in &self.marks {
            if self.usable(m.at) {
                chart.draw_series(std::iter::once(Cross::new(m.at, 7, BLACK.stroke_width(2))))?;
                chart.draw_series(std::iter::once(Text::new(
                    format!("  {}", m.label),
                    m.at,
                    ("sans-serif", 13).into_font().color(&BLACK),
                )))?;
            }
        }
        if !self.series.is_empty() {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK.mix(0.3))
                .position(SeriesLabelPosition::UpperRight)
                .draw()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chart() -> Chart {
        Chart {
            title: "error against time".into(),
            x_label: "seconds".into(),
            y_label: "error, %".into(),
            x_log: true,
            series: vec![Series {
                name: "photons".into(),
                points: vec![(10.0, 4.0), (20.0, 2.5), (40.0, 1.9), (f64::NAN, 1.0)],
                color: PALETTE[0],
                style: Style::Line,
            }],
            marks: vec![Mark { at: (20.0, 2.5), label: "default".into() }],
            hlines: vec![0.0],
            ..Chart::default()
        }
    }

    #[test]
    fn svg_has_the_labels_series_and_marks() {
        let svg = chart().svg().unwrap();
        assert!(svg.starts_with("<svg"), "{}", &svg[..60]);
        for text in ["error against time", "seconds", "error, %", "photons", "default"] {
            assert!(svg.contains(text), "{text} missing");
        }
        // Three finite points, each a circle (the NaN one skipped), plus the
        // legend's.
        assert_eq!(svg.matches("<circle").count(), 4, "{svg}");
    }

    #[test]
    fn categories_label_the_x_axis() {
        let c = Chart {
            title: "by case".into(),
            categories: vec!["dense".into(), "thin".into(), "g 0.9".into()],
            series: vec![Series {
                name: "R".into(),
                points: vec![(0.0, 1.0), (1.0, -2.0), (2.0, 0.5)],
                color: CHANNELS[0],
                style: Style::Points,
            }],
            ..Chart::default()
        };
        let svg = c.svg().unwrap();
        for text in ["dense", "thin", "g 0.9"] {
            assert!(svg.contains(text), "{text} missing");
        }
    }

    #[test]
    fn nothing_to_plot_is_an_error() {
        let mut c = chart();
        c.series[0].points = vec![(f64::NAN, 1.0), (-1.0, 2.0)];
        c.marks.clear();
        assert!(matches!(c.svg(), Err(PlotError::Data(..))));
    }
}
