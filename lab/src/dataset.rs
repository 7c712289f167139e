//! `haptics dataset export`: a scenario's demonstrations written as a dataset readable without
//! this project's code (see [`crate::twin::export`]).

use crate::twin::export::{ExportOptions, export_dataset};
use crate::twin::scenario::Scenario;
use std::path::PathBuf;

/// `haptics dataset export` options.
#[derive(Debug, Clone, clap::Args)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["suite", "scenario"])))]
pub struct ExportArgs {
    /// A shipped suite: silicone or realistic.
    #[arg(long)]
    pub suite: Option<String>,
    /// A scenario TOML file (config/suites/README.md).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Output directory (created; must not exist unless --overwrite).
    #[arg(long)]
    pub out: PathBuf,
    /// Render every Nth frame instead of the paper's labelled frames (N >= 2).
    #[arg(long)]
    pub every_nth_frame: Option<usize>,
    /// Only these demonstration ids, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub demos: Option<Vec<u32>>,
    /// Replace an existing output directory.
    #[arg(long)]
    pub overwrite: bool,
}

/// Runs the export with a progress bar on stderr; prints the summary as JSON on stdout.
pub fn export(args: &ExportArgs) -> anyhow::Result<()> {
    let scenario = match (&args.suite, &args.scenario) {
        (Some(name), _) => Scenario::suite(name).map_err(|e| crate::UsageError(format!("--suite {name}: {e}")))?,
        (None, Some(path)) => Scenario::from_file(path)?,
        (None, None) => return Err(crate::UsageError("give --suite NAME or --scenario FILE".into()).into()),
    };
    let options = ExportOptions {
        image_every_nth_frame: args.every_nth_frame,
        demos: args.demos.clone(),
        overwrite: args.overwrite,
    };
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} demonstrations ({eta} left)")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message(format!("exporting {}", scenario.origin()));
    let summary = export_dataset(&scenario, &args.out, &options, &mut |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
