//! A small SVG writer for the report's two chart kinds: lines on log–log axes (a sweep: latency
//! against size, rate or subscriber count) and horizontal bars on a log axis (p50 and p99 per
//! row). Why not `plotters`: two chart kinds of text are ~150 lines; a plotting crate would add a
//! font stack and dozens of dependencies to build on every CI run.

use std::fmt::Write as _;

pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
}

pub struct Line {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

const COLOURS: [&str; 10] =
    ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];

fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// Powers of ten spanning `[lo, hi]` (positive values), at least one decade.
fn decades(lo: f64, hi: f64) -> (f64, f64) {
    let lo = lo.max(1e-3).log10().floor();
    let hi = hi.max(1e-3).log10().ceil().max(lo + 1.0);
    (lo, hi)
}

fn tick_label(exp: f64) -> String {
    let v = 10f64.powf(exp);
    if v >= 1e6 {
        format!("{}M", v / 1e6)
    } else if v >= 1e3 {
        format!("{}k", v / 1e3)
    } else {
        format!("{v}")
    }
}

impl Chart {
    fn header(&self, svg: &mut String, width: f64, height: f64) {
        let _ = writeln!(
            svg,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="12">"#
        );
        let _ = writeln!(svg, r#"<rect width="100%" height="100%" fill="white"/>"#);
        let _ = writeln!(
            svg,
            r#"<text x="{}" y="20" text-anchor="middle" font-size="14">{}</text>"#,
            width / 2.0,
            escape(&self.title)
        );
    }

    /// Lines on log–log axes, a legend below.
    pub fn lines_svg(&self, lines: &[Line]) -> String {
        let all: Vec<(f64, f64)> = lines.iter().flat_map(|l| l.points.iter().copied()).collect();
        let fold = |f: fn(&(f64, f64)) -> f64, init: f64, pick: fn(f64, f64) -> f64| {
            all.iter().map(f).filter(|v| *v > 0.0).fold(init, pick)
        };
        let (x0, x1) = decades(fold(|p| p.0, f64::MAX, f64::min), fold(|p| p.0, 0.0, f64::max));
        let (y0, y1) = decades(fold(|p| p.1, f64::MAX, f64::min), fold(|p| p.1, 0.0, f64::max));
        let (left, top, plot_w, plot_h) = (70.0, 35.0, 560.0, 320.0);
        let legend_h = 18.0 * lines.len() as f64 + 10.0;
        let (width, height) = (left + plot_w + 30.0, top + plot_h + 50.0 + legend_h);
        let px = |x: f64| left + (x.max(1e-9).log10() - x0) / (x1 - x0) * plot_w;
        let py = |y: f64| top + plot_h - (y.max(1e-9).log10() - y0) / (y1 - y0) * plot_h;
        let mut svg = String::new();
        self.header(&mut svg, width, height);
        let _ = writeln!(
            svg,
            r#"<rect x="{left}" y="{top}" width="{plot_w}" height="{plot_h}" fill="none" stroke="black"/>"#
        );
        let mut e = x0;
        while e <= x1 {
            let x = px(10f64.powf(e));
            let _ = writeln!(
                svg,
                r##"<line x1="{x}" y1="{top}" x2="{x}" y2="{}" stroke="#ddd"/><text x="{x}" y="{}" text-anchor="middle">{}</text>"##,
                top + plot_h,
                top + plot_h + 15.0,
                tick_label(e)
            );
            e += 1.0;
        }
        let mut e = y0;
        while e <= y1 {
            let y = py(10f64.powf(e));
            let _ = writeln!(
                svg,
                r##"<line x1="{left}" y1="{y}" x2="{}" y2="{y}" stroke="#ddd"/><text x="{}" y="{}" text-anchor="end">{}</text>"##,
                left + plot_w,
                left - 5.0,
                y + 4.0,
                tick_label(e)
            );
            e += 1.0;
        }
        let _ = writeln!(
            svg,
            r#"<text x="{}" y="{}" text-anchor="middle">{} (log)</text>"#,
            left + plot_w / 2.0,
            top + plot_h + 32.0,
            escape(&self.x_label)
        );
        let _ = writeln!(
            svg,
            r#"<text transform="translate(15,{}) rotate(-90)" text-anchor="middle">{} (log)</text>"#,
            top + plot_h / 2.0,
            escape(&self.y_label)
        );
        for (i, line) in lines.iter().enumerate() {
            let colour = COLOURS[i % COLOURS.len()];
            let mut points = line.points.clone();
            points.sort_by(|a, b| a.0.total_cmp(&b.0));
            let path: Vec<String> = points.iter().map(|(x, y)| format!("{:.1},{:.1}", px(*x), py(*y))).collect();
            let _ = writeln!(
                svg,
                r#"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="2"/>"#,
                path.join(" ")
            );
            for (x, y) in &points {
                let _ = writeln!(svg, r#"<circle cx="{:.1}" cy="{:.1}" r="3" fill="{colour}"/>"#, px(*x), py(*y));
            }
            let ly = top + plot_h + 50.0 + 18.0 * i as f64;
            let _ = writeln!(
                svg,
                r#"<rect x="{left}" y="{}" width="12" height="12" fill="{colour}"/><text x="{}" y="{}">{}</text>"#,
                ly - 10.0,
                left + 18.0,
                ly,
                escape(&line.label)
            );
        }
        svg.push_str("</svg>\n");
        svg
    }

    /// Horizontal bars on a log axis: per row, p50 (light) and p99 (dark) in µs.
    pub fn bars_svg(&self, bars: &[(String, f64, f64)]) -> String {
        let lo = bars.iter().map(|b| b.1.min(b.2)).filter(|v| *v > 0.0).fold(f64::MAX, f64::min);
        let hi = bars.iter().map(|b| b.2.max(b.1)).fold(0.0, f64::max);
        let (v0, v1) = decades(if lo == f64::MAX { 1.0 } else { lo }, hi);
        let (left, top, plot_w, row_h) = (330.0, 35.0, 420.0, 22.0);
        let plot_h = row_h * bars.len() as f64;
        let (width, height) = (left + plot_w + 30.0, top + plot_h + 60.0);
        // Bars start at the axis' lowest decade, so a value below it is a zero-length bar.
        let pv = |v: f64| left + ((v.max(1e-9).log10() - v0) / (v1 - v0)).clamp(0.0, 1.0) * plot_w;
        let mut svg = String::new();
        self.header(&mut svg, width, height);
        let mut e = v0;
        while e <= v1 {
            let x = pv(10f64.powf(e));
            let _ = writeln!(
                svg,
                r##"<line x1="{x}" y1="{top}" x2="{x}" y2="{}" stroke="#ddd"/><text x="{x}" y="{}" text-anchor="middle">{}</text>"##,
                top + plot_h,
                top + plot_h + 15.0,
                tick_label(e)
            );
            e += 1.0;
        }
        for (i, (label, p50, p99)) in bars.iter().enumerate() {
            let y = top + row_h * i as f64;
            let _ = writeln!(
                svg,
                r##"<text x="{}" y="{}" text-anchor="end">{}</text><rect x="{left}" y="{}" width="{:.1}" height="{}" fill="#1f77b4"/><rect x="{left}" y="{}" width="{:.1}" height="{}" fill="#9ecae1"/>"##,
                left - 6.0,
                y + 15.0,
                escape(label),
                y + 3.0,
                pv(*p99) - left,
                row_h - 6.0,
                y + 3.0,
                pv(*p50) - left,
                row_h - 6.0
            );
        }
        let _ = writeln!(
            svg,
            r##"<text x="{}" y="{}" text-anchor="middle">{} — light: p50, dark: p99</text>"##,
            left + plot_w / 2.0,
            top + plot_h + 35.0,
            escape(&self.y_label)
        );
        svg.push_str("</svg>\n");
        svg
    }
}
