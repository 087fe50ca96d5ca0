//! Minimal SVG line plots: stacked panels sharing a time axis, like the paper's Fig. 8.
//!
//! Output is deterministic (fixed decimals, no timestamps) so that regenerated plots can
//! be compared byte for byte.

use std::fmt::Write;

#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub color: &'static str,
    pub dashed: bool,
    pub width: f64,
    pub opacity: f64,
}

impl Series {
    pub fn new(label: impl Into<String>, color: &'static str, points: Vec<(f64, f64)>) -> Self {
        Series {
            label: label.into(),
            points,
            color,
            dashed: false,
            width: 1.4,
            opacity: 1.0,
        }
    }

    pub fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }

    pub fn width(mut self, w: f64) -> Self {
        self.width = w;
        self
    }

    pub fn opacity(mut self, o: f64) -> Self {
        self.opacity = o;
        self
    }
}

#[derive(Debug, Clone)]
pub struct Panel {
    pub y_label: String,
    pub series: Vec<Series>,
    /// Omit the legend entry of series whose label is empty.
    pub legend: bool,
}

impl Panel {
    pub fn new(y_label: impl Into<String>) -> Self {
        Panel {
            y_label: y_label.into(),
            series: Vec::new(),
            legend: true,
        }
    }

    pub fn with(mut self, s: Series) -> Self {
        self.series.push(s);
        self
    }
}

#[derive(Debug, Clone)]
pub struct Figure {
    pub title: String,
    pub x_label: String,
    pub panels: Vec<Panel>,
    /// Width of the plotting area; the legend column is added to the right as wide as
    /// its longest label needs.
    pub width: f64,
    pub panel_height: f64,
}

/// Colours that stay distinguishable (Okabe–Ito).
pub const PALETTE: [&str; 8] = [
    "#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000",
];

/// A "nice" tick step (1, 2 or 5 × 10^k) for about `target` intervals over `span`.
fn nice_step(span: f64, target: f64) -> f64 {
    if span.is_nan() || span <= 0.0 || !span.is_finite() {
        return 1.0;
    }
    let raw = span / target;
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let nice = if norm < 1.5 {
        1.0
    } else if norm < 3.5 {
        2.0
    } else if norm < 7.5 {
        5.0
    } else {
        10.0
    };
    nice * mag
}

fn fmt_tick(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10()).ceil() as usize
    };
    let s = format!("{v:.decimals$}");
    if s == "-0" || s.starts_with("-0.") && s.trim_start_matches("-0.").chars().all(|c| c == '0') {
        s.trim_start_matches('-').to_string()
    } else {
        s
    }
}

/// Keeps the shape of dense series: per x-bucket, the first, min, max and last points.
fn decimate(points: &[(f64, f64)], x0: f64, x1: f64, buckets: usize) -> Vec<(f64, f64)> {
    if points.len() <= buckets * 2 {
        return points.to_vec();
    }
    let mut out = Vec::with_capacity(buckets * 4);
    let width = (x1 - x0) / buckets as f64;
    let mut i = 0;
    while i < points.len() {
        let b = ((points[i].0 - x0) / width).floor();
        let start = i;
        let (mut lo, mut hi) = (i, i);
        while i < points.len() && ((points[i].0 - x0) / width).floor() == b {
            if points[i].1 < points[lo].1 {
                lo = i;
            }
            if points[i].1 > points[hi].1 {
                hi = i;
            }
            i += 1;
        }
        let mut idx = [start, lo, hi, i - 1];
        idx.sort_unstable();
        let mut last = usize::MAX;
        for j in idx {
            if j != last {
                out.push(points[j]);
                last = j;
            }
        }
    }
    out
}

impl Figure {
    pub fn to_svg(&self) -> String {
        let longest = self
            .panels
            .iter()
            .flat_map(|p| p.series.iter().map(|s| s.label.chars().count()))
            .max()
            .unwrap_or(0);
        let (left, top, gap, bottom) = (70.0, 36.0, 26.0, 44.0);
        // ~6.8 px per character at 12 px sans-serif, plus the legend's line sample.
        let right = 48.0 + 6.8 * longest as f64;
        let plot_w = self.width;
        let total_w = left + plot_w + right;
        let height = top + self.panels.len() as f64 * (self.panel_height + gap) - gap + bottom;
        let finite = |p: &&(f64, f64)| p.0.is_finite() && p.1.is_finite();
        let all_x: Vec<f64> = self
            .panels
            .iter()
            .flat_map(|p| {
                p.series
                    .iter()
                    .flat_map(|s| s.points.iter().filter(finite).map(|q| q.0))
            })
            .collect();
        let x0 = all_x.iter().copied().fold(f64::INFINITY, f64::min);
        let x1 = all_x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let (x0, x1) = if x0.is_finite() && x1 > x0 {
            (x0, x1)
        } else {
            (0.0, 1.0)
        };
        let sx = |x: f64| left + (x - x0) / (x1 - x0) * plot_w;
        let mut svg = String::new();
        let _ = writeln!(
            svg,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}" font-family="sans-serif" font-size="12">"#,
            w = total_w,
            h = height
        );
        let _ = writeln!(svg, r#"<rect width="100%" height="100%" fill="white"/>"#);
        let _ = writeln!(
            svg,
            r#"<text x="{:.1}" y="22" font-size="14" font-weight="bold">{}</text>"#,
            left,
            escape(&self.title)
        );
        let x_step = nice_step(x1 - x0, 8.0);
        for (pi, panel) in self.panels.iter().enumerate() {
            let py = top + pi as f64 * (self.panel_height + gap);
            let ys: Vec<f64> = panel
                .series
                .iter()
                .flat_map(|s| s.points.iter().filter(finite).map(|q| q.1))
                .collect();
            let mut y0 = ys.iter().copied().fold(f64::INFINITY, f64::min);
            let mut y1 = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            if !(y0.is_finite() && y1.is_finite()) {
                (y0, y1) = (0.0, 1.0);
            }
            if y1 - y0 < 1e-9 {
                y0 -= 0.5;
                y1 += 0.5;
            }
            let pad = 0.05 * (y1 - y0);
            let (y0, y1) = (y0 - pad, y1 + pad);
            let sy = |y: f64| py + self.panel_height - (y - y0) / (y1 - y0) * self.panel_height;
            let _ = writeln!(
                svg,
                r##"<rect x="{left:.1}" y="{py:.1}" width="{plot_w:.1}" height="{:.1}" fill="none" stroke="#888"/>"##,
                self.panel_height
            );
            // Grid and ticks.
            let y_step = nice_step(y1 - y0, 4.0);
            let mut v = (y0 / y_step).ceil() * y_step;
            while v <= y1 {
                let y = sy(v);
                let _ = writeln!(
                    svg,
                    r##"<line x1="{left:.1}" y1="{y:.2}" x2="{:.1}" y2="{y:.2}" stroke="#e4e4e4"/><text x="{:.1}" y="{:.2}" text-anchor="end">{}</text>"##,
                    left + plot_w,
                    left - 6.0,
                    y + 4.0,
                    fmt_tick(v, y_step)
                );
                v += y_step;
            }
            let mut v = (x0 / x_step).ceil() * x_step;
            while v <= x1 + 1e-9 {
                let x = sx(v);
                let _ = write!(
                    svg,
                    r##"<line x1="{x:.2}" y1="{py:.1}" x2="{x:.2}" y2="{:.1}" stroke="#f0f0f0"/>"##,
                    py + self.panel_height
                );
                if pi + 1 == self.panels.len() {
                    let _ = write!(
                        svg,
                        r#"<text x="{x:.2}" y="{:.1}" text-anchor="middle">{}</text>"#,
                        py + self.panel_height + 16.0,
                        fmt_tick(v, x_step)
                    );
                }
                svg.push('\n');
                v += x_step;
            }
            let _ = writeln!(
                svg,
                r#"<text transform="translate({:.1},{:.1}) rotate(-90)" text-anchor="middle">{}</text>"#,
                18.0,
                py + self.panel_height / 2.0,
                escape(&panel.y_label)
            );
            for s in &panel.series {
                let pts = decimate(&s.points, x0, x1, 1200);
                let mut path = String::new();
                let mut pen_down = false;
                for (x, y) in pts {
                    if !(x.is_finite() && y.is_finite()) {
                        pen_down = false;
                        continue;
                    }
                    let _ = write!(path, "{}{:.1},{:.1}", if pen_down { " L" } else { " M" }, sx(x), sy(y));
                    pen_down = true;
                }
                let dash = if s.dashed { r#" stroke-dasharray="6,4""# } else { "" };
                let _ = writeln!(
                    svg,
                    r#"<path d="{}" fill="none" stroke="{}" stroke-width="{:.1}" stroke-opacity="{:.2}"{dash}/>"#,
                    path.trim_start(),
                    s.color,
                    s.width,
                    s.opacity
                );
            }
            if panel.legend {
                let mut ly = py + 12.0;
                for s in panel.series.iter().filter(|s| !s.label.is_empty()) {
                    let lx = left + plot_w + 12.0;
                    let dash = if s.dashed { r#" stroke-dasharray="6,4""# } else { "" };
                    let _ = writeln!(
                        svg,
                        r#"<line x1="{lx:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{}" stroke-width="2"{dash}/><text x="{:.1}" y="{:.1}">{}</text>"#,
                        ly - 4.0,
                        lx + 22.0,
                        ly - 4.0,
                        s.color,
                        lx + 28.0,
                        ly,
                        escape(&s.label)
                    );
                    ly += 16.0;
                }
            }
        }
        let _ = writeln!(
            svg,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
            left + plot_w / 2.0,
            height - 8.0,
            escape(&self.x_label)
        );
        svg.push_str("</svg>\n");
        svg
    }
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice() {
        assert_eq!(nice_step(10.0, 5.0), 2.0);
        assert_eq!(nice_step(0.2, 4.0), 0.05);
        assert_eq!(nice_step(0.3, 4.0), 0.1);
        assert_eq!(fmt_tick(0.25, 0.05), "0.25");
        assert_eq!(fmt_tick(-0.0, 0.5), "0.0");
    }

    #[test]
    fn decimation_keeps_extremes() {
        let pts: Vec<(f64, f64)> = (0..10_000)
            .map(|i| (i as f64, if i == 5_000 { 9.0 } else { 0.0 }))
            .collect();
        let d = decimate(&pts, 0.0, 10_000.0, 100);
        assert!(d.len() < 500);
        assert!(d.iter().any(|p| p.1 == 9.0));
    }

    #[test]
    fn svg_is_well_formed_and_deterministic() {
        let fig = Figure {
            title: "t <&>".into(),
            x_label: "time [s]".into(),
            panels: vec![Panel::new("f [N]").with(Series::new(
                "f",
                PALETTE[0],
                vec![(0.0, 1.0), (1.0, 2.0), (2.0, f64::NAN), (3.0, 1.5)],
            ))],
            width: 600.0,
            panel_height: 120.0,
        };
        let a = fig.to_svg();
        assert_eq!(a, fig.to_svg());
        assert!(a.starts_with("<svg") && a.ends_with("</svg>\n"));
        assert!(a.contains("t &lt;&amp;&gt;"));
        // A NaN breaks the line into two sub-paths.
        assert_eq!(a.matches(" M").count() + a.matches("d=\"M").count(), 2);
    }
}
