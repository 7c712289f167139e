//! A tiny SVG chart writer for the `haptics eval` figures: panels of line and dot series with
//! axes, "nice" ticks, grid and a legend. Text is emitted as SVG `<text>`, so no font is needed
//! at write time (the viewer renders it).

use std::fmt::Write;

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    /// A polyline through the points.
    Line,
    /// A dashed polyline.
    Dashed,
    /// A small circle per point.
    Dots,
}

/// One data series.
#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub color: &'static str,
    pub style: Style,
    pub points: Vec<(f64, f64)>,
}

/// One chart: axes, labels and series.
#[derive(Debug, Clone, Default)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// A colour per method / source, readable on white.
pub const PALETTE: [&str; 8] = ["#000000", "#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#17becf"];

const PANEL_W: f64 = 620.0;
const PANEL_H: f64 = 320.0;
const MARGIN_L: f64 = 64.0;
const MARGIN_R: f64 = 150.0;
const MARGIN_T: f64 = 30.0;
const MARGIN_B: f64 = 46.0;
const TITLE_H: f64 = 30.0;

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// Tick positions covering `[lo, hi]` at a 1-2-5 step, about `target` of them.
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

fn fmt_tick(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e5).contains(&a) {
        format!("{v:.1e}")
    } else {
        let s = format!("{v:.4}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        s.to_owned()
    }
}

fn bounds(series: &[Series]) -> ((f64, f64), (f64, f64)) {
    let mut x = (f64::INFINITY, f64::NEG_INFINITY);
    let mut y = (f64::INFINITY, f64::NEG_INFINITY);
    for p in series.iter().flat_map(|s| &s.points) {
        if p.0.is_finite() && p.1.is_finite() {
            x = (x.0.min(p.0), x.1.max(p.0));
            y = (y.0.min(p.1), y.1.max(p.1));
        }
    }
    let widen = |(lo, hi): (f64, f64), pad: f64| {
        if !lo.is_finite() {
            (0.0, 1.0)
        } else if hi - lo <= 0.0 {
            (lo - 0.5, hi + 0.5)
        } else {
            let d = (hi - lo) * pad;
            (lo - d, hi + d)
        }
    };
    (widen(x, 0.0), widen(y, 0.05))
}

fn panel(out: &mut String, p: &Panel, ox: f64, oy: f64) {
    let (xr, yr) = bounds(&p.series);
    let (pw, ph) = (PANEL_W - MARGIN_L - MARGIN_R, PANEL_H - MARGIN_T - MARGIN_B);
    let (x0, y0) = (ox + MARGIN_L, oy + MARGIN_T);
    let sx = |x: f64| x0 + (x - xr.0) / (xr.1 - xr.0) * pw;
    let sy = |y: f64| y0 + ph - (y - yr.0) / (yr.1 - yr.0) * ph;
    let _ = writeln!(
        out,
        r#"<text x="{:.1}" y="{:.1}" font-size="13" text-anchor="middle" font-weight="bold">{}</text>"#,
        x0 + pw / 2.0,
        oy + 18.0,
        escape(&p.title)
    );
    let _ = writeln!(
        out,
        r##"<rect x="{x0:.1}" y="{y0:.1}" width="{pw:.1}" height="{ph:.1}" fill="none" stroke="#444"/>"##
    );
    for t in nice_ticks(xr.0, xr.1, 8) {
        let x = sx(t);
        let _ = writeln!(
            out,
            r##"<line x1="{x:.1}" y1="{y0:.1}" x2="{x:.1}" y2="{:.1}" stroke="#ddd"/><text x="{x:.1}" y="{:.1}" font-size="10" text-anchor="middle">{}</text>"##,
            y0 + ph,
            y0 + ph + 14.0,
            fmt_tick(t)
        );
    }
    for t in nice_ticks(yr.0, yr.1, 6) {
        let y = sy(t);
        let _ = writeln!(
            out,
            r##"<line x1="{x0:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#ddd"/><text x="{:.1}" y="{:.1}" font-size="10" text-anchor="end">{}</text>"##,
            x0 + pw,
            x0 - 5.0,
            y + 3.5,
            fmt_tick(t)
        );
    }
    let _ = writeln!(
        out,
        r#"<text x="{:.1}" y="{:.1}" font-size="11" text-anchor="middle">{}</text>"#,
        x0 + pw / 2.0,
        y0 + ph + 32.0,
        escape(&p.x_label)
    );
    let (lx, ly) = (ox + 16.0, y0 + ph / 2.0);
    let _ = writeln!(
        out,
        r#"<text x="{lx:.1}" y="{ly:.1}" font-size="11" text-anchor="middle" transform="rotate(-90 {lx:.1} {ly:.1})">{}</text>"#,
        escape(&p.y_label)
    );
    for s in &p.series {
        let pts: Vec<(f64, f64)> =
            s.points.iter().filter(|p| p.0.is_finite() && p.1.is_finite()).map(|&(x, y)| (sx(x), sy(y))).collect();
        match s.style {
            Style::Line | Style::Dashed => {
                let mut d = String::with_capacity(pts.len() * 14);
                for (x, y) in &pts {
                    let _ = write!(d, "{x:.1},{y:.1} ");
                }
                let dash = if s.style == Style::Dashed { r#" stroke-dasharray="5,3""# } else { "" };
                let _ = writeln!(
                    out,
                    r#"<polyline fill="none" stroke="{}" stroke-width="1.2"{dash} points="{}"/>"#,
                    s.color,
                    d.trim_end()
                );
            }
            Style::Dots => {
                let _ = writeln!(out, r#"<g fill="{}" fill-opacity="0.5">"#, s.color);
                for (x, y) in &pts {
                    let _ = writeln!(out, r#"<circle cx="{x:.1}" cy="{y:.1}" r="1.5"/>"#);
                }
                let _ = writeln!(out, "</g>");
            }
        }
    }
    // Legend to the right of the plot area.
    let lx = x0 + pw + 10.0;
    for (i, s) in p.series.iter().enumerate() {
        let y = y0 + 10.0 + 16.0 * i as f64;
        let mark = match s.style {
            Style::Dots => format!(r#"<circle cx="{:.1}" cy="{:.1}" r="3" fill="{}"/>"#, lx + 9.0, y - 3.5, s.color),
            Style::Line | Style::Dashed => format!(
                r#"<line x1="{lx:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{}" stroke-width="2"{}/>"#,
                y - 3.5,
                lx + 18.0,
                y - 3.5,
                s.color,
                if s.style == Style::Dashed { r#" stroke-dasharray="5,3""# } else { "" }
            ),
        };
        let _ =
            writeln!(out, r#"{mark}<text x="{:.1}" y="{y:.1}" font-size="10">{}</text>"#, lx + 22.0, escape(&s.label));
    }
}

/// A figure of `panels` laid out in `columns`, with an overall `title`.
pub fn figure(title: &str, panels: &[Panel], columns: usize) -> String {
    let columns = columns.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(columns);
    let (w, h) = (PANEL_W * columns as f64, TITLE_H + PANEL_H * rows as f64);
    let mut out = String::new();
    let _ = writeln!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}" font-family="sans-serif">"#
    );
    let _ = writeln!(out, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        out,
        r#"<text x="{:.1}" y="20" font-size="15" text-anchor="middle" font-weight="bold">{}</text>"#,
        w / 2.0,
        escape(title)
    );
    for (i, p) in panels.iter().enumerate() {
        let (c, r) = (i % columns, i / columns);
        panel(&mut out, p, c as f64 * PANEL_W, TITLE_H + r as f64 * PANEL_H);
    }
    out.push_str("</svg>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice_and_cover_the_range() {
        assert_eq!(nice_ticks(0.0, 10.0, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let t = nice_ticks(-0.013, 0.021, 6);
        assert!(t.first().unwrap() >= &-0.013 && t.last().unwrap() <= &0.021 && t.len() >= 4);
        assert_eq!(fmt_tick(0.25), "0.25");
        assert_eq!(fmt_tick(-3.0), "-3");
    }

    #[test]
    fn figure_is_well_formed() {
        let p = Panel {
            title: "a < b & c".into(),
            x_label: "t (s)".into(),
            y_label: "F (N)".into(),
            series: vec![
                Series {
                    label: "truth".into(),
                    color: PALETTE[0],
                    style: Style::Line,
                    points: vec![(0.0, 0.0), (1.0, 2.0), (f64::NAN, 1.0)],
                },
                Series { label: "dots".into(), color: PALETTE[1], style: Style::Dots, points: vec![(0.5, 1.0)] },
            ],
        };
        let svg = figure("fig", &[p.clone(), p], 2);
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains("a &lt; b &amp; c") && !svg.contains("NaN"));
        assert_eq!(svg.matches("<polyline").count(), 2);
    }
}
