//! The runtime's processes. Each binary is a thin `main` over a `run` function here, so tests
//! can call the same code.

pub mod alloc_count;
pub mod bridge;
pub mod camera;
pub mod cli;
pub mod common;
pub mod display;
pub mod display_sinks;
pub mod force;
#[cfg(feature = "gstreamer")]
pub mod gst_camera;
#[cfg(feature = "gstreamer")]
pub mod gst_video_export;
pub mod kinematics;
pub mod launcher;
pub mod replay_source;
pub mod report_page;
pub mod supervise;
pub mod twin_source;
pub mod view;
pub mod view_http;
pub mod vision;

/// Runs a service `main`: parses its arguments, runs it, prints an error chain and exits 1 on failure.
pub fn service_main(service: &str, run: fn(&common::ServiceArgs) -> anyhow::Result<()>) -> ! {
    service_main_then(service, run, |code| std::process::exit(code))
}

/// How a service main ends the process with an exit code.
type Exit = fn(i32) -> std::convert::Infallible;

/// [`service_main`] for the bridge: on an error it leaves without the exit handlers. Zenoh's
/// handler shuts its runtime down, which over a lost link took ~10 ms, and this process's death
/// is what tells force-synthesis that the link (its producer) is gone.
pub fn service_main_exiting_at_once(service: &str, run: fn(&common::ServiceArgs) -> anyhow::Result<()>) -> ! {
    service_main_then(service, run, |code| {
        if code == 0 {
            std::process::exit(0);
        }
        use std::io::Write;
        let _ = std::io::stdout().flush();
        let _ = std::io::stderr().flush();
        // SAFETY: _exit only ends the process; everything this service must write is written
        // and flushed above.
        unsafe { libc::_exit(code) }
    })
}

fn service_main_then(service: &str, run: fn(&common::ServiceArgs) -> anyhow::Result<()>, exit: Exit) -> ! {
    use clap::Parser;
    #[derive(Parser)]
    struct Args {
        #[command(flatten)]
        service: common::ServiceArgs,
    }
    let args = Args::parse();
    match run(&args.service) {
        Ok(()) => match exit(0) {},
        // The launcher went away before START (another service failed to start): that service's
        // error is the one to read; this one leaves quietly.
        Err(e)
            if e.downcast_ref::<haptics_runtime::lifecycle::HandshakeError>()
                .is_some_and(|h| matches!(h, haptics_runtime::lifecycle::HandshakeError::Closed)) =>
        {
            match exit(3) {}
        }
        Err(e) => {
            eprintln!("[{service}] error: {}", common::error_chain(&e));
            match exit(1) {}
        }
    }
}
