//! The `haptics eval` tables as data: `tables.json` in the report directory (the rows printed
//! on stdout, cells formatted as printed), shown as HTML tables by `haptics report view`.

use super::vision::{PAPER_TABLE1, PAPER_TABLE2_FCN, VisionSummary};
use super::{Checks, EvalArgs, EvalPlan, K_METHODS, Summary, mode_notes, paper_table3, paper_table4, pick_paper, pm};
use haptics_runtime::estimation::Method;
use haptics_runtime::estimation::stiffness::DIRECTIONS;
use serde::Serialize;

/// One table: a header row, rows of formatted cells and notes under it.
#[derive(Debug, Clone, Serialize)]
pub struct Table {
    pub id: &'static str,
    pub title: String,
    pub columns: Vec<String>,
    pub rows: Vec<Vec<String>>,
    pub notes: Vec<String>,
}

fn strings<const N: usize>(cells: [&str; N]) -> Vec<String> {
    cells.iter().map(|c| (*c).to_owned()).collect()
}

fn table4(
    id: &'static str,
    title: String,
    rows: &[[Option<super::MeanStd>; 4]; Method::COUNT],
    dataset: &str,
    notes: Vec<String>,
) -> Table {
    Table {
        id,
        title,
        columns: strings(["method", "Norm", "X", "Y", "Z", "paper Norm", "paper X", "paper Y", "paper Z"]),
        rows: Method::ALL
            .iter()
            .map(|m| {
                let r = &rows[m.index()];
                let paper = pick_paper(paper_table4(*m), dataset);
                std::iter::once(m.name().to_owned())
                    .chain(r.iter().map(|v| pm(*v, 3)))
                    .chain(paper.iter().map(|p| format!("{:.3}", p.0)))
                    .collect()
            })
            .collect(),
        notes,
    }
}

fn table3(s: &Summary, dataset: &str) -> Table {
    let row = |label: String, k: &[Option<super::MeanStd>; DIRECTIONS], paper: Option<[(f64, f64); 4]>| {
        std::iter::once(label)
            .chain(k.iter().map(|v| pm(*v, 0)))
            .chain((0..DIRECTIONS).map(|i| paper.map_or_else(String::new, |p| format!("{:.0}", p[i].0))))
            .collect()
    };
    let mut rows = vec![row("twin truth (drawn per demo)".into(), &s.k_true, None)];
    for (i, m) in K_METHODS.iter().enumerate() {
        let paper = paper_table3(*m).map(|p| pick_paper(p, dataset));
        rows.push(row(format!("{} offline fit", m.name()), &s.k_offline[i], paper));
    }
    for (i, m) in K_METHODS.iter().enumerate() {
        rows.push(row(format!("{} online (RLS, end of demo)", m.name()), &s.k_online[i], None));
    }
    Table {
        id: "table3",
        title: "Table 3 — stiffness (N/m), mean ± std over test demonstrations".into(),
        columns: strings(["source", "X", "Y", "Z+", "Z−", "paper X", "paper Y", "paper Z+", "paper Z−"]),
        rows,
        notes: vec![
            "Offline: the paper's per-demonstration least squares F = k·s + c over in-contact samples.".into(),
            "Online: the live estimator's causal RLS (prior from the scenario's tissue unless configured, clamped) at the end of each demo; directions never loaded past the displacement floor stay at the prior.".into(),
        ],
    }
}

fn checks_table(c: &Checks) -> Table {
    let mut rows: Vec<Vec<String>> =
        c.ordering.iter().map(|(what, ok)| vec![what.clone(), if *ok { "ok" } else { "FAIL" }.to_owned()]).collect();
    if let Some(r) = c.online_ratio {
        rows.push(vec![
            format!("causal online C_V-K_PSM within 20 % of offline: ratio {r:.3}"),
            if (r - 1.0).abs() <= 0.2 { "ok" } else { "FAIL" }.to_owned(),
        ]);
    }
    Table {
        id: "checks",
        title: "Checks (Norm, paper protocol)".into(),
        columns: strings(["check", "result"]),
        rows,
        notes: Vec::new(),
    }
}

/// With `--contact vision`: Tables 1 (contact) and 2 (position) on the evaluated frames.
fn vision_tables(vs: &VisionSummary, name: &str, plan: &EvalPlan) -> [Table; 2] {
    let dataset = plan.dataset;
    let f = |v: &f64| format!("{v:.3}");
    let mut contact_rows = Vec::new();
    if let Some(r) = vs.contact_pooled {
        contact_rows.push(std::iter::once("this run, all frames".to_owned()).chain(r.iter().map(f)).collect());
    }
    contact_rows.push(
        std::iter::once("this run, per-demo mean ± std".to_owned())
            .chain(vs.contact_per_demo.iter().map(|m| pm(*m, 3)))
            .collect(),
    );
    for (model, silicone, realistic) in PAPER_TABLE1 {
        let p = pick_paper((silicone, realistic), dataset);
        contact_rows
            .push(std::iter::once(format!("paper {model} (MTurk), {dataset}")).chain(p.iter().map(f)).collect());
    }
    let fcn = pick_paper(PAPER_TABLE2_FCN, dataset);
    [
        Table {
            id: "table1",
            title: format!(
                "Table 1 — vision contact detection, {name} test set ({} frames evaluated, frame stride {})",
                vs.frames, plan.stride
            ),
            columns: strings(["source", "accuracy", "precision", "recall", "F1"]),
            rows: contact_rows,
            notes: vec![
                "Truth: ‖F_sensor‖ > 0.2 N at the frame's capture time; predicted: probability > 0.5.".into(),
                format!(
                    "Invalid contact estimates: {} of {} frames, scored as \"no contact\".",
                    vs.contact_invalid, vs.frames
                ),
            ],
        },
        Table {
            id: "table2",
            title: format!("Table 2 — normalised position RMSE, {name} test set (mean ± std over demonstrations)"),
            columns: strings(["source", "overall", "X", "Y", "Z"]),
            rows: vec![
                std::iter::once("this run (published position)".to_owned())
                    .chain(vs.position.iter().map(|m| pm(*m, 3)))
                    .collect(),
                std::iter::once(format!("paper FCN, {dataset}")).chain(fcn.iter().map(f)).collect(),
            ],
            notes: vec![format!(
                "Frames without a valid position: {} of {}, left out.",
                vs.position_invalid, vs.frames
            )],
        },
    ]
}

/// Tables 4 (paper protocol and causal online), 3, with vision 1 and 2, and the checks, as
/// `haptics eval` prints them.
pub fn tables(plan: &EvalPlan, args: &EvalArgs, s: &Summary, c: &Checks, vs: Option<&VisionSummary>) -> Vec<Table> {
    let name = &plan.scenario.spec().name;
    let (offline_notes, online_notes) = mode_notes(plan, args, s);
    let mut tables = vec![
        table4(
            "table4_offline",
            format!("Table 4 — force NRMSE, paper protocol (offline per-demo fits), {name} test set"),
            &s.offline,
            plan.dataset,
            offline_notes,
        ),
        table4(
            "table4_online",
            format!("Table 4 — force NRMSE, causal online, {name} test set"),
            &s.online,
            plan.dataset,
            online_notes,
        ),
        table3(s, plan.dataset),
    ];
    if let Some(vs) = vs {
        tables.extend(vision_tables(vs, name, plan));
    }
    tables.push(checks_table(c));
    tables
}
