//! The `haptics` command line: `run` (the launcher), `psm` (kinematics for people debugging a
//! robot), `dataset export` and `eval`.

use crate::eval::{self, EvalArgs};
use crate::launcher::{self, RunArgs};
use clap::{Parser, Subcommand};
use haptics_runtime::kinematics::psm::{Arm, Tool, WrenchFrame};
use haptics_runtime::kinematics::psm_cli::{fk_json, parse_joint_list, wrench_json};
use haptics_runtime::twin::export::{ExportOptions, export_dataset};
use haptics_runtime::twin::scenario::Scenario;

/// The haptics runtime: vision-based tool–tissue force estimation at 1 kHz.
#[derive(Debug, Parser)]
#[command(name = "haptics", version)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the pipeline: four service processes over shared memory.
    Run(RunArgs),
    /// PSM kinematics: forward kinematics and the wrench from joint efforts, as JSON.
    Psm {
        #[command(subcommand)]
        command: PsmCommand,
    },
    /// The paper's evaluation (Tables 3 and 4) on the twin's test demonstrations.
    Eval(EvalArgs),
    /// Digital-twin datasets.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
}

/// `haptics dataset` subcommands.
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Write a suite's demonstrations as PNG stereo pairs (labelled frames only), 1 kHz kinematics
    /// tables and per-frame tables, readable without this project's code.
    Export {
        /// A shipped suite: silicone or realistic.
        #[arg(long, conflicts_with = "scenario", required_unless_present = "scenario")]
        suite: Option<String>,
        /// A scenario TOML file.
        #[arg(long)]
        scenario: Option<std::path::PathBuf>,
        /// Output directory (created; must not exist unless --overwrite).
        #[arg(long)]
        out: std::path::PathBuf,
        /// Render every Nth frame instead of the paper's labelled frames (N >= 2).
        #[arg(long)]
        every_nth_frame: Option<usize>,
        /// Only these demonstration ids, comma-separated.
        #[arg(long, value_delimiter = ',')]
        demos: Option<Vec<u32>>,
        /// Replace an existing output directory.
        #[arg(long)]
        overwrite: bool,
    },
}

fn dataset(command: &DatasetCommand) -> anyhow::Result<()> {
    let DatasetCommand::Export { suite, scenario, out, every_nth_frame, demos, overwrite } = command;
    let scenario = match (suite, scenario) {
        (Some(name), _) => Scenario::suite(name)?,
        (None, Some(path)) => Scenario::from_file(path)?,
        (None, None) => anyhow::bail!("give --suite NAME or --scenario FILE"),
    };
    let options =
        ExportOptions { image_every_nth_frame: *every_nth_frame, demos: demos.clone(), overwrite: *overwrite };
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} demonstrations ({eta} left)")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(format!("exporting {}", scenario.origin()));
    let summary = export_dataset(&scenario, out, &options, &mut |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

/// `haptics psm` subcommands.
#[derive(Debug, Subcommand)]
pub enum PsmCommand {
    /// Tip pose of joint positions: {"position_m":[..],"rotation":[[..],..]}.
    Fk {
        /// Tool: large-needle-driver, cadiere, debakey, maryland-bipolar, prograsp.
        #[arg(long, default_value = "large-needle-driver")]
        tool: String,
        /// Arm: psm or psm-si.
        #[arg(long, default_value = "psm")]
        arm: String,
        /// Six joint positions (rad, rad, m, rad, rad, rad), comma-separated.
        #[arg(long, allow_hyphen_values = true)]
        q: String,
    },
    /// Tip wrench explaining joint efforts: {"force_n":[..],"torque_nm":[..],"frame":..}.
    Wrench {
        #[arg(long, default_value = "large-needle-driver")]
        tool: String,
        #[arg(long, default_value = "psm")]
        arm: String,
        #[arg(long, allow_hyphen_values = true)]
        q: String,
        /// Six joint efforts (N·m, N·m, N, N·m, N·m, N·m), comma-separated.
        #[arg(long, allow_hyphen_values = true)]
        effort: String,
        /// body (tip frame) or base (along base axes).
        #[arg(long, default_value = "base")]
        frame: String,
    },
}

fn psm(command: &PsmCommand) -> anyhow::Result<()> {
    let parse = |arm: &str, tool: &str| -> anyhow::Result<(Arm, Tool)> {
        Ok((
            arm.parse().map_err(|e| anyhow::anyhow!("--arm: {e}"))?,
            tool.parse().map_err(|e| anyhow::anyhow!("--tool: {e}"))?,
        ))
    };
    let value = match command {
        PsmCommand::Fk { tool, arm, q } => {
            let (arm, tool) = parse(arm, tool)?;
            let q = parse_joint_list::<6>(q).map_err(|e| anyhow::anyhow!("--q: {e}"))?;
            fk_json(arm, tool, &q)
        }
        PsmCommand::Wrench { tool, arm, q, effort, frame } => {
            let (arm, tool) = parse(arm, tool)?;
            let q = parse_joint_list::<6>(q).map_err(|e| anyhow::anyhow!("--q: {e}"))?;
            let effort = parse_joint_list::<6>(effort).map_err(|e| anyhow::anyhow!("--effort: {e}"))?;
            let frame = match frame.as_str() {
                "body" => WrenchFrame::Body,
                "base" => WrenchFrame::Base,
                other => anyhow::bail!("--frame: `{other}` is not body or base"),
            };
            wrench_json(arm, tool, &q, &effort, frame)
        }
    };
    println!("{value}");
    Ok(())
}

/// Runs a parsed command line; returns the exit code.
pub fn run(cli: Cli) -> anyhow::Result<i32> {
    match cli.command {
        Command::Run(args) => launcher::run(&args),
        Command::Psm { command } => psm(&command).map(|_| 0),
        Command::Eval(args) => eval::run(&args),
        Command::Dataset { command } => dataset(&command).map(|_| 0),
    }
}
