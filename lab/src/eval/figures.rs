//! The `haptics eval` figures as data: `figures.json` in the report directory, one entry per
//! figure (title, panels with axis labels and units, series), drawn by `haptics report view`
//! with the same plotting library as the live view (uPlot). No drawing here.

use super::{DemoEval, PlotData};
use crate::twin::scenario::DemoKind;
use haptics_runtime::estimation::Method;
use haptics_runtime::estimation::contact::norm3;
use haptics_runtime::estimation::stiffness::{DIRECTIONS, DirectionalFit};
use serde::Serialize;

/// A colour per method / source, readable on white.
const PALETTE: [&str; 8] = ["#000000", "#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#17becf"];

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Style {
    Line,
    Dashed,
    Dots,
}

/// One data series: `x` and `y` of equal length; a missing or non-finite value is `null`.
#[derive(Debug, Clone, Serialize)]
pub struct Series {
    pub label: String,
    pub color: &'static str,
    pub style: Style,
    pub x: Vec<f64>,
    pub y: Vec<Option<f64>>,
}

/// One chart.
#[derive(Debug, Clone, Serialize)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub x_unit: &'static str,
    pub y_label: String,
    pub y_unit: &'static str,
    pub series: Vec<Series>,
}

/// One figure: panels laid out in `columns`.
#[derive(Debug, Clone, Serialize)]
pub struct Figure {
    pub id: String,
    pub title: String,
    pub columns: usize,
    pub panels: Vec<Panel>,
}

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// A series from `(x, y)` points; dots are sorted by x (a plot's x must ascend, the order of
/// dots does not matter) and points with a non-finite x are left out.
fn series(label: String, color: &'static str, style: Style, points: impl IntoIterator<Item = (f64, f64)>) -> Series {
    let mut pts: Vec<(f64, f64)> = points.into_iter().filter(|p| p.0.is_finite()).collect();
    if style == Style::Dots {
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    }
    Series { label, color, style, x: pts.iter().map(|p| p.0).collect(), y: pts.iter().map(|p| finite(p.1)).collect() }
}

fn kind_name(kind: DemoKind) -> &'static str {
    match kind {
        DemoKind::Palpation => "palpation",
        DemoKind::Retraction => "retraction",
    }
}

/// Estimated vs measured force over time of one demonstration for one protocol: ‖F‖ and F_z.
fn force_figure(d: &DemoEval, p: &PlotData, proto: &str, forces: &[Vec<[f64; 3]>; Method::COUNT]) -> Figure {
    let component = |label: &str, f: fn(&[f64; 3]) -> f64| Panel {
        title: format!("{label}, {proto}"),
        x_label: "time".into(),
        x_unit: "s",
        y_label: label.to_owned(),
        y_unit: "N",
        series: std::iter::once(series(
            "force sensor".into(),
            PALETTE[0],
            Style::Line,
            p.t_s.iter().zip(&p.truth).map(|(t, v)| (*t, f(v))),
        ))
        .chain(Method::ALL.iter().map(|m| {
            let style = if *m == Method::CvKpsm { Style::Line } else { Style::Dashed };
            let points = p.t_s.iter().zip(&forces[m.index()]).map(|(t, v)| (*t, f(v)));
            series(m.name().into(), PALETTE[1 + m.index()], style, points)
        }))
        .collect(),
    };
    Figure {
        id: format!("force_demo{}_{proto}", d.spec.id),
        title: format!(
            "Demonstration {} ({}): estimated vs measured force, {proto}",
            d.spec.id,
            kind_name(d.spec.kind)
        ),
        columns: 1,
        panels: vec![component("‖F‖", norm3), component("F_z", |v| v[2])],
    }
}

/// The stiffness fits F = k·s + c of one demonstration, a panel per direction.
fn stiffness_figure(d: &DemoEval, p: &PlotData) -> Figure {
    let panels = (0..DIRECTIONS)
        .map(|dir_i| {
            // The fitted line over the range of the points it was fitted to.
            let line = |fit: &DirectionalFit, pts: &[(f64, f64)]| -> Vec<(f64, f64)> {
                let Some(f) = fit.fits[dir_i] else { return Vec::new() };
                let (lo, hi) =
                    pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p.0), hi.max(p.0)));
                if !lo.is_finite() {
                    return Vec::new();
                }
                [lo, hi].iter().map(|s| (*s, f.k * s * 1e-3 + f.c)).collect()
            };
            let label = |name: &str, fit: &DirectionalFit| match fit.fits[dir_i] {
                Some(f) => format!("{name} k={:.0} N/m", f.k),
                None => format!("{name} (no fit)"),
            };
            let (fs, psm) = (&p.scatter_fs[dir_i], &p.scatter_psm[dir_i]);
            Panel {
                title: ["X", "Y", "Z+ (tension)", "Z− (compression)"][dir_i].to_owned(),
                x_label: "displacement since onset s".into(),
                x_unit: "mm",
                y_label: "force".into(),
                y_unit: "N",
                series: vec![
                    series("F sensor (C_FS)".into(), PALETTE[2], Style::Dots, fs.iter().copied()),
                    series("F_PSM (C_V)".into(), PALETTE[4], Style::Dots, psm.iter().copied()),
                    series(label("C_FS-K_FS", &p.fit_fs), PALETTE[0], Style::Line, line(&p.fit_fs, fs)),
                    series(label("C_V-K_PSM", &p.fit_psm), PALETTE[1], Style::Dashed, line(&p.fit_psm, psm)),
                ],
            }
        })
        .collect();
    Figure {
        id: format!("stiffness_demo{}", d.spec.id),
        title: format!("Demonstration {} ({}): stiffness fits F = k·s + c", d.spec.id, kind_name(d.spec.kind)),
        columns: 2,
        panels,
    }
}

impl Figure {
    fn has_data(&self) -> bool {
        self.panels.iter().flat_map(|p| &p.series).any(|s| s.y.iter().any(Option::is_some))
    }
}

/// The figures of every demonstration whose series were kept: force over time (offline and
/// online) and the stiffness fits. A figure without a single value is left out (a demonstration
/// never in contact has no stiffness points; Table 3 and eval.json say "no fit").
pub fn figures(demos: &[DemoEval]) -> Vec<Figure> {
    let mut out = Vec::new();
    for d in demos {
        let Some(p) = &d.plot else { continue };
        out.push(force_figure(d, p, "offline", &p.offline));
        out.push(force_figure(d, p, "online", &p.online));
        out.push(stiffness_figure(d, p));
    }
    out.retain(Figure::has_data);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn series_keep_lengths_equal_and_write_non_finite_values_as_null() {
        let s = series("a".into(), PALETTE[0], Style::Dots, [(2.0, 1.0), (f64::NAN, 3.0), (1.0, f64::INFINITY)]);
        assert_eq!(s.x, vec![1.0, 2.0]);
        assert_eq!(s.y, vec![None, Some(1.0)]);
        let json = serde_json::to_string(&s).unwrap();
        assert!(json.contains(r#""y":[null,1.0]"#) && json.contains(r#""style":"dots""#), "{json}");
    }
}
