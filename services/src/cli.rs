//! The `haptics` command line: `run` (the launcher), `bridge` (to other hosts over Zenoh), `clean` (stale shared memory), `psm` (kinematics for people debugging a
//! robot), `dataset export`, `eval` and `bench`.

use crate::launcher::{self, RunArgs};
use clap::{Parser, Subcommand};
use haptics_lab::UsageError;
use haptics_lab::dataset::{self, ExportArgs};
use haptics_lab::eval::{self, EvalArgs};
use haptics_runtime::kinematics::psm::{Arm, Tool, WrenchFrame};
use haptics_runtime::kinematics::psm_cli::{check_joint_limits, fk_json, parse_joint_list, wrench_json};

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
    /// Run the pipeline: five service processes over shared memory.
    Run(RunArgs),
    /// Bridge a running instance to other hosts over Zenoh (`[bridge]` of --config or of
    /// --part), on its own; `haptics run` starts it when `[bridge]` is set.
    Bridge(crate::common::ServiceArgs),
    /// PSM kinematics: forward kinematics and the wrench from joint efforts, as JSON.
    Psm {
        #[command(subcommand)]
        command: PsmCommand,
    },
    /// The paper's evaluation (Tables 3 and 4) on the twin's test demonstrations.
    Eval(EvalArgs),
    /// Remove the shared memory that dead processes of an instance left behind.
    Clean(crate::supervise::CleanArgs),
    /// Benchmarks, one run side by side: a report directory (JSON, Markdown, SVG plots).
    Bench(haptics_bench::cmd::BenchArgs),
    /// Digital-twin datasets.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// Pages of finished runs.
    Report {
        #[command(subcommand)]
        command: ReportCommand,
    },
}

/// `haptics report` subcommands.
#[derive(Debug, Subcommand)]
pub enum ReportCommand {
    /// Write DIR/index.html: a static page of a run (latency logs, counters, recorded ticks) or of an eval (tables, figures).
    View(crate::report_page::ReportViewArgs),
}

/// `haptics dataset` subcommands.
#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Write a suite's demonstrations as PNG stereo pairs (labelled frames only), 1 kHz kinematics
    /// tables and per-frame tables, readable without this project's code.
    Export(ExportCommand),
}

/// `haptics dataset export`: the lab's export, plus the video files a GStreamer replay reads.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportCommand {
    #[command(flatten)]
    pub dataset: ExportArgs,
    /// Also write each demonstration's rendered frames as `demo_NNN/video.mkv` (side-by-side
    /// stereo, MJPEG in Matroska, timestamps = capture times) for `camera.source = "gstreamer"`.
    /// Needs a build with the `gstreamer` feature.
    #[arg(long)]
    pub video: bool,
    /// JPEG quality of `--video` (1-100).
    #[arg(long, default_value_t = 95, value_parser = clap::value_parser!(u8).range(1..=100))]
    pub video_quality: u8,
}

fn export(command: &ExportCommand) -> anyhow::Result<i32> {
    if command.video && !cfg!(feature = "gstreamer") {
        return Err(UsageError(
            "--video needs GStreamer: rebuild with `--features haptics-services/gstreamer` (see README)".into(),
        )
        .into());
    }
    dataset::export(&command.dataset)?;
    #[cfg(feature = "gstreamer")]
    if command.video {
        for file in crate::gst_video_export::write_videos(&command.dataset.out, command.video_quality)? {
            eprintln!("wrote {}", file.display());
        }
    }
    Ok(0)
}

/// The arm, tool and joint positions both `psm` subcommands take.
#[derive(Debug, Clone, clap::Args)]
pub struct PsmPose {
    /// Tool: large-needle-driver, cadiere, debakey, maryland-bipolar, prograsp.
    #[arg(long, default_value = "large-needle-driver")]
    pub tool: Tool,
    /// Arm: psm or psm-si.
    #[arg(long, default_value = "psm")]
    pub arm: Arm,
    /// Six joint positions (rad, rad, m, rad, rad, rad), comma-separated, within the arm's joint
    /// limits (insertion 0 … 0.24 m on psm, 0 … 0.29 m on psm-si).
    #[arg(long, allow_hyphen_values = true, value_parser = parse_joints)]
    pub q: [f64; 6],
}

fn parse_joints(text: &str) -> Result<[f64; 6], String> {
    parse_joint_list::<6>(text).map_err(|e| e.to_string())
}

/// `haptics psm` subcommands.
#[derive(Debug, Subcommand)]
pub enum PsmCommand {
    /// Tip pose of joint positions: {"position_m":[..],"rotation":[[..],..]}.
    Fk(PsmPose),
    /// Tip wrench explaining joint efforts: {"force_n":[..],"torque_nm":[..],"frame":..}.
    Wrench {
        #[command(flatten)]
        pose: PsmPose,
        /// Six joint efforts (N·m, N·m, N, N·m, N·m, N·m), comma-separated.
        #[arg(long, allow_hyphen_values = true, value_parser = parse_joints)]
        effort: [f64; 6],
        /// body (tip frame) or base (along base axes).
        #[arg(long, default_value = "base")]
        frame: WrenchFrame,
    },
}

fn psm(command: &PsmCommand) -> Result<String, UsageError> {
    let pose = match command {
        PsmCommand::Fk(p) | PsmCommand::Wrench { pose: p, .. } => p,
    };
    check_joint_limits(pose.arm, pose.tool, &pose.q).map_err(|e| UsageError(format!("--q: {e}")))?;
    Ok(match command {
        PsmCommand::Fk(p) => fk_json(p.arm, p.tool, &p.q).to_string(),
        PsmCommand::Wrench { pose: p, effort, frame } => wrench_json(p.arm, p.tool, &p.q, effort, *frame).to_string(),
    })
}

/// Exit code 2 for argument errors (as clap's own), the error otherwise.
fn usage_to_exit_2(result: anyhow::Result<i32>) -> anyhow::Result<i32> {
    match result {
        Err(e) => match e.downcast_ref::<UsageError>() {
            Some(usage) => {
                eprintln!("error: {usage}");
                Ok(2)
            }
            None => Err(e),
        },
        ok => ok,
    }
}

/// Runs a parsed command line; returns the exit code (2: bad arguments, everywhere).
pub fn run(cli: Cli) -> anyhow::Result<i32> {
    usage_to_exit_2(run_command(cli))
}

fn run_command(cli: Cli) -> anyhow::Result<i32> {
    match cli.command {
        Command::Run(args) => launcher::run(&args),
        Command::Bridge(mut args) => {
            // On its own: no launcher handshake.
            args.standalone = true;
            crate::bridge::run(&args)?;
            Ok(0)
        }
        Command::Psm { command } => {
            println!("{}", psm(&command)?);
            Ok(0)
        }
        Command::Eval(args) => eval::run(&args),
        Command::Clean(args) => crate::supervise::clean(&args),
        Command::Bench(args) => haptics_bench::cmd::run(&args, &std::env::current_exe()?),
        Command::Dataset { command: DatasetCommand::Export(args) } => export(&args),
        Command::Report { command: ReportCommand::View(args) } => {
            println!("[haptics] wrote {}", crate::report_page::write(&args)?.display());
            Ok(0)
        }
    }
}
