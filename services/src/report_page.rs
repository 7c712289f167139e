//! `haptics report view DIR`: writes `DIR/index.html`, one self-contained static page of a
//! finished run (no server, no network: uPlot, the page's script and the data are inlined):
//! the per-stage table and HdrHistogram percentile plots from every `<service>.hlog` in DIR,
//! each stage's p99 per second, the counters of `summary.json`, the recorded ticks (`--record`)
//! and an eval's tables (`tables.json`, as HTML tables) and figures (`figures.json`, drawn with
//! the same uPlot as the live view).

use crate::view::stage_row;
use anyhow::Context;
use haptics_runtime::file_input::{MAX_DATA_FILE_BYTES, MAX_TEXT_FILE_BYTES, read_bounded};
use haptics_runtime::latency::read_hlog_intervals;
use haptics_runtime::robot_io::replay::numbered_lines;
use hdrhistogram::Histogram;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Most points per recorded series on the page.
const MAX_TICK_POINTS: usize = 5000;

/// `haptics report view` options.
#[derive(Debug, Clone, clap::Args)]
pub struct ReportViewArgs {
    /// A run's report directory (`haptics run --report DIR`) or an eval's output directory.
    pub dir: PathBuf,
    /// A recording of the run (`haptics run --record FILE`) to plot as well.
    #[arg(long)]
    pub record: Option<PathBuf>,
}

/// Writes `DIR/index.html`; returns its path.
pub fn write(args: &ReportViewArgs) -> anyhow::Result<PathBuf> {
    let dir = &args.dir;
    anyhow::ensure!(dir.is_dir(), "report view {}: not a directory", dir.display());
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    let mut stages = Vec::new();
    for path in entries.iter().filter(|p| is_final_hlog(p)) {
        let service = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let bytes =
            read_bounded(path, MAX_DATA_FILE_BYTES).with_context(|| format!("cannot read {}", path.display()))?;
        let log = read_hlog_intervals(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let mut merged: BTreeMap<String, (Histogram<u64>, Vec<[f64; 2]>)> = BTreeMap::new();
        for i in log.intervals {
            let point = [(i.start + i.length).as_secs_f64(), i.hist.value_at_quantile(0.99) as f64 / 1e3];
            match merged.get_mut(&i.tag) {
                Some((h, series)) => {
                    h.add(&i.hist).map_err(|e| anyhow::anyhow!("{}: stage {}: {e:?}", path.display(), i.tag))?;
                    if !i.hist.is_empty() {
                        series.push(point);
                    }
                }
                None => {
                    let series = if i.hist.is_empty() { Vec::new() } else { vec![point] };
                    merged.insert(i.tag.clone(), (i.hist, series));
                }
            }
        }
        for (name, (hist, series)) in merged {
            let mut row = stage_row(&name, &service, &hist);
            row.insert("p99_per_interval".into(), json!(series));
            stages.push(Value::Object(row));
        }
    }
    stages.sort_by(|a, b| a["name"].as_str().cmp(&b["name"].as_str()));
    let counters = match read_bounded(&dir.join("summary.json"), MAX_TEXT_FILE_BYTES) {
        Ok(bytes) => {
            let summary: Value = serde_json::from_slice(&bytes)
                .with_context(|| format!("{} does not parse", dir.join("summary.json").display()))?;
            summary.get("counters").cloned().unwrap_or(json!({}))
        }
        Err(_) => json!({}),
    };
    let ticks = args.record.as_deref().map(read_ticks).transpose()?;
    // An eval's tables and figures' data (`haptics eval --report DIR`).
    let tables = read_json_list(dir, "tables.json", "tables")?;
    let figures = read_json_list(dir, "figures.json", "figures")?;
    let data = json!({
        "title": format!("haptics report: {}", dir.display()),
        "stages": stages,
        "counters": counters,
        "ticks": ticks,
        "tables": tables,
        "figures": figures,
    });
    let (uplot_js, uplot_css) = crate::view_http::uplot_assets();
    // Inlined JSON must not close its script element.
    let data_text = serde_json::to_string(&data)?.replace("</", "<\\/");
    let page = include_str!("../assets/report/report.html")
        .replacen("/*UPLOT_CSS*/", uplot_css, 1)
        .replacen("/*REPORT_DATA*/", &data_text, 1)
        .replacen("/*UPLOT_JS*/", uplot_js, 1)
        .replacen("/*REPORT_JS*/", include_str!("../assets/report/report.js"), 1);
    let out = dir.join("index.html");
    std::fs::write(&out, page).with_context(|| format!("cannot write {}", out.display()))?;
    Ok(out)
}

/// The array under `key` of `DIR/file`, or an empty one when the file does not exist.
fn read_json_list(dir: &Path, file: &str, key: &str) -> anyhow::Result<Value> {
    let path = dir.join(file);
    let bytes = match read_bounded(&path, MAX_TEXT_FILE_BYTES) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(json!([])),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
    };
    let value: Value = serde_json::from_slice(&bytes).with_context(|| format!("{} does not parse", path.display()))?;
    match value.get(key) {
        Some(list @ Value::Array(_)) => Ok(list.clone()),
        _ => anyhow::bail!("{}: no array `{key}`", path.display()),
    }
}

/// A service's final interval log (`<service>.hlog`, not the `.live.hlog` written while running).
fn is_final_hlog(path: &Path) -> bool {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    name.ends_with(".hlog") && !name.ends_with(".live.hlog")
}

fn open_recording(path: &Path) -> anyhow::Result<std::io::BufReader<std::fs::File>> {
    let file = std::fs::File::open(path).with_context(|| format!("cannot read recording {}", path.display()))?;
    Ok(std::io::BufReader::new(file))
}

/// |F| of the command, the sensor and every method over time from a recording, decimated. Read
/// twice, a line at a time (count, then sample), so its size is bounded by the disk, not memory.
fn read_ticks(path: &Path) -> anyhow::Result<Value> {
    // Line by line with the replay reader's bounds (line length, UTF-8), numbered for errors.
    let name = path.display().to_string();
    let mut lines = numbered_lines(open_recording(path)?, &name);
    let (_, header_line) = lines.next().transpose()?.unwrap_or_default();
    let header: Vec<&str> = header_line.split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("recording {}: no column {name}", path.display()))
    };
    let deadline = col("deadline_ns")?;
    let mut series: Vec<(String, [usize; 3])> = vec![
        ("command".into(), [col("force_x_n")?, col("force_y_n")?, col("force_z_n")?]),
        ("sensor".into(), [col("sensor_x_n")?, col("sensor_y_n")?, col("sensor_z_n")?]),
    ];
    for m in haptics_runtime::estimation::Method::ALL {
        let n = m.name();
        series.push((n.into(), [col(&format!("{n}_x_n"))?, col(&format!("{n}_y_n"))?, col(&format!("{n}_z_n"))?]));
    }
    let mut row_count: usize = 0;
    for line in lines {
        line?;
        row_count += 1;
    }
    let rows = numbered_lines(open_recording(path)?, &name).skip(1);
    let every = row_count.div_ceil(MAX_TICK_POINTS).max(1);
    let mut t_s = Vec::new();
    let mut values: Vec<Vec<Option<f64>>> = vec![Vec::new(); series.len()];
    let mut t0 = None;
    for line in rows.step_by(every) {
        let (number, row) = line?;
        let cells: Vec<&str> = row.split(',').collect();
        let cell = |i: usize| cells.get(i).and_then(|c| c.parse::<f64>().ok());
        let Some(ns) = cell(deadline) else {
            anyhow::bail!("recording {}: line {number} has no deadline_ns", path.display());
        };
        let t0 = *t0.get_or_insert(ns);
        t_s.push((ns - t0) / 1e9);
        for (v, (_, cols)) in values.iter_mut().zip(&series) {
            let xyz = cols.map(cell);
            v.push(match xyz {
                [Some(x), Some(y), Some(z)] if x.is_finite() && y.is_finite() && z.is_finite() => {
                    Some((x * x + y * y + z * z).sqrt())
                }
                _ => None,
            });
        }
    }
    Ok(json!({
        "file": path.display().to_string(),
        "rows": row_count,
        "every": every,
        "series": series.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>(),
        "t_s": t_s,
        "values": values,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::view::percentile_curve;

    #[test]
    fn eval_files_that_do_not_parse_are_named_and_absent_ones_are_empty() {
        let dir = std::env::temp_dir().join(format!("haptics-report-page-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(read_json_list(&dir, "figures.json", "figures").unwrap(), json!([]));
        std::fs::write(dir.join("figures.json"), "{not json").unwrap();
        let e = format!("{:#}", read_json_list(&dir, "figures.json", "figures").unwrap_err());
        assert!(e.contains("figures.json does not parse"), "{e}");
        std::fs::write(dir.join("tables.json"), r#"{"tables": 3}"#).unwrap();
        let e = format!("{:#}", read_json_list(&dir, "tables.json", "tables").unwrap_err());
        assert!(e.contains("tables.json: no array `tables`"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn only_final_interval_logs_are_read() {
        assert!(is_final_hlog(Path::new("r/force-synthesis.hlog")));
        assert!(!is_final_hlog(Path::new("r/force-synthesis.live.hlog")));
        assert!(!is_final_hlog(Path::new("r/summary.json")));
        // The curve helper is shared with the live view.
        assert!(percentile_curve(&Histogram::<u64>::new(3).unwrap()).is_empty());
    }
}
