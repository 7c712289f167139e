//! Shared helpers of the end-to-end tests: build the service binaries once, run the real
//! launcher in an isolated shared-memory instance, read its output as it comes.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::time::{Duration, Instant};

/// The directory holding the built service binaries (built once per test process, same profile
/// as the tests).
pub fn bin_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let exe = std::env::current_exe().expect("test executable path");
        // target/<profile>/deps/<test> → target/<profile>
        let profile_dir = exe.parent().and_then(Path::parent).expect("target/<profile>").to_owned();
        let release = profile_dir.file_name().is_some_and(|n| n == "release");
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        cmd.args(["build", "--quiet", "-p", "haptics-services", "--bins"]);
        // The GStreamer tests (feature `gstreamer`, forwarded) need the services built with it.
        if cfg!(feature = "gstreamer") {
            cmd.args(["--features", "haptics-services/gstreamer"]);
        }
        if release {
            cmd.arg("--release");
        }
        let status = cmd.status().expect("run cargo build for the service binaries");
        assert!(status.success(), "building the service binaries failed");
        profile_dir
    })
}

/// A unique shared-memory instance name for one test, so tests run in parallel.
pub fn unique_instance(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!("t{}-{}-{}", std::process::id(), tag, N.fetch_add(1, Ordering::Relaxed))
}

/// The 1 kHz path (kinematics, display-output, force-synthesis) scheduled as on the rig
/// (config/two-core-rig.toml): SCHED_FIFO on the last core. Under normal scheduling a machine
/// loaded beyond its cores (a CI box running builds) can deschedule kinematics for longer than
/// the bridge (55 ms measured at load 9): a true stale, which the rig's schedule prevents.
pub fn rig_schedule_for_the_1_khz_path(table: &mut toml::Table) {
    let cpu = std::thread::available_parallelism().map_or(1, |n| n.get()) as i64 - 1;
    for (section, priority) in [("kinematics", 70), ("display", 60), ("force", 80)] {
        let t = table.entry(section).or_insert_with(|| toml::Table::new().into()).as_table_mut().unwrap();
        t.insert("cpu".into(), cpu.into());
        t.insert("realtime_priority".into(), priority.into());
    }
}

/// A fresh scratch directory under the system temp dir.
pub fn scratch_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("haptics-test-{}", unique_instance(tag)));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch dir");
    dir
}

/// A running `haptics` process with its stdout and stderr lines streamed to the test.
pub struct Launched {
    pub child: Child,
    lines: Receiver<String>,
    pub seen: Vec<String>,
}

impl Launched {
    /// Starts `haptics <args>`.
    pub fn start(args: &[&str]) -> Self {
        Self::start_bin("haptics", args)
    }

    /// Starts one of the built binaries (`haptics`, or a service such as `kinematics`).
    pub fn start_bin(binary: &str, args: &[&str]) -> Self {
        let mut child = Command::new(bin_dir().join(binary))
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("spawn {binary}: {e}"));
        let (tx, lines) = channel();
        let streams: [Box<dyn std::io::Read + Send>; 2] = [
            Box::new(child.stdout.take().expect("piped stdout")),
            Box::new(child.stderr.take().expect("piped stderr")),
        ];
        for stream in streams {
            let tx = tx.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(stream).lines().map_while(Result::ok) {
                    let _ = tx.send(line);
                }
            });
        }
        Self { child, lines, seen: Vec::new() }
    }

    /// Waits for a line containing `needle`; panics with everything seen after `timeout`.
    pub fn wait_for(&mut self, needle: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    self.seen.push(line.clone());
                    if line.contains(needle) {
                        return line;
                    }
                }
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => {
                    panic!("no line with `{needle}` within {timeout:?}; output so far:\n{}", self.seen.join("\n"))
                }
            }
        }
    }

    /// Moves every line printed so far into `seen` without waiting.
    pub fn drain_lines(&mut self) {
        while let Ok(line) = self.lines.try_recv() {
            self.seen.push(line);
        }
    }

    /// Whether the process has exited (reaping it).
    pub fn exited(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(Some(_)))
    }

    /// Waits for the process to exit (bounded); returns its exit code and all output.
    pub fn finish(mut self, timeout: Duration) -> (i32, String) {
        let deadline = Instant::now() + timeout;
        let status = loop {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                break status;
            }
            if Instant::now() >= deadline {
                let _ = self.child.kill();
                let _ = self.child.wait();
                while let Ok(line) = self.lines.try_recv() {
                    self.seen.push(line);
                }
                panic!("process did not exit within {timeout:?}; output:\n{}", self.seen.join("\n"));
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        // Collect what is left once the pipes close.
        while let Ok(line) = self.lines.recv_timeout(Duration::from_millis(500)) {
            self.seen.push(line);
        }
        (status.code().unwrap_or(-1), self.seen.join("\n"))
    }

    /// SIGTERM, then [`Self::finish`].
    pub fn stop(self, timeout: Duration) -> (i32, String) {
        self.signal(libc::SIGTERM);
        self.finish(timeout)
    }

    /// Sends a signal to the process.
    pub fn signal(&self, signal: i32) {
        // SAFETY: kill on the pid of our own child.
        unsafe { libc::kill(self.child.id() as i32, signal) };
    }
}

impl Drop for Launched {
    fn drop(&mut self) {
        // A failed assertion must not leave the process running.
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Runs a binary to its end (bounded) and returns its exit code and output.
pub fn run_bin(binary: &str, args: &[&str], timeout: Duration) -> (i32, String) {
    Launched::start_bin(binary, args).finish(timeout)
}

/// The pid printed for `service` in a `started <service> pid <N>` line.
pub fn pid_in(line: &str) -> i32 {
    line.rsplit(' ').next().and_then(|p| p.parse().ok()).unwrap_or_else(|| panic!("no pid in `{line}`"))
}

/// Writes a config file into `dir` and returns its path.
pub fn write_config(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).expect("write config");
    path
}

/// The shipped silicone suite cut down to 5 demonstrations of 8–10 s (1 train, 1 validation,
/// 3 test), written as a user scenario file into `dir`.
pub fn small_scenario(dir: &Path) -> PathBuf {
    let suite = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/suites/silicone.toml");
    let mut spec: toml::Table = std::fs::read_to_string(&suite).unwrap().parse().unwrap();
    let demos = spec["demonstrations"].as_table_mut().unwrap();
    demos.insert("count".into(), 5.into());
    demos.insert("duration_s".into(), toml::Value::Array(vec![8.0.into(), 10.0.into()]));
    let split = spec["split"].as_table_mut().unwrap();
    split.insert("train".into(), 1.into());
    split.insert("validation".into(), 1.into());
    split.insert("test".into(), 3.into());
    spec.insert("name".into(), "small-silicone".into());
    let path = dir.join("small.toml");
    std::fs::write(&path, toml::to_string(&spec).unwrap()).unwrap();
    path
}

/// Runs `haptics <args>` to its end from a background thread while this thread calls `observe`
/// every `poll` (iceoryx2 ports are not Send, so the observer stays here), once more after the
/// exit; returns the exit code and output.
pub fn run_observed(args: &[&str], timeout: Duration, poll: Duration, mut observe: impl FnMut()) -> (i32, String) {
    let args: Vec<String> = args.iter().map(|a| (*a).to_owned()).collect();
    let driver = std::thread::spawn(move || {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        Launched::start(&args).finish(timeout)
    });
    while !driver.is_finished() {
        observe();
        std::thread::sleep(poll);
    }
    observe();
    driver.join().expect("launcher thread")
}

/// A palpation-like kinematics recording of `samples` at 1 kHz: the tip moves down and up, the
/// sensor sees force (2 N peak) while pressed; every sample carries `demo_id`.
pub fn write_palpation_recording(path: &Path, samples: usize, demo_id: Option<u32>) {
    use haptics_runtime::robot_io::replay::{KinematicsCsvWriter, RecordedSample};
    let file = std::fs::File::create(path).expect("create recording");
    let mut w = KinematicsCsvWriter::new(std::io::BufWriter::new(file)).expect("recording header");
    for i in 0..samples {
        let t = i as f64 / 1000.0;
        let press = (t * 2.0).sin().max(0.0);
        let q = [0.05 * t.sin(), 0.02, 0.12 + 0.004 * press, 0.0, 0.0, 0.0, 0.3];
        let f = 2.0 * press;
        w.write(&RecordedSample {
            time_s: t,
            joint_pos: q,
            joint_pos_desired: q,
            joint_effort: [0.0, 0.0, 0.4 * press, 0.0, 0.0, 0.0, 0.0],
            measured_pos_m: [0.0; 3],
            setpoint_pos_m: [0.0; 3],
            sensor_force_n: Some([0.0, 0.0, f]),
            contact: Some(f > 0.2),
            demo_id,
        })
        .expect("write recording row");
    }
    w.finish().expect("finish recording");
}

/// One row of a force-synthesis recording (`--record`), the columns the end-to-end tests read.
#[derive(Debug, Clone, Copy)]
pub struct Tick {
    pub tick_seq: u64,
    pub published_ns: u64,
    pub faults: u32,
    pub force_n: [f64; 3],
    /// The twin's demonstration (None: empty cell, no demonstration).
    pub demo_id: Option<u32>,
}

/// Reads a recording written by `haptics run --record`.
pub fn read_recording(path: &Path) -> Vec<Tick> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no column {name}"));
    let (seq, published, faults, fx, fy, fz, demo) = (
        col("tick_seq"),
        col("published_ns"),
        col("faults"),
        col("force_x_n"),
        col("force_y_n"),
        col("force_z_n"),
        col("demo_id"),
    );
    lines
        .filter(|l| !l.is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Tick {
                tick_seq: f[seq].parse().unwrap(),
                published_ns: f[published].parse().unwrap(),
                faults: f[faults].parse().unwrap(),
                force_n: [f[fx].parse().unwrap(), f[fy].parse().unwrap(), f[fz].parse().unwrap()],
                demo_id: f[demo].parse().ok(),
            }
        })
        .collect()
}
